"""The persistent compilation cache: where `config.compile_cache` puts it, and that a second compile is a hit."""

import os

import jax
import jax.numpy as jnp
import pytest

from xvla_jax.training import compile_cache


def test_cache_dir_comes_from_the_env_xdg_the_workdir_off_or_a_path(tmp_path, monkeypatch):
    monkeypatch.setenv("XVLA_CACHE_DIR", str(tmp_path / "c"))
    assert compile_cache.resolve("auto", "/w") == str(tmp_path / "c" / "jax_compilation")
    monkeypatch.delenv("XVLA_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.resolve("auto", "/w") == str(tmp_path / "xdg" / "xvla_jax" / "jax_compilation")
    assert compile_cache.resolve("workdir", "/w") == "/w/jax_cache"
    assert compile_cache.resolve("off", "/w") is None
    assert compile_cache.resolve(str(tmp_path / "mine"), "/w") == str(tmp_path / "mine")


def test_enable_then_a_recompile_hits_the_cache(tmp_path):
    old = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    hits = []

    def listener(event, **kw):
        if event == "/jax/compilation_cache/cache_hits":
            hits.append(event)

    jax.monitoring.register_event_listener(listener)
    try:
        path = compile_cache.enable("workdir", str(tmp_path))
        assert path == str(tmp_path / "jax_cache") and jax.config.jax_compilation_cache_dir == path
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)

        def make():  # a new function object each time: no in-process cache can answer, only the persistent one
            def f(x):
                return jnp.tanh(x @ x.T).sum() * 3.0

            return f

        x = jnp.ones((7, 5))
        jax.jit(make()).lower(x).compile()
        assert os.listdir(path), "the first compile must write a cache entry"
        jax.jit(make()).lower(x).compile()
        assert hits, "the second compile of the same program must be a persistent-cache hit"
        assert compile_cache.enable("off", str(tmp_path)) is None and jax.config.jax_compilation_cache_dir is None
    finally:
        jax.monitoring.unregister_event_listener(listener)
        compile_cache.enable(old[0] or "off", str(tmp_path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", old[1])


def test_an_unusable_named_directory_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ValueError, match="compile_cache"):
        compile_cache.enable(str(blocker / "sub"), str(tmp_path))
