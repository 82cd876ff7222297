"""Worlds from files: meshes (.stl .obj .dae .ply …, through trimesh; .dae needs pycollada) and scanned point
maps (.pcd, or a .ply without faces), which are turned into a surface by splatting.

A mesh carries no trajectory, so one is found in its free space:
1. a floor map: from below the mesh, a vertical ray per grid cell finds the lowest surface (the floor,
   if it faces up or down, not sideways) and a second ray the roof above it;
2. drift cells: floor and roof at least ``min_clearance_m`` apart; walls cut them where, at sensor height
   above each cell's floor, horizontal rays to the neighbouring cells are blocked (this also separates
   pillars and open-topped rooms from the drifts they stand in);
3. the robot's footprint: cells farther than ``robot_radius_m`` from any non-drift cell (distance
   transform), of the largest connected drift area;
4. the medial axis of that area (skeletonize), traced into chains between junction and end pixels, short
   spurs pruned, resampled into a ``DriftGraph`` whose widths come from the distance transform.
A mesh with no such area has no enclosed drift: an InputError.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from threedeg.errors import InputError
from threedeg.sim.network import DriftGraph
from threedeg.sim.raycast import Raycaster, neighbourhood_axes
from threedeg.sim.world import POINT_SUFFIXES, World


@dataclass(frozen=True)
class MeshWorldConfig:
    cell_m: float = 0.25
    min_clearance_m: float = 1.6  # floor to roof, for a cell to be a drift
    max_clearance_m: float = 40.0
    sensor_height_m: float = 0.8  # height of the wall test above the floor
    robot_radius_m: float = 0.7
    max_step_m: float = 0.4  # floor steps higher than this between neighbouring cells are walls
    spur_m: float = 3.0  # end branches of the medial axis shorter than this (+ local half width) are noise
    node_step_m: float = 2.0
    hole_m2: float = 4.0  # rock islands smaller than this inside a drift are ignored for the route
    merge_m: float = 1.5  # graph nodes closer than this along an edge are one node (a junction's pixels)
    min_drift_m: float = 6.0  # less medial axis than this: no drift
    max_route_m: float = 600.0  # one mapping run covers at most this much of a large mine
    splat_scale: float = 1.6  # splat half size as a multiple of the point spacing
    point_closing_m: float = 1.0  # point maps: close gaps in the drift mask up to about this size


def _up_rotation(up_axis: str | None) -> np.ndarray:
    key = (up_axis or "z").strip().lower()
    table = {
        "z": np.eye(3),
        # Y-up → Z-up: a rotation of +90° about x sends +y to +z (and +z to −y).
        "y": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),
        "x": np.array([[0, 0, -1.0], [0, 1.0, 0], [1.0, 0, 0]]),
    }
    if key not in table:
        raise InputError(f"unknown up axis '{up_axis}': use z, y or x")
    return table[key]


def load_surface(path: Path, scale: float | None = None, up_axis: str | None = None,
                 splat_scale: float = MeshWorldConfig.splat_scale) -> tuple[trimesh.Trimesh, str]:
    """The file's surface in metres, Z-up, and its kind ("mesh" or "points")."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if scale is not None and not (np.isfinite(scale) and scale > 0):
        raise InputError(f"{path}: scale must be a positive number (got {scale})")
    R = _up_rotation(up_axis)
    s = 1.0 if scale is None else float(scale)
    suffix = path.suffix.lower()
    if suffix in POINT_SUFFIXES:
        from threedeg.io.pointcloud import read_points

        cloud = read_points(path)
        pts = cloud.xyz.astype(np.float64)
        pts = pts @ R.T * s
        mesh = splat_points(pts, scale=splat_scale, intensity=cloud.fields.get("intensity"))
        # The scanned points themselves, for a map that is them (map_styles: --map-style scanned).
        mesh.metadata["source_points"] = pts.astype(np.float32)
        if cloud.fields.get("intensity") is not None:
            mesh.metadata["source_intensity"] = np.asarray(cloud.fields["intensity"], dtype=np.float32)
        return mesh, "points"
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except ImportError as exc:
        raise InputError(f"{path}: reading this format needs a missing package ({exc.name})") from None
    except Exception as exc:  # any loader failure is bad input
        raise InputError(f"{path}: cannot read mesh ({exc.__class__.__name__}: {str(exc)[:120]})") from None
    if isinstance(loaded, trimesh.PointCloud) or (not hasattr(loaded, "faces")) or len(loaded.faces) == 0:
        verts = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
        if len(verts) >= 100 and suffix == ".ply":
            return splat_points(verts @ R.T * s, scale=splat_scale), "points"
        raise InputError(f"{path}: the mesh has no triangles")
    verts = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64)
    if not np.isfinite(verts).all():
        raise InputError(f"{path}: the mesh has NaN or infinite vertices")
    mesh = trimesh.Trimesh(verts @ R.T * s, faces, process=False)
    # Drop degenerate triangles (zero area): they make no surface and upset normals.
    ok = mesh.area_faces > 1e-12
    if not ok.any():
        raise InputError(f"{path}: the mesh has no triangles of non-zero area")
    if not ok.all():
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[ok], process=False)
    return mesh, "mesh"


