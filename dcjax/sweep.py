"""Many training runs at once: over seeds and hyperparameters, across devices.

Every run gets its own key (so its own initialisation, exploration and environment noise) and
its own :class:`~dcjax.dqn.HParams` (learning rate, exploration schedule, the Q-model's own
hyperparameters): anything that changes no shape. Two ways to execute them (:class:`Executor`):
``mode="map"`` runs every run's own single-run program, all concurrently, so a run gives
bit-identical results alone or in any sweep; ``mode="vmap"`` vectorises the runs into one
program whose leading "runs" axis is sharded over all local devices with ``jax.sharding``
(padded to a multiple of the device count), so the same code spreads a sweep over several GPUs
(or several hosts after ``jax.distributed.initialize()``), or over the cores of a CPU made
separate devices by :func:`use_cpu_cores`.

:func:`run` drives the chunks of the training scan from Python, for a progress bar, a CSV of
the metrics after every chunk, and checkpoints from which an interrupted sweep resumes to the
same result as an uninterrupted one. :func:`train` is the whole of every run as one jitted
program. :func:`compile_ahead` compiles a later sweep's programs while the current one trains.
"""

from __future__ import annotations

import concurrent.futures
import csv
import dataclasses
import functools
import hashlib
import io
import itertools
import json
import os
import subprocess
import time
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec, SingleDeviceSharding
from tqdm.auto import tqdm

from dcjax import checkpoint
from dcjax.dqn import HParams, Trainer


def _leaf(value) -> jax.Array:
    """float32, except arrays of an integer dtype (e.g. an index in ``HParams.q``), kept."""
    if isinstance(value, jax.Array | np.ndarray) and np.issubdtype(value.dtype, np.integer):
        return jnp.asarray(value)
    return jnp.asarray(value, jnp.float32)


def stack(runs: list[HParams]) -> HParams:
    """One HParams with a leading runs axis from a list (all with the same structure)."""
    if not runs:
        raise ValueError("need at least one HParams")
    for hp in runs:
        hp.check()
    return jax.tree.map(lambda *x: jnp.stack([_leaf(v) for v in x]), *runs)


def grid(base: HParams, seeds: int, **axes: list) -> tuple[list[int], HParams, list[dict]]:
    """The cartesian product of ``axes`` (HParams fields) times ``seeds`` seeds.

    Returns (seed per run, stacked HParams, the settings of each run).
    """
    if not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"invalid seeds={seeds!r}: needs an int >= 1")
    names = list(axes)
    for name in names:
        if name not in {f.name for f in dataclasses.fields(HParams)}:
            raise ValueError(f"unknown hyperparameter {name!r}")
    runs, seeds_out, settings = [], [], []
    for values in itertools.product(*(axes[n] for n in names)):
        for seed in range(seeds):
            runs.append(base.replace(**dict(zip(names, values, strict=True))))
            seeds_out.append(seed)
            settings.append({**dict(zip(names, values, strict=True)), "seed": seed})
    return seeds_out, stack(runs), settings


def run_keys(seeds: list[int], base_seed: int = 0) -> jax.Array:
    """One independent key per run: ``fold_in(key(base_seed), seed)``.

    A run's key depends only on its own seed, so a run gives the same result alone or inside
    any sweep.
    """
    if len(seeds) == 0:
        raise ValueError("need at least one seed")
    root = jax.random.key(base_seed)
    return jnp.stack([jax.random.fold_in(root, s) for s in seeds])


MODES = ("map", "vmap")


def _num_runs(keys: jax.Array, hparams: HParams) -> int:
    """The sweep's number of runs: one per key, with one row of ``hparams`` each (else a
    ValueError naming the first field that disagrees, rather than runs silently dropped)."""
    if jnp.ndim(keys) < 1:
        raise ValueError(f"keys of shape {jnp.shape(keys)}: needs a leading runs axis (run_keys)")
    num_runs = keys.shape[0]
    for path, leaf in jax.tree_util.tree_leaves_with_path(hparams):
        if jnp.ndim(leaf) < 1 or jnp.shape(leaf)[0] != num_runs:
            raise ValueError(
                f"hparams{jax.tree_util.keystr(path)} has shape {jnp.shape(leaf)}: needs a "
                f"leading runs axis of {num_runs}, one row per key (stack or grid)"
            )
    return num_runs


def _mesh(num_runs: int) -> Mesh | None:
    devices = jax.devices()
    if len(devices) < 2 or num_runs % len(devices):
        return None
    return Mesh(np.asarray(devices), ("runs",))


