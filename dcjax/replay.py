"""Uniform and prioritized experience replay as pure functions on an immutable buffer.

Prioritized replay (Schaul et al. 2016, proportional): transition i is drawn with probability
``P(i) = p_i / sum_j p_j`` with ``p_i = (|td_i| + eps)^alpha``; new transitions get the largest
priority seen so far; importance weights ``(size * P(i))^-beta`` are normalised by the batch
maximum. Draws are stratified: one in each of ``batch`` equal slices of the total priority.

The priorities live in a three-level tree of fan-out 32 instead of a binary sum tree: leaves
in rows of 32, the sum of each row, and the sum of each 32 row sums. A draw picks a top-level
node by comparing against the cumulative top sums, then a row, then a leaf, each step over at
most 32 values (compare-all, no loops). An update writes the touched leaves and *recomputes* the
sums above them from their children. Nothing is ever accumulated incrementally, so the sums
cannot drift on long runs (the float32 sum tree's problem); and the whole draw is a dozen
small vector operations, which suits XLA on a CPU better than a 19-level binary descent.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

FAN_OUT = 32


@struct.dataclass
class Layout:
    """How one transition (a pytree) maps to a row of floats: static, hashable."""

    treedef: Any = struct.field(pytree_node=False)
    shapes: tuple = struct.field(pytree_node=False)
    dtypes: tuple = struct.field(pytree_node=False)

    @property
    def width(self) -> int:
        return sum(math.prod(s) for s in self.shapes)

    def flatten(self, batch: Any) -> jax.Array:
        """(N, ...) pytree -> (N, width) float32 rows."""
        leaves = jax.tree.leaves(batch)
        n = leaves[0].shape[0]
        return jnp.concatenate([x.reshape(n, -1).astype(jnp.float32) for x in leaves], axis=1)

    def unflatten(self, rows: jax.Array) -> Any:
        """(N, width) rows -> the (N, ...) pytree, with the original dtypes."""
        out, start = [], 0
        for shape, dtype in zip(self.shapes, self.dtypes, strict=True):
            size = math.prod(shape)
            part = rows[:, start : start + size].reshape(rows.shape[0], *shape)
            out.append(part.astype(dtype))
            start += size
        return jax.tree.unflatten(self.treedef, out)


@struct.dataclass
class Buffer:
    # All transitions as rows of one float32 array: one gather per batch instead of one per
    # field (docs/performance.md). Integer fields (actions) are exact
    # in float32 up to 2^24.
    rows: jax.Array  # (capacity, width) float32
    layout: Layout
    leaves: jax.Array  # (n_rows, 32) float32: p_i = (|td| + eps)^alpha; 0 where empty
    row_sums: jax.Array  # (n_groups, 32) float32: exact sums of the rows of ``leaves``
    group_sums: jax.Array  # (n_groups,) float32: exact sums of the rows of ``row_sums``
    max_priority: jax.Array  # () float32, largest |td| + eps seen (before the exponent)
    position: jax.Array  # () int32, next write index
    size: jax.Array  # () int32, number of stored transitions
    capacity: int = struct.field(pytree_node=False)


def init(example: Any, capacity: int) -> Buffer:
    """An empty buffer for transitions shaped like ``example`` (one transition, a pytree)."""
    if not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"invalid capacity={capacity!r}: needs an int >= 1")
    n_rows = capacity // FAN_OUT + 1  # at least one padding leaf, kept at 0 (see below)
    n_groups = math.ceil(n_rows / FAN_OUT)
    leaves, treedef = jax.tree.flatten(example)
    layout = Layout(
        treedef=treedef,
        shapes=tuple(tuple(jnp.shape(x)) for x in leaves),
        dtypes=tuple(jnp.asarray(x).dtype for x in leaves),
    )
    return Buffer(
        rows=jnp.zeros((capacity, layout.width), jnp.float32),
        layout=layout,
        leaves=jnp.zeros((n_groups * FAN_OUT, FAN_OUT), jnp.float32),
        row_sums=jnp.zeros((n_groups, FAN_OUT), jnp.float32),
        group_sums=jnp.zeros((n_groups,), jnp.float32),
        max_priority=jnp.float32(1.0),
        position=jnp.int32(0),
        size=jnp.int32(0),
        capacity=capacity,
    )


def _set_leaves(buffer: Buffer, index: jax.Array, value: jax.Array) -> Buffer:
    """Write priorities ``value`` at flat ``index`` and recompute the sums above them."""
    row = index // FAN_OUT
    group = row // FAN_OUT
    leaves = buffer.leaves.at[row, index % FAN_OUT].set(value)
    row_sums = buffer.row_sums.at[group, row % FAN_OUT].set(jnp.sum(leaves[row], axis=1))
    group_sums = buffer.group_sums.at[group].set(jnp.sum(row_sums[group], axis=1))
    return buffer.replace(leaves=leaves, row_sums=row_sums, group_sums=group_sums)


def add(buffer: Buffer, batch: Any, alpha: float = 1.0) -> Buffer:
    """Append a batch of transitions (leading axis N <= capacity), overwriting the oldest.

    New transitions get priority ``max_priority^alpha`` (ignored by uniform sampling).
    """
    n = jax.tree.leaves(batch)[0].shape[0]
    if n > buffer.capacity:
        raise ValueError(f"batch of {n} transitions exceeds capacity={buffer.capacity}")
    index = (buffer.position + jnp.arange(n)) % buffer.capacity
    buffer = buffer.replace(
        rows=buffer.rows.at[index].set(buffer.layout.flatten(batch)),
        position=(buffer.position + n) % buffer.capacity,
        size=jnp.minimum(buffer.size + n, buffer.capacity),
    )
    fresh = jnp.full((n,), buffer.max_priority**alpha, jnp.float32)
    return _set_leaves(buffer, index, fresh)


def sample_uniform(buffer: Buffer, key: jax.Array, batch_size: int) -> tuple[jax.Array, Any]:
    """``batch_size`` indices uniformly from the stored transitions, and the transitions."""
    index = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return index, buffer.layout.unflatten(buffer.rows[index])


def _descend(values: jax.Array, u: jax.Array, cum: jax.Array | None = None):
    """For each draw: the child whose cumulative interval holds ``u``, and ``u`` within it.

    ``values`` (batch, k) child sums, ``u`` (batch,); ``cum`` their cumulative sums if known.
    Never returns an empty child (a draw that rounding pushes past the last non-empty child
    lands on that child).
    """
    if cum is None:
        # Prefix sums of short rows as one small matrix product: XLA's CPU cumsum of a 2-D
        # array costs several times more here.
        k = values.shape[-1]
        cum = values @ jnp.triu(jnp.ones((k, k), values.dtype))
    child = jnp.sum(cum <= u[:, None], axis=-1)
    last = jnp.max(jnp.where(values > 0, jnp.arange(values.shape[-1]), 0), axis=-1)
    child = jnp.minimum(child, last)
    before = (
        jnp.take_along_axis(cum, child[:, None], axis=-1)[:, 0]
        - jnp.take_along_axis(values, child[:, None], axis=-1)[:, 0]
    )
    return child, jnp.maximum(u - before, 0.0)


def _descend_top(values: jax.Array, u: jax.Array):
    """``_descend`` for one row of child sums shared by all draws: ``values`` (k,), ``u``
    (batch,). Its prefix sums and last non-empty child are computed once, not per draw."""
    cum = jnp.cumsum(values)
    child = jnp.sum(cum[None, :] <= u[:, None], axis=-1)
    child = jnp.minimum(child, jnp.max(jnp.where(values > 0, jnp.arange(values.shape[0]), 0)))
    return child, jnp.maximum(u - (cum[child] - values[child]), 0.0)


def sample_prioritized(
    buffer: Buffer, key: jax.Array, batch_size: int, beta: float | jax.Array
) -> tuple[jax.Array, Any, jax.Array]:
    """Proportional, stratified sampling. Returns indices, transitions, importance weights."""
    total = jnp.sum(buffer.group_sums)
    u = (jnp.arange(batch_size) + jax.random.uniform(key, (batch_size,))) * (total / batch_size)
    group, u = _descend_top(buffer.group_sums, u)
    slot, u = _descend(buffer.row_sums[group], u)
    row = group * FAN_OUT + slot
    leaf, _ = _descend(buffer.leaves[row], u)
    index = row * FAN_OUT + leaf
    p = buffer.leaves[row, leaf] / total
    weights = (buffer.size.astype(jnp.float32) * p) ** (-beta)
    weights = weights / jnp.max(weights) + _touch(buffer.rows, index)
    # Make the indices depend on the weights (a NaN weight, which cannot happen, would send
    # its update to the padding leaf). A later priority update at these indices is then
    # ordered after this read of the priorities; without the dependency XLA keeps a copy of
    # the whole priority array for every update (seen in the HLO; 2x slower DQN). The
    # transitions are read after the touch above, from the cache.
    index = jnp.where(jnp.isnan(weights), buffer.capacity, index)
    batch = buffer.layout.unflatten(buffer.rows[index])
    return index, batch, weights


def _touch(array: jax.Array, index: jax.Array) -> jax.Array:
    """Zeros (one per index) computed from one float in every 64-byte cache line of the rows
    ``array[index]``: a value to add to something the gather of those rows depends on.

    A prefetch. The rows of a large buffer are cache misses, and XLA's gather copies one row
    after the other, so the processor waits for a few rows' misses at a time; this small
    gather of a dozen floats per row has all the rows' misses in flight at once, and the
    real gather then reads from the cache (the gain: docs/performance.md), parameters
    bit-identical. ``0 * x`` is 0 for every finite x.
    """
    width = array.shape[1]
    cols = jnp.asarray(sorted(set(range(0, width, 16)) | {width - 1}))
    return 0.0 * jnp.sum(array[index[:, None], cols[None, :]], axis=1)


def update_priorities(
    buffer: Buffer,
    index: jax.Array,
    td_abs: jax.Array,
    alpha: float,
    eps: float,
    active: bool | jax.Array = True,
) -> Buffer:
    """Set ``p_i = (|td_i| + eps)^alpha`` for the sampled indices (no change where not
    ``active``, without a conditional that would copy the buffer).

    A transition drawn twice in one batch keeps one of its new priorities (either is a fresh
    estimate of the same quantity). A NaN or infinite ``td_abs`` leaves its transition's
    priority and ``max_priority`` as they were.
    """
    raw = td_abs.astype(jnp.float32) + eps
    # A non-finite TD error (a diverging run) changes nothing: written into max_priority it
    # would give every later transition a NaN priority, and the sums above it with them.
    finite = jnp.isfinite(raw)
    # Inactive updates write 0 into a padding leaf past the capacity, which is never sampled:
    # reading the old priorities to write them back made XLA copy the priority array.
    index = jnp.where(active & finite, index, buffer.capacity)
    new = jnp.where(index < buffer.capacity, raw**alpha, 0.0)
    largest = jnp.max(jnp.where(finite, raw, 0.0))
    max_priority = jnp.where(active, jnp.maximum(buffer.max_priority, largest), buffer.max_priority)
    return _set_leaves(buffer.replace(max_priority=max_priority), index, new)


def probabilities(buffer: Buffer) -> jax.Array:
    """(capacity,) the current sampling probabilities (for tests and diagnostics)."""
    flat = buffer.leaves.reshape(-1)[: buffer.capacity]
    return flat / jnp.sum(flat)
