"""Helpers that steer XLA-CPU's fusion, behind one switch.

XLA on CPU fuses long chains of cheap elementwise ops into every consumer,
emits reductions over a major axis and plain transposes as slow strided
loops, and fuses index-array gathers as per-element lookups.  The env's hot
path goes through the helpers below instead of the plain ``jnp`` ops;
each computes exactly the same values (the workarounds are exact
rearrangements: identity products of finite rows, a reshaped transpose,
unrolled min / max / or, static slices).

The switch: the environment variable ``JAXFRENET_XLA_CPU_WORKAROUNDS`` read at
import (default ``1``, on).  With ``0`` every helper is the plain ``jnp`` op,
which other backends may prefer, or which makes a lowered program easier to
read.  The workarounds are on by default on every backend.
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp

__all__ = ["ENABLED", "materialise", "batch_first", "batch_to_last", "over_vehicles", "take_static", "take_rows"]

ENABLED = os.environ.get("JAXFRENET_XLA_CPU_WORKAROUNDS", "1") != "0"

_PLAIN_REDUCTIONS = {jnp.minimum: jnp.min, jnp.maximum: jnp.max, jnp.logical_or: jnp.any}


def materialise(gate, fn):
    """``fn()``, computed once into a buffer of its own.

    XLA on CPU fuses long chains of cheap elementwise ops (the observation's
    region search is one) into every consumer, and recomputes them per element
    where the consumer reuses elements (a broadcast) or walks them in another
    order (a transpose): measured 5-30x slowdowns.  ``optimization_barrier``
    is removed before fusion on CPU, and short loops are unrolled, but the
    branches of a ``lax.cond`` are always computed into their own buffers.
    ``gate`` must be a traced boolean that is true at run time and never
    batched: the tick scan's counter (``carry.ticks > 0``) is both, also when
    the caller vmaps over seeds.  With ``gate=None`` (cold paths) this is plain ``fn()``.
    """
    if gate is None or not ENABLED:
        return fn()
    zeros = lambda: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(fn))
    return jax.lax.cond(gate, fn, zeros)


def batch_first(gate, rows):
    """Rows [t, F, B] -> [B, t, F].

    A plain transpose on XLA-CPU is either turned into a layout change whose
    copy lands, strided and slow, in the consumer, or emitted as a slow
    element-wise loop.  A matrix product with the identity moves the data
    through the GEMM's packing instead; it is exact (rows are finite).
    """
    if not ENABLED:
        return jnp.transpose(rows, (2, 0, 1))
    eye = jnp.eye(rows.shape[1], dtype=rows.dtype)
    swapped = materialise(gate, lambda: jax.lax.dot_general(
        rows, eye, (((1,), (0,)), ((), ())), precision=jax.lax.Precision.HIGHEST))   # [t, B, F]
    return jnp.swapaxes(swapped, 0, 1)


def batch_to_last(x):
    """``jnp.moveaxis(x, 0, -1)``: a leaf ``[B, ...]`` stacked batch-first, as ``[..., B]``.

    Inside a compiled loop that carries ``x``, XLA-CPU compiles the plain
    transpose into two strided copies in a row, one undoing the other, each a
    pass of its own.  With the batch axis first split in two (``[B // k, k,
    ...]``, a free reshape) the move instead fuses into its consumers.  Exact:
    elements only move.  ``k`` is the largest divisor of ``B`` up to 16 (1 for
    a prime ``B``: the transpose over the extra axis is what counts, and every
    ``k`` measured alike).
    """
    if not ENABLED or x.ndim < 2:
        return jnp.moveaxis(x, 0, -1)
    b, rest = x.shape[0], x.shape[1:]
    k = max(d for d in range(1, 17) if b % d == 0)
    split = x.reshape((b // k, k) + rest)
    return jnp.transpose(split, tuple(range(2, split.ndim)) + (0, 1)).reshape(rest + (b,))


def over_vehicles(op, x):
    """Reduces the vehicle axis (axis 0) of ``x [N, B]`` with the binary ``op``.

    Unrolled into ``N - 1`` elementwise ops: XLA-CPU emits a reduction over a
    major axis as a slow strided loop (measured: ``jnp.any`` of the tick's
    collision test took 14 % of an RL step), while the elementwise chain fuses
    into one pass vectorised over environments.  Exact: ``op`` is
    ``jnp.minimum``, ``jnp.maximum`` or ``jnp.logical_or``.
    """
    if not ENABLED:
        return _PLAIN_REDUCTIONS[op](x, axis=0)
    out = x[0]
    for j in range(1, x.shape[0]):
        out = op(out, x[j])
    return out


def take_static(x, indices: tuple[int, ...]):
    """``x[indices]`` along axis 0 for static indices, without a gather.

    XLA on CPU fuses an index-array gather into its consumers as a slow
    per-element lookup; static slices stay plain strided reads.
    """
    if tuple(indices) == tuple(range(x.shape[0])):
        return x
    if not ENABLED:
        return x[jnp.asarray(indices)]
    lo = indices[0]
    if tuple(indices) == tuple(range(lo, lo + len(indices))):
        return x[lo:lo + len(indices)]
    return jnp.stack([x[i] for i in indices])


def take_rows(fields, idx):
    """``[x[idx[q, b], b] for x in fields]``: rows of several ``[N, B]`` arrays at one index ``[Q, B]``.

    ``idx`` must lie in ``[0, N)``.  One gather on the fields stacked and
    flattened, instead of one ``take_along_axis`` per field: XLA-CPU emits a
    gather as a scalar loop, and the flat form with the fields side by side
    costs about half as much per element.
    """
    if not ENABLED:
        return [jnp.take_along_axis(x, idx, axis=0) for x in fields]
    n, b = fields[0].shape
    stacked = jnp.stack([jnp.asarray(x, jnp.float32) for x in fields]).reshape(len(fields), n * b)
    flat = (idx * b + jnp.arange(b, dtype=idx.dtype)).reshape(-1)
    out = stacked.at[:, flat].get(mode="promise_in_bounds").reshape((len(fields),) + idx.shape)
    return [o.astype(x.dtype) for o, x in zip(out, fields)]
