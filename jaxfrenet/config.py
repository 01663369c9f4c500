"""Configuration of the command-line front-ends: schema, presets, overrides, errors.

A training run is described by one tree::

    algo:   {name: ddpg, <the learner's dataclass fields>}
    env:    {preset, action_mode, lane_planner, ..., params: {<EnvParams fields>}}
    num_envs, total_timesteps, seed, num_seeds, run_dir, resume, chunk_updates, ...

built as OmegaConf structured configs over the dataclasses (the learners'
own config dataclasses hold their published defaults), then updated by

1. the preset file ``jaxfrenet/presets/<algo>-<env preset>.yaml`` if it exists
   (tuned settings that differ from the dataclass defaults for that pairing),
2. Hydra-style ``key=value`` overrides from the command line
   (``algo=ppo env.preset=reference algo.learning_rate=3e-4 num_envs=1024``).

Errors in user input raise :class:`ConfigError` with one line that names the
key, says what is allowed and suggests the nearest valid key; the front-ends
turn it into exit status 2.
"""
from __future__ import annotations

import ast
import dataclasses
import difflib
import inspect
import itertools
import math
import textwrap
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException, ValidationError

from jaxfrenet.agents import LEARNERS, LearnerSpec
from jaxfrenet.agents.networks import EncoderConfig
from jaxfrenet.env.state import check_params

__all__ = ["learner", "ConfigError", "TrainConfig", "EnvConfig", "schema", "parse", "from_saved",
           "upgrade_saved", "load_saved", "LEGACY_DEFAULTS", "LEGACY_TRAIN_DEFAULTS", "SELECT_BY", "select_column",
           "help_text", "algo_config", "make_env", "make_mesh", "env_params", "checked_params", "key_values",
           "PRESET_DIR", "command_line", "sweep_grid", "sweep_fields", "SWEEP_PREFIX"]

PRESET_DIR = Path(__file__).resolve().parent / "presets"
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
    """s; a chunk idle this long and 20x the median is a hang: exit 124 (0: off)."""
    sweep: dict[str, Any] = dataclasses.field(default_factory=dict)
    """A grid trained in one program: sweep.algo.<float field>=[v1,v2,...]."""


def _field_help(cls) -> dict[str, str]:
    """Each field's one-line help: the string literal right below its declaration.

    That is the attribute docstring of PEP 257, which the API reference shows
    too; a field without one maps to ``""``.
    """
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    tree = ast.parse(source)
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    out = {}
    for node, after in zip(body, body[1:] + [None]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            doc = (after.value.value if isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                   and isinstance(after.value.value, str) else "")
            out[node.target.id] = doc.strip()
    return out


def learner(algo: str) -> LearnerSpec:
    """The registered learner ``algo`` (:data:`jaxfrenet.agents.LEARNERS`), or a :class:`ConfigError`."""
    if algo not in LEARNERS:
        raise ConfigError(f"unknown algorithm {algo!r}: choose one of {', '.join(LEARNERS)}"
                          + _suggest(algo, LEARNERS))
    return LEARNERS[algo]


def key_values(args, defaults: dict, example: str) -> dict:
    """``key=value`` arguments over ``defaults`` (a small command's keys), as strings.

    Raises :class:`ConfigError` for an argument without ``=`` (naming ``example``) or an unknown
    key (with a did-you-mean).
    """
    values = dict(defaults)
    for a in args:
        key, sep, value = a.partition("=")
        if not sep:
            raise ConfigError(f"bad argument {a!r}: arguments are key=value, e.g. {example}")
        if key not in defaults:
            raise ConfigError(f"unknown key {key!r}: allowed keys are {', '.join(defaults)}"
                              + _suggest(key, defaults))
        values[key] = value
    return values


def _suggest(word, options) -> str:
    close = difflib.get_close_matches(str(word), [str(o) for o in options], n=1, cutoff=0.5)
    return f" (did you mean {close[0]}?)" if close else ""


def _env_params_fields(preset: str = "paper", realism: str = "ideal") -> dict:
    """The scalar fields of the preset's default EnvParams (the settable ``env.params``)."""
    from jaxfrenet.env.highway import HighwayEnv
    from jaxfrenet.env.state import EnvParams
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
        [(k, type(v), dataclasses.field(default=v)) for k, v in _env_params_fields(env_preset, realism).items()])
    OmegaConf.set_struct(env_node, False)
    env_node.params = OmegaConf.structured(overrides)
    OmegaConf.set_struct(root, False)
    root.env = env_node
    root.algo = algo_node
    root.algo_name = algo
    OmegaConf.set_struct(root, True)
    OmegaConf.set_struct(root.sweep, False)      # {"algo": {field: [values]}}: keys of the learner's choosing
    return root


