"""Environment steps per second against the number of parallel environments.

    python -m benchmarks.env_throughput                # both presets, 1 .. 16384 envs
    python -m benchmarks.env_throughput --envs 4096 --presets paper
    python -m benchmarks.env_throughput --apis batch vmap --envs 4096   # the gymnax path beside
    python -m benchmarks.env_throughput --realism ideal realistic --envs 4096 --presets paper

``--apis``: ``batch`` steps with ``env.step_batch`` (one key per step); ``vmap``
steps with ``jax.vmap(env.step)`` and one key per environment, as PureJaxRL,
Stoix and rejax write it; ``gymnax`` the same through the gymnax adapter
(:mod:`jaxfrenet.wrappers.gymnax`).  ``--realism`` measures each realism setting
(``ideal``; ``realistic``: the tracked ego, MOBIL traffic, cut-ins, sensor lag).  Random
actions are drawn inside the compiled loop, and the loop consumes each observation (as a
learner does; XLA would drop unused ones); compile time is measured apart from run time.
Reports the median of ``--repeats`` runs (and the best).
"""
from __future__ import annotations

import argparse
import itertools
import statistics

import jax

import jaxfrenet.wrappers.gymnax as jfx
from benchmarks._common import compile_timed, machine, table, time_call, write
from jaxfrenet import HighwayEnv
from jaxfrenet.env.highway import LEADER_SEARCHES, REALISM

DEFAULT_ENVS = (1, 64, 512, 4096, 16384)


APIS = ("batch", "vmap", "gymnax")


def rollout_fn(env, params, num_envs: int, steps: int, api: str = "batch"):
    vmapped = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    gymnax_step = jax.vmap(jfx.GymnaxHighway(env).step, in_axes=(0, 0, 0, None))

    def run(state, key):
        def body(state, k):
            ka, ks = jax.random.split(k)
            action = env.action_space.sample(ka, (num_envs,))
            if api == "vmap":
                obs, state, reward, terminated, truncated, info = vmapped(
                    jax.random.split(ks, num_envs), state, action, params)
            elif api == "gymnax":
                obs, state, reward, done, info = gymnax_step(jax.random.split(ks, num_envs), state, action, params)
            else:
                obs, state, reward, terminated, truncated, info = env.step_batch(ks, state, action, params)
            # Consume the observation as a learner would: otherwise XLA drops its
            # computation from the loop (measured: 157k instead of 97k steps/s).
            return state, (reward.mean(), obs.mean())
        return jax.lax.scan(body, state, jax.random.split(key, steps))
    return jax.jit(run)


def _initial_state(env, params, num_envs: int, api: str):
    if api in ("vmap", "gymnax"):        # the state as jax.vmap(env.reset) returns it: batch-leading
        reset = jax.vmap(env.reset, in_axes=(0, None))
        return jax.jit(lambda k: reset(jax.random.split(k, num_envs), params))(jax.random.key(0))[1]
    return jax.jit(lambda k: env.reset_batch(k, params, num_envs))(jax.random.key(0))[1]


