"""PPO (Schulman et al. 2017), clipped objective, Gaussian policy, many parallel envs.

Read top to bottom: the config with its published defaults, then
``make_learner`` (derived sizes, ``init``, one ``update`` = rollout + GAE +
epochs x minibatches of clipped-surrogate steps), ``make_train`` and
``make_policy``.  Everything inside ``update`` is ``lax.scan``: no Python
loop touches data, shapes are static, so ``jax.jit(jax.vmap(train))(keys)``
trains several seeds at once.

::

    env = HighwayEnv("paper")
    train = jax.jit(make_train(PPOConfig(), env, env.default_params))
    runner_state, metrics = train(jax.random.key(0))
    act = make_policy(runner_state, PPOConfig(), env)       # act(obs [B, 30, 30], key) -> [B, 3]
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import optax

from jaxfrenet.agents import networks, onpolicy
from jaxfrenet.agents.common import Learner, finish_episode_metrics, linear_schedule, trainer
from jaxfrenet.agents.onpolicy import RunnerState, actor_critic, flatten_time

__all__ = ["PPOConfig", "RunnerState", "validate", "make_learner", "make_train", "make_policy"]


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyper-parameters: CleanRL / PureJaxRL defaults, adapted to many parallel envs.

    Published defaults (CleanRL ``ppo.py`` / PureJaxRL): clip 0.2, GAE lambda 0.95,
    gamma 0.99, 4 epochs x 4 minibatches, entropy 0.01, value coefficient 0.5,
    grad-norm clip 0.5, Adam 2.5e-4 (eps 1e-5) annealed linearly to 0.  Why each
    default is what it is: ``docs/experiments/ppo.md``.
    """

    total_timesteps: int = 10_000_000
    """Environment steps per seed, all envs together."""
    num_envs: int = 4096
    """Parallel environments (CleanRL: 8)."""
    num_steps: int = 16
    """Rollout steps per environment per update (CleanRL: 128)."""
    num_epochs: int = 4
    """Passes over each rollout."""
    num_minibatches: int = 4
    """Minibatches per epoch (16 384 samples each at the defaults)."""
    learning_rate: float = 1e-3
    """Adam learning rate (CleanRL: 2.5e-4, for 16x smaller minibatches)."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over the run."""
    adam_eps: float = 1e-5
    """Adam epsilon."""
    gamma: float = 0.95
    """Discount factor (published 0.99, under which crawling beats arriving)."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_eps: float = 0.2
    """PPO clip range."""
    clip_value: bool = True
    """Clip the value loss with clip_eps too (CleanRL's clip_vloss)."""
    ent_coef: float = 0.01
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    normalize_advantages: bool = True
    """Normalise advantages per minibatch (as CleanRL)."""
    reward_scale: float = 0.1
    """Multiplies rewards for learning (returns ~350 become value targets ~35)."""
    bootstrap_at_goal: bool = False
    """Bootstrap the goal-reaching step as if truncated (the paper: terminal)."""
    # -- network
    encoder: networks.EncoderConfig = networks.encoder_field()
    """The observation encoder (algo.encoder.<key>)."""
    shared_encoder: bool = True
    """Policy and value share one encoder (the released PPO2's)."""
    log_std_init: float = 0.0
    """Initial log standard deviation of the Gaussian policy."""


def validate(config: PPOConfig) -> None:
    """Raises ``ValueError`` naming the first field of ``config`` out of range."""
    onpolicy.validate(config, positive_ints=("num_epochs", "num_minibatches"),
                      positive=("learning_rate", "adam_eps", "clip_eps", "max_grad_norm"),
                      nonnegative=("ent_coef", "vf_coef"))
    batch = config.num_envs * config.num_steps
    if batch % config.num_minibatches:
        raise ValueError(f"num_minibatches={config.num_minibatches} must divide the batch "
                         f"num_envs * num_steps = {batch}")


def make_learner(config: PPOConfig, env, env_params) -> Learner:
    """PPO as a :class:`~jaxfrenet.agents.common.Learner` on ``env`` (batched API)."""
    validate(config)
    # -- derived sizes, once ---------------------------------------------------
    num_envs, num_steps = config.num_envs, config.num_steps
    batch_size = num_envs * num_steps
    minibatch_size = batch_size // config.num_minibatches
    num_updates = config.total_timesteps // batch_size
    grad_steps = num_updates * config.num_epochs * config.num_minibatches

    network = actor_critic(config, env)
    lr = linear_schedule(config.learning_rate, 0.0, grad_steps) if config.anneal_lr else config.learning_rate
    tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm),
                     optax.adam(lr, eps=config.adam_eps))

    init = onpolicy.make_init(network, env, env_params, num_envs, tx.init)

    def loss_fn(params, mb):
        """Clipped surrogate + value + entropy on one minibatch ``[M, ...]``."""
        obs, action, old_log_prob, old_value, adv, ret = mb
        mean, log_std, value = network.apply(params, obs)
        dist = networks.gaussian(mean, log_std)
        log_ratio = dist.log_prob(action) - old_log_prob
        ratio = jnp.exp(log_ratio)
        if config.normalize_advantages:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg_loss = jnp.maximum(-adv * ratio,
                              -adv * jnp.clip(ratio, 1.0 - config.clip_eps, 1.0 + config.clip_eps)).mean()
        if config.clip_value:
            clipped = old_value + jnp.clip(value - old_value, -config.clip_eps, config.clip_eps)
            v_loss = 0.5 * jnp.maximum((value - ret) ** 2, (clipped - ret) ** 2).mean()
        else:
            v_loss = 0.5 * ((value - ret) ** 2).mean()
        # State-independent log-std: the entropy is the same for every sample.
        entropy = dist.entropy().mean()
        loss = pg_loss + config.vf_coef * v_loss - config.ent_coef * entropy
        stats = {"policy_loss": pg_loss, "value_loss": v_loss, "entropy": entropy,
                 # CleanRL's low-variance estimator of KL(old || new).
                 "approx_kl": ((ratio - 1.0) - log_ratio).mean(),
                 "clip_fraction": (jnp.abs(ratio - 1.0) > config.clip_eps).mean()}
        return loss, stats

    grad_fn = jax.grad(loss_fn, has_aux=True)

    def minibatch_step(carry, idx, batch):
        """One Adam step on the samples ``idx [M]`` of ``batch`` (leaves ``[N, ...]``)."""
        params, opt_state = carry
        # Gathering each minibatch here, rather than permuting the whole batch
        # per epoch, writes the 16 k samples into a buffer XLA reuses across
        # iterations instead of a fresh 230 MB one: 4 epochs cost ~36 instead
        # of ~46 us per sample on 2 cores (fresh pages are slow to touch).
        grads, stats = grad_fn(params, jax.tree.map(lambda x: x[idx], batch))
        updates, opt_state = tx.update(grads, opt_state, params)
        stats["grad_norm"] = optax.tree.norm(grads)
        return (optax.apply_updates(params, updates), opt_state), stats

    def update(runner: RunnerState):
        rng, k_roll, k_epochs = jax.random.split(runner.rng, 3)
        env_state, obs, traj, episodes, adv, ret = onpolicy.rollout(network, config, env, env_params, runner, k_roll)
        batch = flatten_time((traj.obs, traj.action, traj.log_prob, traj.value, adv, ret), batch_size)

        def epoch(carry, key):
            perm = jax.random.permutation(key, batch_size).reshape(config.num_minibatches, minibatch_size)
            return jax.lax.scan(functools.partial(minibatch_step, batch=batch), carry, perm)

        (params, opt_state), stats = jax.lax.scan(
            epoch, (runner.params, runner.opt_state), jax.random.split(k_epochs, config.num_epochs))
        env_steps = runner.env_steps + batch_size
        metrics = {**finish_episode_metrics(episodes),
                   **jax.tree.map(jnp.mean, stats),
                   "value_mean": traj.value.mean(),
                   "learning_rate": jnp.asarray(lr(runner.update * config.num_epochs * config.num_minibatches)
                                                if callable(lr) else lr, jnp.float32),
                   "env_steps": env_steps}
        return RunnerState(params, opt_state, env_state, obs, rng, runner.update + 1, env_steps), metrics

    return Learner(init=init, update=update, num_updates=num_updates, steps_per_update=batch_size)


make_train = trainer(make_learner)
make_policy = onpolicy.make_policy
