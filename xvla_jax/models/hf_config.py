"""Hugging Face X-VLA `config.json` ↔ XVLAConfig (official `model_type: xvla` and LeRobot `type: xvla` files).

The official format does not store image size, view count or text length (the processor fixes 224 px, 3 views,
50 tokens); LeRobot's stores views and text length. `config_from_hf` takes overrides for what the file lacks.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from xvla_jax.actions import modes as _modes
from xvla_jax.models import config as _config
from xvla_jax.models import weights
from xvla_jax.models.florence import config as _fconfig


def config_from_hf(hf: Mapping[str, Any], **overrides) -> _config.XVLAConfig:
    """XVLAConfig from a Hugging Face X-VLA `config.json` (official `model_type: xvla` or LeRobot `type: xvla`).

    `overrides` are XVLAConfig fields that the HF config does not carry (num_views, image_size, ...) or that this
    port names differently; they win over the file.
    """
    hf = dict(hf)
    lerobot = "chunk_size" in hf and "num_actions" not in hf
    if hf.get("use_hetero_proj", False):
        raise ValueError("config.json: use_hetero_proj=True (domain-specific VL projections) is not implemented")
    mode = str(overrides.pop("action_mode", hf.get("action_mode", "ee6d"))).lower()
    if mode == "ee6d":
        dim_action = 20
    elif mode == "auto":
        dim_action = int(hf.get("max_action_dim", 20))
    else:
        raise ValueError(
            f"config.json: action_mode={mode!r} is not implemented here (supported: "
            f"{list(_modes.ACTION_MODES)}); pass action_mode= to override if the dims agree"
        )
    if lerobot:
        dim_proprio = int(hf.get("max_state_dim", 32)) if hf.get("use_proprio", True) else 0
        num_actions = int(hf.get("chunk_size", 30))
    else:
        dim_proprio = dim_action
        num_actions = int(hf.get("num_actions", 30))
    enc = {"kind": "florence2", **_fconfig.from_hf_florence_config(hf.get("florence_config") or {})}
    fcfg = _fconfig.config_from_dict({k: v for k, v in enc.items() if k != "kind"})
    tf = dict(
        hidden_size=hf.get("hidden_size", 1024),
        depth=hf.get("depth", 24),
        num_heads=hf.get("num_heads", 16),
        mlp_ratio=float(hf.get("mlp_ratio", 4.0)),
        num_domains=hf.get("num_domains", 30),
        len_soft_prompts=hf.get("len_soft_prompts", 32),
        dim_time=hf.get("dim_time", 32),
        max_len_seq=hf.get("max_len_seq", 512),
        dim_action=dim_action,
        dim_proprio=dim_proprio,
        num_actions=num_actions,
        vl_dim=fcfg.projection_dim,
    )
    tf.update(overrides.pop("transformer", {}))
    kw: dict[str, Any] = dict(
        action_mode=mode,
        num_views=int(hf.get("num_image_views") or 3),
        image_size=224,
        text_len=int(hf.get("tokenizer_max_length", 50)) if lerobot else 50,
    )
    if mode == "auto":
        kw["real_action_dim"] = int(hf.get("real_action_dim", dim_action))
    kw.update(overrides)
    return _config.XVLAConfig.from_dict(dict(transformer=tf, encoder=enc, **kw))


def config_to_hf(cfg: _config.XVLAConfig, layout: str = "official") -> dict[str, Any]:
    """A Hugging Face `config.json` dict that `config_from_hf` maps back to `cfg` (tests, exports).

    image_size / num_views (official) / text_len (official) are not stored by the official format: pass them to
    `config_from_hf` as overrides.
    """
    f, t = weights.florence_config(cfg), cfg.transformer
    out: dict[str, Any] = dict(
        hidden_size=t.hidden_size,
        depth=t.depth,
        num_heads=t.num_heads,
        mlp_ratio=t.mlp_ratio,
        num_domains=t.num_domains,
        len_soft_prompts=t.len_soft_prompts,
        dim_time=t.dim_time,
        max_len_seq=t.max_len_seq,
        use_hetero_proj=False,
        action_mode=cfg.action_mode,
        max_action_dim=t.dim_action,
        florence_config=_fconfig.to_hf_florence_config(f, layout),
    )
    if layout == "official":
        out.update(model_type="xvla", num_actions=t.num_actions, real_action_dim=cfg.real_action_dim)
        if t.dim_proprio != t.dim_action:
            raise ValueError(
                f"the official format ties dim_proprio to dim_action; got {t.dim_proprio} vs {t.dim_action}"
            )
    else:
        out.update(
            type="xvla",
            chunk_size=t.num_actions,
            n_action_steps=t.num_actions,
            max_state_dim=t.dim_proprio,
            use_proprio=t.dim_proprio > 0,
            tokenizer_max_length=cfg.text_len,
            num_image_views=cfg.num_views,
        )
    return out
