"""``python -m jaxfrenet.evaluate``: the paper's tables, with intervals, from the command line.

    python -m jaxfrenet.evaluate agents=safe,agile,ddpg:runs/a,dqn:runs/b scenarios=test

The command loads every agent (:func:`load_agents`: the baselines by name,
every seed of a trained run), scores them on the same scenarios and writes
each scenario set's table as Markdown, CSV and JSON with a bar chart;
:func:`compare` does the same from Python.  The scoring and the tables are the
library's, :mod:`jaxfrenet.evaluation`; their names are importable from here too
(``from jaxfrenet.evaluate import evaluate_policy, table``).
"""
from __future__ import annotations

import glob
import json
import math
import sys
from pathlib import Path

import jax
import numpy as np
from omegaconf import OmegaConf

from jaxfrenet import commands
from jaxfrenet import config as C
from jaxfrenet import metrics as M
from jaxfrenet import runs as R
from jaxfrenet import stats as S
from jaxfrenet.agents import baselines as BL
from jaxfrenet.env.highway import REALISM, REALISTIC, HighwayEnv
from jaxfrenet.env.scenarios import scenario_seed
from jaxfrenet.env.state import EnvParams
from jaxfrenet.evaluation import (
    CASES,
    EVAL_SEED,
    PAPER_TABLE,
    RANDOM_SETS,
    ROWS,
    TABLE_METRICS,
    Agent,
    bar_chart,
    development_set,
    evaluate_policy,
    initial_states,
    make_evaluator,
    markdown_table,
    means,
    scenario_set,
    score_matrices,
    summarise,
    table,
    test_set,
    validation_set,
    write_csv,
)
from jaxfrenet.render import compare_agents

__all__ = ["compare", "load_agents", "parse_agents", "realism_params", "run", "main", "USAGE",
           # the library's names (jaxfrenet.evaluation), importable from the command's module too
           "evaluate_policy", "make_evaluator", "scenario_set", "test_set", "development_set", "validation_set",
           "summarise", "Agent", "initial_states", "score_matrices", "table", "markdown_table", "write_csv",
           "bar_chart", "means", "EVAL_SEED", "PAPER_TABLE", "ROWS", "TABLE_METRICS", "CASES", "RANDOM_SETS"]

BASELINES = ("safe", "agile")
# Uniform random actions in the paper preset: the floor "clearly beats the random policy" is
# measured against (continuous: the trajectory actions; discrete: keep / left / right).
RANDOM = {"random": "continuous", "random-discrete": "discrete"}
SCENARIO_SETS = ("test", "development", "validation", "case1", "case2", "case3", "all", "seed:<int>")

USAGE = """usage: python -m jaxfrenet.evaluate agents=<list> [key=value ...]

  agents=safe,agile,ddpg:runs/a         the baselines by name (safe, agile; random, random-discrete: uniform
                                        actions), trained agents as label:run_dir; every seed of the run is
                                        scored. One label may pool runs: label:runs/s0+runs/s1, or a glob
                                        (label:'runs/ddpg-s*'). A run's best checkpoint; label:run_dir:last
                                        for its last one
  scenarios=development                 development (where choices are made), test (sealed: only for
                                        reporting a finished table), validation (what training picks
                                        checkpoints on), seed:<int> (fresh scenarios from any integer),
                                        case1, case2, case3, all (test and the cases), or a list (case1,case2)
  num_scenarios=1000                    how many scenarios of a random set
  env.params.<name>=<value>             an environment parameter for every agent (env.params.density_max=0.6)
  env.realism=ideal                     ideal, or realistic: every agent drives a tracked car among cut-ins and
                                        varied drivers (a trained agent as it was trained, in that world)
  baseline_perception=auto              what the baselines plan on: exact (the true state, an oracle), sensor
                                        (the learner's noise and range, with the sensor's latency), or auto
                                        (sensor when realistic, exact when ideal)
  out_dir=eval                          where the tables (Markdown, CSV, JSON), scores and bar charts go
  seed=1                                the key of the episodes' steps (perception noise): 1, as training's
                                        evaluations use, so that their figures agree
  resamples=4000                        bootstrap resamples behind each 95 % interval
  render=false                          also draw the agents side by side on the case studies
"""


