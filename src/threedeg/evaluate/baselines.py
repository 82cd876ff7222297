"""Re-localizers to compare with, behind one small interface, on the same map and the same queries.

    method.set_map(map_points, trajectory)      # once per map
    method.query(scan_points, k) -> [Candidate]  # ranked guesses: a place and a yaw, or a full pose

Every method's candidates then go through the *same* refinement and verification as the engine
(``threedeg.refine``, see ``threedeg.evaluate.runner``), so the comparison is about choosing the place and
the yaw, which is the hard part (docs/design.md, "The pipeline").

* ``NetworkMethod`` — our descriptor network (``oreos``, ``3deg`` or ``3deg-eq`` model folder) through
  ``threedeg.model.runtime``: submaps → range images → q, w; a k-d tree over q; yaw from the model.
* ``ScanContextMethod`` — Kim & Kim, IROS 2018 (``threedeg.evaluate.scan_context``) on the same submaps.
* ``FpfhRansacMethod`` — FPFH features + RANSAC against the whole map with the settings of
  hdl_global_localization (koide3, config/general_config.yaml, fpfh_config.yaml, ransac_config.yaml:
  0.5 m voxels for map and scan, normals within 2 m, FPFH within 8 m, 1 m correspondences, 0.5 edge-length
  similarity), through Open3D (the ``baselines`` extra).
* ``KissMatcherMethod`` — KISS-Matcher (Lim et al., ICRA 2025; pip ``kiss-matcher``) scan-to-map.
* FAST-LIO localization and LIO-SAM re-localization need an initial guess and so cannot answer this
  question at all; they are listed as NA (``NOT_APPLICABLE``), as the paper's Table I does.

Optional libraries are imported only when a method is built; a missing one raises ``MethodUnavailable``
with the reason, which the benchmark prints as NA.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from threedeg.geometry import invert, yaw_pose
from threedeg.io.trajectory import Trajectory
from threedeg.lidar import LidarModel, resolve_lidar


class MethodUnavailable(RuntimeError):
    """The method cannot run here (a library is missing); the message is the reason shown as NA."""


@dataclass
class Candidate:
    place: int | None  # index into the map trajectory (None: a pose not tied to a place)
    yaw_rad: float  # δθ with T_place_query ≈ R_z(δθ) (before refinement)
    initial_pose: np.ndarray  # T0 = T_map_place · R_z(δθ), or a global registration's estimate
    distance: float  # descriptor distance (smaller = better); seeds the refinement's coarse threshold


#: Methods that need an initial guess: the question "where am I, with no prior?" is outside their scope.
NOT_APPLICABLE = {
    "FAST-LIO (localization)": "tracks from a given initial pose; no global re-localization without a guess",
    "LIO-SAM (re-localization)": "re-localizes only from an initial guess (e.g. set by hand in RViz)",
}


def _place_candidate(poses: np.ndarray, place: int, yaw_rad: float, distance: float) -> Candidate:
    return Candidate(int(place), float(yaw_rad), poses[place] @ yaw_pose(float(yaw_rad)), float(distance))


def _pose_candidate(poses: np.ndarray, tree: cKDTree, T: np.ndarray, distance: float) -> Candidate:
    """A full-pose estimate, tied to its nearest place so that recall@k and yaw can be scored alike."""
    _, place = tree.query(T[:3, 3])
    R = invert(poses[place])[:3, :3] @ T[:3, :3]
    return Candidate(int(place), float(np.arctan2(R[1, 0], R[0, 0])), np.asarray(T, float), float(distance))


class Method:
    name = "method"
    needs_submaps = False

    def set_map(self, map_points: np.ndarray, trajectory: Trajectory) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def query(self, scan_points: np.ndarray, k: int) -> list[Candidate]:  # pragma: no cover - interface
        raise NotImplementedError


# ------------------------------------------------------------------------------------- our network
class NetworkMethod(Method):
    """Our descriptor network through the ONNX runtime only (no engine, no torch)."""

    def __init__(self, model_dir: str | Path | None = None, lidar: LidarModel | None = None, name: str | None = None,
                 partition_config=None):
        from threedeg.model.runtime import DescriptorModel

        self.model = DescriptorModel.load(model_dir)
        self.lidar = lidar or self.model.lidar
        self.name = name or self.model.variant
        self.partition_config = partition_config

    def set_map(self, map_points, trajectory):
        from threedeg.partition import MapPartitioner, PartitionConfig

        self.poses = np.asarray(trajectory.poses, float)
        part = MapPartitioner(map_points, self.lidar, self.partition_config or PartitionConfig())
        images = np.stack([self.model.image(s) for s in part.submaps(self.poses)]).astype(np.float32)
        d = self.model.describe(images)
        self.q, self.w = d.q, d.w
        self.tree = cKDTree(self.q)

    def query(self, scan_points, k):
        d = self.model.describe(self.model.image(np.asarray(scan_points, np.float32))[None])
        k = min(k, len(self.q))
        dist, idx = self.tree.query(d.q[0], k=k)
        idx, dist = np.atleast_1d(idx), np.atleast_1d(dist)
        yaw = self.model.yaw(d.w[0], self.w[idx]).yaw_rad
        return [_place_candidate(self.poses, i, y, s) for i, y, s in zip(idx, yaw, dist)]


# ------------------------------------------------------------------------------------- Scan Context
class ScanContextMethod(Method):
    """Scan Context on the same submaps as the engine; the scan is cropped to the submaps' radius so that
    both sides of the comparison see the same extent."""

    name = "Scan Context"

    def __init__(self, lidar: LidarModel | None = None, config=None, partition_config=None):
        from threedeg.partition import PartitionConfig

        self.lidar = lidar or resolve_lidar(None)
        self.partition_config = partition_config or PartitionConfig()
        from threedeg.evaluate.scan_context import ScanContextConfig

        self.config = config or ScanContextConfig(max_range_m=self.partition_config.radius_m)

    def set_map(self, map_points, trajectory):
        from threedeg.evaluate.scan_context import ScanContextIndex
        from threedeg.partition import MapPartitioner

        self.poses = np.asarray(trajectory.poses, float)
        part = MapPartitioner(map_points, self.lidar, self.partition_config)
        self.index = ScanContextIndex(part.submaps(self.poses), self.config)

    def query(self, scan_points, k):
        return [_place_candidate(self.poses, i, y, d) for i, d, y in self.index.query(scan_points, k)]


# ------------------------------------------------------------------------------------- global registration
def _import_open3d():
    try:
        import open3d
    except ImportError as exc:
        if "libusb" in str(exc):  # the wheel links libusb-1.0 (Debian/Ubuntu: apt-get install libusb-1.0-0)
            raise MethodUnavailable(f"Open3D cannot load libusb-1.0 ({exc}); apt-get install libusb-1.0-0") \
                from None
        raise MethodUnavailable(f"Open3D is not installed or cannot load ({exc}); "
                                "pip install 'threedeg[baselines]'") from None
    except OSError as exc:
        raise MethodUnavailable(f"Open3D cannot load a system library ({exc}); apt-get install libusb-1.0-0") \
            from None
    return open3d


@dataclass(frozen=True)
class FpfhRansacConfig:
    """hdl_global_localization's defaults (see the module docstring)."""

    voxel_m: float = 0.5
    normal_radius_m: float = 2.0
    fpfh_radius_m: float = 8.0
    max_correspondence_m: float = 1.0
    similarity_threshold: float = 0.5
    max_iterations: int = 100_000  # hdl allows 10⁶ with a matching budget; Open3D stops at the confidence
    confidence: float = 0.999


