"""The DQN learner: hand-computed targets and heads, a known-answer MDP, configuration errors,
determinism, sweeps (seeds, devices), chunked runs, checkpoints and resumption."""

from __future__ import annotations

import functools
import logging
import os
import subprocess
import sys
import textwrap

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
    table_qmodel,
)

from dcjax import checkpoint, devices, dqn, memory, parallel, run_log, sweep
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


def test_sweep_arguments_are_checked():
    trainer = _small_trainer(total=4000, chunk=2000)
    keys, hp = sweep.run_keys([0]), sweep.stack([dqn.HParams(lr=1e-3)])
    with pytest.raises(ValueError, match="checkpoint_every=0"):
        sweep.run(trainer, keys, hp, checkpoint_every=0, progress=False)
    with pytest.raises(ValueError, match="checkpoint_every=True"):
        sweep.run(trainer, keys, hp, checkpoint_every=True, progress=False)
    for bad in (-1.0, float("nan"), "60"):
        with pytest.raises(ValueError, match="checkpoint_seconds="):
            sweep.run(trainer, keys, hp, checkpoint_seconds=bad, progress=False)
    with pytest.raises(ValueError, match="stop_after=-1"):
        sweep.run(trainer, keys, hp, stop_after=-1, progress=False)
    with pytest.raises(ValueError, match="at least one seed"):
        sweep.run_keys([])
    with pytest.raises(ValueError, match="seeds=0"):
        sweep.grid(dqn.HParams(), 0)


def test_a_sweep_too_large_for_the_memory_left_is_refused_before_compiling(monkeypatch):
    trainer = _small_trainer(total=4000, chunk=2000)
    keys, hp = sweep.run_keys([0, 1, 2]), sweep.stack([dqn.HParams(lr=1e-3)] * 3)
    one = jax.eval_shape(trainer.init, keys[0], jax.tree.map(lambda x: x[0], hp))
    per_run = sum(np.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(one))
    assert per_run > 50_000  # mostly its replay buffer
    monkeypatch.setattr(parallel.Executor, "init", lambda *a: pytest.fail("started training"))
    monkeypatch.setattr(parallel.Executor, "train", lambda *a: pytest.fail("started training"))
    monkeypatch.setattr(memory, "available_memory", lambda: 2 * per_run)
    monkeypatch.delenv("DCJAX_MEMORY_CHECK", raising=False)
    for mode, runs in (("map", 3), ("vmap", parallel.padded_runs(3))):
        with pytest.raises(MemoryError, match=f"state of {runs} runs needs .* MB per run"):
            sweep.run(trainer, keys, hp, progress=False, mode=mode)
        with pytest.raises(MemoryError, match="fewer runs at a time"):
            sweep.train(trainer, keys, hp, mode=mode)
    monkeypatch.setenv("DCJAX_MEMORY_CHECK", "0")  # the user's choice: no check
    memory.check_memory(one, 10**6)
    monkeypatch.delenv("DCJAX_MEMORY_CHECK")
    with pytest.raises(MemoryError, match="DCJAX_MEMORY_CHECK=0"):
        memory.check_memory(one, 10**6)
    monkeypatch.setattr(memory, "available_memory", lambda: None)  # not Linux: no check
    memory.check_memory(one, 10**6)


