"""RLDS episodes from TFDS array_record files (no TensorFlow): open, validate, standardize.

One TFDS record = one episode, parsed in one go (`DomainReader._parse`: tfds' numpy conversion for the
low-dimensional features; images stay encoded in the parsed proto and only the frames used are copied out and
decoded; raw-tensor cameras fall back to tfds' per-step decoding). Every
problem raises an error naming the dataset, split, episode, key and expected vs got; bad *data* (empty or
one-step episodes, NaN/Inf with `on_bad_values="skip"`) raises `BadEpisode`, which the pipeline skips and
counts in `COUNTERS` (per process: each grain worker counts its own; `data.stats` records exact totals).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from xvla_jax.actions import rot6d as _rot6d
from xvla_jax.data import config as _config
from xvla_jax.data import malloc as _malloc
from xvla_jax.data import resample as _resample
from xvla_jax.data import standardize as _standardize

COUNTERS: collections.Counter = collections.Counter()  # (domain, reason) -> count, this process only


class BadEpisode(Exception):
    """An episode the pipeline skips (counted): `reason` is 'empty', 'one_step', 'bad_values' or 'static'."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class DataReadError(OSError):
    """An unreadable / truncated array_record file or record."""


@dataclasses.dataclass
class Episode:
    domain: str
    index: int  # position in the split (the id used for sharding and held-out selection)
    t: np.ndarray  # [T] seconds
    traj: np.ndarray  # [T, 20] aligned trajectory (ee6d or zero-padded auto)
    proprio: np.ndarray | None  # [T, 20] from `proprio_key`, or None (= trajectory point 0)
    images: dict[str, Sequence[Any]]  # camera -> T encoded images (bytes; a lazy sequence) or uint8 arrays
    text: str
    frames: np.ndarray  # candidate (moving) frame indices
    num_static: int  # candidate frames dropped as static


def resolve_version_dir(spec: _config.DomainSpec) -> str:
    base = os.path.join(spec.data_dir, spec.tfds_name)
    if spec.version is not None:
        d = os.path.join(base, spec.version)
        if not os.path.isdir(d):
            have = sorted(os.listdir(base)) if os.path.isdir(base) else []
            raise FileNotFoundError(f"dataset {spec.name!r}: no version directory {d} (versions found: {have})")
        return d
    if not os.path.isdir(base):
        raise FileNotFoundError(
            f"dataset {spec.name!r}: no TFDS dataset directory {base} (data_dir={spec.data_dir!r}, "
            f"tfds_name={spec.tfds_name!r})"
        )
    vers = [v for v in os.listdir(base) if re.fullmatch(r"\d+\.\d+\.\d+", v)]
    if not vers:
        raise FileNotFoundError(f"dataset {spec.name!r}: no version directories (x.y.z) under {base}")
    return os.path.join(base, max(vers, key=lambda v: tuple(map(int, v.split(".")))))


def _feature_keys(feat) -> dict:
    return dict(feat.items()) if hasattr(feat, "items") else {}


def _lookup(tree: Any, path: str):
    for part in path.split("/"):
        if not isinstance(tree, dict) or part not in tree:
            return None
        tree = tree[part]
    return tree


