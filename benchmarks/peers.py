"""jaxfrenet against the other highway simulators, measured in one run.

    python -m benchmarks.peers                                  # the full grids (see --help)
    python -m benchmarks.peers --envs 1 16 256 --threads 1 2 --target-seconds 0.5 --repeats 2

The peers, each at the same traffic (``--vehicles`` other vehicles besides the ego, 20 as in
jaxfrenet's paper preset) and one simulated second per env step, random actions, every
observation consumed:

- ``jaxfrenet``: the paper preset (10 ticks of 0.1 s a step), ``env.step_batch`` (``batch``)
  and ``jax.vmap(env.step)`` (``vmap``), each in a compiled ``lax.scan`` loop
  (:func:`benchmarks.env_throughput.rollout_fn`), at every ``--envs``.
- ``highjax`` (PyPI ``highjax``, pure JAX, gymnax API): ``jax.vmap(env.step)`` in a compiled
  ``lax.scan`` loop, 15 sub-steps of 1/15 s a step, ``n_npcs=--vehicles``.
- ``envpool``: EnvPool's C++ ``Highway-v0`` (``vehicles_count=--vehicles``, 15 Hz simulation,
  1 Hz policy), synchronous ``make_gymnasium`` at each ``num_envs`` x ``num_threads``, stepped from
  a Python loop as its users do.
- ``highway-env``: ``highway-v0`` with ``vehicles_count=--vehicles`` (15 Hz simulation, 1 Hz
  policy), one process, or ``gymnasium.vector.AsyncVectorEnv`` with one process per env.

A peer whose package is missing is reported under ``missing`` with the reason, never guessed; one
that fails at a setting under ``failed`` (and is not tried at larger ones).
Within each batch size every variant's timed runs alternate (A B C A B C ...), so a slow spell
of the machine falls on all alike; each reports the median of ``--repeats`` runs.  A peer's
grid stops growing once its rate falls below half its best so far (it is past its peak and only
gets slower).  ``comparison`` says, at each of jaxfrenet's batch sizes, who is ahead: against
each peer at the same batch size, and against each peer at its best setting.
"""
from __future__ import annotations

import argparse
import functools
import os
import statistics
import time
from importlib import metadata

import jax
import numpy as np

from benchmarks._common import machine, table, write
from benchmarks.env_throughput import _initial_state, rollout_fn
from jaxfrenet import HighwayEnv

PEERS = ("jaxfrenet", "highjax", "envpool", "highway-env")
JAXFRENET_ENVS = tuple(2 ** k for k in range(15))            # 1 .. 16384
PEER_ENVS = {"highjax": tuple(4 ** k for k in range(8)),     # 1 .. 16384
             "envpool": (1, 4, 16, 64, 256, 1024, 4096),
             "highway-env": (1, 2, 4)}
INSTALL = {"highjax": "pip install --no-deps --ignore-requires-python highjax",
           "envpool": "pip install 'envpool>=1.2.5'", "highway-env": "pip install 'highway-env>=1.10,<2'"}


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def available(peer: str) -> str | None:
    """None if ``peer`` can be imported here, else why not (a line for the results' ``missing``)."""
    module = {"jaxfrenet": "jaxfrenet", "highjax": "highjax", "envpool": "envpool",
              "highway-env": "highway_env"}[peer]
    try:
        __import__(module)
    except Exception as e:       # ImportError, or a broken native extension
        return f"{module} cannot be imported ({type(e).__name__}: {e}); install: {INSTALL.get(peer, '')}"
    return None


class Variant:
    """One peer at one setting, built and warmed up; ``timed()`` runs it about ``target_s`` and returns steps/s."""

    def __init__(self, peer: str, api: str, num_envs: int, threads: int | None, vehicles: int,
                 sim_s_per_step: float, timed, compile_s: float = 0.0, **extra):
        self.row = {"peer": peer, "api": api, "num_envs": num_envs, "threads": threads, "vehicles": vehicles,
                    "sim_s_per_step": sim_s_per_step, "compile_s": compile_s, **extra}
        self.timed, self.rates = timed, []

    def result(self) -> dict:
        sps = statistics.median(self.rates)
        # vehicle-seconds count the ego too: (others + 1) vehicles advanced by sim_s_per_step each step
        return {**self.row, "repeats": len(self.rates), "steps_per_s": sps, "steps_per_s_best": max(self.rates),
                "vehicle_s_per_wall_s": sps * self.row["sim_s_per_step"] * (self.row["vehicles"] + 1)}


