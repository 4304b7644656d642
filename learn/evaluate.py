"""Metrics of a steering model over a whole split: RMSE and MAE, not batch-averaged, not rounded."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from fedcdl.learn.precision import memory_format_of, prepare_batch


@dataclass(frozen=True)
class Scores:
    rmse: float
    mae: float
    count: int

    def as_dict(self) -> dict[str, float]:
        return {"rmse": self.rmse, "mae": self.mae, "count": self.count}


def scores(predictions: np.ndarray, labels: np.ndarray) -> Scores:
    err = np.asarray(predictions, dtype=np.float64) - np.asarray(labels, dtype=np.float64)
    if err.size == 0:
        raise ValueError("cannot score an empty split")
    return Scores(float(np.sqrt(np.mean(err**2))), float(np.mean(np.abs(err))), int(err.size))


EVAL_PIXELS = 32 * 200 * 200  # one evaluation batch holds as many pixels as a training batch at 200 px
EVAL_BATCH_MAX = 1024


def eval_batch_size(images: np.ndarray) -> int:
    """Frames an evaluation batch takes: a training batch's worth of pixels (32 frames at 200 px,
    312 at 64 px). A process that keeps freed memory stays at its largest batch's activations,
    and at 256 frames of 200 px that was 0.6 GB more per evaluating process, for no speed."""
    pixels = max(1, int(np.prod(images.shape[1:])))
    return max(1, min(EVAL_BATCH_MAX, EVAL_PIXELS // pixels))


@torch.no_grad()
def predict(model: nn.Module, images: np.ndarray, batch_size: int | None = None) -> np.ndarray:
    """Steering for every image, in eval mode (BN running statistics, no dropout), fp32,
    batches in the model's memory format (of :func:`eval_batch_size` frames unless given)."""
    batch_size = batch_size or eval_batch_size(images)
    layout = memory_format_of(model)  # precision hook
    was_training = model.training
    model.eval()
    out = np.empty(len(images), dtype=np.float32)
    try:
        for start in range(0, len(images), batch_size):
            batch = prepare_batch(torch.from_numpy(np.ascontiguousarray(images[start : start + batch_size])), layout)
            out[start : start + len(batch)] = model(batch).numpy()
    finally:
        model.train(was_training)
    return out


def evaluate(model: nn.Module, split, batch_size: int | None = None) -> Scores:
    return scores(predict(model, split.images, batch_size), split.labels)


def own_test_scores(models: Mapping[str, nn.Module], split) -> dict[str, dict[str, float]]:
    """Each of a silo's final models (name -> module) on the silo's own test frames."""
    return {name: evaluate(model, split).as_dict() for name, model in models.items() if model is not None}


def own_scores(silo: int, models: Mapping[str, nn.Module], test, val=None) -> dict[str, Any]:
    """records/own-test-<i>.json: a silo's final models on its own test frames and, under "val",
    on its own validation frames (what tuning a personalised method may read; tables show test)."""
    out: dict[str, Any] = {"silo": silo, "frames": int(len(test.labels)), "models": own_test_scores(models, test)}
    if val is not None and len(val.labels):
        out["val"] = {"frames": int(len(val.labels)), "models": own_test_scores(models, val)}
    return out


def random_baseline(train_labels: np.ndarray, test_labels: np.ndarray, seed: int = 0) -> Scores:
    """DroNet's Random baseline: uniform in the training label range."""
    rng = np.random.default_rng(seed)
    low, high = float(np.min(train_labels)), float(np.max(train_labels))
    return scores(rng.uniform(low, high, size=len(test_labels)), test_labels)


def constant_baseline(train_labels: np.ndarray, test_labels: np.ndarray) -> Scores:
    """DroNet's Constant baseline: always the training mean."""
    return scores(np.full(len(test_labels), float(np.mean(train_labels))), test_labels)


def evaluate_state(model: nn.Module, state: Mapping[str, np.ndarray], split) -> Scores:
    """Load exchanged arrays into a scratch model and score it."""
    from fedcdl.learn.learner import load_state_arrays

    load_state_arrays(model, state)
    return evaluate(model, split)