def padded_runs(num_runs: int) -> int:
    """The runs a sweep of ``num_runs`` executes: a multiple of the device count, so that the
    runs axis splits evenly (5 runs on 2 devices execute 6, the last one twice)."""
    devices = jax.device_count()
    if devices < 2 or num_runs < 2:  # one run is not worth a copy
        return num_runs
    return -(-num_runs // devices) * devices


def _page_cache(base: Path) -> int:
    """Bytes of file-backed pages (page cache) charged to the cgroup at ``base``: the kernel
    reclaims them before it fails an allocation, and writing checkpoints fills them."""
    try:
        text = (base / "memory.stat").read_text()
    except OSError:
        return 0
    stat = dict(line.split() for line in text.splitlines() if len(line.split()) == 2)
    try:  # v1 reports its hierarchy's totals as total_*
        return sum(
            int(stat.get(f"total_{k}", stat.get(k, 0))) for k in ("active_file", "inactive_file")
        )
    except ValueError:
        return 0


def _cgroup_room(proc: Path, cgroup_root: Path) -> int | None:
    """Bytes the memory cgroup of this process (a container's limit) still allows, its page
    cache counted as free, the smallest over the limits that can be read (cgroup v2 and v1);
    None where none is set."""
    rooms = []
    try:
        lines = (proc / "self" / "cgroup").read_text().splitlines()
    except OSError:
        lines = []
    candidates = [("memory.max", "memory.current", cgroup_root)]
    candidates += [("memory.limit_in_bytes", "memory.usage_in_bytes", cgroup_root / "memory")]
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, path = parts
        if controllers == "":  # v2: one hierarchy
            candidates.append(("memory.max", "memory.current", cgroup_root / path.lstrip("/")))
        elif "memory" in controllers.split(","):
            base = cgroup_root / "memory" / path.lstrip("/")
            candidates.append(("memory.limit_in_bytes", "memory.usage_in_bytes", base))
    for limit_name, usage_name, base in candidates:
        try:
            limit = (base / limit_name).read_text().strip()
            if limit == "max":
                continue
            used = int((base / usage_name).read_text()) - _page_cache(base)
            rooms.append(int(limit) - max(used, 0))
        except (OSError, ValueError):
            continue
    return min(rooms) if rooms else None


def available_memory(proc: Path = Path("/proc"), cgroup_root: Path = Path("/sys/fs/cgroup")):
    """Bytes of memory this process can still allocate on Linux: the kernel's estimate
    (``MemAvailable``), capped by a container's cgroup limit; None where neither is known."""
    room = None
    try:
        for line in (proc / "meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                room = int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    limit = _cgroup_room(proc, cgroup_root)
    if limit is not None:
        room = limit if room is None else min(room, limit)
    return room


def _gb(n: float) -> str:
    return f"{n / 1e9:.2f} GB" if n >= 1e9 else f"{n / 1e6:.1f} MB"


class SweepTooLarge(MemoryError):
    """A sweep's training state would not fit in the memory left (:func:`check_memory`)."""


def check_memory(per_run: Any, executed_runs: int) -> None:
    """A :class:`SweepTooLarge` (a MemoryError), before anything compiles, where the training
    state of a sweep on the CPU cannot fit in the memory left: with Linux's overcommit such a
    sweep would otherwise fail part-way, typically killed with no message, once its replay
    buffers are filled in. ``per_run``:
    one run's state (arrays or shapes); ``executed_runs``: how many the sweep holds at once
    (padding included).

    Only the state is counted: checkpoints copy it to the host as well, so a sweep that
    checkpoints may still need up to about twice as much. ``DCJAX_MEMORY_CHECK=0`` skips the
    check (e.g. with swap space, which the estimate leaves out)."""
    if os.environ.get("DCJAX_MEMORY_CHECK") == "0":
        return
    if jax.local_devices()[0].platform != "cpu":
        return  # on accelerators XLA's own out-of-memory error names the sizes
    room = available_memory()
    if room is None:
        return
    # PRNG key leaves have an itemsize too (8 bytes for threefry's two words).
    one = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree.leaves(per_run))
    need = one * executed_runs
    if need > room:
        raise SweepTooLarge(
            f"the training state of {executed_runs} runs needs {_gb(need)} ({_gb(one)} per run, "
            f"its replay buffer included) and {_gb(room)} of memory is available: train "
            "fewer runs at a time, or with a smaller buffer_size (DCJAX_MEMORY_CHECK=0 to try "
            "anyway, e.g. with swap space)"
        )


def _pad(tree, num_runs: int, padded: int):
    """Repeat the last run up to ``padded`` runs (the copies' results are dropped)."""
    if padded == num_runs:
        return tree
    idx = np.concatenate([np.arange(num_runs), np.full(padded - num_runs, num_runs - 1)])
    return jax.tree.map(lambda x: x[idx], tree)


def _spread(tree, num_runs: int, padded: int, mesh: Mesh | None):
    """A tree of ``num_runs`` runs padded to ``padded`` and split over ``mesh``."""
    return place(_pad(tree, num_runs, padded), mesh)


def _template(tree, num_runs: int):
    """The shapes of the real runs of a padded sweep's ``jax.eval_shape`` output."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct((num_runs, *x.shape[1:]), x.dtype), tree)


def _on_host(combine, *xs):
    """``combine`` (a function of a list of NumPy arrays) of the arrays ``xs`` fetched to the
    host; PRNG key arrays go through their key data and come back as key arrays."""
    if jnp.issubdtype(xs[0].dtype, jax.dtypes.prng_key):
        data = combine([np.asarray(jax.device_get(jax.random.key_data(x))) for x in xs])
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(xs[0]))
    return combine([np.asarray(jax.device_get(x)) for x in xs])


def _gather(tree, num_runs: int, mesh: Mesh | None):
    """The real runs of a sweep's output; from several devices, on the host (NumPy arrays,
    PRNG keys as key arrays).

    A sharded output is fetched device by device rather than sliced on the devices: slicing
    runs a collective, and several in flight can deadlock XLA's CPU devices, whose threads
    wait for each other (measured: an abort after the rendezvous timeout on 2 cores).
    """
    if mesh is None:
        return tree
    return jax.tree.map(lambda x: _on_host(lambda a: a[0][:num_runs], x), tree)


def use_cpu_cores(
    count: int | None = None,
    threads: int | None = None,
    tree_reductions: bool = False,
    nan_min_max: bool = False,
    ynn_reductions: bool = False,
    unroll_threshold: int | None = None,
) -> int:
    """Make ``count`` CPU cores (default: all) separate JAX devices, so that sweeps spread
    their runs over them (measured on 2 cores: 5 crosswalk runs vmapped, 40.7k samples/s on one
    device, 86.8k on two). Call it before JAX's first computation; returns the device count.

    ``threads``: the size of XLA's CPU thread pool, which all devices share (default: one
    thread per core). A training run is thousands of tiny operations in a row, and with two
    threads XLA hands them back and forth between the cores: one device with one thread ran
    one crosswalk DQN run 1.5x faster on the 2-core machine (54.1k samples/s against 35.5k), while
    two devices need two threads (with one, they take turns). A ``map`` sweep of R runs shares
    the pool among R programs: one thread per run measured fastest (five crosswalk runs, 90.2k
    samples/s against 71.8k with two threads and 68.6k with eight). XLA splits large reductions by
    thread count, so results differ in the last bits between thread settings (as ``vmap``
    results do between one run per device and several); a given setting always gives the
    same results.

    It also makes JAX unroll its random-bit generator on the CPU (:func:`unroll_threefry_on_cpu`:
    the same bits, faster).

    ``tree_reductions``: keep XLA's rewrite of every reduction over more than 32 elements into
    a tree of partial sums (reduce-window, then reduce). The rewrite buys accuracy on long sums,
    which this code does not have (at most a few thousand float32 terms), and XLA runs
    reduce-windows slowly on a CPU: without it a whole crosswalk DQN run is 8-13% faster on the
    2-core machine (benchmarks/). Also a rounding difference, so also a setting to keep fixed.

    ``nan_min_max``: keep XLA's NaN-propagating minimum and maximum. By default they are its
    plain machine min / max (``--xla_cpu_enable_fast_min_max``), which XLA's CPU code emits
    with one compare and blend per element fewer: identical results wherever no NaN occurs
    (tested), 4% faster for a crosswalk DQN run (benchmarks/). A NaN reaching a ReLU may then
    come out as 0, so the learner reports non-finite parameters itself (``params_finite``, a
    warning from :func:`run`). An ``XLA_FLAGS`` setting of the flag is kept as it is.

    ``ynn_reductions``: keep XLA's YNNPACK fusions of reductions. By default only matrix
    products go to YNNPACK (``--xla_cpu_experimental_ynn_fusion_type=``
    ``LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT``) and XLA emits the reductions itself: YNNPACK's took
    10 ns per element for a (2048, 10) reward sum. Measured on the 2-core machine (one thread,
    interleaved): the 10-boat fisheries step 4% faster (identical samples), one crosswalk DQN
    run 1.007x (identical parameters), five vmapped 1.027x (the last bits of some sums differ).
    An ``XLA_FLAGS`` setting of the flag is kept as it is.

    ``unroll_threshold``: LLVM's size limit for unrolling short loops completely (None: its
    default, 300). XLA emits an elementwise operation on an array of shape (rows, k) as a loop
    over rows around a loop over the k columns; LLVM unrolls that inner loop completely for k
    from about 10 to 32 and then leaves it as scalar code, where the loop it would otherwise
    vectorise runs several times faster. A network of width 32 or 16 on a batch of 32 is made
    of such arrays (a bias and ReLU on (32, 32): 700 ns, 95 ns at 50). Measured at 50 on the
    2-core machine's AVX-512 CPU: one crosswalk DQN run 1.11x (55.1k to 61.6k samples/s, one
    thread), five vmapped on two devices 1.12x, one single-boat fisheries run 1.14x (one
    thread); on an AVX2 EPYC (family 25 model 1) no gain (0.99x and 1.03x); on an AVX-512
    EPYC (family 26 model 2) within the day's noise (five vmapped: 1.01x); both
    environments' steps unchanged (their samples identical). Not the default: some sums round
    differently, so runs take other trajectories than the default's on the same CPU (five
    single-pedestrian crosswalk seeds of 500k samples, on 2026-12-15's CPU: one ended on a
    policy that waits, success 81% against 99.6%; over ten seeds 70% against 82%; the README's
    Training section has how fragile that result is on any setting). Ignored when an accelerator
    plugin is installed (the option would reach its compiler too) or where ``XLA_FLAGS`` sets
    ``-unroll-threshold`` already.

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
    if jax.default_backend() == "cpu" and (jax.device_count() != count or late):
        what = f"{count}" if threads is None else f"{count}, threads={threads}"
        if unroll_threshold is not None:
            what += f", unroll_threshold={unroll_threshold}"
        warnings.warn(
            f"JAX already runs with {jax.device_count()} CPU device(s); use_cpu_cores({what}) "
            "must come before the first JAX computation",
            stacklevel=2,
        )
    return jax.device_count()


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
    (tested); measured: crosswalk DQN 5% faster (one run and five vmapped), compile time
    unchanged. Uses JAX internals; where they differ (another JAX version) it changes nothing
    and returns False.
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


