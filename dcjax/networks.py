"""Networks: the MLP torso, the dueling head, and the Q-model abstraction every method shares.

A :class:`QModel` is trainable parameters plus a pure function of one (unbatched) observation::

    params = qmodel.init(key)
    q = qmodel.apply(params, obs, hyper)    # (*action_shape, n_actions)

``hyper`` is the Q-model's own sweepable hyperparameters (the correction weight ``w`` of a
deep correction), or ``None``. Frozen parts (a low-fidelity Q, a table, a controller) are
closures of ``apply``: they are not in ``params``, so they get neither gradients nor optimizer
state. The learner never asks which method a Q-model implements.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


def _identity(x):
    return x


def relu(x: jax.Array) -> jax.Array:
    """``max(x, 0)``, written as a select: the same values and gradient as ``jax.nn.relu``
    for every non-NaN input (``relu(-0.0) = +0.0`` in both; tested). XLA's CPU code for the
    maximum checks each element for NaN (a compare and a blend more, even with
    ``--xla_cpu_enable_fast_min_max``), which kept the (batch, 32) activations of a small
    network in scalar code; the select is vectorised (read in the JIT code; the gain:
    docs/performance.md), with bit-identical parameters. A NaN becomes 0 here instead of staying
    NaN; the learner reports non-finite parameters itself (``params_finite``).
    """
    return jnp.where(x > 0, x, 0.0)


@dataclasses.dataclass(frozen=True)
class QModel:
    """``init(key) -> params``; ``apply(params, obs, hyper) -> q (*action_shape, n_actions)``.

    Two optional parts, both used by the learner without knowing what the model is:

    * ``mix``: how the values of the agents' chosen actions combine into the value the TD error
      is measured on, ``(B, *agents) -> (B, ...)``; identity (default) gives one TD error per
      agent, VDN's mean gives one for the team. Per-agent rewards are mixed the same way.
    * ``penalty(params, obs, hyper) -> ()``: a term added to the loss for one observation
      (e.g. ``lambda * mean(delta^2)`` keeping a correction small).
    """

    init: Callable[[jax.Array], Any]
    apply: Callable[[Any, jax.Array, Any], jax.Array]
    hyper: Any = None  # default value of ``hyper`` (a pytree of floats, or None)
    mix: Callable[[jax.Array], jax.Array] = _identity
    penalty: Callable[[Any, jax.Array, Any], jax.Array] | None = None


class MLP(nn.Module):
    """ReLU layers; ``features`` are the hidden sizes."""

    features: Sequence[int]

    @nn.compact
    def __call__(self, x):
        for width in self.features:
            x = relu(nn.Dense(width)(x))
        return x


class QNetwork(nn.Module):
    """MLP torso then a plain or dueling head: ``(..., obs...) -> (..., *heads, n_actions)``.

    Dueling (Wang et al. 2016): ``Q = V + A - mean_a A``. ``heads`` = () for one Q-vector, or
    e.g. (n_agents,) for one output block per agent from the same torso.
    """

    hidden: Sequence[int]
    n_actions: int
    dueling: bool = True
    heads: tuple[int, ...] = ()
    zero_head: bool = False  # output layers start at zero: Q = 0 (a correction starts at Q_lo)

    @nn.compact
    def __call__(self, obs):
        x = obs.reshape(-1) if obs.ndim > 1 else obs  # flatten one observation (e.g. k x d)
        x = MLP(self.hidden)(x)
        n_heads = 1
        for h in self.heads:
            n_heads *= h
        init = dict(kernel_init=nn.initializers.zeros) if self.zero_head else {}
        advantage = nn.Dense(n_heads * self.n_actions, **init)(x)
        advantage = advantage.reshape(*self.heads, self.n_actions)
        if not self.dueling:
            return advantage
        value = nn.Dense(n_heads, **init)(x).reshape(*self.heads, 1)
        return dueling(value, advantage)


def zero_params(qmodel: QModel) -> Any:
    """Zeros in the structure, shapes and dtypes of ``qmodel.init``'s parameters (no random
    initialisation is run): a template, or a placeholder where only shapes matter."""
    shapes = jax.eval_shape(qmodel.init, jax.random.key(0))
    return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)


def dueling(value: jax.Array, advantage: jax.Array) -> jax.Array:
    """``V + A - mean(A)`` over the last axis (the identifiable dueling aggregation)."""
    return value + advantage - jnp.mean(advantage, axis=-1, keepdims=True)


def mlp_qmodel(
    obs_example: jax.Array,
    n_actions: int,
    hidden: Sequence[int],
    dueling: bool = True,
    heads: tuple[int, ...] = (),
    zero_head: bool = False,
) -> QModel:
    """Plain DQN's Q-model: a (dueling) MLP on the whole observation."""
    net = QNetwork(tuple(hidden), n_actions, dueling, tuple(heads), zero_head)
    return QModel(
        init=lambda key: net.init(key, obs_example),
        apply=lambda params, obs, hyper=None: net.apply(params, obs),
    )


def per_agent_qmodel(
    obs_example: jax.Array,
    n_agents: int,
    n_actions: int,
    hidden: Sequence[int],
    dueling: bool = True,
    zero_head: bool = False,
) -> QModel:
    """One network per agent, each on the whole observation: (agents, A).

    The agents' parameters are stacked and the networks vmapped, not looped (decomposed DQN
    of the fisheries, and the per-boat corrections).
    """
    net = QNetwork(tuple(hidden), n_actions, dueling, zero_head=zero_head)

    def init(key):
        return jax.vmap(lambda k: net.init(k, obs_example))(jax.random.split(key, n_agents))

    def apply(params, obs, hyper=None):
        return jax.vmap(lambda p: net.apply(p, obs))(params)

    return QModel(init=init, apply=apply)
