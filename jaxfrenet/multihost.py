"""Multi-host runs (``distributed=true``): starting ``jax.distributed``, host values of arrays that
span the processes, and decisions all processes take together.

An array sharded over devices of several processes is not fully addressable: ``np.asarray``
and ``jax.device_get`` fail on it, and every process must gather it together
(``multihost_utils.process_allgather``, a collective).  On one process, :func:`to_host` is
``jax.device_get``.
"""
from __future__ import annotations

import os

import jax
import numpy as np
from jax._src import xla_bridge
from jax.experimental import multihost_utils

from jaxfrenet import config as C

__all__ = ["start_distributed", "to_host", "any_process"]


def start_distributed():
    """``jax.distributed.initialize()``, once per process: one process per host, the same command everywhere.

    A cluster manager (SLURM, Open MPI, Kubernetes, Cloud TPU) is detected by jax; elsewhere
    ``JAX_COORDINATOR_ADDRESS`` (``host:port`` of process 0), ``JAX_NUM_PROCESSES`` and
    ``JAX_PROCESS_ID`` name the processes.
    """
    if jax.distributed.is_initialized():
        return
    if xla_bridge.backends_are_initialized():
        raise C.ConfigError("distributed=true: JAX is already in use in this process, and jax.distributed must "
                            "start first: call jax.distributed.initialize() before any JAX computation")
    numbers = {}
    for var, arg in (("JAX_NUM_PROCESSES", "num_processes"), ("JAX_PROCESS_ID", "process_id")):
        text = os.environ.get(var, "").strip()
        if text:
            if not text.isdigit():
                raise C.ConfigError(f"bad value {text!r} for the environment variable {var}: expected an integer >= 0")
            numbers[arg] = int(text)
    try:
        jax.distributed.initialize(**numbers)
    except ValueError as e:                        # jax names what it could not find (address, count, id)
        raise C.ConfigError(f"distributed=true: cannot start jax.distributed ({e}); without a cluster manager "
                            "set JAX_COORDINATOR_ADDRESS=<host:port of process 0>, JAX_NUM_PROCESSES and "
                            "JAX_PROCESS_ID on every process") from None


def any_process(*flags: bool) -> tuple[bool, ...]:
    """Each flag, true where it is true on any process (a collective: every process must call it)."""
    return tuple(bool(x) for x in multihost_utils.process_allgather(np.array(flags)).any(axis=0))


def to_host(tree):
    """``tree`` with every array as a NumPy array on this host: the whole global array on every process.

    Every process of a multi-host run must call it with the same tree, in the same order.
    """
    if all(getattr(x, "is_fully_addressable", True) for x in jax.tree.leaves(tree)):
        return jax.device_get(tree)
    return jax.tree.map(lambda x: multihost_utils.process_allgather(x, tiled=True)
                        if getattr(x, "is_fully_addressable", True) is False else jax.device_get(x), tree)
