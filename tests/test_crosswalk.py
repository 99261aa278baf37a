"""The occluded crosswalk: hand-computed geometry and dynamics, wrappers, decomposition, and a
statistical comparison with an independent NumPy reference written here from the spec."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcjax.evaluate import fixed_or_random_policy, make_evaluator
from envs_jax import crosswalk as cw
from envs_jax.crosswalk_controller import RuleBasedController
from envs_jax.wrappers import EpisodeStatistics, HistoryState, KMarkov

ENV = cw.Crosswalk()
OBSTACLE = (15.0, 21.5, -4.5, -1.5)
# Deterministic dynamics: no speed or sensor noise, and no appearances (p_birth = 0).
QUIET = dict(ped_speed_noise=0.0, pos_noise=0.0, vel_noise=0.0, p_birth=0.0)


def make_state(ego_x, ego_v, peds, t=0, no_ped=False):
    """peds: list of (x, y, v) for present pedestrians, or None for an absent slot."""
    filled = [p if p is not None else (0.0, 0.0, 0.0) for p in peds]
    arr = np.asarray(filled, np.float32).reshape(len(peds), 3)
    return cw.CrosswalkState(
        ego_x=jnp.float32(ego_x),
        ego_v=jnp.float32(ego_v),
        ped_x=jnp.asarray(arr[:, 0]),
        ped_y=jnp.asarray(arr[:, 1]),
        ped_v=jnp.asarray(arr[:, 2]),
        present=jnp.asarray([p is not None for p in peds]),
        t=jnp.int32(t),
        no_ped=jnp.bool_(no_ped),
    )


def step(params, state, action, key=0):
    return jax.jit(ENV.step, static_argnums=3)(jax.random.key(key), state, action, params)


# --------------------------------------------------------------------------------------------
# Geometry


@pytest.mark.parametrize(
    "front_x, ped, hidden",
    [
        # From the start (front at x = 7): the line to (25, -5) crosses y = -2.2 at x = 15.
        (7.0, (25.0, -5.0), True),
        (7.0, (25.0, 0.0), False),  # along the lane centre
        (7.0, (25.0, 5.0), False),  # on the far side of the road
        (7.0, (23.0, -1.0), False),  # passes above the obstacle (y = -0.91 at x = 21.5)
        (7.0, (25.0, -3.0), True),  # enters through the top edge at x = 16
        (19.0, (23.0, -5.0), True),  # y = -3.125 at x = 21.5
        (19.0, (23.0, -1.4), False),
        (22.0, (23.0, -5.0), False),  # the front is past the obstacle
        (15.0, (25.0, -5.0), True),  # y = -3.25 at x = 21.5
    ],
)
def test_occlusion_hand_cases(front_x, ped, hidden):
    got = cw.occluded(jnp.float32(front_x), 0.0, jnp.float32(ped[0]), jnp.float32(ped[1]), OBSTACLE)
    assert bool(got) is hidden


def test_visibility_needs_presence_and_uses_the_car_front():
    params = cw.train(max_peds=3)
    state = make_state(5.0, 7.0, [(25.0, 0.0, 1.0), (25.0, -5.0, 1.0), None])
    assert np.asarray(cw.visible(state, params)).tolist() == [True, False, False]
    # The car centre at x = 20 puts its front at 22, past the obstacle: everyone present is seen.
    state = make_state(20.0, 7.0, [(25.0, 0.0, 1.0), (25.0, -5.0, 1.0), None])
    assert np.asarray(cw.visible(state, params)).tolist() == [True, True, False]


@pytest.mark.parametrize(
    "ego_x, ped_y, hit",
    [
        (22.5, 0.0, False),  # |dx| = 2.5: boxes touch, no overlap
        (22.51, 0.0, True),
        (27.49, 0.0, True),
        (27.5, 0.0, False),
        (25.0, 1.4, False),  # |dy| = 0.9 + 0.5
        (25.0, 1.39, True),
        (25.0, -1.39, True),
        (25.0, -1.4, False),
    ],
)
def test_collision_boxes_at_their_edges(ego_x, ped_y, hit):
    params = cw.train(max_peds=1)
    got = cw.collides(
        jnp.float32(ego_x), jnp.float32([25.0]), jnp.float32([ped_y]), jnp.array([True]), params
    )
    assert bool(got) is hit
    absent = cw.collides(
        jnp.float32(ego_x), jnp.float32([25.0]), jnp.float32([ped_y]), jnp.array([False]), params
    )
    assert not bool(absent)


# --------------------------------------------------------------------------------------------
# Dynamics and outcomes


def test_stopped_car_hit_by_a_walking_pedestrian():
    params = cw.train(max_peds=1, **QUIET)
    state = make_state(24.0, 0.0, [(25.0, -2.0, 1.0)])
    _, state, reward, terminated, truncated, info = step(params, state, 0)  # brake: stays put
    assert float(state.ego_x) == 24.0 and float(state.ego_v) == 0.0
    assert float(state.ped_y[0]) == pytest.approx(-1.5) and not bool(terminated)
    _, state, reward, terminated, truncated, info = step(params, state, 0)
    assert float(state.ped_y[0]) == pytest.approx(-1.0)
    assert bool(info["crash"]) and bool(terminated) and not bool(truncated)
    assert float(reward) == -1.0 and not bool(info["success"])


def test_goal_is_reached_at_x_37():
    params = cw.train(max_peds=1, **QUIET)
    _, s, reward, terminated, _, info = step(params, make_state(33.0, 8.0, [None]), 2)  # 33 + 4
    assert float(s.ego_x) == 37.0
    assert bool(info["success"]) and bool(terminated) and float(reward) == 1.0
    _, s, reward, terminated, _, info = step(params, make_state(32.9, 8.0, [None]), 2)
    assert not bool(info["success"]) and not bool(terminated) and float(reward) == 0.0


def test_time_out_after_max_steps_is_a_truncation():
    params = cw.train(max_peds=1, max_steps=100, **QUIET)
    _, s, reward, terminated, truncated, info = step(params, make_state(5.0, 0.0, [None], t=98), 0)
    assert int(s.t) == 99 and not bool(truncated)
    _, s, reward, terminated, truncated, info = step(params, s, 0)
    assert bool(info["timeout"]) and bool(truncated) and not bool(terminated)
    assert float(reward) == 0.0 and float(info["elapsed"]) == 50.0


def test_pedestrians_leave_at_y_10():
    params = cw.train(max_peds=2, **QUIET)
    state = make_state(5.0, 6.0, [(25.0, 9.8, 1.0), (25.0, 9.4, 1.0)])
    obs, s, *_ = step(params, state, 2)
    assert np.asarray(s.present).tolist() == [False, True]
    assert float(s.ped_y[1]) == pytest.approx(9.9)
    np.testing.assert_allclose(np.asarray(obs[2:4]), [-2.2, 0.0], atol=1e-6)


@pytest.mark.slow
def test_ego_kinematics_per_simulation_step():
    # v = 7.5, a = +2 for 0.5 s. One step: x += 7.5 * 0.5 + 0.25 = 4.0, v clipped to 8.
    # Five steps of 0.1 s: v = 7.5, 7.7, 7.9, 8 (clipped), 8, so x += .76 + .78 + .80 + .81 + .81.
    state = make_state(5.0, 7.5, [None])
    _, s_train, *_ = step(cw.train(max_peds=1, **QUIET), state, 3)
    _, s_eval, *_ = step(cw.evaluation(max_peds=1, **QUIET), state, 3)
    assert float(s_train.ego_x) == pytest.approx(9.0, abs=1e-5)
    assert float(s_eval.ego_x) == pytest.approx(5.0 + 3.96, abs=1e-5)
    assert float(s_train.ego_v) == float(s_eval.ego_v) == 8.0
    # Braking never reverses the car: from v = 1, a = -4 over 0.5 s stops after 0.25 s.
    _, s, *_ = step(cw.train(max_peds=1, **QUIET), make_state(5.0, 1.0, [None]), 0)
    assert float(s.ego_x) == 5.0 and float(s.ego_v) == 0.0
    _, s, *_ = step(cw.evaluation(max_peds=1, **QUIET), make_state(5.0, 1.0, [None]), 0)
    assert float(s.ego_x) == pytest.approx(5.0 + 0.08 + 0.04, abs=1e-5)


def test_collisions_are_checked_at_every_sub_step():
    # The car (x = 22.4, 8 m/s, no acceleration) reaches the pedestrian's x range after 0.1 s,
    # while the pedestrian (y = 1.25, 1 m/s) is still in the lane (y = 1.35); 0.5 s later it is
    # out of the lane (1.75). Only the fine simulation sees the collision, and stops there.
    state = make_state(22.4, 8.0, [(25.0, 1.25, 1.0)])
    _, s, reward, terminated, _, info = step(cw.evaluation(max_peds=1, **QUIET), state, 2)
    assert bool(info["crash"]) and float(reward) == -1.0
    assert float(s.ego_x) == pytest.approx(23.2, abs=1e-5)  # frozen at the collision sub-step
    assert float(s.ped_y[0]) == pytest.approx(1.35, abs=1e-5)
    _, s, reward, terminated, _, info = step(cw.train(max_peds=1, **QUIET), state, 2)
    assert not bool(info["crash"]) and not bool(terminated)
    assert float(s.ego_x) == pytest.approx(26.4, abs=1e-5)


@pytest.mark.slow
def test_pedestrian_speed_noise_takes_three_values():
    params = cw.train(max_peds=10)  # noise 1: next speeds 0, 1, 2
    state = make_state(5.0, 6.0, [(25.0, -5.0, 1.0)] * 10)
    keys = jax.random.split(jax.random.key(3), 2000)
    speeds = jax.vmap(lambda k: ENV.step(k, state, 2, params)[1].ped_v)(keys)
    values, counts = np.unique(np.asarray(speeds), return_counts=True)
    assert values.tolist() == [0.0, 1.0, 2.0]
    np.testing.assert_allclose(counts / counts.sum(), 1 / 3, atol=0.01)


@pytest.mark.slow
def test_appearances_take_the_slot_above_the_highest_occupied_one():
    params = cw.train(max_peds=4, p_birth=1.0, **{k: 0.0 for k in ("ped_speed_noise",)})
    # Slot 1 occupied, slot 0 vacated: the newcomer takes slot 2, at the start of the crosswalk,
    # and moves in the same step (speed uniform on (0, 2), 0.5 s).
    state = make_state(5.0, 6.0, [None, (25.0, 0.0, 1.0), None, None])
    _, s, *_ = step(params, state, 2)
    assert np.asarray(s.present).tolist() == [False, True, True, False]
    assert -5.0 <= float(s.ped_y[2]) <= -4.0 and 23.0 <= float(s.ped_x[2]) <= 27.5
    # The top slot occupied: nobody appears, even below it.
    state = make_state(5.0, 6.0, [None, None, None, (25.0, 0.0, 1.0)])
    _, s, *_ = step(params, state, 2)
    assert np.asarray(s.present).tolist() == [False, False, False, True]
    # A no-pedestrian episode stays empty; another empty scene gets its first one in slot 0.
    empty = make_state(5.0, 6.0, [None] * 4, no_ped=True)
    _, s, *_ = step(params, empty, 2)
    assert not np.any(np.asarray(s.present))
    _, s, *_ = step(params, empty.replace(no_ped=jnp.bool_(False)), 2)
    assert np.asarray(s.present).tolist() == [True, False, False, False]
    # released_2019: no appearances whatever p_birth.
    _, s, *_ = step(cw.train("released_2019", max_peds=4, p_birth=1.0), state, 2)
    assert np.asarray(s.present).tolist() == [False, False, False, True]


def test_environment_presets_and_the_time_out_as_a_termination():
    assert (cw.train().max_steps, cw.train("released_2019").max_steps) == (40, 100)
    assert cw.evaluation().appearances and not cw.evaluation("released_2019").appearances
    with pytest.raises(ValueError, match="env="):
        cw.train("paper_2020")
    params = cw.train(max_peds=1, timeout_terminal=True, **QUIET)
    _, s, reward, terminated, truncated, info = step(params, make_state(5.0, 0.0, [None], 39), 0)
    assert bool(info["timeout"]) and bool(terminated) and not bool(truncated)
    assert float(reward) == 0.0 and not bool(info["crash"] | info["success"])


@pytest.mark.parametrize("env", ["paper", "released_2019"])
def test_reset_distribution(env):
    params = cw.train(env)
    keys = jax.random.split(jax.random.key(0), 20000)
    _, s = jax.jit(jax.vmap(ENV.reset, in_axes=(0, None)))(keys, params)
    present = np.asarray(s.present)
    empty = ~present.any(axis=1)
    # P(no pedestrian) = 0.3 + 0.7 * 0.7^10
    assert empty.mean() == pytest.approx(0.3 + 0.7 * 0.7**10, abs=0.012)
    assert present[~empty].mean() == pytest.approx(0.3 / (1 - 0.7**10), abs=0.01)
    # paper: the m initial pedestrians fill slots 0..m-1; released_2019: any slots.
    prefix = np.all(present == (np.arange(10) < present.sum(axis=1, keepdims=True)), axis=1)
    assert prefix.all() if env == "paper" else prefix[~empty].mean() < 0.1
    y = np.asarray(s.ped_y)[present]
    assert set(np.unique(y).tolist()) == set(range(-5, 6))
    v0 = np.asarray(s.ego_v)
    assert v0.min() >= 6.0 and v0.max() <= 8.0 and v0.mean() == pytest.approx(7.0, abs=0.02)
    np.testing.assert_array_equal(np.asarray(s.ego_x), 5.0)


# --------------------------------------------------------------------------------------------
# Observation, wrappers, decomposition


def test_observation_normalisation_and_the_absent_constant():
    params = cw.train(max_peds=3, **QUIET)
    # Car at x = 10 (front 12): slot 0 in the open, slot 1 behind the obstacle, slot 2 empty.
    state = make_state(10.0, 4.0, [(25.0, 2.0, 1.0), (25.0, -5.0, 1.5), None])
    obs = ENV.observe(jnp.full((6,), 0.3), state, params)
    np.testing.assert_allclose(
        np.asarray(obs), [10 / 37, 0.5, 0.4, 0.5, -2.2, 0.0, -2.2, 0.0], rtol=1e-6
    )
    assert ENV.observation_space(params).shape == (8,)


@pytest.mark.slow
def test_sensor_noise_has_the_configured_spread():
    params = cw.train(max_peds=1)
    state = make_state(10.0, 4.0, [(25.0, 2.0, 1.0)])
    u = jax.vmap(lambda k: jax.random.uniform(k, (2,), minval=1e-7))(
        jax.random.split(jax.random.key(0), 20000)
    )
    obs = np.asarray(jax.vmap(lambda uu: ENV.observe(uu, state, params))(u))
    y, v = obs[:, 2] * 5, obs[:, 3] * 2
    assert y.mean() == pytest.approx(2.0, abs=0.02) and y.std() == pytest.approx(0.5, rel=0.03)
    assert v.mean() == pytest.approx(1.0, abs=0.02) and v.std() == pytest.approx(0.5, rel=0.03)
    assert abs(np.corrcoef(y, v)[0, 1]) < 0.03


@pytest.mark.slow
def test_k_markov_reset_repeats_the_first_observation_then_shifts():
    env = KMarkov(ENV, k=4)
    params = cw.train()
    hist, state = env.reset(jax.random.key(0), params)
    assert hist.shape == (4, 22) and env.observation_space(params).shape == (4, 22)
    np.testing.assert_array_equal(np.asarray(hist), np.repeat(np.asarray(hist[:1]), 4, axis=0))
    hist2, state2, *_ = env.step(jax.random.key(1), state, 3, params)
    np.testing.assert_array_equal(np.asarray(hist2[:3]), np.asarray(hist[1:]))
    obs_inner, *_ = ENV.step(jax.random.key(1), state.inner, 3, params)
    np.testing.assert_array_equal(np.asarray(hist2[3]), np.asarray(obs_inner))
    with pytest.raises(ValueError, match="k=0"):
        KMarkov(ENV, k=0)


@pytest.mark.slow
def test_k_markov_autoreset_refills_the_history():
    env = KMarkov(ENV, k=4)
    params = cw.train(max_peds=1, **QUIET)
    state = make_state(36.0, 8.0, [None])
    hist = jnp.zeros((4, 4)).at[:, 0].set(jnp.arange(4.0))
    obs, new_state, reward, terminated, _, info = env.step_autoreset(
        jax.random.key(0), HistoryState(state, hist), 3, params
    )
    assert bool(terminated) and float(reward) == 1.0
    np.testing.assert_array_equal(np.asarray(obs), np.repeat(np.asarray(obs[:1]), 4, axis=0))
    assert float(obs[0, 0]) == pytest.approx(5 / 37)  # the new episode's start
    assert float(info["final_obs"][-1, 0]) >= 1.0  # the true last observation: past the goal
    np.testing.assert_array_equal(np.asarray(info["final_obs"][:3]), np.asarray(hist[1:]))


@pytest.mark.slow
def test_decomposition_equals_the_single_pedestrian_environment():
    k = 4
    full_params = cw.evaluation(max_peds=3, **QUIET)
    single_params = cw.single_pedestrian("eval", **QUIET)
    peds = [(25.0, -5.0, 1.0), None, (24.0, 3.0, 0.5)]
    full = KMarkov(ENV, k)
    single = KMarkov(ENV, k)
    full_state = make_state(8.0, 6.0, peds)
    single_states = [make_state(8.0, 6.0, [p]) for p in peds]
    # Build the histories the way reset does, then drive all four environments the same way.
    obs = ENV.observe(jnp.full((6,), 0.5), full_state, full_params)
    fs = HistoryState(full_state, jnp.broadcast_to(obs, (k, 8)))
    ss = []
    for st in single_states:
        o = ENV.observe(jnp.full((2,), 0.5), st, single_params)
        ss.append(HistoryState(st, jnp.broadcast_to(o, (k, 4))))
    for t, action in enumerate([2, 2, 1, 3, 2]):
        hist, fs, *_ = full.step(jax.random.key(t), fs, action, full_params)
        sub = np.asarray(cw.decompose(hist))
        assert sub.shape == (3, 4 * k)
        for i in range(3):
            hist_i, ss[i], *_ = single.step(jax.random.key(100 + t), ss[i], action, single_params)
            np.testing.assert_allclose(sub[i], np.asarray(hist_i).reshape(-1), rtol=1e-6)
    # The hidden pedestrian became visible and the empty slot reads absent throughout.
    assert sub[0, -2] > -2.2 and np.all(sub[1, 2::4] == -2.2)
    # Batched histories decompose elementwise.
    batch = jnp.stack([hist, hist * 2])
    np.testing.assert_allclose(np.asarray(cw.decompose(batch)[1]), 2 * sub, rtol=1e-6)
    with pytest.raises(ValueError, match="2 \\+ 2n"):
        cw.decompose(jnp.zeros((4, 7)))


@pytest.mark.slow
def test_episode_statistics_under_vmap_with_autoreset():
    env = EpisodeStatistics(ENV)
    params = cw.train()
    n = 64
    keys = jax.random.split(jax.random.key(0), n)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    step = jax.jit(jax.vmap(env.step_autoreset, in_axes=(0, 0, None, None)))
    done_count = 0
    totals = np.zeros(n)
    for t in range(40):
        obs, state, reward, term, trunc, info = step(
            jax.random.split(jax.random.key(t + 1), n), state, 3, params
        )
        totals += np.asarray(reward)
        done = np.asarray(info["episode_done"])
        np.testing.assert_allclose(np.asarray(info["episode_return"])[done], totals[done])
        np.testing.assert_allclose(
            np.asarray(info["episode_length"])[done], np.asarray(info["elapsed"])[done] / 0.5
        )
        totals[done] = 0.0
        done_count += done.sum()
    assert done_count > n  # every environment finished at least one episode
    assert np.all(np.asarray(state.episode_length) <= 40)


# --------------------------------------------------------------------------------------------
# Determinism, batching, parameters


@pytest.mark.slow
def test_same_key_same_episode_and_vmap_equals_loop():
    params = cw.evaluation()
    keys = jax.random.split(jax.random.key(7), 8)

    def run(key):
        obs, s = ENV.reset(key, params)

        def body(s, t):
            obs, s, *_ = ENV.step(jax.random.fold_in(key, t), s, t % 4, params)
            return s, obs

        _, rest = jax.lax.scan(body, s, jnp.arange(6))
        return jnp.concatenate([obs[None], rest])

    run_all = jax.jit(jax.vmap(run))
    batched = np.asarray(run_all(keys))
    run_one = jax.jit(run)
    looped = np.stack([np.asarray(run_one(k)) for k in keys])
    np.testing.assert_allclose(batched, looped, rtol=1e-6, atol=1e-6)
    again = np.asarray(run_all(keys))
    np.testing.assert_array_equal(batched, again)
    assert not np.allclose(batched[0], batched[1])


@pytest.mark.parametrize(
    "overrides, field",
    [
        (dict(max_peds=0), "max_peds"),
        (dict(sim_dt=0.3), "sim_dt"),
        (dict(sim_dt=-0.1), "sim_dt"),
        (dict(decision_period=0.0), "decision_period"),
        (dict(ped_speed_noise=-1.0), "ped_speed_noise"),
        (dict(pos_noise=-0.1), "pos_noise"),
        (dict(no_ped_prob=1.5), "no_ped_prob"),
        (dict(p_birth=-0.1), "p_birth"),
        (dict(appearances=1), "appearances"),
        (dict(timeout_terminal="yes"), "timeout_terminal"),
        (dict(max_steps=0), "max_steps"),
        (dict(max_steps=10.5), "max_steps"),
        (dict(discount=0.0), "discount"),
        (dict(accelerations=()), "accelerations"),
        (dict(ego_start_v=(8.0, 6.0)), "ego_start_v"),
        (dict(ego_start_v=(6.0, 9.0)), "ego_start_v"),
        (dict(goal_x=4.0), "goal_x"),
        (dict(obstacle=(21.5, 15.0, -4.5, -1.5)), "obstacle"),
        (dict(ped_y=(5, -5)), "ped_y"),
    ],
)
def test_invalid_parameters_name_the_field(overrides, field):
    with pytest.raises(ValueError, match=f"invalid {field}="):
        cw.train(**overrides)


def test_presets():
    tr, ev = cw.train(), cw.evaluation()
    assert (tr.substeps, ev.substeps) == (1, 5)
    assert (tr.ped_speed_noise, ev.ped_speed_noise) == (1.0, 0.5)
    assert (tr.no_ped_prob, ev.no_ped_prob) == (0.3, 0.1)
    assert tr.max_peds == ev.max_peds == 10 and tr.max_steps == ev.max_steps == 40
    assert cw.single_pedestrian("eval").max_peds == 1
    assert cw.single_pedestrian("eval").substeps == 5
    with pytest.raises(ValueError, match="config="):
        cw.single_pedestrian("test")
    # Parameters pass through jit as data (a batch of noise levels vmaps).
    batch = jax.tree.map(lambda *x: jnp.stack(x), cw.train(), cw.train(ped_speed_noise=0.0))
    _, s = jax.vmap(ENV.reset, in_axes=(None, 0))(jax.random.key(0), batch)
    assert s.ego_x.shape == (2,)


# --------------------------------------------------------------------------------------------
# An independent NumPy reference of the spec, one environment at a time


class ReferenceCrosswalk:
    """shared/spec/crosswalk.md written as plainly as possible, slot by slot."""

    def __init__(self, config: str, seed: int, env: str = "paper", slots: int = 10):
        self.rng = np.random.default_rng(seed)
        self.dt = 0.5 if config == "train" else 0.1
        self.noise = 1.0 if config == "train" else 0.5
        self.no_ped = 0.3 if config == "train" else 0.1
        self.appearances = env == "paper"
        self.max_steps = 40 if env == "paper" else 100
        self.slots = slots

    def new_pedestrian(self, y):
        return [self.rng.uniform(23.0, 27.5), y, self.rng.uniform(0.0, 2.0)]

    def reset(self):
        rng = self.rng
        self.x, self.v, self.t = 5.0, rng.uniform(6.0, 8.0), 0
        self.peds = [None] * self.slots
        self.empty_scene = rng.random() < self.no_ped
        if self.empty_scene:
            return self.observe()
        if self.appearances:  # m ~ Binomial(slots, 0.3) pedestrians in slots 0..m-1
            for i in range(rng.binomial(self.slots, 0.3)):
                self.peds[i] = self.new_pedestrian(float(rng.integers(-5, 6)))
        else:  # each slot on its own
            for i in range(self.slots):
                if rng.random() < 0.3:
                    self.peds[i] = self.new_pedestrian(float(rng.integers(-5, 6)))
        return self.observe()

    def appear(self):
        """The 2018 simulator: a newcomer's id is the highest id in the scene plus one."""
        occupied = [i for i, p in enumerate(self.peds) if p is not None]
        top = max(occupied, default=-1)
        if not self.empty_scene and top < self.slots - 1 and self.rng.random() < 0.3:
            self.peds[top + 1] = self.new_pedestrian(-5.0)

    @staticmethod
    def _segments_cross(p1, p2, q1, q2) -> bool:
        def orient(a, b, c):
            cross = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
            return (cross > 0) - (cross < 0)

        return (orient(p1, p2, q1) != orient(p1, p2, q2)) and (
            orient(q1, q2, p1) != orient(q1, q2, p2)
        )

    def hidden(self, px, py) -> bool:
        front, ped = (self.x + 2.0, 0.0), (px, py)
        corners = [(15.0, -4.5), (21.5, -4.5), (21.5, -1.5), (15.0, -1.5)]
        if 15.0 <= px <= 21.5 and -4.5 <= py <= -1.5:
            return True
        return any(
            self._segments_cross(front, ped, corners[i], corners[(i + 1) % 4]) for i in range(4)
        )

    def observe(self):
        obs = [self.x / 37.0, self.v / 8.0]
        for ped in self.peds:
            if ped is None or self.hidden(ped[0], ped[1]):
                obs += [-11.0 / 5.0, 0.0]
            else:
                obs += [
                    (ped[1] + self.rng.normal(0, 0.5)) / 5.0,
                    (ped[2] + self.rng.normal(0, 0.5)) / 2.0,
                ]
        return np.asarray(obs)

    def step(self, action):
        accel = (-4.0, -2.0, 0.0, 2.0)[action]
        dt = self.dt
        if self.appearances:
            self.appear()
        for _ in range(round(0.5 / dt)):
            self.x = max(self.x, self.x + self.v * dt + accel * dt * dt / 2)
            self.v = min(max(self.v + accel * dt, 0.0), 8.0)
            for i, ped in enumerate(self.peds):
                if ped is None:
                    continue
                ped[1] = min(ped[1] + ped[2] * dt, 10.0)
                ped[2] = 1.0 + self.noise * int(self.rng.integers(-1, 2))
                if ped[1] >= 10.0:
                    self.peds[i] = None
            crash = any(
                p is not None and abs(self.x - p[0]) < 2.5 and abs(p[1]) < 1.4 for p in self.peds
            )
            if crash:
                self.t += 1
                return "crash"
            if self.x >= 37.0:
                self.t += 1
                return "success"
        self.t += 1
        return "timeout" if self.t >= self.max_steps else None


