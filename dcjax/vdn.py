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
import numpy as np

from dcjax.networks import QModel, QNetwork, relu

VDN_HIDDEN = (64, 32, 32)


def vdn_entities(
    sub_obs_example: jax.Array,
    decompose: Callable[[jax.Array], jax.Array],
    n_actions: int,
    hidden: Sequence[int] = VDN_HIDDEN,
    shared_columns: Sequence[int] = (),
) -> QModel:
    """One agent, many entities: ``mean_i Q_shared(decompose(obs)_i, a)``, (A,).

    ``decompose(obs)``: (n, d) sub-observations, one row per entity. ``shared_columns``: the
    columns that hold the same values in every row (the crosswalk's ego state). Given them, the
    first layer's product on those columns is computed once instead of once per row, and the
    linear output layer is applied to the mean of the last hidden layer instead of averaging
    its n outputs: the same function and parameters, about 15% less arithmetic for the
    crosswalk's 10 slots, rounded differently (the first layer's sum is split in two).
    """
    net = QNetwork(tuple(hidden), n_actions, dueling=False)
    d = sub_obs_example.shape[-1]
    shared = np.asarray(sorted(set(shared_columns)), dtype=np.int32)
    own = np.setdiff1d(np.arange(d), shared).astype(np.int32)
    if shared.size and (shared[0] < 0 or shared[-1] >= d):
        raise ValueError(f"shared_columns {list(shared)} outside a sub-observation of size {d}")

    def apply_per_entity(params, obs, hyper=None):
        per_entity = jax.vmap(lambda x: net.apply(params, x))(decompose(obs))
        return jnp.mean(per_entity, axis=0)

    def apply_factored(params, obs, hyper=None):
        sub = decompose(obs)
        torso, head = params["params"]["MLP_0"], params["params"]["Dense_0"]
        first = torso["Dense_0"]
        # rows of the first kernel that read the shared columns, applied once (bias folded in)
        once = sub[0, shared] @ first["kernel"][shared] + first["bias"]
        h = relu(sub[:, own] @ first["kernel"][own] + once)
        for i in range(1, len(hidden)):
            layer = torso[f"Dense_{i}"]
            h = relu(h @ layer["kernel"] + layer["bias"])
        # the output layer is linear, so the mean of its outputs is its output of the mean
        return jnp.mean(h, axis=0) @ head["kernel"] + head["bias"]

    return QModel(
        init=lambda key: net.init(key, sub_obs_example),
        apply=apply_factored if shared.size else apply_per_entity,
    )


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
