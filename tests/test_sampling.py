"""The exact samplers against NumPy's and scipy's references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from envs_jax import random_draws, sampling


@pytest.fixture(scope="module")
def draw():
    poisson = jax.jit(jax.vmap(lambda k, lam: sampling.poisson(k, lam), in_axes=(0, None)))
    binomial = jax.jit(
        jax.vmap(lambda k, n, p: sampling.binomial(k, n, p), in_axes=(0, None, None))
    )
    return poisson, binomial


@pytest.mark.slow
@pytest.mark.parametrize("lam", [0.0, 0.7, 4.0, 9.99, 10.0, 37.5, 1470.0, 14700.0])
def test_poisson_moments_match_numpy(draw, lam):
    poisson, _ = draw
    x = np.asarray(poisson(jax.random.split(jax.random.key(1), 4000), jnp.full((10,), lam)))
    x = x.ravel().astype(np.float64)
    ref = np.random.default_rng(0).poisson(lam, size=x.size).astype(np.float64)
    n = x.size
    # mean within 5 standard errors; variance within 5 standard errors of the variance
    assert abs(x.mean() - lam) < 5 * np.sqrt(max(lam, 1e-12) / n) + 1e-12
    var_se = np.sqrt((2 * lam**2 + lam) / n)
    assert abs(x.var() - lam) < 5 * var_se + 1e-12
    assert abs(ref.var() - lam) < 5 * var_se + 1e-12  # the reference passes the same test


@pytest.mark.slow
@pytest.mark.parametrize("lam", [3.0, 25.0, 1470.0])
def test_poisson_distribution_chi_square(draw, lam):
    poisson, _ = draw
    x = np.asarray(poisson(jax.random.split(jax.random.key(2), 5000), jnp.full((8,), lam))).ravel()
    lo, hi = stats.poisson.ppf([1e-3, 1 - 1e-3], lam)
    edges = np.unique(np.linspace(lo, hi + 1, 25).round())
    observed, _ = np.histogram(x, bins=np.concatenate([[-np.inf], edges, [np.inf]]))
    cdf = stats.poisson.cdf(np.concatenate([edges - 1, [np.inf]]), lam)
    expected = np.diff(np.concatenate([[0.0], cdf])) * x.size
    keep = expected > 5
    chi2 = np.sum((observed[keep] - expected[keep]) ** 2 / expected[keep])
    assert stats.chi2.sf(chi2, keep.sum() - 1) > 1e-4


@pytest.mark.slow
@pytest.mark.parametrize(
    "n,p", [(0, 0.5), (7, 0.3), (40, 0.2), (100, 0.5), (2000, 0.004), (150000, 0.5), (300, 0.9)]
)
def test_binomial_moments(draw, n, p):
    _, binomial = draw
    x = np.asarray(binomial(jax.random.split(jax.random.key(3), 4000), jnp.full((10,), n), p))
    x = x.ravel().astype(np.float64)
    assert x.min() >= 0 and x.max() <= n
    mean, var = n * p, n * p * (1 - p)
    assert abs(x.mean() - mean) < 5 * np.sqrt(var / x.size) + 1e-12
    assert abs(x.var() - var) < 5 * np.sqrt(2 * var**2 / x.size) + 0.05 * var + 1e-12


@pytest.mark.slow
def test_multinomial_sums_and_covariance():
    f = jax.jit(jax.vmap(lambda k: sampling.multinomial_equal(k, 150000, 10)))
    m = np.asarray(f(jax.random.split(jax.random.key(4), 4000))).astype(np.float64)
    assert np.all(m.sum(axis=1) == 150000) and m.min() >= 0
    ref = np.random.default_rng(1).multinomial(150000, [0.1] * 10, size=4000).astype(np.float64)
    var = 150000 * 0.1 * 0.9
    for sample in (m, ref):
        assert np.all(np.abs(sample.mean(0) - 15000) < 5 * np.sqrt(var / 4000))
        assert np.all(np.abs(sample.var(0) / var - 1) < 0.12)
        assert abs(np.corrcoef(sample[:, 0], sample[:, 1])[0, 1] + 1 / 9) < 0.06


@pytest.mark.slow
def test_multinomial_one_bin_and_odd_bins():
    assert int(sampling.multinomial_equal(jax.random.key(0), 123, 1)[0]) == 123
    m = sampling.multinomial_equal(jax.random.key(0), 1001, 7)
    assert m.shape == (7,) and int(m.sum()) == 1001


@pytest.mark.slow
def test_same_key_same_sample_alone_or_batched():
    keys = jax.random.split(jax.random.key(5), 64)
    lam = jnp.linspace(0.0, 3000.0, 640).reshape(64, 10)
    batched = jax.vmap(sampling.poisson)(keys, lam)
    one = jax.jit(sampling.poisson)  # a single draw's program (eager dispatch is slow)
    alone = jnp.stack([one(keys[i], lam[i]) for i in range(0, 64, 9)])
    np.testing.assert_array_equal(np.asarray(batched[::9]), np.asarray(alone))
    nested = jax.vmap(jax.vmap(sampling.poisson))(keys.reshape(8, 8), lam.reshape(8, 8, 10))
    np.testing.assert_array_equal(np.asarray(nested).reshape(64, 10), np.asarray(batched))


@pytest.mark.slow
@pytest.mark.parametrize("sampler", ["exact", "normal"])
def test_empty_draws_are_zero_and_sparse_multinomial_is_the_same(sampler):
    keys = jax.random.split(jax.random.key(6), 400)
    lam = jnp.where(jnp.arange(400) % 3 == 0, 0.0, jnp.linspace(0.0, 5000.0, 400))
    out = jax.jit(jax.vmap(lambda k, x: sampling.poisson(k, x, sampler)))(keys, lam)
    assert np.all(np.asarray(out)[np.asarray(lam) == 0] == 0)
    n = jnp.where(jnp.arange(400) % 4 == 0, 0.0, 20000.0)
    # p traced, as in the environments (and one program for the three values)
    draw = jax.jit(jax.vmap(lambda k, m, p: sampling.binomial(k, m, p, sampler), (0, 0, None)))
    for p in (0.0, 0.3, 1.0):
        expect = {0.0: 0 * n, 0.3: None, 1.0: n}[p]
        got = np.asarray(draw(keys, n, jnp.float32(p)))
        assert np.all(got[np.asarray(n) == 0] == 0)
        if expect is not None:
            np.testing.assert_array_equal(got, np.asarray(expect))
    total = jnp.where(jnp.arange(400) % 10 == 0, 150000, 0)
    spread = lambda sparse: jax.jit(
        jax.vmap(lambda k, t: sampling.multinomial_equal(k, t, 10, sampler, sparse=sparse))
    )(keys, total)
    sparse = np.asarray(spread(True))
    np.testing.assert_array_equal(sparse, np.asarray(spread(False)))
    assert np.all(sparse.sum(axis=1) == np.asarray(total))


@pytest.mark.slow
def test_log_pmfs_against_scipy():
    k = jnp.array([0.0, 1.0, 5.0, 14.0, 16.0, 980.0, 1000.0, 1100.0, 150.0])
    lam = jnp.float32(1000.0)
    np.testing.assert_allclose(
        sampling.poisson_log_pmf(k, lam), stats.poisson.logpmf(np.asarray(k), 1000.0), atol=2e-3
    )
    kb = jnp.array([0.0, 3.0, 29000.0, 30000.0, 31000.0, 60000.0])
    np.testing.assert_allclose(
        sampling.binomial_log_pmf(kb, 60000.0, 0.5),
        stats.binom.logpmf(np.asarray(kb), 60000, 0.5),
        rtol=1e-5,
        atol=5e-3,
    )


def test_log1p_matches_float64_to_a_few_ulp():
    # Down to 1e-12, where 1 + x rounds to 1 (XLA would also simplify (1 + x) - 1 to x), the
    # binomial's -p up to p = 1/2, and both sides of the series' range |x| <= 1/2.
    small = np.logspace(-12, np.log10(0.5), 2000)
    x = np.concatenate([-small, small, -np.linspace(0.5, 0.999, 200), np.linspace(0.5, 10, 200)])
    x = x.astype(np.float32)
    got = np.asarray(jax.jit(sampling._log1p)(x)).astype(np.float64)
    ref = np.log1p(x.astype(np.float64))
    assert np.max(np.abs(got - ref) / np.abs(ref)) < 4e-7


@pytest.mark.parametrize("size", [1, 4, 64])
def test_compact_matches_nonzero(size):
    mask = jax.random.uniform(jax.random.key(size), (200,)) < 0.1
    idx, valid = jax.jit(sampling._compact, static_argnums=1)(mask, size)
    (ref,) = np.nonzero(np.asarray(mask))
    count = min(len(ref), size)
    np.testing.assert_array_equal(np.asarray(valid), np.arange(size) < count)
    np.testing.assert_array_equal(np.asarray(idx)[:count], ref[:count])
    assert (np.asarray(idx)[count:] == 0).all()


@pytest.mark.slow
def test_sparse_multinomial_over_several_rounds_and_nested_vmap():
    # 200 of 400 totals to spread, against a buffer of 64: four rounds of the sparse spread.
    keys = jax.random.split(jax.random.key(8), 400)
    total = jnp.where(jnp.arange(400) % 2 == 0, jnp.arange(400) * 37 % 20011, 0)
    dense = jax.jit(jax.vmap(lambda k, t: sampling.multinomial_equal(k, t, 10)))(keys, total)
    sparse = jax.jit(
        jax.vmap(jax.vmap(lambda k, t: sampling.multinomial_equal(k, t, 10, sparse=True)))
    )(keys.reshape(20, 20), total.reshape(20, 20))
    np.testing.assert_array_equal(np.asarray(sparse).reshape(400, 10), np.asarray(dense))
    assert np.all(np.asarray(dense).sum(axis=1) == np.asarray(total))


@pytest.mark.slow
@pytest.mark.parametrize("which", ["poisson", "binomial"])
def test_each_lane_gets_its_own_sample_whichever_buffer_settles_it(which):
    # 40960 lanes: attempt 0's squeeze rejects go down four buffers (10240, 2560, 640, 192
    # lanes); at means near 12 the squeeze rejects far more than at the fisheries' means, so
    # the buffers overflow and take further rounds. A lane's sample must still be its first
    # accepted attempt: the same as in batches of 256 lanes, where one buffer runs them all.
    lanes, half = 40960, 20480
    words = jax.random.bits(jax.random.key(8), (lanes, 2), jnp.uint32)
    seed0, seed1 = random_draws.lane_seeds(words, jnp.arange(lanes))
    mean = jnp.concatenate([jnp.full(half, 12.0), jnp.geomspace(10.0, 3e4, half)])
    if which == "poisson":
        flat, args, pmf = sampling._poisson_flat, (mean,), stats.poisson(12.0).pmf
    else:  # Binomial(48, 1/4) has mean 12 too
        flat, args = sampling._binomial_flat, (jnp.floor(4.0 * mean), jnp.full(lanes, 0.25))
        pmf = stats.binom(48, 0.25).pmf
    flat = jax.jit(flat)
    big = np.asarray(flat(seed0, seed1, *args))
    pieces = [slice(i, i + 256) for i in range(0, lanes, 256)]
    small = np.concatenate(
        [np.asarray(flat(seed0[s], seed1[s], *(a[s] for a in args))) for s in pieces]
    )
    # The two programs fuse the acceptance tests differently, so a proposal within float32
    # rounding of the boundary could go either way (none does here).
    assert np.mean(big != small) < 1e-4
    counts = np.bincount(big[:half].astype(int))
    expected = pmf(np.arange(len(counts))) * half
    keep = expected > 5
    chi2 = np.sum((counts[keep] - expected[keep]) ** 2 / expected[keep])
    assert stats.chi2.sf(chi2, keep.sum() - 1) > 1e-4
