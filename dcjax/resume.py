"""What a sweep's result depends on, saved with its checkpoint, and the check that refuses a
resume with other settings (:func:`check_resume`)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.dqn import HParams, Trainer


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
