"""threedeg.sim.map_styles: voxel-centroid and SLAM-style maps, ghosts, offset queries on ramps; the default
style unchanged."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from threedeg.errors import InputError
from threedeg.geometry import yaw_of
from threedeg.io.sequence import Sequence
from threedeg.io.trajectory import read_trajectory
from threedeg.lidar import PRESETS, LidarModel
from threedeg.sim import simulate_sequence
from threedeg.sim.map_styles import DriftField, resolve_map_style, voxel_centroids
from threedeg.sim.slam_map import voxel_keys as _voxel_keys

FAST_LIDAR = LidarModel("vlp16-fast", 16, -15.0, 15.0, 450, 0.3, 100.0, PRESETS["vlp16"].elevations_deg)
# What `threedeg simulate tiny-tunnel --seed 0` (the default style) makes, as sums that a change to the default
# simulation moves and the last bits of another CPU's ray casting and SIMD maths do not (a sha256 of the files,
# recorded before map styles were added at 0c86dff, differs between hosts): trajectories and labels as drawn, the
# map's and the scans' points to 0.2 % in count and 1 cm in their means.
DEFAULT_SUMMARY = {
    "labels.csv": "f7140580b816a672", "map_labels.csv": "e6c23f6c4e4b95b9",
    "map_trajectory.tum": (54, [1763.4702, 978.9742, -56.9246, 61.4646]),
    "scans.tum": (74, [11804.9166, 1510.1675, -209.3293, 130.8771]),
    "map": (140071, [18.2957, -2.2493, 2.1847], [10.6876, 7.5144, 1.6346]),
    "scans": (74, 2059252, [-0.0055, 0.0257, 0.1342]),
}


def _sha16(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def test_default_style_makes_the_world_it_made_before(tmp_path):
    out = simulate_sequence("tiny-tunnel", tmp_path / "seq", seed=0, map_style="default")
    want = DEFAULT_SUMMARY
    for name in ("labels.csv", "map_labels.csv"):
        assert _sha16(out / name) == want[name], name
    for name in ("map_trajectory.tum", "scans.tum"):
        t = read_trajectory(out / name)
        rows = np.column_stack([t.timestamps, t.positions])
        assert len(rows) == want[name][0] and np.allclose(rows.sum(0), want[name][1], atol=1e-3), name
    seq = Sequence.open(out, need_map=True)
    m = seq.map.xyz.astype(np.float64)
    n, mean, std = want["map"]
    assert abs(len(m) - n) <= 0.002 * n and np.allclose(m.mean(0), mean, atol=0.01) and np.allclose(m.std(0), std,
                                                                                                     atol=0.01)
    files, points, mean_of_means = want["scans"]
    scans = [seq.scan(i).xyz.astype(np.float64) for i in range(len(seq))]
    assert len(scans) == files and abs(sum(map(len, scans)) - points) <= 0.002 * points
    assert np.allclose(np.mean([s.mean(0) for s in scans], axis=0), mean_of_means, atol=0.01)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["map"].pop("points") == len(m) and meta["label_counts"] == {"straight": 43, "junction": 23, "turn": 8}


def test_voxel_centroids_one_point_per_voxel_at_its_centroid():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-2, 2, (5000, 3))
    inten = rng.uniform(0, 255, 5000)
    cloud = voxel_centroids(xyz, inten, 0.5)
    keys = _voxel_keys(xyz, 0.5)
    uniq, inv = np.unique(keys, return_inverse=True)
    assert len(cloud) == len(uniq) == len(np.unique(_voxel_keys(cloud.xyz.astype(np.float64), 0.5)))
    for k in rng.choice(len(uniq), 20, replace=False):
        members = inv == k
        j = int(np.nonzero(_voxel_keys(cloud.xyz.astype(np.float64), 0.5) == uniq[k])[0][0])
        assert np.allclose(cloud.xyz[j], xyz[members].mean(axis=0), atol=1e-5)
        assert np.isclose(cloud.fields["intensity"][j], inten[members].mean(), atol=1e-3)


def test_drift_field_is_bounded_by_its_rate_along_the_route():
    s = np.linspace(0, 120, 241)
    route = np.column_stack([s, 10 * np.sin(s / 20), 0.05 * s])
    field = DriftField(3, route, 0.04, 0.2)
    shift, yaw = field.at(route)
    step = np.linalg.norm(np.diff(route, axis=0), axis=1)
    rate_t = np.linalg.norm(np.diff(shift[:, :2], axis=0), axis=1) / step
    rate_yaw = np.degrees(np.abs(np.diff(yaw))) / step
    assert rate_t.max() == pytest.approx(0.04, rel=1e-6) and rate_yaw.max() == pytest.approx(0.2, rel=1e-6)
    assert np.allclose(shift[0], 0) and yaw[0] == pytest.approx(0)
    assert np.linalg.norm(shift[-1]) > 0.1  # it drifts, not just wobbles in place


def test_slam_map_trajectory_is_the_drifted_estimate_and_queries_are_in_its_frame(tmp_path):
    out = simulate_sequence("t-junction", tmp_path / "slam", seed=5, lidar=FAST_LIDAR, spacing=2.0, queries=6,
                            map_style=resolve_map_style("slam", drift_m_per_m=0.05, drift_deg_per_m=0.2),
                            query_offset_m=2.0)
    meta = json.loads((out / "meta.json").read_text())
    route_m = meta["map"]["route_length_m"]
    est = read_trajectory(out / "map_trajectory.tum").poses
    truth = read_trajectory(out / "map_trajectory_truth.tum").poses
    shift = np.linalg.norm(est[:, :3, 3] - truth[:, :3, 3], axis=1)
    dyaw = np.degrees(np.abs(np.angle(np.exp(1j * (np.array([yaw_of(T) for T in est])
                                                   - np.array([yaw_of(T) for T in truth]))))))
    assert shift[0] < 1e-6 and dyaw[0] < 1e-6  # the SLAM's origin is the first pose
    assert 0.02 < shift.max() <= 0.05 * route_m * 1.01 + 1e-9
    assert 0.02 < dyaw.max() <= 0.2 * route_m * 1.01
    assert shift.max() <= meta["map"]["style"]["drift"]["max_shift_m"] + 1e-3
    # A query's truth is in the drifted map's frame: its scan lies on the map there, better than at the true pose.
    seq = Sequence.open(out)
    from scipy.spatial import cKDTree

    tree = cKDTree(seq.map.xyz)
    world = read_trajectory(out / "scans_truth.tum").poses
    on_map, off_map = [], []
    for i in range(len(seq)):
        p = seq.scan(i).xyz.astype(np.float64)
        p = p[np.linalg.norm(p, axis=1) < 12]
        for T, acc in ((seq.scan_poses.poses[i], on_map), (world[i], off_map)):
            acc.append(np.median(tree.query(p @ T[:3, :3].T + T[:3, 3])[0]))
    assert np.median(on_map) < 0.12 and np.median(on_map) < np.median(off_map)


def test_ghosts_are_in_the_map_not_in_the_queries(tmp_path):
    kw = dict(seed=2, lidar=FAST_LIDAR, spacing=2.0, queries=4)
    plain = simulate_sequence("t-junction", tmp_path / "plain", map_style="voxel-centroid", **kw)
    haunted = simulate_sequence("t-junction", tmp_path / "ghosts",
                                map_style=resolve_map_style("voxel-centroid", ghosts_per_100m=10.0), **kw)
    for a, b in zip(sorted((plain / "scans").iterdir()), sorted((haunted / "scans").iterdir())):
        assert a.read_bytes() == b.read_bytes()
    ghosts = json.loads((haunted / "meta.json").read_text())["map"]["style"]["ghosts"]
    assert ghosts
    from scipy.spatial import cKDTree

    a, b = Sequence.open(plain).map.xyz, Sequence.open(haunted).map.xyz
    new = b[cKDTree(a).query(b)[0] > 0.3]  # map points with nothing of the plain map near them
    assert len(new) >= 20
    # ... lie on the ghosts' paths (start point swept along the heading for the duration).
    near = np.zeros(len(new), dtype=bool)
    for g in ghosts:
        start = np.array(g["start"])
        d = np.array([np.cos(np.radians(g["heading_deg"])), np.sin(np.radians(g["heading_deg"])), 0.0])
        t = np.clip((new - start) @ d, 0, g["speed_mps"] * g["duration_s"])
        near |= np.linalg.norm((new - start - t[:, None] * d)[:, :2], axis=1) < max(g["size_m"][:2]) + 0.5
    assert near.mean() > 0.9
    assert len(np.unique(_voxel_keys(b.astype(np.float64), 0.2))) >= 0.999 * len(b)  # one point per voxel


def test_ground_queries_pitch_with_a_ramp(tmp_path):
    box = trimesh.creation.box(extents=(40.0, 5.0, 3.0))
    box.apply_translation([20.0, 0.0, 1.5])
    box.invert()  # faces inwards: the sensor is inside
    angle = np.radians(15.0)
    box.apply_transform(trimesh.transformations.rotation_matrix(-angle, [0, 1, 0]))  # rises along +x
    path = tmp_path / "ramp.ply"
    box.export(path)
    out = simulate_sequence(path, tmp_path / "seq", seed=1, lidar=FAST_LIDAR, spacing=2.0, queries=8,
                            map_style="voxel-centroid", query_offset_m=1.0)
    seq = Sequence.open(out)
    for T in seq.scan_poses.poses:
        # The floor's normal in the sensor frame: tilted like the floor, whatever the yaw.
        up_in_body = T[:3, :3].T @ np.array([-np.sin(angle), 0.0, np.cos(angle)])
        assert np.degrees(np.arccos(np.clip(up_in_body[2], -1, 1))) < 3.5


def test_scanned_style_keeps_the_scanned_points_as_the_map(tmp_path):
    from threedeg.io.pointcloud import PointCloud, write_points
    from threedeg.sim.network import DriftStyle, t_junction
    from threedeg.sim.surface import build_surface

    g = t_junction(np.random.default_rng(2), DriftStyle(roughness_m=(0.05, 0.05)), main_m=32.0, branch_m=16.0)
    pts, _ = trimesh.sample.sample_surface_even(build_surface(g, seed=2), 60000, radius=0.08, seed=0)
    pts = np.asarray(pts, dtype=np.float32)
    inten = np.linspace(0, 255, len(pts), dtype=np.float32)
    path = tmp_path / "scan_map.pcd"
    write_points(path, PointCloud(pts, {"intensity": inten}))
    out = simulate_sequence(path, tmp_path / "seq", seed=0, lidar=FAST_LIDAR, spacing=2.0, queries=3,
                            map_style="scanned", query_offset_m=1.0)
    seq = Sequence.open(out)
    assert np.array_equal(seq.map.xyz, pts) and np.array_equal(seq.map.fields["intensity"], inten)
    assert len(seq) == 3 and all(len(seq.scan(i)) > 1000 for i in range(3))  # rendered from the splats


def test_scanned_style_of_a_mesh_world_samples_its_surface(tmp_path):
    """A mesh world's scanned map: points on the surface within the range noise (1 cm: 99 % within 4 cm), about
    SURVEY_SPACING_M apart on average (uneven coverage keeps 40–100 % of each patch)."""
    from threedeg.sim.map_styles import SURVEY_SPACING_M
    from threedeg.sim.worlds import load_world

    out = simulate_sequence("t-junction", tmp_path / "seq", seed=0, lidar=FAST_LIDAR, spacing=2.0, queries=3,
                            map_style="scanned", query_offset_m=1.0)
    seq, mesh = Sequence.open(out), load_world("t-junction", seed=0).mesh
    n_full = mesh.area / SURVEY_SPACING_M ** 2
    assert 0.4 * n_full < len(seq.map.xyz) < 1.0 * n_full
    sample = seq.map.xyz[np.random.default_rng(0).choice(len(seq.map.xyz), 2000, replace=False)]
    # Distance to the surface: the exact distance to each of the 64 triangles with the nearest centroids.
    from scipy.spatial import cKDTree

    _, tri = cKDTree(mesh.triangles_center).query(sample, k=64)
    pts = np.repeat(sample.astype(np.float64), 64, axis=0)
    on = trimesh.triangles.closest_point(mesh.triangles[tri.ravel()], pts)
    dist = np.linalg.norm(on - pts, axis=1).reshape(-1, 64).min(axis=1)
    assert np.quantile(dist, 0.99) < 0.04 and len(seq) == 3
    assert json.loads((out / "meta.json").read_text())["map"]["style"]["survey_spacing_m"] == SURVEY_SPACING_M


def test_bad_map_style_options_are_one_line_errors():
    with pytest.raises(InputError):
        resolve_map_style("lio-sam")
    with pytest.raises(InputError):
        resolve_map_style("voxel-centroid", voxel_m=0.0)
    with pytest.raises(InputError):
        resolve_map_style("default", ghosts_per_100m=2.0)
    with pytest.raises(InputError):
        resolve_map_style("slam", blur=1.5)


def test_rays_at_a_scanned_map_end_on_its_points_surface_not_on_tilted_splats():
    """A noisy scanned floor (z = 0, 3 cm noise, 12 cm apart): a splat is tilted as its ten neighbours' noise has it
    and 40 cm wide, so hits on the splats alone scatter off the floor; moved onto the local plane of the points
    they stay within the plane fit's error (σ/√10 ≈ 1 cm; 90 % within 2.5 cm, against 8 cm on the splats)."""
    from threedeg.sim.mesh_world import splat_points
    from threedeg.sim.raycast import Raycaster

    rng = np.random.default_rng(3)
    g = np.stack(np.meshgrid(np.arange(-6, 6, 0.12), np.arange(-6, 6, 0.12), indexing="ij"), -1).reshape(-1, 2)
    pts = np.c_[g + rng.uniform(-0.03, 0.03, g.shape), rng.normal(0.0, 0.03, len(g))]
    mesh = splat_points(pts)
    d = rng.normal(size=(4000, 3))
    d[:, 2] = -np.abs(d[:, 2]) - 0.5
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.tile([0.0, 0.0, 1.5], (len(d), 1))

    def heights(raycaster):
        dist, _ = raycaster.cast(o, d)
        hit = np.isfinite(dist) & (np.linalg.norm((o + d * dist[:, None])[:, :2], axis=1) < 4.0)
        return np.abs((o + d * dist[:, None])[hit, 2])

    splats = Raycaster(mesh)
    mesh.metadata["source_points"] = pts.astype(np.float32)
    surface = Raycaster(mesh)
    on_splats, on_surface = heights(splats), heights(surface)
    assert splats.surface is None and surface.surface is not None and len(on_surface) > 3000
    assert np.quantile(on_surface, 0.9) < 0.025 < 0.06 < np.quantile(on_splats, 0.9)
