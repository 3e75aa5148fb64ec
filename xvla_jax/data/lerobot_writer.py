"""Writes small LeRobot datasets (v2.1 or v3.0) with pyarrow + PyAV, laid out as huggingface/lerobot writes them.

For tests, benchmarks and demos: `data.lerobot` must read what LeRobot writes, so this follows LeRobot's file
names, columns and meta files (see `data.lerobot`'s docstring), packing `episodes_per_file` episodes per Parquet
and per MP4 file in v3.0 (each episode's `videos/<key>/from_timestamp` is its first frame's time in the file).

    write_dataset(root, [{"action": a[T, d], "observation.state": s[T, d], "task": "pick",
                          "observation.images.top": uint8[T, h, w, 3]}, ...], version="v3.0", fps=30)
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence

import numpy as np

from xvla_jax.data import images as _images
from xvla_jax.data import video as _video

V21_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V30_EPISODES = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"


def _vector_keys(ep: Mapping) -> list[str]:
    return [k for k, v in ep.items() if k != "task" and np.asarray(v).ndim == 2]


def _camera_keys(ep: Mapping) -> list[str]:
    return [k for k, v in ep.items() if k != "task" and np.asarray(v).ndim == 4]


def _table(columns: dict):
    import pyarrow as pa

    out = {}
    for k, v in columns.items():
        v = np.asarray(v) if not isinstance(v, list) else v
        if isinstance(v, np.ndarray) and v.ndim == 2:
            out[k] = pa.array(list(v.astype(np.float32)), type=pa.list_(pa.float32()))
        else:
            out[k] = pa.array(v)
    return pa.table(out)


def _write_parquet(path: str, table) -> None:
    import pyarrow.parquet as pq

    os.makedirs(os.path.dirname(path), exist_ok=True)
    pq.write_table(table, path)


def _frames_table(ep: Mapping, ep_index: int, start: int, task_index: int, fps: int, image_cams: Sequence[str]):
    T = len(ep["action"])
    cols = {k: np.asarray(ep[k], np.float32) for k in _vector_keys(ep)}
    for cam in image_cams:
        cols[cam] = [{"bytes": _images.encode(img), "path": None} for img in ep[cam]]
    cols |= {
        "timestamp": (np.arange(T) / fps).astype(np.float32),
        "frame_index": np.arange(T, dtype=np.int64),
        "episode_index": np.full(T, ep_index, np.int64),
        "index": np.arange(start, start + T, dtype=np.int64),
        "task_index": np.full(T, task_index, np.int64),
    }
    return _table(cols)


def _features(ep: Mapping, fps: int, camera_dtype: str, codec: str) -> dict:
    feats = {k: {"dtype": "float32", "shape": [np.asarray(ep[k]).shape[1]], "names": None} for k in _vector_keys(ep)}
    for cam in _camera_keys(ep):
        h, w = np.asarray(ep[cam]).shape[1:3]
        f = {"dtype": camera_dtype, "shape": [int(h), int(w), 3], "names": ["height", "width", "channels"]}
        if camera_dtype == "video":
            f["info"] = {
                "video.fps": fps,
                "video.codec": codec,
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
            }
        feats[cam] = f
    for k, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64")):
        feats[k] = {"dtype": dt, "shape": [1], "names": None}
    feats["index"] = {"dtype": "int64", "shape": [1], "names": None}
    feats["task_index"] = {"dtype": "int64", "shape": [1], "names": None}
    return feats


def _write_tasks_parquet(path: str, tasks: list[str]) -> None:
    """meta/tasks.parquet as LeRobot's `tasks.to_parquet` writes it: task strings as the pandas index."""
    import pyarrow as pa

    table = pa.table({"task_index": np.arange(len(tasks), dtype=np.int64), "task": tasks})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64"},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object"},
        ],
        "pandas_version": "2.2.0",
    }
    _write_parquet(path, table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()}))


