"""dcjax.policy_evaluation: TD and Monte Carlo estimates of Q^pi against the exact answer of a
small MDP with real terminations and a stochastic policy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests_helpers import ENDING_A as A
from tests_helpers import ENDING_GAMMA as GAMMA
from tests_helpers import ENDING_S as S
from tests_helpers import PI, EndingMDP, exact_q_pi, exact_q_star, table_qmodel
from tests_helpers import EndingParams as Params

from dcjax import policy_evaluation as pe
from dcjax.networks import QModel


def policy(key, obs):
    return jax.random.choice(key, A, p=jnp.asarray(PI, jnp.float32)[jnp.argmax(obs)])


def table() -> QModel:
    return table_qmodel(S, A)


CONFIG = pe.EvaluationConfig(
    total_samples=64_000,
    num_envs=16,
    buffer_size=20_000,
    batch_size=64,
    train_freq=4,
    train_start=1_000,
    target_update=400,
    discount=GAMMA,
    lr=0.01,
    explore=0.3,
    max_grad_norm=float("inf"),
    huber_delta=100.0,  # a table: plain squared TD, no clipping of large errors
    snapshot_every=16_000,
)
# Measured (keys of seeds 0-2): max |error| 0.060, 0.060, 0.077 against the exact Q^pi, whose
# entries lie in [1.0, 2.0]; Q* is 0.50 away and the Q^pi that ignores terminations 3.53. The
# learner mutated to a max target ended 0.53-0.59 away, to ignore terminations 3.52.
TOLERANCE = 0.12


@pytest.fixture(scope="module")
def td_estimates():
    run = pe.make_policy_evaluation(CONFIG, EndingMDP(), table(), Params(), policy).run
    params, metrics = jax.jit(jax.vmap(run))(jax.random.split(jax.random.key(0), 3))
    return np.asarray(params["table"])[:, -1], metrics


def test_the_reference_tells_q_pi_from_its_mutants():
    q_pi = exact_q_pi()
    assert np.max(np.abs(exact_q_star() - q_pi)) > 3 * TOLERANCE  # a max target, not pi's
    assert np.max(np.abs(exact_q_pi(terminations=False) - q_pi)) > 3 * TOLERANCE


@pytest.mark.slow
def test_td_policy_evaluation_recovers_q_pi(td_estimates):
    tables, metrics = td_estimates
    errors = np.max(np.abs(tables - exact_q_pi()[None]), axis=(1, 2))
    assert np.all(errors < TOLERANCE), errors
    assert np.all(np.asarray(metrics["loss"]) > 0)  # it trained from the first segment on
    assert metrics["loss"].shape == (3, CONFIG.num_snapshots)


@pytest.mark.slow
def test_a_snapshot_is_the_shorter_run():
    """The parameters at 4000 samples of an 8000-sample run are the 4000-sample run's."""
    env, model, p = EndingMDP(), table(), Params()
    kw = dict(num_envs=8, train_start=200, target_update=400, discount=GAMMA, lr=0.01)
    long = pe.EvaluationConfig(total_samples=8_000, snapshot_every=4_000, **kw)
    short = pe.EvaluationConfig(total_samples=4_000, **kw)
    key = jax.random.key(1)
    a, _ = jax.jit(pe.make_policy_evaluation(long, env, model, p, policy).run)(key)
    b, _ = jax.jit(pe.make_policy_evaluation(short, env, model, p, policy).run)(key)
    assert a["table"].shape == (2, S, A) and b["table"].shape == (1, S, A)
    np.testing.assert_array_equal(np.asarray(a["table"][0]), np.asarray(b["table"][0]))
    assert not np.array_equal(np.asarray(a["table"][0]), np.asarray(a["table"][1]))


@pytest.mark.slow
def test_monte_carlo_q_matches_the_exact_values():
    env, params = EndingMDP(), Params()
    q_pi = exact_q_pi()
    for s in range(S):
        state = (jnp.int32(s), jnp.int32(0))
        obs = jax.nn.one_hot(s, S)
        key = jax.random.key(10 + s)
        mean, stderr = pe.monte_carlo_q(env, params, policy, key, state, obs, 4000, 120, GAMMA)
        # 120 steps: the chance of still running is below 0.95^120 ~ 0.2%, times |R| <= 1.
        z = np.abs(np.asarray(mean) - q_pi[s]) / np.asarray(stderr)
        assert np.all(z < 4.5), (s, mean, q_pi[s], stderr)


@pytest.mark.slow
def test_policy_evaluation_is_deterministic():
    cfg = pe.EvaluationConfig(total_samples=2_000, train_start=200, num_envs=8, discount=GAMMA)
    run = jax.jit(pe.make_policy_evaluation(cfg, EndingMDP(), table(), Params(), policy).run)
    a, _ = run(jax.random.key(5))
    b, _ = run(jax.random.key(5))
    np.testing.assert_array_equal(np.asarray(a["table"]), np.asarray(b["table"]))


@pytest.mark.parametrize(
    "field, value",
    [
        ("total_samples", 0),
        ("num_envs", 6),  # not a multiple of train_freq
        ("total_samples", 1_001),  # not a multiple of num_envs
        ("lr", float("nan")),
        ("lr", float("inf")),
        ("discount", 1.5),
        ("explore", float("nan")),
        ("explore", -0.1),
        ("max_grad_norm", 0.0),
        ("huber_delta", float("nan")),
        ("batch_size", True),
        ("snapshot_every", 300),  # does not divide total_samples
    ],
)
def test_config_refuses_bad_values_naming_the_field(field, value):
    kw = {"total_samples": 1_024, field: value}
    with pytest.raises(ValueError, match=field if field != "total_samples" or value else "total"):
        pe.EvaluationConfig(**kw)


def test_needs_a_discrete_action_space():
    class Boats(EndingMDP):
        def action_space(self, params):
            from envs_jax.core import MultiDiscrete

            return MultiDiscrete(2, 3)

    with pytest.raises(ValueError, match="Discrete"):
        pe.make_policy_evaluation(CONFIG, Boats(), table(), Params(), policy)
