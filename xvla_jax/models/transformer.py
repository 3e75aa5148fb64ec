"""SoftPromptedTransformer: the X-VLA action transformer (github.com/2toINF/X-VLA, `models/transformer.py`).

Token sequence: `[action (t) | VL tokens (main image + text) | aux image tokens] + pos_emb`, then the domain's
soft prompts appended without positional embedding; pre-LN blocks without any mask; final LayerNorm on the
action tokens only; per-domain output projection. Where the blocks run unrolled (≤ 4 of them, and always in the
sampler) the last one computes the action tokens' outputs only: the same numbers as the reference's full last
block, whose other outputs it discards.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from xvla_jax.models import config as _config
from xvla_jax.models import domain, layers


class SoftPromptedTransformer(nnx.Module):
    def __init__(self, cfg: _config.TransformerConfig, *, dtype=jnp.float32, rngs: nnx.Rngs):
        self.cfg = cfg
        d = cfg.hidden_size
        din = cfg.dim_action + cfg.dim_proprio + cfg.dim_time  # order: noisy action, proprio, time
        self.action_encoder = domain.DomainAwareLinear(
            din, d, cfg.num_domains, axes=(None, "embed"), dtype=dtype, rngs=rngs
        )
        self.action_decoder = domain.DomainAwareLinear(
            d, cfg.dim_action, cfg.num_domains, axes=("embed", None), dtype=dtype, rngs=rngs
        )
        self.vlm_proj = layers.Linear(cfg.vl_dim, d, axes=(None, "embed"), dtype=dtype, rngs=rngs)
        self.aux_visual_proj = layers.Linear(cfg.vl_dim, d, axes=(None, "embed"), dtype=dtype, rngs=rngs)
        self.pos_emb = layers.param(rngs, nnx.initializers.normal(0.02), (cfg.max_len_seq, d), (None, "embed"))
        self.soft_prompts = domain.SoftPrompts(cfg.num_domains, cfg.len_soft_prompts, d, rngs=rngs)
        self.blocks = layers.StackedBlocks(
            lambda r: layers.PreLNBlock(d, cfg.num_heads, cfg.mlp_dim, dropout_rate=cfg.dropout, dtype=dtype, rngs=r),
            cfg.depth,
            remat=cfg.remat,
            rngs=rngs,
        )
        self.norm = layers.LayerNorm(d, dtype=dtype, rngs=rngs)
        self.dtype = dtype

    def __call__(
        self, *, domain_id, vlm_features, aux_visual_inputs, noisy_action, proprio, t, train: bool = False, rng=None
    ) -> jax.Array:
        """Predict the clean action chunk `[b t a]` (x0-prediction, as the reference code).

        Args:
          noisy_action: `[b t a]` with gripper channels already zeroed (action-space preprocessing).
          proprio: `[b p]`; t: `[b]` flow time in [0, 1).
          vlm_features: `[b s_vl d_vl]`; aux_visual_inputs: `[b s_aux d_vl]` (may have s_aux = 0).
        """
        cfg = self.cfg
        b, t_len, _ = noisy_action.shape
        time_emb = layers.timestep_embedding(t, cfg.dim_time)
        tok = jnp.concatenate(
            [
                noisy_action.astype(jnp.float32),
                jnp.broadcast_to(proprio[:, None, :].astype(jnp.float32), (b, t_len, proprio.shape[-1])),
                jnp.broadcast_to(time_emb[:, None, :], (b, t_len, cfg.dim_time)),
            ],
            axis=-1,
        )
        act = ("batch", "seq", "embed")
        # Constrain each part before the concat: the projections would otherwise inherit their kernels' sharded
        # embed dim and force a full rematerialization of the concat in the backward pass.
        x = layers.constrain(self.action_encoder(tok, domain_id), act)
        parts = [x, layers.constrain(self.vlm_proj(vlm_features), act)]
        if aux_visual_inputs.shape[1]:
            parts.append(layers.constrain(self.aux_visual_proj(aux_visual_inputs), act))
        x = jnp.concatenate(parts, axis=1)
        seq = x.shape[1]
        if seq > cfg.max_len_seq:
            raise ValueError(
                f"sequence of {seq} action+VL+aux tokens exceeds transformer.max_len_seq="
                f"{cfg.max_len_seq} (positional table); raise max_len_seq or use fewer views/text"
            )
        x = layers.add_bias(x, self.pos_emb[:seq])
        x = jnp.concatenate([x, self.soft_prompts(domain_id).astype(self.dtype)], axis=1)
        x = layers.constrain(x, act)
        # Only the action tokens' outputs are used: the last block computes just those where it runs unrolled.
        x = self.blocks(x, train=train, rng=rng, constrain=lambda h: layers.constrain(h, act), out_tokens=t_len)
        return self.action_decoder(self.norm(x), domain_id).astype(jnp.float32)
