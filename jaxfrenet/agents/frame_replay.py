"""A replay that stores each step's new observation rows once, and rebuilds observations exactly.

The paper preset's observation is a sliding window of ``H`` rows (30 ticks x
30 features): each step appends its ``T`` new tick rows (10) and drops the
oldest ``T``, and a new episode's observation repeats its first row ``H``
times.  A transition's ``obs`` and ``next_obs`` share ``H - T`` rows, and
consecutive transitions share ``H - T`` more, so the full replay
(:mod:`jaxfrenet.agents.replay`) keeps every row ``2 H / T`` times.  Like the
frame stores of Atari DQN buffers, :class:`FrameReplay` keeps, per step and env:

* ``rows`` ``[T, F]``: the rows the step appended (the last ``T`` rows of
  ``info["final_obs"]``, taken before any reset);
* ``first`` ``[F]``: the first row of the observation acted on, which is the
  episode's reset row while the episode is younger than ``K = ceil(H / T)`` steps;
* ``age``: steps since the episode's reset, clipped at ``K``;

in a ring of ``R + K + n - 1`` step rows (``R = capacity / num_envs``) written
every update, beside a :class:`~jaxfrenet.agents.replay.ReplayBuffer` of the
transitions' small fields (action, n-step reward and discount, and ``boot``,
the steps from the observation to the one whose final observation bootstraps),
which lags ``n - 1`` steps behind through the n-step window.  Sampling draws
the slots exactly as the full replay does and rebuilds ``obs`` (from the
``K`` steps before it) and ``next_obs`` (from the bootstrap step and the
``K - 1`` before it), putting the reset row where a window reaches back past
the episode's start.  The batches are bit-identical to the full replay's, at
``(T + 1) F`` stored observation values per transition instead of ``2 H F``
(660 bytes instead of 3600 for the paper preset in float16).

Which layout an env has is its ``observation_window`` (``(H, T)``, or
``None`` where its observation is not such a window); the learners choose
with ``obs_storage`` (:func:`resolve`).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxfrenet.agents import replay

__all__ = ["FrameReplay", "FrameTransition", "OBS_STORAGES", "resolve", "window_of", "init", "push",
           "sample_with_slots", "nbytes", "check_memory"]

OBS_STORAGES = ("auto", "full", "frames")


class FrameTransition(NamedTuple):
    """The small fields of a transition (leaves ``[...]``, ``[capacity, ...]`` in the buffer)."""

    action: jax.Array     # [*action_shape] the action taken
    reward: jax.Array     # [] float32, the n-step discounted reward
    discount: jax.Array   # [] float32, gamma^m, or 0 where the episode terminated
    boot: jax.Array       # [] uint8, m - 1: steps from obs to the step whose final obs bootstraps


class FrameReplay(NamedTuple):
    """Transitions in a ring of ``capacity`` slots, their observations as per-step rows.

    Attributes:
      transitions: a :class:`~jaxfrenet.agents.replay.ReplayBuffer` of
        :class:`FrameTransition`; slot ``i`` holds env ``i % num_envs``.
      rows: ``[S, num_envs, T, F]`` the rows each step appended (storage dtype).
      first: ``[S, num_envs, F]`` the first row of the observation acted on.
      age: ``[S, num_envs]`` uint8, steps since the episode's reset, at most ``K``.
      age_now: ``[num_envs]`` int32, the age of the observation the envs show now.
      written: int32 ``[]``, steps written so far (step ``s`` is row ``s % S``).
    """

    transitions: replay.ReplayBuffer
    rows: jax.Array
    first: jax.Array
    age: jax.Array
    age_now: jax.Array
    written: jax.Array

    @property
    def capacity(self) -> int:
        return self.transitions.capacity

    @property
    def size(self) -> jax.Array:
        return self.transitions.size


def window_of(env) -> tuple[int, int] | None:
    """``(H, T)`` where ``env``'s observation is a sliding window of rows, else ``None``."""
    window = getattr(env, "observation_window", None)
    return None if window is None else (int(window[0]), int(window[1]))


def resolve(obs_storage: str, env, structured: bool = False) -> str:
    """``"full"`` or ``"frames"`` for a learner's ``obs_storage`` on ``env``.

    ``auto`` stores frames where the env's observation is a sliding window
    (:func:`window_of`) and is a plain array, in full otherwise.
    ``structured``: the learner stores observation pytrees (an asymmetric
    critic's pair), which only the full replay holds.  Raises ``ValueError``
    for ``frames`` where it cannot apply.
    """
    if obs_storage not in OBS_STORAGES:
        raise ValueError(f"obs_storage={obs_storage!r}; choose one of {OBS_STORAGES}")
    fits = window_of(env) is not None and not structured
    if obs_storage == "frames" and not fits:
        why = ("stores observation pairs (critic_input=state)" if structured else
               f"runs on {getattr(env, 'name', type(env).__name__)}, whose observation is not a sliding "
               f"window of rows")
        raise ValueError(f"obs_storage='frames' needs an env whose observation is a sliding window of rows "
                         f"(the paper preset's); this learner {why}: use obs_storage=full or auto")
    if obs_storage == "auto":
        return "frames" if fits else "full"
    return obs_storage


def _sizes(window, capacity: int, num_envs: int, n_step: int):
    """``(K, ring steps S, buffer rows R)``."""
    history, per_step = window
    k = math.ceil(history / per_step)
    rows = capacity // num_envs
    return k, rows + k + n_step - 1, rows


