"""learn/evaluate.py: evaluation batches hold a training batch's pixels, whatever the frame size."""

import numpy as np
import pytest
import torch

from fedcdl.learn.evaluate import EVAL_BATCH_MAX, eval_batch_size, predict
from fedcdl.learn.models import build_model


def test_an_evaluation_batch_is_a_training_batch_of_pixels():
    # 256 frames of 200 px made a 328 MB first activation that a process keeping freed memory held
    assert eval_batch_size(np.zeros((5, 1, 200, 200), np.uint8)) == 32
    assert eval_batch_size(np.zeros((5, 1, 64, 64), np.uint8)) == 312
    assert eval_batch_size(np.zeros((5, 1, 8, 8), np.uint8)) == EVAL_BATCH_MAX
    assert eval_batch_size(np.zeros((5, 1, 2000, 2000), np.uint8)) == 1


def test_predictions_do_not_depend_on_the_batch():
    torch.manual_seed(0)
    model = build_model("dronet", image_size=64)
    with torch.no_grad():
        for param in model.parameters():  # away from the zero head: outputs that differ per frame
            param.add_(torch.randn_like(param) * 0.05)
    images = np.random.default_rng(0).integers(0, 255, (70, 1, 64, 64), dtype=np.uint8)
    default = predict(model, images)
    assert default.shape == (70,) and np.isfinite(default).all() and default.std() > 1e-3
    for batch in (1, 7, 256):
        assert predict(model, images, batch) == pytest.approx(default, abs=1e-5)
