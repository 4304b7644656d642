"""The SFL silo role (docs/DESIGN.md, Round protocol).

Round k: load the coordinator's global model k, run u local steps, publish the update
(the whole backbone, or with ``[train] codec = "stc"`` STAR's compressed delta). After the
last round the silo takes the final global model, so every silo ends on the server's weights.
"""

from __future__ import annotations

import logging
import time

from fedcdl.proto import keys
from fedcdl.proto.liveness import token_key
from fedcdl.proto.inbox import Inbox
from fedcdl.proto.wire import Message
from fedcdl.learn import exchange
from fedcdl.learn.compression import parameter_names, update_codec
from fedcdl.silo.base import RoundRecord, SiloRole

log = logging.getLogger("fedcdl.silo")
STALL_S = 300.0  # how long a silo waits for a server that has gone away (it may be restarted)


class SflSilo(SiloRole):
    """A client of the SFL server: global model in, update out, every round."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.codec_spec = update_codec(self.config.train.codec)
        self.codec = self.codec_spec.silo(self.learner.backbone_arrays(), parameter_names(self.learner.backbone),
                                          self.config.train.stc_sparsity)
        self.global_inbox: Inbox | None = None
        self.first_deadline_s: float | None = None  # round 0 may wait longer: the server starts last
        self._record: RoundRecord | None = None
        self._server_declarations: int | None = None  # the server token's declarations seen so far

    def allow_slow_start(self, seconds: float) -> None:
        self.first_deadline_s = seconds  # the first global model comes once every process is up

    def _subscribe(self) -> None:
        self.global_inbox = self.channel.inbox(keys.global_model(self.config.bus_run), "global",
                                               expected_shapes=exchange.with_extra(
                                                   self.codec_spec.wire_specs(self.learner.backbone),
                                                   self.extra_specs),
                                               allowed_senders={keys.COORDINATOR}, sender_in_key=False,
                                               horizon_rounds=self.config.rounds + 1)

    def _begin_at(self, round_k: int) -> None:
        self.global_inbox.advance(round_k)

    def _transit_ms(self, sender: str) -> float:
        server = self.overlay.server  # the coordinator sits at the server node, co-located with that silo
        return 0.0 if server == self.silo_id else float(self.overlay.transit_ms(server, self.silo_id))

    # -- a round ---------------------------------------------------------------------------
    def catch_up(self, round_k: int) -> int:
        """The server's current round if it is already past ours (we were away)."""
        target = max(round_k, self.global_inbox.newest_round({keys.COORDINATOR}))
        if target != round_k:
            log.warning("%s: the server is at round %d, jumping from round %d", self.name, target, round_k)
            self.global_inbox.advance(target)
        return target

    def open_round(self, round_k: int, deadline_s: float | None = None) -> None:
        """Load global model k, train u steps, publish the update for the server's round k."""
        record = self._record = RoundRecord(self.silo_id, round_k)
        self.global_inbox.advance(round_k)
        start = self.clock()
        if deadline_s is None:
            deadline_s = self.config.bus.deadline_s if self.first_deadline_s is None else self.first_deadline_s
        self.first_deadline_s = None
        message = self._await_global(round_k, deadline_s)
        if message is None:  # the server moved past this round without us (we were away)
            record.t_wait = self.clock() - start
            record.missed = {"coordinator": "ahead"}
            return
        self.channel.hold_wan([message])
        record.t_wait = self.clock() - start
        record.t_transfer, record.t_flight = self.channel.transfer(self.global_inbox, [message], record.t_wait)
        record.bytes_rx = message.nbytes
        start = self.clock()
        self.learner.load_backbone(self._global_from(message))
        record.t_mix = self.clock() - start
        self._train(round_k, record)
        self._publish_weights(round_k, record, encode=self.codec.encode_update, codec=self.codec_spec.name)
        record.rejected = dict(self.global_inbox.rejected)

    def close_round(self, round_k: int) -> RoundRecord:
        record = self._record if self._record is not None and self._record.round == round_k \
            else RoundRecord(self.silo_id, round_k)
        self._record = None
        self.global_inbox.advance(round_k + 1)
        return self._finish_round(record)

    def _await_global(self, round_k: int, deadline_s: float) -> Message | None:
        """Wait for global model k, through a server restart if need be.

        The server is waited for up to ``max(deadline, STALL_S)`` even while its token is gone
        (it may be restarted with --resume). When its token is declared again our last update
        is published again: a resumed server may need the round it lost. A restart is told by
        the token's declarations, not by its absence: one within a second (a forked or
        supervised restart) comes and goes between two looks. Returns None when the server is
        already past round k (it republishes the current global model while it waits).
        """
        run = self.config.bus_run
        token = token_key(self.secret, run, "coordinator", "0")
        stall_end = time.monotonic() + max(deadline_s, STALL_S)
        if self._server_declarations is None:  # kept across rounds: a restart between two waits counts
            self._server_declarations = self.bus.token_arrivals(token)
        while True:
            got = self.global_inbox.wait(round_k, {keys.COORDINATOR}, min(deadline_s, 1.0), alive=None)
            if keys.COORDINATOR in got:
                return got[keys.COORDINATOR]
            if self.global_inbox.newest_round({keys.COORDINATOR}) > round_k:
                return None
            now = self.bus.token_arrivals(token)
            if now != self._server_declarations and token in self.bus.alive(keys.alive_all(run)):
                self.channel.republish()
                self._server_declarations = now
            if time.monotonic() >= stall_end:
                raise TimeoutError(f"{self.name}: no global model for round {round_k} "
                                   f"within {max(deadline_s, STALL_S):.0f} s")

    def _global_from(self, message: Message):
        """The global model a ``global`` message carries, through the run's update codec; its
        extra tensors (SCAFFOLD's c) go to the objective."""
        if message.codec != self.codec_spec.name:
            raise ValueError(f"{self.name}: a {self.codec_spec.name!r} run got a {message.codec!r} global message")
        model, extra = exchange.split(message.tensors, self.extra_specs)
        if extra:
            self.learner.objective.incoming(extra)
        return self.codec.receive_global(model, message.meta)

    def finish(self, rounds: int, deadline_s: float | None = None) -> None:
        """Take the last global model so the silo ends on the server's weights."""
        deadline = self.config.bus.deadline_s if deadline_s is None else deadline_s
        got = self.global_inbox.wait(rounds, {keys.COORDINATOR}, deadline, alive=None)
        if keys.COORDINATOR not in got:
            raise TimeoutError(f"{self.name}: no final global model from the coordinator")
        self.learner.load_backbone(self._global_from(got[keys.COORDINATOR]))