def nbytes(window, obs_shape, obs_dtype, action_shape, action_dtype, capacity: int, num_envs: int,
           n_step: int) -> int:
    """Bytes of a :class:`FrameReplay` of ``capacity`` transitions (``capacity % num_envs == 0``)."""
    _, steps, _ = _sizes(window, capacity, num_envs, n_step)
    features = int(obs_shape[-1])
    per_step = (window[1] + 1) * features * np.dtype(obs_dtype).itemsize + 1
    small = (int(np.prod(action_shape, dtype=np.int64)) * np.dtype(action_dtype).itemsize + 4 + 4 + 1)
    return int(steps * num_envs * per_step + capacity * small)


def check_memory(total: int, capacity: int, limit_gib: float, *, seeds: int = 1,
                 field: str = "buffer_size") -> int:
    """Raises ``ValueError`` when ``seeds`` buffers of ``total`` bytes exceed ``limit_gib``."""
    if total * seeds > limit_gib * 2**30:
        raise ValueError(
            f"replay memory estimate {total * seeds / 2**30:.2f} GiB = {seeds} seed(s) x {capacity} "
            f"transitions x {total / capacity:.0f} bytes exceeds the limit of {limit_gib:g} GiB; lower "
            f"{field} or num_seeds, or raise max_replay_gib")
    return total * seeds


def init(window, obs_shape, obs_dtype, action_shape, action_dtype, capacity: int, num_envs: int,
         n_step: int) -> FrameReplay:
    """An empty frame replay; ``capacity`` a multiple of ``num_envs`` (every add is one row of envs)."""
    if capacity % num_envs:
        raise ValueError(f"a frame replay's capacity ({capacity}) must be a multiple of num_envs ({num_envs})")
    history, per_step = window
    if tuple(obs_shape)[0] != history:
        raise ValueError(f"observation shape {tuple(obs_shape)} does not start with the window's {history} rows")
    _, steps, _ = _sizes(window, capacity, num_envs, n_step)
    features = int(obs_shape[-1])
    small = FrameTransition(jax.ShapeDtypeStruct(tuple(action_shape), action_dtype),
                            jax.ShapeDtypeStruct((), jnp.float32), jax.ShapeDtypeStruct((), jnp.float32),
                            jax.ShapeDtypeStruct((), jnp.uint8))
    return FrameReplay(replay.init(small, capacity),
                       jnp.zeros((steps, num_envs, per_step, features), obs_dtype),
                       jnp.zeros((steps, num_envs, features), obs_dtype),
                       jnp.zeros((steps, num_envs), jnp.uint8),
                       jnp.zeros((num_envs,), jnp.int32), jnp.zeros((), jnp.int32))


def push(buffer: FrameReplay, window: replay.NStepWindow, frame_window, obs, action, reward, final_obs,
         terminated, done, gamma: float):
    """One step of all envs (as :func:`jaxfrenet.agents.offpolicy.push`); returns ``(buffer, window)``.

    ``obs``: ``[B, H, F]`` the observations acted on; ``final_obs``: the
    true next observations (``info["final_obs"]``, before any reset).
    """
    history, per_step = frame_window
    k, steps, _ = _sizes(frame_window, buffer.capacity, obs.shape[0], window.reward.shape[0])
    slot = buffer.written % steps
    put = lambda store, x: jax.lax.dynamic_update_index_in_dim(store, x.astype(store.dtype), slot, axis=0)
    rows = put(buffer.rows, final_obs[:, history - per_step:])
    first = put(buffer.first, obs[:, 0])
    age = put(buffer.age, buffer.age_now)
    age_now = jnp.where(done, 0, jnp.minimum(buffer.age_now + 1, k)).astype(jnp.int32)
    window, out, valid = replay.nstep_push(window, obs, action, reward, final_obs, terminated, done, gamma)
    small = FrameTransition(out.action, out.reward, out.discount, replay.nstep_boot(window).astype(jnp.uint8))
    transitions = replay.add(buffer.transitions, small, valid)
    return FrameReplay(transitions, rows, first, age, age_now, buffer.written + 1), window


def sample_with_slots(buffer: FrameReplay, frame_window, n_step: int, key, batch_size: int):
    """``(Transition batch [batch_size] in storage dtypes, slots)``, as
    :func:`jaxfrenet.agents.replay.sample_with_slots` draws from the full replay."""
    history, per_step = frame_window
    num_envs = buffer.rows.shape[1]
    k, steps, rows_per_ring = _sizes(frame_window, buffer.capacity, num_envs, n_step)
    small, slots = replay.sample_with_slots(buffer.transitions, key, batch_size)
    row, env = slots // num_envs, slots % num_envs
    written = buffer.written - (n_step - 1)           # transition rows written so far
    step = written - 1 - jnp.remainder(written - 1 - row, rows_per_ring)   # the obs's step
    boot = step + small.boot.astype(jnp.int32)
    at = lambda store, s: store.at[jnp.remainder(s, steps), env].get(mode="promise_in_bounds")
    first = at(buffer.first, step)[:, None, :]                                  # [B, 1, F]

    def window_ending(last, reach):
        """The last ``history`` rows of the chunks of steps ``last - K + 1 .. last``; a step more than
        ``reach`` [B] steps before ``last`` precedes the episode, and shows its reset row instead."""
        chunks = [jnp.where((j <= reach)[:, None, None], at(buffer.rows, last - j), first)
                  for j in range(k - 1, -1, -1)]
        return jnp.concatenate(chunks, axis=1)[:, -history:]

    age = lambda s: at(buffer.age, s).astype(jnp.int32)
    obs = window_ending(step - 1, age(step) - 1)
    next_obs = window_ending(boot, age(boot))
    filled = buffer.size > 0            # the full replay's empty slots are zeros
    obs, next_obs = (jnp.where(filled, x, jnp.zeros_like(x)) for x in (obs, next_obs))
    batch = replay.Transition(obs, small.action, small.reward, next_obs, small.discount)
    return batch, slots
