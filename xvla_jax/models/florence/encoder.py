"""The Florence-2 VL encoder (registry kind "florence2"): DaViT + image projection + BART encoder.

Implements the interface of models/encoders.py, following X-VLA's `forward_vlm` (github.com/2toINF/X-VLA, `models/modeling_xvla.py`):
- every view: DaViT → `[b h' w' C]` + 2-D learned position (concat column_emb[w], row_emb[h]) + the temporal
  cosine embedding at T=1 (sin 0 / cos 0 interleaved: +1 on odd channels) → tokens `[mean-pooled | h'·w' cells]`
  → `x @ image_projection` → LayerNorm;
- views whose mask is False get all-zero tokens (computed, then replaced by zeros: the reference skips them and
  fills zeros; the result is the same);
- the main view's tokens are prepended to the (unscaled) token embeddings and run through the BART encoder;
  auxiliary views skip the text encoder.

Module API (shared with the other encoders): `config_from_dict`, `tokens_per_image`, `Encoder`.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from xvla_jax.models import layers
from xvla_jax.models.florence import bart, davit
from xvla_jax.models.florence import config as _config

FlorenceConfig = _config.FlorenceConfig
SIZES = _config.SIZES
config_from_dict = _config.config_from_dict
tokens_per_image = _config.tokens_per_image


def temporal_embedding(dim: int) -> jax.Array:
    """Row 0 of Florence-2's `[max_t, C]` cosine table: sin(0)=0 on even channels, cos(0)=1 on odd ones."""
    return (jnp.arange(dim) % 2).astype(jnp.float32)


class Encoder(nnx.Module):
    def __init__(
        self,
        cfg: FlorenceConfig,
        *,
        image_size: int | Sequence[int],
        text_len: int,
        dtype=jnp.float32,
        remat: bool = False,
        rngs: nnx.Rngs,
    ):
        gh, gw = _config.stage_grids(cfg, image_size)[-1]
        if max(gh, gw) > cfg.image_pos_max:
            raise ValueError(
                f"image_size={image_size} gives a {gh}x{gw} final grid, larger than the image position "
                f"table (image_pos_max={cfg.image_pos_max})"
            )
        self.cfg = cfg
        self.output_dim = cfg.output_dim
        self.tokens_per_image = 1 + gh * gw
        if self.tokens_per_image + text_len > cfg.max_position_embeddings:
            raise ValueError(
                f"{self.tokens_per_image} image + {text_len} text tokens exceed the BART position table "
                f"(max_position_embeddings={cfg.max_position_embeddings})"
            )
        c, p = cfg.vision_dim, cfg.projection_dim
        normal = nnx.initializers.normal(0.02)
        self.vision = davit.DaViT(cfg, dtype=dtype, remat=remat, rngs=rngs)
        # image_pos_embed: row_embeddings [max, C//2] (indexed by h), column_embeddings [max, C - C//2] (by w).
        self.image_pos_row = layers.param(rngs, normal, (cfg.image_pos_max, c // 2), (None, None))
        self.image_pos_col = layers.param(rngs, normal, (cfg.image_pos_max, c - c // 2), (None, None))
        self.image_projection = layers.param(rngs, normal, (c, p), ("embed", None))  # used as x @ P
        self.image_proj_norm = layers.LayerNorm(p, axis_name=None, dtype=dtype, rngs=rngs)
        self.text = bart.BartEncoder(cfg, dtype=dtype, remat=remat, rngs=rngs)
        self.dtype = dtype

    def project(self, feats: jax.Array) -> jax.Array:
        """Final DaViT map `[B h w C]` → image tokens `[B 1+h·w P]` (= transformers' `pooler_output`)."""
        b, h, w, c = feats.shape
        pos = jnp.concatenate(
            [
                jnp.broadcast_to(self.image_pos_col[:w][None, :, :], (h, w, c - c // 2)),
                jnp.broadcast_to(self.image_pos_row[:h][:, None, :], (h, w, c // 2)),
            ],
            axis=-1,
        )
        x = (feats + pos.astype(feats.dtype)).reshape(b, h * w, c) + temporal_embedding(c).astype(feats.dtype)
        x = jnp.concatenate([x.mean(axis=1, keepdims=True), x], axis=1)
        x = layers.dense(x, self.image_projection[...].astype(self.dtype))
        return self.image_proj_norm(x)

    def image_features(self, images: jax.Array, *, train: bool = False, rng=None) -> jax.Array:
        """ImageNet-normalized `[B h w 3]` → `[B n P]` (any size whose final grid fits the position table)."""
        return self.project(self.vision(images.astype(self.dtype), train=train, rng=rng))

    def encode_images(self, images: jax.Array, mask: jax.Array, *, train: bool = False, rng=None) -> jax.Array:
        """`[b v h w 3]` → `[b v n d]`, all-zero tokens for views where mask is False."""
        b, v = images.shape[:2]
        x = self.image_features(images.reshape(b * v, *images.shape[2:]), train=train, rng=rng)
        x = x.reshape(b, v, *x.shape[1:])
        return jnp.where(mask[:, :, None, None], x, 0.0).astype(self.dtype)

    def encode(self, main_image, text_ids, main_mask, *, train: bool = False, rng=None) -> jax.Array:
        """Main view `[b h w 3]` + text ids `[b l]` → BART encoder states `[b n+l d]`."""
        r1, r2 = layers.split_rng(rng, 2)
        img = self.encode_images(main_image[:, None], main_mask[:, None], train=train, rng=r1)[:, 0]
        x = jnp.concatenate([img, self.text.embed(text_ids)], axis=1)
        return self.text(x, train=train, rng=r2)

    def encode_aux(self, aux_images, aux_mask, *, train: bool = False, rng=None) -> jax.Array:
        """Auxiliary views `[b v h w 3]` → image tokens `[b v·n d]` (no text encoder)."""
        b, v = aux_images.shape[:2]
        x = self.encode_images(aux_images, aux_mask, train=train, rng=rng)
        return x.reshape(b, v * x.shape[2], self.output_dim)
