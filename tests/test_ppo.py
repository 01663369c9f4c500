"""What is PPO's own: the rollout's goal bootstrap, the Target probe's policy and metrics, the conv
encoder, its config checks.  What every learner must do is tests/test_learners.py's."""

import jax
import jax.numpy as jnp
import numpy as np
import probes
import pytest
from test_learners import CONFIGS, changed, compiled, policy_value, trained

from jaxfrenet.agents import ppo
from jaxfrenet.agents.onpolicy import actor_critic, collect_rollout

NAME = "ppo"
CFG = CONFIGS[NAME]


@pytest.fixture(scope="module")
def target():
    return trained(NAME, "Target")


def test_rollout_bootstraps_a_goal_only_when_asked():
    """One-step ActionReward episodes succeed where |a - 0.5| < 0.1: with
    bootstrap_at_goal those are stored as not terminated (GAE then bootstraps
    them from V(final_obs)), the failures stay terminated; every step is done."""
    env = probes.ActionReward()
    net = actor_critic(CFG, env)
    obs, state = env.reset_batch(jax.random.key(0), None, 256)
    params = net.init(jax.random.key(1), obs)
    rollout = jax.jit(collect_rollout, static_argnums=(0, 2, 7, 8, 9))
    for goal in (False, True):
        *_, traj, _ = rollout(net, params, env, None, state, obs, jax.random.key(2), 2, 1.0, goal)
        success = np.asarray(traj.reward) > 0.99
        assert 0 < success.sum() < success.size                 # both kinds occur
        assert np.asarray(traj.done).all()
        np.testing.assert_array_equal(np.asarray(traj.terminated), ~success if goal else True)


# ----------------------------------------------------------------------------- actions
def test_target_action_tracks_the_observation(target):
    env, _, _, rs, metrics = target
    obs = np.linspace(-0.6, 0.6, 7)
    mean = policy_value(rs, CFG, env, obs)[0][:, 0]
    np.testing.assert_allclose(mean, obs, atol=0.1)
    assert float(metrics["episode_return"][-1]) > -0.1    # -E[(a - t)^2]; random: ~ -0.55


def test_stochastic_policy_samples_around_the_mean_and_stays_in_the_box(target):
    env, _, _, rs, _ = target
    act = ppo.make_policy(rs, CFG, env, deterministic=False)
    obs = jnp.full((4096, 1), 0.3)
    a = np.asarray(act(obs, jax.random.key(1)))
    assert a.shape == (4096, 1) and a.min() >= -1.0 and a.max() <= 1.0
    mean, std, _ = policy_value(rs, CFG, env, [0.3])
    assert 0.0 < a.std() and abs(a.std() - std[0]) < 0.1 * std[0]
    np.testing.assert_allclose(a.mean(), mean[0, 0], atol=5 * std[0] / 64)   # 5 standard errors
    with pytest.raises(ValueError, match="key"):
        act(obs, None)


# ----------------------------------------------------------------------------- metrics
def test_metrics_anneal_the_rate_and_keep_the_steps_small(target):
    *_, m = target
    np.testing.assert_array_equal(m["episodes"], 256)       # 32 one-step episodes end on every step
    assert np.all(np.isfinite(m["value_loss"])) and np.all(m["approx_kl"] < 0.1)
    assert np.all(np.diff(m["learning_rate"]) < 0)        # annealed
    assert float(m["success_rate"][-1]) > float(m["success_rate"][0])


# ----------------------------------------------------------------------------- conv encoder
def test_conv_encoder_learns_target_from_2d_observations():
    """``network='auto'`` picks the paper's conv encoder for [time, features] observations."""
    env = probes.AsTimeSeries(probes.Target(), rows=4)
    config = changed(CFG, network="auto", conv_features=8, ego_conv_features=2,
                   conv_kernel=2, conv_stride=2, conv_hidden=(16,), shared_encoder=True)
    assert actor_critic(config, env).encoder.kind == "conv"
    rs, _ = compiled(ppo.make_train(config, env, None))(jax.random.key(0))
    obs = np.linspace(-0.6, 0.6, 5)
    np.testing.assert_allclose(policy_value(rs, config, env, env.show(obs[:, None]))[0][:, 0], obs, atol=0.15)


# ----------------------------------------------------------------------------- config errors
@pytest.mark.parametrize("change, field", [
    ({"num_minibatches": 3}, "num_minibatches"),
    ({"clip_eps": 0.0}, "clip_eps"),
    ({"learning_rate": -1.0}, "learning_rate"),
    ({"network": "conv"}, "network='conv'"),
    ({"mlp_activation": "sigmoid"}, "mlp_activation"),
])
def test_bad_config_raises_naming_the_field(change, field):
    with pytest.raises(ValueError, match=field):
        ppo.make_learner(changed(CFG, **change), probes.Target(), None)
