"""Gymnasium and Stable-Baselines3 adapters."""
import numpy as np
import pytest
from conftest import optional_extra

gym = pytest.importorskip("gymnasium", reason="the Gymnasium adapters need the 'gym' extra: "
                                              "pip install 'jaxfrenet[gym]'")
from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402
from gymnasium.wrappers.vector import ClipAction, NormalizeObservation, RecordEpisodeStatistics  # noqa: E402

import jaxfrenet.wrappers.gymnasium as W  # noqa: E402
from jaxfrenet.env.highway import HighwayEnv  # noqa: E402

# Episodes of at most 3 steps, so they end within a few steps.
SHORT = HighwayEnv("reference").default_params.replace(max_steps=3)


@pytest.fixture(scope="module")
def venv():
    """The registered vector env (4 sub-envs), built the default make_vec way."""
    env = gym.make_vec(W.ENV_ID, num_envs=4, preset="reference", params=SHORT, render_mode="rgb_array")
    env.action_space.seed(0)
    return env


def first_obs_of_an_episode(obs):
    """A new episode's history repeats its first row (all its rows are equal)."""
    return np.allclose(obs[..., 0, :], obs[..., -1, :], atol=0.0)


@pytest.mark.parametrize("mode", ["continuous", "discrete"])
def test_check_env_passes_on_the_registered_single_env(mode):
    env = gym.make(W.ENV_ID, preset="paper", action_mode=mode, render_mode="rgb_array")
    check_env(env.unwrapped)
    assert env.unwrapped.observation_space.shape == (30, 30)
    assert env.unwrapped.observation_space.dtype == np.float32
    frame = env.unwrapped.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    if mode == "discrete":
        # refused before the cast to int (which would make NaN INT_MIN, then a valid action)
        for bad, why in [(np.nan, "not finite"), (3, "outside"), (-1, "outside"), (1.5, "not an integer")]:
            with pytest.raises(ValueError, match=why):
                env.unwrapped.step(bad)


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
        np.testing.assert_array_equal(info["_final_info"], done)
        assert "episode" not in info and "_episode" not in info     # only RecordEpisodeStatistics adds them
        if done.any():
            ended += done.sum()
            # the returned observation is the new episode's first: its 30 rows repeat
            assert np.allclose(obs[done][:, 0], obs[done][:, -1])
    assert ended > 0


def test_make_vec_builds_the_vector_env(venv):
    # a vector_entry_point is make_vec's default vectorization mode
    assert isinstance(venv, W.HighwayVectorEnv) and venv.num_envs == 4
    assert venv.spec.id == W.ENV_ID and venv.spec.kwargs["vectorization_mode"] == "vector_entry_point"
    assert venv.env.preset == "reference" and venv.params.max_steps == 3 and venv.render_mode == "rgb_array"
    assert venv.action_space.shape == (4, 1)
    explicit = gym.make_vec(W.ENV_ID, num_envs=2, vectorization_mode="vector_entry_point",
                            preset="paper", action_mode="discrete")
    assert isinstance(explicit, W.HighwayVectorEnv) and explicit.num_envs == 2
    assert explicit.single_action_space == gym.spaces.Discrete(3)
    assert explicit.action_space == gym.spaces.MultiDiscrete([3, 3])
    assert explicit.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP


