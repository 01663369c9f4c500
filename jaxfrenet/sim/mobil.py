"""MOBIL lane-change decisions (Kesting, Treiber & Helbing, 2007).

A vehicle ``c`` considering a change compares accelerations before and after:

    incentive: a'_c - a_c + p (a'_n - a_n + a'_o - a_o) > delta_a_th (+ bias)
    safety:    a'_n >= -b_safe

``n`` is the new follower (behind ``c`` in the target lane), ``o`` the old
follower (behind ``c`` in its current lane) and ``p`` the politeness.
Accelerations come from the IDM (:mod:`jaxfrenet.sim.idm`).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jaxfrenet.sim.idm import IDMParams, idm_acceleration, leader_from_offsets

__all__ = ["MOBILParams", "mobil_incentive", "mobil_safe", "mobil_decision",
           "neighbours", "evaluate_lane_change", "Leader", "Follower", "change_from_neighbours"]


@struct.dataclass
class MOBILParams:
    """MOBIL parameters (leaves may be arrays).

    politeness: p, weight of the followers' acceleration changes (0 = selfish).
    threshold: delta_a_th [m/s^2], the net gain a change must exceed.
    b_safe: [m/s^2], the largest braking a change may impose on the new follower.
    bias: [m/s^2], extra gain required (> 0) or granted (< 0) for this direction,
      e.g. a keep-right rule; 0 is symmetric.
    """

    politeness: jnp.ndarray | float = 0.5
    threshold: jnp.ndarray | float = 0.2
    b_safe: jnp.ndarray | float = 2.0
    bias: jnp.ndarray | float = 0.0


def mobil_incentive(acc_self, acc_self_new, acc_new_follower, acc_new_follower_new,
                    acc_old_follower, acc_old_follower_new, politeness):
    """MOBIL's net acceleration gain [m/s^2] of a lane change (all args broadcast)."""
    return (acc_self_new - acc_self) + politeness * (
        (acc_new_follower_new - acc_new_follower) + (acc_old_follower_new - acc_old_follower))


def mobil_safe(acc_new_follower_new, b_safe):
    """MOBIL's safety criterion: the new follower brakes no harder than ``b_safe``."""
    return acc_new_follower_new >= -b_safe


def mobil_decision(incentive, acc_new_follower_new, params: MOBILParams):
    """True where a change is both worth it (incentive above threshold + bias) and safe."""
    return (incentive > params.threshold + params.bias) & mobil_safe(acc_new_follower_new, params.b_safe)


def neighbours(ds, dd, half_length_sum, half_width_sum, valid, lateral_margin=0.0):
    """Nearest overlapping vehicle ahead and behind (reduces the last axis).

    Arguments as :func:`jaxfrenet.sim.idm.leader_from_offsets`.
    Returns:
      ``(lead_idx, lead_gap, follow_idx, follow_gap)``; indices ``-1`` and gaps
      ``inf`` where there is none.  Gaps are bumper to bumper, positive when clear.
    """
    li, lg = leader_from_offsets(ds, dd, half_length_sum, half_width_sum, valid, lateral_margin)
    fi, fg = leader_from_offsets(-ds, dd, half_length_sum, half_width_sum, valid, lateral_margin)
    return li, lg, fi, fg


def _take(x, idx):
    """Gathers ``x[..., idx]`` for idx [...] (clamping -1 to 0; callers mask)."""
    return jnp.take_along_axis(x, jnp.maximum(idx, 0)[..., None], axis=-1)[..., 0]


