"""A roofline estimate for one env step: how close ``env.step_batch`` runs to this CPU's limits.

    python -m benchmarks.roofline                      # paper preset, 4096 envs
    python -m benchmarks.roofline --envs 64 --repeats 2 --matmul 512 --stream-mib 64   # a smoke run

Counts the floating-point operations and bytes of one compiled ``env.step_batch`` from its HLO
(``jax.jit(f).lower(...).compile().cost_analysis()``), times the step, and measures in the same
run this machine's peak f32 rate (a large matmul, and a fused multiply-add loop on data that stays
in cache; the faster one is the peak) and its memory bandwidth (the sum and the copy of an array
much larger than the caches; the faster one is the bandwidth).  Reports the achieved fraction of
each limit, the step's arithmetic intensity (flops per byte) against the machine balance, and the
fraction of the roofline's bound, ``min(peak, intensity x bandwidth)``.

XLA's ``cost_analysis`` counts the body of a ``while`` loop once, whatever its trip count (the env's
ticks run in one), so the counts are scaled by :func:`loop_factors`: the ratio of a count over the
HLO text that multiplies each loop body by its ``known_trip_count`` to the same count taken once.
Both the raw and the scaled figures are in the results.
"""
from __future__ import annotations

import argparse
import math
import re
import statistics
import time
from collections import defaultdict

import jax
import jax.numpy as jnp

from benchmarks._common import machine, write
from jaxfrenet import HighwayEnv

_DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4, "f32": 4,
                "s64": 8, "u64": 8, "f64": 8, "c64": 8, "c128": 16}
