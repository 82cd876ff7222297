"""Refinement: register a scan against the prepared map, seeded by T0, coarse to fine (docs/design.md,
"The pipeline").

small_gicp's "preprocess once, align many": the map is voxel-downsampled once, with normals, covariances,
a k-d tree and Gaussian voxel maps at a few resolutions (``PreparedMap``, built when the database is
loaded); each query only downsamples its own scan and estimates its covariances. A crop around the place
is not needed: correspondences are looked up only near the moved scan points, so the far map costs
nothing (the authors' FRAME code crops because it rebuilds the target for every query).

The one exception is the cold start of a database that stored its normals: the map's covariances (most of a
large map's preparation) are then made on demand, first for the region a registration can reach
(``RegistrationTarget``, the same numbers as the whole map's there), and for the whole map once the regions
would hold half of it, or when asked (``PreparedMap.prepare_registration``; the search asks once its first seed
fails: it will try many places).

Stages (``RefineConfig.stages``): VGICP on 2 m voxels, VGICP on 1 m, then a short GICP at 0.5 m for
precision. The first stage's voxel size follows the candidate's descriptor distance (the 3DEG idea of a
correspondence threshold tied to the descriptor distance: a farther match in descriptor space is expected
to start farther from the truth and needs a wider basin). ``verify`` then accepts or rejects the pose by
its inlier fraction, its point-to-plane residual and its degeneracy (whether the matched surfaces pin the
translation down in every direction).
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import small_gicp

from threedeg.geometry import pose_error as relative_pose_error  # noqa: F401 (the name its callers use)


@dataclass(frozen=True)
class RegistrationStage:
    max_correspondence_m: float  # 0 → derived from the descriptor distance (first stage only)
    registration_type: str = "GICP"  # GICP (against the map's k-d tree) or VGICP (against the voxel map)
    max_iterations: int = 10


@dataclass(frozen=True)
class RefineConfig:
    map_voxel_m: float = 0.4  # map downsampling for registration
    vgicp_voxel_m: float = 1.0  # voxel size of a VGICP stage without vgicp_resolutions_m
    scan_voxel_m: float = 0.5  # scan downsampling per query
    scan_max_range_m: float = 40.0  # beyond this a tunnel scan is sparse and adds little
    # A denser scan is thinned (evenly strided) before the voxel grid: a 128-beam scan then costs what a
    # 16-beam one does, and its 0.5 m voxels still hold dozens of points each.
    scan_max_points: int = 32000  # (a VLP-16 sweep has at most 28,800)
    covariance_neighbors: int = 10
    # First-stage threshold from the descriptor distance d: clip(base + slope·d, lo, hi) metres.
    coarse_base_m: float = 1.5
    coarse_slope_m: float = 3.0
    coarse_range_m: tuple[float, float] = (1.5, 2.0)
    # VGICP first (a voxel lookup: cheap from any seed, and it rejects wrong seeds cheaply), then a short GICP
    # for precision (docs/tuning.md, registration.stages).
    stages: tuple[RegistrationStage, ...] = field(default_factory=lambda: (
        RegistrationStage(0.0, "VGICP", 10),
        RegistrationStage(1.0, "VGICP", 6),
        RegistrationStage(0.5, "GICP", 5),
    ))
    vgicp_resolutions_m: tuple[float, ...] = (1.0, 1.5, 2.0)  # voxel maps prepared once
    min_stage_inliers: float = 0.6  # after a stage, fewer of the scan's points with a correspondence: give up
    coarse_must_help: bool = True  # the coarse stage's pose only where it does not fit clearly worse than the seed
    coarse_check_points: int = 300  # ... on this many of the scan's points
    coarse_check_margin: float = 0.0  # ... by more than this share of them
    num_threads: int = 1  # a query's registrations are small: OpenMP barriers cost more than they give
    probe_points: int = 300  # scan points of the early fitness test before the fine stage
    # A regional target (cold start) holds the map within the scan's reach of the seed plus this travel of the
    # pose during registration (farther: registered again against the whole map) ...
    region_travel_m: float = 6.0
    # ... plus this rim, where a 2 m voxel (3.5 m across) and the covariances' neighbourhoods (~1.5 m) are cut
    region_rim_m: float = 4.0
    # Regions stop, and the whole map is prepared, once they would hold this share of its points in all: a query
    # that needs more than a few registrations pays for the whole map anyway, and the regions before it are waste.
    region_budget: float = 0.5

    def coarse_threshold(self, descriptor_distance: float) -> float:
        lo, hi = self.coarse_range_m
        return float(np.clip(self.coarse_base_m + self.coarse_slope_m * descriptor_distance, lo, hi))


@dataclass(frozen=True)
class VerificationConfig:
    """The accept/reject test of a registered pose (``verify``); why each default: docs/tuning.md."""

    inlier_m: float = 0.6  # an inlier's nearest map point lies within this (about a map voxel)
    plane_m: float = 0.15  # …and the point lies within this of that point's tangent plane
    # Inlier fraction a pose needs, and the largest RMS point-to-plane distance of its inliers. None: the
    # database's calibrated bounds (build-db measures them on the map); the fallbacks serve an uncalibrated one.
    min_fitness: float | None = None
    max_rmse_m: float | None = None
    fallback_min_fitness: float = 0.93
    fallback_max_rmse_m: float = 0.05
    # λ_min of (1/N) Σ n nᵀ over the inliers' map normals (Gelfand et al. 3DIM 2003; Zhang et al. ICRA 2016):
    # ≈ 0 along a direction no surface constrains, e.g. the axis of a featureless corridor. None: the
    # database's calibrated bound (a long drift's right poses are weakly constrained along it).
    min_lambda: float | None = None
    fallback_min_lambda: float = 0.05
    # Below min_lambda the pose is moved slide_m both ways along its weak axis: if the fit falls under
    # slide_ratio of its own each way, the surfaces do pin it there (a rough or bending drift), and it is kept.
    # A featureless corridor fits as well a metre along: degenerate.
    slide_m: float = 1.0  # 0: off (λ alone decides)
    slide_ratio: float = 0.9
    min_scan_points: int = 100
    min_confidence: float = 0.8  # a pose whose calibrated confidence is lower is not an answer ("uncertain")

    def resolved(self, calibration: FitnessCalibration | None = None) -> VerificationConfig:
        """The bounds in force: this config's where set, else the calibration's, else the fallbacks."""
        from dataclasses import replace

        def pick(mine, calibrated, fallback) -> float:
            return float(mine if mine is not None else calibrated if calibration is not None else fallback)

        cal = calibration
        return replace(self, min_fitness=pick(self.min_fitness, cal and cal.gate, self.fallback_min_fitness),
                       max_rmse_m=pick(self.max_rmse_m, cal and cal.max_rmse_m, self.fallback_max_rmse_m),
                       min_lambda=pick(self.min_lambda, cal and cal.min_lambda, self.fallback_min_lambda))


@dataclass(frozen=True)
class PaperRefineConfig:
    """The refinement of the authors' later code (LTU-RAI/FRAME): per query, a 10 m crop of
    the map around the match, 0.75 m voxels, GICP with 3 m correspondences, then VGICP with 1 m. Kept for
    the benchmark's comparison; the target is rebuilt for every query, as there."""

    crop_m: float = 10.0
    voxel_m: float = 0.75
    gicp_m: float = 3.0
    vgicp_m: float = 1.0
    vgicp_voxel_m: float = 1.0
    max_iterations: int = 20  # small_gicp's default
    num_threads: int = 1


