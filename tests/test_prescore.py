"""The engine's cheap pre-scoring parts: the "near the map" grid and the cached yaw spectra."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from threedeg.model.yaw import circular_correlation, correlation_from_spectra, spectra
from threedeg.refine import NearMapGrid


@pytest.mark.parametrize("dense", [True, False])
def test_near_map_grid_matches_distances_within_its_stated_bound(dense, monkeypatch):
    rng = np.random.default_rng(3)
    # A map on two planes (a floor and a wall), like a drift's surfaces, and probes all around.
    floor = np.column_stack([rng.uniform(0, 30, 4000), rng.uniform(-2, 2, 4000), np.zeros(4000)])
    wall = np.column_stack([rng.uniform(0, 30, 2000), np.full(2000, 2.0), rng.uniform(0, 3, 2000)])
    cloud = np.vstack([floor, wall])
    if not dense:
        monkeypatch.setattr(NearMapGrid, "dense_limit_cells", 0)  # force the sorted-keys path
    grid = NearMapGrid(cloud, 1.0)
    assert grid.dense is dense
    probes = rng.uniform([-5, -6, -4], [35, 6, 7], size=(20000, 3))
    d, _ = cKDTree(cloud).query(probes)
    near = grid.contains(probes)
    slack = np.sqrt(3.0) * grid.cell  # the cell's diagonal
    assert near[d <= 1.0 - slack].all()
    assert not near[d > 1.0 + slack].any()
    # On average it is a ~1 m test: most points within 0.8 m are near, most beyond 1.2 m are not.
    assert near[d < 0.8].mean() > 0.9 and near[d > 1.2].mean() < 0.25


def test_share_near_is_contains_of_the_moved_points():
    rng = np.random.default_rng(4)
    cloud = rng.uniform(0, 20, size=(3000, 3))
    grid = NearMapGrid(cloud, 1.0)
    probe = rng.normal(size=(200, 3)) * 4
    poses = np.tile(np.eye(4), (5, 1, 1))
    for k, yaw in enumerate(np.linspace(0, 3, 5)):
        c, s = np.cos(yaw), np.sin(yaw)
        poses[k, :2, :2] = ((c, -s), (s, c))
        poses[k, :3, 3] = rng.uniform(0, 20, 3)
    shares = grid.share_near(probe, poses)
    for k in range(5):
        moved = probe @ poses[k, :3, :3].T + poses[k, :3, 3]
        assert shares[k] == pytest.approx(grid.contains(moved).mean(), abs=1e-12)


@pytest.mark.parametrize("dense", [True, False])
def test_shifted_share_near_is_share_near_of_the_shifted_poses(dense, monkeypatch):
    """The shifts move whole cells, so each column is exactly the pre-score of the pose moved by that shift."""
    rng = np.random.default_rng(5)
    if not dense:
        monkeypatch.setattr(NearMapGrid, "dense_limit_cells", 0)
    grid = NearMapGrid(rng.uniform(0, 20, size=(3000, 3)), 1.0)
    probe = rng.normal(size=(150, 3)) * 4
    poses = np.tile(np.eye(4), (6, 1, 1))
    poses[:, :3, 3] = rng.uniform(2, 18, size=(6, 3))
    for k, yaw in enumerate(np.linspace(0, 3, 6)):
        c, s = np.cos(yaw), np.sin(yaw)
        poses[k, :2, :2] = ((c, -s), (s, c))
    step, reach = 3, 1  # 1.5 m on the 0.5 m cells of a 1 m grid
    got = grid.share_near_shifted(probe, poses, step, reach)
    assert got.shape == (6, 9)
    offsets = np.arange(-reach, reach + 1) * step * grid.cell
    for j, (dx, dy) in enumerate((dx, dy) for dx in offsets for dy in offsets):
        moved = poses.copy()
        moved[:, 0, 3] += dx
        moved[:, 1, 3] += dy
        assert np.array_equal(got[:, j], grid.share_near(probe, moved))
    assert np.array_equal(got[:, 4], grid.share_near(probe, poses))  # the middle shift is the pose itself


def test_cached_spectra_give_the_same_correlation():
    rng = np.random.default_rng(5)
    wq = rng.normal(size=(16, 360)).astype(np.float32)
    wc = rng.normal(size=(7, 16, 360)).astype(np.float32)
    cached = spectra(wc)  # what the engine keeps per place
    np.testing.assert_array_equal(correlation_from_spectra(spectra(wq), cached[[2, 5]], 360),
                                  circular_correlation(wq, wc[[2, 5]]))
