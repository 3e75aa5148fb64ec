"""LeRobot datasets (format v2.1 and v3.0) from a local directory, with pyarrow + PyAV (no torch, no lerobot).

A `DomainSpec(format="lerobot")` names the dataset root `data_dir/tfds_name` and LeRobot feature names as keys:
`main_camera="observation.images.top"`, `action_key="action"`, `proprio_key="observation.state"`. Language is a
string column named `language_key` if the data has one, else the task of the episode's first frame (the task
table). `version` (optional) must equal `codebase_version`; `control_hz` must equal `fps`.

The layout (huggingface/lerobot `src/lerobot/datasets/utils.py`, `dataset_metadata.py`, `dataset_writer.py`):
  meta/info.json   codebase_version, fps, features {name: {dtype, shape}}, chunks_size, data_path, video_path,
                   splits {"train": "0:N"}
  v2.1  meta/episodes.jsonl {episode_index, tasks, length}, meta/tasks.jsonl {task_index, task}; one Parquet and
        one MP4 per camera per episode: data_path `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`
        (episode_chunk = episode_index // chunks_size); a frame is shown at its `timestamp` in its episode's video.
  v3.0  meta/episodes/chunk-*/file-*.parquet rows {episode_index, tasks, length, dataset_from_index,
        dataset_to_index, data/chunk_index, data/file_index, videos/<key>/{chunk_index, file_index,
        from_timestamp, to_timestamp}}, meta/tasks.parquet (task strings as the index, column task_index);
        many episodes per Parquet file (rows selected by `episode_index`) and per MP4 file: a frame is shown at
        `from_timestamp + timestamp` in its file.
Data rows hold the feature columns plus timestamp, frame_index, episode_index, index, task_index. Cameras are
`video` features (decoded lazily by `data.video`, only the frames samples use) or `image` features (PNG/JPEG
bytes in the Parquet row, decoded like RLDS images). Episodes are `rlds.Episode`s, so sampling, resampling,
mixing, resume and sharding are the RLDS pipeline's; bad data raises `rlds.BadEpisode` (skipped and counted).
"""

from __future__ import annotations

import collections
import glob
import json
import os
import re
from typing import Any

import numpy as np

from xvla_jax.actions import rot6d as _rot6d
from xvla_jax.data import config as _config
from xvla_jax.data import resample as _resample
from xvla_jax.data import rlds as _rlds
from xvla_jax.data import standardize as _standardize
from xvla_jax.data import video as _video

VERSIONS = ("v2.1", "v3.0")
_CAMERA_DTYPES = ("video", "image")


def _pq():
    try:
        import pyarrow.parquet as pq
    except ImportError as e:
        raise ImportError("LeRobot datasets need pyarrow: pip install 'xvla_jax[lerobot]' (pyarrow + av)") from e
    return pq


def root_dir(spec: _config.DomainSpec) -> str:
    return os.path.join(spec.data_dir, spec.tfds_name) if spec.tfds_name else spec.data_dir


def _read_jsonl(path: str) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


