"""Every figure of the paper, one command: ``python -m experiments.reproduce [--quick] --out DIR``.

Runs F1 (fisheries), F2 (crosswalk Pareto frontiers), F3 (training curves), F4 (policy
slices) and F5 (success against budget) into DIR, then writes ``DIR/report.md``: every figure
and, for each claim of the paper, our number beside the paper's and whether the claim holds
here. Each experiment keeps its JSON and PNG in DIR and saves every trained network under
``DIR/checkpoints``; a rerun skips whatever is finished (a killed run loses at most the sweep in
progress) and gives the same report. Compiled programs are cached in ``DIR/jax_cache`` so a
resumed run does not compile again.

Every trained network is its run's best in-program snapshot, scored again on new episodes, as
the paper's released code kept its best evaluated network (``--select best``, the default;
``--select final`` keeps each run's last network, as this project did before).

Presets: ``full`` (the paper's budgets), ``--quick`` (minutes, reduced budgets and seeds),
``--preset tiny`` (seconds of training, for tests only).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import jax

from envs_jax import crosswalk as cw
from experiments import budget, crosswalk_curves, crosswalk_pareto, fisheries_f1, policy_slices
from experiments import crosswalk_methods as cm
from experiments.common import (
    command,
    holds_out,
    machine,
    out_dir,
    positive_int,
    use_all_cores,
    write_json,
)
from experiments.training import SELECT_HELP, SELECTIONS, check_select

STAGES = ("f1", "f2", "f3", "f4", "f5")
PRESETS = ("full", "quick", "tiny")
SELECTED = {  # which network of each trained run the report's numbers are of
    "best": "Every trained network is its run's best in-program snapshot (`--select best`, as "
    "the paper's released code kept its best evaluated network), scored again on new episodes.",
    "final": "Every trained network is its run's last one (`--select final`), scored by its "
    "last in-program evaluation.",
}
TIMING = "## Timing"  # the report's last section: the only part that differs between runs


def enable_compile_cache(path: Path) -> None:
    """Persist XLA programs on disk: a resumed (or repeated) run skips their compilation.

    The XLA-internal caches stay off: their folder would enter every program's cache key and
    tie the cache to its location (measured: a copied cache missed every entry)."""
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_enable_xla_caches", "none")


@holds_out
def run(
    out: Path,
    preset: str = "full",
    configs: int | None = None,
    compile_cache: Path | None | bool = True,
    select: str = "best",
    env: str = cw.DEFAULT_ENV,
) -> Path:
    """Run (or resume) F1-F5 into ``out`` and write the report. ``compile_cache``: True for
    ``out/jax_cache``, a folder, or False. ``select``: which network of every trained run is
    kept, saved and scored (``experiments.training.SELECTIONS``). ``env``: the crosswalk
    environment preset of F2-F5 (``envs_jax.crosswalk.ENVS``)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: one of {PRESETS}")
    check_select(select)
    cw.env_facts(env)
    out.mkdir(parents=True, exist_ok=True)
    if compile_cache:
        enable_compile_cache(out / "jax_cache" if compile_cache is True else Path(compile_cache))
    log_path = out / "reproduce.json"
    log = json.loads(log_path.read_text()) if log_path.exists() else {}
    settings = {"preset": preset, "configs": configs, "select": select, "env": env}
    if any(log.get(k) != v for k, v in settings.items()):
        log = {**settings, "stages": {}}
    jobs = {
        "f1": lambda: fisheries_f1.figure(out, preset_name=preset, select=select),
        "f2": lambda: crosswalk_pareto.run(out, preset, configs, select, env),
        "f3": lambda: crosswalk_curves.run(out),
        "f4": lambda: policy_slices.run(out),
        "f5": lambda: budget.run(out, preset, select, env),
    }
    for stage in STAGES:
        entry = log["stages"].setdefault(stage, {"wall_time_s": 0.0, "done": False})
        if entry["done"]:
            continue
        print(f"== {stage} ==", flush=True)
        t0 = time.perf_counter()
        jobs[stage]()
        # Time spent over every attempt (a resumed stage adds its own share).
        entry["wall_time_s"] += time.perf_counter() - t0
        entry["done"] = True
        write_json(log_path, log)
    report = out / "report.md"
    text = render_report(out, log)
    tmp = report.with_suffix(".md.tmp")
    tmp.write_text(text)
    tmp.replace(report)
    return report


