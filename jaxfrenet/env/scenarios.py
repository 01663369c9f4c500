"""Scenario generators: the initial ego and traffic of a batch of episodes.

All generators are batched with the environment axis **last** (ego fields
``[B]``, traffic ``[N, B]``) and draw from :mod:`jaxfrenet.sim.counter_rng`
seeded by the caller's key.

**The traffic layout invariant.** Traffic is stored sorted by lane, then by
position along the road (rear to front), with each lane's active vehicles in
consecutive slots.  Traffic that keeps its lane cannot overtake within it, so
the order holds for the whole episode and a vehicle's leader among traffic is
simply the next slot (``has_leader``).  :func:`make_traffic` sorts arbitrary
hand-built traffic into this layout.

``paper_scenario`` (ours, following SPEC §3):
  * the ego starts anywhere on the loop, in a random lane, at a speed drawn
    from ``[ego_v_init_min, ego_v_init_max]``;
  * a traffic density ``rho ~ U(density_min, density_max)`` per episode; each of
    the ``max_vehicles // lanes`` slots of a lane holds a vehicle with
    probability ``rho``;
  * a lane's vehicles are spread evenly over the spawn window
    ``[-spawn_behind, +spawn_ahead]`` around the ego, each jittered by up to
    ``+-spawn_jitter / 2`` of its share, skipping a clear zone around the ego
    (``spawn_clear_behind`` / ``spawn_clear_ahead`` in its lane, one car length
    + 5 m elsewhere): vehicles ahead and behind, never overlapping, at least
    ``(1 - spawn_jitter) x free window / vehicles`` apart;
  * each lane has a base speed ``~ U(lane_speed_min, lane_speed_max)`` (slow
    and fast lanes); a vehicle's desired speed is its lane's speed plus
    ``U(-speed_jitter, speed_jitter)``, times its type's speed factor, and it
    starts at that speed;
  * types (car / van / truck) come from the :class:`~jaxfrenet.env.state.VehiclePool`.

``reference_scenario`` (the released code, PAPER_CODE.md §1.3): the ego at
rest in a random lane; ``max_vehicles`` (12) vehicles at rest on a uniformly
random subset of the 44 cells 20, 30, ..., 120 m ahead x 4 lanes, desired
speeds ``U(8.33, 11.11)``, one vehicle type.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxfrenet.env.state import EgoState, TrafficState
from jaxfrenet.sim import counter_rng as crng
from jaxfrenet.sim import road as road_lib
from jaxfrenet.sim.polynomials import quartic_coefficients, quintic_coefficients

__all__ = ["paper_scenario", "reference_scenario", "make_ego", "make_traffic", "padded_traffic", "REFERENCE_COLUMNS",
           "TEST_SET_SEED", "TEST_SET_SIZE", "test_set_key", "VALIDATION_SET_SEED",
           "validation_set_key", "DEVELOPMENT_SET_SEED", "development_set_key", "SCENARIO_SEEDS",
           "scenario_seed", "scenario_set_key", "CaseStudy", "CASE_STUDIES", "case_study_state"]

REFERENCE_COLUMNS = 11   # the code's cells idx 16..59: columns 4..14, 20..120 m ahead


def make_ego(road, s, d, v, lane) -> EgoState:
    """Egos driving straight at constant speed ``v`` in ``lane``; all args [B]."""
    f = lambda x: jnp.asarray(x, jnp.float32)
    s = road_lib.wrap_s(road, f(s))
    d, v = jnp.broadcast_to(f(d), s.shape), jnp.broadcast_to(f(v), s.shape)
    zero = jnp.zeros_like(s)
    one = jnp.ones_like(s)
    _, _, theta, _ = road_lib.pose(road, s)
    return EgoState(
        s=s, d=d, v=v, a=zero, d_dot=zero, d_ddot=zero, yaw=theta,
        lon_coeffs=quartic_coefficients(0.0, v, 0.0, v, 0.0, one, axis=0),
        lat_coeffs=quintic_coefficients(d, 0.0, 0.0, d, 0.0, 0.0, one, axis=0),
        plan_t=zero, plan_T=one, target_lane=jnp.broadcast_to(jnp.asarray(lane, jnp.int32), s.shape),
        distance=zero)


def _lane_block_order(lane, rel, active, lanes, per_lane: int, num_slots: int):
    """Host-side slot assignment for the lane-block layout: [num_slots, B] source indices.

    Returns ``(order, filled)``: for each slot, which input vehicle goes there
    (an arbitrary inactive one when the slot stays empty) and whether it is filled.
    """
    lane, rel, active = (np.asarray(x) for x in (lane, rel, active))
    n, num_envs = lane.shape
    order = np.zeros((num_slots, num_envs), np.int64)
    filled = np.zeros((num_slots, num_envs), bool)
    for e in range(num_envs):
        spare = [i for i in range(n) if not active[i, e]] or [0]
        for a, ln in enumerate(range(lanes.min_index, lanes.max_index + 1)):
            members = sorted((i for i in range(n) if active[i, e] and lane[i, e] == ln),
                             key=lambda i: rel[i, e])
            if len(members) > per_lane:
                raise ValueError(f"lane {ln} holds {len(members)} vehicles in environment {e}; this "
                                 f"layout has room for {per_lane} per lane (raise max_vehicles)")
            for k in range(per_lane):
                slot = a * per_lane + k
                filled[slot, e] = k < len(members)
                order[slot, e] = members[k] if k < len(members) else spare[0]
        order[lanes.num * per_lane:, e] = spare[0]
    return order, filled


def make_traffic(road, lanes, ego_s, s, d, v, v0, length, width, a_max, b, time_headway,
                 min_gap, kind, active, *, presorted: bool = False,
                 lane_blocks: int | None = None, num_slots: int | None = None) -> TrafficState:
    """Traffic from per-vehicle arrays [n, B] (broadcast), in the environment's layout.

    * ``presorted=True``: the arrays already follow the layout (generators).
    * ``lane_blocks=k``: slot ``j`` holds lane ``min_index + j // k``'s vehicles,
      rear to front, the rest of a block empty (the ``paper`` layout).  Done on
      the host, for hand-built scenes; ``num_slots`` (default n) sizes the result.
    * otherwise: sorted by (active first, lane, position relative to the ego)
      with an argsort, traceable.
    """
    f = lambda x: jnp.asarray(x, jnp.float32)
    s = road_lib.wrap_s(road, f(s))
    shape = s.shape
    arrays = dict(s=s, d=f(d), v=f(v), v0=f(v0), length=f(length), width=f(width), a_max=f(a_max),
                  b=f(b), time_headway=f(time_headway), min_gap=f(min_gap),
                  kind=jnp.asarray(kind, jnp.int32), active=jnp.asarray(active, bool))
    arrays = {k: jnp.broadcast_to(x, shape) for k, x in arrays.items()}
    lane = lanes.index(arrays["d"])
    if lane_blocks is not None:
        rel = road_lib.delta_s(road, jnp.asarray(ego_s, jnp.float32), arrays["s"])
        order, filled = _lane_block_order(lane, rel, arrays["active"], lanes, lane_blocks,
                                          num_slots or shape[0])
        order = jnp.asarray(order)
        arrays = {k: jnp.take_along_axis(x, order, axis=0) for k, x in arrays.items()}
        arrays["active"] = jnp.asarray(filled)
        # Empty slots are parked half a loop away from the ego.
        park = road_lib.wrap_s(road, jnp.asarray(ego_s, jnp.float32) + 0.5 * road.length)
        arrays["s"] = jnp.where(arrays["active"], arrays["s"], park)
        arrays["v"] = jnp.where(arrays["active"], arrays["v"], 0.0)
        lane = jnp.take_along_axis(lane, order, axis=0)
        shape = arrays["s"].shape
    elif not presorted:
        rel = road_lib.delta_s(road, jnp.asarray(ego_s, jnp.float32), arrays["s"])
        key = (jnp.where(arrays["active"], 0.0, 1e7) + (lane - lanes.min_index) * 1e4
               + jnp.clip(rel, -4e3, 4e3))
        order = jnp.argsort(key, axis=0)
        arrays = {k: jnp.take_along_axis(x, order, axis=0) for k, x in arrays.items()}
        lane = jnp.take_along_axis(lane, order, axis=0)
    act = arrays["active"]
    nxt = lambda x: jnp.concatenate([x[1:], x[-1:]], axis=0)
    has_leader = act & nxt(act) & (nxt(lane) == lane)
    has_leader = has_leader.at[-1].set(False)
    return TrafficState(**arrays, a=jnp.zeros(shape, jnp.float32), has_leader=has_leader,
                        lc_d0=arrays["d"], lc_d1=arrays["d"], lc_t=jnp.full(shape, 1e3, jnp.float32))


def padded_traffic(road, lanes, pool, max_vehicles: int, lane_blocks: int | None, ego_s, s, d, v, *,
                   v0=None, kind=None, active=None) -> TrafficState:
    """Hand-built traffic padded to ``max_vehicles`` slots in an environment's layout.

    ``s, d, v``: [n, B] (or [n] for one environment); ``v0`` defaults to ``v``,
    ``kind`` (a :class:`~jaxfrenet.env.state.VehiclePool` type) to 0, ``active``
    to all.  See :meth:`~jaxfrenet.env.highway.HighwayEnv.traffic_from`.
    """
    s = jnp.asarray(s, jnp.float32)
    if s.ndim == 1:
        s, d, v = s[:, None], jnp.asarray(d, jnp.float32)[:, None], jnp.asarray(v, jnp.float32)[:, None]
        v0 = None if v0 is None else jnp.asarray(v0, jnp.float32)[:, None]
        kind = None if kind is None else jnp.asarray(kind)[:, None]
        active = None if active is None else jnp.asarray(active)[:, None]
    n, num_envs = s.shape
    if n > max_vehicles:
        raise ValueError(f"{n} vehicles given; this env has max_vehicles={max_vehicles}")
    pad = max_vehicles - n
    grow = lambda x, fill: jnp.concatenate([jnp.broadcast_to(x, (n, num_envs)),
                                            jnp.full((pad, num_envs), fill, jnp.asarray(x).dtype)])
    kind = jnp.zeros((n, num_envs), jnp.int32) if kind is None else jnp.broadcast_to(kind, (n, num_envs))
    active = jnp.ones((n, num_envs), bool) if active is None else active
    v0 = v if v0 is None else v0
    k = grow(kind, 0)
    pick = lambda table: jnp.asarray(table)[k]
    return make_traffic(
        road, lanes, jnp.atleast_1d(jnp.asarray(ego_s, jnp.float32)), grow(s, 0.0),
        grow(jnp.asarray(d, jnp.float32), 0.0), grow(jnp.asarray(v, jnp.float32), 0.0),
        grow(jnp.asarray(v0, jnp.float32), 1.0), pick(pool.length), pick(pool.width),
        pick(pool.a_max), pick(pool.b), pick(pool.time_headway), pick(pool.min_gap), k,
        grow(jnp.asarray(active, bool), False), lane_blocks=lane_blocks,
        num_slots=max_vehicles)


def _pick(table, kind):
    """``table[kind]`` for a small type table, as a sum over types (no gather)."""
    out = jnp.zeros(kind.shape, jnp.float32)
    for t in range(table.shape[0]):
        out = out + jnp.where(kind == t, table[t], 0.0)
    return out


def paper_scenario(seed, num_envs: int, params, road, lanes, max_vehicles: int, ego_length: float):
    """``num_envs`` random ``paper``-preset scenarios.  Returns ``(EgoState, TrafficState)``."""
    B, nl = num_envs, lanes.num
    per_lane = max_vehicles // nl
    u = lambda stream, shape: crng.uniform(seed, shape, stream)
    lerp = lambda lo, hi, x: lo + (hi - lo) * x
    s_e = u(0, (B,)) * road.length
    lane_e = jnp.minimum(lanes.min_index + jnp.floor(u(1, (B,)) * nl), lanes.max_index).astype(jnp.int32)
    v_e = lerp(params.ego_v_init_min, params.ego_v_init_max, u(2, (B,)))
    ego = make_ego(road, s_e, lane_e * lanes.width, v_e, lane_e)

    density = lerp(params.density_min, params.density_max, u(3, (B,)))
    count = jnp.sum(u(4, (nl, per_lane, B)) < density, axis=1)                    # [nl, B]
    lane_ids = jnp.arange(lanes.min_index, lanes.max_index + 1, dtype=jnp.int32)[:, None]
    own = lane_ids == lane_e
    side_clear = ego_length + 5.0
    z0 = jnp.where(own, -params.spawn_clear_behind, -side_clear)                 # clear zone (z0, z1)
    z1 = jnp.where(own, params.spawn_clear_ahead, side_clear)
    free = params.spawn_ahead + params.spawn_behind - (z1 - z0)
    k = jnp.arange(per_lane, dtype=jnp.float32)[None, :, None]
    jitter = (u(5, (nl, per_lane, B)) - 0.5) * params.spawn_jitter
    share = free[:, None] / jnp.maximum(count[:, None], 1)
    x = -params.spawn_behind + (k + 0.5 + jitter) * share
    rel_s = jnp.where(x < z0[:, None], x, x + (z1 - z0)[:, None])
    active = k < count[:, None]

    pool = params.pool
    cum = jnp.cumsum(pool.prob)
    draw = u(6, (nl, per_lane, B)) * cum[-1]
    kind = jnp.zeros(draw.shape, jnp.int32)
    for t in range(pool.prob.shape[0] - 1):
        kind = kind + (draw >= cum[t]).astype(jnp.int32)
    lane_speed = lerp(params.lane_speed_min, params.lane_speed_max, u(7, (nl, B)))
    v0 = lane_speed[:, None] + (2.0 * u(8, (nl, per_lane, B)) - 1.0) * params.speed_jitter
    v0 = jnp.maximum(v0 * _pick(pool.speed_factor, kind), 1.0)
    # Driver heterogeneity: one aggressiveness z per driver, clipped to 2.5 standard deviations;
    # an aggressive driver (z > 0) keeps shorter headways and gaps and accelerates and brakes harder.
    # With driver_spread = 0 every factor is exactly 1.
    z = jnp.clip(crng.normal(seed, (nl, per_lane, B), 9), -2.5, 2.5)
    bold = jnp.exp(params.driver_spread * z)
    # Inactive vehicles are parked half a loop away, where nothing meets them.
    s = jnp.where(active, s_e + rel_s, s_e + 0.5 * road.length)
    d = jnp.broadcast_to((lane_ids.astype(jnp.float32) * lanes.width)[:, :, None], s.shape)

    def flat(x):
        x = jnp.broadcast_to(x, (nl, per_lane, B)).reshape(nl * per_lane, B)
        pad = max_vehicles - nl * per_lane
        return x if pad == 0 else jnp.concatenate([x, jnp.zeros((pad, B), x.dtype)], axis=0)

    s_flat = flat(s)
    if max_vehicles > nl * per_lane:     # spare slots: parked and inactive
        s_flat = s_flat.at[nl * per_lane:].set(s_e + 0.5 * road.length)
    traffic = make_traffic(
        road, lanes, s_e, s_flat, flat(d), flat(jnp.where(active, v0, 0.0)), flat(v0),
        flat(_pick(pool.length, kind)), flat(_pick(pool.width, kind)), flat(_pick(pool.a_max, kind) * bold),
        flat(_pick(pool.b, kind) * bold), flat(_pick(pool.time_headway, kind) / bold),
        flat(_pick(pool.min_gap, kind) / bold), flat(kind), flat(active), presorted=True)
    return ego, traffic


def reference_scenario(seed, num_envs: int, params, road, lanes, max_vehicles: int, ego_length: float):
    """``num_envs`` random ``reference``-preset scenarios.  Returns ``(EgoState, TrafficState)``."""
    del ego_length
    B, nl = num_envs, lanes.num
    cells = REFERENCE_COLUMNS * nl
    if max_vehicles > cells:
        raise ValueError(f"the reference grid has {cells} cells; max_vehicles={max_vehicles} do not fit")
    u = lambda stream, shape: crng.uniform(seed, shape, stream)
    s_e = u(0, (B,)) * road.length
    lane_e = jnp.minimum(lanes.min_index + jnp.floor(u(1, (B,)) * nl), lanes.max_index).astype(jnp.int32)
    ego = make_ego(road, s_e, lane_e * lanes.width, 0.0, lane_e)
    # Selection sampling (Knuth's algorithm S): a uniform subset of exactly
    # max_vehicles cells, visited in lane-major order so the result is sorted.
    draw = u(2, (cells, B))
    need = jnp.full((B,), max_vehicles, jnp.float32)
    picked = []
    for c in range(cells):
        take = draw[c] * (cells - c) < need
        need = need - take
        picked.append(take)
    picked = jnp.stack(picked)                                                    # [cells, B]
    rank = jnp.cumsum(picked, axis=0) - 1
    slot = jnp.arange(max_vehicles)[:, None, None]
    onehot = picked[None] & (rank[None] == slot)                                  # [N, cells, B]
    cell = jnp.sum(jnp.where(onehot, jnp.arange(cells)[None, :, None], 0), axis=1)
    col = 4 + cell % REFERENCE_COLUMNS
    lane = lanes.min_index + cell // REFERENCE_COLUMNS
    pool = params.pool
    v0 = params.ref_v0_min + (params.ref_v0_max - params.ref_v0_min) * u(3, (max_vehicles, B))
    kind = jnp.zeros((max_vehicles, B), jnp.int32)
    traffic = make_traffic(
        road, lanes, s_e, s_e + 10.0 * col - 20.0, lane * lanes.width, 0.0, v0,
        pool.length[0], pool.width[0], pool.a_max[0], pool.b[0], pool.time_headway[0],
        pool.min_gap[0], kind, True, presorted=True)
    return ego, traffic


# --------------------------------------------------------------------------- evaluation scenarios

# Three fixed sets of random scenarios, drawn alike from three keys, with three jobs:
#   validation   training picks its best checkpoint on it (the paper's submission date);
#   development  every choice of a default, hyper-parameter, budget or option is made on it
#                (the paper's arXiv number; it was the test set before the sealed one existed);
#   test         sealed: it only reports.  Its key was drawn once, at random, after the
#                choices above were made, and no choice may be made by looking at it.
# ``scenarios=seed:<int>`` draws a fresh set from any integer, so that anyone can check a
# result on scenarios nobody has seen.
VALIDATION_SET_SEED = 20201126
DEVELOPMENT_SET_SEED = 201113098
TEST_SET_SEED = 2117834492
TEST_SET_SIZE = 1000
SCENARIO_SEEDS = {"validation": VALIDATION_SET_SEED, "development": DEVELOPMENT_SET_SEED, "test": TEST_SET_SEED}


def scenario_seed(name: str) -> int:
    """The integer key of a named scenario set, or of ``seed:<int>`` (any integer in [0, 2**32))."""
    if name in SCENARIO_SEEDS:
        return SCENARIO_SEEDS[name]
    if name.startswith("seed:"):
        try:
            seed = int(name[len("seed:"):])
        except ValueError:
            raise ValueError(f"bad scenario set {name!r}: seed:<int> takes an integer, e.g. seed:7") from None
        if not 0 <= seed < 2 ** 32:
            raise ValueError(f"bad scenario set {name!r}: the seed must be in [0, 2**32)")
        return seed
    raise ValueError(f"unknown scenario set {name!r}: choose one of {', '.join(SCENARIO_SEEDS)} or seed:<int>")


def scenario_set_key(name: str):
    """The PRNG key of a scenario set (:func:`scenario_seed`)."""
    return jax.random.key(scenario_seed(name))


def test_set_key():
    return scenario_set_key("test")


def development_set_key():
    return scenario_set_key("development")


def validation_set_key():
    return scenario_set_key("validation")


class CaseStudy:
    """A hand-built scene: the ego at ``(d, v)`` and vehicles ``(Δs, d, v, kind)`` around it.

    Every vehicle drives at its desired speed ``v`` (``v0 = v``); ``kind``
    indexes the vehicle pool (0 car, 1 van, 2 truck).  The ego starts at
    ``s_start`` on the track (the long straight of the default loop).
    """

    def __init__(self, name, description, ego, vehicles, s_start=10.0):
        self.name, self.description = name, description
        self.ego, self.vehicles, self.s_start = ego, list(vehicles), s_start


# The paper's three case studies (its Fig. 6); the paper gives no coordinates
# or speeds, so these are ours.  Lanes: d = -3.5 (rightmost), 0, 3.5, 7 (leftmost).
CASE_STUDIES = {
    "case1": CaseStudy(
        "case1", "Intelligence: ego in a middle lane; the left lane is slower than the ego, "
        "the right lane faster, the far-left lane empty",
        ego=(0.0, 10.0),
        vehicles=[(25.0, 0.0, 10.0, 0),                                   # ego lane: leader at 10 m/s
                  (12.0, 3.5, 7.0, 0), (40.0, 3.5, 7.0, 2), (70.0, 3.5, 7.0, 0),   # left: slow
                  (30.0, -3.5, 12.0, 0), (60.0, -3.5, 12.0, 1), (-25.0, -3.5, 12.0, 0)]),  # right: faster
    "case2": CaseStudy(
        "case2", "Maneuverability: ego tailgates one of two slow vehicles that drive off their "
        "lane centres, which leaves a gap between them; all neighbours are slow",
        ego=(0.0, 8.0),                                                   # behind the one at d = -1.3
        vehicles=[(16.0, -1.3, 7.0, 0), (16.0, 4.8, 7.0, 0),              # off-centre pair ahead
                  (2.0, -3.5, 7.0, 0), (30.0, -3.5, 7.0, 0),              # right lane, slow
                  (-4.0, 7.0, 7.0, 0), (24.0, 7.0, 7.0, 0)]),             # far left, slow
    "case3": CaseStudy(
        "case3", "Manipulation: ego in a slow lane beside a faster lane, with a follower close "
        "behind in the faster lane",
        ego=(-3.5, 9.0),                                                  # the rightmost lane
        vehicles=[(20.0, -3.5, 9.0, 0), (50.0, -3.5, 9.0, 1),             # slow lane ahead
                  (-9.0, 0.0, 13.0, 0), (45.0, 0.0, 13.0, 0),             # fast lane: close follower
                  (-40.0, -3.5, 9.0, 0),
                  (10.0, 3.5, 13.0, 0), (-30.0, 3.5, 13.0, 0)]),          # beyond: fast too
}


def case_study_state(env, name: str, num_envs: int = 1, params=None, key=None):
    """``(obs, state)`` of a case study, repeated over ``num_envs`` environments."""
    if name not in CASE_STUDIES:
        raise ValueError(f"unknown case study {name!r}; choose one of {sorted(CASE_STUDIES)}")
    case = CASE_STUDIES[name]
    rep = lambda x: np.repeat(np.asarray(x, np.float32)[..., None], num_envs, axis=-1)
    d_e, v_e = case.ego
    ego = env.ego_from(rep(case.s_start), rep(d_e), rep(v_e))
    if case.vehicles:
        ds, d, v, kind = (np.asarray(x) for x in zip(*case.vehicles))
    else:
        ds = d = v = kind = np.zeros(0)
    traffic = env.traffic_from(ego.s, rep(case.s_start + ds), rep(d), rep(v),
                               kind=np.repeat(kind.astype(np.int32)[:, None], num_envs, -1), params=params)
    return env.state_from(ego, traffic, params, key)
