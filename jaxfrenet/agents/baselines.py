"""The paper's Safe and Agile baselines: IDM + MOBIL behaviour planning, lattice local planning.

Each step the behaviour planner picks

* a target speed: the IDM's acceleration towards ``v0`` behind the current
  leader, integrated over ``lookahead`` seconds (``v + a_IDM * lookahead``,
  clipped to ``[0, v0]``);
* a target lane: MOBIL over the lanes to the left and right (the better
  change whose incentive beats the threshold and which is safe for the new
  follower; otherwise keep the lane);

and the lattice planner (:mod:`jaxfrenet.sim.planner`) turns them into the
best feasible ``(v_f, d_f, t_f)``.  That end state *is* an action of the
``paper`` preset's continuous mode, so a baseline is a policy
``act(state, key) -> action [B, 3]``, which the environment then drives
exactly as it drives an RL agent.

What a baseline sees of the traffic is its ``perception``: ``"exact"`` (the
environment's state: an oracle no real car has) or ``"sensor"``
(:meth:`~jaxfrenet.env.highway.HighwayEnv.perceive`: the learner's noise
level and range, and the env's ``sensor_latency``).

The paper tuned the two styles "by trial and error" and gives no values.
Ours (:func:`safe`, :func:`agile`) follow one idea each:

============================  ===============  ===============
                              safe             agile
============================  ===============  ===============
IDM time headway / min gap    2.0 s / 4 m      0.8 s / 2 m
IDM a_max / b                 1.0 / 1.5        2.5 / 3.0
MOBIL politeness / threshold  0.5 / 0.3        0.0 / 0.05
MOBIL b_safe                  1.5 m/s^2        4.0 m/s^2
lattice safety margin         1.0 m            0.3 m
cost: offset/speed/acc/jerk/  1/0.5/0.5/0.5/3  1/2/0.05/0.05/0.3
yaw rate weights
============================  ===============  ===============

i.e. the safe driver keeps long gaps, changes lanes only for a clear gain
without bothering anyone, and prefers gentle trajectories; the agile driver
tailgates, changes lanes for any gain, and prefers reaching its speed.
"""
from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from jaxfrenet.sim import road as road_lib
from jaxfrenet.sim.idm import IDMParams, idm_acceleration, leader_gaps
from jaxfrenet.sim.mobil import MOBILParams, evaluate_lane_change
from jaxfrenet.sim.planner import LatticeGrid, LatticeParams, Plan, plan

__all__ = ["BaselineParams", "safe", "agile", "STYLES", "PERCEPTION", "behaviour", "make_policy", "plan_for"]


@struct.dataclass
class BaselineParams:
    """One driving style.  ``grid`` is static (the lattice's sizes)."""

    v0: float = 13.89                       # m/s desired speed (the env's target speed)
    lookahead: float = 1.0                  # s, IDM speed target horizon
    idm: IDMParams = struct.field(default_factory=IDMParams)
    mobil: MOBILParams = struct.field(default_factory=MOBILParams)
    lattice: LatticeParams = struct.field(default_factory=LatticeParams)
    grid: LatticeGrid = struct.field(pytree_node=False, default=LatticeGrid())


def safe() -> BaselineParams:
    return BaselineParams(
        idm=IDMParams(a_max=1.0, b=1.5, time_headway=2.0, min_gap=4.0),
        mobil=MOBILParams(politeness=0.5, threshold=0.3, b_safe=1.5),
        lattice=LatticeParams(safety_margin=1.0, w_offset=1.0, w_speed=0.5, w_accel=0.5, w_jerk=0.5,
                              w_yaw_rate=3.0))


def agile() -> BaselineParams:
    return BaselineParams(
        idm=IDMParams(a_max=2.5, b=3.0, time_headway=0.8, min_gap=2.0),
        mobil=MOBILParams(politeness=0.0, threshold=0.05, b_safe=4.0),
        lattice=LatticeParams(safety_margin=0.3, w_offset=1.0, w_speed=2.0, w_accel=0.05, w_jerk=0.05,
                              w_yaw_rate=0.3))


STYLES = {"safe": safe, "agile": agile}
PERCEPTION = ("exact", "sensor")


