"""LiDAR ray casting against a triangle mesh with Embree (through ``embreex``, as ``trimesh`` uses it), and
the sensor's noise model.

Every beam elevation × every column is cast from the sensor's pose; a hit gives the range along the beam.
The noise model (``NoiseConfig``) then adds what a real spinning LiDAR does underground: range noise growing
with range (σ = 1.5 cm + 3·10⁻⁴·r, of the order of the VLP-16's ±3 cm accuracy), dropouts (1–5 % of the
returns, more at grazing incidence), short returns off dust at 0.5–3 m, and no return under the minimum
range or beyond the maximum. Scans are in the sensor frame with ``ring`` (beam index, bottom = 0, uint16)
and ``intensity`` (0–255, from the surface's albedo and the incidence angle).
"""

from __future__ import annotations

import itertools
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import trimesh

from threedeg.errors import InputError
from threedeg.io.pointcloud import PointCloud
from threedeg.lidar import LidarModel


@dataclass(frozen=True)
class NoiseConfig:
    enabled: bool = True
    range_sigma_m: float = 0.015  # σ at zero range
    range_sigma_per_m: float = 3e-4  # σ growth per metre of range
    dropout: tuple[float, float] = (0.01, 0.05)  # fraction of returns lost, drawn per scan
    grazing_dropout_cos: float = 0.08  # below this |cos(incidence)| a return is lost half the time
    dust_fraction: tuple[float, float] = (0.0005, 0.004)  # rays that return off dust, drawn per scan
    dust_range_m: tuple[float, float] = (0.5, 3.0)

    def to_dict(self) -> dict:
        return {"enabled": self.enabled, "range_sigma_m": self.range_sigma_m,
                "range_sigma_per_m": self.range_sigma_per_m, "dropout": list(self.dropout),
                "grazing_dropout_cos": self.grazing_dropout_cos, "dust_fraction": list(self.dust_fraction),
                "dust_range_m": list(self.dust_range_m)}


NO_NOISE = NoiseConfig(enabled=False)


def beam_directions(lidar: LidarModel) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (beams × columns, 3) in the sensor frame and the ring of each.

    Column j points at the centre of range-image column j (threedeg.projection: yaw = π(1 − 2(j+½)/W)),
    so a noiseless scan projects one return per pixel.
    """
    elev = np.radians(lidar.beam_elevations_deg())
    yaw = np.pi * (1.0 - 2.0 * (np.arange(lidar.columns) + 0.5) / lidar.columns)
    E, Y = np.meshgrid(elev, yaw, indexing="ij")  # (beams, columns)
    ce = np.cos(E)
    dirs = np.stack([ce * np.cos(Y), ce * np.sin(Y), np.sin(E)], axis=-1)
    ring = np.broadcast_to(np.arange(lidar.beams, dtype=np.uint16)[:, None], E.shape)
    # Column-major (firing) order: all beams of column 0, then column 1 …, as a spinning sensor emits them.
    return (np.ascontiguousarray(dirs.transpose(1, 0, 2).reshape(-1, 3)),
            np.ascontiguousarray(ring.T.reshape(-1)))


class Raycaster:
    """Embree scene of one mesh; casts batches of rays. ``threads`` > 1 splits a batch over threads, which
    helps only where embreex releases the GIL (the build used here does not: use ``ScanFarm`` processes)."""

    def __init__(self, mesh: trimesh.Trimesh, threads: int = 1):
        if mesh is None or len(mesh.faces) == 0:
            raise InputError("world mesh has no triangles")
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        # Embree works in float32: shift to the mesh's centre so that coordinates stay small.
        self.origin = np.asarray(mesh.bounds.mean(axis=0), dtype=np.float64)
        self.mesh = mesh
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float32)
        self._albedo: dict[int, np.ndarray] = {}
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._scene, vertices=(mesh.vertices - self.origin).astype(np.float32),
                     indices=np.asarray(mesh.faces, dtype=np.int32))
        self.threads = max(1, int(threads))
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        points = mesh.metadata.get("source_points")
        self.surface = PointSurface(points) if points is not None else None

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance to the first hit (inf where none) and the hit triangle (-1) for unit directions."""
        o = np.ascontiguousarray(np.asarray(origins, dtype=np.float64) - self.origin, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        if len(o) == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64)
        if self._pool is None or len(o) < 20000:
            return self._run(o, d)
        # Fixed chunking: the result does not depend on thread timing.
        bounds = np.linspace(0, len(o), self.threads + 1).astype(int)
        parts = list(self._pool.map(lambda ab: self._run(o[ab[0]:ab[1]], d[ab[0]:ab[1]]),
                                    itertools.pairwise(bounds)))
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def _run(self, o, d):
        res = self._scene.run(o, d, output=1)
        prim = np.asarray(res["primID"], dtype=np.int64)
        dist = np.where(prim >= 0, np.asarray(res["tfar"], dtype=np.float64), np.inf)
        if self.surface is not None:
            dist = self.surface.onto(o.astype(np.float64) + self.origin, d.astype(np.float64), dist)
        return dist, prim

    def face_albedo(self, seed: int) -> np.ndarray:
        """A reflectivity per triangle (0.2–0.5): smooth value noise at the face centres, as rock varies."""
        given = self.mesh.metadata.get("face_albedo")
        if given is not None and len(given) == len(self.mesh.faces):  # e.g. from a scanned map's intensity
            return np.asarray(given, dtype=np.float32)
        if seed not in self._albedo:
            from threedeg.sim.surface import value_noise

            centres = np.asarray(self.mesh.triangles_center)
            self._albedo[seed] = (0.35 + 0.15 * value_noise(centres, 3.0, seed, 2)).astype(np.float32)
        return self._albedo[seed]

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


