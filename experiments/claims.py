"""The paper's claims, each judged from our runs with an interval (``dcjax.stats``).

A claim record (:class:`Claim`) holds the claim's text, the paper's number, our estimate with
its 95% interval and the number of runs it rests on, and the three-valued verdict of
``dcjax.stats.verdict``: "holds" only when the interval excludes the opposite, "does not hold"
when it excludes the claim, "inconclusive" otherwise, "not measurable" when the reference has
no qualifying policy. Every figure's claims are computed here from its JSON, so the report and
the tests judge them one way.

* F1: paired differences of per-seed scores (the runs of two methods share their seeds).
* F2: the difference of two methods' fastest safe times, the fastest chosen again inside every
  stratified resample of the (schedule, seed) runs; frontier dominance as the share of
  resamples in which it holds.
* F3: the mean over runs of the samples until collisions stay <= 1% with >= 95% success, a
  run that never settles counted at its budget.
* F5: paired per-seed differences of success rates per budget.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np

from dcjax import stats


@dataclasses.dataclass(frozen=True)
class Claim:
    """One row of a claims table."""

    text: str
    paper: str
    interval: stats.Interval | None  # of the quantity whose sign the claim states
    verdict: str
    unit: str = ""
    note: str = ""

    def ours(self) -> str:
        if self.interval is None:
            return "–" + (f" ({self.note})" if self.note else "")
        ci = self.interval
        text = f"{ci.estimate:+.2f}{self.unit} [{ci.low:+.2f}, {ci.high:+.2f}], n = {ci.n}"
        return text + (f"; {self.note}" if self.note else "")

    def row(self, smoke: bool = False) -> str:
        verdict = f"{self.verdict} (smoke check)" if smoke else self.verdict
        return f"| {self.text} | {self.paper} | {self.ours()} | {verdict} |"

    def to_dict(self) -> dict:
        return {
            "text": self.text,
            "paper": self.paper,
            "interval": None if self.interval is None else self.interval.to_dict(),
            "verdict": self.verdict,
            "note": self.note,
        }


HEADER = ["| claim | paper | ours: estimate [95% interval], runs | verdict |", "|---|---|---|---|"]


def sign_claim(
    text: str, paper: str, interval: stats.Interval | None, unit: str = "", note: str = ""
) -> Claim:
    """A claim that the interval's quantity is positive."""
    return Claim(text, paper, interval, stats.verdict(interval), unit, note)


# --------------------------------------------------------------------------------------------
# F1


def paired_better(text: str, paper: str, a: Sequence[float], b: Sequence[float]) -> Claim:
    """ "a scores more than b", on per-seed scores that share seeds."""
    if len(a) != len(b):
        return sign_claim(text, paper, stats.unpaired_difference(a, b))
    return sign_claim(text, paper, stats.paired_difference(a, b))


# --------------------------------------------------------------------------------------------
# F2


def schedule_groups(runs: list[dict]) -> list[list[dict]]:
    """The runs of one method, one group per sampled schedule (its seeds). Where every
    schedule has one seed, resampling within them would return the same runs every time (an
    interval of zero width): the runs are then one group."""
    by: dict[int, list[dict]] = {}
    for r in runs:
        by.setdefault(r["config"], []).append(r)
    groups = [by[k] for k in sorted(by)]
    return [list(runs)] if all(len(g) == 1 for g in groups) else groups


def _resampled(
    groups: list[list[dict]], statistic: Callable[[list[dict]], float | None], seed: int
) -> stats.Interval | None:
    """``statistic`` of all runs, resampled within every schedule's seeds."""
    index_groups = [np.arange(len(g), dtype=float) for g in groups]

    def of(sample):
        runs = [groups[j][int(i)] for j, idx in enumerate(sample) for i in idx]
        return statistic(runs)

    return stats.stratified_bootstrap(of, index_groups, seed=seed)


def faster_safe(
    text: str,
    paper: str,
    runs_a: list[dict],
    runs_b: list[dict],
    fastest: Callable[[list[dict]], dict | None],
    seed: int = 0,
) -> Claim:
    """ "a's fastest safe policy crosses sooner than b's": the interval of t_b - t_a.

    Not measurable when b (the reference) has no safe policy; does not hold when a has none
    and b has one. Otherwise the two methods' runs are resampled together (each within its
    schedules), and a resample where either has no safe policy is left out."""
    best_a, best_b = fastest(runs_a), fastest(runs_b)
    if best_b is None:
        return Claim(
            text, paper, None, stats.NOT_MEASURABLE, note="the reference has no safe policy"
        )
    if best_a is None:
        return Claim(text, paper, None, stats.DOES_NOT_HOLD, note="no safe policy of its own")
    ga, gb = schedule_groups(runs_a), schedule_groups(runs_b)
    tagged = [[("a", r) for r in g] for g in ga] + [[("b", r) for r in g] for g in gb]

    def gap(sample: list) -> float | None:
        fa = fastest([r for tag, r in sample if tag == "a"])
        fb = fastest([r for tag, r in sample if tag == "b"])
        if fa is None or fb is None:
            return None
        return fb["time_to_cross"] - fa["time_to_cross"]

    interval = _resampled(tagged, gap, seed)
    note = f"{best_a['time_to_cross']:.2f} s against {best_b['time_to_cross']:.2f} s"
    if interval is None:  # both have a safe policy, but most resamples lose one of them
        note += "; fewer than half the resamples keep a safe policy of both"
        return Claim(text, paper, None, stats.INCONCLUSIVE, note=note)
    claim = sign_claim(text, paper, interval, " s", note)
    # The interval is of the resamples where both have a safe policy. One where only the
    # reference has one is a resample where the claim fails: if more than the interval's tail
    # (2.5%) are such, the claim cannot hold at this level.
    lost = _share_without(tagged, "a", "b", fastest, seed)
    if claim.verdict == stats.HOLDS and lost > 0.025:
        note += f"; no safe policy of its own in {100 * lost:.0f}% of the resamples"
        return Claim(text, paper, interval, stats.INCONCLUSIVE, " s", note)
    return claim


