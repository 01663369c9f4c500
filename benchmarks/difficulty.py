"""Difficulty sweep: Table II's Average against traffic density, to show where agents separate.

    python -m benchmarks.difficulty --budget quick            # safe, agile and a DDPG trained here for 100k steps
    python -m benchmarks.difficulty --agents "safe,agile,ddpg:runs/ddpg-s*"        # full: 6 densities x 1000
    python -m benchmarks.difficulty --budget quick --scenarios 16 --densities 0.2 1.0 \\
        --agents safe,agile --out /tmp/difficulty-smoke                              # a smoke test
    python -m benchmarks.difficulty --realism realistic --out difficulty-realistic   # realism on

What is measured.  At each density ``d`` the environment parameters
``density_min = density_max = d`` fix the traffic density: each of the paper
preset's traffic slots (5 per lane) holds a vehicle with probability ``d``, so
``d = 0.1`` is a nearly empty road and ``d = 1.0`` a full one (the training
range is U(0.5, 1.0)).  Every agent drives the first ``--scenarios``
scenarios of the *development* set (where choices are made; the sealed test
set is never used here) at every density, each scenario's first episode, and
scores Table II's per-episode Speed / Safety / Comfort and their Average
(percent), plus the success rate (percent of episodes that reach the
episode distance).  The scenario draws are counter-based, so a scenario keeps
its ego start, lane speeds and vehicle types across densities and only the
number of vehicles per lane changes (it never falls as ``d`` rises): the
densities compare like with like.

``--realism realistic`` drives every agent in the realistic setting (a
tracked ego, MOBIL traffic with cut-ins, heterogeneous drivers; the baselines
plan on the sensor's view), trained agents as they were trained.

Intervals are :mod:`jaxfrenet.stats`' 95 % bootstrap intervals: over scenarios
for a baseline, over scenarios and training seeds for a learned agent (every
seed of its runs is scored; one seed gives a scenarios-only interval).  At
each density the agent with the highest mean Average leads; its lead over
the runner-up is a paired interval on the same scenarios, and it counts as
significant when that interval excludes zero.

``--budget quick`` (3 densities x 200 scenarios, under 15 minutes on 2 cores)
trains a small DDPG (100k environment steps, label ``ddpg-100k``) into a
temporary directory when ``--agents`` names no trained run.  ``--budget
full`` (6 densities x 1000 scenarios) scores only the agents given.

Writes ``benchmarks/results/<out>.json`` and ``<out>.png`` (``--out`` with a
``/`` is a path: ``/tmp/x`` writes ``/tmp/x.json`` and ``/tmp/x.png``).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, machine, write
from jaxfrenet import config as C
from jaxfrenet import evaluate as E
from jaxfrenet import runs as R
from jaxfrenet import stats as S
from jaxfrenet import train

BUDGETS = {
    "quick": {"densities": (0.2, 0.6, 1.0), "scenarios": 200},
    "full": {"densities": (0.1, 0.3, 0.5, 0.7, 0.9, 1.0), "scenarios": 1000},
}
SCENARIO_SET = "development"
# (score-matrix key, title): Average first, the one the plot and the leads are about.
METRICS = (("average", "Average"), ("speed", "Speed"), ("safety", "Safety"), ("comfort", "Comfort"),
           ("success", "Success %"), ("collision", "Collision %"))
# The quick budget's learned agent: DDPG for 100k environment steps (25k of them uniform random
# actions before learning starts), best of 2 validation points on 200 validation scenarios.
QUICK_LABEL = "ddpg-100k"
QUICK_TRAIN = ["algo=ddpg", "total_timesteps=100000", "validations=2", "validation_scenarios=200",
               "eval_scenarios=0", "progress=false", "tensorboard=false"]


def _densities(texts) -> list[float]:
    out = []
    for t in texts:
        try:
            d = float(t)
        except ValueError:
            raise C.ConfigError(f"bad density {t!r}: expected a number in [0, 1]") from None
        if not math.isfinite(d) or not 0.0 <= d <= 1.0:
            raise C.ConfigError(f"bad density {t!r}: a density is a probability, in [0, 1]")
        out.append(d)
    return sorted(set(out))


def _scenarios(text) -> int:
    try:
        n = int(text)
    except ValueError:
        raise C.ConfigError(f"bad value {text!r} for --scenarios: expected an integer") from None
    if n < 2:
        # A bootstrap interval needs at least two scenarios to resample.
        raise C.ConfigError(f"bad value {n} for --scenarios: must be >= 2")
    return n


def _out_paths(out: str) -> tuple[Path | None, Path]:
    """``(json path or None for write(), png path)``: a bare name goes to benchmarks/results."""
    if "/" not in out:
        return None, RESULTS / f"{out}.png"
    base = Path(out)
    if base.suffix in (".json", ".png"):
        base = base.with_suffix("")
    # Appended, not with_suffix: a name such as "sweep-0.5" has no suffix to replace.
    return base.with_name(base.name + ".json"), base.with_name(base.name + ".png")


def _write_json(json_path: Path | None, name: str, payload: dict) -> Path:
    if json_path is None:
        return write(name, payload)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"machine": machine(), "unix_time": time.time(), **payload}
    tmp = json_path.with_name(json_path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=1))
    tmp.replace(json_path)
    return json_path


def _train_quick(tmpdir: Path, log) -> tuple[tuple, dict]:
    """Trains the quick budget's DDPG; returns its agent spec and what the results record of it."""
    run_dir = tmpdir / QUICK_LABEL
    log(f"training {QUICK_LABEL}: python -m jaxfrenet.train {' '.join(QUICK_TRAIN)} run_dir={run_dir}")
    t0 = time.perf_counter()
    summary = train.run(QUICK_TRAIN + [f"run_dir={run_dir}"], out=sys.stdout)
    if summary.get("interrupted"):
        raise KeyboardInterrupt
    wall = time.perf_counter() - t0
    log(f"trained {QUICK_LABEL}: {summary['env_steps']:,} env steps in {wall:.0f} s")
    info = {"label": QUICK_LABEL, "overrides": QUICK_TRAIN, "env_steps": summary["env_steps"], "wall_s": wall,
            "compile_s": summary.get("compile_s"), "best": summary.get("best")}
    return (QUICK_LABEL, (str(run_dir),), "best"), info


