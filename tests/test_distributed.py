"""Sweeps over several processes (``dcjax.distributed``): two local CPU processes of one
device each give the same results, to the bit, as one process with two devices (one XLA
thread per process in both, since thread counts change how reductions round), and only
process 0 writes files. The settings' checks need no second process."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from dcjax import distributed

CHILD = Path(__file__).with_name("multiprocess_sweep.py")
ROOT = CHILD.parent.parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(out: Path, count: int, processes: int) -> list[str]:
    coordinator = f"127.0.0.1:{_free_port()}"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "DCJAX_"))}
    children = [
        subprocess.Popen(
            [sys.executable, str(CHILD), str(out), str(count), coordinator, str(processes), str(i)],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for i in range(processes)
    ]
    outputs = []
    for child in children:
        stdout, stderr = child.communicate(timeout=240)
        lines = [line for line in stdout.splitlines() if line.startswith("ok")]  # gloo talks too
        assert child.returncode == 0 and lines, stderr[-3000:]
        outputs.append(lines[0].split())
    return outputs


@pytest.mark.slow
def test_two_processes_give_the_results_of_one_process_with_two_devices(tmp_path):
    two = _launch(tmp_path / "two", 1, 2)
    # (process, processes, devices of the runs axis, this process's among them)
    assert [o[1:] for o in two] == [["0", "2", "2", "1"], ["1", "2", "2", "1"]]
    one = _launch(tmp_path / "one", 2, 1)
    assert one[0][1:] == ["0", "1", "2", "2"]
    a, b = np.load(tmp_path / "two" / "result.npz"), np.load(tmp_path / "one" / "result.npz")
    assert sorted(a.files) == sorted(b.files)
    for name in a.files:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert np.asarray(a["params"]).shape[0] == 4
    # the runs learnt differently (else equal results would say little)
    assert len({round(float(x), 6) for x in a["metric_loss"][:, -1]}) == 4
    # the files are process 0's only
    assert sorted(p.name for p in (tmp_path / "two" / "process_0").iterdir()) == [
        "log.csv",
        "sweep.ckpt",
    ]
    assert list((tmp_path / "two" / "process_1").iterdir()) == []


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"coordinator": "localhost", "num_processes": 2, "process_id": 0}, "HOST:PORT"),
        ({"coordinator": "h:99999", "num_processes": 2, "process_id": 0}, "HOST:PORT"),
        ({"coordinator": "h:1234", "num_processes": 0, "process_id": 0}, "num_processes"),
        ({"coordinator": "h:1234", "num_processes": 2, "process_id": 2}, "outside 0..1"),
        ({"coordinator": "h:1234", "num_processes": 2, "process_id": -1}, "process_id"),
        ({"coordinator": "h:1234", "num_processes": 2}, "missing: process_id"),
        ({"num_processes": 2, "process_id": 1}, "missing: coordinator"),
    ],
)
def test_bad_settings_are_refused_before_anything_starts(kwargs, message):
    with pytest.raises(ValueError, match=message):
        distributed.initialize(**kwargs)


def test_settings_come_from_the_environment(monkeypatch):
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES='two'"):
        distributed.initialize()
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAX_PROCESS_ID", "1")
    with pytest.raises(ValueError, match="missing: coordinator"):
        distributed.initialize()


def test_one_process_is_not_a_multi_process_run(monkeypatch):
    for name in distributed.ENV.values():
        monkeypatch.delenv(name, raising=False)
    assert distributed.initialize() is False
    assert distributed.is_writer()


def test_only_process_zero_writes_results_figures_and_checkpoints(tmp_path, monkeypatch):
    """Every other process runs the same code, and its files go nowhere (in-process: the
    process index patched)."""
    import matplotlib.pyplot as plt

    from dcjax import checkpoint
    from experiments import plotting
    from experiments.common import exclusive, write_json

    for index, folder in ((1, tmp_path / "other"), (0, tmp_path / "first")):
        monkeypatch.setattr(jax, "process_index", lambda index=index: index)
        folder.mkdir()
        with exclusive(folder):
            write_json(folder / "results.json", {"a": 1})
            checkpoint.save(folder / "state.npz", {"x": np.arange(3)})
            fig = plt.figure()
            plotting.save(fig, folder / "figure.png")
    assert list((tmp_path / "other").iterdir()) == []
    names = sorted(p.name for p in (tmp_path / "first").iterdir())
    assert names == [".dcjax.lock", "figure.png", "results.json", "state.npz"]


def test_a_command_joins_only_when_asked_and_names_a_bad_setting(monkeypatch, capsys):
    from experiments.common import join_processes

    for name in distributed.ENV.values():
        monkeypatch.delenv(name, raising=False)
    # the command's own options, even ones that start like these, are left alone
    assert join_processes(["--out", "x", "--num-envs", "4", "--process", "1"]) is False
    with pytest.raises(SystemExit):
        join_processes(["--coordinator", "h:1234", "--num-processes", "2"])
    assert "missing: process_id" in capsys.readouterr().err