def place(tree, mesh: Mesh | None):
    """Split a tree with a leading runs axis over ``mesh`` (from :func:`program`), if any."""
    if mesh is None:
        return tree
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec("runs")))


@functools.lru_cache(maxsize=64)
def program(fn, num_runs: int, donate: bool = False):
    """Jit ``fn`` (a function of per-run arguments) over a leading runs axis, vectorised.

    With several devices the runs axis is split across them (``shard_map``). A run's result
    agrees with the same run alone (``map``) only up to float rounding (measured: 1e-7 after
    one chunk, growing through training), but it is the same whatever the number of runs per
    device from two up, and wherever the run sits among them (measured for widths 2 to 10: the
    crosswalk and single-boat fisheries DQNs, the tests' small MDP, ``tests/test_dqn.py``; F2's
    quick preset on one device and on two): adding seeds to a sweep, or spreading it over more
    devices, leaves every run's result as it was as long as no device is left with a single
    run, which rounds differently again.
    The ``map`` mode does not use this: see :class:`Executor`.

    Cached: the same ``fn`` (e.g. one trainer's ``chunk``) is compiled once per shape, however
    many sweeps run it.
    """
    per_device = jax.vmap(fn)
    mesh = _mesh(num_runs)
    if mesh is not None:
        spec = PartitionSpec("runs")
        per_device = jax.shard_map(
            per_device, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False
        )
    return jax.jit(per_device, donate_argnums=0 if donate else ()), mesh


