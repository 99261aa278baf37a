"""Fault injection: a sweep killed (SIGKILL) at random moments, many of them while it writes
its checkpoint, keeps a loadable checkpoint and resumes to the uninterrupted result."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dcjax import checkpoint

CHILD = """
import sys
from pathlib import Path
sys.path.insert(0, {tests!r})
import jax.numpy as jnp
import numpy as np
from dcjax import dqn, sweep
from dcjax.networks import mlp_qmodel
from tests_helpers import N_ACTIONS, N_STATES, ChainParams, TabularMDP, small_config

# A large replay buffer, so that writing the state takes a good share of the run.
cfg = small_config(total_samples=40_000, eval_every=2000, train_start=500, buffer_size=400_000)
trainer = dqn.make_train(cfg, TabularMDP(), mlp_qmodel(jnp.zeros(N_STATES), N_ACTIONS, (8,)),
                         ChainParams())
seeds, hp, settings = sweep.grid(dqn.HParams(lr=1e-3), 2)
path = Path({state!r})
res = sweep.run(trainer, sweep.run_keys(seeds), hp, settings=settings, checkpoint_path=path,
                checkpoint_every=1, progress=False)
np.save({out!r}, np.asarray(res.state.params))
"""
KILLS = 4  # bounded: each costs a child's start and compilation; half of them inside a write


def _child(tmp: Path, name: str) -> tuple[list[str], Path, Path, dict]:
    state, out = tmp / f"{name}_state.npz", tmp / f"{name}_params.npy"
    code = CHILD.format(tests=str(Path(__file__).parent), state=str(state), out=str(out))
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent.parent)}
    return [sys.executable, "-c", code], state, out, env


@pytest.mark.slow
def test_sigkill_at_random_points_keeps_the_last_checkpoint_and_resumes_identically(tmp_path):
    cmd, _, reference, env = _child(tmp_path, "whole")
    subprocess.run(cmd, env=env, check=True, timeout=300)
    cmd, state, out, env = _child(tmp_path, "killed")
    rng = np.random.default_rng(0)
    kills, chunks_seen = 0, []
    while kills < KILLS:
        before = state.stat().st_mtime_ns if state.exists() else -1
        torn_before = set(tmp_path.glob("killed_state.npz*.tmp"))
        child = subprocess.Popen(cmd, env=env)
        deadline = time.monotonic() + 180
        if kills % 2:
            # Inside a write: as soon as the temporary file of a checkpoint appears.
            while child.poll() is None and time.monotonic() < deadline:
                if set(tmp_path.glob("killed_state.npz*.tmp")) - torn_before:
                    break
                time.sleep(0.001)
        else:
            # At a random moment within a chunk, after this attempt's first two checkpoints:
            # their gap is the chunk's time on this machine, so each such kill advances the
            # run by two or three of its twenty chunks, however fast the machine is.
            seen = []
            while child.poll() is None and time.monotonic() < deadline and len(seen) < 2:
                mtime = state.stat().st_mtime_ns if state.exists() else -1
                if mtime != before:
                    before = mtime
                    seen.append(time.monotonic())
                time.sleep(0.005)
            if len(seen) == 2:
                time.sleep(rng.uniform(0.0, seen[1] - seen[0]))
        if child.poll() is not None:
            break  # finished before the kill: nothing left to interrupt
        child.send_signal(signal.SIGKILL)
        child.wait()
        kills += 1
        # The checkpoint left behind is whole: its record and every array load.
        meta = checkpoint.read_config(state)
        chunks_seen.append(int(meta["chunk"]))
    subprocess.run(cmd, env=env, check=True, timeout=300)  # resume to the end
    assert kills == KILLS, f"only {kills} kills landed before the run finished"
    assert chunks_seen == sorted(chunks_seen)  # progress survives every kill
    np.testing.assert_array_equal(np.load(out), np.load(reference))
    # A kill inside a write leaves its temporary file (SIGKILL runs no cleanup), never a
    # half-written checkpoint in its place.
    torn = [p for p in tmp_path.glob("killed_state.npz*") if p != state]
    assert all(p.suffix == ".tmp" for p in torn) and len(torn) >= KILLS // 2
    print(f"{kills} kills, checkpoints at chunks {chunks_seen}, {len(torn)} inside a write")
