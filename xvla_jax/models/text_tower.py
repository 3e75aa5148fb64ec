"""The joint text tower of the compact encoders (`patch_text`, `conv_text`): [main-view image tokens | text].

Both run the main view's image tokens followed by the instruction's token embeddings, plus learned positions,
through pre-LN blocks (the place of BART's encoder over [image | text] in Florence-2). A base class rather than a
submodule so the parameters sit where checkpoints and the converter expect them: `token_embed`, `text_pos`,
`text`, `text_norm` directly on the encoder.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from xvla_jax.models import layers


class JointTextEncoder(nnx.Module):
    """Base of an encoder with `encode_images`, `tokens_per_image`, `output_dim` and `dtype` (models/encoders.py)."""

    tokens_per_image: int
    output_dim: int

    def init_text_tower(
        self, d: int, *, heads: int, depth: int, vocab_size: int, text_len: int, dropout: float, dtype, rngs: nnx.Rngs
    ):
        """Creates the tower's parameters; call after `tokens_per_image` is set (it sizes the position table)."""
        normal = nnx.initializers.normal(0.02)
        self.token_embed = layers.param(rngs, normal, (vocab_size, d), ("vocab", "embed"))
        self.text_pos = layers.param(rngs, normal, (self.tokens_per_image + text_len, d), (None, "embed"))
        # depth 0: no blocks (the action transformer attends to the unmixed tokens); zero-size stacks cannot be saved
        self.text = (
            layers.StackedBlocks(
                lambda r: layers.PreLNBlock(d, heads, 4 * d, dropout_rate=dropout, dtype=dtype, rngs=r),
                depth,
                rngs=rngs,
            )
            if depth
            else None
        )
        self.text_norm = layers.LayerNorm(d, dtype=dtype, rngs=rngs)

    def encode_joint(self, image_tokens: jax.Array, text_ids: jax.Array, *, train: bool, rng) -> jax.Array:
        """Main-view tokens `[b n d]` + text ids `[b l]` → `[b n+l d]` VL tokens."""
        txt = jnp.take(self.token_embed[...], text_ids, axis=0).astype(self.dtype)
        x = layers.add_bias(jnp.concatenate([image_tokens, txt], axis=1), self.text_pos[...])
        return self.text_norm(x if self.text is None else self.text(x, train=train, rng=rng))

    def encode_aux(self, aux_images, aux_mask, *, train: bool = False, rng=None) -> jax.Array:
        """Aux views `[b v h w 3]` → their image tokens side by side `[b v*n d]` (no text)."""
        b, v = aux_images.shape[:2]
        x = self.encode_images(aux_images, aux_mask, train=train, rng=rng)
        return x.reshape(b, v * self.tokens_per_image, self.output_dim)
