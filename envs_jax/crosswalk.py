"""The occluded crosswalk (the paper's main case study), exactly as shared/spec/crosswalk.md.

An ego car drives along a two-lane road (towards +x) through a crosswalk at x = 25 that an
obstacle on its right partly hides. Up to ``max_peds`` pedestrians walk across (towards +y). The
car chooses one of four longitudinal accelerations every decision period; the episode ends in a
collision (reward -1), a success when the car centre passes x = 37 (reward +1), or a time-out
after ``max_steps`` decision steps (reward 0; a truncation unless ``timeout_terminal``).

Two environments (``ENVS``): ``paper``, the default, has pedestrians appearing over time and a
40-step (20 s) time-out, as the paper and the authors' 2018 simulator; ``released_2019`` has the
initial pedestrians only and a 100-step time-out, as the authors' 2019 experiment scripts.

One decision step holds the action for ``decision_period / sim_dt`` simulation steps; every
simulation step moves the car, moves the pedestrians, redraws their speeds, removes the ones
that reached y = 10, and checks the outcomes.

Observation, shape ``(2 + 2 max_peds,)``, normalised::

    [x / 37, v / 8, y_1 / 5, v_1 / 2, ..., y_n / 5, v_n / 2]

where a visible pedestrian is seen with Gaussian sensor noise and a hidden or absent one as the
constant ``(y, v) = (-11, 0)``, i.e. ``(-2.2, 0)`` normalised. Visibility: the segment from the
car's front to the pedestrian centre misses the obstacle rectangle.

Presets: ``train(env)`` and ``evaluation(env)`` are the two configurations of the spec's table
for either environment (any field can be overridden, e.g. ``train(max_peds=1)`` is the
single-pedestrian local problem, also available as ``single_pedestrian("train")``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax import random_draws
from envs_jax.core import Box, Discrete, Environment, check, is_concrete

ACCELERATIONS = (-4.0, -2.0, 0.0, 2.0)  # m/s^2, action indices 0..3
ABSENT_Y = -11.0  # the constant observed for a hidden or absent pedestrian: (y, v) = (-11, 0)
ABSENT_V = 0.0


@struct.dataclass
class CrosswalkParams:
    """All the facts of the model. Configuration values are pytree leaves (vmappable); shapes,
    the sub-step count and the scene geometry are static.

    Lengths in metres, times in seconds, speeds in m/s.
    """

    # The configuration table of the spec (defaults: training).
    ped_speed_noise: float = 1.0  # a pedestrian's next speed is 1 + u, u in {-noise, 0, +noise}
    pos_noise: float = 0.5  # std of the observed pedestrian y
    vel_noise: float = 0.5  # std of the observed pedestrian speed
    no_ped_prob: float = 0.3  # probability that an episode starts with no pedestrian at all
    p_birth: float = 0.3  # initial occupancy of a slot, and the appearance probability per step
    max_steps: int = 40  # decision steps before the time-out (20 s; 100 in released_2019)
    discount: float = 0.99
    max_peds: int = struct.field(pytree_node=False, default=10)
    decision_period: float = struct.field(pytree_node=False, default=0.5)
    sim_dt: float = struct.field(pytree_node=False, default=0.5)
    # The paper's model (2018 simulator): initial pedestrians fill slots 0..m-1, and at every
    # decision step one may appear above the highest occupied slot. False: released_2019's
    # independent initial slots and no appearances.
    appearances: bool = struct.field(pytree_node=False, default=True)
    # The time-out as a termination (the paper's MDP text) instead of a truncation (the
    # authors' learner); the metrics count it as a time-out either way.
    timeout_terminal: bool = struct.field(pytree_node=False, default=False)
    accelerations: tuple[float, ...] = struct.field(pytree_node=False, default=ACCELERATIONS)

    # Ego car: point mass, 4.0 x 1.8 box centred on the lane centre line y = 0.
    ego_start_x: float = struct.field(pytree_node=False, default=5.0)
    ego_start_v: tuple[float, float] = struct.field(pytree_node=False, default=(6.0, 8.0))
    ego_max_v: float = struct.field(pytree_node=False, default=8.0)
    ego_length: float = struct.field(pytree_node=False, default=4.0)
    ego_width: float = struct.field(pytree_node=False, default=1.8)
    goal_x: float = struct.field(pytree_node=False, default=37.0)  # 25 + 2 * crosswalk width
    # Pedestrians: 1 x 1 boxes; x uniform on ped_x, initial y an integer in ped_y, initial
    # speed uniform on (0, ped_start_v_max); then desired speed 1 plus noise; leave at exit_y.
    ped_size: float = struct.field(pytree_node=False, default=1.0)
    ped_x: tuple[float, float] = struct.field(pytree_node=False, default=(23.0, 27.5))
    ped_y: tuple[int, int] = struct.field(pytree_node=False, default=(-5, 5))
    ped_start_v_max: float = struct.field(pytree_node=False, default=2.0)
    ped_desired_v: float = struct.field(pytree_node=False, default=1.0)
    ped_exit_y: float = struct.field(pytree_node=False, default=10.0)
    # Scene, for occlusion and drawing: obstacle (x_min, x_max, y_min, y_max), crosswalk
    # (centre x, width, y_min, y_max), road (length, lane width; lanes above y = -1.5).
    obstacle: tuple[float, float, float, float] = struct.field(
        pytree_node=False, default=(15.0, 21.5, -4.5, -1.5)
    )
    crosswalk: tuple[float, float, float, float] = struct.field(
        pytree_node=False, default=(25.0, 6.0, -10.0, 10.0)
    )
    road: tuple[float, float] = struct.field(pytree_node=False, default=(50.0, 3.0))
    # Observation normalisers: x / 37, v / 8, y_p / 5, v_p / 2.
    obs_scale: tuple[float, float, float, float] = struct.field(
        pytree_node=False, default=(37.0, 8.0, 5.0, 2.0)
    )

    def __post_init__(self):
        if all(is_concrete(getattr(self, name)) for name in _LEAVES):
            validate(self)

    @property
    def substeps(self) -> int:
        """Simulation steps per decision step (the action is held for all of them)."""
        return int(round(self.decision_period / self.sim_dt))

    @property
    def obs_size(self) -> int:
        return 2 + 2 * self.max_peds


_LEAVES = (
    "ped_speed_noise",
    "pos_noise",
    "vel_noise",
    "no_ped_prob",
    "p_birth",
    "max_steps",
    "discount",
)


def validate(p: CrosswalkParams) -> None:
    """Raise a ValueError naming the first invalid field."""
    check(
        isinstance(p.max_peds, int) and p.max_peds >= 1, "max_peds", "needs an int >= 1", p.max_peds
    )
    check(p.decision_period > 0, "decision_period", "must be positive", p.decision_period)
    check(p.sim_dt > 0, "sim_dt", "must be positive", p.sim_dt)
    ratio = p.decision_period / p.sim_dt
    check(
        abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1,
        "sim_dt",
        f"must divide decision_period={p.decision_period} a whole number of times",
        p.sim_dt,
    )
    for name in ("ped_speed_noise", "pos_noise", "vel_noise"):
        check(float(getattr(p, name)) >= 0, name, "must be non-negative", getattr(p, name))
    for name in ("appearances", "timeout_terminal"):
        check(isinstance(getattr(p, name), bool), name, "must be a bool", getattr(p, name))
    for name in ("no_ped_prob", "p_birth"):
        check(0 <= float(getattr(p, name)) <= 1, name, "must lie in [0, 1]", getattr(p, name))
    check(
        float(p.max_steps) >= 1 and float(p.max_steps) == int(p.max_steps),
        "max_steps",
        "must be an integer >= 1",
        p.max_steps,
    )
    check(0 < float(p.discount) <= 1, "discount", "must lie in (0, 1]", p.discount)
    check(len(p.accelerations) >= 1, "accelerations", "needs at least one action", p.accelerations)
    check(p.ego_max_v > 0, "ego_max_v", "must be positive", p.ego_max_v)
    lo, hi = p.ego_start_v
    check(
        0 <= lo <= hi <= p.ego_max_v,
        "ego_start_v",
        f"needs 0 <= low <= high <= ego_max_v={p.ego_max_v}",
        p.ego_start_v,
    )
    check(
        p.goal_x > p.ego_start_x, "goal_x", f"must lie beyond ego_start_x={p.ego_start_x}", p.goal_x
    )
    for name in ("ego_length", "ego_width", "ped_size", "ped_start_v_max"):
        check(getattr(p, name) > 0, name, "must be positive", getattr(p, name))
    check(p.ped_x[0] <= p.ped_x[1], "ped_x", "needs low <= high", p.ped_x)
    check(
        all(isinstance(b, int) for b in p.ped_y) and p.ped_y[0] <= p.ped_y[1],
        "ped_y",
        "needs two ints, low <= high",
        p.ped_y,
    )
    check(p.ped_exit_y > p.ped_y[1], "ped_exit_y", f"must lie above ped_y={p.ped_y}", p.ped_exit_y)
    x0, x1, y0, y1 = p.obstacle
    check(x0 < x1 and y0 < y1, "obstacle", "needs x_min < x_max and y_min < y_max", p.obstacle)
    check(all(s > 0 for s in p.obs_scale), "obs_scale", "must be positive", p.obs_scale)


# The two environments of shared/spec/crosswalk.md ("Two environments").
ENVS: dict[str, dict[str, Any]] = {
    "paper": dict(appearances=True, max_steps=40),
    "released_2019": dict(appearances=False, max_steps=100),
}
DEFAULT_ENV = "paper"
ENV_HELP = (
    "the crosswalk: 'paper' (default; pedestrians appear over time, 20 s time-out) or "
    "'released_2019' (initial pedestrians only, 50 s time-out, as the 2019 scripts)"
)


def env_facts(env: str) -> dict[str, Any]:
    """The fields that make ``env`` ("paper" or "released_2019")."""
    if env not in ENVS:
        raise ValueError(f"invalid env={env!r}: one of {sorted(ENVS)}")
    return ENVS[env]


def train(env: str = DEFAULT_ENV, **overrides: Any) -> CrosswalkParams:
    """The training configuration (simulation step 0.5 s, speed noise 1.0, no_ped_prob 0.3)."""
    return CrosswalkParams(**{**env_facts(env), **overrides})


def evaluation(env: str = DEFAULT_ENV, **overrides: Any) -> CrosswalkParams:
    """The evaluation configuration (step 0.1 s, action held 5 steps, noise 0.5, no_ped 0.1)."""
    base = dict(sim_dt=0.1, ped_speed_noise=0.5, no_ped_prob=0.1)
    return CrosswalkParams(**{**env_facts(env), **base, **overrides})


def single_pedestrian(
    config: str = "train", env: str = DEFAULT_ENV, **overrides: Any
) -> CrosswalkParams:
    """The local problem of the decomposition: one pedestrian slot."""
    presets = {"train": train, "eval": evaluation}
    if config not in presets:
        raise ValueError(f"invalid config={config!r}: one of {sorted(presets)}")
    return presets[config](env, **{"max_peds": 1, **overrides})


@struct.dataclass
class CrosswalkState:
    ego_x: jax.Array  # () float32, car centre
    ego_v: jax.Array  # () float32
    ped_x: jax.Array  # (n,) float32, fixed for the walk
    ped_y: jax.Array  # (n,) float32
    ped_v: jax.Array  # (n,) float32
    present: jax.Array  # (n,) bool: the slot holds a pedestrian
    t: jax.Array  # () int32, decision steps elapsed
    no_ped: jax.Array  # () bool: a no-pedestrian episode (nobody appears in it)


# --------------------------------------------------------------------------------------------
# Geometry: pure functions of positions, vectorised over pedestrians


def ego_front(ego_x: jax.Array, params: CrosswalkParams) -> jax.Array:
    """The sensor position (x + length / 2, 0)."""
    return ego_x + 0.5 * params.ego_length


def occluded(front_x, front_y, ped_x, ped_y, obstacle) -> jax.Array:
    """Whether the segment front -> pedestrian centre meets the (closed) obstacle rectangle.

    Liang-Barsky clipping of the segment ``p(t) = front + t (ped - front)``, ``t in [0, 1]``,
    against both slabs of the rectangle; broadcasts over its arguments.
    """
    x_min, x_max, y_min, y_max = obstacle
    t_enter = jnp.zeros(jnp.broadcast_shapes(jnp.shape(front_x), jnp.shape(ped_x)), jnp.float32)
    t_exit = jnp.ones_like(t_enter)
    for origin, end, lo, hi in ((front_x, ped_x, x_min, x_max), (front_y, ped_y, y_min, y_max)):
        d = end - origin
        parallel = d == 0
        safe = jnp.where(parallel, 1.0, d)
        ta, tb = (lo - origin) / safe, (hi - origin) / safe
        inside = (origin >= lo) & (origin <= hi)
        # A segment parallel to a slab is inside it for all t, or for none.
        t_lo = jnp.where(parallel, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(ta, tb))
        t_hi = jnp.where(parallel, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(ta, tb))
        t_enter = jnp.maximum(t_enter, t_lo)
        t_exit = jnp.minimum(t_exit, t_hi)
    return t_enter <= t_exit


def visible(state: CrosswalkState, params: CrosswalkParams) -> jax.Array:
    """(n,) bool: present and not hidden by the obstacle from the car's front."""
    hidden = occluded(
        ego_front(state.ego_x, params), 0.0, state.ped_x, state.ped_y, params.obstacle
    )
    return state.present & ~hidden


