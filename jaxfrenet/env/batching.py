"""Moving states between the batched layout and one environment, and the auto-reset's selection.

A batched :class:`~jaxfrenet.env.state.EnvState` keeps the environment axis
*last* on every leaf but the history, which keeps it first; ``jax.vmap`` sees
states stacked batch-first.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxfrenet.env._xla_cpu import batch_to_last
from jaxfrenet.env.state import EnvParams, EnvState
from jaxfrenet.sim import counter_rng as crng

__all__ = ["env_slice", "as_batch_of_one", "env_last", "batch_leading", "broadcast_unbatched", "split_key",
           "select_env", "SingleEnvCalls"]


def env_slice(state: EnvState, index) -> EnvState:
    """Environment ``index`` of a batched state (its environment axis removed)."""
    return jax.tree.map(lambda x: x[..., index], state).replace(history=state.history[index])


def as_batch_of_one(state: EnvState) -> EnvState:
    """The inverse of ``env_slice(state, 0)`` for a batch of one."""
    return jax.tree.map(lambda x: x[..., None], state).replace(history=state.history[None])


def env_last(state: EnvState) -> EnvState:
    """A state stacked batch-first (as ``jax.vmap`` sees it) in the env-axis-last layout."""
    return jax.tree.map(batch_to_last, state).replace(history=state.history)


def batch_leading(state: EnvState) -> EnvState:
    """The inverse of :func:`env_last`."""
    return jax.tree.map(lambda x: jnp.moveaxis(x, -1, 0), state).replace(history=state.history)


def broadcast_unbatched(tree, batched, size: int):
    """``tree`` with each leaf that ``batched`` marks False repeated ``size`` times on a new axis 0."""
    return jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (size,) + jnp.shape(x)), tree, batched)


def split_key(key):
    """``jax.random.split(key)`` for one key, or per key for a batch of keys."""
    if crng.is_key_batch(key):
        k = jax.vmap(jax.random.split)(key)
        return k[:, 0], k[:, 1]
    return jax.random.split(key)


def select_env(done, fresh: EnvState, current: EnvState) -> EnvState:
    """``fresh`` where ``done`` [B], else ``current`` (env axis last; history's first)."""
    sel = lambda f, c: jnp.where(done, f, c)
    return EnvState(
        ego=jax.tree.map(sel, fresh.ego, current.ego),
        traffic=jax.tree.map(sel, fresh.traffic, current.traffic),
        history=jnp.where(done[:, None, None], fresh.history, current.history),
        step=sel(fresh.step, current.step), episode_return=sel(fresh.episode_return, current.episode_return),
        lane=sel(fresh.lane, current.lane),
        sensed=None if current.sensed is None else sel(fresh.sensed, current.sensed))


class SingleEnvCalls:
    """The single-environment calls ``reset`` / ``step`` of an env with batched ``reset_batch`` / ``step_batch``.

    They run the batched calls with a batch of one.  Under ``jax.vmap`` their
    vmap rule (``jax.custom_batching.custom_vmap``) hands the whole batch to
    the batched calls with one key per environment instead, so environment
    ``i`` gets exactly what ``step(keys[i], ...)`` alone gives it.  A batch of
    parameters has no shared program and is vmapped as usual.
    """

    @functools.cached_property
    def _single_reset(self):
        single = jax.custom_batching.custom_vmap(self._reset_one)
        single.def_vmap(self._reset_vmapped)
        return single

    @functools.cached_property
    def _single_step(self):
        single = jax.custom_batching.custom_vmap(self._step_one)
        single.def_vmap(self._step_vmapped)
        return single

    def reset(self, key, params: EnvParams | None = None):
        """Starts one episode.  Returns ``(obs, state)``.  Under ``jax.vmap`` it runs ``reset_batch``."""
        params = self.default_params if params is None else params
        return self._single_reset(key, params)

    def step(self, key, state: EnvState, action, params: EnvParams | None = None):
        """One RL step of one environment.  Under ``jax.vmap`` it runs ``step_batch`` on the batch."""
        params = self.default_params if params is None else params
        return self._single_step(key, state, jnp.asarray(action), params)

    def _reset_one(self, key, params):
        obs, state = self.reset_batch(key, params, 1)
        return obs[0], env_slice(state, 0)

    def _step_one(self, key, state, action, params):
        out = self.step_batch(key, as_batch_of_one(state), action[None], params)
        obs, next_state, reward, terminated, truncated, info = out
        first = lambda x: x[0]
        return (obs[0], env_slice(next_state, 0), reward[0], terminated[0], truncated[0],
                jax.tree.map(first, info))

    def _reset_vmapped(self, axis_size, in_batched, key, params):
        """``vmap`` rule of :meth:`reset`: one ``reset_batch`` with a key per environment."""
        in_batched = tuple(in_batched)
        if any(jax.tree.leaves(in_batched[1])):            # a batch of params: no shared program
            out = jax.vmap(self._reset_one)(*broadcast_unbatched((key, params), in_batched, axis_size))
        else:
            obs, state = self.reset_batch(broadcast_unbatched(key, in_batched[0], axis_size), params, axis_size)
            out = obs, batch_leading(state)
        return out, jax.tree.map(lambda _: True, out)

    def _step_vmapped(self, axis_size, in_batched, key, state, action, params):
        """``vmap`` rule of :meth:`step`: one ``step_batch`` with a key per environment."""
        in_batched = tuple(in_batched)
        if any(jax.tree.leaves(in_batched[3])):            # a batch of params: no shared program
            args = broadcast_unbatched((key, state, action, params), in_batched, axis_size)
            out = jax.vmap(self._step_one)(*args)
        else:
            key, state, action = broadcast_unbatched((key, state, action), in_batched[:3], axis_size)
            obs, next_state, reward, terminated, truncated, info = self.step_batch(
                key, env_last(state), action, params)
            out = obs, batch_leading(next_state), reward, terminated, truncated, info
        return out, jax.tree.map(lambda _: True, out)
