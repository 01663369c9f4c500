"""Quintic and quartic time polynomials: the Frenet planner's trajectory kernels.

A lateral path ``d(t)`` is a quintic joining ``(d0, d0', d0'')`` to
``(d1, d1', d1'')`` in time ``T``; a longitudinal path ``s(t)`` is a quartic
joining ``(s0, s0', s0'')`` to ``(s1', s1'')`` with the end position free
(Werling et al., 2010).  Coefficients are returned in **ascending powers of
t** along the last axis, in closed form, so every argument broadcasts.

Units are whatever the caller uses consistently (m, m/s, m/s^2 and s in
jaxfrenet).  Closed forms are written in the normalised quantities ``h / T``
so that float32 keeps the boundary conditions to a few ulps for T in
[0.5, 10] s; callers should pass positions relative to a nearby origin (the
environment plans with ``x0 = 0``).
"""
from __future__ import annotations

import jax.numpy as jnp

__all__ = ["quintic_coefficients", "quartic_coefficients", "polyval", "derivative_coefficients"]


def quintic_coefficients(x0, v0, a0, x1, v1, a1, T, *, axis: int = -1):
    """Quintic ``x(t) = sum_k c_k t^k`` with ``x, x', x''`` fixed at ``t = 0`` and ``t = T``.

    Args:
      x0, v0, a0: start position, velocity, acceleration, broadcastable [...].
      x1, v1, a1: end position, velocity, acceleration, broadcastable [...].
      T: duration [...], must be positive.
      axis: where the coefficient axis goes (default last).
    Returns:
      [..., 6] coefficients ``c0 .. c5``.
    """
    x0, v0, a0, x1, v1, a1, T = jnp.broadcast_arrays(
        *(jnp.asarray(a, jnp.float32) for a in (x0, v0, a0, x1, v1, a1, T)))
    h = x1 - x0
    c3 = (20.0 * h / T - (8.0 * v1 + 12.0 * v0) - (3.0 * a0 - a1) * T) / (2.0 * T * T)
    c4 = (-30.0 * h / T + (14.0 * v1 + 16.0 * v0) + (3.0 * a0 - 2.0 * a1) * T) / (2.0 * T * T * T)
    c5 = (12.0 * h / T - 6.0 * (v1 + v0) + (a1 - a0) * T) / (2.0 * T * T * T * T)
    return jnp.stack([x0, v0, 0.5 * a0, c3, c4, c5], axis=axis)


def quartic_coefficients(x0, v0, a0, v1, a1, T, *, axis: int = -1):
    """Quartic ``x(t) = sum_k c_k t^k`` with ``x, x', x''`` fixed at 0 and ``x', x''`` at ``T``.

    Args:
      x0, v0, a0: start position, velocity, acceleration, broadcastable [...].
      v1, a1: end velocity and acceleration (end position is free) [...].
      T: duration [...], must be positive.
      axis: where the coefficient axis goes (default last).
    Returns:
      [..., 5] coefficients ``c0 .. c4``.
    """
    x0, v0, a0, v1, a1, T = jnp.broadcast_arrays(
        *(jnp.asarray(a, jnp.float32) for a in (x0, v0, a0, v1, a1, T)))
    dv = v1 - v0
    c3 = (3.0 * dv - (2.0 * a0 + a1) * T) / (3.0 * T * T)
    c4 = (-2.0 * dv + (a0 + a1) * T) / (4.0 * T * T * T)
    return jnp.stack([x0, v0, 0.5 * a0, c3, c4], axis=axis)


def derivative_coefficients(coeffs, order: int):
    """Coefficients of the ``order``-th time derivative, same trailing length (zero padded)."""
    if order == 0:
        return coeffs
    n = coeffs.shape[-1]
    # d^m/dt^m t^k = k! / (k - m)! t^(k - m)
    factors = []
    for k in range(order, n):
        f = 1.0
        for j in range(k - order + 1, k + 1):
            f *= j
        factors.append(f)
    shifted = coeffs[..., order:] * jnp.asarray(factors, coeffs.dtype)
    pad = jnp.zeros(coeffs.shape[:-1] + (order,), coeffs.dtype)
    return jnp.concatenate([shifted, pad], axis=-1)


def polyval(coeffs, t, order: int = 0, *, axis: int = -1):
    """Evaluates a polynomial (or its ``order``-th derivative) by Horner's rule.

    Args:
      coeffs: [..., K] ascending-power coefficients (the coefficient axis is
        ``axis``, last by default).
      t: time, broadcastable against the other axes of ``coeffs``; e.g.
        ``coeffs[:, None, :]`` with ``t[None, :]`` evaluates every polynomial on a
        time grid.
      order: 0 (value) to 3 (third derivative, jerk); a static Python int.
    Returns:
      ``broadcast(coeffs.shape without axis, t.shape)`` values.
    """
    if order not in (0, 1, 2, 3):
        raise ValueError(f"polyval order must be 0, 1, 2 or 3, got {order!r}")
    coeffs = jnp.moveaxis(jnp.asarray(coeffs, jnp.float32), axis, -1)
    t = jnp.asarray(t, jnp.float32)
    c = derivative_coefficients(coeffs, order)
    n = c.shape[-1] - order
    acc = c[..., n - 1]
    for k in range(n - 2, -1, -1):
        acc = acc * t + c[..., k]
    return jnp.broadcast_to(acc, jnp.broadcast_shapes(coeffs.shape[:-1], t.shape))
