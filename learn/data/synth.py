"""Build a synthetic driving cache from the scene generator, with a heterogeneity dial H.

The fleet (scenes.make_profiles) has one vehicle per silo, every axis of scenes.AXES at
its strongest, and every vehicle records its own frames: vehicle v renders n_v train
frames, n_v from a Zipf law over the fleet (the total stays silos x per_silo). H then
deals those frames to the silos:

- silo i keeps the first floor(H n_i) frames of its own vehicle; every other frame goes
  to a fleet pool, which is shuffled and dealt out so that silo i ends with
  c_i = H n_i + (1 - H) per_silo frames (largest-remainder rounding; the sum is exact);
- so H = 0 deals every frame IID over the silos in equal shares (`iid=True` is H = 0,
  byte for byte), H = 1 gives every silo its own vehicle's frames alone, and in between
  each silo's data is a mixture: floor(H n_i) frames of its own vehicle, the rest a fair
  sample of the fleet; every axis's per-silo shift (mean calibration offset, share of
  night frames, of mirrored frames, ...) moves from 0 to its strongest with H;
- the frames themselves do not depend on H: every H deals the very same multiset of
  train frames, so comparing H values compares partitions, not data sets.

Validation frames: every silo gets round(val_fraction * per_silo) (not skewed by
quantity, so that the per-silo scores are equally precise), dealt the same way.

Test frames: `test_size`, spread evenly over the vehicles (a fair mix of the fleet's
mounts, traffic sides, conditions and road classes), the same for every H; their labels
are the true steering (a calibration error is a per-vehicle bias, not the truth), their
images each vehicle's own camera and world.

Own test frames: every silo also gets `own_test_per_silo` frames (default test_size // silos)
of its own distribution, dealt like its validation frames (at H = 1 its own vehicle's, below
that the same mixture as its train frames) and labelled with the true steering like the
shared test set. They are never trained or tuned on: the per-silo view scores each silo's
own final model on them.

Every frame comes from a seeded stream keyed by (seed, split, vehicle), so the same seed
gives byte-identical arrays, and a vehicle's frames do not depend on how many
validation or test frames are asked for, nor on H.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable

import numpy as np

from fedcdl.learn.data.cache import CacheBuilder, DataError
from fedcdl.learn.data.scenes import AXES, FACTORS, SceneRenderer, make_profiles, render_frames
from fedcdl.runtime.storage import atomic_directory

GENERATOR_VERSION = 3  # 3: each silo's own test frames (train, val and shared test frames unchanged)
BATCH_FRAMES = 16  # frames rendered per vectorised batch (fits the working set in L2)

HETEROGENEITY_DEFAULT = 0.7
"""The H of `fedcdl data synth` and of the tables' non-IID rows when none is given: where the
generator before the dial (version 1) sits on it. Its one non-IID score, steering W1 +
brightness W1 (inspect.non_iid_score), was 0.194 (0.059 + 0.135) on the small preset at
64 px; this generator scores 0.137 at H = 0.5, 0.161 at 0.6, 0.188 (0.059 + 0.129) at 0.7,
0.221 at 0.8 and 0.304 at 1. Version 1 had no calibration, mount, traffic or quantity
axes: at 0.7 those come on top."""

SYNTH_PRESETS: dict[str, dict] = {
    # unit tests: small images, few frames (renders in about a second)
    "tiny": dict(silos=4, per_silo=96, image_size=64, test_size=128, val_fraction=0.25),
    # demo and README: 11 silos (gaia), a few hundred frames each
    "small": dict(silos=11, per_silo=300, image_size=200, test_size=1100, val_fraction=0.2),
    # paper-like: Table I of Do et al. averages about 3,500 frames per silo on gaia
    "gaia": dict(silos=11, per_silo=3500, image_size=200, test_size=5500, val_fraction=0.1),
}

_TRAIN, _VAL, _TEST, _DEAL, _OWN_TEST = 10, 11, 12, 13, 14  # stream keys


def largest_remainder(amounts: np.ndarray, total: int) -> np.ndarray:
    """Integers summing to `total`, each the floor or ceiling of amounts * total / sum(amounts)."""
    amounts = np.asarray(amounts, np.float64)
    exact = amounts * (total / amounts.sum())
    counts = np.floor(exact).astype(np.int64)
    short = total - int(counts.sum())
    if short:
        counts[np.argsort(-(exact - counts), kind="stable")[:short]] += 1
    return counts


def vehicle_frame_counts(shares: list[float] | np.ndarray, total: int) -> np.ndarray:
    """Train frames each vehicle records: its share of `total`, at least one frame each."""
    shares = np.asarray(shares, np.float64)
    if total < len(shares):
        raise DataError(f"synthesize: {total} train frames cannot give each of {len(shares)} vehicles one")
    counts = 1 + largest_remainder(shares, total - len(shares)) if len(shares) else np.zeros(0, np.int64)
    return counts


def silo_frame_counts(vehicle_counts: np.ndarray, heterogeneity: float) -> np.ndarray:
    """c_i = H n_i + (1 - H) mean(n), rounded so that the total is unchanged."""
    n = np.asarray(vehicle_counts, np.float64)
    mix = heterogeneity * n + (1.0 - heterogeneity) * n.mean()
    return largest_remainder(mix, int(n.sum()))


def deal(vehicle_counts: np.ndarray, silo_counts: np.ndarray, heterogeneity: float,
         rng: np.random.Generator) -> np.ndarray:
    """Destination row of every frame (frames ordered by vehicle, then by stream position).

    Silo i keeps min(floor(H n_i), c_i) of its own vehicle's frames; the rest form a pool,
    shuffled and dealt in silo order to top every silo up to c_i. Each silo's rows are then
    shuffled, so its first frames are a fair sample of it (the per-silo scores read those).
    """
    vehicle_counts = np.asarray(vehicle_counts, np.int64)
    silo_counts = np.asarray(silo_counts, np.int64)
    kept = np.minimum(np.floor(heterogeneity * vehicle_counts).astype(np.int64), silo_counts)
    first = np.concatenate([[0], np.cumsum(vehicle_counts)[:-1]]).astype(np.int64)
    silo_of = np.empty(int(vehicle_counts.sum()), np.int64)
    pool = []
    for vehicle, (start, n, keep) in enumerate(zip(first, vehicle_counts, kept)):
        silo_of[start:start + keep] = vehicle
        pool.append(np.arange(start + keep, start + n))
    pool = rng.permutation(np.concatenate(pool)) if pool else np.zeros(0, np.int64)
    need = silo_counts - kept
    silo_of[pool] = np.repeat(np.arange(len(silo_counts)), need)
    row = np.empty_like(silo_of)
    offsets = np.concatenate([[0], np.cumsum(silo_counts)[:-1]]).astype(np.int64)
    for silo in range(len(silo_counts)):
        members = np.nonzero(silo_of == silo)[0]
        row[members] = offsets[silo] + rng.permutation(len(members))
    return row


def resolve_heterogeneity(heterogeneity: float | None, iid: bool) -> float:
    """H from the two ways of asking: `iid=True` is H = 0; neither given is the default."""
    if heterogeneity is None:
        return 0.0 if iid else HETEROGENEITY_DEFAULT
    heterogeneity = float(heterogeneity)
    if not (math.isfinite(heterogeneity) and 0.0 <= heterogeneity <= 1.0):
        raise DataError(f"synthesize: heterogeneity must be in [0, 1], got {heterogeneity}")
    if iid and heterogeneity != 0.0:
        raise DataError(f"synthesize: iid=True means heterogeneity 0, got heterogeneity={heterogeneity}")
    return heterogeneity


def synthesize(out_dir: str | os.PathLike, silos: int = 11, per_silo: int = 3500, seed: int = 0,
               iid: bool = False, image_size: int = 200, test_size: int = 5500, val_fraction: float = 0.1,
               *, heterogeneity: float | None = None, axes: tuple[str, ...] | list[str] = AXES,
               preset: str | None = None, overwrite: bool = False, own_test_per_silo: int | None = None,
               progress: Callable[[int, int], None] | None = None) -> Path:
    """Render a cache of `silos` silos, silos x per_silo train frames in all, at heterogeneity
    H (None: HETEROGENEITY_DEFAULT; iid=True: 0) with the scenes.AXES in `axes` on; returns
    its path. See the module docstring for the deal; the folder appears only when complete
    (atomic_directory). The manifest records H, the axes, every vehicle's profile (its axis
    parameters included) and, per silo, how many of its frames each vehicle recorded.
    """
    if silos < 1 or per_silo < 1 or test_size < 0 or image_size < 16:
        raise DataError(f"synthesize: need silos >= 1, per_silo >= 1, test_size >= 0, image_size >= 16 "
                        f"(got {silos}, {per_silo}, {test_size}, {image_size})")
    if not 0.0 <= val_fraction < 1.0:
        raise DataError(f"synthesize: val_fraction must be in [0, 1), got {val_fraction}")
    h = resolve_heterogeneity(heterogeneity, iid)
    unknown = sorted(set(axes) - set(AXES))
    if unknown:
        raise DataError(f"synthesize: unknown heterogeneity axes {unknown}; known: {', '.join(AXES)}")
    axes = tuple(axis for axis in AXES if axis in axes)
    n_val = int(round(val_fraction * per_silo))
    n_own = test_size // silos if own_test_per_silo is None else int(own_test_per_silo)
    if n_own < 0:
        raise DataError(f"synthesize: own_test_per_silo must be >= 0, got {own_test_per_silo}")
    profiles = make_profiles(silos, seed, axes)
    vehicle_train = vehicle_frame_counts([p.frame_share for p in profiles], silos * per_silo)
    silo_train = silo_frame_counts(vehicle_train, h)
    vehicle_val = np.full(silos, n_val, np.int64)
    deal_rng = np.random.default_rng([seed, _DEAL])
    train_row = deal(vehicle_train, silo_train, h, deal_rng)
    val_row = deal(vehicle_val, vehicle_val, h, deal_rng)
    vehicle_own = np.full(silos, n_own, np.int64)
    own_row = deal(vehicle_own, vehicle_own, h, deal_rng)  # after train and val: their deal is unchanged
    test_vehicle = np.arange(test_size) % silos
    total_frames = int(vehicle_train.sum() + vehicle_val.sum() + vehicle_own.sum()) + test_size
    done = 0
    out_dir = Path(out_dir)
    with atomic_directory(out_dir, overwrite=overwrite) as tmp:
        builder = CacheBuilder(tmp, image_size, silos)
        arrays = {"train": builder.allocate("train", silo_train.tolist()),
                  "val": builder.allocate("val", vehicle_val.tolist()),
                  "test": builder.allocate("test", test_size),
                  "own_test": builder.allocate("own_test", vehicle_own.tolist())}
        factors = builder.allocate_factors(FACTORS)
        firsts = {split: np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
                  for split, counts in (("train", vehicle_train), ("val", vehicle_val), ("own_test", vehicle_own))}

        for profile in profiles:
            renderer = SceneRenderer(profile, seed, image_size)
            vehicle = profile.silo
            test_rows = np.nonzero(test_vehicle == vehicle)[0]
            plan = (("train", _TRAIN, train_row[firsts["train"][vehicle]:][:vehicle_train[vehicle]]),
                    ("val", _VAL, val_row[firsts["val"][vehicle]:][:n_val]),
                    ("test", _TEST, test_rows),
                    ("own_test", _OWN_TEST, own_row[firsts["own_test"][vehicle]:][:n_own]))
            for split, key, where in plan:
                images_out, labels_out = arrays[split]
                factors_out = factors[split]
                rng = np.random.default_rng([seed, key, vehicle])
                for start in range(0, len(where), BATCH_FRAMES):
                    images, labels, facts = render_frames(profile, renderer, rng,
                                                          min(BATCH_FRAMES, len(where) - start))
                    if split in ("test", "own_test"):
                        labels = facts[:, FACTORS.index("steering_true")]
                    target = where[start:start + len(labels)]
                    order = np.argsort(target)  # ascending writes into the memmap
                    images_out[target[order]] = images[order]
                    labels_out[target[order]] = labels[order]
                    factors_out[target[order]] = facts[order]
                    done += len(labels)
                    if progress:
                        progress(done, total_frames)

        sources = {}
        for split, row, counts in (("train", train_row, silo_train), ("val", val_row, vehicle_val),
                                   ("own_test", own_row, vehicle_own)):
            bounds = np.concatenate([[0], np.cumsum(counts)])
            silo_of_row = np.searchsorted(bounds, row, side="right") - 1
            vehicle_of_frame = np.repeat(np.arange(silos), {"train": vehicle_train, "val": vehicle_val,
                                                            "own_test": vehicle_own}[split])
            matrix = np.zeros((silos, silos), np.int64)
            np.add.at(matrix, (silo_of_row, vehicle_of_frame), 1)
            sources[split] = matrix.tolist()
        builder.finish(dict(
            source="synthetic",
            seed=int(seed),
            iid=h == 0.0,
            heterogeneity=h,
            parameters=dict(silos=silos, per_silo=per_silo, image_size=image_size, test_size=test_size,
                            val_fraction=val_fraction, own_test_per_silo=n_own, preset=preset,
                            heterogeneity=h, axes=list(axes),
                            generator_version=GENERATOR_VERSION),
            profiles=[profile.to_dict() for profile in profiles],
            vehicle_frames=vehicle_train.tolist(),
            silo_sources=sources,  # [split][silo][vehicle]: frames of silo from vehicle
        ))
    return out_dir


def synthesize_preset(out_dir: str | os.PathLike, preset: str, **overrides) -> Path:
    """synthesize() with a named SYNTH_PRESETS entry; keyword overrides win."""
    if preset not in SYNTH_PRESETS:
        raise DataError(f"unknown preset {preset!r}; known: {', '.join(SYNTH_PRESETS)}")
    kwargs = dict(SYNTH_PRESETS[preset])
    kwargs.update({key: value for key, value in overrides.items() if value is not None})
    return synthesize(out_dir, preset=preset, **kwargs)