def collides(ego_x, ped_x, ped_y, present, params: CrosswalkParams) -> jax.Array:
    """Whether the car box (centred at (ego_x, 0)) overlaps any present pedestrian box."""
    reach_x = 0.5 * (params.ego_length + params.ped_size)  # 2.5
    reach_y = 0.5 * (params.ego_width + params.ped_size)  # 1.4
    overlap = (jnp.abs(ego_x - ped_x) < reach_x) & (jnp.abs(ped_y) < reach_y)
    return jnp.any(present & overlap, axis=-1)


# --------------------------------------------------------------------------------------------
# The environment


class Crosswalk(Environment[CrosswalkState, CrosswalkParams]):
    """The occluded crosswalk; actions are acceleration indices (``Discrete(4)``)."""

    def default_params(self) -> CrosswalkParams:
        return train()

    def reset(self, key: jax.Array, params: CrosswalkParams):
        n = params.max_peds
        u = random_draws.uniform(key, (2 + 6 * n,))
        u_ego, u_none = u[0], u[1]
        u_birth, u_x, u_y, u_v = u[2:].reshape(6, n)[:4]
        u_obs = u[2 + 4 * n :]
        v_lo, v_hi = params.ego_start_v
        x_lo, x_hi = params.ped_x
        y_lo, y_hi = params.ped_y
        no_ped = u_none < params.no_ped_prob
        born = (u_birth < params.p_birth) & ~no_ped
        if params.appearances:
            # m ~ Binomial(n, p_birth) initial pedestrians, in slots 0..m-1.
            born = jnp.arange(n) < jnp.sum(born)
        state = CrosswalkState(
            ego_x=jnp.float32(params.ego_start_x),
            ego_v=v_lo + (v_hi - v_lo) * u_ego,
            ped_x=x_lo + (x_hi - x_lo) * u_x,
            ped_y=y_lo + jnp.floor((y_hi - y_lo + 1) * u_y),  # integers y_lo..y_hi
            ped_v=params.ped_start_v_max * u_v,
            present=born,
            t=jnp.int32(0),
            no_ped=no_ped,
        )
        return self.observe(u_obs, state, params), state

    def step(self, key, state: CrosswalkState, action, params: CrosswalkParams):
        n, substeps = params.max_peds, params.substeps
        u = random_draws.uniform(key, ((substeps + 2) * n + 3 * params.appearances,))
        u_speed = u[: substeps * n].reshape(substeps, n)
        u_obs = u[substeps * n : (substeps + 2) * n]
        accel = jnp.asarray(params.accelerations, jnp.float32)[action]

        ped_x, ped_y, ped_v, present = state.ped_x, state.ped_y, state.ped_v, state.present
        if params.appearances:
            u_new = u[(substeps + 2) * n :]
            ped_x, ped_y, ped_v, present = appear(
                u_new, ped_x, ped_y, ped_v, present, state.no_ped, params
            )
        ego_x, ego_v = state.ego_x, state.ego_v
        crash = success = jnp.bool_(False)
        for s in range(substeps):  # static and short (1 or 5): unrolled
            x1, v1 = ego_motion(ego_x, ego_v, accel, params.sim_dt, params.ego_max_v)
            y1, pv1, present1 = pedestrian_motion(ped_y, ped_v, present, u_speed[s], params)
            crash1 = collides(x1, ped_x, y1, present1, params)
            success1 = ~crash1 & (x1 >= params.goal_x)
            # After an outcome the rest of the decision step does not happen.
            live = ~(crash | success)
            keep = lambda new, old, live=live: jnp.where(live, new, old)
            ego_x, ego_v = keep(x1, ego_x), keep(v1, ego_v)
            ped_y, ped_v, present = keep(y1, ped_y), keep(pv1, ped_v), keep(present1, present)
            crash = crash | (live & crash1)
            success = success | (live & success1)

        t = state.t + 1
        next_state = CrosswalkState(
            ego_x=ego_x,
            ego_v=ego_v,
            ped_x=ped_x,
            ped_y=ped_y,
            ped_v=ped_v,
            present=present,
            t=t,
            no_ped=state.no_ped,
        )
        timeout = (t >= params.max_steps) & ~(crash | success)
        terminated = crash | success | (timeout & params.timeout_terminal)
        truncated = timeout & (not params.timeout_terminal)
        reward = success.astype(jnp.float32) - crash.astype(jnp.float32)
        info = {
            "crash": crash,
            "success": success,
            "timeout": timeout,
            "elapsed": t.astype(jnp.float32) * params.decision_period,
        }
        obs = self.observe(u_obs, next_state, params)
        return obs, next_state, reward, terminated, truncated, info

    def observe(self, u_obs: jax.Array, state: CrosswalkState, params: CrosswalkParams):
        """The normalised observation from the state and 2n uniforms for the sensor noise."""
        n = params.max_peds
        z_y, z_v = random_draws.box_muller(u_obs[:n], u_obs[n:])
        seen = visible(state, params)
        y = jnp.where(seen, state.ped_y + params.pos_noise * z_y, ABSENT_Y)
        v = jnp.where(seen, state.ped_v + params.vel_noise * z_v, ABSENT_V)
        return normalise(state.ego_x, state.ego_v, y, v, params)

    def observation_space(self, params: CrosswalkParams) -> Box:
        return Box(-float("inf"), float("inf"), (params.obs_size,))

    def action_space(self, params: CrosswalkParams) -> Discrete:
        return Discrete(len(params.accelerations))


