"""CLL: centralized local learning, one learner on the union of every silo's training frames.

A round is as many steps as the federation takes in one (silos x u), so CLL sees as many
frames per round as FL does and the schemes compare at the same sample budget. It is the
coordinator position of the round driver with no bus: open = train, close = evaluate.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from fedcdl.coordinator.base import CoordinatorRecord, Evaluator
from fedcdl.runtime.settings import RunConfig
from fedcdl.learn.learner import LocalLearner


class CentralLearner:
    def __init__(self, config: RunConfig, dataset: Any, val_splits: list[Any],
                 on_record: Callable[[CoordinatorRecord], None] | None = None,
                 on_step_row: Callable[[dict], None] | None = None,
                 clock: Callable[[], float] = time.perf_counter, own_test_splits: list[Any] | None = None) -> None:
        self.config = config
        self.learner = LocalLearner(config, dataset.union_train(), dataset.image_size, silo_id=0)
        self.evaluator = Evaluator(config, dataset.image_size, dataset.test(), val_splits, own_test_splits)
        self.steps = config.train.local_steps * max(1, int(getattr(dataset, "num_silos", config.silos)))
        self.on_record = on_record
        self.on_step_row = on_step_row
        self.clock = clock
        self._last = clock()
        self._losses: dict[str, float] = {}

    def catch_up(self, round_k: int) -> int:
        return round_k

    def open_round(self, round_k: int) -> None:
        start = self.clock()
        self._losses = self.learner.train_round(round_k, steps=self.steps)
        if self.on_step_row is not None:
            self.on_step_row({"silo": 0, "round": round_k, "steps": self.steps,
                              "t_train": self.clock() - start, **self._losses})

    def close_round(self, round_k: int) -> CoordinatorRecord:
        record = CoordinatorRecord(round_k)
        now = self.clock()
        record.cycle_time_ms = (now - self._last) * 1e3
        self._last = now
        if self.evaluator.is_eval_round(round_k):
            self.evaluator.score(self.learner.backbone_arrays(), record, self.clock)
        if self.on_record is not None:
            self.on_record(record)
        return record

    def after_round(self, round_k: int) -> None:
        pass

    def save_own_test_scores(self, run_dir: Any, own_test_splits: list[Any], val_splits: list[Any] | None = None) -> None:
        """The per-silo view of centralized learning: its one model (and sub-network) is every
        silo's own model, scored on each silo's own test frames (records/own-test-<i>.json)."""
        from fedcdl.runtime.storage import atomic_write_json
        from fedcdl.learn.evaluate import own_scores

        models = self.learner.objective.own_models(self.learner)
        vals = val_splits or []
        for silo, split in enumerate(own_test_splits):
            if split is not None and len(split.labels):
                atomic_write_json(run_dir.own_test_scores(silo),
                                  own_scores(silo, models, split, vals[silo] if silo < len(vals) else None))

    def finish(self, rounds: int) -> None:
        pass

    @property
    def global_state(self):
        return self.learner.backbone_arrays()
