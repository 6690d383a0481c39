"""Quaternion -> rotation: the one definition (geometry.frames.rotation_from_quaternion) against scipy,
in both orders its callers meet, and through the callers (TUM trajectories, ROS transforms)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evland3d.geometry.frames import rotation_from_quaternion
from evland3d.io.common import pose_matrix, read_tum_trajectory
from evland3d.io.ros_messages import transform_matrix

RNG = np.random.default_rng(17)
QUATS = RNG.normal(size=(200, 4)) * RNG.uniform(0.2, 5.0, size=(200, 1))  # not unit: normalised inside


def test_scalar_last_matches_scipy():
    for q in [*QUATS[:100], np.array([0.0, 0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0])]:
        R = rotation_from_quaternion(*q)
        np.testing.assert_allclose(R, Rotation.from_quat(q).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_scalar_first_callers_reorder_and_match_scipy():
    for q_wxyz in QUATS[100:]:
        w, x, y, z = q_wxyz
        expected = Rotation.from_quat(q_wxyz, scalar_first=True).as_matrix()
        np.testing.assert_allclose(rotation_from_quaternion(x, y, z, w), expected, atol=1e-12)


def test_q_and_minus_q_are_one_rotation_and_a_90_degree_yaw_is_right():
    q = QUATS[0]
    np.testing.assert_allclose(rotation_from_quaternion(*q), rotation_from_quaternion(*-q), atol=1e-12)
    s = np.sqrt(0.5)
    np.testing.assert_allclose(rotation_from_quaternion(0, 0, s, s) @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)


@pytest.mark.parametrize("q", [(0, 0, 0, 0), (0, 0, 0, 1e-12), (np.nan, 0, 0, 1), (np.inf, 0, 0, 1)])
def test_degenerate_quaternions_raise(q):
    with pytest.raises(ValueError, match="degenerate quaternion"):
        rotation_from_quaternion(*q)


def test_callers_tum_trajectory_and_ros_transform_use_it(tmp_path):
    q = QUATS[1]
    expected = Rotation.from_quat(q).as_matrix()
    np.testing.assert_allclose(pose_matrix(np.array([1.0, 2.0, 3.0]), q)[:3, :3], expected, atol=1e-12)
    path = tmp_path / "groundtruth.txt"
    path.write_text("# timestamp tx ty tz qx qy qz qw\n" + "0.5 1 2 3 " + " ".join(f"{v:.17g}" for v in q) + "\n")
    _, T, _ = read_tum_trajectory(path)
    np.testing.assert_allclose(T[0, :3, :3], expected, atol=1e-12)
    tr = SimpleNamespace(
        translation=SimpleNamespace(x=1.0, y=2.0, z=3.0), rotation=SimpleNamespace(x=q[0], y=q[1], z=q[2], w=q[3])
    )
    np.testing.assert_allclose(transform_matrix(tr)[:3, :3], expected, atol=1e-12)
