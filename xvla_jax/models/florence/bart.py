"""The BART encoder of Florence-2 (X-VLA drops the decoder), as `transformers`' Florence-2 language encoder.

    x = inputs_embeds + embed_positions[2 : 2 + s]      # learned positions, BART's offset of 2
    x = dropout(layernorm_embedding(x))
    12 × post-LN layers: x = LN(x + drop(attn(x))); x = LN(x + drop(fc2(drop_act(gelu(fc1 x)))))
No final LayerNorm, no attention mask (X-VLA passes an all-ones mask; text padding is attended to).
Token embeddings are not scaled (scale_embedding=False). q/k/v are fused into one `[d, 3, n, h]` kernel.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from xvla_jax.models import layers
from xvla_jax.models.florence import config as _config

POSITION_OFFSET = 2
_normal = nnx.initializers.normal(0.02)


class EncoderLayer(nnx.Module):
    def __init__(self, cfg: _config.FlorenceConfig, *, dtype, rngs: nnx.Rngs):
        d = cfg.d_model
        self.self_attn = layers.Attention(
            d, cfg.encoder_attention_heads, attn_dropout=cfg.attention_dropout, dtype=dtype, rngs=rngs
        )
        self.self_attn_layer_norm = layers.LayerNorm(d, dtype=dtype, rngs=rngs)
        self.fc1 = layers.Linear(
            d, cfg.encoder_ffn_dim, axes=("embed", "mlp"), dtype=dtype, kernel_init=_normal, rngs=rngs
        )
        self.fc2 = layers.Linear(
            cfg.encoder_ffn_dim, d, axes=("mlp", "embed"), dtype=dtype, kernel_init=_normal, rngs=rngs
        )
        self.final_layer_norm = layers.LayerNorm(d, dtype=dtype, rngs=rngs)
        self.dropout = cfg.dropout
        self.activation_dropout = cfg.activation_dropout

    def __call__(self, x: jax.Array, *, train: bool = False, rng=None) -> jax.Array:
        r_attn, r1, r2, r3 = layers.split_rng(rng, 4)
        h = self.self_attn(x, train=train, rng=r_attn)
        x = self.self_attn_layer_norm(x + layers.dropout(h, self.dropout, train=train, rng=r1))
        h = layers.gelu_exact(self.fc1(x))
        h = self.fc2(layers.dropout(h, self.activation_dropout, train=train, rng=r2))
        return self.final_layer_norm(x + layers.dropout(h, self.dropout, train=train, rng=r3))


class BartEncoder(nnx.Module):
    def __init__(self, cfg: _config.FlorenceConfig, *, dtype=jnp.float32, remat: bool = False, rngs: nnx.Rngs):
        d = cfg.d_model
        # The shared token table (`shared` / `encoder.embed_tokens`, tied in the reference).
        self.embed_tokens = layers.param(rngs, _normal, (cfg.vocab_size, d), ("vocab", "embed"))
        self.embed_positions = layers.param(
            rngs, _normal, (cfg.max_position_embeddings + POSITION_OFFSET, d), (None, "embed")
        )
        self.layernorm_embedding = layers.LayerNorm(d, dtype=dtype, rngs=rngs)
        self.layers = layers.StackedBlocks(
            lambda r: EncoderLayer(cfg, dtype=dtype, rngs=r), cfg.encoder_layers, remat=remat, rngs=rngs
        )
        self.dropout = cfg.dropout
        self.max_positions = cfg.max_position_embeddings
        self.dtype = dtype

    def embed(self, ids: jax.Array) -> jax.Array:
        """Token ids `[b l]` → embeddings `[b l d]` (unscaled)."""
        return jnp.take(self.embed_tokens[...], ids, axis=0).astype(self.dtype)

    def __call__(self, inputs_embeds: jax.Array, *, train: bool = False, rng=None) -> jax.Array:
        """`[b s d]` embeddings (image tokens + text) → `[b s d]` encoder states."""
        s = inputs_embeds.shape[1]
        if s > self.max_positions:
            raise ValueError(f"BART encoder input of {s} tokens exceeds max_position_embeddings={self.max_positions}")
        r1, r2 = layers.split_rng(rng, 2)
        pos = self.embed_positions[POSITION_OFFSET : POSITION_OFFSET + s]
        x = self.layernorm_embedding(layers.add_bias(inputs_embeds.astype(self.dtype), pos))
        x = layers.dropout(x, self.dropout, train=train, rng=r1)
        return self.layers(x, train=train, rng=r2)
