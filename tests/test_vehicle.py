"""The tracked vehicle (``jaxfrenet.sim.vehicle``) against closed forms and a float64 NumPy integration."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfrenet.env.highway import HighwayEnv
from jaxfrenet.sim.vehicle import BodyState, Reference, TrackerParams, VehicleParams, initial_body, track_tick

DT = 0.1
A_MAX, B_MAX = 4.0, 8.0


def numpy_tick(d, s_dot, d_dot, body, kappa, ref, cmd, car, gains, dt=DT):
    """The module's equations written again in float64 NumPy (scalars)."""
    psi, steer, v, acc = body
    L, lr = car["wheelbase"], car["rear_to_cg"]
    a_cmd = np.clip(ref["s_ddot"] + gains["speed_gain"] * (ref["s_dot"] - s_dot) + cmd, -B_MAX, A_MAX)
    acc = np.clip(acc + (a_cmd - acc) * (1 - np.exp(-dt / car["accel_lag"])), -B_MAX, A_MAX)
    beta = np.arctan(lr / L * np.tan(steer))
    chi = psi + beta
    vf = max(v, 1.0)
    w, z = gains["lateral_bandwidth"], gains["lateral_damping"]
    want = ref["d_ddot"] + 2 * z * w * (ref["d_dot"] - d_dot) + w * w * (ref["d"] - d)
    chi_rate = (want - acc * np.sin(chi)) / (vf * np.cos(chi))
    beta_goal = np.arcsin(np.clip(lr * (chi_rate + kappa * s_dot) / vf, -0.95, 0.95))
    goal = np.arctan(L / lr * np.tan(beta_goal))
    steer = np.clip(steer + np.clip(goal - steer, -car["max_steer_rate"] * dt, car["max_steer_rate"] * dt),
                    -car["max_steer"], car["max_steer"])
    beta = np.arctan(lr / L * np.tan(steer))

    def rates(d, psi, v):
        sd = v * np.cos(psi + beta) / (1 - kappa * d)
        return sd, v * np.sin(psi + beta), v * np.sin(beta) / lr - kappa * sd

    v1 = max(v + acc * dt, 0.0)
    h = v / -acc if v + acc * dt < 0 else dt
    _, dd0, pd0 = rates(d, psi, v)
    sdh, ddh, pdh = rates(d + 0.5 * h * dd0, psi + 0.5 * h * pd0, v + 0.5 * h * acc)
    d1, psi1 = d + h * ddh, psi + h * pdh
    sd1, dd1, _ = rates(d1, psi1, v1)
    return h * sdh, d1, (psi1, steer, v1, acc if v1 > 0 else 0.0), sd1, dd1


CAR = dict(wheelbase=2.875, rear_to_cg=1.4375, max_steer=0.51, max_steer_rate=0.61, accel_lag=0.3)
GAINS = dict(lateral_bandwidth=1.5, lateral_damping=1.0, speed_gain=1.0)


def _jax_tick():
    @jax.jit
    def tick(d, s_dot, d_dot, body, kappa, ref, cmd, car, gains):
        return track_tick(d, s_dot, d_dot, body, kappa, ref, cmd, car, gains, A_MAX, B_MAX, DT)
    return tick


@pytest.fixture(scope="module")
def tick():
    return _jax_tick()


def _simulate(tick, steps, d0, v0, ref_fn, kappa=0.0, car=CAR, gains=GAINS, cmd=0.0):
    """Runs both implementations side by side; returns arrays [steps, 4] of (d, s_dot, steer, speed)."""
    car_j, gains_j = VehicleParams(**car), TrackerParams(**gains)
    body = initial_body(jnp.float32(v0), jnp.float32(kappa), car_j)
    nb = tuple(float(x) for x in (body.psi, body.steer, body.speed, body.accel))
    d, sd, dd = jnp.float32(d0), jnp.float32(v0), jnp.float32(0.0)
    nd, nsd, ndd = float(d0), float(v0), 0.0
    out_j, out_n = [], []
    for k in range(steps):
        ref = ref_fn(k * DT)
        _, d, body, sd, dd, _ = tick(d, sd, dd, body, jnp.float32(kappa), Reference(**ref), jnp.float32(cmd),
                                     car_j, gains_j)
        _, nd, nb, nsd, ndd = numpy_tick(nd, nsd, ndd, nb, kappa, ref, cmd, car, gains)
        out_j.append((float(d), float(sd), float(body.steer), float(body.speed)))
        out_n.append((nd, nsd, nb[1], nb[2]))
    return np.asarray(out_j), np.asarray(out_n)