class FpfhRansacMethod(Method):
    name = "FPFH + RANSAC"

    def __init__(self, config: FpfhRansacConfig = FpfhRansacConfig()):
        self.o3d = _import_open3d()
        self.o3d.utility.set_verbosity_level(self.o3d.utility.VerbosityLevel.Error)
        self.config = config

    def _features(self, points):
        o3d, c = self.o3d, self.config
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)[:, :3]))
        pcd = pcd.voxel_down_sample(c.voxel_m)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamRadius(c.normal_radius_m))
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            pcd, o3d.geometry.KDTreeSearchParamRadius(c.fpfh_radius_m))
        return pcd, fpfh

    def set_map(self, map_points, trajectory):
        self.poses = np.asarray(trajectory.poses, float)
        self.tree = cKDTree(self.poses[:, :3, 3])
        self.map_pcd, self.map_fpfh = self._features(map_points)

    def query(self, scan_points, k):
        reg = self.o3d.pipelines.registration
        c = self.config
        scan_pcd, scan_fpfh = self._features(scan_points)
        res = reg.registration_ransac_based_on_feature_matching(
            scan_pcd, self.map_pcd, scan_fpfh, self.map_fpfh, True, c.max_correspondence_m,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(1.0 - c.similarity_threshold),
             reg.CorrespondenceCheckerBasedOnDistance(c.max_correspondence_m)],
            reg.RANSACConvergenceCriteria(c.max_iterations, c.confidence))
        if res.fitness <= 0:
            return []
        return [_pose_candidate(self.poses, self.tree, np.asarray(res.transformation), 1.0 - res.fitness)]


class KissMatcherMethod(Method):
    name = "KISS-Matcher"

    def __init__(self, voxel_m: float = 0.5):
        try:
            import kiss_matcher
        except ImportError as exc:
            raise MethodUnavailable(f"kiss-matcher is not installed ({exc}); pip install kiss-matcher") from None
        self.km = kiss_matcher
        self.voxel_m = voxel_m

    def set_map(self, map_points, trajectory):
        self.poses = np.asarray(trajectory.poses, float)
        self.tree = cKDTree(self.poses[:, :3, 3])
        self.map_points = np.ascontiguousarray(np.asarray(map_points, np.float32)[:, :3])

    def query(self, scan_points, k):
        matcher = self.km.KISSMatcher(self.km.KISSMatcherConfig(self.voxel_m))
        sol = matcher.estimate(np.ascontiguousarray(np.asarray(scan_points, np.float32)[:, :3]), self.map_points)
        inliers = matcher.get_num_final_inliers()
        if not sol.valid or inliers <= 0:
            return []
        T = np.eye(4)
        T[:3, :3] = np.asarray(sol.rotation)
        T[:3, 3] = np.asarray(sol.translation).reshape(3)
        return [_pose_candidate(self.poses, self.tree, T, 1.0 / (1.0 + inliers))]


def build_method(name: str, *, model_dir: str | Path | None = None, lidar: LidarModel | None = None) -> Method:
    """A method by its benchmark name: oreos/3deg/3deg-eq (with ``model_dir``), scan-context, fpfh-ransac,
    kiss-matcher. Raises ``MethodUnavailable`` for a missing library, ``KeyError`` for an unknown name."""
    key = name.lower().replace("_", "-").replace(" ", "-")
    if key in ("oreos", "3deg", "3deg-eq", "network"):
        return NetworkMethod(model_dir, lidar, name=None if key == "network" else name)
    if key == "scan-context":
        return ScanContextMethod(lidar)
    if key in ("fpfh-ransac", "fpfh"):
        return FpfhRansacMethod()
    if key == "kiss-matcher":
        return KissMatcherMethod()
    raise KeyError(name)
