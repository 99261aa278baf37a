"""dcjax.parallel: compiling ahead, and a sweep split over two devices."""

from __future__ import annotations

import logging
import textwrap

import jax
import numpy as np
import pytest
from tests_helpers import (
    run_ok,
    small_trainer,
)

from dcjax import devices, dqn, parallel, sweep


@pytest.mark.slow
@pytest.mark.parametrize("mode", parallel.MODES)
def test_compile_ahead_compiles_what_run_then_uses(caplog, mode):
    trainer = small_trainer.__wrapped__(total=4000, chunk=2000)  # compiled by no other test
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


@pytest.mark.slow
def test_sweep_sharded_over_two_devices_equals_one_device(tmp_path):
    # Three runs on two CPU devices: padded to four (two per device), the copy dropped. A
    # checkpoint written there resumes here, on one device, to the same result.
    script = textwrap.dedent(
        f"""
        import jax, numpy as np
        from dcjax import devices, dqn, parallel, sweep
        assert devices.use_cpu_cores(2) == 2
        import sys; sys.path.insert(0, "tests")
        from tests_helpers import small_trainer
        trainer = small_trainer(total=4000, chunk=2000)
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
    run_ok(script, timeout=600)
    trainer = small_trainer(total=4000, chunk=2000)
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
