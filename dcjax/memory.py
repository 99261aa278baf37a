"""The memory a sweep may use: the kernel's estimate capped by the container's limit, and a
check that refuses a sweep too large for it before anything compiles."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import jax
import numpy as np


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
