"""A checkpoint → a model's params, ready for evaluation, serving and fine-tuning.

    loaded = loading.load("runs/demo")                                 # the newest step that restores
    loaded = loading.load("runs/demo/checkpoints/1200", mesh=mesh, dtype="bfloat16")
    loaded.cfg, loaded.meta, loaded.step, loaded.params, loaded.state, loaded.model(), loaded.tokenizer()

One open of the checkpoint manager per load: the step is picked (`checkpoint.select_steps`; without a step, a
damaged newer one is skipped with a warning, and a damaged requested step names the intact ones), its meta gives
the model config, the shapes are checked once (`checkpoint.check_shapes`, before the arrays are read) and the
params are restored straight into their shardings. Adapters-only LoRA steps are merged with the base checkpoint
their meta names (`lora.merge_adapters`): storage (`checkpoint`) knows nothing of LoRA, this module
composes the two.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from xvla_jax import checkpoint as _checkpoint
from xvla_jax import lora as _lora
from xvla_jax import sharding as _sharding
from xvla_jax.data import tokenizer as _tokenizer
from xvla_jax.models import config as _config
from xvla_jax.models import xvla as _xvla


class Placed(Protocol):
    """What a placement returns for the step being loaded: at least where the params go. A `training.state.Setup`
    is one (eval places the params in the sharded setup it then evaluates with, and gets it back as `placed`)."""

    model_param_shardings: Any  # a tree of shardings matching the model's pure param dict


# (model config, meta, abstract nnx.Param state) -> Placed; called once per step tried (a damaged one is skipped)
Placement = Callable[[_config.XVLAConfig, Mapping[str, Any], nnx.State], Placed]


@dataclasses.dataclass(frozen=True)
class ParamShardings:
    """The plain `Placed`: shardings only."""

    model_param_shardings: Any


@dataclasses.dataclass(frozen=True)
class Loaded:
    """One restored checkpoint step: its model config (with any dtype override), meta and placed params."""

    workdir: str
    step: int
    meta: dict[str, Any]
    cfg: _config.XVLAConfig
    graphdef: Any
    state: nnx.State  # the model's nnx.Param state holding the restored arrays
    placed: Placed  # what the placement returned for this step (e.g. the eval setup the params are sharded for)

    @property
    def params(self) -> dict:
        """The model's pure param dict."""
        return nnx.to_pure_dict(self.state)

    def model(self) -> _xvla.XVLA:
        """The model itself (graph + restored params), e.g. for eager use in notebooks and plots."""
        return nnx.merge(self.graphdef, self.state)

    def tokenizer(self, path: str | None = None) -> _tokenizer.Tokenizer:
        """The run's tokenizer (meta["tokenizer"], relative to the workdir), or the one at `path`."""
        path = path or self.meta.get("tokenizer")
        if not path:
            raise ValueError(
                f"checkpoint {self.workdir} (step {self.step}) has no tokenizer in its meta; pass "
                f"tokenizer=PATH (a tokenizer.json or BART vocab.json + merges.txt directory)"
            )
        if not os.path.isabs(path):
            path = os.path.join(self.workdir, path)
        return _tokenizer.Tokenizer(path, self.cfg.text_len)


def placement(mesh: jax.sharding.Mesh | None = None) -> Placement:
    """Params by the default logical rules on `mesh`, or all on the first device when `mesh` is None."""

    def place(cfg, meta, state) -> ParamShardings:
        del cfg, meta
        shapes = nnx.to_pure_dict(state)
        if mesh is None:
            dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
            return ParamShardings(jax.tree.map(lambda _: dev, shapes))
        rules = _sharding.DEFAULT_RULES
        return ParamShardings(_sharding.param_shardings(_sharding.logical_specs(state), shapes, mesh, rules))

    return place


def load(
    path: str,
    step: int | None = None,
    *,
    mesh: jax.sharding.Mesh | None = None,
    place: Placement | None = None,
    dtype: str | None = None,
) -> Loaded:
    """Restore `step` (default: the newest that restores) of the checkpoint at `path` (a workdir, its
    `checkpoints/` or a `checkpoints/<step>` dir).

    Args:
      mesh: place the params by the default logical rules on this mesh (default: the first device).
      place: a custom placement (e.g. `lambda cfg, meta, state: setup` for a training setup); overrides `mesh`.
      dtype: "float32" / "bfloat16" compute dtype (bfloat16 also stores the params in bf16); None: as trained.
    """
    workdir, step = _checkpoint.resolve_workdir(path, step)
    place = place or placement(mesh)
    with _checkpoint.Manager(workdir, read_only=True) as m:
        return _checkpoint.newest_restorable(
            m,
            _checkpoint.select_steps(m, step),
            lambda s: _load_step(m, workdir, s, place, dtype),
            explicit=step is not None,
        )


def _load_step(m: _checkpoint.Manager, workdir: str, step: int, place: Placement, dtype: str | None) -> Loaded:
    meta = m.meta(step)
    if "model" not in meta:
        raise ValueError(f"{m.directory}/{step}/meta has no 'model' config; not an xvla_jax checkpoint")
    cfg = _config.XVLAConfig.from_dict(meta["model"])
    if dtype is not None:
        cfg = cfg.replace(dtype=dtype)
    graphdef, state = nnx.split(_xvla.abstract(cfg), nnx.Param)
    shapes = nnx.to_pure_dict(state)
    placed = place(cfg, meta, state)
    shardings = placed.model_param_shardings
    lora = meta.get("lora") or {}
    if lora.get("adapters_only"):
        adapters, _ = m.restore_as_stored(step)
        pure = _merge_adapters(adapters, lora, workdir)
        _checkpoint.check_shapes(
            _sharding.tree_paths(pure), _sharding.tree_paths(shapes), "merged LoRA params", step, m.directory
        )
        pure = jax.device_put(pure, shardings)
    else:
        m.check_params(step, shapes)  # before reading: a config mismatch is named as such, not taken for damage
        pure, _ = m.restore_as_stored(step, shardings=shardings)
    if cfg.dtype == "bfloat16":
        pure = jax.tree.map(lambda x: x.astype(jnp.bfloat16) if jnp.issubdtype(x.dtype, jnp.floating) else x, pure)
    nnx.replace_by_pure_dict(state, pure)
    return Loaded(workdir=workdir, step=int(step), meta=meta, cfg=cfg, graphdef=graphdef, state=state, placed=placed)


def _merge_adapters(adapters: Any, lora: Mapping[str, Any], workdir: str) -> Any:
    """Adapters-only params → the model's params, over the base checkpoint recorded in `meta["lora"]["base"]`."""
    base = lora.get("base") or {}
    if not base.get("workdir"):
        raise ValueError(f"{workdir}: adapters-only LoRA checkpoint without a recorded base (meta.lora.base)")
    step = base.get("step")
    base_params, _ = _checkpoint.restore_params(base["workdir"], None if step is None or step < 0 else step)
    merged = _lora.merge_adapters(adapters, base_params, rank=int(lora["rank"]), alpha=float(lora["alpha"]))
    return jax.tree.map(np.asarray, merged)
