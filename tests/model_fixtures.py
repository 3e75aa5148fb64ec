"""Model configs the model-level tests share: a tiny X-VLA with a one- or two-conv `conv_text` encoder."""

from __future__ import annotations

from xvla_jax.models import config as _config

CONV_ENCODER = {"kind": "conv_text", "channels": (8,), "strides": (2,), "keypoints": 4, "map_grid": 2, "output_dim": 32}


def tiny_conv_config(encoder: dict | None = None, **fields) -> _config.XVLAConfig:
    """16-px single view, 8 text tokens, one transformer block; `encoder` overrides `CONV_ENCODER` keys, `fields`
    the other model fields (`num_views=2`: an aux view)."""
    fields = {"num_views": 1, "image_size": 16, "text_len": 8, **fields}
    return _config.variant(
        "tiny",
        encoder=dict(CONV_ENCODER, **(encoder or {})),
        transformer=dict(depth=1, max_len_seq=64, dropout=0.0),
        **fields,
    )
