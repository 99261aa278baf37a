"""dcjax.memory: a sweep too large for the memory left is refused before it compiles."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from tests_helpers import small_trainer

from dcjax import dqn, memory, parallel, sweep


def test_a_sweep_too_large_for_the_memory_left_is_refused_before_compiling(monkeypatch):
    trainer = small_trainer(total=4000, chunk=2000)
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
