"""The traffic's side of a tick: leaders, IDM parameters, lane changes (MOBIL), cut-ins; its sensor report.

All arrays keep the environment axis last: traffic fields are ``[N, B]``,
ego fields ``[B]``.  Each function takes the environment's static
:class:`~jaxfrenet.env.presets.Options` first.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxfrenet.env._xla_cpu import materialise, over_vehicles, take_rows
from jaxfrenet.env.presets import Options
from jaxfrenet.env.state import EnvState, TrafficState
from jaxfrenet.sim import counter_rng as crng
from jaxfrenet.sim import lane_order
from jaxfrenet.sim import road as road_lib
from jaxfrenet.sim.idm import IDMParams, leader_gaps
from jaxfrenet.sim.mobil import Follower, Leader, change_from_neighbours, evaluate_lane_change

__all__ = ["traffic_idm", "ego_leader", "LaneLinks", "no_links", "lane_links", "traffic_leaders", "all_pairs_leaders",
           "lane_decisions", "cut_ins", "advance_lane_changes", "perceive"]

_CUT_IN_STREAM = 102


def traffic_idm(traffic: TrafficState, params) -> IDMParams:
    """Each traffic vehicle's IDM parameters [N, B] (its own draw, the shared exponent and braking limit)."""
    return IDMParams(a_max=traffic.a_max, b=traffic.b, time_headway=traffic.time_headway,
                     min_gap=traffic.min_gap, delta=params.traffic_idm_delta,
                     max_decel=params.traffic_max_decel)


def ego_leader(opts: Options, traffic, ds, dd, params):
    """Gap [m] and speed of the ego's leader [B] (reduces the vehicle axis)."""
    hl, hw = opts.half_sums(traffic)
    gaps = leader_gaps(ds, dd, hl, hw, traffic.active, params.lateral_margin)
    gap = over_vehicles(jnp.minimum, gaps)
    v = over_vehicles(jnp.maximum, jnp.where(gaps == gap, traffic.v, -jnp.inf))
    return gap, jnp.where(jnp.isinf(gap), 0.0, v)


class LaneLinks(NamedTuple):
    """Each traffic vehicle's leaders for one RL step (:mod:`~jaxfrenet.sim.lane_order`), [2N, B].

    Row ``i < N`` is vehicle ``i``'s leader in the lane it keeps or enters,
    row ``N + i`` its leader in the lane a running change leaves (``-1``:
    none).  ``half`` is half the summed lengths of the vehicle and that
    leader, m.  The two halves stay stacked, as the tick's gather reads them.
    """

    lead: jnp.ndarray
    half: jnp.ndarray


def no_links(traffic: TrafficState) -> LaneLinks:
    """:class:`LaneLinks` with no leaders (the tick scan's carry before the first tick decides them)."""
    shape = (2 * traffic.s.shape[0],) + traffic.s.shape[1:]
    return LaneLinks(lead=jnp.full(shape, -1, jnp.int32), half=jnp.full(shape, jnp.inf, jnp.float32))


def lane_links(opts: Options, ego, traffic: TrafficState, params, gate=None) -> LaneLinks:
    """Every vehicle's leaders for the coming step, from one search of lane memberships (once per RL step).

    A vehicle is a member of the lane of ``lc_d1`` (where it is or is going)
    and, while a change runs, of the lane of ``lc_d0`` too.  ``gate``: the
    fusion barrier's (:func:`~jaxfrenet.env._xla_cpu.materialise`) between
    the search and the gathers it indexes.
    """
    n = traffic.s.shape[0]
    keys, _ = _lane_order(opts, ego, traffic, params)
    lead = materialise(gate, lambda: _vehicle(lane_order.neighbours(keys, keys, want_behind=False)[0], n))
    (len_l,) = take_rows([traffic.length], jnp.maximum(lead, 0))
    return LaneLinks(lead=lead, half=0.5 * (jnp.concatenate([traffic.length, traffic.length]) + len_l))


def _linked_leaders(opts: Options, traffic: TrafficState, links: LaneLinks):
    """Gap [m] and speed of each vehicle's nearest leader among its :class:`LaneLinks`, [N, B]."""
    n = traffic.s.shape[0]
    s_l, v_l = take_rows([traffic.s, traffic.v], jnp.maximum(links.lead, 0))
    gap = road_lib.delta_s(opts.road, traffic.s, s_l[:n]) - links.half[:n]
    gap = jnp.where(links.lead[:n] >= 0, gap, jnp.inf)
    gap_s = road_lib.delta_s(opts.road, traffic.s, s_l[n:]) - links.half[n:]
    gap_s = jnp.where(links.lead[n:] >= 0, gap_s, jnp.inf)
    return jnp.minimum(gap, gap_s), jnp.where(gap_s < gap, v_l[n:], v_l[:n])


