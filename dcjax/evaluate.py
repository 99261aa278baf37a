"""Policies and the vmapped evaluator.

A policy is a pure function ``policy(key, obs) -> action``. The evaluator runs ``num_episodes``
independent episodes under ``vmap`` (each a ``lax.scan`` over the episode limit, frozen after the
episode ends) and reports the paper's score: the undiscounted episode return, averaged over
agents when the reward is a vector (fisheries: ``sum_t mean_i r_i``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.core import Discrete, Environment, MultiDiscrete

Policy = Callable[[jax.Array, jax.Array], jax.Array]


def random_policy(space: Discrete | MultiDiscrete) -> Policy:
    """Uniformly random actions (for the boats: an independent choice per boat)."""
    return lambda key, obs: space.sample(key)


def fixed_policy(space: Discrete | MultiDiscrete, action: int) -> Policy:
    """Always the same action index (for the boats: every boat takes it)."""
    if not 0 <= action < space.n:
        raise ValueError(f"action index {action} outside 0..{space.n - 1}")
    shape = (space.num_agents,) if isinstance(space, MultiDiscrete) else ()
    const = jnp.full(shape, action, jnp.int32)
    return lambda key, obs: const


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Per-episode outcomes; ``mean`` and ``stderr`` of the score."""

    scores: np.ndarray  # (episodes,)
    lengths: np.ndarray  # (episodes,) steps until the episode ended
    flags: dict[str, np.ndarray]  # boolean info flags: did the episode end with it

    @property
    def mean(self) -> float:
        return float(np.mean(self.scores))

    @property
    def stderr(self) -> float:
        n = len(self.scores)
        return float(np.std(self.scores, ddof=1) / np.sqrt(n)) if n > 1 else 0.0

    def rate(self, flag: str) -> float:
        return float(np.mean(self.flags[flag]))

    def summary(self) -> dict[str, float]:
        return {"mean": self.mean, "stderr": self.stderr, "episodes": int(len(self.scores))}


def rollout(env: Environment, params, policy: Policy, max_steps: int) -> Callable:
    """``episode(key) -> (score, length, flags)`` for one episode of at most ``max_steps``."""

    def episode(key):
        key_reset, key_run = jax.random.split(key)
        obs, state = env.reset(key_reset, params)
        info0 = jax.eval_shape(
            lambda: env.step(key_run, state, policy(key_run, obs), params)[-1]
        )
        flag_names = [k for k, v in info0.items() if v.dtype == jnp.bool_ and v.shape == ()]

        def step(carry, key_t):
            obs, state, alive, score, length, flags = carry
            key_act, key_env = jax.random.split(key_t)
            action = policy(key_act, obs)
            obs2, state2, reward, terminated, truncated, info = env.step(
                key_env, state, action, params
            )
            score = score + jnp.where(alive, jnp.mean(reward), 0.0)
            length = length + alive.astype(jnp.int32)
            flags = {k: flags[k] | (alive & info[k]) for k in flag_names}
            keep = lambda new, old: jnp.where(alive, new, old)
            state = jax.tree.map(keep, state2, state)
            obs = keep(obs2, obs)
            alive = alive & ~(terminated | truncated)
            return (obs, state, alive, score, length, flags), None

        flags0 = {k: jnp.bool_(False) for k in flag_names}
        init = (obs, state, jnp.bool_(True), jnp.float32(0.0), jnp.int32(0), flags0)
        keys = jax.random.split(key_run, max_steps)
        (_, _, _, score, length, flags), _ = jax.lax.scan(step, init, keys)
        return score, length, flags

    return episode


def evaluate(
    key: jax.Array,
    env: Environment,
    params,
    policy: Policy,
    num_episodes: int,
    max_steps: int,
) -> EvalResult:
    """Run ``num_episodes`` episodes in parallel (one jitted, vmapped program)."""
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    episode = rollout(env, params, policy, max_steps)
    keys = jax.random.split(key, num_episodes)
    scores, lengths, flags = jax.jit(jax.vmap(episode))(keys)
    return EvalResult(
        scores=np.asarray(scores),
        lengths=np.asarray(lengths),
        flags={k: np.asarray(v) for k, v in flags.items()},
    )