def test_same_step_final_obs_and_final_info(venv):
    obs, _ = venv.reset(seed=0)
    returns, lengths = np.zeros(4), np.zeros(4, int)
    ends = 0
    for _ in range(7):
        obs, r, te, tr, info = venv.step(venv.action_space.sample())
        returns += r
        lengths += 1
        done = te | tr
        for key in ("final_obs", "final_info"):
            np.testing.assert_array_equal(info[f"_{key}"], done)
        final = info["final_info"]
        # the step info of ended sub-envs is in final_info; the top level holds the others'
        np.testing.assert_array_equal(final["_episode_length"], done)
        np.testing.assert_array_equal(info["_episode_length"], ~done)
        np.testing.assert_array_equal(final["reward_terms"]["_speed"], done)
        np.testing.assert_array_equal(final["episode_length"], np.where(done, lengths, 0))
        np.testing.assert_allclose(final["episode_return"], np.where(done, returns, 0.0), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(info["episode_length"], np.where(done, 0, lengths))
        assert final["success"].dtype == bool and final["episode_length"].dtype == np.int64
        assert "episode" not in info
        if done.any():
            ends += done.sum()
            assert first_obs_of_an_episode(obs[done])
            assert not np.array_equal(info["final_obs"][done], obs[done])
            assert venv.single_observation_space.contains(info["final_obs"][done][0])
            assert not info["final_obs"][~done].any()                 # zero outside the mask
            np.testing.assert_array_equal(lengths[tr & ~te], 3)
        returns[done], lengths[done] = 0.0, 0
    assert ends >= 8                                                  # two rounds of 3-step episodes


def test_info_layout_matches_sync_vector_env(venv):
    """Gymnasium 1.4 has no vector env checker: compare with SyncVectorEnv over the single env."""
    sync = gym.make_vec(W.ENV_ID, num_envs=1, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP}, preset="reference", params=SHORT)
    assert sync.single_observation_space == venv.single_observation_space
    assert sync.single_action_space == venv.single_action_space

    def check(ours, theirs):
        for key, value in theirs.items():
            assert key in ours, key
            if isinstance(value, dict):
                check(ours[key], value)
            elif key != "final_obs":                # SyncVectorEnv: an object array; here one float array
                assert ours[key].dtype == value.dtype and ours[key].shape[1:] == value.shape[1:], key

    venv.reset(seed=0)
    sync.reset(seed=0)
    seen = set()
    for _ in range(4):                              # the episodes end at step 3
        action = venv.action_space.sample()
        info = venv.step(action)[-1]
        sync_info = sync.step(action[:1])[-1]
        check(info, sync_info)
        seen |= set(sync_info)
        # every key is always present; SyncVectorEnv has a key only on steps where a sub-env has it
        assert all(f"_{k}" in info for k in info if not k.startswith("_"))
    assert "final_info" in seen and "episode_return" in seen
    assert set(info) == seen
    sync.close()


def test_record_episode_statistics_counts_the_episodes(venv):
    env = RecordEpisodeStatistics(venv)
    env.reset(seed=1)
    ret, length, checked, total = 0.0, 0, 0, 0
    for _ in range(10):
        _, r, te, tr, info = env.step(env.action_space.sample())
        ret, length = ret + r[0], length + 1
        done = te | tr
        total += done.sum()
        if not done.any():
            assert "episode" not in info
            continue
        np.testing.assert_array_equal(info["_episode"], done)
        if done[0]:
            assert info["episode"]["r"][0] == pytest.approx(ret) and info["episode"]["l"][0] == length
            assert info["final_info"]["episode_return"][0] == pytest.approx(ret, rel=1e-5, abs=1e-6)
            ret, length, checked = 0.0, 0, checked + 1
    assert checked >= 3 and env.episode_count == total and len(env.length_queue) == total


def test_clip_action_and_a_nan_continuous_action(venv):
    env = ClipAction(venv)
    env.reset(seed=2)
    big = np.full((4, 1), 5.0, np.float32)
    np.testing.assert_array_equal(env.actions(big), np.ones((4, 1), np.float32))
    assert venv.action_space.contains(env.actions(-big))
    obs, r, te, tr, info = env.step(big)
    assert venv.observation_space.contains(obs.astype(np.float32)) and np.isfinite(r).all()
    # continuous NaN reaches the simulator, which holds and flags it
    info = venv.step(np.array([[np.nan], [0.0], [np.nan], [0.0]], np.float32))[-1]
    flagged = np.where(info["_invalid_action"], info["invalid_action"], info["final_info"]["invalid_action"])
    np.testing.assert_array_equal(flagged, [True, False, True, False])


