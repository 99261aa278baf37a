"""F1 beyond the paper: the learned methods with the season observed (``time_aware=True``),
against the time-aware DP optimum, with the budgets and seeds of :mod:`experiments.fisheries_f1`.
"""

from __future__ import annotations

import time

import jax

from dcjax import corrections, dqn, fusion, presets, sweep
from dcjax.evaluate import make_evaluator
from envs_jax.fisheries import Fisheries, multi_boat
from envs_jax.wrappers import GlobalReward
from experiments import fisheries_methods as fm
from experiments.fisheries_methods import EPISODES, single_networks, summary
from experiments.training import discard_state, train_and_save

TIME_AWARE = ("ta_max_sum", "ta_max_sum_correction", "ta_decomposed_dqn", "ta_vdn")


def time_aware(out, preset, results, run_seeds, num_envs, key, refs, correction, save) -> None:
    """Decomposed DQN, VDN, max-sum and its correction with ``time_aware=True`` (the season in
    every observation; each boat's local value sees its region and the season), trained with
    the horizon as a termination (:func:`experiments.fisheries_methods.time_aware_env`),
    scored on the 10-boat problem and as a percentage of the time-aware DP optimum. The same
    budgets and seeds as the stationary methods; results under ``ta_*``."""
    if all(m in results for m in TIME_AWARE):
        return
    env, learn_env = Fisheries(), fm.time_aware_env()
    params = multi_boat(time_aware=True)
    build = fm.Build(params, correction)
    n = params.n_boats
    optimum = refs["dp_time_aware"]
    single_q, _, single_params, single_wall = single_networks(
        preset, num_envs, run_seeds, out, "f1_ta_single", time_aware=True
    )

    per_boat = fm.per_boat_single_q(single_q, fm.time_aware_local_values)

    if "ta_max_sum" not in results:
        t0 = time.perf_counter()
        policy = lambda k, obs, lo: fusion.joint_argmax(per_boat(obs, lo))  # noqa: E731
        run = make_evaluator(env, params, policy, EPISODES, 100)
        scores = [run(jax.random.fold_in(key, 80 + i), p).mean for i, p in enumerate(single_params)]
        wall = single_wall + time.perf_counter() - t0
        results["ta_max_sum"] = time_aware_summary(scores, preset["single"], wall, optimum)
        save(refs)
    dqn_cfg = fm.config_for(preset, preset["dqn"], num_envs)
    learners = {  # name -> (trainer, HParams per seed, samples, extra wall time)
        "ta_max_sum_correction": (
            dqn.make_train(
                fm.config_for(preset, preset["correction"], num_envs),
                correction.train_env(learn_env),
                fm.q_model("max_sum_correction", build),
                params,
                eval_env=env,
            ),
            [
                presets.FISHERIES_HPARAMS.replace(q=corrections.Hyper(w=1.0, lo=p))
                for p in single_params
            ],
            preset["single"] + preset["correction"],
            single_wall,
        ),
        "ta_decomposed_dqn": (
            dqn.make_train(
                dqn_cfg,
                GlobalReward(learn_env),
                fm.q_model("decomposed_dqn", build),
                params,
                eval_env=env,
            ),
            [presets.FISHERIES_HPARAMS] * len(run_seeds),
            preset["dqn"],
            0.0,
        ),
        "ta_vdn": (
            dqn.make_train(
                dqn_cfg,
                learn_env,
                fm.q_model("vdn", build),
                params,
                eval_env=env,
            ),
            [presets.FISHERIES_HPARAMS] * len(run_seeds),
            preset["dqn"],
            0.0,
        ),
    }
    for name, (trainer, hps, samples, extra_wall) in learners.items():
        if name in results:
            continue
        hp = sweep.stack(hps)
        settings = [{"seed": s} for s in run_seeds]
        network = {"method": name, "hidden": list(presets.FISHERIES_HIDDEN), "boats": n}
        score = lambda r, trainer=trainer, hp=hp: fm.chosen_scores(
            r, trainer, params, preset["select"], hp
        )
        trained = train_and_save(
            trainer, run_seeds, hp, settings, out, f"f1_{name}", network, score, mode="vmap"
        )
        wall = trained.wall_time_s
        results[name] = time_aware_summary(trained.scores, samples, extra_wall + wall, optimum)
        save(refs)
        discard_state(out, f"f1_{name}")


def time_aware_summary(scores, samples, wall, optimum) -> dict:
    """:func:`experiments.fisheries_methods.summary` against the time-aware optimum."""
    result = summary(scores, samples, wall, optimum)
    result["percent_of_time_aware_optimum"] = result.pop("percent_of_stationary_optimum")
    return result
