"""LoRA at the parameter level, model-agnostic (the X-VLA paper's PEFT recipe: rank 8, alpha 16, every linear layer).

For every targeted kernel W (all linear-like kernels of the encoder and the transformer; not convolutions, not
the per-domain tables, prompts or embeddings) the base stays frozen and we train A `[*L, in, r]` and
B `[*L, r, out]` (`*L`: a leading stacked-"layers" axis if W has one; multi-dim kernels are flattened to 2-D,
e.g. qkv `[d, 3, n, h]` → `[d, 3nh]`, out `[n, h, d]` → `[nh, d]`). The effective kernel is
`W + (alpha / r) · A @ B`, computed inside the loss before `nnx.merge`, so no model code knows about LoRA.
A starts like torch/peft (kaiming-uniform, bound 1/sqrt(in)), B at zero: step 0 equals the base model.
Soft prompts and the action encoder/decoder are trained in full (peft `modules_to_save`).

Trainable tree: `{"lora": {<model path>: {"a", "b"}}, "model": {<fully trained subtrees>}}` (nested like the
model's params); frozen tree: the model params minus the fully-trained subtrees.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from xvla_jax import pytree
from xvla_jax import sharding as _sharding

FULL_MODULES = ("transformer.soft_prompts", "transformer.action_encoder", "transformer.action_decoder")
EXCLUDE = r"conv|soft_prompts|action_encoder|action_decoder"


@dataclasses.dataclass(frozen=True)
class LoraConfig:
    rank: int = 8
    alpha: float = 16.0
    exclude: str = EXCLUDE  # regex on the param path: kernels never adapted (convs, per-domain tables)

    def __post_init__(self):
        if self.rank < 1:
            raise ValueError(f"lora.rank={self.rank} must be >= 1")

    @property
    def scale(self) -> float:
        return self.alpha / self.rank


def _flat(tree) -> dict[str, Any]:
    return _sharding.tree_paths(tree)


def _set(tree: dict, path: str, value) -> None:
    keys = path.split(".")
    for k in keys[:-1]:
        tree = tree.setdefault(k, {})
    tree[keys[-1]] = value


def targets(shapes: Any, specs: Any, cfg: LoraConfig) -> dict[str, tuple[int, int, int, int]]:
    """{kernel path: (n_lead, n_in, in_size, out_size)} of the adapted kernels."""
    spec_by_path = {k: tuple(s) for k, s in pytree.tree_paths(specs, is_leaf=lambda x: isinstance(x, P)).items()}
    out = {}
    excl = re.compile(cfg.exclude) if cfg.exclude else None
    for path, x in _flat(shapes).items():
        name = path.rsplit(".", 1)[-1]
        if not name.endswith("kernel") or (excl is not None and excl.search(path)):
            continue
        spec = spec_by_path.get(path, ())
        n_lead = 0
        while n_lead < len(spec) and spec[n_lead] == "layers":
            n_lead += 1
        core = tuple(x.shape[n_lead:])
        if len(core) < 2:
            continue
        n_in = len(core) - 1 if name == "out_kernel" else 1
        out[path] = (n_lead, n_in, math.prod(core[:n_in]), math.prod(core[n_in:]))
    return out


def _is_full(path: str) -> bool:
    return any(path == m or path.startswith(m + ".") for m in FULL_MODULES)


def _split_model(flat: dict[str, Any]) -> tuple[dict, dict]:
    trained, frozen = {}, {}
    for k, v in flat.items():
        _set(trained if _is_full(k) else frozen, k, v)
    return trained, frozen


def make_split(cfg: LoraConfig, specs: Any):
    """The `split` hook of `training.state.setup`: (shapes, shardings) → trainable/frozen shapes + shardings."""

    def split(shapes, shardings):
        tg = targets(shapes, specs, cfg)
        flat_shapes, flat_sh = _flat(shapes), _flat(shardings)
        mesh = next(iter(flat_sh.values())).mesh
        rep = NamedSharding(mesh, P())
        lora_shapes, lora_sh = {}, {}
        for path, (n_lead, _, din, dout) in tg.items():
            lead = tuple(flat_shapes[path].shape[:n_lead])
            _set(
                lora_shapes,
                path,
                {
                    "a": jax.ShapeDtypeStruct(lead + (din, cfg.rank), jnp.float32),
                    "b": jax.ShapeDtypeStruct(lead + (cfg.rank, dout), jnp.float32),
                },
            )
            _set(lora_sh, path, {"a": rep, "b": rep})  # small factors: replicated
        tr_shapes, fr_shapes = _split_model(flat_shapes)
        tr_sh, fr_sh = _split_model(flat_sh)
        return (
            {"lora": lora_shapes, "model": tr_shapes},
            {"lora": lora_sh, "model": tr_sh},
            fr_shapes,
            fr_sh,
            functools.partial(_assemble, scale=cfg.scale),
        )

    return split


def _assemble(trainable, frozen, *, scale: float):
    return merge(trainable, frozen, scale=scale)


def merge(trainable: Any, frozen: Any, *, scale: float) -> Any:
    """The model's pure param dict: frozen base + fully-trained modules, with `scale · A @ B` added to kernels."""
    flat = dict(_flat(frozen))
    flat.update(_flat(trainable.get("model", {})))
    ab = _flat(trainable.get("lora", {}))
    for path in {k.rsplit(".", 1)[0] for k in ab}:
        a, b = ab[path + ".a"], ab[path + ".b"]
        w = flat[path]
        delta = jnp.einsum("...ir,...ro->...io", a.astype(jnp.float32), b.astype(jnp.float32))
        flat[path] = (w + scale * delta.reshape(w.shape)).astype(w.dtype)
    out: dict = {}
    for k, v in flat.items():
        _set(out, k, v)
    return out


def to_trainable(model_params: Any, cfg: LoraConfig, specs: Any, *, seed: int = 0) -> tuple[Any, Any]:
    """(trainable, frozen) from the base model params: A kaiming-uniform (bound 1/sqrt(in)), B zero."""
    tg = targets(model_params, specs, cfg)
    flat = _flat(model_params)
    rng = np.random.default_rng(seed)
    lora: dict = {}
    for path in sorted(tg):
        n_lead, _, din, dout = tg[path]
        lead = tuple(flat[path].shape[:n_lead])
        bound = 1.0 / math.sqrt(din)
        a = rng.uniform(-bound, bound, lead + (din, cfg.rank)).astype(np.float32)
        _set(lora, path, {"a": a, "b": np.zeros(lead + (cfg.rank, dout), np.float32)})
    trained, frozen = _split_model(flat)
    return {"lora": lora, "model": trained}, frozen


def adapter_params(trainable: Any) -> Any:
    """What an adapters-only `params` checkpoint holds: the adapters and the fully-trained modules."""
    return {"lora": trainable["lora"], "model": trainable["model"]}


def count(trainable: Any) -> dict[str, int]:
    n = lambda t: sum(int(np.prod(x.shape)) for x in jax.tree.leaves(t))
    return {"lora": n(trainable.get("lora", {})), "full_modules": n(trainable.get("model", {}))}


def merge_adapters(adapters: Any, base_params: Any, *, rank: int, alpha: float) -> Any:
    """An adapters-only `params` item (`adapter_params`) over the base model's params → the model's params."""
    _, frozen = _split_model(_flat(base_params))
    return merge(adapters, frozen, scale=float(alpha) / int(rank))
