"""The coordinator's evaluator: a coordinator process of its own gives its scoring's memory back
after each evaluation; the one-process engine's (whose silos share the heap) does not."""

from __future__ import annotations

import numpy as np

from fedcdl.coordinator import base
from fedcdl.coordinator.base import CoordinatorRecord, Evaluator
from fedcdl.learn.learner import state_arrays
from fedcdl.runtime.settings import RunConfig


def test_scoring_gives_memory_back_only_when_asked(toy_dataset, monkeypatch):
    ds = toy_dataset(silos=3, per_silo=8, size=32)
    config = RunConfig(mode="sfl", topology="gaia", silos=3, rounds=2).validate()
    calls = []
    monkeypatch.setattr(base, "release_freed_memory", lambda: calls.append(1))
    evaluator = Evaluator(config, ds.image_size, ds.test(), [ds.val(i) for i in range(3)])
    state = state_arrays(evaluator.model)
    record = CoordinatorRecord(round=0)
    evaluator.score(state, record, clock=lambda: 0.0)
    assert calls == [] and np.isfinite(record.curve_rmse)
    evaluator.release_after_scoring = True
    evaluator.score(state, CoordinatorRecord(round=1), clock=lambda: 0.0)
    assert calls == [1]
