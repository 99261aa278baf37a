"""The crosswalk methods of the paper, built one way for every experiment (F2-F5).

* ``dqn``: one dueling 4 x 32 network on the whole 4-step history (88 inputs).
* ``single``: the single-pedestrian network (2 x 32, 16 inputs), trained on the one-pedestrian
  problem; the local value of the decomposition.
* ``maxsum`` / ``maxmin``: the decomposition, no training on the full problem: the single
  network applied to each slot's sub-observation, fused by sum / min.
* ``maxsum_correction`` / ``maxmin_correction``: ``Q_lo + 0.1 * delta`` with ``Q_lo`` the
  fused decomposition of a frozen single network and ``delta`` a 2 x 32 dueling network on the
  whole history whose output layers start at zero (so training starts from the decomposition).
* ``vdn``: a shared 64-32-32 network over the slots, mean-mixed, trained end to end.

Every trained network is saved with ``method`` and ``network`` in its checkpoint config (and,
for a correction, the path of its frozen single network), so :func:`load_q` rebuilds any of
them from the file alone.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from dcjax import checkpoint, corrections, dqn, vdn
from dcjax.evaluate import make_evaluator
from dcjax.networks import QModel, mlp_qmodel
from envs_jax import crosswalk as cw
from experiments.crosswalk import (
    HISTORY,
    crossing_metrics,
    example_observation,
    history_env,
    network_for,
)

FUSIONS = {"maxsum": "sum", "maxmin": "min"}
CORRECTION_WEIGHT = 0.1  # w of the released experiments
OUTCOMES = ("crash", "success", "timeout")  # every episode ends in exactly one
NUM_ENVS = 16
TRAINED = ("dqn", "single", "maxsum_correction", "maxmin_correction", "vdn")
LABELS = {
    "dqn": "DQN",
    "single": "single pedestrian",
    "maxsum": "max-sum",
    "maxmin": "max-min",
    "maxsum_correction": "max-sum + correction",
    "maxmin_correction": "max-min + correction",
    "vdn": "VDN",
}


def single_model() -> tuple[QModel, dict]:
    _, model, network = network_for(cw.single_pedestrian("train"), dqn.CROSSWALK_HIDDEN["single"])
    return model, network


def q_lo(fuse: str):
    """The fused decomposition as ``q_lo(history, single_params) -> (4,)``."""
    single, _ = single_model()

    def value(obs, lo):
        local = lambda x: single.apply(lo, x, None)
        return corrections.decomposed_q_lo(local, cw.decompose, fuse)(obs)

    return value


def model(method: str, lo_example: Any = None) -> tuple[QModel, dict]:
    """The Q-model a method trains (on the full crosswalk unless ``single``) and its
    description. A correction needs one single network's parameters as ``lo_example`` (the
    structure each run's own frozen network will have in ``HParams.q``)."""
    params = cw.train()
    if method == "dqn":
        _, qmodel, network = network_for(params, dqn.CROSSWALK_HIDDEN["dqn"])
    elif method == "single":
        qmodel, network = single_model()
    elif method in ("maxsum_correction", "maxmin_correction"):
        if lo_example is None:
            raise ValueError(f"{method} needs the single network's parameters (lo_example)")
        fuse = FUSIONS[method.removesuffix("_correction")]
        hidden = dqn.CROSSWALK_HIDDEN["correction"]
        obs = example_observation(params)
        delta = mlp_qmodel(obs, len(params.accelerations), hidden, dueling=True, zero_head=True)
        qmodel = corrections.corrected(
            q_lo(fuse), delta, weight=CORRECTION_WEIGHT, lo_params=lo_example
        )
        network = {
            "hidden": list(hidden),
            "dueling": True,
            "zero_head": True,
            "fuse": fuse,
            "weight": CORRECTION_WEIGHT,
            "history": HISTORY,
        }
    elif method == "vdn":
        sub_obs = cw.decompose(example_observation(params))[0]
        qmodel = vdn.vdn_entities(sub_obs, cw.decompose, len(params.accelerations))
        network = {"hidden": list(vdn.VDN_HIDDEN), "dueling": False, "mix": "mean"}
    else:
        raise ValueError(f"unknown method {method!r}: one of {TRAINED}")
    return qmodel, {**network, "method": method}