def test_speed_step_matches_the_discrete_closed_form(tick):
    """No lag, no feed-forward: e_k = e_0 (1 - k_v dt)^k exactly for a constant reference speed."""
    car = dict(CAR, accel_lag=1e-9)
    js, ns = _simulate(tick, 30, 0.0, 10.0, lambda t: dict(s_dot=11.0, s_ddot=0.0, d=0.0, d_dot=0.0, d_ddot=0.0),
                       car=car)
    k = np.arange(1, 31)
    closed = 11.0 - 1.0 * (1 - GAINS["speed_gain"] * DT) ** k
    np.testing.assert_allclose(js[:, 3], closed, atol=2e-5)
    np.testing.assert_allclose(ns[:, 3], closed, atol=1e-12)
    # and the continuous law it discretises, e_0 exp(-k_v t), within the Euler error
    np.testing.assert_allclose(js[:, 3], 11.0 - np.exp(-GAINS["speed_gain"] * DT * k), atol=0.02)


def test_speed_ramp_is_tracked_with_lag(tick):
    """A ramp with its acceleration fed forward: the error settles to 0 (and matches float64 NumPy)."""
    ramp = lambda t: dict(s_dot=8.0 + 1.5 * t, s_ddot=1.5, d=0.0, d_dot=0.0, d_ddot=0.0)
    js, ns = _simulate(tick, 100, 0.0, 8.0, ramp)
    np.testing.assert_allclose(js, ns, atol=2e-3)
    reference_speed = 8.0 + 1.5 * DT * np.arange(1, 101)
    assert abs(js[-1, 3] - reference_speed[-1]) < 0.01
    assert np.max(np.abs(js[:, 3] - reference_speed)) < 0.6


def test_lateral_step_is_the_critically_damped_closed_form(tick):
    """Straight road, constant speed, a 0.2 m step: e(t) = e_0 (1 + w t) exp(-w t)."""
    gains = dict(GAINS, lateral_bandwidth=1.0)
    car = dict(CAR, max_steer_rate=10.0)        # no rate limit: the linear law alone
    hold = lambda t: dict(s_dot=12.0, s_ddot=0.0, d=0.2, d_dot=0.0, d_ddot=0.0)
    js, ns = _simulate(tick, 80, 0.0, 12.0, hold, car=car, gains=gains)
    np.testing.assert_allclose(js[:, 0], ns[:, 0], atol=1e-5)
    t = DT * np.arange(1, 81)
    closed = 0.2 - 0.2 * (1 + t) * np.exp(-t)
    np.testing.assert_allclose(js[:, 0], closed, atol=0.01)


def test_lane_change_ramp_against_numpy_with_rate_limits(tick):
    """A quintic lane change of 3.5 m over 4 s: the float64 integration agrees, and the actuators stay in limits."""
    T = 4.0

    def quintic(t):
        tau = min(t / T, 1.0)
        d = 3.5 * (10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5)
        dd = 3.5 * (30 * tau ** 2 - 60 * tau ** 3 + 30 * tau ** 4) / T if t < T else 0.0
        ddd = 3.5 * (60 * tau - 180 * tau ** 2 + 120 * tau ** 3) / T ** 2 if t < T else 0.0
        return dict(s_dot=13.0, s_ddot=0.0, d=d, d_dot=dd, d_ddot=ddd)

    js, ns = _simulate(tick, 80, 0.0, 13.0, quintic)
    np.testing.assert_allclose(js, ns, atol=2e-3)
    steer = js[:, 2]
    assert np.all(np.abs(np.diff(steer)) <= CAR["max_steer_rate"] * DT + 1e-6)
    assert np.all(np.abs(steer) <= CAR["max_steer"] + 1e-6)
    want = np.asarray([quintic(DT * k)["d"] for k in range(1, 81)])
    assert np.max(np.abs(js[:, 0] - want)) < 0.15          # tracking error of the lane change
    assert abs(js[-1, 0] - 3.5) < 0.01                       # settled on the new lane


