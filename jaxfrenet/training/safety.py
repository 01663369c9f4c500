"""What stops a training run cleanly: signals, hangs, divergence and a second writer.

* :class:`Interrupt` turns SIGINT / SIGTERM into a flag the loop checks between chunks;
* :class:`Watchdog` ends a run whose chunk stalls with the process idle (the XLA-CPU deadlock,
  ``docs/known-issues.md``) through :func:`end_hung_run`, with status :data:`HANG_STATUS`;
* :func:`finite_per_seed` finds non-finite parameters, and :func:`nonfinite_losses` non-finite
  losses once learning has started; either stops the run with :class:`Diverged`;
* :class:`RunDirLock` keeps a second run or resume out of a run directory in use.
"""
from __future__ import annotations

import fcntl
import os
import signal
import socket
import statistics
import sys
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxfrenet import config as C
from jaxfrenet import runs as R

__all__ = ["HANG_STATUS", "Interrupt", "Watchdog", "end_hung_run", "Diverged", "finite_per_seed", "nonfinite_losses",
           "RunDirLock"]

HANG_STATUS = 124              # the exit status of a run the watchdog ended


class Interrupt:
    """Turns SIGINT and SIGTERM (what a cluster scheduler sends) into a flag checked between chunks.

    A second signal aborts at once.  :attr:`signum` is the first signal received.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.requested = False
        self.signum: int | None = None
        self._previous: dict = {}

    def __enter__(self):
        for sig in self.SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, frame):
        if self.requested:
            self._restore()
            raise KeyboardInterrupt
        self.requested, self.signum = True, signum

    def _restore(self):
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)

    def __exit__(self, *exc):
        self._restore()
        return False


class Watchdog:
    """Calls ``on_hang(elapsed, median)`` when a chunk stalls, from a daemon thread.

    A chunk stalls when it has run longer than ``after_s`` and ``factor`` times the median
    of the finished chunks while the process has used less than ``idle_cpu`` of one core
    over the last ``poll_s``: what the XLA-CPU deadlock looks like (every thread parked).
    A slow but busy chunk is never called hung.  Before any chunk has finished there is no
    median: with ``watch_first`` (for CPU backends, where a running chunk keeps a core busy)
    such a chunk stalls when the process has stayed idle through ``after_s`` of it, and
    ``on_hang`` gets ``median=None``; without it nothing is watched then.
    """

    def __init__(self, on_hang, after_s: float, factor: float = 20.0, poll_s: float = 5.0,
                 idle_cpu: float = 0.02, watch_first: bool = False):
        self.on_hang, self.after_s, self.factor, self.poll_s, self.idle_cpu = on_hang, after_s, factor, poll_s, idle_cpu
        self.watch_first = watch_first
        self.durations: list[float] = []
        self._started: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True, name="jaxfrenet-watchdog")

    def __enter__(self):
        if self.after_s > 0:
            self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        return False

    def start_chunk(self):
        self._started = time.monotonic()

    def end_chunk(self):
        if self._started is not None:
            self.durations.append(time.monotonic() - self._started)
        self._started = None

    def _watch(self):
        cpu, wall = time.process_time(), time.monotonic()
        idle_since = None                      # the start of the polls, in a row, that found the process idle
        while not self._stop.wait(self.poll_s):
            cpu_now, wall_now = time.process_time(), time.monotonic()
            idle = (cpu_now - cpu) / max(wall_now - wall, 1e-9) < self.idle_cpu   # cores' worth since the last poll
            idle_since = (wall if idle_since is None else idle_since) if idle else None
            cpu, wall = cpu_now, wall_now
            started = self._started
            if started is None:
                continue
            elapsed = wall_now - started
            if self.durations:
                median = statistics.median(self.durations)
                if elapsed > max(self.after_s, self.factor * median) and idle:
                    self.on_hang(elapsed, median)
                    return
            elif self.watch_first and idle_since is not None and wall_now - max(idle_since, started) >= self.after_s:
                self.on_hang(elapsed, None)
                return


def end_hung_run(run_dir: Path, elapsed: float, median: float | None):
    """The watchdog's verdict: one line naming the hang and the resume command, then exit 124."""
    last = R.latest_checkpoint(run_dir)
    seen = "no chunk had finished" if median is None else f"median {median:.1f} s"
    print(f"error: hang: a chunk has run {elapsed:.0f} s ({seen}) with the process idle, "
          f"as in the XLA-CPU deadlock (docs/known-issues.md); the last checkpoint "
          f"{last.name if last else '(none)'} is intact: python -m jaxfrenet.train resume={run_dir}",
          file=sys.stderr, flush=True)
    os._exit(HANG_STATUS)                      # the main thread is parked inside XLA: end the process


class Diverged(RuntimeError):
    """Training produced non-finite parameters: the run stopped without saving that state."""


def finite_per_seed(state) -> jax.Array:
    """bool [num_seeds]: every floating-point leaf of each seed's policy state is finite."""
    ok = None
    for x in jax.tree.leaves(R.policy_state(state)):
        if jnp.issubdtype(x.dtype, jnp.floating):
            seed_ok = jnp.isfinite(x).reshape(x.shape[0], -1).all(axis=1)
            ok = seed_ok if ok is None else ok & seed_ok
    return ok


def nonfinite_losses(metrics: dict) -> list[str]:
    """The loss metrics (keys with ``loss`` in them) of a chunk that are non-finite where it learned.

    ``metrics``: the chunk's per-update values on the host (``[updates, seeds]``).  An
    off-policy learner reports NaN losses before ``learning_starts`` and counts its
    ``grad_steps``; an update with none is skipped.  Learners without ``grad_steps`` learn
    in every update.
    """
    learned = np.asarray(metrics["grad_steps"]) > 0 if "grad_steps" in metrics else True
    return [k for k, v in metrics.items()
            if "loss" in k and not np.isfinite(np.where(learned, np.asarray(v, np.float64), 0.0)).all()]


class RunDirLock:
    """An exclusive ``fcntl`` lock on ``run_dir/.lock`` for the run's life (process 0 of a multi-host run).

    A second run or resume into a locked run dir fails at once, naming the process that holds it.
    Once held, temporaries that a killed writer left behind are removed.
    """

    def __init__(self, run_dir: Path):
        self.run_dir, self._file = Path(run_dir), None

    def __enter__(self):
        if jax.process_index() != 0:
            return self
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            f = open(self.run_dir / ".lock", "a+")
        except OSError as e:
            raise C.ConfigError(f"cannot use run_dir {str(self.run_dir)!r}: {e.strerror or e}") from None
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            f.close()
            raise C.ConfigError(f"run_dir {str(self.run_dir)!r} is in use by a live run ({holder}); wait for it "
                                "to end, or choose another run_dir") from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        f.flush()
        self._file = f
        for stale in [*self.run_dir.glob("*.tmp"), *self.run_dir.glob("checkpoints/*.tmp")]:
            stale.unlink(missing_ok=True)
        return self

    def __exit__(self, *exc):
        if self._file is not None:
            self._file.close()                 # closing releases the lock
        return False
