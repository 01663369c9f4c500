"""Action spaces and action decoding: a batch of actions -> the egos' new plans.

Three decodings, chosen by the preset and ``action_mode`` (see the contract in
:mod:`jaxfrenet.env.highway`): trajectory end states ``(v_f, d_f, t_f)`` (the
paper's continuous actions); a lane request, from a discrete keep / left /
right or from one thresholded lateral value (the reference's continuous
action); and, for a lane request, a lateral quintic at IDM speed or a lattice
plan (``lane_planner``).  Arrays keep the environment axis last.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from jaxfrenet.env.presets import Options
from jaxfrenet.env.state import EgoState, TrafficState
from jaxfrenet.env.traffic import ego_leader
from jaxfrenet.sim.idm import idm_acceleration
from jaxfrenet.sim.planner import plan as lattice_plan
from jaxfrenet.sim.polynomials import quartic_coefficients, quintic_coefficients

__all__ = ["Space", "action_shape", "action_space", "plan"]


@dataclasses.dataclass(frozen=True)
class Space:
    """A box (float32, ``low``..``high``) or a discrete space (``n`` actions, int32)."""

    shape: tuple[int, ...]
    dtype: Any
    low: float | None = None
    high: float | None = None
    n: int | None = None

    def sample(self, key, batch_shape: tuple[int, ...] = ()):
        if self.n is not None:
            return jax.random.randint(key, batch_shape + self.shape, 0, self.n, jnp.int32)
        return jax.random.uniform(key, batch_shape + self.shape, jnp.float32, self.low, self.high)


def action_shape(opts: Options) -> tuple[int, ...]:
    """One environment's action shape: ``()`` discrete, else the preset's continuous shape."""
    return () if opts.action_mode == "discrete" else opts.preset.continuous_action_shape


def action_space(opts: Options) -> Space:
    if opts.action_mode == "discrete":
        return Space((), jnp.int32, n=3)
    return Space(action_shape(opts), jnp.float32, -1.0, 1.0)


def plan(opts: Options, ego: EgoState, traffic: TrafficState, action, params):
    """Turns a batch of actions into the egos' new plans.

    Returns ``(ego, request, illegal, invalid)``: the egos with their new
    plans; the lane request (-1 right, 0 keep, +1 left; 0 in the paper
    continuous mode); whether it pointed off the road; whether the action
    held a NaN.
    """
    if opts.action_is_trajectory:
        return _plan_trajectory(opts, ego, action, params)
    request, invalid = _lane_request(opts, ego.s.shape[-1], action, params)
    target = ego.target_lane + request
    illegal = (target < opts.lanes.min_index) | (target > opts.lanes.max_index)
    target = jnp.where(illegal, ego.target_lane, target)
    if opts.lane_planner == "lattice":
        ego = _plan_lattice(opts, ego, traffic, target, params)
    else:
        ego = _plan_lane_quintic(opts, ego, target, params)
    return ego, request, illegal, invalid


def _plan_trajectory(opts: Options, ego: EgoState, action, params):
    """The paper's continuous actions: ``(v_f, d_f, t_f)`` in [-1, 1]^3, mapped affinely, NaN -> hold."""
    n_env = ego.s.shape[-1]
    a = jnp.asarray(action, jnp.float32).reshape(n_env, 3)
    invalid = jnp.any(jnp.isnan(a), axis=-1)
    a = jnp.clip(jnp.where(jnp.isnan(a), 0.0, a), -1.0, 1.0)
    lerp = lambda lo, hi, x: lo + 0.5 * (x + 1.0) * (hi - lo)
    v_f = lerp(params.v_f_min, params.v_f_max, a[:, 0])
    d_f = lerp(params.d_f_min, params.d_f_max, a[:, 1])
    t_f = lerp(params.t_f_min, params.t_f_max, a[:, 2])
    # Hold: keep the speed and settle on the nearest lane centre.
    hold_lane = jnp.clip(opts.lanes.index(ego.d), opts.lanes.min_index, opts.lanes.max_index)
    v_f = jnp.where(invalid, ego.v, v_f)
    d_f = jnp.where(invalid, opts.lane_centre(hold_lane), d_f)
    t_f = jnp.where(invalid, 0.5 * (params.t_f_min + params.t_f_max), t_f)
    ego = ego.replace(
        lon_coeffs=quartic_coefficients(0.0, ego.v, ego.a, v_f, 0.0, t_f, axis=0),
        lat_coeffs=quintic_coefficients(ego.d, ego.d_dot, ego.d_ddot, d_f, 0.0, 0.0, t_f, axis=0),
        plan_t=jnp.zeros_like(ego.plan_t), plan_T=t_f)
    zeros = jnp.zeros((n_env,), jnp.int32)
    return ego, zeros, jnp.zeros((n_env,), bool), invalid


