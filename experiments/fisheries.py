"""Fisheries experiments.

``python -m experiments.fisheries baselines --episodes 100 --out DIR``: the fixed-action and
random baselines of the paper's bar chart, and the dynamic-programming optima (best stationary
policy, best time-aware policy) solved on a grid, refined to state the discretisation error, and
scored by simulation on the real 10-boat environment. Writes ``DIR/baselines.json``.

``python -m experiments.fisheries single --seeds 5 --budget 100000 --out DIR [--lr ...]
[--eval-every N] [--select final]``: the single-boat Q-network (the local problem of the
decomposition) trained by DQN with the paper's fisheries hyperparameters, one run per seed (and
per learning rate with several ``--lr``), the runs trained at once (each its own program:
``sweep``'s ``map`` mode), evaluated every 10k samples or once at the end of a smaller budget
(``--eval-every``). Writes ``DIR/single.json`` (per-seed scores on the local problem, mean and
standard error, the local problem's DP optimum) and ``DIR/checkpoints/``. Each run's snapshot
of its best in-program evaluation is saved and scored, on 100 new episodes (``--select best``,
the default, as the paper's released DQN code restored its best network); ``--select final``
keeps the last network instead.

``python -m experiments.fisheries regularization --out DIR [--quick] [--lambdas ...]
[--select final]``: chooses lambda of the regularised max-sum correction of F1 on held-out seeds
(100-104), one sweep over lambda x seeds, picking the networks as the figure does. Writes
``DIR/fisheries_regularization.json``.

``python -m experiments.fisheries figure [--quick] --out DIR``: figure F1
(``experiments/fisheries_f1.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from dcjax import distributed, dqn, planning, presets, sweep
from dcjax.evaluate import fixed_or_random_policy, make_evaluator
from envs_jax.fisheries import Fisheries, multi_boat, single_boat
from experiments import fisheries_f1, fisheries_f1_figure, fisheries_regularization
from experiments.common import (
    command,
    holds_out,
    join_processes,
    machine,
    mean_stderr,
    out_dir,
    positive_float,
    positive_int,
    use_all_cores,
    write_json,
)
from experiments.fisheries_methods import chosen_scores, single_boat_network
from experiments.training import (
    SELECT_HELP,
    SELECTIONS,
    check_select,
    discard_state,
    train_and_save,
)

PAPER_SCORES = {  # the paper's bar chart (10 boats, 100 episodes)
    "random": 0.84,
    "fixed_1.0": 0.42,
    "fixed_0.5": 0.86,
    "fixed_0.3": 12.47,
    "fixed_0.1": 8.47,
}


def dp_references(params, grids: tuple[int, ...]) -> tuple[dict, planning.AggregateModel, dict]:
    """Solve the aggregate DP on each grid; return its predicted values and the finest model."""
    start = float(params.initial_population)
    rows = {}
    solutions = None
    model = None
    for size in tqdm(grids, desc="DP grid refinement", leave=False):
        model = planning.build(params, size)
        stationary = planning.solve_stationary(model)
        uniform = planning.solve_stationary(model, uniform_only=True)
        time_aware = planning.solve_time_aware(model)
        rows[size] = {
            "stationary": model.interpolate(
                planning.evaluate_finite(model, stationary.policy), start
            ),
            "stationary_uniform": model.interpolate(
                planning.evaluate_finite(model, uniform.policy), start
            ),
            "time_aware": model.interpolate(time_aware.value[0], start),
        }
        solutions = {"stationary": stationary, "time_aware": time_aware}
    return rows, model, solutions


def baselines(episodes: int, out: Path, seed: int = 0, grids=(500, 1000, 2000)) -> dict:
    env = Fisheries()
    params = multi_boat()
    horizon = int(params.horizon)
    space = env.action_space(params)
    key = jax.random.key(seed)
    thetas = {"random": -1, **{f"fixed_{share}": i for i, share in enumerate(params.actions)}}

    results: dict = {}
    t0 = time.perf_counter()
    run = make_evaluator(env, params, fixed_or_random_policy(space), episodes, horizon)
    for name, theta in tqdm(thetas.items(), desc="baselines"):
        res = run(jax.random.fold_in(key, len(results)), theta)
        results[name] = {**res.summary(), "collapse_rate": res.rate("collapse")}

    dp_rows, model, solutions = dp_references(params, grids)
    finest, previous = dp_rows[grids[-1]], dp_rows[grids[-2]] if len(grids) > 1 else None
    # Both DP policies run as (season, stock) tables on the time-aware observation.
    run_dp = make_evaluator(
        env, multi_boat(time_aware=True), planning.policy_fn(model), episodes, horizon
    )
    for name, sol in (
        ("dp_stationary", solutions["stationary"]),
        ("dp_time_aware", solutions["time_aware"]),
    ):
        table = planning.time_table(model, sol.policy)
        res = run_dp(jax.random.fold_in(key, 100 + len(results)), table)
        kind = name.removeprefix("dp_")
        results[name] = {
            **res.summary(),
            "collapse_rate": res.rate("collapse"),
            "dp_predicted": finest[kind],
            "discretisation_error": abs(finest[kind] - previous[kind]) if previous else None,
        }
    # The layout: one entry per policy at the top level, then the context.
    payload = {
        **results,
        "paper": PAPER_SCORES,
        "dp_grid_refinement": {str(k): v for k, v in dp_rows.items()},
        "settings": {
            "episodes": episodes,
            "seed": seed,
            "env": "fisheries, 10 boats (paper parameters)",
            "sampler": params.sampler,
            "policies": list(results),
            "dp_grids": list(grids),
            "score": "undiscounted 100-season sum of the mean individual reward",
            "machine": machine(),
            "wall_time_s": time.perf_counter() - t0,
        },
    }
    write_json(out / "baselines.json", payload)
    return payload


def local_optimum(grid: int = 2000) -> float:
    """The single-boat problem's best stationary score (DP), from the initial stock."""
    params = single_boat()
    model = planning.build(params, grid)
    solution = planning.solve_stationary(model)
    values = planning.evaluate_finite(model, solution.policy)
    return float(model.interpolate(values, float(params.initial_population)))


