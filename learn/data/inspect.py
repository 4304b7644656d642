"""Per-silo statistics, non-IID scores (one per heterogeneity axis) and `fedcdl data inspect`'s pictures.

Every score is a mean over pairs of silos of a distance between their train frames, 0 for
identical distributions, on a [0, 1] scale:

- per axis of scenes.AXES, from the per-frame factors a synthetic cache stores:
  calibration = 1-Wasserstein (W1) of (label - true steering) / 2; mount = W1 of the
  steering the camera mount fakes / 2; traffic = W1 of the mirrored-world flag (the gap
  in left-hand shares); conditions = total variation of the light x weather histograms;
  label skew = W1 of true steering / 2 (of the labels for imported data); quantity = the
  Gini coefficient of the train counts (the mean pairwise gap over twice the mean);
- overall: the mean of the axes that could be scored (imported data, with no factors,
  has label skew and quantity only);
- brightness: W1 of per-frame mean brightness, a check on conditions from the pixels;
- the v1 score of earlier releases: steering W1 (labels / 2) + brightness W1.

W1 in one dimension is the mean absolute gap between the two quantile functions. The
same score computed after dealing the very same frames IID (equal shares) across the
silos is the sampling-noise floor; score / floor says how far from IID the partition is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fedcdl.learn.data.cache import Dataset
from fedcdl.learn.data.scenes import brightness
from fedcdl.runtime.storage import atomic_write_bytes

QUANTILES = np.linspace(0.005, 0.995, 100)
MAX_FRAMES_FOR_BRIGHTNESS = 2000


@dataclass(frozen=True)
class SiloStats:
    silo: int
    train: int
    val: int
    steering_mean: float
    steering_std: float
    brightness_mean: float


def _sample_brightness(images: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    if len(images) == 0:
        return np.zeros(0, np.float32)
    if len(images) > MAX_FRAMES_FOR_BRIGHTNESS:
        images = images[np.sort(rng.choice(len(images), MAX_FRAMES_FOR_BRIGHTNESS, replace=False))]
    return brightness(np.asarray(images))


def silo_distributions(dataset: Dataset, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(steering labels, sampled brightness) of each silo's train split."""
    rng = np.random.default_rng(seed)
    out = []
    for silo in range(dataset.num_silos):
        split = dataset.train(silo)
        out.append((np.asarray(split.labels, np.float32), _sample_brightness(split.images, rng)))
    return out


def silo_stats(dataset: Dataset, distributions=None) -> list[SiloStats]:
    distributions = distributions or silo_distributions(dataset)
    stats = []
    for silo, (labels, light) in enumerate(distributions):
        stats.append(SiloStats(silo, len(labels), len(dataset.val(silo)),
                               float(labels.mean()) if len(labels) else float("nan"),
                               float(labels.std()) if len(labels) else float("nan"),
                               float(light.mean()) if len(light) else float("nan")))
    return stats


def wasserstein_1d(a: np.ndarray, b: np.ndarray) -> float:
    """W1 between two samples, from their quantile functions."""
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    return float(np.mean(np.abs(np.quantile(a, QUANTILES) - np.quantile(b, QUANTILES))))


