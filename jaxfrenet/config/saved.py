"""Saved runs: a run directory's ``config.yaml`` upgraded to today's schema, and the command that trains it.

A config saved before a field existed means the value runs were trained with
then (:data:`LEGACY_DEFAULTS`, :data:`LEGACY_TRAIN_DEFAULTS`), and one saved
with the encoder's fields flat at ``algo.<field>`` has them moved into
``algo.encoder``, so that old runs load, evaluate and resume as trained.
"""
from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from jaxfrenet.config.cli import SWEEP_PREFIX, parse, split_overrides, sweep_fields
from jaxfrenet.config.tree import ENCODER_FIELDS, ConfigError, algo_config, all_keys, check_ranges, flat_fields, schema

__all__ = ["LEGACY_DEFAULTS", "LEGACY_TRAIN_DEFAULTS", "upgrade_saved", "load_saved", "from_saved", "command_line"]


# Learner fields added with a default that differs from what runs saved
# before them were trained with: a saved config.yaml without the field means
# this value, so that those runs still load, evaluate and resume as trained.
LEGACY_DEFAULTS = {
    "ddpg": {"critic_layer_norm": False,      # runs saved before the LayerNorm critic
             "bootstrap_at_goal": False,      # ... before the goal was bootstrapped
             "critic_input": "observation",   # ... before the critic_input option
             "demo": "none",                  # ... before the demo option
             "obs_storage": "full"},          # ... before frame storage (a checkpoint's layout)
    "dqn": {"obs_storage": "full"},
}


# The same for the run's own keys (TrainConfig): a run saved before
# validation picked best.jfc by training success, and resumes doing so.
LEGACY_TRAIN_DEFAULTS = {"validation_scenarios": 0}     # runs saved before the validation set


def upgrade_saved(saved: DictConfig) -> DictConfig:
    """A saved run's config with the fields it predates (:data:`LEGACY_DEFAULTS`,
    :data:`LEGACY_TRAIN_DEFAULTS`) set to their old values, the encoder's
    fields of a config saved flat (``algo.network``, ``algo.conv_features``, ...)
    moved into ``algo.encoder``, and its leader search as :func:`_leader_search` reads it."""
    saved = _nest_encoder(saved)
    algo = saved.get("algo") or {}
    missing = {k: v for k, v in LEGACY_DEFAULTS.get(saved.get("algo_name", ""), {}).items() if k not in algo}
    top = {k: v for k, v in LEGACY_TRAIN_DEFAULTS.items() if k not in saved}
    if missing:
        top["algo"] = missing
    search = _leader_search(saved.get("env") or {})
    if search is not None:
        top["env"] = {"leader_search": search}
    return OmegaConf.merge(saved, top) if top else saved


def _leader_search(env) -> str | None:
    """``env.leader_search`` of a run saved while ``all_pairs`` was every setting's default (or before the key).

    A run whose traffic changed lanes searched all pairs, and keeps doing so.
    For a run whose traffic kept its lanes the search had no effect, so it
    reads as today's default, ``auto``: evaluated in the realistic setting, the
    run meets that setting's traffic.  ``None``: nothing to change.
    """
    if env.get("leader_search", "all_pairs") != "all_pairs":
        return None
    lane_changing = bool(env.get("traffic_lane_changes", False)) or env.get("realism", "ideal") == "realistic"
    return "all_pairs" if lane_changing else "auto"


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
    for k, v in split_overrides(list(overrides)):
        try:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([f"{k}={v}"]))
        except OmegaConfBaseException as e:
            raise ConfigError(f"bad override {k}={v}: {str(e).splitlines()[0]}") from e
    check_ranges(cfg)
    return cfg


# Keys that say where and how a run is kept, not what it learns.
_BOOKKEEPING = ("seed", "num_seeds", "run_dir", "resume", "progress", "tensorboard", "checkpoint_every_s",
                "keep_checkpoints", "num_devices", "distributed", "chunk_updates", "hang_after_s",
                "supervise")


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
    ours, base = flat_fields(algo_config(cfg)), flat_fields(algo_config(default))
    args += [f"algo.{k}={fmt(v)}" for k, v in ours.items() if v != base[k]]
    skip = set(_BOOKKEEPING) | {"algo_name", "env.preset", "num_envs", "total_timesteps"}
    for k in sorted(all_keys(default)):
        if k.startswith("algo.") or k in skip or k.split(".")[0] in skip:
            continue
        v, d = OmegaConf.select(cfg, k), OmegaConf.select(default, k)
        if v != d:
            args.append(f"{k}={fmt(v)}")
    args += [f"{SWEEP_PREFIX}{k}={fmt(v)}" for k, v in sweep_fields(cfg).items()]
    return "python -m jaxfrenet.train " + " ".join(args)
