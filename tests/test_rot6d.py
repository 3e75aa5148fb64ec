"""Rotate6D conversions against known rotations and scipy (both layouts, Gram-Schmidt back-conversion)."""

import numpy as np
import pytest

from xvla_jax.actions import ee6d, rot6d

Rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
Rx90 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _random_quats(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_known_rotations_give_the_expected_rot6d_in_both_layouts():
    # identity: row = [1,0,0,1,0,0]; col = [1,0,0,0,1,0]
    np.testing.assert_allclose(rot6d.matrix_to_rot6d(np.eye(3), "row"), [1, 0, 0, 1, 0, 0])
    np.testing.assert_allclose(rot6d.matrix_to_rot6d(np.eye(3), "col"), [1, 0, 0, 0, 1, 0])
    # 90 deg about z: columns (0,1,0), (-1,0,0)
    np.testing.assert_allclose(rot6d.matrix_to_rot6d(Rz90, "row"), [0, -1, 1, 0, 0, 0])
    np.testing.assert_allclose(rot6d.matrix_to_rot6d(Rz90, "col"), [0, 1, 0, -1, 0, 0])
    s = np.sqrt(0.5)
    np.testing.assert_allclose(rot6d.quat_to_rot6d([0, 0, s, s]), [0, -1, 1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rot6d.quat_to_rot6d([s, 0, 0, s], "col"), [1, 0, 0, 0, 0, 1], atol=1e-12)
    # (w, x, y, z) = (s, 0, 0, s) is the same z rotation
    np.testing.assert_allclose(rot6d.quat_to_matrix([s, 0, 0, s], scalar_first=True), Rz90, atol=1e-12)
    np.testing.assert_allclose(rot6d.euler_to_matrix([np.pi / 2, 0, 0]), Rx90, atol=1e-12)
    np.testing.assert_allclose(rot6d.euler_to_matrix([0, 0, np.pi / 2]), Rz90, atol=1e-12)


def test_quaternion_and_euler_matrices_match_scipy():
    Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    q = _random_quats(64)
    np.testing.assert_allclose(rot6d.quat_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)
    ang = np.random.default_rng(1).uniform(-3, 3, size=(64, 3))
    for seq in ("xyz", "XYZ", "zyx", "ZYX"):
        np.testing.assert_allclose(
            rot6d.euler_to_matrix(ang, seq), Rotation.from_euler(seq, ang).as_matrix(), atol=1e-12, err_msg=seq
        )


@pytest.mark.parametrize("layout", rot6d.LAYOUTS)
def test_quat_matrix_rot6d_and_euler_round_trip(layout):
    q = _random_quats(100)
    r = rot6d.quat_to_matrix(q)
    v = rot6d.matrix_to_rot6d(r, layout)
    np.testing.assert_allclose(rot6d.rot6d_to_matrix(v, layout), r, atol=1e-12)
    q2 = rot6d.rot6d_to_quat(v, layout)
    np.testing.assert_allclose(np.abs(np.sum(q2 * q, axis=1)), 1.0, atol=1e-12)  # same rotation up to sign
    ang = np.random.default_rng(2).uniform([-3, -1.5, -3], [3, 1.5, 3], size=(100, 3))
    np.testing.assert_allclose(rot6d.rot6d_to_euler_xyz(rot6d.euler_to_rot6d(ang, layout), layout), ang, atol=1e-9)


def test_gram_schmidt_reorthonormalizes_noisy_input():
    r = rot6d.quat_to_matrix(_random_quats(50, seed=3))
    v = rot6d.matrix_to_rot6d(r) + np.random.default_rng(4).normal(scale=1e-3, size=(50, 6))
    m = rot6d.rot6d_to_matrix(v * 3.0)  # scale must not matter
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-12)
    np.testing.assert_allclose(m, r, atol=1e-2)


def test_row_col_layout_conversion_and_bad_inputs_are_refused():
    v_row = rot6d.matrix_to_rot6d(Rz90 @ Rx90, "row")
    v_col = rot6d.matrix_to_rot6d(Rz90 @ Rx90, "col")
    np.testing.assert_allclose(rot6d.convert_layout(v_row, "row", "col"), v_col)
    np.testing.assert_allclose(rot6d.convert_layout(v_col, "col", "row"), v_row)
    with pytest.raises(ValueError, match="layout"):
        rot6d.matrix_to_rot6d(np.eye(3), "diag")
    with pytest.raises(ValueError, match="expected last dim 4"):
        rot6d.quat_to_matrix(np.zeros(3))


def test_ee6d_layout_and_gripper():
    assert ee6d.DIM == 20 and ee6d.GRIP_IDX == (9, 19)
    left = ee6d.arm_vector([1, 2, 3], rot6d.matrix_to_rot6d(np.eye(3)), 1.0)
    x = ee6d.pack(left)
    assert x.shape == (20,) and x.dtype == np.float32
    np.testing.assert_array_equal(x[:10], [1, 2, 3, 1, 0, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(x[10:], 0)
    np.testing.assert_array_equal(ee6d.identity_arm(), [0, 0, 0, 1, 0, 0, 1, 0, 0, 0])
    pos, rot = ee6d.pose_matrices(ee6d.pack(left, left))
    np.testing.assert_allclose(rot, np.stack([np.eye(3)] * 2))
    np.testing.assert_array_equal(pos[1], [1, 2, 3])
    np.testing.assert_array_equal(ee6d.binarize_gripper([0.1, 0.6, 2.6], threshold=0.5), [0, 1, 1])
    np.testing.assert_array_equal(ee6d.binarize_gripper([0.1, 0.6], threshold=0.5, closed_above=False), [1, 0])
    np.testing.assert_array_equal(ee6d.invert_gripper([0.0, 1.0]), [1, 0])
