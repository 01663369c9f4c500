"""The presets as objects, and the static options of one environment.

A :class:`Preset` is everything that sets ``paper`` apart from ``reference``:
default parameters and sizes, how continuous actions decode, the observation
layout and its rows, the reward, the scenario generator and whether leaving
the road ends an episode.  :class:`~jaxfrenet.env.highway.HighwayEnv` looks
its preset up once, in its constructor, and every module of ``env/`` reads
what it needs from it; none branches on the preset's name.

**Adding a preset.**  Build a new :class:`Preset` (``dataclasses.replace`` of
:data:`PAPER` or :data:`REFERENCE` changes only what differs) and pass it as
``HighwayEnv(preset=MY_PRESET)``; ``env.preset`` is then its ``name``.  Its
``scenario`` has the signature of
:func:`~jaxfrenet.env.scenarios.paper_scenario`, its ``rows`` and ``reward``
those of :func:`paper_rows` and :func:`paper_reward_step` below.  To choose it
by name (``env.preset=...`` on the command line), add it to ``_BUILT_IN``.
Code above the env that still compares ``env.preset`` with ``"paper"`` treats
any other name as ``reference``.

:class:`Options` is the static configuration of one environment (the preset,
road, sizes and options, resolved in the constructor).  The module-level
functions of ``env/`` take it as their first argument.
"""
from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax.numpy as jnp

from jaxfrenet.env import _xla_cpu
from jaxfrenet.env import observation as obs_lib
from jaxfrenet.env.reward import paper_reward, reference_reward
from jaxfrenet.env.scenarios import paper_scenario, reference_scenario
from jaxfrenet.env.state import EnvParams, VehiclePool
from jaxfrenet.sim import counter_rng as crng
from jaxfrenet.sim import road as road_lib
from jaxfrenet.sim.planner import LatticeGrid

__all__ = ["Preset", "PAPER", "REFERENCE", "PRESETS", "get_preset", "Options", "paper_rows", "reference_rows",
           "paper_reward_step", "reference_reward_step"]

_NOISE_STREAM = 101


@dataclasses.dataclass(frozen=True)
class Preset:
    """What one preset fixes.  See the module docstring for how to add one.

    Attributes:
      name: what ``env.preset`` reports.
      params: ``() -> EnvParams``, the default traced parameters.
      max_vehicles, ticks_per_step: default static sizes.
      continuous_action_shape: the action shape of ``action_mode="continuous"``.
      trajectory_actions: continuous actions are trajectory end states
        ``(v_f, d_f, t_f)`` (else one lateral value, thresholded into a lane request).
      replan_every_step: a lane command re-plans its lane quintic every step
        (else it keeps its plan until the target lane changes).
      observation_noise: the default of ``HighwayEnv(observation_noise=...)``.
      lane_blocks: the scenario keeps each lane's vehicles in a fixed block of
        slots (while traffic keeps its lane), which the observation exploits.
      offroad_terminates: any part of the ego's box beyond a road edge ends the episode.
      ego_features: leading observation columns that describe the ego.
      obs_rows: which rows of the 30-tick window the observation shows.
      num_features: observation columns.
      scenario: ``(seed, num_envs, params, road, lanes, max_vehicles, ego_length) -> (ego, traffic)``.
      rows: ``(options, seen, traffic, params, seed, gate, generated) -> rows [t, F, B]``
        (``generated``: the traffic is a scenario just drawn, still in the generator's layout).
      reward: ``(v_start, v_end, lane, prev_lane, request, illegal, collided, offroad, params)
        -> (reward, terms, lane_changed)``.
    """

    name: str
    params: Callable[[], EnvParams]
    max_vehicles: int
    ticks_per_step: int
    continuous_action_shape: tuple[int, ...]
    trajectory_actions: bool
    replan_every_step: bool
    observation_noise: bool
    lane_blocks: bool
    offroad_terminates: bool
    ego_features: int
    obs_rows: tuple[int, ...]
    num_features: int
    scenario: Callable
    rows: Callable
    reward: Callable


@dataclasses.dataclass(frozen=True, eq=False)
class Options:
    """The static configuration of one environment, fixed at construction (Python values, not traced)."""

    preset: Preset
    action_mode: str
    road: road_lib.Road
    lanes: road_lib.Lanes
    ego_length: float
    ego_width: float
    max_vehicles: int
    ticks_per_step: int
    traffic_lane_changes: bool
    cut_ins: bool
    tracking: str
    sensor_latency: int
    leader_search: str
    observation_noise: bool
    lane_planner: str
    lattice_grid: LatticeGrid

    @property
    def lane_changing(self) -> bool:
        """Traffic leaves its lane (MOBIL or cut-ins): lane changes run every tick, and leaders are searched for
        (``leader_search``) instead of being the next slot."""
        return self.traffic_lane_changes or self.cut_ins

    @property
    def lane_order(self) -> bool:
        """Lanes change and leaders come from the step's lane order: traffic decides in the tick scan's first tick."""
        return self.lane_changing and self.leader_search == "lane_order"

    @property
    def action_is_trajectory(self) -> bool:
        return self.preset.trajectory_actions and self.action_mode == "continuous"

    @property
    def plans_speed(self) -> bool:
        """The plan carries a longitudinal quartic (else the IDM sets the speed)."""
        return self.action_is_trajectory or self.lane_planner == "lattice"

    @property
    def lane_blocks(self) -> int | None:
        """Slots per lane block of the scenario layout, or None where traffic is not kept in blocks."""
        return None if self.lane_changing else self.scenario_lane_blocks

    @property
    def scenario_lane_blocks(self) -> int | None:
        """Slots per lane block of the scenarios the preset generates (before any lane change), or None."""
        return self.max_vehicles // self.lanes.num if self.preset.lane_blocks else None

    @property
    def row_ticks(self) -> tuple[int, ...]:
        """Which ticks of a step must produce an observation row."""
        H, T = obs_lib.HISTORY, self.ticks_per_step
        return tuple(T - H + r for r in self.preset.obs_rows) if T >= H else tuple(range(T))

    @property
    def stored_rows(self) -> int:
        """How many rows the state's history keeps."""
        return len(self.preset.obs_rows) if self.ticks_per_step >= obs_lib.HISTORY else obs_lib.HISTORY

    def offsets(self, ego, traffic):
        """Traffic minus ego: ``(ds wrapped, dd)`` [N, B], m."""
        return road_lib.delta_s(self.road, ego.s, traffic.s), traffic.d - ego.d

    def half_sums(self, traffic):
        """Half the summed lengths and widths of each traffic vehicle and the ego, [N, B], m."""
        return 0.5 * (traffic.length + self.ego_length), 0.5 * (traffic.width + self.ego_width)

    def lane_centre(self, lane):
        """The offset d [m] of lane index ``lane``'s centre."""
        return lane.astype(jnp.float32) * self.lanes.width


