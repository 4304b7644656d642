"""CDL's readings (``[method.cdl]``, formerly ``[train] cdl_*``): each one's arithmetic pinned on hand-made tensors, and
the learner's sub-network handling (snapshot, expert, after_round0, eval targets, resume)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fedcdl.runtime.checkpoint import load_latest, save_checkpoint
from fedcdl.runtime.settings import ConfigError, RunConfig
from fedcdl.learn.cdl import (PairViews, cdl_terms, cdl_weights, divergence, gaussian_divergence, random_projection,
                      regression_loss, residual_variance, softmax_kl)
from fedcdl.learn.catalog import check_methods

from learner_support import same_state as _same, small_learner, state_copy as _state


def _learner(toy, **train):
    return small_learner(toy, "cdl", **train)


# -- the divergences ---------------------------------------------------------------------------
def test_gaussian_term_is_the_squared_gap_over_twice_sigma_squared():
    a = torch.tensor([0.1, 0.3, -0.2])
    b = torch.tensor([0.0, 0.5, -0.2])
    # ((0.1)^2 + (0.2)^2 + 0) / 3 = 0.05 / 3, over 2 * 0.25
    assert float(gaussian_divergence(a, b, 0.25)) == pytest.approx((0.05 / 3) / 0.5, rel=1e-6)
    assert float(divergence("gaussian", a, b, sigma2=0.25)) == pytest.approx((0.05 / 3) / 0.5, rel=1e-6)
    assert float(gaussian_divergence(a, b, 0.0)) == pytest.approx((0.05 / 3) / (2 * 1e-4), rel=1e-6)  # floor


def test_running_sigma_squared_is_the_first_mse_then_an_ema_of_rate_one_tenth():
    prediction = torch.tensor([0.5, -0.5])
    target = torch.tensor([0.0, 0.0])  # batch MSE 0.25
    assert residual_variance(None, prediction, target) == pytest.approx(0.25)
    assert residual_variance(0.05, prediction, target) == pytest.approx(0.9 * 0.05 + 0.1 * 0.25)


def test_softmax_kl_with_temperature_is_t_squared_kl_of_the_teacher_over_the_student():
    trained = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 1.0]])
    target = torch.tensor([[3.0, 2.0, 1.0], [0.0, 0.0, 0.0]])
    t = 2.0

    def softmax(row):
        e = [math.exp(v / t) for v in row]
        return [v / sum(e) for v in e]

    kls = []
    for x, y in zip(trained.tolist(), target.tolist()):
        p, q = softmax(y), softmax(x)  # teacher p (the target), student q (the trained network)
        kls.append(sum(pi * math.log(pi / qi) for pi, qi in zip(p, q)))
    assert float(softmax_kl(trained, target, t)) == pytest.approx(t * t * sum(kls) / 2, rel=1e-6)
    assert float(divergence("softmax", trained, target, temperature=t)) == pytest.approx(t * t * sum(kls) / 2,
                                                                                          rel=1e-6)


def test_bernoulli_reading_is_the_kl_of_the_sigmoids():
    a, b = torch.tensor([0.4]), torch.tensor([-0.2])
    p, q = 1 / (1 + math.exp(-0.4)), 1 / (1 + math.exp(0.2))
    want = p * math.log(p / q) + (1 - p) * math.log((1 - p) / (1 - q))
    assert float(divergence("bernoulli", a, b)) == pytest.approx(want, rel=1e-5)


def test_softmax_on_the_steering_output_is_refused_in_one_line():
    with pytest.raises(ConfigError, match=r"\[method.cdl\] divergence: 'softmax' needs a vector.*set on to"):
        check_methods(RunConfig().with_overrides(cdl_divergence="softmax"))
    with pytest.raises(ConfigError, match=r"\[method.cdl\] on: 'layer3' is not one of"):
        check_methods(RunConfig().with_overrides(cdl_on="layer3"))


def test_a_model_without_features_is_refused_in_one_line():
    config = RunConfig(algo="cdl", model="vgg16").with_overrides(cdl_on="features")
    with pytest.raises(ConfigError, match=r"\[method.cdl\] on = 'features' needs the features before the head; "
                                          r"model 'vgg16'.*dronet, fadnet"):
        check_methods(config)
    check_methods(RunConfig(algo="cdl", model="vgg16"))  # the output reading works for every model


# -- the weights -------------------------------------------------------------------------------
def test_weight_one_puts_lambda_on_the_backbone_term_and_beta_puts_lambda_beta():
    assert cdl_weights(0.25, "beta", 2.0) == (0.5, 1.5)
    assert cdl_weights(0.25, "one", 2.0) == (2.0, 1.5)
    out_b, out_s = torch.tensor([0.3, -0.1]), torch.tensor([0.0, 0.2])
    y = torch.tensor([0.2, 0.0])
    views = PairViews(out_b, out_b, out_s)
    h = float(divergence("gaussian", out_b, out_s, sigma2=0.5))
    for weight, want in (("one", 3.0), ("beta", 3.0 * 0.25)):
        terms = cdl_terms(views, y, 0.25, divergence_kind="gaussian", weight=weight, lam=3.0, sigma2=0.5)
        assert float(terms.backbone_loss - terms.regression) == pytest.approx(want * h, rel=1e-6)
        assert float(terms.regression) == pytest.approx(float(regression_loss(out_b, y)))


def test_expert_sub_network_gets_the_regression_gradient_on_top_of_its_divergence():
    torch.manual_seed(0)
    s = torch.nn.Linear(3, 1)
    x, y = torch.randn(6, 3), torch.randn(6)
    out_b = torch.randn(6)

    def sub_grad(expert: bool):
        s.zero_grad()
        out_s = s(x).squeeze(1)
        views = PairViews(out_b, out_b, out_s.detach(), out_s, out_s, out_b)
        cdl_terms(views, y, 0.5, expert=expert).sub_network_loss.backward()
        return s.weight.grad.clone()

    s.zero_grad()
    regression_loss(s(x).squeeze(1), y).backward()
    lr_grad = s.weight.grad.clone()
    assert torch.allclose(sub_grad(True) - sub_grad(False), lr_grad, atol=1e-6)
    assert lr_grad.abs().sum() > 0


# -- where H applies -----------------------------------------------------------------------------
def test_features_are_the_rectified_flat_vector_the_head_reads_and_projection_is_seeded(toy):
    learner = _learner(toy, cdl_on="projection", cdl_projection_dim=8)
    images = torch.from_numpy(toy(4, 32).images)
    net = learner.backbone.eval()
    out, z = learner.forward_with_representation(net, images)
    want = torch.relu(torch.flatten(net.features(images), 1))
    assert torch.equal(z, want) and torch.equal(out, net.head(want).squeeze(1))
    _, h = learner.objective._views(learner, net, images)
    projection = random_projection(z.shape[1], 8, seed=0)
    assert torch.equal(projection, random_projection(z.shape[1], 8, seed=0))
    assert h.shape == (4, 8) and torch.allclose(h, z @ projection)
    big = random_projection(4000, 50, seed=1)
    assert abs(float(big.var()) - 1 / 50) < 0.1 / 50  # entries N(0, 1/dim)


# -- the sub-network ------------------------------------------------------------------------------
def test_after_round0_the_sub_network_is_the_round0_backbone_with_a_fresh_optimiser(toy):
    learner = _learner(toy, cdl_sub_init="after_round0")
    initial = _state(learner.sub_network)
    learner.train_round(0)
    assert _same(_state(learner.sub_network), _state(learner.backbone))
    assert not _same(_state(learner.sub_network), initial)
    assert len(learner.sub_opt.state) == 0
    mixed = {k: v + 0.01 for k, v in learner.backbone_arrays().items()}
    learner.load_backbone(mixed)  # mixing changes the backbone, not the sub-network
    learner.train_round(1)
    assert len(learner.sub_opt.state) > 0  # trained from round 1 on, and never copied again
    seeded = _state(learner.sub_network)
    learner.train_round(2)
    assert not _same(_state(learner.sub_network), _state(learner.backbone))
    assert not _same(_state(learner.sub_network), seeded)


def test_init_leaves_the_untrained_copy_after_round0(toy):
    learner = _learner(toy, cdl_sub_init="init")
    initial = _state(learner.sub_network)
    learner.train_round(0)
    assert _same(_state(learner.sub_network), initial)


def test_snapshot_sub_network_is_the_pre_mix_backbone_and_has_no_optimiser(toy):
    learner = _learner(toy, cdl_sub="snapshot", cdl_on="features", cdl_divergence="gaussian")
    assert learner.sub_opt is None
    for k in range(3):
        learner.train_round(k)
        pre_mix = _state(learner.backbone)
        assert _same(_state(learner.sub_network), pre_mix)
        learner.load_backbone({n: v * 0.5 for n, v in learner.backbone_arrays().items()})  # the mix
        assert _same(_state(learner.sub_network), pre_mix)


def test_eval_targets_use_the_other_network_without_dropout_and_restore_train_mode(toy):
    learner = _learner(toy, cdl_target_mode="eval")
    learner.train_round(0)
    images = torch.from_numpy(toy(4, 32).images)
    learner.sub_network.train()
    target = learner.objective._target(learner, learner.sub_network, images)
    assert learner.sub_network.training and not target.requires_grad
    learner.sub_network.eval()
    assert torch.equal(target, learner.forward(learner.sub_network, images))


def test_train_targets_are_the_train_mode_outputs(toy):
    learner = _learner(toy)
    images = torch.from_numpy(toy(4, 32).images)
    learner.sub_network.train()
    torch.manual_seed(3)
    target = learner.objective._target(learner, learner.sub_network, images)
    torch.manual_seed(3)
    assert torch.equal(target, learner.forward(learner.sub_network, images).detach())


# -- resume ---------------------------------------------------------------------------------------------
READINGS = {
    "default": {},
    "gaussian-features-snapshot": dict(cdl_on="features", cdl_divergence="gaussian", cdl_sub="snapshot"),
    "softmax-projection-expert-eval": dict(cdl_on="projection", cdl_divergence="softmax", cdl_sub="expert",
                                           cdl_target_mode="eval", cdl_temperature=2.0),
    "one-lambda-init": dict(cdl_weight="one", cdl_lambda=4.0, cdl_sub_init="init", cdl_divergence="gaussian"),
}


@pytest.mark.parametrize("name", sorted(READINGS))
def test_every_reading_resumes_bit_identically(toy, tmp_path, name):
    """Checkpoint after round 0 (before the round-0 copy would be repeated) and after round 1."""
    for stop in (0, 1):
        straight = _learner(toy, **READINGS[name])
        for k in range(stop + 1):
            straight.train_round(k)
        tensors, meta = straight.checkpoint_state()
        folder = tmp_path / f"{name}-{stop}"
        save_checkpoint(folder, stop, tensors, meta)
        resumed = _learner(toy, **READINGS[name])
        checkpoint = load_latest(folder)
        resumed.restore_state(checkpoint.tensors, checkpoint.meta)
        for k in range(stop + 1, 4):
            straight.train_round(k)
            resumed.train_round(k)
        assert _same(_state(straight.backbone), _state(resumed.backbone)), (name, stop)
        assert _same(_state(straight.sub_network), _state(resumed.sub_network)), (name, stop)
        assert straight.objective.sigma2 == resumed.objective.sigma2
        if "gaussian" in READINGS[name].values():
            assert isinstance(resumed.objective.sigma2, float) and np.isfinite(resumed.objective.sigma2)
