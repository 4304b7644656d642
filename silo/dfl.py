"""The DFL silo role (docs/DESIGN.md, Round protocol).

Round k: u local steps; publish the backbone (parameters and BN buffers); wait for the
round-k backbones of every in-neighbour of A(k) until the deadline (peers whose liveliness
token is gone are not waited for, nor peers already past round k); theta_i <- sum_j A_ij
theta_j with the mass of missing neighbours given back to i; record timings.
"""

from __future__ import annotations

import logging

import numpy as np

from fedcdl.proto import keys
from fedcdl.proto.inbox import Inbox
from fedcdl.learn import exchange
from fedcdl.learn.aggregate import robust_mix
from fedcdl.learn.learner import tensor_specs
from fedcdl.silo.base import RoundRecord, SiloRole

log = logging.getLogger("fedcdl.silo")


class DflSilo(SiloRole):
    """A silo that mixes with its in-neighbours by the consensus matrices of its overlay."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if self.overlay is None:
            raise ValueError("a DFL silo needs an overlay (consensus matrices)")
        self.weights_inbox: Inbox | None = None
        self.peer_metrics: Inbox | None = None
        self._pending: RoundRecord | None = None

    # -- who we talk to --------------------------------------------------------------------
    def sources(self) -> list[int]:
        """Every silo this one may ever receive from (the union of in-neighbours over rounds)."""
        support = np.asarray(self.overlay.expected_matrix())[self.silo_id]
        return [j for j in range(len(support)) if j != self.silo_id and support[j] > 0]

    def _out_neighbours(self) -> set[str]:
        """Silos that ever mix our backbone (A_ji > 0 in some round)."""
        column = np.asarray(self.overlay.expected_matrix())[:, self.silo_id]
        return {keys.silo_name(j) for j in range(len(column)) if j != self.silo_id and column[j] > 0}

    def expected_peers(self) -> set[str]:
        """Every in- and out-neighbour of any round must be up before round 0.

        Out-neighbours must have subscribed before we publish (Zenoh does not replay), and an
        in-neighbour that has not joined yet would look dead and not be waited for."""
        support = np.asarray(self.overlay.expected_matrix())
        i = self.silo_id
        return {keys.silo_name(j) for j in range(len(support)) if j != i and (support[i, j] > 0 or support[j, i] > 0)}

    def _transit_ms(self, sender: str) -> float:
        return float(self.overlay.transit_ms(keys.silo_id_of(sender), self.silo_id))

    def _subscribe(self) -> None:
        run, rounds = self.config.bus_run, self.config.rounds
        self.weights_inbox = self.channel.inbox(
            [keys.weights(run, keys.silo_name(j)) for j in self.sources()], "weights", lossy=True,
            expected_shapes=exchange.with_extra(tensor_specs(self.learner.backbone), self.extra_specs),
            window_rounds=max(2, self.config.silos), horizon_rounds=rounds + 1)  # a ring neighbour may run ahead
        self.peer_metrics = self.channel.inbox(  # out-neighbours' progress, for leave()
            [keys.metrics(run, name) for name in sorted(self._out_neighbours())], "metrics", expected_shapes={},
            window_rounds=rounds + 1)

    def _begin_at(self, round_k: int) -> None:
        self.weights_inbox.advance(round_k)

    def _peers_returned(self, names: set[str]) -> None:
        """A neighbour's token came back (it was stopped, or its link broke): what we published
        while it was away never reached it, so send our last two rounds' weights and metrics
        again. A link down across one of our rounds loses nothing then (the neighbour takes the
        round it is in); after a longer absence it can prove its lost round and catch up instead
        of timing out while we wait on it."""
        if not names & self.expected_peers():
            return
        log.info("%s: %s back, republishing our last weights and metrics", self.name, sorted(names))
        self.channel.republish(frames=2)

    # -- a round ---------------------------------------------------------------------------
    def catch_up(self, round_k: int) -> int:
        """The round to run next: ``round_k``, or later if our in-neighbours are already further on.

        A silo that was away (restarted, or stopped and continued) sees verified messages of
        later rounds and jumps to their round instead of timing out round after round. Messages
        from one publisher arrive in order, so a source seen in a later round whose round-k
        message is not here has had it lost (we were away): only then jump."""
        have = self.weights_inbox.messages(round_k)
        newest = self.weights_inbox.newest
        lost = [keys.silo_name(j) for j in self.sources()
                if keys.silo_name(j) not in have and newest.get(keys.silo_name(j), -1) > round_k]
        target = max([round_k] + [newest[s] for s in lost])
        if target != round_k:
            log.warning("%s: peers are at round %d, jumping from round %d", self.name, target, round_k)
            self.weights_inbox.advance(target)
        return target

    def open_round(self, round_k: int) -> None:
        """u local steps on the current backbone, then publish it for the round-k gather."""
        record = RoundRecord(self.silo_id, round_k)
        self.weights_inbox.advance(round_k)
        self._train(round_k, record)
        self._publish_weights(round_k, record)
        self._pending = record

    def close_round(self, round_k: int, deadline_s: float | None = None) -> RoundRecord:
        """Gather round-k backbones of the in-neighbours of A(k) and mix with row i of A(k)."""
        record = self._pending if self._pending is not None and self._pending.round == round_k \
            else RoundRecord(self.silo_id, round_k)
        self._pending = None
        row = np.asarray(self.overlay.consensus_matrix(round_k))[self.silo_id]
        wanted = {keys.silo_name(j) for j in range(len(row)) if j != self.silo_id and row[j] > 0}
        deadline = self.config.bus.deadline_s if deadline_s is None else deadline_s
        self.liveness()  # notice a neighbour that came back even in rounds where nobody is missing
        gathered = self.channel.gather(self.weights_inbox, round_k, wanted, deadline, alive=self.liveness)
        arrived = gathered.messages
        record.t_wait = gathered.t_wait
        record.t_transfer, record.t_flight = gathered.t_transfer, gathered.t_flight
        start = self.clock()
        parts = {keys.silo_id_of(sender): exchange.split(msg.tensors, self.extra_specs)
                 for sender, msg in arrived.items()}
        received = {j: model for j, (model, _) in parts.items()}
        record.bytes_rx = gathered.nbytes
        self.learner.load_backbone(robust_mix(self.silo_id, row, self.learner.backbone_arrays(), received,
                                               self.robustness))
        if self.extra_specs:  # the tracker: the same row of A(k), the same missing-mass rule, the same aggregator
            extras = {j: extra for j, (_, extra) in parts.items()}
            self.learner.objective.incoming(robust_mix(self.silo_id, row, self.learner.objective.outgoing(),
                                                       extras, self.robustness))
        record.t_mix = self.clock() - start
        alive = self.liveness() if wanted - set(arrived) else set()
        record.heard = sorted(received)
        record.missed = {str(keys.silo_id_of(s)): self._why_missing(s, round_k, alive)
                         for s in sorted(wanted - set(arrived))}
        record.rejected = dict(self.weights_inbox.rejected)
        self.weights_inbox.advance(round_k + 1)
        return self._finish_round(record)

    def _why_missing(self, sender: str, round_k: int, alive: set[str]) -> str:
        if self.weights_inbox.newest.get(sender, -1) > round_k:
            return "ahead"
        return "timeout" if sender in alive else "dead"

    def finish(self, rounds: int) -> None:
        """Nothing to fetch: a DFL silo ends on its own mixed backbone."""

    def leave(self, last_round: int, timeout_s: float | None = None) -> set[str]:
        """Wait until every live out-neighbour has finished ``last_round`` (its round metrics
        arrived): our last backbone is then no longer needed. Closing right after the last
        publish could drop it in flight. Returns who never finished."""
        timeout = self.config.bus.deadline_s if timeout_s is None else timeout_s
        wanted = self._out_neighbours()
        got = self.peer_metrics.wait(last_round, wanted, timeout, alive=self.liveness)
        return wanted - set(got)