@functools.lru_cache(maxsize=64)
def _single(fn, donate: bool = False):
    """``fn`` jitted for one run (a ``map`` sweep's program); cached like :func:`program`."""
    return jax.jit(fn, donate_argnums=0 if donate else ())


def _map_device(i: int):
    """Where run ``i`` of a ``map`` sweep executes: the local devices in turn; None (JAX's
    default device, uncommitted, as the vmap path on one device) where there is one only,
    and on the CPU (XLA's CPU devices share one thread pool, and each device would compile
    its own copy of the programs)."""
    devices = jax.local_devices()
    if len(devices) == 1 or devices[0].platform == "cpu":
        return None
    return devices[i % len(devices)]


def _host_stack(trees: list):
    """Per-run trees -> one tree of host arrays with a leading runs axis (keys stay keys)."""
    return jax.tree.map(lambda *xs: _on_host(np.stack, *xs), *trees)


def _on_every_run(fn, *per_run_args: list, compiled: bool = True) -> list:
    """``fn`` on every run's arguments at once, one Python thread per run, each waiting for
    its run's result (XLA releases the GIL while a program executes).

    One thread dispatching them in turn executed them one after the other on XLA's CPU
    client; from threads they share its thread pool. Unless ``compiled``, the first run goes
    first, alone, so that the others find the program compiled.
    """
    runs = list(zip(*per_run_args, strict=True))
    call = lambda args: jax.block_until_ready(fn(*args))
    done = [] if compiled else [call(runs[0])]
    rest = runs[len(done) :]
    if len(rest) <= 1:
        return done + [call(args) for args in rest]
    with concurrent.futures.ThreadPoolExecutor(
        max_workers=len(rest), thread_name_prefix="dcjax-run"
    ) as pool:
        return done + list(pool.map(call, rest))


