"""Environment state and parameter pytrees.

``EnvParams`` holds the numbers that may be traced (swept, vmapped, tuned)
without recompiling; sizes and modes live in the static config of
:class:`jaxfrenet.env.highway.HighwayEnv`.  Units are SI throughout.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxfrenet.sim.idm import IDMParams
from jaxfrenet.sim.mobil import MOBILParams
from jaxfrenet.sim.planner import LatticeParams
from jaxfrenet.sim.vehicle import BodyState, TrackerParams, VehicleParams

__all__ = ["VehiclePool", "EnvParams", "EgoState", "TrafficState", "EnvState", "check_params"]

F = jnp.ndarray


@struct.dataclass
class VehiclePool:
    """Vehicle types that traffic is drawn from (one entry per type, arrays [K]).

    The paper drew "vehicles with various dynamics" from CARLA's blueprint
    pool.  Default pool (``paper`` preset), ours:

    ======  =====  ======  =====  ======  =====  =====  ======
    type    prob   length  a_max    b       T      s0   v0 x
    ======  =====  ======  =====  ======  =====  =====  ======
    car     0.65    4.8     1.0    1.7     1.6    2.0    1.00
    van     0.20    5.5     0.9    1.5     1.7    2.5    0.95
    truck   0.15   10.0     0.6    1.2     1.9    3.0    0.85
    ======  =====  ======  =====  ======  =====  =====  ======

    ``v0 x`` scales the lane's speed to a type's desired speed.  The car row is
    the paper code's IDM.  All types are 2.0 m wide.
    """

    prob: F
    length: F
    width: F
    a_max: F
    b: F
    time_headway: F
    min_gap: F
    speed_factor: F

    @staticmethod
    def paper() -> VehiclePool:
        a = lambda *v: jnp.asarray(v, jnp.float32)
        return VehiclePool(prob=a(0.65, 0.20, 0.15), length=a(4.8, 5.5, 10.0),
                           width=a(2.0, 2.0, 2.0), a_max=a(1.0, 0.9, 0.6), b=a(1.7, 1.5, 1.2),
                           time_headway=a(1.6, 1.7, 1.9), min_gap=a(2.0, 2.5, 3.0),
                           speed_factor=a(1.0, 0.95, 0.85))

    @staticmethod
    def reference() -> VehiclePool:
        """The released code's single blueprint (a Mercedes coupe) with the code's IDM."""
        a = lambda *v: jnp.asarray(v, jnp.float32)
        return VehiclePool(prob=a(1.0), length=a(5.0), width=a(2.0), a_max=a(1.0), b=a(1.7),
                           time_headway=a(1.6), min_gap=a(2.0), speed_factor=a(1.0))


@struct.dataclass
class EnvParams:
    """Traced environment parameters.  Defaults are the ``paper`` preset.

    See ``HighwayEnv.default_params`` for the ``reference`` preset values and
    ``docs/design.md`` for the reasoning behind every choice marked *ours*.
    """

    dt: F = 0.1
    """s, one simulator tick."""
    # --- task -------------------------------------------------------------
    v_target: F = 13.89
    """m/s, ego target speed (paper code: 50 km/h)."""
    v_max: F = 25.0
    """m/s, speed normaliser in the reward and observation."""
    episode_distance: F = 500.0
    """m travelled that ends an episode as a success."""
    max_steps: int = 100
    """RL steps before truncation (ours)."""
    # --- reward (paper eq. 8-10) -------------------------------------------
    w_speed: F = 10.0
    """w_v+: the speed reward's peak, paid per step at the target speed."""
    w_speed_width: F = 5.0
    """w_v: the speed bell's width, exp(-e^2 / (w_v v_max))."""
    w_lc_plus: F = 0.07
    """w_lc+: the bonus share of r_v for a lane change that gains speed."""
    w_lc_minus: F = 0.2
    """w_lc-: the penalty share of r_v for a lane change that gains none."""
    lc_gain_threshold: F = 0.08
    """Relative speed gain above which a lane change is rewarded."""
    collision_reward: F = -10.0
    """Reward of a step that ends in a collision (replaces the shaped reward)."""
    offroad_reward: F = -10.0
    """Reward of leaving the road (paper) or of an illegal lane request (reference)."""
    # --- ego ----------------------------------------------------------------
    ego_a_max: F = 4.0
    """m/s^2, the ego's longitudinal acceleration limit (ours)."""
    ego_b_max: F = 8.0
    """m/s^2, the ego's braking limit (ours)."""
    ego_v_init_min: F = 6.0
    """m/s, lower end of the initial speed range at reset (ours)."""
    ego_v_init_max: F = 14.0
    """m/s, upper end of the initial speed range."""
    ego_idm: IDMParams = struct.field(default_factory=IDMParams)
    """The ego's cruise control (the IDM of the lane-level modes)."""
    vehicle: VehicleParams = struct.field(default_factory=VehicleParams)
    """The tracked ego's geometry and actuators (tracking="controller")."""
    tracker: TrackerParams = struct.field(default_factory=TrackerParams)
    """The gains of the controller that tracks the plan (tracking="controller")."""
    # --- action mapping: [-1, 1] -> physical, affine ---------------------------
    v_f_min: F = 0.0
    """m/s, v_f at action -1 (the action maps [-1, 1] affinely)."""
    v_f_max: F = 25.0
    """m/s, v_f at action +1."""
    d_f_min: F = -5.25
    """m, d_f at action -1: the right road edge."""
    d_f_max: F = 8.75
    """m, d_f at action +1: the left road edge."""
    t_f_min: F = 3.0
    """s, t_f at action -1 (the code's lattice used 3 and 6 s)."""
    t_f_max: F = 6.0
    """s, t_f at action +1."""
    lane_change_duration: F = 4.0
    """s, lateral quintic of a lane-level command (ours)."""
    lane_threshold: F = 0.33
    """|a| above which a 1-D lateral action asks for a lane change."""
    # --- lane_planner="lattice": the discrete commands' local planner ------------
    lattice: LatticeParams = struct.field(default_factory=LatticeParams)
    """The lattice planner of lane_planner="lattice" (the discrete commands' local planner)."""
    lattice_lookahead: F = 1.0
    """s, IDM speed target = v + a_IDM * lookahead."""
    # --- observation ------------------------------------------------------------
    sensing_range: F = 100.0
    """m, normaliser of the region offsets."""
    obs_noise: F = 0.01
    """std of Gaussian noise on vehicle features."""
    ref_s_scale: F = 3000.0
    """reference preset: offsets / MAX_S."""
    ref_speed_scale: F = 25.0
    """reference preset: ego speed / MAX_SPEED."""
    # --- traffic generation (paper preset, ours) -----------------------------
    density_min: F = 0.5
    """each traffic slot is filled with prob rho ~ U(min, max)."""
    density_max: F = 1.0
    """upper end of the traffic density range."""
    lane_speed_min: F = 7.0
    """m/s, lower end of a lane's base speed ~ U(min, max)."""
    lane_speed_max: F = 13.0
    """m/s, upper end of a lane's base speed."""
    speed_jitter: F = 0.8
    """m/s, per-vehicle spread around the lane speed."""
    spawn_behind: F = 60.0
    """m, traffic spawns up to this far behind the ego."""
    spawn_ahead: F = 240.0
    """m, traffic spawns up to this far ahead of the ego."""
    spawn_jitter: F = 0.5
    """fraction of a vehicle's share of the window it may move."""
    spawn_clear_behind: F = 25.0
    """m, no traffic this close behind the ego in its lane."""
    spawn_clear_ahead: F = 35.0
    """m, no traffic this close ahead of the ego in its lane."""
    pool: VehiclePool = struct.field(default_factory=VehiclePool.paper)
    """Vehicle types the traffic is drawn from (VehiclePool.paper / .reference)."""
    traffic_idm_delta: F = 4.0
    """IDM acceleration exponent delta of the traffic."""
    traffic_max_decel: F = 9.0
    """m/s^2, the traffic's braking limit."""
    traffic_mobil: MOBILParams = struct.field(default_factory=MOBILParams)
    """MOBIL parameters of the traffic's lane changes (traffic_lane_changes)."""
    traffic_lane_change_duration: F = 3.0
    """s, duration of a traffic lane change (MOBIL mode)."""
    lateral_margin: F = 0.3
    """m, a vehicle within this of lateral overlap still leads."""
    driver_spread: F = 0.0
    """Driver spread (log-std): T, s0 / exp(spread z); a, b x exp(spread z)."""
    cut_in_rate: F = 0.0
    """1/s, rate of cut-ins into the ego's lane (needs cut_ins=True)."""
    cut_in_gap_min: F = 3.0
    """m, smallest bumper gap ahead of the ego a cut-in starts with."""
    cut_in_gap_max: F = 15.0
    """m, largest bumper gap ahead of the ego a cut-in starts with."""
    # --- reference preset traffic (the released code) ---------------------------
    ref_v0_min: F = 8.33
    """m/s, reference preset: lowest traffic desired speed (the code's 30 km/h)."""
    ref_v0_max: F = 11.11
    """m/s, reference preset: highest traffic desired speed (the code's 40 km/h)."""


