"""The place database: descriptors, poses and class probabilities of every map place, an index over q,
and the map prepared for registration (docs/design.md, "Database folder"). Built once per map; loaded by
``locate``/``run``.

On disk a database is a folder of plain arrays and JSON; loading runs no code (``allow_pickle=False``):

    DB/database.json     format + version, LiDAR, model identity, settings, per-file sha256
    DB/poses.npy         (N, 4, 4) float64  T_map_place of every place
    DB/place_ids.npy     (N,) int64         line index of each place in the map trajectory
    DB/q.npy             (N, Dq) float32    place descriptors (L2-normalised)
    DB/w.npy             (N, …) float32     yaw features
    DB/classes.npy       (N, 3) float32     class probabilities (only with a classifier)
    DB/map_points.npy    (M, 3) float32     the map downsampled for registration
    DB/floor_heights.npy (N,) float32       height of each place above the floor under it (NaN: unknown)
    DB/map_normals.npy   (M, 3) float64     optional: the unit normals of map_points (PreparedMap's)
    DB/near_grid_K.npy   uint8 or int64     optional: PreparedMap's near-map grids (their frames in database.json)
    DB/model/            a copy of the model folder the descriptors were made with

The model travels with the database so that queries are always described by the network that made the
database's descriptors; its identity (sha256 of its config.json) is checked on load.
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import small_gicp
from numpy.lib import format as npy_format

from threedeg import __version__
from threedeg.clean import CleaningConfig, clean_map
from threedeg.config import BuildConfig
from threedeg.errors import InputError
from threedeg.geometry import thin_by_distance as select_places  # build-db --spacing: consecutive places
from threedeg.io.outputs import staged_dir
from threedeg.io.trajectory import Trajectory
from threedeg.lidar import MAX_COLUMNS, MAX_RANGE_M, LidarModel, resolve_lidar
from threedeg.model.runtime import integer_in, number_in, sha256_file
from threedeg.partition import MapPartitioner, PartitionConfig
from threedeg.refine import FitnessCalibration, NearMapGrid, PreparedMap, RefineConfig

FORMAT = "threedeg-place-database"
FORMAT_VERSION = 2  # 2: the verification calibrated for the map (threedeg.calibrate)
# One place's range image is 16 × 360 pixels and more; fewer map points than this cannot fill one with walls.
MIN_MAP_POINTS = 1000
MAX_DATABASE_BYTES = 16e9  # descriptors and poses of every place; beyond, the build would not fit in memory
_ARRAYS = ("poses", "place_ids", "q", "w", "classes", "map_points", "floor_heights")
NORMALS_FILE = "map_normals.npy"
MAX_STORED_GRIDS = 16


@dataclass(frozen=True)
class DatabaseConfig:
    """What a build and a loaded database use: the build's groups of ``threedeg.config.Settings`` (whose
    defaults and reasons these are)."""

    partition: PartitionConfig = field(default_factory=PartitionConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    cleaning: CleaningConfig = field(default_factory=CleaningConfig)
    # The workers cut at most three batches ahead of the description, so few images wait in memory.
    batch_size: int = BuildConfig.batch_size
    spacing_m: float = BuildConfig.spacing_m
    min_fov_overlap: float = BuildConfig.min_fov_overlap

    @classmethod
    def from_settings(cls, settings) -> DatabaseConfig:
        """The build's part of a ``threedeg.config.Settings``."""
        b = settings.build
        return cls(partition=settings.partition, refine=settings.registration, cleaning=settings.cleaning,
                   batch_size=b.batch_size,
                   spacing_m=b.spacing_m, min_fov_overlap=b.min_fov_overlap)