def measure(preset: str, num_envs: int, action_mode: str = "continuous", target_s: float = 1.0,
            repeats: int = 3, apis: tuple[str, ...] = ("batch",), realisms: tuple[str, ...] = ("ideal",),
            leader_searches: tuple[str, ...] = ("auto",)) -> list[dict]:
    """One row per API, realism setting and leader search (``auto``: the setting's own; the ideal
    setting's traffic keeps its lanes and needs none: it is measured once).  Their timed runs
    alternate (A B A B ...), so that a slow spell of the machine falls on all of them alike and
    their ratio stays fair."""
    settings = [(r, ls) for r in realisms for ls in (leader_searches if r != "ideal" else leader_searches[:1])]
    envs = {(r, ls): HighwayEnv(preset, action_mode=action_mode, realism=r, leader_search=None if ls == "auto" else ls)
            for r, ls in settings}
    variants = [(setting, api) for setting in settings for api in apis]
    states = {(r, api): _initial_state(envs[r], envs[r].default_params, num_envs, api) for r, api in variants}
    # Size the loop from a short probe of the first variant so each of its timed runs takes about target_s.
    probe_steps = 4
    first = variants[0]
    env0 = envs[first[0]]
    probe, _ = compile_timed(rollout_fn(env0, env0.default_params, num_envs, probe_steps, first[1]), states[first],
                             jax.random.key(1))
    jax.block_until_ready(probe(states[first], jax.random.key(1)))
    t_probe, _, _ = time_call(probe, states[first], jax.random.key(2), repeats=2)
    steps = int(max(8, min(4000, target_s / max(t_probe / probe_steps, 1e-6))))
    fns, compile_s, times = {}, {}, {v: [] for v in variants}
    for v in variants:
        env = envs[v[0]]
        fns[v], compile_s[v] = compile_timed(rollout_fn(env, env.default_params, num_envs, steps, v[1]), states[v],
                                             jax.random.key(3))
        states[v], _ = jax.block_until_ready(fns[v](states[v], jax.random.key(4)))    # warm-up
    for r in range(repeats):
        for v in variants:
            t, _, _ = time_call(fns[v], states[v], jax.random.key(5 + r), repeats=1)
            times[v].append(t)
    rows = []
    for v in variants:
        (realism, _), api = v
        env, params = envs[v[0]], envs[v[0]].default_params
        leader_search = env.options.leader_search
        med, best = statistics.median(times[v]), min(times[v])
        sps = steps * num_envs / med
        rows.append({
            "preset": preset, "api": api, "realism": realism, "leader_search": leader_search,
            "action_mode": action_mode, "num_envs": num_envs,
            "steps": steps,
            "ticks_per_step": env.ticks_per_step, "max_vehicles": env.max_vehicles,
            "compile_s": compile_s[v], "run_s_median": med, "run_s_best": best,
            "steps_per_s": sps, "steps_per_s_best": steps * num_envs / best,
            "sim_s_per_wall_s": sps * env.ticks_per_step * float(params.dt),
        })
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["paper", "reference"], choices=["paper", "reference"])
    ap.add_argument("--envs", nargs="+", type=int, default=list(DEFAULT_ENVS))
    ap.add_argument("--action-mode", default="continuous", choices=["continuous", "discrete"])
    ap.add_argument("--target-seconds", type=float, default=1.0, help="length of one timed run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--apis", nargs="+", default=["batch"], choices=APIS)
    ap.add_argument("--realism", nargs="+", default=["ideal"], choices=list(REALISM))
    ap.add_argument("--leader-search", nargs="+", default=["auto"], choices=["auto", *LEADER_SEARCHES],
                    help="the traffic's leader searches to measure in the settings with lane changes "
                         "(auto: each setting's own)")
    ap.add_argument("--out", default="env_throughput")
    args = ap.parse_args(argv)
    rows = []
    for preset, n in itertools.product(args.presets, args.envs):
        for row in measure(preset, n, args.action_mode, args.target_seconds, args.repeats, tuple(args.apis),
                           tuple(args.realism), tuple(args.leader_search)):
            rows.append(row)
            print(f"{preset:9s} {row['api']:5s} {row['realism']:9s} {row['leader_search']:10s} {n:6d} envs: "
                  f"{row['steps_per_s']:12,.0f} steps/s "
                  f"(best {row['steps_per_s_best']:,.0f}; compile {row['compile_s']:.1f} s)", flush=True)
    path = write(args.out, {"rows": rows})
    m = machine()
    print(f"\nMachine: {m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['backend']})\n")
    print(table(rows, [("preset", "preset", ""), ("api", "api", ""), ("realism", "realism", ""),
                       ("leader_search", "leader search", ""),
                       ("num_envs", "envs", "d"),
                       ("steps_per_s", "env steps/s", ",.0f"),
                       ("sim_s_per_wall_s", "simulated s / wall s", ",.0f"),
                       ("compile_s", "compile s", ".1f")]))
    print(f"\nwrote {path}")
    return rows


if __name__ == "__main__":
    main()
