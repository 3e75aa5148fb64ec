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
    params, meta = checkpoint.restore_params(workdir)    # the stored params item (`loading.load`: a model)

Damage (a truncated or zeroed data file, a missing `meta`/`params` item) surfaces as `CheckpointDamagedError`
naming the step, the directory and what failed. Without an explicit step, `restore_params` and
`Manager.restore_newest` fall back to the newest step that restores completely, with a warning; a damaged step
is never deleted (a resuming trainer moves it to `<workdir>/checkpoints_damaged/` so it can save that step again).
"""

from __future__ import annotations

import functools
import importlib.metadata
import logging
import os
import platform
import shutil
import time
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from xvla_jax import sharding as _sharding
from xvla_jax import xla_compile
from xvla_jax.data import sharded as _sharded

log = logging.getLogger(__name__)

DAMAGED_DIRNAME = "checkpoints_damaged"


def checkpoint_dir(workdir: str) -> str:
    return os.path.join(os.path.abspath(workdir), "checkpoints")


def resolve_workdir(path: str, step: int | None = None) -> tuple[str, int | None]:
    """Accept a workdir, its `checkpoints/` dir, or a step dir `checkpoints/<step>` → (workdir, step)."""
    path = os.path.abspath(os.fspath(path))
    if os.path.isdir(os.path.join(path, "checkpoints")):
        return path, step
    base, parent = os.path.basename(path), os.path.dirname(path)
    if base == "checkpoints" and os.path.isdir(path):
        return parent, step
    if base.isdigit() and os.path.basename(parent) == "checkpoints":
        if step is not None and int(base) != step:
            raise ValueError(f"checkpoint path {path} is step {base} but step={step} was requested")
        return os.path.dirname(parent), int(base)
    raise FileNotFoundError(
        f"no checkpoints under {path!r}: expected <workdir>/checkpoints/<step>/{{params,meta}} "
        f"(written by `python -m xvla_jax.train` or the converter)"
    )


def versions() -> dict[str, str]:
    """Package versions recorded in `meta`."""
    out = {"python": platform.python_version()}
    for pkg in ("xvla_jax", "jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "grain", "numpy"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


class ShapeMismatchError(ValueError):
    """The checkpoint's parameters do not match the model the config builds."""


def check_shapes(saved: Mapping[str, Any], target: Mapping[str, Any], what: str, step: int, directory: str) -> None:
    """Raises `ShapeMismatchError` listing every differing, missing and extra parameter of the flat
    `{path: array or metadata with .shape}` maps `saved` (the checkpoint's) and `target` (the model's)."""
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
        lines.append(
            "Use the config the checkpoint was trained with (its meta.model), or a fine-tuning init that "
            "maps the changed parameters (config.init)."
        )
        raise ShapeMismatchError("\n".join(lines))


class CheckpointDamagedError(ValueError):
    """A checkpoint step exists but cannot be read back (truncated/zeroed files, a missing item)."""

    def __init__(self, directory: str, step: int, reason: str):
        self.directory, self.step, self.reason = directory, int(step), reason
        super().__init__(f"checkpoint step {step} in {directory} cannot be restored: {reason}")


def _short_reason(e: BaseException) -> str:
    """One line for an Orbax / TensorStore / JSON error (TensorStore appends a many-line spec dump)."""
    msg = str(e).split("See full TensorStore details")[0].strip().rstrip(".")
    msg = " ".join(msg.split())
    if len(msg) > 300:
        msg = msg[:300] + "..."
    return f"{type(e).__name__}: {msg}" if type(e) is not Exception else msg


def _leaf_checksum(x):
    dt = np.dtype(x.dtype)
    bits = {1: jnp.uint8, 2: jnp.uint16, 4: jnp.uint32}[dt.itemsize]
    u = x.astype(bits) if dt.kind in "ub" else jax.lax.bitcast_convert_type(x, bits)
    return jnp.sum(u.astype(jnp.uint32), dtype=jnp.uint32)  # wraps mod 2**32; changes that cancel out are rare


@functools.cache
def _checksum_fn():
    # built on first use, once the backend is set up (xla_compile.jit resolves its options when called)
    return xla_compile.jit(lambda flat: {k: _leaf_checksum(v) for k, v in flat.items()})


def _summable(x) -> bool:
    try:
        return np.dtype(x.dtype).itemsize in (1, 2, 4)  # 8-byte leaves (x64 off) and typed PRNG keys: skipped
    except TypeError:
        return False


