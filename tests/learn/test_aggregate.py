import numpy as np
import pytest
import torch

from fedcdl.learn.aggregate import consensus_weights, fedavg, mix, state_hash, weighted_sum, average
from fedcdl.runtime.settings import RunConfig, TrainConfig
from fedcdl.learn.learner import LocalLearner
from fedcdl.learn.methods.fedprox import proximal_term


def _state(value):
    return {"w": np.full((2, 2), value, dtype=np.float32), "bn.running_mean": np.full(3, value, dtype=np.float32)}


def test_fedavg_weights_by_sample_count():
    out = fedavg({0: _state(1.0), 1: _state(4.0)}, {0: 30, 1: 10})
    np.testing.assert_allclose(out["w"], 1.75)
    np.testing.assert_allclose(out["bn.running_mean"], 1.75)


def test_mixing_follows_the_consensus_row_including_bn_buffers():
    row = np.array([0.5, 0.25, 0.25, 0.0])
    out = mix(0, row, _state(2.0), {1: _state(4.0), 2: _state(8.0)})
    np.testing.assert_allclose(out["w"], 0.5 * 2 + 0.25 * 4 + 0.25 * 8)
    np.testing.assert_allclose(out["bn.running_mean"], 4.0)


def test_missing_neighbour_mass_goes_back_to_self():
    row = np.array([0.5, 0.25, 0.25])
    assert consensus_weights(row, 0, heard={1}) == {0: 0.75, 1: 0.25}
    out = mix(0, row, _state(2.0), {1: _state(4.0)})
    np.testing.assert_allclose(out["w"], 0.75 * 2 + 0.25 * 4)


def test_weighted_sum_does_not_depend_on_dict_order():
    rng = np.random.default_rng(0)
    states = {j: {"w": rng.standard_normal(1000).astype(np.float32)} for j in range(5)}
    weights = {j: 0.2 for j in range(5)}
    a = weighted_sum(states, weights)
    b = weighted_sum(dict(reversed(list(states.items()))), dict(reversed(list(weights.items()))))
    assert state_hash(a) == state_hash(b)


def test_average_and_hash():
    out = average({0: _state(1.0), 1: _state(3.0)})
    np.testing.assert_allclose(out["w"], 2.0)
    assert state_hash(out) == state_hash(_state(2.0))
    assert state_hash(out) != state_hash(_state(2.5))


def test_proximal_term_is_half_mu_squared_distance():
    layer = torch.nn.Linear(3, 1)
    anchor = [p.detach().clone() for p in layer.parameters()]
    assert float(proximal_term(layer, anchor, 0.1).detach()) == 0.0
    with torch.no_grad():
        for p in layer.parameters():
            p.add_(1.0)
    assert float(proximal_term(layer, anchor, 0.1).detach()) == pytest.approx(0.5 * 0.1 * 4)


def test_fedprox_pulls_towards_the_round_start(toy):
    data = toy(32, 32)
    far = []
    for mu in (0.0, 100.0):
        cfg = RunConfig(algo="fedprox", train=TrainConfig(batch_size=8, local_steps=5, lr=1e-2),
                        method={"fedprox": {"mu": mu}}).validate()
        learner = LocalLearner(cfg, data, image_size=32)
        start = [p.detach().clone() for p in learner.backbone.parameters()]
        learner.train_round(0)
        far.append(float(sum(torch.sum((p.detach() - s) ** 2) for p, s in zip(learner.backbone.parameters(), start))))
    assert far[1] < far[0]
