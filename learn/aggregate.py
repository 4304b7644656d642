"""Aggregation rules on named float32 arrays: consensus mixing (DFL) and FedAvg (SFL), and
their robust variants against a key-holding insider (median, trimmed mean, centered clipping).

Sums run in float32 in a fixed order (ascending sender id), so the result does not depend
on the order messages arrived in: the same inputs give bit-identical outputs on any bus.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from fedcdl.runtime.settings import RunConfig

State = Mapping[str, np.ndarray]


def weighted_sum(states: Mapping[int, State], weights: Mapping[int, float]) -> dict[str, np.ndarray]:
    """sum_j w_j * theta_j over the ids in ``weights`` (ascending), per array, in float32."""
    ids = sorted(weights)
    if not ids:
        raise ValueError("weighted_sum needs at least one state")
    names = list(states[ids[0]].keys())
    out: dict[str, np.ndarray] = {}
    for name in names:
        acc = np.zeros_like(states[ids[0]][name], dtype=np.float32)
        term = np.empty_like(acc)  # each w_j * theta_j, rounded to float32 as before it is added
        for j in ids:
            np.multiply(np.asarray(states[j][name], dtype=np.float32), np.float32(weights[j]), out=term)
            acc += term
        out[name] = acc
    return out


def consensus_weights(row: np.ndarray, self_id: int, heard: set[int]) -> dict[int, float]:
    """Row ``self_id`` of A restricted to the neighbours heard; missing mass goes back to self.

    docs/DESIGN.md, Round protocol: theta_i <- sum_j A_ij theta_j with the weight of every
    in-neighbour that did not arrive by the deadline added to A_ii.
    """
    weights: dict[int, float] = {}
    missing_mass = 0.0
    for j, a_ij in enumerate(row):
        if a_ij <= 0.0 or j == self_id:
            continue
        if j in heard:
            weights[j] = float(a_ij)
        else:
            missing_mass += float(a_ij)
    weights[self_id] = float(row[self_id]) + missing_mass
    return weights


def mix(self_id: int, row: np.ndarray, own: State, received: Mapping[int, State]) -> dict[str, np.ndarray]:
    """theta_i <- sum_j A_ij theta_j (parameters and BN statistics alike)."""
    weights = consensus_weights(row, self_id, set(received))
    states: dict[int, State] = dict(received)
    states[self_id] = own
    return weighted_sum(states, weights)


def fedavg(states: Mapping[int, State], samples: Mapping[int, int]) -> dict[str, np.ndarray]:
    """FedAvg (McMahan et al., 2017): average weighted by each silo's sample count."""
    total = sum(int(samples[j]) for j in states)
    if total <= 0:
        raise ValueError("FedAvg needs a positive total sample count")
    return weighted_sum(states, {j: int(samples[j]) / total for j in states})


def average(states: Mapping[int, State]) -> dict[str, np.ndarray]:
    """Plain mean: the DFL 'global model' is the average of every silo's backbone."""
    n = len(states)
    return weighted_sum(states, {j: 1.0 / n for j in states})


def state_hash(state: State) -> str:
    """sha256 over names, shapes and little-endian bytes, in name order: a weight fingerprint."""
    digest = hashlib.sha256()
    for name in sorted(state):
        value = np.ascontiguousarray(state[name], dtype=np.float32)
        digest.update(name.encode())
        digest.update(str(value.shape).encode())
        digest.update(value.astype("<f4", copy=False))  # the array's own buffer: no copy
    return digest.hexdigest()


# -- robust aggregation ([train] aggregator) ---------------------------------------------------
AGGREGATORS = ("mean", "median", "trimmed_mean", "clip")
"""mean: the weighted average (consensus mixing, FedAvg). The others bound what one
key-holding insider can do: median and trimmed_mean are coordinate-wise over the inputs
(unweighted; with two inputs, as on a ring, they are the mean: use clip there); clip is
centered clipping (Karimireddy, He and Jaggi, ICML 2021): each input is pulled to within a
radius of the center (the silo's own weights in DFL, the current global model in SFL)
before the weighted average. The radius is ``clip_radius`` (L2 over all tensors) or, when
that is 0, ``clip_factor`` x the median distance of the inputs from the center."""


