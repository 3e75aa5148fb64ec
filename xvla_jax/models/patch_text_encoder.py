"""A compact VL encoder for tests and demos: ViT patch embedding + token embedding + a small transformer.

It implements the same interface as the Florence-2 encoder (see models/encoders.py) and mirrors its token
layout: per image 1 mean-pooled token + one token per patch, projected and LayerNorm-ed; the main view's tokens
are prepended to the text embeddings and both run through a joint encoder (`text_tower`; like BART over
[img0 | text]).
It is not a pretrained model: use it where Florence-2 is too large (CPU tests, the demo).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from xvla_jax import config_keys
from xvla_jax.models import layers, text_tower


@dataclasses.dataclass(frozen=True)
class PatchTextConfig:
    width: int = 32  # vision tower width
    patch_size: int = 8
    vision_depth: int = 1
    vision_heads: int = 2
    output_dim: int = 32  # width of the emitted VL tokens (= text encoder width)
    text_depth: int = 1
    text_heads: int = 2
    vocab_size: int = 1024
    dropout: float = 0.0


SIZES = {
    "tiny": dict(width=32, patch_size=8, vision_depth=1, vision_heads=2, output_dim=32, text_depth=1, text_heads=2),
    "small": dict(
        width=128,
        patch_size=8,
        vision_depth=2,
        vision_heads=4,
        output_dim=256,
        text_depth=2,
        text_heads=4,
        vocab_size=51289,
    ),
    "base": dict(
        width=384,
        patch_size=32,
        vision_depth=4,
        vision_heads=6,
        output_dim=768,
        text_depth=4,
        text_heads=12,
        vocab_size=51289,
    ),
}


def config_from_dict(d: Mapping[str, Any]) -> PatchTextConfig:
    d = dict(d)
    size = d.pop("size", None)
    if size is not None and size not in SIZES:
        raise ValueError(f"model.encoder (patch_text): unknown size {size!r}; known: {list(SIZES)}")
    base = dict(SIZES[size]) if size is not None else {}
    config_keys.check_keys(PatchTextConfig, d, "model.encoder (patch_text)", extra=("size",))
    base.update(d)
    return PatchTextConfig(**base)


def tokens_per_image(cfg: PatchTextConfig, image_size: int) -> int:
    return 1 + (image_size // cfg.patch_size) ** 2


class Encoder(text_tower.JointTextEncoder):
    def __init__(self, cfg: PatchTextConfig, *, image_size: int, text_len: int, dtype=jnp.float32, rngs: nnx.Rngs):
        if image_size % cfg.patch_size:
            raise ValueError(f"image_size={image_size} is not divisible by patch_size={cfg.patch_size}")
        self.cfg = cfg
        self.output_dim = cfg.output_dim
        self.patch_size = cfg.patch_size
        num_patches = (image_size // cfg.patch_size) ** 2
        self.tokens_per_image = 1 + num_patches
        w, d = cfg.width, cfg.output_dim
        self.patch_embed = layers.Linear(cfg.patch_size**2 * 3, w, axes=(None, "embed"), dtype=dtype, rngs=rngs)
        normal = nnx.initializers.normal(0.02)
        self.patch_pos = layers.param(rngs, normal, (num_patches, w), (None, "embed"))
        self.vision = layers.StackedBlocks(
            lambda r: layers.PreLNBlock(w, cfg.vision_heads, 4 * w, dropout_rate=cfg.dropout, dtype=dtype, rngs=r),
            cfg.vision_depth,
            rngs=rngs,
        )
        self.vision_norm = layers.LayerNorm(w, dtype=dtype, rngs=rngs)
        self.image_proj = layers.Linear(w, d, axes=("embed", None), dtype=dtype, rngs=rngs)
        self.image_proj_norm = layers.LayerNorm(d, axis_name=None, dtype=dtype, rngs=rngs)
        tower = dict(heads=cfg.text_heads, depth=cfg.text_depth, vocab_size=cfg.vocab_size, dropout=cfg.dropout)
        self.init_text_tower(d, **tower, text_len=text_len, dtype=dtype, rngs=rngs)
        self.dtype = dtype

    def encode_images(self, images: jax.Array, mask: jax.Array, *, train: bool = False, rng=None) -> jax.Array:
        """`[b v h w 3]` → `[b v n d]`, zeros for views where mask is False."""
        b, v, h, w, c = images.shape
        p = self.patch_size
        x = images.reshape(b * v, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5)
        x = x.reshape(b * v, (h // p) * (w // p), p * p * c)
        x = layers.add_bias(self.patch_embed(x), self.patch_pos[...])
        x = self.vision_norm(self.vision(x, train=train, rng=rng))
        x = jnp.concatenate([x.mean(axis=1, keepdims=True), x], axis=1)
        x = self.image_proj_norm(self.image_proj(x))
        x = x.reshape(b, v, self.tokens_per_image, self.output_dim)
        return jnp.where(mask[:, :, None, None], x, 0.0).astype(self.dtype)

    def encode(self, main_image, text_ids, main_mask, *, train: bool = False, rng=None) -> jax.Array:
        r1, r2 = layers.split_rng(rng, 2)
        img = self.encode_images(main_image[:, None], main_mask[:, None], train=train, rng=r1)[:, 0]
        return self.encode_joint(img, text_ids, train=train, rng=r2)
