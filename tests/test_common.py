"""Shared learner pieces: GAE against a Python loop, polyak, schedules, episode metrics."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfrenet.agents.common import episode_metrics, finish_episode_metrics, gae, linear_schedule, polyak
from jaxfrenet.training.runlog import chunk_metrics


def gae_loop(rewards, values, next_values, terminated, done, gamma, lam):
    T, B = rewards.shape
    adv = np.zeros((T, B))
    for b in range(B):
        acc = 0.0
        for t in reversed(range(T)):
            delta = rewards[t, b] + gamma * (1 - terminated[t, b]) * next_values[t, b] - values[t, b]
            acc = delta + gamma * lam * (1 - done[t, b]) * acc
            adv[t, b] = acc
    return adv, adv + values


@pytest.mark.parametrize("lam", [0.0, 0.95, 1.0])
def test_gae_matches_python_loop_with_truncation_and_termination_mixed(lam):
    rng = np.random.default_rng(0)
    T, B = 17, 6
    rewards = rng.normal(size=(T, B))
    values = rng.normal(size=(T, B))
    next_values = np.roll(values, -1, axis=0) + rng.normal(0, 0.1, (T, B))
    terminated = rng.uniform(size=(T, B)) < 0.1
    truncated = (rng.uniform(size=(T, B)) < 0.1) & ~terminated
    done = terminated | truncated
    adv, ret = gae(*(jnp.asarray(x, jnp.float32) for x in (rewards, values, next_values)),
                   jnp.asarray(terminated), jnp.asarray(done), 0.99, lam)
    e_adv, e_ret = gae_loop(rewards, values, next_values, terminated, done, 0.99, lam)
    np.testing.assert_allclose(np.asarray(adv), e_adv, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(ret), e_ret, rtol=1e-4, atol=1e-4)


def test_truncation_bootstraps_and_termination_does_not():
    z = jnp.zeros((1, 2))
    next_v = jnp.full((1, 2), 10.0)
    adv, ret = gae(z, z, next_v, jnp.asarray([[True, False]]), jnp.asarray([[True, True]]), 0.9, 0.95)
    np.testing.assert_allclose(np.asarray(ret), [[0.0, 9.0]])


def test_polyak_and_schedule():
    t = {"w": jnp.zeros(3)}
    o = {"w": jnp.ones(3)}
    np.testing.assert_allclose(np.asarray(polyak(t, o, 0.1)["w"]), 0.1)
    f = linear_schedule(1.0, 0.1, 10)
    assert float(f(0)) == 1.0 and float(f(5)) == pytest.approx(0.55) and float(f(50)) == pytest.approx(0.1)


def test_episode_metrics_average_only_finished_episodes():
    info = {"episode_done": jnp.asarray([[True, False], [False, True]]),
            "episode_return": jnp.asarray([[3.0, 99.0], [99.0, 5.0]]),
            "episode_length": jnp.asarray([[2, 9], [9, 4]]),
            "success": jnp.asarray([[True, True], [True, False]])}
    m = finish_episode_metrics(episode_metrics(info))
    assert float(m["episodes"]) == 2 and float(m["episode_return"]) == 4.0
    assert float(m["episode_length"]) == 3.0 and float(m["success_rate"]) == 0.5
    none = finish_episode_metrics(episode_metrics(jax.tree.map(lambda x: x & False if x.dtype == bool else x, info)))
    assert np.isnan(float(none["episode_return"]))
    assert "invalid_actions" not in m                   # an env that flags none reports none


def test_invalid_actions_are_counted_per_batch_and_summed_per_chunk():
    info = {"episode_done": jnp.zeros((3, 4), bool), "episode_return": jnp.zeros((3, 4)),
            "episode_length": jnp.zeros((3, 4), jnp.int32), "success": jnp.zeros((3, 4), bool),
            "invalid_action": jnp.asarray([[True, False, False, True], [False] * 4, [True, True, True, False]])}
    m = finish_episode_metrics(episode_metrics(info))
    assert float(m["invalid_actions"]) == 5.0
    # A chunk of 2 updates x 2 seeds: each seed's total over the chunk, then the seeds' mean.
    chunk = chunk_metrics({"invalid_actions": np.asarray([[1.0, 0.0], [2.0, 4.0]]),
                           "episodes": np.ones((2, 2)), "episode_return": np.ones((2, 2))})
    assert chunk["invalid_actions"] == 3.5