class DomainReader:
    """Random access to one domain's episodes of one split; picklable (the source reopens lazily)."""

    def __init__(self, spec: _config.DomainSpec, split: str | None = None):
        self.spec = spec
        self.split = split or spec.split
        _standardize.check_kwargs(spec.standardize, spec.standardize_kwargs, f"domain {spec.name!r}: ")
        _standardize.check_kwargs(*proprio_standardization(spec), f"domain {spec.name!r} proprio: ")
        self._src = None
        self._files: list[str] = []
        self._open()

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_src"] = None
        return d

    @property
    def where(self) -> str:
        return f"dataset {self.spec.name!r} (split {self.split!r})"

    def _open(self):
        import tensorflow_datasets as tfds

        _malloc.tune()  # here, not at import: runs in every grain worker process too

        vdir = resolve_version_dir(self.spec)
        try:
            builder = tfds.builder_from_directory(vdir)
        except Exception as e:
            raise DataReadError(f"{self.where}: cannot read the TFDS metadata in {vdir}: {e}") from e
        if self.split not in builder.info.splits:
            raise KeyError(f"{self.where}: no split {self.split!r} in {vdir}; splits: {sorted(builder.info.splits)}")
        self._validate_features(builder.info.features)
        self._files = [str(p) for p in builder.info.splits[self.split].filepaths]
        self._check_files(list(builder.info.splits[self.split].shard_lengths))
        self._fast = all(self._image_features.values())
        try:
            if self._fast:  # raw records + `_parse`: stacked [T, ...] arrays, ~50x faster than per-step decoding
                from tensorflow_datasets.core import decode, example_parser

                serialized = builder.info.features.get_serialized_info()
                self._parser = example_parser.ExampleParserNp(serialized)
                self._specs = {k: (np.dtype(v.np_dtype), tuple(v.shape)) for k, v in _flatten(serialized).items()}
                self._image_keys = frozenset("steps/observation/" + c for c in self.spec.cameras)
                self._src = builder.as_data_source(self.split, deserialize_method=decode.DeserializeMethod.RAW_BYTES)
            else:  # raw-tensor cameras: tfds' lazy per-step decoding
                self._src = builder.as_data_source(self.split)
            self._len = len(self._src)
        except Exception as e:
            raise DataReadError(
                f"{self.where}: cannot open array_record files {self._files}: {e} (truncated or not "
                f"array_record? tfrecord datasets need `python -m xvla_jax.data.convert`)"
            ) from e

    def _check_files(self, shard_lengths: list[int]) -> None:
        """A truncated array_record file loses its footer: its reader reports fewer records than dataset_info."""
        from array_record.python import array_record_module

        for path, want in zip(self._files, shard_lengths):
            if not os.path.isfile(path):
                raise DataReadError(f"{self.where}: missing array_record file {path}")
            try:
                reader = array_record_module.ArrayRecordReader(path)
                got = reader.num_records()
                reader.close()
            except Exception as e:
                raise DataReadError(
                    f"{self.where}: cannot read array_record file {path}: {e} (truncated or corrupt?)"
                ) from e
            if got != want:
                raise DataReadError(
                    f"{self.where}: array_record file {path} holds {got} records, dataset_info.json "
                    f"expects {want} (file truncated or corrupt? rewrite or re-download it)"
                )

    def _validate_features(self, features):
        s = self.spec
        root = _feature_keys(features)
        if "steps" not in root:
            raise KeyError(f"{self.where}: not an RLDS dataset (no 'steps' feature); top-level keys {sorted(root)}")
        step = _feature_keys(root["steps"].feature)
        obs = _feature_keys(step.get("observation", {}))
        self._image_features = {}
        for cam in s.cameras:
            f = _lookup(obs, cam) if "/" in cam else obs.get(cam)
            if f is None:
                raise KeyError(
                    f"{self.where}: camera key 'observation/{cam}' not found; observation keys are {sorted(obs)}"
                )
            self._image_features[cam] = type(f).__name__ == "Image"
            shape = tuple(f.shape)
            if len(shape) != 3 or shape[-1] != 3 or np.dtype(f.np_dtype) != np.uint8:
                raise ValueError(
                    f"{self.where}: camera 'observation/{cam}' has shape {shape} dtype "
                    f"{np.dtype(f.np_dtype)}, expected [h, w, 3] uint8 RGB"
                )
        want = _standardize.get(s.standardize).raw_dim or s.real_action_dim
        keys = [("action", s.action_key, step)] + ([("proprio", s.proprio_key, obs)] if s.proprio_key else [])
        for what, key, tree in keys:
            f = tree.get(key)
            if f is None:
                where = "" if what == "action" else "observation/"
                raise KeyError(f"{self.where}: {what} key '{where}{key}' not found; available: {sorted(tree)}")
            shape, dt = tuple(f.shape), np.dtype(f.np_dtype)
            if what == "proprio" and _own_proprio(s):  # selected dims / own standardization: checked on read
                if len(shape) != 1 or dt.kind != "f" or (s.proprio_dims and max(s.proprio_dims) >= shape[0]):
                    raise ValueError(
                        f"{self.where}: proprio key {key!r} has shape {shape} dtype {dt}; expected a 1-D float "
                        f"field with more than max(proprio_dims)={max(s.proprio_dims, default=-1)} entries"
                    )
                continue
            if len(shape) != 1 or shape[0] != want or dt.kind != "f":
                raise ValueError(
                    f"{self.where}: {what} key {key!r} has shape {shape} dtype {dt}, expected ({want},) "
                    f"float for standardize={s.standardize!r}"
                )
        if s.language_key not in step and s.language_key not in _feature_keys(root.get("episode_metadata", {})):
            raise KeyError(
                f"{self.where}: language key {s.language_key!r} is neither a step nor an episode_metadata "
                f"field; step keys {sorted(step)}"
            )

    def __len__(self) -> int:
        return self._len

    def _record(self, i: int) -> tuple[dict[str, Any], dict[str, Any]]:
        """-> (flat step fields {"action": [T, d], "observation/image": [T] bytes, ...}, episode_metadata)."""
        if self._src is None:
            self._open()
        try:
            rec = self._src[i]
            if self._fast and not rec:
                raise ValueError("empty record")
            if self._fast:
                return self._parse(rec)
            steps = rec["steps"]
            rows = [steps[j] for j in range(len(steps))]
            flat = {}
            if rows:
                keys = list(_flatten(rows[0]))
                for k in keys:
                    vals = [_lookup(r, k) for r in rows]
                    flat[k] = vals if isinstance(vals[0], (bytes, str)) else np.asarray(vals)
            return flat, rec.get("episode_metadata", {})
        except IndexError:
            raise
        except Exception as e:
            raise DataReadError(
                f"{self.where}: episode {i}: cannot read the record from {self._files}: "
                f"{type(e).__name__}: {e} (file truncated or corrupt?)"
            ) from e

    def _parse(self, rec: bytes) -> tuple[dict[str, Any], dict[str, Any]]:
        """tfds' `ExampleParserNp` for plain features, except that camera images are not copied out.

        The parser copies all T x cameras encoded images (most of a record) into a numpy object array, yet a
        read uses `frames_per_episode` of them: here they stay a sequence over the parsed proto, and indexing
        it copies out one image. Other features get exactly tfds' conversion (`np.array(values, dtype)`,
        reshaped to the spec, `.item()` for scalars); records with ragged (nested variable-length) features
        go through tfds' parser.
        """
        from tensorflow_datasets.proto import tf_example_pb2

        fmap = tf_example_pb2.Example.FromString(rec).features.feature
        if any("/ragged_" in k for k in fmap):
            return self._parse_tfds(rec)
        flat: dict[str, Any] = {}
        meta: dict[str, Any] = {}
        for key, (dtype, shape) in self._specs.items():
            if key not in fmap:
                continue
            feat = fmap[key]
            kind = feat.WhichOneof("kind")
            if kind is None:
                raise AttributeError(f"cannot convert {key!r} from proto to NumPy (no value list)")
            values = getattr(feat, kind).value
            if key in self._image_keys:
                val = values
            else:
                arr = np.array(values, dtype=dtype)
                val = arr.item() if not shape else arr.reshape([-1 if d is None else d for d in shape])
            if key.startswith("steps/"):
                flat[key[len("steps/") :]] = val
            elif key.startswith("episode_metadata/"):
                *parents, leaf = key.split("/")[1:]
                d = meta
                for p in parents:
                    d = d.setdefault(p, {})
                d[leaf] = val
        return flat, meta

    def _parse_tfds(self, rec: bytes) -> tuple[dict[str, Any], dict[str, Any]]:
        """The same through tfds' numpy parser (images copied into object arrays; handles ragged features)."""
        ex = self._parser.parse_example(rec)
        flat: dict[str, Any] = {}

        def walk(d, pre=""):
            for k, v in d.items():
                walk(v, pre + k + "/") if isinstance(v, dict) else flat.__setitem__(pre + k, v)

        walk(ex.get("steps", {}))
        return flat, ex.get("episode_metadata", {})

    def read(self, i: int, *, with_images: bool = True) -> Episode:
        """Episode `i` of the split, validated and standardized; raises BadEpisode for skippable data."""
        s = self.spec
        if not 0 <= i < self._len:
            raise IndexError(f"{self.where}: episode {i} out of range (0..{self._len - 1})")
        flat, meta = self._record(i)
        where = f"{self.where} episode {i}"
        act = self._field(flat, s.action_key, where, "action")
        T = len(act)
        if T < 2:
            raise BadEpisode("empty" if T == 0 else "one_step", f"{where}: {T} step(s); need >= 2")
        raw_prop = self._field(flat, "observation/" + s.proprio_key, where, "proprio") if s.proprio_key else None
        for key, arr in ((s.action_key, act), (s.proprio_key, raw_prop)):
            if arr is not None and not np.all(np.isfinite(arr)):
                bad = np.argwhere(~np.isfinite(arr))[0]
                msg = f"{where}: key {key!r} has NaN/Inf (first at step {bad[0]}, dim {bad[1]}); expected finite values"
                if s.on_bad_values == "error":
                    raise ValueError(msg + " (set on_bad_values='skip' to skip such episodes)")
                raise BadEpisode("bad_values", msg)
        try:
            traj = _standardize.apply(
                s.standardize,
                act,
                s.standardize_kwargs,
                where=f"{where} key {s.action_key!r}: ",
                raw_dim=s.real_action_dim,
            )
            prop = (
                standardize_proprio(s, raw_prop, where=f"{where} key 'observation/{s.proprio_key}': ")
                if raw_prop is not None
                else None
            )
        except _rot6d.LastDimError:
            raise  # a layout mismatch: the config is wrong for this dataset, skipping episodes would hide it
        except ValueError as e:
            if s.on_bad_values == "error":
                raise
            raise BadEpisode("bad_values", str(e)) from e
        if not np.all(np.isfinite(traj)):
            raise BadEpisode("bad_values", f"{where}: standardization produced NaN/Inf")
        t = np.arange(T, dtype=np.float64) / s.control_hz
        frames, num_static = _resample.start_frames(s.action_kind, t, traj, s.qdur, min_future_steps=s.min_future_steps)
        images = {}
        if with_images:
            for cam in s.cameras:
                key = "observation/" + cam
                if key not in flat:
                    raise KeyError(f"{where}: camera key {key!r} missing; step keys {sorted(flat)}")
                images[cam] = flat[key]
                if len(images[cam]) != T:
                    raise ValueError(f"{where}: camera {key!r} has {len(images[cam])} frames, expected {T} (= steps)")
        text = flat.get(s.language_key)
        text = text[0] if text is not None and len(text) else _lookup(meta, s.language_key)
        if isinstance(text, bytes):
            text = text.decode("utf-8")
        return Episode(s.name, i, t, traj, prop, images, str(text or ""), frames, num_static)

    def _field(self, flat, key, where, what) -> np.ndarray:
        if key not in flat:
            raise KeyError(f"{where}: {what} key {key!r} missing; step keys {sorted(flat)}")
        arr = np.asarray(flat[key])
        if arr.dtype.kind != "f":
            raise ValueError(f"{where}: key {key!r} has dtype {arr.dtype}, expected float")
        if arr.ndim != 2:
            raise ValueError(f"{where}: key {key!r} has shape {arr.shape}, expected [steps, dim]")
        return arr.astype(np.float64)


