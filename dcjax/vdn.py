"""Value decomposition networks (Sunehag et al. 2018): one network shared by all entities.

Crosswalk (one agent, many pedestrians): ``Q(s, a) = mean_i Q_shared(s_i, a)`` over the
per-pedestrian sub-observations, trained end to end on the global reward; the spec's network
is 64-32-32 ReLU, no dueling head.

Boats (many agents): ``Q_tot(s, a) = mean_i Q_shared(s_i, a_i)``; each boat acts by its own
argmax and the TD error is measured on the team value (``QModel.mix`` = mean over agents, with
the mean individual reward), so the shared network learns each boat's share of the team return.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp

from dcjax.networks import QModel, QNetwork

VDN_HIDDEN = (64, 32, 32)


def vdn_entities(
    sub_obs_example: jax.Array,
    decompose: Callable[[jax.Array], jax.Array],
    n_actions: int,
    hidden: Sequence[int] = VDN_HIDDEN,
) -> QModel:
    """One agent, many entities: ``mean_i Q_shared(decompose(obs)_i, a)``, (A,)."""
    net = QNetwork(tuple(hidden), n_actions, dueling=False)

    def apply(params, obs, hyper=None):
        per_entity = jax.vmap(lambda x: net.apply(params, x))(decompose(obs))
        return jnp.mean(per_entity, axis=0)

    return QModel(init=lambda key: net.init(key, sub_obs_example), apply=apply)


def vdn_agents(
    local_obs_example: jax.Array,
    local_obs: Callable[[jax.Array], jax.Array],
    n_actions: int,
    hidden: Sequence[int] = VDN_HIDDEN,
) -> QModel:
    """Many agents: per-agent values (agents, A) from a shared network, mixed by the mean."""
    net = QNetwork(tuple(hidden), n_actions, dueling=False)

    def apply(params, obs, hyper=None):
        return jax.vmap(lambda x: net.apply(params, x))(local_obs(obs))

    return QModel(
        init=lambda key: net.init(key, local_obs_example),
        apply=apply,
        mix=lambda values: jnp.mean(values, axis=1),
    )
