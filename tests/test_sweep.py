"""dcjax.sweep: a resume refuses a state saved with other settings, naming the difference."""

import warnings

import jax.numpy as jnp
import pytest
from tests_helpers import N_ACTIONS, N_STATES, ChainParams, TabularMDP, small_config

from dcjax import dqn, resume, sweep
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


def test_a_resume_with_another_learning_rate_is_refused(interrupted):
    path, trainer, seeds, settings = interrupted
    hp = sweep.stack([dqn.HParams(lr=3e-3)] * 2)
    with pytest.raises(ValueError, match=r"hparams\.lr differ.*mix two experiments|mix two"):
        _resume(path, trainer, seeds, hp, settings)


def test_a_resume_with_other_seeds_is_refused(interrupted):
    path, trainer, _, settings = interrupted
    hp = sweep.stack([dqn.HParams(lr=1e-3)] * 2)
    with pytest.raises(ValueError, match="the seeds"):
        _resume(path, trainer, [7, 8], hp, settings)


def test_a_resume_with_another_learner_config_is_refused(interrupted):
    path, _, seeds, settings = interrupted
    hp = sweep.stack([dqn.HParams(lr=1e-3)] * 2)
    with pytest.raises(ValueError, match=r"config\.target_update: saved 200, now 400"):
        _resume(path, _trainer(target_update=400), seeds, hp, settings)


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


def test_a_resume_with_fewer_chunks_than_saved_is_refused(interrupted):
    path, trainer, seeds, settings = interrupted
    hp = sweep.stack([dqn.HParams(lr=1e-3)] * 2)
    with pytest.raises(ValueError, match="num_chunks"):
        _resume(path, trainer, seeds, hp, settings, num_chunks=1)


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
