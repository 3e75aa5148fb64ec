"""The vision-language encoder interface and its registry.

An encoder turns the main camera view + instruction into VL tokens and auxiliary views into aux tokens:

    encode(main_image f32[b h w 3], text_ids i32[b l], main_mask bool[b], *, train, rng) -> f32[b s d]
    encode_aux(aux_images f32[b v h w 3], aux_mask bool[b v], *, train, rng)           -> f32[b v*n d]

Images arrive resized and ImageNet-normalized (XVLA does that on device). Missing views behave as in the
reference: their image tokens are replaced by zeros (not masked), so a missing aux view still contributes `n`
tokens equal to `aux_visual_proj.bias + pos_emb` downstream.

Registry: `{"kind": name, **fields}` dicts select the implementation; `build` and `output_dim` dispatch on kind.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import jax
from flax import nnx

from xvla_jax.models import conv_encoder, patch_text_encoder
from xvla_jax.models.florence import encoder as florence_encoder


class VLEncoder(Protocol):
    output_dim: int
    tokens_per_image: int

    def encode(
        self,
        main_image: jax.Array,
        text_ids: jax.Array,
        main_mask: jax.Array,
        *,
        train: bool = False,
        rng: jax.Array | None = None,
    ) -> jax.Array: ...

    def encode_aux(
        self, aux_images: jax.Array, aux_mask: jax.Array, *, train: bool = False, rng: jax.Array | None = None
    ) -> jax.Array: ...


_MODULES = {"patch_text": patch_text_encoder, "florence2": florence_encoder, "conv_text": conv_encoder}


def _module(kind: str):
    if kind not in _MODULES:
        raise ValueError(f"unknown encoder kind {kind!r}; known: {sorted(_MODULES)}")
    return _MODULES[kind]


def _split(cfg: Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
    cfg = dict(cfg)
    if "kind" not in cfg:
        raise ValueError(f"encoder config needs a 'kind' key; got {cfg}")
    return cfg.pop("kind"), cfg


def output_dim(cfg: Mapping[str, Any]) -> int:
    kind, fields = _split(cfg)
    return _module(kind).config_from_dict(fields).output_dim


def tokens_per_image(cfg: Mapping[str, Any], image_size: int) -> int:
    kind, fields = _split(cfg)
    return _module(kind).tokens_per_image(_module(kind).config_from_dict(fields), image_size)


def build(
    cfg: Mapping[str, Any], *, image_size: int, text_len: int, dtype, remat: bool = False, rngs: nnx.Rngs
) -> VLEncoder:
    """Construct the encoder named by `cfg["kind"]`; `remat` reaches encoders that support rematerialization."""
    import inspect

    kind, fields = _split(cfg)
    mod = _module(kind)
    extra = {"remat": remat} if "remat" in inspect.signature(mod.Encoder.__init__).parameters else {}
    return mod.Encoder(
        mod.config_from_dict(fields), image_size=image_size, text_len=text_len, dtype=dtype, rngs=rngs, **extra
    )
