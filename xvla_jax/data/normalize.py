"""Normalize / unnormalize actions and proprio with per-domain stats (optional; the reference uses raw values).

Stats dicts come from `data.stats` (`{"actions": {"mean", "std", "min", "max", "q01", "q99"}, "proprio": ...}`).
`mask` selects the dims that are normalized: ee6d leaves the gripper dims (9, 19; BCE targets) and any padded
dims untouched. Inverse of `normalize` for the policy: `unnormalize`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from xvla_jax.actions import ee6d as _ee6d

MODES = ("mean_std", "bounds")
_STD_EPS = 1e-6


def default_mask(action_mode: str, real_action_dim: int = 20) -> np.ndarray:
    """Dims to normalize: ee6d = all but the grippers; auto = the real dims."""
    m = np.zeros(_ee6d.DIM, bool)
    if action_mode == "ee6d":
        m[:] = True
        m[list(_ee6d.GRIP_IDX)] = False
    else:
        m[:real_action_dim] = True
    return m


def proprio_mask(spec) -> np.ndarray:
    """Dims of the aligned proprio to normalize for a domain (a `DomainSpec` or anything with its
    `action_mode`, `real_action_dim` and `proprio_dims` fields).

    ee6d: as the action. auto: the proprio's own width — `len(proprio_dims)` when dims are selected (a Fetch
    state's 13 dims beside a 4-d action), else `real_action_dim` (the reference layout: proprio as wide as the
    action). Using the action's mask for a wider proprio left its extra dims raw (offsets of ~1 m hiding
    +-0.15 m of variation).
    """
    dims = tuple(getattr(spec, "proprio_dims", ()) or ())
    if spec.action_mode == "ee6d" or not dims:
        return default_mask(spec.action_mode, spec.real_action_dim)
    return default_mask("auto", min(len(dims), _ee6d.DIM))


def _mode(mode) -> str:
    if mode is True:  # DomainSpec.normalize=True
        return "mean_std"
    if mode not in MODES:
        raise ValueError(f"normalization mode {mode!r}; expected one of {MODES} (or True = 'mean_std')")
    return mode


def _arrays(stats: Mapping[str, object], keys) -> list[np.ndarray]:
    missing = [k for k in keys if k not in stats]
    if missing:
        raise KeyError(
            f"normalization stats are missing {missing}; got {sorted(stats)} (recompute with "
            f"`python -m xvla_jax.data.stats`)"
        )
    return [np.asarray(stats[k], dtype=np.float32) for k in keys]


def _scale_offset(stats: Mapping[str, object], mode: str) -> tuple[np.ndarray, np.ndarray]:
    """Normalized = (x - offset) / scale in both modes: mean_std (mean, std); bounds (q01..q99 -> [-1, 1])."""
    if mode == "mean_std":
        mean, std = _arrays(stats, ("mean", "std"))
        return np.maximum(std, _STD_EPS), mean
    lo, hi = _arrays(stats, ("q01", "q99"))
    half = np.maximum(hi - lo, _STD_EPS) / 2.0
    return half, lo + half


def _masked(new: np.ndarray, old: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """`new` on the dims of `mask` (all when None), `old` elsewhere, as float32."""
    out = new if mask is None else np.where(np.asarray(mask, bool), new, old)
    return out.astype(np.float32)


def normalize(
    x: np.ndarray, stats: Mapping[str, object], mask: np.ndarray | None = None, mode: str = "mean_std"
) -> np.ndarray:
    """`x [..., d]` -> normalized float32; mean_std: (x-mean)/std; bounds: q01..q99 -> [-1, 1] clipped."""
    x = np.asarray(x, dtype=np.float32)
    mode = _mode(mode)
    scale, offset = _scale_offset(stats, mode)
    y = (x - offset) / scale
    if mode == "bounds":
        y = np.clip(y, -1.0, 1.0)
    return _masked(y, x, mask)


def unnormalize(
    y: np.ndarray, stats: Mapping[str, object], mask: np.ndarray | None = None, mode: str = "mean_std"
) -> np.ndarray:
    """Inverse of `normalize` (bounds mode is exact only inside [q01, q99])."""
    y = np.asarray(y, dtype=np.float32)
    scale, offset = _scale_offset(stats, _mode(mode))
    return _masked(y * scale + offset, y, mask)
