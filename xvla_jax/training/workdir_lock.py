"""One training run per workdir: an exclusive lock file `<workdir>/train.lock` held for the whole run.

Two trainings on one workdir both resume from the same step, interleave `metrics.jsonl` and then break each
other's checkpoint saves. The lock is an `flock` on the file (the kernel drops it when the holder dies, however
it dies) and the file names its holder: host, pid, start time, command line. A second run refuses at once with
`WorkdirLockedError` naming the holder. A lock file left by a dead process is taken over with a message.

Where `flock` is not supported (some network filesystems), the holder's liveness is checked by pid on the same
host; a lock written by another host is then trusted until the user deletes the file.

Multi-host: only process 0 takes the lock (`acquire_for_run` broadcasts the outcome so every process stops
together). Eval and serving only read a workdir and take no lock.
"""

from __future__ import annotations

import datetime
import errno
import fcntl
import json
import os
import socket
import sys
from collections.abc import Callable
from typing import Self

LOCK_NAME = "train.lock"


class WorkdirLockedError(RuntimeError):
    """Another live process trains in this workdir."""


def _holder_info() -> dict:
    return {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv)[:500],
    }


def _describe(info: dict) -> str:
    return (
        f"pid {info.get('pid', '?')} on host {info.get('host', '?')}, started {info.get('started', '?')} "
        f"({info.get('command') or 'unknown command'})"
    )


def _read(path: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class WorkdirLock:
    """`with WorkdirLock(workdir): ...` or `acquire()` / `release()`; see the module docstring."""

    def __init__(self, workdir: str, *, say: Callable[[str], None] = print):
        self.path = os.path.join(os.path.abspath(workdir), LOCK_NAME)
        self._say = say
        self._fd: int | None = None

    def acquire(self) -> Self:
        os.makedirs(os.path.dirname(self.path), exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise WorkdirLockedError(self._busy_message(_read(self.path))) from None
        except OSError as e:
            if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                os.close(fd)
                raise
            self._check_without_flock(_read(self.path))  # no flock on this filesystem: pid liveness instead
        old = _read(self.path)
        if old and old.get("pid") is not None:  # we hold the flock, so its writer is gone (or the file is stale)
            self._say(
                f"workdir lock {self.path}: taking over a stale lock from {_describe(old)}, which is no longer running"
            )
        me = json.dumps(_holder_info()).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, me, 0)
        os.fsync(fd)
        self._fd = fd
        return self

    def _busy_message(self, info: dict) -> str:
        return (
            f"workdir {os.path.dirname(self.path)} is in use by another training run: {_describe(info)}. "
            f"Two runs on one workdir corrupt each other's checkpoints; use another --workdir, or stop that "
            f"run first (lock file {self.path})"
        )

    def _check_without_flock(self, info: dict) -> None:
        pid, host = info.get("pid"), info.get("host")
        if pid is None or pid == os.getpid():
            return
        if host != socket.gethostname() or _pid_alive(int(pid)):
            raise WorkdirLockedError(self._busy_message(info) + "; if that process is gone, delete the lock file")

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)  # an empty file: the next run starts without a "stale lock" message
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> Self:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def acquire_for_run(workdir: str, *, say: Callable[[str], None] = print) -> WorkdirLock | None:
    """Process 0 takes the lock; every process raises `WorkdirLockedError` if it could not (a collective)."""
    import jax

    lock, error = None, ""
    if jax.process_index() == 0:
        try:
            lock = WorkdirLock(workdir, say=say).acquire()
        except WorkdirLockedError as e:
            error = str(e)
    if jax.process_count() > 1:
        import numpy as np
        from jax.experimental import multihost_utils

        failed = bool(multihost_utils.broadcast_one_to_all(np.asarray(bool(error))))
        if failed and not error:
            error = f"workdir {workdir} is in use by another training run (see process 0's message)"
    if error:
        raise WorkdirLockedError(error)
    return lock
