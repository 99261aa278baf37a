"""The DQN learner: hand-computed targets and heads, known-answer MDPs (one whose episodes
terminate), configuration errors, the update-to-sample ratio and keep-best snapshots. The
sweep, device, memory and checkpoint tests are in their modules' files."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests_helpers import (
    N_ACTIONS,
    N_STATES,
    ChainParams,
    TabularMDP,
    optimal_q,
    small_config,
    small_trainer,
    table_qmodel,
)

from dcjax import dqn, parallel, sweep
from dcjax.networks import QNetwork, dueling, mlp_qmodel, relu

# --------------------------------------------------------------------------------------------
# Hand-computed pieces


def test_double_dqn_target_by_hand():
    online = jnp.array([[3.0, 1.0]])  # online argmax: action 0
    target = jnp.array([[10.0, 20.0]])
    r, done = jnp.array([1.0]), jnp.array([0.0])
    assert float(dqn.td_target(r, done, online, target, 0.5, double=True)[0]) == 6.0
    assert float(dqn.td_target(r, done, online, target, 0.5, double=False)[0]) == 11.0
    assert float(dqn.td_target(r, jnp.array([1.0]), online, target, 0.5, True)[0]) == 1.0
    # Per-agent values (batch 1, 2 agents, 2 actions): a shared reward broadcasts, a per-agent
    # reward applies to its agent.
    online2 = jnp.array([[[3.0, 1.0], [0.0, 5.0]]])
    target2 = jnp.array([[[10.0, 20.0], [30.0, 40.0]]])
    shared = dqn.td_target(jnp.array([1.0]), done, online2, target2, 0.5, True)
    np.testing.assert_allclose(np.asarray(shared), [[6.0, 21.0]])
    own = dqn.td_target(jnp.array([[1.0, 2.0]]), done, online2, target2, 0.5, True)
    np.testing.assert_allclose(np.asarray(own), [[6.0, 22.0]])


@pytest.mark.slow
def test_dueling_aggregation_by_hand():
    q = dueling(jnp.array([2.0]), jnp.array([1.0, 2.0, 6.0]))
    np.testing.assert_allclose(np.asarray(q), [0.0, 1.0, 5.0])  # 2 + A - mean(A) = 2 + A - 3
    net = QNetwork(hidden=(8,), n_actions=3, dueling=True)
    params = net.init(jax.random.key(0), jnp.ones(5))
    out = net.apply(params, jnp.ones(5))
    x = jax.nn.relu(
        jnp.ones(5) @ params["params"]["MLP_0"]["Dense_0"]["kernel"]
        + params["params"]["MLP_0"]["Dense_0"]["bias"]
    )
    value = x @ params["params"]["Dense_1"]["kernel"] + params["params"]["Dense_1"]["bias"]
    assert float(jnp.mean(out)) == pytest.approx(float(value[0]), abs=1e-6)
    heads = QNetwork(hidden=(8,), n_actions=4, heads=(3,)).init(jax.random.key(0), jnp.ones(5))
    assert QNetwork(hidden=(8,), n_actions=4, heads=(3,)).apply(heads, jnp.ones(5)).shape == (3, 4)


def test_relu_is_jax_relu_in_values_and_gradient():
    """The networks' select-based ReLU: jax.nn.relu's values (the sign of zero included) and
    gradient for every non-NaN input."""
    x = jnp.array([-jnp.inf, -3.0, -1e-38, -0.0, 0.0, 1e-38, 2.5, jnp.inf], jnp.float32)
    ours, theirs = np.asarray(jax.jit(relu)(x)), np.asarray(jax.jit(jax.nn.relu)(x))
    np.testing.assert_array_equal(ours, theirs)
    np.testing.assert_array_equal(np.signbit(ours), np.signbit(theirs))
    grad = lambda f: np.asarray(jax.jit(jax.vmap(jax.grad(f)))(x))
    np.testing.assert_array_equal(grad(relu), grad(jax.nn.relu))


def test_select_and_epsilon_schedule():
    q = jnp.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    np.testing.assert_array_equal(np.asarray(dqn.select(q, jnp.array([2, 0]))), [3.0, 4.0])
    cfg = small_config(total_samples=10_000, eval_every=2000)
    hp = dqn.HParams(exploration_fraction=0.5, eps_end=0.1)
    eps = [float(dqn.epsilon(jnp.float32(s), cfg, hp)) for s in (0, 2500, 5000, 9000)]
    np.testing.assert_allclose(eps, [1.0, 0.55, 0.1, 0.1], rtol=1e-6)


@pytest.mark.parametrize(
    "overrides, field",
    [
        (dict(total_samples=0), "total_samples"),
        (dict(num_envs=6), "num_envs"),  # neither divides train_freq = 4
        (dict(eval_every=2004), "eval_every"),
        (dict(total_samples=5000), "total_samples"),
        (dict(discount=1.5), "discount"),
        (dict(per_alpha=-0.1), "per_alpha"),
        (dict(buffer_size=4), "buffer_size"),
        (dict(batch_size=0), "batch_size"),
        (dict(loss="l1"), "loss"),
        (dict(discount=float("nan")), "discount"),
        (dict(per_alpha=float("nan")), "per_alpha"),
        (dict(per_eps=float("inf")), "per_eps"),
        (dict(per_eps=float("nan")), "per_eps"),
        (dict(huber_delta=float("inf")), "huber_delta"),
        (dict(max_grad_norm=float("nan")), "max_grad_norm"),
        (dict(eps_start=float("nan")), "eps_start"),
    ],
)
def test_invalid_config_is_refused_before_compilation(overrides, field):
    with pytest.raises(ValueError, match=f"invalid {field}="):
        small_config(**overrides)


def test_the_losses_and_their_gradients():
    td = jnp.array([0.5, -2.0, 10.0])
    np.testing.assert_allclose(dqn.squared(td, 1.0), [0.125, 2.0, 50.0])
    np.testing.assert_allclose(dqn.huber(td, 1.0), [0.125, 1.5, 9.5])
    grad = jax.grad(lambda x: jnp.sum(dqn.LOSSES["squared"](x, 1.0)))(td)
    np.testing.assert_allclose(grad, td)  # the squared error's gradient is the TD error
    assert set(dqn.LOSSES) == {"huber", "squared"}


def test_invalid_hparams_are_refused():
    with pytest.raises(ValueError, match="exploration_fraction"):
        sweep.stack([dqn.HParams(exploration_fraction=1.5)])
    with pytest.raises(ValueError, match="lr"):
        sweep.stack([dqn.HParams(lr=0.0)])


@pytest.mark.parametrize(
    "field, value",
    [
        ("lr", float("nan")),
        ("lr", float("inf")),
        ("exploration_fraction", float("nan")),
        ("eps_end", float("nan")),
        ("schedule_samples", float("nan")),
        ("schedule_samples", float("inf")),
    ],
)
def test_non_finite_hparams_are_refused_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"invalid {field}="):
        sweep.stack([dqn.HParams(**{field: value})])


def test_a_non_finite_q_hyperparameter_or_frozen_network_is_refused():
    with pytest.raises(ValueError, match=r"invalid q\['w'\]"):
        sweep.stack([dqn.HParams(q={"w": float("nan")})])
    frozen = {"lo": {"kernel": jnp.array([1.0, jnp.inf])}, "w": 1.0}
    with pytest.raises(ValueError, match=r"q\['lo'\]\['kernel'\]"):
        sweep.stack([dqn.HParams(q=frozen)])
    max_grad_norm_inf = small_config(max_grad_norm=float("inf"))  # "no clipping" stays valid
    assert max_grad_norm_inf.max_grad_norm == float("inf")


def test_a_q_model_without_one_value_per_action_is_refused_before_compiling():
    env, params = TabularMDP(), ChainParams()
    cfg = small_config(total_samples=4000, eval_every=2000, train_start=500)
    short = mlp_qmodel(jnp.zeros(N_STATES), N_ACTIONS - 1, (8,))
    trainer = dqn.make_train(cfg, env, short, params)
    keys, hp = sweep.run_keys([0]), sweep.stack([dqn.HParams(lr=1e-3)])
    want = rf"shape \({N_ACTIONS - 1},\); the action space Discrete\(n={N_ACTIONS}\)"
    with pytest.raises(ValueError, match=want):
        sweep.run(trainer, keys, hp, progress=False)


# --------------------------------------------------------------------------------------------
# Known answer: DQN finds Q* of the small MDP


@pytest.mark.slow
@pytest.mark.parametrize("prioritized", [False, True])
def test_dqn_converges_to_the_optimal_q_of_a_small_mdp(prioritized):
    env, params = TabularMDP(), ChainParams()
    cfg = small_config(
        total_samples=24_000,
        eval_every=12_000,
        prioritized=prioritized,
        target_update=400,
        double=True,
    )
    trainer = dqn.make_train(cfg, env, table_qmodel(), params)
    # Uniformly random behaviour (epsilon 1 throughout): Q-learning is off-policy. At lr 3e-2
    # Adam's constant step left a jitter that failed this bound for some seeds; at 1e-2, seeds
    # 0-9 gave a largest error of 0.075 (uniform replay) and 0.13 (prioritized, whose fixed
    # importance exponent 0.4 leaves a bias of about -0.06).
    hp = dqn.HParams(lr=1e-2, exploration_fraction=0.0, eps_end=1.0)
    state, metrics = jax.jit(trainer.train)(jax.random.key(0), hp)
    table = np.asarray(state.params).reshape(N_STATES, N_ACTIONS)
    q_star = optimal_q()
    # Q* ranges over about 2.5 to 3.9 here.
    np.testing.assert_allclose(table, q_star, atol=0.15)
    np.testing.assert_array_equal(table.argmax(1), q_star.argmax(1))
    assert np.asarray(metrics["updates"]).sum() == (24_000 - 200) // 4 + 2  # warm-up excluded


@pytest.mark.slow
def test_dqn_learns_q_star_where_episodes_terminate():
    """An MDP whose (s, a) end the episode with probability 0.05-0.4: its Q* is about 3 from
    the Q* of a learner that ignores terminations, and DQN must find the first.

    The squared loss (a Huber delta above every TD error): with the default delta of 1 the
    target here is bimodal (r alone when the episode ends, r + 0.9 Q(s') ~ r + 2 when it goes
    on), and the Huber M-estimate sits above its mean (measured: +1.3 on average). That is a
    property of the Huber loss, not of the terminations, so it stays out of this test."""
    from tests_helpers import (
        ENDING_A,
        ENDING_GAMMA,
        ENDING_S,
        EndingMDP,
        EndingParams,
        exact_q_star,
    )

    q_star, ignored = exact_q_star(), exact_q_star(terminations=False)
    tolerance = 0.35
    assert np.min(np.abs(q_star - ignored)) > 5 * tolerance
    cfg = small_config(
        total_samples=48_000,
        eval_every=16_000,
        prioritized=False,
        target_update=400,
        discount=ENDING_GAMMA,
        batch_size=64,
        huber_delta=10.0,
    )
    trainer = dqn.make_train(cfg, EndingMDP(), table_qmodel(ENDING_S, ENDING_A), EndingParams())
    hp = dqn.HParams(lr=4e-3, exploration_fraction=0.0, eps_end=1.0)  # uniform behaviour
    state, _ = jax.jit(trainer.train)(jax.random.key(1), hp)
    learned = np.asarray(state.params).reshape(ENDING_S, ENDING_A)
    # Measured (keys 0-2): largest errors 0.17, 0.08, 0.22, Q* in [1.34, 2.50].
    np.testing.assert_allclose(learned, q_star, atol=tolerance)


@pytest.mark.slow
def test_update_to_sample_ratio_does_not_depend_on_num_envs():
    env, params = TabularMDP(), ChainParams()
    hp = dqn.HParams(lr=1e-2, exploration_fraction=0.0, eps_end=1.0)
    counts = {}
    for n in (1, 4, 16):
        cfg = small_config(total_samples=4096, eval_every=2048, num_envs=n, train_start=0)
        trainer = dqn.make_train(cfg, env, table_qmodel(), params)
        state, metrics = jax.jit(trainer.train)(jax.random.key(0), hp)
        counts[n] = int(state.updates)
    assert set(counts.values()) == {4096 // 4}, counts


# --------------------------------------------------------------------------------------------
# Determinism, sweeps, chunks, checkpoints


@pytest.mark.slow
def test_keep_best_keeps_the_best_evaluations_parameters_and_changes_nothing_else(tmp_path):
    plain, kept = small_trainer(total=8000), small_trainer(total=8000, keep_best=True)
    seeds, hp, settings = sweep.grid(dqn.HParams(lr=3e-3, exploration_fraction=0.2), 2)
    keys = sweep.run_keys(seeds)
    ref = sweep.run(plain, keys, hp, settings=settings, progress=False)
    # Chunk by chunk, to know every evaluation's parameters; interrupted and resumed on the way.
    ck = tmp_path / "state.npz"
    sweep.run(kept, keys, hp, settings=settings, checkpoint_path=ck, stop_after=2, progress=False)
    res = sweep.run(kept, keys, hp, settings=settings, checkpoint_path=ck, progress=False)
    assert res.resumed_from_chunk == 2
    np.testing.assert_array_equal(np.asarray(res.state.params), np.asarray(ref.state.params))
    for name, values in ref.metrics.items():
        np.testing.assert_array_equal(res.metrics[name], values)
    scores = res.metrics["eval_score"]
    best = [len(s) - 1 - int(np.argmax(s[::-1])) for s in scores]  # the latest among ties
    assert best[1] < 3  # run 1 is best before its end: the test tells best from final
    for run in range(2):
        assert float(res.state.best.score[run]) == scores[run].max()
        assert int(res.state.best.samples[run]) == res.metrics["samples"][run, best[run]]
        running_max = np.maximum.accumulate(scores[run])
        np.testing.assert_array_equal(res.metrics["best_score"][run], running_max)
    # Run 1 again, chunk by chunk, with the programs the sweep compiled.
    hp1 = jax.tree.map(lambda x: x[1], hp)
    state = parallel._single(kept.init)(keys[1], hp1)
    for _ in range(best[1] + 1):
        state, _ = parallel._single(kept.chunk, True)(state, hp1)
    np.testing.assert_array_equal(np.asarray(res.state.best.params[1]), np.asarray(state.params))
    # The state of an interrupted run without the snapshot does not resume with it.
    plain_state = tmp_path / "plain_state.npz"
    sweep.run(plain, keys, hp, checkpoint_path=plain_state, stop_after=1, progress=False)
    with pytest.raises(ValueError, match=r"missing: best/params.*interrupted run with other"):
        sweep.run(kept, keys, hp, checkpoint_path=plain_state, progress=False)
    with pytest.raises(ValueError, match="invalid keep_best=1"):
        small_config(keep_best=1)