def reference_rule(obs) -> int:
    """The documented rule of RuleBasedController, restated in plain Python."""
    x, v = obs[0] * 37, obs[1] * 8
    ys = [obs[2 + 2 * i] * 5 for i in range(10)]
    conflict = any(y > -10.5 and -4.5 < y < 2.5 for y in ys)
    if conflict:
        if x >= 20.5:
            return 3
        return 0 if x + v * 0.5 + v * v / 8 >= 19.5 else 2
    return 1 if (x < 20.5 and v > 3.0) else 3


def run_reference(config, policy, episodes, seed, env_name="paper"):
    """``policy``: a fixed action index, or a function of the observation."""
    env = ReferenceCrosswalk(config, seed, env_name)
    sees = callable(policy)
    outcomes, lengths = [], []
    for _ in range(episodes):
        obs = env.reset()
        outcome = None
        while outcome is None:
            outcome = env.step(policy(obs) if sees else policy)
            if outcome is None and sees:
                obs = env.observe()
        outcomes.append(outcome)
        lengths.append(env.t)
    return np.asarray(outcomes), np.asarray(lengths)


def _two_sample_close(a, b, z=4.0):
    """Means of two samples agree within z standard errors of their difference.

    The seeds are fixed, so the test is deterministic; z = 4 keeps the chance that some seed
    would fail one of the 60 comparisons by chance below 0.4%.
    """
    se = math.sqrt(np.var(a, ddof=1) / len(a) + np.var(b, ddof=1) / len(b))
    return abs(np.mean(a) - np.mean(b)) <= z * se + 1e-9, (np.mean(a), np.mean(b), se)