# --------------------------------------------------------------------------------------------
# The report


def _fmt(x, digits=2) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _verdict(holds: bool | None) -> str:
    return {True: "holds", False: "does not hold", None: "not measurable"}[holds]


def faster_safe(summary: dict, a: str, b: str) -> tuple[bool | None, str]:
    """Claim "a's fastest safe policy is faster than b's": (holds, by how much)."""
    ta, tb = summary[a]["fastest_safe_time"], summary[b]["fastest_safe_time"]
    if ta is None and tb is None:
        return None, "neither has a safe policy"
    if ta is None:
        return False, f"{cm.LABELS[a]} has no safe policy"
    if tb is None:
        return True, f"{cm.LABELS[b]} has no safe policy"
    return ta < tb, f"{tb - ta:+.2f} s"


def dominated_share(front_a: list, front_b: list) -> float:
    """The share of b's frontier points that some point of a's frontier weakly dominates."""
    if not front_b:
        return 1.0
    hits = 0
    for pb in front_b:
        hits += any(pa[0] <= pb[0] and pa[1] <= pb[1] for pa in front_a)
    return hits / len(front_b)


def f1_section(out: Path) -> list[str]:
    payload = json.loads((out / "fisheries.json").read_text())
    methods, paper = payload["methods"], payload["paper"]
    seeds = payload["settings"]["preset"]["seeds"]
    lines = [
        "## F1: fisheries, ten boats",
        "",
        "![F1](fisheries.png)",
        "",
        f"Score over 100 episodes; learned methods: mean ± standard error over {seeds} seeds.",
        "",
        "| policy | ours | paper | ours − paper |",
        "|---|---|---|---|",
    ]
    for name in fisheries_f1.ORDER:
        if name not in methods:
            continue
        m = methods[name]
        p = paper.get(name)
        diff = "–" if p is None else f"{m['mean'] - p:+.2f}"
        label = fisheries_f1.LABELS[name].replace("\n", " ")
        lines.append(f"| {label} | {m['mean']:.2f} ± {m['stderr']:.2f} | {_fmt(p)} | {diff} |")
    refs = payload["references"]
    lines += [
        "",
        f"DP optimum of the aggregate model: best stationary {refs['dp_stationary']:.3f}, "
        f"best time-aware {refs['dp_time_aware']:.3f}.",
        "",
        "| claim (paper) | ours | verdict |",
        "|---|---|---|",
    ]
    ms, msc, dd = (methods[k]["mean"] for k in ("max_sum", "max_sum_correction", "decomposed_dqn"))
    claims = [
        ("max-sum + correction beats max-sum (13.89 > 12.62)", msc, ms),
        ("max-sum + correction beats decomposed DQN (13.89 > 13.77)", msc, dd),
        ("decomposed DQN beats max-sum (13.77 > 12.62)", dd, ms),
    ]
    reg = methods.get("max_sum_correction_reg")
    if reg is not None:
        lam = fisheries_f1.REGULARIZATION
        claims += [
            (f"max-sum + correction (λ = {lam:g}) beats max-sum", reg["mean"], ms),
            (f"max-sum + correction (λ = {lam:g}) beats decomposed DQN", reg["mean"], dd),
        ]
    for text, a, b in claims:
        lines.append(f"| {text} | {a:.2f} vs {b:.2f} ({a - b:+.2f}) | {_verdict(a > b)} |")
    if reg is not None:
        lines += [
            "",
            "λ is the weight of the regulariser λ·mean(δ²) (spec/algorithms.md), chosen on "
            "held-out seeds 100-104 (`python -m experiments.fisheries regularization`), never "
            "on these. Each boat's correction is trained on its own reward, while its catch "
            "lowers every region's future stock: unregularised, the corrections move away "
            "from the max-sum policy during training and lose score.",
        ]
    return lines


