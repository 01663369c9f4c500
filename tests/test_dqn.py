"""What is Double DQN's own: the target against a hand computation, every action's Q, the conv
encoder's float16 replay, epsilon, the target network, its config checks.  What every learner
must do is tests/test_learners.py's."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import probes
import pytest
from test_learners import CONFIGS, changed, trained

from jaxfrenet.agents import dqn

NAME = "dqn"
CFG = CONFIGS[NAME]


def _q(runner_state, config, env, obs):
    """Q [n_obs, num_actions] of the online network at flat probe observations ``obs``."""
    network = dqn._network(config, env)
    obs = jnp.asarray(obs, jnp.float32).reshape(-1, 1)
    if isinstance(env, probes.AsTimeSeries):
        obs = env.show(obs)
    return np.asarray(network.apply(runner_state.params, obs))


def test_double_q_target_matches_a_hand_computation():
    next_q_online = jnp.asarray([[1.0, 5.0, 2.0],     # online picks 1
                                 [9.0, 0.0, 3.0],     # online picks 0
                                 [0.0, 1.0, 7.0]])    # online picks 2, but the episode terminated
    next_q_target = jnp.asarray([[4.0, -2.0, 8.0],    # -> evaluates action 1: -2 (max would be 8)
                                 [0.5, 6.0, 1.0],     # -> 0.5 (max would be 6)
                                 [3.0, 3.0, 3.0]])
    reward = jnp.asarray([1.0, -1.0, 10.0])
    discount = jnp.asarray([0.5, 0.5, 0.0])             # gamma = 0.5; the 3rd terminated
    y = dqn.double_q_target(reward, discount, next_q_online, next_q_target)
    np.testing.assert_allclose(np.asarray(y), [1.0 + 0.5 * -2.0, -1.0 + 0.5 * 0.5, 10.0])
    # Plain DQN (next_q_online = next_q_target) takes the target's own max.
    y_max = dqn.double_q_target(reward, discount, next_q_target, next_q_target)
    np.testing.assert_allclose(np.asarray(y_max), [1.0 + 0.5 * 8.0, -1.0 + 0.5 * 6.0, 10.0])


@pytest.fixture(scope="module")
def action_reward():
    """ActionReward shown as [3, 2] observations: the conv encoder and float16 2-D replay."""
    env, config, _, rs, metrics = trained(NAME, "ActionReward")
    return env, config, rs, metrics


def test_constant_reward_q_is_one_for_every_action():
    env, config, _, rs, _ = trained(NAME, "ConstantReward")
    np.testing.assert_allclose(_q(rs, config, env, [0.0]), 1.0, atol=0.1)


def test_action_reward_learns_both_actions_through_the_conv_encoder(action_reward):
    env, config, rs, m = action_reward
    assert rs.buffer.data.obs.dtype == jnp.float16 and rs.buffer.data.action.dtype == jnp.int32
    assert "vehicle_conv" in rs.params["params"]["encoder"]
    np.testing.assert_allclose(_q(rs, config, env, [0.0])[0], [0.0, 1.0], atol=0.1)
    # Greedy after exploration: the last updates are almost all right.
    assert np.mean(m["success_rate"][-20:]) > 0.9


def test_counters_and_epsilon(action_reward):
    env, _, rs, m = action_reward
    learning = m["env_steps"] >= CFG.learning_starts
    assert np.all(np.isnan(m["loss"][~learning])) and np.all(np.isfinite(m["loss"][learning]))
    np.testing.assert_array_equal(m["grad_steps"], np.cumsum(learning * CFG.gradient_steps))
    # epsilon(env steps before the update): 1 -> 0.05 over 30 % of the run, then flat.
    decay = CFG.exploration_fraction * CFG.total_timesteps
    expect = np.clip(1.0 - 0.95 * (m["env_steps"] - CFG.num_envs) / decay, 0.05, 1.0)
    np.testing.assert_allclose(m["epsilon"], expect, rtol=1e-5)
    assert int(rs.grad_steps) == m["grad_steps"][-1]


def test_target_network_follows_every_interval():
    """Hard copies (tau = 1): the target equals the online net right after a copy."""
    *_, rs, _ = trained(NAME, "ConstantReward")
    steps = int(rs.grad_steps)
    # 16 envs x 600 updates, learning from update 16 on, 2 steps each: 1170 steps, last copy at 1170.
    assert steps % CFG.target_update_interval == 0
    for a, b in zip(jax.tree.leaves(rs.params), jax.tree.leaves(rs.target_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_epsilon_greedy_policy(action_reward):
    env, config, rs, _ = action_reward
    act = dqn.make_policy(rs, dataclasses.replace(config, end_e=1.0), env, deterministic=False)
    a = np.asarray(act(env.show(jnp.zeros((2000, 1))), jax.random.key(0)))
    assert a.dtype == np.int32 and set(a.tolist()) == {0, 1}
    assert 0.4 < a.mean() < 0.6                       # epsilon 1: uniform over 2 actions
    with pytest.raises(ValueError, match="key"):
        act(env.show(jnp.zeros((1, 1))))


@pytest.mark.parametrize("field, value, match", [
    ("loss", "l1", "loss='l1'"),
    ("tau", 0.0, "tau=0"),
    ("end_e", 1.5, "end_e=1.5 must be in"),
    ("target_update_interval", 0, "target_update_interval=0 must be a positive integer"),
    ("network", "resnet", "network='resnet'"),
    ("buffer_size", 10**9, "replay memory estimate"),
])
def test_bad_config_raises_naming_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        dqn.make_learner(changed(CFG, **{field: value}), probes.ConstantReward("discrete"), None)
