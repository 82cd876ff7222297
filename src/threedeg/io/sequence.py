"""The sequence folder (docs/design.md, "Sequence folder"), read and written as one object.

    DIR/map.pcd  DIR/map_trajectory.tum  DIR/scans/NNNNNN.pcd  DIR/scans.tum  DIR/labels.csv  DIR/meta.json
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from threedeg.errors import InputError
from threedeg.io.files import require_regular_file
from threedeg.io.pointcloud import PointCloud, atomic_write_bytes, list_scans, read_points, write_points
from threedeg.io.trajectory import Trajectory, read_trajectory, write_tum
from threedeg.labels import CLASSES

LABELS = CLASSES  # the values of labels.csv and map_labels.csv


@dataclass
class Sequence:
    root: Path
    map_trajectory: Trajectory | None
    scan_paths: list[Path]
    scan_poses: Trajectory | None
    labels: list[str] | None
    meta: dict = field(default_factory=dict)
    _map: PointCloud | None = None

    @classmethod
    def open(cls, root: str | Path, need_map: bool = False, need_poses: bool = False) -> Sequence:
        root = Path(root)
        if not root.is_dir():
            raise InputError(f"{root}: not a sequence folder (no such directory)")
        scans_dir = root / "scans"
        scan_paths = list_scans(scans_dir) if scans_dir.is_dir() else []
        map_traj = read_trajectory(root / "map_trajectory.tum") if (root / "map_trajectory.tum").exists() else None
        scan_poses = read_trajectory(root / "scans.tum") if (root / "scans.tum").exists() else None
        if scan_poses is not None and scan_paths and len(scan_poses) != len(scan_paths):
            raise InputError(f"{root / 'scans.tum'}: {len(scan_poses)} poses for {len(scan_paths)} scans")
        labels = None
        if (root / "labels.csv").exists():
            labels = _read_labels(root / "labels.csv", len(scan_paths))
        meta = _read_meta(root / "meta.json") if (root / "meta.json").exists() else {}
        if need_map and not (root / "map.pcd").exists():
            raise InputError(f"{root}: no map.pcd")
        if need_poses and (scan_poses is None or not scan_paths):
            raise InputError(f"{root}: needs scans/ and scans.tum (found {len(scan_paths)} scans, "
                             f"{'a' if scan_poses is not None else 'no'} scans.tum)")
        return cls(root, map_traj, scan_paths, scan_poses, labels, meta)

    @property
    def map(self) -> PointCloud:
        if self._map is None:
            self._map = read_points(self.root / "map.pcd")
        return self._map

    def __len__(self) -> int:
        return len(self.scan_paths)

    def scan(self, i: int) -> PointCloud:
        return read_points(self.scan_paths[i], allow_empty=True)

    def scans(self) -> Iterator[PointCloud]:
        for i in range(len(self.scan_paths)):
            yield self.scan(i)

    @property
    def lidar(self):
        from threedeg.lidar import LidarModel, resolve_lidar

        if "lidar" in self.meta:
            return LidarModel.from_dict(self.meta["lidar"], source=str(self.root / "meta.json"))
        return resolve_lidar(None)


def _read_meta(path: Path) -> dict:
    require_regular_file(path)
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise InputError(f"{path}: not valid JSON") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: expected a JSON object, not {type(meta).__name__}")
    if "lidar" in meta and not isinstance(meta["lidar"], dict):
        raise InputError(f"{path}: 'lidar' must be a LiDAR object (beams, fov_down_deg, …), "
                         f"not {type(meta['lidar']).__name__}")
    return meta


def _read_labels(path: Path, n_scans: int) -> list[str]:
    require_regular_file(path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read labels ({exc})") from None
    if rows and rows[0] and rows[0][0].strip().lower() == "scan":
        rows = rows[1:]
    labels = {}
    for k, row in enumerate(rows, 2):
        if not row:
            continue
        if len(row) != 2 or row[1].strip() not in LABELS:
            raise InputError(f"{path}:{k}: expected 'scan,label' with label in {'/'.join(LABELS)}")
        try:
            labels[int(row[0])] = row[1].strip()
        except ValueError:
            raise InputError(f"{path}:{k}: scan index is not an integer") from None
    if n_scans and sorted(labels) != list(range(n_scans)):
        raise InputError(f"{path}: labels cover {len(labels)} scans of {n_scans}")
    return [labels[i] for i in sorted(labels)]


def write_sequence(root: str | Path, map_cloud: PointCloud | np.ndarray, map_poses: np.ndarray,
                   scans: list[PointCloud | np.ndarray], scan_poses: np.ndarray, labels: list[str] | None,
                   meta: dict, map_timestamps=None, scan_timestamps=None,
                   scan_encoding: str = "binary") -> Path:
    """Write a whole sequence folder (each file atomically)."""
    root = Path(root)
    (root / "scans").mkdir(parents=True, exist_ok=True)
    write_points(root / "map.pcd", map_cloud, encoding="binary_compressed")
    write_tum(root / "map_trajectory.tum", map_poses, map_timestamps)
    for i, s in enumerate(scans):
        write_points(root / "scans" / f"{i:06d}.pcd", s, encoding=scan_encoding)
    write_tum(root / "scans.tum", scan_poses, scan_timestamps)
    if labels is not None:
        atomic_write_bytes(root / "labels.csv",
                           ("scan,label\n" + "".join(f"{i},{lab}\n" for i, lab in enumerate(labels))).encode())
    atomic_write_bytes(root / "meta.json", (json.dumps(meta, indent=2) + "\n").encode())
    return root
