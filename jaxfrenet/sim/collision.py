"""Box overlap in the (s, d) frame and time-to-collision.

Vehicles are axis-aligned boxes in Frenet coordinates: ``length`` along ``s``
and ``width`` along ``d``.  This is the standard Frenet-frame approximation
(it ignores the small yaw of a vehicle relative to the lane), exact for
vehicles driving parallel to the reference line.
"""
from __future__ import annotations

import jax.numpy as jnp

__all__ = ["box_overlap", "pairwise_overlap", "time_to_collision"]


def box_overlap(ds, dd, length_a, length_b, width_a, width_b):
    """Whether two (s, d) boxes overlap, given their centre offsets.

    Args:
      ds: [...] arc-length offset b - a (already wrapped on a loop), m.
      dd: [...] lateral offset b - a, m.
      length_a, length_b, width_a, width_b: [...] box sizes, m.
    Returns:
      [...] bool, ``|ds| < (La + Lb)/2 and |dd| < (Wa + Wb)/2`` (touching is not overlap).
    """
    return (jnp.abs(ds) < 0.5 * (length_a + length_b)) & (jnp.abs(dd) < 0.5 * (width_a + width_b))


def pairwise_overlap(s, d, length, width, active, track_length=None):
    """All-pairs overlap matrix.

    Args:
      s, d, length, width: [..., N] m; active: [..., N] bool.
      track_length: loop length [m] for wrap-around, or ``None``.
    Returns:
      [..., N, N] bool, symmetric, ``False`` on the diagonal and for inactive vehicles.
    """
    ds = s[..., None, :] - s[..., :, None]
    if track_length is not None:
        ds = ds - track_length * jnp.round(ds / track_length)
    dd = d[..., None, :] - d[..., :, None]
    hit = box_overlap(ds, dd, length[..., :, None], length[..., None, :],
                      width[..., :, None], width[..., None, :])
    n = s.shape[-1]
    both = active[..., :, None] & active[..., None, :] & ~jnp.eye(n, dtype=bool)
    return hit & both


def time_to_collision(gap, v_follower, v_leader):
    """Time-to-collision [s] of a follower closing on its leader.

    ``gap / (v_follower - v_leader)`` when the follower is faster and the gap
    is positive; ``inf`` when it is not closing (or there is no leader,
    ``gap = inf``); ``0`` when the boxes already touch or overlap.

    Args:
      gap: [...] bumper-to-bumper gap, m.
      v_follower, v_leader: [...] speeds, m/s.
    """
    closing = v_follower - v_leader
    ttc = jnp.where(closing > 0.0, gap / jnp.where(closing > 0.0, closing, 1.0), jnp.inf)
    ttc = jnp.where(jnp.isinf(gap), jnp.inf, ttc)
    return jnp.where(gap <= 0.0, 0.0, ttc)
