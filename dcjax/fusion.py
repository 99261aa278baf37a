"""Utility fusion: combine the values of local problems into a global one.

Single agent against many entities (the crosswalk): the local values ``Q_i(s_i, a)``, shape
(entities, actions), reduce over the entities: max-sum ``sum_i Q_i`` or max-min ``min_i Q_i``
(the paper's equations), or any user reduction; the action is the argmax of the fused values.

Several agents (the boats): a global value that is a sum of per-agent terms,
``Q(s, a) = sum_i Q_i(s, a_i)``, is maximised by each agent's own argmax: the joint argmax
factorises and the 4^n joint actions are never enumerated.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

Reduction = Callable[[jax.Array], jax.Array]  # (entities, actions) -> (actions,)


def fuse_sum(q_local: jax.Array) -> jax.Array:
    """Max-sum fusion: ``sum_i Q_i(s_i, a)`` over the leading entity axis."""
    return jnp.sum(q_local, axis=0)


def fuse_min(q_local: jax.Array) -> jax.Array:
    """Max-min fusion: ``min_i Q_i(s_i, a)``, the most threatened entity decides."""
    return jnp.min(q_local, axis=0)


def fuse_mean(q_local: jax.Array) -> jax.Array:
    """The mean over entities (VDN's mixing)."""
    return jnp.mean(q_local, axis=0)


FUSIONS: dict[str, Reduction] = {"sum": fuse_sum, "min": fuse_min, "mean": fuse_mean}


def get(fusion: str | Reduction) -> Reduction:
    """A reduction by name ("sum", "min", "mean") or any callable (entities, A) -> (A,)."""
    if callable(fusion):
        return fusion
    if fusion not in FUSIONS:
        raise ValueError(f"invalid fusion={fusion!r}: one of {sorted(FUSIONS)} or a callable")
    return FUSIONS[fusion]


def joint_argmax(q_agents: jax.Array) -> jax.Array:
    """The joint action maximising ``sum_i Q_i(s, a_i)``: (agents, A) -> (agents,) int32."""
    return jnp.argmax(q_agents, axis=-1).astype(jnp.int32)


def joint_value(q_agents: jax.Array, actions: jax.Array) -> jax.Array:
    """``sum_i Q_i(s, a_i)`` for a joint action (agents,)."""
    return jnp.sum(jnp.take_along_axis(q_agents, actions[:, None], axis=-1))
