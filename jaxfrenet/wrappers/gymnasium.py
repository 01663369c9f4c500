"""Gymnasium adapters: a vector env over the batched simulator, and a single env.

    import gymnasium as gym
    import jaxfrenet.wrappers.gymnasium                      # registers jaxfrenet/Highway-v0
    env = gym.make("jaxfrenet/Highway-v0", preset="paper", action_mode="continuous", render_mode="rgb_array")
    venv = HighwayVectorEnv(num_envs=1024, preset="paper")  # the fast path

Both run the jitted batched step of :class:`~jaxfrenet.env.highway.HighwayEnv`
and hand back NumPy arrays.  The vector env resets finished environments in
the same step (``metadata["autoreset_mode"] = SAME_STEP``): ``obs`` already
belongs to the next episode and ``infos["final_obs"]`` (masked by
``infos["_final_obs"]``) holds the observation the episode ended on.

Seeding follows Gymnasium: ``reset(seed=s)`` re-seeds (a JAX key from ``s``),
``reset()`` without a seed continues the same random stream, and equal seeds
give equal episodes.  Install with ``pip install "jaxfrenet[gym]"``.
"""
from __future__ import annotations

from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from jaxfrenet.env.highway import HighwayEnv, env_slice

__all__ = ["HighwayVectorEnv", "HighwayGymEnv", "to_gym_space", "ENV_ID"]

ENV_ID = "jaxfrenet/Highway-v0"


def to_gym_space(space) -> spaces.Space:
    """A Gymnasium space for a :class:`~jaxfrenet.env.highway.Space`."""
    if space.n is not None:
        return spaces.Discrete(space.n)
    return spaces.Box(low=np.float32(space.low), high=np.float32(space.high), shape=space.shape, dtype=np.float32)


def _seed_key(seed):
    if seed is None:
        seed = int(np.random.SeedSequence().generate_state(1)[0])
    return jax.random.key(int(seed) % (2 ** 32))


class _Core:
    """The jitted batched functions shared by both adapters."""

    def __init__(self, env: HighwayEnv, params, num_envs: int):
        self.env, self.params, self.num_envs = env, params, num_envs
        self.reset = jax.jit(lambda key: env.reset_batch(key, params, num_envs))
        self.step = jax.jit(lambda key, state, action: env.step_batch(key, state, action, params))


class HighwayVectorEnv(VectorEnv):
    """``num_envs`` highway environments as one Gymnasium vector environment."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": ["rgb_array"]}

    def __init__(self, num_envs: int = 64, preset: str = "paper", action_mode: str = "continuous",
                 render_mode: str | None = None, params=None, **env_kwargs):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.env = HighwayEnv(preset, action_mode=action_mode, **env_kwargs)
        self.params = self.env.default_params if params is None else params
        self.num_envs = int(num_envs)
        self._core = _Core(self.env, self.params, self.num_envs)
        self.single_observation_space = to_gym_space(self.env.observation_space)
        self.single_action_space = to_gym_space(self.env.action_space)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.render_mode = render_mode
        self._key = None
        self._state = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None or self._key is None:
            self._key = _seed_key(seed)
        self._key, k = jax.random.split(self._key)
        obs, self._state = self._core.reset(k)
        return np.asarray(obs), {}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions)
        if self.env.action_mode == "discrete":
            actions = actions.astype(np.int32).reshape(self.num_envs)
        else:
            actions = actions.astype(np.float32).reshape((self.num_envs,) + self.env.action_shape)
        self._key, k = jax.random.split(self._key)
        obs, self._state, reward, terminated, truncated, info = self._core.step(k, self._state, jnp.asarray(actions))
        done = np.asarray(terminated | truncated)
        infos = {
            "final_obs": np.asarray(info["final_obs"]), "_final_obs": done,
            "episode": {"r": np.asarray(info["episode_return"]), "l": np.asarray(info["episode_length"]),
                        "success": np.asarray(info["success"])},
            "_episode": done,
            "collision": np.asarray(info["collision"]), "offroad": np.asarray(info["offroad"]),
        }
        return (np.asarray(obs), np.asarray(reward, np.float64), np.asarray(terminated), np.asarray(truncated),
                infos)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return _render_rgb(self.env, self._state, 0)

    @property
    def state(self):
        """The current batched :class:`~jaxfrenet.env.state.EnvState` (for rendering or baselines)."""
        return self._state


class HighwayGymEnv(gym.Env):
    """One highway environment as a ``gymnasium.Env`` (registered as ``jaxfrenet/Highway-v0``)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, preset: str = "paper", action_mode: str = "continuous", render_mode: str | None = None,
                 params=None, **env_kwargs):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.env = HighwayEnv(preset, action_mode=action_mode, **env_kwargs)
        self.params = self.env.default_params if params is None else params
        self._core = _Core(self.env, self.params, 1)
        self.observation_space = to_gym_space(self.env.observation_space)
        self.action_space = to_gym_space(self.env.action_space)
        self.render_mode = render_mode
        self._key = None
        self._state = None
        self._done = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None or self._key is None:
            self._key = _seed_key(seed)
        self._key, k = jax.random.split(self._key)
        obs, self._state = self._core.reset(k)
        self._done = False
        return np.asarray(obs[0]), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self.env.action_mode == "discrete":
            a = np.asarray(action, np.int32).reshape(1)
        else:
            a = np.asarray(action, np.float32).reshape((1,) + self.env.action_shape)
        self._key, k = jax.random.split(self._key)
        obs, state, reward, terminated, truncated, info = self._core.step(k, self._state, jnp.asarray(a))
        ended = bool(terminated[0] | truncated[0])
        # A single Gymnasium env does not reset itself: return the episode's
        # last observation (the batched core has already started the next one).
        if ended:
            obs = info["final_obs"]
        self._state = state
        self._done = ended
        out_info = {k: np.asarray(info[k][0]).item() for k in
                    ("episode_return", "episode_length", "success", "collision", "offroad", "distance")}
        out_info["reward_terms"] = {k: float(v[0]) for k, v in info["reward_terms"].items()}
        return np.asarray(obs[0]), float(reward[0]), bool(terminated[0]), bool(truncated[0]), out_info

    def render(self):
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        return _render_rgb(self.env, self._state, 0)


def _render_rgb(env, state, index) -> np.ndarray:
    """An RGB image (H, W, 3) uint8 of environment ``index``."""
    from jaxfrenet import render
    plt = render._plt()
    fig, ax = plt.subplots(figsize=(8, 2.4), dpi=80)
    render.draw_scene(env, state, index, ax=ax)
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return image


def _register():
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="jaxfrenet.wrappers.gymnasium:HighwayGymEnv")


_register()
