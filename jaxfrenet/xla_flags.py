"""The XLA setting that jaxfrenet's commands make for their process (``docs/known-issues.md``).

XLA-CPU (jaxlib 0.10) can deadlock -- every thread parked, the computation never
finishing -- when two batched LAPACK calls run at once: each splits its batch over
the intra-op thread pool that its own thunk occupies, then waits.  A QR factorisation
under ``jax.vmap`` is such a call (flax's orthogonal initialiser, in a learner's
``init`` vmapped over seeds or sweep members); :func:`jaxfrenet.agents.networks.orthogonal`
removes it from jaxfrenet's programs.  The flag set here selects XLA's other thunk
scheduler.  That changes which programs hit the deadlock, not whether one can, so it is
no fix (``docs/known-issues.md`` has the runs); it is kept because results are
bit-identical with it and it is about as fast (faster at small batches).
``python -m jaxfrenet.train``, ``python -m jaxfrenet.evaluate``,
``python -m jaxfrenet.export``, ``python -m jaxfrenet.render``, the benchmarks
(``python -m benchmarks...``) and the tests call
:func:`disable_concurrency_optimized_scheduler` first thing; importing jaxfrenet changes nothing.

XLA reads ``XLA_FLAGS`` once, when its CPU backend starts (the first JAX computation of
the process), so a library user who wants the same sets the flag in the environment
(``XLA_FLAGS=--xla_cpu_enable_concurrency_optimized_scheduler=false``) or calls the
function before any JAX computation.
"""
from __future__ import annotations

import os

__all__ = ["SCHEDULER_FLAG", "disable_concurrency_optimized_scheduler"]

SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def disable_concurrency_optimized_scheduler() -> str:
    """Adds ``SCHEDULER_FLAG=false`` to ``os.environ["XLA_FLAGS"]``, keeping the other flags there.

    A flag already set (``=true`` keeps XLA's concurrency-optimised scheduler) is left as it
    is.  Takes effect only before the process's first JAX computation.  Returns ``XLA_FLAGS``.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if SCHEDULER_FLAG not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {SCHEDULER_FLAG}=false".strip()
    return os.environ["XLA_FLAGS"]