def trainer(method: str, config: dqn.DQNConfig, lo_example: Any = None) -> dqn.Trainer:
    """The DQN program of a method: the single network on the one-pedestrian problem, every
    other method on the full one; each evaluated in its evaluation configuration."""
    qmodel, _ = model(method, lo_example)
    if method == "single":
        train_p, eval_p = cw.single_pedestrian("train"), cw.single_pedestrian("eval")
    else:
        train_p, eval_p = cw.train(), cw.evaluation()
    return dqn.make_train(config, history_env(), qmodel, train_p, eval_p)


def learner_config(preset: dict, samples: int) -> dqn.DQNConfig:
    """The crosswalk learner of an experiment preset (its evaluation cadence and episodes,
    its number of environments, whether its runs keep their best snapshot and any learner
    overrides) for a run of ``samples``."""
    return dqn.crosswalk_config(
        samples,
        num_envs=preset.get("num_envs", NUM_ENVS),
        eval_every=preset["eval_every"],
        eval_episodes=preset["episodes"],
        keep_best=preset.get("select", "final") == "best",
        **preset["learner"],
    )


def evaluation_params(method: str) -> cw.CrosswalkParams:
    """The evaluation configuration of a method's problem."""
    return cw.single_pedestrian("eval") if method == "single" else cw.evaluation()


def hparams(fraction: float, eps_end: float, lo: Any = None, **kw) -> dqn.HParams:
    """The crosswalk hyperparameters (Adam 1e-4) with a given exploration schedule; ``lo``:
    the frozen single network a correction run corrects."""
    q = None if lo is None else {"w": CORRECTION_WEIGHT, "lo": lo}
    return dqn.HParams(lr=1e-4, exploration_fraction=fraction, eps_end=eps_end, q=q, **kw)


# --------------------------------------------------------------------------------------------
# The decomposition: evaluated, never trained on the full problem


def decomposition_evaluator(fuse: str, episodes: int, max_steps: int = 100):
    """Compile once: ``run(key, single_params) -> crossing metrics`` of the fused policy on
    the evaluation configuration."""
    value = q_lo(fuse)
    params = cw.evaluation()
    policy = lambda key, obs, lo: jnp.argmax(value(obs, lo)).astype(jnp.int32)
    run = make_evaluator(history_env(), params, policy, episodes, max_steps)
    return lambda key, lo: crossing_metrics(run(key, lo), params)


# --------------------------------------------------------------------------------------------
# Saved policies


@dataclasses.dataclass(frozen=True)
class SavedPolicy:
    """A trained network reloaded: ``q(obs)`` its action values, and where it acts."""

    method: str
    q: Any  # one observation -> (4,) action values
    params: cw.CrosswalkParams  # the evaluation configuration of its problem
    config: dict  # the checkpoint's config (network, learner, run settings)
    weights: Any  # the network's parameter tree


def load_q(path: Path | str, fuse: str | None = None) -> SavedPolicy:
    """Rebuild a saved crosswalk policy. A single-pedestrian network acts on the one-pedestrian
    problem, or with ``fuse`` ("sum" / "min") as the decomposition on the full problem."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    config = checkpoint.read_config(path)
    network = config.get("network", {})
    method = network.get("method")
    if method not in TRAINED:
        raise ValueError(f"{path} is not a crosswalk policy of this project (method={method!r})")
    lo = None
    if method.endswith("_correction"):
        lo_path = path.parent / config["lo_checkpoint"]
        lo = load_q(lo_path).weights
    qmodel, _ = model(method, lo)
    params, _ = checkpoint.restore(path, jax.eval_shape(qmodel.init, jax.random.key(0)))
    hyper = None if lo is None else {"w": network["weight"], "lo": lo}
    q = jax.jit(lambda obs: qmodel.apply(params, obs, hyper))
    problem = cw.evaluation()
    if method == "single":
        if fuse is None:
            problem = cw.single_pedestrian("eval")
        else:
            value = q_lo(fuse)
            q = jax.jit(lambda obs: value(obs, params))
            method = {"sum": "maxsum", "min": "maxmin"}[fuse]
    elif fuse is not None:
        raise ValueError(f"--fuse applies to a single-pedestrian network, not to {method}")
    return SavedPolicy(method=method, q=q, params=problem, config=config, weights=params)
