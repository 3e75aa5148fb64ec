"""LeRobot dataset (v2.1 / v3.0) -> RLDS array_record, for those who prefer one format.

    python -m xvla_jax.data.convert --from lerobot DIR --out DATA_DIR [--name NAME] [--image-format png|jpeg]

Each LeRobot episode becomes one RLDS episode: every camera frame decoded (video) or copied (image features) and
stored PNG (lossless, default) or JPEG; float vector features become steps fields (`action` stays `action`,
`observation.state` becomes `observation/state`, `observation.images.top` becomes `observation/top`, other dots
turn into underscores); the frame's task is `language_instruction`; `episode_metadata/episode_index` keeps the
LeRobot index. LeRobot splits become TFDS splits. Prints the RLDS `DomainSpec` keys for the result.
"""

from __future__ import annotations

import collections
import os
import re

import numpy as np

from xvla_jax.data import images as _images
from xvla_jax.data import lerobot as _lerobot
from xvla_jax.data import synthetic as _synthetic
from xvla_jax.data import video as _video


def rlds_key(lerobot_key: str) -> str:
    """LeRobot feature name -> RLDS step path ("observation.images.top" -> "observation/top")."""
    for pre in ("observation.images.", "observation."):
        if lerobot_key.startswith(pre):
            return "observation/" + lerobot_key[len(pre) :].replace(".", "_")
    return lerobot_key.replace(".", "_")


def _features(meta: _lerobot.Meta, cams: list[str], vecs: list[str], fmt: str):
    import tensorflow_datasets as tfds

    F = tfds.features
    obs, step = {}, {}
    for cam in cams:
        h, w = meta.features[cam]["shape"][:2]
        obs[rlds_key(cam)[len("observation/") :]] = F.Image(shape=(h, w, 3), dtype=np.uint8, encoding_format=fmt)
    for k in vecs:
        dst = obs if rlds_key(k).startswith("observation/") else step
        dst[rlds_key(k).split("/")[-1]] = F.Tensor(shape=tuple(meta.features[k]["shape"]), dtype=np.float32)
    return _synthetic.rlds_episode_features(obs, step, "episode_index")


def _episode(meta, ep: int, cams, vecs, fmt: str, cache) -> dict:
    where = f"LeRobot {meta.root} episode_index {ep}"
    image_cams = [c for c in cams if meta.features[c]["dtype"] == "image"]
    rows = meta.rows(ep, ["timestamp", "task_index", *vecs, *image_cams], cache, where)
    T = len(rows["timestamp"])
    times = np.asarray(rows["timestamp"], np.float64)
    views = {}
    for cam in cams:
        if cam in image_cams:
            views[cam] = [v["bytes"] for v in rows[cam].to_pylist()]
            continue
        path, offset = meta.video_file(ep, cam)
        frames = _video.VideoFrames(path, offset, times, 0.4 / meta.fps)
        views[cam] = [_images.encode(np.asarray(frames[j]), fmt) for j in range(T)]  # sequential: each decoded once
    vec = {k: np.asarray(rows[k].to_pylist(), np.float32) for k in vecs}
    tasks = rows["task_index"].to_pylist()
    steps = []
    for j in range(T):
        obs = {rlds_key(c)[len("observation/") :]: views[c][j] for c in cams}
        step = {"language_instruction": meta.tasks.get(tasks[j], ""), "reward": np.float32(0)}
        for k in vecs:
            (obs if rlds_key(k).startswith("observation/") else step)[rlds_key(k).split("/")[-1]] = vec[k][j]
        steps.append({"observation": obs, **step, "is_first": j == 0, "is_last": j == T - 1, "is_terminal": j == T - 1})
    return {"steps": steps, "episode_metadata": {"episode_index": ep}}


def convert(src: str, out: str, *, name: str | None = None, image_format: str = "png") -> dict:
    """Writes `out/<name>/1.0.0` (RLDS array_record); returns {"splits": {split: episodes}, "domain": spec keys}."""
    meta = _lerobot.Meta(src)
    name = name or re.sub(r"[^a-z0-9_]", "_", os.path.basename(os.path.normpath(src)).lower()) or "lerobot"
    cams = [k for k, f in meta.features.items() if f.get("dtype") in ("video", "image")]
    skip = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
    vecs = [
        k
        for k, f in meta.features.items()
        if k not in skip and str(f.get("dtype", "")).startswith("float") and len(f.get("shape", ())) == 1
    ]
    if "action" not in vecs:
        raise KeyError(f"{src}: no float 'action' feature in meta/info.json; features {sorted(meta.features)}")
    splits = {s: meta.split_episodes(s) for s in (meta.info.get("splits") or {"train": None})}
    cache: collections.OrderedDict = collections.OrderedDict()

    def gen(ids):
        return lambda: ((f"ep{e}", _episode(meta, e, cams, vecs, image_format, cache)) for e in ids)

    _synthetic.write_rlds(out, name, _features(meta, cams, vecs, image_format), {s: gen(i) for s, i in splits.items()})
    obs_keys = [rlds_key(c)[len("observation/") :] for c in cams]
    domain = {
        "name": name,
        "tfds_name": name,
        "data_dir": out,
        "control_hz": meta.fps,
        "main_camera": obs_keys[0] if obs_keys else None,
        "aux_cameras": obs_keys[1:],
        "action_key": "action",
        "proprio_key": "state" if "observation.state" in vecs else None,
    }
    return {"splits": {s: len(i) for s, i in splits.items()}, "domain": domain}
