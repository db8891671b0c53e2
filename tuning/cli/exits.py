"""Exit codes of the commands, and the two ways out that print: bad input and Ctrl-C.

    0    finished, verified (cfc-sensitivity: finished)
    3    finished, not verified (cfc-tune, cfc-verify)
    2    bad input: one line `error: ...` on stderr, before any long work
    130  interrupted (Ctrl-C)
    1    under torchrun: a rank failed (tuning.distributed.EXIT_RANK_FAILURE)
"""

from __future__ import annotations

import sys

from ..run import EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_NOT_VERIFIED, EXIT_VERIFIED

__all__ = ["EXIT_BAD_INPUT", "EXIT_INTERRUPTED", "EXIT_NOT_VERIFIED", "EXIT_VERIFIED", "fail", "interrupted"]


def fail(msg: str) -> int:
    """Print `error: msg` on stderr; EXIT_BAD_INPUT."""
    print(f"error: {msg}", file=sys.stderr)
    return EXIT_BAD_INPUT


def interrupted() -> int:
    """EXIT_INTERRUPTED, after making sure CPython exits with it rather than dying of SIGINT.

    A Ctrl-C that lands inside an `exec` of a string (dataclasses and namedtuples build their
    methods that way, e.g. during a lazy import of torch._dynamo) sets CPython's "unhandled
    KeyboardInterrupt" flag even when the exception is caught further up, and `python -m
    tuning.cli` then ends killed by SIGINT (returncode -2) instead of exiting with 130; caught
    here in 2 of 20 interrupted runs under load. Every `exec` of a string resets that flag on
    entry, so a trivial one after the interrupt was handled restores the exit code. (The
    installed `cfc-tune`/`cfc-verify` scripts run as files, where the flag is not consulted;
    there this is a no-op.)
    """
    exec("pass")  # noqa: S102 - clears the flag, see above
    return EXIT_INTERRUPTED