def f2_section(out: Path) -> list[str]:
    payload = json.loads((out / "pareto.json").read_text())
    s = payload["summary"]
    preset = payload["settings"]["preset"]
    lines = [
        "## F2: crosswalk Pareto frontiers",
        "",
        "![F2](pareto.png)",
        "",
        f"{preset['configs']} sampled exploration schedules; DQN {preset['dqn']:,} samples, "
        f"single network {preset['single']:,}, corrections {preset['correction']:,} more; "
        f"{preset['episodes']} evaluation episodes per policy.",
        "",
        "| method | fastest safe time, ours (s) | its success rate | paper (s) "
        "| safe policies | fewest collisions |",
        "|---|---|---|---|---|---|",
    ]
    for name in ("dqn", "maxsum", "maxsum_correction", "maxmin", "maxmin_correction"):
        m = s[name]
        best = crosswalk_pareto.fastest_safe(payload["methods"][name]["runs"])
        success = "–" if best is None else f"{100 * best['success']:.1f}%"
        lines.append(
            f"| {cm.LABELS[name]} | {_fmt(m['fastest_safe_time'])} | {success} | "
            f"{_fmt(m['paper_fastest_safe_time'])} | {m['safe_policies']}/{m['policies']} | "
            f"{100 * m['min_crash']:.1f}% |"
        )
    lines += [
        "",
        "Safe = no collision in the evaluation episodes (the paper's criterion); the time to "
        "cross averages the successful episodes only, so a safe policy that mostly waits until "
        "the time-out shows a low success rate beside its time.",
    ]
    lines += ["", "| claim (paper) | ours | verdict |", "|---|---|---|"]
    for a, b, paper in (
        ("maxsum_correction", "maxsum", "9.84 < 10.06"),
        ("maxmin_correction", "maxmin", "8.38 < 9.65"),
        ("maxsum_correction", "dqn", "9.84 < 10.70"),
        ("maxmin_correction", "dqn", "8.38 < 10.70"),
        ("maxmin", "dqn", "9.65 < 10.70"),
    ):
        holds, by = faster_safe(s, a, b)
        best = crosswalk_pareto.fastest_safe(payload["methods"][a]["runs"])
        if best is not None and best["success"] < 0.9:
            by += f" (its policy crosses in {100 * best['success']:.1f}% of the episodes)"
        lines.append(
            f"| fastest safe {cm.LABELS[a]} faster than {cm.LABELS[b]} ({paper}) | {by} | "
            f"{_verdict(holds)} |"
        )
    fronts = {k: [tuple(f["point"]) for f in v["frontier"]] for k, v in s.items()}
    for a, b in (
        ("maxsum_correction", "maxsum"),
        ("maxsum_correction", "dqn"),
        ("maxmin_correction", "maxmin"),
        ("maxmin_correction", "dqn"),
    ):
        share = dominated_share(fronts[a], fronts[b])
        lines.append(
            f"| {cm.LABELS[a]} frontier dominates {cm.LABELS[b]}'s (paper: yes) | "
            f"{100 * share:.0f}% of its points dominated | {_verdict(share == 1.0)} |"
        )
    lines += [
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


def f3_section(out: Path) -> list[str]:
    payload = json.loads((out / "curves.json").read_text())
    lines = [
        "## F3: crosswalk training curves",
        "",
        "![F3](curves.png)",
        "",
        "| method | policy (config) | collisions stay ≤ 1% from (samples) | paper |",
        "|---|---|---|---|",
    ]
    paper = {"dqn": "300k+", "maxsum_correction": "~100k", "maxmin_correction": "~100k"}
    for name, c in payload["methods"].items():
        tag = f"{c['config']}" + ("" if c["safe"] else " (no safe policy)")
        at = c["settles_below_1pct_at"]
        lines.append(
            f"| {cm.LABELS[name]} | {tag} | {'never' if at is None else f'{at:,}'} | "
            f"{paper[name]} |"
        )
    dqn_at = payload["methods"]["dqn"]["settles_below_1pct_at"]
    lines += ["", "| claim (paper) | ours | verdict |", "|---|---|---|"]
    for name in ("maxsum_correction", "maxmin_correction"):
        at = payload["methods"][name]["settles_below_1pct_at"]
        if at is None:
            holds, text = False, "never settles"
        elif dqn_at is None:
            holds, text = True, f"{at:,} vs DQN never"
        else:
            holds, text = at < dqn_at, f"{at:,} vs {dqn_at:,}"
        lines.append(
            f"| {cm.LABELS[name]} reaches near-zero collisions sooner than DQN | {text} | "
            f"{_verdict(holds)} |"
        )
    return lines


def f4_section(out: Path) -> list[str]:
    payload = json.loads((out / "slices.json").read_text())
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


def f5_section(out: Path) -> list[str]:
    payload = json.loads((out / "budget.json").read_text())
    curves = payload["curves"]
    preset = payload["settings"]["preset"]
    budgets = preset["budgets"]
    lines = [
        "## F5: success rate against training budget",
        "",
        "![F5](budget.png)",
        "",
        f"Success rate (%), mean ± standard error over {preset['seeds']} seeds; the correction "
        f"uses {preset['correction']:,} samples, the rest pre-trains the single network.",
        "",
        "| method | " + " | ".join(f"{b // 1000}k" for b in budgets) + " |",
        "|---|" + "---|" * len(budgets),
    ]
    for name, c in curves.items():
        cells = " | ".join(
            f"{100 * m:.1f} ± {100 * e:.1f}" for m, e in zip(c["mean"], c["stderr"], strict=True)
        )
        lines.append(f"| {cm.LABELS[name]} | {cells} |")
    mean = {k: dict(zip(c["budgets"], c["mean"], strict=True)) for k, c in curves.items()}
    low = [b for b in budgets if b <= 200_000] or budgets[:1]
    lines += ["", "| claim (paper) | ours | verdict |", "|---|---|---|"]
    low_text = ", ".join(f"{b // 1000}k" for b in low)
    for name in ("maxmin_correction", "vdn"):
        wins = sum(mean[name][b] > mean["dqn"][b] for b in low)
        lines.append(
            f"| {cm.LABELS[name]} above DQN at low budgets ({low_text}) "
            f"| {wins}/{len(low)} budgets | {_verdict(wins == len(low))} |"
        )
    wins = sum(mean["maxmin_correction"][b] > mean["vdn"][b] for b in budgets)
    lines.append(
        f"| correction above VDN in most budgets | {wins}/{len(budgets)} | "
        f"{_verdict(wins > len(budgets) / 2)} |"
    )
    se = {k: sum(c["stderr"]) / len(c["stderr"]) for k, c in curves.items()}
    smallest = min(se, key=se.get)
    lines.append(
        "| the correction has the smallest standard error | mean s.e. "
        + ", ".join(f"{cm.LABELS[k]} {100 * v:.1f}" for k, v in se.items())
        + f" | {_verdict(smallest == 'maxmin_correction')} |"
    )
    return lines


def render_report(out: Path, log: dict) -> str:
    lines = [
        "# dcjax: reproduction of Bouton et al., decomposition methods with deep corrections",
        "",
        f"Preset `{log['preset']}`. Our numbers are measured in this project's environments, "
        "beside the paper's (measured in theirs); nothing is tuned to match. Collision and "
        "success rates and times to cross are on the crosswalk evaluation configuration.",
        "",
        SELECTED[log.get("select", "final")],
        "",
    ]
    for section in (f1_section, f2_section, f3_section, f4_section, f5_section):
        lines += section(out) + [""]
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


@command
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.reproduce",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=out_dir, required=True)
    parser.add_argument("--quick", action="store_true", help="the quick preset (minutes)")
    parser.add_argument("--preset", choices=PRESETS, default=None, help="overrides --quick")
    parser.add_argument("--configs", type=positive_int, default=None, help="F2 schedules")
    parser.add_argument("--select", choices=SELECTIONS, default="best", help=SELECT_HELP)
    parser.add_argument(
        "--compile-cache",
        type=Path,
        default=None,
        help="where compiled programs are kept (default DIR/jax_cache)",
    )
    parser.add_argument(
        "--no-compile-cache", action="store_true", help="do not keep compiled programs"
    )
    parser.add_argument("--env", choices=sorted(cw.ENVS), default=cw.DEFAULT_ENV, help=cw.ENV_HELP)
    args = parser.parse_args(argv)
    preset = args.preset or ("quick" if args.quick else "full")
    t0 = time.perf_counter()
    cache = False if args.no_compile_cache else (args.compile_cache or True)
    report = run(args.out, preset, args.configs, cache, args.select, args.env)
    print(f"wrote {report} ({time.perf_counter() - t0:.0f} s in this invocation)")


if __name__ == "__main__":
    use_all_cores()
    main()
