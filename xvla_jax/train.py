"""Training entry point.

    python -m xvla_jax.train --config configs/demo.py --workdir /tmp/demo
    python -m xvla_jax.train --config configs/finetune.py:init=/ckpt/pretrained --workdir /tmp/ft \\
        --config.batch_size=64 --config.optimizer.freeze_steps=1000

Re-running the same command with the same workdir resumes from the latest checkpoint (params, optimizer,
step, rng and each process's data iterator), so a resumed run reproduces the uninterrupted one exactly.
`main(config, workdir)` is importable (tests, notebooks). The config becomes one typed experiment at start-up
(`training/experiment.py`); the run itself is `training/loop.py`. Every key, with its default, is in
`xvla_jax/config_defaults.py`; `--print_config` prints a config's keys and values (overrides applied) and exits.
"""

from __future__ import annotations

import os
import sys
from typing import Any

import ml_collections
from absl import app, flags
from absl import logging as absl_logging
from ml_collections import config_flags

from xvla_jax import allocator, user_errors
from xvla_jax import checkpoint as _checkpoint
from xvla_jax import distributed as _distributed
from xvla_jax.training import experiment as _experiment
from xvla_jax.training import loop as _loop
from xvla_jax.training import startup_guard as _startup_guard
from xvla_jax.training import workdir_lock as _workdir_lock


def main(config: ml_collections.ConfigDict, workdir: str) -> dict[str, Any]:
    """Train (or resume) in `workdir`; returns {"step", "train": last logged metrics, "eval": last eval}.

    Holds the workdir lock (`training/workdir_lock.py`) for the whole run. SIGTERM before the loop starts
    returns at once with `"interrupted": True` (nothing trained, nothing lost); in the loop it saves and stops.
    """
    with _startup_guard.StartupGuard() as guard:  # first: SIGTERM during set-up, restore or compile exits cleanly
        try:
            exp = _experiment.from_config(config)
            info = _distributed.initialize()  # before any JAX computation; a no-op for one process
            workdir = os.path.abspath(workdir)
            os.makedirs(workdir, exist_ok=True)
            lock = _workdir_lock.acquire_for_run(workdir, say=_distributed.say)
            try:
                return _loop.run(exp, workdir, info, guard)
            finally:
                if lock is not None:
                    lock.release()
        except _startup_guard.StartupInterrupted:
            latest = _checkpoint.latest_step(workdir) if os.path.isdir(workdir) else None
            kept = f"the newest checkpoint is still step {latest}" if latest is not None else "no checkpoint yet"
            _distributed.say(f"SIGTERM during start-up, before training began: exiting; nothing was lost ({kept})")
            return {"step": latest or 0, "train": {}, "eval": {}, "interrupted": True}


def _cli(argv):
    del argv
    absl_logging.set_verbosity(absl_logging.WARNING)  # Orbax logs every save step at INFO
    cfg = flags.FLAGS.config
    if flags.FLAGS.print_config:
        print(cfg, flush=True)
        return
    workdir = flags.FLAGS.workdir
    if not workdir:
        print(user_errors.report(ValueError("--workdir is required"), "xvla_jax.train"), file=sys.stderr, flush=True)
        sys.exit(user_errors.EXIT_USER_ERROR)
    user_errors.run(lambda: main(cfg, workdir), prog="xvla_jax.train", debug=flags.FLAGS.debug)


def _parse_flags(argv):
    """absl flag parsing, with a bad flag or config file reported as one line and exit code 2."""
    try:
        return flags.FLAGS(argv)
    except (flags.Error, AttributeError, KeyError, TypeError, ValueError) as e:  # ml_collections: an unknown key
        if user_errors.debug_enabled("--debug" in argv):  # is an AttributeError, a bad value a TypeError
            raise
        what = (
            ""
            if isinstance(e, flags.Error)
            else (
                f"a --config.* override does not fit the config ({type(e).__name__}: {user_errors.message(e)}); every "
                f"key is listed in xvla_jax/config_defaults.py; "
            )
        )
        print(
            user_errors.report(ValueError(what or str(e)), "xvla_jax.train").rstrip("; "), file=sys.stderr, flush=True
        )
        sys.exit(user_errors.EXIT_USER_ERROR)


if __name__ == "__main__":
    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    # --help lists the configs of a source checkout (config files import only xvla_jax, so any path works).
    _configs = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
    _names = sorted(
        f for f in (os.listdir(_configs) if os.path.isdir(_configs) else ()) if f.endswith(".py") and f[0] != "_"
    )
    _known = f" (in {_configs}: {', '.join(_names)})" if _names else ""
    config_flags.DEFINE_config_file(
        "config",
        None,
        f"experiment config file, configs/<name>.py[:<arg>]{_known}; --config.a.b=value overrides a key "
        "(every key: xvla_jax/config_defaults.py, or --print_config)",
        lock_config=True,
    )
    flags.DEFINE_string("workdir", None, "run directory: checkpoints, TensorBoard, assets")
    flags.DEFINE_bool("print_config", False, "print the config's keys and values (overrides applied) and exit")
    flags.DEFINE_bool(
        "debug", False, "show the full traceback of configuration / data / checkpoint errors (also XVLA_DEBUG=1)"
    )
    flags.mark_flags_as_required(["config"])
    app.run(_cli, flags_parser=_parse_flags)
