"""Figure F1's picture: the fisheries bar chart of every method beside the paper's bars and the
DP optima, from the results of :mod:`experiments.fisheries_f1`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.fisheries_methods import REGULARIZATION
from experiments.fisheries_time_aware import TIME_AWARE
from experiments.plotting import plt, save

LEARNED = ("max_sum", "max_sum_correction", "decomposed_dqn", "vdn", "dp_correction")  # prefixes
ORDER = [
    "random",
    "fixed_1.0",
    "fixed_0.5",
    "fixed_0.3",
    "fixed_0.1",
    "max_sum",
    "max_sum_correction",
    "max_sum_correction_reg",
    "decomposed_dqn",
    "vdn",
    "dp_correction",
    "dp_correction_reg",
    *TIME_AWARE,
]
LABELS = {
    "random": "random",
    "fixed_1.0": "greedy 1.0",
    "fixed_0.5": "0.5",
    "fixed_0.3": "0.3",
    "fixed_0.1": "conservative 0.1",
    "max_sum": "max-sum",
    "max_sum_correction": "max-sum +\ncorrection",
    "max_sum_correction_reg": f"max-sum +\ncorr., λ={REGULARIZATION:g}",
    "decomposed_dqn": "decomposed\nDQN",
    "vdn": "VDN",
    "dp_correction": "DP prior +\ncorrection",
    "dp_correction_reg": f"DP prior +\ncorr., λ={REGULARIZATION:g}",
    "ta_max_sum": "time-aware\nmax-sum",
    "ta_max_sum_correction": "time-aware\nmax-sum + corr.",
    "ta_decomposed_dqn": "time-aware\ndecomposed DQN",
    "ta_vdn": "time-aware\nVDN",
}


def plot(payload: dict, path: Path) -> None:
    methods = payload["methods"]
    names = [m for m in ORDER if m in methods]
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(11 + 0.8 * sum(m in TIME_AWARE for m in names), 4.8))
    means = [methods[m]["mean"] for m in names]
    errs = [methods[m]["stderr"] for m in names]
    colours = [
        "#8c6bb1" if m in TIME_AWARE else "#2f6db3" if m.startswith(LEARNED) else "#9aa5b1"
        for m in names
    ]
    ax.bar(x - 0.18, means, 0.36, yerr=errs, capsize=3, color=colours, label="dcjax (ours)")
    paper = payload["paper"]
    ax.bar(
        [i + 0.18 for i, m in enumerate(names) if m in paper],
        [paper[m] for m in names if m in paper],
        0.36,
        color="#e3a33b",
        label="paper",
    )
    refs = payload["references"]
    ax.axhline(
        refs["dp_stationary"],
        color="#2e9b4e",
        ls="--",
        lw=1.2,
        label=f"DP best stationary ({refs['dp_stationary']:.2f})",
    )
    ax.axhline(
        refs["dp_time_aware"],
        color="#2e9b4e",
        ls=":",
        lw=1.2,
        label=f"DP best time-aware ({refs['dp_time_aware']:.2f})",
    )
    for i, m in enumerate(names):
        text = f"{means[i]:.2f}"
        if m in TIME_AWARE:  # the second group: its share of the time-aware optimum
            text += f"\n{100 * means[i] / refs['dp_time_aware']:.0f}%"
        ax.text(i - 0.18, means[i] + errs[i] + 0.2, text, ha="center", fontsize=7)
    if any(m in TIME_AWARE for m in names):
        first = min(i for i, m in enumerate(names) if m in TIME_AWARE)
        ax.axvline(first - 0.5, color="k", lw=0.6)
    ax.set_xticks(x, [LABELS[m] for m in names], fontsize=7)
    ax.set_ylabel("score (sum over 100 seasons of the mean reward)")
    seeds = payload["settings"]["preset"]["seeds"]
    ax.set_title(
        f"Fisheries, 10 boats: learned methods over {seeds} seeds (mean, standard "
        "error); 100 episodes each"
    )
    ax.legend(fontsize=8, loc="upper left")
    ax.set_ylim(0, max(15.5, max(means) + 1.5))
    fig.tight_layout()
    save(fig, path, dpi=120)