def checksums(params: Any) -> dict[str, int]:
    """`{path: uint32 sum of the bit patterns}` of every param leaf, computed where the arrays live (a collective).

    Saved in `meta`: a zeroed block inside compressed data can decode without any error to different numbers;
    restores compare these and report such a step as damaged instead of training or serving on it.
    """
    flat = {k: v for k, v in _sharding.tree_paths(params).items() if _summable(v)}
    return {k: int(v) for k, v in jax.device_get(_checksum_fn()(flat)).items()}


def verify_checksums(directory: str, step: int, tree: Any, meta: Mapping[str, Any], item: str = "params") -> None:
    """Raises `CheckpointDamagedError` when a restored item differs from the checksums saved in `meta`."""
    want = meta.get(f"{item}_checksums")
    if not want:  # written before checksums existed, or by another tool
        return
    got = checksums(tree)
    bad = sorted(k for k in want if got.get(k) != want[k])
    if bad:
        raise CheckpointDamagedError(
            directory,
            step,
            f"{item} {bad[:5]}{' ...' if len(bad) > 5 else ''} do not "
            f"match the checksums saved with them (data files corrupted)",
        )


def _public_meta(meta: dict) -> dict:
    return {k: v for k, v in meta.items() if k not in ("params_checksums", "train_state_checksums")}


def _default_sharding():
    return jax.sharding.SingleDeviceSharding(jax.local_devices()[0])


