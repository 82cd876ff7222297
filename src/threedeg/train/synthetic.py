"""A small procedural tunnel sequence for tests and bootstrapping (numpy only, no ray casting).

The world is a floor plan of corridor segments (varying width, rough walls, niches) rasterised on a 2D grid;
walls, floor and ceiling become points. Map submaps come from threedeg.partition at poses along the
centre lines; query "scans" are the partitioner's view of a denser copy of the map from laterally offset,
sometimes reversed poses, with range noise. It stands in for threedeg.sim in unit tests, where a real ray
caster would be slower; the shipped model is trained on threedeg.sim's worlds.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
from scipy.ndimage import binary_dilation, gaussian_filter

from threedeg.geometry import yaw_pose
from threedeg.io.sequence import write_sequence
from threedeg.lidar import resolve_lidar
from threedeg.partition import MapPartitioner, PartitionConfig, voxel_downsample

CELL = 0.2


def _polyline(points, step=1.0):
    pts = np.asarray(points, float)
    out = [pts[0]]
    for a, b in itertools.pairwise(pts):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.extend(a + (b - a) * t for t in np.linspace(0, 1, n + 1)[1:])
    return np.array(out)


def tunnel_world(seed: int = 0, length: float = 60.0):
    """(map points (N,3), centre-line paths [(M,2)], junction points (J,2))."""
    rng = np.random.default_rng(seed)
    bend = rng.uniform(-0.6, 0.6)
    main = _polyline([[0, 0], [length * 0.5, 0], [length * 0.5 + length * 0.5 * np.cos(bend),
                                                  length * 0.5 * np.sin(bend)]])
    j = main[int(len(main) * 0.3)]
    side_dir = rng.choice([-1, 1])
    branch = _polyline([j, j + np.array([rng.uniform(-5, 5), side_dir * length * 0.35])])
    paths = [main, branch]
    lo = np.min(np.vstack(paths), axis=0) - 10
    hi = np.max(np.vstack(paths), axis=0) + 10
    shape = np.ceil((hi - lo) / CELL).astype(int)
    gx, gy = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    cells = np.stack([gx, gy], -1) * CELL + lo + CELL / 2
    half_width = gaussian_filter(rng.uniform(1.5, 3.5, shape), 12, mode="nearest")
    half_width = 1.4 + (half_width - half_width.min()) / (np.ptp(half_width) + 1e-9) * 1.6
    free = np.zeros(shape, bool)
    from scipy.spatial import cKDTree

    tree = cKDTree(np.vstack([_polyline(p, 0.2) for p in paths]))
    d, _ = tree.query(cells.reshape(-1, 2))
    d = d.reshape(shape) + gaussian_filter(rng.normal(0, 0.6, shape), 2)
    free = d < half_width
    # Niches: a few random blobs of extra space along the walls make places distinct.
    wall_cells = np.argwhere(binary_dilation(free, iterations=2) & ~free)
    for c in wall_cells[rng.choice(len(wall_cells), size=max(4, int(length / 6)), replace=False)]:
        r = rng.integers(3, 8)
        free[max(0, c[0] - r):c[0] + r, max(0, c[1] - r):c[1] + r] = True
    height = 2.5 + 2.0 * gaussian_filter(rng.uniform(0, 1, shape), 15, mode="nearest")
    wall = binary_dilation(free) & ~free
    pts = []
    for (ix, iy) in np.argwhere(wall):
        xy = cells[ix, iy]
        h = height[ix, iy]
        z = np.arange(0, h, CELL)
        pts.append(np.column_stack([np.repeat(xy[None], len(z), 0), z]))
    fx, fy = np.nonzero(free)
    fxy = cells[fx, fy]
    pts.append(np.column_stack([fxy, np.zeros(len(fxy))]))
    pts.append(np.column_stack([fxy, height[fx, fy]]))
    points = np.vstack(pts)
    points += rng.normal(0, 0.03, points.shape)
    return points.astype(np.float32), paths, np.array([j])


def _poses_along(path, spacing, offset=0.0, reverse=False, start=0.0):
    seg = np.diff(path, axis=0)
    s = np.r_[0, np.cumsum(np.linalg.norm(seg, axis=1))]
    out = []
    for t in np.arange(start, s[-1], spacing):
        i = min(np.searchsorted(s, t, side="right") - 1, len(seg) - 1)
        d = seg[i] / (np.linalg.norm(seg[i]) + 1e-12)
        p = path[i] + d * (t - s[i]) + offset * np.array([-d[1], d[0]])
        yaw = np.arctan2(d[1], d[0]) + (np.pi if reverse else 0.0)
        out.append(yaw_pose(yaw, (p[0], p[1], 1.0)))
    return out


def _label(xy, heading_change, junctions):
    if len(junctions) and np.min(np.linalg.norm(junctions - xy, axis=1)) < 5.0:
        return "junction"
    return "turn" if heading_change > np.radians(25) else "straight"


def make_synthetic_sequence(out: Path, seed: int = 0, length: float = 60.0, lidar="vlp16") -> Path:
    """Write a sequence folder (docs/design.md, "Sequence folder") of a procedural tunnel; a few seconds for 60 m."""
    rng = np.random.default_rng(seed + 1000)
    lid = resolve_lidar(lidar)
    points, paths, junctions = tunnel_world(seed, length)
    map_points = voxel_downsample(points, 0.2)
    map_poses = [p for path in paths for p in _poses_along(path, 1.0)]
    scan_poses = []
    for path in paths:
        scan_poses += _poses_along(path, 2.0, offset=rng.uniform(-0.6, 0.6), start=0.5)
        scan_poses += _poses_along(path, 2.0, offset=rng.uniform(-0.6, 0.6), reverse=True, start=1.5)
    part = MapPartitioner(points, lid, PartitionConfig(levels=((float("inf"), 0.05),), radius_m=40.0, workers=1))
    scans, labels = [], []
    for T in scan_poses:
        local = part.submap(T)
        r = np.linalg.norm(local, axis=1, keepdims=True)
        local = local * (1 + rng.normal(0, 0.01, r.shape) / np.maximum(r, 1e-3))
        keep = rng.random(len(local)) > 0.05
        scans.append(local[keep].astype(np.float32))
        xy = T[:2, 3]
        # Heading change along the nearest path over ±5 m.
        best = min(paths, key=lambda p: np.min(np.linalg.norm(p - xy, axis=1)))
        i = int(np.argmin(np.linalg.norm(best - xy, axis=1)))
        a, b = best[max(0, i - 5)], best[min(len(best) - 1, i + 5)]
        m = best[i]
        h1, h2 = np.arctan2(*(m - a)[::-1]), np.arctan2(*(b - m)[::-1])
        change = abs((h2 - h1 + np.pi) % (2 * np.pi) - np.pi) if i >= 1 and i < len(best) - 1 else 0.0
        labels.append(_label(xy, change, junctions))
    meta = {"world": f"synthetic-tunnel-{seed}", "seed": seed, "lidar": lid.to_dict(), "platform": "ground",
            "generator": "threedeg.train.synthetic 1"}
    return write_sequence(out, map_points, np.array(map_poses), scans, np.array(scan_poses), labels, meta)
