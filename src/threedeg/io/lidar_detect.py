"""Which LiDAR recorded these scans? A ``LidarModel`` from the scans themselves.

Two ways, both ending in a beam index per point:
- the ring field (``ring``/``channel``/``laser_id``/``line``), which spinning sensors' drivers publish:
  beams = distinct rings, the elevation of a ring = median pitch of its points;
- otherwise the elevation histogram: a spinning sensor's points pile up at its beams' fixed pitches,
  so the histogram's peaks are the beams; each point joins the nearest peak.
Columns come from the median azimuth step between neighbouring points of one beam in one scan (robust
to dropouts, which only make some steps larger). The result is the matching preset when its beam
elevations agree within 0.5° (``LidarModel.matches``), else a custom model with the measured elevations.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from threedeg.errors import InputError
from threedeg.geometry import sorted_unique
from threedeg.io.pointcloud import PointCloud
from threedeg.lidar import PRESETS, LidarModel

RING_FIELDS = ("ring", "channel", "laser_id", "line")
HIST_BIN_DEG = 0.01
MIN_BEAM_GAP_DEG = 0.2  # the densest common sensor (HDL-64E upper block) has 1/3° between beams


def _ring_of(cloud: PointCloud) -> np.ndarray | None:
    for name in RING_FIELDS:
        if name in cloud.fields:
            return np.asarray(cloud.fields[name]).astype(np.int64)
    return None


def _pitch_yaw_range(xyz: np.ndarray):
    xyz = xyz.astype(np.float64)
    r = np.linalg.norm(xyz, axis=1)
    ok = r > 1e-6
    pitch = np.degrees(np.arcsin(np.clip(xyz[ok, 2] / r[ok], -1.0, 1.0)))
    yaw = np.arctan2(xyz[ok, 1], xyz[ok, 0])
    return pitch, yaw, r[ok], ok


def smooth_gaussian(x: np.ndarray, sigma: float) -> np.ndarray:
    """``x`` convolved with a Gaussian of ``sigma`` samples cut at 4 σ, mirrored at the ends (edge samples
    repeated): scipy.ndimage.gaussian_filter1d's defaults, in numpy (scipy would be a third of a second of a cold
    locate)."""
    radius = int(4.0 * sigma + 0.5)
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    padded = np.pad(np.asarray(x, dtype=np.float64), radius, mode="symmetric")
    return np.convolve(padded, k / k.sum(), mode="valid")


def find_peaks_apart(x: np.ndarray, distance: int) -> np.ndarray:
    """Indices of the local maxima of ``x`` (the middle of a flat top), then, highest first, each peak drops the
    lower ones fewer than ``distance`` samples from it: scipy.signal.find_peaks(x, distance=...) in numpy."""
    x = np.asarray(x, dtype=np.float64)
    peaks, i, n = [], 1, len(x)
    while i < n - 1:
        if x[i - 1] < x[i]:
            ahead = i + 1
            while ahead < n - 1 and x[ahead] == x[i]:
                ahead += 1
            if x[ahead] < x[i]:
                peaks.append((i + ahead - 1) // 2)
            i = ahead
        else:
            i += 1
    peaks = np.asarray(peaks, dtype=np.int64)
    keep = np.ones(len(peaks), dtype=bool)
    for j in np.argsort(x[peaks], kind="stable")[::-1]:
        if keep[j]:
            near = np.abs(peaks - peaks[j]) < distance
            near[j] = False
            keep[near] = False
    return peaks[keep]


def histogram_beams(pitch_deg: np.ndarray) -> np.ndarray:
    """Beam elevations (sorted, degrees) as the peaks of the pitch histogram."""
    if len(pitch_deg) < 100:
        return np.zeros(0)
    lo, hi = float(pitch_deg.min()) - 0.1, float(pitch_deg.max()) + 0.1
    bins = max(int(np.ceil((hi - lo) / HIST_BIN_DEG)), 10)
    counts, edges = np.histogram(pitch_deg, bins=bins, range=(lo, hi))
    smooth = smooth_gaussian(counts, 2.0)
    peaks = find_peaks_apart(smooth, max(1, int(MIN_BEAM_GAP_DEG / HIST_BIN_DEG)))
    if len(peaks) == 0:
        return np.zeros(0)
    # A beam holds a share of the points; stray points between beams (mixed pixels, noise) form small
    # bumps. Keep peaks holding at least 10 % of the median peak's points.
    height = smooth[peaks]
    keep = height >= 0.1 * np.median(height)
    centres = 0.5 * (edges[:-1] + edges[1:])
    return np.sort(centres[peaks[keep]])


def _beam_index(pitch: np.ndarray, elevations: np.ndarray) -> np.ndarray:
    mids = 0.5 * (elevations[1:] + elevations[:-1])
    return np.searchsorted(mids, pitch)


def _median_columns(yaws_by_beam: list[np.ndarray]) -> int | None:
    steps = []
    for yaw in yaws_by_beam:
        if len(yaw) < 8:
            continue
        s = np.diff(np.sort(yaw))
        s = s[s > 1e-6]  # duplicate azimuths (dual returns) are not a step
        if len(s):
            steps.append(s)
    if not steps:
        return None
    step = float(np.median(np.concatenate(steps)))
    return round(2 * np.pi / step) if step > 0 else None


def detect_lidar(clouds: list[PointCloud] | PointCloud, name: str = "detected") -> LidarModel:
    """The sensor model the scans show; ``InputError`` when they cannot show one (too few points)."""
    if isinstance(clouds, PointCloud):
        clouds = [clouds]
    clouds = [c for c in clouds if len(c)]
    if not clouds:
        raise InputError("cannot detect the LiDAR: the scans have no points")
    per_scan = []  # (pitch, yaw, r, ring or None)
    for c in clouds:
        pitch, yaw, r, ok = _pitch_yaw_range(c.xyz)
        ring = _ring_of(c)
        per_scan.append((pitch, yaw, r, None if ring is None else ring[ok]))
    all_pitch = np.concatenate([p for p, *_ in per_scan])
    all_r = np.concatenate([r for _, _, r, _ in per_scan])
    if all(ring is not None for *_, ring in per_scan):
        rings = np.concatenate([ring for *_, ring in per_scan])
        ids = sorted_unique(rings)
        elev = np.array([np.median(all_pitch[rings == k]) for k in ids])
        rank = np.empty(len(ids), dtype=np.int64)
        rank[np.argsort(elev, kind="stable")] = np.arange(len(ids))  # ring id → beam, bottom to top
        elev = np.sort(elev)
        beam_of = [rank[np.searchsorted(ids, ring)] for *_, ring in per_scan]
    else:
        elev = histogram_beams(all_pitch)
        if len(elev) == 0:
            raise InputError("cannot detect the LiDAR: too few points for an elevation histogram "
                             "(give it with --lidar)")
        beam_of = [_beam_index(p, elev) for p, *_ in per_scan]
    yaws = []
    for (_, yaw, _, _), beams in zip(per_scan, beam_of):
        order = np.argsort(beams, kind="stable")
        b, y = beams[order], yaw[order]
        cuts = np.flatnonzero(np.diff(b)) + 1
        yaws.extend(np.split(y, cuts))
    columns = _median_columns(yaws) or 1024
    columns = max(columns, 8)
    for preset in PRESETS.values():
        candidate = LidarModel(preset.name, len(elev), float(elev[0]), float(elev[-1]) + (
            1.0 if len(elev) == 1 else 0.0), columns, preset.range_min_m, preset.range_max_m,
            tuple(float(e) for e in elev))
        if preset.matches(candidate):
            if abs(columns - preset.columns) > 0.05 * preset.columns:
                return replace(preset, columns=columns)  # e.g. a VLP-16 spinning at 20 Hz: 900 columns
            return preset
    fov_down = float(elev[0])
    fov_up = float(elev[-1]) if len(elev) > 1 else fov_down + 1.0
    rmin = float(np.floor(np.percentile(all_r, 0.1) * 10) / 10)
    rmax = float(np.ceil(all_r.max()))
    return LidarModel(f"{name}-{len(elev)}", len(elev), round(fov_down, 3), round(fov_up, 3), columns,
                      max(0.0, min(rmin, rmax - 1.0)), max(rmax, 1.0),
                      tuple(round(float(e), 3) for e in elev) if len(elev) > 1 else ())


def detect_lidar_or_none(clouds: list[PointCloud]) -> LidarModel | None:
    try:
        return detect_lidar(clouds)
    except InputError:
        return None


def describe_lidar(m: LidarModel) -> str:
    return f"'{m.name}' ({m.beams} beams, {m.fov_down_deg:+.1f}°…{m.fov_up_deg:+.1f}°)"


def check_lidar_match(expected: LidarModel, got: LidarModel, where: str, tol_deg: float = 0.5) -> None:
    """Refuse a sensor mismatch with one clear line: ``InputError`` naming ``where`` and both sensors."""
    if not expected.matches(got, tol_deg=tol_deg):
        raise InputError(f"{where}: made for LiDAR {describe_lidar(expected)}, but the scans are from "
                         f"{describe_lidar(got)} (beams or elevations differ by more than {tol_deg}°)")
