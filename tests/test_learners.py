"""The learner contract, for all five learners: what each probe implies, vmap over seeds, metrics, bad configs.

Every learner must learn the probes' known answers (Andy Jones' probes, :mod:`probes`):
a constant reward's value, a discounted two-step value, a value bootstrapped where the
horizon truncates, the best action; train several seeds under ``vmap`` exactly as it
trains each alone; report one metric per update; refuse a bad config naming the field.

Each (learner, probe) run is compiled once per session at XLA's lowest backend
optimisation level (the probes' programs are tiny; compiling, not running, dominates
a CPU test run) and shared with the per-learner files through :func:`trained`.
"""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import probes
import pytest
from omegaconf import OmegaConf

from jaxfrenet import config as C
from jaxfrenet.agents import LEARNERS, a2c, ddpg, dqn, get_learner, ppo, trpo
from jaxfrenet.agents.networks import EncoderConfig
from jaxfrenet.agents.onpolicy import actor_critic
from jaxfrenet.config import ENCODER_FIELDS

GAMMA = 0.9
ON_POLICY = ("ppo", "a2c", "trpo")

# Small budgets, tiny MLPs.  PPO: 32 envs x 8 steps, 4 epochs x 4 minibatches, 60 updates.
# A2C: 32 envs x 5 steps (its n), 300 updates; the rate annealed and advantages normalised
# so that the final policy settles.  TRPO: a wider trust region than the default 0.01, so
# that 60 steps move a policy all the way, and a larger value step.  DDPG / DQN: 16 envs, 2
# gradient steps per update; the probes' episodes end in a terminal state, success or not,
# so DDPG's bootstrap_at_goal is off; DQN's Q moves only as fast as Adam moves its biases on
# the probes' constant observations, hence its large learning rate.
MLP16 = EncoderConfig(network="mlp", mlp_hidden=(16, 16))
MLP32 = EncoderConfig(network="mlp", mlp_hidden=(32,), mlp_activation="relu")
CONFIGS = {
    "ppo": ppo.PPOConfig(
        total_timesteps=32 * 8 * 60, num_envs=32, num_steps=8, num_epochs=4, num_minibatches=4,
        learning_rate=3e-3, gamma=GAMMA, ent_coef=0.0, reward_scale=1.0, shared_encoder=False,
        encoder=MLP16),
    "a2c": a2c.A2CConfig(
        total_timesteps=32 * 5 * 300, num_envs=32, num_steps=5, learning_rate=5e-3, anneal_lr=True,
        gamma=GAMMA, ent_coef=0.0, normalize_advantages=True, reward_scale=1.0, encoder=MLP16),
    "trpo": trpo.TRPOConfig(
        total_timesteps=32 * 8 * 60, num_envs=32, num_steps=8, gamma=GAMMA, max_kl=0.05,
        vf_lr=1e-2, reward_scale=1.0, encoder=MLP16),
    "ddpg": ddpg.DDPGConfig(
        bootstrap_at_goal=False, total_timesteps=16 * 400, num_envs=16, batch_size=64, gradient_steps=2,
        policy_frequency=1, buffer_size=2048, learning_starts=256, gamma=GAMMA, tau=0.05, actor_lr=3e-3,
        critic_lr=3e-3, reward_scale=1.0, exploration_noise=0.2, n_step=1, anneal_lr=False,
        encoder=MLP32, actor_hidden=(32,), critic_hidden=(32, 32)),
    "dqn": dqn.DQNConfig(
        total_timesteps=16 * 600, num_envs=16, batch_size=64, gradient_steps=2, buffer_size=2048,
        learning_starts=256, learning_rate=1e-2, gamma=GAMMA, target_update_interval=10,
        reward_scale=1.0, exploration_fraction=0.3, n_step=1, encoder=MLP32, q_hidden=(32,)),
}
# The conv encoder on [3, 2] observations (probes.AsTimeSeries).
CONV = dict(network="auto", conv_kernel=2, conv_stride=1, conv_features=8, ego_conv_features=4,
            conv_hidden=(32,))
# What each learner's run of a probe changes from its config (and ``rows``: shown as a time series).
PROBE_CONFIGS = {
    # DDPG: the OU process (the paper's noise) and two critic steps per actor step.
    ("ddpg", "ConstantReward"): dict(noise="ou", ou_sigma=1.0, ou_theta=0.5, ou_dt=0.1, policy_frequency=2),
    # Off-policy: 3-step transitions, cut at the episode end or the truncation.
    ("ddpg", "Truncation"): dict(total_timesteps=16 * 600, n_step=3),
    ("dqn", "Truncation"): dict(total_timesteps=16 * 1000, target_update_interval=20),
    ("dqn", "TwoStep"): dict(n_step=3),
    # DQN learns its best action through the conv encoder and a float16 2-D replay.
    ("dqn", "ActionReward"): dict(CONV, rows=3),
}
# The metrics each learner reports beside the episodes' (one value per update).
METRICS = {
    "ppo": ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "learning_rate"),
    "a2c": ("policy_loss", "value_loss", "entropy", "approx_kl", "grad_norm", "learning_rate"),
    "trpo": ("value_loss", "entropy", "approx_kl", "surrogate_improvement", "expected_improvement",
             "step_accepted", "line_search_steps"),
    "ddpg": ("critic_loss", "actor_loss", "q_mean", "grad_steps"),
    "dqn": ("loss", "q_mean", "epsilon", "grad_steps"),
}