# Physical bounds of the scalar parameters: (field, lower, lower inclusive, upper).  Every field
# must also be finite; ordered pairs (below) must not cross.
_POSITIVE = ("dt", "v_target", "v_max", "episode_distance", "ego_a_max", "ego_b_max", "t_f_min", "t_f_max",
             "lane_change_duration", "sensing_range", "traffic_lane_change_duration", "ref_s_scale",
             "ref_speed_scale", "traffic_max_decel")
_NON_NEGATIVE = ("obs_noise", "ego_v_init_min", "ego_v_init_max", "v_f_min", "density_min", "density_max",
                 "lane_speed_min", "lane_speed_max", "speed_jitter", "spawn_behind", "spawn_ahead", "spawn_jitter",
                 "spawn_clear_behind", "spawn_clear_ahead", "lateral_margin", "lattice_lookahead",
                 "ref_v0_min", "ref_v0_max", "w_speed_width", "driver_spread", "cut_in_rate", "cut_in_gap_min",
                 "cut_in_gap_max")
_ORDERED = (("v_f_min", "v_f_max"), ("d_f_min", "d_f_max"), ("t_f_min", "t_f_max"),
            ("ego_v_init_min", "ego_v_init_max"), ("density_min", "density_max"),
            ("lane_speed_min", "lane_speed_max"), ("ref_v0_min", "ref_v0_max"),
            ("cut_in_gap_min", "cut_in_gap_max"))


