"""A2C (Mnih et al. 2016, synchronous): n-step advantage actor-critic, Gaussian policy.

Read top to bottom: the config with its published defaults, then
``make_learner`` (derived sizes, ``init``, one ``update`` = a 5-step rollout
of every env, lambda = 1 advantages bootstrapped from the critic, one RMSprop
step on the whole batch), ``make_train`` and ``make_policy``.  Everything in
``update`` is ``lax.scan`` or plain array code with static shapes, so
``jax.jit(jax.vmap(train))(keys)`` trains several seeds at once.

::

    env = HighwayEnv("paper")
    train = jax.jit(make_train(A2CConfig(), env, env.default_params))
    runner_state, metrics = train(jax.random.key(0))
    act = make_policy(runner_state, A2CConfig(), env)       # act(obs [B, 30, 30], key) -> [B, 3]
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax

from jaxfrenet.agents import networks, onpolicy
from jaxfrenet.agents.common import Learner, finish_episode_metrics, linear_schedule, trainer
from jaxfrenet.agents.onpolicy import RunnerState, actor_critic, flatten_time

__all__ = ["A2CConfig", "RunnerState", "validate", "make_learner", "make_train", "make_policy"]


@dataclasses.dataclass(frozen=True)
class A2CConfig:
    """A2C hyper-parameters: Stable-Baselines3 defaults, adapted to many parallel envs.

    Published defaults (SB3 ``A2C``): 5 steps, GAE lambda 1 (plain n-step
    returns), gamma 0.99, RMSprop lr 7e-4 with alpha 0.99 and eps 1e-5 (PyTorch
    semantics: eps outside the square root), value coefficient 0.5, grad-norm
    clip 0.5, no advantage normalisation; entropy 0.01 (SB2 and the paper's run;
    SB3 uses 0).  Why each default is what it is: ``docs/experiments/a2c.md``.
    """

    total_timesteps: int = 10_000_000
    """Environment steps per seed, all envs together."""
    num_envs: int = 512
    """Parallel environments (SB3: 1; the A3C paper: 16 workers)."""
    num_steps: int = 5
    """Rollout steps per environment per update (SB3's)."""
    learning_rate: float = 7e-4
    """RMSprop learning rate (SB3's)."""
    anneal_lr: bool = False
    """Decay the learning rate linearly to 0 (SB3: constant)."""
    rmsprop_alpha: float = 0.99
    """RMSprop decay."""
    rmsprop_eps: float = 1e-5
    """RMSprop epsilon, outside the square root (PyTorch semantics)."""
    gamma: float = 0.95
    """Discount factor (published 0.99, under which crawling beats arriving)."""
    gae_lambda: float = 1.0
    """GAE lambda (1: plain n-step returns)."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient (SB3's 0; SB2 and the paper's run: 0.01)."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    normalize_advantages: bool = False
    """Normalise advantages per update (SB3: no)."""
    reward_scale: float = 0.1
    """Multiplies rewards for learning (returns ~350 become value targets ~35)."""
    bootstrap_at_goal: bool = False
    """Bootstrap the goal-reaching step as if truncated (the paper: terminal)."""
    # -- network
    encoder: networks.EncoderConfig = networks.encoder_field()
    """The observation encoder (algo.encoder.<key>)."""
    shared_encoder: bool = False
    """Actor and critic share one encoder (the released A2C had two tanh MLPs)."""
    log_std_init: float = 0.0
    """Initial log standard deviation of the Gaussian policy."""


def validate(config: A2CConfig) -> None:
    """Raises ``ValueError`` naming the first field of ``config`` out of range."""
    onpolicy.validate(config, positive=("learning_rate", "rmsprop_eps", "max_grad_norm"),
                      unit=("rmsprop_alpha",), nonnegative=("ent_coef", "vf_coef"))


def make_learner(config: A2CConfig, env, env_params) -> Learner:
    """A2C as a :class:`~jaxfrenet.agents.common.Learner` on ``env`` (batched API)."""
    validate(config)
    # -- derived sizes, once ---------------------------------------------------
    num_envs, num_steps = config.num_envs, config.num_steps
    batch_size = num_envs * num_steps
    num_updates = config.total_timesteps // batch_size

    network = actor_critic(config, env)
    lr = linear_schedule(config.learning_rate, 0.0, num_updates) if config.anneal_lr else config.learning_rate
    tx = optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm),
        optax.rmsprop(lr, decay=config.rmsprop_alpha, eps=config.rmsprop_eps, eps_in_sqrt=False))

    init = onpolicy.make_init(network, env, env_params, num_envs, tx.init)

    def loss_fn(params, batch):
        """Policy gradient + value + entropy over the whole rollout ``[N, ...]``."""
        obs, action, adv, ret = batch
        mean, log_std, value = network.apply(params, obs)
        dist = networks.gaussian(mean, log_std)
        if config.normalize_advantages:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg_loss = -(adv * dist.log_prob(action)).mean()
        v_loss = ((ret - value) ** 2).mean()      # SB3: F.mse_loss, no 1/2
        entropy = dist.entropy().mean()
        loss = pg_loss + config.vf_coef * v_loss - config.ent_coef * entropy
        return loss, {"policy_loss": pg_loss, "value_loss": v_loss, "entropy": entropy}

    grad_fn = jax.grad(loss_fn, has_aux=True)

    def update(runner: RunnerState):
        rng, k_roll = jax.random.split(runner.rng)
        env_state, obs, traj, episodes, adv, ret = onpolicy.rollout(network, config, env, env_params, runner, k_roll)
        # lambda = 1: each step's n-step return up to the rollout end (or the
        # episode end), bootstrapped from V(final_obs) on truncation.
        batch = flatten_time((traj.obs, traj.action, adv, ret), batch_size)
        grads, stats = grad_fn(runner.params, batch)
        updates, opt_state = tx.update(grads, runner.opt_state, runner.params)
        params = optax.apply_updates(runner.params, updates)
        # KL(pi_old || pi_new) on the rollout: the size of the step just taken.
        new_mean, new_log_std, _ = network.apply(params, batch[0])
        old = networks.gaussian(flatten_time(traj.mean, batch_size), runner.params["params"]["log_std"])
        kl = old.kl_divergence(networks.gaussian(new_mean, new_log_std)).mean()
        env_steps = runner.env_steps + batch_size
        metrics = {**finish_episode_metrics(episodes), **stats,
                   "approx_kl": kl, "grad_norm": optax.tree.norm(grads),
                   "value_mean": traj.value.mean(),
                   "learning_rate": jnp.asarray(lr(runner.update) if callable(lr) else lr, jnp.float32),
                   "env_steps": env_steps}
        return RunnerState(params, opt_state, env_state, obs, rng, runner.update + 1, env_steps), metrics

    return Learner(init=init, update=update, num_updates=num_updates, steps_per_update=batch_size)


make_train = trainer(make_learner)
make_policy = onpolicy.make_policy
