"""Helpers shared by the training tests: a very small model, meshes, setups and configs.

Also a config file: `python -m xvla_jax.train --config tests/training_fixtures.py:steps=N,every=K` trains the
micro model on fake data (the CLI runs of `test_reliability_slow.py`).
"""

from __future__ import annotations

import contextlib

import jax

from xvla_jax import config_defaults, sharding
from xvla_jax.models import config as _config
from xvla_jax.training import optimizer, state


def micro_config(**kw) -> _config.XVLAConfig:
    """Smaller than "tiny" (1 view, 16 px, 8 tokens, depth 1) to keep compiles short on 2 cores."""
    tf = dict(depth=1, max_len_seq=64, dropout=0.0, num_domains=4, len_soft_prompts=4)
    tf.update(kw.pop("transformer", {}))
    kw = dict(dict(num_views=1, image_size=16, text_len=8), **kw)
    return _config.variant("tiny", transformer=tf, **kw)


def mesh(shape: tuple[int, int, int]):
    n = shape[0] * shape[1] * shape[2]
    return sharding.make_mesh(list(zip(sharding.MESH_AXES, shape)), devices=jax.devices()[:n])


def make_setup(cfg, shape=(1, 1, 1), *, min_bytes: int = 0, split=None, **opt):
    o = dict(lr=1e-3, total_steps=100)
    o.update(opt)
    return state.setup(
        cfg, optimizer.from_dict(o), mesh(shape), sharding.DEFAULT_RULES, min_bytes=min_bytes, split=split
    )


def train_config(workdir_unused=None, **over):
    """A locked demo-style ConfigDict on the micro model with fake data (no dataset), tiny intervals."""
    c = config_defaults.base_config()
    c.model = micro_config().to_dict()
    c.fake_data = True
    c.mesh_devices = 1  # 1-device compiles are the cheapest on 2 cores
    c.batch_size = 8
    c.num_steps = 4
    c.log_every = 1
    c.progress_bar = False
    c.tensorboard = False
    c.checkpoint.every = 2
    c.checkpoint.async_save = True
    c.eval.num_batches = 0
    c.optimizer.lr = 1e-3
    c.optimizer.total_steps = 100
    for k, v in over.items():
        node = c
        parts = k.split(".")
        for p in parts[:-1]:
            node = node[p]
        node[parts[-1]] = v
    c.lock()
    return c


def get_config(arg: str | None = None):
    """The CLI config: `train_config` with `steps` training steps and a checkpoint every `every` (`:steps=8,every=2`)."""
    a = config_defaults.parse_arg(arg, steps=8, every=2)
    return train_config(num_steps=a.steps, **{"checkpoint.every": a.every})


@contextlib.contextmanager
def persistent_compile_cache(path):
    """A persistent compilation cache in `path` for the block (identical train steps compile once), then the old one."""
    old = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    try:
        yield
    finally:
        jax.config.update("jax_compilation_cache_dir", old[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", old[1])
