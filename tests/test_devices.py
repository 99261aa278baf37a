"""dcjax.devices: CPU cores as devices, XLA's threads and the flags every command sets."""

from __future__ import annotations

import os
import textwrap

import pytest
from tests_helpers import run_ok

from dcjax import devices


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


_SETTINGS_SCRIPT = textwrap.dedent(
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
    import jax, jax.numpy as jnp, numpy as np
    assert float(jnp.arange(4.0).sum()) == 6.0
    # Sums whose float32 rounding tells who computed them: a long column with one large
    # term (a tree of partial sums rounds it closer to the exact 1e8 + 2047), and a
    # reward-like sum of squares over (2048, 10) (XLA's own loop or a YNNPACK fusion).
    y = np.ones((2048, 10), np.float32)
    y[0, :] = 1e8
    column = float(jax.jit(lambda a: jnp.sum(a[:, 0]))(y))
    z = np.random.default_rng(0).standard_normal((2048, 10)).astype(np.float32) * 1e4
    z[::97] = 1e8
    squares = float(jax.jit(lambda a: (a * a - 3.0).sum())(z))
    print("ok", column, squares)
    """
)


def _sums(script: str) -> tuple[float, float]:
    out = run_ok(script, timeout=120)
    return tuple(float(x) for x in out.split("ok", 1)[1].split()[:2])


@pytest.mark.slow
def test_the_settings_reach_xla_before_it_starts():
    """The settings reach XLA, seen in how it rounds (speed is the benchmarks' business)."""
    column, squares = _sums(_SETTINGS_SCRIPT)
    tree_column, tree_squares = _sums(
        _SETTINGS_SCRIPT.replace("threads=1)", "threads=1, tree_reductions=True)")
    )
    exact = 1e8 + 2047
    assert tree_column != column and abs(tree_column - exact) < abs(column - exact)
    ynn = _SETTINGS_SCRIPT.replace("threads=1)", "threads=1, ynn_reductions=True)")
    _, ynn_squares = _sums(ynn)
    assert ynn_squares != squares
    short = _SETTINGS_SCRIPT.replace("threads=1)", "threads=1, unroll_threshold=50)")
    run_ok(short.replace("assert unroll not in", "assert unroll in"), timeout=120)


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


@pytest.mark.slow
def test_unrolled_threefry_gives_the_same_bits():
    script = textwrap.dedent(
        """
        import jax, numpy as np
        def draw(k):
            split = jax.random.key_data(jax.random.split(k, 5))
            return jax.random.bits(k, (1000,)), split, jax.random.normal(k, (3,))
        key = jax.random.key(7)
        rolled = [np.asarray(x) for x in jax.jit(draw)(key)]
        from dcjax import devices
        assert devices.unroll_threefry_on_cpu()
        again = lambda k: draw(k)  # a new function: traced and lowered anew
        for a, b in zip(rolled, jax.jit(again)(key)):
            np.testing.assert_array_equal(a, np.asarray(b))
        print("ok")
        """
    )
    run_ok(script, timeout=120)
