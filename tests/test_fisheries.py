"""The fisheries environment: invariants, hand-computed cases, references, bad parameters."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dcjax.evaluate import fixed_or_random_policy, make_evaluator, switch_policy
from envs_jax.fisheries import Fisheries, FisheriesParams, mate, multi_boat, single_boat
from envs_jax.wrappers import EpisodeStatistics

ENV = Fisheries()
# Jitted once: eager execution of the samplers op by op is slow.
STEP = jax.jit(ENV.step)
RESET = jax.jit(ENV.reset)
STEP_AUTORESET = jax.jit(ENV.step_autoreset)


def numpy_episode(rng, p: FisheriesParams, choose):
    """An independent one-environment reference of shared/spec/fisheries.md in NumPy."""
    n, f_max = p.n_boats, p.max_population
    fish = rng.multinomial(int(p.initial_population), [1 / n] * n)
    score = 0.0
    for _ in range(p.horizon):
        a = np.asarray(p.actions)[choose(rng)]
        catch = np.minimum(rng.poisson(p.efficiency * a * fish), fish)
        score += np.sum(catch - p.fishing_cost * a**2) / f_max
        remainder = int(np.sum(fish - catch))
        if remainder < p.min_population:
            break
        grown = math.floor(remainder * math.exp(p.growth_rate * (1 - remainder / f_max)))
        fish = rng.multinomial(grown, [1 / n] * n)
    return score


@pytest.fixture(scope="module")
def runner():
    p = multi_boat()
    return make_evaluator(ENV, p, fixed_or_random_policy(ENV.action_space(p)), 400, 100)


@pytest.mark.slow
@pytest.mark.parametrize("theta,name", [(-1, "random"), (2, "fixed_0.3"), (1, "fixed_0.5")])
def test_scores_agree_with_numpy_reference(runner, theta, name):
    p = multi_boat()
    res = runner(jax.random.key(11), theta)
    rng = np.random.default_rng(3)
    if theta < 0:
        choose = lambda r: r.integers(0, 4, size=10)
    else:
        choose = lambda r: np.full(10, theta)
    ref = np.array([numpy_episode(rng, p, choose) for _ in range(400)])
    se = np.sqrt(res.scores.var() / 400 + ref.var() / 400)
    assert abs(res.mean - ref.mean()) < 4 * se + 1e-3, (name, res.mean, ref.mean())


def test_paper_fixed_action_scores(runner):
    # spec/fisheries.md: the independent check of the model gives these (100 episodes).
    expected = {-1: 0.87, 0: 0.44, 1: 0.88, 2: 12.47, 3: 8.47}
    tolerance = {-1: 0.1, 0: 0.03, 1: 0.03, 2: 0.02, 3: 0.02}
    for theta, value in expected.items():
        assert abs(runner(jax.random.key(5), theta).mean - value) < tolerance[theta]


@pytest.mark.slow
def test_normal_sampler_changes_reference_scores_by_less_than_001(runner):
    approx = multi_boat(sampler="normal")
    # The exact sampler's evaluator is the module's (400 episodes): one compilation fewer.
    runs = [
        runner,
        make_evaluator(ENV, approx, fixed_or_random_policy(ENV.action_space(approx)), 400, 100),
    ]
    for theta in (2, 3):  # the two policies whose scores are resolved to 1e-3
        scores = [run(jax.random.key(8), theta).mean for run in runs]
        assert abs(scores[0] - scores[1]) < 0.01


@pytest.mark.slow
def test_invariants_and_reward_formula():
    p = multi_boat()
    keys = jax.random.split(jax.random.key(0), 256)
    obs, state = jax.jit(jax.vmap(ENV.reset, in_axes=(0, None)))(keys, p)
    assert np.all(np.asarray(state.fish).sum(1) == 150000)
    np.testing.assert_allclose(np.asarray(obs), np.asarray(state.fish) / 3e4, rtol=1e-6)
    step = jax.jit(jax.vmap(ENV.step, in_axes=(0, 0, 0, None)))
    for t in range(30):
        actions = jax.random.randint(jax.random.key(100 + t), (256, 10), 0, 4)
        fish_before = np.asarray(state.fish)
        obs, state, reward, term, trunc, info = step(
            jax.random.split(keys[t], 256), state, actions, p
        )
        catch = np.asarray(info["catch"])
        assert np.all(catch >= 0) and np.all(catch <= fish_before)
        assert np.all(np.asarray(state.fish) >= 0)
        share = np.asarray(p.actions)[np.asarray(actions)]
        np.testing.assert_allclose(
            np.asarray(reward), (10 / 3e5) * (catch - 1e3 * share**2), rtol=1e-5, atol=1e-6
        )
        np.testing.assert_allclose(
            np.asarray(info["global_reward"]), np.asarray(reward).sum(1), rtol=1e-5, atol=1e-6
        )
        remainder = (fish_before - catch).sum(1)
        np.testing.assert_array_equal(np.asarray(term), remainder < 200)
        alive = ~np.asarray(term)
        expected_total = np.floor(remainder * np.exp(0.5 * (1 - remainder / 3e5))).astype(int)
        # float32 growth: allow one fish of rounding on totals of 1e5
        assert np.all(np.abs(np.asarray(state.fish).sum(1) - expected_total)[alive] <= 1)


def test_mating_hand_computed():
    p = multi_boat()
    # F = 1e5: 1e5 * exp(0.5 * (1 - 1/3)) = 1e5 * exp(1/3) = 139561.24...
    assert int(mate(jnp.int32(100000), p)) == 139561
    assert int(mate(jnp.int32(300000), p)) == 300000


@pytest.mark.slow
def test_collapse_terminates_and_horizon_truncates():
    p = multi_boat()
    obs, state = RESET(jax.random.key(0), p)
    greedy = jnp.zeros(10, jnp.int32)
    terminated = False
    for t in range(10):
        obs, state, r, term, trunc, info = STEP(jax.random.key(t), state, greedy, p)
        if bool(term):
            terminated = True
            assert bool(info["collapse"]) and not bool(trunc)
            break
    assert terminated
    short = multi_boat(horizon=3)
    obs, state = RESET(jax.random.key(0), short)
    cons = jnp.full(10, 3, jnp.int32)
    flags = []
    for t in range(3):
        obs, state, r, term, trunc, info = STEP(jax.random.key(t), state, cons, short)
        flags.append((bool(term), bool(trunc)))
    assert flags == [(False, False), (False, False), (False, True)]


def test_time_aware_observation_and_single_boat():
    p = single_boat(time_aware=True)
    obs, state = RESET(jax.random.key(0), p)
    assert obs.shape == (2,) and float(obs[1]) == 0.0
    np.testing.assert_allclose(float(obs[0]), 1.5e4 / 3e4)
    obs, state, r, *_ = STEP(jax.random.key(1), state, jnp.array([2]), p)
    np.testing.assert_allclose(float(obs[1]), 0.01)
    assert r.shape == (1,)


@pytest.mark.slow
def test_determinism_and_vmap_equals_loop():
    p = multi_boat()
    keys = jax.random.split(jax.random.key(3), 6)
    actions = jax.random.randint(jax.random.key(4), (6, 10), 0, 4)

    @jax.jit
    def run(key, action):
        obs, state = ENV.reset(key, p)
        obs, state, r, *_ = ENV.step(key, state, action, p)
        return obs, r

    batched = jax.jit(jax.vmap(run))
    obs_v, r_v = batched(keys, actions)
    for i in range(6):
        obs_i, r_i = run(keys[i], actions[i])
        np.testing.assert_array_equal(np.asarray(obs_v[i]), np.asarray(obs_i))
        np.testing.assert_array_equal(np.asarray(r_v[i]), np.asarray(r_i))
    again = batched(keys, actions)
    np.testing.assert_array_equal(np.asarray(again[0]), np.asarray(obs_v))


@pytest.mark.slow
def test_autoreset_starts_a_new_episode():
    p = multi_boat()
    obs, state = RESET(jax.random.key(0), p)
    greedy = jnp.zeros(10, jnp.int32)
    for t in range(10):
        obs, state, r, term, trunc, info = STEP_AUTORESET(jax.random.key(t), state, greedy, p)
        if bool(term):
            assert int(state.season) == 0 and int(state.fish.sum()) == 150000
            assert float(info["final_obs"].sum()) < 1.0
            return
    pytest.fail("greedy fishing should collapse within 10 seasons")


@pytest.mark.slow
def test_masked_reset_equals_reset_where_done():
    # The cheap reset of step_autoreset must be exactly reset() for the episodes that end,
    # through the wrappers too, and spread nothing elsewhere.
    env = EpisodeStatistics(ENV)
    p = multi_boat()
    keys = jax.random.split(jax.random.key(8), 300)
    done = jnp.arange(300) % 7 == 0
    _, full = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, p)
    where = jax.vmap(env.reset_where, in_axes=(0, 0, None))
    _, masked = jax.jit(where)(keys, done, p)
    fish_full, fish_masked = np.asarray(full.inner.fish), np.asarray(masked.inner.fish)
    np.testing.assert_array_equal(fish_masked[np.asarray(done)], fish_full[np.asarray(done)])
    assert np.all(fish_masked[~np.asarray(done)] == 0)
    assert np.all(fish_full.sum(axis=1) == 150000)


@pytest.mark.parametrize(
    "field,value",
    [
        ("n_boats", 0),
        ("initial_population", -5.0),
        ("max_population", 0.0),
        ("min_population", 0.0),
        ("min_population", 4e5),
        ("growth_rate", 0.0),
        ("efficiency", 1.5),
        ("discount", 0.0),
        ("horizon", 0),
        ("actions", (0.5, 1.2)),
        ("actions", (0.0,)),
        ("sampler", "gaussian"),
    ],
)
def test_bad_parameters_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        multi_boat(**{field: value})


@settings(max_examples=40, deadline=None)
@given(
    share=st.floats(-2.0, 3.0, allow_nan=False),
    f_min=st.floats(-10.0, 1e6, allow_nan=False),
)
def test_validation_property(share, f_min):
    valid = 0 < share <= 1 and 0 < f_min < 3e5 and f_min <= 1.5e5
    if valid:
        multi_boat(actions=(share,), min_population=f_min)
    else:
        with pytest.raises(ValueError):
            multi_boat(actions=(share,), min_population=f_min)


@pytest.mark.slow
def test_params_survive_jit_and_vmap():
    p = multi_boat()
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), p)
    keys = jax.random.split(jax.random.key(0), 2)
    obs, state = jax.jit(jax.vmap(ENV.reset))(keys, batch)
    assert obs.shape == (2, 10)


@pytest.mark.slow
def test_switch_policy_scores_each_policy_as_its_own_evaluator():
    p = single_boat()
    space = ENV.action_space(p)
    fixed = fixed_or_random_policy(space)
    threshold = lambda key, obs, level: jnp.where(obs < level, 3, 2).astype(jnp.int32)
    both = make_evaluator(ENV, p, switch_policy(fixed, threshold), 64, 30)
    fixed_alone = make_evaluator(ENV, p, fixed, 64, 30)
    for index, thetas, alone in (
        (0, (jnp.int32(-1), jnp.float32(0.0)), fixed_alone),
        (0, (jnp.int32(1), jnp.float32(0.0)), fixed_alone),
        (1, (jnp.int32(0), jnp.float32(0.45)), make_evaluator(ENV, p, threshold, 64, 30)),
    ):
        got = both(jax.random.key(4), (jnp.int32(index), thetas))
        want = alone(jax.random.key(4), thetas[index])
        np.testing.assert_array_equal(got.scores, want.scores)
    with pytest.raises(ValueError, match="at least one"):
        switch_policy()
