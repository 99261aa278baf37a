"""The crosswalk methods of the paper, built one way for every experiment (F2-F5).

* ``dqn``: one dueling 4 x 32 network on the whole 4-step history (88 inputs).
* ``single``: the single-pedestrian network (2 x 32, 16 inputs), trained on the one-pedestrian
  problem; the local value of the decomposition.
* ``maxsum`` / ``maxmin``: the decomposition, no training on the full problem: the single
  network applied to each slot's sub-observation, fused by sum / min.
* ``maxsum_correction`` / ``maxmin_correction``: ``Q_lo + w * delta`` with ``Q_lo`` the
  fused decomposition of a frozen single network and ``delta`` a 2 x 32 dueling network on the
  whole history. The paper's form by default (:class:`CorrectionSettings`: w = 1, the output
  layer initialised randomly); ``w = 0.1`` and a zero output layer (training starts at the
  decomposition's policy) were this project's earlier settings, from the 2019 scripts.
* ``vdn``: a shared 64-32-32 network over the slots, mean-mixed, trained end to end.
* ``controller_qpi``: the rule-based controller's action values ``Q^pi`` (a dueling 4 x 32
  network on the history, as DQN's), estimated by TD policy evaluation of its own episodes
  with 10% random actions (:func:`controller_evaluation`); as a policy, its greedy action is
  one policy-improvement step on the controller.
* ``controller_correction``: ``Q^pi + w * delta``, the correction of that frozen estimate,
  built like the decompositions' corrections (beyond the paper: its pitch, never shown).

Every function takes the environment preset ``env`` (``envs_jax.crosswalk.ENVS``; default
``paper``). Every trained network is saved with ``method``, ``network`` and ``env`` in its
checkpoint config (and, for a correction, the path of its frozen single network), so
:func:`load_q` rebuilds any of them from the file alone; a checkpoint without ``env`` predates
the presets and is ``released_2019``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from dcjax import checkpoint, corrections, dqn, presets, vdn
from dcjax import policy_evaluation as pe
from dcjax.evaluate import make_evaluator
from dcjax.networks import QModel, mlp_qmodel
from envs_jax import crosswalk as cw
from envs_jax.crosswalk_controller import RuleBasedController
from experiments.crosswalk_problem import (
    HISTORY,
    crossing_metrics,
    example_observation,
    history_env,
    network_for,
)

FUSIONS = {"maxsum": "sum", "maxmin": "min"}
LEGACY_ENV = "released_2019"  # the environment of a checkpoint that records none


@dataclasses.dataclass(frozen=True)
class CorrectionSettings:
    """How a crosswalk correction is built: ``Q_lo + weight * delta``.

    ``delta_init``: ``"random"`` (the paper: "as it is initialized randomly") or ``"zero"``
    (output layer at zero, so training starts at the decomposition's policy).
    """

    weight: float = 1.0  # the paper's equation; the 2019 training script used 0.1
    delta_init: str = "random"
    # Which slots max-sum adds: "all" (the authors' code: every unseen slot adds the value of
    # "no pedestrian seen") or "seen_plus_one" (the seen slots, plus one unseen term when any
    # slot is unseen). The same values under max-min.
    fuse_slots: str = "all"

    def __post_init__(self):
        if not (isinstance(self.weight, int | float) and math.isfinite(self.weight)):
            raise ValueError(f"invalid weight={self.weight!r}: needs a finite number")
        if self.weight <= 0:
            raise ValueError(f"invalid weight={self.weight!r}: must be positive")
        if self.delta_init not in ("random", "zero"):
            raise ValueError(f"invalid delta_init={self.delta_init!r}: 'random' or 'zero'")
        if self.fuse_slots not in FUSE_SLOTS:
            raise ValueError(f"invalid fuse_slots={self.fuse_slots!r}: one of {FUSE_SLOTS}")


FUSE_SLOTS = ("all", "seen_plus_one")
PAPER_CORRECTION = CorrectionSettings()
EARLIER_CORRECTION = CorrectionSettings(weight=0.1, delta_init="zero")
OUTCOMES = ("crash", "success", "timeout")  # every episode ends in exactly one
NUM_ENVS = 16
LABELS = {
    "dqn": "DQN",
    "single": "single pedestrian",
    "maxsum": "max-sum",
    "maxmin": "max-min",
    "maxsum_correction": "max-sum + correction",
    "maxmin_correction": "max-min + correction",
    "vdn": "VDN",
    "controller": "rule-based controller",
    "controller_qpi": "controller Q^pi (greedy)",
    "controller_correction": "controller + correction",
}
# The policy evaluation of the controller: the crosswalk learner's settings where they apply
# (Adam 1e-4, batch 32, one update per 4 samples, target every 5000, start at 10k, discount
# 0.99); a 100k replay, since the data come from one fixed behaviour; 10% random actions so
# that every action is tried from the states the controller visits.
CONTROLLER_EVALUATION = dict(
    num_envs=NUM_ENVS,
    buffer_size=100_000,
    batch_size=32,
    train_freq=4,
    train_start=10_000,
    target_update=5_000,
    discount=0.99,
    lr=1e-4,
    explore=0.1,
    max_grad_norm=10.0,
)


def single_model() -> tuple[QModel, dict]:
    _, model, network = network_for(
        cw.single_pedestrian("train"), presets.CROSSWALK_HIDDEN["single"]
    )
    return model, network


def q_lo(fuse: str, fuse_slots: str = "all"):
    """The fused decomposition as ``q_lo(history, single_params) -> (4,)``.

    ``fuse_slots="seen_plus_one"``: the seen slots' values plus, when some slot is unseen,
    one unseen slot's (every unseen slot has the same sub-observation, so the same value);
    max-min of that is max-min of all slots."""
    single, _ = single_model()
    if fuse_slots not in FUSE_SLOTS:
        raise ValueError(f"invalid fuse_slots={fuse_slots!r}: one of {FUSE_SLOTS}")

    def value(obs, lo):
        local = lambda x: single.apply(lo, x, None)
        if fuse_slots == "all":
            return corrections.decomposed_q_lo(local, cw.decompose, fuse)(obs)
        values = jax.vmap(local)(cw.decompose(obs))  # (n, A)
        unseen = cw.unseen_slots(obs)  # (n,)
        one = jnp.arange(unseen.shape[0]) == jnp.argmax(unseen)  # the first unseen slot
        keep = ~unseen | (one & jnp.any(unseen))
        if fuse == "sum":
            return jnp.sum(jnp.where(keep[:, None], values, 0.0), axis=0)
        return jnp.min(jnp.where(keep[:, None], values, jnp.inf), axis=0)

    return value


@dataclasses.dataclass(frozen=True)
class Build:
    """What a method's Q-model is built from (:data:`BUILDERS`)."""

    params: cw.CrosswalkParams  # the training configuration of the full crosswalk
    lo_example: Any  # a correction's frozen parameters (their structure), else None
    correction: CorrectionSettings


def _dqn(b: Build) -> tuple[QModel, dict]:
    _, qmodel, network = network_for(b.params, presets.CROSSWALK_HIDDEN["dqn"])
    return qmodel, network


def _single(b: Build) -> tuple[QModel, dict]:
    return single_model()


def _correction(prior: str):
    """A correction of ``prior`` ("maxsum", "maxmin" or "controller_qpi")."""

    def build(b: Build) -> tuple[QModel, dict]:
        if b.lo_example is None:
            raise ValueError(
                f"a correction of {prior} needs the frozen low-fidelity parameters (lo_example)"
            )
        hidden = presets.CROSSWALK_HIDDEN["correction"]
        obs = example_observation(b.params)
        zero = b.correction.delta_init == "zero"
        n_actions = len(b.params.accelerations)
        delta = mlp_qmodel(obs, n_actions, hidden, dueling=True, zero_head=zero)
        if prior == "controller_qpi":
            q_lo_fn, fusion = controller_q_lo(), {"prior": prior}
        else:
            fuse = FUSIONS[prior]
            q_lo_fn = q_lo(fuse, b.correction.fuse_slots)
            fusion = {"fuse": fuse, "fuse_slots": b.correction.fuse_slots}
        weight = b.correction.weight
        qmodel = corrections.corrected(q_lo_fn, delta, weight=weight, lo_params=b.lo_example)
        network = {
            "hidden": list(hidden),
            "dueling": True,
            "zero_head": zero,
            "delta_init": b.correction.delta_init,
            **fusion,
            "weight": weight,
            "history": HISTORY,
        }
        return qmodel, network

    return build


def _vdn(b: Build) -> tuple[QModel, dict]:
    sub_obs = cw.decompose(example_observation(b.params))[0]
    ego = cw.ego_columns(HISTORY)
    qmodel = vdn.vdn_entities(
        sub_obs, cw.decompose, len(b.params.accelerations), shared_columns=ego
    )
    network = {"hidden": list(vdn.VDN_HIDDEN), "dueling": False, "mix": "mean"}
    return qmodel, {**network, "shared_columns": list(ego)}


# Every crosswalk method that trains a network: its name -> how its Q-model is built. The
# learner takes any of them alike; a new method is one entry here (and its label).
BUILDERS = {
    "dqn": _dqn,
    "single": _single,
    "maxsum_correction": _correction("maxsum"),
    "maxmin_correction": _correction("maxmin"),
    "vdn": _vdn,
    # the controller's Q^pi has DQN's network, trained by policy evaluation
    "controller_qpi": _dqn,
    "controller_correction": _correction("controller_qpi"),
}
TRAINED = tuple(BUILDERS)
CORRECTIONS = tuple(m for m in TRAINED if m.endswith("_correction"))


def model(
    method: str,
    lo_example: Any = None,
    env: str = cw.DEFAULT_ENV,
    correction: CorrectionSettings = PAPER_CORRECTION,
) -> tuple[QModel, dict]:
    """The Q-model a method trains (on the full crosswalk unless ``single``) and its
    description. A correction needs one single network's parameters as ``lo_example`` (the
    structure each run's own frozen network will have in ``HParams.q``)."""
    build = BUILDERS.get(method)
    if build is None:
        raise ValueError(f"unknown method {method!r}: one of {TRAINED}")
    qmodel, network = build(Build(cw.train(env), lo_example, correction))
    return qmodel, {**network, "method": method, "env": env}


def controller_q_lo():
    """The controller's estimated action values as ``q_lo(history, qpi_params) -> (4,)``."""
    qpi, _ = model("controller_qpi")
    return lambda obs, lo: qpi.apply(lo, obs, None)


def controller_policy(env: str = cw.DEFAULT_ENV):
    """The rule-based controller as ``(key, history) -> action`` on the training
    configuration (it reads the latest observation only; its settings are the defaults of
    ``envs_jax.crosswalk_controller.RuleBasedController``, never tuned on this environment's
    episodes)."""
    controller, params = RuleBasedController(), cw.train(env)
    return lambda key, obs: controller(obs, params)


def controller_evaluation(
    samples: int, env: str = cw.DEFAULT_ENV, snapshot_every: int = 0, **overrides
) -> pe.PolicyEvaluation:
    """TD policy evaluation of the controller on the training configuration (time-outs
    bootstrapped), keeping ``controller_qpi``'s parameters every ``snapshot_every`` samples."""
    config = pe.EvaluationConfig(
        total_samples=samples,
        snapshot_every=snapshot_every,
        **{**CONTROLLER_EVALUATION, **overrides},
    )
    qmodel, _ = model("controller_qpi", None, env)
    return pe.make_policy_evaluation(
        config, history_env(), qmodel, cw.train(env), controller_policy(env)
    )


def evaluation_overrides(preset: dict) -> dict:
    """The controller evaluation's settings that an experiment preset changes: its number of
    environments, and those of its learner overrides that policy evaluation has (a test
    preset's smaller buffer and earlier start)."""
    fields = {f.name for f in dataclasses.fields(pe.EvaluationConfig)}
    learner = {k: v for k, v in preset.get("learner", {}).items() if k in fields}
    return {**learner, "num_envs": preset.get("num_envs", NUM_ENVS)}


def problem(method: str, config: str, env: str = cw.DEFAULT_ENV, **overrides):
    """The configuration ("train" or "eval") of a method's problem: one pedestrian slot for the
    single network, the full crosswalk otherwise."""
    if method == "single":
        return cw.single_pedestrian(config, env, **overrides)
    return {"train": cw.train, "eval": cw.evaluation}[config](env, **overrides)


def trainer(
    method: str,
    config: dqn.DQNConfig,
    lo_example: Any = None,
    env: str = cw.DEFAULT_ENV,
    correction: CorrectionSettings = PAPER_CORRECTION,
    timeout_terminal: bool = False,
) -> dqn.Trainer:
    """The DQN program of a method: the single network on the one-pedestrian problem, every
    other method on the full one; each evaluated in its evaluation configuration.
    ``timeout_terminal``: learn the time-out as a termination (the metrics are the same)."""
    qmodel, _ = model(method, lo_example, env, correction)
    train_p = problem(method, "train", env, timeout_terminal=timeout_terminal)
    eval_p = problem(method, "eval", env)
    return dqn.make_train(config, history_env(), qmodel, train_p, eval_p)


def learner_config(preset: dict, samples: int) -> dqn.DQNConfig:
    """The crosswalk learner of an experiment preset (its evaluation cadence and episodes,
    its number of environments, whether its runs keep their best snapshot and any learner
    overrides) for a run of ``samples``."""
    return presets.crosswalk_config(
        samples,
        num_envs=preset.get("num_envs", NUM_ENVS),
        eval_every=preset["eval_every"],
        eval_episodes=preset["episodes"],
        keep_best=preset.get("select", "final") == "best",
        # An evaluation episode ends at the environment's time-out: no longer rollouts.
        eval_max_steps=cw.evaluation(preset.get("env", cw.DEFAULT_ENV)).max_steps,
        **preset["learner"],
    )


def evaluation_params(method: str, env: str = cw.DEFAULT_ENV) -> cw.CrosswalkParams:
    """The evaluation configuration of a method's problem."""
    return problem(method, "eval", env)


def hparams(
    fraction: float,
    eps_end: float,
    lo: Any = None,
    correction: CorrectionSettings = PAPER_CORRECTION,
    **kw,
) -> dqn.HParams:
    """The crosswalk hyperparameters (Adam 1e-4) with a given exploration schedule; ``lo``:
    the frozen single network a correction run corrects."""
    q = None if lo is None else corrections.Hyper(w=correction.weight, lo=lo)
    return dqn.HParams(lr=1e-4, exploration_fraction=fraction, eps_end=eps_end, q=q, **kw)


# --------------------------------------------------------------------------------------------
# The decomposition: evaluated, never trained on the full problem


def decomposition_evaluator(
    fuse: str, episodes: int, env: str = cw.DEFAULT_ENV, fuse_slots: str = "all"
):
    """Compile once: ``run(key, single_params) -> crossing metrics`` of the fused policy on
    the evaluation configuration."""
    return value_evaluator(q_lo(fuse, fuse_slots), episodes, env)


def controller_qpi_evaluator(episodes: int, env: str = cw.DEFAULT_ENV):
    """Compile once: ``run(key, qpi_params) -> crossing metrics`` of the greedy policy on the
    controller's estimated Q^pi (one policy-improvement step on the controller)."""
    return value_evaluator(controller_q_lo(), episodes, env)


def value_evaluator(value, episodes: int, env: str = cw.DEFAULT_ENV):
    """Compile once: ``run(key, lo) -> crossing metrics`` of ``argmax value(history, lo)``,
    a frozen value's greedy policy, on the evaluation configuration."""
    params = cw.evaluation(env)
    policy = lambda key, obs, lo: jnp.argmax(value(obs, lo)).astype(jnp.int32)
    run = make_evaluator(history_env(), params, policy, episodes, params.max_steps)
    return lambda key, lo: crossing_metrics(run(key, lo), params)


# --------------------------------------------------------------------------------------------
# Saved policies


@dataclasses.dataclass(frozen=True)
class SavedPolicy:
    """A trained network reloaded: ``q(obs)`` its action values, and where it acts."""

    method: str
    q: Any  # one observation -> (4,) action values
    params: cw.CrosswalkParams  # the evaluation configuration of its problem
    env: str  # the environment preset it was trained in
    config: dict  # the checkpoint's config (network, learner, run settings)
    weights: Any  # the network's parameter tree


def load_q(path: Path | str, fuse: str | None = None, env: str | None = None) -> SavedPolicy:
    """Rebuild a saved crosswalk policy. A single-pedestrian network acts on the one-pedestrian
    problem, or with ``fuse`` ("sum" / "min") as the decomposition on the full problem.
    ``env``: the environment it acts in; by default the one it was trained in."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    config = checkpoint.read_config(path)
    network = config.get("network", {})
    method = network.get("method")
    if method not in BUILDERS:
        raise ValueError(f"{path} is not a crosswalk policy of this project (method={method!r})")
    trained_in = network.get("env", LEGACY_ENV)
    env = trained_in if env is None else env
    cw.env_facts(env)
    lo = None
    if method.endswith("_correction"):
        lo_path = path.parent / config["lo_checkpoint"]
        lo = load_q(lo_path).weights
    recorded = CorrectionSettings(
        weight=float(network.get("weight", 1.0)),
        delta_init="zero" if network.get("zero_head") else "random",
        fuse_slots=network.get("fuse_slots", "all"),
    )
    qmodel, _ = model(method, lo, trained_in, recorded)
    params, _ = checkpoint.restore(path, jax.eval_shape(qmodel.init, jax.random.key(0)))
    hyper = None if lo is None else corrections.Hyper(w=network["weight"], lo=lo)
    q = jax.jit(lambda obs: qmodel.apply(params, obs, hyper))
    acts_in = cw.evaluation(env)
    if method == "single":
        if fuse is None:
            acts_in = cw.single_pedestrian("eval", env)
        else:
            value = q_lo(fuse)
            q = jax.jit(lambda obs: value(obs, params))
            method = {"sum": "maxsum", "min": "maxmin"}[fuse]
    elif fuse is not None:
        raise ValueError(f"--fuse applies to a single-pedestrian network, not to {method}")
    return SavedPolicy(method=method, q=q, params=acts_in, env=env, config=config, weights=params)