def appear(u, ped_x, ped_y, ped_v, present, no_ped, params: CrosswalkParams):
    """The paper's appearances, once per decision step before the pedestrians move.

    ``u``: 3 uniforms (whether, x, speed). With probability ``p_birth`` a pedestrian enters the
    slot just above the highest occupied one, at the start of the crosswalk: a vacated slot
    below it stays empty, and nobody enters while the top slot is occupied or in a
    no-pedestrian episode (the 2018 simulator gives a newcomer the highest id plus one).
    """
    n = params.max_peds
    slots = jnp.arange(n)
    highest = jnp.max(jnp.where(present, slots, -1))
    enter = ~no_ped & (highest < n - 1) & (u[0] < params.p_birth)
    return place_newcomer(enter & (slots == highest + 1), u, ped_x, ped_y, ped_v, present, params)


def place_newcomer(new, u, ped_x, ped_y, ped_v, present, params: CrosswalkParams):
    """A newcomer in the slots where ``new`` (n,) is true, at the start of the crosswalk: x
    uniform on ``ped_x`` from ``u[1]``, speed uniform on (0, ped_start_v_max) from ``u[2]``."""
    x_lo, x_hi = params.ped_x
    ped_x = jnp.where(new, x_lo + (x_hi - x_lo) * u[1], ped_x)
    ped_y = jnp.where(new, jnp.float32(params.ped_y[0]), ped_y)
    ped_v = jnp.where(new, params.ped_start_v_max * u[2], ped_v)
    return ped_x, ped_y, ped_v, present | new


