"""Trajectories: TUM (``t tx ty tz qx qy qz qw``) and KITTI (12 numbers, 3×4 row-major), told apart by
column count, plus plain positions (``x y z`` or ``t x y z``), which carry no heading.

A ``Trajectory`` holds poses ``T_map_sensor`` (N, 4, 4) and timestamps; ``has_orientation`` is False
for positions-only files, in which case the poses use the map's axes (docs/design.md, "The equations").
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from threedeg.errors import InputError
from threedeg.geometry import pose_from_tum, pose_to_tum
from threedeg.io.files import require_regular_file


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


# About a day of poses at 100 Hz: more is not a map trajectory, and it would take minutes and GBs to parse.
MAX_POSES = 10_000_000
MAX_LINE_BYTES = 320  # a KITTI line of 12 doubles at full precision is ~ 300 bytes
# Rotations written with 3 digits are within this of unit length / orthonormal; farther is not a rotation.
UNIT_TOLERANCE = 1e-2


def read_trajectory(path: str | Path) -> Trajectory:
    path = Path(path)
    require_regular_file(path)
    try:
        _check_size(path)
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read trajectory ({getattr(exc, 'strerror', None) or exc})") from None
    a = _parse_rows(path, text.replace(",", " "))
    ncols = a.shape[1]
    if ncols == 8:
        with np.errstate(over="ignore"):  # a quaternion ×1e200 has an infinite norm: refused below
            norms = np.linalg.norm(a[:, 4:8], axis=1)
        if np.any(norms < 1e-6):
            raise InputError(f"{_where(path, text, np.flatnonzero(norms < 1e-6)[0])}: a quaternion has zero length")
        off = ~(np.abs(norms - 1.0) <= UNIT_TOLERANCE)
        if np.any(off):
            i = np.flatnonzero(off)[0]
            raise InputError(f"{_where(path, text, i)}: quaternion of length {norms[i]:.6g}, not a unit "
                             f"quaternion (within {UNIT_TOLERANCE:g})")
        return Trajectory(pose_from_tum(a[:, 1:8]), a[:, 0])
    if ncols == 12:
        T = np.tile(np.eye(4), (len(a), 1, 1))
        T[:, :3, :4] = a.reshape(-1, 3, 4)
        R = T[:, :3, :3]
        det = np.linalg.det(R)
        error = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
        bad = ~((det > 0) & (error <= UNIT_TOLERANCE))
        if np.any(bad):
            i = np.flatnonzero(bad)[0]
            why = (f"determinant {det[i]:.3g}: a reflection, not a rotation" if det[i] <= 0
                   else f"RᵀR differs from I by {error[i]:.3g}")
            raise InputError(f"{_where(path, text, i)}: the 3×3 block is not a rotation ({why})")
        # Re-orthonormalise rotations written with few digits.
        U, _, Vt = np.linalg.svd(R)
        T[:, :3, :3] = U @ Vt
        return Trajectory(T, np.arange(len(a), dtype=float))
    if ncols == 4:
        return Trajectory.from_positions(a[:, 1:4], a[:, 0])
    return Trajectory.from_positions(a)


def _check_size(path: Path) -> None:
    """Refuse a trajectory of more than MAX_POSES lines before parsing it (counted in chunks: memory stays flat)."""
    size = path.stat().st_size
    if size > MAX_POSES * MAX_LINE_BYTES:
        raise InputError(f"{path}: {size / 1e9:.1f} GB is too large for a trajectory (at most {MAX_POSES:,} poses)")
    lines = 0
    with open(path, "rb") as f:
        while chunk := f.read(1 << 24):
            lines += chunk.count(b"\n")
    if lines > MAX_POSES:
        raise InputError(f"{path}: {lines:,} lines; a trajectory of more than {MAX_POSES:,} poses is not "
                         "supported (keep fewer, e.g. one pose every 0.1 m)")


def _parse_rows(path: Path, text: str) -> np.ndarray:
    """The numbers of every pose line as an (N, columns) array. numpy's parser first (5× faster than the
    line loop on 10⁶ poses); anything it does not take cleanly goes through the line loop, which names the
    line of the first problem."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # loadtxt warns on a file of comments only
            a = np.loadtxt(io.StringIO(text), comments="#", ndmin=2, dtype=float)
        if a.size and a.shape[1] in (3, 4, 8, 12) and np.isfinite(a).all():
            return a
    except (ValueError, TypeError, IndexError):
        pass
    return _parse_lines(path, text)


def _parse_lines(path: Path, text: str) -> np.ndarray:
    rows = []
    ncols = None
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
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
    return np.asarray(rows)


def _where(path: Path, text: str, row: int) -> str:
    """``PATH:LINE`` of the pose in row ``row`` (comments and blank lines skipped)."""
    k = -1
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if s and not s.startswith("#"):
            k += 1
            if k == row:
                return f"{path}:{lineno}"
    return str(path)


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
