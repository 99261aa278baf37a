"""Figure F2: Pareto frontiers of the crosswalk methods over a random search of the exploration
schedule (``python -m experiments.crosswalk_pareto --out DIR [--quick] [--configs K]
[--select final]``).

Each of K sampled configurations (exploration fraction ~ U[0, 0.9], final epsilon ~
U[0, 0.1]) trains the single-pedestrian network, the max-sum and max-min corrections on top of
*that* network, and DQN on the full problem. All K runs of a method are one vmapped program.
Every policy is evaluated on the evaluation configuration (1000 episodes, greedy): collision
rate and mean time to cross. The decompositions (max-sum, max-min of each single network) are
evaluated without training on the full problem. Every trained network is its run's best
in-program snapshot (``--select best``, the default, as the paper's released code; the
evaluation that chose it is biased upwards, so the figure scores it on new episodes, those of
``crosswalk evaluate --checkpoint``); ``--select final`` keeps each run's last network.

Writes ``DIR/pareto.json`` (one record per policy: method, config, seed, hyperparameters,
samples, metrics, in-training evaluation curve, checkpoint, wall time) after every method, so
a rerun resumes at the first unfinished method, and ``DIR/pareto.png`` (two panels, max-sum
and max-min, each with the DQN, decomposition and correction frontiers).

The paper does not state how many configurations it sampled; the full preset samples 10,
and trains each with 3 seeds (``schedule_seeds``): each (schedule, seed) run is a point.

"Safe" (:func:`fastest_safe`) is no collision in the evaluation episodes *and* at least 99%
success (``frontier.SAFE``); the paper's criterion, no collision only, is ``criterion="paper"``. A
policy that waits until the time-out is then not safe by the first.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from dcjax import checkpoint, distributed, dqn, parallel, sweep
from dcjax.networks import zero_params
from envs_jax import crosswalk as cw
from experiments import crosswalk_methods as cm
from experiments import frontier
from experiments.common import (
    command,
    holds_out,
    join_processes,
    machine,
    out_dir,
    positive_int,
    read_json,
    shifted_seeds,
    use_all_cores,
    write_json,
)
from experiments.crosswalk_pareto_controller import controller
from experiments.crosswalk_pareto_figure import (
    PAPER_FASTEST_SAFE,
    plot,
    print_summary,
    summary,
)
from experiments.crosswalk_problem import chosen_metrics
from experiments.training import (
    SELECT_HELP,
    SELECTIONS,
    check_select,
    train_and_save,
)

PRESETS = {
    "full": {
        "configs": 10,
        "schedule_seeds": 3,
        "dqn": 1_000_000,
        "single": 500_000,
        "correction": 500_000,
        "eval_every": 20_000,
        "episodes": 1000,
        "learner": {},
    },
    "quick": {
        "configs": 2,
        "schedule_seeds": 3,
        "dqn": 200_000,
        "single": 160_000,
        "correction": 60_000,
        "eval_every": 20_000,
        "episodes": 1000,
        "learner": {},
    },
    # For tests only: a few thousand samples, a small replay buffer. The budgets are those of
    # F5's tiny trainers (budget.PRESETS: the longest budget, and its correction), so that F5
    # finds their programs in the pipeline's compile cache (F5 alone 29.0 s -> 22.5 s, level 0).
    "tiny": {
        "configs": 2,
        "schedule_seeds": 1,
        "dqn": 6_000,
        "single": 6_000,
        "correction": 2_000,
        "eval_every": 2_000,
        "episodes": 50,
        "learner": {"train_start": 500, "buffer_size": 8_000, "target_update": 1_000},
        "num_envs": 4,  # one update per vector step: a smaller program to compile
    },
}
SEARCH = {"exploration_fraction": (0.0, 0.9), "eps_end": (0.0, 0.1)}  # the paper's ranges
SEARCH_SEED = 0
# Order of training: the single network first (the decompositions and corrections need it).
ORDER = ("single", "maxsum", "maxmin", "maxsum_correction", "maxmin_correction", "dqn")
PAPER_BEST_HPARAMS = {
    "dqn": (0.50, 0.01),
    "maxmin_correction": (0.00, 0.01),
    "maxsum_correction": (0.20, 0.00),
}


def sample_configs(k: int, seed: int = SEARCH_SEED) -> list[dict]:
    """K exploration schedules, uniform on the paper's ranges (a fixed, reproducible draw)."""
    rng = np.random.default_rng(seed)
    return [
        {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in SEARCH.items()} for _ in range(k)
    ]