@holds_out
def single(
    seeds: int,
    budget: int,
    out: Path,
    lrs: list[float] | None = None,
    num_envs: int = 16,
    eval_every: int | None = None,
    select: str = "best",
) -> dict:
    """``eval_every``: samples between the in-program evaluations (None: the fisheries
    configuration's, the budget or 10000 whichever is smaller); it must divide ``budget``.

    ``select``: which network of each run is saved and scored: ``"best"`` (default), the
    snapshot of the in-program evaluation with the highest score (the latest among ties;
    ``DQNConfig.keep_best``; ``training.py``'s ``SELECTIONS`` has why), scored again on 100
    new episodes (from ``jax.random.key(0)``), since the score it was chosen by is biased
    upwards by the choice; ``"final"``, the last one, by its in-program evaluation."""
    check_select(select)
    params = single_boat()
    qmodel, network = single_boat_network(params)
    every = {} if eval_every is None else {"eval_every": eval_every}
    config = presets.fisheries_config(
        budget, num_envs=num_envs, keep_best=select == "best", **every
    )
    trainer = dqn.make_train(config, Fisheries(), qmodel, params)
    lrs = lrs or [presets.FISHERIES_HPARAMS.lr]
    run_seeds, hparams, settings = sweep.grid(presets.FISHERIES_HPARAMS, seeds, lr=lrs)
    trained = train_and_save(
        trainer,
        run_seeds,
        hparams,
        settings,
        out,
        "fisheries_single",
        network,
        lambda r: chosen_scores(r, trainer, params, select),
        {"env": "fisheries single_boat()"},
    )
    result, selected, scores = trained.result, trained.selected, trained.scores
    paths, wall = trained.checkpoints, trained.wall_time_s
    optimum = local_optimum()
    by_lr = {}
    for lr in lrs:
        rows = [i for i, s in enumerate(settings) if s["lr"] == lr]
        s = scores[rows]
        by_lr[f"{lr:g}"] = {
            "scores": s.tolist(),
            "seeds": [settings[i]["seed"] for i in rows],
            **mean_stderr(s),
            "percent_of_optimum": (100 * s / optimum).tolist(),
            "curve_mean": np.mean(result.metrics["eval_score"][rows], axis=0).tolist(),
        }
        if selected is not None:
            by_lr[f"{lr:g}"]["selected_at"] = [selected[i]["samples"] for i in rows]
            by_lr[f"{lr:g}"]["in_program_scores"] = [selected[i]["score"] for i in rows]
    best = max(by_lr, key=lambda k: by_lr[k]["mean"])
    payload = {
        **by_lr[best],
        "lr": float(best),
        "by_lr": by_lr,
        "best_lr": float(best),
        "dp_local_optimum": optimum,
        "paper_fixed_0.3": PAPER_SCORES["fixed_0.3"],
        "samples": budget,
        "checkpoints": paths,
        "settings": {
            "seeds": seeds,
            "num_envs": num_envs,
            "dqn": dataclasses.asdict(config),
            "hparams": {
                "exploration_fraction": presets.FISHERIES_HPARAMS.exploration_fraction,
                "eps_end": presets.FISHERIES_HPARAMS.eps_end,
                "lr": lrs,
            },
            "network": network,
            "select": select,
            "score": (
                "final in-program greedy evaluation, 100 episodes of the local problem"
                if select == "final"
                else "the best in-program snapshot, 100 new episodes of the local problem (key 0)"
            ),
            "wall_time_s": wall,
            "machine": machine(),
        },
    }
    write_json(out / "single.json", payload)
    discard_state(out, "fisheries_single")
    return payload


