"""The main job as the README runs it, timed: ``python -m jaxfrenet.train algo=ddpg``.

    python -m benchmarks.main_job            # writes benchmarks/results/main_job/

Runs the command in a subprocess (start-up, compilation, training,
validation, checkpoints and the final development-set evaluation all
counted), with the run directory in a temporary folder, and keeps what the
README's main-job block is generated from: ``summary.json`` (plus the
command, the whole command's wall-clock, its peak resident memory and the
machine), ``metrics.csv``, ``config.yaml``, ``learning_curve.png`` and
the run directory's largest file and total size, the replay's bytes per
transition in the layout the job uses and in full, and ``time_to_80.json``
(the first chunk whose exploring training episodes
succeed 80 % of the time, in environment steps and seconds into the run,
compilation included).  Measure on a quiet machine: another process timing at
once spoils both figures.
"""
from __future__ import annotations

import argparse
import csv
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks._common import RESULTS, machine

COMMAND = ["python", "-m", "jaxfrenet.train", "algo=ddpg"]


def time_to(metrics_csv: Path, compile_s: float, threshold: float = 0.8) -> dict | None:
    """The first chunk whose training success reaches ``threshold``: env steps and seconds (compile included)."""
    with open(metrics_csv) as f:
        for row in csv.DictReader(f):
            if row.get("success_rate") not in (None, "", "nan") and float(row["success_rate"]) >= threshold:
                return {"env_steps": int(float(row["env_steps"])),
                        "seconds": round(float(row["wall_s"]) + compile_s, 3),
                        "chunk": int(row["chunk"])}
    return None


def replay_bytes(overrides=()) -> dict:
    """The job's replay bytes per transition: in the layout it resolves to, and in full."""
    import dataclasses

    from jaxfrenet import config as C
    from jaxfrenet.agents import offpolicy, replay

    cfg = C.parse(["algo=ddpg", *overrides])
    env, acfg = C.make_env(cfg), C.algo_config(cfg)
    example = replay.transition_example(env.observation_shape, replay.OBS_DTYPES[acfg.obs_dtype],
                                        env.action_shape, "float32")
    out = {}
    for storage in (acfg.obs_storage, "full"):
        layout = offpolicy.replay_layout(dataclasses.replace(acfg, obs_storage=storage), env, example)
        out[storage] = {"bytes_per_transition": round(layout.nbytes / layout.capacity, 1),
                        "capacity": layout.capacity, "layout": "frames" if layout.frames else "full"}
    return out


def largest_file(run_dir: Path) -> dict:
    files = [p for p in run_dir.rglob("*") if p.is_file()]
    big = max(files, key=lambda p: p.stat().st_size)
    return {"name": str(big.relative_to(run_dir)), "bytes": big.stat().st_size,
            "run_dir_bytes": sum(p.stat().st_size for p in files)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("overrides", nargs="*", help="extra key=value arguments (the README's job takes none)")
    args = ap.parse_args(argv)
    out = RESULTS / "main_job"
    with tempfile.TemporaryDirectory(prefix="main-job-") as tmp:
        run_dir = Path(tmp) / "run"
        cmd = [sys.executable, *COMMAND[1:], *args.overrides, f"run_dir={run_dir}", "progress=false"]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            print(proc.stderr[-3000:], file=sys.stderr)
            return proc.returncode
        peak_mib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
        summary = json.loads((run_dir / "summary.json").read_text())
        summary.update(command=" ".join(COMMAND + args.overrides), wall_clock_s=round(wall, 1),
                       peak_rss_mib=round(peak_mib, 1), machine=machine(), largest_file=largest_file(run_dir),
                       replay=replay_bytes(args.overrides))
        out.mkdir(parents=True, exist_ok=True)
        for name in ("metrics.csv", "config.yaml", "learning_curve.png"):
            shutil.copy(run_dir / name, out / name)
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        t80 = time_to(run_dir / "metrics.csv", summary["compile_s"])
        (out / "time_to_80.json").write_text(json.dumps(t80))
    print(proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else "")
    print(f"the whole command: {wall:.0f} s, peak {peak_mib:,.0f} MiB -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
