"""highway-env (the NumPy/Python simulator users would otherwise pick), timed in this process.

    python -m benchmarks.highway_env_speed --seconds 10

Random actions, one process; both ``highway-v0`` (50 vehicles, 15 Hz) and
``highway-fast-v0`` (20 vehicles, 5 Hz) decide once per simulated second, as
jaxfrenet's paper preset does.  Needs the ``bench`` extra (``highway-env``).
"""
from __future__ import annotations

import argparse
import time

from benchmarks._common import write

ENVS = ("highway-fast-v0", "highway-v0")


def measure(name: str, seconds: float) -> dict:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)
    env = gym.make(name)
    cfg = env.unwrapped.config
    env.reset(seed=0)
    env.step(env.action_space.sample())              # warm-up
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
        if terminated or truncated:
            env.reset()
    dt = time.perf_counter() - t0
    sim_s_per_step = 1.0 / cfg["policy_frequency"]
    return {"env": name, "steps_per_s": steps / dt, "steps": steps, "seconds": dt,
            "vehicles": cfg["vehicles_count"], "simulation_hz": cfg["simulation_frequency"],
            "policy_hz": cfg["policy_frequency"], "sim_s_per_wall_s": steps / dt * sim_s_per_step}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--out", default="highway_env")
    args = ap.parse_args(argv)
    try:
        import highway_env  # noqa: F401
    except ImportError:
        raise SystemExit("highway-env is not installed: pip install 'jaxfrenet[bench]'") from None
    rows = [measure(n, args.seconds) for n in ENVS]
    for r in rows:
        print(f"{r['env']:16s} {r['steps_per_s']:8.1f} steps/s ({r['vehicles']} vehicles, "
              f"{r['simulation_hz']} Hz simulation, {r['policy_hz']} Hz policy)")
    print(f"wrote {write(args.out, {'rows': rows})}")
    return rows


if __name__ == "__main__":
    main()
