"""Model configuration: frozen dataclasses, the size table, and abstract input shapes.

Library code takes these dataclasses, never ml_collections; `XVLAConfig.from_dict` rejects unknown keys so a
typo in a config file fails at start-up, not as a silently ignored field.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from typing import Any

from xvla_jax import batch as _batch
from xvla_jax import config_keys
from xvla_jax.actions import modes as _modes
from xvla_jax.models import encoders

DTYPES = ("float32", "bfloat16")


_check_keys = config_keys.check_keys


def _hashable(x: Any) -> Any:
    """A hashable snapshot of nested JSON-like values (mappings by sorted items, sequences as tuples)."""
    if isinstance(x, Mapping):
        return tuple(sorted((str(k), _hashable(v)) for k, v in x.items()))
    if isinstance(x, (list, tuple)):
        return tuple(_hashable(v) for v in x)
    return x


class FrozenMapping(Mapping):
    """A read-only dict that hashes by value, so configs holding one can be hashed (jit static args, caches).

    It compares equal to a plain dict with the same items; `dict(m)` gives a mutable copy.
    """

    __slots__ = ("_d",)

    def __init__(self, d: Mapping[str, Any] = ()):
        self._d = dict(d)

    def __getitem__(self, key: str) -> Any:
        return self._d[key]

    def __iter__(self):
        return iter(self._d)

    def __len__(self) -> int:
        return len(self._d)

    def __hash__(self) -> int:
        return hash(_hashable(self._d))

    def __repr__(self) -> str:
        return f"FrozenMapping({self._d!r})"

    def __deepcopy__(self, memo) -> FrozenMapping:  # `dataclasses.asdict` deep-copies non-dict fields
        return FrozenMapping(copy.deepcopy(self._d, memo))


@dataclasses.dataclass(frozen=True)
class TransformerConfig:
    """SoftPromptedTransformer sizes (X-VLA `models/configuration_xvla.py`; defaults = the released 0.9B policy)."""

    hidden_size: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_domains: int = 30
    len_soft_prompts: int = 32
    dim_time: int = 32
    max_len_seq: int = 512
    dim_action: int = 20
    dim_proprio: int = 20
    num_actions: int = 30  # chunk length
    vl_dim: int = 1024  # width of the VL encoder's tokens (Florence-2 projection_dim)
    dropout: float = 0.1  # attention-probability, MLP hidden and MLP output dropout (reference: 0.1 each)
    remat: bool = False  # rematerialize each block (action transformer and VL encoder) in the backward pass
    # In the loss (train and eval steps), stacks deeper than 4 layers (action transformer, BART, DaViT stages) run
    # unrolled over per-layer slices instead of lax.scan: the same numbers without the scan's slice and
    # gradient-stack copies, about twice the compile at the 0.9B shape (docs/performance.md). Sampling keeps its
    # own form (`layers.layers_sliced_once`).
    unroll_layers: bool = False

    def __post_init__(self):
        if self.hidden_size % self.num_heads:
            raise ValueError(
                f"transformer.hidden_size={self.hidden_size} is not divisible by num_heads={self.num_heads}"
            )
        if self.dim_time % 2:
            raise ValueError(f"transformer.dim_time={self.dim_time} must be even (cos/sin halves)")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"transformer.dropout={self.dropout} must be in [0, 1)")

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads

    @property
    def mlp_dim(self) -> int:
        return int(self.hidden_size * self.mlp_ratio)


@dataclasses.dataclass(frozen=True)
class XVLAConfig:
    """The whole policy: VL encoder + soft-prompted action transformer + action space."""

    transformer: TransformerConfig = TransformerConfig()
    # VL encoder: {"kind": <registry name>, **fields of that encoder's config}; see models/encoders.py.
    encoder: Mapping[str, Any] = dataclasses.field(
        default_factory=lambda: FrozenMapping({"kind": "patch_text", "size": "tiny"})
    )
    action_mode: str = "ee6d"  # "ee6d" (20-d, two arms) or "auto" (MSE on the first real_action_dim dims)
    real_action_dim: int = 20  # auto mode only: the real dims before zero padding to dim_action
    num_views: int = 3  # view 0 = main camera; 1.. = auxiliary (wrist) cameras
    image_size: int = 224
    text_len: int = 50
    dtype: str = "float32"  # compute dtype; parameters stay float32
    # Predict the chunk relative to the current pose: Â = proprio + f(...) on the pose dims (ee6d: xyz + Rotate6D
    # of both arms; auto: the first real_action_dim dims) — the model-side form of the reference data code's
    # `idx_for_delta` subtraction. Only for absolute actions whose proprio is the pose in the action's layout
    # and scale (unnormalized, or proprio/action sharing stats); off = the reference.
    residual_proprio: bool = False
    # Training only: flow-matching (noise, t) draws per encoded observation; the loss averages them. The VL
    # encoder runs once per sample, the action transformer once per draw (more targets per image). 1 = the reference.
    flow_draws: int = 1
    # Shift the flow times toward the noise end, t' = s·t / (1 + (s − 1)·t) (the timestep shift of
    # Esser et al. 2024, "Scaling Rectified Flow Transformers"), applied to the stratified draws. s > 1 spends more
    # of each batch where x_t carries little of the chunk, i.e. where the prediction must come from the
    # observation. The sampler's times are shifted the same way (models/flow.py). 1 = the reference.
    flow_time_shift: float = 1.0

    def __post_init__(self):
        if not isinstance(self.encoder, Mapping):
            raise TypeError(f"model.encoder must be a mapping, got {type(self.encoder).__name__}")
        object.__setattr__(self, "encoder", FrozenMapping(self.encoder))  # hashable, read-only
        if self.action_mode not in _modes.ACTION_MODES:
            raise ValueError(f"action_mode={self.action_mode!r}; expected one of {_modes.ACTION_MODES}")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype={self.dtype!r}; expected one of {DTYPES}")
        if self.action_mode == "ee6d" and self.transformer.dim_action != 20:
            raise ValueError(f"action_mode='ee6d' needs transformer.dim_action=20, got {self.transformer.dim_action}")
        if not 0 < self.real_action_dim <= self.transformer.dim_action:
            raise ValueError(f"real_action_dim={self.real_action_dim} must be in 1..{self.transformer.dim_action}")
        if self.num_views < 1:
            raise ValueError(f"num_views={self.num_views} must be >= 1")
        if self.flow_draws < 1:
            raise ValueError(f"model.flow_draws={self.flow_draws} must be >= 1 (1 = one draw per sample)")
        if not self.flow_time_shift > 0:
            raise ValueError(f"model.flow_time_shift={self.flow_time_shift} must be > 0 (1 = the reference's times)")
        if "kind" not in self.encoder:
            raise ValueError(f"encoder config needs a 'kind' key; got {dict(self.encoder)}")

    # -- (de)serialization: the resolved config is stored in checkpoint metadata --
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["encoder"] = copy.deepcopy(dict(self.encoder))
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> XVLAConfig:
        d = dict(d)
        _check_keys(cls, d, "model")
        if "transformer" in d and not isinstance(d["transformer"], TransformerConfig):
            _check_keys(TransformerConfig, d["transformer"], "model.transformer")
            d["transformer"] = TransformerConfig(**dict(d["transformer"]))
        if "encoder" in d:
            d["encoder"] = dict(d["encoder"])
        return cls(**d)

    def replace(self, **kw) -> XVLAConfig:
        return dataclasses.replace(self, **kw)

    def inputs_spec(self, batch_size: int) -> _batch.Batch:
        """Abstract batch shapes for this model."""
        t = self.transformer
        return _batch.batch_spec(
            batch_size,
            num_views=self.num_views,
            image_size=self.image_size,
            text_len=self.text_len,
            proprio_dim=t.dim_proprio,
            chunk_len=t.num_actions,
            action_dim=t.dim_action,
        )


# Size table. Only 0.9b is released (docs/xvla.md, "Sizes"); the smaller ones are ours, for tests, demos and scaling.
_TRANSFORMER_SIZES = {
    "tiny": dict(hidden_size=32, depth=2, num_heads=2, num_domains=4, len_soft_prompts=4, max_len_seq=128),
    "small": dict(hidden_size=256, depth=6, num_heads=4, num_domains=30, len_soft_prompts=32, max_len_seq=512),
    "base": dict(hidden_size=768, depth=12, num_heads=12, num_domains=30, len_soft_prompts=32, max_len_seq=512),
    "0.9b": dict(hidden_size=1024, depth=24, num_heads=16, num_domains=30, len_soft_prompts=32, max_len_seq=512),
}
_ENCODERS = {
    "tiny": {"kind": "patch_text", "size": "tiny"},
    "small": {"kind": "patch_text", "size": "small"},
    "base": {"kind": "patch_text", "size": "base"},
    "0.9b": {"kind": "florence2", "size": "large"},
}
_INPUTS = {
    "tiny": dict(image_size=32, text_len=16),
    "small": dict(image_size=64, text_len=50),
    "base": dict(image_size=224, text_len=50),
    "0.9b": dict(image_size=224, text_len=50),
}
VARIANTS = tuple(_TRANSFORMER_SIZES)


def encoder_width(encoder: Mapping[str, Any]) -> int:
    """Output width of an encoder config (the encoder registry lives with the encoders)."""
    return encoders.output_dim(encoder)


def variant(name: str, **overrides) -> XVLAConfig:
    """The named size with optional field overrides, e.g. `variant("tiny", action_mode="auto")`."""
    if name not in _TRANSFORMER_SIZES:
        raise ValueError(f"unknown model variant {name!r}; known: {list(_TRANSFORMER_SIZES)}")
    encoder = dict(overrides.pop("encoder", _ENCODERS[name]))
    tf = dict(_TRANSFORMER_SIZES[name], vl_dim=encoder_width(encoder))
    tf.update(overrides.pop("transformer", {}))
    kw = dict(_INPUTS[name])
    kw.update(overrides)
    return XVLAConfig.from_dict(dict(transformer=tf, encoder=encoder, **kw))
