"""Map styles: maps made the way other tools make them, and queries placed off the mapping trajectory.

``threedeg simulate --map-style STYLE`` picks how ``map.pcd`` and ``map_trajectory.tum`` are made:

  default         today's accumulation (sequence.py): a scan every 1 m (the preset's step), per-scan pose
                  noise of 1 cm / 0.05°, dust dropped, 0.1 m voxel centroids
  voxel-centroid  what FAST-LIO / LIO-SAM map saving gives: every scan of a dense mapping run (every 0.5 m)
                  accumulated with the odometry's poses, dust and all, reduced to one point per occupied voxel
                  (the centroid) at ``--map-voxel`` (0.05–0.25 m; 0.2 by default)
  slam            as voxel-centroid, from poses that drift: a smooth drift field over the world (translation
                  and yaw, ``--drift`` m per m and ``--drift-deg`` ° per m at most along the mapping route) and
                  motion blur (the part ``--blur`` of each sweep's motion left uncorrected by de-skewing)
  scanned         point-map worlds (.pcd): the map is the scanned points themselves; queries are ray-cast
                  against the surface splatted from them (mesh_world.splat_points), each hit moved onto the
                  plane of the points around it (raycast.PointSurface), not cut from the points.
                  Mesh worlds: the map is the surface sampled as a survey scan leaves it (about ``--map-voxel``
                  apart, default 8 cm, uneven by patch, 1 cm noise); queries are ray-cast against the mesh

Options of the non-default styles: ``--ghosts N`` people and vehicles per 100 m of route (cylinders and boxes
swept along short paths while the map is made: in the map, not in the query scans); ``--unmapped N`` patches
per 100 m where the map has no points (a region the mapping run never saw, or cropped).

Drift and the ground truth. The SLAM's pose error is a smooth field over space, E(p) = (yaw ψ(p) about p, then a
shift t(p)), zero at the first mapping pose (the SLAM's origin). The map is the world deformed by it: a world
point moves with the error of the mapping pose nearest to it (``DriftAnchors``), as a LIO that registers each scan
to its own map keeps a wall where it first mapped it. Because E is a field of position, not of time, a drift
mapped twice (into a dead end and back, round a loop) is mapped the same both times. The map trajectory written
is the SLAM's estimate E(p_k)·T_k; a query's ground truth is E(p)·T at the query's own position — the pose that
aligns its scan with the drifted map around it (farther out the map is deformed by the field's gradient, as a
drifted map is). The true poses are written beside: ``map_trajectory_truth.tum`` and ``scans_truth.tum``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from threedeg.errors import InputError
from threedeg.io.pointcloud import PointCloud
from threedeg.sim.slam_map import VoxelMap, perturb_pose

MAP_STYLES = ("default", "voxel-centroid", "slam", "scanned")


@dataclass(frozen=True)
class MapStyle:
    name: str = "default"
    voxel_m: float | None = None  # None: the style's own (default 0.1 m, the others 0.2 m)
    scan_step_m: float | None = None  # metres between mapping scans; None: the style's own
    drift_m_per_m: float = 0.03  # slam: the drift field's largest translation gradient along the route
    drift_deg_per_m: float = 0.1  # slam: its largest yaw gradient along the route
    drift_wavelength_m: float = 80.0  # slam: the field's longest wavelength
    blur: float = 0.5  # slam: share of each sweep's motion that de-skewing leaves in the map
    sweep_s: float = 0.1  # one revolution (10 Hz)
    ghosts_per_100m: float = 0.0
    unmapped_per_100m: float = 0.0
    unmapped_radius_m: tuple[float, float] = (1.5, 3.0)

    @property
    def is_default(self) -> bool:
        return self.name == "default"

    @property
    def voxel(self) -> float:
        return self.voxel_m if self.voxel_m is not None else (0.1 if self.is_default else 0.2)

    @property
    def step(self) -> float:
        return self.scan_step_m if self.scan_step_m is not None else 0.5

    @property
    def drifts(self) -> bool:
        return self.name == "slam" and (self.drift_m_per_m > 0 or self.drift_deg_per_m > 0)

    def to_dict(self) -> dict:
        out = {"name": self.name, "voxel_m": self.voxel}
        if self.name in ("voxel-centroid", "slam"):
            out["scan_step_m"] = self.step
        if self.name == "slam":
            out.update(drift_m_per_m=self.drift_m_per_m, drift_deg_per_m=self.drift_deg_per_m,
                       drift_wavelength_m=self.drift_wavelength_m, blur=self.blur, sweep_s=self.sweep_s)
        out.update(ghosts_per_100m=self.ghosts_per_100m, unmapped_per_100m=self.unmapped_per_100m)
        return out


def resolve_map_style(name: str | MapStyle | None = "default", *, voxel_m: float | None = None,
                      drift_m_per_m: float | None = None, drift_deg_per_m: float | None = None,
                      blur: float | None = None, ghosts_per_100m: float | None = None,
                      unmapped_per_100m: float | None = None, scan_step_m: float | None = None) -> MapStyle:
    """A checked MapStyle from the CLI's options (InputError on a bad one)."""
    if isinstance(name, MapStyle):
        style = name
    else:
        key = str(name or "default").strip().lower()
        if key not in MAP_STYLES:
            raise InputError(f"unknown map style '{name}': use one of {', '.join(MAP_STYLES)}")
        style = MapStyle(key)
    changes = {k: v for k, v in (("voxel_m", voxel_m), ("drift_m_per_m", drift_m_per_m),
                                 ("drift_deg_per_m", drift_deg_per_m), ("blur", blur),
                                 ("scan_step_m", scan_step_m), ("ghosts_per_100m", ghosts_per_100m),
                                 ("unmapped_per_100m", unmapped_per_100m)) if v is not None}
    style = replace(style, **changes)
    _check(style)
    return style


