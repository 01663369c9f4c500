"""Evaluation on the fixed scenarios: the paper's tables.

    python -m jaxfrenet.evaluate agents=safe,agile,ddpg:runs/a,dqn:runs/b scenarios=test

The library part, :func:`evaluate_policy`, runs a policy on a batch of
scenarios (each environment's first episode) and returns the per-episode
Speed / Safety / Comfort scores of :mod:`jaxfrenet.metrics`.
"""
from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxfrenet import metrics as M
from jaxfrenet.env.scenarios import TEST_SET_SIZE, test_set_key, validation_set_key

__all__ = ["evaluate_policy", "make_evaluator", "test_set", "validation_set", "summarise", "compare",
           "load_policies", "markdown_table"]


# The key of an evaluation's steps (perception noise; stochastic policies) unless one is given:
# the command's seed=, evaluate_policy and training's evaluations share it, so that they agree.
EVAL_SEED = 1


def test_set(env, params, num_scenarios: int = TEST_SET_SIZE):
    """``(obs, state)`` of the fixed test scenarios (the same for every agent)."""
    return jax.jit(lambda k: env.reset_batch(k, params, num_scenarios))(test_set_key())


def validation_set(env, params, num_scenarios: int = TEST_SET_SIZE):
    """``(obs, state)`` of the fixed validation scenarios: drawn as the test set is, from another key.

    Training picks its best checkpoint on these (``validation_scenarios``), so
    the test set plays no part in any choice made while training.
    """
    return jax.jit(lambda k: env.reset_batch(k, params, num_scenarios))(validation_set_key())


def evaluate_policy(env, params, policy: Callable, state=None, num_scenarios: int = TEST_SET_SIZE,
                    max_steps: int | None = None, key=None, metric_params: M.MetricParams | None = None):
    """Per-episode scores of ``policy`` on each environment's first episode.

    Args:
      policy: ``policy(state, obs, key) -> action [B, ...]`` (RL agents read
        ``obs``, the baselines the state).
      state: a batched initial state (default: the fixed test set).
      max_steps: RL steps to run (default: the episode step limit, so every
        episode ends by then).
    Returns:
      A dict of numpy arrays [B] (see :func:`jaxfrenet.metrics.scores`).
    """
    metric_params = M.MetricParams(target_speed=float(params.v_target)) if metric_params is None else metric_params
    if state is None:
        obs, state = test_set(env, params, num_scenarios)
    else:
        obs = env.observe(state)
    num = state.step.shape[-1]
    steps = int(params.max_steps) if max_steps is None else int(max_steps)
    key = jax.random.key(EVAL_SEED) if key is None else key
    out = _episodes(state, obs, key, params, metric_params, env=env, policy=policy, steps=steps, num=num)
    return {k: np.asarray(v) for k, v in out.items()}


def make_evaluator(env, params, make_act: Callable, max_steps: int | None = None,
                   metric_params: M.MetricParams | None = None):
    """``scores(agent, state, obs, key=None)``: :func:`evaluate_policy` for policies built from data.

    ``make_act(agent) -> policy(state, obs, key)`` builds the policy inside the
    compiled function from ``agent`` (a runner state, or anything that holds
    the parameters), so the checkpoints of one run share one compilation per
    scenario batch size, where :func:`evaluate_policy` compiles every new
    policy closure anew.  ``state`` / ``obs`` are a batched initial state and
    its observation (:func:`test_set`, :func:`validation_set`); ``key``
    defaults to :func:`evaluate_policy`'s.  Returns its per-episode arrays.
    """
    metric_params = M.MetricParams(target_speed=float(params.v_target)) if metric_params is None else metric_params
    steps = int(params.max_steps) if max_steps is None else int(max_steps)

    @jax.jit
    def run(agent, state, obs, key):
        return _scores(state, obs, key, params, metric_params, env=env, policy=make_act(agent), steps=steps,
                       num=state.step.shape[-1])

    def scores(agent, state, obs, key=None):
        key = jax.random.key(EVAL_SEED) if key is None else key
        return {k: np.asarray(v) for k, v in run(agent, state, obs, key).items()}

    return scores


