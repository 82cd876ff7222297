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
