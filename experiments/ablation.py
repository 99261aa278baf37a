"""What each difference from the paper does: ``python -m experiments.ablation --out DIR
[--quick | --preset tiny] [--seeds N]``.

One *default* cell (the paper's environment and method, shared/spec/algorithms.md), one cell per
factor that changes that factor alone, and the *earlier* cell with every factor as this project
had it before (it should reproduce the committed ``released_2019`` results in distribution).

Crosswalk factors (:data:`experiments.ablation_cells.CROSSWALK_CELLS`): the environment preset,
the time-out terminal or bootstrapped, ``fuse_slots`` (max-sum only), the correction's
``delta_init`` and its weight w. Every cell trains the single-pedestrian network, evaluates its
max-sum and max-min decompositions and trains both corrections on top of it, plus DQN where the
environment (or how the learner sees it) changes; the paper's budgets and best schedules;
everything scored on the evaluation configuration of the cell's own environment. Cells that
share an environment share its single networks and DQN runs, seed by seed, so a correction
factor's difference to the default is paired on the same frozen network.

Fisheries factors (:data:`experiments.ablation_cells.FISHERIES_CELLS`): the corrections'
reward (``global_sum``, ``global_mean``, ``individual``), ``delta_init`` and the
regulariser's lambda (0 or the chosen value); every cell corrects the same seed's
single-boat network.

Per cell and method: success, collision and time-out rates, the time to cross, the share of
seeds whose policy is collision-free with >= 99% success (crosswalk) or the score (fisheries),
each as the mean over seeds with a 95% bootstrap interval, and the paired difference to the
default cell (:mod:`experiments.ablation_report`). Writes ``DIR/ablation.json`` after every
sweep (a rerun resumes), then ``DIR/ablation.md`` and ``DIR/ablation.png``. The seed count is
the preset's, fixed before any run (``--seeds`` is for users; committed runs use the preset).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax

from dcjax import checkpoint, distributed, dqn, sweep
from dcjax.networks import zero_params
from envs_jax.fisheries import Fisheries, multi_boat
from experiments import crosswalk_methods as cm
from experiments import fisheries_f1
from experiments import fisheries_methods as fm
from experiments.ablation_cells import (
    BASE_SEED,
    CROSSWALK_CELLS,
    FISHERIES_CELLS,
    PRESETS,
    SCHEDULES,
    crosswalk_cells,
    fisheries_cells,
    preset_for,
    safe,
)
from experiments.ablation_report import plot, summarise, write_md
from experiments.common import (
    command,
    holds_out,
    join_processes,
    machine,
    non_negative_int,
    out_dir,
    positive_int,
    read_json,
    shifted_seeds,
    use_all_cores,
    write_json,
)
from experiments.crosswalk_problem import chosen_metrics
from experiments.training import discard_state, run_sweep, train_and_save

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
            "per_seed": [{**m, "safe": safe(m)} for m in scored],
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
                per_seed.append({**m, "safe": safe(m)})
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
    _, _, single_params, _ = fm.single_networks(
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