def ego_motion(x, v, accel, dt, max_v):
    """Point mass over one simulation step; the car never reverses."""
    x1 = jnp.maximum(x, x + v * dt + 0.5 * accel * dt * dt)
    v1 = jnp.clip(v + accel * dt, 0.0, max_v)
    return x1, v1


def pedestrian_motion(y, v, present, u, params: CrosswalkParams):
    """Move with the current speed (stopping at the exit), then draw the next speed.

    ``u``: (n,) uniforms choosing the speed noise in {-noise, 0, +noise}. A pedestrian that
    reaches ``ped_exit_y`` leaves its slot.
    """
    y1 = jnp.minimum(y + v * params.sim_dt, params.ped_exit_y)
    noise_index = jnp.floor(3.0 * u) - 1.0  # -1, 0, +1 equally likely
    v1 = params.ped_desired_v + params.ped_speed_noise * noise_index
    return y1, v1, present & (y1 < params.ped_exit_y)


def normalise(ego_x, ego_v, ped_y, ped_v, params: CrosswalkParams) -> jax.Array:
    """``[x / 37, v / 8, y_1 / 5, v_1 / 2, ...]``: shape (2 + 2n,)."""
    sx, sv, sy, svp = params.obs_scale
    n = ped_y.shape[-1]
    ego = jnp.stack([ego_x / sx, ego_v / sv], axis=-1)
    grouped = jnp.concatenate([ego, ped_y / sy, ped_v / svp], axis=-1).astype(jnp.float32)
    # The interleaving as a product with a 0/1 permutation matrix (exact: one nonzero per
    # column; the values are finite). XLA fuses a gather-like interleave into its consumers,
    # which then recompute the sensor noise and the occlusion test for every element they
    # read: four times over for the k-Markov history at a reset. A dot's output is
    # materialised once (docs/performance.md).
    return jnp.matmul(grouped, _interleave(n), precision=jax.lax.Precision.HIGHEST)


