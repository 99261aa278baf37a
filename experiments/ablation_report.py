"""The ablation's tables and figure (:mod:`experiments.ablation`): every cell's metrics over
seeds with their intervals, each paired to the default cell's."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dcjax import stats
from experiments import crosswalk_methods as cm
from experiments.ablation_cells import (
    CROSSWALK_CELLS,
    CROSSWALK_METRICS,
    crosswalk_cells,
    fisheries_cells,
)
from experiments.common import write_text
from experiments.plotting import plt, save


def _stat(values: list[float]) -> dict | None:
    values = [v for v in values if v is not None]
    return stats.mean_interval(values).to_dict() if values else None


def _paired(a: list, b: list) -> dict | None:
    pairs = [(x, y) for x, y in zip(a, b, strict=True) if x is not None and y is not None]
    if len(pairs) < 2:
        return None
    ci = stats.paired_difference([x for x, _ in pairs], [y for _, y in pairs])
    return {**ci.to_dict(), "excludes_zero": bool(ci.low > 0 or ci.high < 0)}


def crosswalk_sweeps(cell_name: str) -> dict[str, str]:
    """method -> the sweep name that holds it for a cell."""
    cell = CROSSWALK_CELLS[cell_name]
    names = {"single": f"single_{cell.learning}", "dqn": f"dqn_{cell.learning}"}
    for fusion in cell.fusions:
        names[fusion] = f"{fusion}_{cell.learning}_{cell.fuse_slots}"
        names[f"{fusion}_correction"] = f"{fusion}_correction_{cell_name}"
    return names


def summarise(done: dict, preset: dict) -> dict:
    """Per environment, cell and method: the metrics over seeds, and the paired difference of
    each to the default cell's same method."""
    crosswalk = {}
    default = crosswalk_sweeps("default")
    for cell_name in crosswalk_cells(preset):
        rows = {}
        for method, sweep_name in crosswalk_sweeps(cell_name).items():
            if sweep_name not in done or method == "single":
                continue
            per = done[sweep_name]["per_seed"]
            base = done.get(default.get(method, ""), {}).get("per_seed")
            row = {}
            for metric in CROSSWALK_METRICS:
                values = [p[metric] for p in per]
                row[metric] = _stat(values)
                if base is not None and cell_name != "default":
                    row[f"{metric}_vs_default"] = _paired(values, [p[metric] for p in base])
            rows[method] = row
        crosswalk[cell_name] = rows
    fish = {}
    base = done.get("fisheries_default", {}).get("per_seed")
    for name in fisheries_cells(preset):
        entry = done.get(f"fisheries_{name}")
        if entry is None:
            continue
        scores = [p["score"] for p in entry["per_seed"]]
        fish[name] = {"score": _stat(scores)}
        if base is not None and name != "default":
            fish[name]["score_vs_default"] = _paired(scores, [p["score"] for p in base])
    return {"crosswalk": crosswalk, "fisheries": fish}


def _ci(d: dict | None, scale: float = 1.0, digits: int = 1) -> str:
    if d is None:
        return "–"
    e, lo, hi = (scale * d[k] for k in ("estimate", "low", "high"))
    if not np.isfinite(lo):
        return f"{e:.{digits}f}"
    return f"{e:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _delta(d: dict | None, scale: float = 1.0, digits: int = 1) -> str:
    if d is None:
        return "–"
    e, lo, hi = (scale * d[k] for k in ("estimate", "low", "high"))
    mark = " **≠0**" if d["excludes_zero"] else ""
    return f"{e:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]{mark}"


