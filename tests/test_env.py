"""The HighwayEnv contract: spaces, jit/vmap, determinism, termination, bad actions, retracing."""
import chex
import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import B, compiled_reset, compiled_single_env, compiled_step, folded_rollout, make_env

from jaxfrenet.env._xla_cpu import batch_to_last
from jaxfrenet.env.highway import env_slice
from jaxfrenet.env.state import check_params
from jaxfrenet.sim.road import curvature


def _rollout(env, params, key, steps, num_envs=B):
    obs, state = compiled_reset(env, num_envs)(key, params)
    step = compiled_step(env)
    out = []
    for _ in range(steps):
        key, ka, ks = jax.random.split(key, 3)
        a = env.action_space.sample(ka, (num_envs,))
        obs, state, r, te, tr, info = step(ks, state, a, params)
        out.append((obs, r, te, tr, info))
    return state, out


def test_spaces(env):
    p = env.default_params
    obs, state = compiled_reset(env, B)(jax.random.key(0), p)
    assert obs.shape == (B,) + env.observation_shape and obs.dtype == jnp.float32
    expected_obs = (30, 30) if env.preset == "paper" else (5, 9)
    assert env.observation_shape == expected_obs
    expected_act = () if env.action_mode == "discrete" else ((3,) if env.preset == "paper" else (1,))
    assert env.action_shape == expected_act
    a = env.action_space.sample(jax.random.key(1), (B,))
    assert a.shape == (B,) + env.action_shape
    assert float(obs.min()) >= -1.0 and float(obs.max()) <= 1.0


def test_same_key_same_result_and_different_key_differs(env):
    p = env.default_params
    _, out1 = _rollout(env, p, jax.random.key(3), 4)
    _, out2 = _rollout(env, p, jax.random.key(3), 4)
    _, out3 = _rollout(env, p, jax.random.key(4), 4)
    for (o1, r1, *_), (o2, r2, *_) in zip(out1, out2):
        np.testing.assert_array_equal(np.asarray(o1), np.asarray(o2))
        np.testing.assert_array_equal(np.asarray(r1), np.asarray(r2))
    assert not np.array_equal(np.asarray(out1[-1][0]), np.asarray(out3[-1][0]))


def test_single_env_api_jits_vmaps_and_matches_the_batch():
    env = make_env("paper")
    p = env.default_params
    single = compiled_single_env(env)
    keys = jax.random.split(jax.random.key(5), 3)
    obs, state = single.vreset(keys, p)
    assert obs.shape == (3, 30, 30) and state.traffic.s.shape == (3, env.max_vehicles)
    acts = jax.random.uniform(jax.random.key(6), (3, 3), minval=-1, maxval=1)
    o_v, s_v, r_v, te_v, tr_v, info_v = single.vstep(keys, state, acts, p)
    step1 = single.step
    for i in range(3):
        o, s, r, te, tr, info = step1(keys[i], jax.tree.map(lambda x: x[i], state), acts[i], p)
        np.testing.assert_allclose(np.asarray(o), np.asarray(o_v[i]), atol=1e-6)
        np.testing.assert_allclose(float(r), float(r_v[i]), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(s.ego.s), np.asarray(s_v.ego.s[i]), rtol=1e-6)
    # One environment of a batch is a slice of it.
    ob, sb = compiled_reset(env, B)(jax.random.key(7), p)
    one = env_slice(sb, 2)
    assert one.traffic.s.shape == (env.max_vehicles,) and one.history.shape == (30, 30)


def _leaves_close(a, b, rtol=1e-5, atol=1e-5):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), rtol=rtol, atol=atol)


def _scan_carry_shapes(jaxpr):
    """Shapes of every ``scan`` carry in a jaxpr, nested jaxprs included."""
    shapes = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            n_consts, n_carry = eqn.params["num_consts"], eqn.params["num_carry"]
            shapes += [v.aval.shape for v in eqn.invars[n_consts:n_consts + n_carry]]
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            shapes += _scan_carry_shapes(sub)
    return shapes


