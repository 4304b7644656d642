"""fedcdl: a multi-process federated simulator for steering prediction over Eclipse Zenoh,
with the Contrastive Divergence Loss of Do et al. (ICRA 2024).

The roles are subpackages: ``fedcdl.proto`` (the wire), ``fedcdl.topologies`` (graphs and
time), ``fedcdl.runtime`` (settings, run directory, records), ``fedcdl.learn`` (models, data,
objectives, aggregation), ``fedcdl.silo`` (one vehicle), ``fedcdl.coordinator`` (server, observer, cycle-time recorder), ``fedcdl.launch`` (starting a
run) and ``fedcdl.cli`` (the console script). In the source tree each sits at the top level
(``proto/``, ``silo/``, ...); installed, all live under this one name.
"""

from __future__ import annotations

try:
    from importlib.metadata import PackageNotFoundError, version as _version

    __version__ = _version("fedcdl")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
