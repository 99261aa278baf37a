"""Figure F1: the fisheries bar chart (``python -m experiments.fisheries figure``).

Policies on the 10-boat problem, each scored on 100 episodes of 100 seasons (the paper's
score, the sum over seasons of the mean individual reward):

* random and the fixed shares 1.0, 0.5, 0.3, 0.1;
* max-sum: every boat acts by the single-boat network on its own region (trained on the local
  problem with 100k samples); no training on the 10-boat problem;
* max-sum with correction: per-boat corrections ``Q_single(s_i, a_i) + delta_i(s, a_i)`` on the
  frozen single network of the same seed, 60k more samples, trained on the global reward (the
  sum over boats, decomposed DQN's signal; :class:`fm.CorrectionSettings` has the other levels)
  with randomly initialised output layers; as the paper (no regulariser) and with
  ``lambda * mean(delta^2)``, lambda = ``REGULARIZATION`` (chosen on held-out seeds by
  ``select_regularization``);
* decomposed DQN: one network per boat on the full state, the global reward, 160k samples;
* VDN for the boats (beyond the paper): a shared per-boat network, team value = mean, 160k;
* a correction on the DP Q-table of the local problem (a model-based prior), 60k samples,
  without and with the regulariser;
* the DP optima (best stationary and best time-aware policy) as reference lines.

Each learned network is its run's best in-program snapshot, scored again on 100 new episodes
(``select="best"``, the default, as the paper's released code; ``"final"``: the last network).
Learned methods run 10 seeds each (the full preset; 3 in the quick one), all seeds of a method
in one program; the four corrections (two priors, two lambdas) are one program too, as their
prior and lambda are hyperparameters, and the baselines and max-sum share one evaluator.
Results are written to ``DIR/fisheries.json`` after every method, so a rerun skips the
finished ones.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dcjax import corrections, dqn, fusion, parallel, planning, presets, sweep
from dcjax.evaluate import fixed_or_random_policy, make_evaluator, switch_policy
from dcjax.networks import zero_params
from envs_jax.fisheries import Fisheries, multi_boat
from envs_jax.wrappers import GlobalReward
from experiments import fisheries_methods as fm
from experiments.common import (
    holds_out,
    machine,
    read_json,
    shifted_seeds,
    write_json,
)
from experiments.fisheries_f1_figure import plot
from experiments.fisheries_methods import EPISODES, REGULARIZATION, single_networks, summary
from experiments.fisheries_time_aware import time_aware
from experiments.training import (
    check_select,
    discard_state,
    pick_and_save,
    run_sweep,
)

PAPER = {
    "random": 0.84,
    "fixed_1.0": 0.42,
    "fixed_0.5": 0.86,
    "fixed_0.3": 12.47,
    "fixed_0.1": 8.47,
    "max_sum": 12.62,
    "max_sum_correction": 13.89,
    "decomposed_dqn": 13.77,
}
PRESETS = {
    # eval_every: samples between in-program evaluations (divides every budget).
    "full": {
        "seeds": 10,
        "single": 100_000,
        "correction": 60_000,
        "dqn": 160_000,
        "eval_every": 20_000,
    },
    "quick": {
        "seeds": 3,
        "single": 20_000,
        "correction": 12_000,
        "dqn": 32_000,
        "eval_every": 4_000,
    },
    # For tests only (experiments.reproduce --preset tiny), with a coarse DP grid.
    "tiny": {
        "seeds": 2,
        "single": 4_000,
        "correction": 2_000,
        "dqn": 4_000,
        "eval_every": 2_000,
        "dp_grid": 200,
        "num_envs": 4,  # one update per vector step: a smaller program to compile
    },
}
DP_GRID = 1000  # stock levels of the DP oracle (spec/fisheries.md)
NUM_ENVS = 16
SELECTION_SEEDS = (100, 101, 102, 103, 104)
LAMBDAS = (0.0, 0.01, 0.03, 0.1, 0.3, 1.0)
CORRECTED_SINGLE = ("max_sum_correction", "max_sum_correction_reg")  # lambda 0, REGULARIZATION
# The corrections of F1: name -> (prior: 0 the max-sum of single networks, 1 the DP table; lambda)
CORRECTIONS = {
    "max_sum_correction": (0, 0.0),
    "max_sum_correction_reg": (0, REGULARIZATION),
    "dp_correction": (1, 0.0),
    "dp_correction_reg": (1, REGULARIZATION),
}


@holds_out
def figure(
    out: Path,
    quick: bool = False,
    seeds: int | None = None,
    preset_name: str | None = None,
    select: str = "best",
    correction: fm.CorrectionSettings = fm.PAPER_CORRECTION,
    base_seed: int = 0,
    extensions: bool = True,
) -> dict:
    """Run (or resume) F1; ``preset_name`` ("full", "quick", "tiny") overrides ``quick``.
    ``extensions``: also the time-aware methods beyond the paper (:func:`time_aware`).
    ``base_seed``: the runs' seeds are ``1000 * base_seed + i``, clear of the held-out
    ``SELECTION_SEEDS`` for any base seed, and the evaluation episodes shift with it.
    ``select``: which network of each learned run is kept, saved and scored
    (``experiments.training.SELECTIONS``). ``correction``: how the corrections train."""
    preset_name = preset_name or ("quick" if quick else "full")
    if preset_name not in PRESETS:
        raise ValueError(f"unknown preset {preset_name!r}: one of {sorted(PRESETS)}")
    check_select(select)
    preset = {
        **PRESETS[preset_name],
        "select": select,
        "correction_settings": dataclasses.asdict(correction),
        "base_seed": base_seed,
    }
    if seeds is not None:
        preset["seeds"] = seeds
    path = out / "fisheries.json"
    results: dict = {}
    if path.exists():
        old = read_json(path)
        if old.get("settings", {}).get("preset") == preset:
            results = old["methods"]  # resume: keep finished methods
    env, params = Fisheries(), multi_boat()
    run_seeds = shifted_seeds(base_seed, preset["seeds"])
    key = jax.random.fold_in(jax.random.key(2026), base_seed)
    if set(run_seeds) & set(SELECTION_SEEDS):
        raise ValueError(f"seeds {run_seeds} overlap the held-out seeds {SELECTION_SEEDS}")

    def save(refs):
        payload = {
            "methods": results,
            "references": refs,
            "paper": PAPER,
            "settings": {
                "preset": preset,
                "episodes": EPISODES,
                "num_envs": num_envs,
                "hparams": dataclasses.asdict(presets.FISHERIES_HPARAMS),
                "hidden": list(presets.FISHERIES_HIDDEN),
                "machine": machine(),
            },
        }
        write_json(path, payload)
        return payload

    # -- references: the DP optima of the 10-boat problem (aggregate model, grid 1000) -------
    grid = preset.get("dp_grid", DP_GRID)
    num_envs = preset.get("num_envs", NUM_ENVS)
    model10 = planning.build(params, grid)
    start = float(params.initial_population)
    stationary = planning.solve_stationary(model10)
    refs = {
        "dp_stationary": model10.interpolate(
            planning.evaluate_finite(model10, stationary.policy), start
        ),
        "dp_time_aware": model10.interpolate(planning.solve_time_aware(model10).value[0], start),
    }
    optimum = refs["dp_stationary"]

    build = fm.Build(params, correction, grid)
    single_q = fm.q_model("single_boat", build)
    q_single_per_boat = fm.per_boat_single_q(single_q)
    blank = zero_params(single_q)  # where a run or policy has no single network

    # -- the learned methods on the 10-boat problem: three programs -------------------------
    correction_cfg = fm.config_for(preset, preset["correction"], num_envs)
    dqn_cfg = fm.config_for(preset, preset["dqn"], num_envs)
    # The corrections: of each seed's own frozen single network (max-sum prior) and of the DP
    # Q-table of the local problem (model-based prior), each without and with the
    # regulariser; one program, as the prior and lambda are hyperparameters.
    corrected = fm.q_model("corrections", build)

    def correction_variants(single_params, single_wall=0.0):
        """[(name, HParams per seed, samples, extra wall time)]; ``single_params`` None: blanks
        of their shapes (enough to compile). ``single_wall``: the single networks' training
        time, which the corrections of them count in theirs."""
        nets = single_params or [blank] * len(run_seeds)
        return [
            (
                name,
                [
                    fm.correction_hparams(lam, corrections.PriorChoice(jnp.int32(prior), p))
                    for p in (nets if prior == 0 else [blank] * len(run_seeds))
                ],
                preset["correction"] + (preset["single"] if prior == 0 else 0),
                single_wall if prior == 0 else 0.0,
            )
            for name, (prior, lam) in CORRECTIONS.items()
        ]

    hp_plain = [presets.FISHERIES_HPARAMS] * len(run_seeds)
    programs = {  # name -> (trainer, variants(single params, their wall time))
        "corrections": (
            dqn.make_train(
                correction_cfg, correction.train_env(env), corrected, params, eval_env=env
            ),
            correction_variants,
        ),
        "decomposed_dqn": (
            dqn.make_train(
                dqn_cfg,
                GlobalReward(env),
                fm.q_model("decomposed_dqn", build),
                params,
                eval_env=env,
            ),
            lambda *_: [("decomposed_dqn", hp_plain, preset["dqn"], 0.0)],
        ),
        "vdn": (
            dqn.make_train(dqn_cfg, env, fm.q_model("vdn", build), params),
            lambda *_: [("vdn", hp_plain, preset["dqn"], 0.0)],
        ),
    }

    def todo(variants):
        return [v for v in variants if v[0] not in results]

    def sweep_inputs(variants):
        """The seeds and stacked HParams of one sweep over ``variants`` x seeds."""
        return run_seeds * len(variants), sweep.stack([h for _, hps, *_ in variants for h in hps])

    # Their compilation runs in the background from here, overlapping the baselines, the
    # single networks and then each other's training.
    ahead = {}
    for name, (trainer, variants) in programs.items():
        if pending := todo(variants(None)):
            seeds_all, hp = sweep_inputs(pending)
            ahead[name] = parallel.compile_ahead(trainer, sweep.run_keys(seeds_all), hp, "vmap")

    def learned(name, single_params, single_wall):
        """Train a program's unfinished variants as one sweep, then record each method."""
        trainer, variants = programs[name]
        pending = todo(variants(single_params, single_wall))
        if not pending:
            return
        ahead[name].result()
        t0 = time.perf_counter()
        settings = [{"seed": s} for s in run_seeds]
        seeds_all, hp = sweep_inputs(pending)
        res = run_sweep(
            trainer,
            seeds_all,
            hp,
            [{"method": m, **s} for m, *_ in pending for s in settings],
            out,
            f"f1_{pending[0][0]}",
            mode="vmap",  # about 2x faster than map here; deterministic for a given sweep
        )
        wall = (time.perf_counter() - t0) / len(pending)
        for j, (method, _, samples, extra_wall) in enumerate(pending):
            part = res.select(list(range(j * len(run_seeds), (j + 1) * len(run_seeds))))
            network = {
                "method": method,
                "hidden": list(presets.FISHERIES_HIDDEN),
                "boats": params.n_boats,
            }
            rows = slice(j * len(run_seeds), (j + 1) * len(run_seeds))
            hp_part = jax.tree.map(lambda x, rows=rows: x[rows], hp)
            score = lambda r, hp_part=hp_part: fm.chosen_scores(
                r, trainer, params, preset["select"], hp_part
            )
            trained = pick_and_save(part, trainer, settings, out, f"f1_{method}", network, score)
            selected, scores = trained.selected, trained.scores
            results[method] = summary(scores, samples, extra_wall + wall, optimum)
            if selected is not None:
                results[method]["selected_at"] = [s["samples"] for s in selected]
            results[method]["curve_mean"] = np.mean(part.metrics["eval_score"], axis=0).tolist()
            results[method]["curve_samples"] = part.metrics["samples"][0].tolist()
        save(refs)
        discard_state(out, f"f1_{pending[0][0]}")

    # -- baselines, the single-boat network, then max-sum: every baseline and max-sum policy
    # in one evaluator (one program): theta = (0, (share index or -1, -)) or (1, (-, network))
    max_sum_policy = lambda k, obs, lo: fusion.joint_argmax(q_single_per_boat(obs, lo))
    run_policy = make_evaluator(
        env,
        params,
        switch_policy(fixed_or_random_policy(env.action_space(params)), max_sum_policy),
        EPISODES,
        100,
    )
    for i, (name, theta) in enumerate(
        [("random", -1)] + [(f"fixed_{a}", j) for j, a in enumerate(params.actions)]
    ):
        if name not in results:
            t0 = time.perf_counter()
            res = run_policy(jax.random.fold_in(key, i), (jnp.int32(0), (jnp.int32(theta), blank)))
            results[name] = summary([res.mean], 0, time.perf_counter() - t0, optimum)
            results[name]["stderr"] = res.stderr  # over episodes (one policy)
    save(refs)

    single_params, single_wall = None, 0.0
    if any(m not in results for m in ("max_sum", *CORRECTED_SINGLE)):
        _, single_scores, single_params, single_wall = single_networks(
            preset, num_envs, run_seeds, out, "f1_single"
        )
        # The local problem's own score (its DP optimum is 13.864), for reference.
        results["single_network_local_score"] = summary(
            single_scores, preset["single"], single_wall, optimum
        )
    if "max_sum" not in results:
        t0 = time.perf_counter()
        scores = [
            run_policy(
                jax.random.fold_in(key, 50 + i), (jnp.int32(1), (jnp.int32(-1), single_params[i]))
            ).mean
            for i in range(len(run_seeds))
        ]
        results["max_sum"] = summary(
            scores, preset["single"], single_wall + time.perf_counter() - t0, optimum
        )
        save(refs)

    for name in programs:
        learned(name, single_params, single_wall)
    if extensions:
        time_aware(out, preset, results, run_seeds, num_envs, key, refs, correction, save)
    payload = save(refs)
    plot(payload, out / "fisheries.png")
    return payload