def non_iid_score(distributions: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    """Mean pairwise W1 of steering (/2) and brightness, their sum, and the IID floor."""
    def mean_pairwise(groups: list[tuple[np.ndarray, np.ndarray]]) -> tuple[float, float]:
        steer, light = [], []
        for i in range(len(groups)):
            for j in range(i + 1, len(groups)):
                steer.append(wasserstein_1d(groups[i][0] / 2, groups[j][0] / 2))
                light.append(wasserstein_1d(groups[i][1], groups[j][1]))
        return (float(np.nanmean(steer)) if steer else 0.0, float(np.nanmean(light)) if light else 0.0)

    steering, light = mean_pairwise(distributions)
    # the IID floor: the same frames dealt evenly at random
    rng = np.random.default_rng(0)
    labels = np.concatenate([d[0] for d in distributions])
    lights = np.concatenate([d[1] for d in distributions])
    label_parts = np.array_split(rng.permutation(labels), len(distributions))
    light_parts = np.array_split(rng.permutation(lights), len(distributions))
    floor_steering, floor_light = mean_pairwise(list(zip(label_parts, light_parts)))
    score, floor = steering + light, floor_steering + floor_light
    return dict(steering_w1=steering, brightness_w1=light, score=score,
                iid_floor=floor, ratio=score / floor if floor > 0 else float("inf"))


AXIS_MEASURES = {
    "calibration": "W1 of (label - true steering) / 2",
    "mount": "W1 of the steering the camera mount fakes / 2",
    "traffic": "W1 of the mirrored-world flag",
    "conditions": "total variation of light x weather",
    "label_skew": "W1 of true steering / 2",
    "quantity": "Gini coefficient of train counts",
}


def _pairwise_w1(groups: list[np.ndarray]) -> float:
    quantiles = np.array([np.quantile(g, QUANTILES) for g in groups if len(g)])
    if len(quantiles) < 2:
        return 0.0
    gaps = np.abs(quantiles[:, None, :] - quantiles[None, :, :]).mean(axis=2)
    return float(gaps[np.triu_indices(len(quantiles), 1)].mean())


def _pairwise_tv(groups: list[np.ndarray], categories: int) -> float:
    histograms = np.array([np.bincount(g.astype(np.int64), minlength=categories) / len(g) for g in groups if len(g)])
    if len(histograms) < 2:
        return 0.0
    gaps = 0.5 * np.abs(histograms[:, None, :] - histograms[None, :, :]).sum(axis=2)
    return float(gaps[np.triu_indices(len(histograms), 1)].mean())


def gini(counts: list[int] | np.ndarray) -> float:
    """Gini coefficient: sum over all ordered pairs |n_i - n_j| / (2 K^2 mean); 0 for equal counts."""
    counts = np.asarray(counts, np.float64)
    if len(counts) == 0 or counts.sum() == 0:
        return 0.0
    return float(np.abs(counts[:, None] - counts[None, :]).sum() / (2 * len(counts) ** 2 * counts.mean()))


def _iid_deal(groups: list[np.ndarray], rng: np.random.Generator) -> list[np.ndarray]:
    return np.array_split(rng.permutation(np.concatenate(groups)), len(groups))


def heterogeneity_scores(dataset: Dataset, distributions=None) -> dict[str, dict[str, float]]:
    """{axis: {score, iid_floor, ratio}} for each scenes.AXES axis that can be scored, plus
    "brightness" and "overall" (the mean over the scored axes); see the module docstring."""
    distributions = distributions or silo_distributions(dataset)
    rng = np.random.default_rng(0)
    labels = [d[0] for d in distributions]
    per_silo = [dataset.factors("train", silo) for silo in range(dataset.num_silos)]
    has_factors = per_silo and per_silo[0] is not None
    continuous: dict[str, list[np.ndarray]] = {}
    if has_factors:
        continuous["calibration"] = [(labels[i] - f["steering_true"]) / 2 for i, f in enumerate(per_silo)]
        continuous["mount"] = [f["mount_steering"] / 2 for f in per_silo]
        continuous["traffic"] = [f["mirrored"] for f in per_silo]
        continuous["label_skew"] = [f["steering_true"] / 2 for f in per_silo]
    else:
        continuous["label_skew"] = [label / 2 for label in labels]
    out: dict[str, dict[str, float]] = {}

    def put(axis: str, score: float, floor: float) -> None:
        out[axis] = dict(score=score, iid_floor=floor, ratio=score / floor if floor > 0 else float("inf"))

    from fedcdl.learn.data.scenes import AXES, LIGHTS

    for axis in AXES:
        if axis in continuous:
            put(axis, _pairwise_w1(continuous[axis]), _pairwise_w1(_iid_deal(continuous[axis], rng)))
        elif axis == "conditions" and has_factors:
            cells = [f["light"] * 3 + f["weather"] for f in per_silo]
            put(axis, _pairwise_tv(cells, 3 * len(LIGHTS)), _pairwise_tv(_iid_deal(cells, rng), 3 * len(LIGHTS)))
        elif axis == "quantity":
            put(axis, gini([len(label) for label in labels]), 0.0)
    scored = [out[axis]["score"] for axis in AXES if axis in out]
    lights = [d[1] for d in distributions]
    put("brightness", _pairwise_w1(lights), _pairwise_w1(_iid_deal(lights, rng)))
    out["overall"] = dict(score=float(np.mean(scored)), iid_floor=float(np.mean(
        [out[axis]["iid_floor"] for axis in AXES if axis in out])), ratio=float("nan"))
    floor = out["overall"]["iid_floor"]
    out["overall"]["ratio"] = out["overall"]["score"] / floor if floor > 0 else float("inf")
    return out


def _png(figure) -> bytes:
    from fedcdl.runtime.plots import png_bytes

    return png_bytes(figure)


def write_sample_frames(dataset: Dataset, path: Path, per_silo: int = 6, max_silos: int = 12, seed: int = 0) -> Path:
    """A grid of sample frames: one row per silo (first max_silos), with each frame's steering."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(seed)
    silos = list(range(min(dataset.num_silos, max_silos)))
    figure, axes = plt.subplots(len(silos), per_silo, figsize=(1.45 * per_silo, 1.6 * len(silos) + 0.3),
                                 squeeze=False, layout="constrained")
    for row, silo in enumerate(silos):
        split = dataset.train(silo)
        picks = np.sort(rng.choice(len(split), min(per_silo, len(split)), replace=False)) if len(split) else []
        for col in range(per_silo):
            axis = axes[row][col]
            axis.set_xticks([])
            axis.set_yticks([])
            if col < len(picks):
                axis.imshow(split.images[picks[col], 0], cmap="gray", vmin=0, vmax=255)
                axis.set_title(f"{float(split.labels[picks[col]]):+.2f}", fontsize=7, pad=2)
            if col == 0:
                axis.set_ylabel(f"silo {silo}", fontsize=8)
    figure.suptitle(f"Sample frames per silo (title: steering in [-1, 1]) — {dataset.source}", fontsize=9)
    data = _png(figure)
    plt.close(figure)
    return atomic_write_bytes(path, data)


def write_histograms(dataset: Dataset, path: Path, max_silos: int = 24) -> Path:
    """Per-silo steering histograms on a shared axis, like Fig. 1 of Do et al."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    silos = list(range(min(dataset.num_silos, max_silos)))
    columns = min(4, len(silos))
    rows = (len(silos) + columns - 1) // columns
    figure, axes = plt.subplots(rows, columns, figsize=(3.0 * columns, 1.9 * rows), squeeze=False,
                                sharex=True)
    bins = np.linspace(-1, 1, 41)
    for index, axis in enumerate(axes.ravel()):
        if index >= len(silos):
            axis.axis("off")
            continue
        labels = np.asarray(dataset.train(silos[index]).labels)
        axis.hist(labels, bins=bins, color=f"C{index % 10}", alpha=0.85)
        axis.set_title(f"silo {silos[index]}  (n={len(labels)}, mean {labels.mean() if len(labels) else 0:+.2f})",
                       fontsize=8)
        axis.tick_params(labelsize=7)
    for axis in axes[-1]:
        axis.set_xlabel("steering", fontsize=8)
    figure.suptitle("Steering distribution per silo (train split)", fontsize=10)
    figure.tight_layout()
    data = _png(figure)
    plt.close(figure)
    return atomic_write_bytes(path, data)