def _run(tree, i: int):
    """Run ``i`` of a tree with a leading runs axis."""
    return jax.tree.map(lambda x: x[i], tree)


class Executor:
    """How a sweep's runs execute; :func:`run`, :func:`train` and the benchmarks use it.

    * ``mode="map"``: every run is the single-run program, executed concurrently with the
      others (one thread per run; on accelerators the runs take the devices in turn). A run's
      result is bit-identical alone or in any sweep. Measured on 2 cores, five crosswalk DQN
      runs: see the README (this replaced a ``lax.map`` over the runs inside one program,
      which copied every run's 286 MB replay buffer in and out of the loop at every chunk).
    * ``mode="vmap"``: the runs vectorised in one program, split over the devices
      (:func:`program`); results differ from ``map``'s in the last bits, and are the same
      in any sweep that puts two or more runs on every device.

    ``spread`` puts a tree with a leading runs axis into the executor's form (a list of
    per-run trees for ``map``, arrays split over the devices for ``vmap``), ``gather`` brings
    it back to the host with the leading axis; ``init`` and ``chunk`` take spread arguments.
    """

    def __init__(self, trainer: Trainer, num_runs: int, mode: str = "map"):
        if mode not in MODES:
            raise ValueError(f"invalid mode={mode!r}: one of {MODES}")
        if not isinstance(num_runs, int) or num_runs < 1:
            raise ValueError(f"invalid num_runs={num_runs!r}: needs an int >= 1")
        self.trainer, self.num_runs, self.mode = trainer, num_runs, mode
        self._chunk_ran = False
        if mode == "vmap":
            self.padded = padded_runs(num_runs)
            self._init, self.mesh = program(trainer.init, self.padded)
            self._chunk, _ = program(trainer.chunk, self.padded, donate=True)
        else:
            self.padded, self.mesh = num_runs, None
            self._init = _single(trainer.init)
            self._chunk = _single(trainer.chunk, donate=True)

    def spread(self, tree):
        if self.mode == "vmap":
            return _spread(tree, self.num_runs, self.padded, self.mesh)
        return [jax.device_put(_run(tree, i), _map_device(i)) for i in range(self.num_runs)]

    def gather(self, tree):
        if self.mode == "vmap":
            return _gather(tree, self.num_runs, self.mesh)
        return _host_stack(tree)

    def init(self, keys, hparams):
        if self.mode == "vmap":
            return self._init(keys, hparams)
        return _on_every_run(self._init, keys, hparams, compiled=False)

    def chunk(self, state, hparams) -> tuple[Any, dict[str, np.ndarray]]:
        """One chunk of every run; the metrics on the host, (runs,) each."""
        if self.mode == "vmap":
            state, metrics = self._chunk(state, hparams)
            return state, {k: np.asarray(v)[: self.num_runs] for k, v in metrics.items()}
        outs = _on_every_run(self._chunk, state, hparams, compiled=self._chunk_ran)
        self._chunk_ran = True
        metrics = _host_stack([m for _, m in outs])
        return [s for s, _ in outs], metrics

    def train(self, keys, hparams):
        """Every run's whole training (``trainer.train``) from spread arguments, gathered."""
        if self.mode == "vmap":
            fn, _ = program(self.trainer.train, self.padded)
            return self.gather(fn(keys, hparams))
        return _host_stack(
            _on_every_run(_single(self.trainer.train), keys, hparams, compiled=False)
        )

    def template(self, keys, hparams):
        """The shapes of the real runs' state (leading runs axis), for a checkpoint restore."""
        if self.mode == "vmap":
            return _template(jax.eval_shape(self._init, keys, hparams), self.num_runs)
        one = jax.eval_shape(self._init, keys[0], hparams[0])
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct((self.num_runs, *x.shape), x.dtype), one)

    def check_memory(self, keys, hparams):
        """:func:`check_memory` for these (spread) arguments; returns :meth:`template`."""
        template = self.template(keys, hparams)
        one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), template)
        check_memory(one, self.padded)
        return template

    def compile(self, keys, hparams) -> None:
        """Compile ``init`` and ``chunk`` for these (spread) arguments' shapes."""
        shard = None  # where init puts the state: split over the runs axis, or on a device
        if self.mode == "map":
            keys, hparams = keys[0], hparams[0]  # the first run's (its device's) programs
            device = _map_device(0)
            shard = None if device is None else SingleDeviceSharding(device)
        elif self.mesh is not None:
            shard = NamedSharding(self.mesh, PartitionSpec("runs"))
        self._init.lower(keys, hparams).compile()
        state = jax.eval_shape(self._init, keys, hparams)
        if shard is not None:
            state = jax.tree.map(
                lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=shard), state
            )
        self._chunk.lower(state, hparams).compile()