def check_params(params: EnvParams) -> None:
    """Raises ``ValueError`` naming the first field of ``params`` outside its physical range.

    Checks concrete values only (call it outside ``jit``): every leaf finite, durations, speeds and
    distances of the right sign, ``max_steps >= 1``, ``dt <= 1`` s, densities in [0, 1], ordered
    bounds not crossed.
    """
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        if not np.all(np.isfinite(np.asarray(leaf, np.float64))):
            raise ValueError(f"{jax.tree_util.keystr(path, simple=True, separator='.')}: must be finite, "
                             f"got {np.asarray(leaf).tolist()}")
    value = lambda name: float(np.asarray(getattr(params, name)))
    for name in _POSITIVE:
        if value(name) <= 0:
            raise ValueError(f"{name}: must be > 0, got {value(name)}")
    for name in _NON_NEGATIVE:
        if value(name) < 0:
            raise ValueError(f"{name}: must be >= 0, got {value(name)}")
    if int(np.asarray(params.max_steps)) < 1:
        raise ValueError(f"max_steps: must be >= 1, got {int(np.asarray(params.max_steps))}")
    if value("dt") > 1.0:
        raise ValueError(f"dt: a tick is at most 1 s, got {value('dt')}")
    if value("density_max") > 1.0:
        raise ValueError(f"density_max: a probability, at most 1, got {value('density_max')}")
    for lo, hi in _ORDERED:
        if value(lo) > value(hi):
            raise ValueError(f"{lo}: must not exceed {hi} ({value(lo)} > {value(hi)})")
    car, gains = params.vehicle, params.tracker
    positive = {"vehicle.wheelbase": car.wheelbase, "vehicle.rear_to_cg": car.rear_to_cg,
                "vehicle.max_steer": car.max_steer, "vehicle.max_steer_rate": car.max_steer_rate,
                "vehicle.accel_lag": car.accel_lag, "tracker.lateral_bandwidth": gains.lateral_bandwidth,
                "tracker.lateral_damping": gains.lateral_damping, "tracker.speed_gain": gains.speed_gain}
    for name, x in positive.items():
        if float(np.asarray(x)) <= 0:
            raise ValueError(f"{name}: must be > 0, got {float(np.asarray(x))}")
    if float(np.asarray(car.rear_to_cg)) >= float(np.asarray(car.wheelbase)):
        raise ValueError(f"vehicle.rear_to_cg: the centre of gravity lies between the axles, so below the "
                         f"wheelbase {float(np.asarray(car.wheelbase))}, got {float(np.asarray(car.rear_to_cg))}")
    if float(np.asarray(car.max_steer)) >= 0.5 * np.pi:
        raise ValueError(f"vehicle.max_steer: a wheel angle below pi/2 rad, got {float(np.asarray(car.max_steer))}")


