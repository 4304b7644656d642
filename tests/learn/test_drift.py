"""SCAFFOLD and gradient tracking: their arithmetic on hand-made numbers, drift on a quadratic,
strict decoding of their extra tensors, checkpoints, and their bytes on the wire."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from fedcdl.proto import keys, wire
from fedcdl.runtime.settings import RunConfig, TrainConfig
from fedcdl.learn import drift, exchange
from fedcdl.learn.aggregate import Robustness, mix
from fedcdl.learn.methods.scaffold import Scaffold
from fedcdl.learn.methods.tracking import GradientTracking


class ScalarLearner:
    """What an objective sees of a learner, for one weight w and the loss (w x - label)^2."""

    def __init__(self, w: float, optimizer: str = "sgd", lr: float = 0.1, momentum: float = 0.0) -> None:
        self.train_cfg = TrainConfig(optimizer=optimizer, lr=lr, weight_decay=0.0, momentum=momentum)
        self.config = SimpleNamespace(rounds=10, method={})
        self.backbone = nn.Linear(1, 1, bias=False)
        with torch.no_grad():
            self.backbone.weight.fill_(w)
        self.sub_network = self.sub_opt = None
        self.backbone_opt = torch.optim.SGD(self.backbone.parameters(), lr=lr, momentum=momentum) \
            if optimizer == "sgd" else torch.optim.Adam(self.backbone.parameters(), lr=lr)

    def forward(self, module, images):
        return module(images).squeeze(1)

    @property
    def w(self) -> float:
        return float(self.backbone.weight.detach().reshape(()))

    def set_w(self, value: float) -> None:
        with torch.no_grad():
            self.backbone.weight.fill_(value)


def run_round(objective, learner, round_k: int, steps: int, label: float) -> None:
    """What LocalLearner.train_round does: begin, K steps on x = 1, then end_round."""
    objective.begin_round(learner, round_k)
    for _ in range(steps):
        objective.step(learner, torch.ones(1, 1), torch.tensor([label]), round_k)
    objective.end_round(learner, round_k)


CONTROL_W = "control/weight"
TRACKER_W = "tracker/weight"


# -- SCAFFOLD ----------------------------------------------------------------------------------

def test_scaffold_option_two_and_the_server_rule_on_plain_numbers():
    # c_i+ = c_i - c + (x - y) / (K lr) = 0.5 - 0.2 + 0.6 / 0.3
    assert drift.scaffold_client_control(0.5, 0.2, 1.0, 0.4, 3, 0.1) == pytest.approx(2.3)
    # c <- c + |S|/N mean(delta c_i): two of four silos heard, mean [0.6, -0.3], share 1/2
    server = {"control/w": np.array([1.0, 2.0], np.float32)}
    deltas = {0: {"control/w": np.array([0.3, -0.6], np.float32)}, 2: {"control/w": np.array([0.9, 0.0], np.float32)}}
    out = drift.scaffold_server_control(server, deltas, silos=4)
    np.testing.assert_allclose(out["control/w"], [1.3, 1.85], rtol=1e-6)
    # every silo heard: c moves by the plain mean of the deltas
    np.testing.assert_allclose(drift.scaffold_server_control(server, deltas, silos=2)["control/w"], [1.6, 1.7],
                               rtol=1e-6)


def test_scaffold_local_steps_follow_the_corrected_gradient_and_send_delta_c():
    """Loss w^2 (x = 1, label 0), gradient 2w; c = 0.5, c_i = 0, SGD lr 0.1, K = 2:
    w: 1 -> 1 - 0.1 (2 + 0.5) = 0.75 -> 0.75 - 0.1 (1.5 + 0.5) = 0.55;
    c_i+ = 0 - 0.5 + (1 - 0.55) / (2 x 0.1) = 1.75 (the mean raw gradient (2 + 1.5) / 2)."""
    learner = ScalarLearner(1.0)
    scaffold = Scaffold(learner)
    scaffold.incoming({CONTROL_W: np.array([[0.5]], np.float32)})
    run_round(scaffold, learner, 1, 2, 0.0)
    assert learner.w == pytest.approx(0.55, abs=1e-6)
    sent = scaffold.outgoing()
    assert set(sent) == {CONTROL_W}
    assert float(sent[CONTROL_W].reshape(())) == pytest.approx(1.75, abs=1e-5)
    # the next round: c_i = 1.75, a new c = 1.0: delta is measured from the new c_i
    scaffold.incoming({CONTROL_W: np.array([[1.0]], np.float32)})
    learner.set_w(0.0)   # correction c - c_i = -0.75: w -> 0 - 0.1 (0 - 0.75) = 0.075 -> 0.075 - 0.1 (0.15 - 0.75)
    run_round(scaffold, learner, 2, 2, 0.0)
    assert learner.w == pytest.approx(0.135, abs=1e-6)
    # c_i+ = 1.75 - 1 + (0 - 0.135) / 0.2 = 0.075 (the mean raw gradient (0 + 0.15) / 2); delta -1.675
    assert float(scaffold.outgoing()[CONTROL_W].reshape(())) == pytest.approx(-1.675, abs=1e-5)


def test_scaffold_with_adam_takes_the_mean_raw_gradient_as_c_i():
    """Adam's first step moves lr against the sign: w 1 -> 0.9, raw gradients 2 and 1.8: c_i+ = 1.9."""
    learner = ScalarLearner(1.0, optimizer="adam")
    scaffold = Scaffold(learner)
    scaffold.incoming({CONTROL_W: np.array([[0.5]], np.float32)})
    run_round(scaffold, learner, 1, 2, 0.0)
    assert float(scaffold.outgoing()[CONTROL_W].reshape(())) == pytest.approx(1.9, abs=1e-5)