# One worker: compiles already use both cores of a small machine, so two at once gain nothing
# (measured); what pays is compiling while another sweep executes.
_AHEAD = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="dcjax-compile")


def compile_ahead(
    trainer: Trainer, keys: jax.Array, hparams: HParams, mode: str = "map"
) -> concurrent.futures.Future:
    """Compile a sweep's programs (``init`` and ``chunk``) on a background thread.

    A later :func:`run` with arguments of the same shapes and ``mode`` finds them compiled, so
    their compilation overlaps whatever runs meanwhile, e.g. another sweep's training
    (measured on 2 cores: a 10-boat program compiled during another's 10 s of training, 28.7 s
    one after the other, 22.1 s overlapped). Only shapes matter: ``hparams`` may hold
    placeholders of the real values' structure. Compilations queue and run one at a time.
    Call ``.result()`` on the returned future before that ``run`` (a run started earlier
    compiles the programs again); it re-raises any error of the compilation.
    """
    ex = Executor(trainer, _num_runs(keys, hparams), mode)
    return _AHEAD.submit(lambda: ex.compile(ex.spread(keys), ex.spread(hparams)))


@dataclasses.dataclass
class SweepResult:
    state: Any  # the final TrainState of every run (leading runs axis)
    metrics: dict[str, np.ndarray]  # each (runs, chunks)
    wall_time_s: float
    resumed_from_chunk: int = 0

    def final(self, name: str) -> np.ndarray:
        return self.metrics[name][:, -1]

    def diverged(self) -> dict[int, int]:
        """run -> the first chunk (1-based) after which its parameters were not finite."""
        finite = self.metrics.get("params_finite")
        if finite is None:
            return {}
        bad = np.asarray(finite) == 0
        return {int(r): int(np.argmax(bad[r])) + 1 for r in np.flatnonzero(bad.any(axis=1))}

    def select(self, runs: list[int]) -> SweepResult:
        """The result of some runs only (in that order), e.g. one method of a joint sweep."""
        idx = np.asarray(runs, dtype=np.int64)
        return dataclasses.replace(
            self,
            state=jax.tree.map(lambda x: x[idx], self.state),
            metrics={k: v[idx] for k, v in self.metrics.items()},
        )


def train(
    trainer: Trainer, keys: jax.Array, hparams: HParams, mode: str = "map"
) -> tuple[Any, dict]:
    """The whole sweep, each run one jitted program (no progress, no checkpoints)."""
    ex = Executor(trainer, _num_runs(keys, hparams), mode)
    keys, hparams = ex.spread(keys), ex.spread(hparams)
    ex.check_memory(keys, hparams)
    state, metrics = ex.train(keys, hparams)
    return state, {k: np.asarray(v) for k, v in metrics.items()}


def _write_csv(path: Path, metrics: dict, settings: list[dict]) -> None:
    names = sorted(metrics)
    runs, chunks = metrics[names[0]].shape
    setting_names = sorted({k for s in settings for k in s})
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["run", *setting_names, "chunk", *names])
    for r in range(runs):
        for c in range(chunks):
            writer.writerow(
                [
                    r,
                    *(settings[r].get(k, "") for k in setting_names),
                    c,
                    *(f"{float(metrics[n][r, c]):.6g}" for n in names),
                ]
            )
    with checkpoint.atomic_file(path, "w") as f:
        f.write(buf.getvalue())


def _stack(history: dict[str, list]) -> dict[str, np.ndarray]:
    """Per-chunk metric lists -> arrays (runs, chunks)."""
    return {k: np.stack(v, axis=1) for k, v in history.items()}


def _tensorboard(log_dir: Path | None):
    if log_dir is None:
        return None
    try:  # optional: only when the user has tensorboardX installed
        from tensorboardX import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(log_dir))


def _warn_diverged(history: dict[str, list], warned: set[int], chunk: int) -> None:
    """Warn once per run whose parameters stopped being finite (``params_finite`` = 0)."""
    if "params_finite" not in history:
        return
    bad = [int(r) for r in np.flatnonzero(history["params_finite"][-1] == 0) if r not in warned]
    if bad:
        warned.update(bad)
        warnings.warn(
            f"run(s) {bad} have non-finite parameters after chunk {chunk}: training diverged "
            "(a smaller learning rate?)",
            RuntimeWarning,
            stacklevel=3,
        )