def traffic_leaders(opts: Options, ego, traffic: TrafficState, ds, dd, params, links: LaneLinks | None = None):
    """Gap [m] and speed of each traffic vehicle's leader, the ego included; [N, B].

    Traffic that keeps its lane keeps its order, so its leader among traffic
    is the next slot.  With lane changes, ``leader_search="all_pairs"``
    searches all pairs for the nearest vehicle ahead overlapping laterally,
    and ``"lane_order"`` takes the nearest of the step's :class:`LaneLinks`.
    The ego leads where it is ahead and overlaps laterally.
    """
    hl, hw = opts.half_sums(traffic)
    if opts.lane_order:
        gap_tt, v_tt = _linked_leaders(opts, traffic, links)
    elif opts.lane_changing:
        gap_tt, v_tt = all_pairs_leaders(opts, traffic, params)
    else:
        nxt = lambda x: jnp.concatenate([x[1:], x[-1:]], axis=0)
        gap_tt = road_lib.delta_s(opts.road, traffic.s, nxt(traffic.s)) \
            - 0.5 * (traffic.length + nxt(traffic.length))
        gap_tt = jnp.where(traffic.has_leader, gap_tt, jnp.inf)
        v_tt = nxt(traffic.v)
    # The ego leads vehicle j when it is ahead of j (ds < 0) and overlaps it laterally.
    ego_leads = (ds < 0.0) & (jnp.abs(dd) < hw + params.lateral_margin)
    gap_te = jnp.where(ego_leads, -ds - hl, jnp.inf)
    return jnp.minimum(gap_tt, gap_te), jnp.where(gap_te < gap_tt, ego.v, v_tt)


def all_pairs_leaders(opts: Options, traffic: TrafficState, params):
    """Each traffic vehicle's nearest leader among all the others: gap [m] and speed, [N, B].

    :func:`~jaxfrenet.sim.idm.find_leaders` in the environment-last layout:
    one candidate at a time over every follower and environment, so the
    search is N elementwise passes vectorised over environments (a
    ``vmap`` of the [N, N] search moves the environment axis first, and
    its reductions over a minor axis are several times slower on CPU).
    Ties keep the lower-indexed candidate, as ``argmin`` does.
    """
    n = traffic.s.shape[0]
    best_gap = jnp.full(traffic.s.shape, jnp.inf, jnp.float32)
    best_v = jnp.zeros_like(traffic.v)
    follower = jnp.arange(n)[:, None]
    for j in range(n):
        ds = road_lib.delta_s(opts.road, traffic.s, traffic.s[j])           # candidate j - follower
        valid = traffic.active & traffic.active[j] & (follower != j)
        gap = leader_gaps(ds, traffic.d[j] - traffic.d, 0.5 * (traffic.length + traffic.length[j]),
                          0.5 * (traffic.width + traffic.width[j]), valid, params.lateral_margin)
        closer = gap < best_gap
        best_gap = jnp.where(closer, gap, best_gap)
        best_v = jnp.where(closer, traffic.v[j], best_v)
    return best_gap, best_v


def _lane_order(opts: Options, ego, traffic: TrafficState, params):
    """The keys of every lane membership (:mod:`~jaxfrenet.sim.lane_order`) and the vehicles' positions
    relative to the ego.  Entry ``i < N`` is vehicle ``i`` in the lane of ``lc_d1``, entry ``N + i`` in the
    lane of ``lc_d0`` while its change runs."""
    n = traffic.s.shape[0]
    changing = traffic.active & (traffic.lc_t < params.traffic_lane_change_duration)
    s_rel = road_lib.delta_s(opts.road, ego.s, traffic.s)
    keys = lane_order.entry_keys(jnp.concatenate([_slot(opts, traffic.lc_d1), _slot(opts, traffic.lc_d0)]),
                                 jnp.concatenate([s_rel, s_rel]), jnp.arange(2 * n)[:, None],
                                 jnp.concatenate([traffic.active, changing]))
    return keys, s_rel


