"""dcjax.sweep: a resume refuses a state saved with other settings, naming the difference."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests_helpers import (
    N_ACTIONS,
    N_STATES,
    ChainParams,
    TabularMDP,
    small_config,
    small_trainer,
)

from dcjax import checkpoint, dqn, parallel, resume, sweep
from dcjax.networks import mlp_qmodel
from envs_jax.wrappers import GlobalReward


def _trainer(env_params=None, eval_params=None, **kw):
    cfg = small_config(total_samples=4000, eval_every=2000, train_start=500, **kw)
    return dqn.make_train(
        cfg, TabularMDP(), mlp_qmodel(jnp.zeros(N_STATES), N_ACTIONS, (8,)),
        env_params or ChainParams(), eval_params,
    )  # fmt: skip


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory):
    """The state of a two-run sweep stopped after its first chunk."""
    path = tmp_path_factory.mktemp("resume") / "state.npz"
    trainer = _trainer()
    seeds, hp, settings = sweep.grid(dqn.HParams(lr=1e-3), 2)
    sweep.run(
        trainer,
        sweep.run_keys(seeds),
        hp,
        settings=settings,
        checkpoint_path=path,
        stop_after=1,
        progress=False,
    )
    return path, trainer, seeds, settings


def _resume(path, trainer, seeds, hp, settings, **kw):
    return sweep.run(
        trainer, sweep.run_keys(seeds), hp, settings=settings, checkpoint_path=path,
        progress=False, stop_after=1, **kw,
    )  # fmt: skip


@pytest.mark.slow
def test_a_resume_with_another_learning_rate_is_refused(interrupted):
    path, trainer, seeds, settings = interrupted
    hp = sweep.stack([dqn.HParams(lr=3e-3)] * 2)
    with pytest.raises(ValueError, match=r"hparams\.lr differ.*mix two experiments|mix two"):
        _resume(path, trainer, seeds, hp, settings)


@pytest.mark.slow
def test_a_resume_with_other_seeds_is_refused(interrupted):
    path, trainer, _, settings = interrupted
    hp = sweep.stack([dqn.HParams(lr=1e-3)] * 2)
    with pytest.raises(ValueError, match="the seeds"):
        _resume(path, trainer, [7, 8], hp, settings)


@pytest.mark.slow
def test_a_resume_with_another_learner_config_is_refused(interrupted):
    path, _, seeds, settings = interrupted
    hp = sweep.stack([dqn.HParams(lr=1e-3)] * 2)
    with pytest.raises(ValueError, match=r"config\.target_update: saved 200, now 400"):
        _resume(path, _trainer(target_update=400), seeds, hp, settings)


@pytest.mark.slow
@pytest.mark.parametrize(
    "trainer, which",
    [
        (_trainer(env_params=ChainParams(horizon=20)), "training"),
        (_trainer(eval_params=ChainParams(horizon=20)), "evaluation"),
    ],
)
def test_a_resume_in_another_environment_is_refused(interrupted, trainer, which):
    path, _, seeds, settings = interrupted
    hp = sweep.stack([dqn.HParams(lr=1e-3)] * 2)
    with pytest.raises(
        ValueError, match=rf"the {which} environment: saved .*horizon=30.*now .*horizon=20"
    ):
        _resume(path, trainer, seeds, hp, settings)
    # A wrapper's setting is part of the environment too.
    assert (
        GlobalReward(TabularMDP(), "sum").describe()
        != GlobalReward(TabularMDP(), "mean").describe()
    )


@pytest.mark.slow
def test_a_resume_with_fewer_chunks_than_saved_is_refused(interrupted):
    path, trainer, seeds, settings = interrupted
    hp = sweep.stack([dqn.HParams(lr=1e-3)] * 2)
    with pytest.raises(ValueError, match="num_chunks"):
        _resume(path, trainer, seeds, hp, settings, num_chunks=1)


@pytest.mark.slow
def test_a_resume_with_the_same_settings_goes_on_and_a_new_code_version_is_reported(
    interrupted, monkeypatch
):
    path, trainer, seeds, settings = interrupted
    hp = sweep.stack([dqn.HParams(lr=1e-3)] * 2)
    monkeypatch.setattr(resume, "code_version", lambda: "another-commit")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = _resume(path, trainer, seeds, hp, settings, save_last=False)
    assert res.resumed_from_chunk == 1
    assert any("another-commit" in str(w.message) for w in caught)


def test_sweep_arguments_are_checked():
    trainer = small_trainer(total=4000, chunk=2000)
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


def test_a_sweep_needs_one_row_of_hparams_per_key():
    # Refused before anything is compiled: three rows for two keys used to train two runs
    # and drop the third row silently.
    trainer = small_trainer(total=4000, chunk=2000)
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


@pytest.mark.slow
def test_seeds_differ_and_a_run_is_the_same_alone_or_in_a_sweep():
    trainer = small_trainer()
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


@pytest.mark.slow
def test_a_vmapped_run_is_the_same_in_any_sweep_of_two_or_more_runs():
    # In vmap mode a seed's result does not depend on how many runs share its device (from
    # two up) or on its place among them: adding seeds to a sweep leaves the others' results
    # as they were. (One run per device rounds differently, like neither mode; not pinned.)
    trainer = small_trainer(total=2000, chunk=2000)
    hp = dqn.HParams(lr=1e-3, exploration_fraction=0.2, eps_end=0.05)
    pair, _ = sweep.train(trainer, sweep.run_keys([0, 1]), sweep.stack([hp] * 2), mode="vmap")
    triple, _ = sweep.train(trainer, sweep.run_keys([2, 1, 0]), sweep.stack([hp] * 3), mode="vmap")
    pair, triple = np.asarray(pair.params), np.asarray(triple.params)
    np.testing.assert_array_equal(pair[0], triple[2])
    np.testing.assert_array_equal(pair[1], triple[1])
    assert not np.array_equal(triple[0], triple[1])


@pytest.mark.slow
def test_chunked_run_equals_one_program_and_resumes_identically(tmp_path):
    trainer = small_trainer(total=8000, chunk=2000)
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


def test_state_checkpoints_come_by_chunks_or_by_time(tmp_path, monkeypatch):
    trainer = small_trainer(total=8000, chunk=2000)  # four chunks
    keys, hp = sweep.run_keys([0]), sweep.stack([dqn.HParams(lr=1e-3)])
    clock = [0.0]  # seconds that training (and saving) take, as the schedule sees them
    took = {"chunk": 0.0, "save": 0.0}
    saved: list[int] = []
    real_save, real_chunk = checkpoint.save, parallel.Executor.chunk

    def timed_save(path, tree, config=None, **kwargs):
        saved.append(config["chunk"])
        clock[0] += took["save"]
        return real_save(path, tree, config, **kwargs)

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


@pytest.mark.slow
def test_a_diverged_run_is_reported():
    trainer = small_trainer(total=4000, chunk=2000)
    seeds, hp, _ = sweep.grid(dqn.HParams(), 1, lr=[1e-3, 1e30])
    with pytest.warns(RuntimeWarning, match=r"run\(s\) \[1\] have non-finite parameters"):
        res = sweep.run(trainer, sweep.run_keys(seeds), hp, progress=False)
    np.testing.assert_array_equal(res.metrics["params_finite"][0], [1.0, 1.0])
    assert res.metrics["params_finite"][1, -1] == 0.0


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


@pytest.mark.slow
def test_a_shorter_budget_in_a_longer_program_is_the_shorter_run():
    """``schedule_samples`` + ``num_chunks``: the budget study runs every budget in one
    compiled program; a run of B samples there equals a program built for B samples."""
    hp = dqn.HParams(lr=1e-3, exploration_fraction=0.5, eps_end=0.05)
    seeds = [0, 1]
    keys = sweep.run_keys(seeds)
    short = sweep.run(small_trainer(total=4000), keys, sweep.stack([hp] * 2), progress=False)
    long_trainer = small_trainer(total=8000)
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


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["map", "vmap"])
def test_a_policy_only_result_holds_the_same_networks_and_no_buffer(mode):
    trainer = small_trainer(total=4000, chunk=2000)
    seeds, hp, settings = sweep.grid(dqn.HParams(lr=1e-3), 3)
    keys = sweep.run_keys(seeds)
    common = dict(settings=settings, progress=False, mode=mode)
    full = sweep.run(trainer, keys, hp, **common)
    policy = sweep.run(trainer, keys, hp, full_state=False, **common)
    np.testing.assert_array_equal(np.asarray(policy.state.params), np.asarray(full.state.params))
    np.testing.assert_array_equal(np.asarray(policy.state.samples), np.asarray(full.state.samples))
    assert full.state.buffer is not None
    for field in ("buffer", "opt_state", "target_params", "env_state", "obs"):
        assert getattr(policy.state, field) is None
    np.testing.assert_array_equal(policy.metrics["eval_score"], full.metrics["eval_score"])
