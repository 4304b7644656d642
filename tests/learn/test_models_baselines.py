"""CLL baselines of Table II: MobileNet-V2, VGG-16 and Inception-V3 on 1xHxW uint8 frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fedcdl.runtime.settings import RunConfig, TrainConfig
from fedcdl.learn.learner import ArraySplit, LocalLearner
from fedcdl.learn.models import PAPER_PARAMS, build_model, count_parameters

BASELINES = ["mobilenet_v2", "vgg16", "inception_v3"]

# Our counts at 200x200 (BN affine weights included, running statistics are buffers).
# MobileNet-V2 and Inception-V3 equal the CDL paper's Table II figures; VGG-16 is the
# faithful configuration D (conv stack alone 14.7M), see learn/models/vgg.py.
OUR_PARAMS = {"mobilenet_v2": 2_225_153, "vgg16": 14_714_049, "inception_v3": 21_787_617}


@pytest.fixture(scope="module")
def models_200() -> dict[str, torch.nn.Module]:
    torch.manual_seed(0)
    return {name: build_model(name, 200) for name in BASELINES}


@pytest.mark.parametrize("name", BASELINES)
def test_parameter_count_is_pinned(name, models_200):
    assert count_parameters(models_200[name]) == OUR_PARAMS[name]


def test_paper_counts_are_registered():
    assert PAPER_PARAMS["inception_v3"] == 21_787_617
    assert PAPER_PARAMS["mobilenet_v2"] == 2_225_153
    assert PAPER_PARAMS["vgg16"] == 7_501_587
    assert OUR_PARAMS["inception_v3"] == PAPER_PARAMS["inception_v3"]
    assert OUR_PARAMS["mobilenet_v2"] == PAPER_PARAMS["mobilenet_v2"]


@pytest.mark.parametrize("name", BASELINES)
def test_forward_at_200_gives_one_steering_value_per_frame(name, models_200):
    model = models_200[name].eval()
    images = torch.randint(0, 256, (2, 1, 200, 200), dtype=torch.uint8)
    with torch.no_grad():
        out = model(images)
    assert out.shape == (2,)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()


@pytest.mark.parametrize("name", BASELINES)
def test_backward_and_adam_step_at_64(name):
    torch.manual_seed(0)
    model = build_model(name, 64).train()
    images = torch.randint(0, 256, (3, 1, 64, 64), dtype=torch.uint8)
    out = model(images)
    assert out.shape == (3,)
    loss = torch.nn.functional.mse_loss(out, torch.linspace(-0.5, 0.5, 3))
    loss.backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    before = [p.detach().clone() for p in model.parameters()]
    torch.optim.Adam(model.parameters(), lr=1e-3).step()
    assert any(not torch.equal(b, p) for b, p in zip(before, model.parameters()))


@pytest.mark.parametrize("name", BASELINES)
def test_each_baseline_is_a_cdl_siamese_backbone(name):
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(8, 1, 64, 64), dtype=np.uint8)
    labels = rng.uniform(-1, 1, size=8).astype(np.float32)
    cfg = RunConfig(model=name, algo="cdl", train=TrainConfig(batch_size=4)).validate()
    learner = LocalLearner(cfg, ArraySplit(images, labels), image_size=64)
    assert learner.sub_network is not None and learner.sub_network is not learner.backbone
    assert learner.parameter_count() == 2 * OUR_PARAMS[name]
    losses = learner.train_round(1)
    assert all(np.isfinite(v) for v in losses.values())
    assert {"loss", "regression", "divergence", "sub_loss"} <= set(losses)