def _slot(opts: Options, d):
    return jnp.clip(opts.lanes.index(d) - opts.lanes.min_index, 0, lane_order.NO_LANE - 1)


def _vehicle(entry, n: int):
    """The vehicle an entry id belongs to (``-1`` stays ``-1``)."""
    return jnp.where(entry >= n, entry - n, entry)


def lane_decisions(opts: Options, ego, traffic: TrafficState, params, gate=None):
    """MOBIL for every traffic vehicle not already changing lanes (once per RL step).

    ``leader_search="all_pairs"``: each vehicle's neighbours are the nearest
    vehicles ahead and behind whose boxes overlap its lane laterally (with the
    margin), searched over all vehicles.  ``"lane_order"``: see
    :func:`_lane_order_decisions`.  ``gate`` as :func:`lane_links`.
    """
    if opts.leader_search == "lane_order":
        return _lane_order_decisions(opts, ego, traffic, params, gate)
    return jax.vmap(functools.partial(_mobil_one_env, opts, params=params),
                    in_axes=-1, out_axes=-1)(ego, traffic)


def _mobil_one_env(opts: Options, ego, traffic: TrafficState, *, params):
    n = traffic.s.shape[0]
    append = lambda xs, x: jnp.concatenate([xs, jnp.reshape(jnp.asarray(x, jnp.float32), (1,))])
    # Everyone sees everyone, the ego included (appended as vehicle n).
    s, d, v = append(traffic.s, ego.s), append(traffic.d, ego.d), append(traffic.v, ego.v)
    length = append(traffic.length, opts.ego_length)
    width = append(traffic.width, opts.ego_width)
    v0 = append(traffic.v0, params.v_target)
    idm_all = IDMParams(
        a_max=append(traffic.a_max, params.ego_idm.a_max), b=append(traffic.b, params.ego_idm.b),
        time_headway=append(traffic.time_headway, params.ego_idm.time_headway),
        min_gap=append(traffic.min_gap, params.ego_idm.min_gap),
        delta=params.traffic_idm_delta, max_decel=params.traffic_max_decel)
    active = jnp.concatenate([traffic.active, jnp.ones((1,), bool)])
    ds = road_lib.delta_s(opts.road, s[:n, None], s[None, :])          # [n, n+1]
    valid = active[None, :] & ~jnp.eye(n, n + 1, dtype=bool)
    idm_self = traffic_idm(traffic, params)
    idle = traffic.active & (traffic.lc_t >= params.traffic_lane_change_duration)
    lane = opts.lanes.index(traffic.d)
    rep = lambda x: jnp.broadcast_to(x[None, :], (n, n + 1))
    best_gain = jnp.full((n,), -jnp.inf)
    target = traffic.d
    for direction in (1, -1):
        t_lane = lane + direction
        exists = (t_lane >= opts.lanes.min_index) & (t_lane <= opts.lanes.max_index)
        t_d = opts.lane_centre(t_lane)
        change, gain, _ = evaluate_lane_change(
            ds, rep(d), traffic.d, t_d, traffic.v, rep(v), traffic.length, rep(length),
            traffic.width, rep(width), valid, traffic.v0, rep(v0), idm_self,
            jax.tree.map(lambda p: rep(p) if jnp.ndim(p) else p, idm_all), params.traffic_mobil,
            params.lateral_margin)
        take = change & exists & idle & (gain > best_gain)
        best_gain = jnp.where(take, gain, best_gain)
        target = jnp.where(take, t_d, target)
    starts = target != traffic.d
    return traffic.replace(lc_d0=jnp.where(starts, traffic.d, traffic.lc_d0),
                           lc_d1=jnp.where(starts, target, traffic.lc_d1),
                           lc_t=jnp.where(starts, 0.0, traffic.lc_t))



