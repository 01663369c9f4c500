"""Frame storage (jaxfrenet.agents.frame_replay) against the full replay, and the env's window contract."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import compiled_reset, compiled_step, make_env

from jaxfrenet import runs
from jaxfrenet.agents import ddpg, dqn, frame_replay, offpolicy, replay


def _window_stream(seed, steps, num_envs, history, per_step, features, p_done):
    """A synthetic stream that obeys the sliding-window contract, with 1-step episodes among others.

    Yields ``(obs, final_obs, done, terminated)`` per step: ``obs`` [B, H, F] the
    observation acted on, ``final_obs`` the window after the step (``obs``'s last
    ``H - T`` rows, then ``T`` new ones), a reset showing one fresh row ``H`` times.
    """
    rng = np.random.default_rng(seed)
    fresh = lambda: np.repeat(rng.standard_normal((num_envs, 1, features)), history, axis=1)
    obs = fresh()
    for _ in range(steps):
        final = np.concatenate([obs[:, per_step:], rng.standard_normal((num_envs, per_step, features))], axis=1)
        done = rng.random(num_envs) < p_done
        terminated = done & (rng.random(num_envs) < 0.5)
        yield obs.astype(np.float32), final.astype(np.float32), done, terminated
        obs = np.where(done[:, None, None], fresh(), final)


class _WindowEnv:
    name = "window"

    def __init__(self, history, per_step):
        self.observation_window = (history, per_step)


def _layouts(window, features, num_envs, buffer_size, n_step, obs_dtype=jnp.float16):
    config = ddpg.DDPGConfig(num_envs=num_envs, buffer_size=buffer_size, n_step=n_step)
    example = replay.transition_example((window[0], features), obs_dtype, (2,), jnp.float32)
    env = _WindowEnv(*window)
    return tuple(offpolicy.replay_layout(dataclasses.replace(config, obs_storage=s), env, example)
                 for s in ("full", "frames"))


def _assert_same_bits(x, y):
    for name, a, b in zip(replay.Transition._fields, x, y):
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert np.array_equal(a.view(np.uint8), b.view(np.uint8)), name


@pytest.mark.parametrize("window, n_step, buffer_size, p_done", [
    ((30, 10), 1, 48, 0.2),         # one-step targets, the ring wrapping
    ((30, 10), 3, 48, 0.3),         # n-step windows across episode ends
    ((30, 10), 3, 1000, 0.6),       # mostly 1- and 2-step episodes, no wrap
    ((7, 3), 2, 24, 0.25),          # H not a multiple of T: a partial oldest chunk
])
def test_sampled_batches_are_bit_identical_to_the_full_replay(window, n_step, buffer_size, p_done):
    features, num_envs = 5, 4
    full, frames = _layouts(window, features, num_envs, buffer_size, n_step)
    assert frames.frames == window and full.frames is None
    push = jax.jit(lambda layout, *a: layout.push(*a, 0.9), static_argnums=0)
    sample = jax.jit(lambda layout, b, k: layout.sample_with_slots(b, k, 256), static_argnums=0)
    (bf, wf), (bq, wq) = full.init(), frames.init()
    key = jax.random.key(0)
    _assert_same_bits(sample(full, bf, key)[0], sample(frames, bq, key)[0])      # empty: zeros
    rng = np.random.default_rng(1)
    for obs, final, done, terminated in _window_stream(2, 30, num_envs, *window, features, p_done):
        action = rng.uniform(-1, 1, (num_envs, 2)).astype(np.float32)
        reward = rng.standard_normal(num_envs).astype(np.float32)
        bf, wf = push(full, bf, wf, obs, action, reward, final, terminated, done)
        bq, wq = push(frames, bq, wq, obs, action, reward, final, terminated, done)
        key, k = jax.random.split(key)
        (x, sx), (y, sy) = sample(full, bf, k), sample(frames, bq, k)
        np.testing.assert_array_equal(sx, sy)
        _assert_same_bits(x, y)
    assert int(bq.size) == int(bf.size) > 0


def test_bytes_per_transition_and_the_budget():
    full, frames = _layouts((30, 30 // 3), 30, 256, 262_144, 3)
    assert full.nbytes == 262_144 * (2 * 900 * 2 + 8 + 4 + 4)       # 2 float32 actions
    steps = 1024 + 3 + 3 - 1            # R + K + n - 1 ring rows
    assert frames.nbytes == steps * 256 * ((10 + 1) * 30 * 2 + 1) + 262_144 * (8 + 4 + 4 + 1)
    assert frames.nbytes < full.nbytes / 5
    config = ddpg.DDPGConfig(num_envs=256, buffer_size=262_144, n_step=3, max_replay_gib=0.1)
    with pytest.raises(ValueError, match="replay memory estimate 0.17 GiB"):
        offpolicy.replay_layout(config, _WindowEnv(30, 10), frames.example)


def test_auto_picks_frames_only_for_a_window_observation():
    paper, reference = make_env("paper", "continuous"), make_env("reference", "continuous")
    assert paper.observation_window == (30, 10) and reference.observation_window is None
    assert frame_replay.resolve("auto", paper) == "frames"
    assert frame_replay.resolve("auto", reference) == "full"
    assert frame_replay.resolve("auto", paper, structured=True) == "full"
    with pytest.raises(ValueError, match="obs_storage='frames' needs an env whose observation is a sliding"):
        frame_replay.resolve("frames", reference)
    with pytest.raises(ValueError, match="critic_input=state"):
        frame_replay.resolve("frames", paper, structured=True)
    with pytest.raises(ValueError, match="obs_storage='rows'"):
        dqn.validate(dqn.DQNConfig(obs_storage="rows"))


def test_the_paper_env_keeps_the_window_contract():
    """What frame storage relies on, on the real env: a step appends T rows to the window
    (``final_obs``), the next observation is that window unless the episode ended, and a reset
    shows one row H times."""
    env = make_env("paper", "continuous")
    history, per_step = env.observation_window
    params = env.default_params.replace(max_steps=3)
    obs, state = compiled_reset(env, 16)(jax.random.key(0), params)
    step = compiled_step(env)
    np.testing.assert_array_equal(obs, np.broadcast_to(obs[:, :1], obs.shape))
    key, ends = jax.random.key(1), 0
    for _ in range(7):
        key, k_act, k_step = jax.random.split(key, 3)
        action = env.action_space.sample(k_act, (16,))
        new, state, _, _, _, info = step(k_step, state, action, params)
        final, done = np.asarray(info["final_obs"]), np.asarray(info["episode_done"])
        np.testing.assert_array_equal(final[:, :history - per_step], np.asarray(obs)[:, per_step:])
        np.testing.assert_array_equal(np.asarray(new)[~done], final[~done])
        np.testing.assert_array_equal(np.asarray(new)[done], np.broadcast_to(new[done][:, :1], new[done].shape))
        obs, ends = new, ends + int(done.sum())
    assert ends >= 16


def test_the_best_checkpoints_policy_state_holds_no_replay_storage():
    full, frames = _layouts((30, 10), 30, 8, 64, 3)
    for layout in (full, frames):
        buffer, window = layout.init()
        state = {"buffer": jax.tree.map(lambda x: x[None], buffer), "params": jnp.ones((1, 5))}
        slim = runs.policy_state(state)
        stored = sum(x.nbytes for x in jax.tree.leaves(slim["buffer"]))
        assert stored <= 64 and type(slim["buffer"]) is type(buffer)     # counters, per-env ages
        assert jax.tree.structure(jax.eval_shape(runs.policy_state, state)) == jax.tree.structure(slim)
