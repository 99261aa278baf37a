"""Deep corrections: a learned correction ``delta`` on top of a frozen low-fidelity value.

``Q(s, a) = f(s, Q_lo(s, a), delta(s, a; theta))``; by default the paper's additive form
``Q_lo + w * delta``. ``Q_lo`` is any pure function of one observation returning action values
of the same shape as ``delta``: a fused decomposition of frozen networks, a DP table, a
rule-based controller's value, or zero (then this is plain DQN). It is a closure of the
Q-model, not part of its parameters: it gets no gradient and no optimizer state.

The correction weight ``w`` is the Q-model's hyperparameter (:class:`Hyper`, the run's
``HParams.q``), so a sweep can vary it without recompiling; both case studies use the paper's
w = 1 (the 2019 crosswalk script used 0.1).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dcjax import fusion
from dcjax.networks import QModel

QLo = Callable[[jax.Array], jax.Array]  # one observation -> action values
Combine = Callable[[jax.Array, jax.Array, jax.Array, jax.Array], jax.Array]


def additive(obs, q_lo, delta, w):
    """The paper's form: ``Q_lo + w * delta``."""
    return q_lo + w * delta


def multiplicative(obs, q_lo, delta, w):
    """``Q_lo * (1 + w * delta)``: a relative correction (delta = 0 keeps Q_lo)."""
    return q_lo * (1.0 + w * delta)


FORMS: dict[str, Combine] = {"additive": additive, "multiplicative": multiplicative}


@struct.dataclass
class Hyper:
    """A correction's own hyperparameters (its ``HParams.q``), each run's own in a sweep."""

    w: Any = 1.0  # the correction weight
    lam: Any = None  # the regularisation weight, for a regularised correction only
    lo: Any = None  # the frozen low-fidelity parameters, where each run corrects its own


@struct.dataclass
class PriorChoice:
    """``Hyper.lo`` of a correction of several priors (:func:`switch_q_lo`)."""

    prior: Any  # int32: which prior
    params: Any  # its parameters (every prior takes the same structure)


def corrected(
    q_lo: QLo,
    delta: QModel,
    weight: float = 1.0,
    form: str | Combine = "additive",
    regularization: float = 0.0,
    lo_params: Any = None,
) -> QModel:
    """The corrected Q-model: trainable parameters are ``delta``'s only.

    ``form``: "additive", "multiplicative", or any differentiable ``f(obs, q_lo, delta, w)``.
    ``regularization`` = lambda > 0 adds ``lambda * mean(delta^2)`` to the loss; lambda is then
    ``Hyper.lam``, sweepable like ``w`` (a sweep may include 0). With ``lo_params`` (a pytree),
    ``q_lo`` is called as ``q_lo(obs, lo)`` with ``lo = Hyper.lo``: each run of a sweep can
    then correct its own frozen network (stacked into ``HParams.q``), still without gradients
    or optimizer state for it. The model's default ``hyper`` is a :class:`Hyper` of these.
    """
    combine = FORMS.get(form) if isinstance(form, str) else form
    if combine is None:
        raise ValueError(f"invalid form={form!r}: one of {sorted(FORMS)} or a callable")
    if not regularization >= 0:
        raise ValueError(f"invalid regularization={regularization}: must be >= 0")

    def frozen(obs, hyper):
        if lo_params is None:
            return jax.lax.stop_gradient(q_lo(obs))
        lo = lo_params if hyper is None else hyper.lo
        return jax.lax.stop_gradient(q_lo(obs, jax.lax.stop_gradient(lo)))

    def apply(params, obs, hyper):
        w = weight if hyper is None else hyper.w
        return combine(obs, frozen(obs, hyper), delta.apply(params, obs, None), w)

    penalty = None
    if regularization > 0:

        def penalty(params, obs, hyper):
            lam = regularization if hyper is None else hyper.lam
            return lam * jnp.mean(delta.apply(params, obs, None) ** 2)

    lam = float(regularization) if regularization > 0 else None
    hyper = Hyper(w=float(weight), lam=lam, lo=lo_params)
    return QModel(init=delta.init, apply=apply, hyper=hyper, mix=delta.mix, penalty=penalty)


# --------------------------------------------------------------------------------------------
# Low-fidelity values


def zero_q_lo(shape: tuple[int, ...]) -> QLo:
    """Q_lo = 0: the corrected model is then plain DQN on the correction network."""
    return lambda obs: jnp.zeros(shape, jnp.float32)


def frozen_q(qmodel: QModel, params: Any, hyper: Any = None) -> QLo:
    """A trained Q-model with fixed parameters, as a function of the observation."""
    return lambda obs: qmodel.apply(params, obs, hyper)


def decomposed_q_lo(
    q_local: QLo, decompose: Callable[[jax.Array], jax.Array], fuse: str | fusion.Reduction
) -> QLo:
    """The fused decomposition: ``fuse_i q_local(sub_obs_i)`` with ``sub_obs = decompose(obs)``.

    Crosswalk: ``decompose = envs_jax.crosswalk.decompose`` (k x 22 -> 10 x 16) and
    ``q_local`` the single-pedestrian network, fused by "sum" or "min".
    """
    reduce = fusion.get(fuse)
    return lambda obs: reduce(jax.vmap(q_local)(decompose(obs)))


def switch_q_lo(*q_los: Callable[[jax.Array, Any], jax.Array]) -> Callable:
    """Several low-fidelity values in one Q-model, chosen per run: ``q(obs, lo)`` is
    ``q_los[lo.prior](obs, lo.params)`` for a :class:`PriorChoice` ``lo``.

    Pass it to :func:`corrected` with ``lo_params=PriorChoice(i, p)``: the prior is then a
    hyperparameter (``Hyper.lo.prior``), so corrections of several priors train as one sweep
    and compile once. Every ``q_los[j]`` takes ``(obs, params)`` with the same ``params``
    structure (a prior without parameters ignores them). Vmapped over runs, every prior is
    evaluated and each run's own is selected; all must return the same shape.
    """
    if not q_los:
        raise ValueError("switch_q_lo needs at least one low-fidelity value")
    branches = [lambda obs, params, f=f: f(obs, params) for f in q_los]

    def q(obs, lo):
        return jax.lax.switch(lo.prior, branches, obs, lo.params)

    return q


def per_agent_q_lo(q_local: QLo, local_obs: Callable[[jax.Array], jax.Array]) -> QLo:
    """One local value per agent, unfused: (agents, A). Boats: boat i's single-boat value on
    its own region's stock, ``local_obs(obs) = obs[:, None]`` (n, 1)."""

    def q(obs):
        values = jax.vmap(q_local)(local_obs(obs))
        return values.reshape(values.shape[0], -1)

    return q