def _jax_scan(make_run, state, num_envs: int, target_s: float):
    """Compiles ``make_run(steps)`` (a jitted ``run(state, key) -> (state, out)``) with as many steps as
    take about ``target_s``, warms it up; returns (timed, compile seconds, steps per run)."""
    t0 = time.perf_counter()
    probe = make_run(1).lower(state, jax.random.key(0)).compile()
    compile_s = time.perf_counter() - t0
    state = jax.block_until_ready(probe(state, jax.random.key(1)))[0]
    t0 = time.perf_counter()
    state = jax.block_until_ready(probe(state, jax.random.key(2)))[0]
    steps = int(max(1, min(4000, target_s / max(time.perf_counter() - t0, 1e-6))))
    fn = probe
    if steps > 1:
        t0 = time.perf_counter()
        fn = make_run(steps).lower(state, jax.random.key(0)).compile()
        compile_s = time.perf_counter() - t0
        state = jax.block_until_ready(fn(state, jax.random.key(3)))[0]       # warm-up
    box = {"state": state, "i": 10}

    def timed():
        box["i"] += 1
        t0 = time.perf_counter()
        box["state"] = jax.block_until_ready(fn(box["state"], jax.random.key(box["i"])))[0]
        return steps * num_envs / (time.perf_counter() - t0)
    return timed, compile_s, steps


def jaxfrenet_variants(num_envs: int, vehicles: int, target_s: float) -> list[Variant]:
    env = HighwayEnv("paper")
    params = env.default_params
    assert env.max_vehicles == vehicles, f"the paper preset has {env.max_vehicles} vehicles, not {vehicles}"
    out = []
    for api in ("batch", "vmap"):
        state = _initial_state(env, params, num_envs, api)
        timed, compile_s, steps = _jax_scan(lambda s: rollout_fn(env, params, num_envs, s, api), state, num_envs,
                                            target_s)
        out.append(Variant("jaxfrenet", api, num_envs, None, vehicles, env.ticks_per_step * float(params.dt), timed,
                           compile_s, steps=steps, loop="lax.scan"))
    return out


def highjax_variants(num_envs: int, vehicles: int, target_s: float) -> list[Variant]:
    import highjax  # optional peer: imported only when measured
    env, params = highjax.make("highjax-highway-v0", n_npcs=vehicles)
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    reset = jax.vmap(env.reset, in_axes=(0, None))

    def make_run(steps):
        def run(state, key):
            def body(state, k):
                ka, ks = jax.random.split(k)
                action = jax.random.randint(ka, (num_envs,), 0, env.num_actions)
                obs, state, reward, done, info = step(jax.random.split(ks, num_envs), state, action, params)
                return state, (reward.mean(), obs.mean())
            return jax.lax.scan(body, state, jax.random.split(key, steps))
        return jax.jit(run)
    state = jax.jit(lambda k: reset(jax.random.split(k, num_envs), params))(jax.random.key(0))[1]
    timed, compile_s, steps = _jax_scan(make_run, state, num_envs, target_s)
    return [Variant("highjax", "vmap", num_envs, None, vehicles, float(params.seconds_per_t), timed, compile_s,
                    steps=steps, loop="lax.scan", simulation_hz=round(1 / float(params.seconds_per_sub_t)))]


def _python_loop(step, sample, target_s: float):
    """Steps ``step(sample())`` from Python for about ``target_s``; returns steps/s of one env times ``n``."""
    def timed():
        steps, acc, t0 = 0, 0.0, time.perf_counter()
        while True:
            obs = step(sample())
            acc += float(np.asarray(obs).mean())              # the observation consumed
            steps += 1
            dt = time.perf_counter() - t0
            if dt >= target_s:
                return steps / dt
    return timed


