"""Dynamic programming over a discretised fisheries model: the exact optimality references.

The state is the total stock ``F`` on a grid; regions are taken equal (``f_i = F / n``, the
multinomial spread by its mean: exact for one boat, and checked negligible for ten by scoring the
resulting policies on the real environment). A joint action is a *multiset* of local actions
(how many boats take each share): with equal regions, boats are interchangeable, so
``C(n + 3, 3)`` joint actions (286 for ten boats) stand for all 4^n.

Per joint action and grid state the model is the real stochastic one:

* expected reward (score units, the mean over boats): ``(E[sum_i min(c_i, f_i)] - zeta sum_i
  a_i^2) / f_max`` with the capped Poisson mean computed exactly;
* the total catch is Poisson with mean ``eta F sum_i a_i / n``; its distribution is integrated
  over integer bins (exact masses and conditional means from the Poisson CDF; single integers
  when the standard deviation is small); the survivors ``F - c`` below ``min_population`` end
  the episode; mating ``floor(F' exp(G (1 - F'/f_max)))``; the next value is interpolated
  linearly on the grid. The per-region cap is kept in the reward and ignored in the remainder,
  where it matters only for the greedy share 1.0 (never optimal).

On the integer grid of a tiny instance this is an exact finite MDP (see the tests, which compare
it with brute-force enumeration). Solvers: policy iteration for the best stationary policy of
the discounted objective, backward induction for the best time-aware policy of the undiscounted
``horizon``-season score, and finite-horizon evaluation of any policy.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import stats

from envs_jax.fisheries import FisheriesParams

_BINS = 64  # Poisson bins per (state, share): +-7 standard deviations


def joint_multisets(n_boats: int, n_local: int) -> np.ndarray:
    """Every multiset of ``n_boats`` local actions as counts: (J, n_local), J = C(n+L-1, L-1)."""
    combos = itertools.combinations_with_replacement(range(n_local), n_boats)
    return np.array([np.bincount(c, minlength=n_local) for c in combos], np.int64)


def multiset_actions(counts: np.ndarray) -> np.ndarray:
    """Per-boat action indices of each multiset, boat order by action index: (J, n_boats)."""
    return np.array([np.repeat(np.arange(len(c)), c) for c in counts], np.int32)


def capped_poisson_mean(lam: np.ndarray, cap: np.ndarray) -> np.ndarray:
    """``E[min(X, cap)]`` for X ~ Poisson(lam), integer cap >= 0 (exact)."""
    lam = np.asarray(lam, np.float64)
    cap = np.asarray(cap, np.float64)
    # sum_{k < cap} k P(k) = lam P(X <= cap - 2)
    return lam * stats.poisson.cdf(cap - 2, lam) + cap * stats.poisson.sf(cap - 1, lam)


def mate(remainder: np.ndarray, p: FisheriesParams) -> np.ndarray:
    return remainder * np.exp(float(p.growth_rate) * (1.0 - remainder / float(p.max_population)))


@dataclasses.dataclass(frozen=True)
class AggregateModel:
    """The discretised model. ``reward`` (G, J); ``transition`` (S * G, G) for the S distinct
    share sums; ``share_index`` (J,) maps a joint action to its share sum."""

    params: FisheriesParams
    grid: np.ndarray  # (G,) total stocks, increasing, integer-valued
    joint: np.ndarray  # (J, L) counts of each local action
    reward: np.ndarray  # (G, J)
    transition: sp.csr_matrix  # (S * G, G), sub-stochastic (the rest is collapse)
    share_index: np.ndarray  # (J,)

    @property
    def size(self) -> int:
        return len(self.grid)

    def expected_next(self, value: np.ndarray) -> np.ndarray:
        """``E[V(next) ; survival]`` per (state, joint action): (G, J)."""
        ev = (self.transition @ value).reshape(-1, self.size).T  # (G, S)
        return ev[:, self.share_index]

    def policy_transition(self, policy: np.ndarray) -> sp.csr_matrix:
        rows = self.share_index[policy] * self.size + np.arange(self.size)
        return self.transition[rows]

    def interpolate(self, value: np.ndarray, stock: float) -> float:
        return float(np.interp(stock, self.grid, value))


def build(params: FisheriesParams, grid_size: int = 1000, bins: int = _BINS) -> AggregateModel:
    """Discretise ``params``' model on ``grid_size`` total-stock points (integer grid if finer).

    ``bins``: catch bins per (state, share) over +-7 standard deviations; single integers (exact)
    wherever ``14 sd + 6 <= bins``.
    """
    if grid_size < 2:
        raise ValueError(f"grid_size must be >= 2, got {grid_size}")
    if bins < 8:
        raise ValueError(f"bins must be >= 8, got {bins}")
    n = params.n_boats
    f_max = float(params.max_population)
    lo = math.ceil(float(params.min_population))
    # F exp(G (1 - F / f_max)) peaks at F = f_max / G: no stock after mating exceeds this.
    growth = float(params.growth_rate)
    peak = f_max / growth * math.exp(growth - 1.0)
    hi = math.ceil(max(float(params.initial_population), peak)) + 1
    if grid_size >= hi - lo + 1:
        grid = np.arange(lo, hi + 1, dtype=np.float64)
    else:
        grid = np.round(np.linspace(lo, hi, grid_size))
    grid_n = len(grid)

    shares = np.asarray(params.actions, np.float64)
    joint = joint_multisets(n, len(shares))
    share_sum = joint @ shares
    distinct, share_index = np.unique(np.round(share_sum, 9), return_inverse=True)

    # Expected reward per (state, joint action), in score units (mean over boats).
    region = np.floor(grid / n)
    eff = float(params.efficiency)
    capped = capped_poisson_mean(eff * shares[None, :] * region[:, None], region[:, None])
    catch = capped @ joint.T  # (G, J)
    cost = float(params.fishing_cost) * (joint @ shares**2)
    reward = (catch - cost[None, :]) / f_max

    # Transition: total catch ~ Poisson(mu), integrated over integer bins.
    rows, cols, vals = [], [], []
    for s_idx, s in enumerate(distinct):
        mu = eff * s * grid / n  # (G,)
        sd = np.sqrt(mu)
        width = np.maximum(1.0, np.ceil((14.0 * sd + 6.0) / bins))
        start = np.maximum(0.0, np.floor(mu - 7.0 * sd) - 3.0)
        b = np.arange(bins)
        lo_t = start[:, None] + b[None, :] * width[:, None]
        hi_t = lo_t + width[:, None] - 1.0
        survive_max = np.floor(grid - float(params.min_population))[:, None]
        clipped = hi_t > survive_max
        hi_t = np.minimum(hi_t, survive_max)
        ok = lo_t <= hi_t
        # Bins are contiguous, so the CDF is needed at bins + 1 edges (and the cap) only, not
        # at four points per bin: P(lo <= X <= hi) and, for the bin's mean,
        # P(lo - 1 <= X <= hi - 1) = mass - pmf(hi) + pmf(lo - 1). (scipy's CDF dominated.)
        edges = start[:, None] + np.arange(bins + 1)[None, :] * width[:, None] - 1.0
        cdf, pmf = stats.poisson.cdf(edges, mu[:, None]), stats.poisson.pmf(edges, mu[:, None])
        cap_cdf = stats.poisson.cdf(survive_max, mu[:, None])
        cap_pmf = stats.poisson.pmf(survive_max, mu[:, None])
        cdf_hi = np.where(clipped, cap_cdf, cdf[:, 1:])
        mass = cdf_hi - cdf[:, :-1]
        part = mass - np.where(clipped, cap_pmf, pmf[:, 1:]) + pmf[:, :-1]
        ok &= mass > 1e-300
        mean_t = np.where(ok, mu[:, None] * part / np.where(ok, mass, 1.0), lo_t)
        single = hi_t == lo_t
        mean_t = np.where(single, lo_t, mean_t)
        remainder = grid[:, None] - mean_t
        grown = mate(remainder, params)
        # floor() is exact on single integers; on a wider bin its mean effect is -1/2.
        nxt = np.where(single, np.floor(grown), grown - 0.5)
        nxt = np.clip(nxt, grid[0], grid[-1])
        j = np.clip(np.searchsorted(grid, nxt, side="right") - 1, 0, grid_n - 2)
        frac = (nxt - grid[j]) / (grid[j + 1] - grid[j])
        src = np.broadcast_to(s_idx * grid_n + np.arange(grid_n)[:, None], j.shape)
        w = np.where(ok, mass, 0.0)
        rows += [src[ok], src[ok]]
        cols += [j[ok], j[ok] + 1]
        vals += [(w * (1 - frac))[ok], (w * frac)[ok]]
    transition = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(len(distinct) * grid_n, grid_n),
    )
    return AggregateModel(params, grid, joint, reward, transition, share_index)


@dataclasses.dataclass(frozen=True)
class Solution:
    value: np.ndarray  # (G,) or (T + 1, G)
    q: np.ndarray | None  # (G, J) for stationary solutions
    policy: np.ndarray  # (G,) or (T, G) joint-action indices into the model's (allowed) joint
    allowed: np.ndarray  # (J',) joint-action indices the solver could choose


def _restrict(model: AggregateModel, uniform_only: bool) -> np.ndarray:
    if not uniform_only:
        return np.arange(len(model.joint))
    return np.flatnonzero((model.joint == model.params.n_boats).any(axis=1))


def solve_stationary(
    model: AggregateModel, discount: float | None = None, uniform_only: bool = False
) -> Solution:
    """Best stationary policy of the discounted objective (policy iteration, exact solves).

    ``uniform_only`` restricts to joint actions where every boat takes the same share.
    """
    gamma = float(model.params.discount if discount is None else discount)
    allowed = _restrict(model, uniform_only)
    eye = sp.identity(model.size, format="csc")
    policy = allowed[np.argmax(model.reward[:, allowed], axis=1)]
    for _ in range(200):
        p_pi = model.policy_transition(policy)
        r_pi = model.reward[np.arange(model.size), policy]
        value = spla.spsolve((eye - gamma * p_pi).tocsc(), r_pi)
        q = model.reward + gamma * model.expected_next(value)
        best = allowed[np.argmax(q[:, allowed], axis=1)]
        current = q[np.arange(model.size), policy]
        improve = q[np.arange(model.size), best] > current + 1e-12 * (1 + np.abs(current))
        if not improve.any():
            return Solution(value, q, policy, allowed)
        policy = np.where(improve, best, policy)
    raise RuntimeError("policy iteration did not converge in 200 iterations")


def solve_time_aware(model: AggregateModel, horizon: int | None = None) -> Solution:
    """Best time-aware policy of the undiscounted score over ``horizon`` seasons."""
    horizon = int(model.params.horizon if horizon is None else horizon)
    allowed = _restrict(model, False)
    values = np.zeros((horizon + 1, model.size))
    policy = np.zeros((horizon, model.size), np.int32)
    for t in range(horizon - 1, -1, -1):
        q = model.reward + model.expected_next(values[t + 1])
        policy[t] = np.argmax(q, axis=1)
        values[t] = q[np.arange(model.size), policy[t]]
    return Solution(values, None, policy, allowed)


def evaluate_finite(model: AggregateModel, policy: np.ndarray, horizon: int | None = None):
    """Undiscounted ``horizon``-season value of a stationary (G,) or time-aware (T, G) policy."""
    horizon = int(model.params.horizon if horizon is None else horizon)
    value = np.zeros(model.size)
    for t in range(horizon - 1, -1, -1):
        pol = policy if policy.ndim == 1 else policy[t]
        value = model.reward[np.arange(model.size), pol] + model.policy_transition(pol) @ value
    return value


# --------------------------------------------------------------------------------------------
# The solutions as JAX functions of the environment's observation


def time_table(model: AggregateModel, policy: np.ndarray) -> np.ndarray:
    """A policy as a (T, G) table: a stationary (G,) policy is repeated over the seasons."""
    horizon = int(model.params.horizon)
    return np.broadcast_to(policy, (horizon, model.size)).copy() if policy.ndim == 1 else policy


def policy_fn(model: AggregateModel):
    """``policy(key, obs, table) -> (n,) action indices`` for a (T, G) table of joint actions
    (``time_table``); the total stock is matched to the nearest grid point. Needs the
    environment's ``time_aware`` observation (the season is its last entry)."""
    p = model.params
    n = p.n_boats
    grid = jnp.asarray(model.grid, jnp.float32)
    actions = jnp.asarray(multiset_actions(model.joint))
    scale = float(p.max_population) / n
    horizon = int(p.horizon)

    def policy(key, obs, table):
        total = jnp.sum(obs[:n]) * scale
        idx = jnp.clip(jnp.searchsorted(grid, total), 1, len(model.grid) - 1)
        idx = jnp.where(total - grid[idx - 1] < grid[idx] - total, idx - 1, idx)
        t = jnp.clip(jnp.round(obs[n] * horizon).astype(jnp.int32), 0, horizon - 1)
        return actions[table[t, idx]]

    return policy


def q_table_fn(model: AggregateModel, q: np.ndarray):
    """The single-boat optimal Q as a pure function ``obs (..., 1) -> (..., 4)`` (linear
    interpolation on the grid): a model-based Q_lo."""
    p = model.params
    if p.n_boats != 1:
        raise ValueError("q_table_fn is for the single-boat local problem (n_boats = 1)")
    grid = jnp.asarray(model.grid, jnp.float32)
    table = jnp.asarray(q, jnp.float32)  # (G, 4): joint multisets of one boat = local actions
    scale = float(p.max_population)

    @jax.jit
    def q_lo(obs):
        stock = obs[..., 0] * scale
        return jax.vmap(lambda col: jnp.interp(stock, grid, col), out_axes=-1)(table.T)

    return q_lo
