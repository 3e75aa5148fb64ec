"""The compiled sampler of a policy: `XVLA.sample_actions` over fixed params, AOT-compiled per (steps, batch size).

    sampler = Sampler(graphdef, params, cfg, mesh=None)
    actions = sampler.sample(obs, rng, num_steps=10)               # raw model outputs [b t dim], numpy
    actions = sampler.sample_keyed(obs, keys, num_steps=10)         # sample i's noise from keys[i] alone

The model is split once; one plain `jax.jit` of a pure function is lowered and compiled per (num_steps, batch
size[, keyed]) and kept in a small LRU cache (each entry holds an executable), so repeated calls never retrace.
Inputs are replicated over `mesh` (or put on the first device); params keep the layout they were restored with.
"""

from __future__ import annotations

import collections
import functools
import logging
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from xvla_jax import batch as _batch
from xvla_jax import sharding as _sharding
from xvla_jax import xla_compile
from xvla_jax.input_errors import PolicyInputError
from xvla_jax.models import config as _config

log = logging.getLogger(__name__)

MAX_COMPILED = 16  # cached (num_steps, batch_size) executables; older ones are dropped and recompiled on demand


def _sample(graphdef, params, rng, obs: _batch.Observation, *, num_steps: int, noise_scale: float) -> jax.Array:
    model = nnx.merge(graphdef, params)
    tc = model.cfg.transformer
    # the draw `sample_actions` makes itself from `rng`; scale 1 is the reference sampler bit for bit
    noise = noise_scale * jax.random.normal(rng, (obs.batch_size, tc.num_actions, tc.dim_action), jnp.float32)
    return model.sample_actions(rng, obs, num_steps=num_steps, noise=noise)


def _sample_keyed(graphdef, params, keys, obs: _batch.Observation, *, num_steps: int, noise_scale: float) -> jax.Array:
    """Per-sample noise: sample i draws exactly what a batch-1 `_sample` with rng `keys[i]` draws."""
    model = nnx.merge(graphdef, params)
    tc = model.cfg.transformer
    noise = jax.vmap(lambda k: jax.random.normal(k, (1, tc.num_actions, tc.dim_action), jnp.float32)[0])(keys)
    return model.sample_actions(keys[0], obs, num_steps=num_steps, noise=noise_scale * noise)


class Sampler:
    """Params + the cache of compiled sampling executables; see the module docstring. Not thread-safe."""

    def __init__(
        self,
        graphdef,
        params,
        cfg: _config.XVLAConfig,
        *,
        mesh: jax.sharding.Mesh | None = None,
        noise_scale: float = 1.0,
    ):
        """`noise_scale` multiplies the sampler's Gaussian noise: 1 = the reference; 0 = deterministic (the chunk
        the flow integrates to from the prior's mean), which can suit unimodal demonstrations."""
        if not (noise_scale >= 0.0 and np.isfinite(noise_scale)):
            raise ValueError(f"noise_scale={noise_scale!r}: expected a finite number >= 0 (1 = the reference)")
        self.cfg, self.params, self.noise_scale = cfg, params, float(noise_scale)
        # (num_steps, batch_size[, "keyed"]) → compiled sampler, least recently used first
        self._compiled: collections.OrderedDict[tuple, Any] = collections.OrderedDict()
        scaled = dict(noise_scale=self.noise_scale)
        self._jitted = jax.jit(functools.partial(_sample, graphdef, **scaled), static_argnames=("num_steps",))
        self._jitted_keyed = jax.jit(
            functools.partial(_sample_keyed, graphdef, **scaled), static_argnames=("num_steps",)
        )
        self.in_sharding = (
            _sharding.replicated(mesh) if mesh is not None else jax.sharding.SingleDeviceSharding(jax.devices()[0])
        )

    def compiled(self, num_steps: int, batch_size: int = 1, *, keyed: bool = False):
        """The executable for (num_steps, batch_size), compiled on first use; `keyed`: one PRNG key per sample."""
        key = (int(num_steps), int(batch_size)) + (("keyed",) if keyed else ())
        if key not in self._compiled:
            if num_steps < 1:
                raise PolicyInputError(f"num_steps must be >= 1, got {num_steps}")
            t = time.perf_counter()
            spec = self.cfg.inputs_spec(batch_size).observation
            obs = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=self.in_sharding), spec)
            one = jax.random.key(0)
            rng = jax.ShapeDtypeStruct((batch_size,) if keyed else one.shape, one.dtype, sharding=self.in_sharding)
            fn = self._jitted_keyed if keyed else self._jitted
            self._compiled[key] = xla_compile.compile(fn.lower(self.params, rng, obs, num_steps=key[0]))
            log.info(
                "policy: compiled sampler for steps=%d batch=%d%s in %.1fs",
                key[0],
                key[1],
                " (per-sample keys)" if keyed else "",
                time.perf_counter() - t,
            )
            while len(self._compiled) > MAX_COMPILED:
                self._compiled.popitem(last=False)
        self._compiled.move_to_end(key)
        return self._compiled[key]

    def sample(self, obs: _batch.Observation, rng: jax.Array, *, num_steps: int = 10) -> np.ndarray:
        """Raw model outputs `[b t dim]` for a preprocessed batch (what `XVLA.sample_actions` returns)."""
        fn = self.compiled(num_steps, obs.batch_size)
        obs = jax.device_put(obs, self.in_sharding)
        return np.asarray(fn(self.params, jax.device_put(rng, self.in_sharding), obs))

    def sample_keyed(self, obs: _batch.Observation, keys: jax.Array, *, num_steps: int = 10) -> np.ndarray:
        """Like `sample`, with sample i's noise drawn from `keys[i]` exactly as a batch-1 `sample(rng=keys[i])`."""
        if keys.shape != (obs.batch_size,) or not jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
            raise PolicyInputError(
                f"sample_keyed: expected {obs.batch_size} PRNG keys (jax.random.key), got "
                f"{keys.dtype} {list(keys.shape)}"
            )
        fn = self.compiled(num_steps, obs.batch_size, keyed=True)
        obs = jax.device_put(obs, self.in_sharding)
        return np.asarray(fn(self.params, jax.device_put(keys, self.in_sharding), obs))