def test_render_returns_one_frame_per_sub_env(venv):
    venv.reset(seed=3)
    frames = venv.render()
    assert isinstance(frames, tuple) and len(frames) == venv.num_envs
    assert all(f.dtype == np.uint8 and f.ndim == 3 and f.shape[2] == 3 for f in frames)


def test_next_step_autoreset_normalize_observation_and_statistics(venv):
    # Gymnasium's vector observation wrappers refuse SAME_STEP (they would not transform final_obs)
    with pytest.raises(ValueError, match="NEXT_STEP"):
        NormalizeObservation(venv)
    raw = W.HighwayVectorEnv(num_envs=2, preset="reference", params=SHORT, autoreset_mode=AutoresetMode.NEXT_STEP)
    assert raw.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert W.HighwayVectorEnv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    raw.action_space.seed(0)
    env = RecordEpisodeStatistics(raw)
    env.reset(seed=0)
    length, resetting, ends = np.zeros(2, int), np.zeros(2, bool), 0
    for _ in range(8):
        obs, r, te, tr, info = env.step(env.action_space.sample())
        assert "final_obs" not in info and "final_info" not in info
        np.testing.assert_array_equal(info["_episode_length"], ~resetting)
        if resetting.any():       # the step after an end resets: first observation, reward 0, no end
            assert first_obs_of_an_episode(obs[resetting])
            assert not r[resetting].any() and not (te | tr)[resetting].any()
        length = np.where(resetting, 0, length + 1)
        done = te | tr
        np.testing.assert_array_equal(info["episode_length"], length)
        if done.any():
            ends += done.sum()
            np.testing.assert_array_equal(info["episode"]["l"][done], length[done])
            assert not first_obs_of_an_episode(obs[done])            # the episode's last observation
        resetting = done
    assert ends >= 4

    norm = NormalizeObservation(raw)
    first, _ = raw.reset(seed=5)
    shown, _ = norm.reset(seed=5)
    rms = norm.obs_rms
    np.testing.assert_allclose(shown, (first - rms.mean) / np.sqrt(rms.var + norm.epsilon), rtol=1e-5, atol=1e-5)
    for _ in range(4):
        shown = norm.step(norm.action_space.sample())[0]
        assert shown.shape == raw.observation_space.shape and np.isfinite(shown).all()
    assert rms.count > 4


def test_invalid_discrete_actions_are_refused():
    env = W.HighwayVectorEnv(num_envs=3, preset="reference", action_mode="discrete")
    env.reset(seed=0)
    for actions, why in [([0.0, np.nan, 1.0], r"not finite"), ([0, 1, 3], r"outside \[0, 3\)"),
                         ([-1, 0, 0], "outside"), ([0.0, 1.5, 2.0], "not an integer"),
                         ([np.inf, 0.0, 0.0], "not finite"), ([0, 1], "expected 3"), (["a", "b", "c"], "dtype")]:
        with pytest.raises(ValueError, match=why):
            env.step(np.array(actions))
    with pytest.raises(ValueError, match=r"sub-env\(s\) \[1\]"):
        env.step(np.array([0.0, np.nan, 1.0]))
    # integer-valued floats are actions; the cast comes after the check
    ok = W._discrete_actions(np.array([2.0, 0.0, 1.0]), 3, 3, vector=True)
    assert ok.dtype == np.int32 and ok.tolist() == [2, 0, 1]


@pytest.mark.slow
def test_stable_baselines3_ppo_trains_on_the_vector_adapter():
    optional_extra("stable_baselines3", "sb3", skip=True)
    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy

    from jaxfrenet.wrappers.sb3 import HighwaySB3VecEnv
    venv = HighwaySB3VecEnv(num_envs=16, preset="reference", seed=0)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=256, n_epochs=2, seed=0, verbose=0)
    model.learn(total_timesteps=4096)
    assert model.num_timesteps >= 4096
    mean, std = evaluate_policy(model, venv, n_eval_episodes=16)
    assert np.isfinite(mean)