def test_the_memory_left_is_the_kernels_estimate_capped_by_the_containers_limit(tmp_path):
    proc, cgroup = tmp_path / "proc", tmp_path / "cgroup"
    (proc / "self").mkdir(parents=True)
    (proc / "meminfo").write_text("MemTotal: 16000000 kB\nMemAvailable:    8000000 kB\n")
    (proc / "self" / "cgroup").write_text("0::/\n")
    cgroup.mkdir()
    assert memory.available_memory(proc, cgroup) == 8_192_000_000  # no limit readable
    (cgroup / "memory.max").write_text("max\n")
    (cgroup / "memory.current").write_text("1000\n")
    assert memory.available_memory(proc, cgroup) == 8_192_000_000  # v2, unlimited
    (cgroup / "memory.max").write_text("3000000000\n")
    assert memory.available_memory(proc, cgroup) == 3_000_000_000 - 1000  # v2 limit
    # The group's page cache (checkpoints just written) counts as free, its shared memory not
    (cgroup / "memory.current").write_text("2500000000\n")
    stat = "anon 400000000\nshmem 100000000\nactive_file 1500000000\ninactive_file 500000000\n"
    (cgroup / "memory.stat").write_text(stat)
    assert memory.available_memory(proc, cgroup) == 3_000_000_000 - 500_000_000
    # cgroup v1, the process in a nested group whose limit is lower than its parent's
    (proc / "self" / "cgroup").write_text("4:memory:/jobs/a\n1:cpu:/\nnot a cgroup line\n")
    (cgroup / "memory.max").unlink()
    nested = cgroup / "memory" / "jobs" / "a"
    nested.mkdir(parents=True)
    for where, limit in ((cgroup / "memory", 9_000_000_000), (nested, 2_000_000_000)):
        (where / "memory.limit_in_bytes").write_text(f"{limit}\n")
        (where / "memory.usage_in_bytes").write_text("700000000\n")
    (nested / "memory.stat").write_text("cache 300000000\ntotal_inactive_file 200000000\n")
    assert memory.available_memory(proc, cgroup) == 1_500_000_000
    (proc / "meminfo").unlink()
    assert memory.available_memory(proc, cgroup) == 1_500_000_000
    assert memory.available_memory(tmp_path / "none", tmp_path / "none") is None
    real = memory.available_memory()
    assert real is None or real > 0


def test_a_sweep_needs_one_row_of_hparams_per_key():
    # Refused before anything is compiled: three rows for two keys used to train two runs
    # and drop the third row silently.
    trainer = _small_trainer(total=4000, chunk=2000)
    keys, three = sweep.run_keys([0, 1]), sweep.stack([dqn.HParams(lr=1e-3)] * 3)
    for start in (
        lambda: sweep.run(trainer, keys, three, progress=False),
        lambda: sweep.train(trainer, keys, three),
        lambda: parallel.compile_ahead(trainer, keys, three),
    ):
        with pytest.raises(ValueError, match=r"hparams\.lr has shape \(3,\).* of 2, one row"):
            start()
    with pytest.raises(ValueError, match=r"hparams\.lr has shape \(\)"):
        sweep.run(trainer, keys[:1], dqn.HParams(lr=1e-3), progress=False)  # not stacked
    with pytest.raises(ValueError, match="keys of shape"):
        sweep.train(trainer, keys[0], three)


# --------------------------------------------------------------------------------------------
# Known answer: DQN finds Q* of the small MDP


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


@functools.cache
def _small_trainer(total=4000, chunk=2000, keep_best=False):
    """A small MLP on the tabular MDP: quick to compile, and its runs depend on every source
    of randomness (initialisation, exploration, transitions, replay sampling).

    Cached, so that the tests of one worker share its compiled programs (``sweep`` caches
    them by trainer); ``_small_trainer.__wrapped__`` builds a new one."""
    env, params = TabularMDP(), ChainParams()
    cfg = small_config(total_samples=total, eval_every=chunk, train_start=500, keep_best=keep_best)
    return dqn.make_train(cfg, env, mlp_qmodel(jnp.zeros(N_STATES), N_ACTIONS, (8,)), params)


def test_seeds_differ_and_a_run_is_the_same_alone_or_in_a_sweep():
    trainer = _small_trainer()
    seeds, hp, _ = sweep.grid(dqn.HParams(exploration_fraction=0.2, eps_end=0.05), 3, lr=[1e-3])
    state, metrics = sweep.train(trainer, sweep.run_keys(seeds), hp)
    params = np.asarray(state.params)
    assert not np.array_equal(params[0], params[1]) and not np.array_equal(params[1], params[2])
    one = dqn.HParams(lr=1e-3, exploration_fraction=0.2, eps_end=0.05)
    alone, _ = sweep.train(trainer, sweep.run_keys([2]), sweep.stack([one]))
    np.testing.assert_array_equal(np.asarray(alone.params)[0], params[2])
    plain, _ = jax.jit(trainer.train)(sweep.run_keys([2])[0], one)
    np.testing.assert_array_equal(np.asarray(plain.params), params[2])
    # Different hyperparameters inside one sweep: each run uses its own learning rate.
    seeds2, hp2, settings = sweep.grid(dqn.HParams(), 1, lr=[1e-3, 1e-2])
    state2, _ = sweep.train(trainer, sweep.run_keys(seeds2), hp2)
    assert settings == [{"lr": 1e-3, "seed": 0}, {"lr": 1e-2, "seed": 0}]
    assert not np.array_equal(np.asarray(state2.params)[0], np.asarray(state2.params)[1])


