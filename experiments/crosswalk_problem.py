"""The crosswalk as the learners see it, and how a trained network is scored.

The k-Markov history the networks take (:func:`history_env`), the networks built on it
(:func:`network_for`), the paper's metrics (:func:`crossing_metrics`), and the scoring of a
run's chosen network (:func:`chosen_metrics`), shared by every crosswalk experiment.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from dcjax import dqn
from dcjax.evaluate import EvalResult
from dcjax.networks import mlp_qmodel
from envs_jax import crosswalk as cw
from envs_jax.wrappers import KMarkov
from experiments.training import chosen, rescore_rows, run_hypers

HISTORY = 4  # the paper's k-Markov approximation


def history_env() -> KMarkov:
    """The crosswalk seen through the last ``HISTORY`` observations, as the networks see it."""
    return KMarkov(cw.Crosswalk(), HISTORY)


@jax.jit
def example_observation(params: cw.CrosswalkParams) -> jax.Array:
    """The k-Markov input at the reset of key 0, the example the networks are built from.

    Jitted, so each configuration's reset compiles once per process; run eagerly, its ~150
    operations compiled one at a time (2.5 s in every process)."""
    return history_env().reset(jax.random.key(0), params)[0]


def network_for(params: cw.CrosswalkParams, hidden) -> tuple:
    env = history_env()
    obs = example_observation(params)
    n_actions = len(params.accelerations)
    network = {
        "hidden": list(hidden),
        "n_actions": n_actions,
        "dueling": True,
        "heads": [],
        "obs_shape": list(obs.shape),
        "history": HISTORY,
    }
    return env, mlp_qmodel(obs, n_actions, tuple(hidden), dueling=True), network


def learned_metrics(metrics: dict, i: int, chunk: int, params: cw.CrosswalkParams) -> dict:
    """The crossing metrics of run ``i`` at evaluation ``chunk`` of a training run."""
    return {
        "crash": float(metrics["eval_rate_crash"][i, chunk]),
        "success": float(metrics["eval_rate_success"][i, chunk]),
        "timeout": float(metrics["eval_rate_timeout"][i, chunk]),
        "time_to_cross": time_to_cross(float(metrics["eval_length_success"][i, chunk]), params),
    }


def time_to_cross(steps: float, params: cw.CrosswalkParams) -> float | None:
    """Mean decision steps of the successful episodes in seconds; None (JSON null) if none."""
    return None if math.isnan(steps) else steps * params.decision_period


def crossing_metrics(result: EvalResult, params: cw.CrosswalkParams) -> dict:
    """The paper's metrics: outcome rates (fractions) and the mean time to cross (seconds)."""
    return {
        "crash": result.rate("crash"),
        "success": result.rate("success"),
        "timeout": result.rate("timeout"),
        "time_to_cross": time_to_cross(result.mean_length("success"), params),
        "episodes": int(len(result.scores)),
    }


def rescore(
    trainer: dqn.Trainer,
    flat: np.ndarray,
    params: cw.CrosswalkParams,
    episodes: int,
    seed=0,
    hypers: list | None = None,
) -> list[dict]:
    """Greedy crossing metrics of each row of ``flat`` (runs, P) on ``episodes`` episodes of
    ``params`` from ``jax.random.key(seed)``: the episodes of ``evaluate --checkpoint``.
    ``hypers``: each run's ``HParams.q`` (a correction's weight and frozen network), if any."""
    results = rescore_rows(
        trainer, history_env, params, episodes, params.max_steps, flat, hypers, seed
    )
    return [crossing_metrics(r, params) for r in results]


def chosen_metrics(
    result,
    trainer: dqn.Trainer,
    params: cw.CrosswalkParams,
    select: str,
    episodes: int,
    hparams=None,
    eval_seed: int = 0,
):
    """Each run's chosen network (``select``, ``experiments.training.SELECTIONS``): its flat
    parameters (None for the last ones), where it was taken (None likewise) and its crossing
    metrics on ``params``, its evaluation configuration. The last network is scored by its
    final in-program evaluation; a best snapshot by ``episodes`` new episodes (those of
    ``evaluate --checkpoint``), with the in-program metrics that chose it beside.
    ``hparams``: the runs' stacked HParams, whose ``q`` a correction's network needs.
    ``eval_seed``: the key of the new episodes (0: those of ``evaluate --checkpoint``)."""
    runs = result.metrics["samples"].shape[0]
    flat, selected = chosen(result, select)
    if selected is None:
        last = result.metrics["samples"].shape[1] - 1
        return None, None, [learned_metrics(result.metrics, i, last, params) for i in range(runs)]
    fresh = rescore(trainer, flat, params, episodes, eval_seed, run_hypers(hparams, runs))
    metrics = [
        {
            **m,
            "selected_at": s["samples"],
            "in_program": learned_metrics(result.metrics, i, s["chunk"], params),
        }
        for i, (m, s) in enumerate(zip(fresh, selected, strict=True))
    ]
    return flat, selected, metrics
