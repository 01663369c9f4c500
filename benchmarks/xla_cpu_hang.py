"""A reproducer of the XLA-CPU deadlock (docs/known-issues.md): each candidate program under each flag set.

Every (program, flag set) pair runs in a fresh subprocess, because XLA reads ``XLA_FLAGS`` once per
process.  A run is ``finished`` (exit 0), ``failed`` (another exit status), ``hung`` (the process used
under ``IDLE_CPU`` of a core for ``idle_s`` seconds in a row: the deadlock's signature, every thread
parked) or ``busy at timeout``.  Only the verdict is meant to be compared; the wall time is reported
for context, not as a throughput figure.

    python -m benchmarks.xla_cpu_hang [--programs qr,qr-map,init,init-flax] [--repeats 4] [--idle-s 30]

writes ``benchmarks/results/xla_cpu_hang.json`` with the jax and jaxlib versions.  Each subprocess's
``XLA_FLAGS`` is replaced by its set's flags (the ``benchmarks`` package's own setting of the scheduler
flag, made at import, does not reach it).
"""
from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SCHEDULER = "--xla_cpu_enable_concurrency_optimized_scheduler"
EIGEN = "--xla_cpu_multi_thread_eigen"
# Each flag set names XLA's scheduler flag explicitly: jaxfrenet's commands set it to false unless
# XLA_FLAGS already names it, so "=true" is what keeps XLA's default scheduler.
FLAG_SETS = {
    "default scheduler": f"{SCHEDULER}=true",
    "scheduler off": f"{SCHEDULER}=false",
    # jaxlib 0.10 accepts this flag but warns that it is no longer supported (the thunk runtime is the
    # only CPU runtime): the set shows whether it changes anything.
    "thunk runtime off": f"{SCHEDULER}=true --xla_cpu_use_thunk_runtime=false",
    # Eigen's intra-op thread pool off: matrix products and convolutions run on the calling thread.
    "eigen off": f"{SCHEDULER}=true {EIGEN}=false",
    "scheduler and eigen off": f"{SCHEDULER}=false {EIGEN}=false",
}

# The command that hung before its first chunk under the default scheduler, every time (its vmapped init).
TRAIN = ["-m", "jaxfrenet.train", "algo=dqn", "env.preset=reference", "num_seeds=2", "num_envs=128",
         "eval_scenarios=0", "validation_scenarios=0", "progress=false", "tensorboard=false"]

# The same program without the command: the double-DQN learner's update, vmapped over two seeds and
# scanned over one chunk of updates, as jaxfrenet.train's chunk is.  argv: updates per chunk, seeds, envs.
UPDATE = """
import sys
import jax
from jaxfrenet import runs as R
from jaxfrenet import train as T

cfg, _ = T.resolve(["algo=dqn", "env.preset=reference", f"num_seeds={sys.argv[2]}", f"num_envs={sys.argv[3]}"])
env, params, module, acfg, learner = R.build(cfg)
state = jax.jit(jax.vmap(learner.init))(R.seed_keys(cfg))
update_all = jax.vmap(learner.update)
chunk = jax.jit(lambda s: jax.lax.scan(lambda s, _: update_all(s), s, None, length=int(sys.argv[1])))
print("initialised", flush=True)
compiled = chunk.lower(state).compile()
print("compiled", flush=True)
jax.block_until_ready(compiled(state))
print("chunk done", flush=True)
"""

# The deadlock itself in plain jax.numpy: three independent QR factorisations, vmapped over two keys.
# XLA-CPU runs each batched factorisation as one LAPACK custom call that splits its batch over the
# intra-op thread pool (jaxlib's ParallelBatchMap) and waits; when the thunk executor has two such
# calls running at once on the pool's threads, nothing is left to run their pieces.  argv: "vmap" or
# "map" (lax.map over the keys: the same unbatched calls one after another, as networks.orthogonal does).
QR = """
import sys
import jax
import jax.numpy as jnp

def draw(key):
    return [jnp.linalg.qr(jax.random.normal(k, (n, n)))[0]
            for k, n in zip(jax.random.split(key, 3), (256, 128, 64))]

keys = jax.random.split(jax.random.key(0), 2)
init = jax.vmap(draw) if sys.argv[1] == "vmap" else (lambda ks: jax.lax.map(draw, ks))
jax.block_until_ready(jax.jit(init)(keys))
print("done", flush=True)
"""

# jaxfrenet's own case: a learner's init vmapped over three seeds (A2C on the paper preset, 8 envs),
# with networks.orthogonal, or with flax's orthogonal initialiser in its place (argv[1] == "flax").
INIT = """
import sys
import flax.linen as nn
import jax
from jaxfrenet import runs as R
from jaxfrenet import train as T
from jaxfrenet.agents import networks

if sys.argv[1] == "flax":
    networks.orthogonal = nn.initializers.orthogonal
cfg, _ = T.resolve(["algo=a2c", "env.preset=paper", "num_seeds=3", "num_envs=8"])
env, params, module, acfg, learner = R.build(cfg)
jax.block_until_ready(jax.jit(jax.vmap(learner.init))(R.seed_keys(cfg)))
print("initialised", flush=True)
"""