def test_a_vmapped_run_is_the_same_in_any_sweep_of_two_or_more_runs():
    # In vmap mode a seed's result does not depend on how many runs share its device (from
    # two up) or on its place among them: adding seeds to a sweep leaves the others' results
    # as they were. (One run per device rounds differently, like neither mode; not pinned.)
    trainer = _small_trainer(total=2000, chunk=2000)
    hp = dqn.HParams(lr=1e-3, exploration_fraction=0.2, eps_end=0.05)
    pair, _ = sweep.train(trainer, sweep.run_keys([0, 1]), sweep.stack([hp] * 2), mode="vmap")
    triple, _ = sweep.train(trainer, sweep.run_keys([2, 1, 0]), sweep.stack([hp] * 3), mode="vmap")
    pair, triple = np.asarray(pair.params), np.asarray(triple.params)
    np.testing.assert_array_equal(pair[0], triple[2])
    np.testing.assert_array_equal(pair[1], triple[1])
    assert not np.array_equal(triple[0], triple[1])


def test_chunked_run_equals_one_program_and_resumes_identically(tmp_path):
    trainer = _small_trainer(total=8000, chunk=2000)
    seeds, hp, settings = sweep.grid(dqn.HParams(lr=1e-3), 2)
    keys = sweep.run_keys(seeds)
    whole, whole_metrics = sweep.train(trainer, keys, hp)
    res = sweep.run(trainer, keys, hp, settings=settings, progress=False)
    np.testing.assert_array_equal(np.asarray(res.state.params), np.asarray(whole.params))
    np.testing.assert_array_equal(res.metrics["eval_score"], whole_metrics["eval_score"])
    # Interrupted after one chunk, then resumed from the checkpoint.
    ck, log = tmp_path / "state.npz", tmp_path / "metrics.csv"
    part = sweep.run(
        trainer,
        keys,
        hp,
        settings=settings,
        checkpoint_path=ck,
        csv_path=log,
        stop_after=1,
        progress=False,
    )
    assert part.metrics["eval_score"].shape == (2, 1)
    resumed = sweep.run(
        trainer, keys, hp, settings=settings, checkpoint_path=ck, csv_path=log, progress=False
    )
    assert resumed.resumed_from_chunk == 1
    np.testing.assert_array_equal(np.asarray(resumed.state.params), np.asarray(whole.params))
    np.testing.assert_allclose(resumed.metrics["eval_score"], whole_metrics["eval_score"])
    lines = log.read_text().splitlines()
    assert len(lines) == 1 + 2 * 4 and lines[0].startswith("run,seed,chunk,")


def test_keep_best_keeps_the_best_evaluations_parameters_and_changes_nothing_else(tmp_path):
    plain, kept = _small_trainer(total=8000), _small_trainer(total=8000, keep_best=True)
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


def test_state_checkpoints_come_by_chunks_or_by_time(tmp_path, monkeypatch):
    trainer = _small_trainer(total=8000, chunk=2000)  # four chunks
    keys, hp = sweep.run_keys([0]), sweep.stack([dqn.HParams(lr=1e-3)])
    clock = [0.0]  # seconds that training (and saving) take, as the schedule sees them
    took = {"chunk": 0.0, "save": 0.0}
    saved: list[int] = []
    real_save, real_chunk = checkpoint.save, parallel.Executor.chunk

    def timed_save(path, tree, config=None):
        saved.append(config["chunk"])
        clock[0] += took["save"]
        return real_save(path, tree, config)

    def timed_chunk(self, state, hparams):
        clock[0] += took["chunk"]
        return real_chunk(self, state, hparams)

    monkeypatch.setattr(checkpoint, "save", timed_save)
    monkeypatch.setattr(parallel.Executor, "chunk", timed_chunk)
    monkeypatch.setattr(sweep, "_now", lambda: clock[0])
    for kwargs, chunk_s, save_s, chunks in (
        ({"checkpoint_every": 3}, 100.0, 0.0, [3, 4]),
        ({}, 1.0, 0.0, [4]),  # the default, once a minute, and after the last chunk
        ({}, 70.0, 0.0, [1, 2, 3, 4]),
        ({}, 40.0, 0.0, [2, 4]),
        ({}, 70.0, 10.0, [1, 3, 4]),  # saving took 10 s: the next one waits 90 s
        ({"checkpoint_seconds": 0.0, "stop_after": 2}, 1.0, 0.0, [1, 2]),
        ({"checkpoint_every": 2, "save_last": False}, 1.0, 0.0, [2]),
        ({"save_last": False, "stop_after": 3}, 1.0, 0.0, [3]),  # interrupted: saved
    ):
        took.update(chunk=chunk_s, save=save_s)
        saved.clear()
        ck = tmp_path / f"ck_{chunk_s}_{save_s}_{sorted(kwargs)}.npz"
        sweep.run(trainer, keys, hp, checkpoint_path=ck, progress=False, **kwargs)
        assert saved == chunks, (kwargs, chunk_s, save_s)
        assert [p.name for p in tmp_path.iterdir() if p.suffix == ".tmp"] == []


