"""A PyTorch X-VLA for parity tests and side-by-side speed: `transformers` Florence-2 + a torch action transformer.

The policy follows the public X-VLA code (github.com/2toINF/X-VLA, LeRobot's `xvla` port): Florence-2's encoder
side for the main view + instruction, aux views through the vision tower only, a pre-LN soft-prompted transformer
with per-domain input/output projections, flow matching with x0-prediction and the fixed-noise sampler. Dropout
sits where the reference has it (attention probabilities, MLP hidden, MLP output), so train mode costs the same.

`build(cfg, seed)` makes the torch model with perturbed random weights and returns our params converted from its
state dict through the real converter (LeRobot layout), so both sides hold the same numbers. Needs the `parity`
extra (torch, transformers>=5.4); importing this module without it raises ImportError.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import transformers

from xvla_jax.models import action_space
from xvla_jax.models import config as _config
from xvla_jax.models import weights as _weights
from xvla_jax.models.florence import config as _fconfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def hf_florence_config(fields: dict[str, Any]) -> transformers.Florence2Config:
    """Our florence2 encoder fields → a native `transformers.Florence2Config` (the text decoder kept minimal)."""
    f = _fconfig.config_from_dict({k: v for k, v in fields.items() if k != "kind"})
    hf = _fconfig.to_hf_florence_config(f, "lerobot")  # LeRobot stores the native transformers format
    text = hf["text_config"]
    text.update(
        decoder_layers=1,
        decoder_attention_heads=f.encoder_attention_heads,
        decoder_ffn_dim=f.encoder_ffn_dim,
    )
    return transformers.Florence2Config(vision_config=hf["vision_config"], text_config=text)


class DomainLinear(torch.nn.Module):
    """Per-domain `[din, dout]` weight and bias rows, looked up by domain id (reference `DomainAwareLinear`)."""

    def __init__(self, din: int, dout: int, num_domains: int):
        super().__init__()
        self.din, self.dout = din, dout
        self.fc = torch.nn.Embedding(num_domains, din * dout)
        self.bias = torch.nn.Embedding(num_domains, dout)

    def forward(self, x, domain_id):
        return x @ self.fc(domain_id).view(-1, self.din, self.dout) + self.bias(domain_id)[:, None]


class Block(torch.nn.Module):
    """Pre-LN block: x + attn(LN x), x + mlp(LN x), tanh-GELU, dropout on probs / MLP hidden / MLP output."""

    def __init__(self, d: int, heads: int, mlp_dim: int, dropout: float):
        super().__init__()
        self.heads, self.p = heads, dropout
        self.norm1, self.norm2 = torch.nn.LayerNorm(d), torch.nn.LayerNorm(d)
        self.attn = torch.nn.Module()
        self.attn.qkv, self.attn.proj = torch.nn.Linear(d, 3 * d), torch.nn.Linear(d, d)
        self.mlp = torch.nn.Module()
        self.mlp.fc1, self.mlp.fc2 = torch.nn.Linear(d, mlp_dim), torch.nn.Linear(mlp_dim, d)

    def forward(self, x):
        b, s, d = x.shape
        p = self.p if self.training else 0.0
        q, k, v = self.attn.qkv(self.norm1(x)).reshape(b, s, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        a = torch.nn.functional.scaled_dot_product_attention(q, k, v, dropout_p=p).transpose(1, 2).reshape(b, s, d)
        x = x + self.attn.proj(a)
        h = torch.nn.functional.gelu(self.mlp.fc1(self.norm2(x)), approximate="tanh")
        h = torch.nn.functional.dropout(h, p, self.training)
        return x + torch.nn.functional.dropout(self.mlp.fc2(h), p, self.training)


class SoftPromptedTransformer(torch.nn.Module):
    """The X-VLA action transformer (reference `transformer.py`), parameter names as the released checkpoints."""

    def __init__(self, t: _config.TransformerConfig):
        super().__init__()
        d, k = t.hidden_size, t.num_domains
        self.t = t
        self.blocks = torch.nn.ModuleList(Block(d, t.num_heads, t.mlp_dim, t.dropout) for _ in range(t.depth))
        self.vlm_proj, self.aux_visual_proj = torch.nn.Linear(t.vl_dim, d), torch.nn.Linear(t.vl_dim, d)
        self.pos_emb = torch.nn.Parameter(0.02 * torch.randn(1, t.max_len_seq, d))
        self.norm = torch.nn.LayerNorm(d)
        self.action_encoder = DomainLinear(t.dim_action + t.dim_time + t.dim_proprio, d, k)
        self.action_decoder = DomainLinear(d, t.dim_action, k)
        self.soft_prompt_hub = torch.nn.Embedding(k, t.len_soft_prompts * d)

    def forward(self, domain_id, vlm_features, aux_visual_inputs, action_with_noise, proprio, t):
        b, n = action_with_noise.shape[:2]
        half = self.t.dim_time // 2
        freqs = torch.exp(-math.log(100.0) * torch.arange(half, dtype=torch.float32) / half)
        temb = torch.cat([torch.cos(t[:, None] * freqs), torch.sin(t[:, None] * freqs)], -1)
        tok = torch.cat([action_with_noise, proprio[:, None].expand(b, n, -1), temb[:, None].expand(b, n, -1)], -1)
        x = torch.cat(
            [self.action_encoder(tok, domain_id), self.vlm_proj(vlm_features), self.aux_visual_proj(aux_visual_inputs)],
            1,
        )
        x = x + self.pos_emb[:, : x.shape[1]]
        x = torch.cat([x, self.soft_prompt_hub(domain_id).view(b, self.t.len_soft_prompts, -1)], 1)
        for blk in self.blocks:
            x = blk(x)
        return self.action_decoder(self.norm(x[:, :n]), domain_id)


class XVLA(torch.nn.Module):
    """Florence-2 encoder side + the action transformer: `forward_vlm`, `compute_loss`, `sample_actions`."""

    def __init__(self, cfg: _config.XVLAConfig):
        super().__init__()
        if cfg.encoder.get("kind") != "florence2":
            raise ValueError(f"the torch reference needs a florence2 encoder, got kind={cfg.encoder.get('kind')!r}")
        self.cfg = cfg
        self.vlm = transformers.Florence2Model(hf_florence_config(dict(cfg.encoder)))
        self.vlm.language_model.decoder = None  # X-VLA keeps the encoder side only
        self.transformer = SoftPromptedTransformer(cfg.transformer)

    def forward_vlm(self, images, image_mask, text_ids):
        """uint8 `[b v h w 3]` images → (vl states `[b n+l d]`, aux tokens `[b (v-1)n d]`), as LeRobot's XVLA."""
        b, v = images.shape[:2]
        mean = torch.tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(1, 1, 3, 1, 1)
        pix = (images.permute(0, 1, 4, 2, 3).float() / 255.0 - mean) / std
        feats = self.vlm.get_image_features(pix.flatten(0, 1)).pooler_output
        feats = (feats * image_mask.reshape(-1, 1, 1).float()).view(b, v, *feats.shape[1:])
        merged = torch.cat([feats[:, 0], self.vlm.get_input_embeddings()(text_ids.long())], 1)
        vl = self.vlm.language_model.encoder(
            inputs_embeds=merged, attention_mask=torch.ones(merged.shape[:2], dtype=torch.long)
        )[0]
        return vl, feats[:, 1:].reshape(b, -1, feats.shape[-1])

    def _denoise(self, domain_id, vl, aux, x_t, proprio, t):
        if self.cfg.action_mode == "ee6d":
            x_t, proprio = x_t.clone(), proprio.clone()
            x_t[..., action_space.GRIPPER_IDX] = 0
            proprio[..., action_space.GRIPPER_IDX] = 0
        return self.transformer(domain_id.long(), vl, aux, x_t, proprio, t)

    def compute_loss(self, images, image_mask, text_ids, proprio, domain_id, actions, t, noise):
        """Batch-mean flow-matching loss for given flow times `[b]` and noise (ee6d weights of the reference)."""
        x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * actions
        vl, aux = self.forward_vlm(images, image_mask, text_ids)
        pred = self._denoise(domain_id, vl, aux, x_t, proprio, t)
        if self.cfg.action_mode != "ee6d":
            return action_space.AUTO_SCALE * torch.nn.functional.mse_loss(
                pred[..., : self.cfg.real_action_dim], actions[..., : self.cfg.real_action_dim]
            )
        pos, rot, grip = (
            torch.from_numpy(i) for i in (action_space.POS_IDX, action_space.ROT_IDX, action_space.GRIPPER_IDX)
        )
        mse = torch.nn.functional.mse_loss
        return (
            action_space.POS_WEIGHT * 2 * mse(pred[..., pos], actions[..., pos])
            + action_space.ROT_WEIGHT * 2 * mse(pred[..., rot], actions[..., rot])
            + torch.nn.functional.binary_cross_entropy_with_logits(pred[..., grip], actions[..., grip])
        )

    @torch.no_grad()
    def sample_actions(self, images, image_mask, text_ids, proprio, domain_id, noise, num_steps: int = 10):
        vl, aux = self.forward_vlm(images, image_mask, text_ids)
        a_hat = torch.zeros_like(noise)
        for i in range(num_steps, 0, -1):
            t = torch.full((noise.shape[0],), i / num_steps)
            a_hat = self._denoise(
                domain_id, vl, aux, t[:, None, None] * noise + (1 - t[:, None, None]) * a_hat, proprio, t
            )
        if self.cfg.action_mode == "ee6d":
            a_hat[..., action_space.GRIPPER_IDX] = torch.sigmoid(a_hat[..., action_space.GRIPPER_IDX])
        return a_hat


