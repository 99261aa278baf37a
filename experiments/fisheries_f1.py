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
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dcjax import corrections, dqn, fusion, parallel, planning, presets, sweep  # noqa: E402
from dcjax.evaluate import fixed_or_random_policy, make_evaluator, switch_policy  # noqa: E402
from dcjax.networks import zero_params  # noqa: E402
from envs_jax.fisheries import Fisheries, multi_boat, single_boat  # noqa: E402
from envs_jax.wrappers import GlobalReward  # noqa: E402
from experiments import fisheries_methods as fm  # noqa: E402
from experiments import plotting  # noqa: E402
from experiments.common import (
    holds_out,
    machine,
    mean_stderr,
    read_json,  # noqa: E402
    shifted_seeds,
    write_json,
)
from experiments.training import (  # noqa: E402
    check_select,
    discard_state,
    pick_and_save,
    run_sweep,
    train_and_save,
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
EPISODES = 100
DP_GRID = 1000  # stock levels of the DP oracle (spec/fisheries.md)
NUM_ENVS = 16
LEARNED = ("max_sum", "max_sum_correction", "decomposed_dqn", "vdn", "dp_correction")  # prefixes
# lambda of the regularised corrections (lambda * mean(delta^2), spec/algorithms.md): chosen by
# ``select_regularization`` on held-out seeds (never the figure's) under the default
# corrections (global_sum, random init, best snapshots): the best mean, see
# docs/fisheries_regularization_global_sum.json.
REGULARIZATION = 0.03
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


def _summary(scores, samples, wall, optimum) -> dict:
    scores = np.asarray(scores, float)
    return {
        "scores": scores.tolist(),
        **mean_stderr(scores),
        "samples": samples,
        "wall_time_s": wall,
        "percent_of_stationary_optimum": (100 * scores / optimum).tolist(),
    }


def single_networks(
    preset: dict,
    num_envs: int,
    seeds: list[int],
    out: Path,
    name: str,
    time_aware: bool = False,
):
    """Train (or resume) the single-boat network of every seed on the local problem; save
    the chosen ones (``preset["select"]``, else the last). Returns (Q-model, their scores on
    the local problem, params per seed, wall time). ``time_aware``: the season in the
    observation and the horizon a termination (:func:`time_aware_env`)."""
    local = single_boat(time_aware=time_aware)
    single_q = fm.q_model("single_boat", fm.Build(multi_boat(time_aware=time_aware)))
    trainer = dqn.make_train(
        fm.config_for(preset, preset["single"], num_envs),
        fm.time_aware_env() if time_aware else Fisheries(),
        single_q,
        local,
        eval_env=Fisheries(),
    )
    hp = sweep.stack([presets.FISHERIES_HPARAMS] * len(seeds))
    settings = [{"seed": s} for s in seeds]
    network = {
        "method": "single_boat",
        "hidden": list(presets.FISHERIES_HIDDEN),
        "time_aware": time_aware,
    }
    select = preset.get("select", "final")
    score = lambda r: fm.chosen_scores(r, trainer, local, select)
    trained = train_and_save(trainer, seeds, hp, settings, out, name, network, score)
    discard_state(out, name)
    flat = trained.result.state.params if trained.flat is None else trained.flat
    flat = np.asarray(flat)
    params = [trainer.unravel(jnp.asarray(f)) for f in flat]
    return single_q, trained.scores, params, trained.wall_time_s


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
            results[method] = _summary(scores, samples, extra_wall + wall, optimum)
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
            results[name] = _summary([res.mean], 0, time.perf_counter() - t0, optimum)
            results[name]["stderr"] = res.stderr  # over episodes (one policy)
    save(refs)

    single_params, single_wall = None, 0.0
    if any(m not in results for m in ("max_sum", *CORRECTED_SINGLE)):
        _, single_scores, single_params, single_wall = single_networks(
            preset, num_envs, run_seeds, out, "f1_single"
        )
        # The local problem's own score (its DP optimum is 13.864), for reference.
        results["single_network_local_score"] = _summary(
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
        results["max_sum"] = _summary(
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


# Beyond the paper: the learned methods with the season observed, against the time-aware DP.
TIME_AWARE = ("ta_max_sum", "ta_max_sum_correction", "ta_decomposed_dqn", "ta_vdn")


def time_aware(out, preset, results, run_seeds, num_envs, key, refs, correction, save) -> None:
    """Decomposed DQN, VDN, max-sum and its correction with ``time_aware=True`` (the season in
    every observation; each boat's local value sees its region and the season), trained with
    the horizon as a termination (:func:`time_aware_env`), scored on the 10-boat problem and
    as a percentage of the time-aware DP optimum. The same budgets and seeds as the
    stationary methods; results under ``ta_*``."""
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
        results["ta_max_sum"] = _time_aware_summary(scores, preset["single"], wall, optimum)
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
        results[name] = _time_aware_summary(trained.scores, samples, extra_wall + wall, optimum)
        save(refs)
        discard_state(out, f"f1_{name}")


def _time_aware_summary(scores, samples, wall, optimum) -> dict:
    summary = _summary(scores, samples, wall, optimum)
    summary["percent_of_time_aware_optimum"] = summary.pop("percent_of_stationary_optimum")
    return summary


ORDER = [
    "random",
    "fixed_1.0",
    "fixed_0.5",
    "fixed_0.3",
    "fixed_0.1",
    "max_sum",
    "max_sum_correction",
    "max_sum_correction_reg",
    "decomposed_dqn",
    "vdn",
    "dp_correction",
    "dp_correction_reg",
    *TIME_AWARE,
]
LABELS = {
    "random": "random",
    "fixed_1.0": "greedy 1.0",
    "fixed_0.5": "0.5",
    "fixed_0.3": "0.3",
    "fixed_0.1": "conservative 0.1",
    "max_sum": "max-sum",
    "max_sum_correction": "max-sum +\ncorrection",
    "max_sum_correction_reg": f"max-sum +\ncorr., λ={REGULARIZATION:g}",
    "decomposed_dqn": "decomposed\nDQN",
    "vdn": "VDN",
    "dp_correction": "DP prior +\ncorrection",
    "dp_correction_reg": f"DP prior +\ncorr., λ={REGULARIZATION:g}",
    "ta_max_sum": "time-aware\nmax-sum",
    "ta_max_sum_correction": "time-aware\nmax-sum + corr.",
    "ta_decomposed_dqn": "time-aware\ndecomposed DQN",
    "ta_vdn": "time-aware\nVDN",
}


def plot(payload: dict, path: Path) -> None:
    methods = payload["methods"]
    names = [m for m in ORDER if m in methods]
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(11 + 0.8 * sum(m in TIME_AWARE for m in names), 4.8))
    means = [methods[m]["mean"] for m in names]
    errs = [methods[m]["stderr"] for m in names]
    colours = [
        "#8c6bb1" if m in TIME_AWARE else "#2f6db3" if m.startswith(LEARNED) else "#9aa5b1"
        for m in names
    ]
    ax.bar(x - 0.18, means, 0.36, yerr=errs, capsize=3, color=colours, label="dcjax (ours)")
    paper = payload["paper"]
    ax.bar(
        [i + 0.18 for i, m in enumerate(names) if m in paper],
        [paper[m] for m in names if m in paper],
        0.36,
        color="#e3a33b",
        label="paper",
    )
    refs = payload["references"]
    ax.axhline(
        refs["dp_stationary"],
        color="#2e9b4e",
        ls="--",
        lw=1.2,
        label=f"DP best stationary ({refs['dp_stationary']:.2f})",
    )
    ax.axhline(
        refs["dp_time_aware"],
        color="#2e9b4e",
        ls=":",
        lw=1.2,
        label=f"DP best time-aware ({refs['dp_time_aware']:.2f})",
    )
    for i, m in enumerate(names):
        text = f"{means[i]:.2f}"
        if m in TIME_AWARE:  # the second group: its share of the time-aware optimum
            text += f"\n{100 * means[i] / refs['dp_time_aware']:.0f}%"
        ax.text(i - 0.18, means[i] + errs[i] + 0.2, text, ha="center", fontsize=7)
    if any(m in TIME_AWARE for m in names):
        first = min(i for i, m in enumerate(names) if m in TIME_AWARE)
        ax.axvline(first - 0.5, color="k", lw=0.6)
    ax.set_xticks(x, [LABELS[m] for m in names], fontsize=7)
    ax.set_ylabel("score (sum over 100 seasons of the mean reward)")
    seeds = payload["settings"]["preset"]["seeds"]
    ax.set_title(
        f"Fisheries, 10 boats: learned methods over {seeds} seeds (mean, standard "
        "error); 100 episodes each"
    )
    ax.legend(fontsize=8, loc="upper left")
    ax.set_ylim(0, max(15.5, max(means) + 1.5))
    fig.tight_layout()
    plotting.save(fig, path, dpi=120)
