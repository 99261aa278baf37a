"""Policies and the vmapped evaluator.

A policy is a pure function ``policy(key, obs, theta) -> action``; ``theta`` is whatever data
the policy reads (network parameters, a table, an action index), passed at run time so one
compiled evaluator serves many policies of one kind. The evaluator runs ``num_episodes``
independent episodes under ``vmap`` (each a loop that stops when the episode ends, at the latest
at the episode limit) and reports the paper's score: the undiscounted episode return, averaged over
agents when the reward is a vector (fisheries: ``sum_t mean_i r_i``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.core import Discrete, Environment, MultiDiscrete

Policy = Callable[[jax.Array, jax.Array, Any], jax.Array]


def action_shape(space: Discrete | MultiDiscrete) -> tuple[int, ...]:
    """The shape of one action: () for one agent, (agents,) for several."""
    return (space.num_agents,) if isinstance(space, MultiDiscrete) else ()


def random_policy(space: Discrete | MultiDiscrete) -> Policy:
    """Uniformly random actions (for the boats: an independent choice per boat)."""
    return lambda key, obs, theta=None: space.sample(key)


def fixed_or_random_policy(space: Discrete | MultiDiscrete) -> Policy:
    """``theta`` = an action index every agent always takes, or -1 for uniformly random."""
    shape = action_shape(space)

    def policy(key, obs, theta):
        fixed = jnp.full(shape, theta, jnp.int32)
        return jnp.where(theta < 0, space.sample(key), fixed)

    return policy


def switch_policy(*policies: Policy) -> Policy:
    """Several policies as one: with ``theta = (i, thetas)`` it acts as ``policies[i]`` with
    ``thetas[i]``, so one compiled evaluator scores policies of different kinds (fixed
    baselines and a network, say). Pass ``i`` as an int32 array and keep every entry of
    ``thetas`` the same structure from call to call (a placeholder where unused): then no call
    retraces. All policies must return actions of the same shape and dtype."""
    if not policies:
        raise ValueError("switch_policy needs at least one policy")
    branches = [
        lambda key, obs, thetas, p=p, j=j: p(key, obs, thetas[j]) for j, p in enumerate(policies)
    ]

    def policy(key, obs, theta):
        index, thetas = theta
        return jax.lax.switch(index, branches, key, obs, thetas)

    return policy


def fixed_policy(space: Discrete | MultiDiscrete, action: int) -> Policy:
    """Always the same action index (for the boats: every boat takes it)."""
    if not 0 <= action < space.n:
        raise ValueError(f"action index {action} outside 0..{space.n - 1}")
    const = jnp.full(action_shape(space), action, jnp.int32)
    return lambda key, obs, theta=None: const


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

    def mean_length(self, flag: str) -> float:
        """Mean episode length over the episodes that ended with ``flag`` (nan if none did)."""
        ended = self.flags[flag]
        return float(np.mean(self.lengths[ended])) if np.any(ended) else float("nan")

    def summary(self) -> dict[str, float]:
        return {"mean": self.mean, "stderr": self.stderr, "episodes": int(len(self.scores))}


def rollout(env: Environment, params, policy: Policy, max_steps: int) -> Callable:
    """``episode(key, theta) -> (score, length, flags)``: one episode of at most ``max_steps``.

    A ``while_loop`` that stops when the episode ends, rather than a scan over ``max_steps``:
    vmapped over episodes it stops when the last one ends (the crosswalk's episodes time out
    after 40 of the evaluation's 100 steps), and a finished episode's values are those a scan
    would have frozen, so the results are the same to the bit.
    """

    def episode(key, theta):
        key_reset, key_run = jax.random.split(key)
        obs, state = env.reset(key_reset, params)
        info0 = jax.eval_shape(
            lambda: env.step(key_run, state, policy(key_run, obs, theta), params)[-1]
        )
        flag_names = [k for k, v in info0.items() if v.dtype == jnp.bool_ and v.shape == ()]
        keys = jax.random.split(key_run, max_steps)

        def step(carry):
            t, obs, state, alive, score, length, flags = carry
            key_act, key_env = jax.random.split(keys[t])
            action = policy(key_act, obs, theta)
            obs2, state2, reward, terminated, truncated, info = env.step(
                key_env, state, action, params
            )
            # The scan's arithmetic, masks included (``alive`` is true here, or the loop would
            # have stopped): without them XLA fuses the score's sum differently, a last-bit
            # difference in the fisheries' scores.
            score = score + jnp.where(alive, jnp.mean(reward), 0.0)
            length = length + alive.astype(jnp.int32)
            flags = {k: flags[k] | (alive & info[k]) for k in flag_names}
            keep = lambda new, old: jnp.where(alive, new, old)
            state = jax.tree.map(keep, state2, state)
            obs = keep(obs2, obs)
            alive = alive & ~(terminated | truncated)
            return t + 1, obs, state, alive, score, length, flags

        def running(carry):
            t, _, _, alive, *_ = carry
            return alive & (t < max_steps)

        flags0 = {k: jnp.bool_(False) for k in flag_names}
        init = (jnp.int32(0), obs, state, jnp.bool_(True), jnp.float32(0.0), jnp.int32(0), flags0)
        *_, score, length, flags = jax.lax.while_loop(running, step, init)
        return score, length, flags

    return episode


def make_evaluator(
    env: Environment, params, policy: Policy, num_episodes: int, max_steps: int
) -> Callable[[jax.Array, Any], EvalResult]:
    """Compile once: ``run(key, theta) -> EvalResult`` over ``num_episodes`` parallel episodes."""
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    episode = rollout(env, params, policy, max_steps)

    @jax.jit
    def batch(key, theta):
        keys = jax.random.split(key, num_episodes)
        return jax.vmap(episode, in_axes=(0, None))(keys, theta)

    def run(key: jax.Array, theta: Any = None) -> EvalResult:
        scores, lengths, flags = batch(key, theta)
        return EvalResult(
            scores=np.asarray(scores),
            lengths=np.asarray(lengths),
            flags={k: np.asarray(v) for k, v in flags.items()},
        )

    return run


def evaluate(
    key: jax.Array,
    env: Environment,
    params,
    policy: Policy,
    num_episodes: int,
    max_steps: int,
    theta: Any = None,
) -> EvalResult:
    """Run ``num_episodes`` episodes in parallel (one jitted, vmapped program)."""
    return make_evaluator(env, params, policy, num_episodes, max_steps)(key, theta)


@dataclasses.dataclass(frozen=True)
class Episode:
    """One recorded episode, trimmed to its length ``T`` (for pictures and debugging)."""

    states: Any  # pytree of arrays with leading axis T + 1: the initial state, then each next
    observations: np.ndarray  # (T + 1, *obs_shape)
    actions: np.ndarray  # (T, *action_shape)
    rewards: np.ndarray  # (T, *reward_shape)
    infos: dict[str, np.ndarray]  # each (T, ...)

    @property
    def length(self) -> int:
        return len(self.actions)

    def state(self, t: int):
        return jax.tree.map(lambda x: x[t], self.states)


def record_episode(
    key: jax.Array, env: Environment, params, policy: Policy, max_steps: int, theta: Any = None
) -> Episode:
    """Run one episode (at most ``max_steps`` steps) and return everything it went through."""
    key_reset, key_run = jax.random.split(key)

    @jax.jit
    def run(key_reset, key_run, theta):
        obs, state = env.reset(key_reset, params)

        def step(carry, key_t):
            obs, state, alive = carry
            key_act, key_env = jax.random.split(key_t)
            action = policy(key_act, obs, theta)
            obs2, state2, reward, terminated, truncated, info = env.step(
                key_env, state, action, params
            )
            out = (obs2, state2, action, reward, info, alive)
            return (obs2, state2, alive & ~(terminated | truncated)), out

        _, (obs_t, states_t, actions, rewards, infos, alive) = jax.lax.scan(
            step, (obs, state, jnp.bool_(True)), jax.random.split(key_run, max_steps)
        )
        return obs, state, obs_t, states_t, actions, rewards, infos, alive

    obs0, state0, obs_t, states_t, actions, rewards, infos, alive = run(key_reset, key_run, theta)
    length = int(np.sum(np.asarray(alive)))
    join = lambda first, rest: np.concatenate([np.asarray(first)[None], np.asarray(rest)[:length]])
    return Episode(
        states=jax.tree.map(join, state0, states_t),
        observations=join(obs0, obs_t),
        actions=np.asarray(actions)[:length],
        rewards=np.asarray(rewards)[:length],
        infos={k: np.asarray(v)[:length] for k, v in infos.items()},
    )
