"""experiments.common: the seeds a base seed gives."""

import pytest

from experiments.common import shifted_seeds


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
