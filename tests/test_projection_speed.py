"""The fast projection (in-place, vectorised steps) gives bit for bit what the plain formulas of docs/design.md
("The equations") give; so does the faster floor_height."""

import numpy as np
import pytest

from threedeg.database import floor_height
from threedeg.lidar import resolve_lidar
from threedeg.model.config import default_spec
from threedeg.projection import EMPTY, RangeImageSpec, nearest_per_pixel, nearest_row, pixel_coordinates, project

LIDAR = resolve_lidar("vlp16")
SPECS = [default_spec(LIDAR, 360), default_spec(LIDAR, 1800), RangeImageSpec.from_lidar(LIDAR),
         RangeImageSpec(4, 90, -20.0, 10.0, 0.5, 50.0, (9.0, 1.0, -4.0, -20.0)),  # unevenly spaced beams
         RangeImageSpec(16, 360, -16.0, 16.0, 0.3, 100.0, tuple(np.linspace(15, -15, 32)))]  # more beams than rows


# -- the formulas, written as plainly as numpy allows (the reference) ---------------------------------------
def plain_pixel_coordinates(points, spec):
    p = np.asarray(points)[:, :3]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    r = np.sqrt(x * x + y * y + z * z)
    finite = np.isfinite(r)
    x, y, z, r = (np.where(finite, a, 1.0) for a in (x, y, z, r))
    with np.errstate(invalid="ignore", divide="ignore"):
        yaw = np.arctan2(y, x)
        pitch_deg = np.degrees(np.arcsin(np.clip(z / r, -1.0, 1.0)))
    u = np.floor(0.5 * (1.0 - yaw / np.pi) * spec.cols).astype(np.int64) % spec.cols
    with np.errstate(invalid="ignore"):
        if spec.row_elevations_deg:
            elev = np.asarray(spec.row_elevations_deg, dtype=float)
            steps = -np.diff(elev)
            if len(elev) == 1:
                v = np.zeros(len(p), dtype=np.int64)
            elif np.allclose(steps, steps[0], rtol=0, atol=1e-6):
                v = np.clip(np.rint((elev[0] - pitch_deg) / steps[0]).astype(np.int64), 0, len(elev) - 1)
            else:
                asc = elev[::-1]
                j = np.clip(np.searchsorted(asc, pitch_deg), 1, len(asc) - 1)
                v = (len(asc) - 1) - np.where((pitch_deg - asc[j - 1]) < (asc[j] - pitch_deg), j - 1, j)
        else:
            fov = spec.fov_up_deg - spec.fov_down_deg
            v = np.floor((1.0 - (pitch_deg - spec.fov_down_deg) / fov) * spec.rows).astype(np.int64)
    inside = (r > spec.range_min_m) & (r < spec.range_max_m) & finite
    inside &= (pitch_deg >= spec.fov_down_deg) & (pitch_deg <= spec.fov_up_deg)
    return np.clip(v, 0, spec.rows - 1), u, r, inside, pitch_deg


def plain_project(points, spec):
    v, u, r, inside, _ = plain_pixel_coordinates(points, spec)
    image = np.full(spec.shape, EMPTY, dtype=np.float32)
    index = np.full(spec.shape, -1, dtype=np.int64)
    for i in np.flatnonzero(inside):  # nearest wins; the first in input order among equally near ones
        if image[v[i], u[i]] == EMPTY or r[i] < image[v[i], u[i]]:
            image[v[i], u[i]] = r[i]
            index[v[i], u[i]] = i
    return image, index


