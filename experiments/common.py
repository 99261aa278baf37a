"""Helpers shared by the experiment commands: atomic JSON results, argument checks, one
command at a time per results folder."""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import inspect
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

from dcjax import checkpoint, devices, distributed, memory
from experiments.training import DIVERGED


def write_json(path: Path, payload: dict) -> None:
    """Write ``payload`` atomically: a reader never sees a half-written results file (with
    several processes: process 0 writes it, and every process waits until it is written)."""
    with checkpoint.atomic_file(path, "w") as f:
        json.dump(payload, f, indent=2, sort_keys=False)
        f.write("\n")
    distributed.barrier(f"results {path}")  # several processes: the others read it next


def write_text(path: Path, text: str) -> None:
    """Write a report atomically (with several processes: process 0 writes it)."""
    with checkpoint.atomic_file(path, "w") as f:
        f.write(text)


class BadResults(ValueError):
    """A results file that cannot be read whole."""


def read_json(path: Path) -> dict:
    """A results file, whole, or a :class:`BadResults` naming it: a corrupted or cut file
    (results are written atomically, so a half-written one is another program's or a disk's
    doing) is never half-read."""
    path = Path(path)
    try:
        payload = json.loads(path.read_text())
    except UnicodeDecodeError as err:
        raise BadResults(f"{path} is not a text file ({err}); delete it to recompute") from err
    except json.JSONDecodeError as err:
        raise BadResults(
            f"{path} is not valid JSON (cut or corrupted at line {err.lineno}, column "
            f"{err.colno}); delete it to recompute it"
        ) from err
    if not isinstance(payload, dict):
        raise BadResults(f"{path} holds a {type(payload).__name__}, not a results record")
    return payload


LOCK_NAME = ".dcjax.lock"
_held: dict[Path, int] = {}  # folders this process holds, with its nesting depth


class FolderInUse(RuntimeError):
    """Another process is writing into the results folder."""


@contextlib.contextmanager
def exclusive(out: Path):
    """Hold ``out`` for this process: a second command writing into the same folder (the same
    job started twice, or a figure's own command beside ``reproduce``) stops at once with
    :class:`FolderInUse` naming the first, instead of racing it for the same files. The lock
    (``flock`` on ``out/.dcjax.lock``) goes with the process, also when it is killed, so a
    resumed run finds the folder free. Re-entrant within a process (``reproduce`` holds the
    folder, then each figure's run). Where the file system has no locks, nothing is held;
    with several processes (:mod:`dcjax.distributed`), process 0 holds it for all."""
    out = Path(out)
    if not distributed.is_writer():
        yield
        return
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    key = out.resolve()
    if key in _held:
        _held[key] += 1
        try:
            yield
        finally:
            _held[key] -= 1
        return
    try:
        import fcntl
    except ImportError:  # not POSIX
        fcntl = None
    f = open(out / LOCK_NAME, "a+")  # noqa: SIM115  (held until the end of the block)
    try:
        if fcntl is not None:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.seek(0)
                holder = f.read().strip() or "unknown process"
                raise FolderInUse(
                    f"{out} is in use by another dcjax command ({holder}): wait for it to "
                    "finish (a rerun then resumes its work), or write elsewhere with --out"
                ) from None
            except OSError:
                pass  # no locks on this file system
        f.seek(0)
        f.truncate()
        started = time.strftime("%Y-%m-%d %H:%M:%S")
        f.write(f"pid {os.getpid()}, started {started}: {' '.join(sys.argv)}\n")
        f.flush()
        _held[key] = 1
        try:
            yield
        finally:
            del _held[key]
            if [p.name for p in out.iterdir()] == [LOCK_NAME]:
                # Nothing written (a refused argument): leave no trace, not even the folder.
                (out / LOCK_NAME).unlink()
                if created:
                    out.rmdir()
    finally:
        f.close()  # releases the lock


def holds_out(fn):
    """Decorate a command's function that writes into its ``out`` argument: it runs holding
    that folder (:func:`exclusive`)."""
    signature = inspect.signature(fn)

    @functools.wraps(fn)
    def held(*args, **kwargs):
        with exclusive(Path(signature.bind(*args, **kwargs).arguments["out"])):
            return fn(*args, **kwargs)

    return held


def command(main):
    """Decorate a command's ``main(argv)``: the errors a user acts on rather than debugs (the
    folder in use by another command, a sweep too large for the memory left) end it with
    their message instead of a traceback."""

    @functools.wraps(main)
    def run(argv=None):
        try:
            out = main(argv)
        except (FolderInUse, memory.SweepTooLarge, BadResults) as err:
            raise SystemExit(f"error: {err}") from None
        if DIVERGED:
            listed = "; ".join(
                f"{d['sweep']} run {d['run']} after chunk {d['chunk']}" for d in DIVERGED
            )
            raise SystemExit(
                f"error: {len(DIVERGED)} run(s) diverged (non-finite parameters), their "
                f"results kept and marked in diverged.json: {listed}"
            )
        return out

    return run


SEED_STRIDE = 1000  # base seeds K and K + 1 never share a run seed below this many runs