def _split_overrides(args: list[str]):
    pairs = []
    for a in args:
        if "=" not in a:
            raise ConfigError(f"bad argument {a!r}: overrides are key=value, e.g. algo=ppo num_envs=1024")
        k, v = a.split("=", 1)
        if not k:
            raise ConfigError(f"bad argument {a!r}: an override needs a key before '='")
        pairs.append((k.strip(), v))
    return pairs


def _all_keys(node, prefix="") -> list[str]:
    """Every settable (leaf) key of a config, dotted."""
    keys = []
    for k, v in node.items():
        if isinstance(v, DictConfig):
            keys += _all_keys(v, f"{prefix}{k}.")
        else:
            keys.append(f"{prefix}{k}")
    return keys


def _coerce_integral(cfg: DictConfig, key: str, value: str) -> str:
    """``2e6`` for an int field: accept floats with an integral value."""
    try:
        current = OmegaConf.select(cfg, key, throw_on_missing=False)
    except OmegaConfBaseException:
        return value
    if isinstance(current, bool) or not isinstance(current, int):
        return value
    try:
        f = float(value)
    except ValueError:
        return value
    if math.isfinite(f) and f == int(f):
        return str(int(f))
    return value


def parse(args: list[str]) -> DictConfig:
    """The resolved config for command-line ``args`` (``key=value`` strings).

    Raises :class:`ConfigError` for an unknown key, algorithm, type or value.
    """
    pairs = _split_overrides(args)
    algo = "ddpg"
    rest, sweeps = [], []
    for k, v in pairs:
        if k in ("algo", "algo.name"):
            algo = v
        elif k == "sweep" or k.startswith("sweep."):
            sweeps.append((k, v))
        else:
            rest.append((k, v))
    preset = dict(rest).get("env.preset", "paper")
    realism = dict(rest).get("env.realism", "ideal")
    from jaxfrenet.env.highway import PRESETS, REALISM
    if preset not in PRESETS:
        raise ConfigError(f"bad value {preset!r} for env.preset: choose one of {', '.join(PRESETS)}"
                          + _suggest(preset, PRESETS))
    if realism not in REALISM:
        raise ConfigError(f"bad value {realism!r} for env.realism: choose one of {', '.join(REALISM)}"
                          + _suggest(realism, REALISM))
    cfg = schema(algo, preset, realism)
    preset_file = PRESET_DIR / f"{algo}-{preset}.yaml"
    if preset_file.exists():
        try:
            cfg = OmegaConf.merge(cfg, OmegaConf.load(preset_file))
        except OmegaConfBaseException as e:                    # a broken preset is our bug, say where
            raise ConfigError(f"preset file {preset_file} does not match the schema: {e}") from e
    valid = _all_keys(cfg)
    for k, v in rest:
        if k not in valid:
            prefix_hint = [x for x in valid if x.startswith(k + ".")]
            allowed = ("; it is a group, set one of its keys: " + ", ".join(prefix_hint[:8])) if prefix_hint else ""
            raise ConfigError(f"unknown key {k!r}{allowed}" + (_suggest(k, valid) if not prefix_hint else "")
                              + ("" if prefix_hint else f" (see --help for all {len(valid)} keys)"))
        v = _coerce_integral(cfg, k, v)
        try:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([f"{k}={v}"]))
        except ValidationError as e:
            current = OmegaConf.select(cfg, k)
            kind = type(current).__name__ if current is not None else "value"
            raise ConfigError(f"bad value {v!r} for {k}: expected {kind} like {current!r}") from e
        except OmegaConfBaseException as e:
            raise ConfigError(f"bad override {k}={v}: {str(e).splitlines()[0]}") from e
    _check_ranges(cfg)
    if sweeps:
        cfg.sweep = _parse_sweep(cfg, sweeps)
        _check_sweep(cfg)
    return cfg


