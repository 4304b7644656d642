"""The delay model of Marfoq et al. (NeurIPS 2020) and the cycle time of an overlay.

Delay of overlay edge (i, j), in ms (their eq. 3):
    d_ij = T_c + latency_ij + max(outdeg_i * M / C_up, indeg_j * M / C_down, M / bandwidth_ij)
The cycle time of a synchronous overlay is the maximum cycle mean of its delay digraph, found
with Karp's algorithm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DRONET_PARAMETERS = 314_657
"""Trainable parameters of the ResNet-8 "DroNet" backbone (docs/DESIGN.md, Models)."""

DRONET_BN_BUFFER_FLOATS = 2 * (32 + 32 + 32 + 64 + 64 + 128)
"""BN running mean + running variance of the trunk's six BN layers (32, 32, 32, 64, 64, 128
channels) = 704 floats; `num_batches_tracked` does not travel."""

DRONET_BACKBONE_BITS = 32 * (DRONET_PARAMETERS + DRONET_BN_BUFFER_FLOATS)
"""Default model size M: one float32 backbone with its BN buffers, 32 x 315,361 = 10,091,552 bits."""

DEFAULT_COMPUTE_MS = 300.0
"""Default local computation time T_c per round: one Adam step of ResNet-8 on a batch of 32
200x200 images on one CPU core, measured at about 0.3 s on the project's build machine. Runs
record their own measured value; this is only the default for `fedcdl topology`."""

DEFAULT_ACCESS_BPS = 1e10
"""Default silo access-link capacity (upload and download), bit/s (Marfoq et al.'s setting)."""

DEFAULT_CORE_BPS = 1e9
"""Default core-link capacity, bit/s, shared by the hops of a path (Marfoq et al.'s setting)."""

MARFOQ_INATURALIST_BITS = 44_961_717
"""Model size of Marfoq et al.'s iNaturalist ResNet, the setting of docs/DESIGN.md's test vectors."""

MARFOQ_INATURALIST_COMPUTE_MS = 25.4
"""Computation time of Marfoq et al.'s iNaturalist model, the setting of docs/DESIGN.md's test vectors."""


def _positive_finite(name: str, value: float) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"DelayModel.{name}: {value!r} is not a number") from err
    if not (math.isfinite(number) and number > 0):
        raise ValueError(f"DelayModel.{name}: must be a positive finite number, got {value!r}")
    return number


@dataclass(frozen=True)
class DelayModel:
    """What one round costs: model size, local computation, access and core capacities.

    `model_bits` M travels on every overlay edge; `compute_ms` T_c is the local step time;
    `access_bps` is each silo's upload and download capacity; `core_bps` the capacity of a core
    path, shared by its hops. Validated at construction.
    """

    model_bits: float = DRONET_BACKBONE_BITS
    compute_ms: float = DEFAULT_COMPUTE_MS
    access_bps: float = DEFAULT_ACCESS_BPS
    core_bps: float = DEFAULT_CORE_BPS

    def __post_init__(self) -> None:
        for name in ("model_bits", "compute_ms", "access_bps", "core_bps"):
            object.__setattr__(self, name, _positive_finite(name, getattr(self, name)))

    @property
    def upload_ms(self) -> float:
        """t_up = M / C_up, ms: one model through one silo's access uplink."""
        return self.model_bits / self.access_bps * 1e3

    @property
    def download_ms(self) -> float:
        """t_dn = M / C_down, ms."""
        return self.model_bits / self.access_bps * 1e3

    def transfer_ms(self, bandwidth_bps: np.ndarray) -> np.ndarray:
        """M / bandwidth_ij, ms, elementwise."""
        return self.model_bits / np.asarray(bandwidth_bps, dtype=np.float64) * 1e3

    def to_json(self) -> dict:
        return {"model_bits": self.model_bits, "compute_ms": self.compute_ms,
                "access_bps": self.access_bps, "core_bps": self.core_bps}


MARFOQ_DELAY = DelayModel(model_bits=MARFOQ_INATURALIST_BITS, compute_ms=MARFOQ_INATURALIST_COMPUTE_MS,
                          access_bps=1e10, core_bps=1e9)
"""Marfoq et al.'s published setting (docs/DESIGN.md's test vectors)."""


def edge_delays_ms(edges: np.ndarray, latency_ms: np.ndarray, transfer_ms: np.ndarray,
                   delay: DelayModel, num_silos: int) -> np.ndarray:
    """d_ij for each directed edge (i, j) of `edges` (shape (E, 2)); `latency_ms` and
    `transfer_ms` (= M / bandwidth) are per edge, aligned with `edges`. Degrees are the overlay's."""
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if len(edges) == 0:
        return np.zeros(0)
    out_degree = np.bincount(edges[:, 0], minlength=num_silos)
    in_degree = np.bincount(edges[:, 1], minlength=num_silos)
    access = np.maximum(out_degree[edges[:, 0]] * delay.upload_ms, in_degree[edges[:, 1]] * delay.download_ms)
    return delay.compute_ms + np.asarray(latency_ms) + np.maximum(access, np.asarray(transfer_ms))


def max_cycle_mean(weights: np.ndarray) -> float:
    """Karp's maximum cycle mean of a digraph given as an (n, n) weight matrix, -inf where there is
    no edge. Returns -inf for an acyclic graph.

    D_k(v) is the heaviest k-edge walk ending at v from a virtual source joined to every node;
    lambda* = max_v min_{k<n} (D_n(v) - D_k(v)) / (n - k) (Karp 1978). O(n^3), vectorised.
    """
    weights = np.asarray(weights, dtype=np.float64)
    n = weights.shape[0]
    if weights.shape != (n, n) or n == 0:
        raise ValueError(f"max_cycle_mean: needs a square non-empty matrix, got shape {weights.shape}")
    walks = np.full((n + 1, n), -np.inf)
    walks[0] = 0.0
    for k in range(1, n + 1):
        walks[k] = np.max(walks[k - 1][:, None] + weights, axis=0)
    final = walks[n]
    steps = (n - np.arange(n))[:, None]
    with np.errstate(invalid="ignore"):
        ratios = (final[None, :] - walks[:n]) / steps
    ratios[~np.isfinite(walks[:n])] = np.inf  # D_k(v) = -inf: no constraint from this k
    per_node = np.min(ratios, axis=0)
    per_node[~np.isfinite(final)] = -np.inf  # no n-edge walk ends at v
    return float(np.max(per_node))


def cycle_time_of_edges(edges: np.ndarray, delays_ms: np.ndarray, num_silos: int) -> float:
    """Maximum cycle mean (ms) of the digraph with the given directed edges and delays."""
    weights = np.full((num_silos, num_silos), -np.inf)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    weights[edges[:, 0], edges[:, 1]] = delays_ms
    return max_cycle_mean(weights)
