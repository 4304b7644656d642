"""The data a run starts from when it names none: the built-in synthetic sets, built once.

Generated sets live in the cache folder (``$FEDCDL_CACHE``, default ``~/.cache/fedcdl``),
named by every parameter that shapes them, so `fedcdl run`, `fedcdl demo`, `fedcdl prepare`
and `fedcdl table` share one copy of each and never mistake one set for another.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

DATA_SEED = 0  # the synthetic set is the same for every run seed; seeds vary initialisation and sampling


def default_cache_dir() -> Path:
    return Path(os.environ.get("FEDCDL_CACHE", Path.home() / ".cache" / "fedcdl"))


def topology_slug(topology: str) -> str:
    """A topology's name as a run id, path and compose project may carry it: ``gaia``,
    ``random-200-7`` for ``random:200:7``, ``campus`` for ``/srv/nets/Campus.gml``."""
    return re.sub(r"[^a-z0-9_-]+", "-", Path(topology).stem.lower()).strip("-") or "topology"


def topology_silos(topology: str) -> int:
    from fedcdl.topologies import load_underlay

    return load_underlay(topology).num_silos


def synthetic_name(preset: str, silos: int, image_size: int, heterogeneity: float, seed: int = DATA_SEED,
                   **overrides: Any) -> str:
    """Every parameter the set depends on, the generator version included (so a cache from an
    older generator is never reused)."""
    from fedcdl.learn.data.synth import GENERATOR_VERSION

    extra = "".join(f"-{key}{overrides[key]}" for key in sorted(overrides))
    return (f"synthetic-{preset}-{silos}silos-{image_size}px-h{heterogeneity:g}{extra}"
            f"-g{GENERATOR_VERSION}-seed{seed}")


def synthetic_dataset(preset: str, silos: int, image_size: int | None = None, heterogeneity: float | None = None,
                      seed: int = DATA_SEED, cache_dir: Path | None = None, build: bool = True,
                      announce: Callable[[str], None] | None = None, **overrides: Any) -> Path:
    """The built-in synthetic driving set of ``preset`` for ``silos`` silos at heterogeneity H
    (None: the generator's default; 0 is the IID deal), generated into the cache on first use
    (``build=False``: only its path). ``overrides``: per_silo, test_size, ..."""
    from fedcdl.learn.data import SYNTH_PRESETS, synthesize
    from fedcdl.learn.data.synth import HETEROGENEITY_DEFAULT

    if preset not in SYNTH_PRESETS:
        raise ValueError(f"unknown synthetic preset {preset!r}; known: {', '.join(SYNTH_PRESETS)}")
    kwargs = dict(SYNTH_PRESETS[preset])
    image_size = kwargs["image_size"] if image_size is None else image_size
    heterogeneity = HETEROGENEITY_DEFAULT if heterogeneity is None else float(heterogeneity)
    kwargs.update(overrides, silos=silos, image_size=image_size, seed=seed, heterogeneity=heterogeneity)
    kwargs.pop("iid", None)
    path = (cache_dir or default_cache_dir()) / synthetic_name(preset, silos, image_size, heterogeneity, seed,
                                                               **overrides)
    if build and not (path / "manifest.json").exists():
        if announce is not None:
            announce(f"generating the built-in synthetic driving set -> {path}")
        synthesize(path, preset=preset, **kwargs)
    return path