class Manager:
    """Thin wrapper over `ocp.CheckpointManager` with the four items; keep last `keep` + every `keep_period`."""

    def __init__(
        self,
        workdir: str,
        *,
        keep: int | None = 3,
        keep_period: int | None = None,
        async_save: bool = True,
        read_only: bool = False,
    ):
        self.directory = checkpoint_dir(workdir)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, keep_period=keep_period, enable_async_checkpointing=async_save, create=not read_only
        )
        handlers = {
            "params": ocp.StandardCheckpointHandler(),
            "train_state": ocp.StandardCheckpointHandler(),
            "data": ocp.JsonCheckpointHandler(),
            "meta": ocp.JsonCheckpointHandler(),
        }
        self._m = ocp.CheckpointManager(self.directory, item_handlers=handlers, options=options)

    # -- queries --
    def latest_step(self) -> int | None:
        return self._m.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._m.all_steps())

    def _reading(self, step: int, items: tuple[str, ...], fn):
        """`fn()`, with a missing item or any read failure turned into `CheckpointDamagedError` for `step`."""
        for item in items:
            if not os.path.isdir(os.path.join(self.directory, str(step), item)):
                raise CheckpointDamagedError(self.directory, step, f"item {item!r} is missing")
        try:
            return fn()
        except (ShapeMismatchError, CheckpointDamagedError):
            raise
        except Exception as e:  # Orbax, TensorStore and json raise many types (TensorStore: plain Exception)
            raise CheckpointDamagedError(self.directory, step, f"reading {'/'.join(items)}: {_short_reason(e)}") from e

    def data_state(self, step: int) -> dict | None:
        """The saved data item (see `data.sharded.checkpoint_state`), None if the step has none."""
        if not os.path.isdir(os.path.join(self.directory, str(step), "data")):
            return None
        return self._reading(
            step,
            ("data",),
            lambda: dict(self._m.restore(step, args=ocp.args.Composite(data=ocp.args.JsonRestore())).data),
        )

    def raw_meta(self, step: int) -> dict:
        """The saved meta dict, including the params checksums `meta` leaves out."""
        return self._reading(
            step,
            ("meta",),
            lambda: dict(self._m.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta),
        )

    def meta(self, step: int) -> dict:
        return _public_meta(self.raw_meta(step))

    def item_metadata(self, step: int, item: str = "params") -> Any:
        """The saved `params` / `train_state` tree with metadata leaves (`.shape`, `.dtype`) instead of arrays."""

        def read():
            md = self._m.item_metadata(step)
            tree = md[item] if isinstance(md, Mapping) or hasattr(md, "__getitem__") else getattr(md, item)
            if tree is None:
                raise ValueError(f"no {item} metadata")
            return getattr(tree, "tree", tree)

        return self._reading(step, (item,), read)

    def param_metadata(self, step: int) -> dict[str, Any]:
        """Flat `{path: metadata with .shape/.dtype}` of the saved params."""
        return _sharding.tree_paths(self.item_metadata(step))

    # -- save --
    def save(
        self,
        step: int,
        *,
        params: Any,
        train_state: Any | None = None,
        data_iter: Any | None = None,
        meta: Mapping[str, Any],
        force: bool = True,
    ) -> bool:
        """Starts an async save of `step` (returns once the arrays are copied to host); a collective."""
        meta = dict(meta, step=int(step), params_checksums=checksums(params))
        if train_state is not None:
            meta["train_state_checksums"] = checksums(train_state)
        items = {"params": ocp.args.StandardSave(params), "meta": ocp.args.JsonSave(meta)}
        if train_state is not None:
            items["train_state"] = ocp.args.StandardSave(train_state)
        if data_iter is not None:
            # Taken now, in the caller's thread: a background save cannot see later iterator advances.
            items["data"] = ocp.args.JsonSave(_sharded.checkpoint_state(data_iter))
        return self._m.save(int(step), args=ocp.args.Composite(**items), force=force)

    # -- restore --
    def check_params(self, step: int, abstract_params: Any) -> None:
        """Raises `ShapeMismatchError` listing every parameter whose saved shape differs from the target."""
        check_shapes(self.param_metadata(step), _sharding.tree_paths(abstract_params), "params", step, self.directory)

    def restore(
        self, step: int, *, abstract_params: Any, abstract_train_state: Any | None = None, data_iter: Any | None = None
    ) -> tuple[Any, Any, dict]:
        """(params, train_state or None, meta) restored into the targets' shardings; `data_iter` in place."""
        self.check_params(step, abstract_params)
        items = {"params": ocp.args.StandardRestore(abstract_params), "meta": ocp.args.JsonRestore()}
        if abstract_train_state is not None:
            items["train_state"] = ocp.args.StandardRestore(abstract_train_state)
        if data_iter is not None:
            items["data"] = ocp.args.JsonRestore()  # a step without it is reported as damaged by `_reading`
        out = self._reading(step, tuple(items), lambda: self._m.restore(int(step), args=ocp.args.Composite(**items)))
        meta = dict(out.meta)
        verify_checksums(self.directory, step, out.params, meta)
        if abstract_train_state is not None:
            verify_checksums(self.directory, step, out.train_state, meta, item="train_state")
        if data_iter is not None:
            _sharded.restore_state(data_iter, dict(out.data), where=f"checkpoint step {step} in {self.directory}")
        ts = out.train_state if abstract_train_state is not None else None
        return out.params, ts, _public_meta(meta)

    def restore_as_stored(self, step: int, item: str = "params", shardings: Any = None) -> tuple[Any, dict]:
        """(the `params` / `train_state` item in its saved structure, shapes and dtypes, meta); checksums verified.

        For what has no target tree yet (an adapters-only LoRA step, a checkpoint of unknown config).
        `shardings`: a tree matching the stored item, one Sharding for every leaf, or None (the first local device).
        """
        meta = self.raw_meta(step)
        md = self.item_metadata(step, item)
        if shardings is None or isinstance(shardings, jax.sharding.Sharding):
            sh = shardings if isinstance(shardings, jax.sharding.Sharding) else _default_sharding()
            shardings = jax.tree.map(lambda _: sh, md)
        abstract = jax.tree.map(
            lambda x, s: jax.ShapeDtypeStruct(tuple(x.shape), np.dtype(x.dtype), sharding=s), md, shardings
        )
        args = ocp.args.Composite(**{item: ocp.args.StandardRestore(abstract)})
        tree = self._reading(step, (item,), lambda: self._m.restore(step, args=args)[item])
        verify_checksums(self.directory, step, tree, meta, item=item)
        return tree, _public_meta(meta)

    def restore_newest(
        self, *, abstract_params: Any, abstract_train_state: Any | None = None, data_iter: Any | None = None
    ) -> tuple[int, Any, Any, dict, list[CheckpointDamagedError]]:
        """`restore` of the newest step that restores completely: (step, params, train_state, meta, damaged).

        `damaged` lists the newer steps that failed (each error names its step and why), newest first; they are
        left in place (see `set_aside`). Raises `CheckpointDamagedError` when no step restores, and
        `ShapeMismatchError` at once (a config mismatch, not damage).
        """
        damaged: list[CheckpointDamagedError] = []
        for step in sorted(self.all_steps(), reverse=True):
            try:
                params, ts, meta = self.restore(
                    step,
                    abstract_params=abstract_params,
                    abstract_train_state=abstract_train_state,
                    data_iter=data_iter,
                )
            except CheckpointDamagedError as e:
                damaged.append(e)
                continue
            return step, params, ts, meta, damaged
        raise CheckpointDamagedError(
            self.directory,
            damaged[0].step if damaged else -1,
            "no step restores: " + "; ".join(f"step {e.step}: {e.reason}" for e in damaged),
        )

    def set_aside(self, steps: list[int]) -> list[str]:
        """Moves damaged `steps` to `<workdir>/checkpoints_damaged/` (kept for inspection, out of the way of new
        saves of the same step numbers); returns the new paths. Call on process 0 only."""
        out = []
        dest_root = os.path.join(os.path.dirname(self.directory), DAMAGED_DIRNAME)
        os.makedirs(dest_root, exist_ok=True)
        for step in steps:
            src = os.path.join(self.directory, str(step))
            dst = os.path.join(dest_root, str(step))
            n = 1
            while os.path.exists(dst):
                dst = os.path.join(dest_root, f"{step}.{n}")
                n += 1
            shutil.move(src, dst)
            out.append(dst)
        self._m.reload()
        return out

    def reload(self) -> None:
        """Re-read the step list from disk (after another process changed it)."""
        self._m.reload()

    def close(self) -> None:
        self._m.wait_until_finished()
        self._m.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def latest_step(workdir: str, *, attempts: int = 5) -> int | None:
    """Newest complete checkpoint step under `<workdir>/checkpoints`, or None.

    Safe beside a run that is writing the workdir: when that run deletes an old step (`keep`) between Orbax's
    listing of the step directories and its reading of one, the listing is retried (`attempts` times in all).
    """
    if not os.path.isdir(checkpoint_dir(workdir)):
        return None
    for attempt in range(attempts):
        try:
            with Manager(workdir, read_only=True) as m:
                return m.latest_step()
        except FileNotFoundError:
            if attempt == attempts - 1:
                raise
            time.sleep(0.05 * (attempt + 1))
    return None