def _check(s: MapStyle) -> None:
    def bad(v, lo, hi):
        return not (v is not None and np.isfinite(v) and lo <= v <= hi)

    if s.voxel_m is not None and bad(s.voxel_m, 0.02, 1.0):
        raise InputError(f"--map-voxel must be 0.02–1 m (got {s.voxel_m})")
    if s.scan_step_m is not None and bad(s.scan_step_m, 0.05, 5.0):
        raise InputError(f"the mapping scan step must be 0.05–5 m (got {s.scan_step_m})")
    if bad(s.drift_m_per_m, 0.0, 0.5) or bad(s.drift_deg_per_m, 0.0, 2.0):
        raise InputError(f"--drift must be 0–0.5 m/m and --drift-deg 0–2 °/m (got {s.drift_m_per_m}, "
                         f"{s.drift_deg_per_m})")
    if bad(s.blur, 0.0, 1.0):
        raise InputError(f"--blur must be in [0, 1] (got {s.blur})")
    if bad(s.ghosts_per_100m, 0.0, 50.0) or bad(s.unmapped_per_100m, 0.0, 50.0):
        raise InputError(f"--ghosts and --unmapped must be 0–50 per 100 m (got {s.ghosts_per_100m}, "
                         f"{s.unmapped_per_100m})")
    if s.is_default and (s.ghosts_per_100m > 0 or s.unmapped_per_100m > 0):
        raise InputError("--ghosts and --unmapped need --map-style voxel-centroid, slam or scanned")
    if s.name == "scanned" and s.ghosts_per_100m > 0:
        raise InputError("--ghosts cannot be added to a scanned map (its points are the scan's own)")


# A scanned map's point spacing when a mesh world is sampled as one (the real Jinchuan scan: ~8 cm between points).
SURVEY_SPACING_M = 0.08
SURVEY_NOISE_M = 0.01


def surface_scan(mesh, rng: np.random.Generator, spacing_m: float) -> PointCloud:
    """A mesh's surface as a scanned point map: points at about ``spacing_m`` apart, uneven (a survey's density
    falls with range), with range noise; its intensity field left out (the mesh has none)."""
    import trimesh

    count = int(mesh.area / spacing_m ** 2)
    pts, faces = trimesh.sample.sample_surface(mesh, count, seed=int(rng.integers(2 ** 31)))
    keep = rng.random(len(pts)) < rng.uniform(0.4, 1.0, size=len(mesh.faces))[faces]  # uneven coverage by patch
    pts = pts[keep] + rng.normal(0.0, SURVEY_NOISE_M, size=(int(keep.sum()), 3))
    return PointCloud(pts.astype(np.float32), {})


