"""The fisheries methods, built one way for every experiment (F1, the ablation, the commands).

Every learned method is an entry of :data:`BUILDERS`: its name -> how its Q-model is built
from a :class:`Build` (the problem, stationary or time-aware, and the correction settings).

* ``single_boat``: the single-boat network (dueling, one hidden layer of 16), trained on the
  local problem: the local value of the decomposition.
* ``decomposed_dqn``: one network per boat on the full state.
* ``vdn``: one network shared by the boats, each on its own region; team value = mean.
* ``corrections``: per-boat corrections ``Q_lo(s_i, a_i) + delta_i(s, a_i)`` of either prior
  of F1, chosen per run (``corrections.PriorChoice``: 0 the max-sum of the run's own frozen
  single networks, 1 the DP Q-table of the local problem), with the regulariser
  ``lambda * mean(delta^2)``, lambda each run's own (:func:`correction_hparams`).
* ``max_sum_correction``: the correction of the frozen single networks alone, unregularised;
  ``max_sum_correction_reg`` the same with the regulariser (the choice of lambda, the
  ablation's cells).

The learner trains each of them alike (``dcjax.dqn.make_train``); how a method learns (its
reward, its budget) is the experiment's. Also here: the single-boat network's scoring
(:func:`rescore`, :func:`chosen_scores`), shared by the commands.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dcjax import corrections, dqn, planning, presets, sweep, vdn
from dcjax.networks import QModel, mlp_qmodel, per_agent_qmodel, zero_params
from envs_jax.fisheries import Fisheries, FisheriesParams, multi_boat, single_boat
from envs_jax.wrappers import GlobalReward, TruncationAsTermination
from experiments.common import mean_stderr
from experiments.training import (
    chosen,
    discard_state,
    rescore_rows,
    run_hypers,
    train_and_save,
)

REWARDS = {"global_sum": "sum", "global_mean": "mean", "individual": None}


@dataclasses.dataclass(frozen=True)
class CorrectionSettings:
    """How the per-boat corrections are trained.

    ``reward``: ``"global_sum"`` (every boat on the sum of the individual rewards, decomposed
    DQN's signal: "a decomposed version of Algorithm 1"), ``"global_mean"`` (the same on one
    boat's scale, Q_single's) or ``"individual"`` (boat i on its own reward, this project's
    earlier choice). ``delta_init``: ``"random"`` (the paper) or ``"zero"`` (output layers at
    zero: training starts at the max-sum policy).
    """

    reward: str = "global_sum"
    delta_init: str = "random"

    def __post_init__(self):
        if self.reward not in REWARDS:
            raise ValueError(f"invalid reward={self.reward!r}: one of {sorted(REWARDS)}")
        if self.delta_init not in ("random", "zero"):
            raise ValueError(f"invalid delta_init={self.delta_init!r}: 'random' or 'zero'")

    def train_env(self, env):
        """The environment the corrections learn in (their evaluation is on ``env``)."""
        reduce = REWARDS[self.reward]
        return env if reduce is None else GlobalReward(env, reduce)


PAPER_CORRECTION = CorrectionSettings()
EARLIER_CORRECTION = CorrectionSettings(reward="individual", delta_init="zero")


def local_values(obs: jax.Array) -> jax.Array:
    """Each boat's own region as the single-boat observation: (10,) -> (10, 1)."""
    return obs[:, None]


def time_aware_local_values(obs: jax.Array) -> jax.Array:
    """With the season observed: each boat's region and the season, (11,) -> (10, 2)."""
    n = obs.shape[0] - 1
    return jnp.stack([obs[:n], jnp.full((n,), obs[n])], axis=1)


def time_aware_env():
    """The fisheries as the time-aware learners see them: once the season is in the
    observation, the horizon is part of the state, so it ends the episode as a termination
    (no bootstrapping past the last season), unlike the stationary learners' truncation."""
    return TruncationAsTermination(Fisheries())


def single_boat_network(params) -> tuple[QModel, dict]:
    """The single-boat Q-model of the local problem ``params`` and its description."""
    obs, _ = Fisheries().reset(jax.random.key(0), params)
    # Dueling, one hidden layer of 16; output (1 boat, 4 local actions).
    network = {
        "hidden": list(presets.FISHERIES_HIDDEN),
        "n_actions": len(params.actions),
        "dueling": True,
        "heads": [1],
        "obs_shape": list(obs.shape),
    }
    qmodel = mlp_qmodel(
        obs, len(params.actions), presets.FISHERIES_HIDDEN, dueling=True, heads=(1,)
    )
    return qmodel, network