def print_table(payload: dict) -> None:
    print(f"{'policy':<16}{'mean':>9}{'stderr':>9}{'paper':>9}{'DP pred.':>10}")
    for name in payload["settings"]["policies"]:
        row = payload[name]
        paper = payload["paper"].get(name)
        pred = row.get("dp_predicted")
        print(
            f"{name:<16}{row['mean']:>9.3f}{row['stderr']:>9.3f}"
            f"{'' if paper is None else f'{paper:.2f}':>9}"
            f"{'' if pred is None else f'{pred:.3f}':>10}"
        )


@command
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.fisheries", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("baselines", help="fixed/random baselines and the DP optima")
    b.add_argument("--episodes", type=positive_int, default=100)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--out", type=out_dir, required=True)
    b.add_argument(
        "--grids",
        type=positive_int,
        nargs="+",
        default=[500, 1000, 2000],
        help="DP grid sizes, coarse to fine (the last is used, the difference is the error)",
    )
    t = sub.add_parser("single", help="train the single-boat network (DQN), several seeds")
    t.add_argument("--seeds", type=positive_int, default=5)
    t.add_argument("--budget", type=positive_int, default=100_000, help="samples per run")
    t.add_argument(
        "--lr",
        type=positive_float,
        nargs="+",
        default=None,
        help="learning rate(s); several run as one sweep (default: paper's 1e-4)",
    )
    t.add_argument("--num-envs", type=positive_int, default=16)
    t.add_argument(
        "--eval-every",
        type=positive_int,
        default=None,
        help="samples between evaluations, a divisor of --budget (default: 10000, or the "
        "budget if smaller)",
    )
    t.add_argument(
        "--select",
        choices=SELECTIONS,
        default="best",
        help="the network saved and scored: the snapshot of the best in-program evaluation, "
        "scored again on new episodes (default, as the paper's released DQN code), or the "
        "last one",
    )
    t.add_argument("--out", type=out_dir, required=True)
    f = sub.add_parser("figure", help="figure F1: every method on the 10-boat problem")
    f.add_argument("--quick", action="store_true", help="2 seeds, budgets / 5 (minutes)")
    f.add_argument("--seeds", type=positive_int, default=None, help="default: 5 (quick: 2)")
    f.add_argument("--select", choices=SELECTIONS, default="best", help=SELECT_HELP)
    f.add_argument("--out", type=out_dir, required=True)
    r = sub.add_parser(
        "regularization",
        help="choose lambda of the regularised correction on held-out seeds (100-104)",
    )
    r.add_argument("--quick", action="store_true", help="the quick preset's budgets")
    r.add_argument("--lambdas", type=float, nargs="+", default=None)
    r.add_argument("--select", choices=SELECTIONS, default="best", help=SELECT_HELP)
    r.add_argument("--out", type=out_dir, required=True)
    distributed.add_arguments(parser)
    args = parser.parse_args(argv)
    if args.command == "regularization":
        try:
            payload = fisheries_regularization.select_regularization(
                args.out,
                "quick" if args.quick else "full",
                lambdas=tuple(args.lambdas or fisheries_f1.LAMBDAS),
                select=args.select,
            )
        except ValueError as err:  # invalid lambdas, checked before anything is compiled
            parser.error(str(err))
        for lam, row in payload["by_lambda"].items():
            print(
                f"lambda {lam:>6}: mean {row['mean']:.3f} +- {row['stderr']:.3f}  seeds "
                + " ".join(f"{x:.2f}" for x in row["scores"])
            )
        print(f"best lambda {payload['best_lambda']:g} (in use: {payload['in_use']:g})")
        print(f"wrote {args.out / 'fisheries_regularization.json'}")
    if args.command == "figure":
        t0 = time.perf_counter()
        payload = fisheries_f1.figure(args.out, args.quick, args.seeds, select=args.select)
        methods, paper = payload["methods"], payload["paper"]
        optimum = payload["references"]["dp_stationary"]
        print(f"{'method':<20}{'mean':>8}{'stderr':>8}{'paper':>8}{'% of DP':>9}")
        for name in fisheries_f1_figure.ORDER:
            m = methods[name]
            p = paper.get(name)
            print(
                f"{name:<20}{m['mean']:>8.3f}{m['stderr']:>8.3f}"
                f"{'' if p is None else f'{p:.2f}':>8}{100 * m['mean'] / optimum:>9.1f}"
            )
        print(
            f"DP stationary {optimum:.3f}, time-aware "
            f"{payload['references']['dp_time_aware']:.3f}; {time.perf_counter() - t0:.0f} s"
        )
        print(f"wrote {args.out / 'fisheries.json'} and {args.out / 'fisheries.png'}")
    if args.command == "single":
        try:
            payload = single(
                args.seeds,
                args.budget,
                args.out,
                args.lr,
                args.num_envs,
                args.eval_every,
                args.select,
            )
        except ValueError as err:  # invalid budget / eval_every / num_envs, before compiling
            parser.error(str(err))
        for lr, row in payload["by_lr"].items():
            print(
                f"lr {lr:>7}: mean {row['mean']:.3f} +- {row['stderr']:.3f}  seeds "
                + " ".join(f"{x:.2f}" for x in row["scores"])
            )
        print(
            f"local DP optimum {payload['dp_local_optimum']:.3f}; "
            f"wall time {payload['settings']['wall_time_s']:.0f} s"
        )
        print(f"wrote {args.out / 'single.json'}")
    if args.command == "baselines":
        if any(g < 2 for g in args.grids):
            parser.error("--grids: every grid size must be >= 2")
        payload = baselines(args.episodes, args.out, args.seed, tuple(args.grids))
        print_table(payload)
        print(f"wrote {args.out / 'baselines.json'}")


if __name__ == "__main__":
    join_processes()  # several processes: before JAX starts
    use_all_cores()
    main()
