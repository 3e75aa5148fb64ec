"""Temporal resampling of an aligned trajectory into (proprio, action chunk), as X-VLA's
`datasets/domain_handler/base.py` does it (docs/data.md).

For a frame at time `cur = t[idx]`: `q = linspace(cur, min(cur + qdur, t_end), num_points)`, linear
interpolation of every dim (gripper included, giving soft targets at transitions), clamped at the ends;
proprio = point 0, chunk = points 1..num_points-1. Near the episode end the window is compressed, not padded.
That is for absolute targets; commands issued at step t (`DomainSpec.action_kind="delta"`) use `command_chunk`.
"""

from __future__ import annotations

import numpy as np

STATIC_EPS = 1e-5  # samples whose first step moves less than this (max over all dims) are skipped


def interp_linear(t: np.ndarray, traj: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation of `traj [T, d]` at times `q [n]` (clamped outside [t0, t_end])."""
    t = np.asarray(t, dtype=np.float64)
    q = np.clip(np.asarray(q, dtype=np.float64), t[0], t[-1])
    hi = np.clip(np.searchsorted(t, q, side="right"), 1, len(t) - 1)
    lo = hi - 1
    span = t[hi] - t[lo]
    w = np.where(span > 0, (q - t[lo]) / np.where(span > 0, span, 1.0), 0.0)[:, None]
    traj = np.asarray(traj, dtype=np.float64)
    return traj[lo] * (1.0 - w) + traj[hi] * w


def window_times(t: np.ndarray, idx: int, qdur: float, num_points: int = 31) -> np.ndarray:
    cur = float(t[idx])
    return np.linspace(cur, min(cur + qdur, float(t[-1])), num_points)


def resample(
    t: np.ndarray, traj: np.ndarray, idx: int, qdur: float, num_points: int = 31
) -> tuple[np.ndarray, np.ndarray]:
    """-> (proprio [d], actions [num_points-1, d]) float32 for the frame at index `idx`."""
    pts = interp_linear(t, traj, window_times(t, idx, qdur, num_points))
    return pts[0].astype(np.float32), pts[1:].astype(np.float32)


def is_static(
    t: np.ndarray, traj: np.ndarray, idx: int, qdur: float, num_points: int = 31, eps: float = STATIC_EPS
) -> bool:
    """True when the first resampled step moves less than `eps` in every dim (the reference skips these)."""
    q = window_times(t, idx, qdur, num_points)[:2]
    p = interp_linear(t, traj, q)
    return bool(np.max(np.abs(p[1] - p[0])) < eps)


def moving_frames(
    t: np.ndarray,
    traj: np.ndarray,
    qdur: float,
    *,
    min_future_steps: int = 1,
    num_points: int = 31,
    eps: float = STATIC_EPS,
) -> np.ndarray:
    """Candidate frame indices (0..T-1-min_future_steps) whose first resampled step moves (vectorized)."""
    n = len(t) - min_future_steps
    if n <= 0:
        return np.zeros((0,), np.int64)
    cur = np.asarray(t[:n], dtype=np.float64)
    end = np.minimum(cur + qdur, float(t[-1]))
    p0 = interp_linear(t, traj, cur)
    p1 = interp_linear(t, traj, cur + (end - cur) / (num_points - 1))
    return np.nonzero(np.max(np.abs(p1 - p0), axis=1) >= eps)[0]


def start_frames(
    action_kind: str, t: np.ndarray, traj: np.ndarray, qdur: float, *, min_future_steps: int
) -> tuple[np.ndarray, int]:
    """The frames an episode's samples start at, and how many candidate frames were left out as static.

    Candidates are 0..T-1-min_future_steps. "delta" (commands) keeps them all: a zero command is a real action,
    not a pause. "absolute" keeps those whose first resampled step moves (`moving_frames`).
    """
    num_candidates = max(len(t) - min_future_steps, 0)
    if action_kind == "delta":
        frames = np.arange(num_candidates, dtype=np.int64)
    else:
        frames = moving_frames(t, traj, qdur, min_future_steps=min_future_steps)
    return frames, num_candidates - len(frames)


def command_chunk(traj: np.ndarray, idx: int, chunk_len: int) -> tuple[np.ndarray, np.ndarray]:
    """Commands `traj[idx : idx + chunk_len]` at the control rate -> (chunk [chunk_len, d] float32, valid [chunk_len]).

    The chunk starts at the command of step `idx` itself (it acts from the current state); steps past the
    episode end are zeros with valid False (masked in the loss): interpolating or compressing commands in
    time would change what they do.
    """
    traj = np.asarray(traj)
    if not 0 <= idx < len(traj):
        raise IndexError(f"command_chunk: frame {idx} outside the episode (0..{len(traj) - 1})")
    part = traj[idx : idx + chunk_len]
    chunk = np.zeros((chunk_len, traj.shape[-1]), np.float32)
    chunk[: len(part)] = part
    valid = np.zeros((chunk_len,), bool)
    valid[: len(part)] = True
    return chunk, valid
