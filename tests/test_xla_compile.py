"""Compiler options by backend: level-1 LLVM on CPU, XLA's defaults elsewhere, the same numbers either way."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from training_fixtures import make_setup, micro_config

from xvla_jax import checkpoint, xla_compile
from xvla_jax.training import state


def test_cpu_gets_llvm_level_1_unless_xla_flags_set_it_and_accelerators_the_defaults(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
    assert xla_compile.options("cpu") == {"xla_backend_optimization_level": 1}
    assert xla_compile.options("gpu") is None and xla_compile.options("tpu") is None
    opts = xla_compile.options("cpu")
    opts["xla_backend_optimization_level"] = 3  # a copy: callers cannot change the module's options
    assert xla_compile.CPU_OPTIONS["xla_backend_optimization_level"] == 1
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=0")  # the user's (here: the tests') choice
    assert xla_compile.options("cpu") is None


def test_compiled_with_the_options_computes_what_the_default_level_computes(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "")  # the suite's level-0 flag would otherwise win over CPU_OPTIONS

    def f(w, x):  # a matmul, an elementwise fusion and a reduction, forward and backward
        return jnp.sum(jax.nn.gelu(x @ w) ** 2) + jnp.mean(jnp.tanh(x))

    rng = np.random.default_rng(0)
    w, x = (jnp.asarray(rng.normal(size=s), jnp.float32) for s in [(64, 32), (128, 64)])
    lowered = jax.jit(jax.value_and_grad(f, argnums=(0, 1))).lower(w, x)
    assert xla_compile.options() == xla_compile.CPU_OPTIONS
    ours = xla_compile.compile(lowered)(w, x)
    default = lowered.compile({"xla_backend_optimization_level": 2})(w, x)  # XLA's default level
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(default)):  # up to float32 summation order
        b = np.asarray(b)
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-5, atol=1e-5 * float(np.max(np.abs(b))))


def test_the_state_helpers_compile_with_the_options(monkeypatch):
    """The fresh-parameter initializer, the optimizer-state init and the checkpoint checksums get the options: an
    option XLA does not know fails their compile (that they compile without it, every training test shows)."""
    s = make_setup(micro_config())
    zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), s.model_param_shapes)
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setitem(xla_compile.CPU_OPTIONS, "xla_no_such_option_for_this_test", True)
    checksum_program = checkpoint._checksum_fn
    monkeypatch.setattr(checkpoint, "_checksum_fn", functools.cache(checksum_program.__wrapped__))  # built afresh
    calls = (
        lambda: state.init_model_params(s, 4),
        lambda: state.create(s, zeros, 0),
        lambda: checkpoint.checksums(zeros),
    )
    for call in calls:
        with pytest.raises(Exception, match="xla_no_such_option_for_this_test"):
            call()
