"""The training commands at a tiny budget: files, structure, and policies that reload."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcjax import checkpoint, memory, presets
from dcjax.networks import mlp_qmodel
from experiments import crosswalk as cw_exp
from experiments import fisheries as fi_exp
from experiments import fisheries_methods, fisheries_regularization


def _reload(path):
    config = checkpoint.read_config(path)
    net = config["network"]
    qmodel = mlp_qmodel(
        jnp.zeros(net["obs_shape"]),
        net["n_actions"],
        tuple(net["hidden"]),
        net["dueling"],
        tuple(net["heads"]),
    )
    params, _ = checkpoint.restore(path, qmodel.init(jax.random.key(0)))
    return qmodel, params, config


@pytest.mark.slow
@pytest.mark.parametrize("select", ["final", "best"])
def test_fisheries_single_command(tmp_path, select):
    args = ["single", "--seeds", "2", "--budget", "2000", "--eval-every", "400"]
    flag = ["--select", "final"] if select == "final" else []  # best is the default
    fi_exp.main([*args, "--lr", "1e-3", "3e-3", *flag, "--out", str(tmp_path)])
    payload = json.loads((tmp_path / "single.json").read_text())
    assert payload["settings"]["select"] == select
    rows = list(csv.DictReader((tmp_path / "fisheries_single_metrics.csv").open()))
    for i, row in enumerate(payload["by_lr"].values()):
        for seed, score in enumerate(row["scores"]):
            curve = [float(r["eval_score"]) for r in rows if r["run"] == str(2 * i + seed)]
            if select == "final":
                assert score == pytest.approx(curve[-1], rel=1e-5)
            else:  # the best evaluation's snapshot, on new episodes: close to its score there
                chosen = len(curve) - 1 - int(np.argmax(curve[::-1]))
                assert row["selected_at"][seed] == 400 * (chosen + 1)
                assert row["in_program_scores"][seed] == pytest.approx(curve[chosen], rel=1e-5)
                assert score == pytest.approx(curve[chosen], abs=1.0)
    assert set(payload["by_lr"]) == {"0.001", "0.003"}
    assert payload["settings"]["dqn"]["eval_every"] == 400
    for row in payload["by_lr"].values():
        assert len(row["scores"]) == 2 and row["seeds"] == [0, 1]
        assert len(row["curve_mean"]) == 5  # evaluations at 400, 800, ..., 2000 samples
        assert all(0.0 <= s < 20.0 for s in row["scores"])
    assert payload["dp_local_optimum"] == pytest.approx(13.864, abs=0.01)
    assert payload["best_lr"] in (1e-3, 3e-3) and len(payload["checkpoints"]) == 4
    qmodel, params, config = _reload(payload["checkpoints"][0])
    q = qmodel.apply(params, jnp.array([0.5]))
    assert q.shape == (1, 4) and config["run"] == {"lr": 1e-3, "seed": 0}
    assert np.isfinite(np.asarray(q)).all()
    assert (tmp_path / "fisheries_single_metrics.csv").exists()
    assert not (tmp_path / "fisheries_single_state.npz").exists()  # removed once finished


@pytest.mark.slow
def test_crosswalk_single_command(tmp_path):
    # By default (--select best): each run's best snapshot, scored again on new episodes.
    args = ["single", "--seeds", "2", "--budget", "20000", "--eval-every", "10000"]
    cw_exp.main([*args, "--out", str(tmp_path)])
    payload = json.loads((tmp_path / "single.json").read_text())
    assert len(payload["per_seed"]) == 2 and payload["settings"]["select"] == "best"
    for m in payload["per_seed"]:
        assert m["crash"] + m["success"] + m["timeout"] == pytest.approx(1.0, abs=1e-6)
    assert payload["curves"]["samples"] == [10000, 20000]
    rows = list(csv.DictReader((tmp_path / "crosswalk_single_metrics.csv").open()))
    for seed, m in enumerate(payload["per_seed"]):
        scores = [float(r["eval_score"]) for r in rows if r["seed"] == str(seed)]
        chosen = len(scores) - 1 - int(np.argmax(scores[::-1]))  # the latest among ties
        assert m["selected_at"] == 10000 * (chosen + 1), (scores, m)
        assert m["in_program"]["success"] == pytest.approx(
            float(rows[2 * seed + chosen]["eval_rate_success"]), abs=1e-6
        )
    qmodel, params, config = _reload(payload["checkpoints"][1])
    assert config["network"]["obs_shape"] == [4, 4] and config["run"] == {"seed": 1}
    assert config["selected"]["samples"] == payload["per_seed"][1]["selected_at"]
    assert qmodel.apply(params, jnp.zeros((4, 4))).shape == (4,)
    # Its checkpoints reload in the crosswalk commands (evaluate, render), and their score
    # is the one `evaluate` gives on its 1000 default episodes.
    metrics = cw_exp.evaluate_checkpoint(Path(payload["checkpoints"][1]))
    assert metrics["method"] == "single"
    for name in ("crash", "success", "timeout", "time_to_cross"):
        assert metrics[name] == payload["per_seed"][1][name], name


def test_training_commands_refuse_bad_budgets(tmp_path, capsys):
    with pytest.raises(SystemExit):
        fi_exp.main(["single", "--budget", "2500", "--out", str(tmp_path)])  # not 16-aligned
    with pytest.raises(SystemExit):
        fi_exp.main(["single", "--lr", "-1", "--out", str(tmp_path)])
    # The crosswalk evaluates every 20000 samples unless told otherwise.
    with pytest.raises(SystemExit):
        cw_exp.main(["single", "--budget", "30000", "--out", str(tmp_path)])
    assert "total_samples=30000: must be a multiple of eval_every=20000" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        fi_exp.main(["single", "--budget", "2000", "--eval-every", "300", "--out", str(tmp_path)])
    assert "eval_every=300: must be a multiple of num_envs=16" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cw_exp.main(["single", "--eval-every", "0", "--out", str(tmp_path)])
    assert not list(tmp_path.iterdir())  # refused before anything was written


def test_every_command_refuses_an_out_folder_it_cannot_write_before_working(tmp_path, capsys):
    import importlib
    import os

    afile = tmp_path / "results.txt"
    afile.write_text("")
    commands = {
        "experiments.fisheries": ["baselines"],
        "experiments.crosswalk": ["baselines"],
        "experiments.reproduce": [],
        "experiments.crosswalk_pareto": [],
        "experiments.budget": [],
        "experiments.crosswalk_curves": [],
        "experiments.policy_slices": [],
        "benchmarks.train_throughput": [],
        "benchmarks.env_throughput": [],
    }
    for module, args in commands.items():
        main = importlib.import_module(module).main
        for out, says in (
            (afile, "results.txt is a file, not a folder"),
            (afile / "sub", "results.txt is a file"),
        ):
            with pytest.raises(SystemExit) as exit_:
                main([*args, "--out", str(out)])
            assert exit_.value.code == 2 and says in capsys.readouterr().err, module
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(SystemExit):
            fi_exp.main(["baselines", "--out", str(locked / "new")])
        assert "no permission to write in" in capsys.readouterr().err
    made = {p.name for p in tmp_path.iterdir()} - {"locked"}
    assert made == {"results.txt"}  # nothing was written


def test_results_record_the_cpus_model_and_vector_extensions():
    from experiments.common import _parse_cpuinfo, machine

    text = (
        "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 17\n"
        "model name\t: AMD EPYC 9R14\nflags\t\t: fpu sse4_2 avx avx2 fma avx512f avx512bw\n"
        "\nprocessor\t: 1\nmodel name\t: another\n"
    )
    assert _parse_cpuinfo(text) == {
        "model": "AMD EPYC 9R14",
        "family": "25",
        "model_number": "17",
        "isa": ["sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw"],
    }
    assert "cpu" in machine()


def test_regularization_choice_refuses_bad_arguments_before_training(tmp_path):
    # Its run (a 10-boat program, about 50 s here) is left to the command itself.
    with pytest.raises(ValueError, match="lambdas"):
        fisheries_regularization.select_regularization(tmp_path, "tiny", lambdas=(-1.0,))
    with pytest.raises(ValueError, match="select"):
        fisheries_regularization.select_regularization(tmp_path, "tiny", select="last")
    with pytest.raises(ValueError, match="preset"):
        fisheries_regularization.select_regularization(tmp_path, "huge")
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_runs_of_one_trainer_are_rescored_by_one_evaluator():
    """F1's corrections (one trainer) are scored in turns by one evaluator, so its program
    compiles once for all of them; its scores are a fresh evaluator's."""
    from jax.flatten_util import ravel_pytree

    from dcjax import dqn
    from envs_jax.fisheries import Fisheries, single_boat
    from experiments.training import greedy_evaluator

    params = single_boat()
    qmodel, _ = fisheries_methods.single_boat_network(params)
    config = presets.fisheries_config(2000, num_envs=4, eval_every=2000, eval_episodes=8)
    trainer = dqn.make_train(config, Fisheries(), qmodel, params)
    a = greedy_evaluator(trainer, Fisheries, params, 8, 20)
    assert greedy_evaluator(trainer, Fisheries, params, 8, 20) is a
    assert greedy_evaluator(trainer, Fisheries, params, 9, 20) is not a
    flat = np.stack([ravel_pytree(qmodel.init(jax.random.key(k)))[0] for k in (1, 2)])
    first = fisheries_methods.rescore(trainer, params, flat)
    again = fisheries_methods.rescore(trainer, params, flat)
    np.testing.assert_array_equal(first, again)
    greedy_evaluator.cache_clear()  # a fresh one compiles anew and gives the same scores
    np.testing.assert_array_equal(fisheries_methods.rescore(trainer, params, flat), first)
    # The rows are scored concurrently: each as it scores alone.
    for i in range(len(flat)):
        np.testing.assert_array_equal(
            fisheries_methods.rescore(trainer, params, flat[i : i + 1])[0], first[i]
        )