# ---------------------------------------------------------------------------------------------- voxel map
def voxel_centroids(xyz: np.ndarray, intensity: np.ndarray, voxel_m: float) -> PointCloud:
    """One point per occupied voxel (a grid anchored at the origin): the mean of its points and intensities."""
    vm = VoxelMap(voxel_m)
    vm.add(np.asarray(xyz, dtype=np.float64), np.asarray(intensity, dtype=np.float64))
    return vm.cloud()


# -------------------------------------------------------------------------------------------- drift field
class DriftField:
    """The SLAM's pose error as a smooth field of position: a shift t(p) (m) and a yaw ψ(p) (rad), zero at the
    origin pose, scaled so that along ``route`` (the mapping positions, in order) neither changes faster than
    the configured rate per metre travelled."""

    def __init__(self, seed: int, route: np.ndarray, rate_m: float, rate_deg: float, wavelength_m: float = 80.0):
        self.seed = int(seed)
        self.wavelength = float(wavelength_m)
        self.origin = np.asarray(route[0], dtype=np.float64)
        self.scale = np.zeros(4)  # tx ty tz yaw
        raw = self._raw(route)
        step = np.linalg.norm(np.diff(route, axis=0), axis=1)
        moved = step > 1e-6
        if moved.any():
            grad = np.abs(np.diff(raw, axis=0))[moved] / step[moved, None]
            g_t = np.linalg.norm(grad[:, :2], axis=1).max()
            g_z, g_yaw = grad[:, 2].max(), grad[:, 3].max()
            # The vertical drift is a third of the horizontal (gravity keeps a LIO's z better).
            self.scale = np.array([rate_m / max(g_t, 1e-12), rate_m / max(g_t, 1e-12),
                                   rate_m / 3.0 / max(g_z, 1e-12), np.radians(rate_deg) / max(g_yaw, 1e-12)])

    def _raw(self, p: np.ndarray) -> np.ndarray:
        from threedeg.sim.surface import value_noise

        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        q = (p - self.origin) * np.array([1.0, 1.0, 0.5])
        comps = [value_noise(q, self.wavelength, self.seed * 4 + c + 1, octaves=3) for c in range(4)]
        at0 = [value_noise(np.zeros((1, 3)), self.wavelength, self.seed * 4 + c + 1, octaves=3)[0] for c in range(4)]
        return np.column_stack(comps) - np.asarray(at0)

    def at(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(shift (N, 3), yaw (N,)) at positions p (N, 3)."""
        f = self._raw(p) * self.scale
        return f[:, :3], f[:, 3]

    def apply(self, T: np.ndarray) -> np.ndarray:
        """The SLAM's estimate E(p)·T of true poses T (N, 4, 4): turned by ψ(p) about the sensor, then shifted."""
        T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        shift, yaw = self.at(T[:, :3, 3])
        out = T.copy()
        out[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix() @ T[:, :3, :3]
        out[:, :3, 3] = T[:, :3, 3] + shift
        return out


class DriftAnchors:
    """Where the drift field puts map points: each world point moves with the pose error of the mapping pose
    nearest to it (its anchor a: x → a + t(a) + R(ψ(a))(x − a)), as a LIO that registers every scan to its own
    map keeps a wall where it first mapped it — the map is a smooth deformation of the world, its walls not
    doubled by the drift between the scans that saw them. Anchors are looked up per 0.5 m cell (steps of the
    field's gradient × 0.5 m between cells, under a centimetre at the default rates)."""

    def __init__(self, field: DriftField, positions: np.ndarray, cell_m: float = 0.5):
        from scipy.spatial import cKDTree

        self.positions = np.asarray(positions, dtype=np.float64)
        self.shift, self.yaw = field.at(self.positions)
        self.tree = cKDTree(self.positions)
        self.cell = cell_m

    def apply(self, xyz: np.ndarray) -> np.ndarray:
        keys = np.floor(xyz / self.cell).astype(np.int64)
        cells, inv = np.unique(keys, axis=0, return_inverse=True)
        idx = self.tree.query((cells + 0.5) * self.cell)[1][inv.reshape(-1)]
        a = self.positions[idx]
        d = xyz - a
        c, s = np.cos(self.yaw[idx]), np.sin(self.yaw[idx])
        out = a + self.shift[idx]
        out[:, 0] += c * d[:, 0] - s * d[:, 1]
        out[:, 1] += s * d[:, 0] + c * d[:, 1]
        out[:, 2] += d[:, 2]
        return out


# ------------------------------------------------------------------------------------------------ ghosts
@dataclass(frozen=True)
class Ghost:
    kind: str  # "person" (vertical cylinder) or "vehicle" (box)
    start: np.ndarray  # floor point at t0
    heading: float  # direction of travel (rad); a vehicle's long axis
    speed: float
    t0: float
    duration: float
    size: tuple[float, float, float]  # person: (radius, radius, height); vehicle: (length, width, height)

    def centre(self, t: float) -> np.ndarray:
        d = np.array([np.cos(self.heading), np.sin(self.heading), 0.0])
        return self.start + d * self.speed * (np.clip(t, self.t0, self.t0 + self.duration) - self.t0)

    def active(self, t: float) -> bool:
        return self.t0 <= t <= self.t0 + self.duration

    def to_dict(self) -> dict:
        return {"kind": self.kind, "start": np.round(self.start, 3).tolist(), "heading_deg":
                round(float(np.degrees(self.heading)), 2), "speed_mps": round(self.speed, 3),
                "t0": round(self.t0, 3), "duration_s": round(self.duration, 3), "size_m": list(self.size)}


def make_ghosts(rng: np.random.Generator, poses: np.ndarray, times: np.ndarray, per_100m: float, route_m: float,
                floor_z) -> list[Ghost]:
    """People and vehicles on the mapping robot's way: each starts 3–8 m ahead of a random mapping pose when the
    robot passes it, and walks or drives along (or against) the drift for 4–12 s."""
    n = int(np.round(per_100m * route_m / 100.0))
    if per_100m > 0:
        n = max(n, 1)
    out = []
    for _ in range(n):
        k = int(rng.integers(0, len(poses)))
        heading = float(np.arctan2(poses[k, 1, 0], poses[k, 0, 0]))
        ahead = float(rng.uniform(3.0, 8.0))
        lateral = float(rng.uniform(-1.0, 1.0))
        xy = poses[k, :2, 3] + ahead * np.array([np.cos(heading), np.sin(heading)]) \
            + lateral * np.array([-np.sin(heading), np.cos(heading)])
        z = float(floor_z(xy[None], np.array([poses[k, 2, 3] - 0.6]))[0])
        vehicle = rng.random() < 0.3
        direction = heading + (0.0 if rng.random() < 0.5 else np.pi)
        size = (4.5, 2.0, 2.2) if vehicle else (0.3, 0.3, 1.75)
        speed = float(rng.uniform(1.5, 4.0) if vehicle else rng.uniform(0.6, 1.5))
        out.append(Ghost("vehicle" if vehicle else "person", np.array([xy[0], xy[1], z]), float(direction), speed,
                         float(times[k]), float(rng.uniform(4.0, 12.0)), size))
    return out


def ghost_distance(ghost: Ghost, t: float, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Distance along unit rays (N, 3) from origin to the ghost at time t (inf where missed)."""
    c = ghost.centre(t)
    o = origin - c
    if ghost.kind == "person":
        r, _, h = ghost.size
        a = dirs[:, 0] ** 2 + dirs[:, 1] ** 2
        b = 2 * (o[0] * dirs[:, 0] + o[1] * dirs[:, 1])
        cc = o[0] ** 2 + o[1] ** 2 - r * r
        disc = b * b - 4 * a * cc
        ok = (disc >= 0) & (a > 1e-12)
        with np.errstate(invalid="ignore", divide="ignore"):
            tt = np.where(ok, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * np.maximum(a, 1e-12)), np.inf)
        z = o[2] + tt * dirs[:, 2]
        return np.where(ok & (tt > 0) & (z >= 0) & (z <= h), tt, np.inf)
    length, width, h = ghost.size
    cs, sn = np.cos(-ghost.heading), np.sin(-ghost.heading)
    rot = np.array([[cs, -sn, 0], [sn, cs, 0], [0, 0, 1.0]])
    ob = rot @ o - np.array([0.0, 0.0, h / 2])
    db = dirs @ rot.T
    half = np.array([length / 2, width / 2, h / 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - ob) / db
        t2 = (half - ob) / db
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)


def add_ghosts(xyz: np.ndarray, intensity: np.ndarray, pose: np.ndarray, t: float, ghosts: list[Ghost],
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A sensor-frame scan with the ghosts active at time t in front of what the rays hit."""
    near = [g for g in ghosts if g.active(t) and np.linalg.norm(g.centre(t)[:2] - pose[:2, 3]) < 60.0]
    if not near or len(xyz) == 0:
        return xyz, intensity
    r = np.linalg.norm(xyz, axis=1)
    d = xyz / np.maximum(r, 1e-9)[:, None]
    dw = d @ pose[:3, :3].T
    hit = np.full(len(xyz), np.inf)
    for g in near:
        hit = np.minimum(hit, ghost_distance(g, t, pose[:3, 3], dw))
    front = hit < r
    if not front.any():
        return xyz, intensity
    xyz, intensity = xyz.copy(), intensity.copy()
    rr = hit[front] + rng.normal(0.0, 0.015, int(front.sum()))
    xyz[front] = (d[front] * rr[:, None]).astype(xyz.dtype)
    intensity[front] = rng.uniform(40.0, 90.0, int(front.sum())).astype(intensity.dtype)
    return xyz, intensity


# -------------------------------------------------------------------------------------------- motion blur
def blur_points(xyz: np.ndarray, pose: np.ndarray, next_pose: np.ndarray, step_s: float, style: MapStyle
                ) -> np.ndarray:
    """Sensor-frame points as a de-skewing that leaves ``blur`` of the sweep's motion would place them: a point
    of azimuth fraction f (the spin's order) is moved by f·blur of the motion between the sweep's start and end."""
    if style.blur <= 0 or step_s <= 0:
        return xyz
    rel = np.linalg.inv(pose) @ next_pose  # motion to the next mapping pose, sensor frame
    share = min(1.0, style.sweep_s / step_s) * style.blur
    f = (np.pi - np.arctan2(xyz[:, 1], xyz[:, 0])) / (2 * np.pi)
    yaw = float(np.arctan2(rel[1, 0], rel[0, 0])) * share * f
    cs, sn = np.cos(yaw), np.sin(yaw)
    out = np.empty_like(xyz, dtype=np.float64)
    out[:, 0] = cs * xyz[:, 0] - sn * xyz[:, 1]
    out[:, 1] = sn * xyz[:, 0] + cs * xyz[:, 1]
    out[:, 2] = xyz[:, 2]
    return out + (share * f)[:, None] * rel[:3, 3][None]


# ---------------------------------------------------------------------------------------- unmapped patches
def cut_patches(cloud: PointCloud, rng: np.random.Generator, poses: np.ndarray, per_100m: float, route_m: float,
                radius_m: tuple[float, float]) -> tuple[PointCloud, list[dict]]:
    """The map with spherical patches removed, each centred on a map point 2–8 m from a random mapping pose."""
    n = int(np.round(per_100m * route_m / 100.0))
    if per_100m > 0:
        n = max(n, 1)
    xyz = cloud.xyz.astype(np.float64)
    keep = np.ones(len(xyz), dtype=bool)
    patches = []
    from scipy.spatial import cKDTree

    tree = cKDTree(xyz)
    for _ in range(n):
        p = poses[int(rng.integers(0, len(poses))), :3, 3]
        near = tree.query_ball_point(p, 8.0)
        near = [i for i in near if np.linalg.norm(xyz[i] - p) >= 2.0]
        if not near:
            continue
        c = xyz[near[int(rng.integers(0, len(near)))]]
        r = float(rng.uniform(*radius_m))
        keep[tree.query_ball_point(c, r)] = False
        patches.append({"centre": np.round(c, 3).tolist(), "radius_m": round(r, 3)})
    out = PointCloud(cloud.xyz[keep], {k: v[keep] for k, v in cloud.fields.items()})
    return out, patches


# ------------------------------------------------------------------------------------------------ the map
def build_styled_map(style: MapStyle, world, farm, map_poses: np.ndarray, map_t: np.ndarray, seed: int,
                     floor_z, route_m: float, pose_noise: tuple[float, float] = (0.01, 0.05), progress=None
                     ) -> tuple[PointCloud, dict]:
    """The map of a non-default style from the true mapping poses, and what was drawn for it (meta).
    ``pose_noise``: σ (m, °) of each scan's own registration error on top of the drift."""
    from threedeg.sim.raycast import scan_rng

    streams = [np.random.default_rng(s) for s in np.random.SeedSequence([seed, 5]).spawn(4)]
    info: dict = {}
    drift = drift_of(style, seed, map_poses)
    if style.name == "scanned":
        src = world.mesh.metadata.get("source_points")
        if src is None:  # a mesh world: its surface sampled as a survey scanner leaves it
            info["survey_spacing_m"] = style.voxel_m or SURVEY_SPACING_M
            cloud = surface_scan(world.mesh, streams[3], info["survey_spacing_m"])
        else:
            xyz = np.asarray(src, dtype=np.float32)
            inten = world.mesh.metadata.get("source_intensity")
            fields = {"intensity": np.asarray(inten, dtype=np.float32)} if inten is not None else {}
            cloud = PointCloud(xyz, fields)
    else:
        ghosts = make_ghosts(streams[0], map_poses, map_t, style.ghosts_per_100m, route_m, floor_z)
        info["ghosts"] = [g.to_dict() for g in ghosts]
        anchor = None if drift is None else DriftAnchors(drift, map_poses[:, :3, 3])
        vmap = VoxelMap(style.voxel)
        chunk = 64
        for start in range(0, len(map_poses), chunk):
            idx = range(start, min(start + chunk, len(map_poses)))
            scans = farm.scans(map_poses[idx.start:idx.stop], [(seed, 11, i) for i in idx])
            for i, sc in zip(idx, scans):
                xyz, inten = sc.xyz, sc.fields["intensity"]
                if ghosts:
                    xyz, inten = add_ghosts(xyz, inten, map_poses[i], float(map_t[i]), ghosts, scan_rng(seed, 12, i))
                xyz = xyz.astype(np.float64)
                if style.name == "slam" and i + 1 < len(map_poses):
                    xyz = blur_points(xyz, map_poses[i], map_poses[i + 1], float(map_t[i + 1] - map_t[i]), style)
                T = perturb_pose(map_poses[i], scan_rng(seed, 13, i), *pose_noise)
                xyz = xyz @ T[:3, :3].T + T[:3, 3]
                vmap.add(xyz if anchor is None else anchor.apply(xyz), inten)
            if progress is not None:
                progress(len(idx))
        cloud = vmap.cloud()
    if style.unmapped_per_100m > 0:
        frame_poses = drift.apply(map_poses) if drift is not None else map_poses
        cloud, patches = cut_patches(cloud, streams[1], frame_poses, style.unmapped_per_100m, route_m,
                                     style.unmapped_radius_m)
        info["unmapped"] = patches
    if drift is not None:
        shift, yaw = drift.at(map_poses[:, :3, 3])
        info["drift"] = {"max_shift_m": round(float(np.linalg.norm(shift, axis=1).max()), 4),
                         "max_yaw_deg": round(float(np.degrees(np.abs(yaw)).max()), 4)}
    return cloud, info


def drift_of(style: MapStyle, seed: int, map_poses: np.ndarray) -> DriftField | None:
    """The style's drift field (None when it does not drift): the same for the map and the queries."""
    if not style.drifts:
        return None
    return DriftField(seed, map_poses[:, :3, 3], style.drift_m_per_m, style.drift_deg_per_m, style.drift_wavelength_m)


# ------------------------------------------------------------------------------------------- query poses
def offset_query_poses(raycaster, route, platform, rng: np.random.Generator, n: int, max_offset_m: float,
                       places: np.ndarray, t0: float, max_tilt_deg: float = 20.0, margin_m: float = 0.7
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n query poses up to ``max_offset_m`` off the mapping route — a random direction, across the drift (within
    its free width) and along it — at a random yaw; a ground platform stands on the floor (pitch and roll follow
    its slope there, up to ``max_tilt_deg``), a drone flies level. Returns poses, times and each one's distance
    to the nearest place (m)."""
    L = float(route.s[-1])
    head = np.unwrap(route.heading)
    out, tries = [], 0
    while len(out) < n and tries < 50 * max(n, 1):
        tries += 1
        s = float(rng.uniform(0.0, L))
        d = float(rng.uniform(0.0, max_offset_m))
        ang = float(rng.uniform(0, 2 * np.pi))
        s2 = float(np.clip(s + d * np.cos(ang), 0.0, L))
        c = np.array([np.interp(s2, route.s, route.xyz[:, k]) for k in range(3)])
        h = float(np.interp(s2, route.s, head))
        free = max(0.5 * float(np.interp(s2, route.s, route.width)) - margin_m, 0.0)
        lat = float(np.clip(d * np.sin(ang), -free, free))
        xy = c[:2] + lat * np.array([-np.sin(h), np.cos(h)])
        floor = _floor_at(raycaster, xy[None], c[2])[0]
        if not np.isfinite(floor):
            continue
        lo, hi = platform.height_m
        height = float(rng.uniform(lo, hi))
        roof = floor + 0.3 + float(raycaster.cast(np.array([[xy[0], xy[1], floor + 0.3]]),
                                                  np.array([[0.0, 0.0, 1.0]]))[0][0])
        z = max(min(floor + height, roof - 0.5), floor + 0.3)
        yaw = float(rng.uniform(-np.pi, np.pi))
        pitch = roll = 0.0
        if platform.follows_floor:
            ex, ey = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
            probe = np.array([xy + 0.5 * ex, xy - 0.5 * ex, xy + 0.5 * ey, xy - 0.5 * ey])
            fz = _floor_at(raycaster, probe, floor)
            if np.isfinite(fz).all():
                lim = np.radians(max_tilt_deg)
                pitch = float(np.clip(-np.arctan(fz[0] - fz[1]), -lim, lim))  # nose up on a rising floor
                roll = float(np.clip(np.arctan(fz[2] - fz[3]), -lim, lim))
        jitter = np.radians(platform.roll_pitch_deg) * rng.uniform(-1, 1, 2)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch + jitter[0], roll + jitter[1]]).as_matrix()
        T[:3, 3] = [xy[0], xy[1], z]
        out.append(T)
    poses = np.asarray(out).reshape(-1, 4, 4)
    times = t0 + np.arange(len(poses), dtype=np.float64)
    from scipy.spatial import cKDTree

    dist = cKDTree(places[:, :3, 3]).query(poses[:, :3, 3])[0] if len(poses) else np.zeros(0)
    return poses, times, dist


def _floor_at(raycaster, xy: np.ndarray, z_hint: float) -> np.ndarray:
    """The floor under each xy (ray cast down from 1.5 m above the hint; NaN where none within 4 m)."""
    origins = np.column_stack([xy, np.full(len(xy), z_hint + 1.5)])
    dist, _ = raycaster.cast(origins, np.tile([0.0, 0.0, -1.0], (len(xy), 1)))
    return np.where(dist < 4.0, z_hint + 1.5 - np.where(np.isfinite(dist), dist, 0.0), np.nan)