_SHAPE = re.compile(r"\b(pred|[suf]\d+|bf16|c64|c128)\[([\d,]*)\]")
_INST = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = (\(.*?\)|\S+) ([a-z][\w\-]*)\((.*)$")
_HEADER = re.compile(r"^(?:ENTRY )?%([\w.\-]+) ")         # a computation's first line (not indented)
# ops that move or relabel data and do no arithmetic, nor (for the byte count) touch memory of their own
_FREE = {"parameter", "constant", "tuple", "get-tuple-element", "bitcast", "while", "conditional", "call",
         "after-all", "partition-id", "replica-id", "iota"}
_NO_FLOPS = _FREE | {"copy", "broadcast", "reshape", "transpose", "slice", "dynamic-slice", "dynamic-update-slice",
                     "concatenate", "pad", "gather", "scatter", "fusion", "convert", "bitcast-convert", "reverse",
                     "custom-call", "rng-bit-generator", "copy-start", "copy-done", "sort"}


def _shapes(text: str) -> list[tuple[int, int]]:
    """(elements, bytes) of each array type in ``text``."""
    out = []
    for dtype, dims in _SHAPE.findall(text):
        n = math.prod(int(d) for d in dims.split(",") if d) if dims else 1
        out.append((n, n * _DTYPE_BYTES.get(dtype, 4)))
    return out


def _parse(hlo: str):
    """computation name -> its instructions [(type, opcode, operand types, rest of line)]."""
    comps, current, types = {}, None, {}
    for line in hlo.splitlines():
        h = _HEADER.match(line)
        if h:
            current, types = comps.setdefault(h.group(1), []), {}
            continue
        m = _INST.match(line)
        if m and current is not None:
            name, typ, op, rest = m.groups()
            types[name] = typ
            operands = " ".join(types.get(o, "") for o in re.findall(r"%([\w.\-]+)", rest.split(")", 1)[0]))
            current.append((typ, op, operands, rest))
    return comps


def _inst_flops(typ: str, op: str, operands: str, rest: str) -> int:
    if op in _NO_FLOPS:
        return 0
    out = sum(n for n, _ in _shapes(typ))
    if op == "dot":
        lhs = re.search(r"(?:pred|[suf]\d+|bf16)\[([\d,]*)\]", operands)
        dims = [int(d) for d in lhs.group(1).split(",") if d] if lhs else []
        contract = re.search(r"lhs_contracting_dims=\{([\d,]*)\}", rest)
        k = math.prod(dims[int(i)] for i in contract.group(1).split(",") if i) if contract and dims else 1
        return 2 * out * k
    if op in ("reduce", "reduce-window"):
        return sum(n for n, _ in _shapes(operands))
    return out


def loop_factors(hlo: str) -> dict:
    """Flops and bytes counted over ``hlo`` (a compiled module's text) twice: each ``while`` body once
    (as ``cost_analysis`` does) and multiplied by its ``known_trip_count``; returns both and their ratios."""
    comps = _parse(hlo)
    entry = next((m.group(1) for m in re.finditer(r"^ENTRY %([\w.\-]+)", hlo, re.M)), None)
    fused = set()
    counts = {}
    for trips in (False, True):
        mult = defaultdict(float)
        mult[entry] = 1.0
        order = [entry]
        for comp in order:                            # breadth-first over the call graph
            for _, op, _, rest in comps.get(comp, []):
                n = 1.0
                if op == "while" and trips:
                    t = re.search(r'"known_trip_count":\{"n":"(\d+)"\}', rest)
                    n = float(t.group(1)) if t else 1.0
                for key in ("calls", "body", "condition", "to_apply", "branch_computations"):
                    for callee in re.findall(rf"{key}=\{{?([%\w.\-, ]+)\}}?", rest):
                        for c in re.findall(r"%([\w.\-]+)", callee):
                            if key == "calls" and op == "fusion":
                                fused.add(c)
                            if key == "to_apply" and op != "call":
                                continue                  # a reducer's or comparator's body: counted by its caller
                            if c not in mult:
                                order.append(c)
                            mult[c] += mult[comp] * n
        flops = nbytes = 0.0
        for comp, m in mult.items():
            for typ, op, operands, rest in comps.get(comp, []):
                flops += m * _inst_flops(typ, op, operands, rest)
                if comp not in fused and op not in _FREE:
                    nbytes += m * (sum(b for _, b in _shapes(typ)) + sum(b for _, b in _shapes(operands)))
        counts[trips] = (flops, nbytes)
    (f1, b1), (ft, bt) = counts[False], counts[True]
    return {"flops_once": f1, "flops_with_trips": ft, "bytes_once": b1, "bytes_with_trips": bt,
            "flops_factor": ft / f1 if f1 else 1.0, "bytes_factor": bt / b1 if b1 else 1.0}


def _best_time(fn, *args, repeats: int) -> tuple[float, float]:
    """(median, best) seconds of ``repeats`` calls of the compiled ``fn``, after one warm-up."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def peak_flops(n: int, repeats: int) -> dict:
    """This machine's f32 rate: an ``n x n`` matmul, and a multiply-add chain on 64 Ki floats (in cache)."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    mm = jax.jit(lambda x, y: x @ y).lower(a, a).compile()
    med, best = _best_time(mm, a, a, repeats=repeats)
    size, iters, per_iter = 1 << 16, 2000, 16

    def fma(x):
        def body(_, x):
            for _ in range(per_iter):                   # unrolled: one fused kernel of per_iter FMAs an element
                x = x * 0.999 + 0.001
            return x
        return jax.lax.fori_loop(0, iters, body, x)
    x = jnp.ones(size, jnp.float32)
    fm = jax.jit(fma).lower(x).compile()
    fmed, fbest = _best_time(fm, x, repeats=repeats)
    fma_flops = 2.0 * size * iters * per_iter
    return {"matmul_n": n, "matmul_flops_per_s": 2.0 * n ** 3 / best, "matmul_flops_per_s_median": 2.0 * n ** 3 / med,
            "fma_loop_flops_per_s": fma_flops / fbest, "fma_loop_flops_per_s_median": fma_flops / fmed,
            "peak_flops_per_s": max(2.0 * n ** 3 / best, fma_flops / fbest)}


def bandwidth(mib: int, repeats: int) -> dict:
    """This machine's memory bandwidth: the sum (reads) and an in-place multiply-add (reads + writes) of
    ``mib`` MiB."""
    x = jnp.ones(mib * (1 << 20) // 4, jnp.float32)
    s = jax.jit(jnp.sum).lower(x).compile()
    smed, sbest = _best_time(s, x, repeats=repeats)
    # The copy writes into its donated input, as a rollout's state update does: a fresh output buffer
    # each call would time the page faults of new memory instead of the bandwidth.
    c = jax.jit(lambda v: v * 0.5 + 0.5, donate_argnums=0).lower(x).compile()
    x = jax.block_until_ready(c(x))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        x = jax.block_until_ready(c(x))
        times.append(time.perf_counter() - t0)
    cmed, cbest = statistics.median(times), min(times)
    nbytes = x.size * 4
    return {"array_mib": mib, "sum_bytes_per_s": nbytes / sbest, "copy_bytes_per_s": 2 * nbytes / cbest,
            "sum_bytes_per_s_median": nbytes / smed, "copy_bytes_per_s_median": 2 * nbytes / cmed,
            "bandwidth_bytes_per_s": max(nbytes / sbest, 2 * nbytes / cbest)}


def step_cost(preset: str, num_envs: int, repeats: int, calls: int) -> dict:
    """Counts and times one compiled ``env.step_batch`` of ``num_envs`` envs (random actions, auto-reset)."""
    env = HighwayEnv(preset)
    params = env.default_params
    _, state = jax.jit(lambda k: env.reset_batch(k, params, num_envs))(jax.random.key(0))
    action = env.action_space.sample(jax.random.key(1), (num_envs,))
    key = jax.random.key(2)
    step = jax.jit(lambda k, s, a: env.step_batch(k, s, a, params)[:2])
    t0 = time.perf_counter()
    compiled = step.lower(key, state, action).compile()
    compile_s = time.perf_counter() - t0
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    factors = loop_factors(compiled.as_text())
    obs, state = jax.block_until_ready(compiled(key, state, action))        # warm-up
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        for i in range(calls):                          # the state carried, as a rollout does
            obs, state = compiled(jax.random.fold_in(key, r * calls + i), state, action)
        jax.block_until_ready((obs, state))
        times.append((time.perf_counter() - t0) / calls)
    return {"preset": preset, "num_envs": num_envs, "compile_s": compile_s, "ticks_per_step": env.ticks_per_step,
            "cost_analysis_flops": float(ca.get("flops", 0.0)),
            "cost_analysis_bytes": float(ca.get("bytes accessed", 0.0)),
            "cost_analysis_transcendentals": float(ca.get("transcendentals", 0.0)), **factors,
            "flops": float(ca.get("flops", 0.0)) * factors["flops_factor"],
            "bytes": float(ca.get("bytes accessed", 0.0)) * factors["bytes_factor"],
            "step_s": statistics.median(times), "step_s_best": min(times),
            "steps_per_s": num_envs / statistics.median(times)}


def roofline(step: dict, peak: dict, bw: dict) -> dict:
    p, b = peak["peak_flops_per_s"], bw["bandwidth_bytes_per_s"]
    flops_s, bytes_s = step["flops"] / step["step_s"], step["bytes"] / step["step_s"]
    intensity = step["flops"] / step["bytes"] if step["bytes"] else float("inf")
    bound = min(p, intensity * b)
    return {"achieved_flops_per_s": flops_s, "achieved_bytes_per_s": bytes_s,
            "fraction_of_peak_flops": flops_s / p, "fraction_of_bandwidth": bytes_s / b,
            "arithmetic_intensity": intensity, "machine_balance": p / b,
            "bound": "compute" if intensity * b >= p else "memory",
            "roofline_flops_per_s": bound, "fraction_of_roofline": flops_s / bound,
            "flops_per_env_step": step["flops"] / step["num_envs"],
            "bytes_per_env_step": step["bytes"] / step["num_envs"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="paper", choices=["paper", "reference"])
    ap.add_argument("--envs", type=int, default=4096)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--calls", type=int, default=10, help="steps timed in one repeat")
    ap.add_argument("--matmul", type=int, default=2048, help="the peak-rate matmul's size n (n x n, f32)")
    ap.add_argument("--stream-mib", type=int, default=512, help="the bandwidth array's size, MiB")
    ap.add_argument("--out", default="roofline")
    args = ap.parse_args(argv)
    step = step_cost(args.preset, args.envs, args.repeats, args.calls)
    peak = peak_flops(args.matmul, args.repeats)
    bw = bandwidth(args.stream_mib, args.repeats)
    roof = roofline(step, peak, bw)
    path = write(args.out, {"settings": vars(args), "step": step, "peak": peak, "bandwidth": bw, "roofline": roof})
    m = machine()
    print(f"Machine: {m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['backend']})")
    print(f"one step_batch ({args.preset}, {args.envs} envs): {step['flops'] / 1e9:.3f} GFLOP, "
          f"{step['bytes'] / 1e9:.3f} GB "
          f"(cost_analysis x loop factors {step['flops_factor']:.2f} / {step['bytes_factor']:.2f}), "
          f"{step['step_s'] * 1e3:.2f} ms")
    print(f"peak {peak['peak_flops_per_s'] / 1e9:.1f} GFLOP/s (matmul {peak['matmul_flops_per_s'] / 1e9:.1f}, "
          f"FMA loop {peak['fma_loop_flops_per_s'] / 1e9:.1f}); bandwidth {bw['bandwidth_bytes_per_s'] / 1e9:.1f} GB/s")
    print(f"achieved {roof['achieved_flops_per_s'] / 1e9:.2f} GFLOP/s = {roof['fraction_of_peak_flops']:.1%} of peak, "
          f"{roof['achieved_bytes_per_s'] / 1e9:.2f} GB/s = {roof['fraction_of_bandwidth']:.1%} of bandwidth; "
          f"intensity {roof['arithmetic_intensity']:.2f} flop/B (balance {roof['machine_balance']:.2f}): "
          f"{roof['bound']}-bound, {roof['fraction_of_roofline']:.1%} of the roofline")
    print(f"wrote {path}")
    return {"step": step, "peak": peak, "bandwidth": bw, "roofline": roof}


if __name__ == "__main__":
    main()
