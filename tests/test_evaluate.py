"""The evaluator's episode loop: the same outcomes to the bit as a scan over the whole episode
limit (the loop it replaced), and it stops when the last episode of a batch has ended."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcjax.evaluate import fixed_policy, random_policy, rollout
from envs_jax import crosswalk as cw
from envs_jax.fisheries import Fisheries, multi_boat


def scan_rollout(env, params, policy, max_steps):
    """The reference: every episode runs ``max_steps`` steps, frozen once it has ended."""

    def episode(key, theta):
        key_reset, key_run = jax.random.split(key)
        obs, state = env.reset(key_reset, params)
        info0 = jax.eval_shape(
            lambda: env.step(key_run, state, policy(key_run, obs, theta), params)[-1]
        )
        names = [k for k, v in info0.items() if v.dtype == jnp.bool_ and v.shape == ()]

        def step(carry, key_t):
            obs, state, alive, score, length, flags = carry
            key_act, key_env = jax.random.split(key_t)
            action = policy(key_act, obs, theta)
            obs2, state2, reward, terminated, truncated, info = env.step(
                key_env, state, action, params
            )
            score = score + jnp.where(alive, jnp.mean(reward), 0.0)
            length = length + alive.astype(jnp.int32)
            flags = {k: flags[k] | (alive & info[k]) for k in names}
            keep = lambda new, old: jnp.where(alive, new, old)
            state = jax.tree.map(keep, state2, state)
            obs = keep(obs2, obs)
            alive = alive & ~(terminated | truncated)
            return (obs, state, alive, score, length, flags), None

        flags0 = {k: jnp.bool_(False) for k in names}
        init = (obs, state, jnp.bool_(True), jnp.float32(0.0), jnp.int32(0), flags0)
        (_, _, _, score, length, flags), _ = jax.lax.scan(
            step, init, jax.random.split(key_run, max_steps)
        )
        return score, length, flags

    return episode


def _batch(episode, n, seed=3):
    keys = jax.random.split(jax.random.key(seed), n)
    return jax.jit(jax.vmap(episode, in_axes=(0, None)))(keys, None)


CASES = {
    # random accelerations: crashes, crossings and time-outs at 40 of 100 steps
    "crosswalk": lambda: (cw.Crosswalk(), cw.evaluation(), 100),
    # the fisheries end at their horizon only: every episode runs its full length
    "fisheries": lambda: (Fisheries(), multi_boat(), 30),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_episode_loop_matches_the_full_length_scan_bit_for_bit(case):
    env, params, max_steps = CASES[case]()
    policy = random_policy(env.action_space(params))
    new = _batch(rollout(env, params, policy, max_steps), 256)
    ref = _batch(scan_rollout(env, params, policy, max_steps), 256)
    np.testing.assert_array_equal(np.asarray(new[0]), np.asarray(ref[0]))
    np.testing.assert_array_equal(np.asarray(new[1]), np.asarray(ref[1]))
    assert sorted(new[2]) == sorted(ref[2])
    for name in ref[2]:
        np.testing.assert_array_equal(np.asarray(new[2][name]), np.asarray(ref[2][name]))
    if case == "crosswalk":  # the episodes differ in how they end, and none reaches the limit
        lengths = np.asarray(ref[1])
        assert len(set(lengths.tolist())) > 5 and lengths.max() < max_steps
        assert all(np.asarray(ref[2][k]).any() for k in ("crash", "success"))


def test_the_loop_stops_when_the_last_episode_ends():
    """Count the policy's calls (one per loop iteration of the vmapped batch): a car that
    holds its speed ends every episode (crash or crossing) well before the limit."""
    env, params = cw.Crosswalk(), cw.evaluation()
    hold = fixed_policy(env.action_space(params), 2)  # acceleration 0
    calls = []

    def counted(key, obs, theta):
        jax.debug.callback(lambda: calls.append(1))
        return hold(key, obs, theta)

    _, lengths, _ = _batch(rollout(env, params, counted, 100), 64)
    jax.effects_barrier()
    longest = int(np.max(np.asarray(lengths)))
    assert longest < 100
    assert len(calls) == longest
