"""The benchmark commands: the environment benchmark end to end at a tiny size, and the training
benchmark's refusal of bad settings before it compiles anything (a full run takes minutes)."""

from __future__ import annotations

import json

import pytest

from benchmarks import env_throughput, train_throughput


@pytest.mark.slow
@pytest.mark.parametrize(  # one size for the fisheries: its exact samplers compile slowly
    "env, variants, sizes",
    [("crosswalk", ["train", "eval"], [2, 4]), ("fisheries", ["exact", "normal"], [4])],
    ids=["crosswalk", "fisheries"],
)
def test_env_benchmark_times_every_variant_and_size_against_the_faster_numpy_loop(
    tmp_path, env, variants, sizes
):
    env_throughput.main(
        ["--env", env, "--out", str(tmp_path), "--envs", *map(str, sizes)]
        + ["--repeats", "1", "--numpy-steps", "30"]
    )
    result = json.loads((tmp_path / f"env_throughput_{env}.json").read_text())
    rows = result["jax"]
    assert [(r["variant"], r["num_envs"]) for r in rows] == [
        (v, n) for v in variants for n in sizes
    ]
    runs = result["numpy_loop_runs"]
    assert len(runs) == 2 and result["numpy_loop"] == max(runs, key=lambda r: r["steps_per_s"])
    numpy_rate = result["numpy_loop"]["steps_per_s"]
    for row in rows:
        rate = row["num_envs"] * row["steps_per_env"] / row["median_s"]
        assert row["steps_per_s"] == pytest.approx(rate) and rate > 0
        assert row["speedup_vs_numpy"] == pytest.approx(rate / numpy_rate)


def test_env_benchmark_refuses_an_unknown_variant(tmp_path, capsys):
    with pytest.raises(SystemExit):
        env_throughput.main(["--env", "crosswalk", "--out", str(tmp_path), "--variants", "exact"])
    assert "unknown variants ['exact'] for crosswalk" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--chunk", "1000"], "--chunk 1000"),  # not a multiple of the 16 environments
        (["--wide-num-envs", "48"], "--wide-num-envs 48"),  # 20000 is no multiple of 48
        (["--num-envs", "0"], "a positive integer"),
        (["--repeats", "two"], "a positive integer"),
    ],
)
def test_training_benchmark_refuses_bad_settings_before_compiling(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit):
        train_throughput.main(["--out", str(tmp_path), *args])
    assert message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
