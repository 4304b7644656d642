"""Build a synthetic non-IID (or IID) driving cache from the scene generator.

Every frame comes from a seeded stream keyed by (seed, split, silo), so the same seed
gives byte-identical arrays, and a silo's train frames do not depend on how many
validation or test frames are asked for. The IID variant renders exactly the same
frames and deals them evenly (a seeded permutation) across the silos; the test split
is the same in both variants and interleaves every profile.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import numpy as np

from silo.data.cache import CacheBuilder, DataError
from silo.data.scenes import SceneRenderer, make_profiles, render_frames
from runtime.storage import atomic_directory

GENERATOR_VERSION = 1
BATCH_FRAMES = 16  # frames rendered per vectorised batch (fits the working set in L2)

SYNTH_PRESETS: dict[str, dict] = {
    # unit tests: small images, few frames (renders in about a second)
    "tiny": dict(silos=4, per_silo=96, image_size=64, test_size=128, val_fraction=0.25),
    # demo and README: 11 silos (gaia), a few hundred frames each
    "small": dict(silos=11, per_silo=300, image_size=200, test_size=1100, val_fraction=0.2),
    # paper-like: Table I of Do et al. averages about 3,500 frames per silo on gaia
    "gaia": dict(silos=11, per_silo=3500, image_size=200, test_size=5500, val_fraction=0.1),
}

_TRAIN, _VAL, _TEST, _DEAL = 10, 11, 12, 13  # stream keys


def _render_stream(renderer: SceneRenderer, seed: int, key: int, n: int,
                   sink: Callable[[int, np.ndarray, np.ndarray], None]) -> None:
    rng = np.random.default_rng([seed, key, renderer.profile.silo])
    for start in range(0, n, BATCH_FRAMES):
        images, labels = render_frames(renderer.profile, renderer, rng, min(BATCH_FRAMES, n - start))
        sink(start, images, labels)


def synthesize(out_dir: str | os.PathLike, silos: int = 11, per_silo: int = 3500, seed: int = 0,
               iid: bool = False, image_size: int = 200, test_size: int = 5500, val_fraction: float = 0.1,
               *, preset: str | None = None, overwrite: bool = False,
               progress: Callable[[int, int], None] | None = None) -> Path:
    """Render a cache of `silos` vehicles with `per_silo` train frames each; returns its path.

    Each silo also gets round(val_fraction * per_silo) held-out frames of its own
    profile; `test_size` test frames are spread evenly over all profiles. The folder
    appears only when complete (atomic_directory).
    """
    if silos < 1 or per_silo < 1 or test_size < 0 or image_size < 16:
        raise DataError(f"synthesize: need silos >= 1, per_silo >= 1, test_size >= 0, image_size >= 16 "
                        f"(got {silos}, {per_silo}, {test_size}, {image_size})")
    if not 0.0 <= val_fraction < 1.0:
        raise DataError(f"synthesize: val_fraction must be in [0, 1), got {val_fraction}")
    n_val = int(round(val_fraction * per_silo))
    profiles = make_profiles(silos, seed)
    test_profile = np.arange(test_size) % silos
    total_frames = silos * (per_silo + n_val) + test_size
    done = 0
    out_dir = Path(out_dir)
    with atomic_directory(out_dir, overwrite=overwrite) as tmp:
        builder = CacheBuilder(tmp, image_size, silos)
        train_images, train_labels = builder.allocate("train", [per_silo] * silos)
        val_images, val_labels = builder.allocate("val", [n_val] * silos)
        test_images, test_labels = builder.allocate("test", test_size)
        deal = np.random.default_rng([seed, _DEAL])
        train_slot = deal.permutation(silos * per_silo) if iid else np.arange(silos * per_silo)
        val_slot = deal.permutation(silos * n_val) if iid else np.arange(silos * n_val)

        for profile in profiles:
            renderer = SceneRenderer(profile, seed, image_size)
            silo = profile.silo

            def sink_into(images_out, labels_out, slots, base):
                def sink(start, images, labels):
                    nonlocal done
                    where = slots[base + start: base + start + len(labels)]
                    if iid:
                        order = np.argsort(where)  # ascending writes into the memmap
                        images_out[where[order]] = images[order]
                        labels_out[where[order]] = labels[order]
                    else:
                        images_out[where[0]: where[-1] + 1] = images
                        labels_out[where[0]: where[-1] + 1] = labels
                    done += len(labels)
                    if progress:
                        progress(done, total_frames)
                return sink

            _render_stream(renderer, seed, _TRAIN, per_silo,
                           sink_into(train_images, train_labels, train_slot, silo * per_silo))
            _render_stream(renderer, seed, _VAL, n_val, sink_into(val_images, val_labels, val_slot, silo * n_val))
            positions = np.nonzero(test_profile == silo)[0]

            def test_sink(start, images, labels):
                nonlocal done
                where = positions[start:start + len(labels)]
                test_images[where] = images
                test_labels[where] = labels
                done += len(labels)
                if progress:
                    progress(done, total_frames)

            _render_stream(renderer, seed, _TEST, len(positions), test_sink)

        builder.finish(dict(
            source="synthetic",
            seed=int(seed),
            iid=bool(iid),
            parameters=dict(silos=silos, per_silo=per_silo, image_size=image_size, test_size=test_size,
                            val_fraction=val_fraction, preset=preset, generator_version=GENERATOR_VERSION),
            profiles=[profile.to_dict() for profile in profiles],
        ))
    return out_dir


def synthesize_preset(out_dir: str | os.PathLike, preset: str, **overrides) -> Path:
    """synthesize() with a named SYNTH_PRESETS entry; keyword overrides win."""
    if preset not in SYNTH_PRESETS:
        raise DataError(f"unknown preset {preset!r}; known: {', '.join(SYNTH_PRESETS)}")
    kwargs = dict(SYNTH_PRESETS[preset])
    kwargs.update({key: value for key, value in overrides.items() if value is not None})
    return synthesize(out_dir, preset=preset, **kwargs)