REFERENCE_CASES = [
    (env, config, policy)
    for env in ("paper", "released_2019")
    for config in ("train", "eval")
    for policy in ("accel_0", "accel_2", "rule_based")
    # The paper's appearances are compared slot by slot below: its fixed policies once.
    if not (env == "paper" and config == "train" and policy != "rule_based")
] + [(env, "eval", "brake_2") for env in ("paper", "released_2019")]  # stops: crashes, time-outs


@pytest.mark.slow
@pytest.mark.parametrize("env_name, config, policy_name", REFERENCE_CASES)
def test_statistically_equal_to_the_numpy_reference(env_name, config, policy_name):
    params = cw.train(env_name) if config == "train" else cw.evaluation(env_name)
    if policy_name == "rule_based":
        controller = RuleBasedController()
        policy, theta = (lambda key, obs, theta: controller(obs, params)), None
        ref_policy, ref_episodes = reference_rule, 2500
    else:
        index = {"brake_2": 1, "accel_0": 2, "accel_2": 3}[policy_name]
        policy, theta = fixed_or_random_policy(ENV.action_space(params)), index
        ref_policy, ref_episodes = index, 5000
    jax_res = make_evaluator(ENV, params, policy, 20000, params.max_steps)(
        jax.random.key(11), theta
    )
    ref_outcomes, ref_lengths = run_reference(config, ref_policy, ref_episodes, 5, env_name)
    for flag in ("crash", "success", "timeout"):
        ok, detail = _two_sample_close(
            jax_res.flags[flag].astype(float), (ref_outcomes == flag).astype(float)
        )
        assert ok, (flag, detail)
    # When episodes end: time to cross (successes) and time of the collision (crashes).
    for flag in ("success", "crash"):
        if not (jax_res.flags[flag].any() or (ref_outcomes == flag).any()):
            continue  # neither model ends an episode this way (a braking car never crosses)
        ok, detail = _two_sample_close(
            jax_res.lengths[jax_res.flags[flag]] * 0.5, ref_lengths[ref_outcomes == flag] * 0.5
        )
        assert ok, (f"time of {flag}", detail)


