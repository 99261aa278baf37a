"""Sweeps over several processes and hosts, with JAX's multi-controller runtime.

Every process runs the same program: the same command with the same arguments, each with its
own ``process_id``. After :func:`initialize`, ``jax.devices()`` lists every process's devices,
so a ``vmap`` sweep (:class:`dcjax.parallel.Executor`) splits its runs axis over all of them;
each process feeds and executes its own devices' runs, and the results come back to every
process, gathered; a ``map`` sweep runs whole on every process. Files (results, checkpoints,
logs) are written once, by process 0 (:func:`is_writer`). On CPUs the processes exchange
arrays through gloo.

A command takes ``--coordinator HOST:PORT --num-processes N --process-id I``
(:func:`add_arguments`), or the environment variables ``JAX_COORDINATOR_ADDRESS``,
``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``; under Slurm or Open MPI, ``--distributed`` alone
lets JAX read its settings from the cluster.
"""

from __future__ import annotations

import argparse
import os

import jax

ENV = {
    "coordinator": "JAX_COORDINATOR_ADDRESS",
    "num_processes": "JAX_NUM_PROCESSES",
    "process_id": "JAX_PROCESS_ID",
}


def _settings(coordinator, num_processes, process_id) -> dict:
    """The arguments, else the environment's; each checked, naming the bad one."""
    given = {"coordinator": coordinator, "num_processes": num_processes, "process_id": process_id}
    out = {}
    for name, value in given.items():
        if value is None and os.environ.get(ENV[name]):
            value = os.environ[ENV[name]]
            if name != "coordinator":
                try:
                    value = int(value)
                except ValueError:
                    raise ValueError(f"{ENV[name]}={value!r}: needs an integer") from None
        out[name] = value
    c, n, i = out["coordinator"], out["num_processes"], out["process_id"]
    if c is not None:
        host, sep, port = str(c).rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"invalid coordinator {c!r}: needs HOST:PORT")
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
        raise ValueError(f"invalid num_processes={n!r}: needs an int >= 1")
    if i is not None and (isinstance(i, bool) or not isinstance(i, int) or i < 0):
        raise ValueError(f"invalid process_id={i!r}: needs an int >= 0")
    if n is not None and i is not None and i >= n:
        raise ValueError(f"process_id={i} outside 0..{n - 1} for num_processes={n}")
    return out


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    cluster: bool = False,
) -> bool:
    """Join the processes of one multi-process sweep; before any JAX computation.

    Returns whether this is a multi-process run: False (and nothing done) when neither the
    arguments nor the environment name a coordinator or a process count and ``cluster`` is
    False. ``cluster``: let JAX detect the settings it lacks (Slurm, Open MPI, Cloud TPU).
    """
    s = _settings(coordinator, num_processes, process_id)
    if not cluster and s["coordinator"] is None and s["num_processes"] is None:
        return False
    if not cluster and None in s.values():
        missing = sorted(k for k, v in s.items() if v is None)
        raise ValueError(
            f"a multi-process run needs the coordinator, num_processes and process_id; "
            f"missing: {', '.join(missing)} (or pass --distributed on a cluster JAX detects)"
        )
    # The CPU client's collectives (the gathers of results) go through gloo; without it a CPU
    # program cannot span processes. Other platforms use their own and ignore this setting.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=s["coordinator"],
        num_processes=s["num_processes"],
        process_id=s["process_id"],
    )
    return True


def is_writer() -> bool:
    """Whether this process writes the files: process 0, or the only one."""
    return jax.process_index() == 0


def multi_process() -> bool:
    return jax.process_count() > 1


def barrier(name: str) -> None:
    """With several processes, wait until every process gets here (after process 0 writes a
    file that the others read next: a later stage's input, say); else nothing."""
    if multi_process():
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The command-line options of :func:`initialize`."""
    group = parser.add_argument_group(
        "several processes (jax.distributed; every process runs the same command)"
    )
    group.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address")
    group.add_argument("--num-processes", type=int, metavar="N")
    group.add_argument("--process-id", type=int, metavar="I", help="0 .. N - 1")
    group.add_argument(
        "--distributed",
        action="store_true",
        help="on Slurm, Open MPI or Cloud TPU: JAX reads the settings from the cluster",
    )


def from_arguments(args: argparse.Namespace, parser: argparse.ArgumentParser) -> bool:
    """:func:`initialize` from :func:`add_arguments`' options; a bad value is a usage error."""
    try:
        return initialize(args.coordinator, args.num_processes, args.process_id, args.distributed)
    except ValueError as err:
        parser.error(str(err))