def test_results_files_are_written_whole_with_the_umasks_permissions(tmp_path):
    from experiments.common import write_json

    old = os.umask(0o027)
    try:
        checkpoint.save(tmp_path / "ck.npz", {"w": jnp.ones(3)}, {"a": 1})
        write_json(tmp_path / "r.json", {"a": 1})
        run_log.write_csv(tmp_path / "m.csv", {"loss": np.ones((1, 2))}, [{}])
    finally:
        os.umask(old)
    for name in ("ck.npz", "r.json", "m.csv"):  # mkstemp's own would be 0o600
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o640, name
    # Interrupted in the middle (a full disk, Ctrl-C): the old file stays, no temporary file.
    with pytest.raises(KeyboardInterrupt):
        with checkpoint.atomic_file(tmp_path / "r.json", "w") as f:
            f.write("{half")
            raise KeyboardInterrupt
    assert (tmp_path / "r.json").read_text() == '{\n  "a": 1\n}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.npz", "m.csv", "r.json"]


@pytest.mark.parametrize("mode", parallel.MODES)
def test_compile_ahead_compiles_what_run_then_uses(caplog, mode):
    trainer = _small_trainer.__wrapped__(total=4000, chunk=2000)  # compiled by no other test
    seeds, hp, settings = sweep.grid(dqn.HParams(lr=1e-3), 2)
    keys = sweep.run_keys(seeds)
    placeholder = sweep.stack([dqn.HParams(lr=0.5)] * 2)  # only the shapes matter
    parallel.compile_ahead(trainer, keys, placeholder, mode=mode).result()
    with jax.log_compiles(), caplog.at_level(logging.WARNING):
        res = sweep.run(trainer, keys, hp, settings=settings, progress=False, mode=mode)
    compiled = [r.getMessage() for r in caplog.records if "XLA compilation" in r.getMessage()]
    assert not [m for m in compiled if "jit(chunk)" in m or "jit(init)" in m], compiled
    assert res.metrics["eval_score"].shape == (2, 2)
    assert np.all(np.isfinite(np.asarray(res.state.params)))
    with pytest.raises(ValueError, match="mode="):
        parallel.compile_ahead(trainer, keys, hp, mode="pmap")


def test_checkpoint_refuses_a_different_architecture(tmp_path):
    small = mlp_qmodel(jnp.zeros(4), 3, (8,))
    big = mlp_qmodel(jnp.zeros(4), 3, (16,))
    path = checkpoint.save(tmp_path / "net.npz", small.init(jax.random.key(0)), {"hidden": [8]})
    restored, config = checkpoint.restore(path, small.init(jax.random.key(1)))
    assert config == {"hidden": [8]}
    np.testing.assert_array_equal(
        np.asarray(restored["params"]["MLP_0"]["Dense_0"]["kernel"]),
        np.asarray(small.init(jax.random.key(0))["params"]["MLP_0"]["Dense_0"]["kernel"]),
    )
    with pytest.raises(
        ValueError,
        match=r"Dense_0/kernel: stored float32\[4, 8\], expected "
        r"float32\[4, 16\]",
    ):
        checkpoint.restore(path, big.init(jax.random.key(0)))
    with pytest.raises(FileNotFoundError):
        checkpoint.restore(tmp_path / "missing.npz", small.init(jax.random.key(0)))


