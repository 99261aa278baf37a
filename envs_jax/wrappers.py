"""Generic wrappers of the environment protocol: k-Markov history and episode statistics.

Both are environments themselves (same ``reset`` / ``step`` signatures), so they nest and
inherit ``step_autoreset``: when an episode ends, the wrapper's own reset runs too, which is
what refills the history and zeroes the statistics of the next episode.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.core import Box, Environment


class Wrapper(Environment):
    """Delegates everything to the wrapped environment; subclasses override what they change."""

    def __init__(self, env: Environment):
        self.env = env

    def default_params(self):
        return self.env.default_params()

    def reset(self, key, params):
        return self.reset_where(key, jnp.bool_(True), params)

    def reset_where(self, key, done, params):
        # Wrappers reset through the inner ``reset_where``, so an environment's cheap masked
        # reset survives wrapping; a subclass that customises ``reset`` alone keeps it.
        if type(self).reset is not Wrapper.reset:
            return self.reset(key, params)
        return self.env.reset_where(key, done, params)

    def step(self, key, state, action, params):
        return self.env.step(key, state, action, params)

    def observation_space(self, params):
        return self.env.observation_space(params)

    def action_space(self, params):
        return self.env.action_space(params)


@struct.dataclass
class HistoryState:
    inner: Any
    history: jax.Array  # (k, *obs_shape), oldest first


class KMarkov(Wrapper):
    """The k-Markov approximation: the observation is the last ``k`` observations, stacked.

    Observation shape ``(k, *inner_shape)``, oldest first; at reset the first observation is
    repeated ``k`` times (the convention of the released experiments and of Mnih et al.).
    """

    def __init__(self, env: Environment, k: int = 4):
        if not isinstance(k, int) or k < 1:
            raise ValueError(f"invalid k={k!r}: needs an int >= 1")
        super().__init__(env)
        self.k = k

    def reset_where(self, key, done, params):
        obs, inner = self.env.reset_where(key, done, params)
        history = jnp.broadcast_to(obs[None], (self.k, *obs.shape))
        return history, HistoryState(inner=inner, history=history)

    def step(self, key, state: HistoryState, action, params):
        obs, inner, reward, terminated, truncated, info = self.env.step(
            key, state.inner, action, params
        )
        history = jnp.concatenate([state.history[1:], obs[None]], axis=0)
        return history, HistoryState(inner, history), reward, terminated, truncated, info

    def observation_space(self, params) -> Box:
        inner = self.env.observation_space(params)
        return Box(inner.low, inner.high, (self.k, *inner.shape))


@struct.dataclass
class StatsState:
    inner: Any
    episode_return: jax.Array  # () float32, undiscounted, reward averaged over agents
    episode_length: jax.Array  # () int32


class EpisodeStatistics(Wrapper):
    """Adds the running return and length of the episode to ``info``.

    ``info["episode_return"]`` and ``info["episode_length"]`` include the current step;
    ``info["episode_done"]`` marks the step that ends the episode, where they are the
    finished episode's totals. Vector rewards (one per agent) are averaged, as the paper's
    fisheries score. Works per environment, so ``vmap`` it like any environment.
    """

    def reset_where(self, key, done, params):
        obs, inner = self.env.reset_where(key, done, params)
        return obs, StatsState(inner, jnp.float32(0.0), jnp.int32(0))

    def step(self, key, state: StatsState, action, params):
        obs, inner, reward, terminated, truncated, info = self.env.step(
            key, state.inner, action, params
        )
        episode_return = state.episode_return + jnp.mean(reward)
        episode_length = state.episode_length + 1
        info = {
            **info,
            "episode_return": episode_return,
            "episode_length": episode_length,
            "episode_done": terminated | truncated,
        }
        next_state = StatsState(inner, episode_return, episode_length)
        return obs, next_state, reward, terminated, truncated, info


class GlobalReward(Wrapper):
    """Every agent receives the team's reward: the sum (default) or the mean of the per-agent
    rewards (the mean keeps the scale of one agent's reward).

    For learners that train each agent on the global reward (decomposed DQN of the fisheries);
    ``info["individual_reward"]`` keeps the original vector.
    """

    def __init__(self, env: Environment, reduce: str = "sum"):
        if reduce not in ("sum", "mean"):
            raise ValueError(f"invalid reduce={reduce!r}: 'sum' or 'mean'")
        super().__init__(env)
        self.reduce = jnp.sum if reduce == "sum" else jnp.mean

    def step(self, key, state, action, params):
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action, params)
        shared = jnp.broadcast_to(self.reduce(reward), jnp.shape(reward))
        return obs, state, shared, terminated, truncated, {**info, "individual_reward": reward}


class TruncationAsTermination(Wrapper):
    """Every truncation becomes a termination: the learner then bootstraps nothing past it.

    Right where the observation includes the time left (the fisheries with
    ``time_aware=True``): the horizon is then part of the state, and no value lies beyond it.
    Without the time in the observation, a truncation must stay bootstrapped (the default).
    """

    def step(self, key, state, action, params):
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action, params)
        return obs, state, reward, terminated | truncated, jnp.zeros_like(truncated), info
