"""The environment protocol every dcjax environment follows.

gymnax-style functional API with gymnax 1.0's terminated / truncated split::

    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

Params and state are immutable pytrees; both functions are pure, jit-able and vmap-able over
keys, states and params. ``info`` is a flat dict of arrays with the outcome flags, so that
evaluation and learning never re-derive them.

``step_autoreset`` is the vectorised-training form: when an episode ends, the returned
observation and state are those of a fresh episode, and the true final observation is kept in
``info["final_obs"]`` so a learner can still bootstrap through a truncation.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Generic, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

from envs_jax import random_draws, xla_cpu

Params = TypeVar("Params")
State = TypeVar("State")


# --------------------------------------------------------------------------------------------
# Spaces


@dataclasses.dataclass(frozen=True)
class Discrete:
    """``n`` actions, indices 0..n-1."""

    n: int

    def sample(self, key: jax.Array) -> jax.Array:
        return random_draws.uniform_int(key, (), self.n)

    def contains(self, x) -> bool:
        x = np.asarray(x)
        return x.shape == () and 0 <= int(x) < self.n


@dataclasses.dataclass(frozen=True)
class MultiDiscrete:
    """One discrete choice per agent: shape ``(num_agents,)``, each in 0..n-1."""

    num_agents: int
    n: int

    def sample(self, key: jax.Array) -> jax.Array:
        return random_draws.uniform_int(key, (self.num_agents,), self.n)

    def contains(self, x) -> bool:
        x = np.asarray(x)
        return x.shape == (self.num_agents,) and bool(np.all((x >= 0) & (x < self.n)))


@dataclasses.dataclass(frozen=True)
class Box:
    """A real-valued array of ``shape`` within ``[low, high]`` (elementwise, may be infinite)."""

    low: float
    high: float
    shape: tuple[int, ...]

    def contains(self, x) -> bool:
        x = np.asarray(x)
        return x.shape == self.shape and bool(np.all((x >= self.low) & (x <= self.high)))


# --------------------------------------------------------------------------------------------
# Parameter validation


def is_concrete(value: Any) -> bool:
    """True for a scalar value known at trace time (Python or NumPy number, concrete array).

    Params dataclasses validate themselves at construction; JAX also rebuilds them from leaves
    that are tracers or placeholders (inside jit, vmap's axis specs), where there is nothing to
    validate. Those are skipped.
    """
    if isinstance(value, bool | int | float | np.number):
        return True
    if isinstance(value, np.ndarray | jax.Array) and not isinstance(value, jax.core.Tracer):
        return np.ndim(value) == 0  # a stacked batch of parameter sets is not re-validated
    return False


def check(condition: bool, field: str, message: str, value: Any) -> None:
    """Raise a ValueError naming the offending field."""
    if not condition:
        raise ValueError(f"invalid {field}={value!r}: {message}")


# --------------------------------------------------------------------------------------------
# The protocol


class Environment(Generic[State, Params]):
    """Base class: subclasses implement ``reset`` and ``step`` (pure functions)."""

    def default_params(self) -> Params:  # pragma: no cover - interface
        raise NotImplementedError

    def reset(self, key: jax.Array, params: Params) -> tuple[jax.Array, State]:
        raise NotImplementedError  # pragma: no cover

    def step(
        self, key: jax.Array, state: State, action: jax.Array, params: Params
    ) -> tuple[jax.Array, State, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        raise NotImplementedError  # pragma: no cover

    def observation_space(self, params: Params) -> Box:
        raise NotImplementedError  # pragma: no cover

    def action_space(self, params: Params) -> Discrete | MultiDiscrete:
        raise NotImplementedError  # pragma: no cover

    def describe(self) -> str:
        """The environment's class and its settings: ``Wrapper(k=4, Inner())``. A resume
        compares it (with the parameters) so that a run never continues in another world."""
        inner = [v.describe() for v in vars(self).values() if isinstance(v, Environment)]
        plain = [
            f"{k}={getattr(v, '__name__', None) if callable(v) else v!r}"
            for k, v in sorted(vars(self).items())
            if isinstance(v, (bool, int, float, str, tuple)) or callable(v)
            if not (k.startswith("_") or isinstance(v, Environment))
        ]
        return f"{type(self).__name__}({', '.join(plain + inner)})"

    def reset_where(
        self, key: jax.Array, done: jax.Array, params: Params
    ) -> tuple[jax.Array, State]:
        """``reset(key, params)`` where ``done``; anything elsewhere (it is discarded).

        The hook of ``step_autoreset``, which under vmap computes a reset for every environment
        at every step. An environment whose reset is costly overrides it to skip the work of
        the environments that go on, returning exactly ``reset(key, params)`` where ``done``.
        """
        del done
        return self.reset(key, params)

    def step_autoreset(
        self, key: jax.Array, state: State, action: jax.Array, params: Params
    ) -> tuple[jax.Array, State, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """``step``, then a fresh episode wherever this one ended.

        Returns the reset observation and state for finished episodes; the transition's own
        next observation is ``info["final_obs"]``. The key is stored before use
        (``xla_cpu.materialise_key``, the same key): under vmap, XLA would otherwise fuse the
        caller's ``split(key, n)`` into every random draw of the step and run it again there.
        """
        key_step, key_reset = jax.random.split(xla_cpu.materialise_key(key))
        obs, next_state, reward, terminated, truncated, info = self.step(
            key_step, state, action, params
        )
        done = jnp.logical_or(terminated, truncated)
        reset_obs, reset_state = self.reset_where(key_reset, done, params)
        choose = lambda new, old: jnp.where(done, new, old)
        state_out = jax.tree.map(choose, reset_state, next_state)
        obs_out = choose(reset_obs, obs)
        info = {**info, "final_obs": obs}
        return obs_out, state_out, reward, terminated, truncated, info
