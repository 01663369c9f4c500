"""What is DDPG's own: the goal bootstrap, TD3, the LayerNorm critic, the conv encoder, the
asymmetric critic, demonstrations, exploration noise, its config checks.  What every learner
must do is tests/test_learners.py's."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import probes
import pytest
from conftest import make_env
from test_learners import CONFIGS, GAMMA, changed, compiled, trained

from jaxfrenet import runs as R
from jaxfrenet.agents import baselines, ddpg
from jaxfrenet.agents.frame_replay import FrameReplay
from jaxfrenet.env.highway import env_slice

NAME = "ddpg"
CFG = CONFIGS[NAME]


def _trained(env, config=CFG, seed=0, demonstrator=None):
    train = compiled(ddpg.make_train(config, env, None, demonstrator))
    runner_state, metrics = train(jax.random.key(seed))
    return train, runner_state, jax.device_get(metrics)


def _q(runner_state, config, env, obs, action=None):
    actor, critic = ddpg._networks(config, env)
    obs = jnp.asarray(obs, jnp.float32).reshape(-1, 1)
    if action is None:
        action = actor.apply(runner_state.actor_params, obs)
    action = jnp.broadcast_to(jnp.asarray(action, jnp.float32).reshape(-1, 1), obs.shape)
    return np.asarray(critic.apply(runner_state.critic_params, obs, action))


@pytest.fixture(scope="module")
def action_reward():
    env, _, _, rs, metrics = trained(NAME, "ActionReward")
    return env, rs, metrics


class _ConstantFailure(probes.ConstantReward):
    """ConstantReward whose episodes all end without reaching the goal."""

    def success(self, ret):
        return jnp.zeros_like(ret, bool)


def test_bootstrap_at_goal_bootstraps_a_success_but_not_a_failure():
    """Both probes pay 1 and end after one step.  Where the step reaches the
    goal it is bootstrapped from the final observation (the same obs 0):
    Q = 1 / (1 - gamma) = 10.  Where it does not, the episode terminated: Q = 1."""
    assert ddpg.DDPGConfig().bootstrap_at_goal          # the default
    config = dataclasses.replace(CFG, bootstrap_at_goal=True)
    for env, want in ((probes.ConstantReward(), 1.0 / (1.0 - GAMMA)), (_ConstantFailure(), 1.0)):
        _, rs, _ = _trained(env, config)
        for a in (-0.5, None):
            np.testing.assert_allclose(_q(rs, config, env, [0.0], a), want, rtol=0.1)


def test_td3_twin_critics_both_learn_the_discounted_values():
    """TD3 (twin critics, target smoothing, delayed actor), two-step probe: Q_1 = Q_2 = gamma, then 1."""
    env = probes.TwoStep()
    config = dataclasses.replace(CFG, twin_critics=True, target_noise=0.2, target_noise_clip=0.5,
                                 policy_frequency=2)
    _, rs, metrics = _trained(env, config)
    assert isinstance(rs.critic_params, tuple) and len(rs.critic_params) == 2
    actor, critic = ddpg._networks(config, env)
    obs = jnp.array([[0.0], [1.0]])
    action = actor.apply(rs.actor_params, obs)
    for i in range(2):
        q = critic.apply(rs.critic_params[i], obs, action)
        np.testing.assert_allclose(np.asarray(q), [GAMMA, 1.0], atol=0.1)
    assert np.all(np.isfinite(metrics["critic_loss"][-10:]))


def _scaled(params, layer, factor):
    """``params`` with every array of the layer named ``layer`` multiplied by ``factor``."""
    return jax.tree_util.tree_map_with_path(
        lambda path, x: x * factor if f"'{layer}'" in jax.tree_util.keystr(path) else x, params)


def test_layer_norm_critic_ignores_the_scale_of_its_hidden_layers():
    """LayerNorm(c x) = LayerNorm(x) for c > 0: scaling a hidden layer's weights leaves Q unchanged."""
    assert CFG.critic_layer_norm        # the default
    obs = jax.random.normal(jax.random.key(0), (64, 1))
    action = jax.random.uniform(jax.random.key(1), (64, 1), minval=-1.0, maxval=1.0)
    q = {}
    for norm in (True, False):
        _, critic = ddpg._networks(dataclasses.replace(CFG, critic_layer_norm=norm), probes.ConstantReward())
        # A head that does not start at +-3e-3, so that a change would show.
        params = _scaled(critic.init(jax.random.key(2), obs, action), "q", 300.0)
        assert ("norm_0" in params["params"]) == norm and ("norm_1" in params["params"]) == norm
        q[norm] = [np.asarray(critic.apply(p, obs, action)) for p in (params, _scaled(params, "dense_1", 7.0))]
        bias = np.asarray(params["params"]["q"]["bias"])     # kept from the plain critic, the last
    np.testing.assert_allclose(q[True][1], q[True][0], rtol=1e-4, atol=1e-5)
    assert np.std(q[True][0]) > 0.1
    # Without LayerNorm the same scaling scales the ReLU features, and Q with them.
    np.testing.assert_allclose(q[False][1] - bias, 7.0 * (q[False][0] - bias), rtol=1e-4, atol=1e-5)