def _lane_order_decisions(opts: Options, ego, traffic: TrafficState, params, gate=None):
    """MOBIL's decisions with neighbours from the lane order.

    Each vehicle's neighbours come from the lane order: in its own lane the
    next members ahead and behind, in each lane beside it the members either
    side of its position.  A vehicle changing lanes counts in both of its
    lanes.  The ego counts in each lane its box overlaps (with the lateral
    margin), by its actual offsets.
    """
    n = traffic.s.shape[0]
    keys, s_rel = _lane_order(opts, ego, traffic, params)
    lane = opts.lanes.index(traffic.d)
    idle = traffic.active & (traffic.lc_t >= params.traffic_lane_change_duration)
    # Probes: each vehicle's position in the lane to its left (rows :n) and right (rows n:).
    t_lane = jnp.concatenate([lane + 1, lane - 1])
    exists = (t_lane >= opts.lanes.min_index) & (t_lane <= opts.lanes.max_index)
    probes = lane_order.probe_keys(jnp.clip(t_lane - opts.lanes.min_index, 0, lane_order.NO_LANE - 1),
                                   jnp.concatenate([s_rel, s_rel]), exists & jnp.concatenate([idle, idle]))
    # One search answers the vehicles' own entries (their lane) and the probes.
    ahead, behind = materialise(gate, lambda: tuple(
        _vehicle(x, n) for x in lane_order.neighbours(keys, jnp.concatenate([keys[:n], probes]))))
    cur_ahead, cur_behind, t_ahead, t_behind = ahead[:n], behind[:n], ahead[n:], behind[n:]

    twice = lambda x: jnp.concatenate([x, x])
    me = dict(s=traffic.s, length=traffic.length, width=traffic.width)
    me2 = {k: twice(x) for k, x in me.items()}
    t_d = opts.lane_centre(t_lane)
    cur = _neighbours(opts, ego, traffic, me, traffic.d, cur_ahead, cur_behind, params)
    tgt = _neighbours(opts, ego, traffic, me2, t_d, t_ahead, t_behind, params)
    idm_self = traffic_idm(traffic, params)
    rows = lambda x, k: jax.tree.map(lambda y: y[k * n:(k + 1) * n] if jnp.ndim(y) == 2 else y, x)

    def choose():
        best_gain = jnp.full(traffic.s.shape, -jnp.inf)
        target = traffic.d
        for k in range(2):                                        # left, then right: ties keep left
            t_lead, t_fol = rows(tgt[0], k), rows(tgt[1], k)
            change, gain, _ = change_from_neighbours(traffic.v, traffic.v0, traffic.length, idm_self, cur[0],
                                                     t_lead, cur[1], t_fol, params.traffic_mobil)
            take = change & exists[k * n:(k + 1) * n] & idle & (gain > best_gain)
            best_gain = jnp.where(take, gain, best_gain)
            target = jnp.where(take, t_d[k * n:(k + 1) * n], target)
        return target

    # Into a buffer of its own: each of the three fields below would otherwise repeat the evaluation.
    target = materialise(gate, choose)
    starts = target != traffic.d
    return traffic.replace(lc_d0=jnp.where(starts, traffic.d, traffic.lc_d0),
                           lc_d1=jnp.where(starts, target, traffic.lc_d1),
                           lc_t=jnp.where(starts, 0.0, traffic.lc_t))


def _neighbours(opts: Options, ego, traffic: TrafficState, me: dict, lane_d, ahead, behind, params):
    """``(Leader, Follower)`` [Q, B] of vehicles ``me`` (fields s, length, width [Q, B]) in the lane centred
    at ``lane_d``: the traffic members ``ahead`` and ``behind`` (vehicle indices [Q, B], ``-1``: none), or
    the ego where it is nearer on its side."""
    s_a, len_a, v_a = take_rows([traffic.s, traffic.length, traffic.v], jnp.maximum(ahead, 0))
    s_b, len_b, v_b, v0_b, a_max_b, b_b, th_b, s0_b = take_rows(
        [traffic.s, traffic.length, traffic.v, traffic.v0, traffic.a_max, traffic.b, traffic.time_headway,
         traffic.min_gap], jnp.maximum(behind, 0))
    gap_a = jnp.where(ahead >= 0, road_lib.delta_s(opts.road, me["s"], s_a) - 0.5 * (me["length"] + len_a), jnp.inf)
    gap_b = jnp.where(behind >= 0, road_lib.delta_s(opts.road, s_b, me["s"]) - 0.5 * (me["length"] + len_b),
                      jnp.inf)
    ds_e = road_lib.delta_s(opts.road, me["s"], ego.s)
    hl_e = 0.5 * (me["length"] + opts.ego_length)
    overlaps = jnp.abs(ego.d - lane_d) < 0.5 * (me["width"] + opts.ego_width) + params.lateral_margin
    gap_ea = jnp.where(overlaps & (ds_e > 0.0), ds_e - hl_e, jnp.inf)
    gap_eb = jnp.where(overlaps & (ds_e < 0.0), -ds_e - hl_e, jnp.inf)
    ego_leads, ego_follows = gap_ea < gap_a, gap_eb < gap_b
    lead = Leader(jnp.minimum(gap_a, gap_ea), jnp.where(ego_leads, ego.v, v_a))
    pick = lambda mine, ego_value: jnp.where(ego_follows, ego_value, mine)
    ego_idm = params.ego_idm
    fol_idm = traffic_idm(traffic, params).replace(
        a_max=pick(a_max_b, ego_idm.a_max), b=pick(b_b, ego_idm.b), time_headway=pick(th_b, ego_idm.time_headway),
        min_gap=pick(s0_b, ego_idm.min_gap))
    fol = Follower(gap=jnp.minimum(gap_b, gap_eb), v=pick(v_b, ego.v), v0=pick(v0_b, params.v_target),
                   idm=fol_idm, present=(behind >= 0) | ego_follows)
    return lead, fol


