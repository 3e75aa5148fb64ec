"""The process's memory allocator: mimalloc in place of glibc's malloc for the command-line entry points.

    if __name__ == "__main__":
        allocator.use_mimalloc()   # re-executes this command once with mimalloc preloaded; returns if it cannot
        main()

Why: XLA:CPU allocates an executable's temporaries afresh on every call. glibc's malloc serves allocations above
its mmap threshold (at most 32 MB) with new anonymous pages and unmaps them again at free, so each train step
touches all of its temporary buffer as new pages: at benchmark shape a, ~120,000 page faults (~480 MB) per step, a
third of the step on a 2-core VM. mimalloc keeps freed memory for reuse: the same step faults once (the
measurements: docs/performance.md; benchmarks/peer_speed.py reports which allocator ran).

An allocator must be in the process before anything allocates, so this cannot switch in place: the entry point
executes itself again (`os.execve`: same pid, arguments and environment) with `LD_PRELOAD` naming the library of the
`cmeel-mimalloc` wheel, and mimalloc keeps freed memory for the process (`MIMALLOC_PURGE_DELAY=-1` unless set).
Children (data workers, simulator processes) inherit both. Nothing happens when
`XVLA_JAX_MALLOC=system`, when `LD_PRELOAD` already names an allocator of the user's choosing, off Linux, or when
the wheel is not installed (one log line says so). Library code never calls this; importing xvla_jax re-executes
only the process `python -m xvla_jax.<command>` itself, before the command's imports (`use_mimalloc_for_commands`).
"""

from __future__ import annotations

import importlib.metadata
import logging
import os
import sys

log = logging.getLogger(__name__)

ENV = "XVLA_JAX_MALLOC"  # "mimalloc" (the default) or "system"
_REEXECUTED = "_XVLA_JAX_MALLOC_REEXECUTED"  # set in the re-executed process: never exec twice
_CHOICES = ("mimalloc", "system")
_KNOWN = ("mimalloc", "jemalloc", "tcmalloc")  # the allocators `loaded()` names
# Freed memory stays with the process for reuse, never returned to the OS (its footprint is its peak, as with the
# caching allocators of GPU frameworks): with mimalloc's default (return after 10 ms idle) the train step faulted
# 2-3K pages again after any pause, e.g. an eval or, in benchmarks/peer_speed.py, PyTorch's turn. A user's own
# MIMALLOC_PURGE_DELAY (milliseconds) is kept.
_MIMALLOC_DEFAULTS = {"MIMALLOC_PURGE_DELAY": "-1"}


def library_path() -> str | None:
    """The shared library of the installed `cmeel-mimalloc` wheel, or None."""
    try:
        dist = importlib.metadata.distribution("cmeel-mimalloc")
    except importlib.metadata.PackageNotFoundError:
        return None
    libs = [str(f) for f in dist.files or () if os.path.basename(str(f)).startswith("libmimalloc.so")]
    for rel in sorted(libs, key=len):  # libmimalloc.so first; any version suffix works
        path = str(dist.locate_file(rel))
        if os.path.exists(path):
            return path
    return None


def loaded() -> str:
    """The allocator this process runs on: "mimalloc", another preloaded one by file name, or "system"."""
    try:
        with open("/proc/self/maps") as f:
            maps = f.read()
    except OSError:
        return "system"
    for name in _KNOWN:
        if f"lib{name}" in maps:
            return name
    return "system"


def describe() -> str:
    """A start-up line: which allocator runs and how to change it."""
    now = loaded()
    if now == "mimalloc":
        return f"memory allocator: mimalloc ({ENV}=system for the system malloc)"
    if now != "system":
        return f"memory allocator: {now} (preloaded by the user)"
    if not sys.platform.startswith("linux"):
        return "memory allocator: system malloc (mimalloc is preloaded on Linux only)"
    if _choice() == "system":
        return f"memory allocator: system malloc ({ENV}=system)"
    preload = os.environ.get("LD_PRELOAD", "")
    if _preloads_an_allocator(os.environ) and "libmimalloc" not in preload:
        return f"memory allocator: system malloc (LD_PRELOAD={preload} did not load)"
    if library_path() is None:
        return "memory allocator: system malloc (pip install cmeel-mimalloc for faster XLA:CPU steps)"
    return "memory allocator: system malloc (not started as a command; python -m xvla_jax.* runs on mimalloc)"