def save_inference(workdir: str, step: int, params: Any, meta: Mapping[str, Any]) -> None:
    """Write a params + meta checkpoint (converter output, exported LoRA merges); blocks until written."""
    with Manager(workdir, keep=None, async_save=False) as m:
        m.save(step, params=params, meta=meta)


def select_steps(m: Manager, step: int | None = None) -> list[int]:
    """The steps to try, newest first: `[step]` when one is asked for, else every complete step.

    Raises `FileNotFoundError` naming the directory when there is none, or when `step` is not among them
    (listing the steps there are).
    """
    steps = sorted(m.all_steps(), reverse=True)
    if not steps:
        raise FileNotFoundError(f"no complete checkpoint in {m.directory}")
    if step is None:
        return steps
    if step not in steps:
        raise FileNotFoundError(f"checkpoint step {step} not in {m.directory}; available: {sorted(steps)}")
    return [step]


def restore_params(workdir: str, step: int | None = None, *, shardings: Any = None) -> tuple[Any, dict]:
    """(the `params` item as stored, meta) of `step` (default: the newest step that restores). No optimizer or
    data state; an adapters-only LoRA step holds adapters, which `xvla_jax.loading` merges into model params.

    `shardings`: a tree of `jax.sharding.Sharding` matching the params (e.g. from the target mesh), or one
    Sharding for every leaf; default: the first local device. Without `step`, a damaged newer step is skipped with
    a warning; with `step`, damage raises `CheckpointDamagedError` naming the steps that do restore.
    """
    if not os.path.isdir(checkpoint_dir(workdir)):
        raise FileNotFoundError(f"no checkpoints under {checkpoint_dir(workdir)}")
    with Manager(workdir, read_only=True) as m:
        return newest_restorable(
            m, select_steps(m, step), lambda s: m.restore_as_stored(s, shardings=shardings), explicit=step is not None
        )


def newest_restorable(m: Manager, candidates: list[int], load, *, explicit: bool):
    """`load(step)` for the first candidate that is not damaged (warning about the others).

    With `explicit` (the user named the step) damage is an error that lists the steps that do restore.
    """
    errors = []
    for s in candidates:
        try:
            return load(s)
        except CheckpointDamagedError as e:
            if explicit:
                raise damaged_step_error(m, e) from e
            errors.append(e)
            others = [c for c in candidates if c < s]
            log.warning(
                "%s; %s (the damaged step is left in place)",
                e,
                f"falling back to step {others[0]}" if others else "no older step to fall back to",
            )
    raise CheckpointDamagedError(
        m.directory, errors[0].step, "no step restores: " + "; ".join(f"step {e.step}: {e.reason}" for e in errors)
    )


def intact_steps(m: Manager, exclude: int | None = None) -> list[int]:
    """Steps (newest first) whose meta and params restore completely (reads each one's params on this host)."""
    ok = []
    for s in sorted(m.all_steps(), reverse=True):
        if s == exclude:
            continue
        try:
            m.meta(s)
            m.restore_as_stored(s)
        except CheckpointDamagedError:
            continue
        ok.append(s)
    return ok


def damaged_step_error(m: Manager, e: CheckpointDamagedError) -> CheckpointDamagedError:
    """`e` with the intact steps and the `--step` to use appended (for a step the user asked for)."""
    ok = intact_steps(m, exclude=e.step)
    hint = f"intact steps: {ok}; pass --step {ok[0]}" if ok else "no other step restores"
    return CheckpointDamagedError(e.directory, e.step, f"{e.reason} ({hint})")
