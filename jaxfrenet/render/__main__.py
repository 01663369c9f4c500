"""``python -m jaxfrenet.render gif <run_dir> [key=value ...]``: a trained agent and a baseline, side by side.

Both drive the same scenario from the same start, keyed as the evaluation's
episodes (so what the GIF shows is what ``python -m jaxfrenet.evaluate``
scores); one strip per agent, a window following each ego.
"""
from __future__ import annotations

import sys
from pathlib import Path

from jaxfrenet import commands
from jaxfrenet import config as C
from jaxfrenet.agents import baselines as BL
from jaxfrenet.render.drive import check_scenario, gif_from_run

USAGE = """usage: python -m jaxfrenet.render gif <run_dir> [key=value ...]

  <run_dir>             a trained run (python -m jaxfrenet.train); its best checkpoint, seed 0
  baseline=agile        the baseline beside it: agile or safe
  scenario=case1        case1, case2, case3 (the paper's case studies) or <set>:<index>, a scenario of a
                        random set of 1000 (development:0; sets: development, validation, test)
  seconds=8             simulated seconds shown (the GIF plays them in real time)
  fps=8                 frames per simulated second
  which=best            the run's checkpoint: best or last
  label=                the run's name in the GIF (default: from its algorithm, e.g. End-to-end RL (DDPG))
  out=drive.gif         where the GIF goes
"""

DEFAULTS = {"baseline": "agile", "scenario": "case1", "seconds": "8", "fps": "8", "which": "best", "label": "",
            "out": "drive.gif"}


def _number(key: str, text: str, low: float, high: float) -> float:
    try:
        value = float(text)
    except ValueError:
        raise C.ConfigError(f"bad value {text!r} for {key}: expected a number") from None
    if not low <= value <= high:
        raise C.ConfigError(f"bad value {text!r} for {key}: between {low:g} and {high:g}")
    return value


def parse(args) -> dict:
    """``gif <run_dir> key=value ...`` as a dict of checked values (``ConfigError`` on bad input)."""
    if not args or args[0] != "gif":
        raise C.ConfigError(f"unknown command {args[0]!r}: the command is gif" if args
                            else "a command is required: gif")
    if len(args) < 2 or "=" in args[1]:
        raise C.ConfigError("gif needs a run directory: python -m jaxfrenet.render gif <run_dir> [key=value ...]")
    values = dict(C.key_values(args[2:], DEFAULTS, "baseline=agile"), run_dir=args[1])
    if values["baseline"] not in BL.STYLES:
        raise C.ConfigError(f"bad value {values['baseline']!r} for baseline: safe or agile")
    if values["which"] not in ("best", "last"):
        raise C.ConfigError(f"bad value {values['which']!r} for which: best or last")
    values["seconds"] = _number("seconds", values["seconds"], 1.0, 120.0)
    values["fps"] = _number("fps", values["fps"], 1.0, 30.0)
    check_scenario(values["scenario"])
    if not (Path(values["run_dir"]) / "config.yaml").exists():
        raise C.ConfigError(f"{values['run_dir']} is not a run directory: it has no config.yaml")
    return values


def main(argv=None) -> int:
    return commands.run(argv, USAGE, _main)


def _main(args: list[str]) -> int:
    values = parse(args)
    path = gif_from_run(values.pop("run_dir"), values.pop("out"), **values)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