# --------------------------------------------------------------------------------------------
# Appearances against the reference: who is in which slot over a whole 40-step episode

SLOTS = 3  # few slots, so that the top one is often occupied and every rule of the model acts


def jax_occupancy(params, episodes, seed=0):
    """(episodes, 40, SLOTS) present and y of a braking car's episodes (it never reaches the
    crosswalk, so every episode lasts the full 40 steps and sees every appearance)."""

    def episode(key):
        _, state = ENV.reset(jax.random.fold_in(key, 0), params)

        def body(s, t):
            _, s, _, terminated, _, _ = ENV.step(jax.random.fold_in(key, t + 1), s, 0, params)
            return s, (s.present, s.ped_y, terminated, s.no_ped)

        return jax.lax.scan(body, state, jnp.arange(params.max_steps))[1]

    run = jax.jit(jax.vmap(episode))  # a fresh trace: a patched model is traced anew
    present, y, terminated, no_ped = map(
        np.asarray, run(jax.random.split(jax.random.key(seed), episodes))
    )
    assert not terminated.any()
    return present, y, no_ped[:, 0]


def reference_occupancy(episodes, seed=1):
    env = ReferenceCrosswalk("train", seed, "paper", SLOTS)
    present = np.zeros((episodes, 40, SLOTS), bool)
    y = np.zeros((episodes, 40, SLOTS))
    for e in range(episodes):
        env.reset()
        for t in range(40):
            assert env.step(0) in (None, "timeout")
            for i, ped in enumerate(env.peds):
                present[e, t, i] = ped is not None
                y[e, t, i] = ped[1] if ped is not None else 0.0
    return present, y