def preset_for(
    name: str,
    configs: int | None = None,
    select: str = "best",
    env: str = cw.DEFAULT_ENV,
    schedule_seeds: int | None = None,
    base_seed: int = 0,
) -> dict:
    """A preset's settings, with the number of sampled schedules and of seeds per schedule,
    which network of each run is kept (``experiments.training.SELECTIONS``), the environment
    preset and the base seed (``run_seeds``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: one of {sorted(PRESETS)}")
    check_select(select)
    cw.env_facts(env)
    preset = json.loads(json.dumps(PRESETS[name]))
    if configs is not None:
        preset["configs"] = configs
    if schedule_seeds is not None:
        preset["schedule_seeds"] = schedule_seeds
    shifted_seeds(base_seed, 0)  # refuses a bad base seed
    return {**preset, "select": select, "env": env, "base_seed": base_seed}


def run_grid(preset: dict) -> list[tuple[int, int, int]]:
    """(schedule k, its seed index s, the run's seed) of every run, schedule-major. The seeds
    are ``1000 * base_seed + k * schedule_seeds + s``: a new base seed shifts every run while
    the schedules stay the draw of ``SEARCH_SEED``."""
    per = preset["schedule_seeds"]
    seeds = shifted_seeds(preset.get("base_seed", 0), preset["configs"] * per)
    return [(k, s, seeds[k * per + s]) for k in range(preset["configs"]) for s in range(per)]


def _curve(metrics: dict, i: int) -> dict:
    return {
        "samples": [int(s) for s in metrics["samples"][i]],
        **{k: [float(v) for v in metrics[f"eval_rate_{k}"][i]] for k in cm.OUTCOMES},
    }


# --------------------------------------------------------------------------------------------
# The experiment


@holds_out
def run(
    out: Path,
    preset_name: str = "full",
    configs: int | None = None,
    select: str = "best",
    env: str = cw.DEFAULT_ENV,
    schedule_seeds: int | None = None,
    base_seed: int = 0,
    extensions: bool = True,
) -> dict:
    """Run (or resume) F2; ``extensions``: also the controller's methods beyond the paper
    (:func:`controller`)."""
    preset = preset_for(preset_name, configs, select, env, schedule_seeds, base_seed)
    eval_config = cw.evaluation(env)
    timeout_s = eval_config.max_steps * eval_config.decision_period
    out.mkdir(parents=True, exist_ok=True)
    path = out / "pareto.json"
    search = sample_configs(preset["configs"])
    methods: dict = {}
    if path.exists():
        old = read_json(path)
        if old.get("settings", {}).get("preset") == preset:
            methods = old["methods"]  # resume: keep the finished methods
        else:
            print(f"{path}: written with other settings; starting over")
    grid = run_grid(preset)
    seeds = [seed for *_, seed in grid]
    settings = [{"config": k, "schedule_seed": s, **search[k]} for k, s, _ in grid]
    tags = [f"c{k}s{s}" for k, s, _ in grid]

    def save():
        payload = {
            "methods": methods,
            "summary": summary(methods, timeout_s),
            "paper": {"fastest_safe_time": PAPER_FASTEST_SAFE, "best_hparams": PAPER_BEST_HPARAMS},
            "settings": {
                "preset": preset,
                "preset_name": preset_name,
                "search": {k: list(v) for k, v in SEARCH.items()},
                "search_seed": SEARCH_SEED,
                "safe": f"no collision and success >= {frontier.SAFE}",
                "timeout_s": timeout_s,
                "num_envs": preset.get("num_envs", cm.NUM_ENVS),
                "evaluation": f"evaluation configuration, {preset['episodes']} episodes, greedy",
                "env": env,
                "correction": dataclasses.asdict(cm.PAPER_CORRECTION),
                "machine": machine(),
            },
        }
        write_json(path, payload)
        return payload

    # The trainers, built once. The corrections' on a placeholder of the single network's
    # shapes (each run's own network is in HParams.q); the three programs on the full problem
    # compile in the background while the single networks train.
    model, _ = cm.single_model()
    blank = zero_params(model)  # also the template of the single networks' checkpoints
    blank_qpi = zero_params(cm.model("controller_qpi")[0])
    samples_of = {
        "single": preset["single"],
        "maxsum_correction": preset["correction"],
        "maxmin_correction": preset["correction"],
        "dqn": preset["dqn"],
        "controller_correction": preset["correction"],
    }
    placeholder = {"controller_correction": blank_qpi}
    trainers = {
        m: cm.trainer(
            m,
            cm.learner_config(preset, n),
            placeholder.get(m, blank) if m in cm.CORRECTIONS else None,
            env,
        )
        for m, n in samples_of.items()
    }

    def stacked_hparams(lo: list | None) -> dqn.HParams:
        return sweep.stack(
            [
                cm.hparams(c["exploration_fraction"], c["eps_end"], None if lo is None else lo[i])
                for i, c in enumerate(settings)
            ]
        )

    ahead = {
        m: parallel.compile_ahead(
            trainers[m],
            sweep.run_keys(seeds),
            stacked_hparams(
                [placeholder.get(m, blank)] * len(seeds) if m in cm.CORRECTIONS else None
            ),
            "vmap",
        )
        for m in ("maxsum_correction", "maxmin_correction", "dqn", "controller_correction")
        if m not in methods and (extensions or m != "controller_correction")
    }

    def train(method: str, lo: list | None = None, extra: list | None = None):
        samples, trainer = samples_of[method], trainers[method]
        hp = stacked_hparams(lo)
        if method in ahead:
            ahead[method].result()
        _, network = cm.model(method, None if lo is None else lo[0], env)
        eval_params = cm.evaluation_params(method, env)
        trained = train_and_save(
            trainer,
            seeds,
            hp,
            settings,
            out,
            f"pareto_{method}",
            network,
            lambda r: chosen_metrics(
                r,
                trainer,
                eval_params,
                preset["select"],
                preset["episodes"],
                hp,
                eval_seed=preset["base_seed"],
            ),
            extra,
            tags,
            resume_state=False,
            mode="vmap",
        )
        result, scored, paths = trained.result, trained.scores, trained.checkpoints
        wall = trained.wall_time_s
        runs = [
            {
                "method": method,
                **settings[i],
                "seed": seeds[i],
                "samples": samples,
                **scored[i],
                "curve": _curve(result.metrics, i),
                "checkpoint": str(Path(paths[i]).relative_to(out)),
                "sweep_wall_time_s": wall,
            }
            for i in range(len(seeds))
        ]
        methods[method] = {"runs": runs, "wall_time_s": wall, "samples_per_run": samples}
        save()
        return result, trainer

    def single_params() -> list:
        """Each configuration's single network, from its checkpoint (also after a resume)."""
        return [
            checkpoint.restore(out / r["checkpoint"], blank)[0] for r in methods["single"]["runs"]
        ]

    if "single" not in methods:
        train("single")
    lo = single_params()

    key = jax.random.key(2019)
    for j, method in enumerate(("maxsum", "maxmin")):
        if method in methods:
            continue
        t0 = time.perf_counter()
        evaluate = cm.decomposition_evaluator(cm.FUSIONS[method], preset["episodes"], env)
        runs = []
        for i in tqdm(range(len(seeds)), desc=f"pareto_{method}"):
            episodes_key = jax.random.fold_in(jax.random.fold_in(key, j), seeds[i])
            metrics = evaluate(episodes_key, lo[i])
            single_run = methods["single"]["runs"][i]
            runs.append(
                {
                    "method": method,
                    **settings[i],
                    "seed": seeds[i],
                    "samples": preset["single"],
                    **{m: metrics[m] for m in ("crash", "success", "timeout", "time_to_cross")},
                    "checkpoint": single_run["checkpoint"],
                }
            )
        wall = time.perf_counter() - t0
        for r in runs:
            r["wall_time_s"] = wall / len(runs) + methods["single"]["wall_time_s"] / len(runs)
        methods[method] = {"runs": runs, "wall_time_s": wall, "samples_per_run": preset["single"]}
        save()

    for method in ("maxsum_correction", "maxmin_correction"):
        if method not in methods:
            # Each correction's checkpoint names its own frozen network (same folder).
            frozen = [
                {"lo_checkpoint": Path(r["checkpoint"]).name} for r in methods["single"]["runs"]
            ]
            train(method, lo, frozen)
    if "dqn" not in methods:
        train("dqn")
    if extensions:
        controller(out, preset, env, methods, seeds, settings, save, train)
    payload = save()
    plot(payload, out / "pareto.png")
    return payload


@command
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.crosswalk_pareto",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=out_dir, required=True)
    parser.add_argument("--quick", action="store_true", help="the quick preset (minutes)")
    parser.add_argument("--configs", type=positive_int, default=None, help="sampled schedules")
    parser.add_argument("--select", choices=SELECTIONS, default="best", help=SELECT_HELP)
    parser.add_argument("--env", choices=sorted(cw.ENVS), default=cw.DEFAULT_ENV, help=cw.ENV_HELP)
    distributed.add_arguments(parser)
    args = parser.parse_args(argv)
    payload = run(args.out, "quick" if args.quick else "full", args.configs, args.select, args.env)
    print_summary(payload)
    print(f"wrote {args.out / 'pareto.json'} and {args.out / 'pareto.png'}")


if __name__ == "__main__":
    join_processes()  # several processes: before JAX starts
    use_all_cores()
    main()
