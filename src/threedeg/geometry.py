"""SE(3)/SO(3) helpers in numpy.

A pose is a 4x4 homogeneous matrix ``T_map_sensor``: it maps sensor-frame points into the map. Quaternions are
(x, y, z, w), scalar last, as in TUM files and ROS messages. scipy.spatial is not imported here: it costs a
third of a second of every process's start (it pulls in scipy.sparse and scipy.linalg), and a cold ``locate``
needs only these few formulas.
"""

from __future__ import annotations

import numpy as np


def make_pose(rotation=None, translation=None) -> np.ndarray:
    """A pose from a 3x3 rotation matrix (or anything with ``as_matrix()``, e.g. scipy's Rotation)."""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = rotation.as_matrix() if hasattr(rotation, "as_matrix") else np.asarray(rotation)
    if translation is not None:
        T[:3, 3] = np.asarray(translation, dtype=float)
    return T


def yaw_pose(yaw_rad: float, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Pose with a rotation about z by ``yaw_rad`` (R_z) and a translation."""
    T = yaw_poses(np.array([yaw_rad], dtype=float))[0]
    T[:3, 3] = np.asarray(translation, dtype=float)
    return T


def yaw_poses(yaw_rad: np.ndarray) -> np.ndarray:
    """(H, 4, 4) rotations about z by each of ``yaw_rad`` (H,). Built directly: scipy's Rotation costs
    ~40 µs a call, and a query turns a few hundred seeds."""
    a = np.asarray(yaw_rad, dtype=float).reshape(-1)
    T = np.zeros((len(a), 4, 4))
    T[:, 0, 0] = T[:, 1, 1] = np.cos(a)
    T[:, 1, 0] = np.sin(a)
    T[:, 0, 1] = -T[:, 1, 0]
    T[:, 2, 2] = T[:, 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack of them, shape (..., 4, 4))."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def _times_3x3(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    """points @ M for (N, 3) points, as three scaled-row sums: a BLAS call on a 3-wide matrix is slower and,
    with BLAS threads on a busy CPU, far slower (measured 19 ms for 50k points under load, vs ~1 ms)."""
    return points[:, 0:1] * M[0] + points[:, 1:2] * M[1] + points[:, 2:3] * M[2]


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T to (N, 3) points; keeps the input dtype."""
    R = T[:3, :3].astype(points.dtype, copy=False)
    t = T[:3, 3].astype(points.dtype, copy=False)
    return _times_3x3(points, R.T) + t


def to_local(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map points into the frame of pose T: m_local = Rᵀ (m − t)."""
    R = T[:3, :3].astype(points.dtype, copy=False)
    t = T[:3, 3].astype(points.dtype, copy=False)
    return _times_3x3(points - t, R)


def pose_from_tum(values: np.ndarray) -> np.ndarray:
    """(tx, ty, tz, qx, qy, qz, qw) rows → (N, 4, 4) poses."""
    values = np.atleast_2d(values)
    T = np.tile(np.eye(4), (len(values), 1, 1))
    T[:, :3, :3] = quat_to_matrix(values[:, 3:7])
    T[:, :3, 3] = values[:, :3]
    return T


def pose_to_tum(T: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses → (N, 7) rows tx ty tz qx qy qz qw (qw ≥ 0)."""
    T = np.asarray(T).reshape(-1, 4, 4)
    return np.hstack([T[:, :3, 3], matrix_to_quat(T[:, :3, :3])])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w), normalized here → (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    R = np.empty((*q.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices → (..., 4) unit quaternions (x, y, z, w) with w ≥ 0. Each is solved from the
    largest of 1 + trace and the diagonal's 1 + 2 R_ii − trace (Shepperd), so no division is by a small number."""
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    tr = np.trace(R, axis1=1, axis2=2)
    d = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2], tr], axis=1)
    big = np.argmax(np.hstack([2 * d[:, :3] - tr[:, None], tr[:, None]]), axis=1)
    q = np.empty((len(R), 4))
    for case in range(4):
        m = big == case
        if not m.any():
            continue
        r = R[m]
        if case == 3:  # w largest
            q[m, 3] = 1 + tr[m]
            q[m, 0] = r[:, 2, 1] - r[:, 1, 2]
            q[m, 1] = r[:, 0, 2] - r[:, 2, 0]
            q[m, 2] = r[:, 1, 0] - r[:, 0, 1]
        else:
            i, j, k = case, (case + 1) % 3, (case + 2) % 3
            q[m, i] = 1 + 2 * r[:, i, i] - tr[m]
            q[m, j] = r[:, j, i] + r[:, i, j]
            q[m, k] = r[:, k, i] + r[:, i, k]
            q[m, 3] = r[:, k, j] - r[:, j, k]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape((*shape, 4))


def yaw_of(T: np.ndarray) -> float:
    """Heading: the rotation of the sensor's x axis about the map's z axis, in radians."""
    x_axis = T[:3, 0]
    return float(np.arctan2(x_axis[1], x_axis[0]))


def yaw_of_rotation(R: np.ndarray) -> np.ndarray:
    """Heading of rotation(s) (..., 3, 3): the angle of the rotated x axis about z, radians (yaw_of for stacks)."""
    R = np.asarray(R, dtype=float)
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


def sorted_unique(values: np.ndarray) -> np.ndarray:
    """np.unique of a 1-D array (sorted, each value once): numpy 2's first call of np.unique imports numpy.ma,
    ~20 ms of a cold process's first query."""
    v = np.sort(np.ravel(values))
    if v.dtype.kind == "f" and len(v) and np.isnan(v[-1]):  # NaNs sort last; np.unique makes them one
        return np.unique(v)
    return v[np.concatenate(([True], v[1:] != v[:-1]))] if len(v) else v


def wrap_angle(a):
    """Wrap radians into [-π, π)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def rotation_error_deg(T_a: np.ndarray, T_b: np.ndarray):
    """Geodesic angle ∠(R_aᵀ R_b) in degrees, in [0, 180]: a float for two poses, an array for stacks (…, 4, 4)."""
    Ra = np.asarray(T_a, float)[..., :3, :3]
    Rb = np.asarray(T_b, float)[..., :3, :3]
    R = np.swapaxes(Ra, -1, -2) @ Rb
    # atan2(2 sin θ, 2 cos θ) from the skew part and the trace: exact near 0° and 180° alike (arccos of the trace
    # alone is not), and ~50× cheaper than going through scipy's Rotation in the search's inner loop.
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    ang = np.degrees(np.arctan2(np.linalg.norm(w, axis=-1), np.trace(R, axis1=-2, axis2=-1) - 1.0))
    return float(ang) if R.ndim == 2 else ang


def translation_error(T_a: np.ndarray, T_b: np.ndarray):
    """‖t_a − t_b‖ in metres: a float for two poses, an array for stacks (…, 4, 4)."""
    d = np.linalg.norm(np.asarray(T_a, float)[..., :3, 3] - np.asarray(T_b, float)[..., :3, 3], axis=-1)
    return float(d) if d.ndim == 0 else d


def thin_by_distance(positions: np.ndarray, spacing_m: float, *, from_every_kept: bool = False) -> np.ndarray:
    """Indices of ``positions`` kept in order, the first always: each kept one lies at least ``spacing_m`` from the
    last kept one, or with ``from_every_kept`` from every kept one (a route that passes a place twice keeps it
    once). ``spacing_m`` ≤ 0 keeps all."""
    if spacing_m <= 0 or len(positions) == 0:
        return np.arange(len(positions), dtype=np.int64)
    keep = [0]
    for i in range(1, len(positions)):
        if from_every_kept:
            far = np.min(np.linalg.norm(positions[keep] - positions[i], axis=1)) >= spacing_m
        else:
            far = np.linalg.norm(positions[i] - positions[keep[-1]]) >= spacing_m
        if far:
            keep.append(i)
    return np.asarray(keep, dtype=np.int64)


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) between an estimated and a true pose."""
    return translation_error(T_est, T_true), rotation_error_deg(T_est, T_true)


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query_times: np.ndarray) -> np.ndarray:
    """SE(3) interpolation: slerp on rotations, linear on translations. Query times must lie in range."""
    from scipy.spatial.transform import Rotation, Slerp  # bag import and simulation only

    times = np.asarray(times, dtype=float)
    query_times = np.asarray(query_times, dtype=float)
    slerp = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))
    out = np.tile(np.eye(4), (len(query_times), 1, 1))
    out[:, :3, :3] = slerp(query_times).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(query_times, times, poses[:, k, 3])
    return out
