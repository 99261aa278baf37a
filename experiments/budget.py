"""Figure F5: success rate against the training budget (``python -m experiments.budget --out
DIR [--quick] [--select final]``).

For each budget B (samples in total, whatever the method does with them), 5 seeds each:

* max-min decomposition: the single-pedestrian network trained on B samples, fused by min;
* deep correction (max-min): the single network trained on B - 50k samples, then 50k samples
  for the correction on top of it;
* DQN on the full problem, B samples;
* VDN, B samples.

Success rate over 1000 episodes of the evaluation configuration, mean over seeds with the
standard error across seeds. Each trained network is its run's best in-program snapshot within
its budget (``--select best``, the default, as the paper's released code), scored on new
episodes; ``--select final`` keeps the last network. Exploration schedules are the paper's
best (fraction / final epsilon): single network and DQN 0.5 / 0.01, correction 0.0 / 0.01;
VDN uses DQN's. The paper does not say which schedules its budget study used.

All budgets of a method run the same compiled program (the schedule length is a run
hyperparameter), one vmapped sweep of the seeds per budget. Results go to ``DIR/budget.json``
after every (method, budget), so a rerun resumes where it stopped; ``DIR/budget.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import jax

from dcjax import checkpoint, distributed, parallel, sweep
from dcjax.networks import zero_params
from envs_jax import crosswalk as cw
from experiments import crosswalk_methods as cm
from experiments.budget_figure import curves, plot
from experiments.common import (
    command,
    holds_out,
    join_processes,
    machine,
    out_dir,
    read_json,
    shifted_seeds,
    use_all_cores,
    write_json,
)
from experiments.controller_values import controller_values
from experiments.crosswalk_problem import chosen_metrics
from experiments.training import (
    SELECT_HELP,
    SELECTIONS,
    check_select,
    chosen,
    train_and_save,
)

PRESETS = {
    "full": {
        "budgets": [100_000, 150_000, 200_000, 250_000, 300_000, 400_000, 550_000],
        "correction": 50_000,
        "seeds": 10,
        "eval_every": 50_000,
        "episodes": 1000,
        "learner": {},
    },
    "quick": {
        "budgets": [100_000, 200_000],
        "correction": 50_000,
        "seeds": 3,
        "eval_every": 50_000,
        "episodes": 1000,
        "learner": {},
    },
    "tiny": {
        "budgets": [4_000, 6_000],
        "correction": 2_000,
        "seeds": 2,
        "eval_every": 2_000,
        "episodes": 50,
        "learner": {"train_start": 500, "buffer_size": 8_000, "target_update": 1_000},
        "num_envs": 4,  # one update per vector step: a smaller program to compile
    },
}
CONTROLLER = ("controller_qpi", "controller_correction")  # beyond the paper
METHODS = ("maxmin", "maxmin_correction", "dqn", "vdn", *CONTROLLER)
SCHEDULES = {  # (exploration fraction, final epsilon): the paper's best
    "single": (0.5, 0.01),
    "maxmin_correction": (0.0, 0.01),
    "dqn": (0.5, 0.01),
    "vdn": (0.5, 0.01),
    # Beyond the paper, which has no schedule for it: the max-min correction's, fixed before
    # any run (a correction of a prior that already acts well explores little).
    "controller_correction": (0.0, 0.01),
}


def preset_for(
    name: str,
    select: str = "best",
    env: str = cw.DEFAULT_ENV,
    seeds: int | None = None,
    base_seed: int = 0,
) -> dict:
    """A preset's settings, with which network of each run is kept
    (``experiments.training.SELECTIONS``), the environment preset, the seed count (None: the
    preset's) and the base seed (seeds ``1000 * base_seed + i``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: one of {sorted(PRESETS)}")
    check_select(select)
    cw.env_facts(env)
    shifted_seeds(base_seed, 0)  # refuses a bad base seed
    preset = {
        **json.loads(json.dumps(PRESETS[name])),
        "select": select,
        "env": env,
        "base_seed": base_seed,
    }
    if seeds is not None:
        preset["seeds"] = seeds
    if any(b <= preset["correction"] for b in preset["budgets"]):
        raise ValueError("every budget must exceed the correction's samples")
    for b in [*preset["budgets"], preset["correction"]]:
        if b % preset["eval_every"]:
            raise ValueError(f"budget {b} is not a multiple of eval_every={preset['eval_every']}")
    return preset


def single_budgets(preset: dict) -> list[int]:
    """Every single-network budget needed: B for the decomposition, B - c for the correction."""
    c = preset["correction"]
    return sorted({*preset["budgets"], *(b - c for b in preset["budgets"])})


@holds_out
def run(
    out: Path,
    preset_name: str = "full",
    select: str = "best",
    env: str = cw.DEFAULT_ENV,
    seeds: int | None = None,
    base_seed: int = 0,
    extensions: bool = True,
) -> dict:
    """Run (or resume) F5; ``extensions``: also the controller's methods beyond the paper."""
    preset = preset_for(preset_name, select, env, seeds, base_seed)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "budget.json"
    results: dict = {}
    if path.exists():
        old = read_json(path)
        if old.get("settings", {}).get("preset") == preset:
            results = old["results"]
        else:
            print(f"{path}: written with other settings; starting over")
    seeds = shifted_seeds(base_seed, preset["seeds"])
    settings = [{"seed": s} for s in seeds]

    def save():
        payload = {
            "results": results,
            "curves": curves(results, preset, METHODS),
            "settings": {
                "preset": preset,
                "preset_name": preset_name,
                "schedules": SCHEDULES,
                "num_envs": preset.get("num_envs", cm.NUM_ENVS),
                "evaluation": f"evaluation configuration, {preset['episodes']} episodes, greedy",
                "machine": machine(),
            },
        }
        write_json(path, payload)
        return payload

    def sweep_budget(method, trainer, budget, schedule, lo=None, extra=None, total=None):
        """One budget of a method: all seeds in one program, sharing the method's compile.
        ``budget``: the sweep's samples; ``total``: the budget it is part of (a correction's
        ``budget`` is the correction's share), which names its files.
        Returns its wall time, the chosen networks' checkpoints and their metrics
        (``crosswalk.chosen_metrics``; None for the single networks, which are scored by
        their decomposition)."""
        fraction, eps_end = schedule
        hp = sweep.stack(
            [
                cm.hparams(
                    fraction, eps_end, None if lo is None else lo[i], schedule_samples=budget
                )
                for i in range(len(seeds))
            ]
        )
        _, network = cm.model(method, None if lo is None else lo[0], env)
        if method == "single":  # no rescoring: the single networks act through max-min
            score = lambda r: (*chosen(r, preset["select"]), None)
        else:
            score = lambda r: chosen_metrics(
                r,
                trainer,
                cm.evaluation_params(method, env),
                preset["select"],
                preset["episodes"],
                hp,
                eval_seed=base_seed,
            )
        trained = train_and_save(
            trainer,
            seeds,
            hp,
            settings,
            out,
            f"budget_{method}_{total or budget}",
            network,
            score,
            extra,
            [f"seed{s}" for s in seeds],
            resume_state=False,
            mode="vmap",
            num_chunks=budget // preset["eval_every"],
        )
        wall, paths, scored = trained.wall_time_s, trained.checkpoints, trained.scores
        return wall, [str(Path(p).relative_to(out)) for p in paths], scored

    def learned_record(scored, budget, wall, paths, **more):
        per_seed = [{"seed": s, **scored[i], "checkpoint": paths[i]} for i, s in enumerate(seeds)]
        return {"samples": budget, "per_seed": per_seed, "wall_time_s": wall, **more}

    # -- the trainers: the three on the full problem compile in the background while the single
    # networks train (their placeholders have the real values' shapes) --------------------------
    singles = results.setdefault("single", {})
    needed = single_budgets(preset)
    single_trainer = cm.trainer("single", cm.learner_config(preset, max(needed)), None, env)
    model, _ = cm.single_model()
    blank = zero_params(model)  # also the template of the single networks' checkpoints
    c = preset["correction"]
    full_trainers = {
        "maxmin_correction": cm.trainer(
            "maxmin_correction", cm.learner_config(preset, c), blank, env
        ),
        **{
            m: cm.trainer(m, cm.learner_config(preset, max(preset["budgets"])), None, env)
            for m in ("dqn", "vdn")
        },
    }
    ahead = {}
    for method, trainer in full_trainers.items():
        if any(f"{method}@{b}" not in results for b in preset["budgets"]):
            lo = blank if method == "maxmin_correction" else None
            hp = sweep.stack([cm.hparams(*SCHEDULES[method], lo)] * len(seeds))
            ahead[method] = parallel.compile_ahead(trainer, sweep.run_keys(seeds), hp, "vmap")

    for b in needed:
        if str(b) not in singles:
            wall, paths, _ = sweep_budget("single", single_trainer, b, SCHEDULES["single"])
            singles[str(b)] = {"checkpoints": paths, "wall_time_s": wall}
            save()

    def single_params(b: int) -> list:
        return [checkpoint.restore(out / p, blank)[0] for p in singles[str(b)]["checkpoints"]]

    # -- the max-min decomposition ------------------------------------------------------------
    evaluate = None
    for b in preset["budgets"]:
        name = f"maxmin@{b}"
        if name in results:
            continue
        evaluate = evaluate or cm.decomposition_evaluator("min", preset["episodes"], env)
        t0 = time.perf_counter()
        lo = single_params(b)
        per_seed = []
        for i, s in enumerate(seeds):
            key = jax.random.fold_in(jax.random.fold_in(jax.random.key(5), b), s)
            metrics = evaluate(key, lo[i])
            per_seed.append({"seed": s, **metrics, "checkpoint": singles[str(b)]["checkpoints"][i]})
        results[name] = {
            "samples": b,
            "schedule": SCHEDULES["single"],
            "per_seed": per_seed,
            "wall_time_s": singles[str(b)]["wall_time_s"] + time.perf_counter() - t0,
        }
        save()

    # -- the correction on the single network of B - c samples -------------------------------
    correction_trainer = full_trainers["maxmin_correction"]
    for b in preset["budgets"]:
        name = f"maxmin_correction@{b}"
        if name in results:
            continue
        lo = single_params(b - c)
        ahead["maxmin_correction"].result()
        frozen = [{"lo_checkpoint": Path(p).name} for p in singles[str(b - c)]["checkpoints"]]
        wall, paths, scored = sweep_budget(
            "maxmin_correction",
            correction_trainer,
            c,
            SCHEDULES["maxmin_correction"],
            lo,
            frozen,
            total=b,
        )
        results[name] = learned_record(
            scored,
            b,
            wall + singles[str(b - c)]["wall_time_s"],
            paths,
            single_samples=b - c,
            correction_samples=c,
            schedule=SCHEDULES["maxmin_correction"],
            single_schedule=SCHEDULES["single"],
        )
        save()

    # -- DQN and VDN on the full problem -------------------------------------------------------
    for method in ("dqn", "vdn"):
        trainer = full_trainers[method]
        for b in preset["budgets"]:
            name = f"{method}@{b}"
            if name in results:
                continue
            ahead[method].result()
            wall, paths, scored = sweep_budget(method, trainer, b, SCHEDULES[method])
            results[name] = learned_record(scored, b, wall, paths, schedule=SCHEDULES[method])
            save()

    # -- beyond the paper: the controller's Q^pi, greedy and corrected -------------------------
    # One policy evaluation per seed as long as the longest budget; its snapshot at B samples
    # is the greedy policy's budget B, at B - c the prior of the correction of budget B.
    budgets = preset["budgets"]
    if extensions and any(f"{m}@{b}" not in results for m in CONTROLLER for b in budgets):
        step = math.gcd(*budgets, *(b - c for b in budgets))
        values = controller_values(
            out,
            "budget_controller_qpi",
            seeds,
            max(budgets),
            step,
            env,
            **cm.evaluation_overrides(preset),
        )
        share = lambda b: values.wall_time_s * b / max(budgets)  # noqa: E731
        evaluate = cm.controller_qpi_evaluator(preset["episodes"], env)
        blank_qpi = zero_params(cm.model("controller_qpi")[0])
        trainer = cm.trainer("controller_correction", cm.learner_config(preset, c), blank_qpi, env)
        for b in budgets:
            name = f"controller_qpi@{b}"
            if name not in results:
                t0 = time.perf_counter()
                lo = values.params(out, b)
                per_seed = []
                for i, s in enumerate(seeds):
                    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(6), b), s)
                    metrics = evaluate(key, lo[i])
                    per_seed.append({"seed": s, **metrics, "checkpoint": values.checkpoints[b][i]})
                results[name] = {
                    "samples": b,
                    "per_seed": per_seed,
                    "wall_time_s": share(b) + time.perf_counter() - t0,
                }
                save()
            name = f"controller_correction@{b}"
            if name not in results:
                lo = values.params(out, b - c)
                frozen = [{"lo_checkpoint": Path(p).name} for p in values.checkpoints[b - c]]
                schedule = SCHEDULES["controller_correction"]
                wall, paths, scored = sweep_budget(
                    "controller_correction", trainer, c, schedule, lo, frozen, total=b
                )
                results[name] = learned_record(
                    scored,
                    b,
                    wall + share(b - c),
                    paths,
                    evaluation_samples=b - c,
                    correction_samples=c,
                    schedule=schedule,
                )
                save()

    payload = save()
    plot(payload, out / "budget.png")
    return payload


@command
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.budget",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=out_dir, required=True)
    parser.add_argument("--quick", action="store_true", help="the quick preset (minutes)")
    parser.add_argument("--select", choices=SELECTIONS, default="best", help=SELECT_HELP)
    parser.add_argument("--env", choices=sorted(cw.ENVS), default=cw.DEFAULT_ENV, help=cw.ENV_HELP)
    distributed.add_arguments(parser)
    args = parser.parse_args(argv)
    payload = run(args.out, "quick" if args.quick else "full", args.select, args.env)
    budgets = payload["settings"]["preset"]["budgets"]
    print(f"{'method':<22}" + "".join(f"{b // 1000:>9}k" for b in budgets))
    for method, c in payload["curves"].items():
        cells = "".join(
            f"{100 * m:>6.1f}±{100 * e:<3.1f}" for m, e in zip(c["mean"], c["stderr"], strict=True)
        )
        print(f"{cm.LABELS[method]:<22}{cells}")
    print(f"wrote {args.out / 'budget.json'} and {args.out / 'budget.png'}")


if __name__ == "__main__":
    join_processes()  # several processes: before JAX starts
    use_all_cores()
    main()
