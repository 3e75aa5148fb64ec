"""Per-element transforms (pure numpy/PIL): episode -> frame samples -> decoded sample -> `Batch`.

A *frame sample* carries still-encoded images plus the resampled proprio/actions; `finalize` decodes and
resizes the views (jitter in training); `collate` stacks samples into a host-numpy `xvla_jax.batch.Batch`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from xvla_jax import batch as _batch
from xvla_jax.actions import ee6d as _ee6d
from xvla_jax.data import config as _config
from xvla_jax.data import images as _images
from xvla_jax.data import normalize as _normalize
from xvla_jax.data import resample as _resample
from xvla_jax.data import rlds as _rlds


def action_mask(spec: _config.DomainSpec, chunk_len: int) -> np.ndarray:
    m = np.zeros((chunk_len, _ee6d.DIM), bool)
    m[:, : (_ee6d.DIM if spec.action_mode == "ee6d" else spec.real_action_dim)] = True
    return m


def frame_sample(
    ep: _rlds.Episode,
    frame: int,
    spec: _config.DomainSpec,
    *,
    chunk_len: int,
    text_ids: np.ndarray,
    norm: Mapping[str, Any] | None = None,
) -> dict:
    """One training sample for frame `frame` (REFERENCE §3.5 resampling; `command_chunk` for delta actions)."""
    mask = action_mask(spec, chunk_len)
    if spec.action_kind == "delta":
        actions, valid = _resample.command_chunk(ep.traj, frame, chunk_len)
        proprio = ep.proprio[frame].astype(np.float32)  # delta domains always have a proprio_key (config check)
        mask &= valid[:, None]
    else:
        proprio, actions = _resample.resample(ep.t, ep.traj, frame, spec.qdur, chunk_len + 1)
        if ep.proprio is not None:
            proprio = ep.proprio[frame].astype(np.float32)
    if norm is not None:
        p_mask = norm.get("proprio_mask", norm["mask"])
        proprio = _normalize.normalize(proprio, norm["proprio"], p_mask, norm.get("mode", "mean_std"))
        actions = _normalize.normalize(actions, norm["actions"], norm["mask"], norm.get("mode", "mean_std"))
        actions = np.where(mask, actions, 0.0).astype(np.float32)  # padded steps stay zero (they are masked)
    return {
        "images_raw": [ep.images[c][frame] for c in spec.cameras],
        "proprio": proprio,
        "actions": actions,
        "action_mask": mask,
        "text_ids": text_ids,
        "domain_id": np.int32(spec.domain_id),
        "episode": np.int64(ep.index),
        "frame": np.int64(frame),
        "domain": spec.name,
    }


def finalize(
    sample: dict,
    *,
    image_size: int,
    num_views: int,
    rng: np.random.Generator | None = None,
    jitter: bool = True,
    shift: int = 0,
) -> dict:
    """Decode + resize the views; with `rng` (training) color-jitter (`jitter`) and randomly shift by up to
    `shift` pixels each view independently; zero-pad missing views."""
    imgs = np.zeros((num_views, image_size, image_size, 3), np.uint8)
    mask = np.zeros((num_views,), bool)
    for v, raw in enumerate(sample["images_raw"]):
        where = f"dataset {sample['domain']!r} episode {int(sample['episode'])} frame {int(sample['frame'])} view {v}"
        imgs[v] = _images.preprocess(raw, image_size, rng=rng if jitter else None, where=where)
        if rng is not None and shift:
            imgs[v] = _images.random_shift(imgs[v], shift, rng)
        mask[v] = True
    out = {k: v for k, v in sample.items() if k != "images_raw"}
    out["images"], out["image_mask"] = imgs, mask
    return out


def collate(samples: Sequence[dict]) -> _batch.Batch:
    """Stack finalized samples into a host-numpy Batch (bookkeeping keys dropped)."""
    st = lambda k, dt: np.stack([np.asarray(s[k]) for s in samples]).astype(dt, copy=False)
    obs = _batch.Observation(
        images=st("images", np.uint8),
        image_mask=st("image_mask", np.bool_),
        text_ids=st("text_ids", np.int32),
        proprio=st("proprio", np.float32),
        domain_id=st("domain_id", np.int32),
    )
    return _batch.Batch(observation=obs, actions=st("actions", np.float32), action_mask=st("action_mask", np.bool_))


def collate_dict(samples: Sequence[dict]) -> dict:
    """Like `collate` but a dict of arrays that keeps `episode`/`frame` (tests, debugging); `Batch.from_dict` reads it."""
    b = collate(samples).to_dict()
    b["episode"] = np.asarray([s["episode"] for s in samples], np.int64)
    b["frame"] = np.asarray([s["frame"] for s in samples], np.int64)
    return b


def make_observation(
    views: Sequence[Any],
    instruction: str,
    raw_state: np.ndarray,
    spec: _config.DomainSpec,
    *,
    tokenizer_path: str,
    image_size: int = 224,
    num_views: int = 3,
    text_len: int = 50,
    stats: Mapping[str, Any] | None = None,
) -> dict:
    """Serving-side inputs for one robot step, processed exactly as in training (batch dim 1).

    Args:
      views: main camera first, then aux cameras: uint8 HWC RGB arrays or encoded PNG/JPEG bytes.
      raw_state: the robot's current state in the domain's raw `proprio_key` layout (`rlds.standardize_proprio`).
      stats: the domain's stats (checkpoint meta) when `spec.normalize` is on.
    Returns a dict that `xvla_jax.batch.Observation.from_dict` accepts.
    """
    from xvla_jax.data import tokenizer as _tokenizer

    if len(views) > num_views:
        raise ValueError(f"domain {spec.name!r}: got {len(views)} views, the model takes at most {num_views}")
    imgs = np.zeros((1, num_views, image_size, image_size, 3), np.uint8)
    view_mask = np.zeros((1, num_views), bool)
    for v, img in enumerate(views):
        imgs[0, v] = _images.preprocess(img, image_size, where=f"view {v}")
        view_mask[0, v] = True
    # the reader's own function: proprio_dims / proprio_standardize apply here as in training
    proprio = _rlds.standardize_proprio(
        spec, np.asarray(raw_state, np.float64), where=f"domain {spec.name!r} raw_state: "
    )
    if spec.normalize:
        if stats is None:
            raise ValueError(f"domain {spec.name!r} is normalized but no stats were given (checkpoint meta)")
        proprio = _normalize.normalize(proprio, stats["proprio"], _normalize.proprio_mask(spec), spec.normalize_mode)
    ids = _tokenizer.load(tokenizer_path, text_len).encode(instruction)
    return {
        "images": imgs,
        "image_mask": view_mask,
        "text_ids": ids[None],
        "proprio": proprio[None].astype(np.float32),
        "domain_id": np.array([spec.domain_id], np.int32),
    }


def unnormalize_actions(actions: np.ndarray, spec: _config.DomainSpec, stats: Mapping[str, Any] | None) -> np.ndarray:
    """Policy output [..., t, 20] -> the aligned (unnormalized) action space of `spec` (identity if not normalized)."""
    if not spec.normalize:
        return np.asarray(actions, np.float32)
    if stats is None:
        raise ValueError(f"domain {spec.name!r} is normalized but no stats were given (checkpoint meta)")
    mask = _normalize.default_mask(spec.action_mode, spec.real_action_dim)
    return _normalize.unnormalize(actions, stats["actions"], mask, spec.normalize_mode)
