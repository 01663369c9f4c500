"""First-call compile time and peak resident memory.

    python -m benchmarks.compile_memory

Each measurement runs in a fresh subprocess (so its peak RSS is its own):
``env.step_batch`` of the paper preset at 4096 and 16384 environments, and
one training chunk of PPO (the learner with the largest per-step graph).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys

from benchmarks._common import write

CHILD = r"""
import json, resource, sys, time
import jax
from jaxfrenet import HighwayEnv
what, n = sys.argv[1], int(sys.argv[2])
env = HighwayEnv("paper")
p = env.default_params
if what == "env":
    obs, state = jax.jit(lambda k: env.reset_batch(k, p, n))(jax.random.key(0))
    a = env.action_space.sample(jax.random.key(1), (n,))
    t = time.perf_counter()
    step = jax.jit(lambda k, s, a: env.step_batch(k, s, a, p)).lower(jax.random.key(2), state, a).compile()
    compile_s = time.perf_counter() - t
    for i in range(5):
        obs, state, *_ = step(jax.random.key(3 + i), state, a)
    jax.block_until_ready(obs)
else:
    from jaxfrenet.agents import ppo
    learner = ppo.make_learner(ppo.PPOConfig(num_envs=n), env, p)
    state = jax.jit(learner.init)(jax.random.key(0))
    t = time.perf_counter()
    chunk = jax.jit(lambda s: jax.lax.scan(lambda s, _: learner.update(s), s, None, length=2)).lower(state).compile()
    compile_s = time.perf_counter() - t
    state, m = chunk(state)
    jax.block_until_ready(m)
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
print(json.dumps({"what": what, "num_envs": n, "compile_s": compile_s, "peak_rss_mib": rss}))
"""


def measure(what: str, num_envs: int) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, what, str(num_envs)], capture_output=True, text=True,
                         timeout=1800)
    if out.returncode != 0:
        raise RuntimeError(f"{what} at {num_envs} envs failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", nargs="+", type=int, default=[4096, 16384])
    ap.add_argument("--train-envs", type=int, default=4096)
    ap.add_argument("--out", default="compile_memory")
    args = ap.parse_args(argv)
    rows = [measure("env", n) for n in args.envs] + [measure("train_chunk", args.train_envs)]
    for r in rows:
        label = "env.step_batch" if r["what"] == "env" else "PPO training chunk"
        print(f"{label:20s} {r['num_envs']:6d} envs: compile {r['compile_s']:6.1f} s, "
              f"peak RSS {r['peak_rss_mib']:7.0f} MiB")
    print(f"wrote {write(args.out, {'rows': rows})}")
    return rows


if __name__ == "__main__":
    main()
