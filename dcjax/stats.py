"""Statistics over seeds: bootstrap intervals, paired differences, IQM, three-valued verdicts.

Every figure and the report use these, so that a claim is judged one way everywhere.

* :func:`mean_interval`: the mean over seeds with a 95% bootstrap interval. By default the
  *expanded* percentile interval (Hesterberg 2015): the percentile interval at the level whose
  normal quantile is ``sqrt(n / (n - 1)) t_{n-1}``'s, which corrects the plain percentile
  interval's narrowness at small n; "BCa" and "percentile" are options.
* :func:`paired_difference`: the mean of ``a - b`` over seeds that both methods share.
* :func:`stratified_bootstrap`: any statistic of several groups of runs (one group per
  stratum, e.g. per sampled schedule), resampled within each group; a statistic that
  *selects* (the fastest safe policy of a method) selects again inside every resample, so the
  interval includes the selection.
* :func:`iqm` and :func:`probability_of_improvement`, as rliable defines them (the mean of the
  middle 50% of the values; ``P(X > Y) + P(X = Y) / 2`` for one run of each drawn at random).
* :func:`verdict`: "holds" when the interval excludes the opposite of the claim, "does not hold"
  when it excludes the claim, "inconclusive" otherwise, and "not measurable" when there is no
  interval (a reference with no qualifying policy).

scipy rather than rliable: scipy is already a dependency and maintained, and its
``bootstrap`` gives BCa intervals; rliable's repository is archived and its intervals are
percentile ones. The coverage measured for both intervals at small seed counts is in
docs/statistics.md.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np
from scipy import stats as scipy_stats

LEVEL = 0.95
RESAMPLES = 5000
METHODS = ("expanded", "percentile", "BCa")
HOLDS, DOES_NOT_HOLD, INCONCLUSIVE, NOT_MEASURABLE = (
    "holds",
    "does not hold",
    "inconclusive",
    "not measurable",
)


@dataclasses.dataclass(frozen=True)
class Interval:
    """A point estimate with its interval; ``n``: the values (seeds) it rests on."""

    estimate: float
    low: float
    high: float
    n: int
    method: str = "expanded"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def __str__(self) -> str:
        return f"{self.estimate:.3g} [{self.low:.3g}, {self.high:.3g}] (n = {self.n})"


def _values(x: Sequence[float], name: str = "values") -> np.ndarray:
    arr = np.asarray(x, dtype=float).reshape(-1)
    if arr.size == 0:
        raise ValueError(f"{name}: needs at least one value")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: every value must be finite, got {arr.tolist()}")
    return arr


def mean_interval(
    x: Sequence[float],
    level: float = LEVEL,
    resamples: int = RESAMPLES,
    seed: int = 0,
    method: str = "expanded",
) -> Interval:
    """The mean of ``x`` (one value per seed) with its bootstrap interval.

    ``method``: "expanded" (default), "percentile" or "BCa". Where every value is equal the
    interval is that value (no resample can differ); one value has no interval (NaN bounds).
    A bootstrap interval never leaves [min(x), max(x)], so at n = 3 no method covers more
    than 75% (1 - 2 / 2^3) of the time, whatever its nominal level.
    """
    if method not in METHODS:
        raise ValueError(f"invalid method={method!r}: one of {METHODS}")
    arr = _values(x)
    mean = float(np.mean(arr))
    if arr.size == 1:
        return Interval(mean, math.nan, math.nan, 1, "none")
    if np.all(arr == arr[0]):
        return Interval(mean, mean, mean, arr.size, "degenerate")
    if method == "BCa" and arr.size < 3:
        method = "percentile"  # BCa's acceleration needs a jackknife of at least 3
    scipy_level = expanded_level(level, arr.size) if method == "expanded" else level
    res = scipy_stats.bootstrap(
        (arr,),
        np.mean,
        confidence_level=scipy_level,
        n_resamples=resamples,
        method="BCa" if method == "BCa" else "percentile",
        rng=np.random.default_rng(seed),
    )
    low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if not (math.isfinite(low) and math.isfinite(high)):  # BCa undefined: fall back
        return mean_interval(arr, level, resamples, seed, "percentile")
    return Interval(mean, low, high, arr.size, method)


def expanded_level(level: float, n: int) -> float:
    """The percentile level of the expanded interval: ``1 - 2 Phi(-sqrt(n/(n-1)) t)`` with
    ``t`` the ``(1 + level) / 2`` quantile of Student's t with n - 1 degrees of freedom."""
    t = scipy_stats.t.ppf((1 + level) / 2, n - 1)
    return float(1 - 2 * scipy_stats.norm.cdf(-math.sqrt(n / (n - 1)) * t))


