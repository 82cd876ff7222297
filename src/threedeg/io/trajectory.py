"""Trajectories: TUM (``t tx ty tz qx qy qz qw``) and KITTI (12 numbers, 3×4 row-major), told apart by
column count, plus plain positions (``x y z`` or ``t x y z``), which carry no heading.

A ``Trajectory`` holds poses ``T_map_sensor`` (N, 4, 4) and timestamps; ``has_orientation`` is False
for positions-only files, in which case the poses use the map's axes (docs/design.md, "The equations").
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from threedeg.errors import InputError
from threedeg.geometry import pose_from_tum, pose_to_tum


@dataclass
class Trajectory:
    poses: np.ndarray  # (N, 4, 4)
    timestamps: np.ndarray  # (N,)
    has_orientation: bool = True

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    @classmethod
    def from_positions(cls, positions: np.ndarray, timestamps=None) -> Trajectory:
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        T = np.tile(np.eye(4), (len(positions), 1, 1))
        T[:, :3, 3] = positions
        ts = np.arange(len(positions), dtype=float) if timestamps is None else np.asarray(timestamps, float)
        return cls(T, ts, has_orientation=False)


def read_trajectory(path: str | Path) -> Trajectory:
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read trajectory ({getattr(exc, 'strerror', None) or exc})") from None
    rows = []
    ncols = None
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if ncols is None:
            ncols = len(parts)
            if ncols not in (3, 4, 8, 12):
                raise InputError(f"{path}:{lineno}: {ncols} columns; expected TUM (8), KITTI (12) or x y z (3/4)")
        elif len(parts) != ncols:
            raise InputError(f"{path}:{lineno}: {len(parts)} columns where earlier lines have {ncols}")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise InputError(f"{path}:{lineno}: a value is not a number") from None
        if not np.all(np.isfinite(vals)):
            raise InputError(f"{path}:{lineno}: NaN or infinite value")
        rows.append(vals)
    if not rows:
        raise InputError(f"{path}: the trajectory has no poses")
    a = np.asarray(rows)
    if ncols == 8:
        q = a[:, 4:8]
        norms = np.linalg.norm(q, axis=1)
        if np.any(norms < 1e-6):
            raise InputError(f"{path}: a quaternion has zero length")
        return Trajectory(pose_from_tum(a[:, 1:8]), a[:, 0])
    if ncols == 12:
        T = np.tile(np.eye(4), (len(a), 1, 1))
        T[:, :3, :4] = a.reshape(-1, 3, 4)
        # Re-orthonormalise rotations written with few digits.
        U, _, Vt = np.linalg.svd(T[:, :3, :3])
        T[:, :3, :3] = U @ Vt
        return Trajectory(T, np.arange(len(a), dtype=float))
    if ncols == 4:
        return Trajectory.from_positions(a[:, 1:4], a[:, 0])
    return Trajectory.from_positions(a)


def write_tum(path: str | Path, poses: np.ndarray, timestamps=None) -> None:
    from threedeg.io.pointcloud import atomic_write_bytes

    poses = np.asarray(poses).reshape(-1, 4, 4)
    ts = np.arange(len(poses), dtype=float) if timestamps is None else np.asarray(timestamps, float)
    rows = np.column_stack([ts, pose_to_tum(poses)])
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [" ".join(f"{v:.9f}" if i == 0 else f"{v:.9g}" for i, v in enumerate(r)) for r in rows]
    atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode())


def write_kitti(path: str | Path, poses: np.ndarray) -> None:
    from threedeg.io.pointcloud import atomic_write_bytes

    poses = np.asarray(poses).reshape(-1, 4, 4)
    lines = [" ".join(f"{v:.9g}" for v in T[:3, :4].reshape(-1)) for T in poses]
    atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode())
