"""Scan sources: one contract, one adapter per kind of input.

    src = open_scan_source(path, lidar_topic=None)
    len(src)                      # scans in the source (TypeError where unknown)
    for scan in src: scan.index, scan.timestamp, scan.cloud (PointCloud, sensor frame), scan.pose
    src.lidar_hint                # LidarModel | None: what the source says (or shows) about its sensor
    src.trajectory                # Trajectory | None: the poses of the scans (T_map_sensor), when known

Adapters, told apart by what the path holds:
    FolderSource    a plain folder of PCD/PLY/BIN/NPY scans, optionally with one ``*.tum`` trajectory
                    (or ``poses.txt``, TUM or KITTI rows; one line per scan, same order) beside them
    SequenceSource  a sequence folder (docs/design.md, "Sequence folder"): scans/ + scans.tum + meta.json
    KittiSource     the KITTI odometry layout: velodyne/*.bin + poses.txt (camera frame) + calib.txt (Tr)
    BagSource       a ROS 1 ``.bag`` or a ROS 2 bag folder (sqlite3 or mcap), through ``threedeg.io.bags``
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from threedeg.errors import InputError
from threedeg.io.bags import BagSource
from threedeg.io.files import require_regular_file
from threedeg.io.pointcloud import SUFFIXES, PointCloud, list_scans, read_points
from threedeg.io.scan_source import Scan, ScanSource
from threedeg.io.trajectory import Trajectory, read_trajectory
from threedeg.lidar import LidarModel


def _pose_at(traj: Trajectory | None, i: int) -> np.ndarray | None:
    return None if traj is None else traj.poses[i]


class _FileListSource(ScanSource):
    """Scans in files, one per scan, with optional per-scan poses and timestamps."""

    def __init__(self, path: Path, files: list[Path], traj: Trajectory | None, timestamps: np.ndarray):
        self.path = path
        self.files = files
        self._traj = traj
        self.timestamps = timestamps
        self._hint: LidarModel | bool | None = False  # False: not computed yet

    def __len__(self) -> int:
        return len(self.files)

    def read(self, i: int) -> PointCloud:
        return read_points(self.files[i], allow_empty=True)

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self.files)):
            yield Scan(i, float(self.timestamps[i]), self.read(i), _pose_at(self._traj, i))

    @property
    def trajectory(self) -> Trajectory | None:
        return self._traj

    @property
    def lidar_hint(self) -> LidarModel | None:
        if self._hint is False:
            self._hint = self._detect()
        return self._hint

    def _detect(self) -> LidarModel | None:
        """Detect the sensor from a few scans; None when they do not show it (e.g. no rings, sparse)."""
        from threedeg.io.lidar_detect import detect_lidar_or_none

        if not self.files:
            return None
        picks = np.unique(np.linspace(0, len(self.files) - 1, min(3, len(self.files))).astype(int))
        return detect_lidar_or_none([self.read(int(i)) for i in picks])


def _timestamps_from_names(files: list[Path]) -> np.ndarray | None:
    """Stems like ``1612345678.123456`` or ``1612345678123456789`` (ns) are times; else None."""
    try:
        vals = np.array([float(p.stem) for p in files])
    except ValueError:
        return None
    if len(vals) == 0 or np.any(np.diff(vals) <= 0) or vals[0] < 1e8:
        return None
    if vals[0] > 1e17:  # nanoseconds
        vals = vals * 1e-9
    elif vals[0] > 1e14:  # microseconds
        vals = vals * 1e-6
    return vals


class FolderSource(_FileListSource):
    """A plain folder of PCD/PLY/BIN/NPY scans (sorted by the number in the name), optional ``*.tum``."""

    kind = "folder"

    def __init__(self, path: Path):
        files = list_scans(path)
        if not files:
            raise InputError(f"{path}: no scans ({', '.join(SUFFIXES)} files) in the folder")
        tums = sorted(p for p in path.glob("*.tum") if not p.name.startswith("."))
        if len(tums) > 1:
            raise InputError(f"{path}: {len(tums)} .tum files ({', '.join(p.name for p in tums)}); keep one")
        if not tums and (path / "poses.txt").exists():
            tums = [path / "poses.txt"]  # TUM or KITTI rows, told apart by column count
        traj = None
        if tums:
            traj = read_trajectory(tums[0])
            if len(traj) != len(files):
                raise InputError(f"{tums[0]}: {len(traj)} poses for {len(files)} scans in {path}")
            stamps = traj.timestamps
        else:
            stamps = _timestamps_from_names(files)
            if stamps is None:
                stamps = np.arange(len(files), dtype=float)
        super().__init__(path, files, traj, np.asarray(stamps, dtype=float))


class SequenceSource(_FileListSource):
    """A sequence folder (docs/design.md, "Sequence folder"); the LiDAR is the one meta.json records."""

    kind = "sequence"

    def __init__(self, path: Path):
        from threedeg.io.sequence import Sequence

        seq = Sequence.open(path)
        if not seq.scan_paths:
            raise InputError(f"{path}: the sequence folder has no scans in scans/")
        self.sequence = seq
        stamps = (seq.scan_poses.timestamps if seq.scan_poses is not None
                  else np.arange(len(seq.scan_paths), dtype=float))
        super().__init__(path, seq.scan_paths, seq.scan_poses, np.asarray(stamps, dtype=float))

    def _detect(self) -> LidarModel | None:
        if "lidar" in self.sequence.meta:
            return self.sequence.lidar
        return super()._detect()


# ---------------------------------------------------------------- KITTI odometry
def read_kitti_calib(path: Path) -> dict[str, np.ndarray]:
    """calib.txt: lines ``KEY: 12 numbers`` (3×4 row-major) → 4×4 matrices."""
    out: dict[str, np.ndarray] = {}
    require_regular_file(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read calibration ({getattr(exc, 'strerror', None) or exc})") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        if ":" not in line:
            continue
        key, vals = line.split(":", 1)
        try:
            nums = [float(v) for v in vals.split()]
        except ValueError:
            raise InputError(f"{path}:{lineno}: a value is not a number") from None
        if len(nums) == 12:
            T = np.eye(4)
            T[:3, :4] = np.reshape(nums, (3, 4))
            out[key.strip()] = T
    return out


class KittiSource(_FileListSource):
    """KITTI odometry: ``velodyne/NNNNNN.bin``, ``poses.txt`` and ``calib.txt`` in one folder.

    KITTI's poses.txt gives the left camera's pose in the first camera frame, ``T_c0_ci``; calib.txt's
    ``Tr`` maps velodyne points into the camera (``T_cam_velo``). The velodyne poses in the frame of the
    first velodyne scan are therefore ``T_v0_vi = Tr⁻¹ · T_c0_ci · Tr`` (KITTI odometry devkit, readme).
    ``times.txt`` (seconds, one per scan) is used when present. Sequences 11–21 have no poses.
    """

    kind = "kitti"

    def __init__(self, path: Path):
        from threedeg.geometry import invert

        velo = path / "velodyne"
        files = sorted(velo.glob("*.bin"))
        if not files:
            raise InputError(f"{velo}: no .bin scans")
        traj = None
        poses_file = path / "poses.txt"
        if not poses_file.exists() and (path.parent.parent / "poses" / f"{path.name}.txt").exists():
            poses_file = path.parent.parent / "poses" / f"{path.name}.txt"  # dataset/poses/NN.txt layout
        if poses_file.exists():
            cam = read_trajectory(poses_file)
            if len(cam) != len(files):
                raise InputError(f"{poses_file}: {len(cam)} poses for {len(files)} scans in {velo}")
            calib_file = path / "calib.txt"
            if not calib_file.exists():
                raise InputError(f"{path}: poses.txt needs calib.txt (its Tr maps velodyne to camera)")
            calib = read_kitti_calib(calib_file)
            if "Tr" not in calib:
                raise InputError(f"{calib_file}: no 'Tr:' line (velodyne → camera, 12 numbers)")
            Tr = calib["Tr"]
            poses = invert(Tr)[None] @ cam.poses @ Tr[None]
            traj = Trajectory(poses, cam.timestamps)
        stamps = np.arange(len(files), dtype=float) * 0.1  # the HDL-64E spun at 10 Hz
        times = path / "times.txt"
        if times.exists():
            require_regular_file(times)
            try:
                t = np.loadtxt(times, dtype=float, ndmin=1)
            except ValueError:
                raise InputError(f"{times}: not one number per line") from None
            if len(t) != len(files):
                raise InputError(f"{times}: {len(t)} times for {len(files)} scans")
            stamps = t
        if traj is not None:
            traj = Trajectory(traj.poses, stamps)
        super().__init__(path, files, traj, stamps)

    def _detect(self) -> LidarModel | None:
        from threedeg.lidar import PRESETS

        return PRESETS["hdl64e"]  # every KITTI odometry sequence was recorded with a Velodyne HDL-64E


# ---------------------------------------------------------------- dispatch
def is_bag(path: Path) -> bool:
    """A ROS 1 ``.bag`` file, or a ROS 2 bag folder (metadata.yaml, or .db3/.mcap files)."""
    if path.is_file():
        return path.suffix.lower() in (".bag", ".db3", ".mcap")
    if path.is_dir():
        return (path / "metadata.yaml").exists() or any(path.glob("*.db3")) or any(path.glob("*.mcap"))
    return False


def open_scan_source(path: str | Path, lidar_topic: str | None = None) -> ScanSource:
    """Open whatever ``path`` holds as a scan source (module docstring)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if is_bag(path):
        return BagSource(path, lidar_topic=lidar_topic)
    if path.is_file():
        raise InputError(f"{path}: not a bag (.bag, ROS 2 folder) nor a folder of scans")
    if (path / "velodyne").is_dir():
        return KittiSource(path)
    if (path / "scans").is_dir() and ((path / "scans.tum").exists() or (path / "meta.json").exists()):
        return SequenceSource(path)
    return FolderSource(path)

