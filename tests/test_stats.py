"""Bootstrap intervals: coverage of a known proportion, paired differences, edge cases."""

import numpy as np
import pytest

from mvpose_jax import stats


def test_ratio_interval_covers_the_truth_at_about_the_level():
    rng = np.random.default_rng(0)
    covered = 0
    for trial in range(60):
        counts = rng.integers(1, 5, 150)
        hits = rng.binomial(counts, 0.7)
        est, lo, hi = stats.bootstrap_ratio(hits, counts, n_boot=400, seed=trial)
        assert lo <= est <= hi
        covered += lo <= 0.7 <= hi
    # 95 % nominal; with 60 trials anything below ~85 % would mean a broken interval
    assert covered >= 51


def test_paired_difference_sees_a_small_shift_that_overlapping_intervals_hide():
    rng = np.random.default_rng(1)
    counts = np.full(300, 10)
    base = rng.binomial(counts, 0.6)
    better = np.minimum(counts, base + rng.binomial(1, 0.3, 300))
    d, lo, hi = stats.bootstrap_ratio_difference(better, counts, base, counts, n_boot=1000)
    assert lo > 0 and d == pytest.approx((better.sum() - base.sum()) / counts.sum())


def test_edge_cases():
    assert all(np.isnan(stats.bootstrap_ratio(np.zeros(3), np.zeros(3))))
    assert all(np.isnan(stats.bootstrap_mean([np.nan])))
    est, lo, hi = stats.bootstrap_mean([2.0, 2.0, 2.0])
    assert est == lo == hi == 2.0
    with pytest.raises(ValueError, match="differ"):
        stats.bootstrap_ratio(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="same units"):
        stats.bootstrap_ratio_difference(np.zeros(3), np.ones(3), np.zeros(4), np.ones(4))
    assert stats.format_ci(0.5, 0.4, 0.6) == "50.0 [40.0, 60.0]"
    assert stats.format_ci(float("nan"), 0, 0) == "n/a"
