"""The config tree: its dataclasses, the schema over them, its checks, and what it builds.

:func:`schema` is the structured OmegaConf config of one learner on one env
preset, every key at its default; :func:`check_ranges` is the check every
parsed or loaded config passes; :func:`algo_config`, :func:`make_env`,
:func:`env_params` and :func:`make_mesh` build the learner config, env, env
params and device mesh the tree describes.
"""
from __future__ import annotations

import dataclasses
import difflib
from pathlib import Path
from typing import Any

import jax
import numpy as np
from omegaconf import DictConfig, OmegaConf

from jaxfrenet.agents import LEARNERS, LearnerSpec
from jaxfrenet.agents.networks import EncoderConfig
from jaxfrenet.env.highway import ACTION_MODES, LANE_PLANNERS, LEADER_SEARCHES, PRESETS, REALISM, TRACKING, HighwayEnv
from jaxfrenet.env.state import EnvParams, check_params

__all__ = ["PRESET_DIR", "ENCODER_FIELDS", "ConfigError", "EnvConfig", "TrainConfig", "SELECT_BY", "learner",
           "suggest", "env_params_fields", "schema", "all_keys", "select_column", "check_ranges", "flat_fields",
           "algo_config", "make_mesh", "make_env", "env_params", "checked_params"]

# The tuned settings per (learner, env preset), jaxfrenet/presets/<algo>-<preset>.yaml (package data).
PRESET_DIR = Path(__file__).resolve().parent.parent / "presets"
# The encoder's fields, which a config saved before algo.encoder held at algo.<field>.
ENCODER_FIELDS = tuple(f.name for f in dataclasses.fields(EncoderConfig))


class ConfigError(ValueError):
    """Bad user input: one line naming the key, what is allowed, and the nearest valid key."""


@dataclasses.dataclass
class EnvConfig:
    """The environment a run trains on: ``env.<key>``.

    ``env.params.<name>`` overrides a scalar field of
    :class:`~jaxfrenet.env.state.EnvParams`; :func:`schema` adds those keys,
    typed by the preset's defaults.
    """

    preset: str = "paper"
    """paper (the paper's spaces and reward) or reference (the released code's)."""
    action_mode: str = "auto"
    """continuous, discrete, or auto (what the algorithm drives: dqn -> discrete)."""
    lane_planner: str = "quintic"
    """Discrete commands become a lane quintic at IDM speed, or a lattice plan."""
    max_vehicles: int = 0
    """Traffic slots per environment (0: the preset's, 20 paper / 12 reference)."""
    ticks_per_step: int = 0
    """0.1 s simulator ticks per RL step (0: the preset's, 10 paper / 47 reference)."""
    traffic_lane_changes: bool = False
    """Let the traffic change lanes by MOBIL."""
    observation_noise: str = "auto"
    """Perception noise: auto (the preset's), on or off."""
    realism: str = "ideal"
    """ideal (plans driven exactly) or realistic (tracked car, cut-ins, sensor lag)."""
    tracking: str = "auto"
    """Ego follows its plan: auto (the realism's), ideal, or controller."""
    leader_search: str = "auto"
    """Traffic's leader search: auto (the realism's), all_pairs or lane_order."""


