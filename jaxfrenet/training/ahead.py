"""Work started ahead of its first use, in background threads: the run's programs compiled at once.

A run compiles several programs before it trains: ``init``, the chunk of
updates, the scenario sets' reset and the evaluator.  XLA compiles on one core
and without holding the GIL, so on a machine with more than one core they can
compile at the same time.  The programs are the same as compiled one after the
other (the same lowering), so the run's numbers are too.
"""
from __future__ import annotations

import threading
from collections.abc import Callable

__all__ = ["Ahead", "Job"]


class Job:
    """``fn()`` running in a daemon thread; :meth:`result` waits for it."""

    def __init__(self, fn: Callable, name: str):
        self._value, self._error = None, None
        self._thread = threading.Thread(target=self._run, args=(fn,), name=f"jaxfrenet-ahead-{name}", daemon=True)
        self._thread.start()

    def _run(self, fn):
        try:
            self._value = fn()
        except BaseException as e:         # re-raised in the thread that asks for the result
            self._error = e

    def result(self):
        """``fn()``'s value, or its exception raised here."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._value

    def wait(self) -> None:
        """Waits for ``fn`` to end, without its value or error."""
        self._thread.join()


class Ahead:
    """A context of background jobs: ``start(fn, name)`` runs ``fn`` in a thread of its own.

    Leaving the context waits for every job that is still running, so that no
    compilation is cut off at interpreter exit when the run ends early (an
    error, Ctrl-C); an error of a job nobody asked for the result of is dropped
    there, as its work was not needed.
    """

    def __init__(self):
        self._jobs: list[Job] = []

    def start(self, fn: Callable, name: str) -> Job:
        job = Job(fn, name)
        self._jobs.append(job)
        return job

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for job in self._jobs:
            job.wait()
        return False
