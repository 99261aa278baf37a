"""dcjax.run_log: the per-chunk results files."""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np
import pytest

from dcjax import checkpoint, run_log


def test_results_files_are_written_whole_with_the_umasks_permissions(tmp_path):
    from experiments.common import write_json

    old = os.umask(0o027)
    try:
        checkpoint.save(tmp_path / "ck.npz", {"w": jnp.ones(3)}, {"a": 1})
        write_json(tmp_path / "r.json", {"a": 1})
        run_log.write_csv(tmp_path / "m.csv", {"loss": np.ones((1, 2))}, [{}])
    finally:
        os.umask(old)
    for name in ("ck.npz", "r.json", "m.csv"):  # mkstemp's own would be 0o600
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o640, name
    # Interrupted in the middle (a full disk, Ctrl-C): the old file stays, no temporary file.
    with pytest.raises(KeyboardInterrupt):
        with checkpoint.atomic_file(tmp_path / "r.json", "w") as f:
            f.write("{half")
            raise KeyboardInterrupt
    assert (tmp_path / "r.json").read_text() == '{\n  "a": 1\n}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.npz", "m.csv", "r.json"]
