"""Fisheries management (Russell & Zimdars 2003; the paper's multi-agent case study).

``n`` boats fish one region each. One season (one step), in this order
(shared/spec/fisheries.md):

1. catches ``c_i ~ Poisson(eta * a_i * f_i)``, capped at the regional stock ``f_i``;
2. individual rewards ``r_i = C (c_i - zeta a_i^2)`` with ``C = n / f_max``;
3. remainder ``F = sum_i (f_i - c_i)``; the episode terminates if ``F < min_population``;
4. mating on the total: ``F' = floor(F exp(G (1 - F / f_max)))``;
5. the ``F'`` fish are spread uniformly at random over the regions (multinomial).

The reward returned by ``step`` is the vector of individual rewards, shape ``(n,)``; the global
reward (their sum) is ``info["global_reward"]``. The paper's score is the undiscounted episode
sum of the *mean* individual reward (``sum_t sum_i (c_i - zeta a_i^2) / f_max``).

Observation: regional stocks normalised by ``f_max / n`` (about 1 at the carrying level), shape
``(n,)``; with ``time_aware=True`` the season fraction ``t / horizon`` is appended, ``(n + 1,)``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax import sampling
from envs_jax.core import Box, Environment, MultiDiscrete, check, is_concrete

LOCAL_ACTIONS = (1.0, 0.5, 0.3, 0.1)  # share of the regional stock a boat may catch


@struct.dataclass
class FisheriesParams:
    """Model parameters (paper Table "Parameters for the fisheries management problem").

    ``n_boats`` and ``time_aware`` fix shapes and are static; the rest are pytree leaves, so a
    batch of parameter sets can be vmapped.
    """

    initial_population: float = 1.5e5
    max_population: float = 3e5
    min_population: float = 200.0
    growth_rate: float = 0.5
    fishing_cost: float = 1e3
    efficiency: float = 0.98
    discount: float = 0.99
    horizon: int = 100
    actions: tuple[float, ...] = struct.field(pytree_node=False, default=LOCAL_ACTIONS)
    n_boats: int = struct.field(pytree_node=False, default=10)
    time_aware: bool = struct.field(pytree_node=False, default=False)
    # "exact" (default) or "normal": the faster normal approximation of catches and spread,
    # whose effect on the reference scores is measured in tests/test_fisheries.py.
    sampler: str = struct.field(pytree_node=False, default="exact")

    def __post_init__(self):
        values = [getattr(self, name) for name in _LEAVES]
        if all(is_concrete(v) for v in values):
            validate(self)

    @property
    def reward_scale(self):
        """C = n / f_max: local and global rewards share one scale."""
        return self.n_boats / self.max_population


_LEAVES = (
    "initial_population",
    "max_population",
    "min_population",
    "growth_rate",
    "fishing_cost",
    "efficiency",
    "discount",
    "horizon",
)


def validate(p: FisheriesParams) -> None:
    """Raise a ValueError naming the first invalid field."""
    check(isinstance(p.n_boats, int) and p.n_boats >= 1, "n_boats", "needs an int >= 1", p.n_boats)
    for name in ("initial_population", "max_population", "min_population"):
        check(float(getattr(p, name)) > 0, name, "must be positive", getattr(p, name))
    check(
        float(p.min_population) < float(p.max_population),
        "min_population",
        f"must be below max_population={p.max_population}",
        p.min_population,
    )
    check(
        float(p.initial_population) >= float(p.min_population),
        "initial_population",
        f"must be at least min_population={p.min_population}",
        p.initial_population,
    )
    check(float(p.growth_rate) > 0, "growth_rate", "must be positive", p.growth_rate)
    check(float(p.fishing_cost) >= 0, "fishing_cost", "must be non-negative", p.fishing_cost)
    check(0 < float(p.efficiency) <= 1, "efficiency", "must lie in (0, 1]", p.efficiency)
    check(0 < float(p.discount) <= 1, "discount", "must lie in (0, 1]", p.discount)
    check(
        float(p.horizon) >= 1 and float(p.horizon) == int(p.horizon),
        "horizon",
        "must be an integer >= 1",
        p.horizon,
    )
    check(p.sampler in sampling.SAMPLERS, "sampler", f"one of {sampling.SAMPLERS}", p.sampler)
    check(len(p.actions) >= 1, "actions", "needs at least one share", p.actions)
    for share in p.actions:
        check(0 < share <= 1, "actions", "every share must lie in (0, 1]", p.actions)
    # The largest possible stock after mating must fit int32 counts.
    check(float(p.max_population) < 1e9, "max_population", "must be below 1e9", p.max_population)


def multi_boat(**overrides: Any) -> FisheriesParams:
    """The paper's 10-boat problem."""
    return FisheriesParams(**overrides)