def test_scaffold_with_sgd_momentum_takes_the_mean_raw_gradient_as_c_i():
    """Momentum 0.9, lr 0.1, c = 0.5: w 1 -> 1 - 0.1 (2 + 0.5) = 0.75; buffer 0.9 x 2.5 + (1.5 + 0.5)
    = 4.25, w -> 0.325. Raw gradients 2 and 1.5: c_i+ = 1.75, not option II's (1 - 0.325) / 0.2 - 0.5."""
    learner = ScalarLearner(1.0, momentum=0.9)
    scaffold = Scaffold(learner)
    scaffold.incoming({CONTROL_W: np.array([[0.5]], np.float32)})
    run_round(scaffold, learner, 1, 2, 0.0)
    assert learner.w == pytest.approx(0.325, abs=1e-6)
    assert float(scaffold.outgoing()[CONTROL_W].reshape(())) == pytest.approx(1.75, abs=1e-5)


def test_scaffold_server_sends_c_and_updates_it_from_the_silos_deltas():
    specs = {CONTROL_W: ("float32", (1, 1))}
    server = drift.ScaffoldServer(specs, silos=3)
    np.testing.assert_array_equal(server.broadcast()[CONTROL_W], [[0.0]])
    server.aggregate({0: {CONTROL_W: np.array([[0.6]], np.float32)}, 1: {CONTROL_W: np.array([[0.3]], np.float32)}})
    assert float(server.broadcast()[CONTROL_W].reshape(())) == pytest.approx(0.3, abs=1e-7)  # (0.6 + 0.3) / 3
    kept = server.state()
    again = drift.ScaffoldServer(specs, silos=3)
    again.load_state(kept)
    np.testing.assert_array_equal(again.broadcast()[CONTROL_W], server.broadcast()[CONTROL_W])


# -- gradient tracking -----------------------------------------------------------------------

