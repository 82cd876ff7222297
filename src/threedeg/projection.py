"""Point cloud → spherical range image, with the corrected equations (docs/design.md, "The equations").

    yaw   = atan2(y, x)              pitch = asin(z / r)            r = ‖p‖
    u     = ⌊½ (1 − yaw/π) · W⌋ mod W
    v     = ⌊(1 − (pitch − fov_down)/fov) · H⌋, clamped to [0, H−1]   (row 0 is the top)

The nearest point wins each pixel; empty pixels hold ``EMPTY`` (−1), which no real range can take,
so the network and the tests can tell "nothing there" from "something very near".

Because u is linear in yaw, a rotation of the cloud about z by k·360°/W is exactly a circular shift of
the columns by −k; the yaw head and the equivariant descriptor rely on that.

In *beam* mode (``RangeImageSpec.beams``) each row is one laser: v is the beam whose elevation is
nearest the point's, which is the plain 16 × W image of a VLP-16 and handles non-uniform beams.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from threedeg.lidar import LidarModel

EMPTY = -1.0


@dataclass(frozen=True)
class RangeImageSpec:
    rows: int
    cols: int
    fov_down_deg: float
    fov_up_deg: float
    range_min_m: float = 0.0
    range_max_m: float = float("inf")
    # When set, row i holds the beam at row_elevations_deg[i] (top to bottom) instead of a uniform grid.
    row_elevations_deg: tuple[float, ...] = field(default=())

    @classmethod
    def from_lidar(cls, lidar: LidarModel, h_res_deg: float = 0.5, v_res_deg: float = 0.7,
                   margin_deg: float = 0.0) -> RangeImageSpec:
        """A uniform grid over the sensor's FOV at the given resolution (0.5° × 0.7° → 44 × 720 for a VLP-16)."""
        down = lidar.fov_down_deg - margin_deg
        up = lidar.fov_up_deg + margin_deg
        rows = max(1, int(np.ceil((up - down) / v_res_deg - 1e-9)) + 1)
        cols = round(360.0 / h_res_deg)
        return cls(rows, cols, down, up, lidar.range_min_m, lidar.range_max_m)

    @classmethod
    def beams(cls, lidar: LidarModel, cols: int | None = None) -> RangeImageSpec:
        """One row per beam (16 × W for a VLP-16), top beam first."""
        elev = lidar.beam_elevations_deg()[::-1]
        half = 0.5 * (elev[0] - elev[1]) if len(elev) > 1 else 0.5
        return cls(len(elev), cols or lidar.columns, float(elev[-1] - half), float(elev[0] + half),
                   lidar.range_min_m, lidar.range_max_m, tuple(float(e) for e in elev))

    def fov_share(self, lidar: LidarModel) -> float:
        """The share of this image's vertical FOV that ``lidar``'s beams cover (0–1)."""
        lo, hi = max(lidar.fov_down_deg, self.fov_down_deg), min(lidar.fov_up_deg, self.fov_up_deg)
        return max(0.0, hi - lo) / (self.fov_up_deg - self.fov_down_deg)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    def to_dict(self) -> dict:
        return {"rows": self.rows, "cols": self.cols, "fov_down_deg": self.fov_down_deg,
                "fov_up_deg": self.fov_up_deg, "range_min_m": self.range_min_m,
                "range_max_m": self.range_max_m, "row_elevations_deg": list(self.row_elevations_deg)}

    @classmethod
    def from_dict(cls, d: dict) -> RangeImageSpec:
        return cls(int(d["rows"]), int(d["cols"]), float(d["fov_down_deg"]), float(d["fov_up_deg"]),
                   float(d.get("range_min_m", 0.0)), float(d.get("range_max_m", float("inf"))),
                   tuple(float(e) for e in d.get("row_elevations_deg", ())))

    def row_pitch_deg(self) -> np.ndarray:
        """Elevation at the centre of each row, top row first."""
        if self.row_elevations_deg:
            return np.asarray(self.row_elevations_deg)
        fov = self.fov_up_deg - self.fov_down_deg
        return self.fov_up_deg - (np.arange(self.rows) + 0.5) * fov / self.rows

    def col_yaw_rad(self) -> np.ndarray:
        """Azimuth at the centre of each column."""
        return np.pi * (1.0 - 2.0 * (np.arange(self.cols) + 0.5) / self.cols)


