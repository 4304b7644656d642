"""The SFL server (docs/DESIGN.md, Round protocol).

Round k: publish the global model k; gather the silos' round-k updates until every live
silo has sent one or the deadline passes (at least ``min_fraction`` of them); aggregate
them with the run's update codec (FedAvg by sample count, or STAR's compressed deltas)
into global model k+1; checkpoint; evaluate on evaluation rounds.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from fedcdl.coordinator.base import Coordinator, CoordinatorRecord
from fedcdl.proto import keys
from fedcdl.proto.inbox import Inbox
from fedcdl.proto.wire import Message
from fedcdl.learn.aggregate import robustness_of, state_hash
from fedcdl.learn import exchange
from fedcdl.learn.compression import parameter_names, update_codec
from fedcdl.learn.server_step import server_step_for

log = logging.getLogger("fedcdl.coordinator")
REPUBLISH_S = 2.0   # re-send the global model this often to silos still missing
STALL_S = 300.0     # how long to wait past the deadline for min_fraction of the silos


class SflServer(Coordinator):
    """Server-based FL: the global model out, the silos' updates in, every round."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.codec_spec = update_codec(self.config.train.codec)
        # created from global model 0, the seed-initialised one every silo holds
        self.codec = self.codec_spec.server(self.global_state, parameter_names(self.model),
                                            self.config.train.stc_sparsity, robustness_of(self.config))
        # extra state beside the model (SCAFFOLD's c) and the server's rule for it; None: none
        self.extra_specs = exchange.extra_specs(self.config.algo, self.model)
        self.extra_rule = exchange.server_rule(self.config.algo, self.extra_specs, self.config.silos,
                                               robustness_of(self.config))
        # the server optimizer after aggregation (FedAvgM, FedAdam: learn/server_step.py); None: FedAvg
        self.server_step = server_step_for(self.config, parameter_names(self.model))
        self._sent_bytes = 0

    def _weights_inbox(self) -> Inbox:
        return self.channel.inbox(keys.weights_all(self.config.bus_run), "weights", lossy=True,
                                  expected_shapes=exchange.with_extra(self.codec_spec.wire_specs(self.model),
                                                                      self.extra_specs),
                                  window_rounds=max(2, self.num_silos), horizon_rounds=self.config.rounds + 1)

    def _transit_ms(self, sender: str) -> float:
        server, silo = self.overlay.server, keys.silo_id_of(sender)
        return 0.0 if silo == server else float(self.overlay.transit_ms(silo, server))

    # -- the driver's hooks -------------------------------------------------------------------
    def open_round(self, round_k: int) -> None:
        super().open_round(round_k)
        self._sent_bytes = self.broadcast(round_k)

    def close_round(self, round_k: int, deadline_s: float | None = None) -> CoordinatorRecord:
        return self.aggregate(round_k, bytes_tx=self._sent_bytes, deadline_s=deadline_s)

    def after_round(self, round_k: int) -> None:
        if self.checkpoints is not None:
            self.save_checkpoint(self.checkpoints, round_k)

    def finish(self, rounds: int) -> None:
        self.broadcast(rounds)  # the final global model: every silo ends on it

    # -- steps -----------------------------------------------------------------------------------
    def broadcast(self, round_k: int) -> int:
        """Publish global model ``round_k`` (through the codec: STAR sends D_k); returns its bytes."""
        tensors, meta = self.codec.broadcast_tensors(self.global_state)
        if self.extra_rule is not None:
            tensors = exchange.join(tensors, self.extra_rule.broadcast())
        sent = self.channel.send(keys.global_model(self.config.bus_run), "global", round_k, dict(tensors),
                                 codec=self.codec_spec.name, meta=meta)
        return sent.nbytes

    def _gather_updates(self, round_k: int, deadline_s: float) -> dict[str, Message]:
        """Round-k updates of every live silo, or whatever arrived by the deadline if enough did.

        While it waits, the server re-sends the current global model every REPUBLISH_S to the
        silos it still misses (a silo that rejoined needs it). With fewer than ``min_fraction``
        arrived at the deadline it keeps waiting, and says so, for up to STALL_S.
        """
        import time

        members = self.all_silos() - set(self.out)
        needed = max(1, int(np.ceil(self.config.bus.min_fraction * len(members))))
        start = time.monotonic()
        warned = False
        while True:
            got = self.channel.gather(self.weights_inbox, round_k, members, REPUBLISH_S,
                                      alive=self.liveness, hold=False).messages
            elapsed = time.monotonic() - start
            missing_alive = (members - set(got) - set(self.out)) & self._alive()
            if not missing_alive and len(got) >= needed:
                return got
            if elapsed >= deadline_s and len(got) >= needed:
                return got
            if elapsed >= deadline_s + STALL_S:
                raise TimeoutError(f"SFL round {round_k}: {len(got)} of {self.num_silos} updates after "
                                   f"{elapsed:.0f} s, {needed} needed (min_fraction {self.config.bus.min_fraction})")
            if elapsed >= deadline_s and not warned:
                log.warning("SFL round %d: %d of %d updates by the deadline, %d needed: waiting",
                            round_k, len(got), self.num_silos, needed)
                warned = True
            if missing_alive:
                self.channel.republish([keys.global_model(self.config.bus_run)])

    def aggregate(self, round_k: int, bytes_tx: int = 0, deadline_s: float | None = None) -> CoordinatorRecord:
        record = CoordinatorRecord(round_k, bytes_tx=bytes_tx)
        deadline = self.config.bus.deadline_s if deadline_s is None else deadline_s
        self.weights_inbox.advance(round_k)
        start = self.clock()
        got = self._gather_updates(round_k, deadline)
        self.channel.hold_wan(got.values())
        record.t_wait = self.clock() - start
        start = self.clock()
        parts = {keys.silo_id_of(s): exchange.split(m.tensors, self.extra_specs) for s, m in got.items()}
        updates = {j: model for j, (model, _) in parts.items()}
        samples = {keys.silo_id_of(s): m.samples for s, m in got.items()}
        aggregate = self.codec.aggregate(self.global_state, updates, samples)
        if self.server_step is not None:
            aggregate = self.server_step.step(self.global_state, aggregate)
        self.global_state = aggregate
        if self.extra_rule is not None:
            self.extra_rule.aggregate({j: extra for j, (_, extra) in parts.items()})
        record.t_aggregate = self.clock() - start
        record.bytes_rx = sum(m.nbytes for m in got.values())
        record.heard = sorted(updates)
        alive = self._alive()
        record.missed = {str(keys.silo_id_of(s)): self.out.get(s) or ("timeout" if s in alive else "dead")
                         for s in sorted(self.all_silos() - set(got))}
        record.global_hash = state_hash(self.global_state)
        if round_k == self.config.rounds - 1:
            self.final_state = self.global_state
        self.weights_inbox.advance(round_k + 1)
        self._collect_metrics(round_k, record, deadline)
        if self.is_eval_round(round_k):
            self._score(self.global_state, record)
        return self._finish(record)

    # -- checkpoints ---------------------------------------------------------------------------
    def save_checkpoint(self, folder: Path, round_k: int) -> None:
        """The server's state after aggregating round ``round_k`` (global model k+1)."""
        import torch

        from fedcdl.runtime.checkpoint import save_checkpoint

        state = dict(self.global_state)
        if self.extra_rule is not None:
            state = exchange.join(state, self.extra_rule.state())  # SCAFFOLD: c with global model k+1
        if self.server_step is not None:
            state = exchange.join(state, self.server_step.state())  # the server optimizer's moments
        tensors = {name: torch.from_numpy(np.array(value)) for name, value in state.items()}
        keep = max(2, self.config.checkpoint_every + 1)  # a whole-run resume may go back to a silo checkpoint
        save_checkpoint(folder, round_k, tensors, {"role": "sfl-server", "run_id": self.config.run_id}, keep=keep)

    def restore(self, folder: Path, at_most_round: int | None = None) -> int:
        """Load the newest usable server checkpoint; returns the round to run next (0 if none)."""
        from fedcdl.runtime.checkpoint import load_latest

        if self.codec_spec.name != "raw":
            raise ValueError(f"resuming a {self.codec_spec.name!r}-codec server is not supported: "
                             "its codec state is not checkpointed")
        checkpoint = load_latest(folder, at_most_round, run_id=self.config.run_id)
        if checkpoint is None:
            log.warning("no usable server checkpoint in %s, starting from round 0", folder)
            return 0
        expected = set(self.global_state) | set(self.extra_specs if self.extra_rule is not None else ())
        step_state = {name: value for name, value in checkpoint.tensors.items()
                      if self.server_step is not None and name.startswith(f"{self.server_step.prefix}/")}
        if set(checkpoint.tensors) - set(step_state) != expected:
            raise ValueError(f"{checkpoint.path}: tensors do not match this run's model"
                             + (f" and {self.config.algo}'s server state" if self.extra_rule is not None else ""))
        self.global_state = {name: checkpoint.tensors[name].numpy() for name in self.global_state}
        if self.extra_rule is not None:
            self.extra_rule.load_state({name: checkpoint.tensors[name].numpy() for name in self.extra_specs})
        if self.server_step is not None:
            self.server_step.load_state({name: value.numpy() for name, value in step_state.items()})
        if checkpoint.round == self.config.rounds - 1:  # it had aggregated the last round
            self.final_state = self.global_state
        log.info("server resumed from %s", checkpoint.path)
        return checkpoint.round + 1