def _lane_request(opts: Options, n_env: int, action, params):
    """``(request [B] in {-1, 0, 1}, invalid [B])`` of lane-level actions (discrete, or thresholded lateral)."""
    a = jnp.asarray(action)
    if opts.action_mode == "discrete":
        a = a.reshape(n_env)
        if jnp.issubdtype(a.dtype, jnp.floating):
            invalid = jnp.isnan(a)
            a = jnp.where(invalid, 0.0, jnp.round(a))
        else:
            invalid = jnp.zeros((n_env,), bool)
        a = jnp.clip(a.astype(jnp.int32), 0, 2)
        request = jnp.where(a == 1, 1, jnp.where(a == 2, -1, 0)).astype(jnp.int32)
    else:  # the code's 1-D lateral action, thresholded
        a = a.astype(jnp.float32).reshape(n_env)
        invalid = jnp.isnan(a)
        a = jnp.where(invalid, 0.0, a)
        request = jnp.where(a > params.lane_threshold, 1,
                            jnp.where(a < -params.lane_threshold, -1, 0)).astype(jnp.int32)
    return request, invalid


def _plan_lattice(opts: Options, ego: EgoState, traffic: TrafficState, target, params) -> EgoState:
    """The paper's "Discrete RL": the command picks the lane, the IDM the speed, and the lattice
    planner the trajectory, re-planned every step."""
    ds, dd = opts.offsets(ego, traffic)
    gap, v_lead = ego_leader(opts, traffic, ds, dd, params)
    a_idm = idm_acceleration(ego.v, params.v_target, gap, v_lead, params.ego_idm)
    v_goal = jnp.clip(ego.v + a_idm * params.lattice_lookahead, 0.0, params.v_target)
    others = (ds, traffic.d, traffic.v, traffic.length, traffic.width, traffic.active)
    chosen = lattice_plan(ego.v, ego.a, ego.d, ego.d_dot, ego.d_ddot, v_goal, target, others,
                          opts.ego_length, opts.ego_width, opts.lanes, params.lattice, opts.lattice_grid)
    return ego.replace(lon_coeffs=chosen.lon_coeffs, lat_coeffs=chosen.lat_coeffs,
                       plan_t=jnp.zeros_like(ego.plan_t), plan_T=chosen.t_f, target_lane=target)


def _plan_lane_quintic(opts: Options, ego: EgoState, target, params) -> EgoState:
    """A lateral quintic to the target lane's centre over ``lane_change_duration`` (speed: the IDM's)."""
    n_env = ego.s.shape[-1]
    replan = jnp.ones((n_env,), bool) if opts.preset.replan_every_step else target != ego.target_lane
    T = jnp.broadcast_to(jnp.asarray(params.lane_change_duration, jnp.float32), (n_env,))
    new_lat = quintic_coefficients(ego.d, ego.d_dot, ego.d_ddot, opts.lane_centre(target),
                                   0.0, 0.0, T, axis=0)
    return ego.replace(
        lat_coeffs=jnp.where(replan, new_lat, ego.lat_coeffs),
        plan_t=jnp.where(replan, 0.0, ego.plan_t),
        plan_T=jnp.where(replan, T, ego.plan_T),
        target_lane=target)