class Meta:
    """meta/ of one dataset: info, the episode table {episode_index: row} and the task table {task_index: task}."""

    def __init__(self, root: str):
        self.root = root
        info_path = os.path.join(root, "meta", "info.json")
        if not os.path.isfile(info_path):
            raise FileNotFoundError(f"{root}: no meta/info.json; not a LeRobot dataset directory")
        with open(info_path) as f:
            self.info = json.load(f)
        self.version = self.info.get("codebase_version")
        if self.version not in VERSIONS:
            raise ValueError(f"{info_path}: codebase_version={self.version!r}; this reader supports {VERSIONS}")
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict] = self.info["features"]
        self.chunks_size = int(self.info.get("chunks_size", 1000))
        self.episodes, self.tasks = self._episodes(), self._tasks()

    def _episodes(self) -> dict[int, dict]:
        if self.version == "v2.1":
            rows = _read_jsonl(os.path.join(self.root, "meta", "episodes.jsonl"))
        else:
            files = sorted(glob.glob(os.path.join(self.root, "meta", "episodes", "chunk-*", "file-*.parquet")))
            if not files:
                raise FileNotFoundError(f"{self.root}: no meta/episodes/chunk-*/file-*.parquet (v3.0 episode table)")
            rows = []
            for f in files:
                t = _pq().read_table(f)
                rows += t.select([c for c in t.column_names if not c.startswith("stats/")]).to_pylist()
        return {int(r["episode_index"]): r for r in rows}

    def _tasks(self) -> dict[int, str]:
        if self.version == "v2.1":
            path = os.path.join(self.root, "meta", "tasks.jsonl")
            return {int(r["task_index"]): r["task"] for r in _read_jsonl(path)} if os.path.isfile(path) else {}
        path = os.path.join(self.root, "meta", "tasks.parquet")
        if not os.path.isfile(path):
            return {}
        t = _pq().read_table(path)
        # pandas writes the task strings as its index: a column named "task" (or "__index_level_0__")
        name = next((c for c in ("task", "__index_level_0__") if c in t.column_names), None)
        if name is None:
            raise KeyError(f"{path}: no 'task' column; columns {t.column_names}")
        return dict(zip(t.column("task_index").to_pylist(), t.column(name).to_pylist()))

    def split_episodes(self, split: str) -> list[int]:
        splits = self.info.get("splits") or {"train": f"0:{len(self.episodes)}"}
        if split not in splits:
            raise KeyError(f"{self.root}: no split {split!r} in meta/info.json; splits: {sorted(splits)}")
        m = re.fullmatch(r"(\d+):(\d+)", str(splits[split]))
        if m is None:
            raise ValueError(f"{self.root}: split {split!r} = {splits[split]!r}; expected 'start:stop'")
        return [e for e in range(int(m[1]), int(m[2])) if e in self.episodes]

    def data_file(self, ep: int) -> str:
        row = self.episodes[ep]
        if self.version == "v2.1":
            rel = self.info["data_path"].format(episode_chunk=ep // self.chunks_size, episode_index=ep)
        else:
            rel = self.info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        return os.path.join(self.root, rel)

    def video_file(self, ep: int, key: str) -> tuple[str, float]:
        """(path, time of the episode's first frame in that file)."""
        row = self.episodes[ep]
        if self.version == "v2.1":
            rel = self.info["video_path"].format(episode_chunk=ep // self.chunks_size, video_key=key, episode_index=ep)
            return os.path.join(self.root, rel), 0.0
        rel = self.info["video_path"].format(
            video_key=key, chunk_index=row[f"videos/{key}/chunk_index"], file_index=row[f"videos/{key}/file_index"]
        )
        return os.path.join(self.root, rel), float(row[f"videos/{key}/from_timestamp"])

    def rows(self, ep: int, columns: list[str], cache: collections.OrderedDict, where: str) -> dict[str, Any]:
        """Episode `ep`'s columns in frame order (v3.0 files hold many episodes: select by episode_index).

        `cache` keeps the last two tables read (v3.0 files run to 100 MB; episodes are read file by file).
        """
        path = self.data_file(ep)
        wanted = sorted({*columns, "episode_index", "frame_index"} & set(self.features) | set(columns))
        key = (path, tuple(wanted))  # only the columns read: image columns stay on disk for stats
        table = cache.get(key)
        if table is None:
            if not os.path.isfile(path):
                raise _rlds.DataReadError(f"{where}: episode {ep}: missing data file {path}")
            try:
                schema = _pq().read_schema(path)
                missing = [c for c in columns if c not in schema.names]
                if missing:
                    raise KeyError(f"{where}: {path} lacks columns {missing}; columns {schema.names}")
                table = _pq().read_table(path, columns=[c for c in wanted if c in schema.names])
            except KeyError:
                raise
            except Exception as e:
                raise _rlds.DataReadError(f"{where}: cannot read {path}: {e} (truncated or corrupt?)") from e
            cache[key] = table
            while len(cache) > 2:
                cache.popitem(last=False)
        cache.move_to_end(key)
        if self.version == "v3.0":
            import pyarrow.compute as pc

            table = table.filter(pc.equal(table.column("episode_index"), ep))
        if "frame_index" in table.column_names:
            order = np.argsort(np.asarray(table.column("frame_index")), kind="stable")
            if not np.array_equal(order, np.arange(len(order))):
                table = table.take(order)
        return {c: table.column(c) for c in columns}

    def data_files(self) -> list[str]:
        return sorted({self.data_file(e) for e in self.episodes})


class DomainReader:
    """Random access to one LeRobot domain's episodes of one split (the `rlds.DomainReader` interface)."""

    def __init__(self, spec: _config.DomainSpec, split: str | None = None):
        self.spec, self.split = spec, split or spec.split
        _standardize.check_kwargs(spec.standardize, spec.standardize_kwargs, f"domain {spec.name!r}: ")
        _standardize.check_kwargs(*_rlds.proprio_standardization(spec), f"domain {spec.name!r} proprio: ")
        self.meta = Meta(root_dir(spec))
        if spec.version is not None and spec.version != self.meta.version:
            raise ValueError(f"{self.where}: version={spec.version!r} but the dataset is {self.meta.version!r}")
        if abs(spec.control_hz - self.meta.fps) > 1e-6:
            raise ValueError(
                f"{self.where}: control_hz={spec.control_hz} but meta/info.json has fps={self.meta.fps}; "
                f"set control_hz={self.meta.fps:g} in the domain"
            )
        self._validate_features()
        self._ids = self.meta.split_episodes(self.split)
        self._table_cache: collections.OrderedDict = collections.OrderedDict()  # data file -> pyarrow table

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_table_cache"] = collections.OrderedDict()
        return d

    @property
    def where(self) -> str:
        return f"dataset {self.spec.name!r} (LeRobot {root_dir(self.spec)}, split {self.split!r})"

    def __len__(self) -> int:
        return len(self._ids)

    def episode_index(self, i: int) -> int:
        """LeRobot `episode_index` of position `i` of the split."""
        return self._ids[i]

    def _validate_features(self):
        s, feats = self.spec, self.meta.features
        for cam in s.cameras:
            f = feats.get(cam)
            if f is None or f.get("dtype") not in _CAMERA_DTYPES:
                have = sorted(k for k, v in feats.items() if v.get("dtype") in _CAMERA_DTYPES)
                raise KeyError(f"{self.where}: camera {cam!r} is not a video/image feature; camera features: {have}")
        want = _standardize.get(s.standardize).raw_dim or s.real_action_dim
        for what, key in (("action", s.action_key), ("proprio", s.proprio_key)):
            if key is None:
                continue
            f = feats.get(key)
            if f is None:
                raise KeyError(f"{self.where}: {what} feature {key!r} not in meta/info.json; features {sorted(feats)}")
            shape = tuple(f.get("shape", ()))
            own = what == "proprio" and (s.proprio_dims or s.proprio_standardize is not None)
            if own:  # selected dims / own standardization (rlds.standardize_proprio checks the width on read)
                if len(shape) != 1 or (s.proprio_dims and max(s.proprio_dims) >= shape[0]):
                    raise ValueError(
                        f"{self.where}: proprio feature {key!r} has shape {shape}; expected 1-D with more than "
                        f"max(proprio_dims)={max(s.proprio_dims, default=-1)} entries"
                    )
                continue
            if shape != (want,) or not str(f.get("dtype", "")).startswith("float"):
                raise ValueError(
                    f"{self.where}: {what} feature {key!r} has shape {shape} dtype {f.get('dtype')}, expected "
                    f"({want},) float for standardize={s.standardize!r}"
                )

    def _rows(self, ep: int, columns: list[str]) -> dict[str, Any]:
        return self.meta.rows(ep, columns, self._table_cache, self.where)

    @staticmethod
    def _matrix(col, where: str, key: str) -> np.ndarray:
        import pyarrow as pa
        import pyarrow.compute as pc

        if not (pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type)):
            raise ValueError(f"{where}: column {key!r} has type {col.type}, expected a list of floats per frame")
        n = len(col)
        lengths = np.asarray(pc.list_value_length(col).fill_null(-1))
        if n and not np.all(lengths == lengths[0]) or (n and lengths[0] < 0):
            raise ValueError(f"{where}: column {key!r} has rows of lengths {sorted(set(lengths.tolist()))}")
        flat = np.asarray(pc.list_flatten(col), np.float64)
        return flat.reshape(n, -1) if n else np.zeros((0, 0))

    def read(self, i: int, *, with_images: bool = True) -> _rlds.Episode:
        """Episode at position `i` of the split, validated and standardized; raises BadEpisode for skippable data."""
        s = self.spec
        if not 0 <= i < len(self._ids):
            raise IndexError(f"{self.where}: episode {i} out of range (0..{len(self._ids) - 1})")
        ep = self._ids[i]
        where = f"{self.where} episode {i} (episode_index {ep})"
        image_cams = [c for c in s.cameras if self.meta.features[c]["dtype"] == "image"] if with_images else []
        text_col = [s.language_key] if s.language_key in self.meta.features else []
        cols = ["timestamp", s.action_key] + ([s.proprio_key] if s.proprio_key else []) + image_cams + text_col
        cols += ["task_index"] if not text_col else []
        rows = self._rows(ep, cols)
        act = self._matrix(rows[s.action_key], where, s.action_key)
        T = len(act)
        if T < 2:
            raise _rlds.BadEpisode("empty" if T == 0 else "one_step", f"{where}: {T} frame(s); need >= 2")
        t = np.asarray(rows["timestamp"], np.float64)
        if not np.all(np.diff(t) > 0):
            raise ValueError(f"{where}: 'timestamp' is not strictly increasing (first: {t[:4].tolist()})")
        raw_prop = self._matrix(rows[s.proprio_key], where, s.proprio_key) if s.proprio_key else None
        traj, prop = self._standardized(act, raw_prop, where)
        frames, num_static = _resample.start_frames(s.action_kind, t, traj, s.qdur, min_future_steps=s.min_future_steps)
        images = {}
        if with_images:
            tol = 0.4 / self.meta.fps  # nearest frame, never a neighbour
            for cam in s.cameras:
                if cam in image_cams:
                    images[cam] = self._image_column(rows[cam], where, cam)
                else:
                    path, offset = self.meta.video_file(ep, cam)
                    if not os.path.isfile(path):
                        raise _rlds.DataReadError(f"{where}: missing video file {path} (camera {cam!r})")
                    images[cam] = _video.VideoFrames(path, offset, t, tol)
        if text_col:
            text = rows[s.language_key][0].as_py()
        else:
            task = rows["task_index"][0].as_py()
            text = self.meta.tasks.get(task, "")
            if task not in self.meta.tasks and self.meta.tasks:
                raise KeyError(f"{where}: task_index {task} is not in the task table ({len(self.meta.tasks)} tasks)")
        return _rlds.Episode(s.name, i, t, traj, prop, images, str(text or ""), frames, num_static)

    def _image_column(self, col, where: str, cam: str) -> list[bytes]:
        out = []
        for j, v in enumerate(col.to_pylist()):
            data = v.get("bytes") if isinstance(v, dict) else v
            if data is None and isinstance(v, dict) and v.get("path"):
                with open(os.path.join(self.meta.root, v["path"]), "rb") as f:
                    data = f.read()
            if not isinstance(data, (bytes, bytearray)):
                raise TypeError(f"{where}: camera {cam!r} frame {j} holds no image bytes (got {type(v).__name__})")
            out.append(data)
        return out

    def _standardized(self, act, raw_prop, where):
        s = self.spec
        for key, arr in ((s.action_key, act), (s.proprio_key, raw_prop)):
            if arr is not None and not np.all(np.isfinite(arr)):
                bad = np.argwhere(~np.isfinite(arr))[0]
                msg = (
                    f"{where}: key {key!r} has NaN/Inf (first at frame {bad[0]}, dim {bad[1]}); expected finite values"
                )
                if s.on_bad_values == "error":
                    raise ValueError(msg + " (set on_bad_values='skip' to skip such episodes)")
                raise _rlds.BadEpisode("bad_values", msg)
        try:
            kw = {"raw_dim": s.real_action_dim}
            traj = _standardize.apply(
                s.standardize, act, s.standardize_kwargs, where=f"{where} {s.action_key!r}: ", **kw
            )
            prop = None
            if raw_prop is not None:
                prop = _rlds.standardize_proprio(s, raw_prop, where=f"{where} {s.proprio_key!r}: ")
        except _rot6d.LastDimError:
            raise  # a layout mismatch: the config is wrong for this dataset, skipping episodes would hide it
        except ValueError as e:
            if s.on_bad_values == "error":
                raise
            raise _rlds.BadEpisode("bad_values", str(e)) from e
        if not np.all(np.isfinite(traj)):
            raise _rlds.BadEpisode("bad_values", f"{where}: standardization produced NaN/Inf")
        return traj, prop
