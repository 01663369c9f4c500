"""The paper's "best MA100" statistic, taken on a trained agent's own episodes.

    python -m benchmarks.ma100 benchmarks/results/learning/dqn-reference \
        benchmarks/results/learning/trpo-reference

The paper's logs report the maximum of a 100-episode moving average of the
training returns over a whole run (13,653 episodes for its TRPO).  That is an
extreme value: the larger the spread of the returns and the more windows, the
further it sits above the mean.  This script plays a run's final policy on
fresh random scenarios -- the deterministic evaluation policy, and the
exploring one that made its training episodes (as the paper's logged episodes
were) -- collects ``--episodes`` returns of each,
and reports the same maximum over shuffled orders (the episodes are i.i.d.,
but the order in which a synchronised batch finishes them is not: fast
episodes finish first), beside the mean and standard deviation.

A DQN or DDPG run's ``summary.json`` holds the statistic taken on its own
training episodes, as the paper's logs take it (``training_ma100``; see
:func:`jaxfrenet.training.runlog.episode_moving_average`).
"""
from __future__ import annotations

import argparse
import itertools

import jax
import numpy as np

from benchmarks._common import write
from jaxfrenet.evaluate import evaluate_policy
from jaxfrenet.runs import load_agent

WINDOW = 100
POLICIES = ("deterministic", "exploring")


def episode_returns(run_dir: str, episodes: int, num_envs: int = 1024, seed: int = 12345,
                    exploring: bool = False):
    """At least ``episodes`` returns of the run's policy, and their lengths (steps).

    Each batch of ``num_envs`` fresh random scenarios is scored on its first
    episode (``evaluate_policy``): it always ends by ``max_steps``, so none is
    cut off and short episodes are not favoured.
    """
    policy, env, params, _ = load_agent(run_dir, deterministic=not exploring)
    reset = jax.jit(lambda k: env.reset_batch(k, params, num_envs)[1])
    returns, lengths = [], []
    key = jax.random.key(seed)
    while sum(r.size for r in returns) < episodes:
        key, k_reset, k_run = jax.random.split(key, 3)
        scores = evaluate_policy(env, params, policy, state=reset(k_reset), key=k_run)
        if not scores["done"].all():
            raise RuntimeError("an episode outlived max_steps: the truncation did not fire")
        returns.append(scores["episode_return"])
        lengths.append(scores["episode_length"])
    return np.concatenate(returns), np.concatenate(lengths)


def best_moving_average(returns: np.ndarray, episodes: int, shuffles: int, seed: int = 0) -> np.ndarray:
    """Max of the WINDOW-episode moving average over ``episodes`` shuffled returns, per shuffle."""
    rng = np.random.default_rng(seed)
    kernel = np.ones(WINDOW) / WINDOW
    return np.asarray([np.convolve(rng.permutation(returns)[:episodes], kernel, "valid").max()
                       for _ in range(shuffles)])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dirs", nargs="+", metavar="run_dir", help="one row of the JSON each")
    ap.add_argument("--episodes", type=int, default=13653, help="the paper's TRPO run had 13,653")
    ap.add_argument("--shuffles", type=int, default=20)
    ap.add_argument("--policies", nargs="+", choices=POLICIES, default=list(POLICIES),
                    help="deterministic: the evaluation policy; exploring: the one that made the training "
                         "episodes (Gaussian samples, DDPG's action noise, DQN's final epsilon)")
    ap.add_argument("--out", default="ma100")
    args = ap.parse_args(argv)
    if args.episodes < WINDOW:
        raise SystemExit(f"--episodes must be at least {WINDOW}, got {args.episodes}")
    rows = []
    for run_dir, policy in itertools.product(args.run_dirs, args.policies):
        returns, lengths = episode_returns(run_dir, args.episodes, exploring=policy == "exploring")
        best = best_moving_average(returns, args.episodes, args.shuffles)
        row = {"run_dir": run_dir, "policy": policy,
               "episodes": args.episodes, "collected": int(returns.size),
               "mean_return": float(returns.mean()), "std_return": float(returns.std()),
               "mean_length": float(lengths.mean()), "best_ma100_median": float(np.median(best)),
               "best_ma100_min": float(best.min()), "best_ma100_max": float(best.max()),
               "shuffles": args.shuffles}
        print(f"{run_dir} ({row['policy']}): {returns.size} episodes, mean return {row['mean_return']:.1f} "
              f"(std {row['std_return']:.1f}, {row['mean_length']:.1f} steps); best MA{WINDOW} over "
              f"{args.episodes} shuffled episodes: median {row['best_ma100_median']:.1f} (range "
              f"{row['best_ma100_min']:.1f}-{row['best_ma100_max']:.1f} over {args.shuffles} shuffles)",
              flush=True)
        rows.append(row)
    print("wrote", write(args.out, {"rows": rows}))


if __name__ == "__main__":
    main()
