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
(environment axis last, like the simulator's state).  :func:`plan` works the
lattice out per axis (``s(t)`` depends only on ``(v_f, t_f)``, ``d(t)`` only on
``(d_f, t_f)``), packs each axis's overlap with the N vehicles into the bits
of a uint32 per sample, so a candidate's collision test is one AND per sample,
and goes through large batches ``LatticeGrid.chunk`` environments at a time
so that its intermediates stay in cache.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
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
    # Environments planned at a time (0: all at once).  Larger batches are
    # planned in sequential chunks of this size so that the [C, K, chunk]
    # intermediates stay in the core's cache: at 4096 environments, chunks of
    # 128 plan ~5x faster than one pass over all of them (docs/performance.md).
    chunk: int = 128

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


def _samples(coeffs, t_f, t, moving: bool):
    """Position, speed, acceleration and jerk of polynomials on times ``t`` [K].

    ``coeffs`` is [n, ..., B] and ``t_f`` [..., B]; each result is [..., K, B].
    After ``t_f`` a trajectory holds its end state: ``moving`` (``s(t)``) goes on
    at its end speed, otherwise (``d(t)``, whose end speed is 0) it stays put;
    acceleration and jerk are 0.
    """
    T = t_f[..., None, :]
    tk = t[:, None]
    tau = jnp.minimum(tk, T)
    after = tk > T
    c = coeffs[:, ..., None, :]
    x, x_d, x_dd, x_ddd = (polyval(c, tau, order, axis=0) for order in range(4))
    if moving:
        x = x + jnp.where(after, polyval(c, T, 1, axis=0) * (tk - T), 0.0)
    else:
        x_d = jnp.where(after, 0.0, x_d)
    return x, x_d, jnp.where(after, 0.0, x_dd), jnp.where(after, 0.0, x_ddd)


def _words(n: int) -> int:
    return -(-n // 32)


def _overlap_bits(pos, vel, pos_o, vel_o, half_size, half_step, active=None):
    """Per-sample overlap of one axis with every other vehicle, packed as bits.

    ``pos, vel`` [..., K, B] are the ego's along one Frenet axis, ``pos_o``
    [N, K, B] the other vehicles' predicted positions and ``vel_o`` [N, 1, B]
    their speeds along it, ``half_size`` [N, 1, B] the summed half extents plus
    margins.  Bit ``j % 32`` of word ``j // 32`` is set where
    ``|pos - pos_o[j]| < half_size[j] + |vel - vel_o[j]| * half_step`` (and
    ``active[j]``).  Returns a list of uint32 [..., K, B] words.

    The other vehicles are predicted at constant speed along their lanes; the
    ``|vel - vel_o| * half_step`` term widens the margin by the relative motion
    over half a sample interval, so that two boxes cannot pass through each
    other between samples.  A candidate collides where the longitudinal and
    the lateral words share a bit at one sample (one vehicle, both axes).
    """
    n = pos_o.shape[0]
    words = []
    for w in range(_words(n)):
        acc = None
        for j in range(32 * w, min(n, 32 * w + 32)):
            hit = jnp.abs(pos - pos_o[j]) < half_size[j] + jnp.abs(vel - vel_o[j]) * half_step
            if active is not None:
                hit = hit & active[j]
            bit = jnp.left_shift(hit.astype(jnp.uint32), jnp.uint32(j - 32 * w))
            acc = bit if acc is None else acc | bit
        words.append(acc)
    return words


def _longitudinal(v, a, v_f, t_f, t, v_target, others, ego_length, params):
    """Everything about a set of quartics ``s(t)`` that does not need ``d(t)``.

    ``v, a`` are [B], ``v_f, t_f`` [..., B].  Returns ``(coeffs [5, ..., B],
    (s_d, s_dd) [..., K, B], cost [..., B], bounds_ok [..., B], bits)``: the
    speed, acceleration and jerk terms of the cost, the speed and acceleration
    bounds, and the longitudinal half of the overlap test (with ``active``).
    """
    lon = quartic_coefficients(0.0, v, a, v_f, 0.0, t_f, axis=0)
    s, s_d, s_dd, s_ddd = _samples(lon, t_f, t, moving=True)
    mean_t = lambda x: jnp.mean(x, axis=-2)
    cost = (params.w_speed * mean_t((s_d - v_target) ** 2)
            + params.w_accel * mean_t(s_dd * s_dd) + params.w_jerk * mean_t(s_ddd * s_ddd))
    v_lo, v_hi, a_abs = _quartic_bounds(lon, t_f)
    ok = (v_lo >= params.v_min - 1e-3) & (v_hi <= params.v_max + 1e-3) & (a_abs <= params.a_max + 1e-3)
    ds, _, v_o, length, _, active = others
    s_o = ds[:, None] + v_o[:, None] * t[:, None]                      # [N, K, B]
    half = 0.5 * (ego_length + length[:, None]) + params.safety_margin
    bits = _overlap_bits(s, s_d, s_o, v_o[:, None], half, 0.5 * t[1], active[:, None])
    return lon, (s_d, s_dd), cost, ok, bits


def _lateral(d, d_dot, d_ddot, d_f, t_f, t, d_target, others, ego_width, params):
    """Everything about a set of quintics ``d(t)`` that does not need ``s(t)``.

    ``d, d_dot, d_ddot`` are [B], ``d_f, t_f`` [..., B].  Returns ``(coeffs
    [6, ..., B], (d_d, d_dd) [..., K, B], cost [..., B], bits)``: the offset,
    acceleration and jerk terms of the cost and the lateral half of the
    overlap test (other vehicles keep their ``d``).
    """
    lat = quintic_coefficients(d, d_dot, d_ddot, d_f, 0.0, 0.0, t_f, axis=0)
    dd_, d_d, d_dd, d_ddd = _samples(lat, t_f, t, moving=False)
    mean_t = lambda x: jnp.mean(x, axis=-2)
    cost = (params.w_offset * mean_t((dd_ - d_target) ** 2)
            + params.w_accel * mean_t(d_dd * d_dd) + params.w_jerk * mean_t(d_ddd * d_ddd))
    _, d_o, _, _, width, _ = others
    half = 0.5 * (ego_width + width[:, None]) + params.safety_margin
    bits = _overlap_bits(dd_, d_d, jnp.broadcast_to(d_o[:, None], (d_o.shape[0],) + dd_.shape[-2:]),
                         jnp.zeros_like(d_o)[:, None], half, 0.5 * t[1])
    return lat, (d_d, d_dd), cost, bits


def _coupled(lon_part, lat_part, params):
    """The terms that need both axes, on broadcast shapes: ``(yaw cost, ok)``.

    ``ok`` is the curvature bound at the samples and the absence of a sample
    where one vehicle overlaps on both axes (the AND of the packed bits).
    """
    (s_d, s_dd), lon_bits = lon_part
    (d_d, d_dd), lat_bits = lat_part
    speed_sq = jnp.maximum(s_d * s_d + d_d * d_d, 1.0)
    cross = s_d * d_dd - d_d * s_dd
    yaw_rate = cross / speed_sq
    yaw_cost = params.w_yaw_rate * jnp.mean(yaw_rate * yaw_rate, axis=-2)
    ok = jnp.all(jnp.abs(cross) <= params.kappa_max * speed_sq ** 1.5, axis=-2)
    for lo, la in zip(lon_bits, lat_bits):
        ok = ok & ~jnp.any((lo & la) != 0, axis=-2)
    return yaw_cost, ok


def _times(params, grid):
    k = grid.horizon_points
    return params.horizon * (jnp.arange(k, dtype=jnp.float32) / (k - 1))      # 0 .. horizon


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
    t = _times(params, grid)
    lon, lon_kin, lon_cost, lon_ok, lon_bits = _longitudinal(v, a, v_f, t_f, t, v_target, others,
                                                             ego_length, params)
    lat, lat_kin, lat_cost, lat_bits = _lateral(d, d_dot, d_ddot, d_f, t_f, t, d_target, others,
                                                ego_width, params)
    yaw_cost, ok = _coupled((lon_kin, lon_bits), (lat_kin, lat_bits), params)
    return lon_cost + lat_cost + yaw_cost, ok & lon_ok, lon, lat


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


def _evaluate_grid(v, a, d, d_dot, d_ddot, v_target, target_lane, others, ego_length, ego_width, lanes,
                   params, grid):
    """:func:`evaluate_candidates` on the whole lattice, factored by axis.

    A lattice candidate's ``s(t)`` depends only on its ``(v_f, t_f)`` and its
    ``d(t)`` only on its ``(d_f, t_f)``, so the longitudinal half (quartics, the
    speed/acceleration/jerk costs and bounds, the along-road overlap bits) is
    worked out for ``num_speeds x num_times`` trajectories and the lateral half
    for ``num_lanes x num_offsets x num_times``; only the yaw-rate cost, the
    curvature bound and the AND of the two overlap bit sets are per candidate.
    Returns the same values as :func:`evaluate_candidates` on
    :func:`candidate_grid` (flattened in its order), plus ``on_road`` and the
    grid's end states.
    """
    v_f, d_f, t_f, on_road = candidate_grid(v_target, target_lane, lanes, params, grid)
    nv, nlat, nt = grid.num_speeds, grid.num_lanes * grid.num_offsets, grid.num_times
    shape = (nv, nlat, nt) + v_f.shape[1:]
    grid_of = lambda x: x.reshape(shape)
    v_lon, t_lon = grid_of(v_f)[:, 0], grid_of(t_f)[:, 0]          # [nv, nt, B]
    d_lat, t_lat = grid_of(d_f)[0], grid_of(t_f)[0]                # [nlat, nt, B]
    d_target = jnp.asarray(target_lane, jnp.float32) * lanes.width
    t = _times(params, grid)
    lon, (s_d, s_dd), lon_cost, lon_ok, lon_bits = _longitudinal(v, a, v_lon, t_lon, t, v_target, others,
                                                                 ego_length, params)
    lat, (d_d, d_dd), lat_cost, lat_bits = _lateral(d, d_dot, d_ddot, d_lat, t_lat, t, d_target, others,
                                                    ego_width, params)
    as_lon = lambda x: x[:, None]                                   # [nv, 1, nt, ...]
    as_lat = lambda x: x[None]                                      # [1, nlat, nt, ...]
    yaw_cost, ok = _coupled(((as_lon(s_d), as_lon(s_dd)), [as_lon(w) for w in lon_bits]),
                            ((as_lat(d_d), as_lat(d_dd)), [as_lat(w) for w in lat_bits]), params)
    flat = lambda x: jnp.broadcast_to(x, shape).reshape(v_f.shape)
    cost = flat(as_lon(lon_cost) + as_lat(lat_cost) + yaw_cost)
    ok = flat(ok & as_lon(lon_ok))
    coeffs = lambda c, put: jnp.broadcast_to(put(c), (c.shape[0],) + shape).reshape((c.shape[0],) + v_f.shape)
    return (cost, ok, coeffs(lon, lambda c: c[:, :, None]), coeffs(lat, lambda c: c[:, None]), on_road,
            (v_f, d_f, t_f))


def plan(v, a, d, d_dot, d_ddot, v_target, target_lane, others, ego_length, ego_width, lanes,
         params: LatticeParams, grid: LatticeGrid) -> Plan:
    """Best feasible lattice candidate per environment (see the module docstring).

    Args:
      v, a, d, d_dot, d_ddot: [B] ego Frenet state.
      v_target: [B] the behaviour planner's speed [m/s]; target_lane: [B] int its lane.
      others: ``(ds, d, v, length, width, active)``, each [N, B].
      lanes: the static :class:`~jaxfrenet.sim.road.Lanes`.
    Batches larger than ``grid.chunk`` are planned ``grid.chunk`` environments
    at a time (``lax.map``); the result does not depend on the chunking.
    """
    ego = jnp.broadcast_arrays(*(jnp.asarray(x, jnp.float32) for x in (v, a, d, d_dot, d_ddot, v_target)))
    lane = jnp.broadcast_to(jnp.asarray(target_lane, jnp.int32), ego[0].shape)
    inputs = (tuple(ego), lane, tuple(others))
    run = lambda x: _plan(*x[0][:5], x[0][5], x[1], x[2], ego_length, ego_width, lanes, params, grid)
    size = ego[0].shape[-1] if ego[0].ndim else 1
    if not grid.chunk or ego[0].ndim != 1 or size <= grid.chunk:
        return run(inputs)
    n = -(-size // grid.chunk)
    pad = n * grid.chunk - size

    def split(x):       # [..., B] -> [n, ..., chunk], padded with the last environment
        x = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, pad)], mode="edge")
        return jnp.moveaxis(x.reshape(x.shape[:-1] + (n, grid.chunk)), -2, 0)

    def merge(x):       # [n, ..., chunk] -> [..., B]
        x = jnp.moveaxis(x, 0, -2)
        return x.reshape(x.shape[:-2] + (n * grid.chunk,))[..., :size]

    return jax.tree.map(merge, jax.lax.map(run, jax.tree.map(split, inputs)))


def _plan(v, a, d, d_dot, d_ddot, v_target, target_lane, others, ego_length, ego_width, lanes,
          params: LatticeParams, grid: LatticeGrid) -> Plan:
    cost, ok, lon, lat, on_road, (v_f, d_f, t_f) = _evaluate_grid(
        v, a, d, d_dot, d_ddot, v_target, target_lane, others, ego_length, ego_width, lanes, params, grid)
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