def occupancy_statistics(present, y):
    """Per slot: the share of steps it is occupied, the mean y of its pedestrian, and the share
    of entries into it (absent -> present); the share of episodes that never see anyone."""
    entries = present[:, 1:] & ~present[:, :-1]
    stats = {}
    for i in range(SLOTS):
        stats[f"occupied_{i}"] = present[:, :, i].reshape(-1).astype(float)
        stats[f"y_{i}"] = y[:, :, i][present[:, :, i]]
        stats[f"entries_{i}"] = entries[:, :, i].reshape(-1).astype(float)
    stats["never_anyone"] = (~present.any(axis=(1, 2))).astype(float)
    return stats


@functools.cache
def reference_statistics():
    return occupancy_statistics(*reference_occupancy(3000))


def occupancy_differences(params) -> list:
    """The statistics on which the JAX model and the NumPy reference disagree."""
    got = occupancy_statistics(*jax_occupancy(params, 8000)[:2])
    want = reference_statistics()
    return [
        (name, detail)
        for name in want
        for ok, detail in [_two_sample_close(got[name], want[name])]
        if not ok
    ]


@pytest.mark.slow
def test_appearances_statistically_equal_to_the_numpy_reference():
    params = cw.train(max_peds=SLOTS)
    assert occupancy_differences(params) == []
    present, _, no_ped = jax_occupancy(params, 2000)
    assert no_ped.any() and not present[no_ped].any()  # nobody in a no-pedestrian episode


