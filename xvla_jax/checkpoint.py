"""Orbax checkpoints: `<workdir>/checkpoints/<step>/{params, train_state, data, meta}` (the team contract).

- `params`: StandardSave of the model's pure param dict (what eval, serving and fine-tuning restore).
- `train_state`: StandardSave of `{"step", "rng", "opt_state", ...}` (resume only).
- `data`: JsonSave of the data iterator state of *all* processes (`data.sharded.checkpoint_state`): every data
  shard's Grain state, gathered and written by process 0, so a run resumes on another process count.
- `meta`: JsonSave dict (model config, data config, domains, tokenizer path, versions, step, source).

Saves are async (the device→host copy happens before `save` returns; the write continues in the background)
and atomic (Orbax writes a temporary directory and renames it when complete, so an interrupted save never
shadows the last good step). Restores always go through abstract targets carrying shardings, so a checkpoint
written on one mesh restores onto another mesh or device count.

    mgr = checkpoint.Manager(workdir, keep=3, keep_period=1000)
    mgr.save(step, params=p, train_state=ts, data_iter=it, meta=m)
    params, ts, meta = mgr.restore(step, abstract_params=ap, abstract_train_state=ats, data_iter=it)
    params, meta = checkpoint.restore_params(workdir)                    # eval / serving / fine-tuning
"""

from __future__ import annotations

import os
import platform
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from xvla_jax import sharding as _sharding

ITEMS = ("params", "train_state", "data", "meta")


def checkpoint_dir(workdir: str) -> str:
    return os.path.join(os.path.abspath(workdir), "checkpoints")


def versions() -> dict[str, str]:
    """Package versions recorded in `meta`."""
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("xvla_jax", "jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "grain", "numpy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


class ShapeMismatchError(ValueError):
    """The checkpoint's parameters do not match the model the config builds."""


def _shape_report(saved: Mapping[str, Any], target: Mapping[str, Any], what: str, step: int, directory: str) -> None:
    mism = []
    for k in sorted(set(saved) & set(target)):
        a, b = tuple(saved[k].shape), tuple(target[k].shape)
        if a != b:
            mism.append(f"  {k}: checkpoint {a} vs config {b}")
    missing = sorted(set(target) - set(saved))
    extra = sorted(set(saved) - set(target))
    if mism or missing or extra:
        lines = [f"{what} of checkpoint step {step} in {directory} does not match the model built from the config:"]
        if mism:
            lines += [f"{len(mism)} parameter(s) with different shapes:"] + mism
        if missing:
            lines += [f"{len(missing)} parameter(s) missing from the checkpoint: {missing[:20]}"]
        if extra:
            lines += [f"{len(extra)} parameter(s) in the checkpoint but not in the model: {extra[:20]}"]
        lines.append("Use the config the checkpoint was trained with (its meta.model), or a fine-tuning init that "
                     "maps the changed parameters (config.init).")
        raise ShapeMismatchError("\n".join(lines))


def _flat_shapes(tree) -> dict[str, Any]:
    return _sharding.tree_paths(tree)


class Manager:
    """Thin wrapper over `ocp.CheckpointManager` with the four items; keep last `keep` + every `keep_period`."""

    def __init__(self, workdir: str, *, keep: int | None = 3, keep_period: int | None = None,
                 async_save: bool = True, read_only: bool = False):
        self.directory = checkpoint_dir(workdir)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, keep_period=keep_period, enable_async_checkpointing=async_save, create=not read_only)
        handlers = {"params": ocp.StandardCheckpointHandler(), "train_state": ocp.StandardCheckpointHandler(),
                    "data": ocp.JsonCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()}
        self._m = ocp.CheckpointManager(self.directory, item_handlers=handlers, options=options)

    # -- queries --
    def latest_step(self) -> int | None:
        return self._m.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._m.all_steps())

    def data_state(self, step: int) -> dict | None:
        """The saved data item (see `data.sharded.checkpoint_state`), None if the step has none."""
        if not os.path.isdir(os.path.join(self.directory, str(step), "data")):
            return None
        return dict(self._m.restore(step, args=ocp.args.Composite(data=ocp.args.JsonRestore())).data)

    def meta(self, step: int) -> dict:
        return dict(self._m.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta)

    def param_metadata(self, step: int) -> dict[str, Any]:
        """Flat `{path: metadata with .shape/.dtype}` of the saved params."""
        md = self._m.item_metadata(step)
        tree = md["params"] if isinstance(md, Mapping) or hasattr(md, "__getitem__") else md.params
        tree = getattr(tree, "tree", tree)
        return _flat_shapes(tree)

    # -- save --
    def save(self, step: int, *, params: Any, train_state: Any | None = None, data_iter: Any | None = None,
             meta: Mapping[str, Any], force: bool = True) -> bool:
        """Starts an async save of `step` (returns once the arrays are copied to host); a collective."""
        from xvla_jax.data import sharded as _sharded

        items = {"params": ocp.args.StandardSave(params), "meta": ocp.args.JsonSave(dict(meta, step=int(step)))}
        if train_state is not None:
            items["train_state"] = ocp.args.StandardSave(train_state)
        if data_iter is not None:
            # Taken now, in the caller's thread: a background save cannot see later iterator advances.
            items["data"] = ocp.args.JsonSave(_sharded.checkpoint_state(data_iter))
        return self._m.save(int(step), args=ocp.args.Composite(**items), force=force)

    # -- restore --
    def check_params(self, step: int, abstract_params: Any) -> None:
        """Raises `ShapeMismatchError` listing every parameter whose saved shape differs from the target."""
        _shape_report(self.param_metadata(step), _flat_shapes(abstract_params), "params", step, self.directory)

    def restore(self, step: int, *, abstract_params: Any, abstract_train_state: Any | None = None,
                data_iter: Any | None = None) -> tuple[Any, Any, dict]:
        """(params, train_state or None, meta) restored into the targets' shardings; `data_iter` in place."""
        from xvla_jax.data import sharded as _sharded

        self.check_params(step, abstract_params)
        items = {"params": ocp.args.StandardRestore(abstract_params), "meta": ocp.args.JsonRestore()}
        if abstract_train_state is not None:
            items["train_state"] = ocp.args.StandardRestore(abstract_train_state)
        if data_iter is not None:
            if not os.path.isdir(os.path.join(self.directory, str(step), "data")):
                raise FileNotFoundError(f"checkpoint step {step} in {self.directory} has no data iterator state")
            items["data"] = ocp.args.JsonRestore()
        out = self._m.restore(int(step), args=ocp.args.Composite(**items))
        if data_iter is not None:
            _sharded.restore_state(data_iter, dict(out.data), where=f"checkpoint step {step} in {self.directory}")
        ts = out.train_state if abstract_train_state is not None else None
        return out.params, ts, dict(out.meta)

    def wait(self) -> None:
        self._m.wait_until_finished()

    def close(self) -> None:
        self._m.wait_until_finished()
        self._m.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def latest_step(workdir: str) -> int | None:
    """Newest complete checkpoint step under `<workdir>/checkpoints`, or None."""
    if not os.path.isdir(checkpoint_dir(workdir)):
        return None
    with Manager(workdir, read_only=True) as m:
        return m.latest_step()


