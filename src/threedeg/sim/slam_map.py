"""How a SLAM-like map is accumulated: scans at slightly wrong poses, averaged into voxel centroids. Shared by the
default map (``threedeg.sim.sequence``) and the map styles (``threedeg.sim.map_styles``)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from threedeg.io.pointcloud import PointCloud


def voxel_keys(p: np.ndarray, voxel: float) -> np.ndarray:
    k = np.floor(p / voxel).astype(np.int64) + (1 << 20)
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


class VoxelMap:
    """Accumulates points into voxel centroids (exact incremental means: sums and counts per voxel)."""

    def __init__(self, voxel_m: float):
        self.voxel = voxel_m
        self.keys = np.zeros(0, dtype=np.int64)
        self.sums = np.zeros((0, 4))
        self.counts = np.zeros(0, dtype=np.int64)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_n = 0

    def add(self, xyz: np.ndarray, intensity: np.ndarray) -> None:
        self._pending.append((xyz.astype(np.float64), intensity.astype(np.float64)))
        self._pending_n += len(xyz)
        if self._pending_n > 2_000_000:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        xyz = np.concatenate([p[0] for p in self._pending])
        inten = np.concatenate([p[1] for p in self._pending])
        self._pending, self._pending_n = [], 0
        keys = np.concatenate([self.keys, voxel_keys(xyz, self.voxel)])
        vals = np.concatenate([self.sums, np.column_stack([xyz, inten])])
        cnt = np.concatenate([self.counts, np.ones(len(xyz), dtype=np.int64)])
        uniq, inv = np.unique(keys, return_inverse=True)
        sums = np.zeros((len(uniq), 4))
        for k in range(4):
            sums[:, k] = np.bincount(inv, weights=vals[:, k], minlength=len(uniq))
        self.keys, self.sums, self.counts = uniq, sums, np.bincount(inv, weights=cnt, minlength=len(uniq)
                                                                      ).astype(np.int64)

    def cloud(self) -> PointCloud:
        self._flush()
        mean = self.sums / np.maximum(self.counts, 1)[:, None]
        return PointCloud(mean[:, :3].astype(np.float32), {"intensity": mean[:, 3].astype(np.float32)})


def perturb_pose(T: np.ndarray, rng: np.random.Generator, sigma_m: float, sigma_deg: float) -> np.ndarray:
    """T turned by a random rotation vector of σ degrees per axis and moved by σ metres per axis."""
    if sigma_m <= 0 and sigma_deg <= 0:
        return T
    out = T.copy()
    rot = Rotation.from_rotvec(np.radians(sigma_deg) * rng.normal(0, 1, 3))
    out[:3, :3] = rot.as_matrix() @ T[:3, :3]
    out[:3, 3] += sigma_m * rng.normal(0, 1, 3)
    return out