def paired_difference(
    a: Sequence[float], b: Sequence[float], level: float = LEVEL, seed: int = 0, **kw
) -> Interval:
    """The mean over seeds of ``a - b``, where ``a[i]`` and ``b[i]`` share seed ``i``."""
    a, b = _values(a, "a"), _values(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"paired values need one per seed each: {a.size} and {b.size}")
    return mean_interval(a - b, level, seed=seed, **kw)


def unpaired_difference(
    a: Sequence[float], b: Sequence[float], level: float = LEVEL, seed: int = 0
) -> Interval:
    """``mean(a) - mean(b)`` of two independent samples, both resampled (percentile)."""
    a, b = _values(a, "a"), _values(b, "b")
    return stratified_bootstrap(
        lambda groups: float(np.mean(groups[0]) - np.mean(groups[1])), [a, b], level, seed=seed
    )


def stratified_bootstrap(
    statistic: Callable[[list[np.ndarray]], float | None],
    groups: Sequence[Sequence],
    level: float = LEVEL,
    resamples: int = 2000,
    seed: int = 0,
) -> Interval | None:
    """A percentile interval of ``statistic(groups)``, resampling each group on its own.

    ``groups``: one array per stratum, its first axis the runs (a row may hold several numbers,
    e.g. (collision, success, time) of one policy). ``statistic`` returns a number, or None
    where it is undefined (no qualifying policy); the interval is then taken over the
    resamples where it is defined, and None is returned when the statistic of the data itself
    is undefined or it is undefined in more than half of the resamples.
    """
    data = [np.asarray(g, dtype=float) for g in groups]
    if not data or any(len(g) == 0 for g in data):
        raise ValueError("stratified_bootstrap: every group needs at least one run")
    point = statistic(data)
    if point is None:
        return None
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(resamples):
        sample = [g[rng.integers(0, len(g), len(g))] for g in data]
        value = statistic(sample)
        if value is not None:
            draws.append(value)
    n = sum(len(g) for g in data)
    if len(draws) < resamples / 2:
        return None
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(draws, [tail, 100 - tail])
    return Interval(float(point), float(low), float(high), n, "stratified percentile")


def iqm(x: Sequence[float]) -> float:
    """The interquartile mean: the mean of the middle 50% (rliable's ``aggregate_iqm``)."""
    return float(scipy_stats.trim_mean(_values(x), 0.25))


def probability_of_improvement(x: Sequence[float], y: Sequence[float]) -> float:
    """``P(X > Y) + P(X = Y) / 2`` for X a random run of ``x`` and Y of ``y`` (rliable's
    probability of improvement on one task: the Mann-Whitney U statistic over |x| |y|)."""
    x, y = _values(x, "x"), _values(y, "y")
    greater = np.sum(x[:, None] > y[None, :])
    ties = np.sum(x[:, None] == y[None, :])
    return float((greater + 0.5 * ties) / (x.size * y.size))


def verdict(interval: Interval | None, claim: str = "positive") -> str:
    """Three-valued verdict on the sign of an interval's quantity, or "not measurable".

    ``claim``: "positive" (the claim is that the quantity is > 0) or "negative" (< 0). It holds
    when the whole interval lies on the claim's side of zero, does not hold when no part of
    the interval does, and is inconclusive otherwise (at that seed count).
    """
    if claim not in ("positive", "negative"):
        raise ValueError(f"invalid claim={claim!r}: 'positive' or 'negative'")
    if interval is None or not (math.isfinite(interval.low) and math.isfinite(interval.high)):
        return NOT_MEASURABLE
    low, high = (interval.low, interval.high)
    if claim == "negative":
        low, high = -high, -low
    if low > 0:
        return HOLDS
    if high <= 0:
        return DOES_NOT_HOLD
    return INCONCLUSIVE


def coverage(
    n: int,
    repetitions: int = 1000,
    method: str = "expanded",
    level: float = LEVEL,
    resamples: int = 2000,
    seed: int = 0,
) -> float:
    """The share of ``repetitions`` samples of ``n`` standard normals whose interval for the
    mean covers the true mean 0: the interval's real confidence level at that seed count."""
    rng = np.random.default_rng(seed)
    hits = 0
    for r in range(repetitions):
        ci = mean_interval(rng.standard_normal(n), level, resamples, seed=r, method=method)
        hits += ci.low <= 0.0 <= ci.high
    return hits / repetitions