def cut_ins(opts: Options, ego, traffic: TrafficState, params, seed, gate=None):
    """Starts cut-ins (once per RL step): with probability ``1 - exp(-cut_in_rate * step time)`` the
    nearest car in a lane next to the ego's whose bumper gap ahead of the ego lies in
    ``[cut_in_gap_min, cut_in_gap_max]``, and which is not changing lanes, steers into the ego's lane.
    It changes lanes as MOBIL's do, over ``traffic_lane_change_duration``, without MOBIL's safety check.
    ``gate``: the fusion barrier's (:func:`~jaxfrenet.env._xla_cpu.materialise`) around the choice.
    """
    n_env = ego.s.shape[-1]
    lane_e = opts.lanes.index(ego.d)

    def starts():
        ds, _ = opts.offsets(ego, traffic)
        hl, _ = opts.half_sums(traffic)
        gap = ds - hl                                                    # [N, B], > 0 ahead of the ego
        beside = jnp.abs(opts.lanes.index(traffic.d) - lane_e) == 1
        idle = traffic.active & (traffic.lc_t >= params.traffic_lane_change_duration)
        able = idle & beside & (gap >= params.cut_in_gap_min) & (gap <= params.cut_in_gap_max)
        nearest = over_vehicles(jnp.minimum, jnp.where(able, gap, jnp.inf))
        chosen = able & (gap == nearest)
        chosen = chosen & (jnp.cumsum(chosen.astype(jnp.int32), axis=0) == 1)   # one car on a tie
        p = 1.0 - jnp.exp(-params.cut_in_rate * params.dt * opts.ticks_per_step)
        fire = crng.uniform(seed, (n_env,), _CUT_IN_STREAM) < p
        return chosen & fire

    # Into a buffer of its own: each of the three fields below would otherwise repeat the search.
    start = materialise(gate, starts)
    return traffic.replace(lc_d0=jnp.where(start, traffic.d, traffic.lc_d0),
                           lc_d1=jnp.where(start, opts.lane_centre(lane_e), traffic.lc_d1),
                           lc_t=jnp.where(start, 0.0, traffic.lc_t))


def advance_lane_changes(traffic: TrafficState, dt, duration):
    """One tick of every running lane change: ``d`` follows a quintic blend from ``lc_d0`` to ``lc_d1``."""
    t = traffic.lc_t + dt
    tau = jnp.clip(t / duration, 0.0, 1.0)
    blend = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))   # quintic with zero end rates
    d = traffic.lc_d0 + (traffic.lc_d1 - traffic.lc_d0) * blend
    running = traffic.lc_t < duration
    return traffic.replace(d=jnp.where(running, d, traffic.d), lc_t=t)


def perceive(opts: Options, state: EnvState, key, params) -> TrafficState:
    """What a sensor reports of the traffic: :meth:`~jaxfrenet.env.highway.HighwayEnv.perceive`."""
    tr = state.traffic
    s, d, v = (state.sensed[0], state.sensed[1], state.sensed[2]) if opts.sensor_latency else (tr.s, tr.d, tr.v)
    noise = jax.random.normal(key, (3,) + s.shape, jnp.float32)
    seen = tr.active & (jnp.abs(road_lib.delta_s(opts.road, state.ego.s, s)) <= params.sensing_range)
    return tr.replace(
        s=road_lib.wrap_s(opts.road, s + params.obs_noise * params.sensing_range * noise[0]),
        d=d + params.obs_noise * 2.0 * opts.lanes.width * noise[1],
        v=jnp.maximum(v + params.obs_noise * params.v_max * noise[2], 0.0), active=seen)
