"""Cheap random draws for environments whose randomness is many draws per step.

* A counter-based hash (Wellons' ``triple32`` applied twice, a 64-bit seed per lane): uniform
  ``c`` of a lane depends only on the lane's seed and ``c``, so results do not depend on how
  the lanes are batched. The exact samplers (:mod:`envs_jax.sampling`) draw their attempts'
  uniforms from it.
* :func:`uniform` and :func:`uniform_int`, drop-ins for ``jax.random.uniform`` /
  ``randint`` from one JAX key; :func:`box_muller` and :func:`cos_sin_turns` for normals.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.xla_cpu import materialise

_U32 = jnp.uint32
GOLDEN = np.uint32(0x9E3779B9)  # 2^32 / golden ratio: spreads consecutive lanes' seeds


def triple32(x: jax.Array) -> jax.Array:
    x = x ^ (x >> 17)
    x = x * _U32(0xED5AD4BB)
    x = x ^ (x >> 11)
    x = x * _U32(0xAC4C1B51)
    x = x ^ (x >> 15)
    x = x * _U32(0x31848BAB)
    return x ^ (x >> 14)


def lane_seeds(words: jax.Array, lane: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Two 32-bit seeds per lane from the caller's two key words and the lane's index."""
    lane = lane.astype(_U32)
    return triple32(words[..., 0] ^ triple32(lane)), triple32(words[..., 1] + lane * GOLDEN)


def counter_uniform(seed0: jax.Array, seed1: jax.Array, counter) -> jax.Array:
    """Uniform on the open interval (0, 1), 24 bits, from a lane seed and a counter."""
    c = jnp.asarray(counter).astype(_U32)
    bits = triple32(seed0 ^ triple32(seed1 + c * _U32(0x85EBCA6B)))
    return ((bits >> 8).astype(jnp.float32) + 0.5) * jnp.float32(2.0**-24)


def uniform(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Uniforms on the open interval (0, 1), float32 with 24 bits, from one JAX key.

    A drop-in for ``jax.random.uniform`` where a step needs dozens of draws per environment:
    one threefry call turns the key into two seed words, then each draw is the counter-based
    hash of this module, several times cheaper than threefry per draw (docs/performance.md).
    Draw ``c`` depends only on the key and ``c``, so results do not depend on batching.
    """
    words = jax.random.bits(key, (2,), jnp.uint32)
    counter = jnp.arange(math.prod(shape), dtype=_U32).reshape(shape)
    return materialise(counter_uniform(words[0], words[1], counter))


def uniform_int(key: jax.Array, shape: tuple[int, ...], n: int) -> jax.Array:
    """Integers on ``0 .. n - 1``, int32, one 32-bit threefry word each.

    ``jax.random.randint`` draws two words per value and reduces them modulo the span, which
    costs several times the words alone (docs/performance.md). Here a power-of-two ``n`` takes the
    top bits, exactly uniform; any other ``n`` (below 2^16) takes the top 32 bits of ``word * n``
    (Lemire's multiply-shift, without its rejection step): each value's probability is within ``1 /
    2^32`` of ``1 / n``.
    """
    if not isinstance(n, int | np.integer) or not 1 <= n < 2**16:
        raise ValueError(f"n must be an int in [1, 65536), got {n!r}")
    n = int(n)
    if n == 1:
        return jnp.zeros(shape, jnp.int32)
    bits = jax.random.bits(key, shape, _U32)
    if n & (n - 1) == 0:
        return (bits >> (32 - n.bit_length() + 1)).astype(jnp.int32)
    # floor(bits * n / 2^32) in 32-bit arithmetic: bits = hi * 2^16 + lo.
    high = (bits >> 16) * _U32(n)
    low = (bits & _U32(0xFFFF)) * _U32(n)
    return ((high + (low >> 16)) >> 16).astype(jnp.int32)


def box_muller(u1: jax.Array, u2: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Two independent standard normals from two independent uniforms on (0, 1)."""
    radius = jnp.sqrt(-2.0 * jnp.log(u1))
    cos, sin = cos_sin_turns(u2)
    return radius * cos, radius * sin


# Taylor coefficients of sin and cos at 0, in powers of x^2 (x within a quarter turn's half).
_SIN_COEFFS = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(6))
_COS_COEFFS = tuple((-1) ** k / math.factorial(2 * k) for k in range(6))


def cos_sin_turns(t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(cos 2 pi t, sin 2 pi t)`` in float32 from elementwise arithmetic only.

    XLA's CPU backend calls the C library's scalar ``sinf`` / ``cosf`` element by element,
    which keeps the whole fused loop around them scalar (docs/performance.md). Here the angle, in
    turns, is split into the nearest quarter turn ``q`` and a remainder ``x`` with ``|x| <= pi /
    4``, where Taylor series to x^11 / x^10 are accurate to float32 rounding (error < 1e-9 before
    rounding); the quarter turn then permutes and negates them. Absolute error below 1e-6 for |t| <=
    1 (tested).
    """
    t = jnp.asarray(t, jnp.float32)
    quarters = jnp.round(4.0 * t)
    x = (4.0 * t - quarters) * jnp.float32(math.pi / 2)
    x2 = x * x
    sin_x = x * _horner(_SIN_COEFFS, x2)
    cos_x = _horner(_COS_COEFFS, x2)
    q = quarters.astype(jnp.int32)
    # Rotate (cos x, sin x) by q quarter turns: an odd q swaps them (negating the cosine),
    # q = 2 or 3 (mod 4) negates both.
    odd, half = (q & 1) == 1, (q & 2) == 2
    cos = jnp.where(odd, -sin_x, cos_x)
    sin = jnp.where(odd, cos_x, sin_x)
    return jnp.where(half, -cos, cos), jnp.where(half, -sin, sin)


def _horner(coeffs: tuple[float, ...], z: jax.Array) -> jax.Array:
    out = jnp.float32(coeffs[-1])
    for c in reversed(coeffs[:-1]):
        out = out * z + jnp.float32(c)
    return out
