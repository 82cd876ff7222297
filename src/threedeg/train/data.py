"""Training data: the range images of a sequence folder, computed once and cached.

For each sequence: the query scans (images, poses, labels) and the map submaps at the map trajectory's
poses (threedeg.partition, as the database does at query time), with their labels: map_labels.csv when the
folder has one (the simulator labels every place from the world's topology), else the label of the nearest
scan. Positives are then drawn from both, so the network learns to match a live scan against a submap.
"""

from __future__ import annotations

import csv
import hashlib
import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from threedeg.config import BuildConfig
from threedeg.errors import InputError
from threedeg.io.sequence import Sequence
from threedeg.lidar import LidarModel
from threedeg.model.config import CLASSES
from threedeg.partition import MapPartitioner, PartitionConfig
from threedeg.projection import RangeImageSpec, project

# Bumped whenever the images of the same files and settings would change. 2: the key also holds the partition
# settings; caches of version 1 were made by an earlier partitioner whose submaps left 16 % of the pixels
# empty (val-tunnel-5: 84 % valid vs 99 % from the partitioner the database uses), so a model trained and
# validated on them met other submaps at run time.
CACHE_VERSION = 2


@dataclass
class SequenceImages:
    name: str
    scan_images: np.ndarray  # (Ns, H, W) float32
    scan_poses: np.ndarray  # (Ns, 4, 4)
    scan_labels: np.ndarray  # (Ns,) int64 index into CLASSES, −1 unknown
    map_images: np.ndarray  # (Nm, H, W)
    map_poses: np.ndarray  # (Nm, 4, 4)
    map_labels: np.ndarray  # (Nm,) int64

    @property
    def images(self) -> np.ndarray:
        """Scans first, then submaps (the item index used by the sampler)."""
        return np.concatenate([self.scan_images, self.map_images])

    @property
    def poses(self) -> np.ndarray:
        return np.concatenate([self.scan_poses, self.map_poses])

    @property
    def labels(self) -> np.ndarray:
        return np.concatenate([self.scan_labels, self.map_labels])

    @property
    def is_scan(self) -> np.ndarray:
        return np.r_[np.ones(len(self.scan_images), bool), np.zeros(len(self.map_images), bool)]


def open_training_sequence(root: Path) -> Sequence:
    """A sequence folder with scans, poses and a map; InputError naming what is missing."""
    root = Path(root)
    seq = Sequence.open(root, need_poses=True)
    if not (root / "map.pcd").exists() or seq.map_trajectory is None:
        raise InputError(f"{root}: needs map.pcd and map_trajectory.tum to draw positives from the map")
    return seq


def check_lidar(seq: Sequence, lidar: LidarModel, what: str = "the model") -> None:
    """Accept a sequence of another LiDAR whose vertical FOV the model's image covers well enough: its scans and
    submaps are projected into the model's image, as the database does at run time (one model, 16–128 beams)."""
    if seq.lidar.matches(lidar):
        return
    share = RangeImageSpec.beams(lidar).fov_share(seq.lidar)  # the model's image: one row per beam of its LiDAR
    if share < BuildConfig.min_fov_overlap:
        raise InputError(f"{seq.root / 'meta.json'}: data recorded with LiDAR '{seq.lidar.name}' "
                         f"({seq.lidar.fov_down_deg:+.1f}°…{seq.lidar.fov_up_deg:+.1f}°) covers only "
                         f"{100 * share:.0f}% of the vertical FOV of {what} ('{lidar.name}')")


