"""The Gymnasium vector env against the core env, both stepped from a Python loop.

    python -m benchmarks.gym_vector                      # 64, 512 and 4096 envs, paper preset
    python -m benchmarks.gym_vector --envs 64 --steps 200

``gym.make_vec("jaxfrenet/Highway-v0", num_envs=N)`` (a ``HighwayVectorEnv``, under
Gymnasium's ``RecordEpisodeStatistics``) is stepped with NumPy actions, as a Gymnasium user
steps it.  The core env is stepped the same way: ``jax.jit(env.step_batch)`` once per step from
Python, with the observation, reward and done flags brought to NumPy each step, which is the
least any Python loop over the raw env does.  The actions are drawn before the timed loop.
"""
from __future__ import annotations

import argparse
import time

import gymnasium as gym
import jax
import numpy as np
from gymnasium.wrappers.vector import RecordEpisodeStatistics

import jaxfrenet.wrappers.gymnasium  # noqa: F401  (registers jaxfrenet/Highway-v0)
from benchmarks._common import machine, table, write
from jaxfrenet import HighwayEnv


def _actions(num_envs: int, steps: int, shape) -> np.ndarray:
    return np.random.default_rng(0).uniform(-1.0, 1.0, (steps, num_envs, *shape)).astype(np.float32)


def core_loop(preset: str, num_envs: int, steps: int) -> float:
    """Env steps/s of a jitted ``step_batch`` called from Python, its outputs fetched every step."""
    env = HighwayEnv(preset)
    params = env.default_params
    _, state = env.reset_batch(jax.random.key(0), params, num_envs)

    @jax.jit
    def step(key, state, action):
        key, k_step = jax.random.split(key)
        obs, state, reward, terminated, truncated, _ = env.step_batch(k_step, state, action, params)
        return key, state, (obs, reward, terminated, truncated)

    actions = _actions(num_envs, steps + 5, env.action_shape)
    key = jax.random.key(1)
    for t in range(5):                                              # compile and warm up
        key, state, out = step(key, state, actions[t])
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for t in range(5, steps + 5):
        key, state, out = step(key, state, actions[t])
        jax.device_get(out)
    return steps * num_envs / (time.perf_counter() - t0)


def vector_loop(preset: str, num_envs: int, steps: int) -> tuple[float, str]:
    """Env steps/s of ``gym.make_vec`` under ``RecordEpisodeStatistics``; also the class it built."""
    venv = gym.make_vec("jaxfrenet/Highway-v0", num_envs=num_envs, preset=preset)
    kind = type(venv).__name__
    venv = RecordEpisodeStatistics(venv)
    venv.reset(seed=0)
    actions = _actions(num_envs, steps + 5, venv.single_action_space.shape)
    for t in range(5):
        venv.step(actions[t])
    t0 = time.perf_counter()
    for t in range(5, steps + 5):
        venv.step(actions[t])
    sps = steps * num_envs / (time.perf_counter() - t0)
    venv.close()
    return sps, kind


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", nargs="+", type=int, default=[64, 512, 4096])
    ap.add_argument("--steps", type=int, default=300, help="timed steps per measurement")
    ap.add_argument("--preset", default="paper", choices=["paper", "reference"])
    ap.add_argument("--repeats", type=int, default=3, help="alternating repeats; the median is reported")
    ap.add_argument("--out", default="gym_vector")
    args = ap.parse_args(argv)
    rows = []
    for n in args.envs:
        core, vec, kind = [], [], ""
        for _ in range(args.repeats):                 # alternate, so a slow spell falls on both
            core.append(core_loop(args.preset, n, args.steps))
            sps, kind = vector_loop(args.preset, n, args.steps)
            vec.append(sps)
        row = {"preset": args.preset, "num_envs": n, "steps": args.steps, "vector_env": kind,
               "core_steps_per_s": float(np.median(core)), "vector_steps_per_s": float(np.median(vec))}
        row["ratio"] = row["vector_steps_per_s"] / row["core_steps_per_s"]
        rows.append(row)
        print(f"{n:6d} envs: core {row['core_steps_per_s']:10,.0f}  {kind} {row['vector_steps_per_s']:10,.0f} "
              f"steps/s  ({row['ratio']:.2f})", flush=True)
    path = write(args.out, {"rows": rows})
    m = machine()
    print(f"\nMachine: {m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['backend']})\n")
    print(table(rows, [("num_envs", "envs", "d"), ("core_steps_per_s", "core env, Python loop", ",.0f"),
                       ("vector_steps_per_s", "gym.make_vec + RecordEpisodeStatistics", ",.0f"),
                       ("ratio", "ratio", ".2f")]))
    print(f"\nwrote {path}")
    return rows


if __name__ == "__main__":
    main()