SWEEP_PREFIX = "sweep.algo."


def _sweep_values(key: str, text: str) -> list[float]:
    """``[1e-4, 3e-4]`` -> ``[0.0001, 0.0003]``: a sweep's values, a non-empty list of finite numbers."""
    s = text.strip()
    example = f"{key}=[1e-4,3e-4]"
    if not (s.startswith("[") and s.endswith("]")):
        raise ConfigError(f"bad value {text!r} for {key}: a sweep takes a list of values, e.g. {example}")
    items = [x.strip() for x in s[1:-1].split(",")] if s[1:-1].strip() else []
    if not items:
        raise ConfigError(f"empty list for {key}: give the values to train, e.g. {example}")
    try:
        values = [float(x) for x in items]
    except ValueError as e:
        raise ConfigError(f"bad value {text!r} for {key}: expected numbers, e.g. {example}") from e
    if not all(math.isfinite(v) for v in values):
        raise ConfigError(f"bad value {text!r} for {key}: every value must be finite")
    return values


def _parse_sweep(cfg: DictConfig, pairs) -> dict:
    """``{"algo": {field: [values]}}`` from ``sweep.algo.<field>=[...]`` overrides, fields in their order.

    Only float fields are swept: the learners use their int, bool and str
    fields as sizes or to choose code paths, which one program cannot vary.
    A float field the learner uses in Python all the same (e.g. to build a
    network) is refused later, when the sweep is traced.
    """
    base = algo_config(cfg)
    fields = [f.name for f in dataclasses.fields(base)]
    floats = [f for f in fields if type(getattr(base, f)) is float]
    grid = {}
    for k, v in pairs:
        name = k[len(SWEEP_PREFIX):] if k.startswith(SWEEP_PREFIX) else None
        if name is None or not name or "." in name:
            tail = k.split(".")[-1]
            hint = f" (did you mean {SWEEP_PREFIX}{tail}?)" if tail in fields else ""
            raise ConfigError(f"bad sweep key {k!r}: a sweep is {SWEEP_PREFIX}<field>=[v1,v2,...], "
                              f"e.g. {SWEEP_PREFIX}learning_rate=[1e-4,3e-4]{hint}")
        if name not in fields:
            raise ConfigError(f"unknown key {k!r}: {cfg.algo_name} has no field {name!r}"
                              + _suggest(k, [SWEEP_PREFIX + f for f in fields]))
        if name in grid:
            raise ConfigError(f"{k} is given twice: give all its values in one list")
        if name not in floats:
            kind = type(getattr(base, name)).__name__
            raise ConfigError(f"{k} changes the program's shape or structure ({'an' if kind[0] in 'aeiou' else 'a'} "
                              f"{kind} field); sweep it with separate runs (sweepable: {cfg.algo_name}'s float fields, "
                              f"e.g. {', '.join(floats[:4])})")
        grid[name] = _sweep_values(k, v)
    return {"algo": grid}


def sweep_fields(cfg) -> dict[str, list[float]]:
    """The swept learner fields and their values (``{}`` for a run without a sweep)."""
    sweep = cfg.get("sweep") or {}
    algo = sweep.get("algo") or {}
    return {str(k): [float(x) for x in v] for k, v in algo.items()}


def sweep_grid(cfg) -> list[dict[str, float]]:
    """Every configuration of the sweep's grid as ``{field: value}``, the last field varying fastest.

    ``[]`` for a run without a sweep.  Configuration ``c`` of the list is
    the ``cfg<c>`` of ``metrics.csv`` and of the summary's sweep table.
    """
    fields = sweep_fields(cfg)
    if not fields:
        return []
    return [dict(zip(fields, values)) for values in itertools.product(*fields.values())]


