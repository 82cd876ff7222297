"""The answer's covariance (threedeg.ros2.covariance; numpy only): small where surfaces pin the pose down, loose
along a featureless corridor's axis, in ROS's order (x, y, z, roll, pitch, yaw)."""

from __future__ import annotations

import numpy as np

from threedeg.refine import PreparedMap, RefineConfig
from threedeg.ros2.covariance import FLOOR_DEG, FLOOR_M, UNCONSTRAINED_VARIANCE, pose_covariance


def _surfaces(rng, closed: bool) -> np.ndarray:
    """A 4 m wide, 3 m high corridor along x (open ends), or the same closed by end walls at x = ±6 m."""
    n = 6000
    x, y, z = rng.uniform(-6, 6, n), rng.uniform(-2, 2, n), rng.uniform(0, 3, n)
    parts = [np.c_[x, np.full(n, -2.0), z], np.c_[x, np.full(n, 2.0), z], np.c_[x, y, np.zeros(n)],
             np.c_[x, y, np.full(n, 3.0)]]
    if closed:
        parts += [np.c_[np.full(n, -6.0), y, z], np.c_[np.full(n, 6.0), y, z]]
    return np.vstack(parts)


def _covariance(closed: bool, noise_m: float = 0.01) -> np.ndarray:
    rng = np.random.default_rng(0)
    world = _surfaces(rng, closed)
    prepared = PreparedMap(world, RefineConfig(map_voxel_m=0.1))
    pose = np.eye(4)
    pose[:3, 3] = [0.5, 0.3, 1.2]
    scan = (world[::3] - pose[:3, 3]) + rng.normal(0, noise_m, (len(world[::3]), 3))  # the sensor frame
    return pose_covariance(prepared, scan, pose, inlier_m=0.5, plane_m=0.2)


def test_a_closed_room_pins_every_axis_down_and_a_corridor_leaves_its_axis_loose():
    floor = np.diag([FLOOR_M ** 2] * 3 + [np.radians(FLOOR_DEG) ** 2] * 3)
    room, corridor = _covariance(True), _covariance(False)
    for cov in (room, corridor):
        assert cov.shape == (6, 6) and np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
        assert np.all(np.diag(cov)[:3] < 2 * FLOOR_M ** 2)  # 1 cm residuals on thousands of points: the floor rules
    room, corridor = np.diag(room - floor), np.diag(corridor - floor)  # what the registration itself says
    assert room[0] < 3 * room[1] and room[1] < 3 * room[0]  # walls all round: x as well known as y
    assert corridor[0] > 100 * corridor[1]  # only the estimated normals' noise holds x along the corridor
    # Noisier residuals, a larger covariance (σ² scales it).
    quiet, noisy = np.diag(_covariance(True, 0.01) - floor), np.diag(_covariance(True, 0.05) - floor)
    assert np.all(noisy > 10 * quiet)


def test_a_direction_without_any_surface_gets_the_large_variance():
    rng = np.random.default_rng(1)
    n = 4000
    plane = np.c_[rng.uniform(-10, 10, n), rng.uniform(-10, 10, n), np.zeros(n)]  # a floor and nothing else
    prepared = PreparedMap(plane, RefineConfig(map_voxel_m=0.2))
    pose = np.eye(4)
    pose[2, 3] = 1.0
    cov = pose_covariance(prepared, plane[::2] - pose[:3, 3], pose, inlier_m=0.5, plane_m=0.2)
    # Exact normals (0, 0, 1): x, y and the yaw are not observable at all.
    assert cov[0, 0] >= UNCONSTRAINED_VARIANCE and cov[1, 1] >= UNCONSTRAINED_VARIANCE
    assert cov[5, 5] >= UNCONSTRAINED_VARIANCE and cov[2, 2] < 2 * FLOOR_M ** 2