def _parse_value(key: str, text: str, default):
    """``text`` as the type of ``default`` (bool, int or float), finite."""
    if isinstance(default, bool):
        if text.lower() not in ("true", "false"):
            raise C.ConfigError(f"bad value {text!r} for {key}: true or false")
        return text.lower() == "true"
    try:
        value = float(text)
    except ValueError:
        raise C.ConfigError(f"bad value {text!r} for {key}: expected a number") from None
    if not math.isfinite(value):
        raise C.ConfigError(f"bad value {text!r} for {key}: must be finite")
    if isinstance(default, int):
        if value != int(value):
            raise C.ConfigError(f"bad value {text!r} for {key}: expected an integer")
        return int(value)
    return value


def _parse(args):
    allowed = {"agents": "", "scenarios": "development", "num_scenarios": "1000", "out_dir": "eval",
               "seed": str(EVAL_SEED), "render": "false", "resamples": str(S.NUM_RESAMPLES),
               "env.realism": "ideal", "baseline_perception": "auto"}
    env_fields = C.env_params_fields()
    values, env_overrides = dict(allowed), {}
    for a in args:
        if "=" not in a:
            raise C.ConfigError(f"bad argument {a!r}: arguments are key=value, e.g. agents=safe,agile")
        k, v = a.split("=", 1)
        if k.startswith("env.params."):
            name = k[len("env.params."):]
            if name not in env_fields:
                raise C.ConfigError(f"unknown environment parameter {name!r}" + C.suggest(name, env_fields))
            env_overrides[name] = _parse_value(k, v, env_fields[name])
            continue
        if k not in allowed:
            raise C.ConfigError(f"unknown key {k!r}: allowed keys are {', '.join(allowed)}, env.params.<name>"
                                + C.suggest(k, allowed))
        values[k] = v
    if not values["agents"]:
        raise C.ConfigError("agents is required, e.g. agents=safe,agile,ddpg:runs/a")
    values["scenario_sets"] = _scenario_names(values["scenarios"])
    for k, low in (("num_scenarios", 1), ("seed", 0), ("resamples", 100)):
        try:
            values[k] = int(values[k])
        except ValueError:
            raise C.ConfigError(f"bad value {values[k]!r} for {k}: expected an integer") from None
        if values[k] < low:
            raise C.ConfigError(f"bad value {values[k]} for {k}: must be >= {low}")
    if values["render"] not in ("true", "false"):
        raise C.ConfigError(f"bad value {values['render']!r} for render: true or false")
    if values["env.realism"] not in REALISM:
        raise C.ConfigError(f"bad value {values['env.realism']!r} for env.realism: choose one of "
                            f"{', '.join(REALISM)}" + C.suggest(values["env.realism"], REALISM))
    perceptions = ("auto",) + BL.PERCEPTION
    if values["baseline_perception"] not in perceptions:
        raise C.ConfigError(f"bad value {values['baseline_perception']!r} for baseline_perception: choose one of "
                            f"{', '.join(perceptions)}" + C.suggest(values["baseline_perception"], perceptions))
    values["env_overrides"] = env_overrides
    agents = []
    for spec in values["agents"].split(","):
        spec = spec.strip()
        if spec in BASELINES or spec in RANDOM:
            agents.append((spec, None, None))
            continue
        parts = spec.split(":")
        if len(parts) not in (2, 3) or not parts[0] or not parts[1]:
            raise C.ConfigError(f"bad agent {spec!r}: use a baseline name ({', '.join(BASELINES + tuple(RANDOM))}) "
                                "or label:run_dir" + C.suggest(spec, BASELINES + tuple(RANDOM)))
        which = parts[2] if len(parts) == 3 else "best"
        if which not in ("best", "last"):
            raise C.ConfigError(f"bad agent {spec!r}: the checkpoint is best or last, not {which!r}")
        agents.append((parts[0], _run_dirs(parts[1]), which))
    labels = [a[0] for a in agents]
    if len(set(labels)) != len(labels):
        twice = sorted({x for x in labels if labels.count(x) > 1})
        raise C.ConfigError(f"agents has a label twice: {', '.join(twice)}")
    return values, agents


def _scenario_names(text: str) -> list[str]:
    names = []
    for name in text.split(","):
        name = name.strip()
        expanded = ("test",) + CASES if name == "all" else (name,)
        for one in expanded:
            if one in CASES or one in RANDOM_SETS:
                pass
            elif one.startswith("seed:"):
                try:
                    scenario_seed(one)
                except ValueError as e:
                    raise C.ConfigError(str(e)) from None
            else:
                raise C.ConfigError(f"bad value {one!r} for scenarios: choose one of {', '.join(SCENARIO_SETS)}"
                                    + C.suggest(one, SCENARIO_SETS) + " (several: comma-separated)")
            if one not in names:
                names.append(one)
    return names


