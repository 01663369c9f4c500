"""Double DQN: the target against a hand computation, the probes, vmap over seeds, config checks.

Every compiled training run is built once per module (fixtures) and shared;
networks are tiny MLPs and budgets a few hundred updates of 16 envs.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import probes
from jaxfrenet.agents import dqn
from test_ddpg import AsTimeSeries

GAMMA = 0.9
# The probes' observations are constant (often 0), so Q moves only as fast as
# Adam moves the biases (~lr per step): hence the large learning rate.
CFG = dqn.DQNConfig(
    total_timesteps=16 * 600, num_envs=16, batch_size=64, gradient_steps=2, buffer_size=2048,
    learning_starts=256, learning_rate=1e-2, gamma=GAMMA, target_update_interval=10,
    reward_scale=1.0, exploration_fraction=0.3, n_step=1, network="mlp", mlp_hidden=(32,),
    q_hidden=(32,))


def _trained(env, config=CFG, seed=0):
    train = jax.jit(dqn.make_train(config, env, None))
    runner_state, metrics = train(jax.random.key(seed))
    return train, runner_state, jax.device_get(metrics)


def _q(runner_state, config, env, obs):
    """Q [n_obs, num_actions] of the online network at flat probe observations ``obs``."""
    network = dqn._network(config, env)
    obs = jnp.asarray(obs, jnp.float32).reshape(-1, 1)
    if isinstance(env, AsTimeSeries):
        obs = env._show(obs)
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
def constant():
    env = probes.ConstantReward("discrete")
    return (env,) + _trained(env)


CONV = dict(network="auto", conv_kernel=2, conv_stride=1, conv_features=8, ego_conv_features=4,
            conv_hidden=(32,))


@pytest.fixture(scope="module")
def action_reward():
    """ActionReward shown as [3, 2] observations: the conv encoder and float16 2-D replay."""
    env = AsTimeSeries(probes.ActionReward("discrete"))
    config = dataclasses.replace(CFG, **CONV)
    return (env, config) + _trained(env, config)


def test_constant_reward_q_is_one(constant):
    env, _, rs, _ = constant
    np.testing.assert_allclose(_q(rs, CFG, env, [0.0]), 1.0, atol=0.1)


def test_two_step_q_is_discounted_with_3_step_returns():
    """3-step transitions cut at the episode end: Q(0) = gamma, Q(1) = 1."""
    env = probes.TwoStep("discrete")
    config = dataclasses.replace(CFG, n_step=3)
    _, rs, _ = _trained(env, config)
    np.testing.assert_allclose(_q(rs, config, env, [0.0]), GAMMA, atol=0.1)
    np.testing.assert_allclose(_q(rs, config, env, [1.0]), 1.0, atol=0.1)


def test_truncation_is_bootstrapped():
    """Q = 1 / (1 - gamma) = 10; without the bootstrap at truncation it would be 1 / (1 - 0.8 gamma) = 3.6."""
    env = probes.Truncation("discrete")
    config = dataclasses.replace(CFG, total_timesteps=16 * 1000, target_update_interval=20)
    _, rs, _ = _trained(env, config)
    # The greedy action's Q (the other is rarely taken once epsilon is small).
    np.testing.assert_allclose(_q(rs, config, env, [0.0]).max(), 1.0 / (1.0 - GAMMA), rtol=0.1)


def test_action_reward_picks_the_right_action(action_reward):
    env, config, _, rs, m = action_reward
    assert rs.buffer.data.obs.dtype == jnp.float16 and rs.buffer.data.action.dtype == jnp.int32
    assert "vehicle_conv" in rs.params["params"]["encoder"]
    np.testing.assert_allclose(_q(rs, config, env, [0.0])[0], [0.0, 1.0], atol=0.1)
    act = dqn.make_policy(rs, config, env)
    np.testing.assert_array_equal(np.asarray(act(env._show(jnp.zeros((4, 1))))), 1)
    # Greedy after exploration: the last updates are almost all right.
    assert np.mean(m["success_rate"][-20:]) > 0.9


def test_vmap_over_seeds_matches_separate_runs(constant):
    env, train, _, _ = constant
    keys = jax.random.split(jax.random.key(7), 2)
    rs_v, m_v = jax.jit(jax.vmap(train))(keys)
    for i in range(2):
        rs_i, m_i = train(keys[i])
        for a, b in zip(jax.tree.leaves(rs_i.params), jax.tree.leaves(rs_v.params)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b[i]), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.asarray(m_i["loss"]), np.asarray(m_v["loss"][i]), rtol=1e-4, atol=1e-6)
    # Different seeds do train differently.
    # (all weights: biases start at zero, and some stay there on a probe)
    flat = lambda p, i: np.concatenate([np.ravel(x[i]) for x in jax.tree.leaves(p)])
    assert not np.allclose(flat(rs_v.params, 0), flat(rs_v.params, 1))


def test_metrics_counters_and_epsilon(action_reward):
    env, _, _, rs, m = action_reward
    n = CFG.total_timesteps // CFG.num_envs
    np.testing.assert_array_equal(m["env_steps"], CFG.num_envs * np.arange(1, n + 1))
    learning = m["env_steps"] >= CFG.learning_starts
    assert np.all(np.isnan(m["loss"][~learning])) and np.all(np.isfinite(m["loss"][learning]))
    np.testing.assert_array_equal(m["grad_steps"], np.cumsum(learning * CFG.gradient_steps))
    # epsilon(env steps before the update): 1 -> 0.05 over 30 % of the run, then flat.
    decay = CFG.exploration_fraction * CFG.total_timesteps
    expect = np.clip(1.0 - 0.95 * (m["env_steps"] - CFG.num_envs) / decay, 0.05, 1.0)
    np.testing.assert_allclose(m["epsilon"], expect, rtol=1e-5)
    assert int(rs.grad_steps) == m["grad_steps"][-1]


def test_target_network_follows_every_interval(constant):
    """Hard copies (tau = 1): the target equals the online net right after a copy."""
    env, _, rs, _ = constant
    steps = int(rs.grad_steps)
    # 16 envs x 600 updates, learning from update 16 on, 2 steps each: 1170 steps, last copy at 1170.
    assert steps % CFG.target_update_interval == 0
    for a, b in zip(jax.tree.leaves(rs.params), jax.tree.leaves(rs.target_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_epsilon_greedy_policy(action_reward):
    env, config, _, rs, _ = action_reward
    act = dqn.make_policy(rs, dataclasses.replace(config, end_e=1.0), env, deterministic=False)
    a = np.asarray(act(env._show(jnp.zeros((2000, 1))), jax.random.key(0)))
    assert a.dtype == np.int32 and set(a.tolist()) == {0, 1}
    assert 0.4 < a.mean() < 0.6                       # epsilon 1: uniform over 2 actions
    with pytest.raises(ValueError, match="key"):
        act(env._show(jnp.zeros((1, 1))))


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
        dqn.make_learner(dataclasses.replace(CFG, **{field: value}), probes.ConstantReward("discrete"), None)


def test_continuous_env_is_refused():
    with pytest.raises(ValueError, match="discrete action space"):
        dqn.make_learner(CFG, probes.ConstantReward(), None)