def test_tracking_one_mixing_and_correction_step_on_hand_made_vectors():
    # pre-mix tracker y + g_new - g_old, then the same consensus row as the weights
    own = drift.tracker_before_mixing(np.array([1.0, 2.0]), np.array([0.5, 0.5]), np.array([0.25, 1.0]))
    np.testing.assert_allclose(own, [1.25, 1.5])
    row = np.array([0.5, 0.25, 0.25])
    received = {1: {"y": np.array([3.0, -1.0], np.float32)}, 2: {"y": np.array([-1.0, 0.0], np.float32)}}
    mixed = mix(0, row, {"y": own.astype(np.float32)}, received)["y"]
    np.testing.assert_allclose(mixed, [0.5 * 1.25 + 0.75 - 0.25, 0.75 - 0.25], rtol=1e-6)
    # a missing neighbour's mass goes back to self, as for the weights
    mixed = mix(0, row, {"y": own.astype(np.float32)}, {1: received[1]})["y"]
    np.testing.assert_allclose(mixed, [0.75 * 1.25 + 0.75, 0.75 * 1.5 - 0.25], rtol=1e-6)


def test_tracking_objective_steps_on_the_correction_and_sends_the_pre_mix_tracker():
    """Loss (w - 1)^2, SGD lr 0.1, one step from w = 0: gradient -2. Round 0: y = g_old = 0,
    no correction: w -> 0.2, sends y + g - g_old = -2. Mixed back as y = -0.5; round 1 steps
    on 2 (w - 1) + (y - g_old) = -1.6 + 1.5: w -> 0.21, sends -0.5 + (-1.6) - (-2) = -0.1."""
    learner = ScalarLearner(0.0)
    tracking = GradientTracking(learner)
    run_round(tracking, learner, 0, 1, 1.0)
    assert learner.w == pytest.approx(0.2, abs=1e-6)
    assert float(tracking.outgoing()[TRACKER_W].reshape(())) == pytest.approx(-2.0, abs=1e-5)
    tracking.incoming({TRACKER_W: np.array([[-0.5]], np.float32)})
    run_round(tracking, learner, 1, 1, 1.0)
    assert learner.w == pytest.approx(0.21, abs=1e-6)
    assert float(tracking.outgoing()[TRACKER_W].reshape(())) == pytest.approx(-0.1, abs=1e-5)


def _quadratic_dfl(algo: str, optima: list[float], rounds: int, steps: int, lr: float,
                   consensus: np.ndarray) -> np.ndarray:
    """DFL on f_i(w) = (w - b_i)^2, each round as a DFL silo does it: u local steps, publish
    the weights (and the objective's extra tensors), mix both with row i of A."""
    from fedcdl.learn.methods.plain import Plain

    cls = GradientTracking if algo == "tracking" else Plain
    learners = [ScalarLearner(0.0, lr=lr) for _ in optima]
    objectives = [cls(learner) for learner in learners]
    for k in range(rounds):
        for objective, learner, b in zip(objectives, learners, optima):
            run_round(objective, learner, k, steps, b)
        weights = {i: {"w": np.array([learner.w], np.float32)} for i, learner in enumerate(learners)}
        extras = {i: objective.outgoing() for i, objective in enumerate(objectives)}
        for i, (objective, learner) in enumerate(zip(objectives, learners)):
            others = {j: s for j, s in weights.items() if j != i}
            learner.set_w(float(mix(i, consensus[i], weights[i], others)["w"][0]))
            if extras[i]:
                objective.incoming(mix(i, consensus[i], extras[i], {j: e for j, e in extras.items() if j != i}))
    return np.array([learner.w for learner in learners])


def test_tracking_silos_reach_the_average_optimum_where_plain_local_steps_drift():
    optima = [-3.0, -1.0, 2.0, 6.0]                      # average optimum 1.0
    n = len(optima)
    ring = 0.5 * np.eye(n) + 0.25 * (np.roll(np.eye(n), 1, axis=1) + np.roll(np.eye(n), -1, axis=1))
    plain = _quadratic_dfl("plain", optima, 80, 3, 0.1, ring)
    tracked = _quadratic_dfl("tracking", optima, 80, 3, 0.1, ring)
    assert np.max(np.abs(tracked - 1.0)) < 1e-4
    assert np.max(np.abs(plain - 1.0)) > 0.5            # each silo stays pulled towards its own optimum
    # with A = I it is plain local training: each silo ends on its own optimum
    alone = _quadratic_dfl("tracking", optima, 40, 3, 0.1, np.eye(n))
    np.testing.assert_allclose(alone, optima, atol=1e-4)


