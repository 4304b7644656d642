"""Underlays, overlays, consensus matrices, the delay model and simulated cycle times.

Imports nothing of the project's other packages (numpy, networkx, scipy and stdlib only).

    from fedcdl.topologies import load_underlay, build_overlay, DelayModel
    ov = build_overlay("gaia", "ring", delay=DelayModel())
    ov.consensus_matrix(round_k), ov.in_neighbours(i, round_k), ov.cycle_time_ms
"""

from fedcdl.topologies.delay import (DEFAULT_ACCESS_BPS, DEFAULT_COMPUTE_MS, DEFAULT_CORE_BPS, DRONET_BACKBONE_BITS,
                              MARFOQ_DELAY, DelayModel, max_cycle_mean)
from fedcdl.topologies.overlays import (OVERLAYS, Overlay, build_overlay, cycle_time_ms, resolve_overlay_name,
                                 spectral_gap, validate_consensus)
from fedcdl.topologies.underlay import NETWORK_ALIASES, NETWORKS, Underlay, load_underlay, resolve_network_name

__all__ = [
    "DEFAULT_ACCESS_BPS", "DEFAULT_COMPUTE_MS", "DEFAULT_CORE_BPS", "DRONET_BACKBONE_BITS", "MARFOQ_DELAY",
    "NETWORKS", "NETWORK_ALIASES", "OVERLAYS", "DelayModel", "Overlay", "Underlay", "build_overlay",
    "cycle_time_ms", "load_underlay", "max_cycle_mean", "resolve_network_name", "resolve_overlay_name",
    "spectral_gap", "validate_consensus",
]
