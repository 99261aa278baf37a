"""The gymnax adapter: both gymnax APIs, the terminated / truncated split, and our DQN learning
CartPole-v1."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from envs_jax.gymnax_env import GymnaxEnv, api_version, gymnax_env

gymnax = pytest.importorskip("gymnax")


def cartpole_state(env, **fields):
    _, state = env.reset(jax.random.key(0), env.default_params())
    return state.replace(
        **{k: jnp.asarray(v, jnp.asarray(getattr(state, k)).dtype) for k, v in fields.items()}
    )


def test_gymnax_1_cartpole_splits_the_time_limit_from_a_fall():
    env, params = gymnax_env("CartPole-v1")
    assert env.api == "1" and env.action_space(params).n == 2
    assert env.observation_space(params).shape == (4,)
    step = jax.jit(env.step)
    # Upright at the last step: the time limit, a truncation.
    state = cartpole_state(env, time=params.max_steps_in_episode - 1)
    _, s, reward, terminated, truncated, info = step(jax.random.key(1), state, 0, params)
    assert bool(truncated) and not bool(terminated) and float(reward) == 1.0
    assert bool(info["truncated"]) and not bool(info["terminated"])
    # Falling: a termination, also at the last step.
    state = cartpole_state(env, theta=0.3, time=params.max_steps_in_episode - 1)
    _, s, reward, terminated, truncated, info = step(jax.random.key(1), state, 0, params)
    assert bool(terminated) and not bool(truncated)
    # The same as a termination when asked.
    ended, _ = gymnax_env("CartPole-v1", time_limit="terminate")
    state = cartpole_state(ended, time=params.max_steps_in_episode - 1)
    _, _, _, terminated, truncated, _ = ended.step(jax.random.key(1), state, 0, params)
    assert bool(terminated) and not bool(truncated)
    with pytest.raises(ValueError, match="time_limit="):
        gymnax_env("CartPole-v1", time_limit="never")


@struct.dataclass
class OldState:
    x: jax.Array
    time: jax.Array


@struct.dataclass
class OldParams:
    max_steps_in_episode: int = 5
    wall: float = 3.0


class OldApiWalk:
    """A stand-in speaking gymnax 0.0.x: ``step_env`` returns one ``done`` that includes the
    time limit (``is_terminal`` reads ``max_steps_in_episode``), and there is no
    ``is_truncated``. Action 1 steps right; reaching the wall ends the episode."""

    default_params = OldParams()

    def reset_env(self, key, params):
        state = OldState(x=jnp.float32(0.0), time=jnp.int32(0))
        return jnp.array([state.x]), state

    def is_terminal(self, state, params):
        return (state.x >= params.wall) | (state.time >= params.max_steps_in_episode)

    def step_env(self, key, state, action, params):
        state = OldState(x=state.x + action, time=state.time + 1)
        done = self.is_terminal(state, params)
        return jnp.array([state.x]), state, jnp.float32(1.0), done, {"discount": 1.0 - done}

    def observation_space(self, params):
        return gymnax.environments.spaces.Box(-10.0, 10.0, (1,))

    def action_space(self, params):
        return gymnax.environments.spaces.Discrete(2)


def test_gymnax_0_0_api_from_a_stand_in():
    env, params = gymnax_env(OldApiWalk())
    assert api_version(OldApiWalk()) == "0" and env.api == "0"

    def run(actions):
        _, state = env.reset(jax.random.key(0), params)
        out = []
        for a in actions:
            _, state, _, terminated, truncated, _ = env.step(jax.random.key(0), state, a, params)
            out.append((bool(terminated), bool(truncated)))
        return out

    # Standing still: five steps, then the time limit (a truncation, not a termination).
    assert run([0] * 5) == [(False, False)] * 4 + [(False, True)]
    # Walking right: the wall at step 3, a termination.
    assert run([1, 1, 1]) == [(False, False)] * 2 + [(True, False)]
    # Reaching the wall exactly at the time limit is still a termination.
    assert run([0, 0, 1, 1, 1]) == [(False, False)] * 4 + [(True, False)]
    with pytest.raises(TypeError, match="not a gymnax environment"):
        GymnaxEnv(object())


@pytest.mark.slow
def test_random_cartpole_episodes_match_gymnax_own_rollouts():
    env, params = gymnax_env("CartPole-v1")
    native, _ = gymnax.make("CartPole-v1")

    def ours(key):
        _, state = env.reset(key, params)

        def body(carry, k):
            state, alive, total = carry
            a = jax.random.randint(k, (), 0, 2)
            _, state, r, term, trunc, _ = env.step(k, state, a, params)
            return (state, alive & ~(term | trunc), total + jnp.where(alive, r, 0.0)), None

        return jax.lax.scan(body, (state, True, 0.0), jax.random.split(key, 500))[0][2]

    def theirs(key):
        _, state = native.reset_env(key, params)

        def body(carry, k):
            state, alive, total = carry
            a = jax.random.randint(k, (), 0, 2)
            _, state, r, done, _ = native.step_env(k, state, a, params)
            done = done | native.is_truncated(state, params)
            return (state, alive & ~done, total + jnp.where(alive, r, 0.0)), None

        return jax.lax.scan(body, (state, True, 0.0), jax.random.split(key, 500))[0][2]

    keys = jax.random.split(jax.random.key(3), 256)
    np.testing.assert_array_equal(jax.vmap(ours)(keys), jax.vmap(theirs)(keys))


@pytest.mark.slow
def test_our_dqn_learns_cartpole():
    """The README's example: 5 seeds of 200k samples, the best greedy snapshot of each run
    (20 episodes every 10k samples). Measured with these settings (seeds 0-4): best returns
    500, 465, 500, 500, 500; the test asks for >= 400 in 4 of 5, a margin of one seed and of
    65 points on the weakest one that counts."""
    from experiments import gymnax_dqn

    result = gymnax_dqn.train("CartPole-v1", seeds=5, budget=200_000, progress=False)
    best = np.asarray(result["best_return"])
    assert np.sum(best >= 400) >= 4, best
    # A random policy scores about 22: every run learnt something.
    assert best.min() > 100, best
