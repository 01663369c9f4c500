"""What every learner shares: the learner contract, advantages, averaging, schedules, metrics.

**The learner contract.**  Each learner module exposes

    make_learner(config, env, env_params) -> Learner
    make_train(config, env, env_params)   -> train(key) -> (runner_state, metrics)
    make_policy(runner_state, ...)        -> act(obs, key) -> action

A :class:`Learner` is three pure pieces: ``init(key) -> runner_state``,
``update(runner_state) -> (runner_state, metrics)`` (one update: collect a
rollout, take the gradient steps) and ``num_updates``.  ``train`` is
``init`` followed by a ``lax.scan`` of ``update``; the training command runs
the same ``update`` in jitted chunks, checkpoints the ``runner_state`` pytree
between them, and resumes bit for bit.  ``jax.jit(jax.vmap(train))(keys)``
trains several seeds at once.

**Environments** are driven through their batched API (``reset_batch`` /
``step_batch``; observations and actions batch-first), so learners work on
any environment with that API -- the highway and the probe environments of
the tests alike.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Learner", "train_from", "trainer", "gae", "no_bootstrap", "polyak", "linear_schedule", "episode_metrics",
           "EPISODE_KEYS"]


class Learner(NamedTuple):
    """A learner as pure functions (see the module docstring)."""

    init: Callable[[Any], Any]
    update: Callable[[Any], tuple[Any, dict]]
    num_updates: int
    steps_per_update: int          # environment steps (all envs) per update


def train_from(learner: Learner) -> Callable:
    """``train(key) -> (runner_state, metrics)``: init, then scan ``update`` over all updates.

    ``metrics`` holds one entry per update (leading axis ``num_updates``).
    """
    def train(key):
        state = learner.init(key)
        return jax.lax.scan(lambda s, _: learner.update(s), state, None, length=learner.num_updates)
    return train


def trainer(make_learner) -> Callable:
    """``make_train(config, env, env_params, *args) -> train(key) -> (runner_state, metrics)``:
    :func:`train_from` a ``make_learner``; metrics have a leading ``num_updates`` axis."""
    def make_train(config, env, env_params, *args, **kwargs):
        return train_from(make_learner(config, env, env_params, *args, **kwargs))
    make_train.__doc__ = trainer.__doc__
    return make_train


def gae(rewards, values, next_values, terminated, done, gamma, lam):
    """Generalised advantage estimation over a rollout, bootstrapping on truncation.

    Args:
      rewards: [T, ...] r_t.
      values: [T, ...] V(s_t).
      next_values: [T, ...] V of the state that followed transition t: V(s_{t+1}),
        or V(final observation) where the episode ended at t (so a truncated
        episode is bootstrapped from where it really stopped).
      terminated: [T, ...] bool, the episode ended in a terminal state at t
        (no bootstrapping).
      done: [T, ...] bool, terminated or truncated at t (the advantage stops
        accumulating across the boundary).
      gamma, lam: discount and GAE lambda (lambda = 1 gives Monte-Carlo-style
        returns bootstrapped at the rollout end and at truncations).
    Returns:
      ``(advantages, returns)``, each [T, ...]; ``returns = advantages + values``.
    """
    not_term = 1.0 - terminated.astype(jnp.float32)
    not_done = 1.0 - done.astype(jnp.float32)
    deltas = rewards + gamma * not_term * next_values - values

    def body(acc, x):
        delta, nd = x
        acc = delta + gamma * lam * nd * acc
        return acc, acc

    _, adv = jax.lax.scan(body, jnp.zeros_like(deltas[0]), (deltas, not_done), reverse=True)
    return adv, adv + values


def no_bootstrap(terminated, info, bootstrap_at_goal: bool):
    """Where a transition's target must not bootstrap: ``terminated``, less the
    episodes that ended by reaching their goal (``info["success"]``) when
    ``bootstrap_at_goal`` -- those are bootstrapped like truncated ones."""
    return terminated & ~info["success"] if bootstrap_at_goal else terminated


def polyak(target, online, tau):
    """``tau * online + (1 - tau) * target``, leaf by leaf (soft target update)."""
    return jax.tree.map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)


def linear_schedule(start, end, steps):
    """``f(count) -> value`` going linearly from ``start`` to ``end`` over ``steps``, then flat.

    Usable as an optax learning-rate schedule (``count`` = optimiser steps) or
    for exploration (``count`` = environment steps).
    """
    steps = max(int(steps), 1)

    def schedule(count):
        frac = jnp.clip(jnp.asarray(count, jnp.float32) / steps, 0.0, 1.0)
        return start + frac * (end - start)

    return schedule


EPISODE_KEYS = ("episode_return", "episode_length", "success")


def episode_metrics(info) -> dict:
    """Sums over the episodes that ended in a batch of steps, for averaging later.

    Args:
      info: the env's ``info`` with leaves ``[..., B]`` (any leading axes, e.g.
        the rollout's time axis): ``episode_done``, ``episode_return``,
        ``episode_length``, ``success``.
    Returns:
      ``{"episodes": n, "episode_return_sum": ..., "episode_length_sum": ...,
      "success_sum": ...}`` -- combine over updates, then divide by ``episodes``
      (:func:`finish_episode_metrics`) -- and, where the env flags them
      (``info["invalid_action"]``, a NaN action replaced by the hold action),
      ``"invalid_actions"``: how many of the batch's actions were invalid.
    """
    done = info["episode_done"].astype(jnp.float32)
    out = {"episodes": done.sum()}
    for k in EPISODE_KEYS:
        out[k + "_sum"] = (done * info[k].astype(jnp.float32)).sum()
    if "invalid_action" in info:
        out["invalid_actions"] = info["invalid_action"].astype(jnp.float32).sum()
    return out


def finish_episode_metrics(sums: dict) -> dict:
    """Means from :func:`episode_metrics` sums; NaN when no episode ended."""
    n = sums["episodes"]
    safe = jnp.maximum(n, 1.0)
    out = {"episodes": n}
    for k in EPISODE_KEYS:
        out[k] = jnp.where(n > 0, sums[k + "_sum"] / safe, jnp.nan)
    out["success_rate"] = out.pop("success")
    if "invalid_actions" in sums:
        out["invalid_actions"] = sums["invalid_actions"]
    return out


__all__ += ["finish_episode_metrics", "check_config"]


def check_config(config, *, positive_ints=(), positive=(), unit=(), nonnegative=()) -> None:
    """Raises ``ValueError`` naming the first field out of range.

    ``positive_ints``: integers >= 1; ``positive``: numbers > 0; ``unit``: in
    [0, 1]; ``nonnegative``: numbers >= 0.  A traced field (a hyper-parameter
    swept inside one program, :mod:`jaxfrenet.sweep`) is skipped: its values
    were checked one by one before tracing.
    """
    concrete = lambda names: [n for n in names if not isinstance(getattr(config, n), jax.core.Tracer)]
    for name in positive_ints:
        v = getattr(config, name)
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name}={v!r} must be a positive integer")
    for name in concrete(positive):
        if not getattr(config, name) > 0:
            raise ValueError(f"{name}={getattr(config, name)!r} must be > 0")
    for name in concrete(unit):
        if not 0.0 <= getattr(config, name) <= 1.0:
            raise ValueError(f"{name}={getattr(config, name)!r} must be in [0, 1]")
    for name in concrete(nonnegative):
        if not getattr(config, name) >= 0:
            raise ValueError(f"{name}={getattr(config, name)!r} must be >= 0")


OBS_KEY, STATE_KEY = "obs", "state"     # the keys of a PrivilegedObservation's observations
__all__ += ["PrivilegedObservation", "OBS_KEY", "STATE_KEY"]


class PrivilegedObservation:
    """``env`` whose observations are ``{"obs": o, "state": x}``: what it observes, and its exact state.

    ``x`` is ``env.state_features(env_state, params)`` ([B, P]), information the
    agent does not perceive; a learner reads it by key for what only trains
    (an asymmetric critic, like Brax's ``value_obs_key``) and acts on ``"obs"``
    alone.  ``info["final_obs"]`` becomes the same pair, its state half
    ``info["final_state_features"]``.  Every other attribute is ``env``'s.
    """

    def __init__(self, env):
        if not hasattr(env, "state_features"):
            raise ValueError(f"{getattr(env, 'name', type(env).__name__)} has no state_features(state, params) "
                             f"to make privileged observations of")
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    def _observed(self, obs, env_state, params):
        return {OBS_KEY: obs, STATE_KEY: self.env.state_features(env_state, params)}

    def reset_batch(self, key, params=None, num_envs=1):
        obs, env_state = self.env.reset_batch(key, params, num_envs)
        return self._observed(obs, env_state, params), env_state

    def step_batch(self, key, env_state, action, params=None):
        obs, env_state, reward, terminated, truncated, info = self.env.step_batch(key, env_state, action, params)
        info = {**info, "final_obs": {OBS_KEY: info["final_obs"], STATE_KEY: info["final_state_features"]}}
        return self._observed(obs, env_state, params), env_state, reward, terminated, truncated, info