@pytest.mark.slow
@pytest.mark.parametrize("preset, mode", [("paper", "continuous"), ("reference", "discrete")])
def test_vmapped_single_env_calls_run_the_batched_program(preset, mode):
    """jax.vmap(env.step) equals step_batch with one key per env, and each env stepped alone."""
    env = make_env(preset, mode)
    p, n = env.default_params, 3         # the other single-env tests' batch: their compiled programs serve
    single = compiled_single_env(env)
    keys = jax.random.split(jax.random.key(11), n)
    obs_v, state_v = single.vreset(keys, p)
    obs_b, state_b = jax.jit(lambda k: env.reset_batch(k, p, n))(keys)
    np.testing.assert_array_equal(np.asarray(obs_v), np.asarray(obs_b))
    np.testing.assert_array_equal(np.asarray(state_v.traffic.s), np.asarray(state_b.traffic.s).T)
    last = lambda tree: jax.tree.map(lambda x: x[-1], tree)
    _leaves_close(single.reset(keys[-1], p), (obs_v[-1], last(state_v)))

    acts = env.action_space.sample(jax.random.key(12), (n,))
    ks = jax.random.split(jax.random.key(13), n)
    vstep = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    out_v = single.vstep(ks, state_v, acts, p)
    out_b = jax.jit(env.step_batch)(ks, state_b, acts, p)
    _leaves_close((out_v[0], out_v[2:]), (out_b[0], out_b[2:]))
    _leaves_close(out_v[1].traffic, jax.tree.map(lambda x: x.T, out_b[1].traffic))
    _leaves_close(single.step(ks[-1], last(state_v), acts[-1], p), last(out_v))
    # The tick scan carries the batched layout (vehicles x envs), not n copies of one env.
    shapes = _scan_carry_shapes(jax.make_jaxpr(vstep)(ks, state_v, acts, p).jaxpr)
    assert (env.max_vehicles, n) in shapes and (env.max_vehicles, 1) not in shapes


@pytest.mark.parametrize("batch", [1, 3, 4, 17, 48])
@pytest.mark.parametrize("rest", [(), (5,), (20,), (3, 20)])
def test_the_vmap_rules_batch_axis_move_is_moveaxis_exactly(batch, rest):
    """The vmap rule's layout change (a reshaped transpose) moves each element where moveaxis does."""
    x = np.random.default_rng(batch).integers(-2 ** 20, 2 ** 20, (batch,) + rest).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(jax.jit(batch_to_last)(x)), np.moveaxis(x, 0, -1))
    if rest and batch in (17, 48):    # split [17, ...] -> [17, 1, ...] and [48, ...] -> [3, 16, ...]
        assert ("(17, 1" if batch == 17 else "(3, 16") in str(jax.make_jaxpr(batch_to_last)(x))


@pytest.mark.slow
def test_vmap_with_a_shared_key_a_batch_of_params_or_nested_over_seeds():
    env = make_env("paper")
    p, n = env.default_params, 3
    single = compiled_single_env(env)
    keys = jax.random.split(jax.random.key(21), n)
    _, state = single.vreset(keys, p)
    acts = env.action_space.sample(jax.random.key(22), (n,))
    step = single.step
    one = lambda i, k, q: step(k, jax.tree.map(lambda x: x[i], state), acts[i], q)
    # One key for every env: each steps as it would alone with that key.
    shared = jax.jit(jax.vmap(env.step, in_axes=(None, 0, 0, None)))(keys[0], state, acts, p)
    _leaves_close(one(1, keys[0], p), jax.tree.map(lambda x: x[1], shared))
    # A batch of params (here the perception noise) falls back to per-env programs.
    noise = jnp.array([0.0, 0.1, 0.3], jnp.float32)
    params_b = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), p).replace(obs_noise=noise)
    per_params = jax.jit(jax.vmap(env.step))(keys, state, acts, params_b)
    # (a Python float, as p holds: the same signature, so one compiled step serves every call)
    _leaves_close(one(2, keys[2], p.replace(obs_noise=float(noise[2]))), jax.tree.map(lambda x: x[2], per_params))
    # vmap over seeds of vmap over envs: the inner batch runs batched, the outer one maps it.
    nested = jax.jit(jax.vmap(jax.vmap(env.step, in_axes=(0, 0, 0, None)), in_axes=(0, None, None, None)))(
        jnp.stack([keys, keys[::-1]]), state, acts, p)
    flat = single.vstep(keys[::-1], state, acts, p)
    _leaves_close(jax.tree.map(lambda x: x[1], nested), flat)


