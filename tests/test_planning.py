"""The DP oracle: brute force on tiny instances, and the spec's reference values."""

import itertools
import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from dcjax import planning
from envs_jax.fisheries import multi_boat, single_boat

TINY = dict(initial_population=30.0, max_population=60.0, min_population=3.0, fishing_cost=2.0)


def brute_force_values(p, joint_vectors, gamma, iters=3000):
    """Value iteration over every integer total stock, every joint action *vector*, exact
    Poisson pmf of the total catch (equal regions), written independently of planning.py."""
    n, f_max = p.n_boats, p.max_population
    lo = math.ceil(p.min_population)
    grown = lambda r: math.floor(r * math.exp(p.growth_rate * (1 - r / f_max)))
    hi = max(int(p.initial_population), max(grown(r) for r in range(0, 10 * int(f_max)))) + 1
    states = np.arange(lo, hi + 1)
    shares = np.asarray(p.actions)
    rewards, trans = [], []
    for vec in joint_vectors:
        a = shares[list(vec)]
        r_row, t_row = [], []
        for f in states:
            region = math.floor(f / n)
            ks = np.arange(0, 4 * region + 40)
            capped = sum(
                np.sum(np.minimum(ks, region) * stats.poisson.pmf(ks, p.efficiency * ai * region))
                for ai in a
            )
            r_row.append((capped - p.fishing_cost * np.sum(a**2)) / f_max)
            mu = p.efficiency * a.sum() * f / n
            catches = np.arange(0, int(f - p.min_population) + 1)
            row = np.zeros(len(states))
            np.add.at(row, [grown(f - c) - lo for c in catches], stats.poisson.pmf(catches, mu))
            t_row.append(row)
        rewards.append(r_row)
        trans.append(t_row)
    R, T = np.array(rewards), np.array(trans)  # (A, S), (A, S, S)
    V = np.zeros(len(states))
    for _ in range(iters):
        V = np.max(R + gamma * T @ V, axis=0)
    return states, V


@pytest.mark.parametrize("n_boats", [1, 2])
def test_dp_matches_brute_force_on_a_tiny_instance(n_boats):
    p = single_boat(**TINY) if n_boats == 1 else multi_boat(n_boats=2, **TINY)
    vectors = list(itertools.product(range(4), repeat=n_boats))
    states, v_brute = brute_force_values(p, vectors, 0.9)
    model = planning.build(p, grid_size=10_000, bins=256)  # integer grid, integer catches
    # every integer stock (planning's grid may reach one stock higher: unreachable, harmless)
    np.testing.assert_array_equal(model.grid[: len(states)], states)
    assert np.all(np.diff(model.grid) == 1)
    sol = planning.solve_stationary(model, discount=0.9)
    np.testing.assert_allclose(sol.value[: len(states)], v_brute, rtol=1e-6, atol=1e-8)
    if n_boats == 2:
        assert len(model.joint) == 10  # multisets: C(5, 3), not 16 vectors


def test_time_aware_dominates_stationary_and_finite_evaluation_agrees():
    p = single_boat(**TINY, horizon=20)
    model = planning.build(p, grid_size=10_000, bins=256)
    stationary = planning.solve_stationary(model)
    timed = planning.solve_time_aware(model)
    v_stat = planning.evaluate_finite(model, stationary.policy)
    v_timed = planning.evaluate_finite(model, timed.policy)
    np.testing.assert_allclose(v_timed, timed.value[0], rtol=1e-10)
    assert np.all(v_timed >= v_stat - 1e-12)


def test_capped_poisson_mean_exact():
    lam, cap = 7.3, 6
    direct = sum(min(k, cap) * stats.poisson.pmf(k, lam) for k in range(200))
    assert abs(float(planning.capped_poisson_mean(lam, cap)) - direct) < 1e-12


@pytest.mark.slow
def test_reference_values_of_the_spec():
    """spec/fisheries.md: about 13.94 (free joint), 13.88 (uniform), 14.36 (time-aware)."""
    p = multi_boat()
    model = planning.build(p, grid_size=500)
    start = p.initial_population
    stat = planning.solve_stationary(model)
    uni = planning.solve_stationary(model, uniform_only=True)
    timed = planning.solve_time_aware(model)
    value = lambda pol: model.interpolate(planning.evaluate_finite(model, pol), start)
    assert abs(value(stat.policy) - 13.94) < 0.1
    assert abs(value(uni.policy) - 13.88) < 0.1
    assert abs(model.interpolate(timed.value[0], start) - 14.36) < 0.1


def test_single_boat_q_table_function():
    p = single_boat()
    model = planning.build(p, grid_size=400)
    sol = planning.solve_stationary(model)
    q_lo = planning.q_table_fn(model, sol.q)
    obs = jnp.array([[0.5], [1.0]])
    q = np.asarray(q_lo(obs))
    assert q.shape == (2, 4)
    i = int(np.argmin(np.abs(model.grid - 1.5e4)))
    np.testing.assert_allclose(
        np.asarray(q_lo(jnp.array([model.grid[i] / 3e4]))), sol.q[i], rtol=1e-4
    )
    with pytest.raises(ValueError, match="single-boat"):
        planning.q_table_fn(planning.build(multi_boat(), 50), np.zeros((50, 286)))
