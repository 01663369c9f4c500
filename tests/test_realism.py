"""The realism options: heterogeneous drivers, cut-ins, the sensor the baselines plan on, and the settings."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import OPTIMISED, compiled_reset, make_env

from jaxfrenet import config as C
from jaxfrenet import evaluate as E
from jaxfrenet.agents import baselines as BL
from jaxfrenet.env import dynamics
from jaxfrenet.env.highway import REALISTIC, HighwayEnv


def _hold_action(params, v, d, n):
    """The continuous action asking for speed ``v`` on offset ``d`` over the longest horizon, [n, 3]."""
    unlerp = lambda x, lo, hi: 2.0 * (x - lo) / (hi - lo) - 1.0
    return jnp.tile(jnp.asarray([unlerp(v, params.v_f_min, params.v_f_max),
                                 unlerp(d, params.d_f_min, params.d_f_max), 1.0]), (n, 1))


def test_realistic_setting_turns_on_its_options_and_an_explicit_option_wins():
    env = HighwayEnv("paper", realism="realistic")
    assert (env.tracking, env.traffic_lane_changes, env.cut_ins, env.sensor_latency) == ("controller", True, True, 2)
    for k, v in REALISTIC["params"].items():
        assert float(getattr(env.default_params, k)) == pytest.approx(v)
    assert env.options.leader_search == "lane_order"
    mixed = HighwayEnv("paper", realism="realistic", tracking="ideal", sensor_latency=0, leader_search="all_pairs")
    assert (mixed.tracking, mixed.sensor_latency, mixed.cut_ins) == ("ideal", 0, True)
    assert mixed.options.leader_search == "all_pairs"
    ideal = HighwayEnv("paper")
    assert (ideal.tracking, ideal.cut_ins, ideal.sensor_latency) == ("ideal", False, 0)
    assert ideal.options.leader_search == HighwayEnv("paper", traffic_lane_changes=True).options.leader_search \
        == "all_pairs"
    assert float(ideal.default_params.cut_in_rate) == 0.0 and float(ideal.default_params.driver_spread) == 0.0
    with pytest.raises(ValueError, match="realism"):
        HighwayEnv("paper", realism="carla")
    with pytest.raises(ValueError, match="tracking"):
        HighwayEnv("paper", tracking="pid")
    with pytest.raises(ValueError, match="sensor_latency"):
        HighwayEnv("paper", sensor_latency=11)


def test_a_generated_scenarios_first_row_from_the_lane_blocks_is_the_general_searchs():
    # Where traffic changes lanes the rows search every vehicle, but a scenario just generated is still in
    # the generator's lane blocks, at lane centres: the cheaper search it gets must give the same bits.
    env = HighwayEnv("paper", realism="realistic")
    opts, params = env.options, env.default_params.replace(density_min=0.1, density_max=1.0)
    assert opts.lane_blocks is None and opts.scenario_lane_blocks == 5
    history = jax.jit(lambda key, generated: dynamics.new_state(
        opts, dynamics.fresh_episodes(opts, key, params, 256), params, generated=generated).history,
        static_argnums=1)
    for seed in range(2):
        blocks, general = history(jax.random.key(seed), True), history(jax.random.key(seed), False)
        np.testing.assert_array_equal(np.asarray(blocks), np.asarray(general))
        assert (np.asarray(general)[:, 0, 2:] > -1.0).mean() > 0.2      # occupied regions, not an empty road


def test_driver_spread_draws_one_aggressiveness_per_driver():
    env = make_env("paper")
    pool = env.default_params.pool
    reset = compiled_reset(env, 256)
    _, flat = reset(jax.random.key(0), env.default_params)
    _, spread = reset(jax.random.key(0), env.default_params.replace(driver_spread=0.25))
    act = np.asarray(flat.traffic.active)
    kind = np.asarray(flat.traffic.kind)[act]
    # spread 0: the pool's values exactly; the draw does not move any vehicle
    np.testing.assert_array_equal(np.asarray(flat.traffic.time_headway)[act], np.asarray(pool.time_headway)[kind])
    np.testing.assert_array_equal(np.asarray(flat.traffic.s), np.asarray(spread.traffic.s))
    # spread 0.25: log factors with std 0.25 (clipped at 2.5 sd), the same factor on all four parameters
    log_t = np.log(np.asarray(pool.time_headway)[kind] / np.asarray(spread.traffic.time_headway)[act])
    log_a = np.log(np.asarray(spread.traffic.a_max)[act] / np.asarray(pool.a_max)[kind])
    log_s0 = np.log(np.asarray(pool.min_gap)[kind] / np.asarray(spread.traffic.min_gap)[act])
    log_b = np.log(np.asarray(spread.traffic.b)[act] / np.asarray(pool.b)[kind])
    assert log_t.size > 2000
    assert np.std(log_t) == pytest.approx(0.25, rel=0.06)
    assert abs(np.mean(log_t)) < 0.02
    assert np.max(np.abs(log_t)) <= 2.5 * 0.25 + 1e-5
    for other in (log_a, log_s0, log_b):
        np.testing.assert_allclose(other, log_t, atol=1e-5)


def _beside_scene(env, params, gap, n=2):
    """The ego at 12 m/s in lane 0 and one car in lane 1 whose bumper gap ahead of the ego is ``gap``."""
    ego = env.ego_from(jnp.full((n,), 100.0), jnp.zeros(n), jnp.full((n,), 12.0))
    car_s = 100.0 + 0.5 * (env.ego_length + 4.8) + gap
    traffic = env.traffic_from(ego.s, jnp.full((1, n), car_s), jnp.full((1, n), env.lanes.width),
                               jnp.full((1, n), 12.0), params=params)
    return env.state_from(ego, traffic, params)[1]


CUT_IN_ENV = HighwayEnv("paper", cut_ins=True, max_vehicles=4)
CUT_IN_ENVS = 4096


@functools.cache
def _cut_in_step():
    env, n = CUT_IN_ENV, CUT_IN_ENVS
    return jax.jit(lambda k, s, p: env.step_batch(k, s, _hold_action(p, 12.0, 0.0, n), p),
                   compiler_options=OPTIMISED)          # 4096 envs: runs longer than it compiles


def test_cut_in_starts_at_its_rate_and_gap():
    env, step = CUT_IN_ENV, _cut_in_step()
    certain = env.default_params.replace(cut_in_rate=1e4, obs_noise=0.0)
    _beside = functools.partial(_beside_scene, n=CUT_IN_ENVS)
    # A car 8 m ahead in the next lane cuts in; with the rate 0 it stays.
    state = _beside(env, certain, 8.0)
    for i in range(4):
        _, state, *_ = step(jax.random.key(i), state, certain)
    assert np.allclose(np.asarray(state.traffic.d[0]), 0.0, atol=1e-4)        # in the ego's lane after 3 s
    still = _beside(env, certain.replace(cut_in_rate=0.0), 8.0)
    _, still, *_ = step(jax.random.key(0), still, certain.replace(cut_in_rate=0.0))
    assert np.allclose(np.asarray(still.traffic.d[0]), env.lanes.width)
    # Outside [cut_in_gap_min, cut_in_gap_max] nobody cuts in.
    far = _beside(env, certain, 30.0)
    _, far, *_ = step(jax.random.key(0), far, certain)
    assert np.allclose(np.asarray(far.traffic.d[0]), env.lanes.width)


def test_cut_in_rate_is_a_per_second_poisson_rate():
    """Over many one-car scenes the share of steps that start a cut-in is 1 - exp(-rate * step time)."""
    env, n = CUT_IN_ENV, CUT_IN_ENVS
    params = env.default_params.replace(cut_in_rate=0.2, obs_noise=0.0)
    _, after, *_ = _cut_in_step()(jax.random.key(3), _beside_scene(env, params, 8.0, n), params)
    started = np.mean(np.asarray(after.traffic.lc_t[0]) < params.traffic_lane_change_duration)
    expected = 1.0 - np.exp(-0.2 * 1.0)
    assert started == pytest.approx(expected, abs=4 * np.sqrt(expected * (1 - expected) / n))


def test_sensor_latency_reports_the_traffic_that_many_ticks_ago():
    """After one step of T ticks, the sensed traffic is where a (T - L)-tick step leaves it."""
    T, L = 10, 3
    lagged = HighwayEnv("paper", ticks_per_step=T, sensor_latency=L, max_vehicles=8)
    short = HighwayEnv("paper", ticks_per_step=T - L, max_vehicles=8)
    params = lagged.default_params
    n = 16
    _, state = compiled_reset(lagged, n)(jax.random.key(1), params)
    _, state_short = compiled_reset(short, n)(jax.random.key(1), params)
    action = _hold_action(params, 12.0, 0.0, n)
    _, after, _, te, tr, _ = jax.jit(lagged.step_batch)(jax.random.key(2), state, action, params)
    _, after_short, *_ = jax.jit(short.step_batch)(jax.random.key(2), state_short, action, params)
    live = ~np.asarray(te | tr)
    assert live.sum() > n // 2
    for i, name in enumerate(("s", "d", "v")):
        np.testing.assert_allclose(np.asarray(after.sensed[i])[:, live],
                                   np.asarray(getattr(after_short.traffic, name))[:, live], atol=1e-4)


def test_perceive_adds_the_observation_noise_and_range():
    env = make_env("paper")
    params = env.default_params
    _, state = compiled_reset(env, 256)(jax.random.key(0), params.replace(density_min=1.0))
    seen = jax.jit(env.perceive)(state, jax.random.key(1), params)
    tr = state.traffic
    ds = np.asarray(jax.numpy.abs(env.options.offsets(state.ego, tr)[0]))
    act = np.asarray(tr.active)
    np.testing.assert_array_equal(np.asarray(seen.active), act & (ds <= float(params.sensing_range)))
    both = act & np.asarray(seen.active) & (np.asarray(tr.v) > 2.0)
    err_s = ((np.asarray(seen.s) - np.asarray(tr.s) + 1500) % env.road.length - 1500)[both]
    err_d = (np.asarray(seen.d) - np.asarray(tr.d))[both]
    err_v = (np.asarray(seen.v) - np.asarray(tr.v))[both]
    noise = float(params.obs_noise)
    assert np.std(err_s) == pytest.approx(noise * float(params.sensing_range), rel=0.05)
    assert np.std(err_d) == pytest.approx(noise * 2 * env.lanes.width, rel=0.05)
    assert np.std(err_v) == pytest.approx(noise * float(params.v_max), rel=0.05)


def test_a_noiseless_unlimited_sensor_reports_the_exact_traffic():
    """With no noise and no range limit the sensor view is the state (so a sensor baseline is the exact one)."""
    env = make_env("paper")
    params = env.default_params.replace(obs_noise=0.0, sensing_range=1e4)
    _, state = compiled_reset(env, 256)(jax.random.key(0), params)
    seen = jax.jit(env.perceive)(state, jax.random.key(1), params)
    for a, b in zip(jax.tree.leaves(seen), jax.tree.leaves(state.traffic)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="perception"):
        BL.make_policy(env, params, "safe", "lidar")
    with pytest.raises(ValueError, match="needs a key"):
        BL.make_policy(env, params, "safe", "sensor")(state)


def test_the_command_line_knows_the_realism_keys():
    cfg = C.parse(["algo=ddpg", "env.realism=realistic"])
    assert cfg.env.params.cut_in_rate == pytest.approx(REALISTIC["params"]["cut_in_rate"])
    env = C.make_env(cfg)
    assert env.tracking == "controller" and env.cut_ins
    assert cfg.env.leader_search == "auto" and env.options.leader_search == "lane_order"
    env = C.make_env(C.parse(["algo=ddpg", "env.realism=realistic", "env.leader_search=all_pairs"]))
    assert env.options.leader_search == "all_pairs"
    cfg = C.parse(["algo=ddpg", "env.tracking=controller"])
    env = C.make_env(cfg)
    assert env.tracking == "controller" and not env.cut_ins and env.realism == "ideal"
    with pytest.raises(C.ConfigError, match="env.leader_search"):
        C.parse(["env.leader_search=sorted"])
    with pytest.raises(C.ConfigError, match="env.realism"):
        C.parse(["env.realism=carla"])
    with pytest.raises(C.ConfigError, match="env.tracking"):
        C.parse(["env.tracking=pid"])
    with pytest.raises(C.ConfigError, match="baseline_perception"):
        E._parse(["agents=safe", "baseline_perception=lidar"])
    with pytest.raises(C.ConfigError, match="env.realism"):
        E._parse(["agents=safe", "env.realism=carla"])
