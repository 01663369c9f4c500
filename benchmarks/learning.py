"""Learning benchmark: every learner from its default config, through the real training command.

    python -m benchmarks.learning --budget full                 # all learners, default budgets
    python -m benchmarks.learning --budget quick                # PPO and DDPG, short runs
    python -m benchmarks.learning --algos ppo trpo --presets reference   # replaces those rows only

Each run is ``python -m jaxfrenet.train algo=<algo> env.preset=<preset>`` in a
subprocess (its whole wall-clock is timed, compilation and the final
development-set evaluation included) writing to ``benchmarks/results/learning/``.
Reported per run: the learning curve (mean training return and success rate
per chunk), environment steps per second with learning included, wall-clock,
the time to reach 80 % training success, and the deterministic policy's
success rate and return on the 1000 development-set scenarios (``test_return`` in
the rows, a name older files share).  For the reference preset the
returns sit beside the paper's own training logs
(``paper_code_training_stats.json``): there "MA100" is a mean over 100
consecutive training episodes.  Our chunk returns are means over the
thousands of episodes that finish in one chunk; for DQN and DDPG, whose
updates keep their episodes' order, the rows also take the paper's statistic
on the run's own training episodes (``summary.json``'s ``training_ma100``):
its final and best value, and its best over the run's last 13,653 episodes,
as many as the paper's TRPO run had in all.
"""
from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, machine, write
from jaxfrenet.training.runlog import episode_moving_average

# The paper's logs (PAPER_CODE.md §10): final and best MA100 return, hours of training.
PAPER_LOGS = {
    "ddpg": {"final_ma100": 19.2, "best_ma100": 28.0, "hours": 148.6, "note": "500 m track"},
    "trpo": {"final_ma100": 27.9, "best_ma100": 47.5, "hours": 83.4},
    "a2c": {"final_ma100": 14.2, "best_ma100": 27.5, "hours": 83.6},
    "ppo": {"final_ma100": -8.3, "best_ma100": -3.3, "hours": 83.4, "note": "PPO2"},
}
ALGOS = ("ppo", "trpo", "ddpg", "a2c", "dqn")
QUICK = {"ppo": ["total_timesteps=1500000"], "ddpg": ["total_timesteps=300000"]}
PAPER_TRPO_EPISODES = 13_653          # the paper's TRPO run: its best MA100 is over this many episodes


def best_ma100_of_last(run_dir: Path, episodes: int = PAPER_TRPO_EPISODES) -> float | None:
    """The best MA100 over the run's last ``episodes`` training episodes (seed 0), or None."""
    path = run_dir / "episodes.npz"
    if not path.exists():
        return None
    with np.load(path) as z:
        ma, ended = episode_moving_average(z["episodes"][:, 0], z["return_sum"][:, 0])
    last = ended > ended[-1] - episodes
    return float(np.nanmax(ma[last])) if np.isfinite(ma[last]).any() else None


def run_one(algo: str, preset: str, extra: list[str], out_root: Path) -> dict:
    run_dir = out_root / f"{algo}-{preset}"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    cmd = [sys.executable, "-m", "jaxfrenet.train", f"algo={algo}", f"env.preset={preset}", f"run_dir={run_dir}",
           "progress=false", "tensorboard=false", *extra]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    total = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    (run_dir / "command.json").write_text(json.dumps({"cmd": cmd, "wall_s": total, "machine": machine()}, indent=1))
    return collect(algo, preset, extra, run_dir)