@functools.partial(jax.jit, static_argnames=("env", "policy", "steps", "num"))
def _episodes(state, obs, key, params, metric_params, *, env, policy, steps, num):
    """The scores of ``steps`` steps of ``policy``; compiled once per (env, policy, steps, batch).

    Scenario sets of the same size (the three case studies) share one compilation.
    """
    return _scores(state, obs, key, params, metric_params, env=env, policy=policy, steps=steps, num=num)


def _scores(state, obs, key, params, metric_params, *, env, policy, steps, num):
    """Runs ``steps`` steps of ``policy`` from ``(state, obs)``; the episodes' scores (traced)."""
    def body(carry, k):
        state, obs, acc = carry
        k_act, k_step = jax.random.split(k)
        action = policy(state, obs, k_act)
        obs, state, r, te, tr, info = env.step_batch(k_step, state, action, params)
        return (state, obs, M.update(acc, info, metric_params)), None

    (state, obs, acc), _ = jax.lax.scan(body, (state, obs, M.init(num)), jax.random.split(key, steps))
    return M.scores(acc, metric_params)


def summarise(scores: dict) -> dict:
    """Means over episodes: the table's percentages, success and collision rates, return."""
    f = lambda k: float(np.mean(scores[k].astype(np.float64)))
    return {"speed": f("speed"), "safety": f("safety"), "comfort": f("comfort"), "average": f("average"),
            "success_rate": f("success"), "collision_rate": f("collision"), "offroad_rate": f("offroad"),
            "mean_return": f("episode_return"), "mean_length": f("episode_length"),
            "finished": f("done"), "episodes": int(scores["speed"].shape[0])}


# ----------------------------------------------------------------------------- the command

# The paper's Table II (1000 random scenarios) and Table I (case studies 1-3).
PAPER_TABLE = {
    "test": {"Safe Baseline": {"speed": 55, "safety": 58, "comfort": 81, "average": 65},
             "Agile Baseline": {"speed": 81, "safety": 28, "comfort": 47, "average": 52},
             "Discrete RL": {"speed": 74, "safety": 41, "comfort": 70, "average": 62},
             "End-to-end RL": {"speed": 76, "safety": 52, "comfort": 78, "average": 69}},
}
for _i, _case in enumerate(("case1", "case2", "case3")):
    _t = {"Safe Baseline": ((76, 70, 63), (60, 65, 64), (90, 97, 94)),
          "Agile Baseline": ((80, 70, 63), (33, 61, 23), (80, 93, 78)),
          "Discrete RL": ((93, 72, 72), (48, 62, 25), (72, 98, 78)),
          "End-to-end RL": ((94, 87, 71), (54, 36, 27), (76, 82, 80))}
    PAPER_TABLE[_case] = {a: {"speed": v[0][_i], "safety": v[1][_i], "comfort": v[2][_i],
                              "average": round(sum(x[_i] for x in v) / 3)} for a, v in _t.items()}

ROWS = (("speed", "Speed"), ("safety", "Safety"), ("comfort", "Comfort"), ("average", "Average"),
        ("success_rate", "Success %"), ("collision_rate", "Collision %"), ("mean_return", "Return"))
BASELINES = ("safe", "agile")
# Uniform random actions in the paper preset: the floor "clearly beats the random policy" is
# measured against (continuous: the trajectory actions; discrete: keep / left / right).
RANDOM = {"random": "continuous", "random-discrete": "discrete"}
SCENARIO_SETS = ("test", "validation", "case1", "case2", "case3", "all")

USAGE = """usage: python -m jaxfrenet.evaluate agents=<list> [key=value ...]

  agents=safe,agile,ddpg:runs/a,dqn:runs/b   what to evaluate: the baselines (safe, agile, and random or
                                            random-discrete: uniform actions) by name, trained agents as
                                            label:run_dir (the run's best checkpoint; label:run_dir:last
                                            for its last one)
  scenarios=test                            test (the fixed random set), validation (another fixed set,
                                            the one training selects on), case1, case2, case3, all
                                            (test and the cases), or a comma-separated list (case1,case2)
  num_scenarios=1000                        how many scenarios of the test (or validation) set
  out_dir=eval                              where the Markdown, CSV and bar chart go
  seed=1                                    the key of the episodes' steps (perception noise): 1, as
                                            training's evaluations use, so that their figures agree
  render=false                              also draw the agents side by side on the case studies
"""