def neighbourhood_axes(neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroids (N, 3), principal axes (N, 3, 3)) of N neighbourhoods of K points (N, K, 3): the axes are
    columns by ascending variance, so column 0 is the normal of the neighbourhood's plane."""
    centre = neighbours.mean(axis=1)
    centred = neighbours - centre[:, None]
    return centre, np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred) / neighbours.shape[1])[1]


class PointSurface:
    """The surface a scanned point map describes, for rays that hit its splats (mesh_world.splat_points).

    A splat is a flat square about three point spacings wide, tilted as its neighbours' noise has it, so a ray
    that hits one lands up to a spacing off the surface the points lie on; a real LiDAR's beam ends on the rock
    itself. Each hit is moved along its ray onto the plane of the map points around it (a moving least-squares
    step, Alexa et al., "Point set surfaces", IEEE Vis 2001), unless that plane is grazing or far from the hit."""

    neighbours = 10
    min_cos = 0.2  # a plane seen at grazing incidence leaves the hit where it is
    max_shift_spacings = 2.0

    def __init__(self, points: np.ndarray):
        from scipy.spatial import cKDTree

        self.points = np.asarray(points, dtype=np.float64)
        self.tree = cKDTree(self.points)
        d, _ = self.tree.query(self.points[:: max(1, len(self.points) // 20000)], k=4)
        self.spacing = float(np.median(d[:, 1:]))

    def onto(self, origins: np.ndarray, dirs: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """Hit distances moved onto the points' local plane (misses stay inf)."""
        out = dist.copy()
        hit = np.flatnonzero(np.isfinite(dist))
        if len(hit) == 0 or len(self.points) < self.neighbours:
            return out
        o, d = origins[hit], dirs[hit]
        p = o + d * dist[hit, None]
        _, idx = self.tree.query(p, k=self.neighbours)
        c, axes = neighbourhood_axes(self.points[idx])
        n = axes[:, :, 0]
        cos = np.einsum("ij,ij->i", d, n)
        ok = np.abs(cos) >= self.min_cos
        shift = np.einsum("ij,ij->i", c - p, n) / np.where(ok, cos, 1.0)
        ok &= np.abs(shift) <= self.max_shift_spacings * self.spacing
        out[hit[ok]] = dist[hit[ok]] + shift[ok]
        return out


@dataclass
class ScanCaster:
    """Casts a ``LidarModel`` from poses against a ``Raycaster`` and applies the noise model."""

    raycaster: Raycaster
    lidar: LidarModel
    noise: NoiseConfig = NoiseConfig()
    albedo_seed: int = 0

    def __post_init__(self):
        dirs, self.ring = beam_directions(self.lidar)
        self.dirs = dirs.astype(np.float32)

    def ranges(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noiseless range of every beam (beams·columns,), inf where nothing was hit, and the triangles."""
        R, t = pose[:3, :3], pose[:3, 3]
        world_dirs = self.dirs @ R.T
        return self.raycaster.cast(np.broadcast_to(t, world_dirs.shape), world_dirs)

    def ranges_many(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ranges for several poses in one Embree call (faster): arrays (P, beams·columns)."""
        poses = np.asarray(poses).reshape(-1, 4, 4)
        world_dirs = np.matmul(self.dirs[None], poses[:, :3, :3].transpose(0, 2, 1)).reshape(-1, 3)
        origins = np.repeat(poses[:, :3, 3], len(self.dirs), axis=0)
        dist, prim = self.raycaster.cast(origins, world_dirs)
        return dist.reshape(len(poses), -1), prim.reshape(len(poses), -1)

    def scan(self, pose: np.ndarray, rng: np.random.Generator, dist=None, prim=None) -> PointCloud:
        """One scan in the sensor frame (x y z, intensity, ring), after the noise model."""
        if dist is None:
            dist, prim = self.ranges(pose)
        lid, nz = self.lidar, self.noise
        r = dist.copy()
        hit = np.isfinite(r)
        # Incidence: angle between the beam and the hit triangle's normal (either side).
        cos_inc = np.zeros(len(r), dtype=np.float32)
        albedo = np.full(len(r), 0.35, dtype=np.float32)
        if hit.any():
            # The normal turned into the sensor frame once, instead of every beam into the world frame.
            n = self.raycaster.face_normals[prim[hit]] @ pose[:3, :3].astype(np.float32)
            cos_inc[hit] = np.abs((n * self.dirs[hit]).sum(axis=1))
            albedo[hit] = self.raycaster.face_albedo(self.albedo_seed)[prim[hit]]
        intensity = 255.0 * albedo * (0.25 + 0.75 * cos_inc)
        if nz.enabled:
            n = len(r)
            sigma = nz.range_sigma_m + nz.range_sigma_per_m * np.where(hit, r, 0.0)
            r = r + rng.standard_normal(n, dtype=np.float32) * sigma
            p_drop = float(rng.uniform(*nz.dropout))
            p_dust = float(rng.uniform(*nz.dust_fraction))
            # One uniform draw per ray decides its fate: [0, p_drop) lost, [p_drop, p_drop + p_dust) dust;
            # the upper half also decides the grazing losses (independent of the first two in effect,
            # as p_drop + p_dust ≪ ½).
            u = rng.random(n, dtype=np.float32)
            drop = (u < p_drop) | ((cos_inc < nz.grazing_dropout_cos) & (u >= 0.5))
            r[drop] = np.inf
            intensity = intensity * (0.9 + 0.2 * rng.random(n, dtype=np.float32))
            # Dust: a few rays return early off airborne particles, with a weak echo.
            dust = (u >= p_drop) & (u < p_drop + p_dust)
            lo, hi = nz.dust_range_m
            dust_r = lo + (hi - lo) * (u - p_drop) / max(p_dust, 1e-12)
            dust &= dust_r < r
            r[dust] = dust_r[dust]
            intensity[dust] = 1.0 + 11.0 * rng.random(int(dust.sum()))
        keep = np.isfinite(r) & (r >= lid.range_min_m) & (r <= lid.range_max_m)
        xyz = (self.dirs[keep] * r[keep, None]).astype(np.float32)
        return PointCloud(xyz, {"intensity": np.clip(intensity[keep], 0, 255).astype(np.float32),
                                "ring": self.ring[keep].astype(np.uint16)})


def scan_rng(seed: int, stream: int, index: int) -> np.random.Generator:
    """The noise generator of one scan: its own seed, so a scan does not depend on which process cast it."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(stream), int(index)])


_WORKER: ScanCaster | None = None


def _init_worker(vertices, faces, lidar_dict, noise, albedo_seed, face_albedo=None, source_points=None):
    global _WORKER
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if face_albedo is not None:
        mesh.metadata["face_albedo"] = face_albedo
    if source_points is not None:
        mesh.metadata["source_points"] = source_points
    _WORKER = ScanCaster(Raycaster(mesh, threads=1), LidarModel.from_dict(lidar_dict), noise, albedo_seed)


def _cast_chunk(caster: ScanCaster, poses: np.ndarray, keys: list[tuple[int, int, int]]):
    dist, prim = caster.ranges_many(poses)
    out = []
    for k in range(len(poses)):
        sc = caster.scan(poses[k], scan_rng(*keys[k]), dist[k], prim[k])
        out.append((sc.xyz, sc.fields["intensity"], sc.fields["ring"]))
    return out


def _worker_chunk(args):
    poses, keys, noise = args
    _WORKER.noise = noise
    return _cast_chunk(_WORKER, poses, keys)


class ScanFarm:
    """Casts the scans of many poses, here or in ``workers`` processes (spawned, each with its own Embree
    scene: embreex holds the GIL while it casts, so threads do not help). Each scan's noise has its own seed
    (``scan_rng``), so the scans are the same whatever the number of workers."""

    def __init__(self, mesh: trimesh.Trimesh, lidar: LidarModel, noise: NoiseConfig = NoiseConfig(),
                 albedo_seed: int = 0, workers: int = 1, batch: int = 8):
        self.local = ScanCaster(Raycaster(mesh, threads=1), lidar, noise, albedo_seed)
        self.noise = noise
        self.batch = max(1, int(batch))
        self.pool = None
        if workers > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self.pool = ProcessPoolExecutor(
                int(workers), mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker,
                initargs=(np.asarray(mesh.vertices), np.asarray(mesh.faces), lidar.to_dict(), noise,
                          albedo_seed, mesh.metadata.get("face_albedo"), mesh.metadata.get("source_points")))

    def scans(self, poses: np.ndarray, keys: list[tuple[int, int, int]], noise: NoiseConfig | None = None
              ) -> list[PointCloud]:
        """Scans at poses; keys[i] = (seed, stream, index) seeds scan i's noise; noise overrides the farm's."""
        poses = np.asarray(poses).reshape(-1, 4, 4)
        noise = self.noise if noise is None else noise
        chunks = [(poses[i:i + self.batch], keys[i:i + self.batch], noise)
                  for i in range(0, len(poses), self.batch)]
        if self.pool is None or len(chunks) < 2:
            self.local.noise = noise
            parts = [_cast_chunk(self.local, p, k) for p, k, _ in chunks]
        else:
            parts = list(self.pool.map(_worker_chunk, chunks))
        return [PointCloud(xyz, {"intensity": inten, "ring": ring}) for part in parts for xyz, inten, ring in part]

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()
            self.pool = None
        self.local.raycaster.close()
