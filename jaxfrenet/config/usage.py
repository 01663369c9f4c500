"""``python -m jaxfrenet.train --help``: every key with its default and its one-line help.

A field's help is its attribute docstring (the string literal right below its
declaration, PEP 257), which the API reference shows too.
"""
from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap

from omegaconf import OmegaConf

from jaxfrenet.agents import LEARNERS
from jaxfrenet.config.tree import PRESET_DIR, EnvConfig, TrainConfig, all_keys, env_params_fields
from jaxfrenet.env.state import EnvParams

__all__ = ["HELP_WIDTH", "field_help", "help_text"]


def field_help(cls) -> dict[str, str]:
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


HELP_WIDTH = 120     # no line of --help is wider

_KEY_WIDTH = 40


def _help_line(key: str, meaning: str) -> str:
    return f"  {key:<{_KEY_WIDTH}} {meaning}".rstrip()


def help_text() -> str:
    """Every key with its default and its one-line help (the field's docstring), for ``--help``."""
    lines = ["usage: python -m jaxfrenet.train [key=value ...]", "",
             _help_line("algo=<name>", "the learner: " + ", ".join(LEARNERS) + " (default ddpg)"), ""]

    def fields(cls, prefix, defaults=None):
        helps = field_help(cls)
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
    helps = field_help(EnvParams)
    lines.append("environment parameters, env.params.<name> (the paper preset's defaults; the reference")
    lines.append("preset's differ, see HighwayEnv.default_params):")
    for k, v in env_params_fields().items():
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
            lines.append(f"  {f.stem:<20} " + " ".join(f"{k}={OmegaConf.select(tree, k)!r}" for k in all_keys(tree)))
    return "\n".join(lines)
