"""experiments.common: the seeds a base seed gives."""

import pytest

from experiments import crosswalk_curves
from experiments.common import BadResults, read_json, shifted_seeds


def test_shifted_seeds_shift_by_a_thousand_and_stay_clear():
    assert shifted_seeds(0, 3) == [0, 1, 2]
    assert shifted_seeds(2, 3, offset=5) == [2005, 2006, 2007]
    a, b = set(shifted_seeds(0, 999)), set(shifted_seeds(1, 999))
    assert not a & b


@pytest.mark.parametrize("bad", [-1, 1.0, "1", True, None])
def test_shifted_seeds_refuse_a_bad_base_seed(bad):
    with pytest.raises(ValueError, match="base_seed"):
        shifted_seeds(bad, 3)


def test_shifted_seeds_refuse_more_runs_than_a_stride():
    with pytest.raises(ValueError, match="exceed"):
        shifted_seeds(0, 1001)


@pytest.mark.parametrize(
    "text, what", [('{"methods": {"dqn": [1, 2', "not valid JSON"), ("[1, 2]", "holds a list")]
)
def test_a_cut_or_foreign_results_file_is_named_never_half_read(tmp_path, text, what):
    (tmp_path / "pareto.json").write_text(text)
    with pytest.raises(BadResults, match=what):
        read_json(tmp_path / "pareto.json")
    with pytest.raises(BadResults, match="pareto.json"):  # a figure that reads it says so
        crosswalk_curves.run(tmp_path)


def test_a_command_reports_a_bad_results_file_without_a_traceback(tmp_path, capsys):
    (tmp_path / "pareto.json").write_bytes(b"\xff\xfe not text")
    with pytest.raises(SystemExit):
        crosswalk_curves.main(["--out", str(tmp_path)])
    assert "error: " in (err := capsys.readouterr().err) and "pareto.json is not a text" in err
