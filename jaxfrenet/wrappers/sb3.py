"""A Stable-Baselines3 ``VecEnv`` over the batched simulator.

    from stable_baselines3 import PPO
    from jaxfrenet.wrappers.sb3 import HighwaySB3VecEnv
    model = PPO("MlpPolicy", HighwaySB3VecEnv(num_envs=64), n_steps=64).learn(100_000)

SB3 has its own vector-env protocol (lists of info dicts,
``terminal_observation`` and ``TimeLimit.truncated`` at episode ends); this
class speaks it on top of :class:`~jaxfrenet.wrappers.gymnasium.HighwayVectorEnv`.
Install with ``pip install "jaxfrenet[sb3]"`` (it brings PyTorch).
"""
from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from jaxfrenet.wrappers.gymnasium import HighwayVectorEnv

__all__ = ["HighwaySB3VecEnv"]


class HighwaySB3VecEnv(VecEnv):
    def __init__(self, num_envs: int = 64, preset: str = "paper", action_mode: str = "continuous",
                 seed: int | None = None, **kwargs):
        self.venv = HighwayVectorEnv(num_envs, preset, action_mode, **kwargs)
        super().__init__(num_envs, self.venv.single_observation_space, self.venv.single_action_space)
        self._seed = seed
        self._actions = None

    def reset(self):
        obs, _ = self.venv.reset(seed=self._seed)
        self._seed = None                       # later resets continue the stream
        return obs

    def step_async(self, actions):
        self._actions = actions

    def step_wait(self):
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        done = terminated | truncated
        infos = [{} for _ in range(self.num_envs)]
        final = info["final_info"]                # the ended episodes' totals, from the simulator
        for i in np.flatnonzero(done):
            infos[i] = {"terminal_observation": info["final_obs"][i],
                        "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                        "episode": {"r": float(final["episode_return"][i]), "l": int(final["episode_length"][i])},
                        "is_success": bool(final["success"][i])}
        return obs, reward.astype(np.float32), done, infos

    def seed(self, seed: int | None = None):
        self._seed = seed
        return [seed] * self.num_envs

    def close(self):
        pass

    # SB3's attribute plumbing: one shared simulator, so attributes are the wrapper's.
    def get_attr(self, attr_name, indices=None):
        return [getattr(self.venv, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name, value, indices=None):
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return [getattr(self.venv, method_name)(*args, **kwargs) for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._indices(indices))

    def _indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else indices
