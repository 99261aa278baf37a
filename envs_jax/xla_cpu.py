"""Values computed once: the workaround for XLA's CPU fusion that the environments and the
samplers share.

XLA's CPU compiler fuses an elementwise computation into each of its consumers, which then
recompute it for every element they read. :func:`materialise` stores a value once, unchanged
to the bit; :func:`materialise_key` does the same for a JAX key.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_U32 = jnp.uint32
_HIGHEST = jax.lax.Precision.HIGHEST


_MATERIALISE_WIDTH = 128


def materialise(x: jax.Array) -> jax.Array:
    """``x`` unchanged (bit for bit: float32 values that are finite, or any integers),
    computed once.

    XLA's CPU compiler fuses an elementwise computation into each of its consumers, which
    then recompute it for every element they read: a few integer hashes per uniform become
    dozens when one draw feeds a pedestrian's position, its visibility and its observation,
    and a key's threefry rounds run again in every lane of every sampler that hashes it.
    The output of a matrix product is always stored, so ``x`` goes through a product with the
    identity over its last axis (in rows of 128 if longer), exact since each output has one
    nonzero term (integers wrap around, so also for unsigned ones). Its gain:
    docs/performance.md.
    """
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.integer):
        return _materialise_bits(x)
    x = x.astype(jnp.float32)
    if x.ndim == 0:
        return x
    width = x.shape[-1]
    if width <= _MATERIALISE_WIDTH:
        return jnp.matmul(x, np.eye(width, dtype=x.dtype), precision=_HIGHEST)
    size = x.size
    rows = -(-size // _MATERIALISE_WIDTH)
    flat = jnp.pad(x.reshape(-1), (0, rows * _MATERIALISE_WIDTH - size))
    eye = np.eye(_MATERIALISE_WIDTH, dtype=x.dtype)
    out = jnp.matmul(flat.reshape(rows, _MATERIALISE_WIDTH), eye, precision=_HIGHEST)
    return out.reshape(-1)[:size].reshape(x.shape)


def materialise_key(key: jax.Array) -> jax.Array:
    """A JAX key (typed or raw uint32) computed once: see :func:`materialise`.

    For keys made by ``jax.random.split(key, n)`` in a loop that then vmaps an environment
    over them: XLA would otherwise fuse that split into every use of the environment's own
    keys, running both threefry levels again for each (docs/performance.md).
    """
    if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return materialise(key)
    data = materialise(jax.random.key_data(key))
    return jax.random.wrap_key_data(data, impl=jax.random.key_impl(key))


def _materialise_bits(x: jax.Array) -> jax.Array:
    """:func:`materialise` for 32-bit integers, as two exact float halves of 16 bits each.

    Not an integer product: XLA's CPU compiler removes an integer product with the identity
    (after splitting it over a concatenated operand, as threefry's output is), and integer
    products run without vector instructions anyway.
    """
    if x.dtype.itemsize != 4 or x.ndim == 0:
        raise ValueError(
            f"materialise takes 32-bit integers with >= 1 axis, got {x.dtype}{x.shape}"
        )
    bits = jax.lax.bitcast_convert_type(x, _U32)
    halves = jnp.stack([bits >> 16, bits & _U32(0xFFFF)], axis=-1).astype(jnp.float32)
    halves = materialise(halves.reshape(*x.shape[:-1], 2 * x.shape[-1]))
    halves = halves.reshape(*x.shape, 2).astype(_U32)
    return jax.lax.bitcast_convert_type((halves[..., 0] << 16) | halves[..., 1], x.dtype)
