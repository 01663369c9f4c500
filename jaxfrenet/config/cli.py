"""The command line: ``key=value`` overrides parsed into a checked config tree, sweeps included.

:func:`parse` reads ``python -m jaxfrenet.train``'s arguments over the schema
and the pairing's preset file; :func:`key_values` reads the smaller commands'
flat keys.  A sweep (``sweep.algo.<float field>=[v1,v2,...]``) becomes
``cfg.sweep`` and :func:`sweep_grid` lists its configurations.
"""
from __future__ import annotations

import dataclasses
import itertools
import math

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException, ValidationError

from jaxfrenet.config.tree import PRESET_DIR, ConfigError, algo_config, all_keys, check_ranges, schema, suggest
from jaxfrenet.env.highway import PRESETS, REALISM

__all__ = ["key_values", "split_overrides", "parse", "SWEEP_PREFIX", "sweep_fields", "sweep_grid"]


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
                              + suggest(key, defaults))
        values[key] = value
    return values


def split_overrides(args: list[str]):
    pairs = []
    for a in args:
        if "=" not in a:
            raise ConfigError(f"bad argument {a!r}: overrides are key=value, e.g. algo=ppo num_envs=1024")
        k, v = a.split("=", 1)
        if not k:
            raise ConfigError(f"bad argument {a!r}: an override needs a key before '='")
        pairs.append((k.strip(), v))
    return pairs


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
    pairs = split_overrides(args)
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
    if preset not in PRESETS:
        raise ConfigError(f"bad value {preset!r} for env.preset: choose one of {', '.join(PRESETS)}"
                          + suggest(preset, PRESETS))
    if realism not in REALISM:
        raise ConfigError(f"bad value {realism!r} for env.realism: choose one of {', '.join(REALISM)}"
                          + suggest(realism, REALISM))
    cfg = schema(algo, preset, realism)
    preset_file = PRESET_DIR / f"{algo}-{preset}.yaml"
    if preset_file.exists():
        try:
            cfg = OmegaConf.merge(cfg, OmegaConf.load(preset_file))
        except OmegaConfBaseException as e:                    # a broken preset is our bug, say where
            raise ConfigError(f"preset file {preset_file} does not match the schema: {e}") from e
    valid = all_keys(cfg)
    for k, v in rest:
        if k not in valid:
            prefix_hint = [x for x in valid if x.startswith(k + ".")]
            allowed = ("; it is a group, set one of its keys: " + ", ".join(prefix_hint[:8])) if prefix_hint else ""
            raise ConfigError(f"unknown key {k!r}{allowed}" + (suggest(k, valid) if not prefix_hint else "")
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
    try:
        OmegaConf.resolve(cfg)         # ${...} interpolations now, while the key they are in can be named
    except OmegaConfBaseException as e:
        raise ConfigError(f"cannot resolve {getattr(e, 'full_key', None) or 'an interpolation'}: "
                          f"{str(e).splitlines()[0]}") from None
    check_ranges(cfg)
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
                              + suggest(k, [SWEEP_PREFIX + f for f in fields]))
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
