"""PPO on the probe environments: what each probe implies, truncation, vmap over seeds, config checks.

Each training run is compiled once per module (fixtures) and shared.  The
probes' programs are tiny, so they are compiled at XLA's lowest backend
optimisation level: about half the compile time, and what dominates a CPU
test run is compiling, not running.
"""
import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import probes
from jaxfrenet.agents import networks, ppo
from jaxfrenet.agents.onpolicy import actor_critic, collect_rollout

GAMMA = 0.9
FAST = {"xla_backend_optimization_level": 0}
# 32 envs x 8 steps, 4 epochs x 4 minibatches of 64, 60 updates; tiny separate MLPs.
CFG = ppo.PPOConfig(
    total_timesteps=32 * 8 * 60, num_envs=32, num_steps=8, num_epochs=4, num_minibatches=4,
    learning_rate=3e-3, gamma=GAMMA, ent_coef=0.0, reward_scale=1.0, network="mlp",
    mlp_hidden=(16, 16), shared_encoder=False)


def _compile(config, env, vmapped=False):
    train = ppo.make_train(config, env, None)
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
def constant():
    return _run(probes.ConstantReward)


@pytest.fixture(scope="module")
def target():
    return _run(probes.Target)


# ----------------------------------------------------------------------------- values
def test_constant_reward_value_is_one(constant):
    env, _, rs, metrics = constant
    np.testing.assert_allclose(_policy_value(rs, CFG, env, [0.0])[2], 1.0, atol=0.05)
    assert float(metrics["success_rate"][-1]) == 1.0
    assert float(metrics["episode_return"][-1]) == 1.0
    assert float(metrics["episode_length"][-1]) == 1.0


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
def test_action_reward_finds_the_best_action():
    env, _, rs, metrics = _run(probes.ActionReward)
    mean, std, _ = _policy_value(rs, CFG, env, [0.0])
    np.testing.assert_allclose(mean, 0.5, atol=0.1)
    assert std[0] < 0.5                                   # it stopped exploring (from 1.0)
    act = ppo.make_policy(rs, CFG, env)
    np.testing.assert_allclose(np.asarray(act(jnp.zeros((1, 1)), None)), 0.5, atol=0.1)


def test_target_action_tracks_the_observation(target):
    env, _, rs, metrics = target
    obs = np.linspace(-0.6, 0.6, 7)
    mean = _policy_value(rs, CFG, env, obs)[0][:, 0]
    np.testing.assert_allclose(mean, obs, atol=0.1)
    assert float(metrics["episode_return"][-1]) > -0.1    # -E[(a - t)^2]; random: ~ -0.55


def test_stochastic_policy_samples_around_the_mean_and_stays_in_the_box(target):
    env, _, rs, _ = target
    act = ppo.make_policy(rs, CFG, env, deterministic=False)
    obs = jnp.full((4096, 1), 0.3)
    a = np.asarray(act(obs, jax.random.key(1)))
    assert a.shape == (4096, 1) and a.min() >= -1.0 and a.max() <= 1.0
    mean, std, _ = _policy_value(rs, CFG, env, [0.3])
    assert 0.0 < a.std() and abs(a.std() - std[0]) < 0.1 * std[0]
    np.testing.assert_allclose(a.mean(), mean[0, 0], atol=5 * std[0] / 64)   # 5 standard errors
    with pytest.raises(ValueError, match="key"):
        act(obs, None)


# ----------------------------------------------------------------------------- metrics, seeds
def test_metrics_are_per_update_scalars(target):
    _, _, _, m = target
    n = CFG.total_timesteps // (CFG.num_envs * CFG.num_steps)
    for k in ("episode_return", "episode_length", "success_rate", "episodes", "policy_loss",
              "value_loss", "entropy", "approx_kl", "clip_fraction", "env_steps", "learning_rate"):
        assert m[k].shape == (n,), k
    np.testing.assert_array_equal(m["env_steps"], np.arange(1, n + 1) * CFG.num_envs * CFG.num_steps)
    # 32 one-step episodes end on every step: 256 per update.
    np.testing.assert_array_equal(m["episodes"], 256)
    assert np.all(np.isfinite(m["value_loss"])) and np.all(m["approx_kl"] < 0.1)
    assert np.all(np.diff(m["learning_rate"]) < 0)        # annealed
    assert float(m["success_rate"][-1]) > float(m["success_rate"][0])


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


# ----------------------------------------------------------------------------- conv encoder
class _TargetRows:
    """probes.Target seen as a (4 rows x 3 columns) observation, every entry the target.

    Column 0 plays the ego's feature and columns 1-2 the vehicles', so the
    conv encoder's two convolutions both run.
    """

    observation_shape = (4, 3)
    ego_features = 1

    def __init__(self):
        self.inner = probes.Target()

    def __getattr__(self, name):             # spaces, action mode, default params
        return getattr(self.inner, name)

    def _rows(self, obs):
        return jnp.broadcast_to(obs[:, :, None], (obs.shape[0],) + self.observation_shape)

    def reset_batch(self, key, params=None, num_envs=1):
        obs, state = self.inner.reset_batch(key, params, num_envs)
        return self._rows(obs), state

    def step_batch(self, key, state, action, params=None):
        obs, state, reward, terminated, truncated, info = self.inner.step_batch(key, state, action, params)
        info = dict(info, final_obs=self._rows(info["final_obs"]))
        return self._rows(obs), state, reward, terminated, truncated, info


def test_conv_encoder_learns_target_from_2d_observations():
    """``network='auto'`` picks the paper's conv encoder for [time, features] observations."""
    env = _TargetRows()
    config = dataclasses.replace(CFG, network="auto", conv_features=8, ego_conv_features=2,
                                 conv_kernel=2, conv_stride=2, conv_hidden=(16,), shared_encoder=True)
    assert actor_critic(config, env).encoder.kind == "conv"
    _, rs, metrics = _trained(env, config)
    obs = np.linspace(-0.6, 0.6, 5)
    rows = np.broadcast_to(obs[:, None, None], (5, 4, 3))
    np.testing.assert_allclose(_policy_value(rs, config, env, rows)[0][:, 0], obs, atol=0.15)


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
    ({"num_envs": 0}, "num_envs"),
    ({"total_timesteps": 100}, "total_timesteps"),
    ({"gamma": 1.5}, "gamma"),
    ({"clip_eps": 0.0}, "clip_eps"),
    ({"learning_rate": -1.0}, "learning_rate"),
    ({"network": "cnn"}, "network"),
    ({"network": "conv"}, "network='conv'"),
    ({"mlp_activation": "sigmoid"}, "mlp_activation"),
])
def test_bad_config_raises_naming_the_field(change, field):
    with pytest.raises(ValueError, match=field):
        ppo.make_learner(dataclasses.replace(CFG, **change), probes.Target(), None)


def test_conv_kernel_longer_than_the_history_is_rejected():
    with pytest.raises(ValueError, match="conv_kernel"):
        ppo.make_learner(dataclasses.replace(CFG, network="conv", conv_kernel=5), _TargetRows(), None)


def test_discrete_env_is_rejected():
    with pytest.raises(ValueError, match="continuous"):
        ppo.make_learner(CFG, probes.ActionReward("discrete"), None)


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
                spec = networks.encoder_spec(config, env)
                assert (spec.kernel, spec.stride) == window, (preset, type(config).__name__)
    # An explicit window is kept.
    spec = networks.encoder_spec(dataclasses.replace(ppo.PPOConfig(), conv_kernel=3, conv_stride=2), HighwayEnv())
    assert (spec.kernel, spec.stride) == (3, 2)
