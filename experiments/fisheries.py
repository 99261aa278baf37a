"""Fisheries experiments.

``python -m experiments.fisheries baselines --episodes 100 --out DIR``: the fixed-action and
random baselines of the paper's bar chart, and the dynamic-programming optima (best stationary
policy, best time-aware policy) solved on a grid, refined to state the discretisation error, and
scored by simulation on the real 10-boat environment. Writes ``DIR/baselines.json``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
from tqdm import tqdm

from dcjax import planning
from dcjax.evaluate import fixed_or_random_policy, make_evaluator
from envs_jax.fisheries import Fisheries, multi_boat
from experiments.common import machine, positive_int, write_json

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


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.fisheries", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("baselines", help="fixed/random baselines and the DP optima")
    b.add_argument("--episodes", type=positive_int, default=100)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--out", type=Path, required=True)
    b.add_argument(
        "--grids",
        type=positive_int,
        nargs="+",
        default=[500, 1000, 2000],
        help="DP grid sizes, coarse to fine (the last is used, the difference is the error)",
    )
    args = parser.parse_args(argv)
    if args.command == "baselines":
        if any(g < 2 for g in args.grids):
            parser.error("--grids: every grid size must be >= 2")
        payload = baselines(args.episodes, args.out, args.seed, tuple(args.grids))
        print_table(payload)
        print(f"wrote {args.out / 'baselines.json'}")


if __name__ == "__main__":
    main()