def collect(algo: str, preset: str, extra: list[str], run_dir: Path) -> dict:
    """The benchmark row of a finished run directory (``--collect`` rebuilds rows without training)."""
    command = json.loads((run_dir / "command.json").read_text())
    total = command["wall_s"]
    summary = json.loads((run_dir / "summary.json").read_text())
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    num = lambda r, k: float(r[k]) if r.get(k) not in (None, "", "nan") else float("nan")
    curve = [{"env_steps": num(r, "env_steps"), "wall_s": num(r, "wall_s"), "episode_return": num(r, "episode_return"),
              "success_rate": num(r, "success_rate")} for r in rows]
    t80 = next((c["wall_s"] + summary["compile_s"] for c in curve if c["success_rate"] >= 0.8), None)
    returns = [c["episode_return"] for c in curve if c["episode_return"] == c["episode_return"]]
    ev = summary.get("evaluation", {})
    row = {"algo": algo, "preset": preset, "env_steps": summary["env_steps"], "wall_s": total,
           "train_wall_s": summary["wall_s"], "compile_s": summary["compile_s"], "steps_per_s": summary["steps_per_s"],
           "time_to_80_s": t80, "success_rate": ev.get("success_rate", float("nan")),
           "test_return": ev.get("mean_return", float("nan")), "speed": ev.get("speed"), "safety": ev.get("safety"),
           "comfort": ev.get("comfort"), "average": ev.get("average"),
           "final_train_return": returns[-1] if returns else float("nan"),
           "best_train_return": max(returns) if returns else float("nan"), "curve": curve,
           "overrides": extra, "run_dir": str(run_dir),
           # The paper logs' statistic on the run's own training episodes (DQN and DDPG only:
           # an on-policy update ends its episodes in no order).
           "training_ma100_final": (summary.get("training_ma100") or {}).get("final", [None])[0],
           "training_ma100_best": (summary.get("training_ma100") or {}).get("best", [None])[0],
           "training_ma100_best_last": best_ma100_of_last(run_dir) if summary.get("training_ma100") else None,
           # Learned outcomes differ between CPUs (XLA's floating-point paths do), so each row names its own.
           "cpu": command.get("machine", {}).get("cpu", machine()["cpu"])}
    if preset == "reference" and algo in PAPER_LOGS:
        row["paper"] = PAPER_LOGS[algo]
    if preset == "paper" and algo in PAPER_LOGS:
        row["paper_hours"] = f"{PAPER_LOGS[algo]['hours']:.0f} h"
    print(f"{algo:5s} {preset:9s}: {row['env_steps']:>12,} steps in {total:6.0f} s "
          f"({row['steps_per_s']:9,.0f} steps/s), development-set success {row['success_rate']:.1%}, "
          f"return {row['test_return']:.1f}, 80 % training success "
          f"{f'after {t80:.0f} s' if t80 is not None else 'not reached'}", flush=True)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", choices=["quick", "full"], default="full")
    ap.add_argument("--algos", nargs="+", choices=ALGOS)
    ap.add_argument("--presets", nargs="+", default=None, choices=["paper", "reference"])
    ap.add_argument("--out", default="learning")
    ap.add_argument("--collect", action="store_true",
                    help="rebuild the rows from the run directories already in results/learning/")
    args = ap.parse_args(argv)
    algos = args.algos or (tuple(QUICK) if args.budget == "quick" else ALGOS)
    presets = args.presets or (["paper"] if args.budget == "quick" else ["paper", "reference"])
    out_root = RESULTS / "learning"
    rows = []
    for preset in presets:
        for algo in algos:
            extra = list(QUICK.get(algo, [])) if args.budget == "quick" else []
            extra += ["eval_scenarios=1000"]
            if args.collect:
                run_dir = out_root / f"{algo}-{preset}"
                if (run_dir / "command.json").exists():
                    rows.append(collect(algo, preset, extra, run_dir))
                continue
            rows.append(run_one(algo, preset, extra, out_root))
    # A run of some learners or presets replaces their rows and keeps the others.
    previous = RESULTS / f"{args.out}.json"
    if previous.exists():
        try:
            old = json.loads(previous.read_text())
        except json.JSONDecodeError:
            old = {}
        if old.get("budget") == args.budget:
            done = {(r["algo"], r["preset"]) for r in rows}
            kept = [r for r in old.get("rows", []) if (r["algo"], r["preset"]) not in done]
            for r in kept:                  # rows from before rows named their CPU: the file's
                r.setdefault("cpu", old.get("machine", {}).get("cpu"))
            rows = kept + rows
    # The table's order, whichever rows were rerun: by preset, then learner.
    order = lambda r: (("paper", "reference").index(r["preset"]) if r["preset"] in ("paper", "reference") else 2,
                       ALGOS.index(r["algo"]) if r["algo"] in ALGOS else len(ALGOS))
    rows.sort(key=order)
    print(f"wrote {write(args.out, {'budget': args.budget, 'rows': rows})}")
    return rows


if __name__ == "__main__":
    main()