@dataclass(frozen=True)
class Robustness:
    rule: str = "mean"
    trim_fraction: float = 0.2
    clip_factor: float = 2.0
    clip_radius: float = 0.0

    def __post_init__(self) -> None:
        if self.rule not in AGGREGATORS:
            raise ValueError(f"[train] aggregator: {self.rule!r} is not one of {list(AGGREGATORS)}")


def robustness_of(config: RunConfig) -> Robustness:
    """The run's aggregation rule and its bounds ([train] aggregator, trim_fraction, clip_*)."""
    train = config.train
    return Robustness(train.aggregator, train.trim_fraction, train.clip_factor, train.clip_radius)


def _distance(a: State, b: State) -> float:
    return float(np.sqrt(sum(float(np.sum((np.asarray(a[n], np.float64) - np.asarray(b[n], np.float64)) ** 2))
                             for n in a)))


def _median(stack: np.ndarray) -> np.ndarray:
    """np.median over axis 0, bit for bit, from one sort: 3x faster than its partition along the
    strided axis (64 -> 22 ms for 11 x 300k). Non-finite inputs (never past the inbox) take
    np.median itself, which propagates NaN."""
    if not np.isfinite(stack).all():
        return np.median(stack, axis=0).astype(np.float32)
    ordered = np.sort(stack, axis=0)
    half = len(stack) // 2
    middle = ordered[half] if len(stack) % 2 else np.mean(ordered[half - 1:half + 1], axis=0)
    return middle.astype(np.float32)


def coordinatewise(states: Mapping[int, State], rule: str, trim_fraction: float = 0.2) -> dict[str, np.ndarray]:
    """Coordinate-wise median or trimmed mean over the states (ascending id order; float32 out)."""
    ids = sorted(states)
    out: dict[str, np.ndarray] = {}
    for name in states[ids[0]]:
        stack = np.stack([np.asarray(states[j][name], dtype=np.float32) for j in ids])
        if rule == "median":
            out[name] = _median(stack)
        else:
            cut = int(np.floor(trim_fraction * len(ids)))
            kept = np.sort(stack, axis=0)[cut:len(ids) - cut] if cut else stack
            out[name] = kept.mean(axis=0, dtype=np.float64).astype(np.float32)
    return out


def clipped(states: Mapping[int, State], center: State, robustness: Robustness) -> dict[int, dict[str, np.ndarray]]:
    """Each state pulled to within the clipping radius of ``center`` (the center itself as is)."""
    distances = {j: _distance(s, center) for j, s in states.items()}
    radius = robustness.clip_radius or robustness.clip_factor * float(np.median(list(distances.values())))
    out = {}
    for j, state in states.items():
        scale = 1.0 if distances[j] <= radius or distances[j] == 0.0 else radius / distances[j]
        out[j] = {n: (np.asarray(center[n], np.float32) + np.float32(scale) *
                      (np.asarray(state[n], np.float32) - np.asarray(center[n], np.float32))) for n in state}
    return out


def robust_mix(self_id: int, row: np.ndarray, own: State, received: Mapping[int, State],
               robustness: Robustness) -> dict[str, np.ndarray]:
    """DFL mixing under the run's aggregator (``mean``: exactly :func:`mix`)."""
    if robustness.rule == "mean":
        return mix(self_id, row, own, received)
    states: dict[int, State] = dict(received)
    states[self_id] = own
    if robustness.rule == "clip":
        neighbours = clipped(dict(received), own, robustness) if received else {}
        return mix(self_id, row, own, neighbours)
    return coordinatewise(states, robustness.rule, robustness.trim_fraction)


def robust_fedavg(updates: Mapping[int, State], samples: Mapping[int, int], center: State,
                  robustness: Robustness) -> dict[str, np.ndarray]:
    """SFL aggregation under the run's aggregator (``mean``: exactly :func:`fedavg`)."""
    if robustness.rule == "mean":
        return fedavg(updates, samples)
    if robustness.rule == "clip":
        return fedavg(clipped(updates, center, robustness), samples)
    return coordinatewise(updates, robustness.rule, robustness.trim_fraction)
