"""jaxfrenet: JAX-vectorised highway driving on the Frenet frame.

Re-builds Moghadam et al., "An End-to-end Deep Reinforcement Learning Approach
for the Long-term Short-term Planning on the Frenet Space" (arXiv 2011.13098)
with a pure-functional, jit/vmap-compiled simulator.

The public face: the environment (:class:`HighwayEnv`, :class:`EnvParams`,
:class:`EnvState`, :data:`PRESETS`), the learner registry (``LEARNERS``,
``get_learner``, from :mod:`jaxfrenet.agents.registry`) and the library
evaluation (:func:`evaluate_policy`).  Importing jaxfrenet imports jax and
flax, not the learners' optax and distrax (the registry loads them on first
use of ``jaxfrenet.LEARNERS`` or ``jaxfrenet.get_learner``), nor the front
ends' omegaconf, matplotlib or tqdm, and sets no XLA flags
(:mod:`jaxfrenet.xla_flags`, ``docs/known-issues.md``).
"""
import importlib

from jaxfrenet.env import PRESETS, EnvParams, EnvState, HighwayEnv
from jaxfrenet.evaluation import evaluate_policy

# Served from jaxfrenet.agents.registry by __getattr__: the registry imports every learner,
# and with them optax and distrax, which a bare `import jaxfrenet` leaves out.
_REGISTRY_NAMES = ("LEARNERS", "get_learner")

__version__ = "0.1.0"
__all__ = ["HighwayEnv", "EnvParams", "EnvState", "PRESETS", "LEARNERS", "get_learner", "evaluate_policy",
           "__version__"]


def __getattr__(name: str):
    """``jaxfrenet.LEARNERS`` and ``jaxfrenet.get_learner``, importing the registry on first use."""
    if name in _REGISTRY_NAMES:
        value = getattr(importlib.import_module("jaxfrenet.agents.registry"), name)
        globals()[name] = value         # later look-ups find it without this function
        return value
    raise AttributeError(f"module 'jaxfrenet' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_REGISTRY_NAMES))
