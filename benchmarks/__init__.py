"""jaxfrenet benchmarks.  Each script prints a table and writes JSON to ``benchmarks/results/``."""
from jaxfrenet import xla_flags

# Every `python -m benchmarks.<script>` imports this package first, before any JAX computation:
# the XLA-CPU scheduler setting of jaxfrenet's commands (docs/known-issues.md) holds for them too.
xla_flags.disable_concurrency_optimized_scheduler()