def refine_paper(map_points: np.ndarray, scan_points: np.ndarray, T0: np.ndarray, centre: np.ndarray,
                 config: PaperRefineConfig = PaperRefineConfig()) -> np.ndarray:
    """T_map_sensor by the paper's settings (crop + GICP 3 m + VGICP 1 m), target built per query."""
    crop = crop_map(np.asarray(map_points, dtype=np.float64), np.asarray(centre, dtype=np.float64), config.crop_m)
    if len(crop) < 10:
        return np.asarray(T0, dtype=np.float64)
    target, target_tree = small_gicp.preprocess_points(crop, config.voxel_m, 10, config.num_threads)
    source, _ = small_gicp.preprocess_points(np.asarray(scan_points, dtype=np.float64), config.voxel_m, 10,
                                             config.num_threads)
    res = small_gicp.align(target, source, target_tree, init_T_target_source=np.asarray(T0, np.float64),
                           registration_type="GICP", max_correspondence_distance=config.gicp_m,
                           num_threads=config.num_threads, max_iterations=config.max_iterations)
    vmap = small_gicp.GaussianVoxelMap(config.vgicp_voxel_m)
    vmap.insert(target)
    res = small_gicp.align(vmap, source, init_T_target_source=res.T_target_source,
                           max_correspondence_distance=config.vgicp_m, num_threads=config.num_threads,
                           max_iterations=config.max_iterations)
    return np.asarray(res.T_target_source)


class RegistrationTarget:
    """What a registration aligns to: map points with their covariances, their k-d tree and Gaussian voxel maps
    (built on first use). The whole map, or (``centre`` set) the map within ``radius_m`` of a centre, whose
    points, covariances and voxels there are those of the whole map."""

    def __init__(self, cloud: small_gicp.PointCloud, tree: small_gicp.KdTree, resolutions: tuple[float, ...],
                 centre: np.ndarray | None = None, radius_m: float = np.inf):
        self.cloud, self.tree = cloud, tree
        self.centre = None if centre is None else np.asarray(centre, dtype=np.float64)
        self.radius_m = float(radius_m)
        self._resolutions = resolutions
        # A map is published in the dict only once built, so a reader in another thread never sees it half-made;
        # one lock per resolution: the thread that wants one resolution never waits for another's build.
        self._voxelmaps: dict[float, small_gicp.GaussianVoxelMap] = {}
        self._voxel_locks = {float(r): threading.Lock() for r in resolutions}

    def covers(self, centre: np.ndarray, reach_m: float) -> bool:
        """Whether everything within ``reach_m`` of ``centre`` is this target's as it is the whole map's."""
        return self.centre is None or float(np.linalg.norm(np.asarray(centre) - self.centre)) + reach_m \
            <= self.radius_m

    def voxelmap(self, resolution_m: float) -> small_gicp.GaussianVoxelMap:
        """The Gaussian voxel map at the prepared resolution nearest ``resolution_m`` (built on first use)."""
        res = min(self._resolutions, key=lambda r: abs(r - resolution_m))
        vm = self._voxelmaps.get(res)
        if vm is None:
            with self._voxel_locks[res]:
                vm = self._voxelmaps.get(res)
                if vm is None:
                    vm = small_gicp.GaussianVoxelMap(res)
                    vm.insert(self.cloud)
                    self._voxelmaps[res] = vm
        return vm