def test_no_retracing_after_the_first_step(env):
    """The state a step returns has the reset's shapes and dtypes: the step compiles once."""
    p = env.default_params
    chex.clear_trace_counter()               # chex counts traces per function, across the env configs
    step = jax.jit(chex.assert_max_traces(env.step_batch, n=1))
    # B envs: the program compiled_step(env) compiles, so the session's compilation cache serves it
    obs, state = compiled_reset(env, B)(jax.random.key(0), p)
    for t in range(4):
        a = env.action_space.sample(jax.random.key(t), (B,))
        obs, state, *_ = step(jax.random.key(100 + t), state, a, p)


def _scene(env, vehicles, ego=(100.0, 0.0, 10.0), params=None):
    """A hand-built scene, repeated over the B environments of the shared compiled step.

    ego = (s, d, v); vehicles = [(s, d, v)] with v0 = v.
    """
    s, d, v = (np.asarray(x, np.float32) for x in zip(*vehicles)) if vehicles else (np.zeros(0),) * 3
    rep = lambda x: np.repeat(np.asarray(x, np.float32)[..., None], B, axis=-1)
    e = env.ego_from(*(rep(x) for x in ego))
    t = env.traffic_from(e.s, rep(s), rep(d), rep(v), params=params)
    return env.state_from(e, t, params)


def _run(env, state, action, params, steps):
    step = compiled_step(env)
    actions = jnp.broadcast_to(jnp.asarray(action, jnp.float32), (B,) + env.action_shape)
    outs = []
    for t in range(steps):
        obs, state, r, te, tr, info = step(jax.random.key(t), state, actions, params)
        outs.append((float(r[0]), bool(te[0]), bool(tr[0]), jax.tree.map(lambda x: x[0], info)))
        if te[0] or tr[0]:
            break
    return state, outs


def test_collision_gives_minus_ten_and_terminates():
    env = make_env("paper")
    p = env.default_params
    _, state = _scene(env, [(118.0, 0.0, 0.0)], ego=(100.0, 0.0, 15.0), params=p)  # stopped car 13 m ahead
    _, outs = _run(env, state, [1.0, 0.0, 0.0], p, 5)   # full speed ahead, keep d ~ road centre... d_f=1.75
    r, te, tr, info = outs[-1]
    assert r == -10.0 and te and not tr and bool(info["collision"]) and not bool(info["success"])
    assert float(info["reward_terms"]["collision"]) == -10.0


def test_offroad_gives_minus_ten_and_terminates_in_paper():
    env = make_env("paper")
    p = env.default_params
    _, state = _scene(env, [], ego=(100.0, 7.0, 10.0), params=p)
    _, outs = _run(env, state, [0.0, 1.0, -1.0], p, 6)     # steer for the left edge in 3 s
    r, te, tr, info = outs[-1]
    assert r == -10.0 and te and bool(info["offroad"]) and not bool(info["collision"])


def test_reaching_the_episode_distance_terminates_as_success():
    env = make_env("paper")
    p = env.default_params.replace(episode_distance=40.0)
    _, state = _scene(env, [], ego=(100.0, 0.0, 12.0), params=p)
    _, outs = _run(env, state, [0.0, -0.5, 0.0], p, 10)     # keep ~12.5 m/s in lane 0 (d_f = 0)
    r, te, tr, info = outs[-1]
    assert te and not tr and bool(info["success"]) and r > 0
    assert len(outs) == 4 and float(info["distance"]) >= 40.0


def test_step_limit_truncates_without_terminating():
    env = make_env("paper")
    p = env.default_params.replace(max_steps=3)
    _, state = _scene(env, [], ego=(100.0, 0.0, 12.0), params=p)
    _, outs = _run(env, state, [0.0, -0.5, 0.0], p, 10)
    assert len(outs) == 3
    r, te, tr, info = outs[-1]
    assert tr and not te and bool(info["episode_done"]) and int(info["episode_length"]) == 3


