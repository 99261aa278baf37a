"""experiments.ablation end to end at the tiny preset: every cell, the pairing, the tables,
and a rerun that finds everything done."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from experiments import ablation, ablation_report

pytestmark = pytest.mark.slow

FAST_COMPILE = "--xla_backend_optimization_level=0"  # as test_reproduce: the numbers mean nothing


def _run(out):
    flags = os.environ.get("XLA_FLAGS", "")
    if "--xla_backend_optimization_level" not in flags:
        flags = f"{flags} {FAST_COMPILE}".strip()
    cmd = [sys.executable, "-m", "experiments.ablation", "--preset", "tiny", "--out", str(out)]
    return subprocess.run(
        cmd, env={**os.environ, "XLA_FLAGS": flags}, capture_output=True, text=True, timeout=900
    )


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("ablation")
    done = _run(out)
    assert done.returncode == 0, done.stderr[-3000:]
    return out


def test_every_cell_and_its_pairing(tiny):
    payload = json.loads((tiny / "ablation.json").read_text())
    sweeps, summary = payload["sweeps"], payload["summary"]
    preset = payload["settings"]["preset"]
    seeds = preset["seeds"]
    assert list(summary["crosswalk"]) == ablation.crosswalk_cells(preset)
    for cell_name in ablation.crosswalk_cells(preset):
        cell = ablation.CROSSWALK_CELLS[cell_name]
        rows = summary["crosswalk"][cell_name]
        expected = {"dqn", *cell.fusions, *(f"{f}_correction" for f in cell.fusions)}
        assert set(rows) == expected, cell_name
        for method, row in rows.items():
            assert 0 <= row["success"]["estimate"] <= 1
            if cell_name != "default":
                assert row["success_vs_default"] is not None, (cell_name, method)
    # Correction factors reuse the default's single networks: the same checkpoints.
    names = ablation_report.crosswalk_sweeps
    for cell_name in ("delta_init=zero", "w=0.1", "fuse_slots=seen_plus_one"):
        assert names(cell_name)["single"] == names("default")["single"]
    assert names("env=released_2019")["single"] != names("default")["single"]
    assert names("timeout_terminal")["dqn"] != names("default")["dqn"]
    assert names("earlier")["maxsum_correction"] != names("w=0.1")["maxsum_correction"]
    # A difference of a cell to itself is zero: the default's DQN is the w = 0.1 cell's.
    zero = summary["crosswalk"]["w=0.1"]["dqn"]["success_vs_default"]
    assert zero["estimate"] == 0.0 and not zero["excludes_zero"]
    for entry in sweeps.values():
        assert len(entry["per_seed"]) == seeds
    assert list(summary["fisheries"]) == ablation.fisheries_cells(preset)
    for name, row in summary["fisheries"].items():
        assert (row.get("score_vs_default") is None) == (name == "default")


def test_tables_figure_and_a_rerun_that_resumes(tiny):
    md = (tiny / "ablation.md").read_text()
    assert "## Crosswalk" in md and "## Fisheries" in md
    for cell in ("default", "w=0.1"):
        assert f"| {cell} |" in md
    assert (tiny / "ablation.png").stat().st_size > 10_000
    before = json.loads((tiny / "ablation.json").read_text())["sweeps"]
    again = _run(tiny)
    assert again.returncode == 0, again.stderr[-3000:]
    after = json.loads((tiny / "ablation.json").read_text())["sweeps"]
    assert after == before  # nothing retrained: the same records, the same wall times
