"""The highway environment: state, scenarios, observation, reward and ``HighwayEnv``."""
from jaxfrenet.env.highway import PRESETS, HighwayEnv, Space
from jaxfrenet.env.state import EnvParams, EnvState

__all__ = ["HighwayEnv", "EnvParams", "EnvState", "PRESETS", "Space"]