@struct.dataclass
class EgoState:
    """The ego vehicle, arrays [B] (the plan coefficients [K, B]).

    ``lon_coeffs`` / ``lat_coeffs`` are the current plan (quartic in ``s`` relative
    to ``plan_s0``, quintic in ``d``); ``plan_t`` is the time since it started.
    """

    s: F                # m, on-track arc length in [0, L)
    d: F                # m
    v: F                # m/s, s_dot
    a: F                # m/s^2, s_ddot
    d_dot: F
    d_ddot: F
    yaw: F              # rad, Cartesian heading (for the yaw rate)
    lon_coeffs: F       # [5, B]
    lat_coeffs: F       # [6, B]
    plan_t: F           # s since the plan started
    plan_T: F           # s, plan duration
    target_lane: F      # int32 lane index targeted by lane-level commands
    distance: F         # m travelled this episode
    body: BodyState | None = None   # tracking="controller": heading, wheel angle, speed, acceleration


@struct.dataclass
class TrafficState:
    """Other vehicles, arrays [N, B] (``N = max_vehicles``) with an ``active`` mask.

    Stored sorted by lane, then rear to front (see :mod:`jaxfrenet.env.scenarios`).
    """

    s: F
    d: F
    v: F
    a: F
    length: F
    width: F
    v0: F               # desired speed, m/s
    a_max: F
    b: F
    time_headway: F
    min_gap: F
    kind: F             # int32 index into the vehicle pool
    active: F           # bool
    has_leader: F       # bool: the next slot is this vehicle's leader (see scenarios.py)
    lc_d0: F            # m, lateral start of the current lane change
    lc_d1: F            # m, lateral target
    lc_t: F             # s since the lane change started (>= duration: none running)


@struct.dataclass
class EnvState:
    """The whole simulation state of a batch of environments.

    **Every leaf keeps the environment axis last** (``[B]``, ``[N, B]``,
    ``[K, B]``) -- the per-vehicle work then vectorises across environments,
    which on CPU is several times faster than the batch-first layout ``vmap``
    produces -- **except** ``history``, which *is* the observation and is
    stored batch-first, ``[B, rows, F]``, so that no step transposes it whole.
    :meth:`HighwayEnv.reset` / ``step`` (one environment) use the same
    code with ``B = 1`` squeezed away; :func:`jaxfrenet.env.highway.env_slice`
    takes one environment out of a batch.
    """

    ego: EgoState
    traffic: TrafficState
    history: F          # [B, rows, F] observation rows the next observation needs, oldest first
    step: F             # int32 [B], RL steps this episode
    episode_return: F   # [B]
    lane: F             # int32 [B], ego lane index at the end of the last step
    sensed: F | None = None  # sensor_latency > 0: [3, N, B] traffic (s, d, v) that many ticks ago