# name: (what it is, the source run with -c, its argv; None for the train command).
PROGRAMS = {"qr": ("the plain-JAX reproducer, vmapped", "QR", ["vmap"]),
            "qr-map": ("the same with lax.map", "QR", ["map"]),
            "init": ("a learner's vmapped init", "INIT", ["jaxfrenet"]),
            "init-flax": ("the same with flax's orthogonal initialiser", "INIT", ["flax"]),
            "train": ("the command that hung first", None, []),
            "update": ("its first chunk after a vmapped init", "UPDATE", None)}
SOURCES = {"QR": QR, "INIT": INIT, "UPDATE": UPDATE}

IDLE_CPU = 0.02          # cores' worth of CPU below which a process counts as idle
POLL_S = 1.0


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) the process and its reaped children have used, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return sum(int(x) for x in fields[11:15]) / os.sysconf("SC_CLK_TCK")


def run_one(argv: list[str], flags: str, timeout_s: float, idle_s: float) -> dict:
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        if argv[:2] == ["-m", "jaxfrenet.train"]:
            argv = [*argv, f"run_dir={tmp}/run"]
        proc = subprocess.Popen([sys.executable, *argv], env=env, cwd=tmp,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        verdict, idle_since, last_cpu = None, None, 0.0
        while verdict is None:
            try:
                proc.wait(POLL_S)
                verdict = "finished" if proc.returncode == 0 else f"failed (exit {proc.returncode})"
                break
            except subprocess.TimeoutExpired:
                pass
            now = time.monotonic()
            try:
                cpu = _cpu_s(proc.pid)
            except OSError:
                continue
            if cpu - last_cpu < IDLE_CPU * POLL_S:
                idle_since = idle_since or now
                if now - idle_since >= idle_s:
                    verdict = "hung"
            else:
                idle_since = None
            last_cpu = cpu
            if verdict is None and now - t0 > timeout_s:
                verdict = "busy at timeout"
        if proc.poll() is None:
            proc.kill()
        out = proc.communicate()[0]
    return {"verdict": verdict, "wall_s": round(time.monotonic() - t0, 1), "cpu_s": round(last_cpu, 1),
            "output_tail": out.strip().splitlines()[-3:]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--programs", default=",".join(PROGRAMS),
                   help="comma-separated: " + ", ".join(f"{k} ({v[0]})" for k, v in PROGRAMS.items()))
    p.add_argument("--sets", default=",".join(FLAG_SETS), help="comma-separated flag sets: " + ", ".join(FLAG_SETS))
    p.add_argument("--timeout-s", type=float, default=900.0, help="wall-clock limit of one run")
    p.add_argument("--idle-s", type=float, default=60.0, help="seconds at under 2%% of a core that make a hang")
    p.add_argument("--total-timesteps", type=int, default=32_768, help="train's total_timesteps (its first chunk)")
    p.add_argument("--chunk-updates", type=int, default=64, help="updates in the update program's chunk")
    p.add_argument("--repeats", type=int, default=1, help="runs of each (program, flag set): the hang is a race")
    p.add_argument("--append", action="store_true", help="keep the other (program, flag set) results of --out")
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "xla_cpu_hang.json"))
    a = p.parse_args(argv)
    update_argv = [str(a.chunk_updates), "2", "128"]
    programs = {k: [*TRAIN, f"total_timesteps={a.total_timesteps}"] if source is None
                else ["-c", SOURCES[source], *(update_argv if source_argv is None else source_argv)]
                for k, (_, source, source_argv) in PROGRAMS.items()}
    unknown = set(a.programs.split(",")) - set(programs)
    if unknown:
        p.error(f"unknown program(s) {sorted(unknown)}; choose from {', '.join(PROGRAMS)}")
    done = json.loads(Path(a.out).read_text())["results"] if a.append and Path(a.out).exists() else []
    results = [r for r in done if (r["program"], r["flag_set"]) not in
               {(n, f) for n in a.programs.split(",") for f in a.sets.split(",")}]
    for name in a.programs.split(","):
        for flag_set, repeat in ((f, i) for f in a.sets.split(",") for i in range(a.repeats)):
            r = {"program": name, "flag_set": flag_set, "repeat": repeat, "idle_s": a.idle_s,
                 "xla_flags": FLAG_SETS[flag_set],
                 **run_one(programs[name], FLAG_SETS[flag_set], a.timeout_s, a.idle_s)}
            print(json.dumps({k: r[k] for k in ("program", "flag_set", "verdict", "wall_s")}), flush=True)
            results.append(r)
    record = {"jax": importlib.metadata.version("jax"), "jaxlib": importlib.metadata.version("jaxlib"),
              "python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
              "timeout_s": a.timeout_s,
              "sources": {k: v.strip() for k, v in SOURCES.items()},
              "programs": {k: " ".join(v if PROGRAMS[k][1] is None else [f"-c {PROGRAMS[k][1]}", *v[2:]])
                           for k, v in programs.items()},
              "results": results}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
