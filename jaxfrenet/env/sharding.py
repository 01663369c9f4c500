"""Data-parallel sharding of the environments over one axis of a device mesh.

``HighwayEnv(mesh=..., mesh_axis=...)`` applies these in its batched calls:
the state and the batch-first outputs are constrained to be split along the
environment axis, and XLA's SPMD partitioner splits whatever consumes them (a
learner's rollout, losses and gradients, with the gradient sums
all-reduced), while the program, its random numbers included, stays the one a
single device runs.  Every helper is the identity without a mesh.
"""
from __future__ import annotations

import jax
from jax.sharding import NamedSharding, PartitionSpec

from jaxfrenet.env.state import EnvState

__all__ = ["spec", "shard_state", "shard_batch_first"]


def spec(mesh: jax.sharding.Mesh, mesh_axis: str, ndim: int, axis: int) -> NamedSharding:
    """An ``ndim``-dimensional array's sharding split along ``axis`` over ``mesh[mesh_axis]``."""
    parts = [None] * ndim
    parts[axis] = mesh_axis
    return NamedSharding(mesh, PartitionSpec(*parts))


def shard_state(state: EnvState, mesh: jax.sharding.Mesh | None, mesh_axis: str) -> EnvState:
    """``state`` constrained to be split along the environment axis (last; the history's first)."""
    if mesh is None:
        return state
    last = lambda x: jax.lax.with_sharding_constraint(x, spec(mesh, mesh_axis, x.ndim, x.ndim - 1))
    return jax.tree.map(last, state).replace(
        history=jax.lax.with_sharding_constraint(state.history, spec(mesh, mesh_axis, state.history.ndim, 0)))


def shard_batch_first(tree, mesh: jax.sharding.Mesh | None, mesh_axis: str):
    """Batch-first arrays constrained to be split along their leading axis."""
    if mesh is None:
        return tree
    return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, spec(mesh, mesh_axis, x.ndim, 0)), tree)
