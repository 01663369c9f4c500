"""Rewrites the README's performance section from ``benchmarks/results/*.json``.

    python -m benchmarks.readme_table            # updates README.md in place
    python -m benchmarks.readme_table --print    # prints the section instead

The sections sit between ``<!-- benchmarks:start/end -->``,
``<!-- learning-curve:start/end -->`` (the main job's run, ``results/main_job/``),
``<!-- evaluation:start/end -->`` (Table II on the sealed test set from
``results/evaluation/table-test.json``, and the claims table),
``<!-- sensitivity:start/end -->`` and ``<!-- difficulty:start/end -->``; every
number in them comes from a results file.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from jaxfrenet.evaluate import markdown_table

RESULTS = Path(__file__).resolve().parent / "results"
README = Path(__file__).resolve().parents[1] / "README.md"
START, END = "<!-- benchmarks:start -->", "<!-- benchmarks:end -->"


def _load(name):
    p = RESULTS / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def _cpu(name: str) -> str:
    """A CPU's model name, short: "Intel(R) Xeon(R) Processor" -> "Intel Xeon"."""
    words = name.replace("(R)", "").replace("(TM)", "").replace("Processor", "").split()
    return " ".join(words[:2])


def _fmt(x, spec=",.0f"):
    return format(x, spec) if isinstance(x, (int, float)) else str(x)


def section() -> str:
    out = []
    env = _load("env_throughput")
    hw = _load("highway_env")
    if env:
        m = env["machine"]
        out.append(f"Measured on {m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['backend']}); "
                   "random actions, compile time excluded, median of repeated runs.\n")
        out.append("| preset | envs | env steps/s | simulated s per wall s |")
        out.append("|---|---:|---:|---:|")
        for r in env["rows"]:
            out.append(f"| {r['preset']} | {r['num_envs']} | {_fmt(r['steps_per_s'])} | "
                       f"{_fmt(r['sim_s_per_wall_s'])} |")
        out.append("")
    if env and hw:
        best = max((r for r in env["rows"] if r["preset"] == "paper"), key=lambda r: r["steps_per_s"])
        out.append("| system (1 simulated s per step) | env steps/s | jaxfrenet paper preset is |")
        out.append("|---|---:|---:|")
        out.append(f"| jaxfrenet, paper preset, {best['num_envs']} envs | {_fmt(best['steps_per_s'])} | |")
        for r in hw["rows"]:
            out.append(f"| highway-env `{r['env']}`, 1 process | {_fmt(r['steps_per_s'], ',.1f')} | "
                       f"{_fmt(best['steps_per_s'] / r['steps_per_s'])}x faster |")
        out.append("")
    plan = _load("planner_throughput")
    if plan:
        out.append("| lattice planner | envs | candidates/s | NumPy per-candidate loop | ratio |")
        out.append("|---|---:|---:|---:|---:|")
        for r in plan["rows"]:
            out.append(f"| 45 candidates, 20 vehicles, 20 samples | {r['num_envs']} | "
                       f"{_fmt(r['jax_candidates_per_s'])} | {_fmt(r['numpy_candidates_per_s'])} | "
                       f"{_fmt(r['speedup'])}x |")
        out.append("")
    dev = _load("devices")
    if dev:
        out.append("| both cores | envs | env steps/s |")
        out.append("|---|---:|---:|")
        for r in dev["rows"]:
            label = "XLA threading, 1 device (default)" if r["devices"] == 1 else "2 forced host devices, sharded"
            out.append(f"| {r['preset']}: {label} | {r['num_envs']} | {_fmt(r['steps_per_s'])} |")
        out.append("")
    cm = _load("compile_memory")
    if cm:
        out.append("| first call | envs | compile s | peak RSS MiB |")
        out.append("|---|---:|---:|---:|")
        for r in cm["rows"]:
            label = "env.step_batch (paper)" if r["what"] == "env" else "PPO training chunk (paper)"
            out.append(f"| {label} | {r['num_envs']} | {r['compile_s']:.1f} | {r['peak_rss_mib']:,.0f} |")
        out.append("")
    learn = _load("learning")
    if learn:
        out.append("| learner (preset) | env steps | wall-clock | env steps/s incl. learning | "
                   "development-set success | time to 80 % success | the paper's run | measured on |")
        out.append("|---|---:|---:|---:|---:|---:|---:|---|")
        for r in learn["rows"]:
            t80 = f"{r['time_to_80_s']:.0f} s" if r.get("time_to_80_s") is not None else "not reached"
            cpu = r.get("cpu") or learn.get("machine", {}).get("cpu", "")
            out.append(f"| {r['algo']} ({r['preset']}) | {_fmt(r['env_steps'])} | {r['wall_s']:.0f} s | "
                       f"{_fmt(r['steps_per_s'])} | {r['success_rate']:.0%} | {t80} | "
                       f"{r.get('paper_hours', '')} | {_cpu(cpu)} |")
        out.append("")
        ref = [r for r in learn["rows"] if r["preset"] == "reference"]
        if ref:
            out.append("| reference preset | development-set return | last chunk's training return | best chunk's | "
                       "training MA100: final | best | best of the last 13,653 episodes | paper: final MA100 | "
                       "paper: best MA100 | paper: hours |")
            out.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
            ma = lambda r, k: f"{r[k]:.1f}" if r.get(k) is not None else ""
            for r in ref:
                p = r.get("paper")          # the paper's logs have no DQN
                paper = (f"{p['final_ma100']:.1f} | {p['best_ma100']:.1f} | {p['hours']:.0f}" if p else " | | ")
                out.append(f"| {r['algo']} | {r['test_return']:.1f} | {r['final_train_return']:.1f} | "
                           f"{r['best_train_return']:.1f} | {ma(r, 'training_ma100_final')} | "
                           f"{ma(r, 'training_ma100_best')} | {ma(r, 'training_ma100_best_last')} | {paper} |")
            out.append("")
    return "\n".join(out).rstrip() + "\n"