def test_auto_reset_returns_final_obs_and_a_fresh_episode():
    env = make_env("paper")
    p = env.default_params.replace(max_steps=2)
    _, state = _scene(env, [], ego=(100.0, 0.0, 12.0), params=p)
    step = compiled_step(env)
    a = jnp.broadcast_to(jnp.asarray([0.0, -0.5, 0.0]), (B, 3))
    obs, state, *_ = step(jax.random.key(0), state, a, p)
    obs, state, r, te, tr, info = step(jax.random.key(1), state, a, p)
    assert bool(tr[0])
    assert int(state.step[0]) == 0 and float(state.episode_return[0]) == 0.0
    assert not np.allclose(np.asarray(info["final_obs"]), np.asarray(obs))
    # A fresh history repeats its first row.
    np.testing.assert_array_equal(np.asarray(obs[0, 0]), np.asarray(obs[0, -1]))
    # The final observation shows the ego where the episode ended (lane 0, 2 s on).
    assert float(info["final_obs"][0, -1, 0]) == pytest.approx(float(info["distance"][0]) / 500.0, abs=1e-5)


def _reset_and_random_actions(preset):
    """The preset's continuous env, its default params, a reset of B envs (key 0) and random actions (key 1)."""
    env = make_env(preset)
    p = env.default_params
    _, state = compiled_reset(env, B)(jax.random.key(0), p)
    return env, p, state, env.action_space.sample(jax.random.key(1), (B,))


@pytest.mark.parametrize("preset", ["paper", "reference"])
def test_out_of_range_actions_are_clipped(preset):
    env, p, state, a = _reset_and_random_actions(preset)
    big = a * 7.0
    o1, s1, r1, *_ = compiled_step(env)(jax.random.key(2), state, jnp.clip(big, -1, 1), p)
    o2, s2, r2, *_ = compiled_step(env)(jax.random.key(2), state, big, p)
    np.testing.assert_array_equal(np.asarray(o1), np.asarray(o2))
    np.testing.assert_array_equal(np.asarray(r1), np.asarray(r2))


def test_discrete_actions_are_clipped_to_the_three_commands():
    env = make_env("paper", "discrete")
    p = env.default_params
    obs, state = compiled_reset(env, B)(jax.random.key(0), p)
    a = jnp.arange(B, dtype=jnp.int32) % 3
    o1, *_ = compiled_step(env)(jax.random.key(2), state, a, p)
    o2, *_ = compiled_step(env)(jax.random.key(2), state, jnp.where(a == 2, 9, a), p)
    np.testing.assert_array_equal(np.asarray(o1), np.asarray(o2))


@pytest.mark.parametrize("preset", ["paper", "reference"])
def test_nan_actions_hold_and_are_flagged(preset):
    env, p, state, a = _reset_and_random_actions(preset)
    a = a.at[::2].set(jnp.nan)
    obs, s, r, te, tr, info = compiled_step(env)(jax.random.key(2), state, a, p)
    flags = np.asarray(info["invalid_action"])
    assert flags[::2].all() and not flags[1::2].any()
    assert np.isfinite(np.asarray(obs)).all() and np.isfinite(np.asarray(r)).all()
    for leaf in jax.tree.leaves(s):            # (inf is legitimate: "no leader", "no TTC yet")
        assert not np.isnan(np.asarray(leaf, np.float64)).any()
    # Hold keeps the lane: the NaN-driven egos are still in their starting lanes.
    lanes0 = np.asarray(env.lanes.index(state.ego.d))
    lanes1 = np.asarray(env.lanes.index(s.ego.d))
    held = flags & ~np.asarray(te | tr)
    np.testing.assert_array_equal(lanes0[held], lanes1[held])


@pytest.mark.slow
@pytest.mark.parametrize("preset, options, n", [("paper", {}, 256), ("reference", {}, 256),
                                               ("paper", {"tracking": "controller"}, 1024),
                                               ("paper", {"realism": "realistic", "leader_search": "lane_order"}, 256)],
                         ids=["paper", "reference", "paper-tracked", "paper-realistic-lane-order"])
