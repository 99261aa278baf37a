"""Shared test fixtures: a small MDP whose optimal Q is computed exactly."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dcjax import dqn
from dcjax.networks import QModel
from envs_jax.core import Box, Discrete, Environment

N_STATES, N_ACTIONS, GAMMA = 4, 2, 0.8
_rng = np.random.default_rng(0)
P = _rng.dirichlet(np.ones(N_STATES) * 0.7, size=(N_STATES, N_ACTIONS))  # (s, a, s')
R = _rng.uniform(0.0, 1.0, size=(N_STATES, N_ACTIONS))


def optimal_q() -> np.ndarray:
    q = np.zeros((N_STATES, N_ACTIONS))
    for _ in range(2000):
        q = R + GAMMA * P @ q.max(axis=1)
    return q


@struct.dataclass
class ChainParams:
    horizon: int = 30


class TabularMDP(Environment):
    """One-hot observations; episodes are cut at ``horizon`` (a truncation, bootstrapped)."""

    def reset(self, key, params):
        s = jax.random.randint(key, (), 0, N_STATES)
        return jax.nn.one_hot(s, N_STATES), (s, jnp.int32(0))

    def step(self, key, state, action, params):
        s, t = state
        s2 = jax.random.choice(key, N_STATES, p=jnp.asarray(P, jnp.float32)[s, action])
        reward = jnp.asarray(R, jnp.float32)[s, action]
        t = t + 1
        truncated = t >= params.horizon
        info = {"timeout": truncated}
        return jax.nn.one_hot(s2, N_STATES), (s2, t), reward, jnp.bool_(False), truncated, info

    def observation_space(self, params):
        return Box(0.0, 1.0, (N_STATES,))

    def action_space(self, params):
        return Discrete(N_ACTIONS)


def table_qmodel() -> QModel:
    """A Q-table: a linear layer on one-hot states, no bias, no hidden layer."""
    init = lambda key: {"table": jnp.zeros((N_STATES, N_ACTIONS))}
    return QModel(init=init, apply=lambda params, obs, hyper=None: obs @ params["table"])


def small_config(**kw) -> dqn.DQNConfig:
    base = dict(
        total_samples=4000,
        num_envs=8,
        buffer_size=2000,
        batch_size=32,
        train_freq=4,
        train_start=200,
        target_update=200,
        discount=GAMMA,
        eval_every=2000,
        eval_episodes=16,
        eval_max_steps=30,
    )
    return dqn.DQNConfig(**{**base, **kw})
