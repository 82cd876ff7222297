"""Map cleaning: the haze of stray points (dust, spray, people) that an accumulated map keeps in a drift's free
space is found and left out; walls, floors and the faces of a pillar standing in the drift stay."""

from __future__ import annotations

import numpy as np
import pytest

from threedeg.clean import CleaningConfig, haze_mask

SPACING_M = 0.1


def _plane(rng, origin, u, v, length_u, length_v):
    a, b = np.meshgrid(np.arange(0, length_u, SPACING_M), np.arange(0, length_v, SPACING_M), indexing="ij")
    pts = origin + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
    return pts + rng.normal(0.0, 0.01, pts.shape)


def _corridor_with_haze(seed: int = 0):
    """A 30 m box drift (4 m wide, 3 m high) with a 0.6 m pillar in it, a trajectory along its middle 0.7 m above
    the floor, and haze: points in the free space 0.5–3 m from the trajectory. Returns (points, poses, masks)."""
    rng = np.random.default_rng(seed)
    x, y, z = np.eye(3)
    walls = np.vstack([_plane(rng, np.array([0, -2, 0.0]), x, y, 30, 4),  # floor
                       _plane(rng, np.array([0, -2, 3.0]), x, y, 30, 4),  # roof
                       _plane(rng, np.array([0, -2, 0.0]), x, z, 30, 3),
                       _plane(rng, np.array([0, 2, 0.0]), x, z, 30, 3)])
    lo, hi = np.array([14.7, 0.9, 0.0]), np.array([15.3, 1.5, 2.0])  # the pillar, beside the robot's way
    pillar = np.vstack([_plane(rng, lo, x, z, 0.6, 2.0), _plane(rng, np.add(lo, [0, 0.6, 0]), x, z, 0.6, 2.0),
                        _plane(rng, lo, y, z, 0.6, 2.0), _plane(rng, np.add(lo, [0.6, 0, 0]), y, z, 0.6, 2.0)])
    poses = np.repeat(np.eye(4)[None], 61, axis=0)
    poses[:, 0, 3], poses[:, 2, 3] = np.linspace(0.0, 30.0, 61), 0.7
    haze = []
    while len(haze) < 3000:
        p = poses[rng.integers(len(poses)), :3, 3] + rng.normal(size=3) * rng.uniform(0.5, 3.0)
        inside = (0.3 < p[0] < 29.7) and (-1.8 < p[1] < 1.8) and (0.2 < p[2] < 2.8)
        if inside and not np.all((p > lo - 0.3) & (p < hi + 0.3)):
            haze.append(p)
    pts = np.vstack([walls, pillar, np.asarray(haze)])
    kind = np.repeat([0, 1, 2], [len(walls), len(pillar), len(haze)])
    return pts, poses, kind


def test_haze_in_the_free_space_is_found_and_surfaces_stay():
    pts, poses, kind = _corridor_with_haze()
    drop = haze_mask(pts, poses, SPACING_M)
    assert drop[kind == 2].mean() >= 0.75, f"only {drop[kind == 2].mean():.2f} of the haze found"
    assert drop[kind == 0].mean() <= 0.01, f"{drop[kind == 0].mean():.3f} of walls, floor and roof left out"
    # A 0.6 m pillar 0.9 m from the way is all edges at a 16-point neighbourhood; some of its edge points go (the
    # outline moves by about a spacing), its faces stay.
    assert drop[kind == 1].mean() <= 0.2, f"{drop[kind == 1].mean():.3f} of the pillar left out"


def test_a_map_without_haze_loses_next_to_nothing():
    pts, poses, kind = _corridor_with_haze()
    clean = pts[kind < 2]
    assert haze_mask(clean, poses, SPACING_M).mean() <= 0.01


def test_no_trajectory_or_too_few_points_find_nothing():
    pts, poses, _ = _corridor_with_haze()
    assert not haze_mask(pts, poses[:0], SPACING_M).any()
    assert not haze_mask(pts[:5], poses, SPACING_M).any()


@pytest.fixture(scope="module")
def accumulated(tmp_path_factory):
    """One tiny tunnel mapped twice: accumulated from its scans as a SLAM tool saves a map (voxel centroids, with
    the dust returns the scans carry) and by the simulator's own clean map. Points of the first farther than
    0.25 m from the second are the haze."""
    from threedeg.io.sequence import Sequence
    from threedeg.sim import simulate_sequence

    root = tmp_path_factory.mktemp("haze")
    seqs = [Sequence.open(simulate_sequence("tiny-tunnel", root / style, seed=11, queries=2, map_style=style),
                          need_map=True) for style in ("voxel-centroid", "default")]
    return seqs


def test_the_dust_of_an_accumulated_map_is_found(accumulated):
    import small_gicp

    from threedeg.partition import map_point_spacing

    voxel, default = accumulated
    pts, ref = voxel.map.xyz.astype(np.float64), default.map.xyz.astype(np.float64)
    _, sq = small_gicp.KdTree(small_gicp.PointCloud(ref), 1).batch_nearest_neighbor_search(pts, 1)
    stray = np.sqrt(np.asarray(sq)) > 0.25
    assert stray.mean() > 0.05, "the accumulated map should carry the scans' dust"
    drop = haze_mask(pts, voxel.map_trajectory.poses, map_point_spacing(pts))
    assert drop[stray].mean() >= 0.7, f"only {drop[stray].mean():.2f} of the dust found"
    assert drop[~stray].mean() <= 0.03, f"{drop[~stray].mean():.3f} of the surfaces left out"


def test_build_leaves_the_haze_out_and_says_so(accumulated):
    from threedeg.config import Settings
    from threedeg.pipeline import build_database

    seq = accumulated[0]
    cleaned = build_database(seq.map.xyz, seq.map_trajectory, None, lidar=seq.lidar,
                             settings=Settings().replace(build={"spacing_m": 4.0}))
    kept = build_database(seq.map.xyz, seq.map_trajectory, None, lidar=seq.lidar,
                          settings=Settings().replace(build={"spacing_m": 4.0}, cleaning={"haze": False}))
    assert cleaned.meta["haze_points_left_out"] > 0.05 * len(seq.map.xyz)
    assert kept.meta["haze_points_left_out"] == 0
    assert len(cleaned.map_points) < len(kept.map_points)
    assert cleaned.meta["map_points_input"] == kept.meta["map_points_input"] == len(seq.map.xyz)


def test_cleaning_settings_are_checked():
    from threedeg.config import Settings
    from threedeg.errors import InputError

    with pytest.raises(InputError):
        Settings.from_dict({"cleaning": {"hase": True}})
    for bad in ({"bin_deg": 0}, {"neighbours": 3}, {"behind_share": 1.5}, {"behind_m": 20.0}):
        with pytest.raises(InputError, match="out of range"):
            Settings.from_dict({"cleaning": bad})
    assert Settings.from_dict({"cleaning": {"haze": False}}).cleaning == CleaningConfig(haze=False)
