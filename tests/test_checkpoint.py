"""dcjax.checkpoint: what a restore verifies."""

import json
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcjax import checkpoint
from dcjax.networks import mlp_qmodel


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


@pytest.mark.slow
def test_checkpoint_refuses_a_different_architecture(tmp_path):
    small = mlp_qmodel(jnp.zeros(4), 3, (8,))
    big = mlp_qmodel(jnp.zeros(4), 3, (16,))
    path = checkpoint.save(tmp_path / "net.npz", small.init(jax.random.key(0)), {"hidden": [8]})
    restored, config = checkpoint.restore(path, small.init(jax.random.key(1)))
    assert config == {"hidden": [8]}
    np.testing.assert_array_equal(
        np.asarray(restored["params"]["MLP_0"]["Dense_0"]["kernel"]),
        np.asarray(small.init(jax.random.key(0))["params"]["MLP_0"]["Dense_0"]["kernel"]),
    )
    with pytest.raises(
        ValueError,
        match=r"Dense_0/kernel: stored float32\[4, 8\], expected "
        r"float32\[4, 16\]",
    ):
        checkpoint.restore(path, big.init(jax.random.key(0)))
    with pytest.raises(FileNotFoundError):
        checkpoint.restore(tmp_path / "missing.npz", small.init(jax.random.key(0)))


def test_a_file_that_is_not_a_checkpoint_is_named_in_the_error(tmp_path):
    good = checkpoint.save(tmp_path / "net.npz", {"w": jnp.ones(3)}, {"hidden": [8]})
    (tmp_path / "truncated.npz").write_bytes(good.read_bytes()[:200])
    np.savez(tmp_path / "other.npz", w=np.ones(3))  # another program's arrays, no record
    (tmp_path / "text.npz").write_text("not an archive")
    restore = lambda p: checkpoint.restore(p, {"w": jnp.ones(3)})
    for name in ("truncated", "other", "text"):
        for load in (checkpoint.read_config, restore):
            with pytest.raises(ValueError, match=rf"{name}\.npz is not a readable dcjax"):
                load(tmp_path / f"{name}.npz")
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        checkpoint.read_config(tmp_path / "missing.npz")
    (tmp_path / "checkpoints").mkdir()  # the folder given instead of one of its files
    with pytest.raises(ValueError, match="checkpoints is a directory, not a dcjax checkpoint"):
        checkpoint.read_config(tmp_path / "checkpoints")
    assert checkpoint.read_config(good) == {"hidden": [8]}
