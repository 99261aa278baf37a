"""Figure F2's summary and picture: per method, the fastest safe policy and the Pareto frontier
of (time to cross, collision rate), beside the paper's, from the runs that
:mod:`experiments.crosswalk_pareto` trains."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments import crosswalk_methods as cm
from experiments import frontier
from experiments.plotting import plt, save

# The paper's fastest safe times to cross (s), as its text states them (Section on the crosswalk).
PAPER_FASTEST_SAFE = {
    "dqn": 10.70,
    "maxsum": 10.06,
    "maxsum_correction": 9.84,
    "maxmin": 9.65,
    "maxmin_correction": 8.38,
}


def summary(methods: dict, timeout_s: float = 20.0) -> dict:
    """Per method: the fastest safe time (ours, by both criteria; paper's), its
    hyperparameters, the frontier. ``timeout_s``: the evaluation time-out in seconds."""
    out = {}
    for name, entry in methods.items():
        if name == "single":
            continue
        runs = entry["runs"]
        best = frontier.fastest_safe(runs)
        paper_best = frontier.fastest_safe(runs, "paper")
        pts = [frontier.point(r) for r in runs]
        valid = [i for i, p in enumerate(pts) if p is not None]
        front = [valid[j] for j in frontier.pareto_front([pts[i] for i in valid])]
        out[name] = {
            "fastest_safe_time": None if best is None else best["time_to_cross"],
            "fastest_safe_config": None if best is None else best["config"],
            "fastest_safe_seed": None if best is None else best["seed"],
            "fastest_safe_time_with_timeouts": None
            if best is None
            else frontier.time_with_timeouts(best, timeout_s),
            "fastest_paper_safe_time": None if paper_best is None else paper_best["time_to_cross"],
            "paper_safe_policies": sum(frontier.is_safe(r, "paper") for r in runs),
            "best_hparams": None
            if best is None
            else {k: best[k] for k in ("exploration_fraction", "eps_end")},
            "safe_policies": sum(frontier.is_safe(r) for r in runs),
            "policies": len(runs),
            "min_crash": min(r["crash"] for r in runs),
            "frontier": [{"config": runs[i]["config"], "point": pts[i]} for i in front],
            "paper_fastest_safe_time": PAPER_FASTEST_SAFE.get(name),
        }
    return out


COLOURS = {"dqn": "#7a7a7a", "decomposition": "#2f6db3", "correction": "#d9822b"}


def plot(payload: dict, path: Path) -> None:
    methods = payload["methods"]
    panels = ["maxsum", "maxmin"] + (["controller"] if "controller_qpi" in methods else [])
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.6), sharey=True)
    for ax, prior in zip(axes, panels, strict=True):
        base = "controller_qpi" if prior == "controller" else prior
        groups = [
            ("dqn", "DQN", COLOURS["dqn"]),
            (base, cm.LABELS[base], COLOURS["decomposition"]),
            (f"{prior}_correction", cm.LABELS[f"{prior}_correction"], COLOURS["correction"]),
        ]
        for name, label, colour in groups:
            if name not in methods:
                continue
            pts = [p for p in (frontier.point(r) for r in methods[name]["runs"]) if p is not None]
            if not pts:
                continue
            x, y = np.array(pts).T
            ax.scatter(x, y, s=18, color=colour, alpha=0.55)
            front = [pts[i] for i in frontier.pareto_front(pts)]
            fx, fy = np.array(front).T
            ax.step(fx, fy, where="post", color=colour, lw=1.8, label=label)
            paper = PAPER_FASTEST_SAFE.get(name)
            if paper is not None:
                ax.scatter([paper], [0], marker="*", s=110, color=colour, edgecolor="black", lw=0.5)
        if prior == "controller" and "controller" in methods:
            pts = [
                p
                for p in (frontier.point(r) for r in methods["controller"]["runs"])
                if p is not None
            ]
            x, y = np.mean(np.array(pts), axis=0)
            ax.scatter([x], [y], marker="X", s=90, color="black", label=cm.LABELS["controller"])
        ax.set_title(
            "the controller, corrected" if prior == "controller" else f"{cm.LABELS[prior]} fusion"
        )
        ax.set_xlabel("mean time to cross (s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("collision rate (%)")
    episodes = payload["settings"]["preset"]["episodes"]
    fig.suptitle(
        f"Crosswalk Pareto frontiers ({payload['settings']['preset']['configs']} sampled "
        f"schedules, {episodes} evaluation episodes each); stars: the paper's fastest safe "
        "policies",
        fontsize=10,
    )
    fig.tight_layout()
    save(fig, path, dpi=120)


def print_summary(payload: dict) -> None:
    print(f"{'method':<22} {'fastest safe (s)':>16} {'paper':>6} {'safe':>6} {'fraction/eps':>14}")
    for name, s in payload["summary"].items():
        ours = "-" if s["fastest_safe_time"] is None else f"{s['fastest_safe_time']:.2f}"
        paper = "-" if s["paper_fastest_safe_time"] is None else f"{s['paper_fastest_safe_time']}"
        hp = s["best_hparams"]
        hp_text = "-" if hp is None else f"{hp['exploration_fraction']:.2f}/{hp['eps_end']:.3f}"
        print(
            f"{cm.LABELS[name]:<22} {ours:>16} {paper:>6} "
            f"{s['safe_policies']:>3}/{s['policies']:<2} {hp_text:>14}"
        )