@pytest.mark.slow
def test_a_sweeps_state_stays_until_its_results_are_recorded(tmp_path):
    """The commands remove a sweep's training state only once its results are written: one
    killed while it scores or saves the trained runs resumes from the last checkpoint
    instead of training the whole sweep again."""
    from dcjax import dqn, sweep
    from envs_jax.fisheries import Fisheries, single_boat
    from experiments import training

    params = single_boat()
    qmodel, _ = fisheries_methods.single_boat_network(params)
    config = presets.fisheries_config(
        1200, num_envs=4, eval_every=400, eval_episodes=4, buffer_size=2000, train_start=400
    )
    trainer = dqn.make_train(config, Fisheries(), qmodel, params)
    args = (trainer, [0], sweep.stack([presets.FISHERIES_HPARAMS]), [{"seed": 0}], tmp_path, "s")
    done = training.run_sweep(*args, checkpoint_every=1)
    path = training.state_path(tmp_path, "s")
    assert path.exists()  # the caller has recorded nothing yet
    again = training.run_sweep(*args, checkpoint_every=1)  # started again
    # From the last save (after chunk 2 of 3: the state after the last one would only be
    # deleted), not from the start; to the same result.
    assert again.resumed_from_chunk == 2
    np.testing.assert_array_equal(np.asarray(again.state.params), np.asarray(done.state.params))
    for k in done.metrics:
        np.testing.assert_array_equal(again.metrics[k], done.metrics[k])
    training.discard_state(tmp_path, "s")
    assert not path.exists()
    training.discard_state(tmp_path, "s")  # nothing left to remove: no error


