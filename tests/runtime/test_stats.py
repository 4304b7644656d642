"""The report's statistics: sample std, the paired t-interval and the verdict rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as scipy_stats

from fedcdl.runtime.stats import mean_sd, paired, verdict


def test_one_spread_convention_sample_std():
    assert mean_sd([1.0, 2.0, 4.0]) == (pytest.approx(7 / 3), pytest.approx(np.std([1, 2, 4], ddof=1)))
    assert mean_sd([0.3]) == (0.3, 0.0)
    assert mean_sd([None, float("nan")]) == (None, None)


def test_the_paired_interval_is_students_t_over_the_seeds_both_rows_have():
    row = {0: 0.20, 1: 0.22, 2: 0.19, 3: 0.25, 7: 0.5}
    base = {0: 0.21, 1: 0.24, 2: 0.20, 3: 0.26, 5: 0.1}
    result = paired(row, base, margin=0.005)
    diffs = np.array([-0.01, -0.02, -0.01, -0.01])
    half = scipy_stats.t.ppf(0.975, 3) * diffs.std(ddof=1) / math.sqrt(4)
    assert result.n == 4 and result.mean == pytest.approx(diffs.mean())
    assert (result.low, result.high) == (pytest.approx(diffs.mean() - half), pytest.approx(diffs.mean() + half))
    assert result.verdict == "better"  # the interval lies below 0 and leaves the margin


@pytest.mark.parametrize("low,high,expected", [
    (-0.004, 0.003, "equivalent"), (-0.03, -0.001, "better"), (0.001, 0.02, "worse"),
    (-0.02, 0.01, "inconclusive"), (-0.003, -0.001, "equivalent"), (None, None, "inconclusive")])
def test_verdicts_against_the_margin(low, high, expected):
    assert verdict(low, high, 0.005) == expected


def test_one_paired_seed_is_inconclusive():
    result = paired({0: 0.1}, {0: 0.3}, 0.005)
    assert result.n == 1 and result.mean == pytest.approx(-0.2) and result.verdict == "inconclusive"
    nothing = paired({0: 0.1}, {1: 0.3}, 0.005)
    assert nothing.n == 0 and nothing.verdict == ""  # no pair, no comparison