def test_plain_critic_without_layer_norm_learns_the_discounted_values():
    """Two-step probe, ``critic_layer_norm=False`` (the paper's DDPG): Q = gamma, then 1."""
    env = probes.TwoStep()
    config = dataclasses.replace(CFG, critic_layer_norm=False)
    _, rs, _ = _trained(env, config)
    assert "norm_0" not in rs.critic_params["params"]
    np.testing.assert_allclose(_q(rs, config, env, [0.0]), GAMMA, atol=0.1)
    np.testing.assert_allclose(_q(rs, config, env, [1.0]), 1.0, atol=0.1)


def test_td_target_takes_the_smaller_critic():
    reward = jnp.array([1.0, -10.0, 2.0])
    discount = jnp.array([0.9, 0.0, 0.81])            # gamma^m (1 - terminated)
    next_q = jnp.array([[3.0, 5.0, -1.0], [4.0, 1.0, -2.0]])
    np.testing.assert_allclose(np.asarray(ddpg.td_target(reward, discount, next_q, 0.1)),
                               [0.1 + 0.9 * 3.0, -1.0, 0.2 + 0.81 * -2.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ddpg.td_target(reward, discount, next_q[:1], 1.0)),
                               [1.0 + 0.9 * 3.0, -10.0, 2.0 - 0.81], rtol=1e-6)


def test_smoothed_action_noise_is_clipped_and_stays_in_the_box():
    action = jnp.tile(jnp.array([[0.95, -0.2, 0.0]]), (20000, 1))
    out = np.asarray(ddpg.smoothed_action(action, jax.random.key(3), 1.0, 0.5))
    eps = out - np.asarray(action)
    assert out.min() >= -1.0 and out.max() <= 1.0 and out[:, 0].max() == 1.0
    assert np.abs(eps).max() <= 0.5 + 1e-6
    # Away from the box edge the noise is N(0, 1) clipped at 0.5: P(|x| > 0.5) = 0.617.
    np.testing.assert_allclose(np.mean(np.abs(eps[:, 2]) > 0.5 - 1e-6), 0.617, atol=0.02)
    assert abs(eps[:, 2].mean()) < 0.02


def test_action_reward_q_peaks_at_the_best_action(action_reward):
    env, rs, _ = action_reward
    np.testing.assert_allclose(_q(rs, CFG, env, [0.0], 0.5), 1.0, atol=0.1)


def test_target_probe_acts_on_the_observation_through_the_conv_encoder():
    """Target probe as [3, 2] observations: network="auto" picks the conv encoder."""
    env = probes.AsTimeSeries(probes.Target())
    config = changed(CFG, network="auto", conv_kernel=2, conv_stride=1, conv_features=8,
                   ego_conv_features=4, conv_hidden=(32,), total_timesteps=16 * 1600,
                   anneal_lr=True)    # half these steps can leave one target just outside atol=0.1
    _, rs, _ = _trained(env, config)
    assert rs.buffer.data.obs.dtype == jnp.float16 and rs.buffer.data.obs.shape[1:] == (3, 2)
    assert "vehicle_conv" in rs.actor_params["params"]["encoder"]
    target = jnp.linspace(-0.7, 0.7, 8)[:, None]
    action = np.asarray(ddpg.make_policy(rs, config, env)(env.show(target)))
    np.testing.assert_allclose(action, np.asarray(target), atol=0.1)


HIDDEN_CFG = dataclasses.replace(CFG, critic_input="auto", state_critic_hidden=(32, 32, 32))


@pytest.fixture(scope="module")
def hidden_reward():
    env = probes.HiddenReward()
    return (env, _trained(env, HIDDEN_CFG)[1],
            _trained(env, dataclasses.replace(HIDDEN_CFG, critic_input="observation"))[1])


