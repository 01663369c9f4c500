"""Host values of arrays that may span the processes of a multi-host run (``distributed=true``).

An array sharded over devices of several processes is not fully addressable: ``np.asarray``
and ``jax.device_get`` fail on it, and every process must gather it together
(``multihost_utils.process_allgather``, a collective).  On one process, :func:`to_host` is
``jax.device_get``.
"""
from __future__ import annotations

import jax
from jax.experimental import multihost_utils

__all__ = ["to_host"]


def to_host(tree):
    """``tree`` with every array as a NumPy array on this host: the whole global array on every process.

    Every process of a multi-host run must call it with the same tree, in the same order.
    """
    if all(getattr(x, "is_fully_addressable", True) for x in jax.tree.leaves(tree)):
        return jax.device_get(tree)
    return jax.tree.map(lambda x: multihost_utils.process_allgather(x, tiled=True)
                        if getattr(x, "is_fully_addressable", True) is False else jax.device_get(x), tree)
