"""MOON (Li, He, Song, CVPR 2021): the model-contrastive term on hand-made tensors, which
models it compares, round 0, and resume."""

from __future__ import annotations

import math

import pytest
import torch

from fedcdl.runtime.checkpoint import load_latest, save_checkpoint
from fedcdl.runtime.settings import ConfigError, RunConfig
from fedcdl.learn.method import methods, settings_of
from fedcdl.learn.methods.moon import moon_contrastive
from fedcdl.learn.catalog import check_methods

from learner_support import same_state as _same, small_learner, state_copy as _state


def _learner(toy, **train):
    return small_learner(toy, "moon", **train)


def test_contrastive_term_is_minus_log_of_the_positive_share():
    z = torch.tensor([[1.0, 0.0], [3.0, 4.0]])
    z_glob = torch.tensor([[2.0, 0.0], [4.0, 3.0]])   # cos 1, 24/25
    z_prev = torch.tensor([[0.0, 5.0], [-3.0, -4.0]])  # cos 0, -1
    tau = 0.5
    want = []
    for pos, neg in ((1.0, 0.0), (24 / 25, -1.0)):
        want.append(-math.log(math.exp(pos / tau) / (math.exp(pos / tau) + math.exp(neg / tau))))
    assert float(moon_contrastive(z, z_glob, z_prev, tau)) == pytest.approx(sum(want) / 2, rel=1e-6)
    # descent pulls z towards z_glob: raising z[0, 1] turns z towards z_prev, so the loss grows
    z.requires_grad_(True)
    moon_contrastive(z, z_glob, z_prev, tau).backward()
    assert float(z.grad[0, 1]) > 0


def test_moon_is_registered_with_the_papers_defaults_and_refuses_models_without_features():
    assert "moon" in methods()
    settings = settings_of(RunConfig(algo="moon"))
    assert (settings.mu, settings.tau) == (1.0, 0.5)
    with pytest.raises(ConfigError, match=r"\[method.moon\] tau: must lie in \(0.0"):
        check_methods(RunConfig(algo="moon").with_overrides(moon_tau=0.0))
    with pytest.raises(ConfigError, match=r"algo = 'moon' needs the features before the head; model 'vgg16'"):
        check_methods(RunConfig(algo="moon", model="vgg16"))


def test_round0_has_no_previous_model_so_the_loss_is_the_regression(toy):
    learner = _learner(toy)
    losses = learner.train_round(0)
    assert losses["divergence"] == 0.0 and losses["loss"] == losses["regression"]
    learner.load_backbone({n: v * 0.9 for n, v in learner.backbone_arrays().items()})  # mixed: global != previous
    losses = learner.train_round(1)
    assert losses["divergence"] > 0 and losses["loss"] == pytest.approx(losses["regression"] + losses["divergence"])


def test_global_is_the_round_start_model_and_previous_the_pre_mix_model(toy):
    learner = _learner(toy, moon_mu=2.0)
    objective = learner.objective
    learner.train_round(0)
    pre_mix = _state(learner.backbone)
    assert _same(_state(objective.previous), pre_mix) and not objective.previous.training
    learner.load_backbone({n: v * 0.9 for n, v in learner.backbone_arrays().items()})
    mixed = _state(learner.backbone)
    objective.begin_round(learner, 1)
    assert _same(_state(objective.round_start), mixed) and _same(_state(objective.previous), pre_mix)
    # one step by hand: L_lr + mu * l_con with z from the backbone, z_glob from mixed, z_prev from pre-mix
    images = torch.from_numpy(toy(4, 32).images)
    labels = torch.zeros(4)
    z_glob = learner.forward_with_representation(objective.round_start, images)[1]
    z_prev = learner.forward_with_representation(objective.previous, images)[1]
    with torch.random.fork_rng(devices=[]), torch.no_grad():  # the same dropout draws as the step's
        torch.manual_seed(1)
        out, z = learner.forward_with_representation(learner.backbone, images)
        want = float(torch.mean(out ** 2) + 2.0 * moon_contrastive(z, z_glob, z_prev, 0.5))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(1)
        got = objective.step(learner, images, labels, 1)
    assert got["loss"] == pytest.approx(want, rel=1e-6)
    learner.train_round(2)  # every round's end replaces the previous model with that round's pre-mix one
    assert _same(_state(objective.previous), _state(learner.backbone))


def test_moon_resumes_bit_identically_with_its_previous_model(toy, tmp_path):
    straight = _learner(toy)
    for k in range(2):
        straight.train_round(k)
        straight.load_backbone({n: v * 0.99 for n, v in straight.backbone_arrays().items()})
    tensors, meta = straight.checkpoint_state()
    assert any(name.startswith("objective/previous/") for name in tensors)
    save_checkpoint(tmp_path, 1, tensors, meta)
    resumed = _learner(toy)
    checkpoint = load_latest(tmp_path)
    resumed.restore_state(checkpoint.tensors, checkpoint.meta)
    assert _same(_state(resumed.objective.previous), _state(straight.objective.previous))
    for k in range(2, 4):
        straight.train_round(k)
        resumed.train_round(k)
    assert _same(_state(straight.backbone), _state(resumed.backbone))
