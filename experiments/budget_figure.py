"""Figure F5's curves and picture: success rate against the training budget, per method, from
the results that :mod:`experiments.budget` trains."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dcjax import stats
from experiments import crosswalk_methods as cm
from experiments.common import mean_stderr
from experiments.plotting import plt, save


def curves(results: dict, preset: dict, methods: tuple[str, ...]) -> dict:
    """Per method of ``methods`` (in that order): budgets, mean success rate over seeds with
    its 95% bootstrap interval (``dcjax.stats.mean_interval``) and its standard error."""
    out = {}
    for method in methods:
        rows = [results.get(f"{method}@{b}") for b in preset["budgets"]]
        done = [r for r in rows if r is not None]
        values = [[p["success"] for p in r["per_seed"]] for r in done]
        success = [mean_stderr(v) for v in values]
        intervals = [stats.mean_interval(v) for v in values]
        out[method] = {
            "budgets": [r["samples"] for r in done],
            "mean": [st["mean"] for st in success],
            "stderr": [st["stderr"] for st in success],
            "low": [ci.low for ci in intervals],
            "high": [ci.high for ci in intervals],
            "crash_mean": [mean_stderr([p["crash"] for p in r["per_seed"]])["mean"] for r in done],
        }
    return out


COLOURS = {
    "maxmin": "#2f6db3",
    "maxmin_correction": "#d9822b",
    "dqn": "#7a7a7a",
    "vdn": "#3b9b5a",
    "controller_qpi": "#8c6bb1",
    "controller_correction": "#c2185b",
}


def plot(payload: dict, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6.8, 4.4))
    for method, c in payload["curves"].items():
        if not c["budgets"]:
            continue
        x = np.asarray(c["budgets"]) / 1000
        mean = 100 * np.asarray(c["mean"])
        # The 95% bootstrap interval (a single seed has none: no bar).
        low = 100 * np.asarray(c.get("low", c["mean"]), float)
        high = 100 * np.asarray(c.get("high", c["mean"]), float)
        low, high = np.where(np.isnan(low), mean, low), np.where(np.isnan(high), mean, high)
        ax.errorbar(
            x,
            mean,
            yerr=np.stack([np.clip(mean - low, 0, None), np.clip(high - mean, 0, None)]),
            marker="o",
            ms=4,
            capsize=3,
            color=COLOURS[method],
            label=cm.LABELS[method],
        )
    preset = payload["settings"]["preset"]
    ax.set_xlabel("training budget (thousands of samples)")
    ax.set_ylabel("success rate (%)")
    ax.set_title(
        f"Crosswalk: success against budget ({preset['seeds']} seeds, mean and 95% bootstrap "
        f"interval; {preset['episodes']} episodes)",
        fontsize=9,
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save(fig, path, dpi=120)
