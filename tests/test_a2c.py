"""A2C on the probe environments: what each probe implies, truncation, vmap over seeds, config checks.

Each training run is compiled once per module (fixtures) and shared, at XLA's
lowest backend optimisation level (the probes' programs are tiny; compiling,
not running, dominates a CPU test run).
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import probes
from jaxfrenet.agents import a2c
from jaxfrenet.agents.onpolicy import actor_critic

GAMMA = 0.9
FAST = {"xla_backend_optimization_level": 0}
# 32 envs x 5 steps (A2C's n), one RMSprop step per update, 300 updates; tiny MLPs.  The
# learning rate is annealed and advantages normalised so the final policy settles (with a
# constant rate, single-step A2C still jitters by ~0.1 in the action after 300 updates).
CFG = a2c.A2CConfig(
    total_timesteps=32 * 5 * 300, num_envs=32, num_steps=5, learning_rate=5e-3, anneal_lr=True, gamma=GAMMA,
    ent_coef=0.0, normalize_advantages=True, reward_scale=1.0, network="mlp", mlp_hidden=(16, 16))


def _compile(config, env, vmapped=False):
    train = a2c.make_train(config, env, None)
    if vmapped:
        return jax.jit(jax.vmap(train)).lower(jax.random.split(jax.random.key(0), 2)).compile(FAST)
    return jax.jit(train).lower(jax.random.key(0)).compile(FAST)


def _trained(env, config=CFG, seed=0):
    train = _compile(config, env)
    runner_state, metrics = train(jax.random.key(seed))
    return train, runner_state, jax.device_get(metrics)


def _policy_value(runner_state, config, env, obs):
    """``(mean [n, A], std [A], value [n])`` of the trained network at ``obs``."""
    obs = jnp.asarray(obs, jnp.float32).reshape((-1,) + tuple(env.observation_shape))
    mean, log_std, value = actor_critic(config, env).apply(runner_state.params, obs)
    return np.asarray(mean), np.exp(np.asarray(log_std)), np.asarray(value)


def _run(probe, config=CFG):
    env = probe()
    return (env,) + _trained(env, config)


@pytest.fixture(scope="module")
def target():
    return _run(probes.Target)


# ----------------------------------------------------------------------------- values
def test_constant_reward_value_is_one():
    env, _, rs, metrics = _run(probes.ConstantReward)
    np.testing.assert_allclose(_policy_value(rs, CFG, env, [0.0])[2], 1.0, atol=0.05)
    assert float(metrics["success_rate"][-1]) == 1.0


def test_observation_reward_value_follows_the_observation():
    env, _, rs, _ = _run(probes.ObservationReward)
    np.testing.assert_allclose(_policy_value(rs, CFG, env, [-1.0, 1.0])[2], [-1.0, 1.0], atol=0.1)


def test_two_step_value_is_discounted():
    env, _, rs, _ = _run(probes.TwoStep)
    np.testing.assert_allclose(_policy_value(rs, CFG, env, [0.0, 1.0])[2], [GAMMA, 1.0], atol=0.1)


def test_truncation_is_bootstrapped():
    """V = 1 / (1 - gamma) = 10; without the bootstrap at truncation it would be ~3.6."""
    env, _, rs, _ = _run(probes.Truncation)
    np.testing.assert_allclose(_policy_value(rs, CFG, env, [0.0])[2], 1.0 / (1.0 - GAMMA), rtol=0.1)


# ----------------------------------------------------------------------------- actions
def test_action_reward_finds_the_best_action():
    env, _, rs, _ = _run(probes.ActionReward)
    mean, std, _ = _policy_value(rs, CFG, env, [0.0])
    np.testing.assert_allclose(mean, 0.5, atol=0.1)
    np.testing.assert_allclose(np.asarray(a2c.make_policy(rs, CFG, env)(jnp.zeros((1, 1)), None)),
                               0.5, atol=0.1)


def test_target_action_tracks_the_observation(target):
    env, _, rs, metrics = target
    obs = np.linspace(-0.6, 0.6, 7)
    np.testing.assert_allclose(_policy_value(rs, CFG, env, obs)[0][:, 0], obs, atol=0.1)
    assert float(metrics["episode_return"][-1]) > -0.15   # -E[(a - t)^2]; random: ~ -0.55


# ----------------------------------------------------------------------------- metrics, seeds
def test_metrics_are_per_update_scalars(target):
    _, _, _, m = target
    n = CFG.total_timesteps // (CFG.num_envs * CFG.num_steps)
    for k in ("episode_return", "episode_length", "success_rate", "episodes", "policy_loss",
              "value_loss", "entropy", "approx_kl", "grad_norm", "env_steps", "learning_rate"):
        assert m[k].shape == (n,), k
    np.testing.assert_array_equal(m["env_steps"], np.arange(1, n + 1) * CFG.num_envs * CFG.num_steps)
    np.testing.assert_array_equal(m["episodes"], CFG.num_envs * CFG.num_steps)
    np.testing.assert_allclose(m["learning_rate"][0], CFG.learning_rate)
    assert np.all(np.diff(m["learning_rate"]) < 0)          # anneal_lr=True here
    # Each RMSprop step moves the policy: never zero, never far (the first steps are the
    # largest: RMSprop's average of squared gradients starts at 0, PyTorch/SB3 style).
    assert np.all(m["approx_kl"][: n // 2] > 0) and np.all(m["approx_kl"] < 0.5)


def test_vmap_over_seeds_matches_separate_runs(target):
    env, train, _, _ = target
    keys = jax.random.split(jax.random.key(7), 2)
    batched_state, batched_metrics = _compile(CFG, env, vmapped=True)(keys)
    for i in range(2):
        state, metrics = train(keys[i])
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b[i], rtol=1e-5, atol=1e-5),
                     state.params, batched_state.params)
        for k in ("episode_return", "value_loss", "approx_kl"):
            np.testing.assert_allclose(metrics[k], batched_metrics[k][i], rtol=1e-4, atol=1e-6)
    assert not np.allclose(batched_metrics["policy_loss"][0], batched_metrics["policy_loss"][1])


# ----------------------------------------------------------------------------- config errors
@pytest.mark.parametrize("change, field", [
    ({"num_steps": 0}, "num_steps"),
    ({"total_timesteps": 100}, "total_timesteps"),
    ({"gae_lambda": -0.1}, "gae_lambda"),
    ({"rmsprop_alpha": 1.5}, "rmsprop_alpha"),
    ({"rmsprop_eps": 0.0}, "rmsprop_eps"),
    ({"network": "transformer"}, "network"),
])
def test_bad_config_raises_naming_the_field(change, field):
    with pytest.raises(ValueError, match=field):
        a2c.make_learner(dataclasses.replace(CFG, **change), probes.Target(), None)


def test_discrete_env_is_rejected():
    with pytest.raises(ValueError, match="continuous"):
        a2c.make_learner(CFG, probes.ActionReward("discrete"), None)