# -- the wire: strict decoding of the extra tensors --------------------------------------------

@pytest.fixture(scope="module")
def toy3():
    from conftest import ToyDataset

    return ToyDataset(silos=3, per_silo=8, size=32)


def _roles(mode: str, algo: str, dataset):
    from fedcdl.launch.engine import build_roles

    config = RunConfig().with_overrides(run_id=f"{mode}-{algo}", topology="gaia", silos=3, rounds=2, seed=1,
                                        batch_size=4, mode=mode, algo=algo)
    return build_roles(config, dataset)


def _frame(role, kind: str, tensors: dict, sender: str) -> bytes:
    message = wire.Message(kind, role.config.run_id, 0, sender, 1, 8, tensors)
    return wire.encode(message, role.secret)


@pytest.mark.parametrize("mode, algo, prefix", [("sfl", "scaffold", "control"), ("dfl", "tracking", "tracker")])
def test_a_message_without_its_extra_tensors_or_with_wrong_shapes_is_rejected(mode, algo, prefix, toy3):
    silos, coordinator = _roles(mode, algo, toy3)
    silo = silos[1]
    model = silo.learner.backbone_arrays()
    extra = {name: np.zeros(shape, np.float32) for name, (_, shape) in silo.extra_specs.items()}
    assert extra and all(name.startswith(prefix + "/") for name in extra)
    assert len(extra) == len(list(silo.learner.backbone.parameters()))
    # who receives the silos' weights messages: the server (SFL), the neighbours and the observer (DFL)
    inboxes = [coordinator.weights_inbox] + ([silos[0].weights_inbox] if mode == "dfl" else [])
    if mode == "sfl":  # and the global message carries c: the silos' global inbox checks it too
        inboxes.append(silo.global_inbox)
    for inbox in inboxes:
        kind, sender = ("global", keys.COORDINATOR) if inbox.kind == "global" else ("weights", silo.name)
        key = keys.global_model(silo.config.run_id) if kind == "global" else keys.weights(silo.config.run_id, sender)
        inbox.on_message(key, _frame(silo, kind, model, sender))                         # no extra tensors
        first = next(iter(extra))
        wrong = dict(extra, **{first: np.zeros((1,) + extra[first].shape, np.float32)})
        inbox.on_message(key, _frame(silo, kind, exchange.join(model, wrong), sender))  # a wrong shape
        assert inbox.rejected["wrong_shape"] == 2, inbox.kind
        inbox.on_message(key, _frame(silo, kind, exchange.join(model, extra), sender))  # the right message
        assert inbox.accepted == 1 and sum(inbox.rejected.values()) == 2


def test_methods_refuse_the_wrong_mode_and_a_compressing_codec():
    from fedcdl.launch.runner import resolve
    from fedcdl.runtime.settings import ConfigError

    for given, line in [(dict(mode="dfl", algo="scaffold"), "'scaffold' runs in mode sfl, not dfl"),
                        (dict(mode="sfl", algo="tracking"), "'tracking' runs in mode dfl, not sfl"),
                        (dict(mode="sfl", algo="scaffold", codec="stc"), "would ternarise scaffold's control")]:
        with pytest.raises(ConfigError, match=line):
            resolve(RunConfig().with_overrides(topology="gaia", **given))
    with pytest.raises(ConfigError, match=r"\[train\] optimizer: 'rmsprop'"):
        RunConfig().with_overrides(optimizer="rmsprop")


# -- checkpoints --------------------------------------------------------------------------------

