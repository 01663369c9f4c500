"""jaxfrenet: JAX-vectorised highway driving on the Frenet frame.

Re-builds Moghadam et al., "An End-to-end Deep Reinforcement Learning Approach
for the Long-term Short-term Planning on the Frenet Space" (arXiv 2011.13098)
with a pure-functional, jit/vmap-compiled simulator.

The public face: the environment (:class:`HighwayEnv`, :class:`EnvParams`,
:class:`EnvState`, :data:`PRESETS`) and the library evaluation
(:func:`evaluate_policy`).  Importing jaxfrenet imports jax and flax, not the
front ends' omegaconf, matplotlib or tqdm, and sets no XLA flags
(:mod:`jaxfrenet.xla_flags`, ``docs/known-issues.md``).
"""
from jaxfrenet.env import PRESETS, EnvParams, EnvState, HighwayEnv
from jaxfrenet.evaluation import evaluate_policy

# The learner registry (jaxfrenet.agents) joins the public face here.  Where it imports the
# learners (optax, distrax), serve it through a module-level __getattr__ so that a bare
# `import jaxfrenet` stays as light as above.

__version__ = "0.1.0"
__all__ = ["HighwayEnv", "EnvParams", "EnvState", "PRESETS", "evaluate_policy", "__version__"]