def _interleave(n: int) -> np.ndarray:
    """(2 + 2n, 2 + 2n): ``[x, v, y_1..y_n, v_1..v_n] @ P = [x, v, y_1, v_1, ...]``."""
    order = [0, 1] + [j for i in range(n) for j in (2 + i, 2 + n + i)]
    p = np.zeros((2 + 2 * n, 2 + 2 * n), np.float32)
    p[order, np.arange(2 + 2 * n)] = 1.0
    return p


def decompose(history: jax.Array) -> jax.Array:
    """Per-pedestrian sub-observations of a k-Markov history.

    ``history``: (..., k, 2 + 2n) stacked observations, oldest first. Returns (..., n, 4k):
    row i is ``(x, v, y_i, v_i)`` for each of the k observations, in the same order as the
    flattened history of the single-pedestrian problem would be.
    """
    *batch, k, d = history.shape
    n = (d - 2) // 2
    if d != 2 + 2 * n or n < 1:
        raise ValueError(f"observation size {d} is not 2 + 2n for any n >= 1")
    ego = jnp.broadcast_to(history[..., None, :, :2], (*batch, n, k, 2))
    peds = jnp.swapaxes(history[..., 2:].reshape(*batch, k, n, 2), -3, -2)  # (..., n, k, 2)
    return jnp.concatenate([ego, peds], axis=-1).reshape(*batch, n, 4 * k)


def ego_columns(k: int) -> tuple[int, ...]:
    """The columns of :func:`decompose`'s rows that hold the ego's ``(x, v)``: the same in every
    row. ``k``: the number of stacked observations."""
    return tuple(4 * j + c for j in range(k) for c in (0, 1))


def unseen_slots(history: jax.Array, params: CrosswalkParams | None = None) -> jax.Array:
    """(..., n) bool: the slots that read "absent" in every one of the k stacked observations
    (absent or hidden all along: the agent cannot tell which). ``history``: (..., k, 2 + 2n)."""
    scale = (params or CrosswalkParams()).obs_scale[2]
    y = history[..., 2::2]  # (..., k, n) normalised pedestrian y
    return jnp.all(y == jnp.float32(ABSENT_Y / scale), axis=-2)
