"""``HighwayEnv``: the Frenet-frame highway, gymnax-style pure functions.

::

    env = HighwayEnv(preset="paper")             # or "reference"; action_mode="discrete"
    params = env.default_params
    obs, state = env.reset_batch(key, params, num_envs=4096)     # the fast path
    obs, state, reward, terminated, truncated, info = env.step_batch(key, state, actions, params)

    obs, state = env.reset(key, params)                           # one environment
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

The batched calls are the implementation; the single-environment calls run
them with a batch of one.  Observations, actions, rewards and ``info`` are
batch-first (``[B, ...]``); the state keeps the environment axis *last* (see
:class:`~jaxfrenet.env.state.EnvState`).

``jax.vmap(env.step)`` and ``jax.vmap(env.reset)`` -- what gymnax-style training
loops write -- run the batched implementation too: under ``vmap`` the
single-environment calls hand the whole batch to ``step_batch`` /
``reset_batch`` with one key per environment, so environment ``i`` gets
exactly what ``env.step(keys[i], ...)`` alone gives it.  ``step_batch`` and
``reset_batch`` take such a batch of keys ``[B]`` directly as well.

One RL step plans a trajectory from the ego's actual state (so consecutive
plans join with continuous position, speed and acceleration) and drives the
first ``ticks_per_step`` ticks of it (``dt = 0.1`` s) while the traffic
follows the IDM.  Each tick makes one ego-versus-traffic pass whose offsets
serve the traffic's leader choice, the collision check, the ego's leader and
TTC, and the observation rows.  Traffic that keeps its lane keeps its order
(:mod:`~jaxfrenet.env.scenarios`), so its leader among traffic is the next
slot and only the ego, who changes lanes, is compared with everyone every
tick.  With ``traffic_lane_changes=True`` the all-pairs leader search runs
every tick instead.

**Actions.**

* ``paper`` / ``continuous``: ``(v_f, d_f, t_f)`` in [-1, 1]^3, mapped affinely
  to ``[v_f_min, v_f_max] = [0, 25]`` m/s, ``[d_f_min, d_f_max] = [-5.25, 8.75]`` m
  (edge to edge: targets need not be lane centres, and a target within half
  a car width of an edge leaves the road) and ``[t_f_min, t_f_max] = [3, 6]`` s.
  Lateral: quintic to ``(d_f, 0, 0)``; longitudinal: quartic to ``(v_f, 0)``,
  whose acceleration the ego tracks within ``[-ego_b_max, ego_a_max]`` with
  speed >= 0.
* ``reference`` / ``continuous``: one lateral value in [-1, 1]; above
  ``+0.33`` asks for the lane to the left, below ``-0.33`` for the one to the
  right (positive = towards +d = left); the target is that lane's centre,
  reached by a quintic over 5 s, re-planned every step.  Speed: IDM cruise
  control at ``v_target``.
* ``discrete`` (either preset): 0 keep, 1 left, 2 right; the lane target is
  reached by a quintic over ``lane_change_duration``, speed from the IDM.

Actions outside [-1, 1] are clipped; discrete actions are clipped to {0, 1, 2}.
A NaN action (any component) is replaced by the *hold* action -- keep the
current speed and the nearest lane centre (continuous), or keep the lane
(lane-level) -- and flagged in ``info["invalid_action"]``; it never reaches the
state.

**Realism.** ``realism="realistic"`` (or its options one by one) puts a
tracked car between the plan and the world (``tracking="controller"``: a
kinematic bicycle with actuator limits follows the plan, and every figure
above comes from its motion), lets traffic change lanes and cut in, draws each
driver's aggressiveness (``params.driver_spread``), and delays the sensor view
:meth:`HighwayEnv.perceive` by ``sensor_latency`` ticks.  The default
``"ideal"`` setting is none of these.

**Episode end.** ``terminated`` on a collision (reward -10), on leaving the
road (``paper``: any part of the ego's box beyond an edge; reward -10) and on
reaching ``episode_distance`` metres (a success).  ``truncated`` after
``max_steps`` steps.  ``step`` resets finished environments automatically; the
observation before the reset is ``info["final_obs"]``.  Within a step, the
world freezes at the tick that ends the episode.

**info** (batch-first, ``[B]`` unless noted): ``final_obs`` [B, *obs_shape];
``episode_done``; ``episode_return`` and ``episode_length`` (steps), running
totals, final where ``episode_done``; ``success`` (reached
``episode_distance``), ``collision``, ``offroad``; ``distance`` [m];
``final_state_features`` [B, STATE_FEATURES], the exact state before any reset
(:meth:`HighwayEnv.state_features`, for asymmetric critics); ``invalid_action``
(a NaN was replaced); ``illegal_lane_change`` (a lane request beyond the road);
``lane_changed``; ``reward_terms`` (a dict of the reward's parts); ``ticks``, a
dict of ``[B, ticks_per_step]`` per-tick traces for the metrics: ``alive`` (the
tick ran: false after the episode ended within the step), ``speed`` [m/s],
``accel`` and ``jerk`` (magnitudes of the (s, d) vectors, [m/s^2], [m/s^3]),
``yaw_rate`` [rad/s, Cartesian], ``ttc`` [s] to the ego's leader (inf when not
closing), ``lead_gap`` [m], ``s`` and ``d`` [m].

**Where the code lives.**  This module is the API and the auto-reset;
:mod:`~jaxfrenet.env.presets` holds the presets as objects and the static
:class:`~jaxfrenet.env.presets.Options`; :mod:`~jaxfrenet.env.dynamics` the
step proper and its tick scan; :mod:`~jaxfrenet.env.actions` the action
decoding; :mod:`~jaxfrenet.env.traffic` leaders, MOBIL and cut-ins;
:mod:`~jaxfrenet.env.sharding` the data-parallel constraints;
:mod:`~jaxfrenet.env.batching` the layout changes; and
:mod:`~jaxfrenet.env._xla_cpu` the XLA-CPU fusion helpers, behind one switch.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxfrenet.env import actions, dynamics
from jaxfrenet.env import observation as obs_lib
from jaxfrenet.env import traffic as traffic_lib
from jaxfrenet.env.actions import Space
from jaxfrenet.env.batching import SingleEnvCalls, env_slice, select_env, split_key
from jaxfrenet.env.presets import PRESETS, Options, Preset, get_preset
from jaxfrenet.env.scenarios import make_ego, padded_traffic
from jaxfrenet.env.sharding import shard_batch_first, shard_state
from jaxfrenet.env.state import EgoState, EnvParams, EnvState, TrafficState
from jaxfrenet.sim import counter_rng as crng
from jaxfrenet.sim import road as road_lib
from jaxfrenet.sim.planner import LatticeGrid

__all__ = ["HighwayEnv", "PRESETS", "ACTION_MODES", "TRACKING", "REALISM", "REALISTIC", "LEADER_SEARCHES", "Space",
           "env_slice"]

ACTION_MODES = ("continuous", "discrete")
LANE_PLANNERS = ("quintic", "lattice")
TRACKING = ("ideal", "controller")
REALISM = ("ideal", "realistic")
LEADER_SEARCHES = ("all_pairs", "lane_order")
# realism="realistic": the static options it turns on (each still settable on its own) and the traced
# parameters it sets (see docs/environment.md for where each value comes from).
REALISTIC = {
    "options": {"tracking": "controller", "traffic_lane_changes": True, "cut_ins": True, "sensor_latency": 2,
                "leader_search": "lane_order"},
    "params": {"driver_spread": 0.25, "cut_in_rate": 0.02},
}
_IDEAL = {"tracking": "ideal", "traffic_lane_changes": False, "cut_ins": False, "sensor_latency": 0,
          "leader_search": "all_pairs"}


class HighwayEnv(SingleEnvCalls):
    """The highway environment.  See the module docstring for the whole contract.

    Args:
      preset: ``"paper"`` (default; the paper's spaces, reward and termination),
        ``"reference"`` (what the released code did; comparable to its logs), or
        a :class:`~jaxfrenet.env.presets.Preset` (how to add one: :mod:`~jaxfrenet.env.presets`).
      action_mode: ``"continuous"`` (default) or ``"discrete"`` (keep/left/right).
      max_vehicles: static size of the traffic arrays (default 20 paper, 12 reference).
      ticks_per_step: simulator ticks per RL step (default 10 paper, 47 reference).
      road: a :class:`~jaxfrenet.sim.road.Road` (default: the ~3.2 km loop).
      lanes: the :class:`~jaxfrenet.sim.road.Lanes` layout.
      ego_length, ego_width: ego box, m.
      traffic_lane_changes: let traffic change lanes by MOBIL (decided once per
        RL step, executed as a lateral quintic); off by default, as in the paper.
      observation_noise: draw perception noise (``params.obs_noise`` is its std);
        default on for ``paper``, off for ``reference`` (the code had none).
      lane_planner: how lane-level commands become trajectories: ``"quintic"``
        (a lateral quintic at IDM speed, the paper's code) or ``"lattice"``.
      tracking: ``"ideal"`` (default: the ego drives its plan exactly) or
        ``"controller"`` (a kinematic bicycle with actuator limits follows the
        plan through a tracking controller, :mod:`jaxfrenet.sim.vehicle`;
        speed, jerk, yaw rate, collisions and the observation come from its motion).
      cut_ins: let cars beside the ego cut into its lane with a small gap, at
        ``params.cut_in_rate`` (implies the general traffic layout of
        ``traffic_lane_changes``).
      sensor_latency: ticks by which :meth:`perceive` (what the baselines plan
        on with ``perception="sensor"``) lags the world, 0 to ``ticks_per_step``.
      leader_search: how lane-changing traffic finds leaders and MOBIL neighbours:
        ``"all_pairs"`` (every tick, over all pairs) or ``"lane_order"`` (once
        per RL step, :mod:`~jaxfrenet.sim.lane_order`); default: the realism
        setting's (``all_pairs`` ideal, ``lane_order`` realistic).
      realism: ``"ideal"`` (default) or ``"realistic"``, which turns on
        :data:`REALISTIC`: controller tracking, MOBIL lane changes, cut-ins, a
        2-tick sensor latency, heterogeneous drivers and the lane-order leader
        search.  An option given explicitly wins over the setting.
      mesh, mesh_axis: shard the environments over ``mesh[mesh_axis]``
        (data parallelism, :mod:`~jaxfrenet.env.sharding`): the batched calls
        constrain the state and their outputs to be split along the
        environment axis, while the program, its random numbers included,
        stays the one a single device runs.
    """

    def __init__(self, preset: str | Preset = "paper", *, action_mode: str = "continuous",
                 max_vehicles: int | None = None, ticks_per_step: int | None = None,
                 road: road_lib.Road | None = None, lanes: road_lib.Lanes = road_lib.Lanes(),
                 ego_length: float = 5.0, ego_width: float = 2.0,
                 traffic_lane_changes: bool | None = None, observation_noise: bool | None = None,
                 lane_planner: str = "quintic", lattice_grid: LatticeGrid | None = None,
                 tracking: str | None = None, cut_ins: bool | None = None, sensor_latency: int | None = None,
                 leader_search: str | None = None, realism: str = "ideal", mesh: jax.sharding.Mesh | None = None,
                 mesh_axis: str = "data"):
        spec = get_preset(preset)
        if action_mode not in ACTION_MODES:
            raise ValueError(f"unknown action_mode {action_mode!r}; choose one of {ACTION_MODES}")
        if lane_planner not in LANE_PLANNERS:
            raise ValueError(f"unknown lane_planner {lane_planner!r}; choose one of {LANE_PLANNERS}")
        if realism not in REALISM:
            raise ValueError(f"unknown realism {realism!r}; choose one of {REALISM}")
        implied = REALISTIC["options"] if realism == "realistic" else _IDEAL
        leader_search = implied["leader_search"] if leader_search is None else leader_search
        if leader_search not in LEADER_SEARCHES:
            raise ValueError(f"unknown leader_search {leader_search!r}; choose one of {LEADER_SEARCHES}")
        tracking = implied["tracking"] if tracking is None else tracking
        traffic_lane_changes = implied["traffic_lane_changes"] if traffic_lane_changes is None else traffic_lane_changes
        cut_ins = implied["cut_ins"] if cut_ins is None else cut_ins
        sensor_latency = implied["sensor_latency"] if sensor_latency is None else sensor_latency
        if tracking not in TRACKING:
            raise ValueError(f"unknown tracking {tracking!r}; choose one of {TRACKING}")
        if lane_planner == "lattice" and spec.trajectory_actions and action_mode == "continuous":
            raise ValueError(f"lane_planner='lattice' plans lane-level commands; the {spec.name} preset's "
                             "continuous actions are trajectories already")
        max_vehicles = int(max_vehicles if max_vehicles is not None else spec.max_vehicles)
        ticks_per_step = int(ticks_per_step if ticks_per_step is not None else spec.ticks_per_step)
        if max_vehicles < 1:
            raise ValueError(f"max_vehicles must be a positive integer, got {max_vehicles!r}")
        if ticks_per_step < 1:
            raise ValueError(f"ticks_per_step must be a positive integer, got {ticks_per_step!r}")
        if not 0 <= int(sensor_latency) <= ticks_per_step:
            raise ValueError(f"sensor_latency must lie in 0..ticks_per_step={ticks_per_step} ticks, "
                             f"got {sensor_latency!r}")
        self.options = Options(
            preset=spec, action_mode=action_mode, road=road if road is not None else road_lib.closed_loop(),
            lanes=lanes, ego_length=float(ego_length), ego_width=float(ego_width), max_vehicles=max_vehicles,
            ticks_per_step=ticks_per_step, traffic_lane_changes=bool(traffic_lane_changes), cut_ins=bool(cut_ins),
            tracking=tracking, sensor_latency=int(sensor_latency), leader_search=leader_search,
            observation_noise=spec.observation_noise if observation_noise is None else bool(observation_noise),
            lane_planner=lane_planner,
            lattice_grid=lattice_grid if lattice_grid is not None else LatticeGrid(lanes_around=0))
        """The static :class:`~jaxfrenet.env.presets.Options` the env's functions take."""
        opts = self.options
        self.preset = spec.name
        self.action_mode, self.realism = action_mode, realism
        self.max_vehicles, self.ticks_per_step = opts.max_vehicles, opts.ticks_per_step
        self.road, self.lanes, self.ego_length, self.ego_width = opts.road, lanes, opts.ego_length, opts.ego_width
        self.traffic_lane_changes, self.cut_ins = opts.traffic_lane_changes, opts.cut_ins
        self.tracking, self.sensor_latency = tracking, opts.sensor_latency
        self.observation_noise, self.lane_planner, self.lattice_grid = (
            opts.observation_noise, lane_planner, opts.lattice_grid)
        # The paper preset's continuous actions are trajectory end states; the
        # lane-level commands become a lane quintic at IDM speed, or a lattice plan.
        self.action_is_trajectory = opts.action_is_trajectory
        self.plans_speed = opts.plans_speed
        self.replan_every_step = spec.replan_every_step
        self.mesh, self.mesh_axis = mesh, mesh_axis
        self._jit_new_state = jax.jit(lambda ego, traffic, seed, params: dynamics.new_state(
            opts, (ego, traffic, seed), params))

    # ------------------------------------------------------------------ spaces
    @property
    def name(self) -> str:
        return f"Highway-{self.preset}-{self.action_mode}"

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return (len(self.options.preset.obs_rows), self.options.preset.num_features)

    @property
    def observation_window(self) -> tuple[int, int] | None:
        """``(H, T)`` where the observation is a sliding window of ``H`` rows to which each step
        appends ``T`` and a reset shows its first row ``H`` times (the paper preset), else ``None``.

        The off-policy learners' replay stores each step's rows once there
        (:mod:`jaxfrenet.agents.frame_replay`).
        """
        opts = self.options
        rows = len(opts.preset.obs_rows)
        if opts.ticks_per_step >= rows or opts.stored_rows != rows or opts.preset.obs_rows != tuple(range(rows)):
            return None
        return rows, opts.ticks_per_step

    @property
    def observation_space(self) -> Space:
        return Space(self.observation_shape, jnp.float32, -1.0, 1.0)

    @property
    def ego_features(self) -> int:
        """Leading observation columns that describe the ego (the rest: other vehicles)."""
        return self.options.preset.ego_features

    @property
    def action_shape(self) -> tuple[int, ...]:
        return actions.action_shape(self.options)

    @property
    def num_actions(self) -> int | None:
        return 3 if self.action_mode == "discrete" else None

    @property
    def action_space(self) -> Space:
        return actions.action_space(self.options)

    @property
    def default_params(self) -> EnvParams:
        params = self.options.preset.params()
        return params.replace(**REALISTIC["params"]) if self.realism == "realistic" else params

    # ------------------------------------------------------------------ batched API
    def reset_batch(self, key, params: EnvParams | None = None, num_envs: int = 1):
        """Starts ``num_envs`` episodes.  Returns ``(obs [B, ...], state)``.

        ``key`` is one key for the batch, or one key per environment (``[num_envs]``).
        """
        params = self.default_params if params is None else params
        if crng.is_key_batch(key) and key.shape[0] != num_envs:
            raise ValueError(f"reset_batch got {key.shape[0]} keys for num_envs={num_envs}")
        if self.mesh is not None and num_envs % self.mesh.shape[self.mesh_axis]:
            raise ValueError(f"num_envs={num_envs} must be a multiple of the {self.mesh.shape[self.mesh_axis]} "
                             f"devices of mesh axis {self.mesh_axis!r}")
        fresh = dynamics.fresh_episodes(self.options, key, params, int(num_envs))
        state = shard_state(dynamics.new_state(self.options, fresh, params, generated=True), self.mesh, self.mesh_axis)
        return dynamics.observe(self.options, state.history), state

    def step_batch(self, key, state: EnvState, action, params: EnvParams | None = None):
        """One RL step of every environment, with auto-reset.

        Args:
          key: a ``jax.random`` key for this step: one for the whole batch, or
            ``[B]``, one per environment (environment ``i`` then steps as
            ``step(key[i], ...)`` would step it alone).
          state: batched :class:`EnvState`.
          action: ``[B, *action_shape]``.
        Returns:
          ``(obs [B, ...], state, reward [B], terminated [B], truncated [B], info)``;
          ``info["final_obs"]`` is the observation before any reset.
        """
        params = self.default_params if params is None else params
        opts, mesh, axis = self.options, self.mesh, self.mesh_axis
        state = shard_state(state, mesh, axis)
        k_step, k_reset = split_key(key)
        fresh = dynamics.fresh_episodes(opts, k_reset, params, state.step.shape[-1])
        obs, next_state, reward, terminated, truncated, info, gate = self._step(k_step, state, action, params)
        done = terminated | truncated
        fresh = dynamics.new_state(opts, fresh, params, gate, generated=True)
        # Computed only where a caller uses it (jit drops unused outputs).
        info["final_state_features"] = self.state_features(next_state, params)
        next_state = shard_state(select_env(done, fresh, next_state), mesh, axis)
        info["final_obs"] = obs
        info = shard_batch_first(info, mesh, axis)
        reward, terminated, truncated = shard_batch_first((reward, terminated, truncated), mesh, axis)
        return next_state.history, next_state, reward, terminated, truncated, info

    def step_env_batch(self, key, state: EnvState, action, params: EnvParams | None = None):
        """One RL step without auto-reset (gymnax's ``step_env``), batched."""
        params = self.default_params if params is None else params
        return self._step(key, state, action, params)[:6]

    def _step(self, key, state: EnvState, action, params: EnvParams):
        """:func:`jaxfrenet.env.dynamics.step`: the step proper, and the materialisation gate."""
        return dynamics.step(self.options, key, state, action, params)

    def observe(self, state: EnvState):
        """The observation [B, *observation_shape] of a batched state."""
        return dynamics.observe(self.options, state.history)

    @property
    def state_features_shape(self) -> tuple[int, ...]:
        return (obs_lib.STATE_FEATURES,)

    def state_features(self, state: EnvState, params: EnvParams | None = None):
        """The exact state [B, STATE_FEATURES] of a batched state, for asymmetric critics.

        What the agent cannot observe: no noise, no history, the other
        vehicles' relative speeds (:func:`jaxfrenet.env.observation.state_features`).
        ``info["final_state_features"]`` holds it for the state before a reset.
        """
        params = self.default_params if params is None else params
        ego, traffic = state.ego, state.traffic
        ds, dd = self.options.offsets(ego, traffic)
        hl, _ = self.options.half_sums(traffic)
        f = obs_lib.state_features(ego.distance, ego.d, ego.v, ego.a, ego.d_dot, ego.d_ddot, ds, dd,
                                   traffic.v - ego.v, hl, traffic.active, params, self.lanes)
        return f.T

    def perceive(self, state: EnvState, key, params: EnvParams | None = None) -> TrafficState:
        """What a sensor reports of the traffic of a batched state: the baselines' ``perception="sensor"``.

        The same noise level and range as the learner's observation: each
        vehicle's ``s`` gets Gaussian noise of std ``obs_noise * sensing_range``
        (the observation's offset feature, denormalised), ``d`` of std
        ``obs_noise * 2 * lane width``, and its speed of std ``obs_noise *
        v_max``; vehicles farther than ``sensing_range`` are not reported
        (inactive).  With ``sensor_latency`` ticks the report shows the traffic
        that long ago.  Noise comes from ``key``; a new draw each call.
        """
        params = self.default_params if params is None else params
        return traffic_lib.perceive(self.options, state, key, params)

    # ------------------------------------------------------------------ hand-built states
    def ego_from(self, s, d, v, lane=None) -> EgoState:
        """Egos [B] at arc length ``s``, offset ``d`` and speed ``v``, driving straight.

        ``lane`` (the lane-level commands' target) defaults to the nearest lane.
        """
        s, d, v = (jnp.atleast_1d(jnp.asarray(x, jnp.float32)) for x in (s, d, v))
        lane = self.lanes.index(d) if lane is None else jnp.atleast_1d(jnp.asarray(lane, jnp.int32))
        return make_ego(self.road, s, d, v, lane)

    def traffic_from(self, ego_s, s, d, v, *, v0=None, kind=None, active=None,
                     params: EnvParams | None = None) -> TrafficState:
        """Hand-built traffic in this environment's slot layout.

        Args:
          ego_s: [B] the egos' arc length (orders traffic around them).
          s, d, v: [n, B] (or [n] for one environment) vehicle positions [m] and speeds [m/s].
          v0: desired speeds (default: ``v``).  kind: vehicle-pool type per vehicle
            (default 0, a car).  active: which of the n exist (default all).
        Returns:
          A :class:`TrafficState` with ``max_vehicles`` slots.
        """
        params = self.default_params if params is None else params
        return padded_traffic(self.road, self.lanes, params.pool, self.max_vehicles, self.options.lane_blocks,
                              ego_s, s, d, v, v0=v0, kind=kind, active=active)

    def state_from(self, ego: EgoState, traffic: TrafficState, params: EnvParams | None = None,
                   key=None) -> tuple[jnp.ndarray, EnvState]:
        """``(obs, state)`` of new episodes from hand-built egos and traffic.

        Build them with :func:`~jaxfrenet.env.scenarios.make_ego` and
        :func:`~jaxfrenet.env.scenarios.make_traffic` (batched, env axis last);
        ``key`` seeds the first row's perception noise.
        """
        params = self.default_params if params is None else params
        key = jax.random.key(0) if key is None else key
        if traffic.s.shape[0] != self.max_vehicles:
            raise ValueError(f"traffic has {traffic.s.shape[0]} slots; this env has max_vehicles="
                             f"{self.max_vehicles}")
        state = self._jit_new_state(ego, traffic, crng.seed_from_key(key), params)
        return self.observe(state), state
