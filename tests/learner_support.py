"""Helpers for tests that drive one LocalLearner by hand (imported by the objective tests)."""

from __future__ import annotations

import torch

from fedcdl.runtime.settings import RunConfig
from fedcdl.learn.learner import LocalLearner


def small_learner(toy, algo: str, **train) -> LocalLearner:
    """A learner of ``algo`` on 12 toy frames of 32 px, batch 4, ``train``: any [train] keys."""
    config = RunConfig(algo=algo).with_overrides(batch_size=4, **train)
    return LocalLearner(config, toy(12, 32), image_size=32)


def state_copy(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