def _check_sweep(cfg: DictConfig):
    """Validates every configuration of the grid by the learner's own rules, before anything is traced."""
    for values in sweep_grid(cfg):
        one = cfg.copy()
        for k, v in values.items():
            one.algo[k] = v
        try:
            algo_config(one)
        except (ValueError, TypeError) as e:
            where = ", ".join(f"{k}={v:g}" for k, v in values.items())
            raise ConfigError(f"bad value in the sweep (configuration {where}): {e}") from e


# Keys that say where and how a run is kept, not what it learns.
_BOOKKEEPING = ("seed", "num_seeds", "run_dir", "resume", "progress", "tensorboard", "checkpoint_every_s",
                "keep_checkpoints", "num_devices", "distributed", "chunk_updates", "hang_after_s")


def command_line(cfg: DictConfig) -> str:
    """The ``python -m jaxfrenet.train`` command that trains ``cfg`` from today's defaults.

    Only what differs from :func:`parse`'s defaults for the run's algorithm
    and preset appears: the learner's effective fields (``algo.<field>``, the
    run-level ``num_envs`` / ``total_timesteps`` folded in), the environment's
    keys and the other run keys, bookkeeping such as ``seed`` and ``run_dir``
    left out.  So a table can say what each of its columns is.
    """
    algo, preset = cfg.algo_name, cfg.env.preset
    default = parse([f"algo={algo}", f"env.preset={preset}"])
    fmt = lambda v: (f"[{','.join(str(x) for x in v)}]" if isinstance(v, (list, tuple))
                     else str(v).lower() if isinstance(v, bool) else str(v))
    args = [f"algo={algo}"] + ([f"env.preset={preset}"] if preset != "paper" else [])
    ours, base = _flat_fields(algo_config(cfg)), _flat_fields(algo_config(default))
    args += [f"algo.{k}={fmt(v)}" for k, v in ours.items() if v != base[k]]
    skip = set(_BOOKKEEPING) | {"algo_name", "env.preset", "num_envs", "total_timesteps"}
    for k in sorted(_all_keys(default)):
        if k.startswith("algo.") or k in skip or k.split(".")[0] in skip:
            continue
        v, d = OmegaConf.select(cfg, k), OmegaConf.select(default, k)
        if v != d:
            args.append(f"{k}={fmt(v)}")
    args += [f"{SWEEP_PREFIX}{k}={fmt(v)}" for k, v in sweep_fields(cfg).items()]
    return "python -m jaxfrenet.train " + " ".join(args)


# Learner fields added with a default that differs from what runs saved
# before them were trained with: a saved config.yaml without the field means
# this value, so that those runs still load, evaluate and resume as trained.
LEGACY_DEFAULTS = {
    "ddpg": {"critic_layer_norm": False,      # runs saved before the LayerNorm critic
             "bootstrap_at_goal": False,      # ... before the goal was bootstrapped
             "critic_input": "observation",   # ... before the critic_input option
             "demo": "none"},                 # ... before the demo option
}


# What picks best.jfc on the validation set (TrainConfig.select_by) -> the validation column it maximises.
SELECT_BY = {"auto": None, "average": "val_average", "return": "val_mean_return", "success": "val_success_rate"}


def select_column(cfg) -> str:
    """The ``metrics.csv`` column whose maximum over the validated chunks is ``best.jfc``."""
    if cfg.select_by == "auto":
        return SELECT_BY["return" if cfg.env.preset == "reference" else "average"]
    return SELECT_BY[cfg.select_by]


# The same for the run's own keys (TrainConfig): a run saved before
# validation picked best.jfc by training success, and resumes doing so.
LEGACY_TRAIN_DEFAULTS = {"validation_scenarios": 0}     # runs saved before the validation set