def learning_curve() -> str:
    """The main job's run: its learning curve and final evaluation (``results/main_job/``)."""
    d = RESULTS / "main_job"
    if not (d / "summary.json").exists():
        return ""
    s = json.loads((d / "summary.json").read_text())
    ev = s.get("evaluation", {})
    cmd = s.get("command", f"python -m jaxfrenet.train algo={s['algo']}")
    m = s.get("machine")
    where = f"on {_cpu(m['cpu'])} ({m['cores']} cores, jax {m['jax']})" if m else "on this machine"
    lines = [f"`{cmd}` {where}: {s['env_steps']:,} environment steps in "
             f"{s['wall_s'] + s['compile_s']:.0f} s ({s['compile_s']:.0f} s of it compiling), "
             f"{s['steps_per_s']:,.0f} environment steps per second with learning"
             + (f"; the whole command, with start-up, {s['validation_s']:.0f} s of validation, checkpoints and "
                f"the final evaluation, took {s['wall_clock_s'] / 60:.1f} min and peaked at "
                f"{s['peak_rss_mib'] / 1024:.1f} GiB of memory."
                if "wall_clock_s" in s and "validation_s" in s else ".")
             + (f" ({s['note']}.)" if s.get("note") else "")]
    best = s.get("best")
    if ev:
        which = (f"its best checkpoint (chunk {best['chunk']} of {best['of_chunks']}, validation Average "
                 f"{best['score'][0]:.1f})" if best and best["by"] == "validation average"
                 else "its deterministic policy")
        where_ = {"development": "development", "test": "test"}.get(ev.get("scenario_set"), "test")
        lines.append(f"On the {ev['scenarios']} {where_} scenarios {which} reaches the "
                     f"end of the 500 m in {ev['success_rate']:.1%} of them (collisions {ev['collision_rate']:.1%}; "
                     f"Speed {ev['speed']:.0f} / Safety {ev['safety']:.0f} / Comfort {ev['comfort']:.0f}, "
                     f"Average {ev['average']:.1f}).")
    last = s.get("evaluation_last")
    if last:
        lines.append(f"The last chunk's policy: {last['success_rate']:.1%} (collisions {last['collision_rate']:.1%}; "
                     f"Speed {last['speed']:.0f} / Safety {last['safety']:.0f} / Comfort {last['comfort']:.0f}, "
                     f"Average {last['average']:.1f}).")
    if (d / "time_to_80.json").exists():
        t = json.loads((d / "time_to_80.json").read_text())
        lines.append(f"Training success (exploring) first passed 80 % after {t['env_steps']:,} environment steps, "
                     f"{t['seconds']:.0f} s into the run (compile included).")
    if (d / "learning_curve.png").exists():
        lines.append("\n![learning curve of the main job](benchmarks/results/main_job/learning_curve.png)")
    return "\n".join(lines) + "\n"


