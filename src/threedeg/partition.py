"""Map + trajectory → submaps in local frames (docs/design.md, "The pipeline").

For each trajectory pose p_i = (R_i, t_i): crop the map to a radius around t_i (cells of points), move the
crop into the pose's frame with the inverse transform m_local = R_iᵀ (m − t_i), and keep what a sensor
there could see: points inside its vertical FOV and range, the nearest point per pixel of the sensor's
own beam image. The submap's range image then looks like a live scan taken at p_i.

A trajectory of positions only has no heading: its submaps use the map's axes (R_i = I).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from threedeg.lidar import LidarModel
from threedeg.projection import RangeImageSpec, degrees_in_place, nearest_per_pixel, nearest_row, row_grid

# Slack of the float32 pre-test of the beam band, far above its rounding error (~1e-5°).
_BAND_MARGIN_DEG = 1e-3


@dataclass(frozen=True)
class PartitionConfig:
    # Crop radius. 40 m is what the shipped model was trained with; a 100 m crop (levels extended to 0.64 m
    # voxels) was slower to cut and gave the same success with that model (0.95 vs 0.97, 60 held-out queries).
    radius_m: float = 40.0
    # The map is thinned more with distance so that its angular density, seen from the pose, stays
    # roughly even: (up to this range, voxel size). Beyond the last entry up to radius_m, the last voxel.
    # Each level's voxel keeps the angular spacing seen from the pose under one column (1°) at its inner radius.
    levels: tuple[tuple[float, float], ...] = ((5.0, 0.05), (10.0, 0.08), (20.0, 0.16), (float("inf"), 0.32))
    visibility: bool = True  # keep only the nearest point per sensor pixel (else the whole crop in range)
    # Columns of the visibility image (one row per beam). Coarser than the sensor (1800 for a VLP-16) on
    # purpose: a column must be wider than the map's point spacing, or a wall shows what is behind it.
    visibility_cols: int = 360
    band_deg: float = 0.25  # least half-width of the elevation band a beam samples
    workers: int = 2


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point (the first) per voxel; cheap and deterministic."""
    if voxel_m <= 0 or len(points) == 0:
        return points
    return points.take(_first_per_voxel(points[:, 0], points[:, 1], points[:, 2], voxel_m), axis=0)


def _first_per_voxel(x: np.ndarray, y: np.ndarray, z: np.ndarray, voxel_m: float) -> np.ndarray:
    """Ascending indices of the first point in each voxel of size ``voxel_m``. Works on coordinate rows: the
    min/max over the 3-wide axis of an (N, 3) key array cost 14 ms each for 785k points, on rows 0.7 ms."""
    flat = _flat_keys(x, y, z, voxel_m)[0]
    order, flat = _stable_order(flat)
    # Stable: the first point of a voxel comes first in its run.
    first = order.take(np.concatenate([[0], np.flatnonzero(flat[1:] != flat[:-1]) + 1]))
    return np.sort(first)


def _flat_keys(x: np.ndarray, y: np.ndarray, z: np.ndarray, size_m: float):
    """Flat int64 key of each point's cube of side ``size_m`` (x-major), the lowest cube (3,) and the grid's
    dims (3,). Built in place: a map's worth of int64 temporaries is what bounds the preparation's memory."""
    keys = []
    for a in (x, y, z):
        # Per axis in int32 where the map's extent allows (a 9 M-point map's three int64 axes were 214 MB).
        k = np.floor(a / size_m)
        small = len(x) == 0 or max(abs(float(k.min())), abs(float(k.max()))) < 2 ** 30
        keys.append(k.astype(np.int32 if small else np.int64))
        del k
    lo = np.array([int(k.min()) for k in keys], dtype=np.int64) if len(x) else np.zeros(3, np.int64)
    for k, m in zip(keys, lo):
        k -= k.dtype.type(m)
    dims = np.array([int(k.max()) + 1 for k in keys], dtype=np.int64) if len(x) else np.ones(3, np.int64)
    kx, ky, kz = keys
    del keys
    flat = kx.astype(np.int64)
    del kx
    flat *= dims[1]
    flat += ky
    del ky
    flat *= dims[2]
    flat += kz
    return flat, lo, dims