def shifted_seeds(base_seed: int, count: int, offset: int = 0) -> list[int]:
    """The run seeds of a command under ``base_seed``: ``1000 * base_seed + offset + i``. A new
    base seed shifts every run clear of the last one's (and of the held-out seeds 100-104 that
    chose lambda, since base seed 0 uses fewer than 100)."""
    if isinstance(base_seed, bool) or not isinstance(base_seed, int) or base_seed < 0:
        raise ValueError(f"invalid base_seed={base_seed!r}: needs an int >= 0")
    if offset + count > SEED_STRIDE:
        raise ValueError(f"{offset + count} runs exceed the {SEED_STRIDE} seeds of a base seed")
    return [SEED_STRIDE * base_seed + offset + i for i in range(count)]


def _int_at_least(text: str, low: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
    return value


def positive_int(text: str) -> int:
    return _int_at_least(text, 1, "a positive integer")


def non_negative_int(text: str) -> int:
    return _int_at_least(text, 0, "an integer >= 0")


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {value}")
    return value


def out_dir(text: str) -> Path:
    """An ``--out`` folder: refused at once if it names a file or a place this process cannot
    write, rather than with a traceback once the work is done (it is created when needed)."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is a file, not a folder")
    parent = path
    while not parent.exists():  # the nearest existing folder, where mkdir will start
        parent = parent.parent
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{path} cannot be created: {parent} is a file")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{path}: no permission to write in {parent}")
    return path


def mean_stderr(values) -> dict:
    """``{"mean", "stderr"}`` of values (over seeds): the standard error uses ddof = 1 and is
    0 for a single value; the mean is None for no values."""
    v = np.asarray(values, float)
    return {
        "mean": float(v.mean()) if len(v) else None,
        "stderr": float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0,
    }


def join_processes(argv: list[str] | None = None) -> bool:
    """A command's first step: with ``--coordinator`` / ``--num-processes`` / ``--process-id``
    (or ``--distributed``, or JAX's environment variables), join the other processes of a
    multi-process run (:func:`dcjax.distributed.initialize`), before JAX starts. The command's
    own parser accepts the same options (:func:`dcjax.distributed.add_arguments`)."""
    # no abbreviations: the command's own options are left to its parser, whatever they are
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    distributed.add_arguments(parser)
    args, _ = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    return distributed.from_arguments(args, parser)


def use_all_cores() -> int:
    """The commands' device setting, before any JAX computation: every CPU core a JAX device,
    so that sweeps spread their runs over the cores (``DCJAX_CPU_DEVICES=N`` for N devices;
    ``DCJAX_CPU_THREADS=T`` sizes XLA's thread pool: ``DCJAX_CPU_DEVICES=1 DCJAX_CPU_THREADS=1``
    is the fastest setting for a single training run; ``DCJAX_UNROLL_THRESHOLD=50`` the faster
    code for small networks, which rounds differently: see ``devices.use_cpu_cores``)."""
    settings = {}
    for name, arg, parse in (
        ("DCJAX_CPU_DEVICES", "count", positive_int),
        ("DCJAX_CPU_THREADS", "threads", positive_int),
        ("DCJAX_UNROLL_THRESHOLD", "unroll_threshold", non_negative_int),
    ):
        value = os.environ.get(name)
        if value is not None:
            try:
                settings[arg] = parse(value)
            except argparse.ArgumentTypeError as e:
                raise SystemExit(f"{name}: {e}") from None
    return devices.use_cpu_cores(**settings)


# The instruction-set extensions XLA's CPU compiler can target: they change float rounding.
_ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_bf16")


def cpu_model() -> dict:
    """The CPU's model and its vector extensions, from /proc/cpuinfo (empty where there is
    none). XLA compiles for the CPU it runs on, so a result is bit-for-bit reproducible only on
    the same instruction set: with XLA's top ISA capped at AVX instead of this machine's AVX2,
    one chunk of the crosswalk DQN already gave other parameters."""
    text = _read_cpuinfo()
    return {} if text is None else _parse_cpuinfo(text)


def cpu_fingerprint(text: str | None = None) -> str:
    """A short hash of the CPU's model and every feature flag (``/proc/cpuinfo``, or
    ``text``), and of the platform: the same on machines whose CPUs XLA compiles alike.
    Without /proc/cpuinfo, the platform's processor name stands in."""
    if text is None:
        text = _read_cpuinfo() or ""
    fields = _first_processor(text)
    parts = [platform.machine(), platform.processor()]
    parts += [fields.get(k, "") for k in ("model name", "cpu family", "model")]
    parts.append(" ".join(sorted(fields.get("flags", "").split())))
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def _read_cpuinfo() -> str | None:
    try:
        with open("/proc/cpuinfo") as f:
            return f.read()
    except OSError:
        return None


def _first_processor(text: str) -> dict[str, str]:
    """The fields of the first processor of a /proc/cpuinfo text."""
    first = text.split("\n\n", 1)[0]
    return dict(
        (k.strip(), v.strip()) for k, _, v in (line.partition(":") for line in first.splitlines())
    )


def _parse_cpuinfo(text: str) -> dict:
    fields = _first_processor(text)
    flags = set(fields.get("flags", "").split())
    return {
        "model": fields.get("model name", ""),
        "family": fields.get("cpu family", ""),
        "model_number": fields.get("model", ""),
        "isa": [f for f in _ISA_FLAGS if f in flags],
    }


def machine() -> dict:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": jax.device_count(),
    }
