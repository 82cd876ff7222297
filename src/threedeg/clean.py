"""Map cleaning: the haze of stray points in a drift's free space, found and left out before places are cut.

An accumulated map (a SLAM tool's voxel map) keeps every return that ever came back, also those off dust, spray
and people near the mapping sensor. They lie in the free space of the drift, near the trajectory, and in a
place's range image the nearest point of a pixel wins: a thin haze around the place covers the view of the walls
that a scan of the same spot shows (docs/foreign-maps.md, "Haze in accumulated maps").

A point is haze when both hold:
1. it is not on a surface: its neighbourhood is not flat (λ_min / λ_max of the covariance of its nearest
   neighbours) or is sparse (its 8th neighbour far, in map spacings);
2. it is seen through: from the mapping pose nearest it, most map points in its direction (a bin of a few
   degrees, within reach of that pose) lie well behind it.
Walls, floors and the faces of pillars are surfaces and stay; a rough corner is kept unless the map also
goes on behind it.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from threedeg.geometry import thin_by_distance
from threedeg.partition import CellIndex, map_point_spacing, voxel_downsample


@dataclass(frozen=True)
class CleaningConfig:
    haze: bool = True  # leave stray points in the free space out of place images and the registration map
    neighbours: int = 16  # of a point, for its neighbourhood's shape
    max_sphericity: float = 0.15  # λ_min / λ_max above this: not flat, so not a surface
    max_gap: float = 1.8  # 8th neighbour farther than this many map spacings: too sparse for a surface
    reach_m: float = 10.0  # how far behind a point, seen from its pose, the map may go on
    bin_deg: float = 4.0  # direction bins of that test: wider than the map's spacing seen from the pose
    behind_m: float = 0.3  # the map must go on at least this far behind the point
    behind_share: float = 0.5  # ... for this share of the map points in its direction
    pose_spacing_m: float = 3.0  # the trajectory thinned to this before it serves as the points' poses
    crop_voxel_m: float = 0.1  # denser maps are thinned to this for the direction test

    def __post_init__(self):
        bad = [name for name, ok in (
            ("neighbours", self.neighbours >= 8), ("max_sphericity", 0 < self.max_sphericity <= 1),
            ("max_gap", self.max_gap > 0), ("reach_m", 0 < self.reach_m <= 100), ("bin_deg", 0 < self.bin_deg <= 90),
            ("behind_m", 0 < self.behind_m < self.reach_m), ("behind_share", 0 < self.behind_share <= 1),
            ("pose_spacing_m", self.pose_spacing_m >= 0), ("crop_voxel_m", self.crop_voxel_m >= 0)) if not ok]
        if bad:
            raise ValueError(f"{', '.join(bad)} out of range (neighbours ≥ 8, max_sphericity and "
                             "behind_share in (0, 1], bin_deg in (0, 90], 0 < behind_m < reach_m ≤ 100)")


@dataclass(frozen=True)
class CleanedMap:
    points: np.ndarray  # (M, 3) float32: the map without its haze
    left_out: int  # haze points left out
    spacing_m: float  # the input map's point spacing (partition.map_point_spacing), measured on the way


def clean_map(points: np.ndarray, poses: np.ndarray, config: CleaningConfig = CleaningConfig()) -> CleanedMap:
    """The map without its haze (``config.haze`` False: as it is, spacing unmeasured, 0)."""
    pts = np.asarray(points, dtype=np.float32)[:, :3]
    if not config.haze:
        return CleanedMap(pts, 0, 0.0)
    drop, spacing = _haze(pts, poses, None, config)
    return CleanedMap(pts[~drop] if drop.any() else pts, int(drop.sum()), spacing)


def haze_mask(points: np.ndarray, poses: np.ndarray, spacing_m: float | None = None,
              config: CleaningConfig = CleaningConfig()) -> np.ndarray:
    """(N,) bool: the map points that are haze (see the module's note). ``poses`` (P, 4, 4): the map's
    trajectory; ``spacing_m``: the map's point spacing (None: measured)."""
    return _haze(points, poses, spacing_m, config)[0]


def _haze(points, poses, spacing_m, config) -> tuple[np.ndarray, float]:
    import small_gicp

    # float32 throughout (the maps' own precision): float64 copies of a 10⁷-point map would double the peak.
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32)[:, :3])
    out = np.zeros(len(pts), dtype=bool)
    if len(pts) <= config.neighbours:
        return out, 0.0
    tree = small_gicp.KdTree(small_gicp.PointCloud(pts.astype(np.float64)), 2)  # the spacing and the neighbourhoods
    if spacing_m is None:
        spacing_m = map_point_spacing(pts, tree=tree)
    if len(poses) == 0 or spacing_m <= 0:
        return out, spacing_m
    # The direction test first: its cost is one crop per pose whatever it tests, and it leaves few points (those
    # with the map behind them) for the neighbourhoods, which cost per point.
    seen = np.flatnonzero(_seen_through(pts, poses, spacing_m, config))
    if len(seen):
        out[seen[~_on_surface(tree, pts, seen, spacing_m, config)]] = True
    return out, spacing_m