def save_inference(workdir: str, step: int, params: Any, meta: Mapping[str, Any]) -> None:
    """Write a params + meta checkpoint (converter output, exported LoRA merges); blocks until written."""
    with Manager(workdir, keep=None, async_save=False) as m:
        m.save(step, params=params, meta=meta)


def _default_sharding():
    return jax.sharding.SingleDeviceSharding(jax.local_devices()[0])


def restore_params(workdir: str, step: int | None = None, *, shardings: Any = None) -> tuple[Any, dict]:
    """(pure param dict, meta) of `step` (default: latest). No optimizer or data state is read.

    `shardings`: a tree of `jax.sharding.Sharding` matching the params (e.g. from the target mesh), or one
    Sharding for every leaf; default: the first local device.
    """
    if not os.path.isdir(checkpoint_dir(workdir)):
        raise FileNotFoundError(f"no checkpoints under {checkpoint_dir(workdir)}")
    with Manager(workdir, read_only=True) as m:
        if step is None:
            step = m.latest_step()
            if step is None:
                raise FileNotFoundError(f"no complete checkpoint in {m.directory}")
        elif step not in m.all_steps():
            raise FileNotFoundError(f"checkpoint step {step} not in {m.directory}; available: {m.all_steps()}")
        meta = m.meta(step)
        adapters_only = bool((meta.get("lora") or {}).get("adapters_only"))
        target = shardings
        if adapters_only or shardings is None or isinstance(shardings, jax.sharding.Sharding):
            sh = shardings if isinstance(shardings, jax.sharding.Sharding) else _default_sharding()
            md = m._m.item_metadata(step)["params"]
            md = getattr(md, "tree", md)
            shardings = jax.tree.map(lambda _: sh, md)
        else:
            md = m._m.item_metadata(step)["params"]
            md = getattr(md, "tree", md)
        abstract = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(tuple(x.shape), np.dtype(x.dtype), sharding=s),
                                md, shardings)
        out = m._m.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore(abstract)))
        params = out.params
    if adapters_only:
        from xvla_jax.training import lora as _lora

        params = _lora.merge_from_checkpoint(params, meta, workdir)
        if target is not None:
            params = jax.device_put(params, target)
    return params, meta
