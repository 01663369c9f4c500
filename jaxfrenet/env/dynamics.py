"""The step proper (without auto-reset): plan, traffic decisions, the tick scan, observation rows, reward.

One RL step plans from the ego's actual state (:mod:`~jaxfrenet.env.actions`),
lets traffic decide its lane changes and cut-ins (:mod:`~jaxfrenet.env.traffic`),
then scans ``ticks_per_step`` ticks of ``dt``: the ego drives its plan (or a
tracked car follows it), the traffic follows the IDM, and one
ego-versus-traffic pass per tick serves the collision check, the ego's
leader and TTC and the observation rows.  The world freezes at the tick that
ends the episode.  Every function takes the environment's static
:class:`~jaxfrenet.env.presets.Options` first; arrays keep the environment
axis last (the history's first).
"""
from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxfrenet.env import actions
from jaxfrenet.env import traffic as traffic_lib
from jaxfrenet.env._xla_cpu import batch_first, materialise, over_vehicles, take_static
from jaxfrenet.env.presets import Options
from jaxfrenet.env.state import EgoState, EnvState, TrafficState
from jaxfrenet.sim import counter_rng as crng
from jaxfrenet.sim import road as road_lib
from jaxfrenet.sim.collision import time_to_collision
from jaxfrenet.sim.idm import idm_acceleration
from jaxfrenet.sim.polynomials import polyval
from jaxfrenet.sim.vehicle import Reference, initial_body, track_tick

__all__ = ["Carry", "step", "tick", "traffic_decisions", "new_state", "fresh_episodes", "observe"]

# Below this longitudinal speed [m/s] the heading of the velocity is taken
# against this speed instead, so the yaw rate of a (nearly) stopped car stays finite.
_YAW_SPEED_FLOOR = 1.0


class Carry(NamedTuple):
    """The tick scan's carry."""

    ego: EgoState
    traffic: TrafficState
    ds: jnp.ndarray          # [N, B] traffic s - ego s, wrapped
    dd: jnp.ndarray          # [N, B] traffic d - ego d
    lead_gap: jnp.ndarray    # [B] ego's leader gap, m (inf if none)
    lead_v: jnp.ndarray      # [B] ego's leader speed
    alive: jnp.ndarray       # [B] bool, episode still running
    collided: jnp.ndarray
    offroad: jnp.ndarray
    finished: jnp.ndarray
    ticks: jnp.ndarray       # int32 scalar, ticks run (never batched: the gate of materialise)
    sensed: Any = None       # sensor_latency > 0: [3, N, B] traffic (s, d, v) sensor_latency ticks before the end
    links: Any = None        # lane changes: the step's traffic_lib.LaneLinks


def step(opts: Options, key, state: EnvState, action, params):
    """One RL step without auto-reset.

    Returns ``(obs, state, reward, terminated, truncated, info, gate)``; ``gate``
    is the materialisation gate (see :func:`~jaxfrenet.env._xla_cpu.materialise`).
    """
    ego0, traffic = state.ego, state.traffic
    ego, request, illegal, invalid = actions.plan(opts, ego0, traffic, action, params)
    seed = crng.seed_from_key(key)
    in_scan = opts.lane_order
    if not in_scan and opts.traffic_lane_changes:
        traffic = traffic_lib.lane_decisions(opts, ego, traffic, params)
    if not in_scan and opts.cut_ins:
        traffic = traffic_lib.cut_ins(opts, ego, traffic, params, seed)
    ds, dd = opts.offsets(ego, traffic)
    lead_gap, lead_v = traffic_lib.ego_leader(opts, traffic, ds, dd, params)
    n_env = ego.s.shape[-1]
    false = jnp.zeros((n_env,), bool)
    sensed = jnp.stack([traffic.s, traffic.d, traffic.v]) if opts.sensor_latency else None
    links = traffic_lib.no_links(traffic) if in_scan else None
    carry = Carry(ego, traffic, ds, dd, lead_gap, lead_v, ~false, false, false, false, jnp.int32(0), sensed, links)
    carry, (seen, ticks) = jax.lax.scan(
        functools.partial(tick, opts, params=params, seed=seed), carry, None, length=opts.ticks_per_step)
    ego, traffic = carry.ego, carry.traffic
    gate = carry.ticks > 0

    seen = jax.tree.map(lambda x: take_static(x, opts.row_ticks), seen)
    rows = materialise(gate, lambda: opts.preset.rows(opts, seen, traffic, params, seed, gate))
    rows = batch_first(gate, rows)                                        # [B, t, F]
    history = _push_history(opts, state.history, rows)
    lane = opts.lanes.index(ego.d)
    reward, terms, lane_changed = opts.preset.reward(ego0.v, ego.v, lane, state.lane, request, illegal,
                                                     carry.collided, carry.offroad, params)
    terminated = carry.collided | carry.offroad | carry.finished
    n_steps = state.step + 1
    truncated = (n_steps >= params.max_steps) & ~terminated
    episode_return = state.episode_return + reward
    next_state = EnvState(ego=ego, traffic=traffic, history=history, step=n_steps,
                          episode_return=episode_return, lane=lane, sensed=carry.sensed)
    info = {
        "episode_done": terminated | truncated,
        "episode_return": episode_return,
        "episode_length": n_steps,
        "success": carry.finished,
        "collision": carry.collided,
        "offroad": carry.offroad,
        "distance": ego.distance,
        "invalid_action": invalid,
        "illegal_lane_change": illegal,
        "reward_terms": terms,
        "lane_changed": lane_changed,
        "ticks": materialise(gate, lambda: jax.tree.map(lambda x: x.T, ticks)),
    }
    return observe(opts, history), next_state, reward, terminated, truncated, info, gate


