"""Writes the generated blocks of the README and the docs pages from ``benchmarks/results/``.

    python -m benchmarks.readme_table            # rewrites every block in place
    python -m benchmarks.readme_table --print    # prints the README's blocks instead
    python -m benchmarks.readme_table --check    # exits 1 naming each block that is out of date

A block sits between ``<!-- name:start -->`` and ``<!-- name:end -->`` in one of the files of
:data:`TARGETS` and holds only what this script writes there; every number in it comes from a
results file.  The README shows Table II on the sealed test set and the simulator's throughput;
the docs pages hold the rest (the claims, the metric readings, the difficulty sweep, the main
job's run, every benchmark table, the ``--help`` reference).  Figures are linked relative to the
page that shows them.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from jaxfrenet.env.highway import REALISTIC
from jaxfrenet.evaluate import markdown_table

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
README = ROOT / "README.md"


def _load(name):
    p = RESULTS / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def _cpu(name: str) -> str:
    """A CPU's model name, short: "Intel(R) Xeon(R) Processor" -> "Intel Xeon"."""
    words = name.replace("(R)", "").replace("(TM)", "").replace("Processor", "").split()
    return " ".join(words[:2])


def _fmt(x, spec=",.0f"):
    return format(x, spec) if isinstance(x, (int, float)) else str(x)


def _figure(alt: str, path: Path, page: Path) -> str:
    """``![alt](path)`` with ``path`` relative to the page that shows it."""
    return f"![{alt}]({os.path.relpath(path, page.parent)})"


def _throughput_table(env) -> list[str]:
    """One row per (preset, envs): ``step_batch``'s steps/s, and ``jax.vmap(env.step)``'s where measured."""
    rows = env["rows"]
    vmapped = {(r["preset"], r["num_envs"]): r for r in rows if r.get("api") == "vmap"}
    batch = [r for r in rows if r.get("api", "batch") == "batch"]
    if not vmapped:
        out = ["| preset | envs | env steps/s | simulated s per wall s |", "|---|---:|---:|---:|"]
        return out + [f"| {r['preset']} | {r['num_envs']} | {_fmt(r['steps_per_s'])} | "
                      f"{_fmt(r['sim_s_per_wall_s'])} |" for r in batch]
    out = ["| preset | envs | `step_batch` env steps/s | `jax.vmap(env.step)` env steps/s | vmap / batch | "
           "simulated s per wall s |", "|---|---:|---:|---:|---:|---:|"]
    for r in batch:
        v = vmapped.get((r["preset"], r["num_envs"]))
        v_sps, ratio = (v["steps_per_s"], f"{v['steps_per_s'] / r['steps_per_s']:.2f}") if v else ("", "")
        out.append(f"| {r['preset']} | {r['num_envs']} | {_fmt(r['steps_per_s'])} | {_fmt(v_sps)} | {ratio} | "
                   f"{_fmt(r['sim_s_per_wall_s'])} |")
    return out


def throughput() -> str:
    """The README's throughput table: the batched simulator per preset and batch, beside highway-env."""
    env = _load("env_throughput")
    if not env:
        return ""
    m = env["machine"]
    out = [f"`python -m benchmarks.env_throughput --apis batch vmap` on {_cpu(m['cpu'])}, {m['cores']} cores, "
           f"jax {m['jax']} ({m['backend']}); random actions, compile time excluded, median of repeated runs "
           "(the two paths' runs alternate).\n", *_throughput_table(env)]
    hw = _load("highway_env")
    if hw:
        best = max((r for r in env["rows"] if r["preset"] == "paper" and r.get("api", "batch") == "batch"),
                   key=lambda r: r["steps_per_s"])
        fast = max(hw["rows"], key=lambda r: r["steps_per_s"])
        out.append(f"\nhighway-env's `{fast['env']}` steps {_fmt(fast['steps_per_s'], ',.1f')} times a second in one "
                   f"process on {_cpu(hw['machine']['cpu'])}: the paper preset at {best['num_envs']} envs is "
                   f"{_fmt(best['steps_per_s'] / fast['steps_per_s'])}x faster.")
    out += [f"\n{line}" for line in (peers_summary(), roofline_summary(), main_job_summary()) if line]
    return "\n".join(out) + "\n"


