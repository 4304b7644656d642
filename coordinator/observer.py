"""The DFL observer: times every cycle and evaluates the average backbone on evaluation rounds.

In DFL nobody aggregates centrally; the "global model" the paper reports is the average
of every silo's backbone, computed here every ``eval_every`` rounds from the silos' own
round-k messages (only evaluation rounds are buffered, so the observer may lag).
"""

from __future__ import annotations

from fedcdl.coordinator.base import Coordinator, CoordinatorRecord
from fedcdl.proto import keys
from fedcdl.proto.inbox import Inbox
from fedcdl.learn import exchange
from fedcdl.learn.aggregate import average, state_hash
from fedcdl.learn.learner import tensor_specs


class DflObserver(Coordinator):
    """Decentralized FL: watches, never sends weights."""

    @property
    def _extra(self) -> dict:
        """The extra tensors of the silos' messages (the tracker): accepted, never averaged."""
        return exchange.extra_specs(self.config.algo, self.model)

    def _weights_inbox(self) -> Inbox:
        return self.channel.inbox(keys.weights_all(self.config.bus_run), "weights",
                                  expected_shapes=exchange.with_extra(tensor_specs(self.model), self._extra),
                                  window_rounds=self.config.rounds + 1, admit_round=self.is_eval_round)

    def _not_past(self, round_k: int):
        """Who may still send round ``round_k``'s backbone: the live silos whose round-k metrics
        have not arrived. Each publishes its backbone before its metrics, in order, so one whose
        metrics of round k or later are here has had its backbone lost (we were paused, or
        restarted): it is not waited for, and the round is recorded with what arrived."""
        alive = self.liveness.polled()

        def still_coming() -> set[str]:
            return alive() - {s for s, r in dict(self.metrics_inbox.newest).items() if r >= round_k}
        return still_coming

    def final_from_backbones(self, layout, members: set[str]) -> dict | None:
        """The last round scored from the silos' final backbones on disk, when the observer did
        not get the last round's messages (it was away): their average, on the whole test set.
        Returns the run facts' ``final`` entry (None when no silo left one)."""
        from safetensors.numpy import load_file

        states = {}
        for name in sorted(members):
            path = layout.backbone(keys.silo_id_of(name))
            if path.exists():
                states[keys.silo_id_of(name)] = load_file(str(path))
        if not states:
            return None
        self.final_state = self.global_state = average(states)
        record = CoordinatorRecord(self.config.rounds - 1)
        self._score(self.final_state, record)  # the last round: the whole test set
        return {"round": self.config.rounds - 1, "rmse": record.rmse, "mae": record.mae,
                "from": "the silos' final backbones", "silos": sorted(states)}

    def close_round(self, round_k: int, deadline_s: float | None = None) -> CoordinatorRecord:
        return self.observe(round_k, deadline_s)

    def observe(self, round_k: int, deadline_s: float | None = None) -> CoordinatorRecord:
        record = CoordinatorRecord(round_k)
        deadline = self.config.bus.deadline_s if deadline_s is None else deadline_s
        start = self.clock()
        if self.is_eval_round(round_k):
            self.weights_inbox.advance(round_k)
            got = self.weights_inbox.wait(round_k, self.all_silos() - self.liveness.settled_dead(), deadline,
                                          alive=self._not_past(round_k))
            record.bytes_rx = sum(m.nbytes for m in got.values())
            record.heard = sorted(keys.silo_id_of(s) for s in got)
            states = {keys.silo_id_of(s): exchange.split(m.tensors, self._extra)[0] for s, m in got.items()}
            record.t_wait = self.clock() - start
            if states:
                start = self.clock()
                mean_state = average(states)
                record.t_aggregate = self.clock() - start
                record.global_hash = state_hash(mean_state)
                self.global_state = mean_state
                if round_k == self.config.rounds - 1:
                    self.final_state = mean_state
                self._score(mean_state, record)
            self.weights_inbox.advance(round_k + 1)
        self._collect_metrics(round_k, record, deadline)
        return self._finish(record)