def test_state_critic_learns_what_the_observation_hides(hidden_reward):
    """critic_input="auto" takes the env's state features: Q(s, 0.5) = s + 1 for s = +-1."""
    env, rs, rs_obs = hidden_reward
    assert set(rs.obs) == {"obs", "state"} and rs.buffer.data.obs["state"].shape[1:] == (1,)
    _, critic = ddpg._networks(HIDDEN_CFG, env)
    s = jnp.asarray([[1.0], [-1.0]])
    a = jnp.full((2, 1), 0.5)
    np.testing.assert_allclose(np.asarray(critic.apply(rs.critic_params, s, a)), [2.0, 0.0], atol=0.15)
    # The actor still acts on the observation alone.
    np.testing.assert_allclose(np.asarray(ddpg.make_policy(rs, HIDDEN_CFG, env)(jnp.zeros((2, 1)))), 0.5,
                               atol=0.1)
    # The observation critic sees only 0: its Q is the mean over s, 1.
    obs_cfg = dataclasses.replace(HIDDEN_CFG, critic_input="observation")
    _, obs_critic = ddpg._networks(obs_cfg, env)
    assert not isinstance(rs_obs.obs, dict)
    np.testing.assert_allclose(np.asarray(obs_critic.apply(rs_obs.critic_params, jnp.zeros((2, 1)), a)),
                               1.0, atol=0.15)


def test_state_critic_needs_state_features():
    with pytest.raises(ValueError, match="critic_input='state' needs an env with state_features"):
        ddpg.make_learner(dataclasses.replace(CFG, critic_input="state"), probes.ConstantReward(), None)


DEMO_CFG = dataclasses.replace(CFG, demo="custom", demo_fraction=0.25, bc_weight=10.0)   # 4 of 16 envs


@pytest.fixture(scope="module")
def two_peaks():
    """TwoPeaks trained by DDPG alone, and with 4 of 16 envs demonstrating 0.7 (better) or -1 (worse)."""
    env = probes.TwoPeaks()
    const = lambda a: (lambda state: jnp.full((4, 1), a))
    return env, {name: _trained(env, cfg, demonstrator=dem)
                 for name, cfg, dem in [("none", CFG, None), ("better", DEMO_CFG, const(0.7)),
                                        ("worse", DEMO_CFG, const(-1.0))]}


def test_demonstrations_lead_the_actor_to_the_peak_its_gradient_misses(two_peaks):
    env, runs = two_peaks
    act = lambda name, cfg: float(ddpg.make_policy(runs[name][1], cfg, env)(jnp.zeros((1, 1)))[0, 0])
    assert abs(act("none", CFG) + 0.5) < 0.15         # DPG alone: the broad local peak
    assert abs(act("better", DEMO_CFG) - 0.7) < 0.05  # the Q-filtered cloning crosses the valley
    # The critic rates -1 (reward 1.475) below the actor's -0.5 (1.6): the Q-filter
    # clones none of it; unfiltered, bc_weight 10 would pull the actor to about -0.94.
    assert abs(act("worse", DEMO_CFG) + 0.5) < 0.15
    buffer = runs["better"][1].buffer
    slot_env = np.arange(buffer.capacity) % DEMO_CFG.num_envs
    actions = np.asarray(buffer.data.action[:, 0])
    np.testing.assert_allclose(actions[slot_env < 4], 0.7)   # the demonstrator's envs, in every slot
    assert np.mean(np.abs(actions[slot_env >= 4] - 0.7) > 1e-3) > 0.9   # the actor's, with its noise
    bc = runs["better"][2]["bc_fraction"]
    assert np.isnan(bc[0]) and 0.0 < np.nanmean(bc) <= 0.25   # at most the demonstrated quarter
    np.testing.assert_array_equal(runs["worse"][2]["bc_fraction"][-50:], 0.0)
    # Every env ends an episode every step; the training metrics count the actor's 12 only.
    np.testing.assert_array_equal(runs["better"][2]["episodes"], 12)


