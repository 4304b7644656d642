"""The statistics every report prints: mean and sample std, paired differences, verdicts.

One spread convention everywhere: the sample standard deviation (n - 1), over seeds and over
silos alike; a single value has spread 0.

A comparison row is paired with its named baseline row seed by seed (same seed, same data,
same initial model): d_s = metric(row, s) - metric(baseline, s) over the seeds both have, its
mean and the 95 % Student-t interval mean +- t(0.975, n - 1) sd(d) / sqrt(n). Lower is better
(RMSE, MAE). Against an equivalence margin m (the experiment file states it):

- equivalent: the whole interval lies inside [-m, +m];
- better: otherwise, the whole interval lies below 0;
- worse: otherwise, the whole interval lies above 0;
- inconclusive: anything else (the interval crosses 0 and leaves the margin), or one paired
  seed only.

No paired seed at all (the baseline lacks the metric: a CDL sub-network against DroNet) is no
comparison, and gets no verdict ("").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CONFIDENCE = 0.95
VERDICTS = ("better", "equivalent", "worse", "inconclusive")


def finite(values) -> list[float]:
    return [float(v) for v in values if v is not None and isinstance(v, (int, float)) and math.isfinite(float(v))]


def mean_sd(values) -> tuple[float | None, float | None]:
    """Mean and sample std (n - 1) of the finite values; one value has spread 0; none: (None, None)."""
    clean = finite(values)
    if not clean:
        return None, None
    return float(np.mean(clean)), float(np.std(clean, ddof=1)) if len(clean) > 1 else 0.0


@dataclass(frozen=True)
class Paired:
    """Row minus baseline over the seeds both have: mean, sample std, n, the 95 % t-interval, verdict."""

    mean: float | None
    sd: float | None
    n: int
    low: float | None
    high: float | None
    verdict: str

    def as_dict(self) -> dict:
        return {"diff_mean": self.mean, "diff_sd": self.sd, "diff_n": self.n, "diff_low": self.low,
                "diff_high": self.high, "verdict": self.verdict}


def t_quantile(df: int, confidence: float = CONFIDENCE) -> float:
    from scipy.stats import t

    return float(t.ppf(0.5 + confidence / 2.0, df))


def verdict(low: float | None, high: float | None, margin: float) -> str:
    """The verdict of an interval of (row - baseline), lower better, against margin m (module doc)."""
    if low is None or high is None:
        return "inconclusive"
    if -margin <= low and high <= margin:
        return "equivalent"
    if high < 0:
        return "better"
    if low > 0:
        return "worse"
    return "inconclusive"


def paired(row: dict[int, float | None], baseline: dict[int, float | None], margin: float) -> Paired:
    """Seed -> metric of a row and of its baseline, paired on the seeds where both are finite."""
    seeds = sorted(s for s in row if s in baseline and finite([row[s]]) and finite([baseline[s]]))
    diffs = [float(row[s]) - float(baseline[s]) for s in seeds]
    n = len(diffs)
    if n == 0:
        return Paired(None, None, 0, None, None, "")
    mean, sd = mean_sd(diffs)
    if n < 2:
        return Paired(mean, sd, n, None, None, "inconclusive")
    half = t_quantile(n - 1) * sd / math.sqrt(n)
    low, high = mean - half, mean + half
    return Paired(mean, sd, n, low, high, verdict(low, high, margin))