def envpool_variants(num_envs: int, vehicles: int, target_s: float, threads: list[int]) -> list[Variant]:
    import envpool  # optional peer
    out = []
    for t in threads:
        if t > num_envs:                             # a thread beyond one per env has nothing to step
            continue
        env = envpool.make_gymnasium("Highway-v0", num_envs=num_envs, num_threads=t, vehicles_count=vehicles,
                                     seed=0)
        cfg = env.spec.config
        env.reset()
        rng = np.random.default_rng(0)
        loop = _python_loop(lambda a, env=env: env.step(a)[0], lambda: rng.integers(0, 5, num_envs), target_s)
        loop()                                       # warm-up
        out.append(Variant("envpool", "make_gymnasium", num_envs, t, vehicles, 1.0 / cfg.policy_frequency,
                           lambda loop=loop: loop() * num_envs, loop="python", simulation_hz=cfg.simulation_frequency,
                           _close=env.close))
    return out


def _make_highway_env(name: str, config: dict):
    """One highway-env environment; at module level so a spawned vector-env worker can unpickle it, and
    importing ``highway_env`` there registers its environments in that process."""
    import gymnasium as gym
    import highway_env  # noqa: F401                 (optional peer; importing registers its environments)
    return gym.make(name, config=config)


def highway_env_variants(num_envs: int, vehicles: int, target_s: float) -> list[Variant]:
    """``highway-v0`` at 15 Hz (as HighJax and EnvPool simulate), and at one env also ``highway-fast-v0``,
    highway-env's own fast setting (5 Hz simulation, 3 lanes)."""
    import gymnasium as gym  # optional peer, as is highway_env (in _make_highway_env)
    out = []
    for name, hz in (("highway-v0", 15), ("highway-fast-v0", 5))[:2 if num_envs == 1 else 1]:
        config = {"vehicles_count": vehicles, "simulation_frequency": hz, "policy_frequency": 1}
        if num_envs == 1:
            env = _make_highway_env(name, config)
        else:                                        # spawned, not forked: this process runs JAX's threads
            env = gym.vector.AsyncVectorEnv([functools.partial(_make_highway_env, name, config)] * num_envs,
                                            context="spawn")
        env.reset(seed=0)

        def step(a, env=env):
            obs, _, terminated, truncated, _ = env.step(a)
            if num_envs == 1 and (terminated or truncated):
                obs, _ = env.reset()
            return obs
        loop = _python_loop(step, env.action_space.sample, target_s)
        loop()                                       # warm-up
        out.append(Variant("highway-env", name if num_envs == 1 else f"{name} AsyncVectorEnv", num_envs, num_envs,
                           vehicles, 1.0, lambda loop=loop: loop() * num_envs, loop="python", simulation_hz=hz,
                           _close=env.close))
    return out


def _best(rows, peer):
    mine = [r for r in rows if r["peer"] == peer]
    return max(mine, key=lambda r: r["steps_per_s"]) if mine else None


