"""The devices of a CPU: its cores as JAX devices, XLA's thread count and the XLA options every
command sets (why each is there: ``docs/performance.md``)."""

from __future__ import annotations

import os
import warnings

import jax


def use_cpu_cores(
    count: int | None = None,
    threads: int | None = None,
    tree_reductions: bool = False,
    nan_min_max: bool = False,
    ynn_reductions: bool = False,
    unroll_threshold: int | None = None,
) -> int:
    """Make ``count`` CPU cores (default: all) separate JAX devices, so that sweeps spread
    their runs over them. Call it before JAX's first computation (and after
    :func:`dcjax.distributed.initialize`); returns this process's device count. The numbers
    behind every setting: ``docs/performance.md`` ("The device settings").

    ``threads``: the size of XLA's CPU thread pool, which all devices share (default: one
    thread per core). A training run is thousands of tiny operations in a row, and with two
    threads XLA hands them back and forth between the cores: one device with one thread runs
    one run fastest, while two devices need two threads (with one, they take turns); a ``map``
    sweep runs fastest with one thread per run. XLA splits large reductions by thread count,
    so results differ in the last bits between thread settings (as ``vmap`` results do between
    one run per device and several); a given setting always gives the same results.

    It also makes JAX unroll its random-bit generator on the CPU (:func:`unroll_threefry_on_cpu`:
    the same bits, faster).

    ``tree_reductions``: keep XLA's rewrite of every reduction over more than 32 elements into
    a tree of partial sums (reduce-window, then reduce). The rewrite buys accuracy on long sums,
    which this code does not have (at most a few thousand float32 terms), and XLA runs
    reduce-windows slowly on a CPU. Also a rounding difference, so also a setting to keep fixed.

    ``nan_min_max``: keep XLA's NaN-propagating minimum and maximum. By default they are its
    plain machine min / max (``--xla_cpu_enable_fast_min_max``), which XLA's CPU code emits
    with one compare and blend per element fewer: identical results wherever no NaN occurs
    (tested). A NaN reaching a ReLU may then come out as 0, so the learner reports non-finite
    parameters itself (``params_finite``, a warning from :func:`run`). An ``XLA_FLAGS`` setting
    of the flag is kept as it is.

    ``ynn_reductions``: keep XLA's YNNPACK fusions of reductions. By default only matrix
    products go to YNNPACK (``--xla_cpu_experimental_ynn_fusion_type=``
    ``LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT``) and XLA emits the reductions itself, faster for the
    small sums of these programs. An ``XLA_FLAGS`` setting of the flag is kept as it is.

    ``unroll_threshold``: LLVM's size limit for unrolling short loops completely (None: its
    default, 300). XLA emits an elementwise operation on an array of shape (rows, k) as a loop
    over rows around a loop over the k columns; LLVM unrolls that inner loop completely for k
    from about 10 to 32 and then leaves it as scalar code, where the loop it would otherwise
    vectorise runs several times faster. A network of width 32 or 16 on a batch of 32 is made
    of such arrays. Faster on some CPUs and not on others, and not the default: some sums
    round differently, so runs take other trajectories than the default's on the same CPU.
    Ignored when an accelerator plugin is installed (the option would reach its compiler too)
    or where ``XLA_FLAGS`` sets ``-unroll-threshold`` already.

    Only for the CPU backend: with accelerators, or when JAX is already running with another
    count, it changes nothing (a warning says so).
    """
    count = (os.cpu_count() or 1) if count is None else count
    if not isinstance(count, int) or count < 1:
        raise ValueError(f"invalid count={count!r}: needs an int >= 1")
    if threads is not None and (not isinstance(threads, int) or threads < 1):
        raise ValueError(f"invalid threads={threads!r}: needs an int >= 1")
    started = _backend_started()
    if threads is not None and not started:
        os.environ[_THREADS_ENV] = str(threads)  # read once, when XLA's CPU client starts
    if not tree_reductions and not started:
        os.environ["XLA_FLAGS"] = _with_disabled_pass(
            os.environ.get("XLA_FLAGS", ""), _TREE_REDUCTION_PASS
        )
    if not nan_min_max and not started:
        os.environ["XLA_FLAGS"] = _with_flag(os.environ.get("XLA_FLAGS", ""), _FAST_MIN_MAX)
    if not ynn_reductions and not started:
        os.environ["XLA_FLAGS"] = _with_flag(os.environ.get("XLA_FLAGS", ""), _YNN_PRODUCTS_ONLY)
    if unroll_threshold is not None and (
        not isinstance(unroll_threshold, int)
        or isinstance(unroll_threshold, bool)
        or unroll_threshold < 0
    ):
        raise ValueError(f"invalid unroll_threshold={unroll_threshold!r}: needs an int >= 0")
    if unroll_threshold is not None and not started and not _accelerator_plugin_installed():
        os.environ["XLA_FLAGS"] = _with_backend_option(
            os.environ.get("XLA_FLAGS", ""), "-unroll-threshold", str(unroll_threshold)
        )
    unroll_threefry_on_cpu()
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:  # JAX's backends already exist
        pass
    late = started and (threads is not None or unroll_threshold is not None)
    # this process's devices (with several processes, jax.device_count() counts all)
    local = jax.local_device_count()
    if jax.default_backend() == "cpu" and (local != count or late):
        what = f"{count}" if threads is None else f"{count}, threads={threads}"
        if unroll_threshold is not None:
            what += f", unroll_threshold={unroll_threshold}"
        warnings.warn(
            f"JAX already runs with {local} CPU device(s); use_cpu_cores({what}) "
            "must come before the first JAX computation",
            stacklevel=2,
        )
    return local


