"""What the off-policy learners (DDPG, DQN) share: replay sizing, the warm-up gate, pushing, checks.

Both learners run one batched environment step of all ``num_envs`` envs per
update, push its (n-step) transitions into a replay buffer held in the runner
state, and take ``gradient_steps`` gradient steps once ``learning_starts``
environment steps are done.  The pieces of that loop that do not depend on the
learner's networks live here once (as SB3's ``OffPolicyAlgorithm``):

* :func:`validate` checks the fields every off-policy config has (sizes, the
  replay budget, ``gamma`` / ``tau``, the replay's storage dtype);
* :func:`replay_layout` chooses how the replay stores observations (in full,
  or as per-step frames where the env's observation is a sliding window:
  :mod:`jaxfrenet.agents.frame_replay`, bit-identical batches), rounds
  ``buffer_size`` to a multiple of ``num_envs`` (contiguous adds) and refuses
  a buffer over ``max_replay_gib``; the :class:`ReplayLayout` it returns
  builds the buffer and its n-step window, adds one step of all envs, and
  samples;
* :func:`gated` runs the learner's ``learn`` as a real branch once the
  warm-up is over (NaN losses before), and counts the gradient steps;
* :func:`adam` is the optimiser both use (optionally clipped and annealed).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax

from jaxfrenet.agents import common, frame_replay, replay
from jaxfrenet.agents.common import linear_schedule

__all__ = ["validate", "check_config", "ReplayLayout", "replay_layout", "gated", "adam", "learning_updates"]


def check_config(config, **ranges) -> None:
    """:func:`~jaxfrenet.agents.common.check_config` plus the replay's storage (``obs_dtype``,
    ``obs_storage``)."""
    common.check_config(config, **ranges)
    if config.obs_dtype not in replay.OBS_DTYPES:
        raise ValueError(f"obs_dtype={config.obs_dtype!r}; choose one of {tuple(replay.OBS_DTYPES)}")
    if config.obs_storage not in frame_replay.OBS_STORAGES:
        raise ValueError(f"obs_storage={config.obs_storage!r}; choose one of {frame_replay.OBS_STORAGES}")


def validate(config, *, positive_ints=(), positive=(), unit=(), nonnegative=()) -> None:
    """The checks every off-policy config shares, plus the learner's own ranges.

    Raises ``ValueError`` naming the first field out of range.
    """
    check_config(config,
                 positive_ints=("total_timesteps", "num_envs", "gradient_steps", "batch_size", "buffer_size",
                                "num_seeds", "n_step") + tuple(positive_ints),
                 positive=("max_replay_gib", "reward_scale") + tuple(positive),
                 unit=("gamma", "tau") + tuple(unit),
                 nonnegative=("learning_starts", "max_grad_norm") + tuple(nonnegative))
    if config.total_timesteps < config.num_envs:
        raise ValueError(f"total_timesteps={config.total_timesteps} is less than one update's "
                         f"num_envs={config.num_envs} env steps")


@dataclasses.dataclass(frozen=True)
class ReplayLayout:
    """How a learner's replay holds its transitions (static: built once per learner).

    Attributes:
      example: one :class:`~jaxfrenet.agents.replay.Transition` in storage
        dtypes (``jax.ShapeDtypeStruct`` leaves; also the n-step window's layout).
      capacity: transition slots, a multiple of ``num_envs``.
      num_envs, n_step: the learner's.
      frames: ``(H, T)`` where observations are stored as per-step frames
        (:mod:`jaxfrenet.agents.frame_replay`), ``None`` where in full.
    """

    example: Any
    capacity: int
    num_envs: int
    n_step: int
    frames: tuple[int, int] | None

    @property
    def nbytes(self) -> int:
        """Bytes of one buffer (the n-step window aside)."""
        if self.frames is None:
            return replay.nbytes(self.example, self.capacity)
        return frame_replay.nbytes(self.frames, self.example.obs.shape, self.example.obs.dtype,
                                   self.example.action.shape, self.example.action.dtype, self.capacity,
                                   self.num_envs, self.n_step)

    def init(self):
        """``(buffer, window)``: an empty replay and the n-step window of every env."""
        window = replay.nstep_init(self.example, self.n_step, self.num_envs)
        if self.frames is None:
            return replay.init(self.example, self.capacity), window
        ex = self.example
        return frame_replay.init(self.frames, ex.obs.shape, ex.obs.dtype, ex.action.shape, ex.action.dtype,
                                 self.capacity, self.num_envs, self.n_step), window

    def push(self, buffer, window, obs, action, reward, final_obs, terminated, done, gamma: float):
        """One step of all envs into the n-step window and the replay; returns ``(buffer, window)``.

        ``final_obs`` is the true next observation (``info["final_obs"]``), so a
        truncated episode is bootstrapped; ``terminated`` marks those that are not.
        """
        if self.frames is not None:
            return frame_replay.push(buffer, window, self.frames, obs, action, reward, final_obs, terminated,
                                     done, gamma)
        window, transition, valid = replay.nstep_push(window, obs, action, reward, final_obs, terminated,
                                                      done, gamma)
        return replay.add(buffer, transition, valid), window

    def sample_with_slots(self, buffer, key, batch_size: int):
        """``(batch, slots)`` drawn uniformly from the filled slots, in storage dtypes
        (:func:`jaxfrenet.agents.replay.sample_with_slots`; slot ``i`` holds env ``i % num_envs``)."""
        if self.frames is None:
            return replay.sample_with_slots(buffer, key, batch_size)
        return frame_replay.sample_with_slots(buffer, self.frames, self.n_step, key, batch_size)


def replay_layout(config, env, example, structured: bool = False) -> ReplayLayout:
    """The :class:`ReplayLayout` of ``config`` on ``env`` for transitions like ``example``.

    ``config.obs_storage`` picks the observations' storage
    (:func:`jaxfrenet.agents.frame_replay.resolve`; ``structured``: the
    observations are pytrees).  Raises ``ValueError`` when ``num_seeds``
    buffers exceed ``max_replay_gib``.
    """
    capacity = replay.round_capacity(config.buffer_size, config.num_envs)
    storage = frame_replay.resolve(config.obs_storage, env, structured)
    frames = frame_replay.window_of(env) if storage == "frames" else None
    layout = ReplayLayout(example, capacity, config.num_envs, config.n_step, frames)
    if frames is None:
        replay.check_memory(example, capacity, config.max_replay_gib, seeds=config.num_seeds)
    else:
        frame_replay.check_memory(layout.nbytes, capacity, config.max_replay_gib, seeds=config.num_seeds)
    return layout


def gated(config, env_steps, grad_steps, learn, loss_keys, nets, *operands):
    """``learn(nets, *operands) -> (nets, losses)`` once ``env_steps >= learning_starts``.

    Before that, ``nets`` unchanged and NaN for each of ``loss_keys``.  The
    step counters are never batched (not even under vmap over seeds), so this
    stays a real branch: no gradient work during the warm-up.  Returns
    ``(nets, losses, grad_steps)`` with ``gradient_steps`` added once learning.
    """
    learning = env_steps >= config.learning_starts

    def skip(nets, *_):
        nan = jnp.float32(jnp.nan)
        return nets, {k: nan for k in loss_keys}

    nets, losses = jax.lax.cond(learning, learn, skip, nets, *operands)
    grad_steps = grad_steps + jnp.where(learning, config.gradient_steps, 0).astype(jnp.int32)
    return nets, losses, grad_steps


def learning_updates(config, num_updates: int) -> int:
    """Updates that take gradient steps: those whose env step count reaches ``learning_starts``."""
    return max(num_updates - max(-(-config.learning_starts // config.num_envs), 1) + 1, 1)


def adam(lr, max_grad_norm, anneal_steps: int | None = None):
    """Adam, after a global gradient-norm clip when ``max_grad_norm > 0``; with ``anneal_steps``
    the learning rate decays linearly to 0 over that many optimiser steps."""
    if anneal_steps is not None:
        lr = linear_schedule(lr, 0.0, anneal_steps)
    if max_grad_norm > 0:
        return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(lr))
    return optax.adam(lr)