PEER_LABELS = {"jaxfrenet": "jaxfrenet", "highjax": "HighJax", "envpool": "EnvPool", "highway-env": "highway-env"}


def _setting(r: dict) -> str:
    """A peer's setting in words: its API, batch size and threads."""
    n, t = r["num_envs"], r.get("threads")
    unit = ("process" if r["peer"] == "highway-env" else "thread") + ("es" if r["peer"] == "highway-env" else "s") * (
        t != 1)
    return f"`{r['api']}`, {n} env{'s' * (n != 1)}" + ("" if t is None else f", {t} {unit}")


def peers_summary() -> str:
    """The README's line on the peers: each one's best setting against jaxfrenet's best (``results/peers.json``)."""
    p = _load("peers")
    if not p or "jaxfrenet" not in p["best"]:
        return ""
    ours = p["best"]["jaxfrenet"]
    parts = [f"{PEER_LABELS[k]} {_fmt(b['steps_per_s'])} ({_setting(b)}; jaxfrenet "
             f"{ours['steps_per_s'] / b['steps_per_s']:,.1f}x)" for k, b in p["best"].items() if k != "jaxfrenet" and b]
    ahead = sorted({(c["num_envs"], k) for c in p["comparison"] for k, v in c["peer_best"].items()
                    if v["ahead"] != "jaxfrenet"})
    line = (f"Against the other highway simulators at each one's best setting (`python -m benchmarks.peers`, "
            f"{p['settings']['vehicles']} vehicles, 1 simulated s a step): jaxfrenet {_fmt(ours['steps_per_s'])} env "
            f"steps/s ({_setting(ours)}); " + ", ".join(parts) + ".")
    if ahead:
        line += (" A peer's best is ahead of jaxfrenet at "
                 + ", ".join(f"{n} env{'s' * (n != 1)} ({PEER_LABELS[k]})" for n, k in ahead)
                 + " ([why](docs/performance.md#the-other-highway-simulators)).")
    return line


def peers_section() -> str:
    """The Performance page's peers tables: each peer's best setting, and every batch size side by side."""
    p = _load("peers")
    if not p:
        return ""
    m, s = p["machine"], p["settings"]
    versions = ", ".join(f"{k} {v}" for k, v in p["versions"].items() if v)
    out = [f"`python -m benchmarks.peers --target-seconds {s['target_seconds']:g} --repeats {s['repeats']}` on "
           f"{m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['backend']}); {versions}. {s['vehicles']} other "
           "vehicles and 1 simulated second a step for every peer; random actions, observations consumed, median of "
           "repeated runs, the runs at one batch size alternating; vehicle-seconds count the ego.\n"]
    for k, why in p.get("missing", {}).items():
        out.append(f"- not measured: {PEER_LABELS.get(k, k)}: {why}")
    for k, why in p.get("failed", {}).items():
        out.append(f"- failed, and not tried at larger batches: {k}: {why}")
    if p.get("missing") or p.get("failed"):
        out.append("")
    ours = p["best"].get("jaxfrenet")
    out += ["| peer | best setting | loop | env steps/s | vehicle-s per wall s | jaxfrenet's best is |",
            "|---|---|---|---:|---:|---:|"]
    for k, b in p["best"].items():
        if b:
            ratio = f"{ours['steps_per_s'] / b['steps_per_s']:,.1f}x" if ours and k != "jaxfrenet" else ""
            out.append(f"| {PEER_LABELS[k]} | {_setting(b)} | {b.get('loop', '')} | {_fmt(b['steps_per_s'])} | "
                       f"{_fmt(b['vehicle_s_per_wall_s'])} | {ratio} |")
    peers = [k for k in p["best"] if k != "jaxfrenet"]
    out += ["", "At each of jaxfrenet's batch sizes (each peer at the same batch size where it was measured, at its "
            "best thread count; ratio = jaxfrenet's faster API / the peer):\n",
            "| envs | `step_batch` | `jax.vmap(env.step)` | " + " | ".join(PEER_LABELS[k] for k in peers)
            + " | behind a peer's best |", "|---:|---:|---:|" + "---:|" * len(peers) + "---|"]
    by = {(r["peer"], r["api"], r["num_envs"]): r for r in p["rows"]}
    for c in p["comparison"]:
        n = c["num_envs"]
        cells = [_fmt(by[("jaxfrenet", api, n)]["steps_per_s"]) if ("jaxfrenet", api, n) in by else ""
                 for api in ("batch", "vmap")]
        for k in peers:
            v = c["same_batch"].get(k)
            cells.append(f"{_fmt(v['steps_per_s'])} ({v['ratio']:,.1f}x)" if v else "")
        behind = [f"{PEER_LABELS[k]} ({v['ratio']:.2f}x)" for k, v in c["peer_best"].items()
                  if v["ahead"] != "jaxfrenet"]
        out.append(f"| {n} | " + " | ".join(cells) + f" | {', '.join(behind)} |")
    return "\n".join(out) + "\n"


