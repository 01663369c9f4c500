"""jaxfrenet: JAX-vectorised highway driving on the Frenet frame.

Re-builds Moghadam et al., "An End-to-end Deep Reinforcement Learning Approach
for the Long-term Short-term Planning on the Frenet Space" (arXiv 2011.13098)
with a pure-functional, jit/vmap-compiled simulator.
"""
from jaxfrenet.env import EnvParams, EnvState, HighwayEnv, PRESETS

__version__ = "0.1.0"
__all__ = ["HighwayEnv", "EnvParams", "EnvState", "PRESETS", "__version__"]