_now = time.perf_counter  # the clock of the checkpoint schedule (a seam for its test)


def _digest(tree: Any) -> str:
    """A short fingerprint of a pytree's values (and its structure)."""
    h = hashlib.sha256(str(jax.tree.structure(tree)).encode())
    for leaf in jax.tree.leaves(tree):
        value = jax.random.key_data(leaf) if _is_key_array(leaf) else leaf
        array = np.ascontiguousarray(np.asarray(value))
        h.update(str(array.dtype).encode() + str(array.shape).encode() + array.tobytes())
    return h.hexdigest()[:16]


def _is_key_array(x) -> bool:
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def code_version() -> str | None:
    """The git commit of this checkout (with "+changes" when the tree is dirty), if any."""
    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(
            ["git", "-C", str(root), "describe", "--always", "--dirty=+changes"],
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def resume_record(trainer: Trainer, keys, hparams: HParams, settings, total: int) -> dict:
    """What a result depends on, saved with a sweep's state: a resume must match it."""
    fields = {f.name: getattr(hparams, f.name) for f in dataclasses.fields(hparams)}
    return {
        "config": json.loads(json.dumps(dataclasses.asdict(trainer.config), default=str)),
        "hparams": {name: _digest(value) for name, value in fields.items()},
        "keys": _digest(keys),
        "settings": json.loads(json.dumps(settings, default=str)),
        "num_chunks": total,
        "environment": dict(zip(("train", "eval"), trainer.environment, strict=True)),
        "code_version": code_version(),
    }


def check_resume(saved: dict | None, now: dict, path) -> None:
    """Refuse a resume whose settings differ from the saved state's, naming each difference;
    a changed code version is reported, not refused (long runs resume across commits). A
    state saved before these records existed is checked by its structure only."""
    if saved is None:
        return
    problems = []
    for k in sorted(set(saved["config"]) | set(now["config"])):
        if saved["config"].get(k) != now["config"].get(k):
            was, new = saved["config"].get(k), now["config"].get(k)
            problems.append(f"config.{k}: saved {was!r}, now {new!r}")
    for k in sorted(set(saved["hparams"]) | set(now["hparams"])):
        if saved["hparams"].get(k) != now["hparams"].get(k):
            problems.append(f"hparams.{k} differ")
    if saved["keys"] != now["keys"]:
        problems.append("the seeds (run keys) differ")
    if saved["settings"] != now["settings"]:
        problems.append("the runs' settings differ")
    if saved["num_chunks"] != now["num_chunks"]:
        problems.append(f"num_chunks: saved {saved['num_chunks']}, now {now['num_chunks']}")
    for which, name in (("train", "training"), ("eval", "evaluation")):
        # States saved before this record existed are not compared.
        was, new = saved.get("environment", {}).get(which), now["environment"].get(which)
        if was is not None and was != new:
            problems.append(f"the {name} environment: saved {was}, now {new}")
    if problems:
        raise ValueError(
            f"{path} was saved by a sweep with other settings, and resuming would mix two "
            f"experiments: {'; '.join(problems)}. Delete it to start again, or resume with the "
            "settings it was saved with"
        )
    if saved.get("code_version") != now.get("code_version"):
        warnings.warn(
            f"{path}: resuming a state saved by code version {saved.get('code_version')} "
            f"with {now.get('code_version')}",
            stacklevel=3,
        )


def run(
    trainer: Trainer,
    keys: jax.Array,
    hparams: HParams,
    *,
    settings: list[dict] | None = None,
    csv_path: Path | None = None,
    checkpoint_path: Path | None = None,
    checkpoint_every: int | None = None,
    checkpoint_seconds: float = 60.0,
    save_last: bool = True,
    stop_after: int | None = None,
    progress: bool = True,
    desc: str = "training",
    mode: str = "map",
    num_chunks: int | None = None,
) -> SweepResult:
    """Train every run chunk by chunk; resume from ``checkpoint_path`` if it exists.

    ``num_chunks``: the run length in chunks, if not the config's (with
    ``HParams.schedule_samples`` set to match, runs of several budgets share one program).
    ``stop_after``: return after this many chunks in total (for tests of interruption).
    Results are bit-identical to :func:`train` and to an uninterrupted run.

    The whole training state (replay buffers included: 286 MB per crosswalk DQN run) is saved
    to ``checkpoint_path`` after the last chunk and, on the way, after every
    ``checkpoint_every`` chunks, or by default (None) after the first chunk that ends at least
    ``checkpoint_seconds`` after the previous save, and at least nine times the previous
    save's own duration, so that saving takes at most about a tenth of the time (ten
    crosswalk DQN runs took 5-8 s to save, about as long as a chunk of their training).
    Where it is saved changes no result. ``save_last=False`` skips the save after the last
    chunk, for a caller that keeps the result itself and would only delete the file.
    """
    num_runs = _num_runs(keys, hparams)
    settings = settings or [{} for _ in range(num_runs)]
    if len(settings) != num_runs:
        raise ValueError(f"{len(settings)} settings for {num_runs} runs")
    hparams.check()
    if checkpoint_every is not None and (
        not isinstance(checkpoint_every, int)
        or isinstance(checkpoint_every, bool)
        or checkpoint_every < 1
    ):
        raise ValueError(
            f"invalid checkpoint_every={checkpoint_every!r}: needs an int >= 1 or None"
        )
    if (
        not isinstance(checkpoint_seconds, int | float)
        or isinstance(checkpoint_seconds, bool)
        or not checkpoint_seconds >= 0  # NaN fails too
    ):
        raise ValueError(f"invalid checkpoint_seconds={checkpoint_seconds!r}: needs a number >= 0")
    if stop_after is not None and (not isinstance(stop_after, int) or stop_after < 0):
        raise ValueError(f"invalid stop_after={stop_after!r}: needs an int >= 0 or None")
    total = trainer.config.num_chunks if num_chunks is None else num_chunks
    if not isinstance(total, int) or total < 1:
        raise ValueError(f"invalid num_chunks={num_chunks!r}: needs an int >= 1")
    record = resume_record(trainer, keys, hparams, settings, total)
    # The chunk program donates the state: XLA updates the replay buffers in place.
    ex = Executor(trainer, num_runs, mode)
    keys, hparams = ex.spread(keys), ex.spread(hparams)
    template = ex.check_memory(keys, hparams)
    t0 = time.perf_counter()

    history: dict[str, list] = {}
    start = 0
    if checkpoint_path is not None and Path(checkpoint_path).exists():
        # Checkpoints hold the real runs only, so a sweep resumes on any number of devices.
        try:
            # A state may hold infinities by design (a best score of -inf before any
            # evaluation); divergence is the learner's params_finite metric.
            state, meta = checkpoint.restore(checkpoint_path, template, allow_nonfinite=True)
        except ValueError as err:
            raise ValueError(
                f"{err}. It is the state of an interrupted run with other settings (another "
                "learner configuration, network or number of runs): delete it to start again, "
                "or resume with the settings it was saved with"
            ) from err
        check_resume(meta.get("resume"), record, checkpoint_path)
        start = int(meta["chunk"])
        if start > total:
            raise ValueError(
                f"{checkpoint_path} holds {start} chunks, more than this run's {total}: it is "
                "another experiment's state; delete it to start again"
            )
        history = {k: [np.asarray(c) for c in v] for k, v in meta["metrics"].items()}
        state = ex.spread(state)
    else:
        state = ex.init(keys, hparams)
    resumed = start
    writer = _tensorboard(Path(csv_path).with_suffix("") if csv_path else None)
    end = total if stop_after is None else min(total, stop_after)
    bar = tqdm(total=total, initial=start, desc=desc, unit="chunk", disable=not progress)
    diverged: set[int] = set()
    last_save, save_s = _now(), 0.0
    for c in range(start, end):
        state, metrics = ex.chunk(state, hparams)
        for k, v in metrics.items():
            history.setdefault(k, []).append(v)
        _warn_diverged(history, diverged, c + 1)
        if progress:
            bar.update(1)
            shown = {
                k: float(np.mean(history[k][-1])) for k in ("eval_score", "loss") if k in history
            }
            bar.set_postfix({k: f"{v:.3g}" for k, v in shown.items()})
        if csv_path is not None:
            _write_csv(Path(csv_path), _stack(history), settings)
        if writer is not None:
            step = int(np.mean(history["samples"][-1]))
            for k in metrics:
                writer.add_scalar(k, float(np.mean(history[k][-1])), step)
        periodic = (
            (c + 1) % checkpoint_every == 0
            if checkpoint_every is not None
            else _now() - last_save >= max(checkpoint_seconds, 9 * save_s)
        )
        due = (c + 1 == end or periodic) and (save_last or c + 1 < total)
        if checkpoint_path is not None and due:
            t_save = _now()
            checkpoint.save(
                checkpoint_path,
                ex.gather(state),
                {
                    "chunk": c + 1,
                    "metrics": {k: [v.tolist() for v in vs] for k, vs in history.items()},
                    "resume": record,
                },
            )
            last_save = _now()
            save_s = last_save - t_save
    bar.close()
    stacked = _stack(history)
    return SweepResult(
        state=ex.gather(state),
        metrics=stacked,
        wall_time_s=time.perf_counter() - t0,
        resumed_from_chunk=resumed,
    )
