"""``supervise=true``: the training runs in a child process, and a hang restarts it from its last checkpoint.

The hang watchdog (:class:`~jaxfrenet.training.safety.Watchdog`) ends a run
whose chunk sits idle, as in the XLA-CPU deadlock, with status
:data:`~jaxfrenet.training.safety.HANG_STATUS`.  A process parked inside XLA
cannot recover itself, so the supervisor is the parent: it starts
``python -m jaxfrenet.train`` with the same arguments (and the run directory
made explicit), waits, and on a hang starts ``resume=<run_dir>``, at most
:data:`MAX_RESTARTS` times.  A resumed run replays the same chunks, so a
supervised run that hung ends as the uninterrupted one would.  Any other
status (success, bad input, divergence, a signal) is the supervisor's own.
SIGINT and SIGTERM sent to the supervisor reach the child, which writes its
checkpoint and exits as an unsupervised run does.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from jaxfrenet import runs as R
from jaxfrenet.training.safety import HANG_STATUS

__all__ = ["MAX_RESTARTS", "CHILD_ENV", "is_child", "supervise"]

MAX_RESTARTS = 3
CHILD_ENV = "JAXFRENET_SUPERVISED"          # set in the child: it trains instead of supervising


def is_child() -> bool:
    return os.environ.get(CHILD_ENV) == "1"


def supervise(args: list[str], run_dir: str, resuming: bool, resumable: tuple[str, ...], err=sys.stderr) -> int:
    """Runs the training command ``args`` in child processes; returns the exit status.

    Args:
      args: the command's ``key=value`` arguments.
      run_dir: the resolved run directory (passed to a new run's child, so that a restart finds it).
      resuming: ``args`` resume ``run_dir``.
      resumable: the keys a resume accepts; those of ``args`` carry over to a restart.
    """
    first = list(args) if resuming else [a for a in args if not a.startswith("run_dir=")] + [f"run_dir={run_dir}"]
    carried = [a for a in args if a.split("=", 1)[0] in resumable and not a.startswith("resume=")]
    env = {**os.environ, CHILD_ENV: "1"}
    cmd = first
    for attempt in range(MAX_RESTARTS + 1):
        status = _run_child([sys.executable, "-m", "jaxfrenet.train", *cmd], env)
        if status != HANG_STATUS:
            return status
        if attempt == MAX_RESTARTS:
            print(f"supervise: the run hung {MAX_RESTARTS + 1} times; giving up (resume it with "
                  f"python -m jaxfrenet.train resume={run_dir})", file=err, flush=True)
            return status
        last = R.latest_checkpoint(Path(run_dir))
        cmd = [f"resume={run_dir}", *carried] if last is not None else first
        print(f"supervise: restart {attempt + 1} of {MAX_RESTARTS} from "
              f"{last.name if last is not None else 'the start (no checkpoint yet)'}", file=err, flush=True)
    return HANG_STATUS


def _run_child(cmd: list[str], env: dict) -> int:
    """The child's exit status (as a shell reports it: 128 + the signal that ended it)."""
    # Its own process group: a terminal's Ctrl-C reaches the supervisor alone, which passes it on once
    # (a second SIGINT would abort the child without its checkpoint).
    child = subprocess.Popen(cmd, env=env, process_group=0)
    forward = lambda signum, frame: child.send_signal(signum)
    previous = {sig: signal.signal(sig, forward) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        status = child.wait()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 128 - status if status < 0 else status
