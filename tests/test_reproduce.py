"""The crosswalk figures' analysis by hand, and ``experiments.reproduce`` end to end: the tiny
preset killed mid-way and resumed gives the report of an uninterrupted run."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from dcjax import checkpoint
from envs_jax import crosswalk as cw
from experiments import crosswalk_curves, crosswalk_pareto, frontier, policy_slices, report_claims
from experiments import report as report_module
from experiments.crosswalk_methods import load_q

# --------------------------------------------------------------------------------------------
# Analysis, hand-computed


def _run(config, crash, time_to_cross, success=None, seed=None):
    if success is None:
        success = 0.0 if time_to_cross is None else 1.0 - crash
    seed = config if seed is None else seed
    return {
        "config": config,
        "seed": seed,
        "crash": crash,
        "success": success,
        "timeout": 1.0 - crash - success,
        "time_to_cross": time_to_cross,
    }


def test_pareto_front_keeps_the_non_dominated_points_fastest_first():
    points = [(10.0, 2.0), (9.0, 5.0), (11.0, 0.0), (12.0, 0.0), (9.5, 5.0), (10.0, 3.0)]
    # (9, 5) fastest; (9.5, 5) is dominated by it; (10, 2) beats (10, 3); (11, 0) beats (12, 0).
    assert frontier.pareto_front(points) == [1, 0, 2]
    assert frontier.pareto_front([]) == []


def test_fastest_safe_and_the_representative_when_none_is_safe():
    runs = [_run(0, 0.0, 11.0), _run(1, 0.01, 8.0), _run(2, 0.0, 10.5), _run(3, 0.0, None)]
    assert frontier.fastest_safe(runs)["config"] == 2
    assert frontier.representative(runs) == (runs[2], True)
    unsafe = [_run(0, 0.02, 9.0), _run(1, 0.01, 12.0), _run(2, 0.01, 11.0)]
    assert frontier.fastest_safe(unsafe) is None
    assert frontier.representative(unsafe) == (unsafe[2], False)
    # A policy that waits: no collision, 45% success. Safe by the paper's criterion only.
    waits = [_run(0, 0.0, 21.1, success=0.45), _run(1, 0.0, 12.0, success=0.99)]
    assert frontier.fastest_safe(waits)["config"] == 1
    assert frontier.fastest_safe(waits[:1]) is None
    assert frontier.fastest_safe(waits[:1], "paper")["config"] == 0
    # Time-outs counted at 20 s: (0.45 * 21.1 + 0.55 * 20) / 1.0.
    assert frontier.time_with_timeouts(waits[0], 20.0) == pytest.approx(20.495)


def test_search_draws_the_papers_ranges_reproducibly():
    a, b = crosswalk_pareto.sample_configs(50), crosswalk_pareto.sample_configs(50)
    assert a == b
    fractions = [c["exploration_fraction"] for c in a]
    eps = [c["eps_end"] for c in a]
    assert 0 <= min(fractions) and max(fractions) <= 0.9 and max(fractions) > 0.6
    assert 0 <= min(eps) and max(eps) <= 0.1 and max(eps) > 0.06


def test_collisions_settle_at_the_first_evaluation_after_which_they_stay_low():
    samples = [20, 40, 60, 80, 100]
    crossing = [1.0] * 5
    assert crosswalk_curves.settles_at(samples, [0.2, 0.0, 0.05, 0.01, 0.0], crossing) == 80
    assert crosswalk_curves.settles_at(samples, [0.0, 0.0, 0.0, 0.0, 0.02], crossing) is None
    assert crosswalk_curves.settles_at(samples, [0.0] * 5, crossing) == 20
    # A policy that waits has no collision, and does not count as settled until it crosses.
    assert crosswalk_curves.settles_at(samples, [0.0] * 5, [0.0, 0.5, 0.96, 0.97, 0.99]) == 60
    assert crosswalk_curves.settles_at(samples, [0.0] * 5, [0.0] * 5) is None


def test_claims_faster_safe_and_frontier_domination():
    from dcjax import stats
    from experiments import claims

    fastest = frontier.fastest_safe
    # Three schedules, three seeds each; every correction run is safe and about 2 s faster.
    corr = [
        _run(k, 0.0, 8.4 + 0.1 * s + 0.2 * k, seed=3 * k + s) for k in range(3) for s in range(3)
    ]
    dqn = [_run(k, 0.0, 10.7 + 0.1 * s, seed=3 * k + s) for k in range(3) for s in range(3)]
    claim = claims.faster_safe("c faster than d", "8.38 < 10.70", corr, dqn, fastest)
    assert claim.verdict == stats.HOLDS and claim.interval.estimate == pytest.approx(2.3)
    assert claim.interval.low > 0 and claim.interval.n == 18
    slower = claims.faster_safe("d faster than c", "", dqn, corr, fastest)
    assert slower.verdict == stats.DOES_NOT_HOLD
    # One fast outlier among slow runs: the resamples that miss it make it inconclusive.
    mixed = [_run(0, 0.0, 9.0, seed=0)] + [_run(k, 0.0, 11.5, seed=9 + k) for k in range(1, 3)]
    mixed += [_run(0, 0.02, 7.0, seed=20), _run(0, 0.02, 7.0, seed=21)]
    assert claims.faster_safe("m", "", mixed, dqn, fastest).verdict == stats.INCONCLUSIVE
    # The reference with no safe policy: not measurable, never "holds" (the quick report's
    # bug: a correction crossing in 45% of the episodes "beat" a reference with none).
    unsafe = [_run(k, 0.01, 9.0) for k in range(3)]
    assert claims.faster_safe("c", "", corr, unsafe, fastest).verdict == stats.NOT_MEASURABLE
    assert claims.faster_safe("u", "", unsafe, dqn, fastest).verdict == stats.DOES_NOT_HOLD
    waits = [_run(k, 0.0, 21.1, success=0.45) for k in range(3)]
    assert claims.faster_safe("w", "", waits, unsafe, fastest).verdict == stats.NOT_MEASURABLE
    # One seed per schedule: resampled as one group, not within schedules of one run (which
    # would give an interval of zero width, and a verdict from one draw).
    single = [_run(k, 0.0, 8.4 + 0.3 * k, seed=k) for k in range(6)]
    single_ref = [_run(k, 0.0, 8.6 + 0.3 * k, seed=k) for k in range(6)]
    lone = claims.faster_safe("one seed each", "", single, single_ref, fastest)
    assert lone.interval.high > lone.interval.low
    # A safe policy in one run of ten, faster than the reference's: a third of the resamples
    # lose it, so the claim cannot hold, though every resample that keeps it says it does.
    rare = [_run(0, 0.0, 7.0, seed=0)] + [_run(k, 0.05, 7.0, seed=k) for k in range(1, 10)]
    rare_claim = claims.faster_safe("rare", "", rare, single_ref, fastest)
    assert rare_claim.verdict == stats.INCONCLUSIVE and "no safe policy of its own" in (
        rare_claim.note
    )
    assert rare_claim.interval.low > 0
    # In one run of twenty of five schedules: most resamples lose it.
    rarer = [_run(0, 0.0, 7.0, seed=0)] + [_run(k % 5, 0.05, 7.0, seed=k) for k in range(1, 20)]
    rarer_claim = claims.faster_safe("rarer", "", rarer, single_ref, fastest)
    assert rarer_claim.verdict == stats.INCONCLUSIVE
    front_a = [(8.0, 1.0), (9.0, 0.0)]
    assert report_claims.dominated_share(front_a, [(8.5, 1.0), (10.0, 0.0)]) == 1.0
    assert report_claims.dominated_share(front_a, [(7.0, 3.0), (10.0, 0.0)]) == 0.5


@pytest.mark.slow
def test_slice_history_is_the_constant_speed_drive_seen_through_the_occlusion():
    params = cw.evaluation()
    # Ego at x = 20 (frames at 11, 14, 17, 20). A pedestrian at (25, -3) is behind the
    # obstacle (15..21.5 x -4.5..-1.5) from the fronts at 13 and 16, visible from 19 and 22.
    h = np.asarray(policy_slices.slice_history(20.0, -3.0, params))
    assert h.shape == (4, 22)
    np.testing.assert_allclose(h[:, 0], np.array([11, 14, 17, 20]) / 37, rtol=1e-6)
    np.testing.assert_allclose(h[:, 1], 6 / 8)
    np.testing.assert_allclose(h[:, 2], np.array([-11, -11, -3, -3]) / 5, rtol=1e-6)
    np.testing.assert_allclose(h[:, 3], 0.0)
    np.testing.assert_allclose(h[:, 4:], np.tile([-11 / 5, 0.0], 9)[None].repeat(4, 0))
    far_side = np.asarray(policy_slices.slice_history(20.0, 3.0, params))
    np.testing.assert_allclose(far_side[:, 2], 3 / 5, rtol=1e-6)


# --------------------------------------------------------------------------------------------
# The whole pipeline (tiny preset)

TINY = [sys.executable, "-m", "experiments.reproduce", "--preset", "tiny"]
# The pipeline's runs compile with XLA's backend at optimisation level 0. What these tests
# check is the pipeline (resuming, the files, the report, reloading), not its numbers, which
# at the tiny budgets mean nothing; both runs use the same setting, so their equality is as
# strict. Compiling is most of a tiny run: the fixture's runs took 325 s of CPU at level 0,
# against 488 s before and 444 s after with the default level (a script of the fixture's
# steps, alone, the same hour).
FAST_COMPILE = "--xla_backend_optimization_level=0"


F1_FILES = ("fisheries.json", "fisheries.png", "reproduce.json")


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """Run A is killed once F1 has finished and F2 is under way, then started again. Run B
    starts from a copy of A's finished F1 (its results, networks and stage log, nothing of F2)
    and is never interrupted: so A resumed mid-F2 must give B's report. F5 does not depend on
    F2 and A ran it whole after its restart: B gets a copy of it (a rerun skips finished
    work), instead of training it a second time. B runs after A's restart, not beside it: the
    runs share one compile cache, so B finds F2's programs compiled (side by side, both
    compiled them: the fixture took 244 s alone and 318 s in the suite, against 223 s and 296
    s one after the other, the same day)."""
    cache = tmp_path_factory.mktemp("cache")
    a, b = tmp_path_factory.mktemp("interrupted"), tmp_path_factory.mktemp("uninterrupted")
    args = lambda out: [*TINY, "--out", str(out), "--compile-cache", str(cache)]
    logs = []

    flags = os.environ.get("XLA_FLAGS", "")
    if "--xla_backend_optimization_level" not in flags:  # a level set by the user stays
        flags = f"{flags} {FAST_COMPILE}".strip()
    env = {**os.environ, "XLA_FLAGS": flags}

    def start(out):  # progress bars go to a file: a full pipe would stall the run
        logs.append(open(out / f"log{len(logs)}.txt", "w"))  # noqa: SIM115
        return subprocess.Popen(args(out), stdout=subprocess.DEVNULL, stderr=logs[-1], env=env)

    def tail():  # of the log of the run started last
        return Path(logs[-1].name).read_text()[-3000:]

    def copy_stage(files, networks):  # a finished stage of A into B: results and networks
        for name in files:
            shutil.copy2(a / name, b / name)
        for path in (a / "checkpoints").glob(networks):
            shutil.copy2(path, b / "checkpoints" / path.name)

    proc_a = start(a)
    deadline = time.monotonic() + 900
    while not (a / "pareto.json").exists():  # written after F2's first finished sweep
        assert proc_a.poll() is None, tail()
        assert time.monotonic() < deadline, "reproduce did not reach F2"
        time.sleep(0.1)
    proc_a.kill()
    proc_a.wait()
    killed = {
        "fisheries": (a / "fisheries.json").read_bytes(),
        "pareto": json.loads((a / "pareto.json").read_text()),
        "single_mtime": (a / "checkpoints" / "pareto_single_c0s0.npz").stat().st_mtime_ns,
        "report_existed": (a / "report.md").exists(),
    }
    (b / "checkpoints").mkdir()
    copy_stage(F1_FILES, "f1_*")
    stages = json.loads((b / "reproduce.json").read_text())["stages"]
    assert stages["f1"]["done"] and not stages.get("f2", {}).get("done", False)
    assert start(a).wait(timeout=900) == 0, tail()
    copy_stage(("budget.json",), "budget_*")
    assert start(b).wait(timeout=900) == 0, tail()
    for log in logs:
        log.close()
    return a, b, killed


def _numbers(report: str) -> str:
    return report.split(report_module.TIMING)[0]


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_uninterrupted_report(reproduced):
    a, b, killed = reproduced
    assert not killed["report_existed"]
    assert "single" in killed["pareto"]["methods"]
    # Finished work is kept, not redone: F1's results and F2's single networks.
    assert (a / "fisheries.json").read_bytes() == killed["fisheries"]
    single = a / "checkpoints" / "pareto_single_c0s0.npz"
    assert single.stat().st_mtime_ns == killed["single_mtime"]
    report_a, report_b = (a / "report.md").read_text(), (b / "report.md").read_text()
    assert _numbers(report_a) == _numbers(report_b)
    for name in ("fisheries", "pareto", "curves", "slices", "budget"):
        assert (a / f"{name}.json").exists() and (a / f"{name}.png").stat().st_size > 10_000


@pytest.mark.slow
def test_report_structure_and_sane_numbers(reproduced):
    a, _, _ = reproduced
    report = (a / "report.md").read_text()
    for heading in ("## F1", "## F2", "## F3", "## F4", "## F5", report_module.TIMING):
        assert heading in report
    for figure in ("fisheries.png", "pareto.png", "curves.png", "slices.png", "budget.png"):
        assert f"]({figure})" in report
    verdicts = re.findall(
        r"\| (holds|does not hold|inconclusive|not measurable) \(smoke check\) \|", report
    )
    assert len(verdicts) >= 15
    assert "**Smoke check.**" in report
    written = json.loads((a / "claims.json").read_text())["claims"]
    assert sum(len(v) for v in written.values()) == len(verdicts)
    # The paper's numbers sit beside ours.
    for paper in ("12.62", "13.89", "10.06", "8.38", "0.50 / 0.01"):
        assert paper in report

    pareto = json.loads((a / "pareto.json").read_text())
    configs = pareto["settings"]["preset"]["configs"]
    per = pareto["settings"]["preset"]["schedule_seeds"]
    for method, entry in pareto["methods"].items():
        assert len(entry["runs"]) == configs * per
        for r in entry["runs"]:
            rates = r["crash"] + r["success"] + r["timeout"]
            assert rates == pytest.approx(1.0, abs=1e-5), method
            assert r["time_to_cross"] is None or 0 < r["time_to_cross"] <= 50
            assert {"seed", "exploration_fraction", "eps_end", "samples"} <= set(r)
            assert 0 <= r["exploration_fraction"] <= 0.9 and 0 <= r["eps_end"] <= 0.1
    # Every trained network is its run's best snapshot (the default --select best), scored
    # again on new episodes; the in-program evaluation that chose it is kept beside.
    assert pareto["settings"]["preset"]["select"] == "best"
    for method in ("single", "maxsum_correction", "maxmin_correction", "dqn"):
        for r in pareto["methods"][method]["runs"]:
            at = r["curve"]["samples"].index(r["selected_at"])
            for k in ("crash", "success", "timeout"):
                assert r["in_program"][k] == pytest.approx(r["curve"][k][at], abs=1e-6)
            config = checkpoint.read_config(a / r["checkpoint"])
            assert config["selected"]["samples"] == r["selected_at"], method
    budget = json.loads((a / "budget.json").read_text())
    for name, record in budget["results"].items():
        if name.split("@")[0] in ("maxmin_correction", "dqn", "vdn"):
            for p in record["per_seed"]:
                assert 0 < p["selected_at"] <= record.get("correction_samples", record["samples"])
    fisheries = json.loads((a / "fisheries.json").read_text())["methods"]
    for method in ("max_sum_correction", "dp_correction", "decomposed_dqn", "vdn"):
        assert len(fisheries[method]["selected_at"]) == 2, method
    for method, c in budget["curves"].items():
        assert c["budgets"] == budget["settings"]["preset"]["budgets"], method
        assert all(0 <= m <= 1 for m in c["mean"]) and all(e >= 0 for e in c["stderr"])
    correction = budget["results"]["maxmin_correction@6000"]
    assert correction["single_samples"] + correction["correction_samples"] == 6000
    slices = json.loads((a / "slices.json").read_text())
    for m in slices["methods"].values():
        grid = np.asarray(m["actions"])
        assert grid.shape == (len(slices["ped_y"]), len(slices["ego_x"]))
        assert set(np.unique(grid)) <= {0, 1, 2, 3}
        assert sum(m["action_share"].values()) == pytest.approx(1.0)


@pytest.mark.slow
def test_every_saved_crosswalk_policy_reloads_and_renders(reproduced, tmp_path):
    a, _, _ = reproduced
    pareto = json.loads((a / "pareto.json").read_text())
    assert "checkpoint" not in pareto["methods"]["controller"]["runs"][0]  # a fixed policy
    for method, entry in pareto["methods"].items():
        if method == "controller":
            continue
        path = a / entry["runs"][0]["checkpoint"]
        fuse = {"maxsum": "sum", "maxmin": "min"}.get(method)
        policy = load_q(path, fuse)
        expected = (4, 4) if method == "single" else (4, 22)
        assert policy.q(jax.numpy.zeros(expected)).shape == (4,), method
        assert policy.method == method
    from experiments import crosswalk as cw_exp

    path = a / pareto["methods"]["maxmin_correction"]["runs"][1]["checkpoint"]
    cw_exp.main(["render", "--checkpoint", str(path), "--out", str(tmp_path)])
    pattern = "episode_pareto_maxmin_correction_c1s0_paper_eval_0.*"
    assert len(list(tmp_path.glob(pattern))) == 2
    with pytest.raises(SystemExit):
        cw_exp.main(["render", "--checkpoint", str(tmp_path / "missing.npz"), "--out", "x"])


def test_claims_over_budgets_and_frontiers():
    from dcjax import stats
    from experiments import claims

    up = {b: [0.9, 0.8, 0.85, 0.95] for b in (100, 200)}
    down = {b: [0.5, 0.4, 0.45, 0.55] for b in (100, 200)}
    mixed = {100: [0.9, 0.8, 0.85, 0.95], 200: [0.5, 0.9, 0.45, 0.95]}
    assert claims.above_at_budgets("a", "", up, down, [100, 200]).verdict == stats.HOLDS
    assert claims.above_at_budgets("a", "", down, up, [100, 200]).verdict == stats.DOES_NOT_HOLD
    assert claims.above_at_budgets("a", "", mixed, down, [100, 200]).verdict == stats.INCONCLUSIVE
    most = claims.above_at_budgets("a", "", mixed, down, [100, 200], rule="most")
    assert most.verdict == stats.INCONCLUSIVE and "holds at 1" in most.note
    # Frontier dominance, resampled: a's single point beats every point of b's.
    a = [_run(k, 0.0, 8.0 + 0.1 * k) for k in range(3)]
    b = [_run(k, 0.01, 10.0 + k) for k in range(3)]
    share = report_claims.frontier_share
    assert claims.dominates("a over b", "yes", a, b, share).verdict == stats.HOLDS
    assert claims.dominates("b over a", "yes", b, a, share).verdict == stats.DOES_NOT_HOLD


def test_the_shared_compile_cache_is_one_folder_per_cpu_and_jax_version(tmp_path, monkeypatch):
    from experiments import common, reproduce

    monkeypatch.setenv("DCJAX_COMPILE_CACHE", str(tmp_path / "mine"))
    path = reproduce.shared_compile_cache()
    assert path.parent == tmp_path / "mine"
    assert path.name == f"jax-{jax.__version__}-{common.cpu_fingerprint()}"
    monkeypatch.delenv("DCJAX_COMPILE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert reproduce.shared_compile_cache().parent == tmp_path / "xdg" / "dcjax"
    # Another feature flag or model is another CPU to XLA: another folder.
    base = "model name\t: AMD EPYC\ncpu family\t: 25\nmodel\t: 1\nflags\t: sse avx avx2\n"
    assert common.cpu_fingerprint(base) == common.cpu_fingerprint(
        base + "\nprocessor\t: 1\nflags\t: sse\n"
    )
    assert common.cpu_fingerprint(base) != common.cpu_fingerprint(
        base.replace("avx2", "avx2 avx512f")
    )
    assert common.cpu_fingerprint(base) != common.cpu_fingerprint(base.replace(": 1", ": 17"))


def test_extensions_follow_the_preset_unless_asked(tmp_path, monkeypatch):
    """``--no-extensions`` / ``--extensions`` reach F1, F2 and F5; without either, the preset
    decides (full on, quick off). The experiments are replaced by recorders: only the wiring
    is tested."""
    from experiments import reproduce

    seen = []
    record = lambda *a, **k: seen.append(k["extensions"] if "extensions" in k else a[-1])
    monkeypatch.setattr(reproduce.fisheries_f1, "figure", record)
    monkeypatch.setattr(reproduce.crosswalk_pareto, "run", record)
    monkeypatch.setattr(reproduce.budget, "run", record)
    for stage in (reproduce.crosswalk_curves, reproduce.policy_slices):
        monkeypatch.setattr(stage, "run", lambda out: None)
    monkeypatch.setattr(reproduce.report_claims, "all_claims", lambda out: [])
    monkeypatch.setattr(reproduce.report, "render_report", lambda out, log: "")
    cases = [([], True), (["--no-extensions"], False), (["--quick"], False)]
    cases += [(["--quick", "--extensions"], True)]
    for i, (flags, expected) in enumerate(cases):
        seen.clear()
        reproduce.main(["--out", str(tmp_path / str(i)), "--no-compile-cache", *flags])
        assert seen == [expected] * 3, flags
