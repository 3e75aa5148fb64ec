"""Per-domain parameters: DomainAwareLinear tables and the soft-prompt hub.

Each sample picks its domain's row, so one batch can mix embodiments (X-VLA `models/transformer.py`:
`DomainAwareLinear`, `soft_prompt_hub`). The module paths below are the one list of per-domain parameters:
fine-tuning resizes and copies their rows, sharding replicates them, the optimizer gives the prompts and the
action heads their own LR groups, and LoRA trains them in full.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from xvla_jax.models import layers

# Parameter-path prefixes (`XVLA.transformer.<attribute>`) of the per-domain modules; every leaf under them has
# a leading "domain" axis of `num_domains` rows.
SOFT_PROMPTS = "transformer.soft_prompts"
ACTION_HEADS = ("transformer.action_encoder", "transformer.action_decoder")
DOMAIN_MODULES = (SOFT_PROMPTS, *ACTION_HEADS)


def domain_module(path: str) -> str | None:
    """The per-domain module a dotted parameter path lies in (after any prefix, e.g. "lora."), else None."""
    for m in DOMAIN_MODULES:
        if f".{m}." in f".{path}.":
            return m
    return None


class DomainAwareLinear(nnx.Module):
    """y = x @ W[domain] + b[domain], tables `[k, in, out]` and `[k, out]`.

    The reference stores `nn.Embedding(k, in*out)` viewed as `[in, out]` row-major (no transpose), initialized
    xavier-uniform on the 2-D `[k, in*out]` matrix: bound sqrt(6 / (k + in*out)); the bias table starts at zero.
    """

    def __init__(self, din: int, dout: int, num_domains: int, *, axes=(None, None), dtype=jnp.float32, rngs: nnx.Rngs):
        bound = math.sqrt(6.0 / (num_domains + din * dout))
        init = lambda key, shape, dt: jax.random.uniform(key, shape, dt, -bound, bound)
        self.kernel = layers.param(rngs, init, (num_domains, din, dout), ("domain", *axes))
        self.bias = layers.param(rngs, layers.zeros, (num_domains, dout), ("domain", axes[1]))
        self.dtype = dtype

    def __call__(self, x: jax.Array, domain_id: jax.Array) -> jax.Array:
        """x `[b t in]`, domain_id `[b]` → `[b t out]`."""
        w = jnp.take(self.kernel[...], domain_id, axis=0).astype(self.dtype)  # [b in out]
        b = jnp.take(self.bias[...], domain_id, axis=0)  # [b out]
        return layers.add_bias(jnp.einsum("bti,bio->bto", x.astype(self.dtype), w), b[:, None, :])


class SoftPrompts(nnx.Module):
    """Learned per-domain prompt tokens `[k, len, d]`, N(0, 0.02) (the reference's `soft_prompt_hub`)."""

    def __init__(self, num_domains: int, length: int, dim: int, *, rngs: nnx.Rngs):
        self.table = layers.param(
            rngs, nnx.initializers.normal(0.02), (num_domains, length, dim), ("domain", "prompt", "embed")
        )

    def __call__(self, domain_id: jax.Array) -> jax.Array:
        return jnp.take(self.table[...], domain_id, axis=0)
