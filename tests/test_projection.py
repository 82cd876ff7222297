"""Range projection: the corrected equations of docs/design.md ("The equations"), checked against geometry."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from threedeg.lidar import resolve_lidar
from threedeg.projection import EMPTY, RangeImageSpec, pixel_coordinates, project, unproject

VLP16 = resolve_lidar("vlp16")


def _cloud_at_pixel_centres(spec, rng, n=4000, jitter=0.3):
    """Points whose azimuth/elevation sit near pixel centres (±jitter of a pixel), so that a rotation by
    whole columns cannot move any point across a pixel border."""
    cols = rng.integers(0, spec.cols, n)
    rows = rng.integers(0, spec.rows, n)
    yaw = spec.col_yaw_rad()[cols] + rng.uniform(-jitter, jitter, n) * 2 * np.pi / spec.cols
    pitch_step = (spec.fov_up_deg - spec.fov_down_deg) / spec.rows
    pitch = np.radians(spec.row_pitch_deg()[rows] + rng.uniform(-jitter, jitter, n) * pitch_step)
    r = rng.uniform(1.0, 60.0, n)
    return np.stack([r * np.cos(pitch) * np.cos(yaw), r * np.cos(pitch) * np.sin(yaw), r * np.sin(pitch)], 1)


@pytest.mark.parametrize("spec", [RangeImageSpec.from_lidar(VLP16), RangeImageSpec(16, 360, -15.0, 15.0)])
def test_yaw_rotation_by_whole_columns_is_a_circular_shift(spec):
    rng = np.random.default_rng(1)
    pts = _cloud_at_pixel_centres(spec, rng)
    base = project(pts, spec)
    for k in (1, 7, spec.cols // 3, spec.cols - 1):
        R = Rotation.from_euler("z", 2 * np.pi * k / spec.cols).as_matrix()
        turned = project(pts @ R.T, spec)
        # A turn by +k columns' worth of yaw moves the image by -k columns.
        np.testing.assert_array_equal(turned, np.roll(base, -k, axis=1))


def test_point_at_known_azimuth_and_elevation_lands_in_expected_pixel():
    spec = RangeImageSpec(30, 360, -15.0, 15.0)  # 1° × 1° pixels
    # yaw = +90° (the +y axis): u = ⌊½(1 − ½)·360⌋ = 90; pitch = +10.5°: v = ⌊(1 − 25.5/30)·30⌋ = 4.
    p = 10.0 * np.array([[0.0, np.cos(np.radians(10.5)), np.sin(np.radians(10.5))]])
    img = project(p, spec)
    assert img[4, 90] == pytest.approx(10.0, abs=1e-5)
    assert np.count_nonzero(img > 0) == 1
    # yaw = 0 (the +x axis) maps to the middle column, yaw → ±180° to the edges.
    _v, u, _, _ = pixel_coordinates(np.array([[1.0, 0, 0], [-1.0, 1e-9, 0], [-1.0, -1e-9, 0]]), spec)
    assert list(u) == [180, 0, 359]


def test_nearest_point_wins_and_empty_is_distinct():
    spec = RangeImageSpec(16, 360, -15.0, 15.0, range_min_m=0.3)
    pts = np.array([[5.0, 0, 0], [2.0, 0, 0], [9.0, 0, 0], [0.31, 0, 0]])
    img, index = project(pts, spec, return_index=True)
    occupied = img > 0
    assert occupied.sum() == 1
    assert img[occupied][0] == pytest.approx(0.31)
    assert index[occupied][0] == 3
    assert np.all(img[~occupied] == EMPTY)
    assert np.all(index[~occupied] == -1)


def test_points_out_of_range_or_fov_are_not_projected():
    spec = RangeImageSpec(16, 360, -15.0, 15.0, range_min_m=1.0, range_max_m=50.0)
    pts = np.array([[0.5, 0, 0], [60.0, 0, 0], [1.0, 0, 5.0], [np.nan, 0, 0]])  # too near, too far, 78° up, NaN
    assert np.all(project(pts, spec) == EMPTY)


def test_beam_image_one_row_per_laser():
    spec = RangeImageSpec.beams(VLP16)
    assert spec.shape == (16, 1800)
    # A point on the −15° beam lands in the bottom row, one on +15° in the top row, +1° in row 7.
    for elev, row in ((-15.0, 15), (15.0, 0), (1.0, 7), (1.7, 7), (2.2, 6)):
        e = np.radians(elev)
        v, _, _, inside = pixel_coordinates(np.array([[np.cos(e), 0, np.sin(e)]]) * 10, spec)
        assert inside[0] and v[0] == row, (elev, v[0])


def test_unproject_inverts_project_at_pixel_centres():
    spec = RangeImageSpec.from_lidar(VLP16, 1.0, 1.0)
    rng = np.random.default_rng(3)
    pts = _cloud_at_pixel_centres(spec, rng, n=500, jitter=0.0)
    img = project(pts, spec)
    back = unproject(img, spec)
    np.testing.assert_allclose(project(back, spec), img, atol=1e-4)
    # Pixel-centre points come back where they were (up to float32 ranges).
    d = np.min(np.linalg.norm(back[:, None, :] - pts[None, :, :], axis=2), axis=1)
    assert np.max(d) < 1e-3


def test_image_size_from_resolution():
    assert RangeImageSpec.from_lidar(VLP16, 0.5, 0.7).shape == (44, 720)
    assert RangeImageSpec.beams(VLP16, 900).shape == (16, 900)
