"""``threedeg import``: a bag or a dataset folder → a sequence folder (docs/design.md, "Sequence folder").

    threedeg import BAG --out DIR [--lidar-topic T] [--pose-topic P[:PARENT:CHILD]] [--map MAP] [--labels CSV]
                    [--lidar LIDAR]

- scans: the PointCloud2 topic of a bag (or the scans of a KITTI / plain folder), in the LiDAR frame;
- poses: Odometry / PoseStamped / TF of the bag, SE(3)-interpolated to each scan's stamp (the folder's
  own poses otherwise); poses that do not cover the scans' time span are refused;
- map: the one given, or the scans accumulated along the poses and voxel-filtered;
- map trajectory: the scan poses thinned to one every ``map_spacing_m`` of travel (the submap centres);
- labels: from a CSV (``scan,label``), or derived from the trajectory's topology
  (``threedeg.io.topology_labels``, which says what that can and cannot find);
- meta.json records the LiDAR (given, or detected from the scans) and where everything came from.
The folder is written under a temporary name beside ``--out`` and renamed at the end: no half-written output.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from threedeg.errors import InputError
from threedeg.geometry import thin_by_distance
from threedeg.io.datasets import ScanSource, open_scan_source
from threedeg.io.outputs import check_output_dir, staged_dir
from threedeg.io.pointcloud import PointCloud, read_points, write_points
from threedeg.io.topology_labels import TopologyLabelConfig, derive_labels
from threedeg.labels import CLASSES
from threedeg.lidar import LidarModel, resolve_lidar

GENERATOR = "threedeg import 1"


@dataclass(frozen=True)
class ImportConfig:
    map_voxel_m: float = 0.1  # map resolution; the partitioner thins further with distance
    map_spacing_m: float = 1.0  # travel between submap centres, as the simulator's default
    flush_points: int = 4_000_000  # voxel-filter the accumulating map whenever it grows past this
    labels: TopologyLabelConfig = field(default_factory=TopologyLabelConfig)


def voxel_filter(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """The centroid of the points in each voxel (the map keeps one point per voxel)."""
    if len(points) == 0 or voxel_m <= 0:
        return points
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, points)
    return (sums / counts[:, None]).astype(np.float32)


def _scan_poses(src: ScanSource, bag: Path, pose_topic: str | None) -> tuple[np.ndarray, np.ndarray, dict]:
    from threedeg.io.bags import Bag, BagSource, poses_at, read_poses

    if isinstance(src, BagSource):
        stamps, frame = src.stamps()
        if len(stamps) == 0:
            raise InputError(f"{bag}: the LiDAR topic {src.lidar_topic} has no messages")
        if np.any(np.diff(stamps) < 0):
            raise InputError(f"{bag}: {src.lidar_topic}: header stamps go backwards (scans out of time order)")
        with Bag(bag) as b:
            traj, info = read_poses(b, pose_topic, frame)
        poses = poses_at(traj, stamps, f"{bag}: {info['pose_topic']}")
        info.update(lidar_topic=src.lidar_topic, lidar_frame=frame)
        return poses, stamps, info
    if pose_topic:
        raise InputError(f"{bag}: --pose-topic is for bags; a {src.kind} folder brings its own poses")
    traj = src.trajectory
    if traj is None:
        want = {"kitti": "poses.txt + calib.txt", "folder": "a .tum file beside the scans",
                "sequence": "scans.tum"}.get(src.kind, "poses")
        raise InputError(f"{bag}: no poses for the scans (a {src.kind} folder needs {want})")
    return traj.poses, np.asarray(src.timestamps, dtype=float), {"poses": src.kind}


def _pick_lidar(src: ScanSource, lidar: str | None, where: Path) -> tuple[LidarModel, str]:
    if lidar:
        return resolve_lidar(lidar), "given"
    hint = src.lidar_hint
    if hint is None:
        raise InputError(f"{where}: cannot detect the LiDAR from the scans (no ring field, no clear beam "
                         f"rows); give it with --lidar (a preset name or a LiDAR JSON/YAML file)")
    return hint, "detected"


def cmd_import(bag: Path, out: Path, lidar_topic: str | None = None, pose_topic: str | None = None,
               map: Path | None = None, labels: Path | None = None, lidar: str | None = None,
               config: ImportConfig = ImportConfig()) -> int:
    from threedeg.io.sequence import _read_labels, write_sequence

    bag, out = Path(bag), Path(out)
    # Before any work: --out is new, empty or an earlier import, and holds none of the inputs.
    out = check_output_dir(out, "import", inputs=(bag, map, labels, lidar))
    src = open_scan_source(bag, lidar_topic)
    poses, stamps, info = _scan_poses(src, bag, pose_topic)
    model, lidar_how = _pick_lidar(src, lidar, bag)
    map_given = read_points(map) if map is not None else None  # read early: bad input before any work
    with staged_dir(out) as tmp:
        (tmp / "scans").mkdir()
        chunks: list[np.ndarray] = []
        held = 0
        n = 0
        for scan in src:
            if scan.index >= len(poses):
                raise InputError(f"{bag}: more scans than stamps ({scan.index + 1} > {len(poses)})")
            write_points(tmp / "scans" / f"{scan.index:06d}.pcd", scan.cloud)
            n += 1
            if map_given is None:
                r = np.linalg.norm(scan.cloud.xyz, axis=1)
                pts = scan.cloud.xyz[(r >= model.range_min_m) & (r <= model.range_max_m)].astype(np.float64)
                T = poses[scan.index]
                chunks.append(voxel_filter(pts @ T[:3, :3].T + T[:3, 3], config.map_voxel_m))
                held += len(chunks[-1])
                if held > config.flush_points:
                    chunks = [voxel_filter(np.concatenate(chunks), config.map_voxel_m)]
                    held = len(chunks[0])
        if n != len(poses):
            raise InputError(f"{bag}: read {n} scans but {len(poses)} stamps")
        if map_given is not None:
            map_cloud, map_how = map_given, f"given: {map}"
        else:
            map_pts = voxel_filter(np.concatenate(chunks), config.map_voxel_m) if chunks else np.zeros((0, 3))
            if len(map_pts) == 0:
                raise InputError(f"{bag}: the scans hold no points within the LiDAR's range; no map to build")
            map_cloud, map_how = PointCloud(map_pts), f"accumulated from the scans, {config.map_voxel_m} m voxels"
        if labels is not None:
            label_list, labels_how = _read_labels(Path(labels), n), f"given: {labels}"
        else:
            label_list, labels_how = derive_labels(poses, config.labels), "derived from the trajectory topology"
        keep = thin_by_distance(poses[:, :3, 3], config.map_spacing_m)
        meta = {
            "world": bag.name, "seed": None, "lidar": model.to_dict(), "lidar_source": lidar_how,
            "platform": "unknown", "generator": GENERATOR,
            "source": {"path": str(bag), "kind": src.kind, **info},
            "map": map_how, "labels": labels_how, "label_thresholds": config.labels.to_dict(),
            "map_spacing_m": config.map_spacing_m,
        }
        write_sequence(tmp, map_cloud, poses[keep], [], poses, label_list, meta,
                       map_timestamps=stamps[keep], scan_timestamps=stamps)
    if str(info.get("extrinsic", "")).startswith("none"):
        print(f"note: {info['extrinsic']}", file=sys.stderr)
    counts = {k: label_list.count(k) for k in CLASSES}
    print(f"imported {n} scans, map {len(map_cloud)} points, {len(keep)} map poses, LiDAR "
          f"{model.name} ({model.beams} beams, {lidar_how}), labels {counts} → {out}", file=sys.stdout)
    return 0