def _flatten(tree, pre=""):
    """Nested dict -> {"steps/observation/image": leaf, ...} (tfds' flat Example keys; no jax/flax here: the
    data tools run without them)."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flatten(v, pre + k + "/"))
        else:
            out[pre + k] = v
    return out


def _own_proprio(spec: _config.DomainSpec) -> bool:
    return bool(spec.proprio_dims) or spec.proprio_standardize is not None


def proprio_standardization(spec: _config.DomainSpec) -> tuple[str, dict]:
    """(name, kwargs) of the standardization of the (selected) proprio: its own, else the action's."""
    if spec.proprio_standardize is not None:
        return spec.proprio_standardize, dict(spec.proprio_standardize_kwargs)
    return spec.standardize, dict(spec.standardize_kwargs)


def standardize_proprio(spec: _config.DomainSpec, raw: np.ndarray, *, where: str = "") -> np.ndarray:
    """Raw `observation/<proprio_key>` values `[..., w]` -> `proprio_dims` selected -> standardized `[..., 20]`.

    Training (episode reads) and closed-loop evaluation (the robot's current state) both call this, so a
    policy sees the same proprio layout it was trained on.
    """
    raw = np.asarray(raw)
    if spec.proprio_dims:
        if raw.ndim == 0 or max(spec.proprio_dims) >= raw.shape[-1]:
            raise ValueError(
                f"{where}proprio_dims={list(spec.proprio_dims)} select from a field of shape "
                f"{raw.shape}; its last dim must exceed {max(spec.proprio_dims)}"
            )
        raw = raw[..., list(spec.proprio_dims)]
    name, kwargs = proprio_standardization(spec)
    # Without a selection or an own standardization, proprio is as wide as the action (the reference layout).
    raw_dim = None if _own_proprio(spec) else spec.real_action_dim
    return _standardize.apply(name, raw, kwargs, where=where, raw_dim=raw_dim)


def split_indices(spec: _config.DomainSpec, num_train_split: int) -> tuple[range, range | None]:
    """(train episode indices in `split`, eval indices in `split` or None when `eval_split` is used)."""
    if spec.eval_split is not None:
        return range(num_train_split), None
    n_eval = math.ceil(spec.eval_fraction * num_train_split) if spec.eval_fraction > 0 else 0
    n_eval = min(n_eval, max(num_train_split - 1, 0))
    return range(num_train_split - n_eval), range(num_train_split - n_eval, num_train_split)
