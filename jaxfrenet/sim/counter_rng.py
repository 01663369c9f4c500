"""A counter-based hash generator for the simulator's bulk random numbers.

JAX's default threefry generator costs about 11 ns per number on a 2-core
CPU; an environment step at 4096 envs needs ~10^6 numbers (perception noise
on every observation row, plus a fresh scenario for the auto-reset), which
would take longer than the whole simulation.  This module hashes
``(seed, stream, element index)`` with two rounds of the murmur3 finaliser, an
integer pipeline XLA fuses into the consumer: ~40x cheaper.

It is deterministic given the seed, stateless, and independent across
``stream`` values and elements.  The seed comes from a ``jax.random`` key
(:func:`seed_from_key`) so determinism-by-key carries over.

A seed is either one pair of words ``[2]`` for a whole draw, or one pair per
environment ``[B, 2]``.  With per-environment seeds the draw's last axis is
the environment axis (size ``B``) and environment ``b`` gets exactly the
numbers that a draw of the same shape with a last axis of 1 and seed ``b``
gives: a batch of single-environment draws, computed in one pass.  Use it for
simulation noise, not for cryptography or learning-algorithm randomness
(learners keep ``jax.random``).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["seed_from_key", "bits", "uniform", "normal"]

_GOLDEN = np.uint32(0x9E3779B9)
_STREAM = np.uint32(0x632BE5AB)


def is_key_batch(key) -> bool:
    """Whether ``key`` is a batch ``[B]`` of keys rather than one key (typed or raw uint32)."""
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    return key.ndim == (1 if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else 2)


def seed_from_key(key) -> jnp.ndarray:
    """Two uint32 seed words drawn from a ``jax.random`` key: ``[2]``, or ``[B, 2]`` for a batch of keys."""
    if is_key_batch(key):
        return jax.vmap(seed_from_key)(key)
    return jax.random.bits(key, (2,), jnp.uint32)


def _check_per_env(seed, shape):
    if not shape or shape[-1] != seed.shape[0]:
        raise ValueError(f"per-environment seeds {seed.shape} need a draw whose last axis is the "
                         f"environment axis of size {seed.shape[0]}, got shape {shape}")


def _fmix32(x):
    x = x ^ (x >> 16)
    x = x * np.uint32(0x85EBCA6B)
    x = x ^ (x >> 13)
    x = x * np.uint32(0xC2B2AE35)
    return x ^ (x >> 16)


def bits(seed, shape: tuple[int, ...], stream: int = 0, offset=0) -> jnp.ndarray:
    """uint32 random bits of ``shape``.

    ``stream`` (a static int) and ``offset`` (an int, may be traced, e.g. a
    loop counter) select independent sequences from the same seed.  ``seed``
    is ``[2]`` or ``[B, 2]`` (then ``shape[-1] == B``; see the module docstring).
    """
    per_env = seed.ndim == 2
    if per_env:
        _check_per_env(seed, shape)
    inner = shape[:-1] + (1,) if per_env else shape            # one environment's draw
    n = int(np.prod(inner, dtype=np.int64)) if inner else 1
    if n >= 2 ** 32:
        raise ValueError(f"counter_rng draws at most 2^32 numbers per call, asked for {n}")
    idx = jax.lax.iota(jnp.uint32, n).reshape(inner)
    if per_env:
        seed = seed.T                                            # [2, B]: broadcasts against [..., 1]
    base = seed[0] + np.uint32((stream * int(_STREAM)) % 2 ** 32)
    base = base + jnp.asarray(offset, jnp.uint32) * np.uint32(0xB5297A4D)
    x = _fmix32(idx * _GOLDEN + base)
    return _fmix32(x ^ seed[1])


def uniform(seed, shape: tuple[int, ...], stream: int = 0, minval=0.0, maxval=1.0,
            offset=0) -> jnp.ndarray:
    """float32 uniform on ``[minval, maxval)`` (24 random bits per number)."""
    u = (bits(seed, shape, stream, offset) >> 8).astype(jnp.float32) * np.float32(2.0 ** -24)
    return minval + u * (maxval - minval)


# Taylor coefficients of cos(pi/2 y) and sin(pi/2 y) / y in powers of y^2: on
# y in [-1, 1] the truncation error is below 1e-8, and polynomials vectorise
# where XLA's CPU cosine costs ~7 ns a number.
_HALF_PI = np.pi / 2
_COS = tuple(float((-1) ** k * _HALF_PI ** (2 * k) / math.factorial(2 * k)) for k in range(8))
_SIN = tuple(float((-1) ** k * _HALF_PI ** (2 * k + 1) / math.factorial(2 * k + 1)) for k in range(7))


def _horner(coeffs, x):
    acc = jnp.float32(coeffs[-1])
    for c in coeffs[-2::-1]:
        acc = acc * x + np.float32(c)
    return acc


def normal(seed, shape: tuple[int, ...], stream: int = 0, offset=0) -> jnp.ndarray:
    """float32 standard normal by the Box-Muller transform, both outputs used.

    The angle is drawn as a uniform ``y`` in [-1, 1) (half a turn) plus a sign
    bit for the cosine, so cos and sin are short polynomials.  ``seed`` is
    ``[2]`` or ``[B, 2]`` (then ``shape[-1] == B``).
    """
    per_env = seed.ndim == 2
    if per_env:
        _check_per_env(seed, shape)
    inner = shape[:-1] if per_env else shape                     # one environment's draw, flattened
    n = int(np.prod(inner, dtype=np.int64)) if inner else 1
    m = (n + 1) // 2
    envs = (seed.shape[0],) if per_env else ()
    b1 = bits(seed, (m,) + envs, 2 * stream, offset)
    b2 = bits(seed, (m,) + envs, 2 * stream + 1, offset)
    u1 = 1.0 - (b1 >> 8).astype(jnp.float32) * np.float32(2.0 ** -24)    # (0, 1]
    y = (b2 >> 8).astype(jnp.float32) * np.float32(2.0 ** -23) - 1.0      # [-1, 1)
    sign = 1.0 - 2.0 * (b2 & np.uint32(1)).astype(jnp.float32)
    radius = jnp.sqrt(-2.0 * jnp.log(u1))
    y2 = y * y
    z = jnp.concatenate([radius * sign * _horner(_COS, y2), radius * y * _horner(_SIN, y2)])
    return z[:n].reshape(shape)
