"""Metrics against hand-computed episodes."""
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfrenet import metrics as M


def _info(speed, jerk=0.0, yaw=0.0, ttc=np.inf, alive=True, done=False, collision=False, T=10, B=1):
    full = lambda x, dt=jnp.float32: jnp.broadcast_to(jnp.asarray(x, dt), (B, T))
    return {"ticks": {"speed": full(speed), "jerk": full(jerk), "yaw_rate": full(yaw), "ttc": full(ttc),
                      "alive": full(alive, bool)},
            "episode_done": jnp.full((B,), done), "collision": jnp.full((B,), collision),
            "offroad": jnp.zeros((B,), bool), "success": jnp.full((B,), done and not collision),
            "episode_return": jnp.ones((B,)), "episode_length": jnp.ones((B,), jnp.int32),
            "distance": jnp.ones((B,))}


def test_constant_speed_episode():
    acc = M.init(1)
    for t in range(5):
        acc = M.update(acc, _info(speed=10.0, done=(t == 4)))
    s = M.scores(acc)
    assert float(s["speed"][0]) == pytest.approx(100 * (1 - 3.89 / 13.89), rel=1e-5)
    assert float(s["comfort"][0]) == pytest.approx(100.0)
    assert float(s["safety"][0]) == 100.0            # never closing on a leader
    assert float(s["average"][0]) == pytest.approx((float(s["speed"][0]) + 200) / 3)


def test_known_jerk_and_yaw_rate():
    acc = M.update(M.init(1), _info(speed=13.89, jerk=2.0, yaw=-0.1, done=True))
    s = M.scores(acc)
    assert float(s["comfort"][0]) == pytest.approx(100 * (1 - 0.5 * 2 / 5 - 0.5 * 0.1 / 0.5), rel=1e-5)
    assert float(s["speed"][0]) == pytest.approx(100.0)


def test_known_ttc_sequence():
    ttc = np.array([[np.inf, 4.0, 2.0, 1.0, 0.5, np.inf]], np.float32)   # closing on 4 ticks
    info = _info(speed=12.0, T=6, done=True)
    info["ticks"]["ttc"] = jnp.asarray(ttc)
    s = M.scores(M.update(M.init(1), info))
    expected = 100 / 4 * ((1 - 1 / 4) + (1 - 1 / 2) + 0 + 0)
    assert float(s["safety"][0]) == pytest.approx(expected, rel=1e-5)


def test_collision_scores_zero_safety_and_later_episodes_are_ignored():
    acc = M.update(M.init(2), _info(speed=10.0, collision=True, done=True, B=2))
    first = M.scores(acc)
    acc = M.update(acc, _info(speed=0.0, jerk=100.0, done=True, B=2))      # after the auto-reset
    again = M.scores(acc)
    assert float(first["safety"][0]) == 0.0 and bool(first["collision"][0])
    for k in M.METRICS:
        np.testing.assert_array_equal(np.asarray(first[k]), np.asarray(again[k]))


def test_ticks_after_the_end_within_a_step_do_not_count():
    info = _info(speed=10.0, T=4, done=True)
    info["ticks"]["speed"] = jnp.asarray([[10.0, 10.0, 0.0, 0.0]])
    info["ticks"]["alive"] = jnp.asarray([[True, True, False, False]])
    s = M.scores(M.update(M.init(1), info))
    assert float(s["mean_speed"][0]) == pytest.approx(10.0)


def test_scores_are_clipped_to_percentages():
    s = M.scores(M.update(M.init(1), _info(speed=40.0, jerk=50.0, done=True)))
    assert float(s["speed"][0]) == 0.0 and float(s["comfort"][0]) == 0.0


def test_the_episodes_own_minimum_ttc_reading():
    """"min TTC" read as the episode's smallest: (1/n) sum (1 - min / TTC_i) over the closing ticks,
    over two steps (the minimum arrives in the second)."""
    first = np.array([[np.inf, 4.0, 2.0]], np.float32)
    second = np.array([[1.0, np.inf, 8.0]], np.float32)
    p = M.MetricParams(ttc_min_from_episode=True)
    acc = M.init(1)
    for ttc, done in ((first, False), (second, True)):
        info = _info(speed=12.0, T=3, done=done)
        info["ticks"]["ttc"] = jnp.asarray(ttc)
        acc = M.update(acc, info, p)
    closing = np.array([4.0, 2.0, 1.0, 8.0])
    expected = 100 * np.mean(1 - closing.min() / closing)
    assert float(M.scores(acc, p)["safety"][0]) == pytest.approx(expected, rel=1e-5)


def test_stacked_readings_score_as_each_reading_alone():
    import jax
    readings = [M.MetricParams(ttc_min=t, max_jerk=j) for t in (1.0, 3.0) for j in (2.0, 10.0)]
    readings.append(M.MetricParams(ttc_min_from_episode=True))
    stacked = M.stack(readings)
    assert M.num_readings(stacked) == 5 and M.num_readings(readings[0]) is None
    info = _info(speed=11.0, jerk=1.5, yaw=0.05, T=4, done=True, B=3)
    info["ticks"]["ttc"] = jnp.asarray(np.array([[3.0, 1.5, np.inf, 6.0]] * 3, np.float32))
    acc = jax.vmap(lambda _: M.init(3))(jnp.arange(5))
    out = jax.vmap(M.scores)(jax.vmap(M.update, in_axes=(0, None, 0))(acc, info, stacked), stacked)
    for i, p in enumerate(readings):
        alone = M.scores(M.update(M.init(3), info, p), p)
        for k in M.METRICS:
            np.testing.assert_allclose(np.asarray(out[k][i]), np.asarray(alone[k]), rtol=1e-6, err_msg=k)
