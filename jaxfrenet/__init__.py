"""jaxfrenet: JAX-vectorised highway driving on the Frenet frame.

Re-builds Moghadam et al., "An End-to-end Deep Reinforcement Learning Approach
for the Long-term Short-term Planning on the Frenet Space" (arXiv 2011.13098)
with a pure-functional, jit/vmap-compiled simulator.
"""
import os as _os

# XLA-CPU (jaxlib 0.10.2) can deadlock -- every thread parked, the computation
# never finishing -- when its concurrency-optimised thunk scheduler runs some
# of our programs: double DQN on the reference preset with num_seeds >= 2 and
# 128 or 256 envs hangs in its first chunk, every time.  The default scheduler
# runs them all, with bit-identical results; it costs 1-5 % of env throughput
# at 4096 envs and is faster at 64-512 (docs/known-issues.md).  XLA reads
# XLA_FLAGS when its CPU backend starts, so this must precede the first JAX
# computation of the process; set the flag yourself (``=true``) to keep XLA's.
_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
if _FLAG not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = f"{_os.environ.get('XLA_FLAGS', '')} {_FLAG}=false".strip()

from jaxfrenet.env import EnvParams, EnvState, HighwayEnv, PRESETS  # noqa: E402

__version__ = "0.1.0"
__all__ = ["HighwayEnv", "EnvParams", "EnvState", "PRESETS", "__version__"]
