"""How high a return the reference preset allows: a lookahead oracle with the simulator as its model.

    python -m benchmarks.lookahead_oracle                 # horizon 4, greedy base policy
    python -m benchmarks.lookahead_oracle --horizons 0 2 4 --bases keep greedy

The reference preset has no perception noise and its traffic follows the IDM,
so the simulator predicts the future exactly.  At every RL step the oracle
tries each lane command (right, keep, left) on a copy of the state, follows it
with ``horizon`` steps of a base policy, and takes the command whose simulated
return is highest.  Base policies: ``keep`` (never change lanes) and
``greedy`` (move to the adjacent lane whose nearest vehicle ahead is farthest,
when it beats the current lane by 5 m and nobody is alongside).  Horizon 0 runs
the base policy alone.  Each env's first episode is scored (``evaluate_policy``:
it always ends by ``max_steps``, so none is cut off and short episodes are not
favoured).

This is not a learner: it reads the true state and plans with the true model.
It bounds from below what a policy can reach, beside the learners' returns in
``learning.json`` and the paper's logged MA100 returns.
"""
from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import machine, table, write
from jaxfrenet import HighwayEnv
from jaxfrenet.evaluate import evaluate_policy
from jaxfrenet.sim import road as road_lib

COMMANDS = (-1.0, 0.0, 1.0)          # right, keep, left (the code's 1-D lateral action)


def base_policy(env: HighwayEnv, name: str, along: float = 8.0, advantage: float = 5.0):
    lanes = env.lanes

    def keep(state):
        return jnp.zeros((state.step.shape[-1], 1), jnp.float32)

    def greedy(state):
        ego, traffic = state.ego, state.traffic
        ds = road_lib.delta_s(env.road, ego.s, traffic.s)               # [N, B]
        lane = lanes.index(traffic.d)

        def free_ahead(target):
            ahead = traffic.active & (lane == target) & (ds > 0.0)
            return jnp.min(jnp.where(ahead, ds, 1e4), axis=0)

        def reachable(target):
            side = traffic.active & (lane == target) & (jnp.abs(ds) < along)
            return (target >= lanes.min_index) & (target <= lanes.max_index) & ~jnp.any(side, axis=0)

        here = free_ahead(ego.target_lane)
        left, right = ego.target_lane + 1, ego.target_lane - 1
        f_left = jnp.where(reachable(left), free_ahead(left), -1.0)
        f_right = jnp.where(reachable(right), free_ahead(right), -1.0)
        go_left = (f_left > here + advantage) & (f_left >= f_right)
        go_right = (f_right > here + advantage) & ~go_left
        return jnp.where(go_left, 1.0, jnp.where(go_right, -1.0, 0.0))[:, None]

    return {"keep": keep, "greedy": greedy}[name]


def make_run(env: HighwayEnv, params, num_envs: int, horizon: int, base: str):
    follow = base_policy(env, base)

    def simulated_return(state, command, key):
        _, state, reward, terminated, truncated, _ = env.step_env_batch(
            key, state, jnp.full((num_envs, 1), command, jnp.float32), params)

        def body(carry, k):
            state, total, done = carry
            _, state, reward, terminated, truncated, _ = env.step_env_batch(k, state, follow(state), params)
            return (state, total + jnp.where(done, 0.0, reward), done | terminated | truncated), None

        carry = (state, reward, terminated | truncated)
        (_, total, _), _ = jax.lax.scan(body, carry, jax.random.split(key, horizon))
        return total

    def act(state, key):
        if horizon == 0:
            return follow(state)
        values = jnp.stack([simulated_return(state, c, key) for c in COMMANDS])
        return (jnp.argmax(values, axis=0).astype(jnp.float32) - 1.0)[:, None]

    def run(key):
        state = jax.jit(lambda k: env.reset_batch(k, params, num_envs)[1])(key)
        # A step's key only seeds perception noise (none in this preset) and
        # auto-resets (none within the first episode), so the lookahead is exact
        # whatever keys it uses.
        scores = evaluate_policy(env, params, lambda s, obs, k: act(s, k), state=state, key=key)
        return scores["done"], scores["episode_return"], scores["success"]

    return run


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizons", nargs="+", type=int, default=[0, 4])
    ap.add_argument("--bases", nargs="+", default=["keep", "greedy"], choices=["keep", "greedy"])
    ap.add_argument("--envs", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="lookahead_oracle")
    args = ap.parse_args(argv)
    if min(args.horizons) < 0:
        raise SystemExit(f"--horizons must be >= 0, got {args.horizons}")
    env = HighwayEnv("reference")
    params = env.default_params
    rows = []
    for base in args.bases:
        for horizon in args.horizons:
            done, ret, success = map(np.asarray, make_run(env, params, args.envs, horizon, base)(
                jax.random.key(args.seed)))
            if not done.all():
                raise RuntimeError("an episode outlived max_steps: the truncation did not fire")
            rows.append({"base": base, "horizon": horizon, "episodes": int(done.size),
                         "mean_return": float(ret.mean()), "std_return": float(ret.std()),
                         "success_rate": float(success.mean())})
            print(f"base {base:6s} horizon {horizon}: mean return {ret.mean():6.1f} "
                  f"(std {ret.std():.1f}), success {success.mean():.1%}", flush=True)
    path = write(args.out, {"preset": "reference", "rows": rows})
    m = machine()
    print(f"\nMachine: {m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['backend']})\n")
    print(table(rows, [("base", "base policy", ""), ("horizon", "lookahead steps", "d"),
                       ("mean_return", "mean return", ".1f"), ("success_rate", "success", ".1%")]))
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
