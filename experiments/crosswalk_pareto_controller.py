"""F2 beyond the paper: the rule-based controller as a policy, the greedy policy of its
evaluated Q^pi, and the correction of that Q^pi, scored like the paper's methods of
:mod:`experiments.crosswalk_pareto`."""

from __future__ import annotations

import time
from pathlib import Path

import jax
from tqdm import tqdm

from dcjax.evaluate import make_evaluator
from envs_jax import crosswalk as cw
from experiments import crosswalk_methods as cm
from experiments.controller_values import controller_values
from experiments.crosswalk_problem import crossing_metrics


def controller(out, preset, env, methods, seeds, settings, save, train) -> None:
    """Beyond the paper: the rule-based controller itself (one fixed policy, scored on each
    run's own new episodes, so its spread is the episodes' noise), the greedy policy of its
    Q^pi (evaluated for ``preset["single"]`` samples, the single network's budget, one
    evaluation per run) and the correction of that Q^pi with each run's sampled schedule."""
    key = jax.random.key(2020)
    episodes = preset["episodes"]

    def scored_runs(method, evaluate, lo, samples, checkpoints=None):
        runs = []
        for i in tqdm(range(len(seeds)), desc=f"pareto_{method}"):
            metrics = evaluate(jax.random.fold_in(key, seeds[i]), None if lo is None else lo[i])
            runs.append(
                {
                    "method": method,
                    **settings[i],
                    "seed": seeds[i],
                    "samples": samples,
                    **{m: metrics[m] for m in ("crash", "success", "timeout", "time_to_cross")},
                    **({} if checkpoints is None else {"checkpoint": checkpoints[i]}),
                }
            )
        return runs

    if "controller" not in methods:
        t0 = time.perf_counter()
        params = cw.evaluation(env)
        policy = cm.controller_policy(env)
        run = make_evaluator(
            cm.history_env(), params, lambda k, o, _: policy(k, o), episodes, params.max_steps
        )
        evaluate = lambda k, _: crossing_metrics(run(k), params)
        runs = scored_runs("controller", evaluate, None, 0)
        wall = time.perf_counter() - t0
        methods["controller"] = {"runs": runs, "wall_time_s": wall, "samples_per_run": 0}
        save()
    if "controller_qpi" in methods and "controller_correction" in methods:
        return
    samples = preset["single"]
    values = controller_values(
        out, "pareto_controller_qpi", seeds, samples, 0, env, **cm.evaluation_overrides(preset)
    )
    qpi = values.params(out, samples)
    if "controller_qpi" not in methods:
        t0 = time.perf_counter()
        evaluate = cm.controller_qpi_evaluator(episodes, env)
        runs = scored_runs("controller_qpi", evaluate, qpi, samples, values.checkpoints[samples])
        wall = values.wall_time_s + time.perf_counter() - t0
        for r in runs:
            r["wall_time_s"] = wall / len(runs)
        methods["controller_qpi"] = {"runs": runs, "wall_time_s": wall, "samples_per_run": samples}
        save()
    if "controller_correction" not in methods:
        frozen = [{"lo_checkpoint": Path(p).name} for p in values.checkpoints[samples]]
        train("controller_correction", qpi, frozen)
        # The budget of a controller correction counts its policy evaluation's samples too.
        for r in methods["controller_correction"]["runs"]:
            r["evaluation_samples"] = samples
        save()