def _preloads_an_allocator(env) -> bool:
    """`LD_PRELOAD` names an allocator (mimalloc, jemalloc, tcmalloc, any *malloc library)."""
    return "malloc" in env.get("LD_PRELOAD", "")


def _with_mimalloc(env, lib: str) -> dict[str, str]:
    """`env` with `lib` first in `LD_PRELOAD` and mimalloc's settings (the user's own kept)."""
    preload = env.get("LD_PRELOAD")
    return {**_MIMALLOC_DEFAULTS, **env, "LD_PRELOAD": f"{lib}:{preload}" if preload else lib}


def _choice() -> str:
    choice = os.environ.get(ENV, "mimalloc").strip().lower() or "mimalloc"
    if choice not in _CHOICES:
        raise ValueError(f"{ENV}={os.environ[ENV]!r}: expected one of {', '.join(_CHOICES)}")
    return choice


def use_mimalloc() -> None:
    """Re-execute this command with mimalloc preloaded, unless it already runs on it or cannot (see module doc).

    Call it first in an entry point's `__main__` block; it returns only when nothing is re-executed.
    """
    reexecuted = os.environ.pop(_REEXECUTED, None) is not None  # the processes this one starts do not inherit it
    if _choice() == "system" or loaded() != "system" or not sys.platform.startswith("linux"):
        return
    if reexecuted:  # preloading failed (ld.so printed why): run on the system allocator
        log.warning("allocator: mimalloc was preloaded but is not loaded; running on the system malloc")
        return
    if _preloads_an_allocator(os.environ):
        return  # the user preloads an allocator of their own
    lib = library_path()
    if lib is None:
        log.info("allocator: cmeel-mimalloc is not installed; running on the system malloc")
        return
    env = {**_with_mimalloc(os.environ, lib), _REEXECUTED: "1"}
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, list(sys.orig_argv), env)


# Python options that take the next token as their argument (`python -X importtime -m xvla_jax.train`).
_OPTIONS_WITH_ARGUMENT = ("-X", "-W", "--check-hash-based-pycs")


def command_module(argv: list[str]) -> str | None:
    """The module of a `python [options] -m MODULE ...` command line (`sys.orig_argv`), else None."""
    i = 1
    while i < len(argv):
        a = argv[i]
        if a == "-m":
            return argv[i + 1] if i + 1 < len(argv) else None
        if a.startswith("-m"):
            return a[2:]
        if a in _OPTIONS_WITH_ARGUMENT:
            i += 2
            continue
        if a == "-c" or a == "-" or not a.startswith("-"):
            return None  # code, stdin or a script
        i += 1
    return None


def use_mimalloc_for_commands() -> None:
    """`use_mimalloc()` when this process is `python -m xvla_jax.<command>`; called by the package's `__init__`,
    so the command re-executes before its own imports (jax, flax, orbax: ~4 s of a CLI start on 2 cores, twice
    when the switch came from the command's `__main__` block after them). Any other process: nothing."""
    module = command_module(list(getattr(sys, "orig_argv", ())))
    if module is not None and module.startswith("xvla_jax."):
        use_mimalloc()


def child_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """`env` (default: this process's) with mimalloc preloaded, for starting Python subprocesses on it."""
    out = dict(os.environ if env is None else env)
    lib = library_path()
    if lib is None or _choice() == "system" or _preloads_an_allocator(out):
        return out
    return _with_mimalloc(out, lib)
