"""What each difference from the paper does: ``python -m experiments.ablation --out DIR
[--quick | --preset tiny] [--seeds N]``.

One *default* cell (the paper's environment and method, shared/spec/algorithms.md), one cell per
factor that changes that factor alone, and the *earlier* cell with every factor as this project
had it before (it should reproduce the committed ``released_2019`` results in distribution).

Crosswalk factors (:data:`CROSSWALK_CELLS`): the environment preset, the time-out terminal
or bootstrapped, ``fuse_slots`` (max-sum only), the correction's ``delta_init`` and its
weight w. Every cell trains the single-pedestrian network, evaluates its max-sum and max-min
decompositions and trains both corrections on top of it, plus DQN where the environment (or
how the learner sees it) changes; the paper's budgets and best schedules; everything scored on
the evaluation configuration of the cell's own environment. Cells that share an environment
share its single networks and DQN runs, seed by seed, so a correction factor's difference to
the default is paired on the same frozen network.

Fisheries factors (:data:`FISHERIES_CELLS`): the corrections' reward (``global_sum``,
``global_mean``, ``individual``), ``delta_init`` and the regulariser's lambda (0 or the chosen
value); every cell corrects the same seed's single-boat network.

Per cell and method: success, collision and time-out rates, the time to cross, the share of
seeds whose policy is collision-free with >= 99% success (crosswalk) or the score (fisheries),
each as the mean over seeds with a 95% bootstrap interval, and the paired difference to the
default cell. Writes ``DIR/ablation.json`` after every sweep (a rerun resumes), then
``DIR/ablation.md`` and ``DIR/ablation.png``. The seed count is the preset's, fixed before any
run (``--seeds`` is for users; committed runs use the preset).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dcjax import checkpoint, distributed, dqn, stats, sweep  # noqa: E402
from dcjax.networks import zero_params  # noqa: E402
from envs_jax.fisheries import Fisheries, multi_boat  # noqa: E402
from experiments import crosswalk_methods as cm  # noqa: E402
from experiments import (
    fisheries_f1,  # noqa: E402
    plotting,  # noqa: E402
)
from experiments import fisheries_methods as fm  # noqa: E402
from experiments.common import (
    command,
    holds_out,
    join_processes,
    machine,
    non_negative_int,
    out_dir,
    positive_int,
    read_json,  # noqa: E402
    shifted_seeds,
    use_all_cores,
    write_json,
    write_text,
)
from experiments.crosswalk_problem import chosen_metrics  # noqa: E402
from experiments.training import discard_state, run_sweep, train_and_save  # noqa: E402

PRESETS = {
    "full": {
        "seeds": 10,
        "single": 500_000,
        "correction": 500_000,
        "dqn": 1_000_000,
        "eval_every": 20_000,
        "episodes": 1000,
        "learner": {},
        "fisheries": "full",
    },
    "quick": {
        "seeds": 3,
        "single": 100_000,
        "correction": 60_000,
        "dqn": 200_000,
        "eval_every": 20_000,
        "episodes": 1000,
        "learner": {},
        "fisheries": "quick",
    },
    "tiny": {  # for tests: seconds of training
        "seeds": 2,
        "single": 6_000,
        "correction": 2_000,
        "dqn": 6_000,
        "eval_every": 2_000,
        "episodes": 50,
        "learner": {"train_start": 500, "buffer_size": 8_000, "target_update": 1_000},
        "num_envs": 4,
        "fisheries": "tiny",
        # Compiling is most of a tiny run (4.5 min with the earlier cell as well): the default
        # and one factor of the method (w, which shares the default's programs), one fisheries
        # factor. The environment factors' code path is the default's with another env.
        "cells": ["default", "w=0.1"],
        "fisheries_cells": ["default", "delta_init=zero"],
    },
}
# The paper's best schedules (exploration fraction, final epsilon), as F5 uses them.
SCHEDULES = {
    "single": (0.5, 0.01),
    "dqn": (0.5, 0.01),
    "maxsum_correction": (0.2, 0.0),
    "maxmin_correction": (0.0, 0.01),
}


@dataclasses.dataclass(frozen=True)
class CrosswalkCell:
    """One setting of every crosswalk factor."""

    env: str = "paper"
    timeout_terminal: bool = False
    fuse_slots: str = "all"
    delta_init: str = "random"
    weight: float = 1.0

    @property
    def learning(self) -> str:
        """The single networks and DQN runs a cell shares with every cell of the same key."""
        return f"{self.env}{'_terminal' if self.timeout_terminal else ''}"

    @property
    def correction(self) -> cm.CorrectionSettings:
        return cm.CorrectionSettings(self.weight, self.delta_init, self.fuse_slots)

    @property
    def fusions(self) -> tuple[str, ...]:
        # Under max-min the two fuse_slots levels give the same values: max-sum only.
        return ("maxsum",) if self.fuse_slots != "all" else ("maxsum", "maxmin")


CROSSWALK_CELLS = {
    "default": CrosswalkCell(),
    "env=released_2019": CrosswalkCell(env="released_2019"),
    "timeout_terminal": CrosswalkCell(timeout_terminal=True),
    "fuse_slots=seen_plus_one": CrosswalkCell(fuse_slots="seen_plus_one"),
    "delta_init=zero": CrosswalkCell(delta_init="zero"),
    "w=0.1": CrosswalkCell(weight=0.1),
    "earlier": CrosswalkCell(env="released_2019", delta_init="zero", weight=0.1),
}


@dataclasses.dataclass(frozen=True)
class FisheriesCell:
    reward: str = "global_sum"
    delta_init: str = "random"
    lam: float = 0.0

    @property
    def correction(self) -> fm.CorrectionSettings:
        return fm.CorrectionSettings(self.reward, self.delta_init)


FISHERIES_CELLS = {
    "default": FisheriesCell(),
    "reward=global_mean": FisheriesCell(reward="global_mean"),
    "reward=individual": FisheriesCell(reward="individual"),
    "delta_init=zero": FisheriesCell(delta_init="zero"),
    f"lambda={fisheries_f1.REGULARIZATION:g}": FisheriesCell(lam=fisheries_f1.REGULARIZATION),
    "earlier": FisheriesCell(reward="individual", delta_init="zero"),
}
CROSSWALK_METRICS = ("success", "crash", "timeout", "time_to_cross", "safe")


def crosswalk_cells(preset: dict) -> list[str]:
    """The crosswalk cells a preset runs (every one unless it lists some)."""
    return preset.get("cells", list(CROSSWALK_CELLS))


def fisheries_cells(preset: dict) -> list[str]:
    return preset.get("fisheries_cells", list(FISHERIES_CELLS))


# The ablation draws its seeds under base seed 1, clear of ``experiments.reproduce``'s base
# seed 0: its default cell is then a second, independent draw of the claims the full run
# measures (#8's verdict-stability table).
BASE_SEED = 1


def preset_for(name: str, seeds: int | None = None, base_seed: int = BASE_SEED) -> dict:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: one of {sorted(PRESETS)}")
    preset = json.loads(json.dumps(PRESETS[name]))
    if seeds is not None:
        preset["seeds"] = seeds
    shifted_seeds(base_seed, preset["seeds"])  # refuses a bad base seed
    return {**preset, "select": "best", "base_seed": base_seed}


def _safe(m: dict) -> float:
    return float(m["crash"] == 0 and m["success"] >= 0.99)


# --------------------------------------------------------------------------------------------
# Training


@holds_out
def run(
    out: Path, preset_name: str = "full", seeds: int | None = None, base_seed: int = BASE_SEED
) -> dict:
    """Run (or resume) every cell; returns the payload of ``ablation.json``."""
    preset = preset_for(preset_name, seeds, base_seed)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "ablation.json"
    done: dict = {}
    if path.exists():
        old = read_json(path)
        if old.get("settings", {}).get("preset") == preset:
            done = old["sweeps"]
        else:
            print(f"{path}: written with other settings; starting over")
    run_seeds = shifted_seeds(base_seed, preset["seeds"])
    settings = [{"seed": s} for s in run_seeds]
    tags = [f"seed{s}" for s in run_seeds]
    t_start = time.perf_counter()

    def save():
        payload = {
            "sweeps": done,
            "summary": summarise(done, preset),
            "settings": {
                "preset": preset,
                "preset_name": preset_name,
                "crosswalk_cells": {k: dataclasses.asdict(c) for k, c in CROSSWALK_CELLS.items()},
                "fisheries_cells": {k: dataclasses.asdict(c) for k, c in FISHERIES_CELLS.items()},
                "schedules": SCHEDULES,
                "machine": machine(),
            },
        }
        write_json(path, payload)
        return payload

    def learned(name, method, trainer, samples, hp, eval_params, network, extra=None):
        """Train one sweep of the seeds, keep each run's best snapshot scored on new episodes,
        save the networks; record the per-seed metrics under ``name``."""
        t0 = time.perf_counter()
        score = lambda r: chosen_metrics(
            r, trainer, eval_params, "best", preset["episodes"], hp, base_seed
        )
        trained = train_and_save(
            trainer, run_seeds, hp, settings, out, name, network, score, extra, tags, mode="vmap"
        )
        scored, paths = trained.scores, trained.checkpoints
        done[name] = {
            "method": method,
            "samples": samples,
            "per_seed": [{**m, "safe": _safe(m)} for m in scored],
            "checkpoints": [str(Path(p).relative_to(out)) for p in paths],
            "wall_time_s": time.perf_counter() - t0,
        }
        save()
        discard_state(out, name)

    single_model, _ = cm.single_model()
    blank = zero_params(single_model)

    for cell_name in crosswalk_cells(preset):
        cell = CROSSWALK_CELLS[cell_name]
        env, key = cell.env, cell.learning
        config = lambda n: cm.learner_config({**preset, "env": env}, n)  # noqa: B023
        # The single networks of this environment (shared by every cell with the same key).
        single_name = f"single_{key}"
        if single_name not in done:
            trainer = cm.trainer(
                "single",
                config(preset["single"]),
                None,
                env,
                timeout_terminal=cell.timeout_terminal,
            )
            hp = sweep.stack([cm.hparams(*SCHEDULES["single"])] * len(run_seeds))
            _, network = cm.model("single", None, env)
            learned(
                single_name,
                "single",
                trainer,
                preset["single"],
                hp,
                cm.evaluation_params("single", env),
                network,
            )
        lo = [checkpoint.restore(out / p, blank)[0] for p in done[single_name]["checkpoints"]]
        frozen = [{"lo_checkpoint": Path(p).name} for p in done[single_name]["checkpoints"]]
        # The decompositions alone, no training on the full problem.
        for fusion in cell.fusions:
            name = f"{fusion}_{key}_{cell.fuse_slots}"
            if name in done:
                continue
            t0 = time.perf_counter()
            fuse = cm.FUSIONS[fusion]
            evaluate = cm.decomposition_evaluator(fuse, preset["episodes"], env, cell.fuse_slots)
            per_seed = []
            for seed, lo_i in zip(run_seeds, lo, strict=True):
                m = evaluate(jax.random.fold_in(jax.random.key(7), seed), lo_i)
                per_seed.append({**m, "safe": _safe(m)})
            done[name] = {
                "method": fusion,
                "samples": preset["single"],
                "per_seed": per_seed,
                "wall_time_s": time.perf_counter() - t0,
            }
            save()
        # The corrections of this cell.
        for fusion in cell.fusions:
            method = f"{fusion}_correction"
            name = f"{method}_{cell_name}"
            if name in done:
                continue
            trainer = cm.trainer(
                method,
                config(preset["correction"]),
                blank,
                env,
                cell.correction,
                cell.timeout_terminal,
            )
            hp = sweep.stack([cm.hparams(*SCHEDULES[method], lo_i, cell.correction) for lo_i in lo])
            _, network = cm.model(method, lo[0], env, cell.correction)
            learned(
                name,
                method,
                trainer,
                preset["correction"],
                hp,
                cm.evaluation_params(method, env),
                network,
                frozen,
            )
        # DQN, once per environment.
        dqn_name = f"dqn_{key}"
        if dqn_name not in done:
            trainer = cm.trainer(
                "dqn", config(preset["dqn"]), None, env, timeout_terminal=cell.timeout_terminal
            )
            hp = sweep.stack([cm.hparams(*SCHEDULES["dqn"])] * len(run_seeds))
            _, network = cm.model("dqn", None, env)
            learned(
                dqn_name,
                "dqn",
                trainer,
                preset["dqn"],
                hp,
                cm.evaluation_params("dqn", env),
                network,
            )

    fisheries(out, preset, done, run_seeds, save)
    payload = save()
    payload["wall_time_s"] = time.perf_counter() - t_start
    write_md(payload, out / "ablation.md")
    plot(payload, out / "ablation.png")
    return payload


def fisheries(out: Path, preset: dict, done: dict, run_seeds: list[int], save) -> None:
    """The fisheries cells: one single-boat network per seed, each cell's corrections on it."""
    f1 = {**fisheries_f1.PRESETS[preset["fisheries"]], "select": "best"}
    num_envs = f1.get("num_envs", fisheries_f1.NUM_ENVS)
    todo = [k for k in fisheries_cells(preset) if f"fisheries_{k}" not in done]
    if not todo:
        return
    _, _, single_params, _ = fisheries_f1.single_networks(
        f1, num_envs, run_seeds, out, "ablation_fisheries_single"
    )
    env, params = Fisheries(), multi_boat()
    cfg = fm.config_for(f1, f1["correction"], num_envs)
    for name in todo:
        cell = FISHERIES_CELLS[name]
        t0 = time.perf_counter()
        model = fm.q_model("max_sum_correction_reg", fm.Build(params, cell.correction))
        trainer = dqn.make_train(cfg, cell.correction.train_env(env), model, params, eval_env=env)
        hp = sweep.stack([fm.correction_hparams(cell.lam, p) for p in single_params])
        result = run_sweep(
            trainer,
            run_seeds,
            hp,
            [{"seed": s} for s in run_seeds],
            out,
            f"ablation_fisheries_{name}",
            resume_state=False,
            mode="vmap",
        )
        _, _, scores = fm.chosen_scores(result, trainer, params, "best", hp)
        done[f"fisheries_{name}"] = {
            "method": "max_sum_correction",
            "samples": f1["single"] + f1["correction"],
            "per_seed": [{"score": float(s)} for s in scores],
            "wall_time_s": time.perf_counter() - t0,
        }
        save()


# --------------------------------------------------------------------------------------------
# Summary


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
    plotting.save(fig, path, dpi=120)


@command
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.ablation",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=out_dir, required=True)
    parser.add_argument("--quick", action="store_true", help="the quick preset (minutes)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None, help="overrides --quick")
    parser.add_argument("--seeds", type=positive_int, default=None, help="seeds per cell")
    parser.add_argument(
        "--base-seed",
        type=non_negative_int,
        default=BASE_SEED,
        help=f"shifts every seed (default {BASE_SEED}, clear of reproduce's default 0)",
    )
    distributed.add_arguments(parser)
    args = parser.parse_args(argv)
    preset = args.preset or ("quick" if args.quick else "full")
    payload = run(args.out, preset, args.seeds, args.base_seed)
    if distributed.is_writer():
        print((args.out / "ablation.md").read_text())
    print(f"wrote {args.out / 'ablation.json'} ({payload['wall_time_s'] / 60:.1f} min)")


if __name__ == "__main__":
    join_processes()  # several processes: before JAX starts
    use_all_cores()
    main()
