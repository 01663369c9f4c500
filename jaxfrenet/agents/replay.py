"""A uniform experience replay buffer held as pure arrays (for DDPG and DQN).

::

    buffer = replay.init(example, capacity)       # example: one transition (a pytree)
    buffer = replay.add(buffer, batch)            # batch: leaves [n, ...], e.g. one step of n envs
    batch = replay.sample(buffer, key, 256)       # leaves [256, ...], uniform over filled slots

The buffer is a :class:`ReplayBuffer` pytree -- ``data`` (the example's
structure with a leading ``capacity`` axis), the insert ``position`` and the
number of filled slots ``size`` -- so it lives inside the learner's runner
state, goes through ``jit`` / ``lax.scan`` / ``vmap`` and is checkpointed with it.

**Fast adds.**  A learner adds one row of ``num_envs`` transitions per
environment step.  When ``capacity`` is a multiple of the add size ``n``, the
insert position is always a multiple of ``n`` too, so an add is one contiguous
``dynamic_update_slice`` per leaf and never wraps mid-batch; otherwise ``add``
falls back to a scatter at ``(position + arange(n)) % capacity``, which is
correct for any sizes but several times slower on CPU.  The contiguous path
assumes that every add to a buffer has the same size ``n`` (mixing sizes on a
buffer whose capacity is a multiple of one of them is not supported); the
learners size their buffers with :func:`round_capacity`.

**Memory layout.**  Storage dtypes are the example's: the learners store
observations -- by far the largest part of a transition -- as ``float16``
(:data:`DEFAULT_OBS_DTYPE`), and upcast sampled batches with
:func:`as_float32`.  The highway's observations lie in [-1, 1], where float16
keeps 11 significant bits (absolute error <= 2.4e-4 near +-1, i.e. 0.1 m of a
500 m episode or 2 cm of a 100 m sensing range), well below the paper preset's
perception noise (sigma = 0.01); bfloat16 would keep only 8 bits.  A paper
transition (two 30 x 30 observations, a 3-action, reward, flag) then takes
3.6 KB instead of 7.2 KB: 1e6 transitions are 3.6 GB rather than 7.2 GB.

Here the next observation is stored explicitly rather than recovered from
the following row: the true next observation of a *truncated* transition
(``info["final_obs"]``) is not the next row's observation (that is the new
episode's first), and it arrives in a data-dependent subset of the
environments.  Where the observation is a sliding window of rows (the paper
preset), :mod:`jaxfrenet.agents.frame_replay` stores each step's new rows
once instead, and rebuilds bit-identical batches at about a fifth of the bytes.

**n-step transitions.**  :func:`nstep_push` keeps the last ``n`` steps of
every environment in an :class:`NStepWindow` and turns the oldest into one
:class:`Transition` with ``reward = sum_k gamma^k r_k`` and ``discount =
gamma^m`` (0 if the episode terminated) over the ``m <= n`` steps up to the
window's end or the episode's end, whichever comes first; ``next_obs`` is the
true observation there (``final_obs``), so truncated episodes are
bootstrapped and terminated ones are not.  ``n = 1`` is the ordinary
one-step transition.  Like D4PG / Ape-X, no off-policy correction is applied:
the ``n - 1`` intermediate actions are the behaviour policy's.

**Budget.**  :func:`nbytes` gives a buffer's size before it is allocated and
:func:`check_memory` refuses a configuration whose estimate (seeds x
capacity x transition size) exceeds a limit, with the estimate in the message.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["ReplayBuffer", "Transition", "NStepWindow", "init", "add", "sample", "nstep_init",
           "nstep_push", "nstep_boot", "sample_with_slots", "transition_example", "nbytes", "transition_nbytes",
           "check_memory", "round_capacity", "as_float32", "DEFAULT_OBS_DTYPE", "OBS_DTYPES"]

DEFAULT_OBS_DTYPE = "float16"
OBS_DTYPES = {"float32": jnp.float32, "float16": jnp.float16, "bfloat16": jnp.bfloat16}


class Transition(NamedTuple):
    """What the off-policy learners store (leaves ``[...]``; ``[n, ...]`` in batches).

    The learners' targets are ``reward + discount * V(next_obs)``.
    """

    obs: jnp.ndarray          # [*obs_shape] observation acted on (storage dtype; may be a pytree)
    action: jnp.ndarray       # [*action_shape] the action taken, in the learner's space
    reward: jnp.ndarray       # [] float32, the (n-step discounted) reward
    next_obs: jnp.ndarray     # [*obs_shape] the true observation the bootstrap starts from
    discount: jnp.ndarray     # [] float32, gamma^m, or 0 where the episode terminated


def transition_example(obs_shape, obs_dtype, action_shape, action_dtype) -> Transition:
    """A :class:`Transition` of ``jax.ShapeDtypeStruct`` leaves (for :func:`init`, :func:`nbytes`)."""
    obs = jax.ShapeDtypeStruct(tuple(obs_shape), obs_dtype)
    return Transition(obs=obs, action=jax.ShapeDtypeStruct(tuple(action_shape), action_dtype),
                      reward=jax.ShapeDtypeStruct((), jnp.float32), next_obs=obs,
                      discount=jax.ShapeDtypeStruct((), jnp.float32))


class ReplayBuffer(NamedTuple):
    """Transitions in a ring of ``capacity`` slots.

    Attributes:
      data: the transition pytree with leaves ``[capacity, ...]`` (storage dtypes).
      position: int32 scalar, the slot the next add starts at, in [0, capacity).
      size: int32 scalar, slots filled so far, in [0, capacity]; the filled
        slots are always ``[0, size)`` (the ring fills from slot 0 before it wraps).
    """

    data: Any
    position: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        return int(jax.tree.leaves(self.data)[0].shape[0])


def _leaf_struct(x) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(np.shape(x), jnp.result_type(x))


def transition_nbytes(example) -> int:
    """Bytes one transition takes in storage (the example's shapes and dtypes)."""
    return int(sum(np.prod(s.shape, dtype=np.int64) * np.dtype(s.dtype).itemsize
                   for s in jax.tree.leaves(jax.tree.map(_leaf_struct, example))))


def nbytes(example, capacity: int) -> int:
    """Bytes of a buffer of ``capacity`` transitions shaped like ``example``."""
    return transition_nbytes(example) * int(capacity)


def check_memory(example, capacity: int, limit_gib: float, *, seeds: int = 1,
                 field: str = "buffer_size") -> int:
    """Raises ``ValueError`` when ``seeds`` buffers would exceed ``limit_gib``; returns the bytes.

    Args:
      example: one transition in its storage dtypes.
      capacity: slots per buffer.
      limit_gib: the budget in GiB (2**30 bytes) for all seeds together.
      seeds: buffers held at once (one per seed trained under ``vmap``).
      field: the config field named in the message.
    """
    per = transition_nbytes(example)
    total = per * int(capacity) * int(seeds)
    if total > limit_gib * 2**30:
        raise ValueError(
            f"replay memory estimate {total / 2**30:.2f} GiB = {seeds} seed(s) x {capacity} "
            f"transitions x {per} bytes exceeds the limit of {limit_gib:g} GiB; lower {field} or "
            f"num_seeds, store observations in float16 (obs_dtype), or raise max_replay_gib")
    return total


def round_capacity(capacity: int, add_size: int) -> int:
    """``capacity`` rounded up to a multiple of ``add_size`` (the contiguous-add fast path)."""
    capacity, add_size = int(capacity), int(add_size)
    if capacity < 1 or add_size < 1:
        raise ValueError(f"capacity and add size must be positive, got {capacity} and {add_size}")
    return -(-capacity // add_size) * add_size


def init(example, capacity: int) -> ReplayBuffer:
    """An empty buffer for transitions shaped (and typed) like ``example``.

    Args:
      example: one transition -- a pytree of arrays (or ``jax.ShapeDtypeStruct``)
        without a batch axis, in the dtypes to store.
      capacity: number of slots (a Python int).
    """
    capacity = int(capacity)
    if capacity < 1:
        raise ValueError(f"capacity must be a positive integer, got {capacity}")
    data = jax.tree.map(lambda s: jnp.zeros((capacity,) + tuple(s.shape), s.dtype),
                        jax.tree.map(_leaf_struct, example))
    return ReplayBuffer(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def add(buffer: ReplayBuffer, batch, valid=True) -> ReplayBuffer:
    """Writes ``n`` transitions (leaves ``[n, ...]``) at the insert position, wrapping around.

    Values are cast to the buffer's storage dtypes.  The oldest transitions are
    overwritten once the buffer is full.  ``n <= capacity``.  ``valid``: a
    (traced) scalar bool; where false, the add leaves the buffer as it was
    (the n-step learners' first ``n - 1`` steps have no transition yet).
    """
    leaves = jax.tree.leaves(batch)
    n = int(leaves[0].shape[0])
    capacity = buffer.capacity
    if n > capacity:
        raise ValueError(f"cannot add {n} transitions to a buffer of capacity {capacity}")
    if any(x.shape[0] != n for x in leaves):
        raise ValueError(f"all leaves of a batch need the same leading size, got "
                         f"{[x.shape[0] for x in leaves]}")
    pos = buffer.position
    valid = jnp.asarray(valid, bool)
    if capacity % n == 0:
        # pos is a multiple of n: the n rows [pos, pos + n) never cross the end.
        def write(d, x):
            old = jax.lax.dynamic_slice_in_dim(d, pos, n, axis=0)
            return jax.lax.dynamic_update_slice_in_dim(d, jnp.where(valid, x.astype(d.dtype), old),
                                                       pos, axis=0)
    else:
        idx = (pos + jnp.arange(n, dtype=jnp.int32)) % capacity

        def write(d, x):
            old = d.at[idx].get(mode="promise_in_bounds")
            return d.at[idx].set(jnp.where(valid, x.astype(d.dtype), old), mode="promise_in_bounds")
    data = jax.tree.map(write, buffer.data, batch)
    step = jnp.where(valid, n, 0)
    return ReplayBuffer(data, ((pos + step) % capacity).astype(jnp.int32),
                        jnp.minimum(buffer.size + step, capacity).astype(jnp.int32))


def sample(buffer: ReplayBuffer, key, batch_size: int):
    """``batch_size`` transitions drawn uniformly, with replacement, from the filled slots.

    Returns the data pytree with leaves ``[batch_size, ...]`` in storage dtypes
    (see :func:`as_float32`).  The buffer must hold at least one transition
    (an empty buffer returns its zero-filled slot 0).
    """
    return sample_with_slots(buffer, key, batch_size)[0]


def sample_with_slots(buffer: ReplayBuffer, key, batch_size: int):
    """:func:`sample`, and the slots drawn (``[batch_size]`` int32).

    Where every add has the same size ``n`` (the learners' one row of
    ``num_envs``) and ``capacity`` is a multiple of ``n`` (:func:`round_capacity`),
    slot ``i`` holds a transition of env ``i % n``.
    """
    idx = jax.random.randint(key, (int(batch_size),), 0, jnp.maximum(buffer.size, 1), jnp.int32)
    return jax.tree.map(lambda d: d.at[idx].get(mode="promise_in_bounds"), buffer.data), idx


def as_float32(batch):
    """Upcasts the floating leaves of a sampled batch (float16 observations) to float32."""
    return jax.tree.map(lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                        batch)


# ----------------------------------------------------------------------------- n-step
class NStepWindow(NamedTuple):
    """The last ``n`` environment steps of ``B`` environments, a ring over the leading axis.

    Leaves are ``[n, B, ...]``; slot ``count % n`` is written next.
    """

    obs: jax.Array          # [n, B, *obs_shape] observation acted on (storage dtype)
    action: jax.Array       # [n, B, *action_shape]
    reward: jax.Array       # [n, B]
    next_obs: jax.Array     # [n, B, *obs_shape] the true next observation (final_obs)
    terminated: jax.Array   # [n, B] bool
    done: jax.Array         # [n, B] bool, terminated or truncated
    count: jax.Array        # int32 [], steps pushed so far


def nstep_init(example: Transition, n: int, num_envs: int) -> NStepWindow:
    """An empty window of ``n`` steps for ``num_envs`` environments (``example``: storage dtypes)."""
    n, b = int(n), int(num_envs)
    if n < 1:
        raise ValueError(f"n_step must be a positive integer, got {n}")
    ex = jax.tree.map(_leaf_struct, example)
    zeros = lambda s, dtype=None: jnp.zeros((n, b) + tuple(s.shape), dtype or s.dtype)
    obs = jax.tree.map(zeros, ex.obs)
    return NStepWindow(obs, zeros(ex.action), zeros(ex.reward, jnp.float32), obs,
                       zeros(ex.reward, jnp.bool_), zeros(ex.reward, jnp.bool_), jnp.zeros((), jnp.int32))


def nstep_push(window: NStepWindow, obs, action, reward, next_obs, terminated, done, gamma):
    """Adds one step of all envs; returns ``(window, transitions [B], valid)``.

    Args:
      window: the :class:`NStepWindow` (``n`` = its leading size).
      obs: [B, *obs_shape] the observations acted on; action: [B, ...];
      reward: [B]; next_obs: [B, *obs_shape] ``info["final_obs"]``;
      terminated, done: [B] bool (done = terminated or truncated).
      gamma: discount.
    Returns:
      The window with this step in it, the :class:`Transition` of every env
      that starts ``n - 1`` steps before this one (see the module docstring),
      and ``valid`` (a scalar bool: false for the first ``n - 1`` steps, when
      there is no such start yet).
    """
    n = window.reward.shape[0]
    terminated = terminated.astype(bool)
    if n == 1:
        discount = gamma * (1.0 - terminated.astype(jnp.float32))
        return window, Transition(obs, action, reward.astype(jnp.float32), next_obs, discount), \
            jnp.asarray(True)
    slot = window.count % n
    # Observations may be pytrees (e.g. an asymmetric critic's (observation, state) pair).
    put = lambda w, x: jax.tree.map(
        lambda wl, xl: jax.lax.dynamic_update_index_in_dim(wl, xl.astype(wl.dtype), slot, axis=0), w, x)
    count = window.count + 1
    window = NStepWindow(put(window.obs, obs), put(window.action, action), put(window.reward, reward),
                         put(window.next_obs, next_obs), put(window.terminated, terminated),
                         put(window.done, done), count)
    oldest = count % n                  # once full, the slot after the newest holds the oldest step
    at = lambda w, k: jax.tree.map(
        lambda wl: jax.lax.dynamic_index_in_dim(wl, (oldest + k) % n, axis=0, keepdims=False), w)
    ret = jnp.zeros_like(window.reward[0])
    alive = jnp.ones_like(window.done[0])        # still inside the oldest step's episode
    boot_obs = at(window.next_obs, n - 1)
    discount = jnp.zeros_like(ret)
    for k in range(n):                  # n is small and static
        r, d, t = at(window.reward, k), at(window.done, k), at(window.terminated, k)
        ret = ret + jnp.where(alive, gamma ** k * r, 0.0)
        ends = alive & (d | (k == n - 1))         # the n-step segment stops at this step
        pick = lambda new, old: jnp.where(ends.reshape(ends.shape + (1,) * (old.ndim - 1)), new, old)
        boot_obs = jax.tree.map(pick, at(window.next_obs, k), boot_obs)
        discount = jnp.where(ends, gamma ** (k + 1) * (1.0 - t.astype(jnp.float32)), discount)
        alive = alive & ~d
    out = Transition(at(window.obs, 0), at(window.action, 0), ret, boot_obs, discount)
    return window, out, count >= n


def nstep_boot(window: NStepWindow) -> jax.Array:
    """``[B]`` int32: for the transitions :func:`nstep_push` just returned, the steps from their
    observation to the one whose ``next_obs`` they bootstrap from (``m - 1``: the window's first
    episode end, else ``n - 1``)."""
    n = window.done.shape[0]
    boot = jnp.full(window.done.shape[1:], n - 1, jnp.int32)
    oldest = window.count % n
    for k in reversed(range(n - 1)):            # the earliest episode end wins
        done = jax.lax.dynamic_index_in_dim(window.done, (oldest + k) % n, axis=0, keepdims=False)
        boot = jnp.where(done, k, boot)
    return boot
