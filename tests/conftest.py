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
# At level 0 XLA:CPU's newer (MLIR) fusion emitters cost more than the LLVM optimizer they skip: the tiny train
# step compiles in 5.1 s with them, 2.0 s with the LLVM-IR emitters. The parity tests compile with the code users
# get (tests/test_parity_florence.py); XVLA_TEST_FULL_OPT=1 restores it everywhere.
if os.environ.get("XVLA_TEST_FULL_OPT") != "1" and "xla_cpu_use_fusion_emitters" not in _flags:
    _flags += " --xla_cpu_use_fusion_emitters=false"
os.environ["XLA_FLAGS"] = _flags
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
# 2 x 8 XLA:CPU threads, so collectives of the 8 fake devices cannot starve each other of threads on 2 cores (a
# deadlock otherwise: distributed.size_cpu_thread_pools); subprocesses inherit it.
from xvla_jax import distributed as _distributed  # imports jax only when it starts it

_distributed.size_cpu_thread_pools(os.environ)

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
