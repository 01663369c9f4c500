"""Both cores: XLA's own threading against two forced host devices with the batch sharded.

    python -m benchmarks.devices --envs 4096

Runs the environment throughput measurement twice in subprocesses: once as
is (one CPU device; XLA parallelises each operation over the cores), once
with ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` and the
environments split over a 2-device mesh (``HighwayEnv(mesh=...)``).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from benchmarks._common import write

CHILD = r"""
import json, sys, time
import jax, numpy as np
from jaxfrenet import HighwayEnv
from benchmarks.env_throughput import rollout_fn
from benchmarks._common import compile_timed, time_call
n, devices, preset = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:devices]), ("data",)) if devices > 1 else None
env = HighwayEnv(preset, mesh=mesh)
p = env.default_params
_, state = jax.jit(lambda k: env.reset_batch(k, p, n))(jax.random.key(0))
steps = max(8, int(200_000 // n))
fn, _ = compile_timed(rollout_fn(env, p, n, steps), state, jax.random.key(1))
state, _ = jax.block_until_ready(fn(state, jax.random.key(2)))
med, best, _ = time_call(fn, state, jax.random.key(3), repeats=3)
print(json.dumps({"num_envs": n, "devices": devices, "preset": preset, "steps_per_s": steps * n / med}))
"""


def measure(num_envs: int, devices: int, preset: str) -> dict:
    env = dict(os.environ)
    if devices > 1:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}").strip()
    out = subprocess.run([sys.executable, "-c", CHILD, str(num_envs), str(devices), preset], capture_output=True,
                         text=True, env=env, timeout=1800)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", nargs="+", type=int, default=[4096])
    ap.add_argument("--presets", nargs="+", default=["paper"])
    ap.add_argument("--out", default="devices")
    args = ap.parse_args(argv)
    rows = []
    for preset in args.presets:
        for n in args.envs:
            one, two = measure(n, 1, preset), measure(n, 2, preset)
            rows += [one, two]
            print(f"{preset:9s} {n:6d} envs: XLA threads on 1 device {one['steps_per_s']:10,.0f} steps/s, "
                  f"2 host devices {two['steps_per_s']:10,.0f} steps/s")
    faster = max(rows, key=lambda r: r["steps_per_s"])
    print(f"faster: {'2 forced host devices' if faster['devices'] == 2 else 'XLA threading (1 device, the default)'}")
    print(f"wrote {write(args.out, {'rows': rows})}")
    return rows


if __name__ == "__main__":
    main()