def clouds(seed=0):
    """Clouds with what breaks fast paths: NaN/inf, points at the origin, yaw exactly ±π (y = ±0 behind the
    sensor), exact duplicates (ties), integer coordinates, float64, an empty cloud and extra columns."""
    rng = np.random.default_rng(seed)
    out = []
    for dtype in (np.float32, np.float64):
        for n in (1, 40, 3000):
            c = (rng.normal(size=(n, 3)) * rng.uniform(0.5, 40)).astype(dtype)
            k = rng.integers(0, n, 24)
            c[k[:3], 0] = np.nan
            c[k[3:5], 1] = np.inf
            c[k[5:7]] = 0.0
            c[k[7:10], 1] = 0.0
            c[k[10:13], 1] = -0.0
            c[k[7:13], 0] = -np.abs(c[k[7:13], 0]) - 1.0
            c[k[13:24]] = c[k[0:11]][::-1]
            out.append(c)
    out.append(np.round(rng.normal(size=(2000, 4)) * 4, 1).astype(np.float32))  # many ties, an intensity column
    out.append(rng.integers(-30, 30, size=(500, 3)))
    out.append(np.zeros((0, 3), np.float32))
    # A VLP-16-like ring scan of a corridor (all points valid: the path without selections).
    az = np.radians(np.arange(0, 360, 0.2))
    el = np.radians(LIDAR.beam_elevations_deg())
    A, E = np.meshgrid(az, el)
    d = 2.0 / np.maximum(np.abs(np.sin(A)), 0.05)
    out.append(np.column_stack([(d * np.cos(A)).ravel(), (d * np.sin(A)).ravel(),
                                (d * np.tan(E)).ravel()]).astype(np.float32))
    return out


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: f"{s.rows}x{s.cols}-{len(s.row_elevations_deg)}")
def test_pixel_coordinates_and_project_bit_identical_to_the_formulas(spec):
    for c in clouds():
        with np.errstate(invalid="ignore"):
            got = pixel_coordinates(c, spec, return_pitch=True)
        for g, e in zip(got, plain_pixel_coordinates(c, spec)):
            assert g.dtype == e.dtype and np.array_equal(g, e, equal_nan=True)
        with np.errstate(invalid="ignore"):
            image, index = project(c, spec, return_index=True)
        e_image, e_index = plain_project(c, spec)
        assert image.dtype == np.float32 and np.array_equal(image, e_image)
        assert np.array_equal(index, e_index)


def test_nearest_per_pixel_first_of_ties_and_nearest_row_on_random_inputs():
    rng = np.random.default_rng(1)
    for _ in range(30):
        m = int(rng.integers(1, 2000))
        flat = rng.integers(0, 100, m)
        r = rng.choice([1.0, 2.0, 3.0], m).astype(np.float32)  # many exact ties
        pixels, winners = nearest_per_pixel(flat, r, 100)
        for px, w in zip(pixels, winners):
            here = np.flatnonzero(flat == px)
            assert w == here[np.argmin(r[here])]  # argmin returns the first of equal minima
        assert np.array_equal(pixels, np.unique(flat))
    pitch = rng.uniform(-20, 20, 5000).astype(np.float32)
    for spec in SPECS[:1] + SPECS[3:]:
        elev = np.asarray(spec.row_elevations_deg)
        expect = np.argmin(np.abs(pitch.astype(float)[:, None] - elev[None]), axis=1)
        got = nearest_row(pitch, spec.row_elevations_deg)
        mid = np.abs(np.abs(pitch[:, None] - elev[None]) - np.abs(pitch[:, None] - elev[expect][:, None])).min(1)
        assert np.all((got == expect) | (mid < 1e-4))  # away from a half-way point the nearest beam


def test_floor_height_equals_the_plain_percentile():
    rng = np.random.default_rng(2)
    for n in (10, 200, 30000):
        p = np.column_stack([rng.uniform(-15, 15, n), rng.uniform(-15, 15, n),
                             rng.uniform(-2.5, 2.0, n)]).astype(np.float32)
        below = p[(p[:, 2] < -0.2) & (p[:, 0] ** 2 + p[:, 1] ** 2 < 10.0 ** 2)]
        expect = float(-np.percentile(below[:, 2], 5)) if len(below) >= 30 else float("nan")
        got = floor_height(p)
        assert (np.isnan(got) and np.isnan(expect)) or got == expect
    flat = np.column_stack([rng.uniform(-5, 5, 500), rng.uniform(-5, 5, 500), np.full(500, -1.3)])
    assert floor_height(flat) == pytest.approx(1.3, abs=1e-6)
