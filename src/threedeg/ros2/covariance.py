"""The 6 × 6 covariance of an answer, in ROS's order (x, y, z, rotation about the map's X, Y, Z axes).

Point-to-plane Gauss–Newton at the verified pose (docs/design.md, "ROS 2 node"): each inlier i (scan point p_i
moved to m_i = R p_i + t, nearest map point q_i with normal n_i) has the residual r_i = n_iᵀ(m_i − q_i) and, for a
shift δt and a turn δθ about fixed axes through the sensor, the Jacobian J_i = [n_iᵀ, ((m_i − t) × n_i)ᵀ]; then
Σ = σ² (Σ_i J_iᵀ J_i)⁻¹ with σ² = Σ r_i² / (N − 6), plus a floor for what the residuals cannot show (the map's
own error). A direction without any information (a lone plane's in-plane shift) gets a large variance, not an
infinite one; a corridor's axis, held only by the estimated normals' noise, a loose one (tests/test_ros2_covariance.py).
"""

from __future__ import annotations

import numpy as np

FLOOR_M = 0.05  # the map's own error (its voxels, a SLAM map's drift) is not in the residuals
FLOOR_DEG = 0.5
UNCONSTRAINED_VARIANCE = 1e4  # m² or rad²: what a direction without information gets
SAMPLE_POINTS = 4000  # scan points looked at (an even stride): enough for six parameters, a few ms


def pose_covariance(prepared, points: np.ndarray, pose: np.ndarray, inlier_m: float, plane_m: float) -> np.ndarray:
    """(6, 6) covariance of ``pose`` (T_map_sensor) from the sensor-frame ``points`` against ``prepared``
    (threedeg.refine.PreparedMap); the floor alone when fewer than 7 points are inliers."""
    from threedeg.refine import probe_points

    pts = probe_points(np.asarray(points, dtype=np.float64)[:, :3], SAMPLE_POINTS)
    R, t = pose[:3, :3], pose[:3, 3]
    moved = pts @ R.T + t
    d, plane, idx = prepared.nearest(moved, inlier_m)
    inl = (d <= inlier_m) & (plane <= plane_m)
    floor = np.diag([FLOOR_M ** 2] * 3 + [np.radians(FLOOR_DEG) ** 2] * 3)
    if inl.sum() < 7:
        return floor
    m = moved[inl]
    n = prepared.normals_of(idx[inl])
    r = np.einsum("ij,ij->i", m - prepared.points[idx[inl]], n)
    J = np.hstack([n, np.cross(m - t, n)])
    sigma2 = float(r @ r) / (len(r) - 6)
    w, v = np.linalg.eigh(J.T @ J)
    inv = np.where(w > 1e-9 * max(w[-1], 1e-12), 1.0 / np.maximum(w, 1e-300), 0.0)
    cov = sigma2 * (v * inv) @ v.T
    # A direction without information: its variance is large rather than infinite (ROS readers want numbers).
    cov += UNCONSTRAINED_VARIANCE * (v * (inv == 0)) @ v.T
    return 0.5 * (cov + cov.T) + floor
