"""Rewrites the README's performance section from ``benchmarks/results/*.json``.

    python -m benchmarks.readme_table            # updates README.md in place
    python -m benchmarks.readme_table --print    # prints the section instead

The section sits between ``<!-- benchmarks:start -->`` and
``<!-- benchmarks:end -->``; every number in it comes from a results file.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
README = Path(__file__).resolve().parents[1] / "README.md"
START, END = "<!-- benchmarks:start -->", "<!-- benchmarks:end -->"


def _load(name):
    p = RESULTS / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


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
        out.append("| learner (paper preset) | env steps | wall-clock | env steps/s incl. learning | "
                   "test-set success | time to 80 % success | the paper's run |")
        out.append("|---|---:|---:|---:|---:|---:|---:|")
        for r in learn["rows"]:
            t80 = f"{r['time_to_80_s']:.0f} s" if r.get("time_to_80_s") is not None else "not reached"
            out.append(f"| {r['algo']} | {_fmt(r['env_steps'])} | {r['wall_s']:.0f} s | {_fmt(r['steps_per_s'])} | "
                       f"{r['success_rate']:.0%} | {t80} | {r.get('paper_hours', '')} |")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--print", action="store_true", dest="print_only")
    args = ap.parse_args(argv)
    body = section()
    if args.print_only:
        print(body)
        return
    text = README.read_text()
    if START not in text or END not in text:
        sys.exit(f"{README} has no {START} ... {END} markers")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    README.write_text(f"{head}{START}\n{body}{END}{tail}")
    print(f"updated {README}")


if __name__ == "__main__":
    main()