def test_steady_arc_keeps_its_offset(tick):
    """On a 75 m arc the wheels set by initial_body hold d = 0 and the heading on the road for 20 s."""
    kappa = 1.0 / 75.0
    hold = lambda t: dict(s_dot=14.0, s_ddot=0.0, d=0.0, d_dot=0.0, d_ddot=0.0)
    js, ns = _simulate(tick, 200, 0.0, 14.0, hold, kappa=kappa)
    assert np.max(np.abs(js[:, 0])) < 1e-3
    np.testing.assert_allclose(js, ns, atol=1e-3)


def test_speed_stops_at_zero(tick):
    body = BodyState(psi=jnp.float32(0.0), steer=jnp.float32(0.0), speed=jnp.float32(0.3), accel=jnp.float32(-8.0))
    ref = Reference(s_dot=jnp.float32(0.0), s_ddot=jnp.float32(-8.0), d=jnp.float32(0.0), d_dot=jnp.float32(0.0),
                    d_ddot=jnp.float32(0.0))
    ds, _, new, s_dot, _, _ = tick(jnp.float32(0.0), jnp.float32(0.3), jnp.float32(0.0), body, jnp.float32(0.0),
                                   ref, jnp.float32(0.0), VehicleParams(), TrackerParams())
    assert float(new.speed) == 0.0 and float(s_dot) == 0.0
    np.testing.assert_allclose(float(ds), 0.5 * 0.3 ** 2 / 8.0, rtol=1e-5)   # the stopping distance v^2 / 2b


# --------------------------------------------------------------------------- in the environment
@pytest.fixture(scope="module")
def tracked_env():
    return HighwayEnv("paper", tracking="controller", max_vehicles=4)


@functools.cache
def _compiled_step(env):
    return jax.jit(env.step_batch)


def _lane_keeping_error(env, s0, steps, num_envs=4):
    """Max |d| of egos keeping lane 0 at 14 m/s from arc length s0, the traffic parked far away."""
    params = env.default_params.replace(obs_noise=0.0)
    ego = env.ego_from(jnp.full((num_envs,), s0), jnp.zeros(num_envs), jnp.full((num_envs,), 14.0))
    traffic = env.traffic_from(ego.s, jnp.full((1, num_envs), s0 + 1500.0), jnp.zeros((1, num_envs)),
                               jnp.full((1, num_envs), 14.0), params=params)
    _, state = env.state_from(ego, traffic, params)
    # The action that asks for 14 m/s on lane 0's centre over the longest horizon.
    unlerp = lambda x, lo, hi: 2.0 * (x - lo) / (hi - lo) - 1.0
    keep = jnp.tile(jnp.asarray([unlerp(14.0, params.v_f_min, params.v_f_max),
                                 unlerp(0.0, params.d_f_min, params.d_f_max), 1.0]), (num_envs, 1))
    worst = 0.0
    for i in range(steps):
        _, state, _, te, tr, info = _compiled_step(env)(jax.random.key(i), state, keep, params)
        assert not bool(jnp.any(te | tr)), "the episode ended"
        worst = max(worst, float(jnp.max(jnp.abs(info["ticks"]["d"]))))
    return worst


def test_tracking_error_is_bounded_on_a_straight_and_the_tightest_bend(tracked_env):
    road = tracked_env.road
    kappa = np.asarray(road.seg_kappa)
    tight = int(np.argmax(np.abs(kappa)))
    assert abs(1.0 / kappa[tight]) == pytest.approx(75.0, rel=1e-3)
    straight = int(np.argmax((kappa == 0) * np.asarray(road.seg_len)))
    # Enter the tightest bend 20 m before it starts (the curvature steps there) and drive through it.
    s_bend = float(road.seg_s0[tight]) - 20.0
    s_straight = float(road.seg_s0[straight]) + 10.0
    assert _lane_keeping_error(tracked_env, s_straight, 8) < 0.02
    bend_error = _lane_keeping_error(tracked_env, s_bend, 8)
    assert bend_error < 0.3, bend_error
