"""Exact Poisson, binomial and equal-probability multinomial samplers that stay fast under vmap.

Why not ``jax.random.poisson`` / ``binomial``: both are exact rejection samplers, but under
``vmap`` their ``while_loop`` runs every lane until the unluckiest of thousands is accepted, and
their float32 ``lgamma`` differences lose several digits at counts of 1e5 (the fisheries' scale).
That is too slow for the fisheries' steps (docs/performance.md).

What this module does instead, keeping the distribution exact:

* **Algorithms.** Poisson: PTRS (Hormann 1993, transformed rejection with squeeze) for means
  >= 10, inversion below. Binomial: BTRS (Hormann 1993) for ``n * min(p, 1 - p) >= 10``,
  inversion below. The acceptance tests compare against log-probabilities written in Loader's
  saddle-point form (``stirlerr`` and ``bd0``), which are accurate in float32 at any count.
* **Vectorisation.** Every lane first tries the cheap squeeze of attempt 0 (about 78% accept
  there at means of hundreds and more; fewer at small means). The rest are compacted into a
  buffer of a quarter of the lanes for their full test and the next attempt's squeeze; the few
  left go down to a buffer a quarter that size, and so on, so that each full test runs about
  where it is needed and the expensive path costs a fraction of the batch. Each sampler is a
  primitive whose batching rule hands the whole vmapped batch to this routine, so it works per
  environment in user code.
  XLA's CPU compiler recomputes a fused elementwise value in each of its consumers, so the
  code keeps one consumer per expensive value (a -1 sentinel rather than a value and a flag)
  and stores keys once (:func:`envs_jax.xla_cpu.materialise`); see ``_rejection_driver``.
* **Randomness.** The uniforms of attempt ``j`` of lane ``r`` are a counter-based hash of
  (two words drawn from the caller's JAX key, r, j): the same key gives the same sample whether
  called alone, vmapped or inside a larger batch. The hash is Wellons' ``triple32`` applied
  twice (64-bit seed per lane); it is several times cheaper than threefry, which would
  otherwise be the bottleneck. Uniforms have 24 bits, as float32 ``jax.random.uniform``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import core
from jax.extend.core import Primitive
from jax.interpreters import batching, mlir

from envs_jax.random_draws import GOLDEN, cos_sin_turns, counter_uniform, lane_seeds, triple32

_U32 = jnp.uint32
_INVERSION_TERMS = 48  # mean < 10: P(X >= 48) < 1e-17, far below float32 resolution
_SMALL_MEAN = 10.0
_FULL_WIDTH_ATTEMPTS = 3  # unrolled in the smallest slow-path buffer (faster than 4)
_MIN_BUFFER = 64
_BUFFER_FRACTION = 0.25
_SPARSE_BUFFER_FRACTION = 1 / 32
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


# --------------------------------------------------------------------------------------------
# Log-probabilities in Loader's form (accurate at large counts in float32)


def _stirlerr_table() -> np.ndarray:
    out = np.zeros(16)
    for i in range(1, 16):
        out[i] = math.lgamma(i + 1.0) - (i + 0.5) * math.log(i) + i - _HALF_LOG_2PI
    out[0] = 0.0  # never used: k = 0 is handled separately by the callers
    return out.astype(np.float32)


_STIRLERR = _stirlerr_table()


def stirlerr(k: jax.Array) -> jax.Array:
    """``log(k!) - [(k + 1/2) log k - k + log(2 pi)/2]`` for integer-valued k >= 1."""
    k = jnp.asarray(k, jnp.float32)
    # A chain of selects rather than a table gather: XLA's CPU loops run gathers one element
    # at a time, and the gather would keep the whole fused log-probability loop scalar.
    table = jnp.float32(_STIRLERR[15])
    for i in range(14, 0, -1):
        table = jnp.where(k == i, jnp.float32(_STIRLERR[i]), table)
    k2 = jnp.maximum(k, 1.0) ** 2
    series = (1 / 12 - (1 / 360 - (1 / 1260 - (1 / 1680) / k2) / k2) / k2) / jnp.maximum(k, 1.0)
    return jnp.where(k <= 15, table, series)


def bd0(x: jax.Array, mean: jax.Array) -> jax.Array:
    """The deviance term ``x log(x / mean) + mean - x``, without cancellation when x ~ mean."""
    x = jnp.asarray(x, jnp.float32)
    mean = jnp.asarray(mean, jnp.float32)
    diff = x - mean
    near = jnp.abs(diff) < 0.1 * (x + mean)
    v = diff / jnp.where(near, x + mean, 1.0)
    v2 = v * v
    # diff * v + 2 x sum_{j>=1} v^(2j+1) / (2j+1), six terms give |v| < 0.1 to 1e-14
    series = 1 / 13
    for j in range(5, 0, -1):
        series = 1.0 / (2 * j + 1) + v2 * series
    near_value = diff * v + 2.0 * x * v * v2 * series
    safe_x = jnp.maximum(x, 1e-30)
    far_value = x * jnp.log(safe_x / mean) + mean - x
    return jnp.where(near, near_value, far_value)


def _log1p(x: jax.Array) -> jax.Array:
    """``log(1 + x)`` to a few ulp, from elementwise arithmetic and one log. Not ``jnp.log1p``:
    XLA's CPU backend calls the C library's scalar ``log1pf``, which keeps the whole fused
    acceptance test around it scalar (docs/performance.md). Nor Goldberg's
    ``log(u) x / (u - 1)``: XLA simplifies ``(1 + x) - 1`` to ``x``, which leaves the plain
    ``log(1 + x)`` (relative error up to 1 at |x| near 1e-7). For |x| <= 1/2 it is
    ``2 atanh(s)`` with ``s = x / (2 + x)``, |s| <= 1/3, as its odd series to s^21 (the next
    term is below 1e-11 of the sum); beyond, ``1 + x`` rounds by less than its log's ulps."""
    x = jnp.asarray(x, jnp.float32)
    s = x / (2.0 + x)
    s2 = s * s
    series = jnp.float32(1 / 21)
    for j in range(9, -1, -1):
        series = jnp.float32(1 / (2 * j + 1)) + s2 * series
    return jnp.where(jnp.abs(x) <= 0.5, 2.0 * s * series, jnp.log(1.0 + x))