def single_boat(**overrides: Any) -> FisheriesParams:
    """The local problem: the global one scaled to one region (same C = n / f_max)."""
    base = dict(initial_population=1.5e4, max_population=3e4, min_population=20.0, n_boats=1)
    return FisheriesParams(**{**base, **overrides})


@struct.dataclass
class FisheriesState:
    fish: jax.Array  # (n,) int32, regional stocks
    season: jax.Array  # () int32, seasons elapsed


class Fisheries(Environment[FisheriesState, FisheriesParams]):
    """The fisheries environment; actions are local-action indices, shape ``(n,)``."""

    def default_params(self) -> FisheriesParams:
        return multi_boat()

    def reset(self, key: jax.Array, params: FisheriesParams):
        return self.reset_where(key, jnp.bool_(True), params)

    def reset_where(self, key: jax.Array, done: jax.Array, params: FisheriesParams):
        # Where the episode goes on, spread no fish: the samplers settle a zero total at once,
        # so the initial spread costs a fraction of a full one (about 2% of episodes end per
        # step). Where done, this is exactly ``reset``: a lane's sample depends on its key alone.
        total = jnp.floor(jnp.asarray(params.initial_population, jnp.float32)).astype(jnp.int32)
        total = jnp.where(done, total, 0)
        fish = sampling.multinomial_equal(key, total, params.n_boats, params.sampler, sparse=True)
        state = FisheriesState(fish=fish, season=jnp.int32(0))
        return self.observe(state, params), state

    def step(self, key, state: FisheriesState, action, params: FisheriesParams):
        key_catch, key_spread = jax.random.split(key)
        share = jnp.asarray(params.actions, jnp.float32)[action]
        fish = state.fish.astype(jnp.float32)
        catch = sampling.poisson(key_catch, params.efficiency * share * fish, params.sampler)
        catch = jnp.minimum(catch, state.fish)
        reward = params.reward_scale * (catch - params.fishing_cost * share**2)

        remainder = jnp.sum(state.fish - catch)
        collapsed = remainder < params.min_population
        grown = mate(remainder, params)
        fish_next = sampling.multinomial_equal(key_spread, grown, params.n_boats, params.sampler)
        season = state.season + 1
        next_state = FisheriesState(fish=fish_next, season=season)

        terminated = collapsed
        truncated = jnp.logical_and(season >= params.horizon, ~collapsed)
        info = {
            "collapse": collapsed,
            "horizon": truncated,
            "global_reward": jnp.sum(reward),
            "catch": catch,
            "season": season,
        }
        return self.observe(next_state, params), next_state, reward, terminated, truncated, info

    def observe(self, state: FisheriesState, params: FisheriesParams) -> jax.Array:
        region_scale = params.max_population / params.n_boats
        obs = state.fish.astype(jnp.float32) / region_scale
        if params.time_aware:
            frac = state.season.astype(jnp.float32) / params.horizon
            obs = jnp.concatenate([obs, frac[None]])
        return obs

    def observation_space(self, params: FisheriesParams) -> Box:
        return Box(0.0, float("inf"), (params.n_boats + int(params.time_aware),))

    def action_space(self, params: FisheriesParams) -> MultiDiscrete:
        return MultiDiscrete(params.n_boats, len(params.actions))


def mate(remainder: jax.Array, params: FisheriesParams) -> jax.Array:
    """Mating season on the total stock: ``floor(F exp(G (1 - F / f_max)))``, int32."""
    total = jnp.asarray(remainder, jnp.float32)
    grown = total * jnp.exp(params.growth_rate * (1.0 - total / params.max_population))
    return jnp.floor(grown).astype(jnp.int32)
