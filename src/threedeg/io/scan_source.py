"""The scan-source contract shared by every adapter (``threedeg.io.datasets`` for folders, ``threedeg.io.bags``
for bags): an iterable of ``Scan`` in time order, with what the source knows of its sensor and poses."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from threedeg.io.pointcloud import PointCloud
from threedeg.io.trajectory import Trajectory
from threedeg.lidar import LidarModel


@dataclass
class Scan:
    index: int
    timestamp: float  # seconds
    cloud: PointCloud  # sensor frame
    pose: np.ndarray | None = None  # T_map_sensor (4, 4) when the source knows it


class ScanSource:
    """Base of every adapter: an iterable of ``Scan`` in time order."""

    path: Path
    kind: str = "scans"

    def __len__(self) -> int:
        raise TypeError(f"{self.kind} source has no known length")

    def __iter__(self) -> Iterator[Scan]:
        raise NotImplementedError

    @property
    def lidar_hint(self) -> LidarModel | None:
        return None

    @property
    def trajectory(self) -> Trajectory | None:
        return None
