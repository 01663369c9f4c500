"""Observation rows against a plain NumPy re-implementation of the region rules."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import B, compiled_reset, compiled_step, make_env

from jaxfrenet.env import observation as O
from jaxfrenet.sim.road import Lanes

LANES = Lanes()
PARAMS = make_env("paper").default_params


REL_OF_REGION = [0, 0, 1, 1, 1, 2, 2, 2, -1, -1, -1, -2, -2, -2]   # lane of each paper region


def numpy_nearest(ego_d, ds, dd, hl, active, lane_of=None, extra=None):
    """By loops, for one environment: ``(ego_lane, {region: (Δs, Δd[, extra])})`` of each paper
    region's nearest vehicle (lanes -1..2, LW 3.5).

    ``lane_of[j]`` overrides a vehicle's lane (the lane-block layout); ``extra[j]`` is carried along."""
    lw = 3.5
    ego_lane = int(np.clip(np.round(ego_d / lw), -1, 2))
    best = {}
    for j in range(len(ds)):
        if not active[j]:
            continue
        lane = lane_of[j] if lane_of is not None else int(np.round((ego_d + dd[j]) / lw))
        rel = lane - ego_lane
        if rel == 0:
            region = 0 if ds[j] > 0 else 1
        elif rel in (1, 2, -1, -2):
            base = {1: 2, 2: 5, -1: 8, -2: 11}[rel]
            region = base + (0 if abs(ds[j]) < hl[j] else (1 if ds[j] > 0 else 2))
        else:
            continue
        if region not in best or abs(ds[j]) < abs(best[region][0]):
            best[region] = (ds[j], dd[j]) + (() if extra is None else (extra[j],))
    return ego_lane, best


def numpy_paper_row(distance, ego_d, ds, dd, hl, active, lane_of=None):
    """The paper layout for one environment and tick, by loops.

    ``lane_of[j]`` overrides a vehicle's lane (the lane-block layout)."""
    ego_lane, best = numpy_nearest(ego_d, ds, dd, hl, active, lane_of)
    row = [np.clip(distance / 500.0, -1, 1), np.clip((ego_d - 1.75) / 7.0, -1, 1)]
    for r in range(14):
        exists = -1 <= ego_lane + REL_OF_REGION[r] <= 2
        if r in best and exists:
            row += [np.clip(best[r][0] / 100.0, -1, 1), np.clip(best[r][1] / 7.0, -1, 1)]
        else:
            row += [-1.0, -1.0]
    return np.asarray(row, np.float32)


def numpy_reference_row(ego_v, ego_d, ds, dd, active):
    regions = {}
    for j in range(len(ds)):
        if not active[j]:
            continue
        same, left, right = abs(dd[j]) < 1, 3 < dd[j] < 4, -4 < dd[j] < -3
        along, up, down = abs(ds[j]) < 5, ds[j] > 5, ds[j] < -5
        r = None
        if same:
            r = 0 if ds[j] > 0 else (1 if ds[j] < 0 else None)
        elif left:
            r = 2 if along else (3 if up else (4 if down else None))
        elif right:
            r = 5 if along else (6 if up else (7 if down else None))
        if r is not None and (r not in regions or abs(ds[j]) < abs(regions[r])):
            regions[r] = ds[j]
    left_ok, right_ok = ego_d <= 5.25, ego_d >= -1.75
    exists = [True, True, left_ok, left_ok, left_ok, right_ok, right_ok, right_ok]
    empty = [0.03, -0.03, -0.03, 0.03, -0.03, -0.03, 0.03, -0.03]
    missing = [0.03, -0.03, 0.001, 0.004, -0.03, 0.001, 0.004, -0.03]
    row = [ego_v / 25.0]
    for r in range(8):
        row.append(regions[r] / 3000.0 if (r in regions and exists[r]) else (empty[r] if exists[r] else missing[r]))
    return np.asarray(row, np.float32)