def splat_points(points: np.ndarray, k: int = 10, scale: float = MeshWorldConfig.splat_scale,
                 intensity: np.ndarray | None = None) -> trimesh.Trimesh:
    """A surface from a scanned point map: one square splat per point, in the tangent plane of its k
    nearest neighbours (normal = the smallest principal axis), sized by the local point spacing.

    With the map's ``intensity``, each splat's reflectivity (``mesh.metadata["face_albedo"]``) follows the
    rank of its point's intensity (0.2–0.5), so simulated scans see the scanned rock's bright and dark
    patches; the scanner's own intensity scale is unknown, hence ranks."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < k + 1:
        raise InputError("point map has too few points to make a surface")
    tree = cKDTree(pts)
    dist, idx = tree.query(pts, k=k + 1, workers=2)
    # Isolated points (stray returns far from the scanned surface) would make huge splats: drop them, and
    # cap every splat at a few times the typical spacing.
    spacing = np.median(dist[:, 1:4], axis=1)
    typical = float(np.median(spacing))
    keep = spacing <= 8.0 * typical
    if not keep.all():
        pts = pts[keep]
        if intensity is not None:
            intensity = np.asarray(intensity)[keep]
        tree = cKDTree(pts)
        dist, idx = tree.query(pts, k=k + 1, workers=2)
    _, vecs = neighbourhood_axes(pts[idx[:, 1:]])
    normal = vecs[:, :, 0]
    t1 = vecs[:, :, 2]
    t2 = np.cross(normal, t1)
    spacing = np.median(dist[:, 1:4], axis=1)
    half = scale * np.clip(spacing, 1e-3, 3.0 * typical)[:, None]
    corners = np.stack([pts + half * (t1 + t2), pts + half * (t1 - t2), pts + half * (-t1 - t2),
                        pts + half * (-t1 + t2)], axis=1).reshape(-1, 3)
    base = 4 * np.arange(len(pts))[:, None]
    faces = np.concatenate([base + np.array([0, 1, 2]), base + np.array([0, 2, 3])], axis=0)
    mesh = trimesh.Trimesh(corners, faces, process=False)
    if intensity is not None and len(intensity) == len(pts):
        rank = np.argsort(np.argsort(np.asarray(intensity, dtype=np.float64), kind="stable"), kind="stable")
        albedo = (0.2 + 0.3 * rank / max(len(rank) - 1, 1)).astype(np.float32)
        mesh.metadata["face_albedo"] = np.tile(albedo, 2)  # faces: all first triangles, then all second
    return mesh


def _first_hits(rc: Raycaster, origins: np.ndarray, direction, skip: float = 0.02):
    dirs = np.tile(np.asarray(direction, dtype=np.float64), (len(origins), 1))
    dist, prim = rc.cast(origins, dirs)
    return dist, prim


def floor_map(rc: Raycaster, mesh: trimesh.Trimesh, cfg: MeshWorldConfig, layers: int = 6):
    """Grid of floor z and roof z (inf: open above; NaN floor: no drift) and the cells' x/y axes.

    From below the mesh, rays go up through up to ``layers`` surfaces; a column's floor is the lowest
    near-horizontal surface with at least ``min_clearance_m`` to the next surface above it (a floor slab's
    underside and top, or a pillar's base, are passed by)."""
    lo, hi = mesh.bounds
    xs = np.arange(lo[0] + 0.5 * cfg.cell_m, hi[0], cfg.cell_m)
    ys = np.arange(lo[1] + 0.5 * cfg.cell_m, hi[1], cfg.cell_m)
    if len(xs) * len(ys) > 12_000_000:
        raise InputError(f"mesh is {hi[0] - lo[0]:.0f} × {hi[1] - lo[1]:.0f} m: too large for a "
                         f"{cfg.cell_m} m floor grid (is its scale metres? try --scale)")
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    n = X.size
    o = np.column_stack([X.ravel(), Y.ravel(), np.full(n, lo[2] - 1.0)])
    zs = np.full((layers, n), np.inf)
    nzs = np.zeros((layers, n))
    active = np.arange(n)
    for k in range(layers):
        if len(active) == 0:
            break
        d, prim = _first_hits(rc, o[active], [0, 0, 1])
        hit = prim >= 0
        active = active[hit]
        z = o[active, 2] + d[hit]
        zs[k, active] = z
        nzs[k, active] = np.abs(rc.face_normals[prim[hit], 2])
        o[active, 2] = z + 0.02
    floor = np.full(n, np.nan)
    roof = np.full(n, np.inf)
    undecided = np.ones(n, dtype=bool)
    for k in range(layers):
        above = zs[k + 1] if k + 1 < layers else np.full(n, np.inf)
        with np.errstate(invalid="ignore"):  # inf − inf where a column has no more surfaces
            gap = above - zs[k]
        ok = undecided & np.isfinite(zs[k]) & (nzs[k] > 0.5) & (gap >= cfg.min_clearance_m)
        floor[ok] = zs[k, ok]
        roof[ok] = above[ok]
        undecided &= ~ok
    return xs, ys, floor.reshape(X.shape), roof.reshape(X.shape)


def _wall_cuts(rc: Raycaster, xs, ys, floor, cfg: MeshWorldConfig) -> np.ndarray:
    """Cells whose horizontal ray at sensor height to the +x or +y neighbour (or from it) is blocked."""
    ok = np.isfinite(floor)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    blocked = np.zeros(floor.shape, dtype=bool)
    idx = np.nonzero(ok)
    z = floor[idx] + cfg.sensor_height_m
    origins = np.column_stack([X[idx], Y[idx], z])
    for direction in ([1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]):
        dist, _ = _first_hits(rc, origins, direction)
        blocked[idx] |= dist < cfg.cell_m
    # A step in the floor higher than a robot climbs is a wall too (a pillar's top is no drift floor).
    f = np.where(ok, floor, np.inf)
    for axis in (0, 1):
        with np.errstate(invalid="ignore"):
            step = np.abs(np.diff(f, axis=axis))
        step = np.where(np.isfinite(step), step, 0.0) > cfg.max_step_m
        lo_side = np.zeros_like(blocked)
        hi_side = np.zeros_like(blocked)
        if axis == 0:
            lo_side[:-1] = step
            hi_side[1:] = step
        else:
            lo_side[:, :-1] = step
            hi_side[:, 1:] = step
        blocked |= lo_side | hi_side
    return blocked


def _trace_skeleton(skel: np.ndarray) -> list[list[tuple[int, int]]]:
    """Chains of 8-connected skeleton pixels between key pixels (ends, junctions), and closed loops."""
    offs = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
    pix = set(zip(*np.nonzero(skel)))

    def nbrs(p):
        return [(p[0] + a, p[1] + b) for a, b in offs if (p[0] + a, p[1] + b) in pix]

    deg = {p: len(nbrs(p)) for p in pix}
    keys = sorted(p for p in pix if deg[p] != 2)
    seen_steps: set[tuple[tuple[int, int], tuple[int, int]]] = set()
    chains = []
    for k in keys:
        for n in nbrs(k):
            if (k, n) in seen_steps:
                continue
            chain = [k, n]
            seen_steps.add((k, n))
            seen_steps.add((n, k))
            prev, cur = k, n
            while deg[cur] == 2:
                nxt = [q for q in nbrs(cur) if q != prev]
                if not nxt:
                    break
                prev, cur = cur, nxt[0]
                seen_steps.add((prev, cur))
                seen_steps.add((cur, prev))
                chain.append(cur)
                if cur == k:
                    break
            chains.append(chain)
    # Loops without any key pixel.
    visited = {p for c in chains for p in c}
    for p in sorted(pix - visited):
        if p in visited:
            continue
        chain = [p]
        visited.add(p)
        prev, cur = None, p
        while True:
            nxt = [q for q in nbrs(cur) if q != prev and q not in visited]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
            visited.add(cur)
            chain.append(cur)
        chain.append(p)
        chains.append(chain)
    return chains


def _prune(skel: np.ndarray, dist_m: np.ndarray, cfg: MeshWorldConfig, rounds: int = 3) -> np.ndarray:
    """Remove end branches shorter than spur_m + the local half width (wall bumps make such spurs)."""
    from skimage.morphology import skeletonize

    skel = skel.copy()
    for _ in range(rounds):
        chains = _trace_skeleton(skel)
        pix_deg = {}
        for c in chains:
            for p in (c[0], c[-1]):
                pix_deg[p] = pix_deg.get(p, 0) + 1
        removed = False
        for c in chains:
            if c[0] == c[-1]:
                continue
            end_a = pix_deg.get(c[0], 0) == 1 and _is_end(skel, c[0])
            end_b = pix_deg.get(c[-1], 0) == 1 and _is_end(skel, c[-1])
            if end_a == end_b:  # both ends free (an isolated piece) or neither (an inner chain)
                continue
            length = len(c) * cfg.cell_m
            junction = c[-1] if end_a else c[0]
            if length < cfg.spur_m + dist_m[junction]:
                for p in c:
                    if p != junction:
                        skel[p] = False
                removed = True
        if not removed:
            break
        skel = skeletonize(skel)
    return skel


def _is_end(skel, p) -> bool:
    r0, r1 = max(p[0] - 1, 0), min(p[0] + 2, skel.shape[0])
    c0, c1 = max(p[1] - 1, 0), min(p[1] + 2, skel.shape[1])
    return int(skel[r0:r1, c0:c1].sum()) - 1 <= 1


def graph_from_free_space(xs, ys, floor, drift: np.ndarray, cfg: MeshWorldConfig, source: str) -> DriftGraph:
    from scipy import ndimage
    from skimage.morphology import skeletonize

    # Small islands of rock (a boulder, a stalagmite, one wall-cut cell) would put loops into the medial
    # axis: fill holes smaller than hole_m2.
    holes, n_holes = ndimage.label(~drift)
    if n_holes:
        area = ndimage.sum(np.ones_like(drift), holes, index=np.arange(1, n_holes + 1)) * cfg.cell_m ** 2
        border = np.unique(np.r_[holes[0], holes[-1], holes[:, 0], holes[:, -1]])
        small = np.nonzero(area < cfg.hole_m2)[0] + 1
        small = small[~np.isin(small, border)]
        drift = drift | np.isin(holes, small)
    dist_m = ndimage.distance_transform_edt(drift) * cfg.cell_m
    walkable = dist_m >= cfg.robot_radius_m
    lab, n = ndimage.label(walkable, structure=np.ones((3, 3)))
    if n == 0:
        raise InputError(f"{source}: no enclosed drift found (no floor with a roof ≥ {cfg.min_clearance_m} m "
                         f"above it and walls around it): no trajectory")
    sizes = ndimage.sum(walkable, lab, index=np.arange(1, n + 1))
    main = lab == (1 + int(np.argmax(sizes)))
    skel = skeletonize(main)
    skel = _prune(skel, dist_m, cfg)
    chains = _trace_skeleton(skel)
    total = sum(len(c) for c in chains) * cfg.cell_m
    if total < cfg.min_drift_m:
        raise InputError(f"{source}: no enclosed drift found (its free space has {total:.1f} m of centre-line; "
                         f"need ≥ {cfg.min_drift_m} m): no trajectory")
    nodes: list[np.ndarray] = []
    node_of: dict[tuple[int, int], int] = {}
    edges, widths = [], []

    def xyz(p):
        z = floor[p]
        return np.array([xs[p[0]], ys[p[1]], z if np.isfinite(z) else 0.0])

    def node(p):
        if p not in node_of:
            node_of[p] = len(nodes)
            nodes.append(xyz(p))
        return node_of[p]

    step = max(2, round(cfg.node_step_m / cfg.cell_m))
    for c in chains:
        if len(c) < 2:
            continue
        keep = sorted({*range(0, len(c) - 1, step), len(c) - 1})
        if c[0] == c[-1] and len(keep) < 4:  # a loop needs at least a triangle
            continue
        ids = []
        for k in keep:
            p = c[k]
            if k in (0, len(c) - 1):
                ids.append(node(p))
            else:
                nodes.append(xyz(p))
                ids.append(len(nodes) - 1)
        for a, b, ka, kb in zip(ids[:-1], ids[1:], keep[:-1], keep[1:]):
            if a == b:
                continue
            half = np.median([dist_m[q] for q in c[ka:kb + 1]])
            edges.append((a, b))
            widths.append(2.0 * float(half))
    if not edges:
        raise InputError(f"{source}: no enclosed drift found: no trajectory")
    nodes_a, edges_a, w = _merge_short_edges(np.asarray(nodes), np.asarray(edges), np.asarray(widths),
                                             cfg.merge_m)
    zeros = np.zeros(len(w))
    return DriftGraph(nodes_a, edges_a, w, zeros, zeros, zeros)


def _merge_short_edges(nodes: np.ndarray, edges: np.ndarray, widths: np.ndarray, merge_m: float):
    """Collapse edges shorter than merge_m (a crossing's medial axis has several branch pixels close
    together: they are one junction), then drop self-loops and duplicate edges."""
    parent = np.arange(len(nodes))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    length = np.linalg.norm(nodes[edges[:, 0], :2] - nodes[edges[:, 1], :2], axis=1)
    for e in np.argsort(length, kind="stable"):
        if length[e] >= merge_m:
            break
        a, b = find(edges[e, 0]), find(edges[e, 1])
        if a != b:
            parent[max(a, b)] = min(a, b)
    roots = np.array([find(i) for i in range(len(nodes))])
    uniq, new_id = np.unique(roots, return_inverse=True)
    merged = np.zeros((len(uniq), 3))
    np.add.at(merged, new_id, nodes)
    merged /= np.bincount(new_id)[:, None]
    e2 = new_id[edges]
    keep = e2[:, 0] != e2[:, 1]
    e2, w2 = e2[keep], widths[keep]
    key = np.sort(e2, axis=1)
    _, first = np.unique(key[:, 0] * len(uniq) + key[:, 1], return_index=True)
    first = np.sort(first)
    return merged, e2[first], w2[first]


def _fill_nan_nearest(a: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    bad = ~np.isfinite(a)
    if not bad.any() or bad.all():
        return a
    idx = ndimage.distance_transform_edt(bad, return_distances=False, return_indices=True)
    return a[tuple(idx)]


def drift_mask(mesh: trimesh.Trimesh, kind: str = "mesh", config: MeshWorldConfig = MeshWorldConfig()):
    """The free-space grid of a surface: cell axes, floor z and the drift cells (steps 1–2 above)."""
    rc = Raycaster(mesh, threads=1)
    try:
        xs, ys, floor, roof = floor_map(rc, mesh, config)
        gap = roof - floor
        enclosed = np.isfinite(floor) & (gap <= config.max_clearance_m)
        open_top = np.isfinite(floor) & ~np.isfinite(roof)
        # A closed drift mesh has roofed floors (its open "floors" are the tops of its roofs); a mesh of
        # walls only (no roof) has open floors, and its roofed cells are the insides of solid pillars.
        drift = enclosed if enclosed.sum() >= open_top.sum() else open_top
        if drift.any():
            drift &= ~_wall_cuts(rc, xs, ys, np.where(drift, floor, np.nan), config)
    finally:
        rc.close()
    if kind == "points" and drift.any():
        # A scanned map has gaps between its splats where rays slip through: close them, as a drift's
        # floor and walls are continuous.
        from scipy import ndimage

        r = max(1, round(config.point_closing_m / config.cell_m))
        drift = ndimage.binary_closing(drift, structure=np.ones((3, 3)), iterations=r)
        floor = _fill_nan_nearest(floor)
    return xs, ys, floor, drift


def world_from_mesh(mesh: trimesh.Trimesh, name: str, kind: str = "mesh", info: dict | None = None,
                    config: MeshWorldConfig = MeshWorldConfig(), mend=None) -> World:
    """A world from a surface in metres, Z-up: its drift graph found in its free space. ``mend(xs, ys,
    floor, drift) -> drift`` may repair the drift cells first (tile seams)."""
    xs, ys, floor, drift = drift_mask(mesh, kind, config)
    if mend is not None:
        drift = mend(xs, ys, floor, drift)
    graph = graph_from_free_space(xs, ys, floor, drift, config, name)
    info = dict(info or {})
    info.update({"kind": kind, "triangles": len(mesh.faces), "bounds_m": np.round(mesh.bounds, 2).tolist(),
                 "graph": graph.summary(), "free_space_cell_m": config.cell_m})
    return World(Path(name).stem, kind, mesh, graph, info, max_route_m=config.max_route_m)


def world_from_file(path: Path, scale: float | None = None, up_axis: str | None = None,
                    config: MeshWorldConfig = MeshWorldConfig()) -> World:
    path = Path(path)
    mesh, kind = load_surface(path, scale=scale, up_axis=up_axis, splat_scale=config.splat_scale)
    return world_from_mesh(mesh, str(path), kind, {"file": path.name, "scale": scale, "up_axis": up_axis or "z"},
                           config)
