"""A kinematic bicycle and the controller that makes it follow a Frenet plan.

**Vehicle.** The kinematic bicycle referenced at the centre of gravity
(Kong, Pfeiffer, Schildbach, Borrelli, "Kinematic and dynamic vehicle models
for autonomous driving control design", IEEE IV 2015), written in the road's
Frenet frame::

    beta  = atan(l_r / L * tan(delta))          slip angle of the centre of gravity
    s_dot = v cos(psi + beta) / (1 - kappa d)
    d_dot = v sin(psi + beta)
    psi_dot = v sin(beta) / l_r - kappa s_dot    heading relative to the road tangent
    v_dot = a

``delta`` is the front wheel angle, ``v`` the speed of the centre of gravity,
``kappa`` the reference line's curvature at ``s``.  The actuators are what
keep a real car off its plan: the wheel angle moves at most
``max_steer_rate`` and stays within ``max_steer``; the acceleration follows
its command through a first-order lag ``accel_lag`` (powertrain and brakes)
within ``[-b_max, a_max]``.

**Controller** (one update per tick, like the paper's 10 Hz CARLA controller).
It tracks the plan in time, as the plan is a spatiotemporal trajectory:

* longitudinal: ``a_cmd = s_ddot_ref + k_speed (s_dot_ref - s_dot)``
  (feed-forward plus proportional speed feedback);
* lateral: the lateral acceleration wanted,
  ``d_ddot* = d_ddot_ref + 2 zeta w (d_dot_ref - d_dot) + w^2 (d_ref - d)``
  (a critically damped second-order error for ``zeta = 1``), becomes a course
  rate ``chi_dot* = (d_ddot* - v_dot sin chi) / (v cos chi)`` and the wheel
  angle whose yaw rate gives it, road curvature included:
  ``sin(beta*) = l_r (chi_dot* + kappa s_dot) / v``.

On a straight road at constant speed and small angles the lateral error
then obeys ``e'' + 2 zeta w e' + w^2 e = 0``, the closed form the tests check.

Integration: the actuators update first, then the kinematics take one
midpoint (RK2) step with the new wheel angle and acceleration held over the
tick; the speed stops at 0 instead of reversing.  All arrays broadcast; no
axis is special.  Units are SI, angles in radians.
"""
from __future__ import annotations

import jax.numpy as jnp
from flax import struct

__all__ = ["VehicleParams", "TrackerParams", "BodyState", "Reference", "initial_body", "control", "advance",
           "track_tick"]

F = jnp.ndarray

# Below this speed [m/s] the lateral law divides by this speed instead: at a
# standstill no wheel angle moves the car sideways.
_SPEED_FLOOR = 1.0
# |sin(beta)| is kept below this so that the wheel angle stays finite.
_MAX_SIN_BETA = 0.95


@struct.dataclass
class VehicleParams:
    """A mid-size sedan's geometry and actuator limits (traced).

    Defaults: a Tesla Model 3 (CARLA's ``vehicle.tesla.model3``): wheelbase
    2.875 m, centre of gravity mid-wheelbase; 11.7 m turning circle, so a
    front wheel angle of at most ``asin(2.875 / 5.85)`` = 0.51 rad; a
    10.3 : 1 steering ratio, so 360 deg/s at the steering wheel is 0.61 rad/s
    at the road wheels.  The acceleration and braking limits are the env's
    ``ego_a_max`` / ``ego_b_max``.
    """

    wheelbase: F = 2.875
    """m, front to rear axle."""
    rear_to_cg: F = 1.4375
    """m, rear axle to the centre of gravity (l_r)."""
    max_steer: F = 0.51
    """rad, largest front wheel angle."""
    max_steer_rate: F = 0.61
    """rad/s, fastest change of the wheel angle."""
    accel_lag: F = 0.3
    """s, time constant of the first-order lag from commanded to actual acceleration."""


@struct.dataclass
class TrackerParams:
    """Gains of the plan-tracking controller (traced)."""

    lateral_bandwidth: F = 1.5
    """rad/s, w: natural frequency of the lateral error dynamics."""
    lateral_damping: F = 1.0
    """zeta: damping ratio of the lateral error dynamics (1 = critically damped)."""
    speed_gain: F = 1.0
    """1/s, k_speed: proportional gain on the speed error."""


@struct.dataclass
class BodyState:
    """The tracked vehicle's own state beyond its Frenet position (arrays of one shape)."""

    psi: F       # rad, heading relative to the road tangent
    steer: F     # rad, front wheel angle
    speed: F     # m/s, speed of the centre of gravity
    accel: F     # m/s^2, actual longitudinal acceleration


@struct.dataclass
class Reference:
    """What the plan asks for now (arrays of one shape): Frenet rates and the longitudinal acceleration."""

    s_dot: F
    s_ddot: F
    d: F
    d_dot: F
    d_ddot: F


def _beta_for(sin_beta):
    return jnp.arcsin(jnp.clip(sin_beta, -_MAX_SIN_BETA, _MAX_SIN_BETA))


