"""Gymnasium and Stable-Baselines3 adapters."""
import numpy as np
import pytest

gym = pytest.importorskip("gymnasium", reason="the Gymnasium adapters need the 'gym' extra: "
                                              "pip install 'jaxfrenet[gym]'")
from gymnasium.utils.env_checker import check_env  # noqa: E402

import jaxfrenet.wrappers.gymnasium as W  # noqa: E402


@pytest.mark.parametrize("mode", ["continuous", "discrete"])
def test_check_env_passes_on_the_registered_single_env(mode):
    env = gym.make(W.ENV_ID, preset="paper", action_mode=mode, render_mode="rgb_array")
    check_env(env.unwrapped)
    assert env.unwrapped.observation_space.shape == (30, 30)
    assert env.unwrapped.observation_space.dtype == np.float32
    frame = env.unwrapped.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3


def test_seeding_follows_gymnasium():
    env = W.HighwayGymEnv("reference")
    a, _ = env.reset(seed=7)
    b, _ = env.reset(seed=7)
    c, _ = env.reset()                    # no seed: the stream continues
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    env.reset(seed=7)
    x = [env.step(np.array([0.5], np.float32))[0] for _ in range(3)]
    env.reset(seed=7)
    y = [env.step(np.array([0.5], np.float32))[0] for _ in range(3)]
    np.testing.assert_array_equal(np.stack(x), np.stack(y))


def test_vector_env_spaces_and_same_step_autoreset():
    venv = W.HighwayVectorEnv(num_envs=8, preset="paper", params=None)
    assert venv.observation_space.shape == (8, 30, 30) and venv.action_space.shape == (8, 3)
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    obs, _ = venv.reset(seed=0)
    ended = 0
    for _ in range(40):
        obs, r, te, tr, info = venv.step(venv.action_space.sample())
        assert venv.observation_space.contains(obs.astype(np.float32))
        done = te | tr
        np.testing.assert_array_equal(info["_final_obs"], done)
        if done.any():
            ended += done.sum()
            # the returned observation is the new episode's first: its 30 rows repeat
            assert np.allclose(obs[done][:, 0], obs[done][:, -1])
    assert ended > 0


def test_stable_baselines3_ppo_trains_on_the_vector_adapter():
    pytest.importorskip("stable_baselines3", reason="needs the 'sb3' extra (Stable-Baselines3 and PyTorch): "
                                                    "pip install 'jaxfrenet[sb3]'")
    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy

    from jaxfrenet.wrappers.sb3 import HighwaySB3VecEnv
    venv = HighwaySB3VecEnv(num_envs=16, preset="reference", seed=0)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=256, n_epochs=2, seed=0, verbose=0)
    model.learn(total_timesteps=4096)
    assert model.num_timesteps >= 4096
    mean, std = evaluate_policy(model, venv, n_eval_episodes=16)
    assert np.isfinite(mean)
