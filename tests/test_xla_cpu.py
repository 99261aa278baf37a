"""materialise: the identity, bit for bit, for floats, integers and keys."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax import xla_cpu


@pytest.mark.parametrize("shape", [(), (7,), (3, 62), (300,), (2, 129)])
def test_materialise_is_the_identity_bit_for_bit(shape):
    x = jax.random.normal(jax.random.key(0), shape) * 1e3
    out = jax.jit(xla_cpu.materialise)(x)
    assert out.shape == x.shape and out.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(out), np.asarray(x))


@pytest.mark.parametrize("dtype", [jnp.uint32, jnp.int32])
@pytest.mark.parametrize("shape", [(1,), (5, 2), (300,)])
def test_materialise_integers_bit_for_bit(dtype, shape):
    # Every bit pattern class: threefry words, extremes, and values around 2^16.
    words = jax.random.bits(jax.random.key(1), shape, jnp.uint32)
    edges = np.array([0, 1, 0xFFFF, 0x10000, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF], np.uint32)
    words = words.reshape(-1).at[: min(words.size, 7)].set(edges[: min(words.size, 7)])
    x = jax.lax.bitcast_convert_type(words.reshape(shape), dtype)
    out = jax.jit(xla_cpu.materialise)(x)
    assert out.dtype == x.dtype
    np.testing.assert_array_equal(np.asarray(out), np.asarray(x))


def test_materialise_key_keeps_the_key():
    keys = jax.random.split(jax.random.key(5), 4)
    out = jax.jit(jax.vmap(xla_cpu.materialise_key))(keys)
    np.testing.assert_array_equal(jax.random.key_data(out), jax.random.key_data(keys))
    assert jax.random.key_impl(out) == jax.random.key_impl(keys)
    raw = jax.random.PRNGKey(3)
    np.testing.assert_array_equal(xla_cpu.materialise_key(raw), raw)
