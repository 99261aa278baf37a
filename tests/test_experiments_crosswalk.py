"""The crosswalk commands: baselines.json structure and sanity, rendered files."""

from __future__ import annotations

import json

import jax
import pytest
from PIL import Image

from dcjax.evaluate import make_evaluator
from experiments import crosswalk as exp


@pytest.mark.parametrize("env", ["paper", "released_2019"])
def test_baselines_command(tmp_path, env):
    exp.main(["baselines", "--episodes", "200", "--env", env, "--out", str(tmp_path)])
    payload = json.loads((tmp_path / "baselines.json").read_text())
    names = ["accel_-4", "accel_-2", "accel_0", "accel_2", "rule_based"]
    assert [k for k in payload if k != "settings"] == names
    for name in names:
        for config in ("train", "eval"):
            m = payload[name][config]
            assert m["crash"] + m["success"] + m["timeout"] == pytest.approx(1.0)
            assert m["episodes"] == 200
    # Constant hard braking stops the car before the crosswalk: always a time-out.
    assert payload["accel_-4"]["eval"]["timeout"] == 1.0
    assert payload["accel_-4"]["eval"]["time_to_cross"] is None
    # Full throttle from 6-8 m/s reaches x = 37 in 8 decision steps when nothing is hit.
    assert payload["accel_2"]["train"]["time_to_cross"] == pytest.approx(4.0)
    rule = payload["rule_based"]["eval"]
    assert rule["crash"] < 0.05  # it brakes for what it sees
    # Pedestrians that keep appearing hold it back: time-outs in the paper's 20 s.
    assert rule["success"] > 0.9 if env == "released_2019" else rule["timeout"] > 0.3
    assert payload["settings"]["episodes"] == 200 and payload["settings"]["env"] == env
    assert payload["settings"]["max_steps"] == {"paper": 40, "released_2019": 100}[env]
    # The command scores all policies with one evaluator per configuration (a switch on the
    # policy index): the rule-based controller's row is what its own evaluator gives.
    params = exp.CONFIGS["eval"](env)
    alone = make_evaluator(
        exp.cw.Crosswalk(), params, exp.make_policy("rule_based", params), 200, params.max_steps
    )
    job = len(exp.CONFIGS) * names.index("rule_based") + list(exp.CONFIGS).index("eval")
    assert exp.crossing_metrics(alone(jax.random.fold_in(jax.random.key(0), job)), params) == rule


@pytest.mark.parametrize("env", ["paper", "released_2019"])
def test_render_command(tmp_path, env, capsys):
    exp.main(
        ["render", "--policy", "rule_based", "--seed", "2", "--env", env, "--out", str(tmp_path)]
    )
    png = tmp_path / f"episode_rule_based_{env}_eval_2.png"
    gif = tmp_path / f"episode_rule_based_{env}_eval_2.gif"
    assert png.stat().st_size > 20_000
    with Image.open(gif) as im:
        assert im.n_frames > 5
    # Seed 2 of the paper's model: newcomers during the episode; none in released_2019.
    appeared = int(capsys.readouterr().out.split(" appeared")[0].split()[-1])
    assert appeared > 0 if env == "paper" else appeared == 0


def test_render_rejects_unknown_policy(tmp_path):
    with pytest.raises(SystemExit):
        exp.main(["render", "--policy", "accel_3", "--out", str(tmp_path)])