def changed(config, **changes):
    """``dataclasses.replace(config, **changes)``, the encoder's fields (``network``, ``conv_*``,
    ``mlp_*``) replaced in ``config.encoder``."""
    encoder = {k: changes.pop(k) for k in list(changes) if k in ENCODER_FIELDS}
    if encoder:
        changes["encoder"] = dataclasses.replace(config.encoder, **encoder)
    return dataclasses.replace(config, **changes)


def make_probe(name, probe, rows=None):
    """The probe ``probe`` (a class name of :mod:`probes`) in the action mode learner ``name`` drives."""
    env = getattr(probes, probe)(get_learner(name).action_kind)
    return env if rows is None else probes.AsTimeSeries(env, rows)


def compiled(train, vmapped=False):
    """``train`` jitted and compiled (at the session's level, conftest.py), for one key or a pair."""
    keys = jax.random.split(jax.random.key(0), 2) if vmapped else jax.random.key(0)
    return jax.jit(jax.vmap(train) if vmapped else train).lower(keys).compile()


@functools.cache
def trained(name, probe, **changes):
    """``(env, config, train, runner_state, metrics)``: learner ``name`` trained on ``probe`` from key 0.

    ``changes``: config fields over :data:`CONFIGS` and :data:`PROBE_CONFIGS` (``rows`` shows the
    probe as a time series).  Memoised: one compile per session for each distinct call.
    """
    changes = {**PROBE_CONFIGS.get((name, probe), {}), **changes}
    env = make_probe(name, probe, changes.pop("rows", None))
    config = changed(CONFIGS[name], **changes)
    train = compiled(get_learner(name).make_train(config, env, None))
    runner_state, metrics = train(jax.random.key(0))
    return env, config, train, runner_state, jax.device_get(metrics)


def policy_value(runner_state, config, env, obs):
    """``(mean [n, A], std [A], value [n])`` of an on-policy learner's network at observations ``obs``."""
    obs = jnp.asarray(obs, jnp.float32).reshape((-1,) + tuple(env.observation_shape))
    mean, log_std, v = actor_critic(config, env).apply(runner_state.params, obs)
    return np.asarray(mean), np.exp(np.asarray(log_std)), np.asarray(v)


def value(name, runner_state, config, env, obs):
    """The learned value ``[n]`` at flat probe observations ``obs``: V (on-policy), Q(o, mu(o)) (DDPG),
    max_a Q(o, a) (DQN)."""
    obs = jnp.asarray(obs, jnp.float32).reshape(-1, 1)
    if isinstance(env, probes.AsTimeSeries):
        obs = env.show(obs)
    if name in ON_POLICY:
        return policy_value(runner_state, config, env, obs)[2]
    if name == "ddpg":
        actor, critic = ddpg._networks(config, env)
        return np.asarray(critic.apply(runner_state.critic_params, obs, actor.apply(runner_state.actor_params, obs)))
    return np.asarray(dqn._network(config, env).apply(runner_state.params, obs).max(axis=-1))


def learned_params(runner_state) -> list:
    """The leaves of every network parameter field of a runner state (``params``, ``actor_params``, ...)."""
    return jax.tree.leaves([v for k, v in runner_state._asdict().items() if k.endswith("params")])


learners = pytest.mark.parametrize("name", list(LEARNERS))


# ----------------------------------------------------------------------------- values
@learners
def test_constant_reward_value_is_one(name):
    env, config, _, rs, metrics = trained(name, "ConstantReward")
    np.testing.assert_allclose(value(name, rs, config, env, [0.0]), 1.0, atol=0.1)
    for k in ("success_rate", "episode_return", "episode_length"):
        assert float(metrics[k][-1]) == 1.0, k


@learners
def test_two_step_value_is_discounted(name):
    env, config, _, rs, _ = trained(name, "TwoStep")
    np.testing.assert_allclose(value(name, rs, config, env, [0.0, 1.0]), [GAMMA, 1.0], atol=0.1)


@learners
def test_truncation_is_bootstrapped(name):
    """V = 1 / (1 - gamma) = 10; without the bootstrap at truncation it would be about 3.6."""
    env, config, _, rs, _ = trained(name, "Truncation")
    np.testing.assert_allclose(value(name, rs, config, env, [0.0]), 1.0 / (1.0 - GAMMA), rtol=0.1)


