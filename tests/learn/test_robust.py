"""Robust aggregation ([train] aggregator): the arithmetic on hand-made tensors, and one
key-holding insider sending huge finite weights into a real (in-memory) run."""

from __future__ import annotations

import numpy as np
import pytest

from fedcdl.learn.aggregate import Robustness, clipped, coordinatewise, robust_fedavg, robust_mix


def _states(*values):
    return {j: {"w": np.array(v, dtype=np.float32)} for j, v in enumerate(values)}


def test_median_and_trimmed_mean_are_coordinatewise():
    states = _states([1, 10], [2, 20], [3, 30], [4, 40], [1000, -1000])
    assert coordinatewise(states, "median")["w"].tolist() == [3, 20]
    # 5 inputs, trim 0.2: one cut at each end of every coordinate
    assert coordinatewise(states, "trimmed_mean", 0.2)["w"].tolist() == [3, 20]  # -1000 and 40 cut
    assert coordinatewise(states, "trimmed_mean", 0.0)["w"].tolist() == [202, -180]


@pytest.mark.parametrize("count", [1, 2, 3, 4, 10, 11])
def test_the_median_is_numpys_bit_for_bit_with_ties_and_even_counts(count):
    rng = np.random.default_rng(count)
    states = {j: {"w": rng.standard_normal(5003).astype(np.float32)} for j in range(count)}
    for j in states:
        states[j]["w"][:40] = 0.5  # ties
    expected = np.median(np.stack([states[j]["w"] for j in sorted(states)]), axis=0).astype(np.float32)
    got = coordinatewise(states, "median")["w"]
    assert got.dtype == np.float32 and np.array_equal(got, expected)
    states[0]["w"][7] = np.nan  # never past the inbox; if it were, it stays NaN as in np.median
    assert np.isnan(coordinatewise(states, "median")["w"][7])


def test_clipping_pulls_inputs_within_the_radius_of_the_center():
    center = {"w": np.zeros(2, np.float32)}
    states = {0: {"w": np.array([3, 4], np.float32)}, 1: {"w": np.array([0, 1], np.float32)},
              2: {"w": np.array([300, 400], np.float32)}}
    out = clipped(states, center, Robustness("clip", clip_factor=1.0))  # radius: median distance, 5
    assert out[0]["w"].tolist() == [3, 4] and out[1]["w"].tolist() == [0, 1]
    assert np.allclose(out[2]["w"], [3, 4])
    fixed = clipped(states, center, Robustness("clip", clip_radius=1.0))
    assert np.allclose(fixed[0]["w"], [0.6, 0.8]) and np.allclose(fixed[2]["w"], [0.6, 0.8])


def test_mean_is_exactly_the_plain_rules():
    from fedcdl.learn.aggregate import fedavg, mix

    states = _states([1, 2], [3, 5], [7, 11])
    row = np.array([0.5, 0.25, 0.25])
    received = {1: states[1], 2: states[2]}
    assert robust_mix(0, row, states[0], received, Robustness())["w"].tolist() == \
        mix(0, row, states[0], received)["w"].tolist()
    samples = {0: 1, 1: 2, 2: 3}
    assert robust_fedavg(states, samples, states[0], Robustness())["w"].tolist() == fedavg(states, samples)["w"].tolist()


# DFL on the complete graph: five sites, the fewest where every rule outvotes one insider (a
# trimmed mean of 0.2 cuts one input of five, of three none); at Gaia's eleven each of 11 silos
# aggregates 10 inputs, ~5x the CPU. SFL: Gaia, one aggregation a round.
SITES = {"dfl": ("random:5", 5), "sfl": ("gaia", 11)}


def _attacked_run(toy_dataset, mode, overlay, aggregator, attacker: int | None):
    """A whole in-memory run (the same roles and driver a Zenoh run uses) where
    silo ``attacker`` holds the key and publishes weights of 1e6 every round."""
    from fedcdl.coordinator.roles import coordinator_role
    from fedcdl.launch.engine import build_roles
    from fedcdl.runtime.driver import drive
    from fedcdl.runtime.settings import RunConfig

    topology, silos = SITES[mode]
    config = RunConfig().with_overrides(run_id="insider", mode=mode, algo="plain", topology=topology, overlay=overlay,
                                        silos=silos, rounds=3, seed=1, batch_size=8, aggregator=aggregator)
    ds = toy_dataset(silos=silos, per_silo=16, size=32)
    silos, coordinator = build_roles(config, ds)
    if attacker is not None:  # it signs with the run's key, so every receiver accepts its frames
        evil = silos[attacker].channel
        honest_send = evil.send

        def send(key, kind, round_k, tensors, **extra):
            if kind == "weights":
                tensors = {name: np.full_like(value, 1e6) for name, value in tensors.items()}
            return honest_send(key, kind, round_k, tensors, **extra)

        evil.send = send
    drive(silos, coordinator, config.rounds)
    return {s.silo_id: s.learner.backbone_arrays() for s in silos if s.silo_id != attacker}, coordinator


def _distance(a, b):
    return float(np.sqrt(sum(np.sum((a[n].astype(np.float64) - b[n].astype(np.float64)) ** 2) for n in a)))


@pytest.mark.parametrize("mode, overlay", [("sfl", "ring"), ("dfl", "complete")])
@pytest.mark.parametrize("aggregator", ["median", "trimmed_mean", "clip"])
def test_one_insider_cannot_blow_up_the_honest_silos(toy_dataset, mode, overlay, aggregator):
    """With a robust rule every honest silo stays finite and within 2.0 (L2 over 308k weights;
    the weights' norm is ~45) of the same run without the attacker."""
    clean, _ = _attacked_run(toy_dataset, mode, overlay, aggregator, attacker=None)
    attacked, _ = _attacked_run(toy_dataset, mode, overlay, aggregator, attacker=3)
    for silo, state in attacked.items():
        assert all(np.isfinite(v).all() for v in state.values())
        assert _distance(state, clean[silo]) < 2.0, (silo, _distance(state, clean[silo]))


@pytest.mark.parametrize("mode, overlay", [("sfl", "ring"), ("dfl", "complete")])
def test_with_the_mean_one_insider_blows_up_its_victims(toy_dataset, mode, overlay):
    """The control of the test above: the same attack with the mean makes the victims' weights
    leave the finite range within three rounds (they diverge)."""
    from fedcdl.silo.base import Diverged

    with pytest.raises(Diverged, match="weights are not finite"):
        _attacked_run(toy_dataset, mode, overlay, "mean", attacker=3)