def test_a_file_that_is_not_a_checkpoint_is_named_in_the_error(tmp_path):
    good = checkpoint.save(tmp_path / "net.npz", {"w": jnp.ones(3)}, {"hidden": [8]})
    (tmp_path / "truncated.npz").write_bytes(good.read_bytes()[:200])
    np.savez(tmp_path / "other.npz", w=np.ones(3))  # another program's arrays, no record
    (tmp_path / "text.npz").write_text("not an archive")
    restore = lambda p: checkpoint.restore(p, {"w": jnp.ones(3)})
    for name in ("truncated", "other", "text"):
        for load in (checkpoint.read_config, restore):
            with pytest.raises(ValueError, match=rf"{name}\.npz is not a readable dcjax"):
                load(tmp_path / f"{name}.npz")
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        checkpoint.read_config(tmp_path / "missing.npz")
    (tmp_path / "checkpoints").mkdir()  # the folder given instead of one of its files
    with pytest.raises(ValueError, match="checkpoints is a directory, not a dcjax checkpoint"):
        checkpoint.read_config(tmp_path / "checkpoints")
    assert checkpoint.read_config(good) == {"hidden": [8]}


def _run_ok(script: str, timeout: int) -> None:
    """Run ``script`` in a fresh interpreter (its own JAX devices) from the project root;
    it must print ok."""
    out = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        cwd=os.path.dirname(os.path.dirname(__file__)),
        timeout=timeout,
    )
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-3000:]


def test_sweep_sharded_over_two_devices_equals_one_device(tmp_path):
    # Three runs on two CPU devices: padded to four (two per device), the copy dropped. A
    # checkpoint written there resumes here, on one device, to the same result.
    script = textwrap.dedent(
        f"""
        import jax, numpy as np
        from dcjax import devices, dqn, parallel, sweep
        assert devices.use_cpu_cores(2) == 2
        import sys; sys.path.insert(0, "tests")
        from test_dqn import _small_trainer
        trainer = _small_trainer(total=4000, chunk=2000)
        seeds, hp, _ = sweep.grid(dqn.HParams(lr=1e-3), 3)
        keys = sweep.run_keys(seeds)
        assert parallel.padded_runs(3) == 4
        state, metrics = sweep.train(trainer, keys, hp)
        assert np.asarray(state.params).shape[0] == 3 and metrics["loss"].shape[0] == 3
        one = jax.devices()[0]
        for i in range(3):  # each run alone on one device
            hp_i = jax.tree.map(lambda x: x[i], hp)
            alone, _ = jax.jit(trainer.train, device=one)(keys[i], hp_i)
            np.testing.assert_array_equal(np.asarray(state.params)[i], np.asarray(alone.params))
        vec, _ = sweep.train(trainer, keys, hp, mode="vmap")
        # vmap: each device vectorises its two runs, as one device vectorising the same two
        pair = jax.tree.map(lambda x: x[:2], (keys, hp))
        two, _ = jax.jit(jax.vmap(trainer.train), device=one)(*pair)
        np.testing.assert_array_equal(np.asarray(vec.params)[:2], np.asarray(two.params))
        part = sweep.run(trainer, keys, hp, checkpoint_path=r"{tmp_path / "ck.npz"}",
                         stop_after=1, progress=False)
        np.save(r"{tmp_path / "params.npy"}", np.asarray(state.params))
        print("ok")
        """
    )
    _run_ok(script, timeout=600)
    trainer = _small_trainer(total=4000, chunk=2000)
    seeds, hp, _ = sweep.grid(dqn.HParams(lr=1e-3), 3)
    resumed = sweep.run(
        trainer, sweep.run_keys(seeds), hp, checkpoint_path=tmp_path / "ck.npz", progress=False
    )
    assert resumed.resumed_from_chunk == 1
    expect = np.load(tmp_path / "params.npy")
    np.testing.assert_array_equal(np.asarray(resumed.state.params), expect)
    with pytest.raises(ValueError, match="count"):
        devices.use_cpu_cores(0)
    with pytest.warns(UserWarning, match="before the first JAX computation"):
        assert devices.use_cpu_cores(3) == 1  # JAX already runs here: nothing changes
    assert len(jax.devices()) == 1