@pytest.mark.slow
def test_a_results_folder_takes_one_command_at_a_time(tmp_path):
    import os
    import subprocess
    import sys

    from experiments import common, reproduce

    hold = (
        "import time\nfrom experiments import common\n"
        f"with common.exclusive({str(tmp_path)!r}):\n"
        "    print('held', flush=True)\n    time.sleep(600)\n"
    )
    holder = subprocess.Popen([sys.executable, "-c", hold], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        # Refused at once, naming the other process, before any work.
        with pytest.raises(common.FolderInUse, match=f"in use by .*pid {holder.pid}"):
            reproduce.run(tmp_path, "tiny")
        with pytest.raises(common.FolderInUse):
            fi_exp.single(1, 2000, out=tmp_path)
        with pytest.raises(SystemExit, match=f"^error: {tmp_path} is in use"):  # no traceback
            fi_exp.main(["single", "--seeds", "1", "--budget", "2000", "--out", str(tmp_path)])
        assert list(tmp_path.iterdir()) == [tmp_path / common.LOCK_NAME]
    finally:
        holder.kill()  # as a killed run: the kernel releases its lock
        holder.wait()
    with common.exclusive(tmp_path), common.exclusive(tmp_path):  # free; re-entrant
        assert f"pid {os.getpid()}" in (tmp_path / common.LOCK_NAME).read_text()
    assert not common._held


def test_a_sweep_too_large_for_the_memory_ends_the_command_with_its_sizes(tmp_path, monkeypatch):

    monkeypatch.setattr(memory, "available_memory", lambda: 1_000_000)
    monkeypatch.delenv("DCJAX_MEMORY_CHECK", raising=False)
    args = ["single", "--seeds", "2", "--budget", "2000", "--out", str(tmp_path)]
    with pytest.raises(SystemExit, match=r"^error: the training state of 2 runs needs .* MB"):
        fi_exp.main(args)
    assert not list(tmp_path.iterdir())  # nothing written


@pytest.mark.slow
def test_a_diverged_run_is_recorded_the_others_kept_and_the_command_exits_non_zero(
    tmp_path, monkeypatch
):
    import json
    import warnings

    import jax.numpy as jnp
    from tests_helpers import N_ACTIONS, N_STATES, ChainParams, TabularMDP, small_config

    from dcjax import dqn, sweep
    from dcjax.networks import mlp_qmodel
    from experiments import common, training

    monkeypatch.setattr(training, "DIVERGED", [])
    monkeypatch.setattr(common, "DIVERGED", training.DIVERGED)
    cfg = small_config(total_samples=4000, eval_every=2000, train_start=500)
    model = mlp_qmodel(jnp.zeros(N_STATES), N_ACTIONS, (8,))
    trainer = dqn.make_train(cfg, TabularMDP(), model, ChainParams())
    hp = sweep.stack([dqn.HParams(lr=1e-3), dqn.HParams(lr=1e36)])  # the second blows up
    settings = [{"seed": 0}, {"seed": 1}]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = training.run_sweep(trainer, [0, 1], hp, settings, tmp_path, "probe", False)
    assert res.diverged() == {1: 1}
    assert np.all(np.isfinite(np.asarray(res.state.params[0])))  # the other run goes on
    recorded = json.loads((tmp_path / "diverged.json").read_text())
    assert recorded == [{"sweep": "probe", "run": 1, "settings": {"seed": 1}, "chunk": 1}]

    @common.command
    def main(argv=None):
        return "finished"

    with pytest.raises(SystemExit, match="1 run.s. diverged.*probe run 1 after chunk 1"):
        main([])
