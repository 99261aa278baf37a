"""The crosswalk commands: baselines.json structure and sanity, rendered files."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from dcjax.evaluate import make_evaluator
from experiments import crosswalk as exp


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_fuse_slots_seen_plus_one_adds_one_unseen_term():
    from experiments import crosswalk_methods as cm

    params = exp.cw.evaluation()
    hist, _ = exp.history_env().reset(jax.random.key(0), params)
    # Slots 0 and 1 seen (a pedestrian in the open), the other eight read absent throughout.
    seen = jnp.array([0.0, 0.5]) / params.obs_scale[3]
    hist = hist.at[:, 2:].set(jnp.tile(jnp.array([-11.0 / 5, 0.0]), 10))
    hist = hist.at[:, 2].set(0.4).at[:, 4].set(-0.2).at[:, 3].set(seen[0]).at[:, 5].set(seen[1])
    assert exp.cw.unseen_slots(hist).tolist() == [False, False] + [True] * 8
    model, _ = cm.single_model()
    lo = model.init(jax.random.key(1))
    local = jax.vmap(lambda x: model.apply(lo, x, None))(exp.cw.decompose(hist))  # (10, 4)
    all_sum = cm.q_lo("sum")(hist, lo)
    plus_one = cm.q_lo("sum", "seen_plus_one")(hist, lo)
    np.testing.assert_allclose(all_sum, local.sum(axis=0), rtol=1e-5)
    np.testing.assert_allclose(plus_one, local[0] + local[1] + local[2], rtol=1e-5)
    np.testing.assert_allclose(all_sum - plus_one, 7 * local[2], rtol=1e-4, atol=1e-5)
    # Under max-min both give the same values.
    np.testing.assert_allclose(
        cm.q_lo("min")(hist, lo), cm.q_lo("min", "seen_plus_one")(hist, lo), rtol=1e-6
    )
    # With nobody unseen, seen_plus_one is the plain sum.
    full = hist.at[:, 2::2].set(0.1)
    np.testing.assert_allclose(
        cm.q_lo("sum")(full, lo), cm.q_lo("sum", "seen_plus_one")(full, lo), rtol=1e-6
    )