def _share_without(tagged, own: str, other: str, fastest, seed: int, resamples: int = 2000):
    """The share of resamples (within schedules) in which ``own`` has no safe policy while
    ``other`` has one."""
    rng = np.random.default_rng(seed + 1)
    lost = 0
    for _ in range(resamples):
        sample = [g[i] for g in tagged for i in rng.integers(0, len(g), len(g))]
        mine = fastest([r for tag, r in sample if tag == own])
        theirs = fastest([r for tag, r in sample if tag == other])
        lost += mine is None and theirs is not None
    return lost / resamples


def dominates(
    text: str,
    paper: str,
    runs_a: list[dict],
    runs_b: list[dict],
    share: Callable[[list[dict], list[dict]], float],
    seed: int = 0,
) -> Claim:
    """ "a's frontier dominates b's": the share of b's frontier points that a's dominates,
    resampled; holds when it is 1 in at least 97.5% of the resamples, does not hold when it
    is below 1 in at least 97.5%."""
    ga, gb = schedule_groups(runs_a), schedule_groups(runs_b)
    tagged = [[("a", r) for r in g] for g in ga] + [[("b", r) for r in g] for g in gb]

    def of(sample):
        return share([r for t, r in sample if t == "a"], [r for t, r in sample if t == "b"])

    ci = _resampled(tagged, of, seed)
    if ci is None:
        return Claim(text, paper, None, stats.NOT_MEASURABLE)
    verdict = (
        stats.HOLDS
        if ci.low >= 1.0
        else stats.DOES_NOT_HOLD
        if ci.high < 1.0
        else stats.INCONCLUSIVE
    )
    return Claim(text, paper, ci, verdict, note="share of its frontier dominated")


# --------------------------------------------------------------------------------------------
# F3


def settles_sooner(
    text: str,
    paper: str,
    settle_a: list[int | None],
    budget_a: int,
    settle_b: list[int | None],
    budget_b: int,
    seed: int = 0,
) -> Claim:
    """ "a settles sooner than b": mean over runs of b's settling samples minus a's, a run that
    never settles counted at the shorter of the two budgets (so neither side gains from a
    longer run)."""
    cap = min(budget_a, budget_b)
    a = [cap if s is None else min(s, cap) for s in settle_a]
    b = [cap if s is None else min(s, cap) for s in settle_b]
    ci = stats.unpaired_difference(np.asarray(b) / 1000, np.asarray(a) / 1000, seed=seed)
    return sign_claim(text, paper, ci, "k samples")


# --------------------------------------------------------------------------------------------
# F5


def above_at_budgets(
    text: str,
    paper: str,
    a: dict[int, list[float]],
    b: dict[int, list[float]],
    budgets: list[int],
    rule: str = "all",
) -> Claim:
    """ "a above b at ``budgets``": one paired interval per budget. ``rule``: "all" (holds
    when it holds at every budget, does not hold when it fails at one) or "most" (holds at
    more than half, fails at half or more)."""
    verdicts = [
        stats.verdict(stats.paired_difference(a[k], b[k]))
        if len(a[k]) == len(b[k])
        else stats.verdict(stats.unpaired_difference(a[k], b[k]))
        for k in budgets
    ]
    holds = verdicts.count(stats.HOLDS)
    fails = verdicts.count(stats.DOES_NOT_HOLD)
    n = len(budgets)
    if rule == "all":
        verdict = (
            stats.HOLDS if holds == n else stats.DOES_NOT_HOLD if fails else stats.INCONCLUSIVE
        )
    else:
        verdict = (
            stats.HOLDS
            if holds > n / 2
            else stats.DOES_NOT_HOLD
            if fails >= n / 2
            else stats.INCONCLUSIVE
        )
    note = f"holds at {holds}, fails at {fails}, inconclusive at {n - holds - fails} of {n} budgets"
    return Claim(text, paper, None, verdict, note=note)


def smallest_spread(
    text: str, paper: str, per_method: dict[str, dict[int, list[float]]], method: str, seed: int = 0
) -> Claim:
    """ "``method`` has the smallest standard error over seeds", averaged over budgets: the
    interval of (the smallest other method's mean s.e.) - (``method``'s), seeds resampled
    within every (method, budget)."""
    names = list(per_method)
    budgets = sorted(per_method[method])
    groups = [np.asarray(per_method[m][k], float) for m in names for k in budgets]

    def se(x):
        return float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0

    def gap(sample):
        mean_se = {
            m: np.mean([se(sample[i * len(budgets) + j]) for j in range(len(budgets))])
            for i, m in enumerate(names)
        }
        others = min(v for m, v in mean_se.items() if m != method)
        return float(others - mean_se[method])

    return sign_claim(text, paper, stats.stratified_bootstrap(gap, groups, seed=seed))
