"""The aligned 20-dim ee6d layout (X-VLA `models/action_hub.py`) and gripper binarization helpers.

Per arm `[xyz(3), rot6d(6), gripper(1)]`; left arm 0-9, right arm 10-19; single-arm data leaves the right arm
zero. Gripper: 1 = closed.
"""

from __future__ import annotations

import numpy as np

from xvla_jax.actions import rot6d as _rot6d

DIM = 20  # aligned action / proprio width
ARM_DIM = 10
LEFT = slice(0, 10)
RIGHT = slice(10, 20)
LEFT_POS, LEFT_ROT, LEFT_GRIP = slice(0, 3), slice(3, 9), 9
RIGHT_POS, RIGHT_ROT, RIGHT_GRIP = slice(10, 13), slice(13, 19), 19
POS_IDX = (0, 1, 2, 10, 11, 12)
ROT_IDX = tuple(range(3, 9)) + tuple(range(13, 19))
GRIP_IDX = (LEFT_GRIP, RIGHT_GRIP)


def binarize_gripper(g: np.ndarray, *, threshold: float = 0.5, closed_above: bool = True) -> np.ndarray:
    """Raw gripper values -> {0, 1} float32 (1 = closed): `g > threshold` (or `g < threshold`)."""
    g = np.asarray(g)
    closed = g > threshold if closed_above else g < threshold
    return closed.astype(np.float32)


def invert_gripper(g: np.ndarray) -> np.ndarray:
    """`1 - g` (Bridge/RoboTwin convention where 1 = open)."""
    return (1.0 - np.asarray(g, dtype=np.float32)).astype(np.float32)


def arm_vector(pos: np.ndarray, rot6d: np.ndarray, grip: np.ndarray) -> np.ndarray:
    """[..., 3], [..., 6], [...] -> one arm [..., 10]."""
    grip = np.asarray(grip, dtype=np.float64)[..., None]
    return np.concatenate([np.asarray(pos, np.float64), np.asarray(rot6d, np.float64), grip], axis=-1)


def pack(left: np.ndarray, right: np.ndarray | None = None) -> np.ndarray:
    """One or two arm vectors [..., 10] -> ee6d [..., 20] float32 (missing right arm = zeros)."""
    left = np.asarray(left, dtype=np.float64)
    if left.shape[-1] != ARM_DIM:
        raise ValueError(f"ee6d.pack: left arm has last dim {left.shape[-1]}, expected {ARM_DIM}")
    right = np.zeros_like(left) if right is None else np.asarray(right, dtype=np.float64)
    if right.shape != left.shape:
        raise ValueError(f"ee6d.pack: right arm shape {right.shape} != left arm shape {left.shape}")
    return np.concatenate([left, right], axis=-1).astype(np.float32)


def pose_matrices(x: np.ndarray, layout: str = "row") -> tuple[np.ndarray, np.ndarray]:
    """ee6d [..., 20] -> (positions [..., 2, 3], rotation matrices [..., 2, 3, 3]) per arm (for controllers)."""
    x = np.asarray(x)
    if x.shape[-1] != DIM:
        raise _rot6d.LastDimError(f"ee6d.pose_matrices: expected last dim {DIM}, got shape {x.shape}")
    pos = np.stack([x[..., LEFT_POS], x[..., RIGHT_POS]], axis=-2)
    rot = np.stack(
        [_rot6d.rot6d_to_matrix(x[..., LEFT_ROT], layout), _rot6d.rot6d_to_matrix(x[..., RIGHT_ROT], layout)], axis=-3
    )
    return pos, rot


def identity_arm(layout: str = "row") -> np.ndarray:
    """An arm vector at the origin with identity rotation and open gripper ([0,0,0, 1,0,0,1,0,0, 0] in "row")."""
    return arm_vector(np.zeros(3), _rot6d.matrix_to_rot6d(np.eye(3), layout), 0.0).astype(np.float32)