def _stable_order(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(np.argsort(keys, kind="stable"), the sorted keys) for integer keys ≥ 0. Key and index packed in one
    int64 are unique, so numpy's plain sort (SIMD, not stable) gives the stable order: 25 vs 210 ms for 1.6 M
    keys in random order, 14 vs 21 ms for keys that are mostly in order already (measured)."""
    n = len(keys)
    bits = max(1, (n - 1).bit_length())
    if n == 0 or int(keys.max()) >= 1 << (63 - bits):
        order = np.argsort(keys, kind="stable")
        return order, keys.take(order)
    # In place, and the indices added a block at a time: a map's worth of int64 temporaries fewer (the caller's
    # keys are consumed).
    packed = np.left_shift(keys, bits, out=keys)
    block = 1 << 20
    for start in range(0, n, block):
        packed[start:start + block] |= np.arange(start, min(start + block, n), dtype=np.int64)
    packed.sort()
    keys_sorted = packed >> bits
    packed &= (1 << bits) - 1
    return packed, keys_sorted


def _nested(coarse_m: float, fine_m: float) -> bool:
    """True when every voxel of size ``coarse_m`` is a union of voxels of size ``fine_m`` in float32
    arithmetic: the ratio is an exact power of two (0.08 → 0.16 → 0.32). Then thinning the finer level's
    output gives what thinning the whole map gives: x / (2^k v) rounds to (x / v) / 2^k, floor(q / 2^k) =
    floor(floor(q) / 2^k), and the first point of a coarse voxel is the first of its own fine voxel, so it
    survives the finer level and still comes first among the survivors."""
    if not (coarse_m > 0 and fine_m > 0):
        return False
    c, f = np.float32(coarse_m), np.float32(fine_m)
    ratio = float(c) / float(f)
    k = round(np.log2(ratio)) if ratio >= 1 else -1
    return k >= 0 and float(c) == float(f) * 2.0 ** k


def map_point_spacing(points: np.ndarray, sample: int = 2000, seed: int = 0, tree=None) -> float:
    """Typical distance between neighbouring map points on a surface: the median distance to the 4th
    nearest neighbour (on a square grid of spacing a, the four nearest lie at a). ``tree``: a small_gicp KdTree
    already built over these points, asked instead of building one (the same exact distances)."""
    if len(points) < 8:
        return 0.0
    rng = np.random.default_rng(seed)
    probe = points[rng.choice(len(points), min(sample, len(points)), replace=False)]
    if tree is not None:
        _, sq = tree.batch_knn_search(np.asarray(probe, dtype=np.float64), 5, 2)
        return float(np.median(np.sqrt(np.asarray(sq)[:, 4])))
    from scipy.spatial import cKDTree  # build only: scipy.spatial is a third of a second of a cold locate

    # An unbalanced, uncompacted tree with 64-point leaves builds 3.3x faster (82 vs 276 ms for 785k points;
    # its 2000 queries stay ~6 ms) and answers the same: a nearest-neighbour distance does not depend on how
    # the space was split.
    d, _ = cKDTree(points, leafsize=64, balanced_tree=False, compact_nodes=False).query(probe, k=5)
    return float(np.median(d[:, 4]))


class CellIndex:
    """Points bucketed in cubic cells and sorted so that every cell is one contiguous slice: a ball query is
    a handful of slices and one vectorised distance test (no per-point Python objects, unlike a k-d tree's
    index lists, which dominated the cost of cutting submaps).

    The points are kept as three contiguous rows (x, y, z): numpy's reductions over the 3-wide axis of an
    (N, 3) array and its boolean row masks are 5-15x slower than the same work on 1-D rows (measured,
    numpy 2.4: sum(axis=1) 1.5 ms vs 0.09 ms per 100k points)."""

    def __init__(self, points: np.ndarray, cell_m: float, rows: bool = False):
        """``points`` (N, 3), or (3, N) coordinate rows with ``rows=True``."""
        xyz = np.asarray(points) if rows else np.asarray(points).T
        self.cell = float(cell_m)
        n = xyz.shape[1]
        flat, self.lo, self.dims = _flat_keys(xyz[0], xyz[1], xyz[2], self.cell)
        order, flat = _stable_order(flat)
        self.xyz = np.ascontiguousarray(xyz[:3].take(order, axis=1))  # (3, N): rows x, y, z, cell by cell
        del order
        first = np.flatnonzero(flat[1:] != flat[:-1]) + 1
        self.starts = np.concatenate([[0], first]).astype(np.int64) if n else first.astype(np.int64)
        self.cells = flat[self.starts]
        self.ends = np.append(self.starts[1:], n).astype(np.int64)
        # Lower corner of each occupied cell's box, (3, cells) float64.
        stride = int(self.dims[1] * self.dims[2])
        self._stride = stride
        self._box_lo = (np.stack([self.cells // stride, (self.cells // self.dims[2]) % self.dims[1],
                                  self.cells % self.dims[2]]) + self.lo[:, None]) * self.cell
        # A point's cell comes from float32 arithmetic: it may stick out of its cell's box by a few ulps of its
        # coordinates (~6e-8 relative); the cells a crop skips stay this far clear of the shell.
        self.margin = 0.01 + 1e-6 * (max(float(-xyz[:3].min()), float(xyz[:3].max())) if n else 0.0)

    @property
    def points(self) -> np.ndarray:
        """(N, 3) view of the points, cell by cell."""
        return self.xyz.T

    def runs(self, centre: np.ndarray, outer: float, inner: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(starts, ends) of the storage slices holding every cell that meets the shell
        inner ≤ ‖p − centre‖ ≤ outer, with a margin far above float32 rounding (no point of the shell is lost),
        in storage order; neighbouring cells make one slice."""
        none = np.zeros(0, np.int64), np.zeros(0, np.int64)
        if len(self.cells) == 0:
            return none
        c = np.asarray(centre, dtype=np.float64)
        lo = np.floor((c - outer) / self.cell).astype(np.int64) - self.lo
        hi = np.floor((c + outer) / self.cell).astype(np.int64) - self.lo
        # Cells are sorted x-major: those within reach in x are one range of the cell list; the distance test
        # below drops the ones too far in y or z (cheaper than listing the cube's cells one by one, unless the
        # map is so wide in y and z that the slab holds many more cells than the cube).
        a, b = np.searchsorted(self.cells, [lo[0] * self._stride, (hi[0] + 1) * self._stride])
        lo, hi = np.maximum(lo, 0), np.minimum(hi, self.dims - 1)
        if b <= a or np.any(hi < lo):
            return none
        if b - a <= 4 * int(np.prod(hi - lo + 1)):
            pos = np.arange(a, b)
            box_lo = self._box_lo[:, a:b]
        else:
            ix, iy, iz = np.meshgrid(*(np.arange(i, j + 1) for i, j in zip(lo, hi)), indexing="ij")
            wanted = ((ix * self.dims[1] + iy) * self.dims[2] + iz).ravel()
            pos = np.minimum(np.searchsorted(self.cells, wanted), len(self.cells) - 1)
            pos = pos[self.cells[pos] == wanted]
            box_lo = self._box_lo[:, pos]
        d_lo = box_lo - c[:, None]  # from the centre to each box's lower and upper faces
        d_hi = d_lo + self.cell
        near = np.maximum(np.maximum(d_lo, -d_hi), 0.0)
        far = np.maximum(np.abs(d_lo), np.abs(d_hi))
        eps = self.margin + 1e-6 * float(np.abs(c).max())
        meets = near[0] * near[0] + near[1] * near[1] + near[2] * near[2] <= (outer + eps) ** 2
        if inner - eps > 0:
            meets &= far[0] * far[0] + far[1] * far[1] + far[2] * far[2] >= (inner - eps) ** 2
        pos = pos[meets]
        if len(pos) == 0:
            return none
        brk = np.flatnonzero(np.diff(pos) != 1)
        return self.starts[pos[np.concatenate([[0], brk + 1])]], self.ends[pos[np.append(brk, len(pos) - 1)]]

    def _gather(self, run_s: np.ndarray, run_e: np.ndarray) -> np.ndarray:
        """(3, M) points of the slices ``runs`` gave, in storage order (a view when they are one slice)."""
        if len(run_s) == 1:
            return self.xyz[:, run_s[0]:run_e[0]]
        return np.concatenate([self.xyz[:, s:e] for s, e in zip(run_s.tolist(), run_e.tolist())] or
                              [self.xyz[:, :0]], axis=1)

    def _centred(self, run_s: np.ndarray, run_e: np.ndarray, centre: np.ndarray, inner: float, outer: float):
        """(3, M) p − centre (float32) of the points of those slices, and the indices of those in the shell."""
        c = np.asarray(centre).astype(np.float32)[:, None]
        d = np.empty((3, int(np.sum(run_e - run_s))), np.float32)
        at = 0
        for s, e in zip(run_s.tolist(), run_e.tolist()):  # gather and subtract in one pass
            np.subtract(self.xyz[:, s:e], c, out=d[:, at:at + e - s])
            at += e - s
        d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        within = d2 < outer * outer
        if inner > 0:  # d2 ≥ 0 always holds: one pass less for the innermost level
            within &= d2 >= inner * inner
        return d, np.flatnonzero(within)

    def around(self, centre: np.ndarray, outer: float) -> np.ndarray:
        """(3, M) float32 rows p − centre of the points with ‖p − centre‖ < outer."""
        run_s, run_e = self.runs(centre, outer)
        d, keep = self._centred(run_s, run_e, centre, 0.0, outer)
        return d.take(keep, axis=1)

    def ball(self, centre: np.ndarray, inner: float, outer: float) -> np.ndarray:
        """Points with inner ≤ ‖p − centre‖ < outer, (M, 3) float32."""
        run_s, run_e = self.runs(centre, outer, inner)
        _, keep = self._centred(run_s, run_e, centre, inner, outer)
        return np.ascontiguousarray(self._gather(run_s, run_e).take(keep, axis=1).T)


class MapPartitioner:
    """Preprocess the map once (thin per level, bucket in cells), then cut submaps at any poses."""

    def __init__(self, map_points: np.ndarray, lidar: LidarModel, config: PartitionConfig = PartitionConfig(),
                 spacing_m: float | None = None):
        """``spacing_m``: the map's point spacing when already measured (map_point_spacing), else measured here."""
        self.config = config
        self.lidar = lidar
        pts = np.asarray(map_points, dtype=np.float32)[:, :3]
        rows = np.ascontiguousarray(pts.T)
        shells, inner = [], 0.0  # (inner, outer, voxel) of each level in use
        for outer, voxel in config.levels:
            outer = min(outer, config.radius_m)
            if outer <= inner:
                break
            shells.append((inner, outer, voxel))
            inner = outer
        # A level nested in the one before is thinned from that one's output (see _nested): such levels form a
        # chain; chains are independent of each other.
        chains: list[list[int]] = []
        for i, (_, _, voxel) in enumerate(shells):
            if i and _nested(voxel, shells[i - 1][2]):
                chains[-1].append(i)
            else:
                chains.append([i])

        def thin_chain(levels: list[int]) -> list[CellIndex]:
            out, source = [], rows
            for i in levels:
                voxel, outer = shells[i][2], shells[i][1]
                if voxel > 0 and source.shape[1]:
                    source = source.take(_first_per_voxel(*source, voxel), axis=1)
                out.append(CellIndex(source, max(1.0, outer / 2), rows=True))
            return out

        # numpy sorts and gathers, and the spacing measure's k-d tree build, run without the GIL: two threads
        # share the spacing and the chains. (One thread per chain made the bench build slower on the shared
        # 2-core machine, by the page faults and cache misses of a larger working set, and peaked 30 MB higher.)
        # Longest chain first, then the spacing, then the rest: the two threads finish close together.
        chains.sort(key=len, reverse=True)
        with ThreadPoolExecutor(2) as ex:
            jobs = [ex.submit(thin_chain, chains[0])]
            spacing = ex.submit(map_point_spacing, pts) if not spacing_m else None
            jobs += [ex.submit(thin_chain, chain) for chain in chains[1:]]
            by_level = {i: c for chain, job in zip(chains, jobs) for i, c in zip(chain, job.result())}
            native = spacing.result() if spacing is not None else float(spacing_m)
        # A level is never denser than the map itself: the gap filling below needs the real spacing.
        self.levels = [(inner, outer, max(voxel, native), by_level[i])
                       for i, (inner, outer, voxel) in enumerate(shells)]
        self._level_voxels = np.array([lv[2] for lv in self.levels], dtype=np.float32)
        self.spec = RangeImageSpec.beams(lidar, config.visibility_cols)
        self.spec = RangeImageSpec(self.spec.rows, self.spec.cols, self.spec.fov_down_deg, self.spec.fov_up_deg,
                                   lidar.range_min_m, min(lidar.range_max_m, config.radius_m),
                                   self.spec.row_elevations_deg)
        self.row_elevations = np.asarray(self.spec.row_elevations_deg, dtype=float)
        # Evenly spaced beams: the beam nearest a pitch is arithmetic (as in projection.nearest_row).
        _, step = row_grid(tuple(float(e) for e in self.row_elevations))
        self._even_rows = None if step is None else (self.row_elevations[0], step)
        beams = lidar.beam_elevations_deg()
        # A beam samples at most half-way to its neighbour.
        self.half_spacing_deg = 0.5 * float(np.min(np.diff(beams))) if len(beams) > 1 else 0.5 * lidar.fov_deg

    def submap(self, pose: np.ndarray, fill_gaps: bool = True) -> np.ndarray:
        """Visible map points around ``pose``, in the pose's local frame, float32 (M, 3). ``fill_gaps`` False:
        no copies of near points into the columns between them (a view for registration, where copies turned
        about the sensor would lie off the surfaces)."""
        x, y, z, voxel = self._local_crop(pose)
        if not self.config.visibility:
            local = np.column_stack([x, y, z])
            r = np.linalg.norm(local, axis=1)
            keep = (r > self.lidar.range_min_m) & (r < min(self.lidar.range_max_m, self.config.radius_m))
            return local[keep]
        x, y, z, r, v, u, voxel = self._visible_candidates(x, y, z, voxel)
        # One pass does both occlusion and sampling (see _visible_candidates); the nearest point per
        # (beam, column) wins.
        if fill_gaps:
            src, shift = self._fill_near_gaps(x, y, voxel)
        else:
            src, shift = np.arange(len(x)), np.zeros(len(x), dtype=np.int64)
        n, cols = len(x), self.spec.cols
        # Entries [0, n) are the points themselves (shift 0), the rest their copies.
        flat = np.empty(len(src), dtype=np.int64)
        np.multiply(v, cols, out=flat[:n])
        flat[:n] += u
        sc = src[n:]
        flat[n:] = v.take(sc) * cols + (u.take(sc) - shift[n:]) % cols
        _, win = nearest_per_pixel(flat, r.take(src), self.spec.rows * cols)
        win.sort()
        pick = src.take(win)
        out = np.empty((len(pick), 3), np.float32)
        out[:, 0], out[:, 1], out[:, 2] = x.take(pick), y.take(pick), z.take(pick)
        k = int(np.searchsorted(win, n))  # win ascends: the copies that won come last
        if k < len(win):
            # A copy is its point turned about z by whole columns (+1 column = −360°/cols of yaw, see u).
            a = shift.take(win[k:]) * (2.0 * np.pi / cols)
            c, s_ = np.cos(a).astype(np.float32), np.sin(a).astype(np.float32)
            p = out[k:]
            out[k:] = np.column_stack([c * p[:, 0] - s_ * p[:, 1], s_ * p[:, 0] + c * p[:, 1], p[:, 2]])
        return out

    def _local_crop(self, pose: np.ndarray):
        """The crop around ``pose`` in its local frame, m_local = Rᵀ (m − t) (docs/design.md, "The equations"), as
        float32 rows
        (x, y, z), with each point's level voxel: level after level, each in its cells' storage order.

        Every step is per point and in the float32 arithmetic of geometry.to_local, so gathering all levels
        at once, and only the shell's points, gives the numbers a crop of each whole level would."""
        centre = np.asarray(pose[:3, 3], dtype=np.float64)
        slices, ends, total = [], [], 0
        for inner, outer, _, cells in self.levels:
            run_s, run_e = cells.runs(centre, outer, inner)
            slices.append((cells.xyz, run_s.tolist(), run_e.tolist()))
            total += int(np.sum(run_e - run_s))
            ends.append(total)
        c = centre.astype(np.float32)[:, None]
        d = np.empty((3, total), np.float32)
        at = 0
        for xyz, starts, stops in slices:
            for s, e in zip(starts, stops):  # gather and centre in one pass
                np.subtract(xyz[:, s:e], c, out=d[:, at:at + e - s])
                at += e - s
        d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        within = np.empty(total, dtype=bool)
        begin = 0
        for (inner, outer, _, _), end in zip(self.levels, ends):
            np.less(d2[begin:end], outer * outer, out=within[begin:end])
            if inner > 0:  # d2 ≥ 0 always holds: one pass less for the innermost level
                within[begin:end] &= d2[begin:end] >= inner * inner
            begin = end
        keep = np.flatnonzero(within)
        dx, dy, dz = d[0].take(keep), d[1].take(keep), d[2].take(keep)
        # keep ascends, so each level's points are one run of it.
        voxel = np.repeat(self._level_voxels, np.diff(np.searchsorted(keep, [0, *ends])))
        R = np.asarray(pose).astype(np.float32)[:3, :3]
        x, y, z = ((dx * R[0, k] + dy * R[1, k]) + dz * R[2, k] for k in range(3))
        return x, y, z, voxel

    def _visible_candidates(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, voxel: np.ndarray):
        """Points that may stand for a beam: inside the image's range and FOV, and within a narrow band
        around the elevation of the nearest beam (so grazing floors are not sampled at the bottom of the
        footprint), widened to half the angle between neighbouring map points (so a wall has no gaps that
        would let what lies behind it through).

        Returns (x, y, z, r, v, u, voxel) of those points, in input order. The formulas are those of
        projection.pixel_coordinates, step for step, so that every number is the same."""
        spec = self.spec
        r = np.sqrt(x * x + y * y + z * z)
        with np.errstate(invalid="ignore", divide="ignore"):
            pitch = np.arcsin(np.clip(z / r, -1.0, 1.0))
            degrees_in_place(pitch)  # np.degrees' product, without its slow scalar loop
            inside = (r > spec.range_min_m) & (r < spec.range_max_m)
            inside &= (pitch >= spec.fov_down_deg) & (pitch <= spec.fov_up_deg)
            spread = 0.5 * voxel / np.maximum(r, 1e-3)
            degrees_in_place(spread)
        tol = np.clip(spread, self.config.band_deg, self.half_spacing_deg)
        if self._even_rows is not None:
            # Evenly spaced beams: a float32 estimate of the distance to the nearest beam (off by ~1e-5°) keeps
            # every point the exact float64 test below can keep, and about a third of the others; the exact
            # test (projection.nearest_row's arithmetic) then runs on those only.
            top, step = self._even_rows
            q = (np.float32(top) - pitch) / np.float32(step)
            near_beam = np.abs(q - np.rint(q)) * np.float32(step)
            cand = np.flatnonzero(inside & (near_beam <= tol + _BAND_MARGIN_DEG))
            pitch_c = pitch.take(cand)
            v = np.rint((top - pitch_c) / step).astype(np.int64)
            np.clip(v, 0, len(self.row_elevations) - 1, out=v)
            keep = np.flatnonzero(np.abs(pitch_c - self.row_elevations[v]) <= tol.take(cand))
            ok, v = cand.take(keep), v.take(keep)
        else:
            v = nearest_row(pitch, spec.row_elevations_deg)
            ok = np.flatnonzero(inside & (np.abs(pitch - self.row_elevations[v]) <= tol))
            v = v.take(ok)
        x, y, z, r, voxel = x.take(ok), y.take(ok), z.take(ok), r.take(ok), voxel.take(ok)
        with np.errstate(invalid="ignore", divide="ignore"):
            yaw = np.arctan2(y, x)
        u = np.floor(0.5 * (1.0 - yaw / np.pi) * spec.cols).astype(np.int64) % spec.cols
        return x, y, z, r, v, u, voxel

    def _fill_near_gaps(self, x: np.ndarray, y: np.ndarray, voxel: np.ndarray):
        """Near the sensor the map's points lie further apart in azimuth than a column is wide; let each such
        point also stand in the columns it covers, so that near walls have no holes.

        Returns (source index, column shift) per entry: every point with shift 0, plus its copies."""
        col = 2.0 * np.pi / self.spec.cols
        r_xy = np.hypot(x, y)
        with np.errstate(divide="ignore"):
            # Neighbours lie voxel / r apart in azimuth, i.e. s columns: each point must also cover
            # ⌈(s − 1) / 2⌉ columns on either side so that no column between them stays empty.
            reach = np.ceil((voxel / np.maximum(r_xy, 1e-3) / col - 1.0) / 2.0).astype(np.int64)
        reach = np.clip(reach, 0, 8)
        src = [np.arange(len(x))]
        shift = [np.zeros(len(x), dtype=np.int64)]
        near = np.flatnonzero(reach > 0)
        for j in range(1, int(reach.max(initial=0)) + 1):
            idx = near[reach[near] >= j]
            for sign in (-1, 1):
                src.append(idx)
                shift.append(np.full(len(idx), sign * j, dtype=np.int64))
        return np.concatenate(src), np.concatenate(shift)

    def submaps(self, poses: np.ndarray) -> list[np.ndarray]:
        poses = np.asarray(poses).reshape(-1, 4, 4)
        if self.config.workers <= 1 or len(poses) < 4:
            return [self.submap(p) for p in poses]
        with ThreadPoolExecutor(self.config.workers) as ex:
            return list(ex.map(self.submap, poses))


def partition(map_points: np.ndarray, poses: np.ndarray, lidar: LidarModel,
              config: PartitionConfig = PartitionConfig()) -> list[np.ndarray]:
    """One call: the visible submap at each pose, in that pose's frame."""
    return MapPartitioner(map_points, lidar, config).submaps(poses)