def test_demo_needs_its_demonstrator():
    const = lambda shape: (lambda state: jnp.zeros(shape))
    with pytest.raises(ValueError, match=r"demo='custom' needs make_learner\(..., demonstrator=act\)"):
        ddpg.make_learner(DEMO_CFG, probes.ConstantReward(), None)
    with pytest.raises(ValueError, match="demo='none' takes no demonstrator"):
        ddpg.make_learner(dataclasses.replace(CFG, demo="none"), probes.ConstantReward(), None, const((4, 1)))
    with pytest.raises(ValueError, match=r"demo='safe' needs make_learner\(..., demonstrator=act\)"):
        ddpg.make_learner(dataclasses.replace(DEMO_CFG, demo="safe"), probes.ConstantReward(), None)
    with pytest.raises(ValueError, match=r"the demonstrator returned \(16, 1\) .* shape \(4, 1\)"):
        ddpg.make_learner(DEMO_CFG, probes.ConstantReward(), None, const((16, 1)))
    assert ddpg.demo_envs(DEMO_CFG) == 4
    with pytest.raises(ValueError, match=r"demo_fraction=1.0 must be in \(0, 1\)"):
        ddpg.make_learner(dataclasses.replace(DEMO_CFG, demo_fraction=1.0), probes.ConstantReward(), None,
                          lambda state: None)
    with pytest.raises(ValueError, match="demo='custom' needs num_envs >= 2"):
        ddpg.make_learner(dataclasses.replace(DEMO_CFG, num_envs=1, total_timesteps=400),
                          probes.ConstantReward(), None, lambda state: None)
    assert ddpg.demo_envs(CFG) == 0                                    # the default: no demonstrator
    assert R.demonstrator(dataclasses.replace(CFG, demo="auto"), probes.ConstantReward(), None) is None


def test_the_front_end_demonstrates_the_highway_with_the_safe_baseline():
    """On the paper preset ``demo="auto"`` is the safe baseline (runs.demonstrator): after one
    update the replay's slots of envs [0, 2) hold its actions on their states, the others' do not."""
    env = make_env("paper")
    params = env.default_params
    config = dataclasses.replace(CFG, demo="auto", num_envs=8, total_timesteps=8 * 4, learning_starts=10**6)
    assert ddpg.demo_envs(config) == 2
    assert R.demonstrator(config, make_env("reference"), None) is None        # no baselines there
    learner = R.make_learner(R.C.learner("ddpg"), config, env, params)
    rs = jax.jit(learner.init)(jax.random.key(3))
    new, _ = jax.jit(learner.update)(rs)
    expert = jax.jit(baselines.make_policy(env, params, "safe"))(env_slice(rs.env_state, slice(0, 2)))
    buffer = new.buffer.transitions if isinstance(new.buffer, FrameReplay) else new.buffer   # frames by default
    stored = np.asarray(buffer.data.action[:8])
    np.testing.assert_allclose(stored[:2], np.asarray(expert), atol=1e-6)
    assert np.abs(stored[2:, None] - np.asarray(expert)[None]).max(axis=-1).min() > 1e-3


def test_no_gradient_steps_before_learning_starts(action_reward):
    env, rs, m = action_reward
    learning = m["env_steps"] >= CFG.learning_starts
    assert np.all(np.isnan(m["critic_loss"][~learning])) and np.all(np.isfinite(m["critic_loss"][learning]))
    np.testing.assert_array_equal(m["grad_steps"], np.cumsum(learning * CFG.gradient_steps))
    assert int(rs.grad_steps) == m["grad_steps"][-1]
    # Noisy actions (std 0.2) near 0.5 return ~0.96; uniform random ones 0.42.
    assert np.mean(m["episode_return"][-20:]) > 0.9


def test_stochastic_policy_needs_a_key_and_stays_in_bounds(action_reward):
    env, rs, _ = action_reward
    act = ddpg.make_policy(rs, dataclasses.replace(CFG, exploration_noise=5.0), env, deterministic=False)
    a = np.asarray(act(jnp.zeros((256, 1)), jax.random.key(0)))
    assert a.shape == (256, 1) and a.min() >= -1.0 and a.max() <= 1.0 and a.std() > 0.3
    with pytest.raises(ValueError, match="key"):
        act(jnp.zeros((1, 1)))


@pytest.mark.parametrize("field, value, match", [
    ("gradient_steps", 3, "policy_frequency=2 must divide gradient_steps=3"),
    ("noise", "pink", "noise='pink'"),
    ("tau", 1.5, "tau=1.5 must be in"),
    ("obs_dtype", "int8", "obs_dtype='int8'"),
    ("network", "conv", "network='conv' needs"),
    ("buffer_size", 10**9, "replay memory estimate"),
    ("target_noise", -0.2, "target_noise=-0.2 must be >= 0"),
    ("critic_input", "oracle", "critic_input='oracle'"),
    ("state_critic_hidden", (64,), "state_critic_hidden=\\(64,\\) needs at least two"),
    ("demo", "expert", "demo='expert'; choose one of"),
    ("bc_weight", -1.0, "bc_weight=-1.0 must be >= 0"),
])
def test_bad_config_raises_naming_the_field(field, value, match):
    config = changed(CFG, policy_frequency=2, **{field: value})
    with pytest.raises(ValueError, match=match):
        ddpg.make_learner(config, probes.ConstantReward(), None)
