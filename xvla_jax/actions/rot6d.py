"""Rotations: quaternion / Euler / rotation matrix <-> Rotate6D, both layouts (docs/xvla.md).

Layouts of the 6 numbers taken from the first two columns of R:
  "row" (interleaved, X-VLA datasets/utils.py): `R[..., :, :2].reshape(6)` = [r00, r01, r10, r11, r20, r21]
  "col" (column-major, LIBERO client):          `[R[:, 0], R[:, 1]]`        = [r00, r10, r20, r01, r11, r21]
Back-conversion re-orthonormalizes with Gram-Schmidt, so any 6-vector with non-parallel halves maps to a
proper rotation. Quaternions are (x, y, z, w) unless `scalar_first=True`; Euler angles follow scipy's
convention: lowercase `seq` = extrinsic (fixed axes), uppercase = intrinsic. Pure numpy, batched over `...`.
"""

from __future__ import annotations

import numpy as np

LAYOUTS = ("row", "col")
_EPS = 1e-8


def _check_layout(layout: str) -> None:
    if layout not in LAYOUTS:
        raise ValueError(f"rot6d layout {layout!r}; expected one of {LAYOUTS}")


class LastDimError(ValueError):
    """An array whose last dimension does not fit the layout: a dataset/config mismatch, never a bad value that a
    reader may skip (readers re-raise it even with `on_bad_values='skip'`)."""


def _last_dim(x: np.ndarray, n: int, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-1:] != (n,):
        raise LastDimError(f"{what}: expected last dim {n}, got shape {x.shape}")
    return x


def quat_to_matrix(q: np.ndarray, *, scalar_first: bool = False) -> np.ndarray:
    """Unit quaternion(s) [..., 4] -> rotation matrices [..., 3, 3] (normalizes the input)."""
    q = _last_dim(q, 4, "quat_to_matrix")
    if scalar_first:
        q = np.concatenate([q[..., 1:], q[..., :1]], axis=-1)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < _EPS):
        raise ValueError("quat_to_matrix: zero-norm quaternion")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    r = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return r.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(r: np.ndarray, *, scalar_first: bool = False) -> np.ndarray:
    """Rotation matrices [..., 3, 3] -> unit quaternions [..., 4] with w >= 0 (Shepperd's method)."""
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_quat: expected [..., 3, 3], got shape {r.shape}")
    m = r.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr], axis=1)
    choice = np.argmax(diag, axis=1)
    q = np.empty((m.shape[0], 4))
    for k in range(4):
        sel = choice == k
        if not np.any(sel):
            continue
        s = m[sel]
        if k == 3:
            w = np.sqrt(1.0 + tr[sel]) / 2
            q[sel] = np.stack(
                [
                    (s[:, 2, 1] - s[:, 1, 2]) / (4 * w),
                    (s[:, 0, 2] - s[:, 2, 0]) / (4 * w),
                    (s[:, 1, 0] - s[:, 0, 1]) / (4 * w),
                    w,
                ],
                axis=1,
            )
        else:
            i, j, c = k, (k + 1) % 3, (k + 2) % 3
            v = np.sqrt(1.0 + s[:, i, i] - s[:, j, j] - s[:, c, c]) / 2
            out = np.empty((s.shape[0], 4))
            out[:, i] = v
            out[:, j] = (s[:, j, i] + s[:, i, j]) / (4 * v)
            out[:, c] = (s[:, c, i] + s[:, i, c]) / (4 * v)
            out[:, 3] = (s[:, c, j] - s[:, j, c]) / (4 * v)
            q[sel] = out
    q = q * np.where(q[:, 3:] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    if scalar_first:
        q = np.concatenate([q[:, 3:], q[:, :3]], axis=1)
    return q.reshape(r.shape[:-2] + (4,))


def _axis_matrix(axis: str, a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    rows = {"x": [o, z, z, z, c, -s, z, s, c], "y": [c, z, s, z, o, z, -s, z, c], "z": [c, -s, z, s, c, z, z, z, o]}
    return np.stack(rows[axis], axis=-1).reshape(a.shape + (3, 3))


def euler_to_matrix(angles: np.ndarray, seq: str = "xyz") -> np.ndarray:
    """Euler angles [..., 3] (radians) -> rotation matrices; `seq` as scipy ("xyz" extrinsic, "XYZ" intrinsic)."""
    a = _last_dim(angles, 3, "euler_to_matrix")
    if len(seq) != 3 or not (seq.islower() or seq.isupper()) or set(seq.lower()) - set("xyz"):
        raise ValueError(
            f"euler seq {seq!r}: expected 3 letters of xyz, all lower (extrinsic) or all upper (intrinsic)"
        )
    mats = [_axis_matrix(ax.lower(), a[..., i]) for i, ax in enumerate(seq)]
    if seq.islower():  # extrinsic: first rotation applied first => leftmost factor is the last one
        return mats[2] @ mats[1] @ mats[0]
    return mats[0] @ mats[1] @ mats[2]


def matrix_to_euler_xyz(r: np.ndarray) -> np.ndarray:
    """Rotation matrices -> extrinsic "xyz" (roll, pitch, yaw) angles [..., 3] (inverse of euler_to_matrix)."""
    r = np.asarray(r, dtype=np.float64)
    pitch = -np.arcsin(np.clip(r[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def matrix_to_rot6d(r: np.ndarray, layout: str = "row") -> np.ndarray:
    """Rotation matrices [..., 3, 3] -> Rotate6D [..., 6] in `layout` ("row" interleaved or "col")."""
    _check_layout(layout)
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_rot6d: expected [..., 3, 3], got shape {r.shape}")
    if layout == "row":
        return r[..., :, :2].reshape(r.shape[:-2] + (6,))
    return np.concatenate([r[..., :, 0], r[..., :, 1]], axis=-1)


def rot6d_to_matrix(v: np.ndarray, layout: str = "row") -> np.ndarray:
    """Rotate6D [..., 6] -> rotation matrices [..., 3, 3] via Gram-Schmidt (columns b1, b2, b1 x b2)."""
    _check_layout(layout)
    v = _last_dim(v, 6, "rot6d_to_matrix")
    a1, a2 = (v[..., 0::2], v[..., 1::2]) if layout == "row" else (v[..., :3], v[..., 3:])
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), _EPS)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), _EPS)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def convert_layout(v: np.ndarray, src: str, dst: str) -> np.ndarray:
    """Reorder Rotate6D numbers between layouts (no re-orthonormalization)."""
    _check_layout(src)
    _check_layout(dst)
    v = _last_dim(v, 6, "convert_layout")
    if src == dst:
        return v.copy()
    idx = [0, 2, 4, 1, 3, 5] if src == "row" else [0, 3, 1, 4, 2, 5]
    return v[..., idx]


def quat_to_rot6d(q: np.ndarray, layout: str = "row", *, scalar_first: bool = False) -> np.ndarray:
    return matrix_to_rot6d(quat_to_matrix(q, scalar_first=scalar_first), layout)


def euler_to_rot6d(angles: np.ndarray, layout: str = "row", seq: str = "xyz") -> np.ndarray:
    return matrix_to_rot6d(euler_to_matrix(angles, seq), layout)


def rot6d_to_quat(v: np.ndarray, layout: str = "row", *, scalar_first: bool = False) -> np.ndarray:
    return matrix_to_quat(rot6d_to_matrix(v, layout), scalar_first=scalar_first)


def rot6d_to_euler_xyz(v: np.ndarray, layout: str = "row") -> np.ndarray:
    return matrix_to_euler_xyz(rot6d_to_matrix(v, layout))