def pixel_coordinates(points: np.ndarray, spec: RangeImageSpec, return_pitch: bool = False):
    """Pixel (v, u), range and an in-image mask for each point; vectorised.

    With ``return_pitch`` also each point's elevation in degrees (callers that need it save recomputing).
    """
    # x, y, z as contiguous rows (one transposing copy): numpy's SIMD loops then run on every step below, with
    # the same results as on strided columns (checked bit for bit in tests/test_projection_speed.py).
    # Each step writes into its own buffer in place; the operations and their order are those of the formulas.
    p = np.asarray(points)[:, :3]
    if p.dtype.kind != "f":
        p = p.astype(np.float64)  # integer coordinates: the float64 the formulas would promote them to
    x, y, z = np.ascontiguousarray(p.T)
    r = x * x
    r += y * y
    r += z * z
    np.sqrt(r, out=r)
    finite = np.isfinite(r)
    all_finite = bool(finite.all())
    if not all_finite:  # NaN/inf points get pixel 0 here and are masked out below
        x, y, z, r = (np.where(finite, a, 1.0) for a in (x, y, z, r))
    with np.errstate(invalid="ignore", divide="ignore"):
        yaw = np.arctan2(y, x)
        pitch_deg = np.divide(z, r)
        np.clip(pitch_deg, -1.0, 1.0, out=pitch_deg)
        np.arcsin(pitch_deg, out=pitch_deg)
        degrees_in_place(pitch_deg)
    # u = ⌊½ (1 − yaw/π) · W⌋ mod W. The floor lies in [0, W) for all but yaw = −π (and any atan2 an ulp
    # beyond ±π), so the integer modulo (a division per point) runs only when a column falls outside.
    t = np.divide(yaw, np.pi, out=yaw)
    np.subtract(1.0, t, out=t)
    np.multiply(0.5, t, out=t)
    np.multiply(t, spec.cols, out=t)
    np.floor(t, out=t)
    u = t.astype(np.int64)
    if len(u) and (t.min() < 0 or t.max() >= spec.cols):
        np.remainder(u, spec.cols, out=u)
    if spec.row_elevations_deg:
        v = nearest_row(pitch_deg, spec.row_elevations_deg)  # within [0, len(rows) − 1]
        if len(spec.row_elevations_deg) > spec.rows:
            np.clip(v, 0, spec.rows - 1, out=v)
    else:
        fov = spec.fov_up_deg - spec.fov_down_deg
        v = np.floor((1.0 - (pitch_deg - spec.fov_down_deg) / fov) * spec.rows).astype(np.int64)
        np.clip(v, 0, spec.rows - 1, out=v)
    inside = r > spec.range_min_m
    inside &= r < spec.range_max_m
    if not all_finite:
        inside &= finite
    inside &= pitch_deg >= spec.fov_down_deg
    inside &= pitch_deg <= spec.fov_up_deg
    if return_pitch:
        return v, u, r, inside, pitch_deg
    return v, u, r, inside


def degrees_in_place(a: np.ndarray) -> None:
    """np.degrees in place, as the single multiply by 180/π (rounded in a's precision) that numpy's own loop
    does, but vectorised (numpy's degrees loop is scalar: 65 vs 3 µs for 27k float32; bit-identical,
    tests/test_projection_speed.py)."""
    if a.dtype in (np.float32, np.float64):
        np.multiply(a, a.dtype.type(180) / a.dtype.type(np.pi), out=a)
    else:
        np.degrees(a, out=a)


@lru_cache(maxsize=64)
def row_grid(row_elevations_deg: tuple) -> tuple[np.ndarray, float | None]:
    """The elevations as an array and, when evenly spaced, the step (the test is the same for every scan of a
    sensor, so it is done once per set of rows)."""
    elev = np.asarray(row_elevations_deg, dtype=float)
    elev.setflags(write=False)
    if len(elev) < 2:
        return elev, None
    steps = -np.diff(elev)
    return elev, (steps[0] if np.allclose(steps, steps[0], rtol=0, atol=1e-6) else None)