def poisson_log_pmf(k: jax.Array, lam: jax.Array) -> jax.Array:
    """``log P(K = k)`` for K ~ Poisson(lam), k integer-valued >= 0, lam > 0."""
    k = jnp.asarray(k, jnp.float32)
    kk = jnp.maximum(k, 1.0)
    general = -stirlerr(kk) - bd0(kk, lam) - _HALF_LOG_2PI - 0.5 * jnp.log(kk)
    return jnp.where(k == 0, -lam, general)


def binomial_log_pmf(k: jax.Array, n: jax.Array, p: jax.Array) -> jax.Array:
    """``log P(K = k)`` for K ~ Binomial(n, p), 0 <= k <= n, 0 < p < 1 (Loader 2000)."""
    k = jnp.asarray(k, jnp.float32)
    n = jnp.asarray(n, jnp.float32)
    q = 1.0 - p
    kk = jnp.clip(k, 1.0, jnp.maximum(n - 1.0, 1.0))
    nk = jnp.maximum(n - kk, 1.0)
    general = (
        stirlerr(jnp.maximum(n, 1.0))
        - stirlerr(kk)
        - stirlerr(nk)
        - bd0(kk, n * p)
        - bd0(nk, n * q)
        + 0.5 * jnp.log(n / (2.0 * math.pi * kk * nk))
    )
    return jnp.where(k == 0, n * _log1p(-p), jnp.where(k == n, n * jnp.log(p), general))


# --------------------------------------------------------------------------------------------
# The rejection driver: a cheap squeeze for all lanes, the full test for a compacted remainder