def tick(opts: Options, carry: Carry, _, *, params, seed=None):
    """One simulator tick of ``dt``: motion, lane changes, the ego-versus-traffic pass, episode end.

    With ``leader_search="lane_order"``, the first tick of a step first lets
    traffic decide its lane changes (:func:`traffic_decisions`).
    """
    if opts.lane_order:
        # Only what the decisions change goes through the branch.
        keep = lambda c: (c.traffic.lc_d0, c.traffic.lc_d1, c.traffic.lc_t, c.links)
        lc_d0, lc_d1, lc_t, links = jax.lax.cond(
            carry.ticks == 0, lambda c: keep(traffic_decisions(opts, c, params=params, seed=seed)), keep, carry)
        carry = carry._replace(traffic=carry.traffic.replace(lc_d0=lc_d0, lc_d1=lc_d1, lc_t=lc_t), links=links)
    ego, traffic = carry.ego, carry.traffic
    dt = params.dt
    # The motion is materialised once: its long chain of cheap ops would
    # otherwise be duplicated into each of the reductions below.
    gate = carry.ticks >= 0
    ego_fields, speed, yaw_rate, jerk, traffic_fields = materialise(gate, lambda: _move(opts, carry, params))
    new_ego = ego.replace(**ego_fields)
    new_traffic = traffic.replace(**traffic_fields)
    s_e, d_e, v_e, a1, d_ddot = (ego_fields[k] for k in ("s", "d", "v", "a", "d_ddot"))
    if opts.lane_changing:
        new_traffic = traffic_lib.advance_lane_changes(new_traffic, dt, params.traffic_lane_change_duration)
    # --- one ego-versus-traffic pass on the new state -----------------------------
    ds, dd = opts.offsets(new_ego, new_traffic)
    hl, hw = opts.half_sums(new_traffic)
    hit = over_vehicles(jnp.logical_or, new_traffic.active & (jnp.abs(ds) < hl) & (jnp.abs(dd) < hw))
    lead_gap, lead_v = traffic_lib.ego_leader(opts, new_traffic, ds, dd, params)
    if opts.preset.offroad_terminates:
        right_edge, left_edge = opts.lanes.edges
        off = (d_e - 0.5 * opts.ego_width < right_edge) | (d_e + 0.5 * opts.ego_width > left_edge)
    else:
        off = jnp.zeros_like(hit)
    arrived = new_ego.distance >= params.episode_distance
    # --- freeze the world once the episode has ended --------------------------------
    alive = carry.alive
    keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(alive, n, o), new, old)
    nxt = Carry(
        ego=keep(new_ego, ego), traffic=keep(new_traffic, traffic),
        ds=keep(ds, carry.ds), dd=keep(dd, carry.dd),
        lead_gap=keep(lead_gap, carry.lead_gap), lead_v=keep(lead_v, carry.lead_v),
        alive=alive & ~(hit | off | arrived),
        collided=carry.collided | (alive & hit),
        offroad=carry.offroad | (alive & off & ~hit),
        finished=carry.finished | (alive & arrived & ~hit & ~off),
        ticks=carry.ticks + 1, sensed=carry.sensed, links=carry.links)
    if opts.sensor_latency and opts.sensor_latency < opts.ticks_per_step:
        # A branch on the (unbatched) counter: the snapshot is written at its one tick, not selected at all.
        nxt = nxt._replace(sensed=jax.lax.cond(
            carry.ticks == opts.ticks_per_step - opts.sensor_latency - 1,
            lambda: jnp.stack([nxt.traffic.s, nxt.traffic.d, nxt.traffic.v]), lambda: carry.sensed))
    seen = (nxt.ds, nxt.dd, nxt.ego.d, nxt.ego.v, nxt.ego.distance)
    ticks = {
        "alive": alive,
        "speed": speed,
        "accel": jnp.hypot(a1, d_ddot),
        "jerk": jerk,
        "yaw_rate": yaw_rate,
        "ttc": time_to_collision(lead_gap, v_e, lead_v),
        "lead_gap": lead_gap,
        "s": s_e,
        "d": d_e,
    }
    return nxt, (seen, ticks)