@dataclasses.dataclass
class TrainConfig:
    """The run's own keys (``num_envs=...``, no prefix).

    ``best.jfc``, what evaluate loads, is the validated chunk whose
    deterministic policy scores best by ``select_by`` on the validation set,
    drawn like the test set from another key, so that no choice made in
    training looks at the test set.  The reference preset is compared with the
    paper's logs by return; the paper preset by Table II, whose Average its
    return does not follow (the return pays crawling).
    """

    num_envs: int = 0
    """Parallel environments per seed (0: the algorithm's default)."""
    total_timesteps: int = 0
    """Environment steps per seed (0: the algorithm's default)."""
    seed: int = 0
    """Base seed; seed i of num_seeds uses seed + i."""
    num_seeds: int = 1
    """Seeds trained at once with vmap."""
    num_devices: int = 1
    """Devices the envs are split over (0: all; CPU: see docs/training.md)."""
    distributed: bool = False
    """Multi-host: call jax.distributed.initialize(), use every host's devices."""
    run_dir: str = ""
    """Where the run is written (default: runs/<algo>-<preset>-<time>)."""
    resume: str = ""
    """A run directory to continue from its last checkpoint."""
    chunk_updates: int = 0
    """Updates per jitted chunk (0: about 100k environment steps a chunk)."""
    checkpoint_every_s: float = 60.0
    """Seconds between checkpoints (0: every chunk); the end and Ctrl-C save one."""
    keep_checkpoints: int = 2
    """Recent checkpoints kept (plus best.jfc, which holds no replay buffer)."""
    eval_scenarios: int = 1000
    """Final evaluation on this many development-set scenarios (0: none)."""
    validation_scenarios: int = 1000
    """Validation-set scenarios that pick best.jfc (0: by training success)."""
    validations: int = 15
    """Validation points, evenly spaced over the chunks (always the last)."""
    select_by: str = "auto"
    """best.jfc by: average, return, success or auto (paper: average, ref.: return)."""
    tensorboard: bool = True
    """Write TensorBoard events when tensorboardX is installed."""
    progress: bool = True
    """Show a progress bar."""
    hang_after_s: float = 300.0
    """s; a chunk idle this long (and 20x any median) is a hang: exit 124 (0: off)."""
    supervise: bool = False
    """Train in a child process; restart a hung run from its last checkpoint."""
    sweep: dict[str, Any] = dataclasses.field(default_factory=dict)
    """A grid trained in one program: sweep.algo.<float field>=[v1,v2,...]."""


def learner(algo: str) -> LearnerSpec:
    """The registered learner ``algo`` (:data:`jaxfrenet.agents.LEARNERS`), or a :class:`ConfigError`."""
    if algo not in LEARNERS:
        raise ConfigError(f"unknown algorithm {algo!r}: choose one of {', '.join(LEARNERS)}"
                          + suggest(algo, LEARNERS))
    return LEARNERS[algo]


def suggest(word, options) -> str:
    """`` (did you mean <option>?)`` for the option nearest ``word``, or ``""`` when none is close."""
    close = difflib.get_close_matches(str(word), [str(o) for o in options], n=1, cutoff=0.5)
    return f" (did you mean {close[0]}?)" if close else ""


def env_params_fields(preset: str = "paper", realism: str = "ideal") -> dict:
    """The scalar fields of the preset's default EnvParams (the settable ``env.params``)."""
    defaults = HighwayEnv(preset, realism=realism).default_params
    scalar = {}
    for f in dataclasses.fields(EnvParams):
        value = getattr(defaults, f.name)
        if isinstance(value, (bool, int, float)):
            scalar[f.name] = value
    return scalar


def schema(algo: str, env_preset: str = "paper", realism: str = "ideal") -> DictConfig:
    """The full, mutable structured config for ``algo`` on ``env_preset``, with all defaults.

    ``env.params`` holds the defaults of the preset at the ``realism`` setting.
    """
    cls = learner(algo).config
    algo_node = OmegaConf.structured(cls)
    for node in [algo_node] + [algo_node[f.name] for f in dataclasses.fields(cls) if _nested(f)]:
        OmegaConf.set_readonly(node, False)     # frozen dataclasses, nested ones (the encoder) too
    root = OmegaConf.structured(TrainConfig)
    env_node = OmegaConf.structured(EnvConfig)
    # env.params: the scalar EnvParams fields, typed by their defaults.
    overrides = dataclasses.make_dataclass(
        "EnvParamsOverrides",
        [(k, type(v), dataclasses.field(default=v)) for k, v in env_params_fields(env_preset, realism).items()])
    OmegaConf.set_struct(env_node, False)
    env_node.params = OmegaConf.structured(overrides)
    OmegaConf.set_struct(root, False)
    root.env = env_node
    root.algo = algo_node
    root.algo_name = algo
    OmegaConf.set_struct(root, True)
    OmegaConf.set_struct(root.sweep, False)      # {"algo": {field: [values]}}: keys of the learner's choosing
    return root


def all_keys(node, prefix="") -> list[str]:
    """Every settable (leaf) key of a config, dotted."""
    keys = []
    for k, v in node.items():
        if isinstance(v, DictConfig):
            keys += all_keys(v, f"{prefix}{k}.")
        else:
            keys.append(f"{prefix}{k}")
    return keys


# What picks best.jfc on the validation set (TrainConfig.select_by) -> the validation column it maximises.
SELECT_BY = {"auto": None, "average": "val_average", "return": "val_mean_return", "success": "val_success_rate"}


