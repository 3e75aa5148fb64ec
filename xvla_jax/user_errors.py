"""User errors (bad config, dataset, checkpoint, a busy workdir) reach the user as one line and exit code 2.

    python -m xvla_jax.train ... --debug      # or XVLA_DEBUG=1: the full traceback instead

The entry points (`train`, `eval`, `serve`) run their main under `run`. What counts as a user error is the set
of exception types our start-up checks raise with a message that names the file/key/step and the fix
(`USER_ERRORS`); anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any

from xvla_jax import checkpoint as _checkpoint
from xvla_jax.data import rlds as _rlds
from xvla_jax.training import metrics as _metrics
from xvla_jax.training import workdir_lock as _workdir_lock

EXIT_USER_ERROR = 2
DEBUG_ENV = "XVLA_DEBUG"


def user_error_types() -> tuple[type[BaseException], ...]:
    """Exception types reported as user errors."""
    return (
        ValueError,
        KeyError,
        FileNotFoundError,
        NotADirectoryError,
        IsADirectoryError,
        PermissionError,
        _rlds.DataReadError,
        _checkpoint.CheckpointDamagedError,
        _workdir_lock.WorkdirLockedError,
        _metrics.NonFiniteError,
    )


def debug_enabled(flag: bool = False) -> bool:
    return bool(flag) or os.environ.get(DEBUG_ENV, "").strip() not in ("", "0", "false", "False")


def message(e: BaseException) -> str:
    """The error's own message (KeyError's str() is a repr); PEP 678 notes (Grain's) are left out."""
    if isinstance(e, KeyError) and len(e.args) == 1 and isinstance(e.args[0], str):
        text = e.args[0]
    else:
        text = str(e) or type(e).__name__
    return text.strip()


def report(e: BaseException, prog: str) -> str:
    """`<prog>: error: <message>`: the message comes last, so it is the last line a user (or a log tail) sees."""
    return f"{prog}: error (--debug or {DEBUG_ENV}=1 for the traceback): {message(e)}"


def run(fn: Callable[[], Any], *, prog: str, debug: bool = False) -> Any:
    """`fn()`; a user error prints one line to stderr and exits with code 2 (re-raised under --debug)."""
    if debug_enabled(debug):
        return fn()
    try:
        return fn()
    except user_error_types() as e:
        print(report(e, prog), file=sys.stderr, flush=True)
        sys.exit(EXIT_USER_ERROR)
