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
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from jaxfrenet.agents import networks
from jaxfrenet.agents.common import Learner, finish_episode_metrics, gae, linear_schedule, train_from
from jaxfrenet.agents.onpolicy import (actor_critic, check_config, collect_rollout, flatten_time,
                                       gaussian_policy)

__all__ = ["A2CConfig", "RunnerState", "make_learner", "make_train", "make_policy"]


@dataclasses.dataclass(frozen=True)
class A2CConfig:
    """A2C hyper-parameters: Stable-Baselines3 defaults, adapted to many parallel envs.

    Published defaults (SB3 ``A2C``): 5 steps, GAE lambda 1 (plain n-step
    returns), gamma 0.99, RMSprop lr 7e-4 with alpha 0.99 and eps 1e-5 (PyTorch
    semantics: eps outside the square root), value coefficient 0.5, grad-norm
    clip 0.5, no advantage normalisation; entropy 0.01 (SB2 and the paper's run;
    SB3 uses 0).
    """

    total_timesteps: int = 10_000_000   # env steps over all envs
    # -- many parallel envs (SB3 default: 1 env; the A3C paper: 16 workers).
    # A2C takes one gradient step per rollout, so more envs mean larger, less
    # noisy steps, not more of them; 512 envs x 5 steps = 2 560 samples per
    # step keeps the batched simulator efficient and still gives several
    # updates per second on 2 CPU cores.
    num_envs: int = 512
    num_steps: int = 5
    # SB3's 7e-4.  2e-3 (meant to make up for there being few, large-batch
    # steps) reached 44 % test-set success on an AMD EPYC but collapsed on an
    # Intel Xeon (the same seed: 0 % from 0.7M steps on, 99.6 % collisions);
    # 7e-4 there reached 85.6 % (best.jfc; the last chunk 78.9 %).
    learning_rate: float = 7e-4
    anneal_lr: bool = False             # SB3: constant
    rmsprop_alpha: float = 0.99
    rmsprop_eps: float = 1e-5
    # gamma 0.95, not the published 0.99: under 0.99 crawling "forever" is
    # worth more than arriving in the paper reward (see DDPGConfig.gamma).
    gamma: float = 0.95
    gae_lambda: float = 1.0
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    normalize_advantages: bool = False
    # The highway pays ~10 per step (returns ~350): x0.1 keeps the value targets
    # O(10), the scale vf_coef and the 0.5 grad-norm clip were tuned at.
    reward_scale: float = 0.1
    # Bootstrap an episode that reaches its goal like a truncated one (see
    # DDPGConfig.bootstrap_at_goal); off: the goal is terminal, as in the paper.
    bootstrap_at_goal: bool = False
    # -- network: "auto" = the paper's conv encoder for [time, features]
    # observations, an MLP for flat ones.  Separate actor and critic encoders,
    # as the released A2C (tanh 64-64 MLPs) had.
    network: str = "auto"
    shared_encoder: bool = False
    # Conv along time with kernel = stride = 10 rows = one RL step of the paper
    # preset: three non-overlapping windows over the 30-tick history (cheap on CPU).
    conv_features: int = 16
    ego_conv_features: int = 4
    # 0 = auto (networks.encoder_spec): kernel = stride = one RL step of rows
    # where the history has a row per tick (the paper preset: 10), else the
    # released code's kernel 2, stride 1 (the reference preset's 5 rows).
    conv_kernel: int = 0
    conv_stride: int = 0
    conv_hidden: tuple[int, ...] = (64,)
    conv_activation: str = "relu"
    mlp_hidden: tuple[int, ...] = (64, 64)
    mlp_activation: str = "tanh"
    log_std_init: float = 0.0


class RunnerState(NamedTuple):
    """Everything ``update`` carries (a pytree; checkpoint it to resume bit for bit)."""

    params: Any
    opt_state: Any
    env_state: Any
    obs: jnp.ndarray        # [num_envs, *obs_shape]
    rng: jnp.ndarray
    update: jnp.ndarray     # int32, updates done
    env_steps: jnp.ndarray  # int32, env steps done (all envs)


def _validate(config: A2CConfig):
    check_config(config, positive_ints=("total_timesteps", "num_envs", "num_steps"),
                 positive=("learning_rate", "rmsprop_eps", "max_grad_norm", "reward_scale"),
                 unit=("gamma", "gae_lambda", "rmsprop_alpha"), nonnegative=("ent_coef", "vf_coef"))
    batch = config.num_envs * config.num_steps
    if config.total_timesteps < batch:
        raise ValueError(f"total_timesteps={config.total_timesteps} is less than one update's "
                         f"num_envs * num_steps = {batch}")


def make_learner(config: A2CConfig, env, env_params) -> Learner:
    """A2C as a :class:`~jaxfrenet.agents.common.Learner` on ``env`` (batched API)."""
    _validate(config)
    # -- derived sizes, once ---------------------------------------------------
    num_envs, num_steps = config.num_envs, config.num_steps
    batch_size = num_envs * num_steps
    num_updates = config.total_timesteps // batch_size

    network = actor_critic(config, env)
    lr = linear_schedule(config.learning_rate, 0.0, num_updates) if config.anneal_lr else config.learning_rate
    tx = optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm),
        optax.rmsprop(lr, decay=config.rmsprop_alpha, eps=config.rmsprop_eps, eps_in_sqrt=False))

    def init(key) -> RunnerState:
        k_net, k_env, rng = jax.random.split(key, 3)
        obs, env_state = env.reset_batch(k_env, env_params, num_envs)
        params = network.init(k_net, obs[:1])
        return RunnerState(params, tx.init(params), env_state, obs, rng, jnp.int32(0), jnp.int32(0))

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
        env_state, obs, traj, episodes = collect_rollout(
            network, runner.params, env, env_params, runner.env_state, runner.obs, k_roll,
            num_steps, config.reward_scale, config.bootstrap_at_goal)
        # lambda = 1: each step's n-step return up to the rollout end (or the
        # episode end), bootstrapped from V(final_obs) on truncation.
        adv, ret = gae(traj.reward, traj.value, traj.next_value, traj.terminated, traj.done,
                       config.gamma, config.gae_lambda)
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


def make_train(config: A2CConfig, env, env_params):
    """``train(key) -> (runner_state, metrics)``; metrics have a leading ``num_updates`` axis."""
    return train_from(make_learner(config, env, env_params))


def make_policy(runner_state: RunnerState, config: A2CConfig, env, deterministic: bool = True):
    """``act(obs [..., *obs_shape], key) -> action [..., A]`` in the action box (mean if deterministic)."""
    return gaussian_policy(actor_critic(config, env), runner_state.params, env, deterministic)