def _buffer_size(lanes: int, fraction: float = _BUFFER_FRACTION) -> int:
    """Lanes of the slow-path buffer, a multiple of 64: by default a quarter, above the ~22%
    that attempt 0's squeeze rejects at the fisheries' means (a batch with more small-mean
    lanes takes further rounds); a smaller one was slower (docs/performance.md).
    The masked reset's spread gathers its few non-empty environments into 1/32. Small batches
    use every lane."""
    if lanes <= 4 * _MIN_BUFFER:
        return lanes
    return max(_MIN_BUFFER, -(-int(lanes * fraction) // _MIN_BUFFER) * _MIN_BUFFER)


def _rejection_driver(
    inputs: dict[str, jax.Array],
    make_consts: Callable[..., dict[str, jax.Array]],
    seed0: jax.Array,
    seed1: jax.Array,
    propose: Callable[[dict, jax.Array, jax.Array], tuple[jax.Array, jax.Array]],
    accept: Callable[[dict, jax.Array, jax.Array, jax.Array], jax.Array],
    invert: Callable[[dict, jax.Array], jax.Array],
) -> jax.Array:
    """Run a transformed-rejection sampler over flat lanes.

    ``make_consts(**inputs)``: the sampler's per-lane constants from its inputs (the mean, or n
    and p), with boolean ``"small"`` (lanes for the inversion sampler) and ``"zero"`` (lanes
    known to be 0). ``propose(consts, u, v) -> (k, squeezed)``: one proposal and its cheap
    squeeze test. ``accept(consts, k, u, v) -> accepted``: the full acceptance test of that
    proposal (the driver accepts ``squeezed | accepted``; an accepted k is >= 0).
    ``invert(consts, u) -> k``: the inversion sampler. All arrays are flat ``(lanes,)``. Returns
    the sample per lane (float32, integer-valued).

    Attempt j of a lane always uses the uniforms of counters (2j, 2j + 1), and a lane's sample
    is its first accepted attempt, so the result of a lane does not depend on how the lanes
    were batched. Every lane runs attempt 0's proposal and squeeze (about 78% stop there at
    healthy stocks, fewer at small means). The rest, and the small-mean lanes, are compacted
    into a buffer of a quarter of the lanes; a further round runs only if more lanes than the
    buffer holds need it (half the calls with the random policy's depleted stocks). In the
    buffer, the full test runs only where it is needed: attempt 0's, then attempt 1's squeeze;
    the ~12% left go down to a buffer a quarter the size for attempt 1's full test and attempt
    2's squeeze, and so on to a buffer of at most 256 lanes, which runs the full tests of the
    next attempts unrolled and a loop for the rare lane rejected every time: faster than one
    buffer running four full attempts on all its lanes (docs/performance.md), with the same samples
    up to float32 rounding (the tests compile in other fusions; a proposal within rounding of the
    boundary may flip).

    Why the rounds and the buffer carry one array with -1 for "not yet accepted" rather than a
    sample and a flag: XLA's CPU compiler fuses the elementwise acceptance tests into every
    consumer, so each extra consumer (a flag, an argmax over attempts, a gather of the chosen
    attempt) recomputes all of them (docs/performance.md).
    """
    lanes = seed0.shape[0]
    consts = make_consts(**inputs)
    small, zero = consts["small"], consts["zero"]
    value, squeezed = propose(
        consts, counter_uniform(seed0, seed1, 0), counter_uniform(seed0, seed1, 1)
    )
    # -1: not settled yet (accepted samples are >= 0)
    value = jnp.where(zero, 0.0, jnp.where(squeezed & ~small, value, -1.0))
    size = _buffer_size(lanes)

    def attempt(sub, s0, s1, k_sub, j):
        """Attempt ``j`` (squeeze, else full test) on the unsettled lanes (< 0) of a buffer."""
        u, v = counter_uniform(s0, s1, 2 * j), counter_uniform(s0, s1, 2 * j + 1)
        k, squeezed = propose(sub, u, v)
        ok = squeezed | accept(sub, k, u, v)
        return jnp.where((k_sub < 0) & ok, k, k_sub)

    def attempts(sub, s0, s1, k_sub, first):
        """Attempts ``first`` .. until every lane is settled: the first few unrolled (XLA's
        CPU while loops are slow), then a loop for the rare rest."""
        for j in range(first, first + _FULL_WIDTH_ATTEMPTS):
            k_sub = attempt(sub, s0, s1, k_sub, j)
        body = lambda c: (c[0] + 1, attempt(sub, s0, s1, c[1], c[0]))
        start = (jnp.uint32(first + _FULL_WIDTH_ATTEMPTS), k_sub)
        return jax.lax.while_loop(lambda c: jnp.any(c[1] < 0), body, start)[1]

    def resolve(sub, s0, s1, k_sub, first):
        """Settle the unsettled lanes (< 0) of a buffer, whose attempt ``first`` failed its
        squeeze. Here: that attempt's full test and the next attempt's squeeze, which settle
        about 88% of them; the lanes left (-2) are compacted into a buffer a quarter the size,
        one level down. The smallest buffer runs ``attempts``."""
        lanes_here = k_sub.shape[0]
        inner = _buffer_size(lanes_here)
        if inner == lanes_here:
            return attempts(sub, s0, s1, k_sub, first)
        u, v = counter_uniform(s0, s1, 2 * first), counter_uniform(s0, s1, 2 * first + 1)
        k, _ = propose(sub, u, v)
        accepted = accept(sub, k, u, v)
        u, v = counter_uniform(s0, s1, 2 * first + 2), counter_uniform(s0, s1, 2 * first + 3)
        k_next, squeezed = propose(sub, u, v)
        later = jnp.where(squeezed, k_next, -2.0)
        k_sub = jnp.where(k_sub < 0, jnp.where(accepted, k, later), k_sub)

        def inner_round(k_sub):
            idx, valid = _compact(k_sub == -2.0, inner)
            sub_inner = jax.tree.map(lambda x: x[idx], sub)
            k_inner = jnp.where(valid, -1.0, 0.0)  # padding lanes count as settled
            k_inner = resolve(sub_inner, s0[idx], s1[idx], k_inner, first + 1)
            return k_sub.at[jnp.where(valid, idx, lanes_here)].set(k_inner, mode="drop")

        return jax.lax.while_loop(lambda k: jnp.any(k == -2.0), inner_round, k_sub)

    def settle(sub_inputs, s0, s1, valid):
        """The sample of every buffered lane: rejection for most, inversion for small ones.
        Padding lanes (``~valid``) count as settled at once: their results are dropped."""
        sub = make_consts(**sub_inputs)
        small = sub["small"] & valid
        k_sub = resolve(sub, s0, s1, jnp.where(small | ~valid, 0.0, -1.0), 0)
        return jax.lax.cond(
            jnp.any(small),
            lambda k: jnp.where(small, invert(sub, counter_uniform(s0, s1, 0)), k),
            lambda k: k,
            k_sub,
        )

    def round_body(value):
        idx, valid = _compact(value < 0, size)
        sub_inputs = jax.tree.map(lambda x: x[idx], inputs)
        k_sub = settle(sub_inputs, seed0[idx], seed1[idx], valid)
        target = jnp.where(valid, idx, lanes)  # padding writes are dropped
        return value.at[target].set(k_sub, mode="drop")

    return jax.lax.while_loop(lambda value: jnp.any(value < 0), round_body, value)


def _compact(mask: jax.Array, size: int) -> tuple[jax.Array, jax.Array]:
    """The indices of the first ``size`` true lanes of ``mask``, in order, padded with 0, and
    which of the ``size`` slots hold one. ``jnp.nonzero(mask, size=size)`` computes the same
    with two prefix sums and a scatter-add; here one prefix sum places each lane's index."""
    slot = jnp.cumsum(mask.astype(jnp.int32)) - 1
    target = jnp.where(mask & (slot < size), slot, size)  # slot ``size`` is dropped
    lanes = jnp.arange(mask.shape[0], dtype=jnp.int32)
    idx = jnp.zeros(size, jnp.int32).at[target].set(lanes, mode="drop")
    return idx, jnp.arange(size) < slot[-1] + 1


def _inversion(p0: jax.Array, ratio: Callable[[int], jax.Array], u: jax.Array) -> jax.Array:
    """Smallest k with CDF(k) >= u over ``_INVERSION_TERMS`` terms, without a loop.

    ``p0`` = P(K = 0); ``ratio(j)`` = P(K = j + 1) / P(K = j) for j < _INVERSION_TERMS - 1
    (a recurrence: no lgamma, which costs more than the rest of the inversion together). The
    terms are unrolled as running products and sums over the lanes, which XLA fuses into one
    pass; as (lanes, terms) arrays with cumprod / cumsum they cost more on a CPU
    (docs/performance.md), with the same sums in the same order.
    """
    prod = jnp.ones_like(p0)
    cdf = p0 * prod
    count = (cdf < u).astype(jnp.int32)
    for j in range(_INVERSION_TERMS - 1):
        prod = prod * ratio(j)
        cdf = cdf + p0 * prod
        count = count + (cdf < u).astype(jnp.int32)
    return count.astype(jnp.float32)


# --------------------------------------------------------------------------------------------
# Poisson


def _poisson_consts(lam):
    b = 0.931 + 2.53 * jnp.sqrt(lam)
    return {
        "lam": lam,
        "a": -0.059 + 0.02483 * b,
        "b": b,
        "vr": 0.9277 - 3.6224 / (b - 2.0),
        "small": lam < _SMALL_MEAN,
        "zero": lam <= 0.0,
    }


def _poisson_flat(seed0, seed1, lam):
    lam = lam.astype(jnp.float32)

    def propose(c, u01, v):
        u = u01 - 0.5
        us = 0.5 - jnp.abs(u)
        k = jnp.floor((2.0 * c["a"] / us + c["b"]) * u + c["lam"] + 0.43)
        return k, (us >= 0.07) & (v <= c["vr"]) & (k >= 0)

    def accept(c, k, u01, v):
        us = 0.5 - jnp.abs(u01 - 0.5)
        reject = (k < 0) | ((us < 0.013) & (v > us))
        log_inv_alpha = jnp.log(1.1239 + 1.1328 / (c["b"] - 3.4))
        lhs = jnp.log(v) + log_inv_alpha - jnp.log(c["a"] / (us * us) + c["b"])
        return ~reject & (lhs <= poisson_log_pmf(jnp.maximum(k, 0.0), c["lam"]))

    def invert(c, u):
        lam_c = jnp.minimum(c["lam"], _SMALL_MEAN)
        return _inversion(jnp.exp(-lam_c), lambda j: lam_c / np.float32(j + 1.0), u)

    return _rejection_driver({"lam": lam}, _poisson_consts, seed0, seed1, propose, accept, invert)


# --------------------------------------------------------------------------------------------
# Binomial


def _binomial_consts(n, pp):
    """Constants of BTRS for ``n`` trials with success probability ``pp <= 1/2``."""
    pp_safe = jnp.clip(pp, 1e-12, 0.5)
    spq = jnp.sqrt(n * pp_safe * (1.0 - pp_safe))
    b = 1.15 + 2.53 * spq
    return {
        "n": n,
        "p": pp_safe,
        "a": -0.0873 + 0.0248 * b + 0.01 * pp_safe,
        "b": b,
        "c": n * pp_safe + 0.5,
        "vr": 0.92 - 4.2 / b,
        "small": n * pp_safe < _SMALL_MEAN,
        # Nothing to draw: an empty total (the fisheries' masked reset) or p = 0 or 1.
        "zero": (n <= 0.0) | (pp <= 0.0),
    }


def _binomial_flat(seed0, seed1, n, p):
    n = n.astype(jnp.float32)
    p = p.astype(jnp.float32)
    flip = p > 0.5
    pp = jnp.where(flip, 1.0 - p, p)  # BTRS and the inversion both want p <= 1/2

    def propose(c, u01, v):
        u = u01 - 0.5
        us = 0.5 - jnp.abs(u)
        k = jnp.floor((2.0 * c["a"] / us + c["b"]) * u + c["c"])
        return k, (k >= 0) & (k <= c["n"]) & (us >= 0.07) & (v <= c["vr"])

    def accept(c, k, u01, v):
        # Only buffered lanes come here, so the mode's log-probability is computed for them only.
        n, p = c["n"], c["p"]
        us = 0.5 - jnp.abs(u01 - 0.5)
        inside = (k >= 0) & (k <= n)
        log_alpha = jnp.log((2.83 + 5.1 / c["b"]) * jnp.sqrt(n * p * (1.0 - p)))
        lhs = jnp.log(v) + log_alpha - jnp.log(c["a"] / (us * us) + c["b"])
        mode = jnp.floor((n + 1.0) * p)
        rhs = binomial_log_pmf(jnp.clip(k, 0.0, n), n, p) - binomial_log_pmf(mode, n, p)
        return inside & (lhs <= rhs)

    def invert(c, u):
        n_c, p_c = c["n"], c["p"]
        odds = p_c / (1.0 - p_c)
        ratio = lambda j: jnp.maximum(n_c - np.float32(j), 0.0) / np.float32(j + 1.0) * odds
        p0 = jnp.exp(n_c * _log1p(-p_c))
        return jnp.minimum(_inversion(p0, ratio, u), n_c)

    inputs = {"n": n, "pp": pp}
    k = _rejection_driver(inputs, _binomial_consts, seed0, seed1, propose, accept, invert)
    return jnp.where(flip, n - k, k)


# --------------------------------------------------------------------------------------------
# Batching: one flat call for a whole vmapped batch


def _flat_call(flat_fn, words, *arrays):
    """Apply ``flat_fn(seed0, seed1, *flat_arrays)`` to a batch: words (B, 2), arrays (B, ...)."""
    shape = arrays[0].shape
    per_call = int(np.prod(shape[1:], dtype=np.int64))
    lane = jnp.tile(jnp.arange(per_call, dtype=jnp.uint32), shape[0])
    w = jnp.repeat(words, per_call, axis=0)
    seed0, seed1 = lane_seeds(w, lane)
    out = flat_fn(seed0, seed1, *(x.reshape(-1) for x in arrays))
    return out.reshape(shape)


def _make_batched(name: str, impl, out_shape=lambda shape: shape):
    """``impl(words, *arrays)`` as a primitive whose batching rule merges the batch into its
    lanes; ``out_shape`` maps the first array's shape to the output's.

    A primitive rather than ``jax.custom_batching.custom_vmap``: custom_vmap traces the whole
    sampler again at every vmap level (the fisheries training program nests three), which was
    most of its tracing time; the primitive's sampler is traced once, when it is lowered.
    """
    prim = Primitive(f"dcjax_{name}")
    prim.def_impl(jax.jit(impl))
    prim.def_abstract_eval(
        lambda words, *arrays: core.ShapedArray(out_shape(arrays[0].shape), jnp.float32)
    )
    mlir.register_lowering(prim, mlir.lower_fun(impl, multiple_results=False))

    def rule(args, dims):
        size = next(x.shape[d] for x, d in zip(args, dims, strict=True) if d is not None)

        def leading(x, d):
            return jnp.broadcast_to(x, (size, *x.shape)) if d is None else jnp.moveaxis(x, d, 0)

        words, *arrays = (leading(x, d) for x, d in zip(args, dims, strict=True))
        outer = (size, words.shape[1])
        merged = prim.bind(
            words.reshape(-1, 2), *(x.reshape(size * x.shape[1], *x.shape[2:]) for x in arrays)
        )
        return merged.reshape(*outer, *merged.shape[1:]), 0

    batching.primitive_batchers[prim] = rule
    return prim.bind


def _normal(seed0, seed1):
    """A standard normal from the attempt-0 uniforms (Box-Muller)."""
    u, v = counter_uniform(seed0, seed1, 0), counter_uniform(seed0, seed1, 1)
    return jnp.sqrt(-2.0 * jnp.log(u)) * cos_sin_turns(v)[0]


def _with_small_exact(approx, small, exact_small):
    return jax.lax.cond(
        jnp.any(small), lambda a: jnp.where(small, exact_small(), a), lambda a: a, approx
    )


def _poisson_normal_flat(seed0, seed1, lam):
    """Normal approximation with continuity correction for means >= 10 (NOT exact)."""
    lam = lam.astype(jnp.float32)
    approx = jnp.maximum(jnp.floor(lam + jnp.sqrt(lam) * _normal(seed0, seed1) + 0.5), 0.0)
    small = (lam < _SMALL_MEAN) & (lam > 0.0)  # lam = 0 gives 0 either way
    return _with_small_exact(approx, small, lambda: _poisson_flat(seed0, seed1, lam))


def _binomial_normal_flat(seed0, seed1, n, p):
    """Normal approximation with continuity correction where n min(p, q) >= 10 (NOT exact)."""
    n = n.astype(jnp.float32)
    p = p.astype(jnp.float32)
    mean = n * p
    sd = jnp.sqrt(n * p * (1.0 - p))
    approx = jnp.clip(jnp.floor(mean + sd * _normal(seed0, seed1) + 0.5), 0.0, n)
    small = (n * jnp.minimum(p, 1.0 - p) < _SMALL_MEAN) & (n * p * (1.0 - p) > 0.0)
    return _with_small_exact(approx, small, lambda: _binomial_flat(seed0, seed1, n, p))


def _sequential_multinomial(
    words: jax.Array, total: jax.Array, bins: int, binomial_flat=_binomial_flat
) -> jax.Array:
    """Multinomial spreads of ``total`` (lanes,) over ``bins`` equal bins, (lanes, bins).

    Sequential conditionals: bin i receives Binomial(remaining, 1 / (bins - i)) of what bins
    0..i-1 left, draw i hashing (words, i) (one threefry call per spread, not fold_in). The
    bins - 1 draws run as a ``lax.scan``, so the program holds one copy of the binomial
    sampler (its compile time dominates the fisheries step). ``binomial_flat``: the flat
    binomial sampler (default: the exact one)."""
    lanes = total.shape[0]

    def draw(remaining, i):
        p = 1.0 / (bins - i).astype(jnp.float32)
        i = i.astype(_U32)
        words_i = jnp.stack([triple32(words[:, 0] ^ triple32(i + GOLDEN)), words[:, 1] + i], 1)
        seed0, seed1 = lane_seeds(words_i, jnp.zeros(lanes, _U32))
        k = binomial_flat(seed0, seed1, remaining, jnp.full((lanes,), p))
        return remaining - k, k

    last, counts = jax.lax.scan(draw, total.astype(jnp.float32), jnp.arange(bins - 1))
    return jnp.concatenate([counts.T, last[:, None]], axis=1)


def _multinomial_call(bins: int, binomial_flat, words: jax.Array, total: jax.Array):
    return _sequential_multinomial(words, total.reshape(words.shape[0]), bins, binomial_flat)


def _sparse_multinomial_call(bins: int, words: jax.Array, total: jax.Array) -> jax.Array:
    """``_sequential_multinomial`` of the lanes whose total is not 0, gathered into a buffer of
    1/32 of the lanes (rounds until all are done); the others are 0. For the masked reset, where
    about 2% of the environments start again: the spread's nine draws then run on that buffer
    instead of on every environment."""
    lanes = words.shape[0]
    total = total.reshape(lanes)
    size = _buffer_size(lanes, _SPARSE_BUFFER_FRACTION)

    def chunk(c):
        out, todo = c
        idx, valid = _compact(todo, size)
        counts = _sequential_multinomial(words[idx], jnp.where(valid, total[idx], 0.0), bins)
        target = jnp.where(valid, idx, lanes)  # padding writes are dropped
        return out.at[target].set(counts, mode="drop"), todo.at[target].set(False, mode="drop")

    start = (jnp.zeros((lanes, bins), jnp.float32), total > 0)
    return jax.lax.while_loop(lambda c: jnp.any(c[1]), chunk, start)[0]


@functools.cache
def _multinomial(bins: int, sampler: str, sparse: bool):
    """The spread of one total per environment as a primitive, (1, 1) -> (1, bins)."""
    if sparse and sampler == "exact":
        impl = functools.partial(_sparse_multinomial_call, bins)
    else:  # the normal approximation has no slow-path buffer to size
        flat = {"exact": _binomial_flat, "normal": _binomial_normal_flat}[sampler]
        impl = functools.partial(_multinomial_call, bins, flat)
    name = f"multinomial_{sampler}{'_sparse' if sparse else ''}_{bins}"
    return _make_batched(name, impl, out_shape=lambda shape: (shape[0], bins))


def _on_every_lane(flat_fn):
    return functools.partial(_flat_call, flat_fn)


_BATCHED = {
    ("poisson", "exact"): _make_batched("poisson", _on_every_lane(_poisson_flat)),
    ("binomial", "exact"): _make_batched("binomial", _on_every_lane(_binomial_flat)),
    ("poisson", "normal"): _make_batched("poisson_normal", _on_every_lane(_poisson_normal_flat)),
    ("binomial", "normal"): _make_batched("binomial_normal", _on_every_lane(_binomial_normal_flat)),
}
SAMPLERS = ("exact", "normal")


def _key_words(key: jax.Array) -> jax.Array:
    return jax.random.bits(key, (1, 2), jnp.uint32)


def poisson(key: jax.Array, lam: jax.Array, sampler: str = "exact") -> jax.Array:
    """Poisson(lam) samples, int32, same shape as ``lam`` (lam >= 0).

    ``sampler="exact"`` (default) is exact; ``"normal"`` is the faster normal approximation
    (means below 10 still exact).
    """
    lam = jnp.asarray(lam, jnp.float32)
    shape = lam.shape
    out = _BATCHED["poisson", sampler](_key_words(key), lam.reshape(1, -1))
    return out.reshape(shape).astype(jnp.int32)


def binomial(key: jax.Array, n: jax.Array, p: jax.Array, sampler: str = "exact") -> jax.Array:
    """Binomial(n, p) samples, int32; n >= 0 integer-valued, 0 <= p <= 1 (see ``poisson``)."""
    n, p = jnp.broadcast_arrays(jnp.asarray(n, jnp.float32), jnp.asarray(p, jnp.float32))
    shape = n.shape
    out = _BATCHED["binomial", sampler](_key_words(key), n.reshape(1, -1), p.reshape(1, -1))
    return out.reshape(shape).astype(jnp.int32)


def multinomial_equal(
    key: jax.Array, total: jax.Array, bins: int, sampler: str = "exact", sparse: bool = False
) -> jax.Array:
    """Spread ``total`` items over ``bins`` equally likely bins: exact Multinomial, int32 (bins,).

    Sequential conditionals (see ``_sequential_multinomial``), one lane per environment.

    ``sparse=True`` for batches where most totals are 0 (a masked reset): the environments
    with a total to spread are gathered first, so the nine draws of 10 bins run on 1/32 of
    them (docs/performance.md). The samples are the same either way.
    """
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    total = jnp.asarray(total, jnp.int32)
    if bins == 1:
        return total.reshape(1)

    counts = _multinomial(bins, sampler, bool(sparse))(
        _key_words(key), total.astype(jnp.float32).reshape(1, 1)
    )
    return counts.reshape(bins).astype(jnp.int32)
