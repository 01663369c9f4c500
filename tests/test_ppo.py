"""What is PPO's own: the rollout's goal bootstrap, the Target probe's policy and metrics, the conv
encoder, its config checks.  What every learner must do is tests/test_learners.py's."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import probes
from jaxfrenet.agents import networks, ppo
from jaxfrenet.agents.onpolicy import actor_critic, collect_rollout
from test_learners import CONFIGS, changed, compiled, policy_value, trained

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


def test_conv1d_matches_flax_conv():
    """networks.Conv1D (the conv encoder's convolution as a matmul) equals nn.Conv, parameters and all."""
    x = jax.random.normal(jax.random.key(0), (5, 30, 7))

    @jax.jit
    def both(x):
        out = []
        for k, s in ((3, 1), (10, 10), (4, 3)):        # overlapping, reshape, strided windows
            ours = networks.Conv1D(6, k, s)
            ref = nn.Conv(6, (k,), strides=(s,), padding="VALID",
                          kernel_init=nn.initializers.orthogonal(np.sqrt(2.0)))
            params, ref_params = ours.init(jax.random.key(1), x), ref.init(jax.random.key(1), x)
            out.append((params, ref_params, ours.apply(params, x), ref.apply(params, x)))
        return out

    for params, ref_params, y, y_ref in both(x):
        jax.tree.map(np.testing.assert_array_equal, params, ref_params)
        np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)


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


def test_conv_kernel_longer_than_the_history_is_rejected():
    with pytest.raises(ValueError, match="conv_kernel"):
        ppo.make_learner(changed(CFG, network="conv", conv_kernel=5),
                         probes.AsTimeSeries(probes.Target(), rows=4), None)


def test_auto_conv_window_fits_both_presets():
    """conv_kernel = conv_stride = 0: a window per RL step on the paper preset's 30 rows, the
    released code's kernel 2, stride 1 on the reference preset's 5 (the default config of every
    learner must build on both)."""
    from jaxfrenet import HighwayEnv
    from jaxfrenet.agents import a2c, ddpg, dqn, networks, trpo
    want = {"paper": (10, 10), "reference": (2, 1)}
    for preset, window in want.items():
        for mode, configs in (("continuous", (ppo.PPOConfig(), a2c.A2CConfig(), trpo.TRPOConfig(), ddpg.DDPGConfig())),
                              ("discrete", (dqn.DQNConfig(),))):
            env = HighwayEnv(preset, action_mode=mode)
            for config in configs:
                spec = networks.encoder_spec(config.encoder, env)
                assert (spec.kernel, spec.stride) == window, (preset, type(config).__name__)
    # An explicit window is kept.
    spec = networks.encoder_spec(networks.EncoderConfig(conv_kernel=3, conv_stride=2), HighwayEnv())
    assert (spec.kernel, spec.stride) == (3, 2)