def _parse(args):
    from jaxfrenet.config import ConfigError, _suggest
    allowed = {"agents": "", "scenarios": "test", "num_scenarios": "1000", "out_dir": "eval",
               "seed": str(EVAL_SEED), "render": "false"}
    values = dict(allowed)
    for a in args:
        if "=" not in a:
            raise ConfigError(f"bad argument {a!r}: arguments are key=value, e.g. agents=safe,agile")
        k, v = a.split("=", 1)
        if k not in allowed:
            raise ConfigError(f"unknown key {k!r}: allowed keys are {', '.join(allowed)}" + _suggest(k, allowed))
        values[k] = v
    if not values["agents"]:
        raise ConfigError("agents is required, e.g. agents=safe,agile,ddpg:runs/a")
    for name in values["scenarios"].split(","):
        if name not in SCENARIO_SETS:
            raise ConfigError(f"bad value {name!r} for scenarios: choose one of "
                              f"{', '.join(SCENARIO_SETS)}" + _suggest(name, SCENARIO_SETS)
                              + " (several: comma-separated)")
    for k in ("num_scenarios", "seed"):
        try:
            values[k] = int(float(values[k]))
        except ValueError:
            raise ConfigError(f"bad value {values[k]!r} for {k}: expected an integer") from None
    if values["num_scenarios"] < 1:
        raise ConfigError(f"bad value {values['num_scenarios']} for num_scenarios: must be >= 1")
    if values["render"] not in ("true", "false"):
        raise ConfigError(f"bad value {values['render']!r} for render: true or false")
    agents = []
    for spec in values["agents"].split(","):
        spec = spec.strip()
        if spec in BASELINES or spec in RANDOM:
            agents.append((spec, None, None))
            continue
        parts = spec.split(":")
        if len(parts) not in (2, 3) or not parts[0] or not parts[1]:
            raise ConfigError(f"bad agent {spec!r}: use a baseline name ({', '.join(BASELINES + tuple(RANDOM))}) "
                              "or label:run_dir" + _suggest(spec, BASELINES + tuple(RANDOM)))
        which = parts[2] if len(parts) == 3 else "best"
        if which not in ("best", "last"):
            raise ConfigError(f"bad agent {spec!r}: the checkpoint is best or last, not {which!r}")
        agents.append((parts[0], parts[1], which))
    return values, agents


def load_policies(agents):
    """``[(label, policy, env, env_params)]``; baselines drive the paper preset's continuous mode."""
    from jaxfrenet.agents import baselines as BL
    from jaxfrenet.env.highway import HighwayEnv
    from jaxfrenet import runs as R
    out = []
    for label, run_dir, which in agents:
        if label in RANDOM and run_dir is None:
            env = HighwayEnv("paper", action_mode=RANDOM[label])
            space = env.action_space
            out.append((label, lambda s, o, k, space=space: space.sample(k, (o.shape[0],)), env,
                        env.default_params))
        elif run_dir is None:
            env = HighwayEnv("paper")
            params = env.default_params
            act = BL.make_policy(env, params, label)
            out.append((label, lambda s, o, k, act=act: act(s, k), env, params))
        else:
            policy, env, params, cfg = R.load_agent(run_dir, which)
            out.append((label, policy, env, params))
    return out


def _scenario_states(name, env, params, num):
    from jaxfrenet.env.scenarios import case_study_state
    if name == "test":
        return test_set(env, params, num)[1]
    if name == "validation":
        return validation_set(env, params, num)[1]
    return case_study_state(env, name, 1, params)[1]


