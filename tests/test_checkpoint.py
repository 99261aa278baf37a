"""dcjax.checkpoint: what a restore verifies."""

import json
import zipfile

import jax.numpy as jnp
import numpy as np
import pytest

from dcjax import checkpoint


def _rewrite_record(path, edit):
    """Rewrite a checkpoint's metadata record (the arrays stay), as a hand-edited or
    foreign file would have it."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(bytes(arrays["__meta__"]).decode())
    edit(meta)
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def test_a_stored_array_of_another_shape_is_refused_even_if_its_record_lies(tmp_path):
    path = checkpoint.save(tmp_path / "c.npz", {"w": jnp.zeros(7)})
    assert checkpoint._META == "__meta__"

    def lie(meta):
        meta["leaves"][0]["shape"] = [3]

    _rewrite_record(path, lie)
    with pytest.raises(ValueError, match=r"w: the stored array is float32\[7\]"):
        checkpoint.restore(path, {"w": jnp.zeros(3)})


def test_non_finite_parameters_are_refused_unless_asked(tmp_path):
    tree = {"w": jnp.array([1.0, jnp.nan]), "b": jnp.array([jnp.inf]), "n": jnp.int32(3)}
    path = checkpoint.save(tmp_path / "c.npz", tree)
    with pytest.raises(ValueError, match=r"w: non-finite.*b: non-finite|b: non-finite.*w: non"):
        checkpoint.restore(path, tree)
    restored, _ = checkpoint.restore(path, tree, allow_nonfinite=True)
    assert np.isnan(np.asarray(restored["w"][1]))


def test_a_truncated_checkpoint_gets_a_clear_error(tmp_path):
    path = checkpoint.save(tmp_path / "c.npz", {"w": jnp.arange(1000.0)})
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 30, 10):
        bad = tmp_path / f"cut{cut}.npz"
        bad.write_bytes(data[:cut])
        with pytest.raises(ValueError, match=f"{bad.name} is not a readable dcjax checkpoint"):
            checkpoint.restore(bad, {"w": jnp.zeros(1000)})


def test_a_corrupted_array_member_gets_a_clear_error(tmp_path):
    path = checkpoint.save(tmp_path / "c.npz", {"w": jnp.arange(1000.0)})
    with zipfile.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    members["leaf_0.npy"] = members["leaf_0.npy"][:100]  # a cut array inside a valid zip
    with zipfile.ZipFile(path, "w") as z:
        for name, blob in members.items():
            z.writestr(name, blob)
    with pytest.raises(ValueError, match="is not a readable dcjax checkpoint"):
        checkpoint.restore(path, {"w": jnp.zeros(1000)})
