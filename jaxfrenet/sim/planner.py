"""The lattice local planner (Werling et al. 2010, as the paper's baselines use it).

Around the behaviour planner's targets (a speed and a lane centre), candidates
are the Frenet trajectories of a fixed grid of end states ``(v_f, d_f, t_f)``:

* ``v_f``: ``num_speeds`` values over ``v_target +- speed_span``, clipped to [v_min, v_max];
* ``d_f``: ``num_offsets`` values over ``+- offset_span`` around the centre of
  the target lane and of ``lanes_around`` lanes on each side of it (lanes off
  the road are infeasible), so the planner can leave a blocked target lane
  when a neighbour is free; ``J_o`` keeps it in the target lane otherwise;
* ``t_f``: ``num_times`` values over ``[t_min, t_max]``;

each a quartic ``s(t)`` to ``(v_f, 0)`` and a quintic ``d(t)`` to ``(d_f, 0, 0)``
from the ego's current state (:mod:`jaxfrenet.sim.polynomials`), held at its
end state after ``t_f``.  Every candidate is evaluated on ``horizon_points``
times over ``(0, horizon]``:

* cost ``J = w_o J_o + w_v J_v + w_a J_a + w_j J_j + w_yaw J_yaw``: time-means
  of the offset to the target lane centre squared, the speed error squared,
  the squared acceleration and jerk (longitudinal plus lateral), and the
  squared yaw rate relative to the road;
* hard constraints: ``v_min <= s' <= v_max`` and ``|s''| <= a_max`` over the
  whole trajectory (closed-form extrema of the quartic, not samples), path
  curvature ``|kappa| <= kappa_max`` (at the samples), and no overlap with any
  other vehicle's predicted box (constant speed along its lane) with both
  boxes inflated by ``safety_margin`` metres on every side, checked so that
  no overlap can slip between two samples.

The plan is the feasible candidate of least cost; where none is feasible the
fallback brakes in lane (``v_f = 0``, ``d_f`` = the current lane centre,
``t_f = t_min``).  All candidates of all environments are one array
computation: candidate arrays are ``[C, B]`` and vehicle arrays ``[N, B]``
(environment axis last, like the simulator's state).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
from flax import struct

from jaxfrenet.sim.polynomials import polyval, quartic_coefficients, quintic_coefficients

__all__ = ["LatticeGrid", "LatticeParams", "Plan", "candidate_grid", "plan", "evaluate_candidates"]


@dataclasses.dataclass(frozen=True)
class LatticeGrid:
    """Static sizes of the lattice (Python ints)."""

    num_speeds: int = 5
    num_offsets: int = 1
    lanes_around: int = 1
    num_times: int = 3
    horizon_points: int = 20

    @property
    def num_lanes(self) -> int:
        return 2 * self.lanes_around + 1

    @property
    def num_candidates(self) -> int:
        return self.num_speeds * self.num_lanes * self.num_offsets * self.num_times


@struct.dataclass
class LatticeParams:
    """Traced planner parameters (SI units)."""

    speed_span: jnp.ndarray | float = 2.0      # m/s, v_f grid half-width around the target
    offset_span: jnp.ndarray | float = 0.5     # m, d_f grid half-width around the lane centre
    t_min: jnp.ndarray | float = 3.0           # s
    t_max: jnp.ndarray | float = 6.0           # s
    horizon: jnp.ndarray | float = 6.0         # s, evaluation horizon
    w_offset: jnp.ndarray | float = 1.0
    w_speed: jnp.ndarray | float = 1.0
    w_accel: jnp.ndarray | float = 0.1
    w_jerk: jnp.ndarray | float = 0.1
    w_yaw_rate: jnp.ndarray | float = 1.0
    v_min: jnp.ndarray | float = 0.0
    v_max: jnp.ndarray | float = 25.0
    a_max: jnp.ndarray | float = 4.0           # m/s^2 bound on |s''|
    kappa_max: jnp.ndarray | float = 0.2       # 1/m bound on the path curvature (Frenet, relative)
    safety_margin: jnp.ndarray | float = 0.5   # m added to every side of both boxes


class Plan(NamedTuple):
    """A planner result; fields ``[B]`` unless noted."""

    v_f: jnp.ndarray
    d_f: jnp.ndarray
    t_f: jnp.ndarray
    feasible: jnp.ndarray          # bool: some candidate was feasible (else: the fallback)
    cost: jnp.ndarray              # the chosen candidate's cost (inf for the fallback)
    index: jnp.ndarray             # int32 chosen candidate, -1 for the fallback
    lon_coeffs: jnp.ndarray        # [5, B] chosen s(t) relative to s = 0
    lat_coeffs: jnp.ndarray        # [6, B] chosen d(t)
    candidate_cost: jnp.ndarray    # [C, B] cost of every candidate (inf where infeasible)
    candidate_feasible: jnp.ndarray  # [C, B]


def candidate_grid(v_target, target_lane, lanes, params: LatticeParams, grid: LatticeGrid):
    """End states of every candidate, each ``[C, B]``.

    C = speeds x lanes x offsets x times (in that order).  Returns
    ``(v_f, d_f, t_f, on_road)``; ``on_road`` is False for candidates aimed at a
    lane beyond the road's edge.
    """
    def span(n, width):
        return (jnp.linspace(-1.0, 1.0, n, dtype=jnp.float32) * width if n > 1
                else jnp.zeros((1,), jnp.float32))

    nv, nl, nd, nt = grid.num_speeds, grid.num_lanes, grid.num_offsets, grid.num_times
    dv = span(nv, params.speed_span)[:, None, None, None, None]
    lane = (jnp.asarray(target_lane, jnp.int32)[None]
            + jnp.arange(-grid.lanes_around, grid.lanes_around + 1)[:, None])          # [nl, B]
    on_road = (lane >= lanes.min_index) & (lane <= lanes.max_index)
    centre = lane.astype(jnp.float32) * lanes.width
    dd = span(nd, params.offset_span)[None, None, :, None, None]
    tt = jnp.linspace(0.0, 1.0, nt, dtype=jnp.float32) if nt > 1 else jnp.zeros((1,), jnp.float32)
    tt = (params.t_min + tt * (params.t_max - params.t_min))[None, None, None, :, None]
    v_f = jnp.clip(v_target + dv, params.v_min, params.v_max)
    d_f = centre[None, :, None, None] + dd
    shape = (nv, nl, nd, nt) + jnp.shape(v_target)
    flat = lambda x: jnp.broadcast_to(x, shape).reshape((grid.num_candidates,) + shape[4:])
    return flat(v_f), flat(d_f), flat(tt), flat(on_road[None, :, None, None])


def _trajectory(lon, lat, t_f, t):
    """Values and derivatives of candidates [C, B] on times t [K]: each [C, K, B]."""
    T = t_f[:, None, :]
    tk = t[None, :, None]
    tau = jnp.minimum(tk, T)
    after = tk > T
    ev = lambda c, order, at: polyval(c[:, :, None, :], at, order, axis=0)
    s = ev(lon, 0, tau) + jnp.where(after, ev(lon, 1, T) * (tk - T), 0.0)
    s_d = ev(lon, 1, tau)
    s_dd = jnp.where(after, 0.0, ev(lon, 2, tau))
    s_ddd = jnp.where(after, 0.0, ev(lon, 3, tau))
    d = ev(lat, 0, tau)
    d_d = jnp.where(after, 0.0, ev(lat, 1, tau))
    d_dd = jnp.where(after, 0.0, ev(lat, 2, tau))
    d_ddd = jnp.where(after, 0.0, ev(lat, 3, tau))
    return s, s_d, s_dd, s_ddd, d, d_d, d_dd, d_ddd


def evaluate_candidates(v, a, d, d_dot, d_ddot, v_f, d_f, t_f, v_target, d_target, others,
                        ego_length, ego_width, params: LatticeParams, grid: LatticeGrid):
    """Cost and feasibility of given candidates.

    Args:
      v, a, d, d_dot, d_ddot: [B] the ego's Frenet state (s = 0 is the ego).
      v_f, d_f, t_f: [C, B] candidate end states.
      v_target, d_target: [B] behaviour-planner targets.
      others: ``(ds, d, v, length, width, active)`` of the other vehicles, each
        [N, B]; ``ds`` is their arc-length offset from the ego (wrapped).
      ego_length, ego_width: floats, m.
    Returns:
      ``(cost [C, B], feasible [C, B], lon_coeffs [5, C, B], lat_coeffs [6, C, B])``;
      the cost is finite everywhere (feasibility is reported apart).
    """
    lon = quartic_coefficients(0.0, v, a, v_f, 0.0, t_f, axis=0)            # [5, C, B]
    lat = quintic_coefficients(d, d_dot, d_ddot, d_f, 0.0, 0.0, t_f, axis=0)  # [6, C, B]
    k = grid.horizon_points
    t = params.horizon * (jnp.arange(k, dtype=jnp.float32) / (k - 1))      # 0 .. horizon
    s, s_d, s_dd, s_ddd, dd_, d_d, d_dd, d_ddd = _trajectory(lon, lat, t_f, t)

    mean_t = lambda x: jnp.mean(x, axis=1)
    speed_sq = s_d * s_d + d_d * d_d
    yaw_rate = (s_d * d_dd - d_d * s_dd) / jnp.maximum(speed_sq, 1.0)
    cost = (params.w_offset * mean_t((dd_ - d_target[None, None]) ** 2)
            + params.w_speed * mean_t((s_d - v_target[None, None]) ** 2)
            + params.w_accel * mean_t(s_dd * s_dd + d_dd * d_dd)
            + params.w_jerk * mean_t(s_ddd * s_ddd + d_ddd * d_ddd)
            + params.w_yaw_rate * mean_t(yaw_rate * yaw_rate))
    curvature = jnp.abs(s_d * d_dd - d_d * s_dd) / jnp.maximum(speed_sq, 1.0) ** 1.5
    v_lo, v_hi, a_abs = _quartic_bounds(lon, t_f)
    ok = ((v_lo >= params.v_min - 1e-3) & (v_hi <= params.v_max + 1e-3) & (a_abs <= params.a_max + 1e-3)
          & jnp.all(curvature <= params.kappa_max, axis=1))
    ok = ok & ~_collides(s, s_d, dd_, d_d, t, others, ego_length, ego_width, params)
    return cost, ok, lon, lat


def _quartic_bounds(lon, t_f):
    """Exact extrema of the speed and |acceleration| of quartics on [0, t_f] (then held).

    ``s''(t) = 2 c2 + 6 c3 t + 12 c4 t^2`` peaks at the ends or its vertex;
    ``s'(t)`` at the ends or where ``s''`` vanishes (a quadratic's roots).
    Returns ``(v_min, v_max, max|a|)``, each [C, B].
    """
    c1, c2, c3, c4 = lon[1], lon[2], lon[3], lon[4]
    T = t_f
    vel = lambda t: c1 + t * (2 * c2 + t * (3 * c3 + t * 4 * c4))
    acc = lambda t: 2 * c2 + t * (6 * c3 + t * 12 * c4)
    inside = lambda t: (t > 0.0) & (t < T)
    # |a| at the ends and at the vertex of the parabola.
    safe_c4 = jnp.where(c4 == 0.0, 1.0, c4)
    t_vertex = jnp.where(c4 == 0.0, -1.0, -6.0 * c3 / (24.0 * safe_c4))
    a_abs = jnp.maximum(jnp.abs(acc(0.0 * T)), jnp.abs(acc(T)))
    a_abs = jnp.maximum(a_abs, jnp.where(inside(t_vertex), jnp.abs(acc(t_vertex)), 0.0))
    # Speed at the ends and at the roots of a(t) = 0.
    qa, qb, qc = 12.0 * c4, 6.0 * c3, 2.0 * c2
    disc = qb * qb - 4.0 * qa * qc
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    quadratic = jnp.abs(qa) > 1e-9
    safe_qa = jnp.where(quadratic, qa, 1.0)
    safe_qb = jnp.where(jnp.abs(qb) > 1e-9, qb, 1.0)
    r1 = jnp.where(quadratic, (-qb - sq) / (2.0 * safe_qa), -qc / safe_qb)
    r2 = jnp.where(quadratic, (-qb + sq) / (2.0 * safe_qa), -qc / safe_qb)
    real = (disc >= 0.0) | ~quadratic
    v_lo = jnp.minimum(vel(0.0 * T), vel(T))
    v_hi = jnp.maximum(vel(0.0 * T), vel(T))
    for r in (r1, r2):
        use = real & inside(r)
        v_lo = jnp.where(use, jnp.minimum(v_lo, vel(r)), v_lo)
        v_hi = jnp.where(use, jnp.maximum(v_hi, vel(r)), v_hi)
    return v_lo, v_hi, a_abs


def _collides(s, s_d, d, d_d, t, others, ego_length, ego_width, params):
    """Whether each candidate [C, K, B] meets a predicted box, [C, B].

    Other vehicles are predicted at constant speed along their lanes.  The
    boxes are checked at the K sample times (0 to the horizon) with the
    margins widened by the relative motion over half a sample interval, so
    that the boxes cannot pass through each other between samples.  The
    vehicles' overlaps are OR-ed elementwise (unrolled over the vehicles) and
    reduced over time once: XLA fuses it all into one pass over the candidate
    samples, where a reduction per vehicle is a pass each (20x the memory traffic).
    """
    ds, d_o, v_o, length, width, active = others
    half_step = 0.5 * t[1]
    hit = jnp.zeros(s.shape, bool)
    for j in range(ds.shape[0]):
        s_j = ds[j][None, None] + v_o[j][None, None] * t[None, :, None]          # [1, K, B]
        sweep_s = jnp.abs(s_d - v_o[j][None, None]) * half_step
        sweep_d = jnp.abs(d_d) * half_step
        hl = 0.5 * (ego_length + length[j]) + params.safety_margin
        hw = 0.5 * (ego_width + width[j]) + params.safety_margin
        overlap = ((jnp.abs(s - s_j) < hl[None, None] + sweep_s)
                   & (jnp.abs(d - d_o[j][None, None]) < hw[None, None] + sweep_d))
        hit = hit | (overlap & active[j][None, None])
    return jnp.any(hit, axis=1)


def plan(v, a, d, d_dot, d_ddot, v_target, target_lane, others, ego_length, ego_width, lanes,
         params: LatticeParams, grid: LatticeGrid) -> Plan:
    """Best feasible lattice candidate per environment (see the module docstring).

    Args:
      v, a, d, d_dot, d_ddot: [B] ego Frenet state.
      v_target: [B] the behaviour planner's speed [m/s]; target_lane: [B] int its lane.
      others: ``(ds, d, v, length, width, active)``, each [N, B].
      lanes: the static :class:`~jaxfrenet.sim.road.Lanes`.
    """
    v_f, d_f, t_f, on_road = candidate_grid(v_target, target_lane, lanes, params, grid)
    d_target = jnp.asarray(target_lane, jnp.float32) * lanes.width
    cost, ok, lon, lat = evaluate_candidates(v, a, d, d_dot, d_ddot, v_f, d_f, t_f, v_target, d_target,
                                             others, ego_length, ego_width, params, grid)
    ok = ok & on_road
    masked = jnp.where(ok, cost, jnp.inf)
    best = jnp.argmin(masked, axis=0).astype(jnp.int32)
    feasible = jnp.any(ok, axis=0)
    pick = lambda x: jnp.take_along_axis(x, best[None], axis=0)[0]
    pick_c = lambda c: jnp.take_along_axis(c, best[None, None], axis=1)[:, 0]
    # Fallback: brake to a stop in the current lane.
    lane_centre = jnp.clip(lanes.index(d), lanes.min_index, lanes.max_index).astype(jnp.float32) * lanes.width
    t_brake = jnp.full_like(v, 1.0) * params.t_min
    fb_lon = quartic_coefficients(0.0, v, a, 0.0, 0.0, t_brake, axis=0)
    fb_lat = quintic_coefficients(d, d_dot, d_ddot, lane_centre, 0.0, 0.0, t_brake, axis=0)
    return Plan(
        v_f=jnp.where(feasible, pick(v_f), 0.0), d_f=jnp.where(feasible, pick(d_f), lane_centre),
        t_f=jnp.where(feasible, pick(t_f), t_brake), feasible=feasible,
        cost=jnp.where(feasible, pick(masked), jnp.inf), index=jnp.where(feasible, best, -1),
        lon_coeffs=jnp.where(feasible, pick_c(lon), fb_lon), lat_coeffs=jnp.where(feasible, pick_c(lat), fb_lat),
        candidate_cost=masked, candidate_feasible=ok)