def traffic_decisions(opts: Options, carry: Carry, *, params, seed):
    """The traffic's decisions of an RL step, at its first tick: MOBIL lane changes, cut-ins, and each
    vehicle's leaders for the step (:func:`~jaxfrenet.env.traffic.lane_links`).

    They run inside the tick scan, under a ``lax.cond`` on its counter, for
    the counter's sake: it is the gate of the fusion barriers these
    searches need (:func:`~jaxfrenet.env._xla_cpu.materialise`).  Decisions
    change only the lane-change fields, so the tick's offsets, computed
    before them, stand.
    """
    gate = carry.ticks >= 0
    ego, traffic = carry.ego, carry.traffic
    if opts.traffic_lane_changes:
        traffic = traffic_lib.lane_decisions(opts, ego, traffic, params, gate)
    if opts.cut_ins:
        traffic = traffic_lib.cut_ins(opts, ego, traffic, params, seed, gate)
    return carry._replace(traffic=traffic, links=traffic_lib.lane_links(opts, ego, traffic, params, gate))


def _move(opts: Options, carry: Carry, params):
    """Accelerations from the state at the start of a tick, then one tick of motion.

    Returns the egos' new fields, the traffic's new ``(s, v, a)``, and the
    egos' yaw rate and jerk over the tick.
    """
    ego, traffic = carry.ego, carry.traffic
    dt = params.dt
    gap, v_lead = traffic_lib.traffic_leaders(opts, ego, traffic, carry.ds, carry.dd, params, carry.links)
    a_tr = idm_acceleration(traffic.v, traffic.v0, gap, v_lead, traffic_lib.traffic_idm(traffic, params))
    v_t, ds_t, _ = _ballistic(traffic.v, a_tr, dt)
    traffic_fields = dict(s=road_lib.wrap_s(opts.road, traffic.s + ds_t), v=v_t,
                          a=jnp.where(v_t > 0.0, a_tr, 0.0))
    if opts.tracking == "controller":
        return _move_tracked(opts, carry, params) + (traffic_fields,)
    t1 = ego.plan_t + dt
    if opts.plans_speed:
        a1 = jnp.clip(polyval(ego.lon_coeffs, t1, 2, axis=0), -params.ego_b_max, params.ego_a_max)
        a_mean = 0.5 * (ego.a + a1)       # trapezoid: exact for a linear a(t)
    else:
        a1 = jnp.clip(idm_acceleration(ego.v, params.v_target, carry.lead_gap, carry.lead_v,
                                       params.ego_idm), -params.ego_b_max, params.ego_a_max)
        a_mean = a1
    # Ballistic integration, stopping exactly at v = 0.
    v_e, ds_e, stopped = _ballistic(ego.v, a_mean, dt)
    a1 = jnp.where(stopped, 0.0, a1)
    tl = jnp.minimum(t1, ego.plan_T)
    d_e = polyval(ego.lat_coeffs, tl, 0, axis=0)
    d_dot = polyval(ego.lat_coeffs, tl, 1, axis=0)
    d_ddot = polyval(ego.lat_coeffs, tl, 2, axis=0)
    s_e = road_lib.wrap_s(opts.road, ego.s + ds_e)
    _, _, theta_r, kappa = road_lib.pose(opts.road, s_e)
    yaw = theta_r + jnp.arctan2(d_dot, jnp.maximum(v_e * (1.0 - kappa * d_e), _YAW_SPEED_FLOOR))
    yaw_rate = (jnp.mod(yaw - ego.yaw + jnp.pi, 2 * jnp.pi) - jnp.pi) / dt
    jerk = jnp.hypot((a1 - ego.a) / dt, (d_ddot - ego.d_ddot) / dt)
    ego_fields = dict(s=s_e, d=d_e, v=v_e, a=a1, d_dot=d_dot, d_ddot=d_ddot, yaw=yaw, plan_t=t1,
                      distance=ego.distance + ds_e)
    return ego_fields, v_e, yaw_rate, jerk, traffic_fields


