"""Florence-2 encoder-side configuration: the size table, validation and the token-grid arithmetic.

Field names follow the native `transformers` Florence-2 / BART configs where one exists (`embed_dim`,
`window_size`, `d_model`, `encoder_layers`, ...), so `from_hf_florence_config` / `to_hf_florence_config` (the one
mapping between this config and both Hugging Face formats) are mostly a rename, not a translation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

from xvla_jax import config_keys


@dataclasses.dataclass(frozen=True)
class FlorenceConfig:
    # -- DaViT vision tower (transformers Florence2VisionConfig names) --
    embed_dim: tuple[int, ...] = (256, 512, 1024, 2048)  # channels per stage
    depths: tuple[int, ...] = (1, 1, 9, 1)  # (spatial, channel) block pairs per stage
    num_heads: tuple[int, ...] = (8, 16, 32, 64)  # window-attention heads per stage
    num_groups: tuple[int, ...] = (8, 16, 32, 64)  # channel-attention groups per stage
    patch_size: tuple[int, ...] = (7, 3, 3, 3)  # conv-embed kernel per stage
    patch_stride: tuple[int, ...] = (4, 2, 2, 2)
    patch_padding: tuple[int, ...] = (3, 1, 1, 1)
    patch_prenorm: tuple[bool, ...] = (False, True, True, True)  # LN before the conv (else after it)
    window_size: int = 12
    mlp_ratio: float = 4.0
    drop_path_rate: float = 0.1  # stochastic depth, linspace(0, rate) over all 2*sum(depths) sub-blocks
    image_pos_max: int = 50  # rows of the learned 2-D image position tables (max grid side)
    projection_dim: int = 1024  # image tokens after `x @ image_projection`; must equal d_model
    # -- BART encoder (post-LN; decoder dropped) --
    d_model: int = 1024
    encoder_layers: int = 12
    encoder_attention_heads: int = 16
    encoder_ffn_dim: int = 4096
    vocab_size: int = 51289
    max_position_embeddings: int = 4096  # the table has 2 more rows (BART's position offset)
    dropout: float = 0.1  # after attention, after fc2, and after layernorm_embedding
    attention_dropout: float = 0.1  # on attention probabilities
    activation_dropout: float = 0.1  # after the GELU

    def __post_init__(self):
        n = len(self.embed_dim)
        for name in _STAGE_FIELDS:
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"florence2.{name} has {len(getattr(self, name))} entries, expected one per stage "
                    f"({n}, from embed_dim={self.embed_dim})"
                )
        for i, (c, h, g) in enumerate(zip(self.embed_dim, self.num_heads, self.num_groups)):
            if c % h or c % g:
                raise ValueError(f"florence2 stage {i}: embed_dim {c} not divisible by num_heads {h} / num_groups {g}")
        if self.projection_dim != self.d_model:
            raise ValueError(
                f"florence2.projection_dim={self.projection_dim} must equal d_model={self.d_model}: image "
                "tokens are concatenated with the text embeddings"
            )
        if self.d_model % self.encoder_attention_heads:
            raise ValueError(
                f"florence2.d_model={self.d_model} not divisible by encoder_attention_heads="
                f"{self.encoder_attention_heads}"
            )
        if self.patch_prenorm[0]:
            raise ValueError("florence2.patch_prenorm[0] must be False: stage 0 embeds raw pixels (LN after the conv)")

    @property
    def output_dim(self) -> int:
        return self.d_model

    @property
    def vision_dim(self) -> int:
        return self.embed_dim[-1]

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


# The per-stage fields besides `embed_dim` (one entry per DaViT stage).
_STAGE_FIELDS = ("depths", "num_heads", "num_groups", "patch_size", "patch_stride", "patch_padding", "patch_prenorm")
_TUPLE_FIELDS = ("embed_dim", *_STAGE_FIELDS)
# Fields that both Hugging Face formats spell as we do, in `vision_config` / `text_config` (read and written as is).
_HF_VISION_FIELDS = (*_STAGE_FIELDS, "window_size", "mlp_ratio", "drop_path_rate", "projection_dim")
_HF_TEXT_FIELDS = (
    "vocab_size",
    "d_model",
    "encoder_layers",
    "encoder_attention_heads",
    "encoder_ffn_dim",
    "max_position_embeddings",
    "dropout",
    "attention_dropout",
    "activation_dropout",
)


def _size(embed_dim, heads, d_model, **fields) -> dict[str, Any]:
    """A size row in Florence-2's proportions: groups = heads per stage, projection = d_model, FFN = 4 × d_model."""
    shared = dict(num_heads=heads, num_groups=heads, projection_dim=d_model, encoder_ffn_dim=4 * d_model)
    return dict(embed_dim=embed_dim, d_model=d_model, **shared) | fields


