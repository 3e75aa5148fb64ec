"""The persistent XLA compilation cache: a resumed or repeated run loads its compiled train step instead of compiling.

`config.compile_cache` says where it lives:
- "auto" (default): `$XVLA_CACHE_DIR`, else `$XDG_CACHE_HOME/xvla_jax/jax_compilation`, else
  `~/.cache/xvla_jax/jax_compilation` — shared by every run of this user, so a new workdir with the same model,
  mesh and batch also starts without compiling;
- "workdir": `<workdir>/jax_cache` (travels with the run, e.g. on a cluster's shared filesystem);
- "off": no persistent cache;
- any other string: that directory.

Entries are keyed by the program, the compile options, the devices and the jax/jaxlib versions, so a changed
config or an upgrade simply misses. Only compiles of at least `MIN_COMPILE_S` are stored. The cache runs code it
loads: point it only at directories you trust (JAX's own warning).
"""

from __future__ import annotations

import os

import jax
from jax.experimental.compilation_cache import compilation_cache as _jax_cache

MIN_COMPILE_S = 1.0
SETTINGS = ("auto", "workdir", "off")


def resolve(setting: str, workdir: str) -> str | None:
    """The cache directory for `setting` (see the module docstring), or None when off."""
    setting = (setting or "").strip()
    if setting in ("off", "none", "false", "0", ""):
        return None
    if setting == "auto":
        if os.environ.get("XVLA_CACHE_DIR"):
            return os.path.join(os.environ["XVLA_CACHE_DIR"], "jax_compilation")
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        return os.path.join(base, "xvla_jax", "jax_compilation")
    if setting == "workdir":
        return os.path.join(workdir, "jax_cache")
    return os.path.abspath(os.path.expanduser(setting))


def enable(setting: str, workdir: str, say=print) -> str | None:
    """Point JAX's persistent cache at `resolve(setting, workdir)` (or turn it off); returns the directory.

    An explicitly named directory that cannot be created is an error; with "auto" the run goes on without the
    cache and says so (it is only a speed-up).
    """
    path = resolve(setting, workdir)
    if path is not None:
        try:
            os.makedirs(path, exist_ok=True)
        except OSError as e:
            if setting != "auto":
                raise ValueError(
                    f"config.compile_cache={setting!r}: cannot create {path} ({e.strerror}); set "
                    "--config.compile_cache=off or another directory"
                ) from e
            say(f"compile cache: cannot create {path} ({e.strerror}); compiling without a persistent cache")
            path = None
    if path != jax.config.jax_compilation_cache_dir:
        _jax_cache.reset_cache()  # JAX opens its cache once per process; re-open it at the new place
        jax.config.update("jax_compilation_cache_dir", path)
    if path is not None:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return path