def _random_scene(rng, n=20, num_envs=48, lane_blocks=None):
    ego_d = rng.choice([-3.5, 0.0, 3.5, 7.0], num_envs) + rng.normal(0, 0.8, num_envs)
    if lane_blocks:
        lane = np.repeat(np.arange(-1, 3), lane_blocks)[:, None].repeat(num_envs, 1)
        d = lane * 3.5 + rng.normal(0, 0.2, (n, num_envs))
    else:
        d = rng.uniform(-6, 10, (n, num_envs))
        lane = None
    ds = rng.uniform(-120, 120, (n, num_envs))
    ds[:4] = rng.uniform(-8, 8, (4, num_envs))        # some alongside
    dd = d - ego_d[None]
    hl = rng.uniform(4.5, 7.5, (n, num_envs))
    active = rng.uniform(size=(n, num_envs)) < 0.8
    dist = rng.uniform(0, 600, num_envs)
    f = lambda x: np.asarray(x, np.float32)
    return f(dist), f(ego_d), f(ds), f(dd), f(hl), active, lane


@pytest.mark.parametrize("blocks", [None, 5])
def test_paper_rows_match_numpy(blocks):
    rng = np.random.default_rng(0 if blocks is None else 1)
    for _ in range(3):
        dist, ego_d, ds, dd, hl, active, lane = _random_scene(rng, lane_blocks=blocks)
        rows = np.asarray(O.paper_rows(dist, ego_d, ds, dd, hl, active, PARAMS, LANES, lane_blocks=blocks))
        assert rows.shape == (30, ds.shape[1])
        for e in range(ds.shape[1]):
            expect = numpy_paper_row(dist[e], ego_d[e], ds[:, e], dd[:, e], hl[:, e], active[:, e],
                                     None if lane is None else lane[:, e])
            np.testing.assert_allclose(rows[:, e], expect, atol=1e-6, err_msg=f"env {e}")


def test_reference_rows_match_numpy():
    rng = np.random.default_rng(2)
    dist, ego_d, ds, dd, hl, active, _ = _random_scene(rng, n=12)
    ego_v = rng.uniform(0, 20, ego_d.shape).astype(np.float32)
    rows = np.asarray(O.reference_rows(ego_v, ego_d, ds, dd, active, make_env("reference").default_params, LANES))
    for e in range(ds.shape[1]):
        np.testing.assert_allclose(rows[:, e], numpy_reference_row(ego_v[e], ego_d[e], ds[:, e], dd[:, e],
                                                                   active[:, e]), atol=1e-7)


def test_noise_is_added_only_to_occupied_vehicle_features():
    rng = np.random.default_rng(3)
    dist, ego_d, ds, dd, hl, active, lane = _random_scene(rng, lane_blocks=5)
    ds, dd = np.clip(ds, -95, 95), np.clip(dd, -6.9, 6.9)     # no feature clipped: -1 means empty
    clean = np.asarray(O.paper_rows(dist, ego_d, ds, dd, hl, active, PARAMS, LANES, lane_blocks=5))
    noise = jnp.ones((2, 14, ds.shape[1]))
    noisy = np.asarray(O.paper_rows(dist, ego_d, ds, dd, hl, active, PARAMS, LANES, noise, lane_blocks=5))
    empty = clean == -1.0
    np.testing.assert_array_equal(noisy[:2], clean[:2])           # ego features: no noise
    np.testing.assert_array_equal(noisy[empty], -1.0)
    moved = ~empty
    moved[:2] = False
    np.testing.assert_allclose(noisy[moved], np.minimum(clean[moved] + 0.01, 1.0), atol=1e-6)


@pytest.mark.parametrize("preset", ["paper", "reference"])
def test_env_observation_is_built_from_the_state(preset):
    """The newest row of a step's observation equals the NumPy row of the final state."""
    env = make_env(preset)
    p = env.default_params.replace(obs_noise=0.0)
    obs, state = compiled_reset(env, B)(jax.random.key(0), p)
    step = compiled_step(env)
    for t in range(3):
        a = env.action_space.sample(jax.random.key(t), (B,))
        obs, state, r, te, tr, info = step(jax.random.key(10 + t), state, a, p)
    ego, tr_ = state.ego, state.traffic
    L = float(env.road.length)
    ds = np.asarray(tr_.s) - np.asarray(ego.s)[None]
    ds = ds - L * np.round(ds / L)
    dd = np.asarray(tr_.d) - np.asarray(ego.d)[None]
    hl = 0.5 * (np.asarray(tr_.length) + env.ego_length)
    done = np.asarray(te | tr)
    for e in range(B):
        if preset == "paper":
            expect = numpy_paper_row(float(ego.distance[e]), float(ego.d[e]), ds[:, e], dd[:, e], hl[:, e],
                                     np.asarray(tr_.active)[:, e])
        else:
            expect = numpy_reference_row(float(ego.v[e]), float(ego.d[e]), ds[:, e], dd[:, e],
                                         np.asarray(tr_.active)[:, e])
        np.testing.assert_allclose(np.asarray(obs[e, -1]), expect, atol=2e-5, err_msg=f"env {e} done={done[e]}")