_NO_DROPOUT = dict(dropout=0.0, attention_dropout=0.0, activation_dropout=0.0, drop_path_rate=0.0)

SIZES: dict[str, dict[str, Any]] = {
    # Ours, for tests/demos: 4 stages, a 2-unit scanned stage and a window that forces zero padding.
    "tiny": _size(
        (16, 32, 48, 64),
        (2, 2, 4, 4),
        d_model=32,
        encoder_layers=2,
        encoder_attention_heads=2,
        depths=(1, 1, 2, 1),
        window_size=3,
        encoder_ffn_dim=64,
        vocab_size=1024,
        max_position_embeddings=256,
        **_NO_DROPOUT,
    ),
    "small": _size(
        (64, 128, 256, 512),
        (2, 4, 8, 16),
        d_model=256,
        encoder_layers=4,
        encoder_attention_heads=4,
        depths=(1, 1, 3, 1),
        max_position_embeddings=1024,
    ),
    # Florence-2-base (released by Microsoft; not used by X-VLA).
    "base": _size(
        (128, 256, 512, 1024),
        (4, 8, 16, 32),
        d_model=768,
        encoder_layers=6,
        encoder_attention_heads=12,
        max_position_embeddings=1024,
    ),
    # Florence-2-large as in X-VLA-0.9B (the dataclass defaults).
    "large": dict(),
}


def config_from_dict(d: Mapping[str, Any]) -> FlorenceConfig:
    """`{"size": "large", **overrides}` (size optional) → FlorenceConfig; unknown keys are an error."""
    d = dict(d)
    size = d.pop("size", None)
    if size is not None and size not in SIZES:
        raise ValueError(f"unknown florence2 size {size!r}; known: {list(SIZES)}")
    config_keys.check_keys(FlorenceConfig, d, "model.encoder (florence2)", extra=("size",))
    fields = dict(SIZES[size]) if size is not None else {}
    fields.update(d)
    for k in _TUPLE_FIELDS:
        if k in fields:
            fields[k] = tuple(bool(x) if k == "patch_prenorm" else int(x) for x in fields[k])
    return FlorenceConfig(**fields)


