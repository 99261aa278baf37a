"""Replay buffers: hand-computed priorities and weights, sampling frequencies, exact sums."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dcjax import replay

EXAMPLE = {"obs": jnp.zeros((2, 3)), "action": jnp.int32(0), "reward": jnp.float32(0.0)}


def batch(values, n=None):
    values = np.asarray(values, np.float32)
    n = len(values)
    return {
        "obs": jnp.asarray(np.repeat(values[:, None, None], 6, axis=1).reshape(n, 2, 3)),
        "action": jnp.asarray(values.astype(np.int32)),
        "reward": jnp.asarray(values),
    }


@pytest.mark.slow
def test_add_wraps_around_and_keeps_dtypes():
    buf = replay.init(EXAMPLE, 5)
    buf = replay.add(buf, batch([0, 1, 2]))
    buf = replay.add(buf, batch([3, 4, 5, 6]))
    assert int(buf.size) == 5 and int(buf.position) == 2
    idx, out = replay.sample_uniform(buf, jax.random.key(0), 64)
    got = dict(zip(np.asarray(idx).tolist(), np.asarray(out["reward"]).tolist(), strict=True))
    expected = {0: 5.0, 1: 6.0, 2: 2.0, 3: 3.0, 4: 4.0}
    assert all(expected[i] == v for i, v in got.items())
    assert out["action"].dtype == jnp.int32 and out["obs"].shape == (64, 2, 3)
    np.testing.assert_array_equal(np.asarray(out["obs"][:, 1, 2]), np.asarray(out["reward"]))
    with pytest.raises(ValueError, match="capacity"):
        replay.add(buf, batch(range(6)))
    with pytest.raises(ValueError, match="capacity"):
        replay.init(EXAMPLE, 0)


@pytest.mark.slow
def test_priorities_and_importance_weights_by_hand():
    alpha, eps, beta = 0.5, 0.0, 0.5
    buf = replay.init(EXAMPLE, 4)
    buf = replay.add(buf, batch([0, 1, 2, 3]), alpha)
    # New transitions get max_priority^alpha = 1.
    np.testing.assert_allclose(np.asarray(replay.probabilities(buf)), 0.25)
    buf = replay.update_priorities(buf, jnp.arange(4), jnp.array([1.0, 4.0, 9.0, 16.0]), alpha, eps)
    # p_i = |td|^0.5 = 1, 2, 3, 4; P = p / 10.
    np.testing.assert_allclose(np.asarray(replay.probabilities(buf)), [0.1, 0.2, 0.3, 0.4])
    assert float(buf.max_priority) == 16.0
    idx, out, w = replay.sample_prioritized(buf, jax.random.key(1), 4, beta)
    # w_i = (N P_i)^-beta / max_j w_j over the batch.
    p = np.array([0.1, 0.2, 0.3, 0.4])[np.asarray(idx)]
    expected = (4 * p) ** -beta
    np.testing.assert_allclose(np.asarray(w), expected / expected.max(), rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(out["reward"]), np.asarray(idx, np.float32))
    # A fresh transition now enters with the largest priority seen: 16^0.5 = 4.
    buf = replay.add(buf, batch([7]), alpha)
    assert float(buf.leaves.reshape(-1)[0]) == pytest.approx(4.0)
    # Inactive updates change nothing.
    same = replay.update_priorities(buf, jnp.arange(4), jnp.full(4, 100.0), alpha, eps, False)
    np.testing.assert_array_equal(np.asarray(same.leaves), np.asarray(buf.leaves))
    assert float(same.max_priority) == float(buf.max_priority)


def test_a_non_finite_td_error_cannot_poison_the_priorities():
    alpha, eps = 0.5, 0.0
    buf = replay.init(EXAMPLE, 4)
    buf = replay.add(buf, batch([0, 1, 2, 3]), alpha)
    buf = replay.update_priorities(buf, jnp.arange(4), jnp.array([1.0, 4.0, 9.0, 16.0]), alpha, eps)
    before = np.asarray(replay.probabilities(buf))
    bad = jnp.array([jnp.nan, jnp.inf, 25.0, -jnp.inf])
    buf = replay.update_priorities(buf, jnp.arange(4), bad, alpha, eps)
    # The finite error updates its transition and max_priority; the others change nothing.
    p = np.asarray(buf.leaves.reshape(-1)[:4])
    np.testing.assert_allclose(p, [1.0, 2.0, 5.0, 4.0])
    assert float(buf.max_priority) == 25.0 and np.all(np.isfinite(np.asarray(buf.group_sums)))
    assert not np.allclose(before, np.asarray(replay.probabilities(buf)))
    # A new transition enters with a finite priority, and sampling still works.
    buf = replay.add(buf, batch([9]), alpha)
    assert float(buf.leaves.reshape(-1)[0]) == pytest.approx(5.0)
    idx, _, w = replay.sample_prioritized(buf, jax.random.key(2), 16, 0.4)
    assert np.all(np.isfinite(np.asarray(w))) and np.all(np.asarray(idx) < 4)


@pytest.mark.slow
def test_prioritized_sampling_frequencies_match_priority_to_the_alpha():
    alpha = 0.7
    n = 100
    buf = replay.init(EXAMPLE, 128)
    buf = replay.add(buf, batch(np.arange(n)), alpha)
    td = jnp.asarray(np.linspace(0.0, 3.0, n), jnp.float32)
    buf = replay.update_priorities(buf, jnp.arange(n), td, alpha, 1e-3)
    expected = (np.linspace(0.0, 3.0, n) + 1e-3) ** alpha
    expected /= expected.sum()

    def draw(key):
        return replay.sample_prioritized(buf, key, 32, 0.4)[0]

    idx = np.asarray(jax.jit(jax.vmap(draw))(jax.random.split(jax.random.key(0), 6000))).ravel()
    counts = np.bincount(idx, minlength=128)
    assert counts[n:].sum() == 0  # never an empty slot
    total = len(idx)
    # Every frequency within 5 binomial standard errors (stratification only reduces spread).
    se = np.sqrt(expected * (1 - expected) / total)
    assert np.all(np.abs(counts[:n] / total - expected) <= 5 * se + 1e-6)
    chi2 = np.sum((counts[:n] - total * expected) ** 2 / (total * expected + 1e-12))
    assert chi2 < 200  # 99 degrees of freedom


@pytest.mark.slow
def test_sums_stay_exact_after_many_updates():
    buf = replay.init(EXAMPLE, 5000)
    buf = replay.add(buf, batch(np.zeros(4000)), 0.7)

    def body(b, key):
        k1, k2 = jax.random.split(key)
        idx = jax.random.randint(k1, (32,), 0, 4000)
        td = jax.random.exponential(k2, (32,)) * 3.0
        return replay.update_priorities(b, idx, td, 0.7, 1e-3), None

    buf, _ = jax.jit(lambda b: jax.lax.scan(body, b, jax.random.split(jax.random.key(0), 5000)))(
        buf
    )
    # Every stored sum equals a fresh sum of its children up to the rounding of one float32
    # summation (no error accumulated over the 5000 updates).
    leaves = np.asarray(buf.leaves).astype(np.float64)
    np.testing.assert_allclose(np.asarray(buf.row_sums).reshape(-1), leaves.sum(1), rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(buf.group_sums), leaves.reshape(-1, 32 * 32).sum(1), rtol=1e-6
    )
    assert leaves.reshape(-1)[5000:].sum() == 0.0  # padding stays empty
    np.testing.assert_allclose(
        float(jnp.sum(buf.group_sums)), leaves.astype(np.float64).sum(), rtol=1e-6
    )


CAPACITY = 2100  # 66 rows of 32 leaves in 3 groups: draws cross row and group boundaries


@jax.jit
def _draws(priorities, size, key):
    """Sample 32 from a buffer of CAPACITY holding ``size`` transitions with ``priorities``
    (zero past ``size``)."""
    buf = replay.init(EXAMPLE, CAPACITY)
    buf = buf.replace(size=size)
    index = jnp.arange(CAPACITY)
    buf = replay._set_leaves(buf, index, jnp.where(index < size, priorities, 0.0))
    index, _, weights = replay.sample_prioritized(buf, key, 32, 0.4)
    return index, weights, buf.leaves.reshape(-1)[index]


@settings(max_examples=60, deadline=None)
@given(
    size=st.integers(1, CAPACITY),
    log_range=st.floats(0.0, 12.0),
    zero_share=st.sampled_from([0.0, 0.5, 0.99]),
    seed=st.integers(0, 2**31 - 1),
)
def test_every_draw_is_a_stored_transition_of_positive_priority(size, log_range, zero_share, seed):
    """Whatever the priorities (spanning up to 12 decades, many of them 0, as with per_eps = 0
    and exact TD errors), float32 rounding in the stratified descent never lands a draw on an
    empty slot, a zero-priority transition or the padding; the weights stay in (0, 1]."""
    rng = np.random.default_rng(seed)
    p = 10.0 ** rng.uniform(-log_range / 2, log_range / 2, CAPACITY)
    p[rng.random(CAPACITY) < zero_share] = 0.0
    p[rng.integers(size)] = 1.0  # at least one stored transition can be drawn
    index, weights, drawn = _draws(
        jnp.asarray(p, jnp.float32), jnp.int32(size), jax.random.key(seed)
    )
    index, weights, drawn = np.asarray(index), np.asarray(weights), np.asarray(drawn)
    assert (index < size).all(), (index, size)
    assert (drawn > 0).all()
    assert np.isfinite(weights).all() and (weights > 0).all() and (weights <= 1).all()


def test_a_draw_rounding_pushes_past_the_last_child_lands_on_the_last_non_empty_one():
    # A level's draw u can exceed its children's cumulative sum by rounding (the sums above
    # and the prefix sums here add in different orders): it must stay on a child that holds
    # priority, here child 3 (children 4-31 are empty).
    values = np.zeros(32, np.float32)
    values[[0, 2, 3]] = 0.3, 0.7, 0.2
    end = np.float32(values.sum())
    for u in (end, np.nextafter(end, np.float32(np.inf)), np.float32(end * 1.01)):
        child, _ = replay._descend(jnp.asarray(values[None]), jnp.asarray([u]))
        assert int(child[0]) == 3, u
        child, _ = replay._descend_top(jnp.asarray(values), jnp.asarray([u]))
        assert int(child[0]) == 3, u
    child, rest = replay._descend(jnp.asarray(values[None]), jnp.asarray([np.float32(0.35)]))
    assert int(child[0]) == 2 and float(rest[0]) == pytest.approx(0.05, abs=1e-6)