def test_the_commands_device_setting(monkeypatch):
    from experiments.common import use_all_cores

    monkeypatch.setenv("DCJAX_CPU_DEVICES", "1")
    assert use_all_cores() == 1
    monkeypatch.setenv("DCJAX_CPU_DEVICES", "two")
    with pytest.raises(SystemExit, match="DCJAX_CPU_DEVICES"):
        use_all_cores()
    monkeypatch.setenv("DCJAX_CPU_DEVICES", "1")
    monkeypatch.setenv("DCJAX_CPU_THREADS", "0")
    with pytest.raises(SystemExit, match="DCJAX_CPU_THREADS"):
        use_all_cores()
    monkeypatch.setenv("DCJAX_CPU_THREADS", "1")
    with pytest.warns(UserWarning, match="threads=1"):  # too late here: JAX runs already
        assert use_all_cores() == 1
    with pytest.raises(ValueError, match="threads"):
        devices.use_cpu_cores(1, threads=0)
    with pytest.raises(ValueError, match="unroll_threshold"):
        devices.use_cpu_cores(1, unroll_threshold=-1)
    monkeypatch.setenv("DCJAX_UNROLL_THRESHOLD", "-3")
    with pytest.raises(SystemExit, match="DCJAX_UNROLL_THRESHOLD"):
        use_all_cores()
    monkeypatch.setenv("DCJAX_UNROLL_THRESHOLD", "50")
    monkeypatch.delenv("DCJAX_CPU_THREADS")
    with pytest.warns(UserWarning, match="unroll_threshold=50"):  # too late here as well
        assert use_all_cores() == 1
    monkeypatch.delenv("DCJAX_UNROLL_THRESHOLD")
    monkeypatch.setenv("PJRT_NPROC", "3")  # what XLA reads, as the benchmark reports it
    assert devices.cpu_threads() == 3
    monkeypatch.delenv("PJRT_NPROC")
    monkeypatch.delenv("NPROC", raising=False)
    assert devices.cpu_threads() == os.cpu_count()


def test_the_thread_setting_reaches_xla_before_it_starts():
    script = textwrap.dedent(
        """
        import os, warnings
        warnings.simplefilter("error")
        os.environ.pop("PJRT_NPROC", None)
        os.environ.pop("XLA_FLAGS", None)  # as set for this test process (conftest.py)
        from dcjax import devices
        assert devices.use_cpu_cores(1, threads=1) == 1
        assert os.environ["PJRT_NPROC"] == "1"
        assert "--xla_cpu_enable_fast_min_max=true" in os.environ["XLA_FLAGS"].split()
        unroll = "--xla_backend_extra_options=-unroll-threshold=50"
        assert unroll not in os.environ["XLA_FLAGS"].split()
        import jax, jax.numpy as jnp
        assert float(jnp.arange(4.0).sum()) == 6.0
        # Long reductions stay one reduce (XLA would split them into a reduce-window tree).
        hlo = jax.jit(jnp.sum).lower(jnp.ones(1000)).compile().as_text()
        assert "reduce-window" not in hlo
        # Reductions are XLA's own, not YNNPACK fusions (products still go to YNNPACK).
        hlo = jax.jit(lambda x: (x * x - 3.0).sum()).lower(jnp.ones((2048, 10))).compile()
        assert "ynn" not in hlo.as_text()
        print("ok")
        """
    )
    _run_ok(script, timeout=120)
    kept = script.replace("threads=1)", "threads=1, tree_reductions=True)")
    _run_ok(kept.replace('"reduce-window" not in hlo', '"reduce-window" in hlo'), timeout=120)
    ynn = script.replace("threads=1)", "threads=1, ynn_reductions=True)")
    _run_ok(ynn.replace('"ynn" not in hlo.as_text()', '"ynn" in hlo.as_text()'), timeout=120)
    short = script.replace("threads=1)", "threads=1, unroll_threshold=50)")
    _run_ok(short.replace("assert unroll not in", "assert unroll in"), timeout=120)


def test_a_backend_option_is_added_unless_the_user_set_it():
    add = lambda flags: devices._with_backend_option(flags, "-k", "5")
    assert add("") == "--xla_backend_extra_options=-k=5"
    assert add("--b=1") == "--b=1 --xla_backend_extra_options=-k=5"
    assert add("--xla_backend_extra_options=-j=1 --b=1") == (
        "--xla_backend_extra_options=-j=1,-k=5 --b=1"
    )
    assert add("--xla_backend_extra_options=-j,-k=7") == "--xla_backend_extra_options=-j,-k=7"
    assert add("--xla_backend_extra_options=") == "--xla_backend_extra_options=-k=5"


def test_disabling_an_xla_pass_keeps_the_users_flags():
    add = devices._with_disabled_pass
    assert add("", "p") == "--xla_disable_hlo_passes=p"
    assert add("--xla_force_host_platform_device_count=2", "p") == (
        "--xla_force_host_platform_device_count=2 --xla_disable_hlo_passes=p"
    )
    assert add("--xla_disable_hlo_passes=q --x=1", "p") == "--xla_disable_hlo_passes=q,p --x=1"
    assert add("--xla_disable_hlo_passes=p", "p") == "--xla_disable_hlo_passes=p"


