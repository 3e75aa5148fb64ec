"""Shared data-test fixtures: small real array_record RLDS datasets built once per test session.

Test modules call the cached builders (`make_cfg(synthetic_dict())`) from their own fixtures; the datasets are
built once per session and shared by every test module.
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile

import numpy as np

from xvla_jax.data import config as _config
from xvla_jax.data import images as _images
from xvla_jax.data import synthetic as _synthetic

IMAGE = 16  # stored and pipeline image size in tests


@functools.cache
def _root() -> str:
    d = tempfile.mkdtemp(prefix="xvla_data_test_")
    atexit.register(shutil.rmtree, d, ignore_errors=True)
    return d


@functools.cache
def synthetic_dict() -> dict:
    """All four synthetic domains (incl. the auto one), 6 train + 2 val episodes each, 16 px."""
    return _synthetic.write_synthetic(
        f"{_root()}/synth", episodes_per_domain=6, eval_episodes=2, image_size=IMAGE, with_auto=True
    )


@functools.cache
def many_episodes_dict() -> dict:
    """One domain (synth_quat) with 40 train episodes, for cross-trajectory and sharding tests."""
    return _synthetic.write_synthetic(
        f"{_root()}/many",
        episodes_per_domain=40,
        eval_episodes=2,
        image_size=IMAGE,
        domains=["synth_quat"],
        compute_stats=False,
    )


def make_cfg(d: dict, **kw) -> _config.DataConfig:
    base = dict(d, image_size=IMAGE, shuffle_window=64, frames_per_episode=4)
    base.update(kw)
    return _config.DataConfig.from_dict(base)


def step(action, *, cams=("image",), size=IMAGE, text="pick up the red block", dtype=np.float32):
    img = _images.encode(np.full((size, size, 3), 100, np.uint8))
    a = np.asarray(action, dtype)
    return {
        "observation": {**{c: img for c in cams}, "state": a.astype(np.float32)},
        "action": a,
        "language_instruction": text,
        "reward": np.float32(0),
        "is_first": False,
        "is_last": False,
        "is_terminal": False,
    }


def quat_actions(T: int, moving=None, x0: float = 0.0) -> list[np.ndarray]:
    """ee_quat actions `[x, y, z, qx, qy, qz, qw, grip]` of T steps; x advances 0.05 at the steps in `moving`
    (default: every step), so a `moving` of a few steps makes a nearly static episode."""
    moving = range(T) if moving is None else moving
    x, out = x0, []
    for i in range(T):
        x += 0.05 if i in moving else 0.0
        out.append(np.r_[x, 0, 0.3, 0, 0, 0, 1, 0])
    return out


def write_custom(
    name: str, episodes: list[list[dict]], *, raw_dim: int = 8, cams=("image",), action_dtype=np.float32
) -> str:
    """Writes `episodes` (lists of `step(...)` dicts) as split 'train' of dataset `name`; returns its data_dir."""
    out = f"{_root()}/custom_{name}"

    def gen():
        for i, steps in enumerate(episodes):
            yield f"ep{i}", {"steps": steps, "episode_metadata": {"episode_id": i}}

    feats = _synthetic.rlds_features(cams, raw_dim, IMAGE, action_dtype=action_dtype, state_dim=raw_dim)
    _synthetic.write_rlds(out, name, feats, {"train": gen})
    return out
