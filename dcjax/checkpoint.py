"""Save and restore pytrees (parameters, whole training states) with their configuration.

A checkpoint is one ``.npz`` file: every leaf under its tree path, plus a JSON record of the
configuration and of each leaf's shape and dtype. Restoring checks the stored leaves against a
template (the structure the caller expects) and says exactly what differs, so loading a network
into the wrong architecture fails with a readable message instead of a shape error deep in jit.
Files are written atomically (temporary file, then rename): :func:`atomic_file`, which the
metrics CSVs and the experiments' JSON use as well.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dcjax import distributed

_META = "__meta__"


def _path_name(path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)


def _is_key(x) -> bool:
    return jnp.issubdtype(getattr(x, "dtype", np.float32), jax.dtypes.prng_key)


def _signature(leaf) -> tuple[list[int], str]:
    """(shape, dtype) of an array, ShapeDtypeStruct or PRNG key array (dtype 'key')."""
    if _is_key(leaf):
        return list(leaf.shape), "key"
    return list(np.shape(leaf)), str(np.dtype(getattr(leaf, "dtype", np.asarray(leaf).dtype)))


def _umask() -> int:
    """The process's umask, read without changing it where Linux says it (``os.umask`` can only
    be read by setting it, which would race with any thread creating a file meanwhile)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_file(path: Path | str, mode: str = "wb"):
    """Open a temporary file beside ``path`` for writing; once the block ends without an
    exception it replaces ``path``, so a reader (or a resumed run) never sees half a file.

    The file gets the permissions ``open`` would give it (0666 less the umask): the temporary
    file's own are 0600, and results written with them could not be read by anyone else
    sharing the results directory. If the block raises (a full disk, Ctrl-C in the middle
    of a checkpoint of several GB), the temporary file is removed and ``path`` is left as it
    was. With several processes (:mod:`dcjax.distributed`) only process 0 writes: the
    others' blocks write to the null device."""
    path = Path(path)
    if not distributed.is_writer():
        with open(os.devnull, mode) as f:
            yield f
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def save(path: Path | str, tree: Any, config: dict | None = None, sync: bool = True) -> Path:
    """Write ``tree`` (any pytree of arrays, PRNG keys included) and ``config`` to ``path``.

    With several processes (:mod:`dcjax.distributed`) process 0 writes it, and unless
    ``sync`` is False every process waits until it is written (each must then call this)."""
    path = Path(path)
    if not distributed.is_writer():
        if sync:
            distributed.barrier(f"checkpoint {path}")
        return path
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    arrays, record = {}, []
    for i, (p, leaf) in enumerate(leaves):
        shape, dtype = _signature(leaf)
        key_impl = str(jax.random.key_impl(leaf)) if _is_key(leaf) else None
        arrays[f"leaf_{i}"] = np.asarray(jax.random.key_data(leaf) if key_impl else leaf)
        record.append({"path": _path_name(p), "shape": shape, "dtype": dtype, "key": key_impl})
    meta = {"config": config or {}, "leaves": record}
    arrays[_META] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with atomic_file(path) as f:
        np.savez(f, **arrays)
    if sync:
        distributed.barrier(f"checkpoint {path}")
    return path


def _load(path: Path, arrays: bool) -> tuple[dict, list[np.ndarray]]:
    """(its record, its stored leaves if ``arrays``) of the checkpoint at ``path``; a
    FileNotFoundError if there is none, a ValueError naming the file if it is not one
    (truncated, another program's ``.npz``, not an archive at all)."""
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    if path.is_dir():
        raise ValueError(f"{path} is a directory, not a dcjax checkpoint (a .npz file)")
    with open(path, "rb") as f:
        if f.read(4) != b"PK\x03\x04":  # np.load takes anything else for a pickle, and says so
            raise ValueError(f"{path} is not a readable dcjax checkpoint (not an .npz archive)")
    try:
        # allow_pickle stays off: a checkpoint holds arrays only, never code to run.
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(bytes(data[_META]).decode())
            leaves = meta["leaves"]
            stored = [data[f"leaf_{i}"] for i in range(len(leaves))] if arrays else []
    except (zipfile.BadZipFile, EOFError, OSError, KeyError, TypeError, ValueError) as err:
        raise ValueError(
            f"{path} is not a readable dcjax checkpoint ({type(err).__name__}: {err})"
        ) from err
    return meta, stored


def read_config(path: Path | str) -> dict:
    """The configuration stored with a checkpoint, without loading its arrays."""
    return _load(Path(path), arrays=False)[0]["config"]


def restore(path: Path | str, template: Any, allow_nonfinite: bool = False) -> tuple[Any, dict]:
    """Load a checkpoint into the structure of ``template``; returns (tree, config).

    Raises a ValueError listing every leaf whose path, shape or dtype differs from the
    template's, checked on the stored arrays themselves (not only on the record written
    beside them), and, unless ``allow_nonfinite``, every floating leaf holding a NaN or an
    inf (a diverged network would otherwise load silently).
    """
    path = Path(path)
    meta, stored = _load(path, arrays=True)
    expected, treedef = jax.tree_util.tree_flatten_with_path(template)
    problems = []
    if len(expected) != len(stored):
        problems.append(f"{len(stored)} arrays stored, {len(expected)} expected")
        names = {_path_name(p) for p, _ in expected}
        stored_names = {rec["path"] for rec in meta["leaves"]}
        for label, extra in (
            ("missing", names - stored_names),
            ("not expected", stored_names - names),
        ):
            if extra:
                problems.append(f"{label}: {', '.join(sorted(extra))}")
    for (p, leaf), rec in zip(expected, meta["leaves"], strict=False):
        name = _path_name(p)
        shape, dtype = _signature(leaf)
        if rec["path"] != name:
            problems.append(f"leaf {rec['path']!r} stored where {name!r} is expected")
        elif rec["shape"] != shape or rec["dtype"] != dtype:
            problems.append(f"{name}: stored {rec['dtype']}{rec['shape']}, expected {dtype}{shape}")
    if not problems:
        for (p, leaf), value, rec in zip(expected, stored, meta["leaves"], strict=True):
            name = _path_name(p)
            if rec["key"]:
                continue  # key data: its record is its signature
            shape, dtype = _signature(leaf)
            if list(value.shape) != shape or str(value.dtype) != dtype:
                problems.append(
                    f"{name}: the stored array is {value.dtype}{list(value.shape)} (its record "
                    f"says {rec['dtype']}{rec['shape']}), expected {dtype}{shape}"
                )
            elif (
                not allow_nonfinite
                and np.issubdtype(value.dtype, np.inexact)
                and not np.all(np.isfinite(value))
            ):
                problems.append(f"{name}: non-finite values (NaN or inf)")
    if problems:
        shown = "; ".join(problems[:8]) + (
            f"; ... ({len(problems)} in all)" if len(problems) > 8 else ""
        )
        raise ValueError(f"checkpoint {path} does not match the expected structure: {shown}")
    leaves = []
    for value, rec in zip(stored, meta["leaves"], strict=True):
        value = jnp.asarray(value)
        leaves.append(jax.random.wrap_key_data(value, impl=rec["key"]) if rec["key"] else value)
    return jax.tree.unflatten(jax.tree.structure(template), leaves), meta["config"]