def paper_rows(opts: Options, seen, traffic, params, seed, gate=None, generated: bool = False):
    """The paper layout's rows [t, F, B] for the per-tick ``seen`` values (each [t, ...]).

    ``gate``: see :func:`~jaxfrenet.env._xla_cpu.materialise` (inner fusion barriers; ``None`` on cold paths).
    ``generated``: static; the traffic is a scenario just generated, still in the preset's lane
    blocks, so the cheaper lane-block search serves even where lanes change later.
    """
    ds, dd, ego_d, ego_v, distance = seen
    noise = None
    if opts.observation_noise:
        noise = crng.normal(seed, (2, len(obs_lib.PAPER_REGIONS)) + ego_d.shape, _NOISE_STREAM)
    hl, _ = opts.half_sums(traffic)
    return obs_lib.paper_rows(distance, ego_d, ds, dd, hl, traffic.active, params, opts.lanes, noise,
                              lane_blocks=opts.scenario_lane_blocks if generated else opts.lane_blocks,
                              materialise=functools.partial(_xla_cpu.materialise, gate))


def reference_rows(opts: Options, seen, traffic, params, seed, gate=None, generated: bool = False):
    """The reference layout's rows [t, F, B] (see :func:`paper_rows`; one search serves every layout)."""
    ds, dd, ego_d, ego_v, distance = seen
    noise = None
    if opts.observation_noise:
        noise = crng.normal(seed, (len(obs_lib.REFERENCE_REGIONS),) + ego_d.shape, _NOISE_STREAM)
    return obs_lib.reference_rows(ego_v, ego_d, ds, dd, traffic.active, params, opts.lanes, noise)


def paper_reward_step(v_start, v_end, lane, prev_lane, request, illegal, collided, offroad, params):
    """The paper's reward; a lane change is the ego's nearest lane changing over the step."""
    lane_changed = lane != prev_lane
    reward, terms = paper_reward(v_start, v_end, lane_changed, collided, offroad, params)
    return reward, terms, lane_changed


def reference_reward_step(v_start, v_end, lane, prev_lane, request, illegal, collided, offroad, params):
    """The code's reward; a lane change is a legal lane request, a request off the road is penalised."""
    lane_changed = (request != 0) & ~illegal
    reward, terms = reference_reward(v_start, v_end, lane_changed, collided, illegal, params)
    return reward, terms, lane_changed


def _reference_params() -> EnvParams:
    return EnvParams(
        episode_distance=750.0, max_steps=50, w_speed_width=5.0, w_lc_plus=1.0,
        w_lc_minus=0.2, lc_gain_threshold=0.07, ego_v_init_min=0.0, ego_v_init_max=0.0,
        lane_change_duration=5.0, obs_noise=0.0, pool=VehiclePool.reference())


PAPER = Preset(
    name="paper", params=EnvParams, max_vehicles=20, ticks_per_step=10, continuous_action_shape=(3,),
    trajectory_actions=True, replan_every_step=False, observation_noise=True, lane_blocks=True,
    offroad_terminates=True, ego_features=2, obs_rows=obs_lib.PAPER_ROWS, num_features=obs_lib.PAPER_FEATURES,
    scenario=paper_scenario, rows=paper_rows, reward=paper_reward_step)
"""The paper's spaces, reward, termination and scenarios."""

REFERENCE = Preset(
    name="reference", params=_reference_params, max_vehicles=12, ticks_per_step=47,
    continuous_action_shape=(1,), trajectory_actions=False, replan_every_step=True, observation_noise=False,
    lane_blocks=False, offroad_terminates=False, ego_features=1, obs_rows=obs_lib.REFERENCE_ROWS,
    num_features=obs_lib.REFERENCE_FEATURES, scenario=reference_scenario, rows=reference_rows,
    reward=reference_reward_step)
"""What the released code did; comparable to its logs."""

_BUILT_IN = {p.name: p for p in (PAPER, REFERENCE)}
PRESETS = tuple(_BUILT_IN)


def get_preset(preset: str | Preset) -> Preset:
    """The :class:`Preset` named ``preset`` (one of :data:`PRESETS`), or ``preset`` itself."""
    if isinstance(preset, Preset):
        return preset
    if preset not in _BUILT_IN:
        raise ValueError(f"unknown preset {preset!r}; choose one of {PRESETS}")
    return _BUILT_IN[preset]