def upgrade_saved(saved: DictConfig) -> DictConfig:
    """A saved run's config with the fields it predates (:data:`LEGACY_DEFAULTS`,
    :data:`LEGACY_TRAIN_DEFAULTS`) set to their old values, and the encoder's
    fields of a config saved flat (``algo.network``, ``algo.conv_features``, ...)
    moved into ``algo.encoder``."""
    saved = _nest_encoder(saved)
    algo = saved.get("algo") or {}
    missing = {k: v for k, v in LEGACY_DEFAULTS.get(saved.get("algo_name", ""), {}).items() if k not in algo}
    top = {k: v for k, v in LEGACY_TRAIN_DEFAULTS.items() if k not in saved}
    if missing:
        top["algo"] = missing
    return OmegaConf.merge(saved, top) if top else saved


def _nest_encoder(saved: DictConfig) -> DictConfig:
    """``saved`` with a flat ``algo.<encoder field>`` moved to ``algo.encoder.<field>``."""
    algo = saved.get("algo")
    if not isinstance(algo, DictConfig) or not any(k in algo for k in ENCODER_FIELDS):
        return saved
    flat = OmegaConf.to_container(algo)
    encoder = {k: flat.pop(k) for k in ENCODER_FIELDS if k in flat}
    flat["encoder"] = {**flat.get("encoder", {}), **encoder}
    out = saved.copy()
    out.algo = flat
    return out


def load_saved(run_dir, overrides: list[str] = ()) -> DictConfig:
    """A run directory's ``config.yaml``, upgraded and validated as :func:`from_saved` does, plus overrides.

    Raises :class:`ConfigError` naming the file when it is missing, not YAML, empty or not a run's config.
    """
    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        raise ConfigError(f"{str(run_dir)!r} is not a run directory: {path} does not exist")
    try:
        saved = OmegaConf.load(path)
    except Exception as e:                   # the YAML parser's errors have no common base class
        raise ConfigError(f"{path} is not valid YAML: {str(e).splitlines()[0]}") from None
    if not isinstance(saved, DictConfig) or "algo_name" not in saved or "env" not in saved:
        raise ConfigError(f"{path} is not a jaxfrenet run's config (it has no algo_name and env): "
                          "an empty or foreign file")
    return from_saved(saved, overrides)


def from_saved(saved: DictConfig, overrides: list[str] = ()) -> DictConfig:
    """A saved run's config (its ``config.yaml``) validated against today's schema, plus overrides."""
    saved = upgrade_saved(saved)
    cfg = schema(saved.algo_name, saved.env.preset, saved.env.get("realism", "ideal"))
    try:
        cfg = OmegaConf.merge(cfg, saved)
    except OmegaConfBaseException as e:
        raise ConfigError(f"the saved config does not fit this version's schema: {str(e).splitlines()[0]}") from e
    for k, v in _split_overrides(list(overrides)):
        try:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([f"{k}={v}"]))
        except OmegaConfBaseException as e:
            raise ConfigError(f"bad override {k}={v}: {str(e).splitlines()[0]}") from e
    _check_ranges(cfg)
    return cfg


def _check_ranges(cfg: DictConfig):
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
         + _suggest(cfg.select_by, SELECT_BY))
    from jaxfrenet.env.highway import ACTION_MODES, LANE_PLANNERS, PRESETS
    need(cfg.env.preset in PRESETS, "env.preset", f"choose one of {', '.join(PRESETS)}"
         + _suggest(cfg.env.preset, PRESETS))
    need(cfg.env.action_mode in ACTION_MODES + ("auto",), "env.action_mode",
         f"choose one of auto, {', '.join(ACTION_MODES)}")
    need(cfg.env.lane_planner in LANE_PLANNERS, "env.lane_planner", f"choose one of {', '.join(LANE_PLANNERS)}")
    need(cfg.env.observation_noise in ("auto", "on", "off"), "env.observation_noise", "choose auto, on or off")
    from jaxfrenet.env.highway import REALISM, TRACKING
    need(cfg.env.realism in REALISM, "env.realism", f"choose one of {', '.join(REALISM)}"
         + _suggest(cfg.env.realism, REALISM))
    need(cfg.env.tracking in ("auto",) + TRACKING, "env.tracking", f"choose one of auto, {', '.join(TRACKING)}"
         + _suggest(cfg.env.tracking, ("auto",) + TRACKING))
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
    demo = getattr(acfg, "demo", "none")       # DDPG's demonstrator (the env decides what auto is)
    need(demo != "custom", "algo.demo", "custom takes a demonstrator passed to make_learner from Python; "
         "choose auto, none, safe or agile")
    need(demo in ("auto", "none") or (cfg.env.preset == "paper" and mode == "continuous"), "algo.demo",
         f"the baselines demonstrate the paper preset's continuous trajectories, not env.preset="
         f"{cfg.env.preset}'s; choose auto or none")
    env_params(cfg, make_env(cfg))             # every env.params value in its physical range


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


