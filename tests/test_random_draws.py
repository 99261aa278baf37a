"""The cheap draws of envs_jax/random_draws.py: exactness against NumPy and their distributions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from envs_jax import random_draws


def test_cos_sin_turns_match_numpy_in_float32():
    t = np.linspace(-1.0, 1.0, 400_001, dtype=np.float32)
    cos, sin = jax.jit(random_draws.cos_sin_turns)(t)
    angle = 2.0 * np.pi * t.astype(np.float64)
    assert np.abs(np.asarray(cos) - np.cos(angle)).max() < 1e-6
    assert np.abs(np.asarray(sin) - np.sin(angle)).max() < 1e-6
    # The quarter turns land exactly.
    c, s = random_draws.cos_sin_turns(jnp.asarray([0.0, 0.25, 0.5, 0.75], jnp.float32))
    np.testing.assert_array_equal(np.asarray(c), [1.0, 0.0, -1.0, 0.0])
    np.testing.assert_array_equal(np.abs(np.asarray(s)), [0.0, 1.0, 0.0, 1.0])


def test_box_muller_gives_standard_normal_pairs():
    u = random_draws.uniform(jax.random.key(3), (2, 200_000))
    z1, z2 = (np.asarray(z, np.float64) for z in random_draws.box_muller(u[0], u[1]))
    for z in (z1, z2):
        assert stats.kstest(z, "norm").pvalue > 1e-3
    assert abs(np.corrcoef(z1, z2)[0, 1]) < 0.01  # 5 standard errors


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7, 10, 1000, 65535])
def test_uniform_int_is_the_top_bits_of_word_times_n(n):
    key = jax.random.key(n)
    out = np.asarray(random_draws.uniform_int(key, (5000,), n))
    words = np.asarray(jax.random.bits(key, (5000,), jnp.uint32)).astype(np.uint64)
    expected = np.zeros(5000, np.uint64) if n == 1 else (words * n) >> 32
    np.testing.assert_array_equal(out, expected.astype(np.int32))
    assert out.dtype == np.int32


def test_uniform_int_frequencies_and_bad_n():
    x = np.asarray(random_draws.uniform_int(jax.random.key(0), (60000,), 6))
    freq = np.bincount(x, minlength=6) / x.size
    # 5 binomial standard errors
    assert np.all(np.abs(freq - 1 / 6) < 5 * np.sqrt((1 / 6) * (5 / 6) / x.size))
    for bad in (0, 2**16, 2.0):
        with pytest.raises(ValueError, match="n must be"):
            random_draws.uniform_int(jax.random.key(0), (3,), bad)