def test_no_nan_or_inf_over_1000_random_steps(preset, options, n):
    """And no NaN anywhere: not in any output, not in the state (the tracked ego's body included);
    1024 envs for the tracked ego, the vehicle model's check (256 for the planned egos)."""
    env = make_env(preset, **options)

    def fold(acc, out):
        bad, dones = acc
        obs, state, r, te, tr, info = out
        finite = jnp.all(jnp.isfinite(obs)) & jnp.all(jnp.isfinite(r))
        finite &= jnp.all(jnp.isfinite(state.ego.s)) & jnp.all(jnp.isfinite(state.traffic.v))
        finite &= ~jnp.any(jnp.stack([jnp.any(jnp.isnan(x)) for x in jax.tree.leaves((obs, r, info, state))
                                      if jnp.issubdtype(x.dtype, jnp.floating)]))
        return bad + (~finite).astype(jnp.int32), dones + (te | tr).sum()

    act = lambda k: env.action_space.sample(k, (n,))
    run = folded_rollout(env, env.default_params, n, 1000, act, fold, (jnp.int32(0), jnp.int32(0)))
    bad, dones = run(jax.random.key(11))
    assert int(bad) == 0
    assert int(dones) > 1000      # episodes really end and restart throughout


def test_tick_traces_match_closed_forms_on_the_loop():
    """Constant speed in lane 0: yaw rate = kappa * v, no jerk, TTC from a slower leader."""
    env = make_env("paper")
    p = env.default_params.replace(obs_noise=0.0, max_steps=1000, episode_distance=1e5)
    road = env.road
    v = 12.0
    # Start each of the B egos somewhere else on the loop; a slower car far ahead in lane 0.
    s0 = np.linspace(0.0, float(road.length), B, endpoint=False).astype(np.float32)
    ego = env.ego_from(s0, np.zeros(B), np.full(B, v))
    lead_s = s0 + 80.0
    traffic = env.traffic_from(ego.s, lead_s[None], np.zeros((1, B)), np.full((1, B), 8.0), params=p)
    _, state = env.state_from(ego, traffic, p)
    hold = jnp.broadcast_to(jnp.asarray([v / 12.5 - 1.0, -0.25, 0.0]), (B, 3))  # v_f = v, d_f = 0
    obs, state, r, te, tr, info = compiled_step(env)(jax.random.key(0), state, hold, p)
    ticks = jax.tree.map(np.asarray, info["ticks"])
    s_ticks = ticks["s"]
    kappa = np.asarray(curvature(road, s_ticks))
    # Skip ticks that straddle a segment joint (the curvature jumps there).
    kappa_prev = np.asarray(curvature(road, s_ticks - v * 0.1))
    steady = kappa_prev == kappa
    np.testing.assert_allclose(ticks["yaw_rate"][steady], (kappa * v)[steady], atol=2e-3)
    np.testing.assert_allclose(ticks["speed"], v, atol=1e-4)
    assert np.abs(ticks["jerk"]).max() < 1e-3
    # The leader (a car, 4.8 m) starts 80 m ahead, centre to centre, and we close at 4 m/s.
    gap0 = 80.0 - 0.5 * (5.0 + 4.8)
    t = 0.1 * np.arange(1, 11)
    expected_gap = gap0 - (v - 8.0) * t
    np.testing.assert_allclose(ticks["lead_gap"], np.broadcast_to(expected_gap, ticks["lead_gap"].shape),
                               atol=0.05)
    np.testing.assert_allclose(ticks["ttc"], np.broadcast_to(expected_gap / (v - 8.0), ticks["ttc"].shape),
                               rtol=2e-2)


@pytest.mark.parametrize("change, message", [
    ({"max_steps": -5}, "max_steps: must be >= 1"), ({"dt": 0.0}, "dt: must be > 0"),
    ({"dt": float("nan")}, "dt: must be finite"), ({"v_target": float("inf")}, "v_target: must be finite"),
    ({"dt": 2.0}, "dt: a tick is at most 1 s"), ({"obs_noise": -0.1}, "obs_noise: must be >= 0"),
    ({"density_min": 0.9, "density_max": 0.5}, "density_min: must not exceed density_max"),
])
def test_params_outside_their_physical_range_are_named(change, message):
    for preset in ("paper", "reference"):
        check_params(make_env(preset).default_params)             # the presets' defaults are in range
    with pytest.raises(ValueError, match=message):
        check_params(make_env("paper").default_params.replace(**change))
