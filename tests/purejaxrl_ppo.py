"""A PPO training loop in the style of PureJaxRL's ``ppo.py``, written against gymnax's interface.

It touches the environment only as a gymnax client does -- ``env.reset`` and
``env.step`` under ``jax.vmap``, ``action_space``/``observation_space`` and the
five-value step -- through a flatten-observation wrapper and an episode-statistics
wrapper of the ``LogWrapper`` kind, so it checks that such a codebase runs on
:mod:`jaxfrenet.wrappers.gymnax` unchanged.
"""
from __future__ import annotations

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct


@struct.dataclass
class LogState:
    env_state: object
    episode_returns: jnp.ndarray
    episode_lengths: jnp.ndarray
    returned_episode_returns: jnp.ndarray
    returned_episode_lengths: jnp.ndarray


class LogWrapper:
    """Running episode totals, and those of the last finished episode, in ``info``."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        return getattr(self._env, name)

    def reset(self, key, params=None):
        obs, state = self._env.reset(key, params)
        zero_f, zero_i = jnp.float32(0.0), jnp.int32(0)
        return obs, LogState(state, zero_f, zero_i, zero_f, zero_i)

    def step(self, key, state, action, params=None):
        obs, env_state, reward, done, info = self._env.step(key, state.env_state, action, params)
        ret, length = state.episode_returns + reward, state.episode_lengths + 1
        state = LogState(env_state, jnp.where(done, 0.0, ret), jnp.where(done, 0, length),
                         jnp.where(done, ret, state.returned_episode_returns),
                         jnp.where(done, length, state.returned_episode_lengths))
        info = {**info, "returned_episode_returns": state.returned_episode_returns, "returned_episode": done}
        return obs, state, reward, done, info


class FlattenObservationWrapper:
    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        return getattr(self._env, name)

    def obs_size(self, params) -> int:
        return int(np.prod(self._env.observation_space(params).shape))

    def reset(self, key, params=None):
        obs, state = self._env.reset(key, params)
        return obs.reshape(-1), state

    def step(self, key, state, action, params=None):
        obs, state, reward, done, info = self._env.step(key, state, action, params)
        return obs.reshape(-1), state, reward, done, info


class ActorCritic(nn.Module):
    action_dim: int

    @nn.compact
    def __call__(self, x):
        pi = nn.tanh(nn.Dense(64)(nn.tanh(nn.Dense(64)(x))))
        mean = nn.Dense(self.action_dim, kernel_init=nn.initializers.orthogonal(0.01))(pi)
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_dim,))
        v = nn.Dense(1)(nn.tanh(nn.Dense(64)(nn.tanh(nn.Dense(64)(x)))))
        return distrax.MultivariateNormalDiag(mean, jnp.exp(log_std)), v[..., 0]


def make_train(env, env_params, *, num_envs=64, num_steps=32, num_updates=40, epochs=4, minibatches=4,
               lr=3e-4, gamma=0.99, gae_lambda=0.95, clip=0.2, random_actions=False):
    """``train(key) -> (mean return of the episodes finished in each update [num_updates], count)``.

    ``random_actions=True`` runs the same loop with uniform actions and no updates: the reference.
    """
    env = LogWrapper(FlattenObservationWrapper(env))
    space = env.action_space(env_params)
    net = ActorCritic(space.shape[0])
    tx = optax.chain(optax.clip_by_global_norm(0.5), optax.adam(lr, eps=1e-5))
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    batch = num_envs * num_steps

    def train(key):
        key, k_init, k_reset = jax.random.split(key, 3)
        params = net.init(k_init, jnp.zeros((env.obs_size(env_params),)))
        opt_state = tx.init(params)
        obs, env_state = v_reset(jax.random.split(k_reset, num_envs), env_params)

        def update(carry, _):
            params, opt_state, env_state, obs, key = carry

            def env_step(c, _):
                env_state, obs, key = c
                key, k_act, k_env = jax.random.split(key, 3)
                pi, value = net.apply(params, obs)
                action = pi.sample(seed=k_act)
                if random_actions:
                    action = jax.random.uniform(k_act, action.shape, minval=space.low, maxval=space.high)
                log_prob = pi.log_prob(action)
                obs2, env_state, reward, done, info = v_step(jax.random.split(k_env, num_envs), env_state,
                                                             action, env_params)
                return (env_state, obs2, key), (obs, action, log_prob, value, reward, done, info)

            (env_state, obs, key), traj = jax.lax.scan(env_step, (env_state, obs, key), None, num_steps)
            t_obs, t_act, t_logp, t_val, t_rew, t_done, info = traj
            _, last_val = net.apply(params, obs)

            def gae(c, x):
                adv, next_val = c
                done, val, rew = x
                delta = rew + gamma * next_val * (1 - done) - val
                adv = delta + gamma * gae_lambda * (1 - done) * adv
                return (adv, val), adv

            _, adv = jax.lax.scan(gae, (jnp.zeros_like(last_val), last_val), (t_done, t_val, t_rew), reverse=True)
            targets = adv + t_val

            def epoch(c, _):
                params, opt_state, key = c
                key, k_perm = jax.random.split(key)
                perm = jax.random.permutation(k_perm, batch)
                shuffle = lambda x: x.reshape((batch,) + x.shape[2:])[perm].reshape((minibatches, -1) + x.shape[2:])
                data = jax.tree.map(shuffle, (t_obs, t_act, t_logp, t_val, adv, targets))

                def minibatch(c, mb):
                    params, opt_state = c
                    o, a, old_logp, old_val, a_hat, target = mb

                    def loss(p):
                        pi, val = net.apply(p, o)
                        ratio = jnp.exp(pi.log_prob(a) - old_logp)
                        a_n = (a_hat - a_hat.mean()) / (a_hat.std() + 1e-8)
                        actor = -jnp.minimum(ratio * a_n, jnp.clip(ratio, 1 - clip, 1 + clip) * a_n).mean()
                        val_clipped = old_val + jnp.clip(val - old_val, -clip, clip)
                        critic = 0.5 * jnp.maximum((val - target) ** 2, (val_clipped - target) ** 2).mean()
                        return actor + 0.5 * critic

                    updates, opt_state = tx.update(jax.grad(loss)(params), opt_state)
                    return (optax.apply_updates(params, updates), opt_state), None

                (params, opt_state), _ = jax.lax.scan(minibatch, (params, opt_state), data)
                return (params, opt_state, key), None

            if not random_actions:
                (params, opt_state, key), _ = jax.lax.scan(epoch, (params, opt_state, key), None, epochs)
            finished = info["returned_episode"]
            mean_return = jnp.sum(info["returned_episode_returns"] * finished) / jnp.maximum(finished.sum(), 1)
            return (params, opt_state, env_state, obs, key), (mean_return, finished.sum())

        _, metrics = jax.lax.scan(update, (params, opt_state, env_state, obs, key), None, num_updates)
        return metrics

    return train