APPEAR = cw.appear  # the model's own rule, for the mutants that change one thing of it


def _mutant_wrong_probability(u, *args):
    return APPEAR(u.at[0].multiply(0.3 / 0.25), *args)  # appears with probability 0.25


def _mutant_lowest_free_slot(u, ped_x, ped_y, ped_v, present, no_ped, params):
    first_free = jnp.argmin(present)  # the lowest empty slot instead of above the highest
    new = ~no_ped & ~jnp.all(present) & (u[0] < params.p_birth)
    new = new & (jnp.arange(params.max_peds) == first_free)
    return cw.place_newcomer(new, u, ped_x, ped_y, ped_v, present, params)


def _mutant_top_slot_replaced(u, ped_x, ped_y, ped_v, present, no_ped, params):
    n = params.max_peds
    top = jnp.minimum(jnp.max(jnp.where(present, jnp.arange(n), -1)) + 1, n - 1)
    new = ~no_ped & (u[0] < params.p_birth) & (jnp.arange(n) == top)  # even when occupied
    return cw.place_newcomer(new, u, ped_x, ped_y, ped_v, present, params)


def _mutant_ignores_no_ped(u, ped_x, ped_y, ped_v, present, no_ped, params):
    return APPEAR(u, ped_x, ped_y, ped_v, present, jnp.bool_(False), params)


@pytest.mark.parametrize(
    "mutant",
    [
        _mutant_wrong_probability,
        _mutant_lowest_free_slot,
        _mutant_top_slot_replaced,
        _mutant_ignores_no_ped,
    ],
)
def test_the_reference_comparison_fails_on_a_wrong_appearance_model(mutant, monkeypatch):
    monkeypatch.setattr(cw, "appear", mutant)
    assert occupancy_differences(cw.train(max_peds=SLOTS)) != []
