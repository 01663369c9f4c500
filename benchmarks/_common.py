"""Shared helpers for the benchmark scripts: machine description, timing, JSON output."""
from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax

from jaxfrenet.runs import cpu_id, cpu_model

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    """What the numbers were measured on."""
    return {
        "cpu": cpu_model() or platform.processor() or "unknown",
        "cpu_id": cpu_id(),             # the model name alone does not tell two CPU generations apart
        "cores": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": len(jax.devices()),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "python": platform.python_version(),
    }


def time_call(fn, *args, repeats: int = 3):
    """Runs ``fn(*args)`` (already compiled) ``repeats`` times; returns (median s, best s, last out)."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times), out


def compile_timed(jitted, *args):
    """Lowers and compiles ``jitted`` for ``args``; returns (compiled, seconds)."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def write(name: str, payload: dict) -> Path:
    """Writes ``payload`` with the machine to ``benchmarks/results/<name>.json`` (a ``name`` with a
    directory is a path; a trailing ``.json`` is not doubled) and returns the path."""
    path = RESULTS / f"{name.removesuffix('.json')}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"machine": machine(), "unix_time": time.time(), **payload}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=1))
    tmp.replace(path)
    return path


def table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """Markdown table; ``columns`` = [(key, header, format)]."""
    head = "| " + " | ".join(h for _, h, _ in columns) + " |"
    sep = "|" + "|".join("---:" for _ in columns) + "|"
    body = ["| " + " | ".join(format(r[k], f) if f else str(r[k]) for k, _, f in columns) + " |"
            for r in rows]
    return "\n".join([head, sep] + body)