def _flat_fields(config, prefix="") -> dict:
    """``{dotted name: value}`` of a config dataclass, nested dataclasses' fields included."""
    out = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if dataclasses.is_dataclass(v):
            out.update(_flat_fields(v, f"{prefix}{f.name}."))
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
    import jax
    import numpy as np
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
    from jaxfrenet.env.highway import HighwayEnv
    e = cfg.env
    # traffic_lane_changes=false leaves them to the realism setting (realistic turns them on).
    kwargs = dict(action_mode=_action_mode(cfg), lane_planner=e.lane_planner,
                  traffic_lane_changes=True if e.traffic_lane_changes else None,
                  realism=e.get("realism", "ideal"), mesh=mesh)
    if e.get("tracking", "auto") != "auto":
        kwargs["tracking"] = e.tracking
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


HELP_WIDTH = 120     # no line of --help is wider
_KEY_WIDTH = 40


def _help_line(key: str, meaning: str) -> str:
    return f"  {key:<{_KEY_WIDTH}} {meaning}".rstrip()


def help_text() -> str:
    """Every key with its default and its one-line help (the field's docstring), for ``--help``."""
    lines = ["usage: python -m jaxfrenet.train [key=value ...]", "",
             _help_line("algo=<name>", "the learner: " + ", ".join(LEARNERS) + " (default ddpg)"), ""]

    def fields(cls, prefix, defaults=None):
        helps = _field_help(cls)
        for f in dataclasses.fields(cls):
            default = (getattr(defaults, f.name) if defaults is not None else
                       f.default if f.default is not dataclasses.MISSING else
                       (f.default_factory() if f.default_factory is not dataclasses.MISSING else None))
            if dataclasses.is_dataclass(default):      # a nested config: its fields, with this default
                fields(type(default), f"{prefix}{f.name}.", default)
            else:
                lines.append(_help_line(f"{prefix}{f.name}={default!r}", helps.get(f.name, "")))

    def section(title, cls, prefix):
        lines.append(title)
        fields(cls, prefix)
        lines.append("")

    section("run:", TrainConfig, "")
    section("environment:", EnvConfig, "env.")
    from jaxfrenet.env.state import EnvParams
    helps = _field_help(EnvParams)
    lines.append("environment parameters, env.params.<name> (the paper preset's defaults; the reference")
    lines.append("preset's differ, see HighwayEnv.default_params):")
    for k, v in _env_params_fields().items():
        lines.append(_help_line(f"env.params.{k}={v!r}", helps.get(k, "")))
    lines.append("")
    for name, spec in LEARNERS.items():
        section(f"algo={name} ({spec.action_kind} actions): algo.<key>", spec.config, "algo.")
    files = sorted(PRESET_DIR.glob("*.yaml"))
    if files:
        lines.append("tuned settings of one pairing (jaxfrenet/presets/<algo>-<env preset>.yaml; "
                     "the command line overrides them):")
        for f in files:
            tree = OmegaConf.load(f)
            lines.append(f"  {f.stem:<20} " + " ".join(f"{k}={OmegaConf.select(tree, k)!r}" for k in _all_keys(tree)))
    return "\n".join(lines)