def single_network(local) -> QModel:
    """The single-boat Q-model of the local problem ``local``."""
    return single_boat_network(local)[0]


def config_for(preset: dict, samples: int, num_envs: int) -> dqn.DQNConfig:
    """The fisheries learner of a preset for a run of ``samples``: its evaluation cadence and
    whether its runs keep their best snapshot (``preset["select"]``, else the last network)."""
    return presets.fisheries_config(
        samples,
        num_envs=num_envs,
        eval_every=preset["eval_every"],
        keep_best=preset.get("select", "final") == "best",
    )


def per_boat_single_q(single_q, values=local_values):
    """``(obs, lo) -> (10, 4)``: every boat's single-boat values on its own region (``values``:
    the single-boat observations of the boats, :func:`time_aware_local_values` with the
    season)."""

    def q(obs, lo):
        return corrections.per_agent_q_lo(lambda x: single_q.apply(lo, x, None), values)(obs)

    return q


def delta_network(obs0, n: int, n_actions: int, correction: CorrectionSettings):
    """The per-boat correction networks ``delta_i(s, .)`` (the full state in, 4 values out)."""
    zero = correction.delta_init == "zero"
    return per_agent_qmodel(obs0, n, n_actions, presets.FISHERIES_HIDDEN, zero_head=zero)


def swept_correction(q_lo, delta_net, lo_example=None):
    """Per-boat corrections ``Q_lo(s_i, a_i) + delta_i(s, a_i)`` (w = 1) with the regulariser
    ``lambda * mean(delta^2)``, whose lambda is each run's own (``correction_hparams``; the 1.0
    here only switches the penalty on). With ``lo_example`` (the structure of each run's
    ``Hyper.lo``), ``q_lo(obs, lo)`` takes per-run parameters: each run corrects its own
    frozen single network, or its own prior of ``corrections.switch_q_lo``."""
    return corrections.corrected(q_lo, delta_net, 1.0, regularization=1.0, lo_params=lo_example)


def correction_hparams(lam: float, lo=None) -> dqn.HParams:
    """Hyperparameters of a correction built with a regulariser: w = 1, its own lambda (0 turns
    the penalty off), and the frozen single network ``lo`` where it corrects one."""
    q = corrections.Hyper(w=1.0, lam=lam, lo=lo)
    return presets.FISHERIES_HPARAMS.replace(q=q)


# --------------------------------------------------------------------------------------------
# The registry


@dataclasses.dataclass(frozen=True)
class Build:
    """What a method's Q-model is built from (:data:`BUILDERS`)."""

    params: FisheriesParams  # the 10-boat problem (``multi_boat``, time-aware or not)
    correction: CorrectionSettings = PAPER_CORRECTION
    dp_grid: int = 1000  # the stock levels of the DP prior (``corrections``)

    @property
    def local(self) -> FisheriesParams:
        """The local problem of one boat, as the boats see it."""
        return single_boat(time_aware=self.params.time_aware)

    @property
    def values(self) -> Callable:
        """Each boat's single-boat observation from the full one."""
        return time_aware_local_values if self.params.time_aware else local_values

    def first_observation(self) -> jax.Array:
        return Fisheries().reset(jax.random.key(0), self.params)[0]


def _single_boat(b: Build) -> QModel:
    return single_network(b.local)


def _decomposed_dqn(b: Build) -> QModel:
    n, n_actions = b.params.n_boats, len(b.params.actions)
    return per_agent_qmodel(b.first_observation(), n, n_actions, presets.FISHERIES_HIDDEN)


def _vdn(b: Build) -> QModel:
    example = jnp.zeros(2 if b.params.time_aware else 1)
    n_actions = len(b.params.actions)
    return vdn.vdn_agents(example, b.values, n_actions, presets.FISHERIES_HIDDEN)


def _delta(b: Build) -> QModel:
    n, n_actions = b.params.n_boats, len(b.params.actions)
    return delta_network(b.first_observation(), n, n_actions, b.correction)