def _run_dirs(text: str) -> tuple[str, ...]:
    """A label's run directories: ``a+b`` joins several, a ``*`` pattern is a glob (sorted)."""
    dirs = []
    for part in text.split("+"):
        if any(c in part for c in "*?["):
            found = sorted(d for d in glob.glob(part) if Path(d).is_dir())      # not the runs' log files
            if not found:
                raise C.ConfigError(f"no run directory matches {part!r}")
            dirs.extend(found)
        else:
            dirs.append(part)
    return tuple(dirs)


def _learned(label, run_dirs, which, overrides, metric_params=None, realism=None) -> Agent:
    """Every seed of every run of one label, scored through one compiled function."""
    states, first = [], None
    for run_dir in run_dirs:
        st, cfg, built = R.load_run(run_dir, which)
        if C.sweep_grid(cfg):
            raise C.ConfigError(f"{run_dir} is a sweep of {len(C.sweep_grid(cfg))} configurations, which one agent "
                                "cannot pool; its summary.json ranks them (R.load_agent loads one member)")
        env, params, spec, acfg = built
        if first is None:
            first = (cfg, built)
        else:
            c0 = first[0]
            same = (cfg.algo_name == c0.algo_name and acfg == first[1][3]
                    and OmegaConf.to_container(cfg.env) == OmegaConf.to_container(c0.env))
            if not same:
                raise C.ConfigError(f"agent {label!r} pools runs of different configurations: {run_dirs[0]} and "
                                    f"{run_dir} differ beyond their seeds")
        states += [jax.tree.map(lambda x, i=i: x[i], st) for i in range(int(cfg.num_seeds))]
    cfg, (env, params, spec, acfg) = first
    if realism is not None and realism != cfg.env.get("realism", "ideal"):
        # The trained policy, driven in the other world: that realism's env and its traced parameters.
        cfg = OmegaConf.merge(cfg, {"env": {"realism": realism}})
        env = C.make_env(cfg)
        params = params.replace(**realism_params(realism))
    params = C.checked_params(params.replace(**overrides))

    def make_act(agent):
        act = spec.make_policy(agent, acfg, env, deterministic=True)
        return lambda s, obs, key: act(obs, key)

    scores = make_evaluator(env, params, make_act, metric_params=metric_params)
    return Agent(label, "learned", env, params,
                 lambda state, obs, key, p=None: [scores(a, state, obs, key, p) for a in states],
                 runs=tuple(str(d) for d in run_dirs), command=C.command_line(cfg),
                 policy=lambda s, obs, key, act=spec.make_policy(states[0], acfg, env): act(obs, key))


def realism_params(realism: str) -> dict:
    """The traced EnvParams values a realism setting fixes (the ideal ones for ``"ideal"``)."""
    realistic = REALISTIC["params"]
    if realism == "realistic":
        return dict(realistic)
    ideal = EnvParams()
    return {k: getattr(ideal, k) for k in realistic}


def load_agents(agents, env_overrides=None, metric_params: M.MetricParams | None = None, realism: str | None = None,
                baseline_perception: str = "auto") -> list[Agent]:
    """The :class:`Agent` of each ``(label, run_dirs | None, which)``; baselines drive the paper preset.

    ``realism``: drive every agent in that setting (``None``: the baselines in
    the ideal one, trained agents in their run's).  ``baseline_perception``:
    ``exact``, ``sensor``, or ``auto`` (sensor when realistic).
    ``env_overrides``: EnvParams fields set for every agent.  ``metric_params``:
    the metrics' constants (default: :class:`~jaxfrenet.metrics.MetricParams`
    at the env's target speed); stacked ones (``K`` readings) give every score
    array a leading ``[K]`` axis.
    """
    overrides = dict(env_overrides or {})
    out = []
    for label, run_dirs, which in agents:
        if run_dirs is None:
            env = HighwayEnv("paper", action_mode=RANDOM.get(label, "continuous"), realism=realism or "ideal")
            params = C.checked_params(env.default_params.replace(**overrides))
            perception = baseline_perception
            if perception == "auto":
                perception = "sensor" if env.realism == "realistic" else "exact"
            if label in RANDOM:
                space = env.action_space
                policy = lambda s, o, k, space=space: space.sample(k, (o.shape[0],))
            else:
                act = BL.make_policy(env, params, label, perception)
                policy = lambda s, o, k, act=act: act(s, k)
            score = lambda state, obs, key, p=None, env=env, params=params, policy=policy: [
                evaluate_policy(env, params if p is None else p, policy, state=state, key=key,
                                metric_params=metric_params)]
            out.append(Agent(label, "random" if label in RANDOM else "baseline", env, params, score, policy=policy,
                             perception="" if label in RANDOM else perception))
        else:
            out.append(_learned(label, run_dirs, which, overrides, metric_params, realism))
    presets = {a.env.preset for a in out}
    if len(presets) > 1:
        raise C.ConfigError(f"agents drive different presets ({', '.join(sorted(presets))}): "
                            "compare agents of one preset")
    return out


