"""leader_search="lane_order": the key search, the step's leaders and MOBIL against NumPy and all-pairs references."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import compiled_reset, make_env

from jaxfrenet.env import traffic as T
from jaxfrenet.sim import lane_order as LO


def _brute_neighbours(entries, queries):
    """NumPy: for each query, the id of the entry with the next greater / smaller key in its lane."""
    lane = lambda k: k >> (LO.ID_BITS + 17)
    ahead = np.full(queries.shape, -1)
    behind = np.full(queries.shape, -1)
    for q in range(queries.shape[0]):
        for b in range(queries.shape[1]):
            key = queries[q, b]
            if lane(key) == LO.NO_LANE:
                continue
            same = [k for k in entries[:, b] if lane(k) == lane(key)]
            up = [k for k in same if k > key]
            down = [k for k in same if k < key]
            ahead[q, b] = min(up) & 63 if up else -1
            behind[q, b] = max(down) & 63 if down else -1
    return ahead, behind


def test_the_key_search_finds_each_lanes_next_member_either_side():
    rng = np.random.default_rng(0)
    e, b = 24, 40
    lane = rng.integers(0, 3, (e, b))
    s_rel = rng.choice(np.arange(-80, 80) * 3.7, (e, b))             # repeated positions: ties broken by id
    member = rng.random((e, b)) < 0.8
    keys = LO.entry_keys(jnp.asarray(lane), jnp.asarray(s_rel, jnp.float32), jnp.arange(e)[:, None],
                         jnp.asarray(member))
    probes = LO.probe_keys(jnp.asarray(rng.integers(0, 3, (9, b))), jnp.asarray(rng.uniform(-300, 300, (9, b)),
                                                                               jnp.float32),
                           jnp.asarray(rng.random((9, b)) < 0.9))
    queries = jnp.concatenate([keys, probes])
    ahead, behind = jax.jit(LO.neighbours)(keys, queries)
    ref_ahead, ref_behind = _brute_neighbours(np.asarray(keys), np.asarray(queries))
    np.testing.assert_array_equal(np.asarray(ahead), ref_ahead)
    np.testing.assert_array_equal(np.asarray(behind), ref_behind)
    # Non-members have no neighbours and are nobody's.
    assert np.all(np.asarray(ahead)[:e][~member] == -1)
    for col in range(b):
        assert not np.isin(np.flatnonzero(~member[:, col]), np.asarray(ahead)[:, col]).any()


ENV = make_env("paper", realism="realistic", leader_search="lane_order")
PAIRS_ENV = make_env("paper", realism="realistic")
PARAMS = ENV.default_params


def _scene(num_envs=32, seed=0, changing=0.3):
    """Realistic reset states with a share of the vehicles half-way through a change to a lane beside."""
    _, state = compiled_reset(ENV, num_envs)(jax.random.key(seed), PARAMS)
    tr = state.traffic
    rng = np.random.default_rng(seed)
    lw, lanes = ENV.lanes.width, ENV.lanes
    lane = np.asarray(lanes.index(tr.d))
    step = np.where(lane >= lanes.max_index, -1, np.where(lane <= lanes.min_index, 1, rng.choice([-1, 1], lane.shape)))
    moving = (rng.random(lane.shape) < changing) & np.asarray(tr.active)
    d1 = np.where(moving, (lane + step) * lw, np.asarray(tr.d))
    lc_t = np.where(moving, rng.uniform(0.0, 2.5, lane.shape), 1e3)
    d = np.where(moving, np.asarray(tr.d) + rng.uniform(0.1, 0.9, lane.shape) * (d1 - np.asarray(tr.d)),
                 np.asarray(tr.d))
    f = lambda x: jnp.asarray(x, jnp.float32)
    tr = tr.replace(d=f(d), lc_d0=tr.d, lc_d1=f(d1), lc_t=f(lc_t))
    return state.replace(traffic=tr)


def _reference_links(ego_s, tr, road_length, duration, lw):
    """NumPy: each vehicle's nearest member ahead in the lane of lc_d1 and, while changing, of lc_d0."""
    n, b = tr["s"].shape
    lead = np.full((n, b), -1)
    shadow = np.full((n, b), -1)
    for e in range(b):
        rel = tr["s"][:, e] - ego_s[e]
        rel = rel - road_length * np.round(rel / road_length)
        changing = tr["active"][:, e] & (tr["lc_t"][:, e] < duration)
        members = {}                                                   # lane -> [(position, entry id, vehicle)]
        for i in range(n):
            if tr["active"][i, e]:
                members.setdefault(round(tr["lc_d1"][i, e] / lw), []).append((rel[i], i, i))
            if changing[i]:
                members.setdefault(round(tr["lc_d0"][i, e] / lw), []).append((rel[i], n + i, i))
        for row in members.values():
            row.sort()
            for (_, entry, _), (_, _, ahead) in zip(row, row[1:]):
                (lead if entry < n else shadow)[entry % n, e] = ahead
    return lead, shadow


