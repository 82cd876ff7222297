"""Pose error: the geodesic angle matches scipy's rotation magnitude from 1e-7° to 180°, for pairs and stacks."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from threedeg.geometry import pose_error, rotation_error_deg


@pytest.mark.parametrize("deg", [0.0, 1e-7, 1e-3, 0.5, 3.0, 90.0, 179.9, 180.0])
def test_rotation_error_is_the_geodesic_angle(deg):
    rng = np.random.default_rng(int(deg * 1000) % 7)
    base = np.eye(4)
    base[:3, :3] = Rotation.random(random_state=3).as_matrix()
    axis = rng.normal(size=3)
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix()
    assert rotation_error_deg(base, base @ turn) == pytest.approx(deg, abs=1e-9 + 1e-9 * deg)
    stack = rotation_error_deg(np.stack([base, base]), np.stack([base @ turn, base]))
    assert stack.shape == (2,) and stack[0] == pytest.approx(deg, abs=1e-8) and stack[1] == pytest.approx(0.0)


def test_pose_error_is_translation_and_angle():
    a, b = np.eye(4), np.eye(4)
    b[:3, 3] = (3.0, 4.0, 0.0)
    b[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    dt, dr = pose_error(b, a)
    assert dt == pytest.approx(5.0) and dr == pytest.approx(30.0)


def test_quaternions_match_scipy_and_round_trip():
    """matrix_to_quat / quat_to_matrix (numpy, so a cold locate needs no scipy.spatial) against scipy's Rotation,
    near 0° and 180° about each axis included; w ≥ 0 as TUM rows are written."""
    from threedeg.geometry import matrix_to_quat, quat_to_matrix

    edge = Rotation.from_rotvec(np.array([[np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [0, 0, 0],
                                          [np.pi - 1e-9, 0, 0], [1e-9, 0, 0], [1, 1, 1]]))
    R = np.concatenate([Rotation.random(500, random_state=7).as_matrix(), edge.as_matrix()])
    q = matrix_to_quat(R)
    ref = Rotation.from_matrix(R).as_quat()
    ref[ref[:, 3] < 0] *= -1.0
    same_sign = np.abs(q - ref).max(axis=1)
    flipped = np.abs(q + ref).max(axis=1)  # w = 0 exactly: both signs are the same rotation
    assert np.all(np.minimum(same_sign, flipped) < 1e-12)
    assert np.all(q[:, 3] >= 0)
    assert np.allclose(quat_to_matrix(q), R, atol=1e-12)
    assert np.allclose(quat_to_matrix(ref * 3.0), R, atol=1e-12)  # unnormalized input is normalized
    assert matrix_to_quat(np.eye(3)).tolist() == [0.0, 0.0, 0.0, 1.0]
