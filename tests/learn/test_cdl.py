import torch
import pytest
from hypothesis import given, settings, strategies as st

from fedcdl.learn.cdl import BetaSchedule, bernoulli_kl, cdl_losses
from fedcdl.runtime.settings import RunConfig, TrainConfig
from fedcdl.learn.learner import LocalLearner


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-30, 30), min_size=1, max_size=16), st.lists(st.floats(-30, 30), min_size=1, max_size=16))
def test_divergence_is_never_negative(a, b):
    n = min(len(a), len(b))
    p = torch.sigmoid(torch.tensor(a[:n]))
    q = torch.sigmoid(torch.tensor(b[:n]))
    assert float(bernoulli_kl(p, q)) >= 0.0


def test_divergence_is_zero_at_equality_and_positive_otherwise():
    p = torch.sigmoid(torch.linspace(-3, 3, 11))
    assert float(bernoulli_kl(p, p)) == pytest.approx(0.0, abs=1e-7)
    assert float(bernoulli_kl(p, p.flip(0))) > 0.01


def _outputs():
    torch.manual_seed(0)
    b = torch.nn.Linear(4, 1)
    s = torch.nn.Linear(4, 1)
    x = torch.randn(8, 4)
    y = torch.randn(8)
    return b, s, x, y


def _grads(module):
    return [p.grad for p in module.parameters()]


def test_backbone_term_updates_only_the_backbone():
    b, s, x, y = _outputs()
    terms = cdl_losses(b(x).squeeze(1), s(x).squeeze(1), y, beta=0.5)
    terms.backbone_loss.backward()
    assert all(g is not None and g.abs().sum() > 0 for g in _grads(b))
    assert all(g is None for g in _grads(s))


def test_sub_network_term_updates_only_the_sub_network():
    b, s, x, y = _outputs()
    terms = cdl_losses(b(x).squeeze(1), s(x).squeeze(1), y, beta=0.5)
    terms.sub_network_loss.backward()
    assert all(g is None for g in _grads(b))
    assert all(g is not None and g.abs().sum() > 0 for g in _grads(s))


def test_beta_one_leaves_the_sub_network_loss_at_zero():
    b, s, x, y = _outputs()
    terms = cdl_losses(b(x).squeeze(1), s(x).squeeze(1), y, beta=1.0)
    assert float(terms.sub_network_loss.detach()) == 0.0
    terms.total.backward()
    assert all(g is None or float(g.abs().sum()) == 0.0 for g in _grads(s))


def test_cdl_is_off_in_round_zero_and_the_sub_network_is_a_copy(toy):
    """With ``cdl_sub_init = "init"`` the sub-network stays the untrained copy through round 0
    (the default seeds it after round 0: tests/learn/test_cdl_readings.py)."""
    cfg = RunConfig(algo="cdl").with_overrides(batch_size=8, cdl_sub_init="init")
    learner = LocalLearner(cfg, toy(16, 32), image_size=32)
    b0 = {k: v.clone() for k, v in learner.backbone.state_dict().items()}
    s0 = {k: v.clone() for k, v in learner.sub_network.state_dict().items()}
    assert all(torch.equal(b0[k], s0[k]) for k in b0)
    losses = learner.train_round(0)
    assert losses["sub_loss"] == 0.0 and losses["divergence"] == 0.0
    # round 0: the backbone moved, the sub-network's weights did not
    assert any(not torch.equal(b0[k], v) for k, v in learner.backbone.state_dict().items())
    assert all(torch.equal(s0[k], v) for k, v in learner.sub_network.state_dict().items())
    learner.train_round(1)
    assert any(not torch.equal(s0[k], v) for k, v in learner.sub_network.named_parameters())


def test_beta_schedules():
    assert BetaSchedule(0.5).at(10) == 0.5
    linear = BetaSchedule(0.5, "linear", 0.1, rounds=5)
    assert linear.at(0) == pytest.approx(0.5) and linear.at(4) == pytest.approx(0.1)
    exp = BetaSchedule(0.5, "exp", 0.0, rate=0.5)
    assert exp.at(1) == pytest.approx(0.25)
    with pytest.raises(ValueError):
        BetaSchedule(1.5)