def select_column(cfg) -> str:
    """The ``metrics.csv`` column whose maximum over the validated chunks is ``best.jfc``."""
    if cfg.select_by == "auto":
        return SELECT_BY["return" if cfg.env.preset == "reference" else "average"]
    return SELECT_BY[cfg.select_by]


def check_ranges(cfg: DictConfig):
    def need(cond, key, what):
        if not cond:
            raise ConfigError(f"bad value {OmegaConf.select(cfg, key)!r} for {key}: {what}")
    need(cfg.num_envs >= 0, "num_envs", "must be >= 1 (0 means the algorithm's default)")
    need(cfg.total_timesteps >= 0, "total_timesteps", "must be > 0 (0 means the algorithm's default)")
    need(cfg.num_seeds >= 1, "num_seeds", "must be >= 1")
    need(0 <= cfg.seed and cfg.seed + cfg.num_seeds <= 2 ** 32, "seed",
         "seeds seed .. seed + num_seeds - 1 must lie in [0, 2**32) (a jax.random key takes a uint32)")
    need(cfg.num_devices >= 0, "num_devices", "must be >= 1 (0 means every device)")
    need(cfg.chunk_updates >= 0, "chunk_updates", "must be >= 1 (0 means automatic)")
    need(cfg.checkpoint_every_s >= 0, "checkpoint_every_s", "must be >= 0 (0 means after every chunk)")
    need(cfg.keep_checkpoints >= 1, "keep_checkpoints", "must be >= 1")
    need(cfg.hang_after_s >= 0, "hang_after_s", "must be >= 0 (0 means never)")
    need(cfg.eval_scenarios >= 0, "eval_scenarios", "must be >= 0")
    need(cfg.validation_scenarios >= 0, "validation_scenarios", "must be >= 0 (0 picks best.jfc by training success)")
    need(cfg.validations >= 1, "validations", "must be >= 1")
    need(cfg.select_by in SELECT_BY, "select_by", f"choose one of {', '.join(SELECT_BY)}"
         + suggest(cfg.select_by, SELECT_BY))
    need(cfg.env.preset in PRESETS, "env.preset", f"choose one of {', '.join(PRESETS)}"
         + suggest(cfg.env.preset, PRESETS))
    need(cfg.env.action_mode in ACTION_MODES + ("auto",), "env.action_mode",
         f"choose one of auto, {', '.join(ACTION_MODES)}")
    need(cfg.env.lane_planner in LANE_PLANNERS, "env.lane_planner", f"choose one of {', '.join(LANE_PLANNERS)}")
    need(cfg.env.observation_noise in ("auto", "on", "off"), "env.observation_noise", "choose auto, on or off")
    need(cfg.env.realism in REALISM, "env.realism", f"choose one of {', '.join(REALISM)}"
         + suggest(cfg.env.realism, REALISM))
    need(cfg.env.tracking in ("auto",) + TRACKING, "env.tracking", f"choose one of auto, {', '.join(TRACKING)}"
         + suggest(cfg.env.tracking, ("auto",) + TRACKING))
    searches = ("auto", *LEADER_SEARCHES)
    need(cfg.env.leader_search in searches, "env.leader_search", f"choose one of {', '.join(searches)}"
         + suggest(cfg.env.leader_search, searches))
    need(cfg.env.max_vehicles >= 0, "env.max_vehicles", "must be >= 1 (0 means the preset's)")
    need(cfg.env.ticks_per_step >= 0, "env.ticks_per_step", "must be >= 1 (0 means the preset's)")
    mode = _action_mode(cfg)
    kind = learner(cfg.algo_name).action_kind
    need(mode == kind, "env.action_mode", f"{cfg.algo_name} drives the {kind} action mode")
    # Let the learner's own validation speak (it names its fields).
    try:
        acfg = algo_config(cfg)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"bad algo setting: {e}") from e
    # The learners count env steps and updates in int32 (JAX's default integer): past 2**31 they would wrap.
    need(acfg.total_timesteps < 2 ** 31, "total_timesteps",
         f"{acfg.total_timesteps} env steps a seed overflow the learners' int32 step counters; "
         f"train at most {2 ** 31 - 1} a seed")
    demo = getattr(acfg, "demo", "none")       # DDPG's demonstrator (the env decides what auto is)
    need(demo != "custom", "algo.demo", "custom takes a demonstrator passed to make_learner from Python; "
         "choose auto, none, safe or agile")
    env = make_env(cfg)
    need(demo in ("auto", "none") or env.action_is_trajectory, "algo.demo",
         f"the baselines demonstrate trajectory actions (the paper preset's continuous mode), not "
         f"env.preset={cfg.env.preset} with action mode {mode}; choose auto or none")
    env_params(cfg, env)                       # every env.params value in its physical range


