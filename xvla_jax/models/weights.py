"""Hugging Face X-VLA state dicts ↔ our parameter tree (key layout: docs/xvla.md), for the whole XVLA model.

Two source layouts:
- "official" (`2toINF/X-VLA-*`): `vlm.*` in the vendored (remote-code) Florence-2 layout + `transformer.*`;
- "lerobot" (`lerobot/xvla-*`): `model.vlm.*` in the native `transformers` Florence2Model layout +
  `model.transformer.*`.

A mapping is a list of `Rule`s: one torch tensor → one slot of one of our parameters (a layer of a scanned stack,
or one of q/k/v in a fused kernel). Forward = permute the torch tensor (`perm`), reshape into the slot; inverse =
the reverse. `to_params` refuses with the full list of problems (missing keys, unmapped keys, shape mismatches)
instead of stopping at the first. Tied token embeddings (`shared` / `encoder.embed_tokens`) may be stored once or
twice; when both are present they must be equal.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from flax import nnx, traverse_util

from xvla_jax.models import config as _config
from xvla_jax.models import xvla as _xvla
from xvla_jax.models.florence import config as _fconfig

LAYOUTS = ("official", "lerobot")
Path = tuple[str, ...]


class ConversionError(ValueError):
    """A state dict that does not match the model; `problems` lists every issue found."""

    def __init__(self, where: str, problems: Sequence[str]):
        self.problems = list(problems)
        shown = "\n  ".join(self.problems[:60])
        more = f"\n  ... and {len(self.problems) - 60} more" if len(self.problems) > 60 else ""
        super().__init__(
            f"{where}: {len(self.problems)} problem(s) mapping the checkpoint onto the model:\n  {shown}{more}"
        )


@dataclasses.dataclass(frozen=True)
class Rule:
    src: str  # torch key
    dst: Path  # our parameter path
    index: tuple = ()  # slot inside the destination array: layer index, then optionally (slice(None), qkv slot)
    torch_shape: tuple[int, ...] = ()
    perm: tuple[int, ...] | None = None  # applied to the torch tensor before reshaping into the slot
    alts: tuple[str, ...] = ()  # other keys holding the same (tied) tensor

    def to_ours(self, x: np.ndarray, slot_shape: Sequence[int]) -> np.ndarray:
        if self.perm is not None:
            x = np.transpose(x, self.perm)
        return np.reshape(x, slot_shape)

    def to_torch(self, y: np.ndarray) -> np.ndarray:
        if self.perm is None:
            return np.reshape(y, self.torch_shape)
        permuted = tuple(self.torch_shape[p] for p in self.perm)
        return np.ascontiguousarray(np.transpose(np.reshape(y, permuted), np.argsort(self.perm)))


# -- rule builders -------------------------------------------------------------------------------------------------


def _linear(src: str, dst: Path, din: int, dout: int, index: tuple = ()) -> list[Rule]:
    """torch Linear (weight [out, in]) → our Linear (kernel [in, out])."""
    return [
        Rule(f"{src}.weight", dst + ("kernel",), index, (dout, din), (1, 0)),
        Rule(f"{src}.bias", dst + ("bias",), index, (dout,)),
    ]


def _norm(src: str, dst: Path, dim: int, index: tuple = ()) -> list[Rule]:
    return [Rule(f"{src}.weight", dst + ("scale",), index, (dim,)), Rule(f"{src}.bias", dst + ("bias",), index, (dim,))]


def _fused_attn(qkv: str, proj: str, dst: Path, dim: int, index: tuple = ()) -> list[Rule]:
    """torch qkv Linear [3d, d] + proj [d, d] → qkv_kernel [d, 3, n, h], qkv_bias [3, n, h], out_kernel [n, h, d]."""
    return [
        Rule(f"{qkv}.weight", dst + ("qkv_kernel",), index, (3 * dim, dim), (1, 0)),
        Rule(f"{qkv}.bias", dst + ("qkv_bias",), index, (3 * dim,)),
        Rule(f"{proj}.weight", dst + ("out_kernel",), index, (dim, dim), (1, 0)),
        Rule(f"{proj}.bias", dst + ("out_bias",), index, (dim,)),
    ]


def _conv(src: str, dst: Path, cin: int, cout: int, k: int, index: tuple = (), groups: int = 1) -> list[Rule]:
    """torch Conv2d weight [out, in/groups, kh, kw] → [kh, kw, in/groups, out]."""
    return [
        Rule(f"{src}.weight", dst + ("kernel",), index, (cout, cin // groups, k, k), (2, 3, 1, 0)),
        Rule(f"{src}.bias", dst + ("bias",), index, (cout,)),
    ]


def florence_rules(fcfg: _fconfig.FlorenceConfig, layout: str, prefix: str, dst: Path = ()) -> list[Rule]:
    """Rules for the Florence-2 encoder side; `prefix` is the torch prefix of the Florence model ("vlm.")."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown checkpoint layout {layout!r}; expected one of {LAYOUTS}")
    off = layout == "official"
    p = prefix
    rules: list[Rule] = []
    cin = 3
    for i, c in enumerate(fcfg.embed_dim):
        conv = f"{p}vision_tower.convs.{i}." + ("proj" if off else "conv")
        rules += _conv(conv, dst + ("vision", f"embed{i}", "proj"), cin, c, fcfg.patch_size[i])
        rules += _norm(
            f"{p}vision_tower.convs.{i}.norm",
            dst + ("vision", f"embed{i}", "norm"),
            cin if fcfg.patch_prenorm[i] else c,
        )
        for j in range(fcfg.depths[i]):
            for kind, ours, attn in (("spatial", "spatial", "window_attn"), ("channel", "channel", "channel_attn")):
                b = f"{p}vision_tower.blocks.{i}.{j}.{kind}_block."
                d = dst + ("vision", f"stage{i}", "blocks", ours)
                idx = (j,)
                names = (
                    dict(
                        conv1="conv1.fn.dw",
                        conv2="conv2.fn.dw",
                        norm1=f"{attn}.norm",
                        attn=f"{attn}.fn",
                        norm2="ffn.norm",
                        fc="ffn.fn.net.",
                    )
                    if off
                    else dict(conv1="conv1", conv2="conv2", norm1="norm1", attn=attn, norm2="norm2", fc="ffn.")
                )
                rules += _conv(b + names["conv1"], d + ("conv1",), c, c, 3, idx, groups=c)
                rules += _norm(b + names["norm1"], d + ("norm1",), c, idx)
                adst = d + (("attn", "attn") if kind == "spatial" else ("attn",))
                rules += _fused_attn(b + names["attn"] + ".qkv", b + names["attn"] + ".proj", adst, c, idx)
                rules += _conv(b + names["conv2"], d + ("conv2",), c, c, 3, idx, groups=c)
                rules += _norm(b + names["norm2"], d + ("norm2",), c, idx)
                hidden = int(c * fcfg.mlp_ratio)
                rules += _linear(b + names["fc"] + "fc1", d + ("ffn", "fc1"), c, hidden, idx)
                rules += _linear(b + names["fc"] + "fc2", d + ("ffn", "fc2"), hidden, c, idx)
        cin = c
    c, pd = fcfg.vision_dim, fcfg.projection_dim
    mm = p if off else f"{p}multi_modal_projector."
    if off:
        rules.append(Rule(f"{p}image_projection", dst + ("image_projection",), (), (c, pd)))  # used as x @ P
    else:
        rules.append(Rule(f"{mm}image_projection.weight", dst + ("image_projection",), (), (pd, c), (1, 0)))
    rules += _norm(f"{mm}image_proj_norm", dst + ("image_proj_norm",), pd)
    pos = f"{mm}image_pos_embed" if off else f"{mm}image_position_embed"
    rules.append(Rule(f"{pos}.row_embeddings.weight", dst + ("image_pos_row",), (), (fcfg.image_pos_max, c // 2)))
    rules.append(
        Rule(f"{pos}.column_embeddings.weight", dst + ("image_pos_col",), (), (fcfg.image_pos_max, c - c // 2))
    )
    lm = f"{p}language_model.model." if off else f"{p}language_model."
    t = dst + ("text",)
    d = fcfg.d_model
    rules.append(
        Rule(
            f"{lm}shared.weight",
            t + ("embed_tokens",),
            (),
            (fcfg.vocab_size, d),
            alts=(f"{lm}encoder.embed_tokens.weight",),
        )
    )
    rules.append(
        Rule(f"{lm}encoder.embed_positions.weight", t + ("embed_positions",), (), (fcfg.max_position_embeddings + 2, d))
    )
    rules += _norm(f"{lm}encoder.layernorm_embedding", t + ("layernorm_embedding",), d)
    for i in range(fcfg.encoder_layers):
        s = f"{lm}encoder.layers.{i}."
        ld = t + ("layers", "blocks")
        for slot, name in enumerate(("q_proj", "k_proj", "v_proj")):
            idx = (i, slice(None), slot)
            rules.append(Rule(f"{s}self_attn.{name}.weight", ld + ("self_attn", "qkv_kernel"), idx, (d, d), (1, 0)))
            rules.append(Rule(f"{s}self_attn.{name}.bias", ld + ("self_attn", "qkv_bias"), (i, slot), (d,)))
        rules.append(Rule(f"{s}self_attn.out_proj.weight", ld + ("self_attn", "out_kernel"), (i,), (d, d), (1, 0)))
        rules.append(Rule(f"{s}self_attn.out_proj.bias", ld + ("self_attn", "out_bias"), (i,), (d,)))
        rules += _norm(f"{s}self_attn_layer_norm", ld + ("self_attn_layer_norm",), d, (i,))
        rules += _linear(f"{s}fc1", ld + ("fc1",), d, fcfg.encoder_ffn_dim, (i,))
        rules += _linear(f"{s}fc2", ld + ("fc2",), fcfg.encoder_ffn_dim, d, (i,))
        rules += _norm(f"{s}final_layer_norm", ld + ("final_layer_norm",), d, (i,))
    return rules


def transformer_rules(tcfg: _config.TransformerConfig, prefix: str, dst: Path = ("transformer",)) -> list[Rule]:
    """Rules for the SoftPromptedTransformer (same key names in both layouts, up to the prefix)."""
    p, d, k = prefix, tcfg.hidden_size, tcfg.num_domains
    din = tcfg.dim_action + tcfg.dim_proprio + tcfg.dim_time
    rules: list[Rule] = []
    for i in range(tcfg.depth):
        b, bd = f"{p}blocks.{i}.", dst + ("blocks", "blocks")
        rules += _norm(f"{b}norm1", bd + ("norm1",), d, (i,))
        rules += _fused_attn(f"{b}attn.qkv", f"{b}attn.proj", bd + ("attn",), d, (i,))
        rules += _norm(f"{b}norm2", bd + ("norm2",), d, (i,))
        rules += _linear(f"{b}mlp.fc1", bd + ("mlp", "fc1"), d, tcfg.mlp_dim, (i,))
        rules += _linear(f"{b}mlp.fc2", bd + ("mlp", "fc2"), tcfg.mlp_dim, d, (i,))
    rules += _linear(f"{p}vlm_proj", dst + ("vlm_proj",), tcfg.vl_dim, d)
    rules += _linear(f"{p}aux_visual_proj", dst + ("aux_visual_proj",), tcfg.vl_dim, d)
    rules += _norm(f"{p}norm", dst + ("norm",), d)
    rules.append(Rule(f"{p}pos_emb", dst + ("pos_emb",), (), (1, tcfg.max_len_seq, d)))
    # DomainAwareLinear: nn.Embedding(k, in*out) viewed row-major as [in, out] (no transpose).
    for name, i, o in (("action_encoder", din, d), ("action_decoder", d, tcfg.dim_action)):
        rules.append(Rule(f"{p}{name}.fc.weight", dst + (name, "kernel"), (), (k, i * o)))
        rules.append(Rule(f"{p}{name}.bias.weight", dst + (name, "bias"), (), (k, o)))
    rules.append(
        Rule(f"{p}soft_prompt_hub.weight", dst + ("soft_prompts", "table"), (), (k, tcfg.len_soft_prompts * d))
    )
    return rules


def default_prefix(layout: str) -> str:
    """Root prefix of a layout's keys: "" (official) or "model." (LeRobot)."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown checkpoint layout {layout!r}; expected one of {LAYOUTS}")
    return "" if layout == "official" else "model."


def florence_config(cfg: _config.XVLAConfig) -> _fconfig.FlorenceConfig:
    kind = cfg.encoder.get("kind")
    if kind != "florence2":
        raise ValueError(f"released X-VLA checkpoints use the florence2 encoder; model.encoder.kind is {kind!r}")
    return _fconfig.config_from_dict({k: v for k, v in cfg.encoder.items() if k != "kind"})


def xvla_rules(cfg: _config.XVLAConfig, layout: str, prefix: str | None = None) -> list[Rule]:
    """Every tensor of an XVLA checkpoint (Florence-2 encoder + transformer).

    `layout` names the Florence-2 key style ("official" = vendored, "lerobot" = native transformers); `prefix` the
    root prefix (default: "" for official, "model." for LeRobot; old LeRobot checkpoints pair "model." with the
    vendored style).
    """
    prefix = default_prefix(layout) if prefix is None else prefix
    return florence_rules(florence_config(cfg), layout, f"{prefix}vlm.", ("encoder",)) + transformer_rules(
        cfg.transformer, f"{prefix}transformer."
    )


def detect_layout(keys: Iterable[str]) -> tuple[str, str]:
    """(layout, prefix) of a state dict from its key names."""
    keys = list(keys)
    prefix = "model." if any(k.startswith(("model.vlm.", "model.transformer.")) for k in keys) else ""
    vendored = any(
        k == f"{prefix}vlm.image_projection" or k.startswith(f"{prefix}vlm.language_model.model.") for k in keys
    )
    native = any(k.startswith(f"{prefix}vlm.multi_modal_projector.") for k in keys)
    if vendored == native:
        sample = ", ".join(sorted(keys)[:5])
        raise ValueError(
            f"cannot tell the checkpoint layout from its keys (vendored Florence-2 keys: {vendored}, "
            f"native transformers keys: {native}); first keys: {sample}"
        )
    return ("official" if vendored else "lerobot"), prefix


def param_shapes(params: Mapping[str, Any]) -> dict[Path, tuple[int, ...]]:
    """Flat {path: shape} of a nested params dict (arrays or ShapeDtypeStructs)."""
    return {k: tuple(v.shape) for k, v in flatten(params).items()}


def ignorable(cfg: _config.XVLAConfig, layout: str, prefix: str | None = None) -> dict[str, tuple]:
    """Tensors a checkpoint may hold that carry no parameters here: key → expected shape (None = any)."""
    fcfg = florence_config(cfg)
    p = (default_prefix(layout) if prefix is None else prefix) + "vlm."
    mm = p if layout == "official" else f"{p}multi_modal_projector."
    out: dict[str, tuple] = {f"{mm}visual_temporal_embed.pos_idx_to_embed": (None, fcfg.vision_dim)}  # checked
    if layout == "official":
        out[f"{p}language_model.final_logits_bias"] = (1, fcfg.vocab_size)  # decoder-only, unused
    return out


def temporal_table(max_t: int, dim: int) -> np.ndarray:
    """Florence-2's cosine buffer `[max_t, dim]`: sin on even channels, cos on odd (row 0 = 0,1,0,1,...)."""
    half = dim // 2
    freq = np.exp(np.arange(half, dtype=np.float32) * -(np.log(10000.0) / half))
    arg = np.arange(max_t, dtype=np.float32)[:, None] * freq[None]
    out = np.zeros((max_t, dim), np.float32)
    out[:, 0::2], out[:, 1::2] = np.sin(arg), np.cos(arg)
    return out


# -- apply ---------------------------------------------------------------------------------------------------------


def _slot_shape(shape: Sequence[int], index: tuple) -> tuple[int, ...]:
    return np.broadcast_to(np.zeros((), np.int8), tuple(shape))[index].shape


def flatten(tree: Mapping[str, Any]) -> dict[Path, Any]:
    """Nested params dict → `{("transformer", "norm", "scale"): leaf}` (keys as strings)."""
    return {tuple(str(k) for k in path): v for path, v in traverse_util.flatten_dict(tree).items()}


def unflatten(flat: Mapping[Path, Any]) -> dict[str, Any]:
    return traverse_util.unflatten_dict(dict(flat))


def check_rules(rules: Iterable[Rule], shapes: Mapping[Path, Sequence[int]]) -> None:
    """Internal invariant: every destination element is written exactly once, sizes agree."""
    covered: dict[Path, int] = {}
    for r in rules:
        if r.dst not in shapes:
            raise AssertionError(f"rule {r.src} → {'.'.join(r.dst)}: no such parameter")
        slot = _slot_shape(shapes[r.dst], r.index)
        if int(np.prod(slot)) != int(np.prod(r.torch_shape)):
            raise AssertionError(
                f"rule {r.src}: torch shape {r.torch_shape} does not fill slot {slot} of "
                f"{'.'.join(r.dst)} {tuple(shapes[r.dst])}"
            )
        covered[r.dst] = covered.get(r.dst, 0) + int(np.prod(slot))
    for path, shape in shapes.items():
        if covered.get(path, 0) != int(np.prod(shape)):
            raise AssertionError(
                f"parameter {'.'.join(path)} {tuple(shape)}: rules cover {covered.get(path, 0)} of "
                f"{int(np.prod(shape))} elements"
            )


def _shape_of(tensors: Mapping[str, Any], key: str) -> tuple[int, ...]:
    shapes = getattr(tensors, "shapes", None)  # lazy readers expose shapes without loading
    return tuple(shapes[key]) if shapes is not None else tuple(np.shape(tensors[key]))


def to_params(
    tensors: Mapping[str, np.ndarray],
    rules: Sequence[Rule],
    shapes: Mapping[Path, Sequence[int]],
    *,
    ignore: Mapping[str, tuple] = (),
    where: str = "checkpoint",
) -> dict[str, Any]:
    """Map a torch-named state dict onto our parameter tree (nested dict of float32 numpy arrays)."""
    ignore = dict(ignore)
    problems: list[str] = []
    used: set[str] = set()
    out = {path: np.zeros(tuple(shape), np.float32) for path, shape in shapes.items()}
    for r in rules:
        present = [k for k in (r.src, *r.alts) if k in tensors]
        if not present:
            also = f" (or {', '.join(r.alts)})" if r.alts else ""
            problems.append(f"missing key {r.src}{also} (expected shape {r.torch_shape}) → {'.'.join(r.dst)}")
            continue
        used.update(present)
        bad = False
        for k in present:
            if _shape_of(tensors, k) != r.torch_shape:
                problems.append(
                    f"shape mismatch {k}: checkpoint {_shape_of(tensors, k)}, model expects "
                    f"{r.torch_shape} (→ {'.'.join(r.dst)})"
                )
                bad = True
        if bad:
            continue
        x = np.asarray(tensors[present[0]])
        for k in present[1:]:
            if not np.array_equal(np.asarray(tensors[k]), x):
                problems.append(f"tied tensors differ: {present[0]} and {k} should hold the same values")
        slot = _slot_shape(shapes[r.dst], r.index)
        out[r.dst][r.index] = r.to_ours(x.astype(np.float32), slot)
    for k in sorted(set(tensors) - used):
        if k in ignore:
            exp = ignore[k]
            got = _shape_of(tensors, k)
            if len(got) != len(exp) or any(e is not None and e != g for e, g in zip(exp, got)):
                problems.append(f"shape mismatch {k}: checkpoint {got}, expected {exp}")
            elif k.endswith("visual_temporal_embed.pos_idx_to_embed"):
                # Only row 0 is used (one frame, T=1): it must be the sin/cos of 0 this port hard-codes.
                row0 = np.asarray(tensors[k], np.float32)[0]
                if not np.allclose(row0, temporal_table(1, got[1])[0], atol=1e-6):
                    problems.append(
                        f"{k}: row 0 differs from the cosine table's (0, 1, 0, 1, ...) this port hard-codes"
                    )
            continue
        problems.append(f"unmapped key {k} {_shape_of(tensors, k)}: no parameter of the model takes it")
    if problems:
        raise ConversionError(where, problems)
    return unflatten(out)


def from_params(params: Mapping[str, Any], rules: Sequence[Rule], *, tied: str = "shared") -> dict[str, np.ndarray]:
    """Inverse of `to_params`: our nested params → torch-named float32 arrays.

    `tied` selects how tied token embeddings are written: "shared" (first key only), "alts" (the alternative key
    only) or "both".
    """
    if tied not in ("shared", "alts", "both"):
        raise ValueError(f"tied={tied!r}; expected 'shared', 'alts' or 'both'")
    flat = flatten(params)
    out: dict[str, np.ndarray] = {}
    for r in rules:
        y = np.asarray(flat[r.dst])[r.index]
        t = r.to_torch(np.asarray(y, np.float32))
        keys = [r.src]
        if r.alts:
            keys = {"shared": [r.src], "alts": list(r.alts[:1]), "both": [r.src, r.alts[0]]}[tied]
        for k in keys:
            out[k] = t if k == keys[0] else t.copy()
    return out


def convert_tensors(
    tensors: Mapping[str, np.ndarray],
    cfg: _config.XVLAConfig,
    *,
    where: str = "checkpoint",
    layout: str | None = None,
    prefix: str | None = None,
) -> tuple[dict[str, Any], dict[str, str]]:
    """(params as our nested dict of float32 numpy arrays, {"layout", "prefix"}); raises ConversionError."""
    if layout is None:
        layout, detected = detect_layout(tensors.keys())
        prefix = detected if prefix is None else prefix
    elif prefix is None:  # forced layout: still take the root prefix from the keys
        prefix = "model." if any(k.startswith("model.") for k in tensors) else ""
    abstract = nnx.to_pure_dict(nnx.state(_xvla.abstract(cfg), nnx.Param))
    shapes = param_shapes(abstract)
    rules = xvla_rules(cfg, layout, prefix)
    check_rules(rules, shapes)
    params = to_params(tensors, rules, shapes, ignore=ignorable(cfg, layout, prefix), where=where)
    return params, {"layout": layout, "prefix": prefix}