# ----------------------------------------------------------------------------- actions
@learners
def test_action_reward_finds_the_best_action(name):
    """ActionReward pays 1 for action 0.5 (continuous) or 1 (discrete): the deterministic policy takes it."""
    env, config, _, rs, _ = trained(name, "ActionReward")
    obs = jnp.zeros((4, 1))
    action = np.asarray(get_learner(name).make_policy(rs, config, env)(
        env.show(obs) if isinstance(env, probes.AsTimeSeries) else obs, None))
    if get_learner(name).action_kind == "discrete":
        np.testing.assert_array_equal(action, 1)
    else:
        np.testing.assert_allclose(action, 0.5, atol=0.1)


@learners
def test_the_other_action_space_is_refused(name):
    kind = get_learner(name).action_kind
    other = "continuous" if kind == "discrete" else "discrete"
    with pytest.raises(ValueError, match=f"{kind} action space"):
        get_learner(name).make_learner(CONFIGS[name], probes.ConstantReward(other), None)


# ----------------------------------------------------------------------------- metrics, seeds
@learners
def test_metrics_are_one_scalar_per_update(name):
    env, config, _, rs, m = trained(name, "ActionReward")
    learner = get_learner(name).make_learner(config, env, None)
    n, per_update = learner.num_updates, learner.steps_per_update
    for k in ("episode_return", "episode_length", "success_rate", "episodes", "env_steps") + METRICS[name]:
        assert m[k].shape == (n,), k
    np.testing.assert_array_equal(m["env_steps"], np.arange(1, n + 1) * per_update)
    assert int(rs.env_steps) == n * per_update
    np.testing.assert_array_equal(m["episodes"], per_update)     # one-step episodes: every env, every step


# The probe each learner's vmap check trains on: the on-policy learners normalise their
# advantages, which on a constant reward are rounding noise that differs between programs.
VMAP_PROBES = {"ppo": "Target", "a2c": "Target", "trpo": "Target", "ddpg": "ConstantReward",
               "dqn": "ConstantReward"}


@learners
def test_vmap_over_seeds_matches_separate_runs(name):
    env, config, train, _, _ = trained(name, VMAP_PROBES[name])
    keys = jax.random.split(jax.random.key(7), 2)
    batched_state, batched_metrics = compiled(get_learner(name).make_train(config, env, None), vmapped=True)(keys)
    for i in range(2):
        state, metrics = train(keys[i])
        for a, b in zip(learned_params(state), learned_params(batched_state)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b[i]), rtol=1e-4, atol=1e-5)
        for k, v in metrics.items():
            np.testing.assert_allclose(np.asarray(v), np.asarray(batched_metrics[k][i]), rtol=1e-4, atol=1e-5,
                                       err_msg=k)
    # Different seeds train differently (all weights: biases start at zero, some stay there on a probe).
    flat = lambda i: np.concatenate([np.ravel(x[i]) for x in learned_params(batched_state)])
    assert not np.allclose(flat(0), flat(1))


# ----------------------------------------------------------------------------- config errors
@learners
@pytest.mark.parametrize("field, bad, match", [
    ("num_envs", 0, "num_envs=0 must be a positive integer"),
    ("total_timesteps", 8, "total_timesteps=8 is less than one update's"),
    ("gamma", 1.5, r"gamma=1.5 must be in \[0, 1\]"),
    ("network", "cnn", "encoder.network='cnn'; choose one of"),
])
def test_a_bad_config_names_its_field(name, field, bad, match):
    spec = get_learner(name)
    config = changed(CONFIGS[name], **{field: bad})
    env = make_probe(name, "ConstantReward")
    with pytest.raises(ValueError, match=match):
        spec.validate(config)
        spec.make_learner(config, env, None)         # the network is checked against the env


# ----------------------------------------------------------------------------- saved configs
@learners
def test_a_flat_saved_config_loads_onto_the_nested_encoder(name, tmp_path):
    """A run saved before ``algo.encoder`` held the encoder's fields at ``algo.<field>``: it loads,
    with those values in ``algo.encoder``, and its command line names the nested keys."""
    cfg = C.parse([f"algo={name}", "algo.encoder.conv_features=8", "algo.encoder.mlp_hidden=[32]"])
    saved = OmegaConf.to_container(cfg)
    saved["algo"].update(saved["algo"].pop("encoder"))            # the flat layout
    assert "conv_features" in saved["algo"] and "encoder" not in saved["algo"]
    OmegaConf.save(OmegaConf.create(saved), tmp_path / "config.yaml")
    loaded = C.load_saved(tmp_path)
    assert C.algo_config(loaded) == C.algo_config(cfg)
    assert C.algo_config(loaded).encoder.mlp_hidden == (32,)
    assert "algo.encoder.conv_features=8" in C.command_line(loaded)