def nearest_row(pitch_deg: np.ndarray, row_elevations_deg) -> np.ndarray:
    """Index of the row (beam) whose elevation is nearest each pitch; rows are listed top to bottom."""
    elev, step = row_grid(tuple(float(e) for e in row_elevations_deg))
    if len(elev) == 1:
        return np.zeros(len(pitch_deg), dtype=np.int64)
    if step is not None:
        # Evenly spaced beams (most sensors): arithmetic instead of a binary search.
        t = np.subtract(elev[0], pitch_deg)
        t /= step
        np.rint(t, out=t)
        v = t.astype(np.int64)
        return np.clip(v, 0, len(elev) - 1, out=v)
    asc = elev[::-1]
    j = np.clip(np.searchsorted(asc, pitch_deg), 1, len(asc) - 1)
    nearer_low = (pitch_deg - asc[j - 1]) < (asc[j] - pitch_deg)
    return (len(asc) - 1) - np.where(nearer_low, j - 1, j)


def nearest_per_pixel(flat_index: np.ndarray, ranges: np.ndarray, n_pixels: int):
    """For each occupied pixel, the position (in the inputs) of its nearest point.

    Returns (pixels, winners): occupied flat pixel indices, ascending, and the index of the winning point of
    each (the first in input order among equally near ones).
    """
    if len(flat_index) == 0:
        return flat_index[:0], np.zeros(0, dtype=np.int64)
    # A scatter-min and a compare is linear time; only the few tied winners need de-duplicating.
    # Same dtype on both sides: a mixed-dtype ufunc.at takes numpy's slow path (30x, measured).
    best = np.full(n_pixels, np.inf, dtype=ranges.dtype)
    np.minimum.at(best, flat_index, ranges)
    candidates = np.flatnonzero(ranges == best[flat_index])
    owner = np.full(n_pixels, len(flat_index), dtype=np.int64)
    at_candidates = flat_index[candidates]
    # Usually each pixel has one candidate and a plain scatter is exact; a tie shows as a candidate that did not
    # land, and then the scatter-min picks the first of the tied points.
    owner[at_candidates] = candidates
    if not np.array_equal(owner[at_candidates], candidates):
        owner.fill(len(flat_index))
        np.minimum.at(owner, at_candidates, candidates)
    pixels = np.flatnonzero(owner < len(flat_index))
    return pixels, owner[pixels]


def project(points: np.ndarray, spec: RangeImageSpec, return_index: bool = False):
    """Range image (rows × cols float32, EMPTY where no return) of an (N, ≥3) cloud in the sensor frame.

    With ``return_index`` also an int64 image of the winning point's index (−1 where empty).
    """
    v, u, r, inside = pixel_coordinates(points, spec)
    flat = v
    flat *= spec.cols
    flat += u
    if inside.all():  # the usual scan: no selection to copy
        pixels, winners = nearest_per_pixel(flat, r, spec.rows * spec.cols)
        idx_winners = winners
    else:
        idx_in = np.flatnonzero(inside)
        pixels, winners = nearest_per_pixel(flat[idx_in], r[idx_in], spec.rows * spec.cols)
        idx_winners = idx_in[winners]
    image = np.full(spec.rows * spec.cols, EMPTY, dtype=np.float32)
    image[pixels] = r[idx_winners]
    image = image.reshape(spec.shape)
    if not return_index:
        return image
    index = np.full(spec.rows * spec.cols, -1, dtype=np.int64)
    index[pixels] = idx_winners
    return image, index.reshape(spec.shape)


def unproject(image: np.ndarray, spec: RangeImageSpec) -> np.ndarray:
    """Pixel centres back to points (M, 3) for every non-empty pixel (for tests and plots)."""
    v, u = np.nonzero(image > 0)
    r = image[v, u].astype(float)
    pitch = np.radians(spec.row_pitch_deg()[v])
    yaw = spec.col_yaw_rad()[u]
    c = np.cos(pitch)
    return np.stack([r * c * np.cos(yaw), r * c * np.sin(yaw), r * np.sin(pitch)], axis=1)


def column_shift_for_yaw(yaw_rad: float, cols: int) -> float:
    """Columns by which the image moves (np.roll shift) when the cloud turns by +yaw_rad about z."""
    return -yaw_rad * cols / (2.0 * np.pi)