def _action_mode(cfg) -> str:
    return learner(cfg.algo_name).action_kind if cfg.env.action_mode == "auto" else cfg.env.action_mode


def _nested(field) -> bool:
    """Whether a config field is itself a dataclass (the learners' ``encoder``)."""
    return dataclasses.is_dataclass(field.type) or (field.default_factory is not dataclasses.MISSING
                                                    and dataclasses.is_dataclass(field.default_factory()))


def _frozen(cls, values: dict):
    """``cls(**values)`` with lists as tuples and nested dataclass fields built from their dicts."""
    out = {}
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        v = values[f.name]
        if _nested(f) and isinstance(v, dict):
            v = _frozen(type(f.default_factory()), v)
        out[f.name] = tuple(v) if isinstance(v, list) else v
    unknown = set(values) - set(out)
    if unknown:
        raise TypeError(f"{cls.__name__} has no field {sorted(unknown)[0]!r}")
    return cls(**out)


def flat_fields(config, prefix="") -> dict:
    """``{dotted name: value}`` of a config dataclass, nested dataclasses' fields included."""
    out = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if dataclasses.is_dataclass(v):
            out.update(flat_fields(v, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = v
    return out


def algo_config(cfg: DictConfig):
    """The learner's config dataclass, with the run-level num_envs / total_timesteps applied."""
    spec = learner(cfg.algo_name)
    cls = spec.config
    values = OmegaConf.to_container(cfg.algo, resolve=True)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if cfg.num_envs and "num_envs" in fields:
        values["num_envs"] = int(cfg.num_envs)
    if cfg.total_timesteps and "total_timesteps" in fields:
        values["total_timesteps"] = int(cfg.total_timesteps)
    config = _frozen(cls, values)
    spec.validate(config)
    return config


def make_mesh(cfg: DictConfig):
    """The device mesh for ``num_devices`` (None for one device)."""
    devices = jax.devices()
    n = int(cfg.num_devices) or len(devices)
    if n > len(devices):
        hint = (" (on CPU, export XLA_FLAGS=--xla_force_host_platform_device_count="
                f"{n} before starting)" if jax.default_backend() == "cpu" else "")
        raise ConfigError(f"bad value {n} for num_devices: only {len(devices)} device(s) available{hint}")
    if n == 1:
        return None
    return jax.sharding.Mesh(np.asarray(devices[:n]), ("data",))


def make_env(cfg: DictConfig, mesh=None):
    """The :class:`~jaxfrenet.env.highway.HighwayEnv` a config describes (split over ``mesh`` if given)."""
    e = cfg.env
    # traffic_lane_changes=false leaves them to the realism setting (realistic turns them on).
    kwargs = dict(action_mode=_action_mode(cfg), lane_planner=e.lane_planner,
                  traffic_lane_changes=True if e.traffic_lane_changes else None,
                  realism=e.get("realism", "ideal"), mesh=mesh)
    if e.get("tracking", "auto") != "auto":
        kwargs["tracking"] = e.tracking
    if e.get("leader_search", "auto") != "auto":
        kwargs["leader_search"] = e.leader_search
    if e.max_vehicles:
        kwargs["max_vehicles"] = int(e.max_vehicles)
    if e.ticks_per_step:
        kwargs["ticks_per_step"] = int(e.ticks_per_step)
    if e.observation_noise != "auto":
        kwargs["observation_noise"] = e.observation_noise == "on"
    try:
        return HighwayEnv(e.preset, **kwargs)
    except ValueError as err:
        raise ConfigError(f"bad env setting: {err}") from err


def env_params(cfg: DictConfig, env):
    """The env's params: its preset's defaults with every ``env.params`` value applied and range-checked."""
    return checked_params(env.default_params.replace(**OmegaConf.to_container(cfg.env.params)))


def checked_params(params):
    """``params``, or a :class:`ConfigError` naming the ``env.params`` field outside its physical range."""
    try:
        check_params(params)
    except ValueError as e:
        raise ConfigError(f"bad env.params.{e}") from None
    return params
