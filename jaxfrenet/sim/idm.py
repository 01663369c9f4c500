"""The Intelligent Driver Model (Treiber, Hennecke & Helbing, 2000) and leader search.

    a = a_max [1 - (v / v0)^delta - (s* / gap)^2],
    s* = s0 + max(0, v T + v (v - v_lead) / (2 sqrt(a_max b))),

with ``gap`` measured bumper to bumper.  ``gap = inf`` means a free road.  The
result is clamped below at ``-max_decel`` (a physical braking limit), and an
overlapping or touching leader (``gap <= 0``) is treated as a tiny positive gap,
which demands that limit.

Leader search is the one place where vehicles meet: :func:`leader_from_offsets`
reduces precomputed offsets (so the caller can reuse one pairwise pass for
leaders, collisions and observations) and :func:`find_leaders` is the plain
all-pairs search with wrap-around on a closed loop.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

__all__ = ["IDMParams", "idm_acceleration", "leader_from_offsets", "leader_gaps", "find_leaders",
           "equilibrium_gap", "MIN_GAP_GUARD"]

# Gaps below this [m] are treated as this: a leader touching or overlapping the
# follower then demands the maximum deceleration instead of a division by zero.
MIN_GAP_GUARD = 1e-2


@struct.dataclass
class IDMParams:
    """IDM parameters; every leaf may be a scalar or an array broadcastable to the vehicles.

    Defaults are the paper's code (``controller.py``): a_max 1.0 m/s^2, b 1.7 m/s^2,
    T 1.6 s, s0 2.0 m, delta 4.  ``max_decel`` [m/s^2] clamps the braking the
    model may demand (not part of Treiber's model; a physical tyre limit).
    """

    a_max: jnp.ndarray | float = 1.0
    b: jnp.ndarray | float = 1.7
    time_headway: jnp.ndarray | float = 1.6
    min_gap: jnp.ndarray | float = 2.0
    delta: jnp.ndarray | float = 4.0
    max_decel: jnp.ndarray | float = 9.0


def idm_acceleration(v, v_desired, gap, v_lead, params: IDMParams = IDMParams()):
    """IDM acceleration [m/s^2].

    Args:
      v: [...] follower speed, m/s (>= 0).
      v_desired: [...] desired speed v0, m/s (> 0; values below 1e-3 are raised to it).
      gap: [...] bumper-to-bumper distance to the leader, m; ``inf`` for a free road.
      v_lead: [...] leader speed, m/s (ignored where ``gap`` is inf).
      params: :class:`IDMParams`, broadcastable against the other arguments.
    Returns:
      [...] acceleration, clamped to ``>= -params.max_decel``.
    """
    v = jnp.asarray(v, jnp.float32)
    v0 = jnp.maximum(jnp.asarray(v_desired, jnp.float32), 1e-3)
    free = 1.0 - _power(jnp.maximum(v, 0.0) / v0, params.delta)
    dv = v - v_lead
    s_star = params.min_gap + jnp.maximum(
        0.0, v * params.time_headway + v * dv / (2.0 * jnp.sqrt(params.a_max * params.b)))
    gap = jnp.maximum(gap, MIN_GAP_GUARD)
    # With gap = inf the ratio is 0 whatever v_lead is; where() keeps a NaN v_lead out.
    interaction = jnp.where(jnp.isinf(gap), 0.0, (s_star / gap) ** 2)
    acc = params.a_max * (free - interaction)
    return jnp.maximum(acc, -params.max_decel)


def _power(x, exponent):
    """``x ** exponent``; repeated multiplication when the exponent is a concrete integer.

    A general ``pow`` is an exp and a log per element, a visible cost in the
    simulator's inner loop; IDM's delta is almost always the integer 4.
    """
    if isinstance(exponent, (int, float)) and float(exponent).is_integer() and 0 <= exponent <= 16:
        return jax.lax.integer_pow(x, int(exponent))
    return jnp.power(x, exponent)


def equilibrium_gap(v, v_desired, params: IDMParams = IDMParams()):
    """Gap [m] at which a follower at speed ``v`` behind a leader at the same speed has a = 0.

    ``(s0 + v T) / sqrt(1 - (v / v0)^delta)``; infinite at ``v >= v0``.
    """
    ratio = 1.0 - _power(v / v_desired, params.delta)
    return jnp.where(ratio > 0, (params.min_gap + v * params.time_headway) /
                     jnp.sqrt(jnp.maximum(ratio, 1e-30)), jnp.inf)


def leader_from_offsets(ds, dd, half_length_sum, half_width_sum, valid, lateral_margin=0.0,
                        *, axis: int = -1):
    """Nearest vehicle ahead whose lateral extent overlaps the follower's.

    Reduces over ``axis`` (the candidate leaders; the last axis by default).

    Args:
      ds: [..., N] signed arc-length offset candidate - follower (already wrapped), m.
      dd: [..., N] lateral offset candidate - follower, m.
      half_length_sum: [..., N] (L_follower + L_candidate) / 2, m.
      half_width_sum: [..., N] (W_follower + W_candidate) / 2, m.
      valid: [..., N] bool, candidates that may lead (active, not the follower itself).
      lateral_margin: extra lateral clearance [m] inside which a vehicle still counts.
    Returns:
      ``(index, gap)``: [...] int32 index of the leader (``-1`` if none) and the
      bumper-to-bumper gap [m] (``inf`` if none; negative if the boxes overlap).
    """
    gap = leader_gaps(ds, dd, half_length_sum, half_width_sum, valid, lateral_margin)
    idx = jnp.argmin(gap, axis=axis).astype(jnp.int32)
    best = jnp.min(gap, axis=axis)
    return jnp.where(jnp.isinf(best), -1, idx), best


def leader_gaps(ds, dd, half_length_sum, half_width_sum, valid, lateral_margin=0.0):
    """Per-candidate gap [m] to each vehicle that could lead (``inf`` for the others).

    The elementwise half of :func:`leader_from_offsets`; its minimum over the
    candidates is the leader's gap.
    """
    ahead = valid & (ds > 0.0) & (jnp.abs(dd) < half_width_sum + lateral_margin)
    return jnp.where(ahead, ds - half_length_sum, jnp.inf)


def find_leaders(s, d, length, width, active, track_length=None, lateral_margin=0.0):
    """All-pairs leader search with wrap-around.

    Args:
      s: [..., N] arc length, m (in ``[0, track_length)`` on a loop).
      d: [..., N] lateral offset, m.
      length, width: [..., N] vehicle box size, m.
      active: [..., N] bool.
      track_length: loop length [m] for wrap-around, or ``None`` for an open road.
      lateral_margin: see :func:`leader_from_offsets`.
    Returns:
      ``(index, gap)``, each [..., N]: each vehicle's leader (``-1`` if none or if
      the vehicle is inactive) and gap (``inf`` likewise).
    """
    ds = s[..., None, :] - s[..., :, None]          # [..., follower i, candidate j]
    if track_length is not None:
        ds = ds - track_length * jnp.round(ds / track_length)
    dd = d[..., None, :] - d[..., :, None]
    hl = 0.5 * (length[..., None, :] + length[..., :, None])
    hw = 0.5 * (width[..., None, :] + width[..., :, None])
    n = s.shape[-1]
    not_self = ~jnp.eye(n, dtype=bool)
    valid = active[..., None, :] & active[..., :, None] & not_self
    idx, gap = leader_from_offsets(ds, dd, hl, hw, valid, lateral_margin)
    return jnp.where(active, idx, -1), jnp.where(active, gap, jnp.inf)
