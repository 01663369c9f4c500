"""A PPO sweep as one program against the same runs one after another.

    python -m benchmarks.sweep                      # 3 learning rates x 3 seeds, 64 envs, 100k steps a run
    python -m benchmarks.sweep --sequential-seeds 1  # time one separate run per learning rate, count it 3 times

Trains ``sweep.algo.learning_rate=[...] num_seeds=S`` once, then each of its
members alone (``algo.learning_rate=<lr> seed=<s>``, one seed), in this
process through :func:`jaxfrenet.train.run`, with the same budget and no
validation or evaluation.  Reports environment steps per second of all the
members together, over the whole call (compilation included: every separate
run compiles its own program) and over training alone (the chunks' time),
and writes ``benchmarks/results/<out>.json``.  ``--sequential-seeds K < S``
times K seeds per learning rate and scales the separate runs' totals by S / K
(a learning rate's seeds run the same program on the same budget); the JSON
says so.  Measure on a quiet machine.
"""
from __future__ import annotations

import argparse
import io
import tempfile
import time

from benchmarks._common import write
from jaxfrenet import train as T


def _timed(args: list[str]) -> dict:
    t0 = time.perf_counter()
    summary = T.run(args, out=io.StringIO())
    elapsed = time.perf_counter() - t0
    return {"elapsed_s": elapsed, "compile_s": summary["compile_s"], "train_s": summary["wall_s"],
            "env_steps": summary["env_steps"]}


def _rates(part: dict) -> dict:
    """``part``'s times (s) and env steps, all members together, with its rates over the call and over training."""
    steps = part["env_steps"]
    return {**{k: round(v, 2) for k, v in part.items() if k.endswith("_s")}, "members": part["members"],
            "env_steps": int(steps), "steps_per_s": round(steps / part["elapsed_s"], 1),
            "training_steps_per_s": round(steps / part["train_s"], 1)}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, default=64, help="parallel environments per run")
    p.add_argument("--steps", type=int, default=100_000, help="environment steps per run")
    p.add_argument("--learning-rates", default="1e-4,3e-4,1e-3", help="comma-separated")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--sequential-seeds", type=int, default=0,
                   help="separate runs timed per learning rate (0: all seeds); the totals are scaled to all")
    p.add_argument("--preset", default="paper")
    p.add_argument("--out", default="sweep", help="results file name (benchmarks/results/<out>.json)")
    args = p.parse_args(argv)
    rates = [x.strip() for x in args.learning_rates.split(",") if x.strip()]
    members = len(rates) * args.seeds
    timed_seeds = min(args.sequential_seeds or args.seeds, args.seeds)
    common = ["algo=ppo", f"env.preset={args.preset}", f"num_envs={args.envs}", f"total_timesteps={args.steps}",
              "eval_scenarios=0", "validation_scenarios=0", "progress=false", "tensorboard=false",
              "checkpoint_every_s=3600"]
    with tempfile.TemporaryDirectory() as tmp:
        print(f"one program: {len(rates)} learning rates x {args.seeds} seeds ...", flush=True)
        one = _timed([*common, f"sweep.algo.learning_rate=[{','.join(rates)}]", f"num_seeds={args.seeds}",
                      f"run_dir={tmp}/sweep"])
        one["env_steps"] *= members                # the summary counts one member's steps
        one["members"] = members
        runs = []
        for i, lr in enumerate(rates):
            for s in range(timed_seeds):
                print(f"separate run {len(runs) + 1}/{len(rates) * timed_seeds}: learning_rate={lr} seed={s} ...",
                      flush=True)
                runs.append(_timed([*common, f"algo.learning_rate={lr}", f"seed={s}", f"run_dir={tmp}/run{i}-{s}"]))
    scale = args.seeds / timed_seeds
    sequential = {k: sum(r[k] for r in runs) * scale for k in ("elapsed_s", "compile_s", "train_s", "env_steps")}
    sequential["members"] = members
    result = {"command": {"envs": args.envs, "steps_per_run": args.steps, "learning_rates": rates,
                          "seeds": args.seeds, "preset": args.preset, "algo": "ppo"},
              "one_program": _rates(one), "one_after_another": _rates(sequential),
              "one_after_another_timed": {"runs": len(runs), "seeds_per_learning_rate": timed_seeds,
                                          "totals_scaled_by": scale}}
    a, b = result["one_program"], result["one_after_another"]
    result["speedup"] = round(a["steps_per_s"] / b["steps_per_s"], 2)
    result["training_speedup"] = round(a["training_steps_per_s"] / b["training_steps_per_s"], 2)
    for name, r in (("one program", a), ("one after another", b)):
        print(f"{name:>18}: {r['env_steps']:,} env steps in {r['elapsed_s']:.1f} s ({r['compile_s']:.1f} s "
              f"compiling) = {r['steps_per_s']:,.0f} steps/s; training alone {r['training_steps_per_s']:,.0f} steps/s")
    print(f"speedup {result['speedup']}x (training alone {result['training_speedup']}x)")
    print(f"wrote {write(args.out, result)}")
    return result


if __name__ == "__main__":
    main()