def write_md(payload: dict, path: Path) -> None:
    preset = payload["settings"]["preset"]
    s = payload["summary"]
    lines = [
        "# Ablation: what each difference from the paper does",
        "",
        f"Preset `{payload['settings']['preset_name']}`: {preset['seeds']} seeds per cell; "
        f"crosswalk single network {preset['single']:,} samples, corrections "
        f"{preset['correction']:,}, DQN {preset['dqn']:,}; {preset['episodes']} evaluation "
        "episodes of the cell's own environment. Mean over seeds [95% bootstrap interval]; "
        "Δ: the paired difference to the default cell's same method (same seeds, and for a "
        "correction factor the same frozen single network), **≠0** where its interval excludes "
        "zero. Rates in %.",
        "",
        "## Crosswalk",
        "",
        "| cell | method | success | Δ success | collisions | Δ collisions | time-outs "
        "| time to cross (s) | Δ time (s) | safe seeds | Δ safe |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for cell, rows in s["crosswalk"].items():
        for method, r in rows.items():
            lines.append(
                f"| {cell} | {cm.LABELS.get(method, method)} | {_ci(r['success'], 100)} | "
                f"{_delta(r.get('success_vs_default'), 100)} | {_ci(r['crash'], 100)} | "
                f"{_delta(r.get('crash_vs_default'), 100)} | {_ci(r['timeout'], 100)} | "
                f"{_ci(r['time_to_cross'], 1, 2)} | "
                f"{_delta(r.get('time_to_cross_vs_default'), 1, 2)} | "
                f"{_ci(r['safe'], 100, 0)} | {_delta(r.get('safe_vs_default'), 100, 0)} |"
            )
    lines += [
        "",
        "## Fisheries (max-sum correction)",
        "",
        "| cell | score | Δ score |",
        "|---|---|---|",
    ]
    for cell, r in s["fisheries"].items():
        lines.append(
            f"| {cell} | {_ci(r['score'], 1, 2)} | {_delta(r.get('score_vs_default'), 1, 2)} |"
        )
    if "wall_time_s" in payload:
        lines += [
            "",
            f"Wall time of the invocation that finished it: {payload['wall_time_s'] / 60:.1f} "
            "min (a resumed run's earlier invocations are not counted).",
        ]
    write_text(path, "\n".join(lines) + "\n")


def plot(payload: dict, path: Path) -> None:
    """Forest plot: each factor's paired effect on the corrections' success rate (crosswalk)
    and on the fisheries score."""
    s = payload["summary"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
    ax = axes[0]
    rows = []
    for cell, methods in s["crosswalk"].items():
        for method in ("maxsum_correction", "maxmin_correction", "dqn"):
            d = methods.get(method, {}).get("success_vs_default")
            if d is not None:
                rows.append((f"{cell}: {cm.LABELS[method]}", d))
    for i, (_, d) in enumerate(rows):
        colour = "#d9822b" if d["excludes_zero"] else "#7a7a7a"
        ax.errorbar(
            100 * d["estimate"],
            i,
            xerr=[[100 * (d["estimate"] - d["low"])], [100 * (d["high"] - d["estimate"])]],
            fmt="o",
            color=colour,
            capsize=3,
        )
    ax.set_yticks(range(len(rows)), [r[0] for r in rows], fontsize=7)
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlabel("success rate, paired difference to the default cell (points)")
    ax.set_title("Crosswalk", fontsize=10)
    ax = axes[1]
    fish = [
        (k, v["score_vs_default"]) for k, v in s["fisheries"].items() if "score_vs_default" in v
    ]
    fish = [(k, d) for k, d in fish if d is not None]
    for i, (_, d) in enumerate(fish):
        colour = "#d9822b" if d["excludes_zero"] else "#7a7a7a"
        ax.errorbar(
            d["estimate"],
            i,
            xerr=[[d["estimate"] - d["low"]], [d["high"] - d["estimate"]]],
            fmt="o",
            color=colour,
            capsize=3,
        )
    ax.set_yticks(range(len(fish)), [k for k, _ in fish], fontsize=8)
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlabel("score, paired difference to the default cell")
    ax.set_title("Fisheries: max-sum correction", fontsize=10)
    seeds = payload["settings"]["preset"]["seeds"]
    fig.suptitle(f"Ablation: 95% intervals over {seeds} seeds (orange: excludes zero)", fontsize=10)
    fig.tight_layout()
    save(fig, path, dpi=120)
