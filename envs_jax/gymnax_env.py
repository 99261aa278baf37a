"""Any gymnax environment as a dcjax environment (``pip install -e ".[gymnax]"``).

    env, params = gymnax_env("CartPole-v1")          # or gymnax_env(gymnax_object, its_params)
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

The adapter calls gymnax's ``step_env`` (no automatic reset: dcjax's learners reset through
``step_autoreset``) and keeps the split between a natural end (``terminated``, not
bootstrapped) and the time limit ``params.max_steps_in_episode`` (``truncated``, bootstrapped).
Both gymnax APIs are supported:

* 1.x: ``step_env`` returns the natural end alone, and ``is_truncated(state, params)`` the
  time limit.
* 0.0.x: ``step_env`` returns one ``done`` that already includes the time limit. The
  truncation is ``state.time >= params.max_steps_in_episode``; the natural end is read from
  ``is_terminal`` with the time limit moved out of reach, so a pole that falls at the last
  step is still a termination.

``info`` carries ``terminated`` and ``truncated`` as outcome flags, plus the environment's own
scalar entries that are booleans.

``time_limit="terminate"`` reports the time limit as a termination instead (no bootstrap
through it), as learners that read gymnax's single ``done`` do; an option for comparisons,
off by default.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from envs_jax.core import Box, Discrete, Environment

NO_LIMIT = 2**30  # a time limit no episode reaches, to ask 0.0.x's is_terminal for the rest


def api_version(env: Any) -> str:
    """ "1" when ``env`` has gymnax 1.x's ``is_truncated``, else "0" (the 0.0.x API)."""
    return "1" if hasattr(env, "is_truncated") else "0"


TIME_LIMITS = ("truncate", "terminate")


class GymnaxEnv(Environment):
    """Wraps one gymnax environment object; ``params`` are its own ``EnvParams``."""

    def __init__(self, env: Any, time_limit: str = "truncate"):
        for method in ("reset_env", "step_env", "observation_space", "action_space"):
            if not hasattr(env, method):
                raise TypeError(f"{type(env).__name__} is not a gymnax environment: no {method}")
        if time_limit not in TIME_LIMITS:
            raise ValueError(f"invalid time_limit={time_limit!r}: one of {TIME_LIMITS}")
        self.env = env
        self.api = api_version(env)
        self.time_limit = time_limit

    def default_params(self):
        return self.env.default_params

    def reset(self, key, params):
        return self.env.reset_env(key, params)

    def step(self, key, state, action, params):
        obs, next_state, reward, done, info = self.env.step_env(key, state, action, params)
        done = jnp.asarray(done, jnp.bool_)
        if self.api == "1":
            terminated = done
            truncated = jnp.asarray(self.env.is_truncated(next_state, params), jnp.bool_)
        else:
            truncated = jnp.asarray(next_state.time >= params.max_steps_in_episode, jnp.bool_)
            if hasattr(params, "replace") and hasattr(params, "max_steps_in_episode"):
                unlimited = params.replace(max_steps_in_episode=NO_LIMIT)
                terminated = jnp.asarray(self.env.is_terminal(next_state, unlimited), jnp.bool_)
            else:  # no way to tell both apart: the time limit wins
                terminated = done & ~truncated
        truncated = truncated & ~terminated
        if self.time_limit == "terminate":
            terminated, truncated = terminated | truncated, jnp.bool_(False)
        flags = {
            k: v for k, v in info.items() if getattr(v, "dtype", None) == jnp.bool_ and v.ndim == 0
        }
        info = {**flags, "terminated": terminated, "truncated": truncated}
        return obs, next_state, jnp.asarray(reward, jnp.float32), terminated, truncated, info

    def observation_space(self, params) -> Box:
        space = self.env.observation_space(params)
        low = float(jnp.min(jnp.asarray(space.low)))
        high = float(jnp.max(jnp.asarray(space.high)))
        return Box(low, high, tuple(space.shape))

    def action_space(self, params) -> Discrete:
        space = self.env.action_space(params)
        if not hasattr(space, "n"):
            raise TypeError(
                f"{type(self.env).__name__}: dcjax's learners need a discrete action space, "
                f"got {type(space).__name__}"
            )
        return Discrete(int(space.n))


def gymnax_env(
    env: Any, params: Any = None, time_limit: str = "truncate", **make_kwargs
) -> tuple[GymnaxEnv, Any]:
    """``(dcjax environment, params)`` from a gymnax environment or its registered name
    (``gymnax.make(name, **make_kwargs)``); ``params`` default to the environment's own.
    ``time_limit``: "truncate" (default, bootstrapped) or "terminate"."""
    if isinstance(env, str):
        try:
            import gymnax
        except ImportError as err:  # an optional extra
            raise ImportError('gymnax is not installed: pip install -e ".[gymnax]"') from err
        env, default = gymnax.make(env, **make_kwargs)
        params = default if params is None else params
    wrapped = GymnaxEnv(env, time_limit)
    return wrapped, wrapped.default_params() if params is None else params


def random_episode_return(env: GymnaxEnv, params, key: jax.Array, max_steps: int) -> jax.Array:
    """The return of one uniformly random episode (a check that the adapter runs under jit)."""
    n = env.action_space(params).n

    def body(carry, k):
        state, alive, total = carry
        k_act, k_env = jax.random.split(k)
        action = jax.random.randint(k_act, (), 0, n)
        _, state, reward, terminated, truncated, _ = env.step(k_env, state, action, params)
        total = total + jnp.where(alive, reward, 0.0)
        return (state, alive & ~(terminated | truncated), total), None

    _, state = env.reset(key, params)
    (_, _, total), _ = jax.lax.scan(
        body, (state, jnp.bool_(True), jnp.float32(0.0)), jax.random.split(key, max_steps)
    )
    return total