def _check_build_size(model, positions: np.ndarray) -> None:
    """Refuse, before any place is cut, a build whose arrays would be absurdly large (a trajectory of 10⁷ poses
    makes ~ 230 GB of yaw features)."""
    probe = model.describe(model.image(np.zeros((0, 3), np.float32)))
    per_place = (probe.q[0].nbytes + probe.w[0].nbytes + 16 * 8 + 8 + 4
                 + (probe.class_probs[0].nbytes if probe.class_probs is not None else 0))
    total = len(positions) * per_place
    if total <= MAX_DATABASE_BYTES:
        return
    path_m = float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())
    fits = max(1, int(MAX_DATABASE_BYTES // per_place))
    raise InputError(f"{len(positions):,} places would make {total / 1e9:.0f} GB of descriptors (at most "
                     f"{MAX_DATABASE_BYTES / 1e9:.0f} GB): keep fewer places with --spacing "
                     f"(e.g. --spacing {max(0.1, path_m / fits):.2g} for this {path_m / 1e3:.3g} km trajectory)")


def _check_places_in_map(points: np.ndarray, positions: np.ndarray, radius_m: float) -> None:
    """Refuse a trajectory that does not lie in the map (another frame, other units): its places would be
    empty images. A place is empty when no map point lies within the crop radius of it."""
    from scipy.spatial import cKDTree  # build only: scipy.spatial is a third of a second of a cold locate

    from threedeg.partition import voxel_downsample

    coarse = voxel_downsample(points, 1.0)  # the test is to the crop radius: a 1 m grid is exact enough
    d, _ = cKDTree(coarse).query(positions, k=1, distance_upper_bound=radius_m)
    empty = int(np.count_nonzero(~np.isfinite(d)))
    if empty * 2 > len(positions):
        n = len(positions)
        which = f"none of its {n:,} places has a map point" if empty == n else \
            f"{empty:,} of its {n:,} places have no map point"
        raise InputError(f"the trajectory does not lie in the map: {which} within {radius_m:g} m (map and "
                         "trajectory in different frames or units?)")


def model_folder(model) -> Path:
    """The folder a loaded DescriptorModel came from."""
    for name in ("path", "root", "folder", "directory"):
        p = getattr(model, name, None)
        if p is not None:
            return Path(p)
    raise InputError("the descriptor model does not say which folder it was loaded from")


def model_identity(folder: Path) -> str:
    """sha256 of the model's config.json (which itself lists the sha256 of every model file)."""
    cfg = Path(folder) / "config.json"
    if not cfg.is_file():
        raise InputError(f"{folder}: not a model folder (no config.json)")
    return sha256_file(cfg)


def check_fov(lidar: LidarModel, model, min_overlap: float) -> None:
    """Refuse a scan LiDAR whose vertical FOV the model's image barely covers; accept (adapt) otherwise:
    scans are projected into the model's own image, so only the shared part of the FOV is used."""
    spec = model.spec
    share = spec.fov_share(lidar)
    if share < min_overlap:
        raise InputError(
            f"LiDAR '{lidar.name}' ({lidar.fov_down_deg:+.1f}°…{lidar.fov_up_deg:+.1f}°) covers only "
            f"{100 * share:.0f}% of the vertical FOV the model '{model.lidar.name}' was trained for "
            f"({spec.fov_down_deg:+.1f}°…{spec.fov_up_deg:+.1f}°): train or fine-tune a model for this sensor")


_FORKED: tuple | None = None  # (partitioner, model) of the build under way, inherited by its forked workers


def _image_and_height(partitioner, model, pose: np.ndarray):
    """A place's range image and the sensor's height above the floor there."""
    submap = partitioner.submap(pose)
    return model.image(submap), floor_height(submap)


def _forked_image_and_height(pose: np.ndarray):
    return _image_and_height(*_FORKED, pose)


def _quiet_worker() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the build's to handle: it stops the pool
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # never the parent's clean-up handler in a child


class _SubmapPool:
    """Cuts submaps for the build: forked worker processes where the platform forks (a thread spends most of a
    submap holding the GIL: two threads did 1.3x the work of one, two processes 1.7x, the same images), else
    threads. ``submit(pose).get()``, in the order submitted."""

    def __init__(self, partitioner, model, workers: int, places: int):
        global _FORKED
        import multiprocessing as mp
        from multiprocessing.pool import ThreadPool

        self._forked = workers > 1 and places >= 8 * workers and "fork" in mp.get_all_start_methods()
        self._args = (partitioner, model)
        if self._forked:
            _FORKED = self._args
            self._pool = mp.get_context("fork").Pool(workers, initializer=_quiet_worker)
        else:
            self._pool = ThreadPool(max(1, workers))

    def submit(self, pose: np.ndarray):
        if self._forked:
            return self._pool.apply_async(_forked_image_and_height, (pose,))
        return self._pool.apply_async(_image_and_height, (*self._args, pose))

    def close(self) -> None:
        global _FORKED
        self._pool.terminate()
        self._pool.join()
        if self._forked:
            _FORKED = None


def registration_points(points: np.ndarray, voxel_m: float, slab_points: int = 1 << 20) -> np.ndarray:
    """(M, 3) float32 voxel centroids of the map (small_gicp.voxelgrid_sampling), slab by slab along x: its float64
    copy and small_gicp's own of a whole 9 M-point map were 0.5 GB. Slabs end on voxel boundaries, computed as
    small_gicp computes a point's voxel (floor of x / voxel in float64), so no voxel is split between two and
    each keeps its points' order: the centroids are the whole map's."""
    pts = np.asarray(points, dtype=np.float32)[:, :3]
    if len(pts) <= slab_points:
        slabs, count = None, 1
    else:
        column = np.floor(pts[:, 0].astype(np.float64) * (1.0 / voxel_m)).astype(np.int64)
        column -= column.min()
        # Whole voxel columns to a slab, about slab_points points each: a table from column to slab.
        per_column = np.bincount(column)
        table = (np.cumsum(per_column) - per_column) // slab_points
        count = int(table[-1]) + 1
        slabs = table.astype(np.int16 if count < 1 << 15 else np.int32)[column]
        del column
    parts = []
    for k in range(count):
        part = (pts if slabs is None else pts[slabs == k]).astype(np.float64)
        if len(part):
            parts.append(np.asarray(small_gicp.voxelgrid_sampling(part, voxel_m, 1).points()[:, :3], np.float32))
    return np.ascontiguousarray(np.concatenate(parts) if parts else np.zeros((0, 3), np.float32))


def floor_height(points_local: np.ndarray, radius_m: float = 10.0) -> float:
    """Height of the sensor above the floor seen in a sensor-frame cloud: minus a low percentile of z among
    the points below the sensor within ``radius_m`` horizontally (NaN when too few). A ground robot maps
    the drift at one height and a drone may query it at another; matching the two heights moves the seed
    up or down by the difference before registration."""
    p = np.asarray(points_local)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    # Select the z column alone: a boolean index of the (N, 3) rows costs twice the rest (measured 0.30 → 0.16 ms
    # on a 27k-point scan); same points, same value.
    z_below = z[(z < -0.2) & (x * x + y * y < radius_m ** 2)]
    if len(z_below) < 30:
        return float("nan")
    return -percentile_linear(z_below, 5.0)


def percentile_linear(values: np.ndarray, q: float) -> float:
    """``np.percentile(values, q)`` of a 1-D array (its default, linear method), to the bit: numpy 2's percentile
    calls np.unique, whose first call imports numpy.ma (~20 ms of every process's first query)."""
    n = len(values)
    at = (n - 1) * (q / 100.0)
    lo = min(int(np.floor(at)), n - 1)
    hi = min(lo + 1, n - 1)
    part = np.partition(values, [lo, hi])
    below, above, t = part[lo], part[hi], at - lo  # a Python float: the arithmetic stays in the values' dtype
    step = above - below
    return float(above - step * (1.0 - t) if t >= 0.5 else below + step * t)


def load_model(path: str | Path | None):
    from threedeg.model.runtime import DescriptorModel

    return DescriptorModel.load(path)


class PlaceIndex:
    """Nearest places in descriptor space, exact: a brute-force scan (a k-d tree in 64 dimensions visits most
    of its leaves: 24 ms a query for 10⁵ places against ~3 ms for one matrix product, benchmarks/bench_scaling.py;
    for a few thousand places either takes well under a millisecond), faiss for very large sets when installed."""

    rerank = 32  # the scan's float32 shortlist is this much longer than k, then ranked exactly

    def __init__(self, q: np.ndarray, backend: str = "auto"):
        self.q = np.ascontiguousarray(q, dtype=np.float32)
        self.backend = "flat"
        if backend in ("auto", "faiss") and len(q) > 200_000:
            try:
                import faiss  # optional extra

                self._faiss = faiss.IndexFlatL2(self.q.shape[1])
                self._faiss.add(self.q)
                self.backend = "faiss"
            except ImportError:
                if backend == "faiss":
                    raise InputError("faiss is not installed (pip install 'threedeg[faiss]')") from None
        if self.backend == "flat":
            self._norms = np.einsum("ij,ij->i", self.q, self.q)

    def query(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(distances, indices) of the k nearest places, nearest first (Euclidean distance in q)."""
        k = int(max(1, min(k, len(self.q))))
        q = np.asarray(q, np.float32).reshape(-1)
        if self.backend == "faiss":
            d2, idx = self._faiss.search(q.reshape(1, -1), k)
            return np.sqrt(np.maximum(d2[0], 0)), idx[0].astype(np.int64)
        approx = self._norms - 2.0 * (self.q @ q)  # ‖x‖² − 2 q·x: the order of ‖q − x‖²
        m = min(len(approx), k + self.rerank)
        short = np.argpartition(approx, m - 1)[:m]
        d = np.linalg.norm(self.q[short].astype(np.float64) - q.astype(np.float64), axis=1)
        order = np.lexsort((short, d))[:k]  # exact distances; ties by index, as a k-d tree breaks them
        return d[order], short[order].astype(np.int64)


class PlaceDatabase:
    def __init__(self, poses, place_ids, q, w, classes, map_points, lidar: LidarModel, model, model_dir: Path,
                 meta: dict | None = None, config: DatabaseConfig = DatabaseConfig(), floor_heights=None,
                 calibration: FitnessCalibration | None = None):
        self.floor_heights = floor_heights
        self.calibration = calibration  # None until build-db calibrates it (threedeg.calibrate)
        self.poses = poses
        self.place_ids = place_ids
        self.q = q
        self.w = w  # an array, or a DeferredArray still being read (the property waits for it)
        self.classes = classes
        self.map_points = map_points
        self.lidar = lidar
        self.model = model
        self.model_dir = Path(model_dir)
        self.meta = meta or {}
        self.config = config
        self.index = PlaceIndex(q)
        self._prepared: PreparedMap | None = None
        # What the folder stored of the build's prepared map (``_read_prepared``), handed to it when it is made.
        self.stored_preparation: dict = {}
        # The build's partitioner, kept for the calibration's views (a second one would double the build's
        # peak memory); None for a loaded database, and dropped once calibrated.
        self.partitioner: MapPartitioner | None = None

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def w(self) -> np.ndarray:
        """(N, …) float32 yaw features; waits for a deferred read (``load(defer=True)``) and raises its error."""
        w = self._w
        if isinstance(w, DeferredArray):
            self._w = w = w.result()
        return w

    @w.setter
    def w(self, value) -> None:
        self._w = value

    @property
    def w_shape(self) -> tuple[int, ...]:
        """The shape of ``w``, known before a deferred read ends."""
        return tuple(self._w.shape)

    def wait_checked(self) -> PlaceDatabase:
        """Wait for the arrays whose reading and checks were deferred; InputError if one fails them. An answer
        made from this database is reported only after this."""
        _ = self.w
        return self

    @property
    def prepared_map(self) -> PreparedMap:
        """The registration target (covariances + k-d tree), built once on first use."""
        if self._prepared is None:
            kept, cfg = self.stored_preparation, self.config.refine
            # The normals depend on the neighbourhood they were estimated over: stored ones only for the same.
            normals = kept.get("normals") if kept.get("covariance_neighbors") == cfg.covariance_neighbors else None
            self._prepared = PreparedMap(self.map_points, cfg, downsampled=True, normals=normals,
                                         near_grids=tuple(kept.get("near_grids", ())))
            self.stored_preparation = {}  # the prepared map holds them now
        return self._prepared

    # ----------------------------------------------------------------------------------------- build
    @classmethod
    def build(cls, map_points: np.ndarray, trajectory: Trajectory, model=None, lidar: LidarModel | str | None = None,
              config: DatabaseConfig = DatabaseConfig(), progress=None) -> PlaceDatabase:
        """Partition the map at the trajectory's poses, describe every submap, prepare the map for registration.

        ``model`` None loads the shipped default; ``lidar`` (the sensor of the scans to locate) defaults to
        the model's. ``progress(done, total)`` is called after each batch.
        """
        t_start = time.perf_counter()
        if model is None or isinstance(model, (str, Path)):
            model = load_model(model)
        lidar = model.lidar if lidar is None else resolve_lidar(lidar)
        check_fov(lidar, model, config.min_fov_overlap)
        pts = np.asarray(map_points, dtype=np.float32)[:, :3]
        finite = np.isfinite(pts[:, 0]) & np.isfinite(pts[:, 1]) & np.isfinite(pts[:, 2])
        if not finite.all():
            pts = pts[finite]
        if len(pts) == 0:
            raise InputError("the map has no valid points")
        if len(pts) < MIN_MAP_POINTS:
            raise InputError(f"the map has {len(pts)} valid points; a map needs at least {MIN_MAP_POINTS:,}")
        if len(trajectory) == 0:
            raise InputError("the trajectory has no poses")
        keep = select_places(trajectory.positions, config.spacing_m)
        poses = np.ascontiguousarray(trajectory.poses[keep], dtype=np.float64)
        _check_build_size(model, poses[:, :3, 3])
        _check_places_in_map(pts, poses[:, :3, 3], config.partition.radius_m)
        t_clean = time.perf_counter()
        n_input = len(pts)
        cleaned = clean_map(pts, trajectory.poses, config.cleaning)
        pts = cleaned.points
        t_clean = time.perf_counter() - t_clean
        map_ds = registration_points(pts, config.refine.map_voxel_m)
        partitioner = MapPartitioner(pts, lidar, config.partition, cleaned.spacing_m or None)

        qs, ws, cls_probs, heights = [], [], [], []
        n, batch = len(poses), max(1, config.batch_size)
        # Worker processes (or threads) cut submaps while this thread describes the batch before (onnxruntime runs
        # without the GIL): both cores stay busy through the whole build. At most a few batches are cut ahead, so
        # the images waiting for the network stay few.
        pool = _SubmapPool(partitioner, model, config.partition.workers, n)
        try:
            pending: deque = deque()
            submitted = 0
            for start in range(0, n, batch):
                while submitted < n and submitted < start + 3 * batch:
                    pending.append(pool.submit(poses[submitted]))
                    submitted += 1
                done = [pending.popleft().get() for _ in range(min(batch, n - start))]
                heights.extend(h for _, h in done)
                desc = model.describe(np.stack([im for im, _ in done]).astype(np.float32))
                qs.append(np.asarray(desc.q, np.float32))
                ws.append(np.asarray(desc.w, np.float32))
                if desc.class_probs is not None:
                    cls_probs.append(np.asarray(desc.class_probs, np.float32))
                if progress is not None:
                    progress(start + len(done), n)
            t_describe = time.perf_counter()
        finally:
            pool.close()
        folder = model_folder(model)
        meta = {
            "places": len(poses),
            "map_points_input": n_input,
            "haze_points_left_out": cleaned.left_out,
            "build_seconds": {"clean": round(t_clean, 3), "describe": round(t_describe - t_start, 3),
                              "total": round(time.perf_counter() - t_start, 3)},
            "trajectory_has_orientation": bool(trajectory.has_orientation),
        }
        db = cls(poses, keep.astype(np.int64), np.concatenate(qs), np.concatenate(ws),
                 np.concatenate(cls_probs) if cls_probs else None, map_ds, lidar, model, folder, meta, config,
                 np.asarray(heights, dtype=np.float32))
        db.partitioner = partitioner
        return db

    # ------------------------------------------------------------------------------------- save/load
    def _header(self, files: dict[str, str], prepared: dict | None = None) -> dict:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "threedeg_version": __version__,
            "lidar": self.lidar.to_dict(),
            "model": {"variant": getattr(self.model, "variant", None), "lidar": self.model.lidar.to_dict(),
                      "config_sha256": model_identity(self.model_dir), "folder": "model"},
            "config": {"partition": asdict(self.config.partition), "refine": _refine_to_dict(self.config.refine),
                       "spacing_m": self.config.spacing_m},
            "places": len(self),
            "meta": self.meta,
            "calibration": None if self.calibration is None else self.calibration.to_dict(),
            **({} if prepared is None else {"prepared": prepared}),
            "files": files,
        }

    def _save_prepared(self, tmp: Path, files: dict[str, str]) -> dict | None:
        """Write what the prepared map holds that is pure data (normals, near-map grids), so that a process
        loading the database need not compute it; the covariances cannot be given back to small_gicp."""
        prepared, kept = self._prepared, self.stored_preparation
        if prepared is not None:
            normals, neighbors, grids = prepared.normals, prepared.config.covariance_neighbors, prepared.near_grids()
        else:  # a loaded database saved again: what it was loaded with
            normals, neighbors, grids = kept.get("normals"), kept.get("covariance_neighbors"), kept.get("near_grids")
        if normals is None and not grids:
            return None
        if normals is not None:
            np.save(tmp / NORMALS_FILE, normals, allow_pickle=False)
            files[NORMALS_FILE] = sha256_file(tmp / NORMALS_FILE)
        stored = []
        for k, grid in enumerate(sorted(grids or (), key=lambda g: g.key)[:MAX_STORED_GRIDS]):
            marks, frame = grid.stored()
            name = f"near_grid_{k}.npy"
            np.save(tmp / name, np.ascontiguousarray(marks), allow_pickle=False)
            files[name] = sha256_file(tmp / name)
            stored.append({"file": name, **frame})
        return {"normals": None if normals is None else NORMALS_FILE, "covariance_neighbors": neighbors,
                "near_grids": stored}

    def save(self, path: str | Path) -> Path:
        """Write the database folder atomically (a temp folder renamed into place)."""
        if self.calibration is None:
            raise ValueError("calibrate the database before saving it (threedeg.pipeline.build_database)")
        path = Path(path)
        with staged_dir(path) as tmp:
            files = {}
            for name in _ARRAYS:
                arr = getattr(self, name)
                if arr is None:
                    continue
                np.save(tmp / f"{name}.npy", np.ascontiguousarray(arr), allow_pickle=False)
                files[f"{name}.npy"] = sha256_file(tmp / f"{name}.npy")
            prepared = self._save_prepared(tmp, files)
            shutil.copytree(self.model_dir, tmp / "model")
            (tmp / "database.json").write_text(json.dumps(self._header(files, prepared), indent=2) + "\n")
        self.model_dir = path / "model"
        return path

    @classmethod
    def load(cls, path: str | Path, lidar: LidarModel | str | None = None, model=None,
             defer: bool = False) -> PlaceDatabase:
        """Read a database folder. Refuses another format version, tampered arrays, a model that is not the
        one the descriptors were made with, and (when ``lidar`` is given) scans from another LiDAR.

        ``defer``: the yaw features (most of a large map's bytes) are read and checked in a thread while the
        caller prepares; ``w`` and ``wait_checked`` wait for them and raise what the checks found, so a
        caller that reports answers only after ``wait_checked`` refuses the same databases."""
        path = Path(path)
        header_path = path / "database.json"
        if not path.is_dir():
            raise InputError(f"{path}: not a database folder (no such directory)")
        if not header_path.is_file():
            raise InputError(f"{path}: not a database folder (no database.json)")
        try:
            header = json.loads(header_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise InputError(f"{header_path}: not valid JSON") from None
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            raise InputError(f"{header_path}: not a threedeg place database")
        version = header.get("format_version")
        if type(version) is int and version == 1:
            raise InputError(f"{path}: built by an older threedeg, without a verification calibrated for its map: "
                             "rebuild it with 'threedeg build-db'")
        if type(version) is not int or version != FORMAT_VERSION:
            raise InputError(f"{path}: database format version {version}, this threedeg reads version "
                             f"{FORMAT_VERSION}: rebuild it with 'threedeg build-db'")
        db_lidar = LidarModel.from_dict(header.get("lidar"), source=f"{header_path} (lidar)")
        if lidar is not None:
            want = resolve_lidar(lidar)
            if not want.matches(db_lidar):
                raise InputError(f"{path}: the database was built for LiDAR '{db_lidar.name}' "
                                 f"({db_lidar.beams} beams), not '{want.name}' ({want.beams} beams): "
                                 "rebuild it with --lidar")
        files = header.get("files") or {}
        if not isinstance(files, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                                  for k, v in files.items()):
            raise InputError(f"{header_path}: 'files' must map file names to sha256 strings")
        # The settings are read before any array: a database.json from a stranger must fail as one line.
        config = _config_from_header(header.get("config"), header_path)
        meta = header.get("meta", {})
        if not isinstance(meta, dict):
            raise InputError(f"{header_path}: 'meta' must be a mapping")
        calibration = _calibration_from_header(header.get("calibration"), header_path)
        arrays = _read_arrays(path, files, deferred=("w",) if defer else ())
        model, model_dir = _database_model(path, header.get("model"), model)
        # Checksums only say the files are the ones database.json lists, not that they agree with it or with
        # the model (a buggy writer, or a stranger who re-hashed them): every array is checked, vectorised.
        _check_arrays(arrays, header.get("places"), model, path)
        check_fov(db_lidar, model, config.min_fov_overlap)
        db = cls(arrays["poses"], arrays["place_ids"], arrays["q"], arrays["w"], arrays["classes"],
                 arrays["map_points"], db_lidar, model, model_dir, meta, config, arrays["floor_heights"],
                 calibration)
        db.stored_preparation = _read_prepared(path, header.get("prepared"), files, arrays["map_points"])
        return db


def _read_npy(fpath: Path, sha256: str) -> np.ndarray:
    """One array file, its checksum checked, read without running code. The file is read once: the checksum and
    the array come from the same bytes (a large map's descriptors are most of a cold start's reading)."""
    if not fpath.is_file():
        raise InputError(f"{fpath}: missing")
    with open(fpath, "rb") as f:
        data = np.empty(fpath.stat().st_size, dtype=np.uint8)  # not zeroed first, as a bytearray would be
        if f.readinto(memoryview(data)) != len(data):
            raise InputError(f"{fpath}: changed while it was read")
    if hashlib.sha256(memoryview(data)).hexdigest() != sha256:
        raise _checksum_error(fpath)
    shape, fortran, dtype, offset = _npy_header(data[:65536].tobytes(), fpath)
    if offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize > len(data):
        raise InputError(f"{fpath}: not a plain .npy array (shorter than its header says)")
    arr = np.frombuffer(data, dtype=dtype, count=int(np.prod(shape, dtype=np.int64)), offset=offset)
    return arr.reshape(shape, order="F" if fortran else "C")


def _checksum_error(fpath: Path) -> InputError:
    return InputError(f"{fpath}: checksum does not match database.json (file changed or damaged)")


def _npy_header(head: bytes, fpath: Path) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """(shape, Fortran order, dtype, offset of the data) of a .npy file from its first bytes (a header is at
    most 64 KiB, format version 2), without running code."""
    try:
        stream = io.BytesIO(head)
        version = npy_format.read_magic(stream)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f"format version {version}")
        read_header = npy_format.read_array_header_1_0 if version == (1, 0) else npy_format.read_array_header_2_0
        shape, fortran, dtype = read_header(stream)
        if dtype.hasobject:
            raise ValueError("an array of Python objects")
    except (ValueError, EOFError) as exc:
        raise InputError(f"{fpath}: not a plain .npy array ({exc or 'empty file'})") from None
    return tuple(shape), bool(fortran), dtype, stream.tell()


class DeferredArray:
    """An array file read in a thread of its own by ``_read_npy``, its finite values checked there: the header is
    read at once (shape and dtype are known), the bytes while the caller goes on. Reading and hashing let the GIL
    go, so the thread runs beside the caller's own work (a k-d tree, imports)."""

    def __init__(self, fpath: Path, sha256: str):
        if not fpath.is_file():
            raise InputError(f"{fpath}: missing")
        with open(fpath, "rb") as f:
            head = f.read(65536)
        self.fpath, self._sha256 = fpath, sha256
        self.shape, _, self.dtype, _ = _npy_header(head, fpath)
        self._array: np.ndarray | None = None
        self._error: Exception | None = None
        # A daemon: a load that fails on another file must not wait for this one's reading.
        self._thread = threading.Thread(target=self._read, name=f"threedeg-read-{fpath.name}", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            arr = _read_npy(self.fpath, self._sha256)
            if arr.shape != self.shape or arr.dtype != self.dtype:
                raise InputError(f"{self.fpath}: changed while it was read")
            if not _all_finite(arr):
                raise InputError(f"{self.fpath}: NaN or infinite values")
            self._array = arr
        except Exception as exc:  # raised where the array is asked for
            self._error = exc

    def result(self) -> np.ndarray:
        """The array once read and checked; what the reading raised, else."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._array


def _all_finite(arr: np.ndarray) -> bool:
    """Whether every value is finite: a finite sum says so (NaN and ±inf carry through it) at a fifth of
    isfinite's cost on a large array; only a non-finite sum (or an overflow) needs the element test."""
    return bool(np.isfinite(arr.sum())) or bool(np.isfinite(arr).all())


def _read_arrays(path: Path, files: dict, deferred: tuple[str, ...] = ()) -> dict:
    """Every array database.json lists, its checksum checked, read without running code (None: not listed);
    those named in ``deferred`` as DeferredArray, started first so that they read beside the others."""
    arrays = {name: DeferredArray(path / f"{name}.npy", files[f"{name}.npy"])
              for name in deferred if f"{name}.npy" in files}
    for name in _ARRAYS:
        fname = f"{name}.npy"
        if name not in arrays:
            arrays[name] = _read_npy(path / fname, files[fname]) if fname in files else None
    for name in ("poses", "place_ids", "q", "w", "map_points"):
        if arrays[name] is None:
            raise InputError(f"{path}: {name}.npy is missing from database.json")
    return arrays


def _read_prepared(path: Path, value, files: dict, map_points: np.ndarray) -> dict:
    """What database.json's optional 'prepared' lists of the build's prepared map, read and checked against the
    map: {"normals", "covariance_neighbors", "near_grids"}. A listed file that is gone is left out (the load
    computes it, as for a database without them); one that is there must be what save writes."""
    header_path = path / "database.json"
    if value is None:
        return {}
    try:
        if not isinstance(value, dict):
            raise TypeError("'prepared' must be a mapping")
        out: dict = {}
        neighbors = value.get("covariance_neighbors")
        if value.get("normals") is not None and (path / NORMALS_FILE).is_file():
            if value["normals"] != NORMALS_FILE or NORMALS_FILE not in files:
                raise ValueError(f"prepared.normals must be {NORMALS_FILE!r}, listed in 'files'")
            integer_in(neighbors, 1, 1000, "prepared.covariance_neighbors")
            out["normals"] = _checked_normals(_read_npy(path / NORMALS_FILE, files[NORMALS_FILE]), map_points,
                                              path / NORMALS_FILE)
            out["covariance_neighbors"] = neighbors
        entries = value.get("near_grids", [])
        if not isinstance(entries, list) or len(entries) > MAX_STORED_GRIDS:
            raise TypeError(f"prepared.near_grids must be a list of at most {MAX_STORED_GRIDS}")
        low, high = (map_points.min(axis=0).astype(np.float64), map_points.max(axis=0).astype(np.float64))
        grids = []
        for k, entry in enumerate(entries):
            if not isinstance(entry, dict) or entry.get("file") != f"near_grid_{k}.npy" or entry["file"] not in files:
                raise ValueError(f"prepared.near_grids[{k}] must name near_grid_{k}.npy, listed in 'files'")
            fpath = path / entry["file"]
            if not fpath.is_file():
                continue
            frame = _grid_frame(entry, k)
            marks = _read_npy(fpath, files[entry["file"]])
            try:
                grid = NearMapGrid.from_stored(marks, frame, low, high)
            except ValueError as exc:
                raise InputError(f"{fpath}: not a near-map grid of this map ({exc})") from None
            # Every map point lies in a marked cell of any grid of this map: a spot check over the whole map.
            if not grid.contains(map_points[:: max(1, len(map_points) // 1024)]).all():
                raise InputError(f"{fpath}: the grid leaves out points of the map")
            grids.append(grid)
        out["near_grids"] = grids
        return out
    except InputError:
        raise
    except (TypeError, ValueError, KeyError) as exc:
        raise InputError(f"{header_path}: unexpected 'prepared' ({exc})") from None


def _grid_frame(entry: dict, k: int) -> dict:
    """A stored grid's frame from database.json, its types checked (TypeError/ValueError otherwise)."""
    where = f"prepared.near_grids[{k}]"
    for name in ("cover", "dense"):
        if not isinstance(entry.get(name), bool):
            raise TypeError(f"{where}.{name} must be true or false")
    number_in(entry.get("radius_m"), 1e-3, MAX_RANGE_M, f"{where}.radius_m")
    for name in ("lo", "dims"):
        v = entry.get(name)
        if not isinstance(v, list) or len(v) != 3 or not all(type(x) is int for x in v):
            raise TypeError(f"{where}.{name} must be three integers")
    return {name: entry[name] for name in ("radius_m", "cover", "lo", "dims", "dense")}


def _checked_normals(normals: np.ndarray, map_points: np.ndarray, fpath: Path) -> np.ndarray:
    """InputError unless ``normals`` are (M, 3) float64 unit vectors (or zero: a point with too few neighbours)."""
    if normals.dtype != np.float64 or normals.shape != map_points.shape:
        raise InputError(f"{fpath}: {normals.dtype} array of shape {normals.shape}, expected "
                         f"{map_points.shape} float64 (one normal per map point)")
    sq = np.einsum("ij,ij->i", normals, normals)
    ok = np.abs(sq - 1.0) < 1e-6  # NaN fails
    ok |= sq == 0.0
    if not ok.all():
        raise InputError(f"{fpath}: not unit normals")
    return normals


def _database_model(path: Path, mhead, model):
    """(model, its folder): the database's own model folder loaded, or ``model`` given by the caller, either
    checked to be the one the descriptors were made with (sha256 of its config.json)."""
    header_path = path / "database.json"
    if not isinstance(mhead, dict):
        raise InputError(f"{header_path}: 'model' must be a mapping")
    folder_name = mhead.get("folder", "model")
    if not isinstance(folder_name, str) or folder_name in ("", ".", "..") or "/" in folder_name \
            or "\\" in folder_name:
        raise InputError(f"{header_path}: model.folder must name a folder inside the database, not {folder_name!r}")
    model_dir = path / folder_name
    if model is None:
        if not model_dir.is_dir():
            raise InputError(f"{model_dir}: the database's model folder is missing")
        if model_identity(model_dir) != mhead.get("config_sha256"):
            raise InputError(f"{model_dir}: the model is not the one the database was built with")
        return load_model(model_dir), model_dir
    if model_identity(model_folder(model)) != mhead.get("config_sha256"):
        raise InputError(f"{path}: built with another model than {model_folder(model)}")
    return model, model_folder(model)


def _calibration_from_header(value, header_path: Path) -> FitnessCalibration:
    if value is None:
        raise InputError(f"{header_path}: no calibrated verification (an unfinished build?): "
                         "rebuild it with 'threedeg build-db'")
    try:
        return FitnessCalibration.from_dict(value)
    except (TypeError, ValueError, KeyError) as exc:
        raise InputError(f"{header_path}: unexpected calibration ({exc})") from None


# Place ids are lines of the map trajectory; evaluate makes a pose table indexed by them, so they are bounded.
MAX_PLACE_ID = 10 ** 7
# Map and place coordinates beyond 1000 km are no mine's: registration's voxel grids overflow int64 near 1e19.
MAX_COORD_M = 1e6
# dtype of every array as save writes it (build makes them so).
_DTYPES = {"poses": np.float64, "place_ids": np.int64, "q": np.float32, "w": np.float32, "classes": np.float32,
           "map_points": np.float32, "floor_heights": np.float32}


def _check_arrays(arrays: dict, places, model, path: Path) -> None:
    """InputError naming the file and the problem unless every array is what save writes for ``model``:
    dtype, shape (N places, the model's q and w sizes and classes), finite values, rigid poses, place ids
    increasing within [0, MAX_PLACE_ID), class probabilities, an (M ≥ 1, 3) finite map."""
    def bad(name, problem):
        return InputError(f"{path / (name + '.npy')}: {problem}")

    for name, arr in arrays.items():
        if arr is not None and arr.dtype != _DTYPES[name]:
            raise bad(name, f"{arr.dtype} array, a database stores {np.dtype(_DTYPES[name])}")
    poses = arrays["poses"]
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise bad("poses", f"shape {poses.shape}, expected (places ≥ 1, 4, 4)")
    n = len(poses)
    if type(places) is not int or places != n:
        raise InputError(f"{path / 'database.json'}: 'places' is {places!r}, poses.npy holds {n}")
    want = {"place_ids": (n,), "q": (n, model.q_dim), "w": (n, *model.w_shape), "floor_heights": (n,)}
    classes = arrays["classes"]
    if getattr(model, "has_classifier", False):
        if classes is None:
            raise InputError(f"{path}: the model has a classifier but database.json lists no classes.npy")
        want["classes"] = (n, len(model.classes))
    elif classes is not None:
        raise bad("classes", "present, but the database's model has no classifier")
    for name, shape in want.items():
        arr = arrays[name]
        if arr is not None and arr.shape != shape:
            raise bad(name, f"shape {arr.shape}, expected {shape} for {n} places and the database's model")
    if not np.isfinite(poses).all():
        raise bad("poses", "NaN or infinite values")
    if np.abs(poses[:, :3, 3]).max() > MAX_COORD_M:
        raise bad("poses", f"places farther than {MAX_COORD_M:g} m from the map origin")
    rot = poses[:, :3, :3]
    gram = np.einsum("nji,njk->nik", rot, rot) - np.eye(3)
    if (np.abs(poses[:, 3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-9 or np.abs(gram).max() > 1e-4
            or (np.linalg.det(rot) <= 0).any()):
        raise bad("poses", "not rigid transforms (rotation and translation over a last row 0 0 0 1)")
    ids = arrays["place_ids"]
    if ids.min() < 0 or ids.max() >= MAX_PLACE_ID:
        raise bad("place_ids", f"place ids {ids.min()}…{ids.max()} outside [0, {MAX_PLACE_ID:.0e})")
    if n > 1 and (np.diff(ids) <= 0).any():
        raise bad("place_ids", "place ids not strictly increasing (repeated or out of order)")
    q = arrays["q"]
    if not np.isfinite(q).all():
        raise bad("q", "NaN or infinite values")
    if (np.abs(np.einsum("ij,ij->i", q, q, dtype=np.float64) - 1.0) > 2e-3).any():
        raise bad("q", "descriptors are not unit vectors")
    if not isinstance(arrays["w"], DeferredArray) and not _all_finite(arrays["w"]):  # (a deferred one checks itself)
        raise bad("w", "NaN or infinite values")
    if classes is not None and (not ((classes >= 0) & (classes <= 1)).all()  # NaN fails too
                                or (np.abs(classes.sum(axis=1, dtype=np.float64) - 1.0) > 1e-3).any()):
        raise bad("classes", "not class probabilities (each in [0, 1], summing to 1 per place)")
    heights = arrays["floor_heights"]
    if heights is not None and np.isinf(heights).any():
        raise bad("floor_heights", "infinite (NaN marks an unknown height)")
    pts = arrays["map_points"]
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise bad("map_points", f"shape {pts.shape}, expected (points ≥ 1, 3)")
    if not np.isfinite(pts).all():
        raise bad("map_points", "NaN or infinite values")
    if max(-float(pts.min()), float(pts.max())) > MAX_COORD_M:
        raise bad("map_points", f"points farther than {MAX_COORD_M:g} m from the map origin")


def _config_from_header(cfg, header_path: Path) -> DatabaseConfig:
    """The DatabaseConfig stored in database.json; InputError for anything but the expected values."""
    cfg = {} if cfg is None else cfg
    try:
        if not isinstance(cfg, dict):
            raise TypeError("'config' is not a mapping")
        part, ref = cfg.get("partition", {}), cfg.get("refine", {})
        if not isinstance(part, dict) or not isinstance(ref, dict):
            raise TypeError("'config.partition' and 'config.refine' must be mappings")
        partition = PartitionConfig(**_tupled(part))
        levels = np.asarray(partition.levels, dtype=np.float64)
        if (levels.ndim != 2 or levels.shape[1] != 2 or not 1 <= len(levels) <= 64 or np.isnan(levels).any()
                or not (levels[:, 0] > 0).all() or not ((levels[:, 1] >= 1e-3) & (levels[:, 1] <= 100)).all()):
            raise ValueError("config.partition.levels must be 1 to 64 (range > 0, voxel in [0.001, 100] m) pairs")
        number_in(partition.radius_m, 1e-3, MAX_RANGE_M, "config.partition.radius_m")
        integer_in(partition.visibility_cols, 8, MAX_COLUMNS, "config.partition.visibility_cols")
        number_in(partition.band_deg, 0.0, 90.0, "config.partition.band_deg")
        integer_in(partition.workers, 1, 1024, "config.partition.workers")
        refine = _refine_from_dict(ref)
        spacing = cfg.get("spacing_m", 0.0)
        if isinstance(spacing, bool) or not isinstance(spacing, (int, float)):
            raise TypeError(f"config.spacing_m must be a number, not {spacing!r}")
        spacing = number_in(spacing, 0.0, MAX_RANGE_M, "config.spacing_m")
        return DatabaseConfig(partition=partition, refine=refine, spacing_m=spacing)
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise InputError(f"{header_path}: unexpected value ({exc})") from None


def _tupled(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        out[k] = tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v
    return out


def _refine_to_dict(cfg: RefineConfig) -> dict:
    # Only what the stored arrays depend on; the registration and verification settings are the
    # running version's (tuned by measurement), not frozen into every database.
    return {"map_voxel_m": cfg.map_voxel_m}


def _refine_from_dict(d: dict) -> RefineConfig:
    from dataclasses import replace

    cfg = RefineConfig()
    voxel = d.get("map_voxel_m", cfg.map_voxel_m)
    if isinstance(voxel, bool) or not isinstance(voxel, (int, float)):
        raise TypeError(f"config.refine.map_voxel_m must be a number, not {voxel!r}")
    # the stored map was thinned with this voxel; the registration's prepared map relies on it being real
    voxel = number_in(voxel, 1e-3, 10.0, "config.refine.map_voxel_m")
    return replace(cfg, map_voxel_m=voxel)