@pytest.mark.parametrize("mode, algo", [("sfl", "scaffold"), ("dfl", "tracking")])
def test_a_silo_checkpoint_keeps_the_objectives_state(mode, algo, toy3):
    from fedcdl.learn.learner import LocalLearner

    config = RunConfig().with_overrides(mode=mode, algo=algo, silos=3, batch_size=4)
    learner = LocalLearner(config, toy3.train(0), 32, 0)
    state = learner.objective.checkpoint_state(learner)[0]
    assert state
    for i, value in enumerate(state.values()):
        value.fill_(0.5 + i)
    tensors, meta = learner.checkpoint_state()
    fresh = LocalLearner(config, toy3.train(0), 32, 0)
    fresh.restore_state(tensors, meta)
    for name, value in fresh.objective.checkpoint_state(fresh)[0].items():
        torch.testing.assert_close(value, state[name])
    del tensors[next(name for name in tensors if name.startswith("objective/"))]
    with pytest.raises(ValueError, match="lacks the .* objective's state"):
        LocalLearner(config, toy3.train(0), 32, 0).restore_state(tensors, meta)


def test_the_scaffold_server_checkpoint_keeps_c(toy3, tmp_path: Path):
    silos, server = _roles("sfl", "scaffold", toy3)
    server.extra_rule.control = {name: np.full(value.shape, 0.25, np.float32)
                                 for name, value in server.extra_rule.control.items()}
    server.save_checkpoint(tmp_path, 0)
    _, fresh = _roles("sfl", "scaffold", toy3)
    assert fresh.restore(tmp_path) == 1
    for name, value in fresh.extra_rule.broadcast().items():
        np.testing.assert_array_equal(value, 0.25)


# -- bytes on the wire ---------------------------------------------------------------------------

def test_a_scaffold_round_sends_the_control_variates_beside_the_model(toy3, tmp_path: Path):
    """bytes_tx of a SCAFFOLD silo = FedAvg's + one float32 per parameter (delta c_i) + its
    table entries; the server's broadcast carries c the same way."""
    from fedcdl.launch.engine import run_memory
    from fedcdl.runtime.rundir import RunDir
    from fedcdl.learn.learner import init_model

    summaries = {}
    for algo in ("plain", "scaffold"):
        config = RunConfig().with_overrides(run_id=algo, topology="gaia", silos=3, rounds=2, seed=1, batch_size=4,
                                            mode="sfl", algo=algo)
        layout = RunDir(tmp_path / algo).create()
        config.save(layout.config)
        summaries[algo] = run_memory(config, layout, dataset=toy3)
    model = init_model("dronet", 32, 1)
    params = sum(p.numel() for p in model.parameters())
    tensors = len(list(model.parameters()))
    plain, scaffold = summaries["plain"]["bytes_per_round"], summaries["scaffold"]["bytes_per_round"]
    for side in ("silo_tx", "coordinator_tx", "silo_rx"):
        extra = scaffold[side] - plain[side]
        assert 4 * params <= extra <= 4 * params + 64 * tensors, side
    assert 1.95 < scaffold["silo_tx"] / plain["silo_tx"] < 2.0
    assert summaries["scaffold"]["exchanged_floats"] == summaries["plain"]["exchanged_floats"] + params
    assert summaries["scaffold"]["optimizer"] == "adam" and summaries["scaffold"]["algo"] == "scaffold"
    assert RunConfig.load(tmp_path / "scaffold" / "config.toml").train.optimizer == "adam"


def test_round_zero_of_each_method_is_its_plain_counterparts_bit_for_bit(toy3, tmp_path: Path):
    """c = c_i = 0 and y = g_old = 0 at the start: the first round's corrections are zero."""
    from fedcdl.launch.engine import run_memory
    from fedcdl.runtime.rundir import RunDir

    for mode, algo in (("sfl", "scaffold"), ("dfl", "tracking")):
        hashes = []
        for name in ("plain", algo):
            config = RunConfig().with_overrides(run_id=name, topology="gaia", silos=3, rounds=1, seed=1,
                                                batch_size=4, mode=mode, algo=name)
            layout = RunDir(tmp_path / mode / name).create()
            config.save(layout.config)
            hashes.append(run_memory(config, layout, dataset=toy3)["backbone_hashes"])
        assert hashes[0] == hashes[1], mode