class PreparedMap:
    """The map as registration needs it, built once: downsampled points with covariances, a k-d tree and
    Gaussian voxel maps for VGICP (built on first use, or by ``prepare_voxelmaps`` ahead of it).

    ``normals`` and ``near_grids`` are what a database stored of an earlier preparation of the same points
    (threedeg.database): pure data, so they are taken as they are; a grid for another radius is built when asked.
    With stored normals the whole map's covariances wait until a registration needs them (``target``).
    """

    # Regional targets kept for the next registrations (a cold start's few seeds, a robot's next scans).
    REGIONS_KEPT = 8

    def __init__(self, points: np.ndarray, config: RefineConfig = RefineConfig(), downsampled: bool = False,
                 normals: np.ndarray | None = None, near_grids: tuple[NearMapGrid, ...] = ()):
        self.config = config
        pts = np.asarray(points, dtype=np.float64)[:, :3]
        if downsampled:
            self.cloud = small_gicp.PointCloud(pts)
            self._points = np.ascontiguousarray(pts)  # the cloud's own points: no copy read back out of it
        else:
            self.cloud = small_gicp.voxelgrid_sampling(pts, config.map_voxel_m, config.num_threads)
            self._points = np.ascontiguousarray(self.cloud.points()[:, :3])
        if normals is not None and np.shape(normals) != self._points.shape:
            raise ValueError(f"{np.shape(normals)} normals for {len(self._points)} map points")
        # Once per process: every core helps the cold start, unlike a query's stages (the tree answers the same).
        self._cores = max(config.num_threads, os.cpu_count() or 1)
        self.tree = small_gicp.KdTree(self.cloud, self._cores)
        self._target: RegistrationTarget | None = None
        self._target_lock = threading.Lock()
        self._regions: list[RegistrationTarget] = []
        self._region_points = 0  # points of every regional target made so far
        self.preparing: threading.Thread | None = None  # prepare_voxelmaps' background thread, once started
        if normals is None:  # one eigen-decomposition gives both
            small_gicp.estimate_normals_covariances(self.cloud, self.tree, config.covariance_neighbors, self._cores)
            self._normals = np.ascontiguousarray(self.cloud.normals()[:, :3])
            self._target = RegistrationTarget(self.cloud, self.tree, self._resolutions())
        else:
            self._normals = np.ascontiguousarray(normals, dtype=np.float64)
        self._near_grids: dict[tuple[float, bool], NearMapGrid] = {g.key: g for g in near_grids}

    @property
    def points(self) -> np.ndarray:
        """(M, 3) float64 downsampled map points (what the database stores)."""
        return self._points

    @property
    def normals(self) -> np.ndarray:
        """(M, 3) float64 unit normals of the map points."""
        return self._normals

    def __len__(self) -> int:
        return len(self._points)

    def _resolutions(self) -> tuple[float, ...]:
        return tuple(float(r) for r in (self.config.vgicp_resolutions_m or (self.config.vgicp_voxel_m,)))

    @property
    def registration_ready(self) -> bool:
        """Whether the whole map's covariances are made (else registrations use regional targets first)."""
        return self._target is not None

    def prepare_registration(self) -> RegistrationTarget:
        """The whole map as a registration target (its covariances made now if they are not yet)."""
        if self._target is None:
            with self._target_lock:
                if self._target is None:
                    small_gicp.estimate_covariances(self.cloud, self.tree, self.config.covariance_neighbors,
                                                    self._cores)
                    self._target = RegistrationTarget(self.cloud, self.tree, self._resolutions())
                    self._regions = []
        return self._target

    def target(self, centre: np.ndarray | None = None, reach_m: float = np.inf) -> RegistrationTarget:
        """A target holding everything within ``reach_m`` of ``centre``: the whole map once its covariances are
        made; before that a region of it, until the regions would hold ``region_budget`` of the map."""
        whole = self._target
        if whole is not None or centre is None or not np.isfinite(reach_m):
            return whole or self.prepare_registration()
        centre = np.asarray(centre, dtype=np.float64)
        with self._target_lock:  # (waits out a whole-map preparation under way, then takes it)
            if self._target is not None:
                return self._target
            for k, region in enumerate(self._regions):
                if region.covers(centre, reach_m):
                    self._regions.insert(0, self._regions.pop(k))
                    return region
        radius = reach_m + self.config.region_travel_m
        outer = radius + self.config.region_rim_m
        # One pass over a single coordinate first: the whole map's distances would cost more than the region.
        near = np.flatnonzero(np.abs(self._points[:, 0] - centre[0]) <= outer)
        off = self._points[near] - centre
        inside = near[np.einsum("ij,ij->i", off, off) <= outer * outer]
        if self._region_points + len(inside) > self.config.region_budget * len(self._points):
            return self.prepare_registration()
        # The points in the map's own order: the covariances and voxel sums come out as the whole map's.
        cloud = small_gicp.PointCloud(self._points[inside])
        tree = small_gicp.KdTree(cloud, self._cores)
        small_gicp.estimate_covariances(cloud, tree, self.config.covariance_neighbors, self._cores)
        region = RegistrationTarget(cloud, tree, self._resolutions(), centre, radius)
        with self._target_lock:
            if self._target is not None:
                return self._target
            self._region_points += len(inside)
            self._regions = [region, *self._regions][: self.REGIONS_KEPT]
        return region

    def voxelmap(self, resolution_m: float) -> small_gicp.GaussianVoxelMap:
        """The whole map's Gaussian voxel map at the prepared resolution nearest ``resolution_m``."""
        return self.prepare_registration().voxelmap(resolution_m)

    def prepare_voxelmaps(self, background: bool = False) -> threading.Thread | None:
        """Make the whole map's covariances and every prepared resolution now, or (``background``) in a thread
        while the caller goes on: a query that needs a map first builds it itself or waits for that one alone.
        Coarsest first, as a registration uses them."""
        order = sorted(self._resolutions(), reverse=True)
        if not background:
            for r in order:
                self.voxelmap(r)
            return None
        # Not a daemon: the interpreter's exit waits for an insert under way rather than killing it inside small_gicp.
        worker = threading.Thread(target=self._build_quietly, args=(order,), name="threedeg-voxelmaps")
        worker.start()
        self.preparing = worker
        return worker

    def _build_quietly(self, order) -> None:
        for r in order:
            try:
                self.voxelmap(r)
            except Exception:  # the query that needs the map builds it, and raises, itself
                return

    def near_grid(self, radius_m: float, cover: bool = False) -> NearMapGrid:
        """The "near the map" grid for ``radius_m`` (built on first use, then kept); ``cover``: NearMapGrid's."""
        key = NearMapGrid.key_of(radius_m, cover)
        grid = self._near_grids.get(key)
        if grid is None:
            grid = self._near_grids[key] = NearMapGrid(self._points, radius_m, cover)
        return grid

    def near_grids(self) -> list[NearMapGrid]:
        """The grids built or given so far (what a database stores for the next process)."""
        return list(self._near_grids.values())

    def nearest_distances(self, points_map: np.ndarray, upper_bound_m: float = np.inf
                          ) -> tuple[np.ndarray, np.ndarray]:
        """For each map-frame point: the distance to its nearest map point and the distance to that
        point's tangent plane (inf where there is none within ``upper_bound_m``)."""
        d, plane, _ = self.nearest(points_map, upper_bound_m)
        return d, plane

    def nearest(self, points_map: np.ndarray, upper_bound_m: float = np.inf
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``nearest_distances`` and the index of each point's nearest map point (len(self) where none)."""
        pts = np.asarray(points_map, dtype=np.float64).reshape(-1, 3)
        d = np.full(len(pts), np.inf)
        idx = np.full(len(pts), len(self._points), dtype=np.int64)
        # small_gicp's search has no upper bound: the points of a wrong seed far from every map point (most of
        # them) are dropped first by one cell lookup, which never drops a point within the bound.
        ask = (np.flatnonzero(self.near_grid(upper_bound_m, cover=True).contains(pts))
               if np.isfinite(upper_bound_m) else np.arange(len(pts)))
        if len(ask):
            k, sq = self.tree.batch_nearest_neighbor_search(np.ascontiguousarray(pts[ask]), self.config.num_threads)
            k, dist = np.asarray(k, dtype=np.int64), np.sqrt(np.asarray(sq, dtype=np.float64))
            ok = (k >= 0) & (dist <= upper_bound_m)
            d[ask[ok]], idx[ask[ok]] = dist[ok], k[ok]
        found = np.isfinite(d)
        plane = np.full(len(pts), np.inf)
        j = idx[found]
        plane[found] = np.abs(np.einsum("ij,ij->i", pts[found] - self._points[j], self._normals[j]))
        return d, plane, idx

    def normals_of(self, idx: np.ndarray) -> np.ndarray:
        """(K, 3) unit normals of map points ``idx``."""
        return self._normals[idx]


class NearMapGrid:
    """"Is this point within about ``radius_m`` of the map?" as one array lookup per point.

    Cells of ``radius_m / 2`` are marked when their centre lies within ``radius_m`` of the centre of a cell
    holding a map point, so a point in a marked cell lies within radius_m + 1.73 cells of the map, and a
    point within radius_m − 1.73 cells always falls in a marked cell (the test is exact up to the cell's
    diagonal). Pre-scoring the seeds of a query asks this for thousands of points; a k-d tree query with
    an upper bound took 7 ms for the 30 seeds of a typical query and 60 ms when the search widened
    (bench_engine.py, tunnel world), the lookup well under 1 ms. Dense bits over the map's bounding box
    when that is small (a tunnel: a few MB), else sorted cell keys and a binary search.

    With ``cover`` the grid is a superset instead: cells of ``radius_m`` and each occupied cell's 26 neighbours
    marked, so every point within radius_m of a map point is in a marked cell (its cell index differs from that
    point's by at most one on each axis); points up to 2√3 radius_m away may be marked too.
    """

    dense_limit_cells = 1 << 28  # 32 MB of bits
    unpacked_limit_cells = 1 << 26  # a byte a cell up to 64 MB

    def __init__(self, points: np.ndarray, radius_m: float, cover: bool = False):
        self._frame(radius_m, cover)
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        reach = self._reach
        r = np.arange(-reach, reach + 1)
        offsets = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
        if not cover:
            offsets = offsets[np.einsum("ij,ij->i", offsets, offsets) <= reach * reach]
        cells = np.floor(pts / self.cell).astype(np.int64)
        self._bounds(cells.min(axis=0) if len(cells) else None, cells.max(axis=0) if len(cells) else None)
        total = self.n_cells
        self.dense = total <= self.dense_limit_cells
        # Flat offsets are valid: the grid's margin (reach cells on every side) keeps every neighbour inside.
        flat_offsets = self._flat(offsets)
        if self.dense:
            # Occupied cells deduplicated by a bit array rather than a sort: the build is linear in the map.
            occupied = np.zeros(total, dtype=bool)
            occupied[self._flat(cells - self.lo)] = True
            occupied = np.flatnonzero(occupied)
            bits = np.zeros(total, dtype=bool)
            for off in flat_offsets:
                bits[occupied + off] = True
            self._bits = np.packbits(bits, bitorder="little")
        else:
            occupied = np.unique(self._flat(cells - self.lo))
            self._keys = np.unique((occupied[:, None] + flat_offsets[None]).reshape(-1))

    def _frame(self, radius_m: float, cover: bool) -> None:
        self.radius_m, self.cover = float(radius_m), bool(cover)
        self.cell = self.radius_m if cover else self.radius_m / 2.0
        self._reach = 1 if cover else 2  # cells: centre distance ≤ radius_m = 2 cells

    def _bounds(self, cell_min: np.ndarray | None, cell_max: np.ndarray | None) -> None:
        """lo and dims from the cells of the map's lowest and highest points (None: no points)."""
        reach = self._reach
        if cell_min is None:
            self.lo, self.dims = np.full(3, -reach, np.int64), np.ones(3, np.int64)
        else:
            self.lo = np.asarray(cell_min, np.int64) - reach
            self.dims = np.asarray(cell_max, np.int64) + reach + 1 - self.lo

    @property
    def n_cells(self) -> int:
        """Cells of the grid's box (a Python int: no overflow, whatever the box)."""
        return int(np.prod(self.dims.astype(object)))

    @staticmethod
    def key_of(radius_m: float, cover: bool) -> tuple[float, bool]:
        return round(float(radius_m), 6), bool(cover)

    @property
    def key(self) -> tuple[float, bool]:
        return self.key_of(self.radius_m, self.cover)

    def stored(self) -> tuple[np.ndarray, dict]:
        """(its marks, its frame) as a database stores them: the bits (uint8) or the sorted keys (int64)."""
        frame = {"radius_m": self.radius_m, "cover": self.cover, "lo": [int(v) for v in self.lo],
                 "dims": [int(v) for v in self.dims], "dense": bool(self.dense)}
        return (self._bits if self.dense else self._keys), frame

    @classmethod
    def from_stored(cls, marks: np.ndarray, frame: dict, low: np.ndarray | None, high: np.ndarray | None
                    ) -> NearMapGrid:
        """The grid ``stored`` wrote, for the map whose lowest and highest coordinates are ``low``/``high``
        (float64, per axis; None: an empty map). ValueError unless the marks fit the frame and the frame is the
        one this map makes (a grid of another map, or of another cell size, is not taken)."""
        grid = cls.__new__(cls)
        grid._frame(frame["radius_m"], frame["cover"])
        # floor is monotonic: the cell of the lowest coordinate is the lowest cell, as __init__ finds it.
        grid._bounds(None if low is None else np.floor(np.asarray(low, np.float64) / grid.cell).astype(np.int64),
                     None if high is None else np.floor(np.asarray(high, np.float64) / grid.cell).astype(np.int64))
        if list(grid.lo) != list(frame["lo"]) or list(grid.dims) != list(frame["dims"]):
            raise ValueError(f"its frame (lo {frame['lo']}, dims {frame['dims']}) is not this map's "
                             f"(lo {list(grid.lo)}, dims {list(grid.dims)})")
        total = grid.n_cells
        grid.dense = bool(frame["dense"])
        marks = np.asarray(marks)
        if grid.dense:
            if marks.dtype != np.uint8 or marks.shape != ((total + 7) // 8,):
                raise ValueError(f"{marks.dtype} array of shape {marks.shape}, the bits of {total} cells are "
                                 f"({(total + 7) // 8},) uint8")
            grid._bits = marks
        else:
            if marks.dtype != np.int64 or marks.ndim != 1 or (len(marks) and (marks[0] < 0 or marks[-1] >= total)) \
                    or (np.diff(marks) <= 0).any():
                raise ValueError(f"not the sorted cell keys (int64, in [0, {total})) of a sparse grid")
            grid._keys = marks
        return grid

    def _flat(self, k: np.ndarray) -> np.ndarray:
        return (k[:, 0] * self.dims[1] + k[:, 1]) * self.dims[2] + k[:, 2]

    def _hits(self, xyz) -> np.ndarray:
        """Marked-cell test for points given as three same-shape coordinate arrays (map frame). Axis by
        axis on contiguous arrays: an (N, 3) layout made every step a strided pass, 6× slower."""
        return self._marked([np.floor(c * (1.0 / self.cell)).astype(np.int64) - self.lo[a]
                             for a, c in enumerate(xyz)])

    def _marked(self, cells) -> np.ndarray:
        """The marked-cell test for integer cell coordinates (three same-shape arrays, relative to ``lo``)."""
        flat = inside = None
        for a, k in enumerate(cells):
            ok = (k >= 0) & (k < self.dims[a])
            inside = ok if inside is None else inside & ok
            flat = k if flat is None else flat * self.dims[a] + k
        flat[~inside] = 0
        return self._lookup(flat) & inside

    def _lookup(self, flat: np.ndarray) -> np.ndarray:
        """Whether each flat cell index (inside the grid) is marked."""
        if self.dense:
            cells = self.__dict__.get("_cells")
            if cells is None and len(self._bits) * 8 <= self.unpacked_limit_cells:
                # A byte a cell: one gather a lookup instead of six operations on the bits (a tunnel: ~1 MB).
                cells = self._cells = np.unpackbits(self._bits, bitorder="little").view(bool)
            if cells is not None:
                return np.take(cells, flat)  # np.take: 2.5× the speed of fancy indexing here
            return ((np.take(self._bits, flat >> 3) >> (flat & 7).astype(np.uint8)) & 1).astype(bool)
        if len(self._keys):
            return self._keys[np.minimum(np.searchsorted(self._keys, flat), len(self._keys) - 1)] == flat
        return np.zeros(flat.shape, dtype=bool)

    def contains(self, points_map: np.ndarray) -> np.ndarray:
        """(N,) bool: the point's cell is marked (it lies near the map)."""
        p = np.asarray(points_map, dtype=np.float64).reshape(-1, 3)
        return self._hits([np.ascontiguousarray(p[:, a]) for a in range(3)])

    def share_near(self, points: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(H,) share of the (P, 3) sensor-frame ``points`` that lie near the map when moved by each of the
        (H, 4, 4) ``poses``: the pre-score of H seeds in one pass."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(p) == 0:
            return np.zeros(len(T))
        moved = T[:, :3, :3] @ np.ascontiguousarray(p.T) + T[:, :3, 3:]  # (H, 3, P): each axis contiguous
        return self._hits([moved[:, 0], moved[:, 1], moved[:, 2]]).mean(axis=1)

    def share_near_shifted(self, points: np.ndarray, poses: np.ndarray, step_cells: int, reach: int) -> np.ndarray:
        """(H, S) ``share_near`` of each pose moved horizontally by every shift of a square grid, ``step_cells``
        cells apart and ``reach`` steps each way (S = (2 reach + 1)², row-major from (−, −); the middle one is
        the pose itself). The points' cells are found once per pose and moved by whole cells, so a shift costs a
        lookup and not a transform."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        offsets = np.arange(-reach, reach + 1) * int(step_cells)
        if len(p) == 0:
            return np.zeros((len(T), len(offsets) ** 2))
        moved = T[:, :3, :3] @ np.ascontiguousarray(p.T) + T[:, :3, 3:]
        total = self.n_cells
        # int32 cells where every shifted flat index fits (a dense grid's always do): half the memory traffic.
        largest_shift = reach * int(step_cells) * int(self.dims[1] * self.dims[2] + self.dims[2])
        itype = np.int32 if total + 2 * largest_shift < 2 ** 31 else np.int64
        kx, ky, kz = (np.floor(moved[:, a] * (1.0 / self.cell)).astype(itype) - itype(self.lo[a]) for a in range(3))
        # What does not depend on the shift once: the height test, and the flat index a shift only adds to.
        level = (kz >= 0) & (kz < self.dims[2])
        base = (kx * itype(self.dims[1]) + ky) * itype(self.dims[2]) + kz
        in_x = [level & (kx >= -dx) & (kx < self.dims[0] - dx) for dx in offsets]
        in_y = [(ky >= -dy) & (ky < self.dims[1] - dy) for dy in offsets]
        out = np.empty((len(T), len(offsets) ** 2))
        j = 0
        for a, dx in enumerate(offsets):
            for b, dy in enumerate(offsets):
                inside = in_x[a] & in_y[b]
                flat = base + itype((dx * self.dims[1] + dy) * self.dims[2])
                np.clip(flat, 0, total - 1, out=flat)  # cells outside the grid are masked by ``inside``
                out[:, j] = np.count_nonzero(self._lookup(flat) & inside, axis=1)
                j += 1
        return out / len(p)


@dataclass
class PreparedScan:
    cloud: small_gicp.PointCloud
    tree: small_gicp.KdTree
    _probes: dict[int, np.ndarray] = field(default_factory=dict, repr=False, compare=False)
    _coarse: dict[float, small_gicp.PointCloud] = field(default_factory=dict, repr=False, compare=False)

    @cached_property
    def points(self) -> np.ndarray:
        """(N, 3) downsampled points: read out of the cloud once (each ``cloud.points()`` is a copy), then
        shared by every registration and verification of the query."""
        return np.ascontiguousarray(self.cloud.points()[:, :3])

    def probe(self, n: int) -> np.ndarray:
        """``probe_points(self.points, n)``, computed once per n."""
        if n not in self._probes:
            self._probes[n] = probe_points(self.points, n)
        return self._probes[n]

    def __len__(self) -> int:
        return self.cloud.size()

    @cached_property
    def reach_m(self) -> float:
        """The range of the scan's farthest point (what a registration's correspondences can reach)."""
        pts = self.points
        return float(np.sqrt(np.max(np.einsum("ij,ij->i", pts, pts)))) if len(pts) else 0.0

    def coarse(self, voxel_m: float, neighbors: int = 10) -> small_gicp.PointCloud:
        """The scan thinned to ``voxel_m`` with its covariances (for coarse_poses), computed once per size."""
        key = round(float(voxel_m), 6)
        if key not in self._coarse:
            self._coarse[key], _ = small_gicp.preprocess_points(np.ascontiguousarray(self.points, dtype=np.float64),
                                                                voxel_m, neighbors, 1)
        return self._coarse[key]


def coarse_poses(prepared: PreparedMap, cloud: small_gicp.PointCloud, seeds: np.ndarray, resolution_m: float,
                 iterations: int) -> np.ndarray:
    """(H, 4, 4) poses of a few VGICP iterations of a thinned scan from each of H seeds: a registration's first
    steps at a fraction of its cost, where the map's own pre-score cannot tell places apart (a tunnel is near the
    map from anywhere in it)."""
    vm = prepared.voxelmap(resolution_m)
    out = np.empty((len(seeds), 4, 4))
    for k, T in enumerate(seeds):
        res = small_gicp.align(vm, cloud, init_T_target_source=np.asarray(T, dtype=np.float64),
                               max_correspondence_distance=resolution_m, max_iterations=iterations, num_threads=1)
        out[k] = res.T_target_source
    return out


def prepare_scan(points: np.ndarray, config: RefineConfig = RefineConfig()) -> PreparedScan:
    """Downsample a cleaned sensor-frame scan and estimate its covariances (once per query)."""
    pts = np.asarray(points)[:, :3]
    if config.scan_max_range_m > 0:
        keep = np.einsum("ij,ij->i", pts, pts) <= config.scan_max_range_m ** 2
        pts = pts if keep.all() else np.compress(keep, pts, axis=0)
    if 0 < config.scan_max_points < len(pts):
        pts = probe_points(pts, config.scan_max_points)
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    cloud, tree = small_gicp.preprocess_points(pts, config.scan_voxel_m, config.covariance_neighbors,
                                               config.num_threads)
    return PreparedScan(cloud, tree)


@dataclass
class Verification:
    fitness: float  # inlier fraction of the scan's points
    rmse: float  # RMS distance of the inliers, metres
    accepted: bool
    lambda_min: float = 0.0  # smallest eigenvalue of (1/N) Σ n nᵀ over the inliers' map normals
    weak_axis: tuple[float, float, float] = (0.0, 0.0, 0.0)  # its eigenvector (map frame)
    reason: str = ""  # why it was rejected ("" when accepted): see ``REJECTIONS``


# Why a pose was rejected, in the order verify tests them.
REJECTIONS = ("too-few-points", "low-fitness", "high-rmse", "degenerate")


def degeneracy(normals: np.ndarray) -> tuple[float, np.ndarray]:
    """λ_min and its eigenvector of H_t = (1/N) Σ n nᵀ (unit normals): how well the surfaces behind the
    matched points pin the translation down in its weakest direction (0 for no normals)."""
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    if len(n) == 0:
        return 0.0, np.zeros(3)
    w, v = np.linalg.eigh(n.T @ n / len(n))
    return float(max(w[0], 0.0)), v[:, 0]


@dataclass
class RefineOutcome:
    pose: np.ndarray  # T_map_sensor after registration
    converged: bool
    verification: Verification
    iterations: int


def verify(prepared: PreparedMap, scan: PreparedScan, pose: np.ndarray,
           config: VerificationConfig = VerificationConfig()) -> Verification:
    """The accept/reject test of a pose: enough of the scan lies on the map's surfaces (inlier fraction),
    closely (point-to-plane RMS), and those surfaces constrain the translation in every direction
    (λ_min of the inliers' normal matrix): a featureless corridor fits anywhere along its axis."""
    if config.min_fitness is None or config.max_rmse_m is None or config.min_lambda is None:
        config = config.resolved()
    pts = scan.points
    if len(pts) < config.min_scan_points:
        return Verification(0.0, float("inf"), False, reason="too-few-points")
    plane, idx, inl = _inliers(prepared, pts, pose, config)
    fitness = float(np.mean(inl))
    rmse = float(np.sqrt(np.mean(plane[inl] ** 2))) if inl.any() else float("inf")
    lam, axis = degeneracy(prepared.normals_of(idx[inl]))
    axis = tuple(round(float(x), 4) for x in axis * (1 if axis[np.argmax(np.abs(axis))] >= 0 else -1))
    if fitness < config.min_fitness:
        reason = "low-fitness"
    elif rmse > config.max_rmse_m:
        reason = "high-rmse"
    elif lam < config.min_lambda and not _pinned(prepared, pts, pose, np.asarray(axis), fitness, config):
        reason = "degenerate"
    else:
        reason = ""
    return Verification(fitness, rmse, not reason, lam, axis, reason)


def _pinned(prepared: PreparedMap, points: np.ndarray, pose: np.ndarray, axis: np.ndarray, fitness: float,
            config: VerificationConfig) -> bool:
    """Whether moving the pose slide_m both ways along ``axis`` (map frame) loses the fit (VerificationConfig)."""
    if config.slide_m <= 0 or not np.any(axis):
        return False
    for sign in (1.0, -1.0):
        moved = np.array(pose, dtype=np.float64)
        moved[:3, 3] += sign * config.slide_m * axis / np.linalg.norm(axis)
        if float(np.mean(_inliers(prepared, points, moved, config)[2])) >= config.slide_ratio * fitness:
            return False
    return True


def _inliers(prepared: PreparedMap, points: np.ndarray, pose: np.ndarray, config: VerificationConfig):
    """(point-to-plane distance, nearest map point index, inlier mask) of sensor-frame ``points`` at ``pose``:
    an inlier's nearest map point lies within inlier_m and it lies within plane_m of that point's plane."""
    moved = points @ pose[:3, :3].T + pose[:3, 3]
    d, plane, idx = prepared.nearest(moved, config.inlier_m)
    return plane, idx, (d <= config.inlier_m) & (plane <= config.plane_m)


def _probe_at(probe: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(H·P, 3) map-frame points: the (P, 3) sensor-frame ``probe`` moved by each of (H, 4, 4) ``poses``."""
    moved = np.asarray(probe, np.float64)[None] @ np.swapaxes(poses[:, :3, :3], 1, 2) + poses[:, None, :3, 3]
    return moved.reshape(-1, 3)


def probe_fitnesses(prepared: PreparedMap, probe: np.ndarray, poses: np.ndarray,
                    config: VerificationConfig = VerificationConfig()) -> np.ndarray:
    """``probe_fitness`` at each of (H, 4, 4) ``poses``, in one nearest-point lookup."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(poses) == 0 or len(probe) == 0:
        return np.zeros(len(poses))
    d, plane, _ = prepared.nearest(_probe_at(probe, poses), config.inlier_m)
    return np.mean(((d <= config.inlier_m) & (plane <= config.plane_m)).reshape(len(poses), -1), axis=1)


def probe_overlaps(prepared: PreparedMap, probe: np.ndarray, poses: np.ndarray, radius_m: float) -> np.ndarray:
    """(H,) share of the probe points within radius_m of a map point at each of (H, 4, 4) ``poses`` (exact)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    d, _ = prepared.nearest_distances(_probe_at(probe, poses), radius_m)
    return np.mean(d.reshape(len(poses), -1) <= radius_m, axis=1)


def probe_points(points: np.ndarray, n: int) -> np.ndarray:
    """An evenly strided subset of n points (deterministic): what cheap overlap tests look at."""
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).astype(np.int64)]


def probe_fitness(prepared: PreparedMap, probe: np.ndarray, pose: np.ndarray,
                  config: VerificationConfig = VerificationConfig()) -> float:
    """``verify``'s inlier fraction on a few points only (a few hundred: ~0.2 ms)."""
    return float(np.mean(_inliers(prepared, probe, pose, config)[2]))


def refine(prepared: PreparedMap, scan: PreparedScan, T0: np.ndarray, descriptor_distance: float = 0.0,
           config: RefineConfig = RefineConfig(), give_up_below: float = 0.0,
           verification: VerificationConfig = VerificationConfig()) -> RefineOutcome:
    """Register ``scan`` (sensor frame) to the map from ``T0`` (T_map_sensor) through the coarse-to-fine
    stages, then verify the final pose.

    ``give_up_below`` > 0: before the first GICP stage, measure the fitness on a few of the scan's points
    (``config.probe_points``) and
    stop (rejected as "low-fitness", with that fitness) when it is below this: a caller that needs a pose
    only if it fits nearly as well as one it already has skips the fine stage and the full verification
    for the seeds that clearly do not."""
    T0 = np.asarray(T0, dtype=np.float64)
    # Every correspondence lies within the scan's reach of the pose plus the widest stage's distance.
    reach = scan.reach_m + max([config.coarse_range_m[1], *(s.max_correspondence_m for s in config.stages)])
    target = prepared.target(T0[:3, 3], reach)
    out = _register(prepared, target, scan, T0, descriptor_distance, config, give_up_below, verification)
    if not target.covers(out.pose[:3, 3], reach):  # it travelled past its region: again against the whole map
        out = _register(prepared, prepared.target(), scan, T0, descriptor_distance, config, give_up_below,
                        verification)
    return out


def _register(prepared: PreparedMap, target: RegistrationTarget, scan: PreparedScan, T0: np.ndarray,
              descriptor_distance: float, config: RefineConfig, give_up_below: float,
              verification: VerificationConfig) -> RefineOutcome:
    T = T0
    converged = True
    iterations = 0
    for stage in config.stages:
        dist = stage.max_correspondence_m or config.coarse_threshold(descriptor_distance)
        source = scan.cloud
        if give_up_below > 0 and stage.registration_type.upper() != "VGICP":
            early = probe_fitness(prepared, scan.probe(config.probe_points), T, verification)
            if early < give_up_below:
                return RefineOutcome(T, False, Verification(early, float("inf"), False, reason="low-fitness"),
                                     iterations)
            give_up_below = 0.0
        if stage.registration_type.upper() == "VGICP":
            res = small_gicp.align(target.voxelmap(dist), source, init_T_target_source=T,
                                   max_correspondence_distance=dist, num_threads=config.num_threads,
                                   max_iterations=stage.max_iterations)
        else:
            res = small_gicp.align(target.cloud, source, target.tree, init_T_target_source=T,
                                   registration_type=stage.registration_type.upper(),
                                   max_correspondence_distance=dist, num_threads=config.num_threads,
                                   max_iterations=stage.max_iterations)
        T_before, T = T, np.asarray(res.T_target_source)
        if config.coarse_must_help and not stage.max_correspondence_m:
            # A seed already on the surfaces can be pulled off them by the wide correspondences (a drifted map,
            # deformed across the scan's reach): the coarse stage's pose is dropped when it fits clearly worse.
            before, after = probe_fitnesses(prepared, scan.probe(config.coarse_check_points), np.stack([T_before, T]),
                                            verification)
            if after < before - config.coarse_check_margin:
                T = T_before
                continue
        if res.num_inliers < config.min_stage_inliers * source.size():
            converged = False
            break
        converged = bool(res.converged)
        iterations += int(res.iterations)
    return RefineOutcome(T, converged, verify(prepared, scan, T, verification), iterations)


def crop_map(points: np.ndarray, centre: np.ndarray, radius_m: float) -> np.ndarray:
    """Map points within ``radius_m`` of ``centre`` (the paper's crop, for the comparison only)."""
    d2 = np.sum((points - centre) ** 2, axis=1)
    return points[d2 <= radius_m * radius_m]


@dataclass(frozen=True)
class FitnessCalibration:
    """How this map fits a right pose and a wrong one, measured by ``build-db`` (threedeg.calibrate): the
    fitness gate it derives and P(right | fitness) as a logistic curve, both stored in the database."""

    gate: float  # inlier fraction a pose needs on this map
    max_rmse_m: float  # …and the largest RMS point-to-plane distance of its inliers
    min_lambda: float  # …and the least λ_min (degeneracy) of its matched surfaces
    slope: float  # P(right | f) = 1 / (1 + exp(-(slope · f + offset)))
    offset: float
    right: tuple[float, ...] = ()  # 5/25/50/75/95th percentiles of the right poses' fitness
    wrong: tuple[float, ...] = ()  # …and of the wrong ones'
    samples: tuple[int, int] = (0, 0)  # (right, wrong) registrations measured

    def p_right(self, fitness: float | None) -> float:
        if fitness is None or not np.isfinite(fitness):
            return 0.0
        return float(1.0 / (1.0 + np.exp(-np.clip(self.slope * fitness + self.offset, -50.0, 50.0))))

    def confidence(self, fitness: float, rival_fitness: float | None = None) -> float:
        """P(the answer is right | it or its best rival, a pose far from it, is wrong): two poses that far apart are
        never both right, so each fitness's P(right) is conditioned on that."""
        p, q = self.p_right(fitness), self.p_right(rival_fitness)
        return p * (1.0 - q) / (1.0 - p * q) if p * q < 1.0 else 0.0

    def to_dict(self) -> dict:
        return {"gate": self.gate, "max_rmse_m": self.max_rmse_m, "min_lambda": self.min_lambda,
                "slope": self.slope, "offset": self.offset,
                "right": list(self.right), "wrong": list(self.wrong), "samples": list(self.samples)}

    @classmethod
    def from_dict(cls, d) -> FitnessCalibration:
        """ValueError/TypeError for anything but finite numbers in range (the caller names the file)."""
        keys = {"gate", "max_rmse_m", "min_lambda", "slope", "offset", "right", "wrong", "samples"}
        if not isinstance(d, dict) or set(d) != keys:
            raise ValueError(f"'calibration' must hold {', '.join(sorted(keys))}")
        if not isinstance(d["right"], list) or not isinstance(d["wrong"], list):
            raise ValueError("calibration percentiles must be lists")
        nums = [d["gate"], d["max_rmse_m"], d["min_lambda"], d["slope"], d["offset"], *d["right"], *d["wrong"]]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in nums):
            raise ValueError("calibration values must be finite numbers")
        if not 0.0 < d["gate"] <= 1.0:
            raise ValueError(f"calibration gate {d['gate']} is not an inlier fraction in (0, 1]")
        if not 0.0 < d["max_rmse_m"] <= 1.0:
            raise ValueError(f"calibration max_rmse_m {d['max_rmse_m']} is not a residual in metres")
        if not all(0.0 <= v <= 1.0 for v in [*d["right"], *d["wrong"]]):
            raise ValueError("calibration percentiles must be inlier fractions in [0, 1]")
        if not 0.0 < d["min_lambda"] <= 1.0 / 3.0:
            raise ValueError(f"calibration min_lambda {d['min_lambda']} is not in (0, 1/3]")
        samples = d["samples"]
        if (not isinstance(samples, list) or len(samples) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in samples)):
            raise ValueError("calibration samples must be two counts")
        return cls(float(d["gate"]), float(d["max_rmse_m"]), float(d["min_lambda"]), float(d["slope"]),
                   float(d["offset"]),
                   tuple(map(float, d["right"])),
                   tuple(map(float, d["wrong"])), (samples[0], samples[1]))