def roofline_summary() -> str:
    """The README's roofline line (``results/roofline.json``)."""
    r = _load("roofline")
    if not r:
        return ""
    st, ro = r["step"], r["roofline"]
    return (f"The limit (`python -m benchmarks.roofline`): one `step_batch` of {st['num_envs']} envs "
            f"({st['preset']}) does {st['flops'] / 1e9:.2f} GFLOP and moves {st['bytes'] / 1e9:.2f} GB in "
            f"{st['step_s'] * 1e3:.1f} ms, {ro['fraction_of_peak_flops']:.1%} of this CPU's measured peak "
            f"f32 rate and {ro['fraction_of_bandwidth']:.1%} of its memory bandwidth (intensity "
            f"{ro['arithmetic_intensity']:.2f} flop/B, {ro['bound']}-bound: {ro['fraction_of_roofline']:.1%} "
            "of the roofline).")


def roofline_section() -> str:
    """The Performance page's roofline table."""
    r = _load("roofline")
    if not r:
        return ""
    m, s, st, pk, bw, ro = r["machine"], r["settings"], r["step"], r["peak"], r["bandwidth"], r["roofline"]
    g = lambda x: f"{x / 1e9:,.2f}"
    rows = [("one step's flops, G (cost_analysis x loop factor)",
             f"{g(st['flops'])} ({g(st['cost_analysis_flops'])} x {st['flops_factor']:.2f})"),
            ("one step's bytes, G (cost_analysis x loop factor)",
             f"{g(st['bytes'])} ({g(st['cost_analysis_bytes'])} x {st['bytes_factor']:.2f})"),
            ("per env step: flops / bytes", f"{ro['flops_per_env_step']:,.0f} / {ro['bytes_per_env_step']:,.0f}"),
            ("one step's time, ms (median)", f"{st['step_s'] * 1e3:.2f}"),
            (f"peak f32, GFLOP/s ({pk['matmul_n']}^2 matmul / FMA loop)",
             f"{g(pk['peak_flops_per_s'])} ({g(pk['matmul_flops_per_s'])} / {g(pk['fma_loop_flops_per_s'])})"),
            (f"memory bandwidth, GB/s ({bw['array_mib']} MiB sum / copy)",
             f"{g(bw['bandwidth_bytes_per_s'])} ({g(bw['sum_bytes_per_s'])} / {g(bw['copy_bytes_per_s'])})"),
            ("achieved GFLOP/s, fraction of peak",
             f"{g(ro['achieved_flops_per_s'])}, {ro['fraction_of_peak_flops']:.1%}"),
            ("achieved GB/s, fraction of bandwidth",
             f"{g(ro['achieved_bytes_per_s'])}, {ro['fraction_of_bandwidth']:.1%}"),
            ("arithmetic intensity / machine balance, flop/B",
             f"{ro['arithmetic_intensity']:.2f} / {ro['machine_balance']:.2f} ({ro['bound']}-bound)"),
            ("fraction of the roofline, min(peak, intensity x bandwidth)", f"{ro['fraction_of_roofline']:.1%}")]
    return (f"`python -m benchmarks.roofline --envs {s['envs']} --preset {s['preset']}` on {m['cpu']}, {m['cores']} "
            f"cores, jax {m['jax']} ({m['backend']}); `env.step_batch`, random actions, auto-reset.\n\n"
            "| | |\n|---|---:|\n" + "\n".join(f"| {a} | {b} |" for a, b in rows) + "\n")


