"""The entry points' allocator: re-execution onto mimalloc, its opt-outs, and the page faults it removes."""

import ast
import os
import pathlib
import subprocess
import sys

import pytest

from xvla_jax import allocator

REPO = pathlib.Path(__file__).resolve().parent.parent
needs_mimalloc = pytest.mark.skipif(
    not sys.platform.startswith("linux") or allocator.library_path() is None,
    reason="mimalloc is preloaded on Linux from the cmeel-mimalloc wheel",
)

# An entry point in miniature: re-execute onto mimalloc, then report what this process runs on.
_ENTRY = """
import os, sys
from xvla_jax import allocator
allocator.use_mimalloc()
assert "_XVLA_JAX_MALLOC_REEXECUTED" not in os.environ  # this process's children start afresh
print(os.getpid(), allocator.loaded(), os.environ.get("MIMALLOC_PURGE_DELAY"), sys.argv[1:])
"""

# A fresh 64 MB output per call of a jitted function, as XLA:CPU's temporaries are: minor page faults per call.
_FAULTS = """
import jax, jax.numpy as jnp
from xvla_jax import allocator
allocator.use_mimalloc()
def minflt():
    return int(open("/proc/self/stat").read().split(")")[1].split()[7])
x = jnp.ones((16 * 1024 * 1024,), jnp.float32)
f = jax.jit(lambda a: a * 2.0 + 1.0)
f(x).block_until_ready()
f0 = minflt()
for _ in range(5):
    f(x).block_until_ready()
print(allocator.loaded(), (minflt() - f0) / 5)
"""


def _clean_env(**env) -> dict[str, str]:
    """This environment without any allocator setting (the suite preloads mimalloc), plus `env`."""
    drop = ("LD_PRELOAD", allocator.ENV, "_XVLA_JAX_MALLOC_REEXECUTED", "MIMALLOC_PURGE_DELAY")
    return {**{k: v for k, v in os.environ.items() if k not in drop}, **env}


def _run(code: str, tmp_path, *args, ok: bool = True, **env) -> str:
    """`code` as a script in a clean allocator environment plus `env` → its stdout (its stderr when not `ok`)."""
    script = tmp_path / "entry.py"
    script.write_text(code)
    out = subprocess.run(
        [sys.executable, str(script), *args],
        env=_clean_env(**env),
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert (out.returncode == 0) == ok, out.stderr
    return out.stdout.strip() if ok else out.stderr


@needs_mimalloc
def test_an_entry_point_reexecutes_itself_once_onto_mimalloc_with_its_arguments(tmp_path):
    pid, now, purge, args = _run(_ENTRY, tmp_path, "--config", "x y").split(" ", 3)
    assert now == "mimalloc"
    assert args == "['--config', 'x y']"  # same argv (and, os.execv, the same pid as the parent started)
    assert purge == "-1"  # freed memory kept for reuse ...
    assert _run(_ENTRY, tmp_path, MIMALLOC_PURGE_DELAY="250").split()[2] == "250"  # ... unless the user says


@needs_mimalloc
def test_the_opt_outs_keep_the_system_allocator(tmp_path):
    assert _run(_ENTRY, tmp_path, **{allocator.ENV: "system"}).split()[1] == "system"
    # an allocator the user preloads is theirs to choose, even one that fails to load (ld.so says so, we go on)
    assert _run(_ENTRY, tmp_path, LD_PRELOAD="/nonexistent/libjemalloc.so.2").split()[1] == "system"


def test_a_bad_setting_is_named(tmp_path):
    err = _run(_ENTRY, tmp_path, ok=False, **{allocator.ENV: "tcmalloc"})
    assert "XVLA_JAX_MALLOC='tcmalloc': expected one of mimalloc, system" in err


@needs_mimalloc
def test_mimalloc_removes_the_page_faults_of_fresh_xla_temporaries(tmp_path):
    system, system_faults = _run(_FAULTS, tmp_path, **{allocator.ENV: "system"}).split()
    mim, mim_faults = _run(_FAULTS, tmp_path).split()
    assert (system, mim) == ("system", "mimalloc")
    # glibc maps each 64 MB output afresh: ~16K 4-KB pages per call; mimalloc reuses the freed block
    assert float(system_faults) > 8000, system_faults
    assert float(mim_faults) < 0.05 * float(system_faults), (mim_faults, system_faults)


def _entry_points():
    files = sorted((REPO / "xvla_jax").rglob("*.py")) + sorted((REPO / "benchmarks").glob("*.py"))
    for path in files:
        tree = ast.parse(path.read_text())
        for node in tree.body:
            if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test):
                yield path, node


def test_every_entry_point_starts_on_mimalloc():
    """Each `if __name__ == "__main__":` block calls `allocator.use_mimalloc()` before anything else runs."""
    found = list(_entry_points())
    assert len(found) >= 20
    for path, node in found:
        calls = [ast.unparse(s) for s in node.body if not isinstance(s, ast.ImportFrom | ast.Import)]
        assert calls and calls[0] == "allocator.use_mimalloc()", f"{path.relative_to(REPO)}: first call {calls[:1]}"


def test_the_command_module_is_read_from_the_python_command_line():
    m = allocator.command_module
    assert m(["python", "-m", "xvla_jax.train", "--config", "c.py"]) == "xvla_jax.train"
    assert m(["python", "-X", "importtime", "-u", "-mxvla_jax.serve"]) == "xvla_jax.serve"
    assert m(["python", "-W", "ignore", "-m", "pytest", "-m", "slow"]) == "pytest"
    assert m(["python", "script.py", "-m", "xvla_jax.train"]) is None
    assert m(["python", "-c", "import xvla_jax", "-m", "xvla_jax.train"]) is None
    assert m(["python"]) is None and m([]) is None


@needs_mimalloc
def test_a_command_switches_allocator_before_its_own_imports():
    """`python -m xvla_jax.<command>` re-executes from the package's `__init__`, so jax is imported once (by the
    process that runs the command), not also by the one that re-executes."""
    out = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "xvla_jax.train", "--config", "configs/demo.py", "--print_config"],
        cwd=REPO,
        env=_clean_env(),
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    imported = [line.rsplit("|", 1)[-1].strip() for line in out.stderr.splitlines() if line.startswith("import time:")]
    # the allocator module: imported by the process that re-executes (from the package's __init__, which never
    # finishes there) and again by the command's process; jax and flax only by the latter
    assert imported.count("xvla_jax.allocator") == 2, imported[:40]
    assert imported.count("jax") == 1 and imported.count("flax") == 1