def evaluate_lane_change(ds, d_others, d_self, d_target, v_self, v_others, length_self,
                         length_others, width_self, width_others, valid, v0_self, v0_others,
                         idm_self: IDMParams, idm_others: IDMParams, mobil: MOBILParams,
                         lateral_margin=0.0):
    """MOBIL evaluation of moving one vehicle from ``d_self`` to ``d_target``.

    Batched over leading axes; the last axis of the ``*_others`` arrays holds
    the N other vehicles.

    Args:
      ds: [..., N] wrapped arc-length offsets other - self, m.
      d_others: [..., N] lateral positions of the others, m.
      d_self, d_target: [...] current and target lateral position of the changer, m.
      v_self, v_others: speeds, m/s.  length_*, width_*: box sizes, m.
      valid: [..., N] bool, the others that exist.
      v0_self, v0_others: desired speeds, m/s.
      idm_self: IDM parameters of the changer (leaves broadcast against [...]).
      idm_others: IDM parameters of the others (leaves [..., N] or scalars).
      mobil: :class:`MOBILParams`.
    Returns:
      ``(change, incentive, acc_new_follower_new)``: [...] bool decision, the
      incentive [m/s^2] and the braking imposed on the new follower [m/s^2].
      A target whose box would overlap a vehicle already there is never chosen.
    """
    hl = 0.5 * (length_self[..., None] + length_others)
    hw = 0.5 * (width_self[..., None] + width_others)
    dd_cur = d_others - d_self[..., None]
    dd_new = d_others - d_target[..., None]
    lead_c, gap_c, fol_o, gap_o = neighbours(ds, dd_cur, hl, hw, valid, lateral_margin)
    lead_t, gap_t, fol_n, gap_n = neighbours(ds, dd_new, hl, hw, valid, lateral_margin)
    params_of = lambda idx: jax.tree.map(
        lambda p: _take(jnp.broadcast_to(p, ds.shape), idx), idm_others)
    follower = lambda idx, gap: Follower(gap=gap, v=_take(v_others, idx), v0=_take(v0_others, idx),
                                         idm=params_of(idx), present=idx >= 0)
    return change_from_neighbours(v_self, v0_self, length_self, idm_self,
                                  Leader(gap_c, _take(v_others, lead_c)), Leader(gap_t, _take(v_others, lead_t)),
                                  follower(fol_o, gap_o), follower(fol_n, gap_n), mobil)


class Leader(NamedTuple):
    """A lane's leader of the changer: bumper gap [m] (``inf``: none) and speed [m/s]."""

    gap: jnp.ndarray
    v: jnp.ndarray


class Follower(NamedTuple):
    """A lane's follower of the changer: bumper gap [m], speed, desired speed, IDM parameters, and
    whether there is one."""

    gap: jnp.ndarray
    v: jnp.ndarray
    v0: jnp.ndarray
    idm: IDMParams
    present: jnp.ndarray


def change_from_neighbours(v_self, v0_self, length_self, idm_self: IDMParams, cur_lead: Leader,
                           target_lead: Leader, old_follower: Follower, new_follower: Follower,
                           mobil: MOBILParams):
    """MOBIL's decision from the changer's four neighbours (all arguments broadcast).

    Returns ``(change, incentive, acc_new_follower_new)`` as :func:`evaluate_lane_change`.
    """
    gap_c, v_lead_c = cur_lead
    gap_t, v_lead_t = target_lead
    gap_o, v_o, v0_o, idm_o, has_o = old_follower
    gap_n, v_n, v0_n, idm_n, has_n = new_follower
    # The changer itself, now and in the target lane.
    a_c = idm_acceleration(v_self, v0_self, gap_c, v_lead_c, idm_self)
    a_c_new = idm_acceleration(v_self, v0_self, gap_t, v_lead_t, idm_self)
    # Gaps are measured to the changer's longitudinal position, so the gap that
    # opens or closes around it is gap_behind + gap_ahead + L_self.
    # New follower: follows the target-lane leader now, the changer afterwards.
    a_n = idm_acceleration(v_n, v0_n, gap_n + gap_t + length_self, v_lead_t, idm_n)
    a_n_new = idm_acceleration(v_n, v0_n, gap_n, v_self, idm_n)
    # Old follower: follows the changer now, the changer's current leader afterwards.
    a_o = idm_acceleration(v_o, v0_o, gap_o, v_self, idm_o)
    a_o_new = idm_acceleration(v_o, v0_o, gap_o + gap_c + length_self, v_lead_c, idm_o)
    a_n, a_n_new = jnp.where(has_n, a_n, 0.0), jnp.where(has_n, a_n_new, 0.0)
    a_o, a_o_new = jnp.where(has_o, a_o, 0.0), jnp.where(has_o, a_o_new, 0.0)
    incentive = mobil_incentive(a_c, a_c_new, a_n, a_n_new, a_o, a_o_new, mobil.politeness)
    # A box already overlapping the target position (gap < 0 either side) blocks the change.
    clear = (gap_t > 0.0) & (gap_n > 0.0)
    change = mobil_decision(incentive, a_n_new, mobil) & clear
    return change, incentive, a_n_new
