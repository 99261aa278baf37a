"""How a sweep's runs execute, on one device or split over several.

:class:`Executor` has two modes. ``mode="map"`` runs every run's own single-run program, all
concurrently, so a run gives bit-identical results alone or in any sweep. ``mode="vmap"``
vectorises the runs into one program whose leading "runs" axis is sharded over all devices
with ``jax.sharding`` (padded to a multiple of the device count), so the same code spreads a
sweep over several GPUs, over the cores of a CPU made separate devices by
:func:`dcjax.devices.use_cpu_cores`, or over every device of several processes and hosts
(:mod:`dcjax.distributed`). :func:`compile_ahead` compiles a later sweep's programs
while the current one trains.
"""

from __future__ import annotations

import concurrent.futures
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec, SingleDeviceSharding

from dcjax import memory
from dcjax.dqn import HParams, Trainer

MODES = ("map", "vmap")


def count_runs(keys: jax.Array, hparams: HParams) -> int:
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


def _fetch(x) -> np.ndarray:
    """An array on the host: from this process's devices, or gathered from every process's
    (a collective: every process fetches the same arrays in the same order)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(jax.device_get(x))


def _on_host(combine, *xs):
    """``combine`` (a function of a list of NumPy arrays) of the arrays ``xs`` fetched to the
    host; PRNG key arrays go through their key data and come back as key arrays."""
    if jnp.issubdtype(xs[0].dtype, jax.dtypes.prng_key):
        data = combine([_fetch(jax.random.key_data(x)) for x in xs])
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(xs[0]))
    return combine([_fetch(x) for x in xs])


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


def place(tree, mesh: Mesh | None):
    """Split a tree with a leading runs axis over ``mesh`` (from :func:`program`), if any.

    With several processes (:mod:`dcjax.distributed`) every process holds the whole tree
    and puts its own devices' rows on them."""
    if mesh is None:
        return tree
    sharding = NamedSharding(mesh, PartitionSpec("runs"))
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    return jax.tree.map(lambda x: _global(x, sharding), tree)


def _global(x, sharding):
    """One process's whole host copy of ``x`` as an array over every process's devices."""
    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        impl = jax.random.key_impl(x)
        data = _global(jax.random.key_data(x), sharding)
        return jax.jit(lambda d: jax.random.wrap_key_data(d, impl=impl))(data)
    host = np.asarray(jax.device_get(x) if isinstance(x, jax.Array) else x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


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


def concurrently(fn, *per_run_args: list, compiled: bool = True) -> list:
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
      others (one thread per run; on accelerators the runs take the devices in turn). With
      several processes every process runs all of them on its own devices (the same results
      everywhere, and no speed-up: the commands use it for the small single-entity sweeps). A run's
      result is bit-identical alone or in any sweep (its speed: docs/performance.md; this replaced a
      ``lax.map`` over the runs inside one program, which copied every run's 286 MB replay buffer in
      and out of the loop at every chunk).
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

    def gather(self, tree, part=None):
        """``part``: a function that picks fields of a tree of runs (any leading axis), applied
        before anything is fetched."""
        part = part or (lambda t: t)
        if self.mode == "vmap":
            return _gather(part(tree), self.num_runs, self.mesh)
        return _host_stack([part(t) for t in tree])

    def init(self, keys, hparams):
        if self.mode == "vmap":
            return self._init(keys, hparams)
        return concurrently(self._init, keys, hparams, compiled=False)

    def chunk(self, state, hparams) -> tuple[Any, dict[str, np.ndarray]]:
        """One chunk of every run; the metrics on the host, (runs,) each."""
        if self.mode == "vmap":
            state, metrics = self._chunk(state, hparams)
            return state, {k: _fetch(v)[: self.num_runs] for k, v in metrics.items()}
        outs = concurrently(self._chunk, state, hparams, compiled=self._chunk_ran)
        self._chunk_ran = True
        metrics = _host_stack([m for _, m in outs])
        return [s for s, _ in outs], metrics

    def train(self, keys, hparams):
        """Every run's whole training (``trainer.train``) from spread arguments, gathered."""
        if self.mode == "vmap":
            fn, _ = program(self.trainer.train, self.padded)
            return self.gather(fn(keys, hparams))
        return _host_stack(concurrently(_single(self.trainer.train), keys, hparams, compiled=False))

    def template(self, keys, hparams):
        """The shapes of the real runs' state (leading runs axis), for a checkpoint restore."""
        if self.mode == "vmap":
            return _template(jax.eval_shape(self._init, keys, hparams), self.num_runs)
        one = jax.eval_shape(self._init, keys[0], hparams[0])
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct((self.num_runs, *x.shape), x.dtype), one)

    def check_memory(self, keys, hparams):
        """:func:`dcjax.memory.check_memory` for these (spread) arguments; returns
        :meth:`template`."""
        template = self.template(keys, hparams)
        one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), template)
        memory.check_memory(one, self.padded)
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


# One worker: compiles already use both cores of a small machine, so two at once gain nothing;
# what pays is compiling while another sweep executes.
_AHEAD = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="dcjax-compile")


def compile_ahead(
    trainer: Trainer, keys: jax.Array, hparams: HParams, mode: str = "map"
) -> concurrent.futures.Future:
    """Compile a sweep's programs (``init`` and ``chunk``) on a background thread.

    A later :func:`run` with arguments of the same shapes and ``mode`` finds them compiled, so
    their compilation overlaps whatever runs meanwhile, e.g. another sweep's training
    (docs/performance.md). Only shapes matter: ``hparams`` may hold
    placeholders of the real values' structure. Compilations queue and run one at a time.
    Call ``.result()`` on the returned future before that ``run`` (a run started earlier
    compiles the programs again); it re-raises any error of the compilation.
    """
    ex = Executor(trainer, count_runs(keys, hparams), mode)
    return _AHEAD.submit(lambda: ex.compile(ex.spread(keys), ex.spread(hparams)))