def write_dataset(
    root: str,
    episodes: Sequence[Mapping],
    *,
    version: str = "v3.0",
    fps: int = 30,
    codec: str = "libsvtav1",
    camera_dtype: str = "video",
    episodes_per_file: int = 2,
    chunks_size: int = 1000,
    robot_type: str | None = None,
) -> str:
    """Writes `episodes` (dicts of [T, d] vectors, [T, h, w, 3] uint8 cameras and a "task") to `root`."""
    import pyarrow as pa

    if version not in ("v2.1", "v3.0") or camera_dtype not in ("video", "image"):
        raise ValueError(f"version={version!r}, camera_dtype={camera_dtype!r}; expected v2.1|v3.0 and video|image")
    tasks = sorted({ep["task"] for ep in episodes})
    task_of = {t: i for i, t in enumerate(tasks)}
    cams = _camera_keys(episodes[0])
    video_cams = cams if camera_dtype == "video" else []
    image_cams = [] if video_cams else cams
    lengths = [len(ep["action"]) for ep in episodes]
    starts = np.concatenate([[0], np.cumsum(lengths)]).astype(int)
    meta_rows = []
    if version == "v2.1":
        for e, ep in enumerate(episodes):
            ch = e // chunks_size
            path = os.path.join(root, V21_DATA.format(episode_chunk=ch, episode_index=e))
            _write_parquet(path, _frames_table(ep, e, starts[e], task_of[ep["task"]], fps, image_cams))
            for cam in video_cams:
                vpath = os.path.join(root, V21_VIDEO.format(episode_chunk=ch, video_key=cam, episode_index=e))
                os.makedirs(os.path.dirname(vpath), exist_ok=True)
                _video.write(vpath, np.asarray(ep[cam]), fps, codec=codec)
            meta_rows.append({"episode_index": e, "tasks": [ep["task"]], "length": lengths[e]})
        os.makedirs(os.path.join(root, "meta"), exist_ok=True)
        with open(os.path.join(root, "meta", "episodes.jsonl"), "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in meta_rows)
        with open(os.path.join(root, "meta", "tasks.jsonl"), "w") as f:
            f.writelines(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(tasks))
        data_path, video_path = V21_DATA, V21_VIDEO
    else:
        for first in range(0, len(episodes), episodes_per_file):
            group = range(first, min(first + episodes_per_file, len(episodes)))
            n = first // episodes_per_file
            ci, fi = divmod(n, chunks_size)
            tables = [
                _frames_table(episodes[e], e, starts[e], task_of[episodes[e]["task"]], fps, image_cams) for e in group
            ]
            _write_parquet(os.path.join(root, V30_DATA.format(chunk_index=ci, file_index=fi)), pa.concat_tables(tables))
            for cam in video_cams:
                vpath = os.path.join(root, V30_VIDEO.format(video_key=cam, chunk_index=ci, file_index=fi))
                os.makedirs(os.path.dirname(vpath), exist_ok=True)
                _video.write(vpath, np.concatenate([np.asarray(episodes[e][cam]) for e in group]), fps, codec=codec)
            offset = 0.0
            for e in group:
                row = {
                    "episode_index": e,
                    "tasks": [episodes[e]["task"]],
                    "length": lengths[e],
                    "data/chunk_index": ci,
                    "data/file_index": fi,
                    "dataset_from_index": int(starts[e]),
                    "dataset_to_index": int(starts[e + 1]),
                    "meta/episodes/chunk_index": 0,
                    "meta/episodes/file_index": 0,
                }
                for cam in video_cams:
                    row |= {
                        f"videos/{cam}/chunk_index": ci,
                        f"videos/{cam}/file_index": fi,
                        f"videos/{cam}/from_timestamp": offset,
                        f"videos/{cam}/to_timestamp": offset + lengths[e] / fps,
                    }
                offset += lengths[e] / fps
                meta_rows.append(row)
        _write_parquet(
            os.path.join(root, V30_EPISODES.format(chunk_index=0, file_index=0)), pa.Table.from_pylist(meta_rows)
        )
        _write_tasks_parquet(os.path.join(root, "meta", "tasks.parquet"), tasks)
        data_path, video_path = V30_DATA, V30_VIDEO
    info = {
        "codebase_version": version,
        "robot_type": robot_type,
        "total_episodes": len(episodes),
        "total_frames": int(starts[-1]),
        "total_tasks": len(tasks),
        "chunks_size": chunks_size,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": data_path,
        "video_path": video_path if video_cams else None,
        "features": _features(episodes[0], fps, camera_dtype, codec),
    }
    if version == "v2.1":
        info |= {
            "total_chunks": (len(episodes) - 1) // chunks_size + 1,
            "total_videos": len(episodes) * len(video_cams),
        }
    else:
        info |= {"data_files_size_in_mb": 100, "video_files_size_in_mb": 200}
    with open(os.path.join(root, "meta", "info.json"), "w") as f:
        json.dump(info, f, indent=2)
    return root
