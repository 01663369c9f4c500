"""What every ``python -m jaxfrenet.<command>`` shares: the XLA setting, help, and one error path.

A user's mistake (a bad key or value, a run directory or checkpoint that cannot
be used) is a :data:`USER_ERRORS` exception; the command prints it as one line,
``error: ...``, and exits 2.  Any other exception is a bug of ours and keeps
its traceback.
"""
from __future__ import annotations

import sys
from collections.abc import Callable

from jaxfrenet import config as C
from jaxfrenet import runs as R
from jaxfrenet import xla_flags

__all__ = ["USER_ERRORS", "HELP_WORDS", "run"]

USER_ERRORS = (C.ConfigError, R.CheckpointError)
HELP_WORDS = ("-h", "--help", "help")


def run(argv: list[str] | None, usage: str | Callable[[], str], body: Callable[[list[str]], int],
        *, needs_args: bool = True) -> int:
    """The exit status of ``body(args)`` for a command's ``main``.

    Sets the XLA-CPU scheduler flag before any JAX computation, prints
    ``usage`` for a help word (status 0) or for no arguments where the command
    ``needs_args`` (status 2), and turns a :data:`USER_ERRORS` exception into
    one line on stderr and status 2.
    """
    xla_flags.disable_concurrency_optimized_scheduler()
    args = sys.argv[1:] if argv is None else list(argv)
    if any(a in HELP_WORDS for a in args) or (needs_args and not args):
        print(usage() if callable(usage) else usage)
        return 0 if args else 2
    try:
        return body(args)
    except USER_ERRORS as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