def numpy_state_features(distance, ego_d, ego_v, ego_a, ego_dd, ego_ddd, ds, dd, dv, hl, active):
    """The exact-state features for one environment, by loops (lanes -1..2, LW 3.5)."""
    ego_lane, best = numpy_nearest(ego_d, ds, dd, hl, active, extra=dv)
    out = [np.clip(distance / 500.0, -1, 1), np.clip((ego_d - 1.75) / 7.0, -1, 1), ego_v / 25.0, ego_a / 3.0,
           ego_dd / 2.0, ego_ddd / 2.0]
    for r in range(14):
        exists = -1 <= ego_lane + REL_OF_REGION[r] <= 2
        if r in best and exists:
            s, d, v = best[r]
            out += [1.0, 1.0, np.clip(s / 100.0, -1, 1), np.clip(d / 7.0, -1, 1), np.clip(v / 10.0, -2, 2)]
        else:
            out += [float(exists), 0.0, 0.0, 0.0, 0.0]
    return np.asarray(out, np.float32)


def test_state_features_match_numpy():
    rng = np.random.default_rng(4)
    dist, ego_d, ds, dd, hl, active, _ = _random_scene(rng)
    n, b = ds.shape
    f32 = lambda x: np.asarray(x, np.float32)
    ego_v, ego_a = f32(rng.uniform(0, 20, b)), f32(rng.normal(0, 2, b))
    ego_dd, ego_ddd = f32(rng.normal(0, 1, b)), f32(rng.normal(0, 1, b))
    dv = f32(rng.uniform(-25, 25, (n, b)))                # some beyond the [-2, 2] clip
    feats = np.asarray(O.state_features(dist, ego_d, ego_v, ego_a, ego_dd, ego_ddd, ds, dd, dv, hl, active,
                                        PARAMS, LANES))
    assert feats.shape == (O.STATE_FEATURES, b) == (76, b)
    for e in range(b):
        expect = numpy_state_features(dist[e], ego_d[e], ego_v[e], ego_a[e], ego_dd[e], ego_ddd[e],
                                      ds[:, e], dd[:, e], dv[:, e], hl[:, e], active[:, e])
        np.testing.assert_allclose(feats[:, e], expect, atol=1e-6, err_msg=f"env {e}")


def test_env_state_features_are_the_state_before_any_reset():
    """``state_features`` of a state matches NumPy; ``info["final_state_features"]`` is that of the
    state a step ended in: the next state's where the episode goes on, not the fresh one's after a reset."""
    env = make_env("paper")
    p = env.default_params
    obs, state = compiled_reset(env, B)(jax.random.key(0), p)
    step = compiled_step(env)
    features = jax.jit(env.state_features)
    seen_done = False
    for t in range(12):
        a = env.action_space.sample(jax.random.key(t), (B,))
        obs, state, r, te, tr, info = step(jax.random.key(10 + t), state, a, p)
        done = np.asarray(info["episode_done"])
        now, final = np.asarray(features(state, p)), np.asarray(info["final_state_features"])
        np.testing.assert_allclose(final[~done], now[~done], atol=1e-6)      # (fused differently)
        if done.any():
            seen_done = True
            assert not np.allclose(final[done], now[done])
    assert seen_done                                   # random actions end episodes within 12 steps
    ego, tr_ = state.ego, state.traffic
    L = float(env.road.length)
    ds = np.asarray(tr_.s) - np.asarray(ego.s)[None]
    ds = ds - L * np.round(ds / L)
    dd = np.asarray(tr_.d) - np.asarray(ego.d)[None]
    dv = np.asarray(tr_.v) - np.asarray(ego.v)[None]
    hl = 0.5 * (np.asarray(tr_.length) + env.ego_length)
    g = lambda x: np.asarray(x)
    for e in range(B):
        expect = numpy_state_features(float(ego.distance[e]), float(ego.d[e]), float(ego.v[e]), float(ego.a[e]),
                                      float(ego.d_dot[e]), float(ego.d_ddot[e]), ds[:, e], dd[:, e], dv[:, e],
                                      hl[:, e], g(tr_.active)[:, e])
        np.testing.assert_allclose(now[e], expect, atol=2e-5, err_msg=f"env {e}")
