"""The crosswalk policies' trade-off: minimise (time to cross, collision rate). The Pareto
frontier, the safe policies and the fastest of them, shared by F2-F5 and the report."""

from __future__ import annotations

import math


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the non-dominated points, fastest first. A point dominates another if it is
    no worse in both objectives and better in one (the paper's definition)."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best_crash = [], math.inf
    for i in order:
        if points[i][1] < best_crash:
            front.append(i)
            best_crash = points[i][1]
    return front


def point(run: dict) -> tuple[float, float] | None:
    """A policy's objectives: (time to cross in s, collisions in %); None if it never crossed."""
    if run["time_to_cross"] is None:  # never crossed: no time to report
        return None
    return run["time_to_cross"], 100.0 * run["crash"]


SAFE = 0.99  # the least success rate of a safe policy (besides no collision at all)
CRITERIA = ("safe", "paper")


def is_safe(run: dict, criterion: str = "safe") -> bool:
    """No collision in the evaluation episodes; with ``"safe"`` also >= 99% success."""
    if criterion not in CRITERIA:
        raise ValueError(f"invalid criterion={criterion!r}: one of {CRITERIA}")
    ok = run["crash"] == 0 and run["time_to_cross"] is not None
    return ok and (criterion == "paper" or run["success"] >= SAFE)


def fastest_safe(runs: list[dict], criterion: str = "safe") -> dict | None:
    """The fastest safe policy (:func:`is_safe`), or None."""
    safe = [r for r in runs if is_safe(r, criterion)]
    return min(safe, key=lambda r: r["time_to_cross"]) if safe else None


def time_with_timeouts(run: dict, timeout_s: float) -> float | None:
    """The mean time to cross with every timed-out episode counted at the time-out's
    duration (over the episodes that did not end in a collision)."""
    s, u = run["success"], run["timeout"]
    if s + u == 0:
        return None
    t = 0.0 if run["time_to_cross"] is None else run["time_to_cross"]
    return (s * t + u * timeout_s) / (s + u)


def representative(runs: list[dict]) -> tuple[dict, bool]:
    """The fastest safe policy; if none is safe, the one with the fewest collisions (then the
    fastest). Returns (run, safe)."""
    best = fastest_safe(runs)
    if best is not None:
        return best, True
    key = lambda r: (r["crash"], r["time_to_cross"] if r["time_to_cross"] is not None else 1e9)
    return min(runs, key=key), False
