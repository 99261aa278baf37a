"""The report of a full reproduction (``DIR/report.md``): for every figure its numbers beside the
paper's, the claims of the paper with their verdicts (:mod:`experiments.claims`), the methods
beyond the paper, the ablation's effects where its results are beside the report, and the
timing. Rendered from the experiments' results files alone, so a finished run's report can be
rendered again without training (``experiments.reproduce`` does it after every run).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from dcjax import stats
from experiments import (
    ablation_report,
    claims,
    crosswalk_pareto,
    fisheries_f1_figure,
)
from experiments import crosswalk_methods as cm
from experiments.common import (
    machine,
    read_json,
)
from experiments.frontier import SAFE, fastest_safe
from experiments.report_claims import (
    ext_claims,
    f1_claims,
    f2_claims,
    f3_claims,
    f5_claims,
)

SELECTED = {  # which network of each trained run the report's numbers are of
    "best": "Every trained network is its run's best in-program snapshot (`--select best`, as "
    "the paper's released code kept its best evaluated network), scored again on new episodes.",
    "final": "Every trained network is its run's last one (`--select final`), scored by its "
    "last in-program evaluation.",
}
TIMING = "## Timing"  # the report's last section: the only part that differs between runs
VERDICTS = (
    "Each claim is judged by the 95% interval of the quantity it states (dcjax.stats): it "
    "**holds** when the interval excludes the opposite, **does not hold** when it excludes "
    "the claim, and is **inconclusive** at this seed count otherwise; a comparison whose "
    "reference has no qualifying policy is **not measurable**."
)
SMOKE = (
    "**Smoke check.** This is not the full preset: its budgets and seed counts are too small "
    "for its verdicts to say anything about the paper's claims; they show that the pipeline "
    "runs. Read the full preset's report for verdicts."
)


def _fmt(x, digits=2) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _claims_table(claims_list: list[claims.Claim], smoke: bool) -> list[str]:
    return [*claims.HEADER, *(c.row(smoke) for c in claims_list)]


def f1_section(out: Path, smoke: bool = False) -> list[str]:
    payload = read_json(out / "fisheries.json")
    methods, paper = payload["methods"], payload["paper"]
    seeds = payload["settings"]["preset"]["seeds"]
    lines = [
        "## F1: fisheries, ten boats",
        "",
        "![F1](fisheries.png)",
        "",
        f"Score over 100 episodes; learned methods: mean over {seeds} seeds with its 95% "
        "bootstrap interval.",
        "",
        "| policy | ours | paper | ours − paper |",
        "|---|---|---|---|",
    ]
    for name in fisheries_f1_figure.ORDER:
        if name not in methods or name in fisheries_f1_figure.TIME_AWARE:  # their own table below
            continue
        m = methods[name]
        p = paper.get(name)
        diff = "–" if p is None else f"{m['mean'] - p:+.2f}"
        label = fisheries_f1_figure.LABELS[name].replace("\n", " ")
        if len(m.get("scores", [])) > 1:
            ci = stats.mean_interval(m["scores"])
            ours = f"{ci.estimate:.2f} [{ci.low:.2f}, {ci.high:.2f}]"
        else:
            ours = f"{m['mean']:.2f} ± {m['stderr']:.2f}"
        lines.append(f"| {label} | {ours} | {_fmt(p)} | {diff} |")
    refs = payload["references"]
    lines += [
        "",
        f"DP optimum of the aggregate model: best stationary {refs['dp_stationary']:.3f}, "
        f"best time-aware {refs['dp_time_aware']:.3f}.",
        "",
        "Claims: the paired difference of per-seed scores (the first minus the second).",
        "",
        *_claims_table(f1_claims(payload), smoke),
    ]
    time_aware = [m for m in fisheries_f1_figure.TIME_AWARE if m in methods]
    if time_aware:
        lines += [
            "",
            "Beyond the paper, with the season observed (`time_aware=True`, each boat's local "
            "value on its region and the season, the horizon learned as a termination since "
            "it is then part of the state), against the time-aware DP optimum "
            f"{refs['dp_time_aware']:.2f}:",
            "",
            "| policy | score | % of the time-aware optimum | its stationary counterpart |",
            "|---|---|---|---|",
        ]
        for name in time_aware:
            m = methods[name]
            ci = stats.mean_interval(m["scores"])
            pct = stats.mean_interval(m["percent_of_time_aware_optimum"])
            base = methods.get(name.removeprefix("ta_"))
            lines.append(
                f"| {fisheries_f1_figure.LABELS[name].replace(chr(10), ' ')} | "
                f"{ci.estimate:.2f} [{_fmt(ci.low)}, {_fmt(ci.high)}] | "
                f"{pct.estimate:.1f} [{_fmt(pct.low, 1)}, {_fmt(pct.high, 1)}] | "
                f"{'–' if base is None else _fmt(base['mean'])} |"
            )
    if "max_sum_correction_reg" in methods:
        lines += [
            "",
            "λ is the weight of the regulariser λ·mean(δ²) (spec/algorithms.md), chosen on "
            "held-out seeds 100-104 (`python -m experiments.fisheries regularization`), never "
            "on these.",
        ]
    return lines


def f2_section(out: Path, smoke: bool = False) -> list[str]:
    payload = read_json(out / "pareto.json")
    s = payload["summary"]
    preset = payload["settings"]["preset"]
    per = preset.get("schedule_seeds", 1)
    timeout_s = payload["settings"].get("timeout_s", 50.0)
    lines = [
        "## F2: crosswalk Pareto frontiers",
        "",
        "![F2](pareto.png)",
        "",
        f"{preset['configs']} sampled exploration schedules, {per} seed(s) each (each run a "
        f"point); DQN {preset['dqn']:,} samples, single network {preset['single']:,}, "
        f"corrections {preset['correction']:,} more; {preset['episodes']} evaluation episodes "
        "per policy.",
        "",
        "| method | fastest safe time (s) | with time-outs (s) | its run | safe policies "
        "| paper's criterion: fastest (s), policies | paper (s) | fewest collisions |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in ("dqn", "maxsum", "maxsum_correction", "maxmin", "maxmin_correction"):
        m = s[name]
        best = fastest_safe(payload["methods"][name]["runs"])
        run = "–" if best is None else f"schedule {best['config']}, seed {best['seed']}"
        lines.append(
            f"| {cm.LABELS[name]} | {_fmt(m['fastest_safe_time'])} | "
            f"{_fmt(m.get('fastest_safe_time_with_timeouts'))} | {run} | "
            f"{m['safe_policies']}/{m['policies']} | "
            f"{_fmt(m.get('fastest_paper_safe_time'))}, "
            f"{m.get('paper_safe_policies', '–')}/{m['policies']} | "
            f"{_fmt(m['paper_fastest_safe_time'])} | {100 * m['min_crash']:.1f}% |"
        )
    lines += [
        "",
        f"Safe = no collision in the evaluation episodes and at least "
        f"{100 * SAFE:.0f}% success; the paper's criterion (no collision "
        "only) is shown beside it. The time to cross averages the successful episodes (the "
        "paper's way); \"with time-outs\" counts every timed-out episode at the time-out's "
        f"{timeout_s:g} s.",
        "",
        "Claims: the fastest safe time of the reference minus the claimed method's, the "
        "fastest chosen again in every resample of the runs (seeds resampled within each "
        "schedule); frontier dominance as the share of the reference's frontier points "
        "dominated, resampled the same way.",
        "",
        *_claims_table(f2_claims(payload), smoke),
        "",
        "Best hyperparameters (exploration fraction / final ε of the fastest safe policy):",
        "",
        "| method | ours | paper |",
        "|---|---|---|",
    ]
    for name in ("dqn", "maxmin_correction", "maxsum_correction", "maxsum", "maxmin"):
        hp = s[name]["best_hparams"]
        ours = "–" if hp is None else f"{hp['exploration_fraction']:.2f} / {hp['eps_end']:.3f}"
        p = crosswalk_pareto.PAPER_BEST_HPARAMS.get(name)
        lines.append(
            f"| {cm.LABELS[name]} | {ours} | {'–' if p is None else f'{p[0]:.2f} / {p[1]:.2f}'} |"
        )
    return lines


def f3_section(out: Path, smoke: bool = False) -> list[str]:
    payload = read_json(out / "curves.json")
    lines = [
        "## F3: crosswalk training curves",
        "",
        "![F3](curves.png)",
        "",
        "Near-zero collisions: collisions ≤ 1% and success ≥ 95% from that evaluation on.",
        "",
        "| method | policy shown (schedule, seed) | settles from (samples) | runs that settle | "
        "paper |",
        "|---|---|---|---|---|",
    ]
    paper = {"dqn": "300k+", "maxsum_correction": "~100k", "maxmin_correction": "~100k"}
    for name, c in payload["methods"].items():
        tag = f"{c['config']}, {c.get('seed', c['config'])}" + (
            "" if c["safe"] else " (no safe policy)"
        )
        at = c["settles_below_1pct_at"]
        per_run = c.get("settles_per_run", [])
        settled = sum(x is not None for x in per_run)
        lines.append(
            f"| {cm.LABELS[name]} | {tag} | {'never' if at is None else f'{at:,}'} | "
            f"{settled}/{len(per_run)} | {paper.get(name, '–')} |"
        )
    lines += [
        "",
        "Claims: over all runs of F2, the mean samples until they settle (DQN's minus the "
        "correction's, thousands), a run that never settles counted at the shorter budget.",
        "",
        *_claims_table(f3_claims(payload), smoke),
    ]
    return lines


def f4_section(out: Path) -> list[str]:
    payload = read_json(out / "slices.json")
    accels = payload["settings"]["accelerations"]
    lines = [
        "## F4: policy slices",
        "",
        "![F4](slices.png)",
        "",
        "| policy | " + " | ".join(f"{a:+g} m/s²" for a in accels) + " |",
        "|---|" + "---|" * len(accels),
    ]
    for name, m in payload["methods"].items():
        shares = " | ".join(f"{100 * m['action_share'][f'{a:g}']:.0f}%" for a in accels)
        lines.append(f"| {cm.LABELS[name]} | {shares} |")
    return lines


def ext_section(out: Path, smoke: bool = False) -> list[str]:
    pareto = read_json(out / "pareto.json")
    if "controller_correction" not in pareto["methods"]:
        return []
    budget_path = out / "budget.json"
    budget_payload = read_json(budget_path) if budget_path.exists() else None
    s = pareto["summary"]
    samples = pareto["methods"]["controller_correction"]["runs"][0].get("evaluation_samples")
    lines = [
        "## Beyond the paper: correcting the rule-based controller",
        "",
        "The paper proposes, without showing it, a low-fidelity value from an existing "
        "controller. Here the rule-based controller "
        "(`envs_jax.crosswalk_controller.RuleBasedController`, its settings untouched) is "
        "evaluated by TD policy evaluation on the 4-step history "
        f"({samples:,} samples per run in F2, from its own episodes with 10% random actions; "
        "`dcjax.policy_evaluation`), and that Q^pi is corrected like the decompositions. "
        "The greedy policy of Q^pi alone is one policy-improvement step on the controller. "
        + (
            ""
            if budget_payload is None
            else "In F5, a correction's budget B counts the policy evaluation's B − "
            f"{budget_payload['settings']['preset']['correction']:,} samples."
        ),
        "",
        "| method | fastest safe time (s) | with time-outs (s) | safe policies | "
        "fewest collisions | mean collisions | mean success |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in ("controller", "controller_qpi", "controller_correction"):
        m, rs = s[name], pareto["methods"][name]["runs"]
        lines.append(
            f"| {cm.LABELS[name]} | {_fmt(m['fastest_safe_time'])} | "
            f"{_fmt(m.get('fastest_safe_time_with_timeouts'))} | "
            f"{m['safe_policies']}/{m['policies']} | {100 * m['min_crash']:.1f}% | "
            f"{100 * np.mean([r['crash'] for r in rs]):.2f}% | "
            f"{100 * np.mean([r['success'] for r in rs]):.1f}% |"
        )
    lines += [
        "",
        f"The controller is one fixed policy: its {len(pareto['methods']['controller']['runs'])} "
        f"rows are as many draws of {pareto['settings']['preset']['episodes']} new episodes, so "
        "its spread is the episodes' noise alone.",
        "",
        *_claims_table(ext_claims(pareto, budget_payload), smoke),
    ]
    return lines


def f5_section(out: Path, smoke: bool = False) -> list[str]:
    payload = read_json(out / "budget.json")
    curves = payload["curves"]
    preset = payload["settings"]["preset"]
    budgets = preset["budgets"]
    lines = [
        "## F5: success rate against training budget",
        "",
        "![F5](budget.png)",
        "",
        f"Success rate (%), mean over {preset['seeds']} seeds [95% bootstrap interval]; the "
        f"correction uses {preset['correction']:,} samples, the rest pre-trains the single "
        "network.",
        "",
        "| method | " + " | ".join(f"{b // 1000}k" for b in budgets) + " |",
        "|---|" + "---|" * len(budgets),
    ]
    for name, c in curves.items():
        low, high = c.get("low", c["mean"]), c.get("high", c["mean"])
        cells = " | ".join(
            f"{100 * m:.1f} [{_fmt(100 * lo, 1)}, {_fmt(100 * hi, 1)}]"
            for m, lo, hi in zip(c["mean"], low, high, strict=True)
        )
        lines.append(f"| {cm.LABELS[name]} | {cells} |")
    lines += [
        "",
        "Claims: at each budget the paired difference of per-seed success rates (seeds "
        "shared); a claim over several budgets combines their verdicts as its text says.",
        "",
        *_claims_table(f5_claims(payload), smoke),
    ]
    return lines


ABLATION_METRICS = (
    ("success", "success", 100.0, 1, " pts"),
    ("crash", "collisions", 100.0, 2, " pts"),
    ("time_to_cross", "time to cross", 1.0, 2, " s"),
    ("safe", "safe seeds", 100.0, 0, " pts"),
)


def ablation_section(out: Path) -> list[str]:
    """ "What each difference from the paper does", from ``out/ablation.json`` (the full
    ablation's results copied beside the report): every factor's paired effect on every
    method and metric, with its interval, the ones whose interval excludes zero in bold."""
    path = out / "ablation.json"
    if not path.exists():
        return []
    payload = read_json(path)
    summary, preset = payload["summary"], payload["settings"]["preset"]
    lines = [
        "## What each difference from the paper does",
        "",
        f"From the ablation (`experiments.ablation`, preset `{payload['settings']['preset_name']}`"
        f", {preset['seeds']} seeds per cell, base seed {preset.get('base_seed', 0)}; its "
        "tables: `ablation.md`). Each cell changes one factor from the default (the paper's "
        "environment and method); Δ is the paired difference to the default cell's same method "
        "(same seeds; a correction factor on the same frozen single network), mean [95% "
        "interval]; **bold** where the interval excludes zero. `earlier` is every factor as "
        "this project had it before.",
        "",
        "| factor | method | " + " | ".join(f"Δ {name}" for _, name, *_ in ABLATION_METRICS) + " |",
        "|---|---|" + "---|" * len(ABLATION_METRICS),
    ]
    shared = ablation_report.crosswalk_sweeps("default")
    for cell, methods in summary["crosswalk"].items():
        if cell == "default":
            continue
        own = ablation_report.crosswalk_sweeps(cell)
        for method, row in methods.items():
            if own.get(method) == shared.get(method):  # the default's own runs: Δ = 0
                continue
            cells = []
            for key, _, scale, digits, unit in ABLATION_METRICS:
                d = row.get(f"{key}_vs_default")
                if d is None:
                    cells.append("–")
                    continue
                e, lo, hi = (scale * d[k] for k in ("estimate", "low", "high"))
                text = f"{e:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]{unit}"
                cells.append(f"**{text}**" if d["excludes_zero"] else text)
            lines.append(f"| {cell} | {cm.LABELS.get(method, method)} | {' | '.join(cells)} |")
    fish = summary.get("fisheries", {})
    if fish:
        lines += ["", "| fisheries factor | Δ score (max-sum + correction) |", "|---|---|"]
        for cell, row in fish.items():
            d = row.get("score_vs_default")
            if cell == "default" or d is None:
                continue
            text = f"{d['estimate']:+.2f} [{d['low']:+.2f}, {d['high']:+.2f}]"
            lines.append(f"| {cell} | {f'**{text}**' if d['excludes_zero'] else text} |")
    moved = [
        f"{cell} ({cm.LABELS.get(method, method)}, {name})"
        for cell, methods in summary["crosswalk"].items()
        for method, row in methods.items()
        for key, name, *_ in ABLATION_METRICS
        if (row.get(f"{key}_vs_default") or {}).get("excludes_zero")
    ]
    still = [
        cell
        for cell, methods in summary["crosswalk"].items()
        if cell != "default"
        and not any(
            (row.get(f"{key}_vs_default") or {}).get("excludes_zero")
            for row in methods.values()
            for key, *_ in ABLATION_METRICS
        )
    ]
    lines += [
        "",
        "Crosswalk effects whose interval excludes zero: "
        + ("; ".join(moved) if moved else "none")
        + ". Factors with no such effect on any method and metric: "
        + (", ".join(still) if still else "none")
        + ".",
    ]
    return lines


def render_report(out: Path, log: dict) -> str:
    lines = [
        "# dcjax: reproduction of Bouton et al., decomposition methods with deep corrections",
        "",
        f"Preset `{log['preset']}`, crosswalk environment `{log.get('env', 'released_2019')}`, "
        f"base seed {log.get('base_seed', 0)}. Our numbers are measured in this project's "
        "environments, beside the paper's (measured in theirs); nothing is tuned to match. "
        "Collision and success rates and times to cross are on the crosswalk evaluation "
        "configuration.",
        "",
        SELECTED[log.get("select", "final")],
        "",
        VERDICTS,
        "",
    ]
    smoke = log["preset"] != "full"
    if smoke:
        lines += [SMOKE, ""]
    for section in (f1_section, f2_section, f3_section, f5_section, ext_section):
        lines += section(out, smoke) + [""]
    lines += f4_section(out) + [""]
    if ablation := ablation_section(out):
        lines += ablation + [""]
    total = sum(e["wall_time_s"] for e in log["stages"].values())
    lines += [
        TIMING,
        "",
        "| stage | wall time (s) |",
        "|---|---|",
        *(f"| {k.upper()} | {e['wall_time_s']:.0f} |" for k, e in log["stages"].items()),
        f"| total | {total:.0f} |",
        "",
        f"Machine: {json.dumps(machine())}",
        "",
    ]
    return "\n".join(lines)