def test_an_xla_flag_is_added_unless_the_user_set_it():
    add = devices._with_flag
    assert add("", "--a=true") == "--a=true"
    assert add("--b=1", "--a=true") == "--b=1 --a=true"
    assert add("--a=false --b=1", "--a=true") == "--a=false --b=1"
    assert add("--ab=1", "--a=true") == "--ab=1 --a=true"


def test_a_diverged_run_is_reported():
    trainer = _small_trainer(total=4000, chunk=2000)
    seeds, hp, _ = sweep.grid(dqn.HParams(), 1, lr=[1e-3, 1e30])
    with pytest.warns(RuntimeWarning, match=r"run\(s\) \[1\] have non-finite parameters"):
        res = sweep.run(trainer, sweep.run_keys(seeds), hp, progress=False)
    np.testing.assert_array_equal(res.metrics["params_finite"][0], [1.0, 1.0])
    assert res.metrics["params_finite"][1, -1] == 0.0


def test_a_shorter_budget_in_a_longer_program_is_the_shorter_run():
    """``schedule_samples`` + ``num_chunks``: the budget study runs every budget in one
    compiled program; a run of B samples there equals a program built for B samples."""
    hp = dqn.HParams(lr=1e-3, exploration_fraction=0.5, eps_end=0.05)
    seeds = [0, 1]
    keys = sweep.run_keys(seeds)
    short = sweep.run(_small_trainer(total=4000), keys, sweep.stack([hp] * 2), progress=False)
    long_trainer = _small_trainer(total=8000)
    hp_b = sweep.stack([hp.replace(schedule_samples=4000.0)] * 2)
    part = sweep.run(long_trainer, keys, hp_b, progress=False, num_chunks=2)
    np.testing.assert_array_equal(np.asarray(part.state.params), np.asarray(short.state.params))
    np.testing.assert_array_equal(part.metrics["epsilon"], short.metrics["epsilon"])
    np.testing.assert_array_equal(part.metrics["eval_score"], short.metrics["eval_score"])
    # The compiled chunk is shared: the same trainer's program is not built again.
    for mode in parallel.MODES:
        ex = parallel.Executor(long_trainer, 2, mode)
        assert ex._chunk is parallel.Executor(long_trainer, 2, mode)._chunk
    with pytest.raises(ValueError, match="num_chunks"):
        sweep.run(long_trainer, keys, hp_b, progress=False, num_chunks=0)
    with pytest.raises(ValueError, match="schedule_samples"):
        dqn.HParams(schedule_samples=-1.0).check()


def test_sweep_result_select_keeps_the_chosen_runs_in_order():
    state = {"params": jnp.arange(12.0).reshape(4, 3), "step": jnp.arange(4)}
    res = sweep.SweepResult(
        state=state, metrics={"score": np.arange(8.0).reshape(4, 2)}, wall_time_s=1.5
    )
    part = res.select([2, 0])
    np.testing.assert_array_equal(np.asarray(part.state["params"]), [[6, 7, 8], [0, 1, 2]])
    np.testing.assert_array_equal(np.asarray(part.state["step"]), [2, 0])
    np.testing.assert_array_equal(part.final("score"), [5.0, 1.0])
    assert part.wall_time_s == 1.5


def test_unrolled_threefry_gives_the_same_bits():
    script = textwrap.dedent(
        """
        import jax, numpy as np
        def draw(k):
            split = jax.random.key_data(jax.random.split(k, 5))
            return jax.random.bits(k, (1000,)), split, jax.random.normal(k, (3,))
        key = jax.random.key(7)
        rolled = [np.asarray(x) for x in jax.jit(draw)(key)]
        assert " while(" in jax.jit(draw).lower(key).compile().as_text()
        from dcjax import devices
        assert devices.unroll_threefry_on_cpu()
        again = lambda k: draw(k)  # a new function: traced and lowered anew
        assert " while(" not in jax.jit(again).lower(key).compile().as_text()
        for a, b in zip(rolled, jax.jit(again)(key)):
            np.testing.assert_array_equal(a, np.asarray(b))
        print("ok")
        """
    )
    _run_ok(script, timeout=120)
