"""threedeg.sim: ray casting against known shapes, topology labels, determinism, worlds from files, bad input."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from threedeg.errors import InputError
from threedeg.io.sequence import Sequence
from threedeg.lidar import PRESETS, LidarModel
from threedeg.sim import NO_NOISE, NoiseConfig, Raycaster, ScanCaster, SequenceConfig, simulate_sequence
from threedeg.sim.labels import label_positions
from threedeg.sim.mesh_world import world_from_file
from threedeg.sim.network import DriftStyle, t_junction
from threedeg.sim.sequence import simulate_world
from threedeg.sim.surface import build_surface
from threedeg.sim.worlds import WORLD_PRESETS, make_preset_world

# VLP-16 beams with fewer columns: the same geometry, a quarter of the rays (keeps the tests fast).
FAST_LIDAR = LidarModel("vlp16-fast", 16, -15.0, 15.0, 450, 0.3, 100.0, PRESETS["vlp16"].elevations_deg)
SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def _box_corridor(length=40.0, width=4.0, height=3.0) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(length, width, height))  # centred at the origin


def _box_ranges(origin, dirs, half):
    """Analytic distance from an inside point to the walls of an axis-aligned box (half extents)."""
    with np.errstate(divide="ignore"):
        t_pos = (half - origin) / dirs
        t_neg = (-half - origin) / dirs
    t = np.where(dirs > 0, t_pos, np.where(dirs < 0, t_neg, np.inf))
    return t.min(axis=1)


def _pose(t, yaw=0.0, roll=0.0):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZYX", [yaw, 0.0, roll]).as_matrix()
    T[:3, 3] = t
    return T


def test_box_corridor_ranges_match_analytic_without_noise():
    mesh = _box_corridor()
    caster = ScanCaster(Raycaster(mesh), PRESETS["vlp16"], NO_NOISE)
    T = _pose([3.0, 0.4, -0.6], yaw=0.3, roll=0.05)
    dist, prim = caster.ranges(T)
    world_dirs = caster.dirs.astype(float) @ T[:3, :3].T
    expected = _box_ranges(T[:3, 3], world_dirs, np.array([20.0, 2.0, 1.5]))
    assert np.all(prim >= 0)
    np.testing.assert_allclose(dist, expected, atol=2e-3)  # float32 Embree: mm agreement
    scan = caster.scan(T, np.random.default_rng(0), dist, prim)
    assert len(scan) == 16 * 1800  # no noise: every ray returns (all within 0.3–100 m)
    assert scan.fields["ring"].dtype == np.uint16 and scan.fields["ring"].max() == 15
    r = np.linalg.norm(scan.xyz, axis=1)
    np.testing.assert_allclose(np.sort(r), np.sort(expected), atol=2e-3)
    # Sensor frame: the points rotated by the pose land on the box walls.
    world = scan.xyz.astype(float) @ T[:3, :3].T + T[:3, 3]
    on_wall = np.min(np.abs(np.abs(world) - [20.0, 2.0, 1.5]), axis=1)
    assert on_wall.max() < 3e-3


def test_cylinder_ranges_within_noise():
    radius, height = 3.0, 60.0
    mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=512)
    noise = NoiseConfig(dust_fraction=(0.0, 0.0))
    caster = ScanCaster(Raycaster(mesh), PRESETS["vlp16"], noise)
    T = _pose([0.0, 0.0, 0.0], yaw=1.0)
    rng = np.random.default_rng(5)
    scan = caster.scan(T, rng)
    total = 16 * 1800
    lost = 1 - len(scan) / total
    assert 0.01 <= lost <= 0.06  # 1–5 % dropouts (no grazing rays here)
    elev = np.arcsin(scan.xyz[:, 2] / np.linalg.norm(scan.xyz, axis=1))
    r = np.linalg.norm(scan.xyz, axis=1)
    # On the axis every beam hits the side wall at r = R / cos(elevation) (polygon error < 0.1 mm).
    beam_elev = np.radians(np.asarray(PRESETS["vlp16"].elevations_deg))[scan.fields["ring"]]
    expected = radius / np.cos(beam_elev)
    sigma = 0.015 + 3e-4 * expected
    z = (r - expected) / sigma
    assert abs(np.mean(z)) < 0.05
    assert 0.9 < np.std(z) < 1.1
    assert np.all(np.abs(elev - beam_elev) < 1e-4)


def test_dust_returns_are_short_and_weak():
    mesh = _box_corridor(40, 8, 6)
    noise = NoiseConfig(dropout=(0.0, 0.0), dust_fraction=(0.02, 0.02))
    caster = ScanCaster(Raycaster(mesh), PRESETS["vlp16"], noise)
    T = _pose([0.0, 0.0, 0.0])
    clean_dist, prim = caster.ranges(T)
    scan = caster.scan(T, np.random.default_rng(1), clean_dist, prim)
    r = np.linalg.norm(scan.xyz, axis=1)
    # Walls are ≥ 3 m away in every direction here, so every return under 3 m is dust.
    dust = r < 2.999
    assert 0.01 < dust.mean() < 0.03
    assert r[dust].min() >= 0.5
    assert scan.fields["intensity"][dust].max() <= 12.0 < np.median(scan.fields["intensity"][~dust])


def test_minimum_range_drops_near_hits():
    mesh = _box_corridor(40, 0.8, 3)  # side walls 0.4 m away: under a 0.5 m minimum range
    lidar = LidarModel("short", 16, -15.0, 15.0, 360, 0.5, 100.0, PRESETS["vlp16"].elevations_deg)
    scan = ScanCaster(Raycaster(mesh), lidar, NO_NOISE).scan(_pose([0, 0, 0]), np.random.default_rng(0))
    r = np.linalg.norm(scan.xyz, axis=1)
    assert len(scan) > 0 and r.min() >= 0.5


def test_t_junction_labels_at_the_junction_and_straight_far_away():
    g = t_junction(np.random.default_rng(0), DriftStyle(), main_m=48.0, branch_m=24.0)
    junction = g.nodes[g.junction_nodes()[0]]
    assert len(g.junction_nodes()) == 1
    along_main = np.array([[x, 0.0, 0.0] for x in np.arange(-22.0, 22.5, 1.0)])
    along_branch = np.array([[0.0, y, 0.0] for y in np.arange(2.0, 22.5, 1.0)])
    lab_main = label_positions(g, along_main)
    lab_branch = label_positions(g, along_branch)
    d_main = np.abs(along_main[:, 0] - junction[0])
    for d, lab in zip(d_main, lab_main):
        if d <= 3.0:
            assert lab == "junction"
        if d >= 12.0:
            assert lab == "straight"
    for y, lab in zip(along_branch[:, 1], lab_branch):
        if y <= 3.0:
            assert lab == "junction"
        if y >= 12.0:
            assert lab == "straight"


def test_turn_labels_at_a_bend():
    # A drift that turns by 90° over one node: label positions around the corner.
    from threedeg.sim.network import DriftGraph

    nodes = np.array([[-20, 0, 0], [-10, 0, 0], [0, 0, 0], [0, 10, 0], [0, 20, 0]], float)
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4]])
    ones = np.ones(4)
    bend = DriftGraph(nodes, edges, 4 * ones, 3 * ones, ones, 0.1 * ones)
    labels = label_positions(bend, np.array([[-1.0, 0, 0], [-18.0, 0, 0], [0, 18.0, 0]]))
    assert labels == ["turn", "straight", "straight"]


def test_simulator_and_importer_labels_follow_one_turn_rule():
    """The same path through the same bend, labelled from the drift graph (simulator) and from the trajectory
    alone (importer): one rule (threedeg.labels), so the same poses are turns."""
    from threedeg.io.topology_labels import derive_labels
    from threedeg.labels import heading_change_deg
    from threedeg.sim.network import DriftGraph

    nodes = np.array([[-20, 0, 0], [-10, 0, 0], [0, 0, 0], [0, 10, 0], [0, 20, 0]], float)
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4]])
    ones = np.ones(4)
    bend = DriftGraph(nodes, edges, 4 * ones, 3 * ones, ones, 0.1 * ones)
    along = np.arange(0.5, 20.0, 0.5)  # 0.5 m apart: in along x to the corner, then out along y
    path = np.concatenate([np.c_[-along[::-1], np.zeros(39)], np.c_[np.zeros(39), along]])
    positions = np.c_[path, np.zeros(len(path))]
    poses = np.tile(np.eye(4), (len(path), 1, 1))
    poses[:, :3, 3] = positions
    from_graph = label_positions(bend, positions)
    from_path = derive_labels(poses)
    inner = slice(12, len(path) - 12)  # the importer needs half a window of path either side
    assert from_graph[inner] == from_path[inner] and "turn" in from_graph[inner] and "straight" in from_graph[inner]
    assert heading_change_deg([[1, 0], [1, 0], [0, 0]], [[0, 1], [-1, 0], [1, 0]]).tolist() == [90.0, 180.0, 0.0]


def test_bends_cut_wide_stay_turns_and_are_open_past_the_corner():
    # A network of turns only, every turn cut wide (a bay outside the corner or a stub past it): the bays are
    # cavities in the surface, none of them is part of the route graph, and the corners are still labelled turn.
    from dataclasses import replace

    from threedeg.sim.network import GrowthConfig, grow_network

    style = DriftStyle(bend_bay_prob=1.0, niche_prob=0.0, chamber_prob=0.0, ramp_prob=0.0, rough_prob=0.0,
                       roughness_m=(0.05, 0.05), width_m=(4.0, 4.0))
    cfg = replace(GrowthConfig(style=style), events=(("turn", 1.0),), target_length_m=90.0)
    g = grow_network(cfg, np.random.default_rng(3))
    assert len(g.junction_nodes()) == 0 and len(g.features) >= 2
    rays = Raycaster(build_surface(g, seed=1))
    for a, b, _width, _height in g.features:
        # The corner is the route node nearest the bay; the drift turns there.
        k = int(np.argmin(np.linalg.norm(g.nodes[:, :2] - 0.5 * (a[:2] + b[:2]), axis=1)))
        assert np.linalg.norm(g.nodes[k, :2] - 0.5 * (a[:2] + b[:2])) < 2.5 * 4.0
        assert label_positions(g, g.nodes[k:k + 1])[0] == "turn"
        # Free space reaches past the drift's wall (half its width, 2 m) towards the bay's far end.
        origin = g.nodes[k] + np.array([0.0, 0.0, 1.2])
        far = b + np.array([0.0, 0.0, 1.2])
        d = (far - origin) / np.linalg.norm(far - origin)
        dist, _ = rays.cast(origin[None], d[None])
        assert dist[0] > 2.0 + 0.8, (a, b, dist[0])
    rays.close()


def test_older_presets_are_the_worlds_they_were():
    # The shipped model's recipe regenerates its training worlds from preset and seed, so a generator change (the
    # bays of `winding`) must leave the other presets as they were: the same graph, drawn from the same random
    # stream. Fingerprints of the graphs as generated before the bays existed (node positions, widths, features).
    import hashlib
    from dataclasses import replace

    from threedeg.sim.network import GrowthConfig, grow_network

    expected = {"tunnel": "b47b89278f0bf330", "t-junction": "147e122dde462e2a"}
    for name, digest in expected.items():
        g = WORLD_PRESETS[name].make_graph(np.random.default_rng(np.random.SeedSequence([0, 1])))
        feats = np.array([np.r_[a, b, w, h] for a, b, w, h in g.features]).reshape(-1)
        raw = np.round(g.nodes, 4).tobytes() + np.round(g.width, 4).tobytes() + np.round(feats, 4).tobytes()
        assert hashlib.sha256(raw).hexdigest()[:16] == digest, name
    base = GrowthConfig(style=DriftStyle(niche_prob=0.0, chamber_prob=0.0), target_length_m=120.0)
    with_bays = grow_network(replace(base, style=replace(base.style, passing_bay_prob=1.0)), np.random.default_rng(5))
    assert grow_network(base, np.random.default_rng(5)).features == [] and len(with_bays.features) > 0


def test_sequence_from_t_junction_world(tmp_path):
    out = simulate_sequence("t-junction", tmp_path / "seq", seed=3, lidar=FAST_LIDAR, spacing=2.0,
                            preview=tmp_path / "p.png")
    seq = Sequence.open(out, need_map=True, need_poses=True)
    meta = seq.meta
    assert meta["lidar"]["columns"] == 450 and meta["seed"] == 3 and meta["world"] == "t-junction"
    assert len(seq) == sum(q["scans"] for q in meta["queries"]) > 10
    assert {"junction", "straight"} <= set(seq.labels)
    # Places every ~2 m along the drifts, none within 1 m of another.
    pos = seq.map_trajectory.positions
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2) + np.eye(len(pos)) * 99
    assert d.min() >= 1.0
    # Scans are in the sensor frame: the map, seen from the scan's ground-truth pose, lies under it.
    from scipy.spatial import cKDTree

    tree = cKDTree(seq.map.xyz)
    scan = seq.scan(0)
    T = seq.scan_poses.poses[0]
    world = scan.xyz.astype(float) @ T[:3, :3].T + T[:3, 3]
    dist, _ = tree.query(world)
    assert np.median(dist) < 0.1
    assert (tmp_path / "p.png").stat().st_size > 10_000
    # Labels follow the topology: junction scans lie near the junction node.
    g_j = np.array([0.0, 0.0])
    for lab, p in zip(seq.labels, seq.scan_poses.positions):
        if lab == "junction":
            assert np.linalg.norm(p[:2] - g_j) < 12.0


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_same_files_other_seed_other_files(tmp_path):
    cfg = SequenceConfig(map_scan_step_m=2.0)
    kw = dict(lidar=FAST_LIDAR, spacing=2.0, queries=12, config=cfg)
    a = simulate_sequence("t-junction", tmp_path / "a", seed=7, preview=tmp_path / "a.png", **kw)
    make_preset_world.cache_clear()  # the world is rebuilt from the seed, not reused
    b = simulate_sequence("t-junction", tmp_path / "b", seed=7, preview=tmp_path / "b.png", **kw)
    c = simulate_sequence("t-junction", tmp_path / "c", seed=8, **kw)
    assert _digest(a) == _digest(b)
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()
    assert _digest(a)["map.pcd"] != _digest(c)["map.pcd"]
    assert len(list((a / "scans").iterdir())) == 12


def test_two_worker_processes_give_the_same_files(tmp_path):
    kw = dict(lidar=FAST_LIDAR, spacing=2.0, queries=10)
    a = simulate_sequence("t-junction", tmp_path / "a", seed=4, config=SequenceConfig(map_scan_step_m=2.0,
                                                                                     workers=1), **kw)
    b = simulate_sequence("t-junction", tmp_path / "b", seed=4, config=SequenceConfig(map_scan_step_m=2.0,
                                                                                     workers=2), **kw)
    assert _digest(a) == _digest(b)


def test_procedural_presets_have_their_topology():
    for name in WORLD_PRESETS:
        rng = np.random.default_rng(np.random.SeedSequence([0, 1]))
        g = WORLD_PRESETS[name].make_graph(rng)
        s = g.summary()
        assert 3.0 <= s["width_m"][0] and s["width_m"][1] <= 10.0, name
        if name == "corridor":
            assert s["junctions"] == 0 and 130 <= s["length_m"] <= 170
        elif name in ("mine", "mine-large"):
            assert s["junctions"] >= 6 and s["width_m"][1] > 6.0
        elif name == "tunnel":
            assert s["junctions"] >= 2 and s["length_m"] >= 200
        elif name == "winding":
            assert s["junctions"] >= 1 and s["length_m"] >= 180 and len(g.features) >= 5
        elif name == "crosscuts":
            assert s["junctions"] >= 2 and s["dead_ends"] >= s["junctions"] + 1
        else:
            assert s["junctions"] == 1


def test_mesh_file_world_with_up_axis_and_scale(tmp_path):
    # A procedural T-junction exported Y-up in centimetres must come back as the same world.
    g = t_junction(np.random.default_rng(1), DriftStyle(roughness_m=(0.05, 0.05)), main_m=32.0, branch_m=16.0)
    mesh = build_surface(g, seed=1)
    yup = mesh.copy()
    yup.vertices = mesh.vertices @ np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]).T * 100.0  # z→y, m→cm
    path = tmp_path / "tj.obj"
    yup.export(path)
    world = world_from_file(path, scale=0.01, up_axis="y")
    np.testing.assert_allclose(world.mesh.bounds, mesh.bounds, atol=1e-3)
    assert len(world.graph.junction_nodes()) >= 1
    j = world.graph.nodes[world.graph.junction_nodes()]
    assert np.min(np.linalg.norm(j[:, :2], axis=1)) < 2.5  # the junction is found where it is
    assert 20.0 < world.graph.total_length < 60.0
    out = simulate_world(world, tmp_path / "seq", seed=0, lidar=FAST_LIDAR, spacing=2.0, queries=8,
                         config=SequenceConfig(map_scan_step_m=2.0))
    seq = Sequence.open(out, need_map=True, need_poses=True)
    assert len(seq) == 8 and "junction" in seq.labels
    # The sensor is ~0.6 m above the floor (z = 0) on the ground platform, 1–2.5 m on the aerial one.
    z = seq.scan_poses.positions[:, 2]
    for q in seq.meta["queries"]:
        zq = z[q["first_scan"]:q["first_scan"] + q["scans"]]
        lo, hi = (0.45, 0.75) if q["platform"] == "ground" else (0.9, 2.6)
        assert np.all((zq > lo) & (zq < hi)), (q, zq)


def test_point_map_world_by_splatting(tmp_path):
    g = t_junction(np.random.default_rng(2), DriftStyle(roughness_m=(0.05, 0.05)), main_m=32.0, branch_m=16.0)
    mesh = build_surface(g, seed=2)
    pts, _ = trimesh.sample.sample_surface_even(mesh, 60000, radius=0.08, seed=0)
    from threedeg.io.pointcloud import PointCloud, write_points

    path = tmp_path / "scan_map.pcd"
    bright = np.where(pts[:, 2] > 2.0, 900.0, 30.0).astype(np.float32)  # a bright roof, a dark floor
    write_points(path, PointCloud(np.asarray(pts, dtype=np.float32), {"intensity": bright}))
    world = world_from_file(path)
    assert world.kind == "points" and len(world.mesh.faces) == 2 * len(pts)
    albedo = world.mesh.metadata["face_albedo"]
    assert albedo.min() >= 0.2 and albedo.max() <= 0.5
    roof = world.mesh.triangles_center[:, 2] > 2.2
    assert albedo[roof].mean() > albedo[~roof].mean() + 0.1  # the map's intensity carries over
    assert len(world.graph.junction_nodes()) >= 1 and world.graph.total_length > 20.0


def test_bad_input_is_one_clear_error(tmp_path):
    with pytest.raises(InputError, match="unknown world"):
        simulate_sequence("no-such-preset", tmp_path / "x")
    garbage = tmp_path / "broken.stl"
    garbage.write_bytes(b"\x00\x01 not a mesh")
    with pytest.raises(InputError, match="broken.stl"):
        simulate_sequence(garbage, tmp_path / "x")
    empty = tmp_path / "empty.obj"
    empty.write_text("# no faces\n")
    with pytest.raises(InputError, match="empty.obj"):
        simulate_sequence(empty, tmp_path / "x")
    flat = tmp_path / "plane.stl"
    trimesh.creation.box(extents=(30, 30, 0.1)).export(flat)  # a slab: floor but no enclosed drift
    with pytest.raises(InputError, match="no enclosed drift"):
        simulate_sequence(flat, tmp_path / "x")
    with pytest.raises(InputError, match="platform"):
        simulate_sequence("t-junction", tmp_path / "x", platform="submarine")
    with pytest.raises(InputError, match="missing.ply"):
        simulate_sequence(tmp_path / "missing.ply", tmp_path / "x")
    assert not (tmp_path / "x").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".x.")]  # no half-written folder
    other = tmp_path / "not-a-sequence"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="not an empty folder or an earlier sequence folder"):
        simulate_sequence("t-junction", other)
    assert (other / "notes.txt").read_text() == "keep me"


def test_cli_exit_2_one_line(tmp_path):
    from typer.testing import CliRunner

    from threedeg.cli import app

    res = CliRunner().invoke(app, ["simulate", "nowhere", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2
    err = res.stderr if hasattr(res, "stderr") and res.stderr else res.output
    assert len(err.strip().splitlines()) == 1 and "unknown world" in err


@pytest.mark.skipif(not (SHARED / "mines" / "gm-kum" / "GM-KUM.stl").exists(), reason="shared data absent")
def test_real_mine_mesh_has_a_drift_graph():
    world = world_from_file(SHARED / "mines" / "gm-kum" / "GM-KUM.stl")
    s = world.graph.summary()
    assert s["length_m"] > 90 and s["junctions"] >= 1  # ~110 m drift with a side branch


def test_preset_world_mesh_is_closed_around_the_route():
    w = make_preset_world("tiny-tunnel", 0)
    rc = Raycaster(w.mesh)
    # From every node, rays in all directions hit rock (the world is enclosed).
    dirs = np.random.default_rng(0).normal(size=(200, 3))
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    for p in w.graph.nodes:
        o = np.tile(p + np.array([0, 0, 1.0]), (len(dirs), 1))
        dist, _ = rc.cast(o, dirs)
        assert np.isfinite(dist).all()
    meta_ok = json.dumps(w.info)
    assert "tiny-tunnel" in meta_ok


def _tile(graph, path: Path, half: float) -> None:
    mesh = build_surface(graph, seed=0)
    inside = np.all(np.abs(mesh.triangles_center[:, :2]) < half, axis=1)  # open ends at the cell edges
    trimesh.Trimesh(mesh.vertices, mesh.faces[inside]).export(path)


def test_world_composed_of_tiles(tmp_path):
    from threedeg.sim.network import DriftGraph
    from threedeg.sim.tiles import TileConfig, world_from_tiles

    def graph(nodes, edges):
        n = len(edges)
        return DriftGraph(np.asarray(nodes, float), np.asarray(edges), 4.5 * np.ones(n), 3.0 * np.ones(n),
                          np.ones(n), 0.05 * np.ones(n))

    half = 10.0
    folder = tmp_path / "tiles"
    folder.mkdir()
    _tile(graph([[-12, 0, 0], [12, 0, 0]], [[0, 1]]), folder / "straight.obj", half)
    _tile(graph([[-12, 0, 0], [0, 0, 0], [12, 0, 0], [0, 12, 0]], [[0, 1], [1, 2], [1, 3]]), folder / "tee.obj",
          half)
    world = world_from_tiles(folder, seed=1, config=TileConfig(tiles=4))
    placed = world.info["placements"]
    assert len(placed) >= 3 and world.info["cell_m"] == pytest.approx(2 * half - 0.1, abs=0.05)
    # The tiles' drifts join at the seams into one network: its length is about that of the tiles.
    assert world.graph.total_length > 0.7 * len(placed) * 2 * half - 10
    assert len(world.graph.junction_nodes()) >= 1


def test_platforms_height_and_attitude():
    from scipy.spatial.transform import Rotation

    from threedeg.sim.trajectory import PLATFORMS, coverage_route, poses_along, sample_route

    g = t_junction(np.random.default_rng(0), DriftStyle(), main_m=48.0, branch_m=24.0)
    samples = sample_route(g, coverage_route(g), 0.5)
    stats = {}
    for name in ("ground", "aerial"):
        T, t = poses_along(samples, PLATFORMS[name], np.random.default_rng(1), 0.3, 0.2)
        assert np.all(np.diff(t) > 0)
        ypr = Rotation.from_matrix(T[:, :3, :3]).as_euler("ZYX", degrees=True)
        stats[name] = (T[:, 2, 3], np.abs(ypr[:, 1:]).max())
        # The sensor looks along the drift: heading within ~10° of the centre-line (π off on the way back).
        d = np.angle(np.exp(1j * (np.radians(ypr[:, 0]) - samples.heading)))
        assert np.percentile(np.abs(d), 90) < np.radians(12)
    z_ground, att_ground = stats["ground"]
    z_aerial, att_aerial = stats["aerial"]
    assert np.all((z_ground > 0.5) & (z_ground < 0.7))  # flat floor at z = 0
    assert np.all((z_aerial >= 1.0) & (z_aerial <= 2.5)) and np.ptp(z_aerial) > 0.3
    assert 0.5 < att_ground < 3.0 and att_aerial > att_ground


def test_crosscuts_junctions_have_short_dead_end_arms_labelled_junction_at_the_node():
    # The preset's point: junctions whose side arm is a 5–12 m dead end (the other presets' branches are 15 m and
    # longer), labelled junction at the node by the one label rule, straight at the main drift's far ends.
    g = WORLD_PRESETS["crosscuts"].make_graph(np.random.default_rng(np.random.SeedSequence([0, 1])))
    adj, deg = g.adjacency(), g.degree
    for j in g.junction_nodes():
        arms = []
        for first, _ in adj[j]:
            prev, node, length = j, first, float(np.linalg.norm(g.nodes[first, :2] - g.nodes[j, :2]))
            while deg[node] == 2:
                (a, _), (b, _) = adj[node]
                prev, node = node, (b if a == prev else a)
                length += float(np.linalg.norm(g.nodes[node, :2] - g.nodes[prev, :2]))
            arms.append((length, int(deg[node])))
        stubs = [length for length, end in arms if end == 1 and 5.0 - 1e-6 <= length <= 12.0 + 1e-6]
        assert stubs, arms
    labels = label_positions(g, g.nodes[g.junction_nodes()])
    assert labels == ["junction"] * len(g.junction_nodes())