# XLA's CPU client sizes its thread pool from this variable (then NPROC, then the core count).
_THREADS_ENV = "PJRT_NPROC"
_TREE_REDUCTION_PASS = "tree_reduction_rewriter"
_FAST_MIN_MAX = "--xla_cpu_enable_fast_min_max=true"
_YNN_PRODUCTS_ONLY = "--xla_cpu_experimental_ynn_fusion_type=LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"
_BACKEND_OPTIONS = "--xla_backend_extra_options"


def unroll_threefry_on_cpu() -> bool:
    """Lower JAX's threefry generator to straight-line code on the CPU, as on accelerators.

    On the CPU JAX emits its 20 rounds as a 5-trip loop (to compile faster), and XLA runs each
    trip as a dozen small copies and kernels: a DQN step draws random bits some fifteen times,
    so these loops were thousands of operations per step. Unrolled, the bits are identical
    (tested), and the crosswalk DQN runs faster (numbers: docs/performance.md). Uses JAX internals;
    where they differ (another JAX version) it changes nothing and returns False.
    """
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as threefry

        rule = threefry._threefry2x32_lowering_rule  # the accelerators' unrolled lowering
        mlir.register_lowering(threefry.threefry2x32_p, rule, platform="cpu")
    except (ImportError, AttributeError):
        return False
    return True


def _with_disabled_pass(flags: str, name: str) -> str:
    """``XLA_FLAGS`` with the HLO pass ``name`` added to ``--xla_disable_hlo_passes``."""
    parts = flags.split()
    for i, part in enumerate(parts):
        if part.startswith("--xla_disable_hlo_passes="):
            passes = part.split("=", 1)[1].split(",")
            if name not in passes:
                parts[i] = f"{part},{name}" if passes != [""] else f"{part}{name}"
            return " ".join(parts)
    return " ".join([*parts, f"--xla_disable_hlo_passes={name}"])


def _with_flag(flags: str, flag: str) -> str:
    """``XLA_FLAGS`` with ``--name=value`` added, unless the user's flags set ``--name``."""
    name = flag.split("=", 1)[0]
    parts = flags.split()
    if any(part.split("=", 1)[0] == name for part in parts):
        return flags
    return " ".join([*parts, flag])


def _backend_option(flags: str, key: str) -> str | None:
    """The value ``XLA_FLAGS`` gives ``key`` among the backend's extra options (a
    comma-separated list, passed on to LLVM on the CPU): "" for a bare key, None if unset."""
    for part in flags.split():
        name, _, options = part.partition("=")
        if name == _BACKEND_OPTIONS:
            for option in options.split(","):
                opt_key, _, opt_value = option.partition("=")
                if opt_key == key:
                    return opt_value
    return None


def _with_backend_option(flags: str, key: str, value: str) -> str:
    """``XLA_FLAGS`` with ``key=value`` added to the backend's extra options, unless the
    user's flags set ``key`` there already."""
    if _backend_option(flags, key) is not None:
        return flags
    parts = flags.split()
    for i, part in enumerate(parts):
        name, _, options = part.partition("=")
        if name == _BACKEND_OPTIONS:
            parts[i] = f"{name}={options},{key}={value}" if options else f"{name}={key}={value}"
            return " ".join(parts)
    return " ".join([*parts, f"{_BACKEND_OPTIONS}={key}={value}"])


def unroll_threshold() -> str:
    """LLVM's unroll threshold as ``XLA_FLAGS`` sets it ("default": LLVM's own, 300)."""
    value = _backend_option(os.environ.get("XLA_FLAGS", ""), "-unroll-threshold")
    return "default" if value is None else value


def _accelerator_plugin_installed() -> bool:
    """Whether a JAX GPU or TPU plugin can be imported (without importing it)."""
    import importlib.util

    names = ("jax_cuda12_plugin", "jax_cuda13_plugin", "jax_rocm60_plugin", "jax_rocm7_plugin")
    if any(importlib.util.find_spec(name) is not None for name in names):
        return True
    return importlib.util.find_spec("libtpu") is not None


def cpu_threads() -> int:
    """The size of XLA's CPU thread pool as configured when its client starts."""
    for name in (_THREADS_ENV, "NPROC"):
        value = os.environ.get(name, "")
        if value.isdigit():
            return int(value)
    return os.cpu_count() or 1


def _backend_started() -> bool:
    try:  # no public query; JAX's own check for settings like jax_num_cpu_devices
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:
        return True  # unknown: assume started, so a late setting warns instead of misleading
    return backends_are_initialized()