def run(values, agents, out=None):
    import csv
    import json
    from pathlib import Path
    from jaxfrenet import runs as R

    out = out or print
    sets = []
    for name in values["scenarios"].split(","):
        for one in (("test", "case1", "case2", "case3") if name == "all" else (name,)):
            if one not in sets:
                sets.append(one)
    policies = load_policies(agents)
    out_dir = Path(values["out_dir"])
    out_dir.mkdir(parents=True, exist_ok=True)
    results = {}
    for name in sets:
        results[name] = {}
        for label, policy, env, params in policies:
            if env.preset != policies[0][2].preset:
                from jaxfrenet.config import ConfigError
                raise ConfigError(f"agent {label!r} was trained on the {env.preset} preset, "
                                  f"{policies[0][0]!r} on {policies[0][2].preset}: compare agents of one preset")
            state = _scenario_states(name, env, params, values["num_scenarios"])
            scores = evaluate_policy(env, params, policy, state=state, key=jax.random.key(values["seed"]))
            s = summarise(scores)
            s["success_rate"] *= 100.0
            s["collision_rate"] *= 100.0
            results[name][label] = s
        table = markdown_table(name, results[name])
        out(table + "\n")
        (out_dir / f"table-{name}.md").write_text(table + "\n")
        with open(out_dir / f"table-{name}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["metric"] + list(results[name]) + [f"paper: {a}" for a in PAPER_TABLE.get(name, {})])
            for key, title in ROWS:
                w.writerow([title] + [f"{results[name][a][key]:.2f}" for a in results[name]]
                           + [PAPER_TABLE[name][a].get(key, "") for a in PAPER_TABLE.get(name, {})])
        bar_chart(name, results[name], out_dir / f"bars-{name}.png")
    R.atomic_write(out_dir / "results.json", json.dumps(results, indent=1))
    if values["render"] == "true":
        from jaxfrenet import render
        import matplotlib.pyplot as plt
        fig = render.compare_agents(("case1", "case2", "case3"),
                                    {label: (policy, env, params) for label, policy, env, params in policies},
                                    path=out_dir / "case_studies.png")
        plt.close(fig)
    out(f"wrote {out_dir}/ (tables as Markdown and CSV, bar charts, results.json)")
    return results


def markdown_table(name, results: dict) -> str:
    """The paper's layout: a row per metric, a column per agent, then the paper's columns."""
    paper = PAPER_TABLE.get(name, {})
    head = ["", *results] + [f"paper {a}" for a in paper]
    count = next(iter(results.values()), {}).get("episodes")
    kind = (f"{count} random scenarios" if count else "random scenarios") if name in ("test", "validation") \
        else "case study"
    lines = [f"**{name}** ({kind})", "",
             "| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for key, title in ROWS:     # the Average to 0.1: agents within a point of each other stay apart
        cells = [f"{results[a][key]:.1f}" if key in ("average", "mean_return") else f"{results[a][key]:.0f}"
                 for a in results]
        ours_best = None
        if key in ("speed", "safety", "comfort", "average") and results:
            ours_best = max(results, key=lambda a: results[a][key])
            cells = [f"**{c}**" if a == ours_best else c for a, c in zip(results, cells)]
        cells += [str(paper[a][key]) if key in paper[a] else "" for a in paper]
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def bar_chart(name, results: dict, path):
    from matplotlib.figure import Figure          # no pyplot: leaves a notebook's backend alone
    keys = [k for k, _ in ROWS[:4]]
    fig = Figure(figsize=(7, 3.2))
    ax = fig.subplots()
    width = 0.8 / max(len(results), 1)
    for i, (label, s) in enumerate(results.items()):
        ax.bar(np.arange(4) + i * width, [s[k] for k in keys], width, label=label)
    ax.set_xticks(np.arange(4) + 0.4 - width / 2)
    ax.set_xticklabels([t for _, t in ROWS[:4]])
    ax.set_ylim(0, 100)
    ax.set_ylabel("%")
    ax.set_title(f"{name}: per-episode scores (mean)", fontsize=10)
    ax.legend(fontsize=8, ncol=min(len(results), 4))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def compare(agents: str, scenarios: str = "test", num_scenarios: int = 1000, out_dir="eval",
            seed: int = EVAL_SEED, render: bool = False, out=print) -> dict:
    """The command's work from Python: ``compare("safe,agile,ddpg:runs/a", "all")``.

    Arguments as the command's keys (see ``python -m jaxfrenet.evaluate --help``);
    ``out`` receives each table as Markdown.  Returns
    ``{scenario set: {agent: summary}}`` with success and collision in percent.
    """
    values, parsed = _parse([f"agents={agents}", f"scenarios={scenarios}", f"num_scenarios={num_scenarios}",
                             f"out_dir={out_dir}", f"seed={seed}", f"render={str(bool(render)).lower()}"])
    return run(values, parsed, out)


def main(argv=None) -> int:
    import sys
    from jaxfrenet.config import ConfigError
    from jaxfrenet.runs import CheckpointError
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or any(a in ("-h", "--help", "help") for a in args):
        print(USAGE)
        return 0 if args else 2
    try:
        values, agents = _parse(args)
        run(values, agents)
    except (ConfigError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())