def _hw(image_size: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(image_size, int):
        return image_size, image_size
    h, w = image_size
    return int(h), int(w)


def stage_grids(cfg: FlorenceConfig, image_size: int | Sequence[int]) -> list[tuple[int, int]]:
    """Token grid `(h, w)` after each stage's conv embedding (224 px, large: 56², 28², 14², 7²)."""
    h, w = _hw(image_size)
    out = []
    for k, s, p in zip(cfg.patch_size, cfg.patch_stride, cfg.patch_padding):
        h, w = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
        if h < 1 or w < 1:
            raise ValueError(f"image size {_hw(image_size)} is too small for the florence2 conv embeddings")
        out.append((h, w))
    return out


def tokens_per_image(cfg: FlorenceConfig, image_size: int | Sequence[int]) -> int:
    """1 spatially pooled token + one per final-grid cell (224 px, large: 1 + 49 = 50)."""
    h, w = stage_grids(cfg, image_size)[-1]
    return 1 + h * w


def drop_path_rates(cfg: FlorenceConfig) -> list[list[tuple[float, float]]]:
    """Per stage, per unit: (spatial, channel) drop-path rates = linspace(0, rate, 2*sum(depths)) in order."""
    n = 2 * sum(cfg.depths)
    flat = [cfg.drop_path_rate * i / (n - 1) if n > 1 else 0.0 for i in range(n)]
    out, off = [], 0
    for depth in cfg.depths:
        out.append([(flat[off + 2 * j], flat[off + 2 * j + 1]) for j in range(depth)])
        off += 2 * depth
    return out


def from_hf_florence_config(florence: Mapping[str, Any]) -> dict[str, Any]:
    """Encoder fields from a Hugging Face `florence_config` (vendored remote-code or native transformers format).

    Raises on settings this port does not implement (other pooling sources, scaled embeddings, other backbones).
    """
    vision = dict(florence.get("vision_config") or {})
    text = dict(florence.get("text_config") or {})
    mt = vision.get("model_type")
    if mt not in (None, "davit", "florence_vision"):
        raise ValueError(f"florence_config.vision_config.model_type={mt!r}: only the DaViT tower is supported")
    out: dict[str, Any] = {k: vision[k] for k in _HF_VISION_FIELDS if k in vision}
    dims = vision.get("dim_embed", vision.get("embed_dim"))
    if dims is not None:
        out["embed_dim"] = list(dims)
    if "projection_dim" not in out and "projection_dim" in florence:  # vendored Florence2Config also has it on top
        out["projection_dim"] = florence["projection_dim"]
    pos = vision.get("image_pos_embed")
    if pos is not None:
        if pos.get("type", "learned_abs_2d") != "learned_abs_2d":
            raise ValueError(f"florence_config.vision_config.image_pos_embed.type={pos.get('type')!r} is unsupported")
        out["image_pos_max"] = pos["max_pos_embeddings"]
    elif "max_position_embeddings" in vision:
        out["image_pos_max"] = vision["max_position_embeddings"]
    temporal = vision.get("visual_temporal_embedding")
    if temporal is not None and temporal.get("type", "COSINE") != "COSINE":
        raise ValueError(
            f"florence_config.vision_config.visual_temporal_embedding.type={temporal.get('type')!r} is unsupported"
        )
    src = vision.get("image_feature_source")
    if src is not None and list(src) != ["spatial_avg_pool", "temporal_avg_pool"]:
        raise ValueError(
            f"florence_config.vision_config.image_feature_source={src!r} is unsupported; expected "
            "['spatial_avg_pool', 'temporal_avg_pool']"
        )
    if text.get("scale_embedding", False):
        raise ValueError("florence_config.text_config.scale_embedding=True is unsupported (X-VLA uses False)")
    act = text.get("activation_function", "gelu")
    if act != "gelu":
        raise ValueError(f"florence_config.text_config.activation_function={act!r} is unsupported (expected 'gelu')")
    out.update({k: text[k] for k in _HF_TEXT_FIELDS if k in text})
    return out


def to_hf_florence_config(cfg: FlorenceConfig, layout: str) -> dict[str, Any]:
    """A Hugging Face `florence_config` dict that `from_hf_florence_config` maps back to `cfg`.

    `layout`: "official" (the vendored remote-code Florence-2 of the released X-VLA checkpoints) or "lerobot"
    (native `transformers` Florence-2, as LeRobot's `xvla` port stores it).
    """
    vision: dict[str, Any] = {k: _hf_value(getattr(cfg, k)) for k in _HF_VISION_FIELDS}
    text: dict[str, Any] = {k: getattr(cfg, k) for k in _HF_TEXT_FIELDS}
    text.update(activation_function="gelu", scale_embedding=False)
    if layout == "official":
        vision.update(
            model_type="davit",
            dim_embed=list(cfg.embed_dim),
            image_pos_embed={"type": "learned_abs_2d", "max_pos_embeddings": cfg.image_pos_max},
            visual_temporal_embedding={"type": "COSINE", "max_temporal_embeddings": 100},
            image_feature_source=["spatial_avg_pool", "temporal_avg_pool"],
        )
        text["model_type"] = "florence2_language"
    elif layout == "lerobot":
        vision.update(
            model_type="florence_vision",
            embed_dim=list(cfg.embed_dim),
            max_position_embeddings=cfg.image_pos_max,
            max_temporal_embeddings=100,
        )
        text["model_type"] = "bart"
    else:
        raise ValueError(f"unknown checkpoint layout {layout!r}; expected 'official' or 'lerobot'")
    return {"vision_config": vision, "text_config": text}


def _hf_value(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v
