"""How the project compiles its programs: the same XLA, with compiler options chosen by backend.

On XLA:CPU the train step's time is spent in the matmul / convolution library kernels and in fusions that LLVM
vectorizes at its level 1 as well, while compiling at XLA's default level 2 costs 10-15 % more time (measured on
2 cores, separate processes, alternating: the 8.9M-parameter Florence-2 shape's train step compiled in 23.4 / 24.3 s
at level 2 against 20.2 / 22.1 s at level 1, the two-view `sim_fetch` step in 8.1 / 7.9 s against 7.1 / 6.5 s,
with the same step times; the fresh-parameter initializer, which had compiled at level 2: 19.0 → 9.1 s at that
shape, 16.5 → 8.4 s at 0.9B, the same run time). Accelerator backends keep their defaults, and so does any option
the user already set in `XLA_FLAGS` (the test suite compiles at level 0, for instance). Entries of the persistent
compilation cache are keyed by these options too, so changing them only misses the cache.
"""

from __future__ import annotations

import os
from typing import Any

import jax

CPU_OPTIONS: dict[str, Any] = {"xla_backend_optimization_level": 1}


def options(backend: str | None = None) -> dict[str, Any] | None:
    """Compiler options for `backend` (default: JAX's default backend); None = XLA's defaults (and XLA_FLAGS')."""
    backend = backend or jax.default_backend()
    if backend != "cpu":
        return None
    flags = os.environ.get("XLA_FLAGS", "")
    return {k: v for k, v in CPU_OPTIONS.items() if f"--{k}=" not in flags} or None


def compile(lowered: jax.stages.Lowered) -> jax.stages.Compiled:
    """`lowered.compile()` with `options()`: use it for every ahead-of-time compile of the project."""
    return lowered.compile(options())


def jit(fun, **jit_kwargs):
    """`jax.jit(fun, ...)` compiling with `options()` (resolved now: call it where the backend is set up, not at
    import), for programs the project calls directly instead of lowering ahead of time."""
    return jax.jit(fun, compiler_options=options(), **jit_kwargs)
