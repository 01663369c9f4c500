"""Lattice-planner throughput: candidate trajectories per second.

    python -m benchmarks.planner_throughput                  # 4096 envs x 45 candidates, 20 vehicles
    python -m benchmarks.planner_throughput --envs 256 1024 4096 16384

Each candidate is a quartic s(t) and a quintic d(t), evaluated on 20 samples
over 6 s with the full cost, the speed/acceleration bounds (closed form),
curvature, and collision checks against 20 predicted vehicles.  The same work
is timed as a per-candidate NumPy loop (vectorised over time and vehicles,
looping over candidates) on a subset of environments, in the same run.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import compile_timed, machine, table, time_call, write
from jaxfrenet.sim.planner import LatticeGrid, LatticeParams, candidate_grid, plan
from jaxfrenet.sim.road import Lanes

LANES = Lanes()
P = LatticeParams()
GRID = LatticeGrid()
N_VEHICLES = 20


def scene(num_envs: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    f = lambda x: np.asarray(x, np.float32)
    lane = rng.integers(-1, 3, (N_VEHICLES, num_envs))
    others = (f(rng.uniform(-60, 150, (N_VEHICLES, num_envs))), f(lane * 3.5),
              f(rng.uniform(5, 14, (N_VEHICLES, num_envs))), f(rng.choice([4.8, 5.5, 10.0], (N_VEHICLES, num_envs))),
              f(np.full((N_VEHICLES, num_envs), 2.0)), np.ones((N_VEHICLES, num_envs), bool))
    ego_lane = rng.integers(-1, 3, num_envs)
    ego = (f(rng.uniform(8, 15, num_envs)), f(rng.normal(0, 0.3, num_envs)), f(ego_lane * 3.5),
           f(np.zeros(num_envs)), f(np.zeros(num_envs)))
    return ego, others, ego_lane, f(np.full(num_envs, 13.89))


def jax_planner(num_envs: int, repeats: int = 3):
    ego, others, lane, v_target = scene(num_envs)
    fn = jax.jit(lambda e, o, vt, tl: plan(*e, vt, tl, o, 5.0, 2.0, LANES, P, GRID))
    args = (tuple(map(jnp.asarray, ego)), tuple(map(jnp.asarray, others)), jnp.asarray(v_target), jnp.asarray(lane))
    compiled, compile_s = compile_timed(fn, *args)
    jax.block_until_ready(compiled(*args))
    # Repeat inside one call so the timing is not dominated by dispatch at small sizes.
    reps = max(1, int(2e6 // (num_envs * GRID.num_candidates)))
    loop = jax.jit(lambda e, o, vt, tl: jax.lax.fori_loop(
        0, reps, lambda i, acc: acc + plan(*e, vt + 1e-6 * i, tl, o, 5.0, 2.0, LANES, P, GRID).cost.sum(), 0.0))
    loop_c, _ = compile_timed(loop, *args)
    jax.block_until_ready(loop_c(*args))
    med, best, _ = time_call(loop_c, *args, repeats=repeats)
    return num_envs * GRID.num_candidates * reps / med, compile_s


def numpy_candidate(v, a, d, dd, ddd, v_f, d_f, t_f, v_t, d_t, others, t):
    """One candidate, NumPy: the same cost, constraints and collision test as the planner."""
    T = t_f
    lon = np.linalg.solve([[3 * T**2, 4 * T**3], [6 * T, 12 * T**2]], [v_f - v - a * T, -a])
    c_lon = np.array([0.0, v, a / 2, lon[0], lon[1]])
    M = np.array([[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4], [6 * T, 12 * T**2, 20 * T**3]])
    c_lat = np.concatenate([[d, dd, ddd / 2], np.linalg.solve(M, [d_f - d - dd * T - ddd / 2 * T**2,
                                                                   -dd - ddd * T, -ddd])])
    tau = np.minimum(t, T)
    inside = t <= T
    pl, pd = np.polynomial.Polynomial(c_lon), np.polynomial.Polynomial(c_lat)
    s = pl(tau) + np.where(inside, 0.0, pl.deriv(1)(T) * (t - T))
    sd, sdd, sddd = pl.deriv(1)(tau), np.where(inside, pl.deriv(2)(tau), 0), np.where(inside, pl.deriv(3)(tau), 0)
    dp, dv = pd(tau), np.where(inside, pd.deriv(1)(tau), 0)
    ddv, dddv = np.where(inside, pd.deriv(2)(tau), 0), np.where(inside, pd.deriv(3)(tau), 0)
    sq = sd**2 + dv**2
    yaw = (sd * ddv - dv * sdd) / np.maximum(sq, 1.0)
    cost = (P.w_offset * np.mean((dp - d_t) ** 2) + P.w_speed * np.mean((sd - v_t) ** 2)
            + P.w_accel * np.mean(sdd**2 + ddv**2) + P.w_jerk * np.mean(sddd**2 + dddv**2)
            + P.w_yaw_rate * np.mean(yaw**2))
    curv = np.abs(sd * ddv - dv * sdd) / np.maximum(sq, 1.0) ** 1.5
    ok = ((sd.min() >= P.v_min) and (sd.max() <= P.v_max) and (np.abs(sdd).max() <= P.a_max)
          and (curv.max() <= P.kappa_max))
    ds, d_o, v_o, length, width, active = others
    s_j = ds[:, None] + v_o[:, None] * t[None]
    half = 0.5 * t[1]
    margin = P.safety_margin
    hit = ((np.abs(s[None] - s_j) < 0.5 * (5.0 + length[:, None]) + margin + np.abs(sd[None] - v_o[:, None]) * half)
           & (np.abs(dp[None] - d_o[:, None]) < 0.5 * (2.0 + width[:, None]) + margin + np.abs(dv[None]) * half))
    return cost, ok and not (hit & active[:, None]).any()


def numpy_planner(num_envs: int = 16):
    ego, others, lane, v_target = scene(num_envs)
    v_f, d_f, t_f, on_road = (np.asarray(x) for x in candidate_grid(jnp.asarray(v_target), jnp.asarray(lane),
                                                                     LANES, P, GRID))
    t = float(P.horizon) * np.arange(GRID.horizon_points) / (GRID.horizon_points - 1)
    t0 = time.perf_counter()
    n = 0
    for b in range(num_envs):
        e = [float(x[b]) for x in ego]
        o = tuple(np.asarray(x)[:, b] for x in others)
        for c in range(v_f.shape[0]):
            numpy_candidate(*e, float(v_f[c, b]), float(d_f[c, b]), float(t_f[c, b]), float(v_target[b]),
                            float(lane[b]) * 3.5, o, t)
            n += 1
    return n / (time.perf_counter() - t0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", nargs="+", type=int, default=[4096])
    ap.add_argument("--numpy-envs", type=int, default=16, help="environments planned by the NumPy loop")
    ap.add_argument("--out", default="planner_throughput")
    args = ap.parse_args(argv)
    rows = []
    np_rate = numpy_planner(args.numpy_envs)
    for n in args.envs:
        rate, compile_s = jax_planner(n)
        rows.append({"num_envs": n, "candidates": GRID.num_candidates, "vehicles": N_VEHICLES,
                     "horizon_points": GRID.horizon_points, "jax_candidates_per_s": rate,
                     "numpy_candidates_per_s": np_rate, "speedup": rate / np_rate, "compile_s": compile_s})
        print(f"{n:6d} envs x {GRID.num_candidates} candidates: {rate:14,.0f} candidates/s "
              f"({rate / np_rate:,.0f}x the NumPy loop's {np_rate:,.0f}/s)", flush=True)
    path = write(args.out, {"rows": rows})
    m = machine()
    print(f"\nMachine: {m['cpu']}, {m['cores']} cores, jax {m['jax']}\n")
    print(table(rows, [("num_envs", "envs", "d"), ("jax_candidates_per_s", "jaxfrenet candidates/s", ",.0f"),
                       ("numpy_candidates_per_s", "NumPy loop candidates/s", ",.0f"), ("speedup", "ratio", ",.0f")]))
    print(f"\nwrote {path}")
    return rows


if __name__ == "__main__":
    main()
