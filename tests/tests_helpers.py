"""Shared test fixtures: a small MDP whose optimal Q is computed exactly."""

from __future__ import annotations

import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dcjax import dqn
from dcjax.networks import QModel, mlp_qmodel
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


def table_qmodel(
    n_states: int = N_STATES, n_actions: int = N_ACTIONS, random: bool = False
) -> QModel:
    """A Q-table: a linear layer on one-hot states, no bias, no hidden layer; zeros at the
    start, or standard normal entries with ``random``."""
    shape = (n_states, n_actions)
    draw = (lambda key: jax.random.normal(key, shape)) if random else (lambda key: jnp.zeros(shape))
    init = lambda key: {"table": draw(key)}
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


# --------------------------------------------------------------------------------------------
# A small MDP whose episodes end: (s, a) terminates with probability END[s, a]

ENDING_S, ENDING_A, ENDING_GAMMA = 4, 3, 0.9  # its states, actions and discount
_rng3 = np.random.default_rng(3)
ENDING_P = _rng3.dirichlet(np.ones(ENDING_S), size=(ENDING_S, ENDING_A))  # (s, a, s')
ENDING_R = _rng3.uniform(0.0, 1.0, size=(ENDING_S, ENDING_A))
END = _rng3.uniform(0.05, 0.4, size=(ENDING_S, ENDING_A))  # P(the episode ends | s, a)
PI = _rng3.dirichlet(np.ones(ENDING_A), size=ENDING_S)  # a stochastic policy pi(a | s)


def exact_q_pi(pi=PI, terminations=True) -> np.ndarray:
    """Solve Q = R + gamma (1 - END) P Pi Q exactly (a linear system of S * A unknowns)."""
    go_on = (1.0 - END) if terminations else np.ones_like(END)
    n = ENDING_S * ENDING_A
    # M[(s,a), (s',a')] = gamma * go_on[s,a] * P[s,a,s'] * pi[s',a']
    m = ENDING_GAMMA * (go_on[..., None, None] * ENDING_P[..., None] * pi[None, None])
    q = np.linalg.solve(np.eye(n) - m.reshape(n, n), ENDING_R.reshape(-1))
    return q.reshape(ENDING_S, ENDING_A)


def exact_q_star(terminations=True) -> np.ndarray:
    """Q* of the ending MDP by value iteration (``terminations=False``: as if none ended)."""
    go_on = (1.0 - END) if terminations else np.ones_like(END)
    q = np.zeros((ENDING_S, ENDING_A))
    for _ in range(3000):
        q = ENDING_R + ENDING_GAMMA * go_on * (ENDING_P @ q.max(axis=1))
    return q


@struct.dataclass
class EndingParams:
    horizon: int = 500


class EndingMDP(Environment):
    """One-hot observations; (s, a) ends the episode with probability END[s, a] (a
    termination), and a run of ``horizon`` steps is cut (a truncation)."""

    def reset(self, key, params):
        s = jax.random.randint(key, (), 0, ENDING_S)
        return jax.nn.one_hot(s, ENDING_S), (s, jnp.int32(0))

    def step(self, key, state, action, params):
        s, t = state
        k_next, k_end = jax.random.split(key)
        p = jnp.asarray(ENDING_P, jnp.float32)[s, action]
        s2 = jax.random.choice(k_next, ENDING_S, p=p)
        terminated = jax.random.uniform(k_end) < jnp.asarray(END, jnp.float32)[s, action]
        t = t + 1
        truncated = (t >= params.horizon) & ~terminated
        reward = jnp.asarray(ENDING_R, jnp.float32)[s, action]
        return jax.nn.one_hot(s2, ENDING_S), (s2, t), reward, terminated, truncated, {}

    def observation_space(self, params):
        return Box(0.0, 1.0, (ENDING_S,))

    def action_space(self, params):
        return Discrete(ENDING_A)


# --------------------------------------------------------------------------------------------
# Shared by the sweep, parallel and device tests


@functools.cache
def small_trainer(total=4000, chunk=2000, keep_best=False):
    """A small MLP on the tabular MDP: quick to compile, and its runs depend on every source
    of randomness (initialisation, exploration, transitions, replay sampling).

    Cached, so that the tests of one worker share its compiled programs (``sweep`` caches
    them by trainer); ``small_trainer.__wrapped__`` builds a new one."""
    env, params = TabularMDP(), ChainParams()
    cfg = small_config(total_samples=total, eval_every=chunk, train_start=500, keep_best=keep_best)
    return dqn.make_train(cfg, env, mlp_qmodel(jnp.zeros(N_STATES), N_ACTIONS, (8,)), params)


def run_ok(script: str, timeout: int) -> str:
    """Run ``script`` in a fresh interpreter (its own JAX devices) from the project root;
    it must print ok. Returns what it printed."""
    out = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
        timeout=timeout,
    )
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-3000:]
    return out.stdout