@torch.no_grad()
def perturb(module: torch.nn.Module, scale: float = 0.1) -> None:
    """Non-trivial norms and biases, so a swapped weight/bias or scale/shift cannot hide in a comparison."""
    for name, p in module.named_parameters():
        if "norm" in name and name.endswith("weight"):
            p.copy_(1 + scale * torch.randn_like(p))
        elif "norm" in name and name.endswith("bias"):
            p.copy_(scale * torch.randn_like(p))
        elif name.endswith("bias") or name.endswith("bias.weight"):
            p.copy_(0.5 * scale * torch.randn_like(p))


def state_dict_numpy(model: XVLA) -> dict[str, np.ndarray]:
    """The model's tensors in the LeRobot checkpoint layout (`model.vlm.*`, `model.transformer.*`)."""
    out = {
        f"model.vlm.{k}": v.detach().numpy()
        for k, v in model.vlm.state_dict().items()
        if not k.startswith("language_model.decoder.")
    }
    out.update({f"model.transformer.{k}": v.detach().numpy() for k, v in model.transformer.state_dict().items()})
    return out


def build(cfg: _config.XVLAConfig, seed: int = 0) -> tuple[XVLA, dict[str, Any]]:
    """(torch model with perturbed random weights, our params converted from its state dict)."""
    torch.manual_seed(seed)
    model = XVLA(cfg)
    perturb(model)
    params, how = _weights.convert_tensors(state_dict_numpy(model), cfg)
    if how["layout"] != "lerobot":
        raise AssertionError(f"converter detected layout {how}, expected lerobot")
    return model, params
