"""What the on-policy learners (PPO, A2C, TRPO) share: network, rollout, policy, checks.

The three learners differ only in how they turn a rollout into a parameter
update; how they act, collect a rollout and bootstrap it is the same, and lives
here once (SB3 does the same with its ``OnPolicyAlgorithm``):

* :func:`actor_critic` builds the :class:`~jaxfrenet.agents.networks.ActorCritic`
  a config asks for (the paper's conv encoder for ``[time, features]``
  observations, an MLP for flat ones).
* :func:`collect_rollout` runs ``num_steps`` batched environment steps under
  the Gaussian policy inside one ``lax.scan`` and returns a
  :class:`Rollout` whose ``next_value`` is ``V(info["final_obs"])``: the value
  of the state each transition really reached, so a truncated episode is
  bootstrapped from where it stopped and :func:`~jaxfrenet.agents.common.gae`
  only has to zero it for terminated ones.
* :class:`RunnerState`, :func:`make_init`, :func:`rollout` (collect +
  GAE), :func:`validate` and :func:`make_policy` are the scaffold every
  on-policy learner fills in with its own loss and update.

The learner configs share their field names (``encoder``, ``shared_encoder``,
``log_std_init``, ``num_steps``, ``gamma`` ...); the functions here read them by
name, so each learner keeps one flat, CleanRL-style dataclass.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxfrenet.agents import networks
from jaxfrenet.agents.common import check_config, episode_metrics, gae, no_bootstrap

__all__ = ["NETWORKS", "actor_critic", "action_bounds", "Rollout", "collect_rollout", "rollout",
           "gaussian_policy", "make_policy", "flatten_time", "RunnerState", "make_init", "validate"]

NETWORKS = networks.NETWORKS


# ----------------------------------------------------------------------------- network
def actor_critic(config, env) -> networks.ActorCritic:
    """The Gaussian actor-critic a learner config describes, for ``env``'s spaces.

    ``config.encoder`` (:class:`~jaxfrenet.agents.networks.EncoderConfig`) picks the
    encoder.  Raises ``ValueError`` naming the field at fault.
    """
    if env.num_actions is not None or len(env.action_shape) != 1:
        raise ValueError(f"{type(config).__name__} needs a continuous action space of shape (A,); "
                         f"{getattr(env, 'name', type(env).__name__)} has action_shape="
                         f"{env.action_shape}, num_actions={env.num_actions}")
    spec = networks.encoder_spec(config.encoder, env)
    return networks.ActorCritic(action_dim=env.action_shape[0], encoder=spec,
                                shared=bool(config.shared_encoder),
                                log_std_init=float(config.log_std_init))


def action_bounds(env):
    """``(low, high)`` of the action box; ``(-inf, inf)`` where the space gives none."""
    space = env.action_space
    low = -jnp.inf if space.low is None else space.low
    high = jnp.inf if space.high is None else space.high
    return low, high


# ----------------------------------------------------------------------------- rollout
class Rollout(NamedTuple):
    """A rollout, time-major: every field is ``[T, B, ...]`` (T steps of B envs)."""

    obs: jnp.ndarray          # [T, B, *obs_shape] the observation acted on
    action: jnp.ndarray       # [T, B, A] the raw Gaussian sample (before clipping)
    log_prob: jnp.ndarray     # [T, B] log pi_old(action | obs) of the raw sample
    mean: jnp.ndarray         # [T, B, A] the policy mean (TRPO's KL needs pi_old)
    value: jnp.ndarray        # [T, B] V(obs)
    next_value: jnp.ndarray   # [T, B] V(final_obs): V(next obs), or V(last obs) where it ended
    reward: jnp.ndarray       # [T, B] reward x reward_scale
    terminated: jnp.ndarray   # [T, B] bool, ended in a terminal state (no bootstrap)
    done: jnp.ndarray         # [T, B] bool, terminated or truncated


def collect_rollout(network, params, env, env_params, env_state, obs, key, num_steps: int,
                    reward_scale: float = 1.0, bootstrap_at_goal: bool = False):
    """``num_steps`` steps of all envs under the Gaussian policy, in one ``lax.scan``.

    Args:
      network: the :class:`ActorCritic` module; params: its variables.
      env, env_params, env_state: a batched environment (``step_batch`` API) and its state.
      obs: [B, *obs_shape] the current observations.
      key: PRNG key (split into one action key and one env key per step).
      num_steps: T, static.
      reward_scale: multiplies the rewards the learner sees (not the reported returns).
      bootstrap_at_goal: store an episode that ended by reaching its goal
        (``info["success"]``) as not terminated, so that it is bootstrapped
        from ``V(final_obs)`` like a truncated one (see ``DDPGConfig``).
    Returns:
      ``(env_state, obs, rollout, episodes)``: the state and observations after
      the last step, a :class:`Rollout`, and :func:`episode_metrics` sums over
      the episodes that ended during the rollout.

    Actions are sampled raw from ``N(mean, exp(log_std))`` and clipped to the
    action box only on their way into the env, so the stored log-probabilities
    are those of the sample the policy really drew.
    """
    low, high = action_bounds(env)

    def step(carry, step_key):
        env_state, obs = carry
        k_act, k_env = jax.random.split(step_key)
        mean, log_std, value = network.apply(params, obs)
        action, log_prob = networks.gaussian(mean, log_std).sample_and_log_prob(seed=k_act)
        next_obs, env_state, reward, terminated, truncated, info = env.step_batch(
            k_env, env_state, jnp.clip(action, low, high), env_params)
        # V(final_obs) equals V(next_obs) wherever the episode goes on, so one
        # critic pass on final_obs gives every transition its bootstrap value;
        # XLA drops the actor half of this call (its outputs are unused).
        next_value = network.apply(params, info["final_obs"])[2]
        done = terminated | truncated
        terminated = no_bootstrap(terminated, info, bootstrap_at_goal)
        out = Rollout(obs, action, log_prob, mean, value, next_value,
                      reward.astype(jnp.float32) * reward_scale, terminated, done)
        return (env_state, next_obs), (out, episode_metrics(info))

    (env_state, obs), (rollout, episodes) = jax.lax.scan(
        step, (env_state, obs), jax.random.split(key, num_steps))
    return env_state, obs, rollout, jax.tree.map(lambda x: x.sum(0), episodes)


def flatten_time(tree, batch_size: int):
    """``[T, B, ...] -> [T * B, ...]`` for every leaf (one sample axis for minibatching)."""
    return jax.tree.map(lambda x: x.reshape((batch_size,) + x.shape[2:]), tree)


# ----------------------------------------------------------------------------- policy
def gaussian_policy(network, params, env, deterministic: bool = True):
    """``act(obs [..., *obs_shape], key) -> action [..., A]``, clipped to the action box.

    ``deterministic=True`` acts with the mean (evaluation); ``False`` samples.
    """
    low, high = action_bounds(env)

    def act(obs, key=None):
        mean, log_std, _ = network.apply(params, obs)
        if deterministic:
            action = mean
        else:
            if key is None:
                raise ValueError("a stochastic policy needs a key")
            action = networks.gaussian(mean, log_std).sample(seed=key)
        return jnp.clip(action, low, high)

    return act


# ----------------------------------------------------------------------------- scaffold
class RunnerState(NamedTuple):
    """Everything an on-policy ``update`` carries (a pytree; checkpoint it to resume bit for bit)."""

    params: Any             # ActorCritic variables
    opt_state: Any          # optax state (TRPO: of the value function's parameters only)
    env_state: Any          # batched env state
    obs: jnp.ndarray        # [num_envs, *obs_shape] observations to act on next
    rng: jnp.ndarray        # PRNG key
    update: jnp.ndarray     # int32, updates done
    env_steps: jnp.ndarray  # int32, env steps done (all envs)


def make_init(network, env, env_params, num_envs: int, opt_init):
    """``init(key) -> RunnerState``: reset ``num_envs`` envs, init ``network``, ``opt_init(params)``."""
    def init(key) -> RunnerState:
        k_net, k_env, rng = jax.random.split(key, 3)
        obs, env_state = env.reset_batch(k_env, env_params, num_envs)
        params = network.init(k_net, obs[:1])
        return RunnerState(params, opt_init(params), env_state, obs, rng, jnp.int32(0), jnp.int32(0))
    return init


def rollout(network, config, env, env_params, runner: RunnerState, key):
    """One rollout of ``config.num_steps`` steps from ``runner`` and its GAE advantages.

    Returns ``(env_state, obs, traj, episodes, adv, ret)``: :func:`collect_rollout`'s
    results, then ``(advantages, returns)`` [T, B] by
    :func:`~jaxfrenet.agents.common.gae` with ``config.gamma`` / ``gae_lambda``.
    """
    env_state, obs, traj, episodes = collect_rollout(
        network, runner.params, env, env_params, runner.env_state, runner.obs, key,
        config.num_steps, config.reward_scale, config.bootstrap_at_goal)
    adv, ret = gae(traj.reward, traj.value, traj.next_value, traj.terminated, traj.done,
                   config.gamma, config.gae_lambda)
    return env_state, obs, traj, episodes, adv, ret


def validate(config, *, positive_ints=(), positive=(), unit=(), nonnegative=()) -> None:
    """The checks every on-policy config shares, plus the learner's own ranges.

    Raises ``ValueError`` naming the first field out of range, or a
    ``total_timesteps`` below one update's ``num_envs * num_steps``.
    """
    check_config(config, positive_ints=("total_timesteps", "num_envs", "num_steps") + tuple(positive_ints),
                 positive=("reward_scale",) + tuple(positive), unit=("gamma", "gae_lambda") + tuple(unit),
                 nonnegative=tuple(nonnegative))
    batch = config.num_envs * config.num_steps
    if config.total_timesteps < batch:
        raise ValueError(f"total_timesteps={config.total_timesteps} is less than one update's "
                         f"num_envs * num_steps = {batch}")


def make_policy(runner_state: RunnerState, config, env, deterministic: bool = True):
    """``act(obs [..., *obs_shape], key) -> action [..., A]`` in the action box (mean if deterministic)."""
    return gaussian_policy(actor_critic(config, env), runner_state.params, env, deterministic)