def _corrections(b: Build) -> QModel:
    single_q = _single_boat(b)
    model1 = planning.build(b.local, b.dp_grid)
    q_table = planning.q_table_fn(model1, planning.solve_stationary(model1).q)
    dp_prior = corrections.per_agent_q_lo(q_table, b.values)
    priors = corrections.switch_q_lo(
        per_boat_single_q(single_q, b.values), lambda obs, _: dp_prior(obs)
    )
    lo = corrections.PriorChoice(jnp.int32(0), zero_params(single_q))
    return swept_correction(priors, _delta(b), lo)


def _max_sum_correction_reg(b: Build) -> QModel:
    single_q = _single_boat(b)
    per_boat = per_boat_single_q(single_q, b.values)
    return swept_correction(per_boat, _delta(b), zero_params(single_q))


def _max_sum_correction(b: Build) -> QModel:
    single_q = _single_boat(b)
    per_boat = per_boat_single_q(single_q, b.values)
    return corrections.corrected(per_boat, _delta(b), 1.0, lo_params=zero_params(single_q))


# Every fisheries method that trains a network: its name -> its Q-model. A new method is one
# entry here; the learner takes any of them alike.
BUILDERS: dict[str, Callable[[Build], QModel]] = {
    "single_boat": _single_boat,
    "decomposed_dqn": _decomposed_dqn,
    "vdn": _vdn,
    "corrections": _corrections,
    "max_sum_correction": _max_sum_correction,
    "max_sum_correction_reg": _max_sum_correction_reg,
}


def q_model(method: str, build: Build) -> QModel:
    """The Q-model of ``method`` (:data:`BUILDERS`) for ``build``'s problem."""
    make = BUILDERS.get(method)
    if make is None:
        raise ValueError(f"unknown fisheries method {method!r}: one of {sorted(BUILDERS)}")
    return make(build)


# --------------------------------------------------------------------------------------------
# Scoring a run's chosen network


def rescore(trainer: dqn.Trainer, params, flat: np.ndarray, hypers: list | None = None):
    """The greedy score of each row of ``flat`` (runs, P) on the trainer's number of evaluation
    episodes of ``params`` from ``jax.random.key(0)``, new episodes for a chosen snapshot.
    ``hypers``: each run's ``HParams.q`` (a correction's frozen prior and lambda), if any."""
    config = trainer.config
    results = rescore_rows(
        trainer, Fisheries, params, config.eval_episodes, config.eval_max_steps, flat, hypers
    )
    return np.array([r.mean for r in results])


def chosen_scores(result, trainer: dqn.Trainer, params, select: str, hparams=None):
    """Each run's chosen network (``select``, ``experiments.training.SELECTIONS``): its flat
    parameters and where it was taken (None, None for the last ones), and its score: the final
    in-program evaluation for the last network, new episodes for a best snapshot
    (:func:`rescore`). ``hparams``: the runs' stacked HParams (a correction's ``q``)."""
    flat, selected = chosen(result, select)
    if selected is None:
        return None, None, result.final("eval_score")
    return flat, selected, rescore(trainer, params, flat, run_hypers(hparams, len(selected)))


# --------------------------------------------------------------------------------------------
# The single-boat networks every fisheries experiment starts from, and F1's reporting

EPISODES = 100  # F1's score: 100 episodes of 100 seasons
# lambda of the regularised corrections (lambda * mean(delta^2), spec/algorithms.md): chosen by
# ``select_regularization`` on held-out seeds (never the figure's) under the default
# corrections (global_sum, random init, best snapshots): the best mean, see
# docs/fisheries_regularization_global_sum.json.
REGULARIZATION = 0.03


def summary(scores, samples, wall, optimum) -> dict:
    """A method's scores over seeds as F1 reports them: mean, standard error, samples, wall
    time and each score's percentage of ``optimum``."""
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
    single_q = q_model("single_boat", Build(multi_boat(time_aware=time_aware)))
    trainer = dqn.make_train(
        config_for(preset, preset["single"], num_envs),
        time_aware_env() if time_aware else Fisheries(),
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
    score = lambda r: chosen_scores(r, trainer, local, select)
    trained = train_and_save(trainer, seeds, hp, settings, out, name, network, score)
    discard_state(out, name)
    flat = trained.result.state.params if trained.flat is None else trained.flat
    flat = np.asarray(flat)
    params = [trainer.unravel(jnp.asarray(f)) for f in flat]
    return single_q, trained.scores, params, trained.wall_time_s