def _cell(r: dict) -> str:
    return f"{r['mean']:.1f} [{r['ci95'][0]:.1f}, {r['ci95'][1]:.1f}]"


def _lead_text(lead: dict) -> str:
    if lead["runner_up"] is None:
        return lead["leader"]
    lo, hi = lead["ci95"]
    verdict = "significant" if lead["significant"] else "not significant"
    return f"{lead['leader']} by {lead['difference']:+.1f} [{lo:+.1f}, {hi:+.1f}] over {lead['runner_up']}, {verdict}"


def markdown(densities, labels, results, leads, n) -> str:
    head = ["density", *labels, "leader on Average (paired lead over the runner-up)"]
    lines = [f"Average (Table II, %), {n} {SCENARIO_SET} scenarios per density; mean [95 % interval]", "",
             "| " + " | ".join(head) + " |", "|" + "|".join(["---:"] * (len(head) - 1) + ["---"]) + "|"]
    for i, d in enumerate(densities):
        cells = [_cell(results[a][i]["average"]) for a in labels]
        lines.append(f"| {d:.2f} | " + " | ".join(cells) + f" | {_lead_text(leads[i])} |")
    return "\n".join(lines)


def plot(densities, labels, kinds, results, leads, n, path: Path):
    """Average against density, one line per agent with its shaded 95 % band; significant leads ringed."""
    from matplotlib.figure import Figure  # no pyplot: leaves a notebook's backend alone
    from matplotlib.lines import Line2D
    fig = Figure(figsize=(7.5, 3.6))
    ax = fig.subplots()
    x = np.asarray(densities)
    colours = {}
    for j, label in enumerate(labels):
        rows = [results[label][i]["average"] for i in range(len(densities))]
        mean = np.array([r["mean"] for r in rows])
        lo = np.array([r["ci95"][0] for r in rows])
        hi = np.array([r["ci95"][1] for r in rows])
        colour = f"C{j % 10}"
        colours[label] = colour
        style = "--" if kinds[label] != "learned" else "-"       # baselines dashed, learned agents solid
        ax.fill_between(x, lo, hi, color=colour, alpha=0.2, linewidth=0)
        ax.plot(x, mean, style, color=colour, marker="o", markersize=4, linewidth=1.5, label=label)
    ringed = False
    for i, lead in enumerate(leads):
        if lead["significant"]:
            ringed = True
            ax.plot(densities[i], results[lead["leader"]][i]["average"]["mean"], linestyle="none", marker="o",
                    markersize=11, markerfacecolor="none", markeredgecolor=colours[lead["leader"]],
                    markeredgewidth=1.5)
    handles, names = ax.get_legend_handles_labels()
    if ringed:
        handles.append(Line2D([], [], linestyle="none", marker="o", markersize=9, markerfacecolor="none",
                              markeredgecolor="0.3", markeredgewidth=1.5))
        names.append("lead significant\n(paired 95 %)")
    ax.legend(handles, names, fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    ax.set_xticks(x)
    ax.set_xticklabels([f"{d:.1f}" if round(d, 1) == d else f"{d:g}" for d in densities], fontsize=9)
    ax.tick_params(axis="y", labelsize=9)
    ax.set_xlabel("traffic density (probability a traffic slot holds a vehicle)", fontsize=9)
    ax.set_ylabel("Average score (%)", fontsize=9)
    ax.set_title(f"Table II Average vs traffic density: {n} {SCENARIO_SET} scenarios, 95 % intervals", fontsize=10)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    return path


def sweep(specs, densities, n, log, t_start, realism: str = "ideal") -> tuple[dict, dict, dict, list]:
    """Scores every agent at every density; returns (results, kinds, runs, leads)."""
    results, kinds, runs, leads = {}, {}, {}, []
    agents = E.load_agents(specs, realism=realism)
    for agent in agents:
        if agent.env.preset != "paper":
            raise C.ConfigError(f"agent {agent.label!r} drives the {agent.env.preset} preset, whose scenarios "
                                "place a fixed number of vehicles: density sweeps the paper preset only")
    for d in densities:
        # Density is a traced EnvParams field: every density reuses each agent's compiled rollout.
        mats = {}
        for agent in agents:
            t0 = time.perf_counter()
            m = E.score_matrices([agent], SCENARIO_SET, n,
                                 env_overrides={"density_min": d, "density_max": d})[agent.label]
            mats[agent.label] = m
            row = {"density": d}
            for i, (k, _) in enumerate(METRICS):
                iv = S.interval(m[k], seed=i)
                row[k] = {"mean": iv.mean, "ci95": [iv.low, iv.high]}
            row["n_seeds"], row["n_scenarios"] = int(m["average"].shape[0]), int(m["average"].shape[1])
            results.setdefault(agent.label, []).append(row)
            kinds[agent.label], runs[agent.label] = agent.kind, list(agent.runs)
            log(f"[{time.perf_counter() - t_start:6.0f} s] density {d:.2f}  {agent.label:<12s} "
                f"Average {_cell(row['average'])}  ({time.perf_counter() - t0:.0f} s, {row['n_seeds']} seed(s))")
        order = sorted(mats, key=lambda a: results[a][-1]["average"]["mean"], reverse=True)
        lead = {"density": d, "leader": order[0], "runner_up": None, "difference": None, "ci95": None,
                "significant": None}
        if len(order) > 1:
            diff = S.paired_difference(mats[order[0]]["average"], mats[order[1]]["average"], seed=100)
            lead.update(runner_up=order[1], difference=diff.mean, ci95=[diff.low, diff.high],
                        significant=bool(diff.low > 0.0))
        leads.append(lead)
    return results, kinds, runs, leads


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.difficulty", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", choices=list(BUDGETS), default="full")
    ap.add_argument("--agents", default="safe,agile",
                    help="agents as the evaluate command takes them: safe,agile,label:run_dir (globs, a+b pools)")
    ap.add_argument("--densities", nargs="+", default=None, help="traffic densities in [0, 1] (default: the budget's)")
    ap.add_argument("--scenarios", default=None, help="development scenarios per density (default: the budget's)")
    ap.add_argument("--realism", choices=["ideal", "realistic"], default="ideal",
                    help="the realism setting every agent drives in (see docs/environment.md)")
    ap.add_argument("--out", default="difficulty",
                    help="results name in benchmarks/results, or a path (with a /) for <path>.json and .png")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    log = lambda msg: print(msg, flush=True)
    try:
        budget = BUDGETS[args.budget]
        densities = _densities(args.densities if args.densities is not None else budget["densities"])
        n = _scenarios(args.scenarios if args.scenarios is not None else budget["scenarios"])
        specs = E.parse_agents(args.agents)
        json_path, png_path = _out_paths(args.out)
        log(f"difficulty ({args.budget}, {args.realism}): densities {', '.join(f'{d:g}' for d in densities)}; "
            f"{n} {SCENARIO_SET} scenarios each; agents {', '.join(s[0] for s in specs)}")
        training = None
        with tempfile.TemporaryDirectory(prefix="difficulty-") as tmp:
            if args.budget == "quick" and all(s[1] is None for s in specs):
                if QUICK_LABEL in {s[0] for s in specs}:
                    raise C.ConfigError(f"the label {QUICK_LABEL!r} is the quick budget's trained agent's")
                spec, training = _train_quick(Path(tmp), log)
                specs = list(specs) + [spec]
            results, kinds, runs, leads = sweep(specs, densities, n, log, t_start, args.realism)
        labels = list(results)
        text = markdown(densities, labels, results, leads, n)
        print("\n" + text + "\n")
        plot(densities, labels, kinds, results, leads, n, png_path)
        wall = time.perf_counter() - t_start
        payload = {"budget": args.budget, "realism": args.realism, "scenario_set": SCENARIO_SET,
                   "episode_seed": E.EVAL_SEED, "n_scenarios": n, "densities": densities, "confidence": S.CONFIDENCE,
                   "resamples": S.NUM_RESAMPLES, "agents_spec": args.agents,
                   "agents": {a: {"kind": kinds[a], "runs": runs[a], "by_density": results[a]} for a in labels},
                   "leads": leads, "training": training, "wall_s": wall, "png": str(png_path)}
        path = _write_json(json_path, args.out, payload)
        path.with_suffix(".md").write_text(text + "\n")
    except (C.ConfigError, R.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    log(f"wrote {path}, {path.with_suffix('.md').name} and {png_path}")
    log(f"elapsed {wall:.0f} s ({wall / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