def test_the_steps_leaders_are_the_next_members_of_each_lane_a_vehicle_occupies():
    state = _scene()
    links = jax.jit(lambda e, t: T.lane_links(ENV.options, e, t, PARAMS))(state.ego, state.traffic)
    tr = {k: np.asarray(getattr(state.traffic, k)) for k in ("s", "active", "lc_t", "lc_d0", "lc_d1", "length")}
    lead, shadow = _reference_links(np.asarray(state.ego.s), tr, ENV.road.length,
                                    PARAMS.traffic_lane_change_duration, ENV.lanes.width)
    np.testing.assert_array_equal(np.asarray(links.lead), np.concatenate([lead, shadow]))
    assert (shadow >= 0).sum() > 10 and (lead >= 0).sum() > 200          # the scene exercises both
    # Each tick's leader: the nearer of the two, bumper to bumper, and its speed.
    gap, v = jax.jit(lambda tr, ln: T._linked_leaders(ENV.options, tr, ln))(state.traffic, links)
    s, v_all, ln = (np.asarray(getattr(state.traffic, k), np.float64) for k in ("s", "v", "length"))
    cols = np.arange(s.shape[1])[None]

    def via(idx):
        ds = s[np.maximum(idx, 0), cols] - s
        ds = ds - ENV.road.length * np.round(ds / ENV.road.length)
        at = np.maximum(idx, 0), cols
        return np.where(idx >= 0, ds - 0.5 * (ln + ln[at]), np.inf), v_all[at]
    (g1, v1), (g2, v2) = via(lead), via(shadow)
    np.testing.assert_allclose(np.asarray(gap), np.minimum(g1, g2), rtol=1e-5, atol=1e-3)
    has = np.isfinite(np.minimum(g1, g2))
    np.testing.assert_array_equal(np.asarray(v)[has], np.where(g2 < g1, v2, v1)[has])


def test_mobil_on_the_lane_order_decides_as_the_all_pairs_search_where_no_change_runs():
    # With every vehicle at a lane centre, lane membership and lateral overlap are the same thing.
    for seed in range(3):
        _, state = compiled_reset(ENV, 64)(jax.random.key(seed), PARAMS)
        decide = lambda env: jax.jit(lambda e, t: T.lane_decisions(env.options, e, t, PARAMS))(state.ego,
                                                                                              state.traffic)
        ours, pairs = decide(ENV), decide(PAIRS_ENV)
        for field in ("lc_d0", "lc_d1", "lc_t"):
            np.testing.assert_array_equal(np.asarray(getattr(ours, field)), np.asarray(getattr(pairs, field)))
        assert (np.asarray(ours.lc_t) == 0.0).sum() > 0                       # some changes start


@pytest.mark.slow
def test_vmapped_single_env_steps_equal_the_batch_with_decisions_in_the_tick_scan():
    """The decisions run under a cond on the tick counter: jax.vmap(env.step) must batch it as step_batch does."""
    n = 3
    keys = jax.random.split(jax.random.key(4), n)
    obs_v, state_v = jax.jit(jax.vmap(ENV.reset, in_axes=(0, None)))(keys, PARAMS)
    _, state_b = jax.jit(lambda k: ENV.reset_batch(k, PARAMS, n))(keys)
    step_v = jax.jit(jax.vmap(ENV.step, in_axes=(0, 0, 0, None)))
    step_b = jax.jit(ENV.step_batch)
    for i in range(6):
        acts = ENV.action_space.sample(jax.random.key(20 + i), (n,))
        ks = jax.random.split(jax.random.key(30 + i), n)
        out_v, out_b = step_v(ks, state_v, acts, PARAMS), step_b(ks, state_b, acts, PARAMS)
        state_v, state_b = out_v[1], out_b[1]
        np.testing.assert_allclose(np.asarray(out_v[0]), np.asarray(out_b[0]), atol=1e-5)
        for field in ("s", "d", "lc_d1", "lc_t"):
            np.testing.assert_allclose(np.asarray(getattr(state_v.traffic, field)),
                                       np.asarray(getattr(state_b.traffic, field)).T, atol=1e-4)