def _on_surface(tree, pts: np.ndarray, idx: np.ndarray, spacing_m: float, config: CleaningConfig,
                chunk: int = 131072) -> np.ndarray:
    """For the points ``idx``: does a surface (flat, dense) hold each?"""
    flat = np.empty(len(idx), dtype=bool)
    for a in range(0, len(idx), chunk):  # chunks: the neighbourhoods of 10⁷ points would be gigabytes at once
        k, sq = tree.batch_knn_search(pts[idx[a:a + chunk]].astype(np.float64), config.neighbours, 2)
        nb = pts[np.asarray(k)].astype(np.float64)
        nb -= nb.mean(axis=1, keepdims=True)
        ev = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", nb, nb))  # ascending; the 1/k does not change a ratio
        sparse = np.sqrt(np.asarray(sq)[:, 7]) > config.max_gap * spacing_m
        flat[a:a + chunk] = (ev[:, 0] <= config.max_sphericity * np.maximum(ev[:, 2], 1e-18)) & ~sparse
    return flat


def _seen_through(pts: np.ndarray, poses: np.ndarray, spacing_m: float, config: CleaningConfig) -> np.ndarray:
    """(N,) bool: seen from its nearest pose, do most map points in each point's direction lie well behind it?"""
    import small_gicp

    centres = np.asarray(poses, dtype=np.float64)[:, :3, 3]
    centres = np.ascontiguousarray(centres[thin_by_distance(centres, config.pose_spacing_m)])
    centre_tree = small_gicp.KdTree(small_gicp.PointCloud(centres), 2)
    chunk = 1 << 20  # float64 queries a chunk at a time
    near = np.concatenate([np.asarray(centre_tree.batch_nearest_neighbor_search(
        pts[a:a + chunk].astype(np.float64), 2)[0], dtype=np.int32) for a in range(0, len(pts), chunk)])
    # The shares need only an even density: maps denser than the thinning are thinned for the crops.
    thin = max(spacing_m, config.crop_voxel_m)
    crops = CellIndex(voxel_downsample(pts, thin) if thin > spacing_m else pts, config.reach_m / 4)
    n_az, n_el = int(np.ceil(360.0 / config.bin_deg)), int(np.ceil(180.0 / config.bin_deg))
    step = np.radians(config.bin_deg)

    def bins(x: np.ndarray, y: np.ndarray, z: np.ndarray, r: np.ndarray) -> np.ndarray:
        az = np.floor((np.arctan2(y, x) + np.float32(np.pi)) / np.float32(step)).astype(np.int64) % n_az
        with np.errstate(invalid="ignore", divide="ignore"):
            el = np.floor((np.arcsin(np.clip(z / r, -1.0, 1.0)) + np.float32(np.pi / 2)) / np.float32(step))
        return np.clip(np.nan_to_num(el).astype(np.int64), 0, n_el - 1) * n_az + az

    # Ranges counted in steps of half behind_m: a histogram per direction bin instead of a sort per crop.
    q = config.behind_m / 2.0
    n_r = int(np.ceil(config.reach_m / q)) + 1
    n_bins = n_az * n_el
    out = np.zeros(len(pts), dtype=bool)
    order = np.argsort(near, kind="stable")
    bounds = np.searchsorted(near[order], np.arange(len(centres) + 1))

    def test(b: int) -> None:
        mine = order[bounds[b]:bounds[b + 1]]
        x, y, z = crops.around(centres[b], config.reach_m)
        r_crop = np.sqrt(x * x + y * y + z * z)
        hist = np.bincount(bins(x, y, z, r_crop) * n_r + np.minimum((r_crop / q).astype(np.int64), n_r - 1),
                           minlength=n_bins * n_r).reshape(n_bins, n_r)
        # beyond[k, j]: points of bin k at range step j or farther.
        beyond = np.cumsum(hist[:, ::-1], axis=1, dtype=np.int32)[:, ::-1]
        p = pts[mine] - centres[b].astype(np.float32)
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        r = np.sqrt(x * x + y * y + z * z)
        k = bins(x, y, z, r)
        j = np.minimum(np.ceil((r + config.behind_m) / q).astype(np.int64), n_r - 1)
        # Most of its direction lies behind it: a stray point in front of a wall, not the edge of a pillar (whose
        # direction is shared by the pillar's own face).
        out[mine] = (r < config.reach_m) & (beyond[k, j] >= config.behind_share * np.maximum(beyond[k, 0], 1))

    # The poses' points are disjoint, and numpy's array work runs without the GIL: two threads share the poses.
    with ThreadPoolExecutor(2) as ex:
        list(ex.map(test, np.flatnonzero(np.diff(bounds)).tolist()))
    return out