def _move_tracked(opts: Options, carry: Carry, params):
    """The ego's tick with ``tracking="controller"``: the controller follows the plan, the bicycle moves.

    The Frenet accelerations (``a``, ``d_ddot``), what the next plan starts
    from and what Comfort scores, are the motion's: finite differences of
    its rates over the tick.  Returns ``(ego_fields, speed, yaw_rate, jerk)``.
    """
    ego, dt = carry.ego, params.dt
    t0 = ego.plan_t
    tl = jnp.minimum(t0, ego.plan_T)
    d_ref = [polyval(ego.lat_coeffs, tl, k, axis=0) for k in range(3)]
    if opts.plans_speed:
        within = t0 < ego.plan_T
        ref_v = polyval(ego.lon_coeffs, tl, 1, axis=0)
        ref_a = jnp.where(within, polyval(ego.lon_coeffs, tl, 2, axis=0), 0.0)
        tracker, command = params.tracker, 0.0
    else:       # the lane-level modes' speed comes from the IDM cruise control, as a command
        ref_v, ref_a = ego.v, jnp.zeros_like(ego.v)
        tracker = params.tracker
        command = idm_acceleration(ego.v, params.v_target, carry.lead_gap, carry.lead_v, params.ego_idm)
    ref = Reference(s_dot=ref_v, s_ddot=ref_a, d=d_ref[0], d_dot=d_ref[1], d_ddot=d_ref[2])
    kappa = road_lib.curvature(opts.road, ego.s)
    ds_e, d_e, body, s_dot, d_dot, yaw_rate = track_tick(
        ego.d, ego.v, ego.d_dot, ego.body, kappa, ref, command, params.vehicle, tracker,
        params.ego_a_max, params.ego_b_max, dt)
    a1 = (s_dot - ego.v) / dt
    d_ddot = (d_dot - ego.d_dot) / dt
    s_e = road_lib.wrap_s(opts.road, ego.s + ds_e)
    _, _, theta_r, _ = road_lib.pose(opts.road, s_e)
    jerk = jnp.hypot((a1 - ego.a) / dt, (d_ddot - ego.d_ddot) / dt)
    ego_fields = dict(s=s_e, d=d_e, v=s_dot, a=a1, d_dot=d_dot, d_ddot=d_ddot, yaw=theta_r + body.psi,
                      plan_t=t0 + dt, distance=ego.distance + ds_e, body=body)
    return ego_fields, body.speed, yaw_rate, jerk


def _ballistic(v, a, dt):
    """Constant-acceleration update that stops at v = 0 instead of reversing.

    Returns ``(v_new, distance, stopped)``.
    """
    v_free = v + a * dt
    stopped = v_free < 0.0
    dist_free = v * dt + 0.5 * a * dt * dt
    dist_stop = -0.5 * v * v / jnp.where(stopped, a, -1.0)
    return jnp.maximum(v_free, 0.0), jnp.where(stopped, dist_stop, dist_free), stopped


# ---------------------------------------------------------------------- episodes and history
def fresh_episodes(opts: Options, key, params, num_envs: int):
    """New scenarios ``(ego, traffic, seed)`` for ``num_envs`` environments."""
    seed = crng.seed_from_key(key)
    ego, traffic = opts.preset.scenario(seed, num_envs, params, opts.road, opts.lanes, opts.max_vehicles,
                                        opts.ego_length)
    return ego, traffic, seed


def new_state(opts: Options, fresh, params, gate=None, generated: bool = False) -> EnvState:
    """The state of new episodes ``fresh = (ego, traffic, seed)``; their history repeats the first tick's row.

    ``generated``: static; ``fresh`` comes from :func:`fresh_episodes`, in the scenario generator's layout.
    """
    ego, traffic, seed = fresh
    num_envs = ego.s.shape[-1]
    if opts.tracking == "controller" and ego.body is None:
        ego = ego.replace(body=initial_body(ego.v, road_lib.curvature(opts.road, ego.s), params.vehicle))
    elif opts.tracking == "ideal":
        ego = ego.replace(body=None)
    ds, dd = opts.offsets(ego, traffic)
    seen = (ds[None], dd[None], ego.d[None], ego.v[None], ego.distance[None])
    rows = lambda: opts.preset.rows(opts, seen, traffic, params, seed, gate, generated)
    row = batch_first(gate, materialise(gate, rows))
    history = jnp.broadcast_to(row, (num_envs, opts.stored_rows, opts.preset.num_features))
    sensed = jnp.stack([traffic.s, traffic.d, traffic.v]) if opts.sensor_latency else None
    return EnvState(ego=ego, traffic=traffic, history=history,
                    step=jnp.zeros((num_envs,), jnp.int32),
                    episode_return=jnp.zeros((num_envs,), jnp.float32), lane=opts.lanes.index(ego.d),
                    sensed=sensed)


def _push_history(opts: Options, history, rows):
    """Appends rows [B, t, F] to the history [B, stored, F] (oldest first)."""
    t = rows.shape[1]
    if t >= opts.stored_rows:
        return rows[:, -opts.stored_rows:]
    return jnp.concatenate([history[:, t:], rows], axis=1)


def observe(opts: Options, history):
    """The observation [B, rows, F] shown for a history."""
    if opts.stored_rows == len(opts.preset.obs_rows):
        return history
    return jnp.stack([history[:, i] for i in opts.preset.obs_rows], axis=1)
