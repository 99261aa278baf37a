"""experiments.stability: F2's claims on two draws, from hand-made records."""

import json

import pytest

from dcjax import stats
from experiments import ablation_report, stability


def _run(crash, time_to_cross, success=1.0, config=0, seed=0):
    return {
        "crash": crash,
        "success": success,
        "timeout": 1.0 - success - crash,
        "time_to_cross": time_to_cross,
        "config": config,
        "seed": seed,
        "exploration_fraction": 0.5,
        "eps_end": 0.01,
    }


def _times(method_times, n, config_of=lambda i: i // 3):
    return {
        m: {"runs": [_run(0.0, t + 0.01 * i, config=config_of(i), seed=i) for i in range(n)]}
        for m, t in method_times.items()
    }


@pytest.mark.slow
def test_a_claim_that_holds_in_one_draw_and_fails_in_the_other_is_a_flip(tmp_path):
    # Draw 1: corrections 2 s faster than everything. Draw 2: 2 s slower.
    full = {"maxsum": 10.0, "maxmin": 10.0, "dqn": 10.0}
    full |= {"maxsum_correction": 8.0, "maxmin_correction": 8.0}
    second = {**full, "maxsum_correction": 12.0, "maxmin_correction": 12.0}
    (tmp_path / "full").mkdir()
    (tmp_path / "abl").mkdir()
    pareto = {"methods": _times(full, 9), "settings": {"preset": {"base_seed": 0}}}
    (tmp_path / "full" / "pareto.json").write_text(json.dumps(pareto))
    sweeps = {}
    for method, sweep_name in ablation_report.crosswalk_sweeps("default").items():
        if method != "single":
            sweeps[sweep_name] = {
                "per_seed": [_run(0.0, second[method] + 0.01 * i) for i in range(10)]
            }
    abl = {"sweeps": sweeps, "settings": {"preset": {"base_seed": 1, "seeds": 10}}}
    (tmp_path / "abl" / "ablation.json").write_text(json.dumps(abl))

    result = stability.compare(tmp_path / "full", tmp_path / "abl")
    rows = {r["claim"]: r for r in result["rows"]}
    faster = rows["fastest safe max-sum + correction faster than max-sum"]
    assert faster["full_run"]["verdict"] == stats.HOLDS
    assert faster["ablation_default"]["verdict"] == stats.DOES_NOT_HOLD
    assert faster["flip"] and faster["differ"]
    # max-min vs DQN is the same in both draws (equal times: inconclusive in both).
    same = rows["fastest safe max-min faster than DQN"]
    assert same["full_run"]["verdict"] == same["ablation_default"]["verdict"]
    assert not same["differ"]
    assert result["flips"] >= 4
    stability.write_md(result, tmp_path / "stability.md")
    text = (tmp_path / "stability.md").read_text()
    assert "**flip**" in text and f"{result['differ']} of {len(result['rows'])}" in text