def section() -> str:
    """Every benchmark table (the Performance page)."""
    out = []
    env = _load("env_throughput")
    hw = _load("highway_env")
    if env:
        m = env["machine"]
        out.append(f"Measured on {m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['backend']}); "
                   "random actions, compile time excluded, median of repeated runs.\n")
        out += _throughput_table(env)
        out.append("")
    if env and hw:
        best = max((r for r in env["rows"] if r["preset"] == "paper" and r.get("api", "batch") == "batch"),
                   key=lambda r: r["steps_per_s"])
        out.append("| system (1 simulated s per step) | env steps/s | jaxfrenet paper preset is |")
        out.append("|---|---:|---:|")
        out.append(f"| jaxfrenet, paper preset, {best['num_envs']} envs | {_fmt(best['steps_per_s'])} | |")
        for r in hw["rows"]:
            out.append(f"| highway-env `{r['env']}`, 1 process | {_fmt(r['steps_per_s'], ',.1f')} | "
                       f"{_fmt(best['steps_per_s'] / r['steps_per_s'])}x faster |")
        out.append("")
    gx = _load("env_throughput_gymnax")
    if gx:
        rows = {r["api"]: r for r in gx["rows"]}
        base = rows.get("batch")
        out.append("| paper preset, 4096 envs, one run, alternating | env steps/s | of `step_batch` |")
        out.append("|---|---:|---:|")
        for api, label in (("batch", "`env.step_batch`"), ("vmap", "`jax.vmap(env.step)`"),
                           ("gymnax", "`jax.vmap` of the gymnax adapter's `step`")):
            if api in rows and base:
                out.append(f"| {label} | {_fmt(rows[api]['steps_per_s'])} | "
                           f"{rows[api]['steps_per_s'] / base['steps_per_s']:.2f} |")
        out.append("")
    gv = _load("gym_vector")
    if gv:
        out.append("| Python loop, paper preset | envs | core env steps/s | `gym.make_vec` + "
                   "`RecordEpisodeStatistics` | ratio |")
        out.append("|---|---:|---:|---:|---:|")
        for r in gv["rows"]:
            out.append(f"| `python -m benchmarks.gym_vector` | {r['num_envs']} | {_fmt(r['core_steps_per_s'])} | "
                       f"{_fmt(r['vector_steps_per_s'])} | {r['ratio']:.2f} |")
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
        out.append("`python -m benchmarks.learning --budget full`: each learner from its default config, one seed "
                   "(seed 0), through the training command, its wall-clock from start-up to the final evaluation; "
                   "success and Average are those of its `best.jfc` (picked on the validation set) on the 1000 "
                   "development-set scenarios. One seed each: a learner's seed spread is in its "
                   "[experiments](experiments/index.md) page.")
        out.append("")
        out.append("| learner (preset) | env steps | wall-clock | env steps/s incl. learning | "
                   "development-set success | Average | time to 80 % success | the paper's run | measured on |")
        out.append("|---|---:|---:|---:|---:|---:|---:|---:|---|")
        for r in learn["rows"]:
            t80 = f"{r['time_to_80_s']:.0f} s" if r.get("time_to_80_s") is not None else "not reached"
            cpu = r.get("cpu") or learn.get("machine", {}).get("cpu", "")
            average = f"{r['average']:.1f}" if r.get("average") is not None else ""
            out.append(f"| {r['algo']} ({r['preset']}) | {_fmt(r['env_steps'])} | {r['wall_s']:.0f} s | "
                       f"{_fmt(r['steps_per_s'])} | {r['success_rate']:.0%} | {average} | {t80} | "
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


def main_job_summary() -> str:
    """One line on the main job's wall-clock and largest file (``results/main_job/``)."""
    path = RESULTS / "main_job" / "summary.json"
    if not path.exists():
        return ""
    s = json.loads(path.read_text())
    if "wall_clock_s" not in s or "largest_file" not in s:
        return ""
    return (f"The main job (`python -m benchmarks.main_job`): `{s['command']}` took {s['wall_clock_s'] / 60:.1f} min "
            f"in all on {_cpu(s['machine']['cpu'])} ({s['env_steps']:,} env steps at {s['steps_per_s']:,.0f} a second "
            f"with learning, compilation, validation and the final evaluation included); its largest file, a "
            f"checkpoint with the replay, is {s['largest_file']['bytes'] / 1e6:,.0f} MB "
            f"([the main job](docs/performance.md#the-main-job)).")


def learning_curve(page: Path = README) -> str:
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
    big, rb = s.get("largest_file"), s.get("replay")
    if big and rb:
        used = next(iter(rb.values()))
        lines.append(f"Its largest file is `{big['name']}`, {big['bytes'] / 1e6:,.0f} MB (the run directory "
                     f"{big['run_dir_bytes'] / 1e6:,.0f} MB): the replay stores {used['capacity']:,} transitions "
                     f"as {used['layout']} at {used['bytes_per_transition']:,.0f} bytes each "
                     f"({rb['full']['bytes_per_transition']:,.0f} in full).")
    if (d / "time_to_80.json").exists():
        t = json.loads((d / "time_to_80.json").read_text())
        lines.append(f"Training success (exploring) first passed 80 % after {t['env_steps']:,} environment steps, "
                     f"{t['seconds']:.0f} s into the run (compile included).")
    if (d / "learning_curve.png").exists():
        lines.append("\n" + _figure("learning curve of the main job", d / "learning_curve.png", page))
    return "\n".join(lines) + "\n"


def evaluation(page: Path = README, full: bool = True) -> str:
    """Table II on the sealed test set (``results/evaluation/table-test.json``); ``full`` adds the bar
    chart and the claims table."""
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
    if not full:
        return "\n".join(out)
    if (d / "bars-test.png").exists():
        out.append(_figure("Table II as bars with 95 % intervals", d / "bars-test.png", page) + "\n")
    if (d / "claims.md").exists():
        out.append(f"The paper's orderings, one by one (`{_claims_command(d)}`):\n")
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


def difficulty(page: Path = README) -> str:
    """``python -m benchmarks.difficulty``'s plot and table (``results/difficulty.*``)."""
    p = RESULTS / "difficulty.md"
    if not p.exists():
        return ""
    out = ["`python -m benchmarks.difficulty --agents <the Table II agents>`:\n", p.read_text().strip() + "\n"]
    if (RESULTS / "difficulty.png").exists():
        out.append(_figure("Average against traffic density", RESULTS / "difficulty.png", page) + "\n")
    return "\n".join(out)


def help_reference() -> str:
    """``python -m jaxfrenet.train --help``: every key, its default and its one line."""
    from jaxfrenet.config import help_text
    return "```text\n" + help_text() + "\n```\n"


def realism(page: Path = README, full: bool = False) -> str:
    """The baselines' (and trained agents') Table II in the ideal and realistic settings, paired
    (``results/realism.json``); ``full`` adds Speed and Average, the realistic Table II, its claims,
    the throughput of both settings and the difficulty sweep with realism on."""
    r = _load("realism")
    if not r:
        return ""
    from benchmarks.realism import markdown as realism_markdown
    sensor = sorted({v for v in r.get("baseline_perception", {}).values()})
    seen = f"the baselines plan on the `{'`, `'.join(sensor)}` view" if sensor else "the baselines' view as recorded"
    out = [f"`python -m benchmarks.realism`: the {r['scenario_set']} set scored in both settings (the same scenarios "
           f"and keys; realistic: {seen}); change = realistic - ideal, a paired 95 % interval over seeds and "
           "scenarios; (tie) where it holds zero. Trained agents drive as they were trained.\n",
           realism_markdown(r, ("safety", "comfort", "speed", "average") if full else ("safety", "comfort")) + "\n"]
    if not full:
        return "\n".join(out)
    d = RESULTS / "evaluation-realistic"
    if (d / "table-test.json").exists():
        t = json.loads((d / "table-test.json").read_text())
        out.append(f"Table II in the realistic setting (`python -m jaxfrenet.evaluate agents="
                   f"{','.join(_agent_specs(t))} scenarios=test env.realism=realistic`):\n")
        out.append(markdown_table(t) + "\n")
    if (d / "claims.md").exists():
        out.append(f"The paper's orderings in the realistic setting (`{_claims_command(d, d)}`):\n")
        out.append((d / "claims.md").read_text().strip() + "\n")
    thr = _load("env_throughput_realism")
    if thr:
        m = thr["machine"]
        rows = {(x["realism"], x.get("leader_search", "all_pairs"), x["num_envs"]): x for x in thr["rows"]}
        own = REALISTIC["options"]["leader_search"]           # the realistic setting's own search first
        searches = sorted({k[1] for k in rows if k[0] == "realistic"}, key=lambda ls: ls != own)
        flags = " --leader-search " + " ".join(searches) if searches != [own] else ""
        others = ", ".join(f"`{ls}`: `env.leader_search={ls}`" for ls in searches if ls != own)
        out.append(f"Throughput of both settings (`python -m benchmarks.env_throughput --realism ideal realistic "
                   f"--presets paper{flags}`, {_cpu(m['cpu'])}, {m['cores']} cores; the runs alternate"
                   + (f"; {others}" if others else "") + "):\n")
        name = lambda ls: "realistic" if ls == own else f"realistic, {ls}"
        head = ["envs", "ideal env steps/s"] + [c for ls in searches for c in (f"{name(ls)} env steps/s", "/ ideal")]
        out += ["| " + " | ".join(head) + " |", "|" + "---:|" * len(head)]
        for n in sorted({x["num_envs"] for x in thr["rows"]}):
            a = rows.get(("ideal", "all_pairs", n))
            bs = [rows.get(("realistic", ls, n)) for ls in searches]
            if a and all(bs):
                cells = [c for b in bs for c in (_fmt(b["steps_per_s"]), f"{b['steps_per_s'] / a['steps_per_s']:.2f}")]
                out.append(f"| {n} | {_fmt(a['steps_per_s'])} | " + " | ".join(cells) + " |")
        out.append("")
    p = RESULTS / "difficulty-realistic.md"
    if p.exists():
        out.append("The difficulty sweep with realism on (`python -m benchmarks.difficulty --realism realistic`):\n")
        out.append(p.read_text().strip() + "\n")
        if (RESULTS / "difficulty-realistic.png").exists():
            out.append(_figure("Average against traffic density, realistic", RESULTS / "difficulty-realistic.png",
                               page) + "\n")
    return "\n".join(out)


def _claims_command(folder: Path, scores: Path | None = None) -> str:
    """The ``benchmarks.claims`` command that wrote ``folder/claims.md`` (its end-to-end columns from claims.json)."""
    cmd = "python -m benchmarks.claims"
    if scores is not None:
        cmd += f" --scores {scores.relative_to(ROOT)}"
    meta = folder / "claims.json"
    variants = json.loads(meta.read_text())["columns"][1:] if meta.exists() else []
    return cmd + (f" --variants {','.join(variants)}" if variants else "")


DOCS = ROOT / "docs"
# file -> {block name: what fills it}
def sweep() -> str:
    """The sweep benchmark: one program against the same runs one after another."""
    r = _load("sweep")
    if not r:
        return ""
    one, seq, cmd, m = r["one_program"], r["one_after_another"], r["command"], r["machine"]
    lrs = ", ".join(cmd["learning_rates"])
    out = [f"`python -m benchmarks.sweep` on {_cpu(m['cpu'])}, {m['cores']} cores: {cmd['algo']} on the "
           f"{cmd['preset']} preset, learning rates {lrs} x {cmd['seeds']} seeds, {cmd['envs']} envs and "
           f"{_fmt(cmd['steps_per_run'])} steps a run.\n",
           "| | one program | one after another |", "|---|---:|---:|"]
    for key, label, spec in (("elapsed_s", "elapsed, s", ",.0f"), ("compile_s", "of which compiling, s", ",.0f"),
                             ("steps_per_s", "env steps/s, compilation included", ",.0f"),
                             ("training_steps_per_s", "env steps/s, training alone", ",.0f")):
        out.append(f"| {label} | {_fmt(one[key], spec)} | {_fmt(seq[key], spec)} |")
    out.append(f"\nThe sweep is {one['steps_per_s'] / seq['steps_per_s']:.1f}x faster end to end; training alone "
               f"runs at {one['training_steps_per_s'] / seq['training_steps_per_s']:.2f}x, so the gain is the one "
               "compilation instead of nine." + (f" {r['note']}" if r.get("note") else ""))
    timed = r.get("one_after_another_timed")
    if timed and timed.get("totals_scaled_by", 1) != 1:
        out.append(f"One after another: {timed['runs']} runs were timed ({timed['seeds_per_learning_rate']} seed "
                   f"per learning rate; a learning rate's seeds run the same program) and the totals scaled by "
                   f"{timed['totals_scaled_by']:g}.")
    return "\n".join(out) + "\n"


TARGETS = {
    README: {"evaluation": lambda: evaluation(README, full=False), "realism": realism, "benchmarks": throughput},
    DOCS / "environment.md": {"realism": lambda: realism(DOCS / "environment.md")},
    DOCS / "experiments" / "realism.md": {"realism": lambda: realism(DOCS / "experiments" / "realism.md", full=True)},
    DOCS / "evaluation.md": {"evaluation": lambda: evaluation(DOCS / "evaluation.md"),
                             "sensitivity": sensitivity,
                             "difficulty": lambda: difficulty(DOCS / "evaluation.md")},
    DOCS / "performance.md": {"benchmarks": section, "peers": peers_section, "roofline": roofline_section,
                              "learning-curve": lambda: learning_curve(DOCS / "performance.md")},
    DOCS / "training.md": {"help": help_reference, "sweep": sweep},
}


def _fill(text: str, name: str, body: str, path: Path = README) -> str:
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    if start not in text or end not in text:
        sys.exit(f"{path} has no {start} ... {end} markers")
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{start}\n{body}{end}{tail}"


def render(path: Path) -> str:
    """``path``'s text with every one of its blocks regenerated."""
    text = path.read_text()
    for name, make in TARGETS[path].items():
        text = _fill(text, name, make(), path)
    return text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--print", action="store_true", dest="print_only", help="print the README's blocks")
    mode.add_argument("--check", action="store_true", help="exit 1 if a block is not what this script writes")
    args = ap.parse_args(argv)
    if args.print_only:
        print("\n".join(make() for make in TARGETS[README].values()))
        return
    stale = []
    for path in TARGETS:
        text = render(path)
        if text != path.read_text():
            stale.append(path)
            if not args.check:
                path.write_text(text)
                print(f"updated {path.relative_to(ROOT)}")
    if args.check and stale:
        sys.exit("out of date (run python -m benchmarks.readme_table): "
                 + ", ".join(str(p.relative_to(ROOT)) for p in stale))


if __name__ == "__main__":
    main()
