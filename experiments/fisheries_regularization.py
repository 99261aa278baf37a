"""The choice of lambda for F1's regularised corrections, on held-out seeds
(``python -m experiments.fisheries regularization --out DIR``)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from dcjax import dqn, sweep
from envs_jax.fisheries import Fisheries, multi_boat
from experiments import fisheries_methods as fm
from experiments.common import holds_out, machine, mean_stderr, write_json
from experiments.fisheries_f1 import LAMBDAS, NUM_ENVS, PRESETS, SELECTION_SEEDS
from experiments.fisheries_methods import REGULARIZATION, single_networks
from experiments.training import check_select, run_sweep


@holds_out
def select_regularization(
    out: Path,
    preset_name: str = "full",
    seeds: tuple[int, ...] = SELECTION_SEEDS,
    lambdas: tuple[float, ...] = LAMBDAS,
    select: str = "best",
    correction: fm.CorrectionSettings = fm.PAPER_CORRECTION,
) -> dict:
    """Choose lambda of the regularised max-sum correction on held-out seeds.

    Single networks for ``seeds`` (never the figure's 0..4), then one sweep of the max-sum
    correction over ``lambdas`` x ``seeds`` at the preset's budgets (all runs in one vmapped
    program). Writes ``DIR/fisheries_regularization.json``: per lambda the per-seed scores, mean
    and standard error; the best lambda by mean. Prints nothing; the caller reports.

    ``select`` picks the networks as the figure does (``figure``): ``"best"``, each run's best
    snapshot of the preset's evaluations, scored on new episodes; ``"final"``, the last
    networks, the corrections evaluated once at the end (the procedure that chose
    ``REGULARIZATION``).
    """
    if preset_name not in PRESETS:
        raise ValueError(f"unknown preset {preset_name!r}: one of {sorted(PRESETS)}")
    if not lambdas or min(lambdas) < 0:
        raise ValueError(f"lambdas must be a non-empty list of values >= 0, got {lambdas}")
    check_select(select)
    preset = {**PRESETS[preset_name], "select": select}
    num_envs = preset.get("num_envs", NUM_ENVS)
    seeds = list(seeds)
    t0 = time.perf_counter()
    _, _, single_params, _ = single_networks(preset, num_envs, seeds, out, "lambda_single")
    env, params = Fisheries(), multi_boat()
    corrected = fm.q_model("max_sum_correction_reg", fm.Build(params, correction))
    every = {"final": {"eval_every": preset["correction"]}, "best": {}}[select]
    cfg = fm.config_for({**preset, **every}, preset["correction"], num_envs)
    trainer = dqn.make_train(cfg, correction.train_env(env), corrected, params, eval_env=env)
    runs = [(lam, i) for lam in lambdas for i in range(len(seeds))]
    hp = sweep.stack([fm.correction_hparams(lam, single_params[i]) for lam, i in runs])
    settings = [{"lam": lam, "seed": seeds[i]} for lam, i in runs]
    # No state checkpoints: 30 replay buffers would be gigabytes; a rerun repeats this sweep.
    res = run_sweep(
        trainer,
        [seeds[i] for _, i in runs],
        hp,
        settings,
        out,
        "lambda_correction",
        resume_state=False,
        mode="vmap",
    )
    _, _, scores = fm.chosen_scores(res, trainer, params, select, hp)
    by_lambda = {}
    for lam in lambdas:
        picked = [float(scores[j]) for j, (lam_j, _) in enumerate(runs) if lam_j == lam]
        by_lambda[f"{lam:g}"] = {
            "scores": picked,
            **mean_stderr(picked),
            "samples": preset["correction"],
        }
    best = max(by_lambda, key=lambda k: by_lambda[k]["mean"])
    payload = {
        "by_lambda": by_lambda,
        "best_lambda": float(best),
        "in_use": REGULARIZATION,
        "settings": {
            "preset": preset_name,
            "seeds": seeds,
            "lambdas": list(lambdas),
            "method": "max-sum correction, w = 1, greedy evaluation",
            "correction": dataclasses.asdict(correction),
            "select": select,
            "wall_time_s": time.perf_counter() - t0,
            "machine": machine(),
        },
    }
    write_json(out / "fisheries_regularization.json", payload)
    return payload