def _cache_key(root: Path, spec: RangeImageSpec, partition: PartitionConfig) -> str:
    part = {k: v for k, v in asdict(partition).items() if k != "workers"}
    h = hashlib.sha256()
    h.update(json.dumps({"v": CACHE_VERSION, "spec": spec.to_dict(), "root": str(root.resolve()),
                         "partition": part}, sort_keys=True).encode())
    for name in ("map.pcd", "map_trajectory.tum", "scans.tum", "labels.csv"):
        p = root / name
        if p.exists():
            st = p.stat()
            h.update(f"{name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:20]


def read_map_labels(root: Path, n_places: int) -> np.ndarray | None:
    """map_labels.csv (``place,label``) as indices into CLASSES, or None when the folder has none.

    Why not the nearest scan's label: queries do not cover the whole map, and on the simulated worlds the
    nearest scan's label disagreed with the place's own label on 2–5 % of places (mine-0: 27 of 619).
    """
    path = Path(root) / "map_labels.csv"
    if not path.exists():
        return None
    try:
        rows = [r for r in csv.reader(path.read_text().splitlines()) if r]
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read labels ({exc})") from None
    if rows and rows[0][0].strip().lower() == "place":
        rows = rows[1:]
    labels = {}
    for k, row in enumerate(rows, 2):
        if len(row) != 2 or row[1].strip() not in CLASSES:
            raise InputError(f"{path}:{k}: expected 'place,label' with label in {'/'.join(CLASSES)}")
        try:
            labels[int(row[0])] = CLASSES.index(row[1].strip())
        except ValueError:
            raise InputError(f"{path}:{k}: place index is not an integer") from None
    if sorted(labels) != list(range(n_places)):
        raise InputError(f"{path}: labels cover {len(labels)} places of the {n_places} in map_trajectory.tum")
    return np.array([labels[i] for i in range(n_places)], np.int64)


def load_sequence_images(root: Path, spec: RangeImageSpec, cache_dir: Path | None = None,
                         workers: int = 2, partition: PartitionConfig | None = None) -> SequenceImages:
    """Images of one sequence (from the cache when present), submaps cut as the database cuts them
    (`partition`, default PartitionConfig()). No pickle anywhere."""
    root = Path(root)
    seq = open_training_sequence(root)
    partition = replace(partition or PartitionConfig(), workers=workers)
    cache = None
    if cache_dir is not None:
        cache = Path(cache_dir) / f"{root.name}-{_cache_key(root, spec, partition)}.npz"
        if cache.exists():
            with np.load(cache, allow_pickle=False) as z:
                out = SequenceImages(root.name, *(z[k] for k in ("scan_images", "scan_poses", "scan_labels",
                                                                 "map_images", "map_poses", "map_labels")))
            # Labels are read fresh (cheap): a relabelled map_labels.csv needs no new images.
            place_labels = read_map_labels(root, len(out.map_poses))
            if place_labels is not None:
                out.map_labels = place_labels
            return out
    scan_images = np.stack([project(seq.scan(i).finite().xyz, spec) for i in range(len(seq))])
    scan_poses = seq.scan_poses.poses
    if seq.labels is not None:
        scan_labels = np.array([CLASSES.index(lab) for lab in seq.labels], np.int64)
    else:
        scan_labels = np.full(len(seq), -1, np.int64)
    part = MapPartitioner(seq.map.xyz, seq.lidar, partition)
    map_poses = seq.map_trajectory.poses
    map_images = np.stack([project(s, spec) for s in part.submaps(map_poses)])
    map_labels = read_map_labels(root, len(map_poses))
    if map_labels is None:  # no place labels: a submap takes the label of the nearest scan
        _, nearest = cKDTree(scan_poses[:, :3, 3]).query(map_poses[:, :3, 3])
        map_labels = scan_labels[nearest]
    out = SequenceImages(root.name, scan_images.astype(np.float32), scan_poses, scan_labels,
                         map_images.astype(np.float32), map_poses, map_labels)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(".tmp.npz")
        np.savez(tmp, scan_images=out.scan_images, scan_poses=out.scan_poses, scan_labels=out.scan_labels,
                 map_images=out.map_images, map_poses=out.map_poses, map_labels=out.map_labels)
        tmp.rename(cache)
    return out