def evaluation() -> str:
    """Table II on the sealed test set (``results/evaluation/table-test.json``) and the claims table."""
    d = RESULTS / "evaluation"
    if not (d / "table-test.json").exists():
        return ""
    t = json.loads((d / "table-test.json").read_text())
    out = [f"`python -m jaxfrenet.evaluate agents={','.join(_agent_specs(t))} scenarios=test`, "
           f"{t['n_scenarios']} scenarios of the sealed test set (key {t['scenario_seed']}); each learned column "
           "pools every seed's `best.jfc` (picked on the validation set). The columns:\n"]
    for label, a in t["agents"].items():
        what = {"baseline": "an IDM + MOBIL + lattice-planner baseline (`jaxfrenet/agents/baselines.py`)",
                "random": "uniform random actions"}.get(a["kind"])
        if what is None:
            n = a["metrics"]["speed"]["n_seeds"]
            what = f"{n} seeds of `{t['commands'][label]} seed=<k>`"
        out.append(f"- `{label}`: {what}")
    out.append("")
    out.append(markdown_table(t) + "\n")
    if (d / "bars-test.png").exists():
        out.append("![Table II as bars with 95 % intervals](benchmarks/results/evaluation/bars-test.png)\n")
    if (d / "claims.md").exists():
        out.append("The paper's orderings, one by one (`python -m benchmarks.claims`):\n")
        out.append((d / "claims.md").read_text().strip() + "\n")
    return "\n".join(out)


def _agent_specs(t: dict) -> list[str]:
    return [label if a["kind"] != "learned" else f"{label}:<runs>" for label, a in t["agents"].items()]


def sensitivity() -> str:
    """``python -m benchmarks.metric_sensitivity``'s table (``results/metric_sensitivity.md``)."""
    p = RESULTS / "metric_sensitivity.md"
    if not p.exists():
        return ""
    d = json.loads((RESULTS / "metric_sensitivity.json").read_text())
    rows = d["rows"]
    default = (d["defaults"]["ttc_min"], d["defaults"]["max_jerk"])
    ours = next(r for r in rows if (r["ttc_min"], r["max_jerk"]) == default)
    wide = max(rows, key=lambda r: r["average_spread"])
    name = lambda r: ("the episode's own minimum TTC" if r["ttc_min"] == "episode" else f"TTC_min {r['ttc_min']:g} s") \
        + f" and max jerk {r['max_jerk']:g} m/s^3"
    rankings = {tuple(r["ranking"]) for r in rows}
    summary = (f"The Averages of these agents spread over {ours['average_spread']:.1f} points with our constants and "
               f"over {wide['average_spread']:.1f} at most ({name(wide)}), against the paper's "
               f"{d['paper_average_spread']}; the {len(rows)} readings give {len(rankings)} different rankings.")
    return ("`python -m benchmarks.metric_sensitivity --agents <the Table II agents>`:\n\n"
            + p.read_text().strip() + "\n\n" + summary + "\n")


def difficulty() -> str:
    """``python -m benchmarks.difficulty``'s plot and table (``results/difficulty.*``)."""
    p = RESULTS / "difficulty.md"
    if not p.exists():
        return ""
    out = ["`python -m benchmarks.difficulty --agents <the Table II agents>`:\n", p.read_text().strip() + "\n"]
    if (RESULTS / "difficulty.png").exists():
        out.append("![Average against traffic density](benchmarks/results/difficulty.png)\n")
    return "\n".join(out)


def _fill(text: str, name: str, body: str) -> str:
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    if start not in text or end not in text:
        sys.exit(f"{README} has no {start} ... {end} markers")
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{start}\n{body}{end}{tail}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--print", action="store_true", dest="print_only")
    args = ap.parse_args(argv)
    body = section()
    if args.print_only:
        print(body + "\n" + learning_curve() + "\n" + evaluation() + "\n" + sensitivity() + "\n" + difficulty())
        return
    text = _fill(README.read_text(), "benchmarks", body)
    text = _fill(text, "learning-curve", learning_curve())
    text = _fill(text, "evaluation", evaluation())
    text = _fill(text, "sensitivity", sensitivity())
    text = _fill(text, "difficulty", difficulty())
    README.write_text(text)
    print(f"updated {README}")


if __name__ == "__main__":
    main()
