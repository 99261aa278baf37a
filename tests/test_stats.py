"""dcjax.stats: hand-computed cases, agreement with scipy, coverage, and every verdict branch."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as scipy_stats

from dcjax import stats


def test_iqm_and_probability_of_improvement_by_hand():
    # Sorted 1..8: the middle half is 3, 4, 5, 6.
    assert stats.iqm([8, 1, 7, 2, 6, 3, 5, 4]) == pytest.approx(4.5)
    assert stats.iqm([0, 0, 10, 10]) == pytest.approx(5.0)
    # x = (1, 3), y = (2, 3): pairs (1,2) <, (1,3) <, (3,2) >, (3,3) tie -> (1 + 0.5) / 4.
    assert stats.probability_of_improvement([1, 3], [2, 3]) == pytest.approx(0.375)
    assert stats.probability_of_improvement([5, 6], [1, 2]) == 1.0
    assert stats.probability_of_improvement([1, 2, 3], [1, 2, 3]) == pytest.approx(0.5)


def test_degenerate_and_tiny_samples():
    # Zero collisions in every seed: scipy's BCa is NaN there, ours is the point itself.
    ci = stats.mean_interval([0.0, 0.0, 0.0])
    assert (ci.estimate, ci.low, ci.high, ci.n) == (0.0, 0.0, 0.0, 3)
    one = stats.mean_interval([0.7])
    assert one.estimate == 0.7 and math.isnan(one.low) and math.isnan(one.high)
    assert stats.verdict(one) == stats.NOT_MEASURABLE
    two = stats.mean_interval([1.0, 3.0], method="BCa")  # BCa needs 3: percentile instead
    assert two.method == "percentile" and 1.0 <= two.low <= two.high <= 3.0
    with pytest.raises(ValueError, match="finite"):
        stats.mean_interval([1.0, math.nan])
    with pytest.raises(ValueError, match="at least one"):
        stats.mean_interval([])
    with pytest.raises(ValueError, match="method="):
        stats.mean_interval([1.0, 2.0], method="t")


def test_intervals_match_scipy():
    x = np.random.default_rng(3).normal(1.0, 2.0, 12)
    for method in ("percentile", "BCa"):
        ours = stats.mean_interval(x, method=method, seed=5)
        ref = scipy_stats.bootstrap(
            (x,), np.mean, n_resamples=stats.RESAMPLES, method=method, rng=np.random.default_rng(5)
        ).confidence_interval
        assert (ours.low, ours.high) == pytest.approx((ref.low, ref.high))
    # The expanded interval is the percentile one at a higher level: wider, same centre.
    plain = stats.mean_interval(x, method="percentile")
    wide = stats.mean_interval(x)
    assert wide.low < plain.low and wide.high > plain.high
    # Its level: n = 10, t_9 = 2.262, sqrt(10 / 9) t = 2.384, 1 - 2 Phi(-2.384) = 0.9829.
    assert stats.expanded_level(0.95, 10) == pytest.approx(0.9829, abs=1e-4)


def test_paired_difference_uses_the_pairs():
    a = np.array([10.0, 20.0, 30.0, 40.0, 50.0])
    b = a - np.array([1.0, 1.2, 0.8, 1.1, 0.9])  # a is always about 1 above b
    paired = stats.paired_difference(a, b)
    assert paired.estimate == pytest.approx(1.0)
    assert 0.8 <= paired.low < 1.0 < paired.high <= 1.2
    assert stats.verdict(paired) == stats.HOLDS
    # Unpaired, the seed-to-seed spread swamps the difference.
    assert stats.verdict(stats.unpaired_difference(a, b)) == stats.INCONCLUSIVE
    with pytest.raises(ValueError, match="one per seed"):
        stats.paired_difference([1.0, 2.0], [1.0])


def interval(low, high):
    return stats.Interval((low + high) / 2, low, high, 10)


@pytest.mark.parametrize(
    "claim_interval, claim, expected",
    [
        (interval(0.1, 0.5), "positive", stats.HOLDS),
        (interval(-0.5, -0.1), "positive", stats.DOES_NOT_HOLD),
        (interval(-0.2, 0.3), "positive", stats.INCONCLUSIVE),
        (interval(0.0, 0.0), "positive", stats.DOES_NOT_HOLD),  # exactly no difference
        (interval(-0.5, -0.1), "negative", stats.HOLDS),
        (interval(0.1, 0.5), "negative", stats.DOES_NOT_HOLD),
        (interval(-0.1, 0.1), "negative", stats.INCONCLUSIVE),
        (None, "positive", stats.NOT_MEASURABLE),  # the reference has no qualifying policy
    ],
)
def test_verdict_branches(claim_interval, claim, expected):
    assert stats.verdict(claim_interval, claim) == expected


def test_stratified_bootstrap_selects_inside_every_resample():
    # Two schedules, three seeds each; per run (collisions, time). The statistic: the fastest
    # time among collision-free runs, None when there is none.
    groups = [
        [[0.0, 9.0], [0.0, 11.0], [0.02, 8.0]],
        [[0.0, 10.0], [0.01, 7.0], [0.0, 12.0]],
    ]

    def fastest_safe(gs):
        runs = np.concatenate(gs)
        safe = runs[runs[:, 0] == 0.0]
        return float(safe[:, 1].min()) if len(safe) else None

    ci = stats.stratified_bootstrap(fastest_safe, groups, seed=1)
    assert ci.estimate == 9.0 and ci.n == 6
    # Resamples that miss the 9.0 run pick 10, 11 or 12: the interval reaches above the point.
    assert ci.low == 9.0 and ci.high > 9.0
    nobody = [[[0.1, 5.0]], [[0.2, 6.0]]]
    assert stats.stratified_bootstrap(fastest_safe, nobody) is None


@pytest.mark.slow
def test_coverage_on_normal_samples_is_close_to_nominal():
    # Measured: n = 10 covers 94.3% of 2000 samples (nominal 95%; the plain percentile interval
    # 90.2%, BCa 90.0%); at n = 3 every bootstrap interval is bounded by 1 - 2 / 8 = 75%.
    ten = stats.coverage(10, repetitions=600, resamples=1000)
    assert 0.92 <= ten <= 0.975
    plain = stats.coverage(10, repetitions=600, resamples=1000, method="percentile")
    assert plain < ten
    three = stats.coverage(3, repetitions=600, resamples=1000)
    assert 0.70 <= three <= 0.80