def compare(rows: list[dict]) -> list[dict]:
    """At each of jaxfrenet's batch sizes: its faster API against each peer at that batch size (its best
    thread count) and against each peer's best setting; ``ratio`` = jaxfrenet / peer (> 1: jaxfrenet ahead)."""
    out = []
    for n in sorted({r["num_envs"] for r in rows if r["peer"] == "jaxfrenet"}):
        at_n = [r for r in rows if r["num_envs"] == n]
        ours = _best(at_n, "jaxfrenet")
        entry = {"num_envs": n, "jaxfrenet_api": ours["api"], "jaxfrenet_steps_per_s": ours["steps_per_s"],
                 "jaxfrenet_vehicle_s_per_wall_s": ours["vehicle_s_per_wall_s"], "same_batch": {}, "peer_best": {}}
        for peer in sorted({r["peer"] for r in rows} - {"jaxfrenet"}):
            for key, theirs in (("same_batch", _best(at_n, peer)), ("peer_best", _best(rows, peer))):
                if theirs is None:
                    continue
                ratio = ours["steps_per_s"] / theirs["steps_per_s"]
                entry[key][peer] = {
                    "num_envs": theirs["num_envs"], "threads": theirs["threads"], "steps_per_s": theirs["steps_per_s"],
                    "ratio": ratio, "vehicle_s_ratio": ours["vehicle_s_per_wall_s"] / theirs["vehicle_s_per_wall_s"],
                    "ahead": "jaxfrenet" if ratio >= 1 else peer}
        out.append(entry)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--peers", nargs="+", default=list(PEERS), choices=PEERS)
    ap.add_argument("--envs", nargs="+", type=int, default=list(JAXFRENET_ENVS),
                    help="jaxfrenet's batch sizes; each peer measures those of its own grid that fall within them")
    ap.add_argument("--threads", nargs="+", type=int, default=None,
                    help="EnvPool's thread counts (default: powers of 2 up to the cores)")
    ap.add_argument("--vehicles", type=int, default=20, help="other vehicles besides the ego")
    ap.add_argument("--target-seconds", type=float, default=1.0, help="length of one timed run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="peers")
    args = ap.parse_args(argv)
    cores = os.cpu_count() or 1
    threads = args.threads or [t for t in (1, 2, 4, 8, 16, 32) if t <= cores]
    missing = {p: why for p in args.peers if (why := available(p))}
    if "jaxfrenet" in missing:
        raise SystemExit(missing["jaxfrenet"])
    grids = {"jaxfrenet": sorted(args.envs),
             **{p: [n for n in PEER_ENVS[p] if n <= max(args.envs)] for p in args.peers if p != "jaxfrenet"}}
    factories = {"jaxfrenet": lambda n: jaxfrenet_variants(n, args.vehicles, args.target_seconds),
                 "highjax": lambda n: highjax_variants(n, args.vehicles, args.target_seconds),
                 "envpool": lambda n: envpool_variants(n, args.vehicles, args.target_seconds, threads),
                 "highway-env": lambda n: highway_env_variants(n, args.vehicles, args.target_seconds)}
    measured = [p for p in args.peers if p not in missing]
    stopped, rows, best, failed = set(), [], {}, {}
    for n in sorted(set().union(*(grids[p] for p in measured))):
        variants = []
        for p in measured:
            if n in grids[p] and p not in stopped:
                try:
                    variants += factories[p](n)
                except Exception as e:            # a peer that breaks at one setting is reported, not fatal
                    if p == "jaxfrenet":
                        raise
                    failed[f"{p} at {n} envs"] = f"{type(e).__name__}: {e}"
                    print(f"{n:6d} envs  {p:11s} failed: {failed[f'{p} at {n} envs']}", flush=True)
                    stopped.add(p)
        for _ in range(args.repeats):                # alternate: A B C A B C ...
            for v in variants:
                v.rates.append(v.timed())
        for v in variants:
            r = v.result()
            close = r.pop("_close", None)
            if close:
                close()
            rows.append(r)
            print(f"{n:6d} envs  {r['peer']:11s} {r['api']:15s} threads {r['threads'] or '-':>2}: "
                  f"{r['steps_per_s']:12,.0f} env steps/s  {r['vehicle_s_per_wall_s']:14,.0f} vehicle-s/s", flush=True)
        for p in {v.row["peer"] for v in variants} - {"jaxfrenet"}:
            rate = max(r["steps_per_s"] for r in rows if r["peer"] == p and r["num_envs"] == n)
            best[p] = max(best.get(p, 0.0), rate)
            if rate < 0.5 * best[p]:
                stopped.add(p)
    comparison = compare(rows)
    versions = {p: _version(d) for p, d in (("jaxfrenet", "jaxfrenet"), ("highjax", "highjax"),
                                            ("envpool", "envpool"), ("highway-env", "highway-env"),
                                            ("gymnasium", "gymnasium"))}
    settings = {"vehicles": args.vehicles, "sim_s_per_step": 1.0, "target_seconds": args.target_seconds,
                "repeats": args.repeats, "envs": sorted(args.envs), "threads": threads}
    path = write(args.out, {"settings": settings, "versions": versions, "missing": missing, "failed": failed,
                            "rows": rows,
                            "best": {p: _best(rows, p) for p in measured}, "comparison": comparison})
    m = machine()
    print(f"\nMachine: {m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['backend']}); versions {versions}")
    for p, why in missing.items():
        print(f"missing {p}: {why}")
    print(table([{**_best(rows, p), "threads_shown": _best(rows, p)["threads"] or "XLA's"} for p in measured],
                [("peer", "peer", ""), ("api", "api", ""), ("num_envs", "envs", "d"), ("threads_shown", "threads", ""),
                 ("steps_per_s", "env steps/s", ",.0f"), ("vehicle_s_per_wall_s", "vehicle-s / wall s", ",.0f")]))
    print(f"\nwrote {path}")
    return {"rows": rows, "missing": missing, "comparison": comparison}


if __name__ == "__main__":
    main()