def behaviour(env, state, params: BaselineParams):
    """The behaviour planner: ``(v_target [B], target_lane [B] int32)`` for a batched env state."""
    ego, tr = state.ego, state.traffic
    lanes = env.lanes
    ds = road_lib.delta_s(env.road, ego.s, tr.s)                       # [N, B]
    dd = tr.d - ego.d
    hl = 0.5 * (tr.length + env.ego_length)
    hw = 0.5 * (tr.width + env.ego_width)
    gaps = leader_gaps(ds, dd, hl, hw, tr.active)
    gap = jnp.min(gaps, axis=0)
    v_lead = jnp.max(jnp.where(gaps == gap, tr.v, -jnp.inf), axis=0)
    v_lead = jnp.where(jnp.isinf(gap), 0.0, v_lead)
    a = idm_acceleration(ego.v, params.v0, gap, v_lead, params.idm)
    v_target = jnp.clip(ego.v + a * params.lookahead, 0.0, params.v0)

    lane = jnp.clip(lanes.index(ego.d), lanes.min_index, lanes.max_index)
    # MOBIL works on [..., N] arrays: environments first, the other vehicles last.
    T = lambda x: jnp.swapaxes(x, 0, 1)
    traffic_idm = IDMParams(a_max=T(tr.a_max), b=T(tr.b), time_headway=T(tr.time_headway),
                            min_gap=T(tr.min_gap))
    best_gain = jnp.full(ego.s.shape, -jnp.inf)
    target = lane
    for direction in (1, -1):
        t_lane = lane + direction
        exists = (t_lane >= lanes.min_index) & (t_lane <= lanes.max_index)
        change, gain, _ = evaluate_lane_change(
            T(ds), T(tr.d), ego.d, t_lane.astype(jnp.float32) * lanes.width, ego.v, T(tr.v),
            jnp.full_like(ego.s, env.ego_length), T(tr.length), jnp.full_like(ego.s, env.ego_width),
            T(tr.width), T(tr.active), jnp.full_like(ego.s, params.v0), T(tr.v0), params.idm,
            traffic_idm, params.mobil)
        take = change & exists & (gain > best_gain)
        best_gain = jnp.where(take, gain, best_gain)
        target = jnp.where(take, t_lane, target)
    return v_target, target.astype(jnp.int32)


def plan_for(env, state, params: BaselineParams, v_target, target_lane) -> Plan:
    """The lattice plan of every environment towards the given targets."""
    ego, tr = state.ego, state.traffic
    ds = road_lib.delta_s(env.road, ego.s, tr.s)
    others = (ds, tr.d, tr.v, tr.length, tr.width, tr.active)
    return plan(ego.v, ego.a, ego.d, ego.d_dot, ego.d_ddot, v_target, target_lane, others,
                env.ego_length, env.ego_width, env.lanes, params.lattice, params.grid)


def to_action(env_params, chosen: Plan):
    """The paper preset's continuous action [B, 3] for a plan's end state."""
    unlerp = lambda x, lo, hi: jnp.clip(2.0 * (x - lo) / (hi - lo) - 1.0, -1.0, 1.0)
    return jnp.stack([unlerp(chosen.v_f, env_params.v_f_min, env_params.v_f_max),
                      unlerp(chosen.d_f, env_params.d_f_min, env_params.d_f_max),
                      unlerp(chosen.t_f, env_params.t_f_min, env_params.t_f_max)], axis=-1)


def make_policy(env, env_params, params: BaselineParams | str, perception: str = "exact"):
    """``act(state, key) -> action [B, 3]`` driving the ``paper`` preset's continuous mode.

    ``params`` is a :class:`BaselineParams` or a style name (``"safe"``, ``"agile"``).
    ``perception``: ``"exact"`` plans on the true traffic; ``"sensor"`` on
    ``env.perceive(state, key, env_params)``, with the noise drawn from ``key``.
    """
    if perception not in PERCEPTION:
        raise ValueError(f"unknown perception {perception!r}; choose one of {PERCEPTION}")
    if isinstance(params, str):
        if params not in STYLES:
            raise ValueError(f"unknown baseline style {params!r}; choose one of {sorted(STYLES)}")
        params = STYLES[params]()
    if not env.action_is_trajectory:
        raise ValueError("the baselines drive trajectory actions (v_f, d_f, t_f), the paper preset's continuous "
                         f"mode; got preset={env.preset!r}, action_mode={env.action_mode!r}")
    if params.v0 != float(env_params.v_target):
        params = params.replace(v0=float(env_params.v_target))

    def act(state, key=None):
        if perception == "sensor":
            if key is None:
                raise ValueError("perception='sensor' draws the sensor's noise: act(state, key) needs a key")
            state = state.replace(traffic=env.perceive(state, key, env_params))
        v_target, lane = behaviour(env, state, params)
        return to_action(env_params, plan_for(env, state, params, v_target, lane))

    return act


__all__ += ["to_action"]