def parse_agents(spec: str) -> list:
    """The command's ``agents=`` value as ``[(label, run_dirs | None, which)]`` for :func:`load_agents`."""
    return _parse([f"agents={spec}"])[1]


def _file_tag(name: str) -> str:
    return name.replace(":", "-")

def run(values, agents, out=None) -> dict:
    """The command: tables of every scenario set in ``values``; returns ``{set: table data}``."""
    out = out or print
    loaded = load_agents(agents, values.get("env_overrides"), realism=values.get("env.realism", "ideal"),
                         baseline_perception=values.get("baseline_perception", "auto"))
    out_dir = Path(values["out_dir"])
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise C.ConfigError(f"cannot write out_dir {out_dir}: {e.strerror}") from None
    kinds = {a.label: a.kind for a in loaded}
    extra = {"episode_seed": values["seed"], "env_params": values.get("env_overrides", {}),
             "realism": values.get("env.realism", "ideal"),
             "baseline_perception": {a.label: a.perception for a in loaded if a.perception},
             "runs": {a.label: list(a.runs) for a in loaded if a.runs},
             "commands": {a.label: a.command for a in loaded if a.command}}
    tables = {}
    for name in values["scenario_sets"]:
        mats = score_matrices(loaded, name, values["num_scenarios"], values["seed"])
        set_extra = dict(extra, scenario_seed=scenario_seed(name)) if name not in CASES else extra
        t = table(name, mats, kinds, values["resamples"], set_extra)
        tables[name] = t
        tag = _file_tag(name)
        text = markdown_table(t)
        out(text + "\n")
        (out_dir / f"table-{tag}.md").write_text(text + "\n")
        write_csv(t, out_dir / f"table-{tag}.csv")
        R.atomic_write(out_dir / f"table-{tag}.json", json.dumps(t, indent=1))
        np.savez_compressed(out_dir / f"scores-{tag}.npz",
                            **{f"{label}/{k}": m[k].astype(np.float32) for label, m in mats.items() for k in m})
        bar_chart(t, out_dir / f"bars-{tag}.png")
    if values["render"] == "true":
        import matplotlib.pyplot as plt  # pyplot picks a backend when imported: only for a figure
        fig = compare_agents(CASES, {a.label: (a.policy, a.env, a.params) for a in loaded},
                                    path=out_dir / "case_studies.png")
        plt.close(fig)
    out(f"wrote {out_dir}/ (per scenario set: table-*.md, .csv, .json with intervals; scores-*.npz; bars-*.png)")
    return tables


def compare(agents: str, scenarios: str = "development", num_scenarios: int = 1000, out_dir="eval",
            seed: int = EVAL_SEED, render: bool = False, out=print, env_params: dict | None = None,
            resamples: int = S.NUM_RESAMPLES) -> dict:
    """The command's work from Python: ``compare("safe,agile,ddpg:runs/a", "all")``.

    Arguments as the command's keys (see ``python -m jaxfrenet.evaluate --help``);
    ``env_params`` as its ``env.params.<name>`` keys; ``out`` receives each
    table as Markdown.  Returns ``{scenario set: table}`` as written to
    ``table-<set>.json`` (:func:`table`; :func:`means` reads the means out).
    """
    args = [f"agents={agents}", f"scenarios={scenarios}", f"num_scenarios={num_scenarios}", f"out_dir={out_dir}",
            f"seed={seed}", f"render={str(bool(render)).lower()}", f"resamples={resamples}"]
    args += [f"env.params.{k}={v}" for k, v in (env_params or {}).items()]
    values, parsed = _parse(args)
    return run(values, parsed, out)


def main(argv=None) -> int:
    """``python -m jaxfrenet.evaluate``: the exit status (0; 2 for bad input or no arguments)."""
    return commands.run(argv, USAGE, _main)


def _main(args: list[str]) -> int:
    values, agents = _parse(args)
    run(values, agents)
    return 0


if __name__ == "__main__":
    sys.exit(main())
