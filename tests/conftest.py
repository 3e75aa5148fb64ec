"""Test setup: 8 fake CPU devices, set before anything imports jax."""

import os

os.environ["JAX_PLATFORMS"] = "cpu"
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    _flags = (_flags + " --xla_force_host_platform_device_count=8").strip()
# Test programs are tiny: compiling them dominates the suite and LLVM's optimizer is half of each compile, while
# their run time is negligible. Same HLO, same numerics checks; XVLA_TEST_FULL_OPT=1 restores the default.
if os.environ.get("XVLA_TEST_FULL_OPT") != "1" and "xla_backend_optimization_level" not in _flags:
    _flags += " --xla_backend_optimization_level=0"
os.environ["XLA_FLAGS"] = _flags
# XLA:CPU runs a program's collectives on its intra-op thread pool, sized max(cores, devices), and a device holds
# its thread in an all-reduce until every device has arrived. With 8 fake devices on 2 cores, 7 devices waiting in
# an all-reduce can hold 7 of the 8 threads while the 8th device's work before it waits for a thread: a deadlock
# (two train-step variants hung so in full-suite runs; a small step-like program beside two busy loops hung in 5 of
# 7 runs, in none of 10 with twice the threads). Twice as many threads as devices leaves every device one to reach
# its collective. `PJRT_NPROC` sets the pools' size (XLA's `DefaultThreadPoolSize`); subprocesses inherit it.
_devices = int(_flags.split("xla_force_host_platform_device_count=")[1].split()[0])
os.environ.setdefault("PJRT_NPROC", str(2 * _devices))
# One fresh persistent compilation cache per test session (subprocesses inherit it): identical programs compiled
# by several tests (the tiny train step, samplers) are compiled once. Nothing is reused across sessions.
if "XVLA_CACHE_DIR" not in os.environ:
    import atexit
    import shutil
    import tempfile

    _cache = tempfile.mkdtemp(prefix="xvla_test_cache_")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["XVLA_CACHE_DIR"] = _cache
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.environ["XVLA_CACHE_DIR"], "jax_compilation"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
# The xdist workers and every process a test starts run on mimalloc, as the entry points do (xvla_jax/allocator.py);
# preloaded here, an entry point a test starts does not re-execute itself. The allocator tests clear it.
from xvla_jax import allocator as _allocator  # imports nothing of jax

os.environ.update(_allocator.child_env())

import pytest

# Session fixtures shared by many modules live in plugins registered once here (importing a fixture into a test
# module would make it a separate per-module definition); helper functions are imported from these modules as usual.
pytest_plugins = ["policy_fixtures"]


@pytest.fixture(scope="session", autouse=True)
def _absl_flags_parsed():
    # grain's mp_prefetch reads an absl flag; outside absl.app.run flags must be marked parsed.
    from absl import flags

    if not flags.FLAGS.is_parsed():
        flags.FLAGS.mark_as_parsed()