def initial_body(speed, kappa, vehicle: VehicleParams) -> BodyState:
    """A vehicle driving straight along the road at ``speed``, wheels set for its curvature ``kappa``."""
    speed = jnp.asarray(speed, jnp.float32)
    beta = _beta_for(vehicle.rear_to_cg * kappa + jnp.zeros_like(speed))
    steer = jnp.arctan(vehicle.wheelbase / vehicle.rear_to_cg * jnp.tan(beta))
    zero = jnp.zeros_like(speed)
    return BodyState(psi=zero - beta, steer=steer, speed=speed, accel=zero)


def control(body: BodyState, d, s_dot, d_dot, kappa, ref: Reference, accel_cmd, vehicle: VehicleParams,
            tracker: TrackerParams, a_max, b_max, dt):
    """One controller update: the new ``(steer, accel)`` after the actuators' limits and lag.

    ``accel_cmd`` is an extra longitudinal command (e.g. an IDM's) added to the
    speed loop's; pass 0 to track the reference speed alone, or pass the
    command with ``tracker.speed_gain`` and ``ref.s_ddot`` zeroed.
    """
    w, zeta = tracker.lateral_bandwidth, tracker.lateral_damping
    a_cmd = ref.s_ddot + tracker.speed_gain * (ref.s_dot - s_dot) + accel_cmd
    a_cmd = jnp.clip(a_cmd, -b_max, a_max)
    # First-order lag, discretised exactly for a command held over the tick.
    accel = body.accel + (a_cmd - body.accel) * (1.0 - jnp.exp(-dt / vehicle.accel_lag))
    accel = jnp.clip(accel, -b_max, a_max)

    beta = jnp.arctan(vehicle.rear_to_cg / vehicle.wheelbase * jnp.tan(body.steer))
    chi = body.psi + beta
    v = jnp.maximum(body.speed, _SPEED_FLOOR)
    d_ddot_goal = ref.d_ddot + 2.0 * zeta * w * (ref.d_dot - d_dot) + w * w * (ref.d - d)
    chi_rate = (d_ddot_goal - accel * jnp.sin(chi)) / (v * jnp.cos(chi))
    beta_goal = _beta_for(vehicle.rear_to_cg * (chi_rate + kappa * s_dot) / v)
    steer_goal = jnp.arctan(vehicle.wheelbase / vehicle.rear_to_cg * jnp.tan(beta_goal))
    step = vehicle.max_steer_rate * dt
    steer = body.steer + jnp.clip(steer_goal - body.steer, -step, step)
    steer = jnp.clip(steer, -vehicle.max_steer, vehicle.max_steer)
    return steer, accel


def _rates(d, psi, v, beta, kappa, l_r):
    s_dot = v * jnp.cos(psi + beta) / (1.0 - kappa * d)
    d_dot = v * jnp.sin(psi + beta)
    psi_dot = v * jnp.sin(beta) / l_r - kappa * s_dot
    return s_dot, d_dot, psi_dot


def advance(d, body: BodyState, steer, accel, kappa, vehicle: VehicleParams, dt):
    """One midpoint step of the bicycle with ``steer`` and ``accel`` held over ``dt``.

    Returns ``(ds, d_new, body_new, s_dot, d_dot, yaw_rate)``: the arc length
    travelled, the new offset and body, the Frenet rates at the end of the
    step, and the mean Cartesian yaw rate over it [rad/s].
    """
    l_r = vehicle.rear_to_cg
    beta = jnp.arctan(l_r / vehicle.wheelbase * jnp.tan(steer))
    v0 = body.speed
    # The speed stops at 0 within the tick instead of reversing: h is the time it moves.
    v1 = jnp.maximum(v0 + accel * dt, 0.0)
    h = jnp.where(v0 + accel * dt < 0.0, v0 / jnp.maximum(-accel, 1e-6), dt)
    s_dot0, d_dot0, psi_dot0 = _rates(d, body.psi, v0, beta, kappa, l_r)
    d_half = d + 0.5 * h * d_dot0
    psi_half = body.psi + 0.5 * h * psi_dot0
    v_half = v0 + 0.5 * h * accel
    s_dot_h, d_dot_h, psi_dot_h = _rates(d_half, psi_half, v_half, beta, kappa, l_r)
    ds = h * s_dot_h
    d1 = d + h * d_dot_h
    psi1 = body.psi + h * psi_dot_h
    s_dot1, d_dot1, _ = _rates(d1, psi1, v1, beta, kappa, l_r)
    yaw_rate = h * v_half * jnp.sin(beta) / (l_r * dt)
    new = BodyState(psi=psi1, steer=steer, speed=v1, accel=jnp.where(v1 > 0.0, accel, 0.0))
    return ds, d1, new, s_dot1, d_dot1, yaw_rate


def track_tick(d, s_dot, d_dot, body: BodyState, kappa, ref: Reference, accel_cmd, vehicle: VehicleParams,
               tracker: TrackerParams, a_max, b_max, dt):
    """:func:`control` then :func:`advance`: one tick of the tracked vehicle."""
    steer, accel = control(body, d, s_dot, d_dot, kappa, ref, accel_cmd, vehicle, tracker, a_max, b_max, dt)
    return advance(d, body, steer, accel, kappa, vehicle, dt)
