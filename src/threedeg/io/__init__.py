"""Readers and writers: point clouds, trajectories, sequence folders; scan sources over folders, datasets and
bags (``threedeg.io.datasets.open_scan_source``); ``threedeg import`` (``threedeg.io.importer``)."""

from threedeg.io.pointcloud import PointCloud, list_scans, read_points, write_points
from threedeg.io.sequence import LABELS, Sequence, write_sequence
from threedeg.io.trajectory import Trajectory, read_trajectory, write_kitti, write_tum

__all__ = [
           "LABELS",
           "PointCloud",
           "Sequence",
           "Trajectory",
           "list_scans",
           "read_points",
           "read_trajectory",
           "write_kitti",
           "write_points",
           "write_sequence",
           "write_tum",
]
