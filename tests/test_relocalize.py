"""Re-localization engine: registration core on a hand-built tunnel; the whole pipeline on a simulated one."""

import numpy as np
import pytest

from threedeg.geometry import yaw_pose
from threedeg.lidar import resolve_lidar
from threedeg.partition import MapPartitioner
from threedeg.refine import PreparedMap, RefineConfig, prepare_scan, refine, relative_pose_error, verify


def rough_tunnels(segments, radius=2.5, spacing=0.1, seed=0):
    """Points on the walls of a union of straight tubes with a rough, aperiodic surface and a flat floor,
    sampled at random (two seeds give two independent samplings of the same surface)."""
    rng = np.random.default_rng(seed)
    parts = []
    for k, (a, b) in enumerate(segments):
        a, b = np.asarray(a, float), np.asarray(b, float)
        length = np.linalg.norm(b - a)
        ax = (b - a) / length
        side = np.cross([0.0, 0.0, 1.0], ax)
        side /= np.linalg.norm(side)
        up = np.cross(ax, side)
        n = int(length / spacing) * int(2 * np.pi * radius / spacing)
        s, t = rng.uniform(0, length, n), rng.uniform(0, 2 * np.pi, n)
        r = (radius + 0.25 * np.sin(0.9 * s + 3 * t + k) + 0.15 * np.sin(2.3 * s - t)
             + 0.4 * ((np.sin(0.37 * s) > 0.8) & (np.cos(t) > 0.5)))
        p = a + s[:, None] * ax + (r * np.cos(t))[:, None] * side + (r * np.sin(t))[:, None] * up
        p[:, 2] = np.maximum(p[:, 2], a[2] - 0.7 * radius)
        parts.append(p)
    pts = np.concatenate(parts)
    keep = np.ones(len(pts), bool)
    for a, b in segments:  # open the junctions: drop wall points that lie inside another tube
        a, b = np.asarray(a, float), np.asarray(b, float)
        tt = np.clip(((pts - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        keep &= np.linalg.norm(pts - (a + tt[:, None] * (b - a)), axis=1) > radius - 0.45
    return pts[keep].astype(np.float32)


SEGMENTS = [((0, 0, 0), (40, 0, 0)), ((40, 0, 0), (70, 20, 0)), ((40, 0, 0), (50, -30, 0))]


@pytest.fixture(scope="module")
def hand_world():
    map_points = rough_tunnels(SEGMENTS, spacing=0.1, seed=0)
    # The "live" scans see an independent, denser sampling of the same walls, through the VLP-16's beams.
    sensor = MapPartitioner(rough_tunnels(SEGMENTS, spacing=0.05, seed=1), resolve_lidar("vlp16"))
    return PreparedMap(map_points, RefineConfig()), sensor


def test_registration_recovers_a_perturbed_seed(hand_world):
    prepared, sensor = hand_world
    rng = np.random.default_rng(3)
    for _ in range(12):
        truth = yaw_pose(rng.uniform(-np.pi, np.pi), (rng.uniform(3, 37), rng.uniform(-0.6, 0.6), 0.2))
        scan = sensor.submap(truth)
        scan = scan + rng.normal(0, 0.02, scan.shape).astype(np.float32)
        offset = rng.normal(size=3) * (1, 1, 0.2)
        seed_pose = truth @ yaw_pose(np.radians(10) * rng.choice([-1, 1]))
        seed_pose[:3, 3] += 1.0 * offset / np.linalg.norm(offset)  # 1 m and 10° off
        out = refine(prepared, prepare_scan(scan), seed_pose, descriptor_distance=0.3)
        dt, dr = relative_pose_error(out.pose, truth)
        assert dt < 0.1 and dr < 1.0, (dt, dr)
        assert out.verification.accepted, out.verification


def test_nearest_map_points_within_a_bound_are_exact(hand_world):
    """PreparedMap.nearest (small_gicp's k-d tree behind a cell lookup that drops points far from the map) gives
    the distances and indices of scipy's bounded k-d tree query, for points on, near and far from the walls."""
    from scipy.spatial import cKDTree

    prepared, _ = hand_world
    rng = np.random.default_rng(8)
    on = prepared.points[rng.integers(0, len(prepared), 3000)]
    pts = np.concatenate([on + rng.normal(0, 0.3, on.shape), on + rng.normal(0, 2.0, on.shape),
                          rng.uniform(-20, 80, (2000, 3))])
    ref = cKDTree(prepared.points)
    for bound in (0.3, 0.6, 1.5, np.inf):
        d, plane, idx = prepared.nearest(pts, bound)
        d_ref, _idx_ref = ref.query(pts, k=1, distance_upper_bound=bound)
        found = np.isfinite(d_ref)
        assert np.array_equal(np.isfinite(d), found) and np.array_equal(np.isfinite(plane), found)
        assert np.allclose(d[found], d_ref[found], atol=1e-9)
        # the same point, or a tie at the same distance
        assert np.allclose(np.linalg.norm(prepared.points[idx[found]] - pts[found], axis=1), d_ref[found],
                           atol=1e-9)
        assert np.all(idx[~found] == len(prepared))
        if np.isfinite(bound):
            assert 0.2 < found.mean() < 0.9  # the sample holds points within and beyond the bound


def test_verification_rejects_a_wrong_place(hand_world):
    prepared, sensor = hand_world
    scan = prepare_scan(sensor.submap(yaw_pose(0.0, (30.0, 0.0, 0.0))))
    # The scan of the junction region placed in the straight part: the walls do not line up.
    wrong = verify(prepared, scan, yaw_pose(0.0, (8.0, 0.0, 0.0)))
    assert not wrong.accepted and wrong.fitness < 0.5
    right = verify(prepared, scan, yaw_pose(0.0, (30.0, 0.0, 0.0)))
    assert right.accepted and right.fitness > 0.9 and right.rmse < 0.05


# ------------------------------------------------------------------------------------------------------
# The whole pipeline on a simulated tunnel with the shipped model.

@pytest.fixture(scope="module")
def sim_world(tmp_path_factory):
    from threedeg.io.sequence import Sequence
    from threedeg.pipeline import build_database
    from threedeg.sim import Raycaster, ScanCaster, load_world, simulate_sequence

    root = tmp_path_factory.mktemp("engine")
    seq = Sequence.open(simulate_sequence("tiny-tunnel", root / "seq", seed=11, queries=4), need_map=True)
    db = build_database(seq.map.xyz, seq.map_trajectory, None, lidar=seq.lidar)
    db.save(root / "db")
    caster = ScanCaster(Raycaster(load_world("tiny-tunnel", seed=11).mesh), seq.lidar)
    return root, seq, db, caster


def test_turned_and_moved_scan_is_located(sim_world):
    from threedeg.relocalize import Relocalizer

    _, _, db, caster = sim_world
    reloc = Relocalizer(db)
    rng = np.random.default_rng(7)
    places = rng.choice(np.arange(2, len(db) - 2), size=5, replace=False)
    for i in places:
        # A new scan near place i, turned by a random yaw and moved ~0.5 m sideways and along the drift.
        truth = db.poses[i] @ yaw_pose(rng.uniform(-np.pi, np.pi))
        truth[:3, 3] += np.r_[rng.uniform(-0.5, 0.5, 2), 0.0]
        scan = caster.scan(truth, rng).xyz
        res = reloc.locate(scan, top_k=10)
        assert res.success, f"place {i}: not localized"
        dt, dr = relative_pose_error(res.pose, truth)
        assert dt < 0.2 and dr < 2.0, f"place {i}: {dt:.3f} m, {dr:.2f}°"
        assert len(res.candidates) == 10 and res.timing_ms["total"] > 0


def test_a_yaw_the_head_misses_is_found_by_the_sweep(sim_world, monkeypatch):
    """The yaw head wrong by 100° at every place (as on a drifted map): the place seeds cannot converge, and the
    sweep's turned seeds of the best places (search.sweep_*) still localize the scan within 0.2 m / 2°; without
    the sweep it is not localized. Its seeds are the place headings' multiples of 30° but those next to a seed the
    query registered there."""
    from dataclasses import replace

    from threedeg.config import Settings
    from threedeg.geometry import wrap_angle, yaw_of
    from threedeg.relocalize import Relocalizer, Trail

    _, _, db, caster = sim_world
    rng = np.random.default_rng(5)
    i = len(db) // 2
    truth = db.poses[i] @ yaw_pose(0.3)
    scan = caster.scan(truth, rng).xyz
    settings = Settings()
    off = replace(settings, search=replace(settings.search, sweep_attempts=0, reach_m=0.0, wide_pool=0))
    on = replace(settings, search=replace(settings.search, reach_m=0.0, wide_pool=0))
    blind, swept = Relocalizer(db, off), Relocalizer(db, on)
    for reloc in (blind, swept):
        original = reloc._yaws
        monkeypatch.setattr(reloc, "_yaws", lambda obs, idx, f=original: (f(obs, idx)[0] + np.radians(100.0), None))
    assert not blind.locate(scan).success
    res = swept.locate(scan)
    assert res.success
    dt, dr = relative_pose_error(res.pose, truth)
    assert dt < 0.2 and dr < 2.0, (dt, dr)
    obs = swept.observe(scan)
    probe = prepare_scan(obs.points, swept.refine_config).probe(swept.search.prescore_points)
    seeds = swept.sweep(swept.rank(obs, probe, 10), probe, Trail())
    assert len(seeds) == 12 * len({h.row for h in seeds}) and {h.rank for h in seeds} <= {0, 1}
    for h in seeds:  # (a place pose's few degrees of roll and pitch move its yaw a little)
        k = float(wrap_angle(yaw_of(h.seed) - yaw_of(db.poses[h.row]))) / np.radians(30.0)
        assert abs(k - round(k)) < 0.05


def test_neighbour_consensus_yaw_locates_and_seeds_within_a_few_degrees(sim_world):
    """With the consensus yaw on (search.yaw_consensus_sigma_m), the candidates' yaw before refinement
    at the true place is within 5° of the truth and the scan is located as without it."""
    from threedeg.config import Settings
    from threedeg.geometry import invert, wrap_angle, yaw_of
    from threedeg.relocalize import Relocalizer

    _, _, db, caster = sim_world
    reloc = Relocalizer(db, Settings().replace(search={"yaw_consensus_sigma_m": 2.0}))
    assert reloc._neighbours is not None
    rng = np.random.default_rng(8)
    checked = 0
    for i in rng.choice(np.arange(2, len(db) - 2), size=4, replace=False):
        truth = db.poses[i] @ yaw_pose(rng.uniform(-np.pi, np.pi))
        scan = caster.scan(truth, rng).xyz
        res = reloc.locate(scan, top_k=10)
        assert res.success, f"place {i}: not localized"
        dt, dr = relative_pose_error(res.pose, truth)
        assert dt < 0.2 and dr < 2.0, f"place {i}: {dt:.3f} m, {dr:.2f}°"
        at_truth = [c for c in res.candidates if c.place == int(db.place_ids[i])]
        if at_truth:
            err = abs(float(wrap_angle(at_truth[0].yaw_rad - yaw_of(invert(db.poses[i]) @ truth))))
            assert np.degrees(err) < 5.0, f"place {i}: yaw before refinement {np.degrees(err):.1f}° off"
            checked += 1
    assert checked >= 2


def test_scan_from_outside_the_map_is_not_localized(sim_world, tmp_path, capsys):
    from threedeg.io import write_points
    from threedeg.relocalize import cmd_locate
    from threedeg.sim import Raycaster, ScanCaster, load_world

    root, seq, _, _ = sim_world
    other = load_world("t-junction", seed=5)  # another world: its scans do not belong to this map
    caster = ScanCaster(Raycaster(other.mesh), seq.lidar)
    rng = np.random.default_rng(0)
    centre = other.mesh.bounds.mean(axis=0)
    pose = yaw_pose(0.3, (centre[0], centre[1], other.mesh.bounds[0][2] + 1.0))
    scan = caster.scan(pose, rng)
    assert len(scan) > 1000
    write_points(tmp_path / "outside.pcd", scan)
    code = cmd_locate(tmp_path / "outside.pcd", root / "db", top_k=10, json_out=True)
    import json

    out = json.loads(capsys.readouterr().out)
    assert code == 1 and out["success"] is False and out["pose"] is None
    assert len(out["candidates"]) == 10
    # A scan nothing explains costs a bounded number of registrations, however many seeds the pool holds.
    from threedeg.config import SearchConfig
    from threedeg.database import PlaceDatabase
    from threedeg.relocalize import Relocalizer

    res = Relocalizer(PlaceDatabase.load(root / "db")).locate(scan.xyz, top_k=10)
    cfg = SearchConfig()
    assert not res.success and 0 < res.attempts <= (cfg.max_attempts + cfg.reach_attempts + cfg.sweep_attempts
                                                    + cfg.wide_attempts)


def test_locate_json_matches_the_contract(sim_world, tmp_path, capsys):
    import json

    from threedeg.io import write_points
    from threedeg.relocalize import cmd_locate

    root, seq, db, caster = sim_world
    truth = db.poses[len(db) // 2]
    write_points(tmp_path / "scan.pcd", caster.scan(truth, np.random.default_rng(1)))
    code = cmd_locate(tmp_path / "scan.pcd", root / "db", top_k=5, json_out=True)
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    contract = {"success", "pose", "translation", "quaternion_xyzw", "yaw_deg", "place", "fitness", "rmse",
                "candidates", "classes", "timing_ms"}
    assert contract <= set(out) and set(out) - contract <= {"reason", "confidence", "margin"}
    assert out["reason"] is None
    pose = np.array(out["pose"])
    assert pose.shape == (4, 4) and np.allclose(pose[3], [0, 0, 0, 1])
    assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.2
    assert np.allclose(out["translation"], pose[:3, 3], atol=1e-5)
    assert set(out["timing_ms"]) == {"total", "descriptor", "search", "refine"}
    assert [set(c) for c in out["candidates"]] == [{"place", "distance", "yaw_deg", "fitness"}] * 5
    assert set(out["classes"]) == {"straight", "junction", "turn"}
    assert 0 <= out["place"] < len(seq.map_trajectory)


@pytest.mark.parametrize("kind", ["nan", "far", "near"])
def test_bad_scans_exit_2_with_one_line(sim_world, tmp_path, kind):
    import subprocess
    import sys

    root = sim_world[0]
    pts = {"nan": np.full((500, 3), np.nan, np.float32),
           "far": np.random.default_rng(0).uniform(200, 300, (500, 3)).astype(np.float32),  # beyond 100 m
           "near": np.random.default_rng(0).uniform(-0.1, 0.1, (500, 3)).astype(np.float32)}[kind]
    np.save(tmp_path / "bad.npy", pts)
    p = subprocess.run([sys.executable, "-m", "threedeg.cli", "locate", "--db", str(root / "db"),
                        str(tmp_path / "bad.npy")], capture_output=True, text=True)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.npy" in lines[0] and "Traceback" not in p.stderr


# ------------------------------------------------------------------------------------------------------
# Degeneracy: a featureless straight corridor constrains nothing along its axis.

CORRIDOR_LO, CORRIDOR_HI = np.array([0.0, -2.0, -1.5]), np.array([200.0, 2.0, 1.5])


def box_walls(lo, hi, step=0.12):
    """Points on a grid over the four long faces of an axis-aligned box (floor, ceiling, two walls)."""
    xs = np.arange(lo[0], hi[0], step)
    ys = np.arange(lo[1], hi[1] + 1e-9, step)
    zs = np.arange(lo[2], hi[2] + 1e-9, step)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    X2, Z = np.meshgrid(xs, zs, indexing="ij")
    faces = [np.c_[X.ravel(), Y.ravel(), np.full(X.size, z)] for z in (lo[2], hi[2])]
    faces += [np.c_[X2.ravel(), np.full(X2.size, y), Z.ravel()] for y in (lo[1], hi[1])]
    return np.concatenate(faces).astype(np.float32)


@pytest.fixture(scope="module")
def straight_corridor():
    from box_lidar import box_scan

    from threedeg.database import PlaceDatabase
    from threedeg.io.trajectory import Trajectory

    lidar = resolve_lidar("vlp16")
    xs = np.arange(20.0, 181.0, 2.0)
    traj = Trajectory(np.stack([yaw_pose(0.0, (x, 0.0, 0.0)) for x in xs]), xs.copy())
    db = PlaceDatabase.build(box_walls(CORRIDOR_LO, CORRIDOR_HI), traj, None, lidar=lidar)
    # The live scan: the same box, but open-ended as far as the sensor can see (no end wall in range).
    far = np.array([1000.0, 0.0, 0.0])
    far_lo, far_hi = CORRIDOR_LO - far, CORRIDOR_HI + far

    def scan(pose):
        return box_scan(lidar, pose, lo=far_lo, hi=far_hi).xyz

    return db, scan


def test_verification_measures_degeneracy(straight_corridor, hand_world):
    db, scan = straight_corridor
    truth = yaw_pose(0.2, (100.3, 0.4, 0.0))
    cloud = prepare_scan(scan(truth))
    slid = truth.copy()
    slid[0, 3] += 3.0  # 3 m along the axis: fits exactly as well
    for pose in (truth, slid):
        v = verify(db.prepared_map, cloud, pose)
        assert v.fitness > 0.95 and v.rmse < 0.05, v  # fitness alone would accept both
        assert not v.accepted and v.reason == "degenerate" and v.lambda_min < 0.01, v
        assert abs(v.weak_axis[0]) > 0.99, v  # the weak direction is the corridor's axis
    # A junction constrains every direction.
    prepared, sensor = hand_world
    jn = verify(prepared, prepare_scan(sensor.submap(yaw_pose(0.0, (40.0, 0.0, 0.0)))), yaw_pose(0.0, (40.0, 0.0, 0.0)))
    assert jn.accepted and jn.lambda_min > 0.05 and jn.reason == "", jn


def test_a_weak_axis_that_the_surfaces_still_pin_is_kept(straight_corridor, hand_world):
    """Under the λ bound, a pose is kept when sliding it 1 m along its weak axis loses the fit: the rough walls
    of a straight drift pin it (held to a bound it fails here on purpose), a featureless box corridor does not."""
    from dataclasses import replace

    from threedeg.refine import VerificationConfig

    strict = VerificationConfig(min_fitness=0.8, max_rmse_m=0.1, min_lambda=0.5)  # every pose is "weak" here
    prepared, sensor = hand_world
    truth = yaw_pose(0.1, (20.0, 0.2, 0.2))
    rough = prepare_scan(sensor.submap(truth))
    kept = verify(prepared, rough, truth, strict)
    assert kept.accepted and kept.lambda_min < 0.5, kept
    alone = verify(prepared, rough, truth, replace(strict, slide_m=0.0))
    assert not alone.accepted and alone.reason == "degenerate", alone
    db, scan = straight_corridor
    box = yaw_pose(0.2, (100.3, 0.4, 0.0))
    v = verify(db.prepared_map, prepare_scan(scan(box)), box, strict)
    assert not v.accepted and v.reason == "degenerate", v


def test_featureless_corridor_is_not_localized(straight_corridor):
    from threedeg.relocalize import Relocalizer, format_result

    db, scan = straight_corridor
    reloc = Relocalizer(db)
    for x, y, yaw in ((100.3, 0.4, 0.2), (57.9, -0.5, 2.8)):
        truth = yaw_pose(yaw, (x, y, 0.0))
        res = reloc.locate(scan(truth), top_k=10)
        if res.success:  # it cannot be right along the axis; if it answers, it must be within 0.5 m
            dt, _ = relative_pose_error(res.pose, truth)
            assert dt < 0.5, f"accepted a pose {dt:.2f} m off in a featureless corridor"
        else:
            assert res.reason == "degenerate", res.reason
            # the rejected pose fitted: without the degeneracy test it would have been accepted
            assert res.rejected.fitness > 0.93 and res.rejected.lambda_min < 0.05
            assert "degenerate" in format_result(res)
            assert res.to_json()["success"] is False and res.to_json()["pose"] is None


# ------------------------------------------------------------------------------------------------------
# Aliasing: a map that repeats itself fits a scan at two places.

@pytest.fixture(scope="module")
def twin_tunnels():
    """The hand-built tunnel system twice, 300 m apart (identical surfaces), and its one-copy map."""
    from threedeg.database import PlaceDatabase
    from threedeg.io.trajectory import Trajectory

    lidar = resolve_lidar("vlp16")
    pts = rough_tunnels(SEGMENTS, spacing=0.1, seed=0)
    xs = np.arange(2.0, 41.0, 2.0)

    def db_of(copies):
        offsets = [np.array([300.0 * c, 0.0, 0.0]) for c in range(copies)]
        poses = np.stack([yaw_pose(0.0, (x, 0.0, 0.0)) @ yaw_pose(0.0, o) for o in offsets for x in xs])
        traj = Trajectory(poses, np.arange(len(poses), dtype=float))
        return PlaceDatabase.build(np.concatenate([pts + o.astype(np.float32) for o in offsets]), traj, None,
                                   lidar=lidar)

    sensor = MapPartitioner(rough_tunnels(SEGMENTS, spacing=0.05, seed=1), lidar)
    return db_of(1), db_of(2), sensor


def test_a_scan_that_fits_two_places_is_ambiguous(twin_tunnels):
    from threedeg.config import Settings
    from threedeg.relocalize import Relocalizer, format_result

    single, twin, sensor = twin_tunnels
    for x, yaw in ((30.0, 0.4), (35.0, -2.0), (20.0, 1.0)):
        truth = yaw_pose(yaw, (x, 0.3, 0.2))
        scan = sensor.submap(truth)
        res = Relocalizer(twin).locate(scan, top_k=10)
        assert not res.success and res.reason == "ambiguous", format_result(res)
        assert res.pose is None and res.rival_pose is not None and "ambiguous" in format_result(res)
        # without the rival search the engine answers with one of the two copies, 0 or 300 m off
        blind = Relocalizer(twin, Settings().replace(rivals={"attempts": 0})).locate(scan, top_k=10)
        assert blind.success
        dt, _ = relative_pose_error(blind.pose, truth)
        assert min(dt, abs(dt - 300.0)) < 0.1, dt
        # the same scan in the map with one copy is located
        one = Relocalizer(single).locate(scan, top_k=10)
        assert one.success, format_result(one)
        dt, dr = relative_pose_error(one.pose, truth)
        assert dt < 0.1 and dr < 1.0, (dt, dr)


def test_a_drift_that_repeats_beside_the_mapped_one_is_found_by_the_shift_search():
    """Two identical parallel drifts 10 m apart and places along one only, as a room-and-pillar map repeats one
    pillar period beside where the descriptor ranks: a scan in the other drift fits both and no place of its own
    drift is a candidate. The shifted seeds find the twin pose, so the answer is not the wrong drift."""
    from threedeg.config import Settings
    from threedeg.database import PlaceDatabase
    from threedeg.io.trajectory import Trajectory
    from threedeg.relocalize import Relocalizer, format_result

    lidar = resolve_lidar("vlp16")
    here, beside = [((0, 0, 0), (40, 0, 0))], [((0, 10, 0), (40, 10, 0))]
    pts = np.concatenate([rough_tunnels(here, seed=0), rough_tunnels(beside, seed=2)])
    poses = np.stack([yaw_pose(0.0, (x, 0.0, 0.0)) for x in np.arange(2.0, 39.0, 2.0)])
    db = PlaceDatabase.build(pts, Trajectory(poses, np.arange(len(poses), dtype=float)), None, lidar=lidar)
    sensor = MapPartitioner(rough_tunnels(beside, spacing=0.05, seed=1), lidar)
    for x, yaw in ((20.0, 0.3), (26.0, -0.5)):
        truth = yaw_pose(yaw, (x, 10.3, 0.2))
        scan = sensor.submap(truth)
        res = Relocalizer(db).locate(scan, top_k=10)
        assert not res.success and res.reason in ("ambiguous", "uncertain"), format_result(res)
        # without the shifted seeds the engine answers with the mapped drift: the wrong pose, 10 m off
        blind = Relocalizer(db, Settings().replace(rivals={"shift_attempts": 0})).locate(scan, top_k=10)
        assert blind.success, format_result(blind)
        dt, _ = relative_pose_error(blind.pose, truth)
        assert abs(dt - 10.0) < 0.5, dt


def test_a_rejected_pose_that_fits_as_well_makes_the_answer_ambiguous():
    """The gate (min_fitness) is about quality; the ambiguity test compares fits: a far pose rejected at
    0.917 against an accepted 0.953 is a rival (the straight-corridor false accept of bench_aliasing.py)."""
    from threedeg.config import RivalConfig
    from threedeg.refine import RefineOutcome, Verification
    from threedeg.relocalize import Attempt, Hypothesis, Trail, decide

    def attempt(pose, verification, accepted):
        h = Hypothesis(row=0, rank=0, distance=0.119, seed=pose, prescore=0.9, priority=0.9)
        return Attempt(h, RefineOutcome(pose, True, verification, 9), accepted)

    cfg = RivalConfig()
    accepted = attempt(yaw_pose(np.pi, (286.0, 0.0, 0.0)), Verification(0.953, 0.02, True), True)
    near_miss = attempt(yaw_pose(0.0, (14.0, 0.0, 0.0)), Verification(0.917, 0.02, False, reason="low-fitness"),
                        False)
    poor = attempt(yaw_pose(0.0, (150.0, 0.0, 0.0)), Verification(0.85, 0.03, False, reason="low-fitness"), False)
    trail = Trail(attempts=[accepted, poor])
    decision = decide(trail, cfg)
    assert decision.accepted is accepted and decision.rival is None  # 0.85 < 0.95 × 0.953: not a rival
    trail.attempts.append(near_miss)
    decision = decide(trail, cfg)
    assert decision.accepted is accepted and decision.rival is near_miss and decision.reason == "ambiguous"


def _with_random_q(db_path, seed: int):
    """(the database, the same with random unit q for every place): a descriptor that does not carry to a map."""
    from threedeg.database import PlaceDatabase

    db = PlaceDatabase.load(db_path)
    q = np.random.default_rng(seed).normal(size=db.q.shape).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return db, PlaceDatabase(db.poses, db.place_ids, q, db.w, db.classes, db.map_points, db.lidar, db.model,
                             db.model_dir, db.meta, db.config, db.floor_heights, db.calibration)


def test_coarse_steps_put_the_right_seed_first_when_the_descriptor_misleads(tiny_world):
    """A descriptor that does not carry to a map (here: random q for every place) ranks the right place
    anywhere, and a tunnel is "near the map" from anywhere in it: the pre-score cannot sort the seeds. A few
    coarse VGICP steps from each seed can: the right place comes first, moved nearer the truth, and two
    registrations are enough to localize."""
    from threedeg.config import Settings
    from threedeg.geometry import pose_error
    from threedeg.io import read_points
    from threedeg.relocalize import Relocalizer

    seq, db_path = tiny_world
    _, blind = _with_random_q(db_path, seed=0)
    reloc = Relocalizer(blind, Settings().replace(search={"max_attempts": 2, "coarse_after": 1, "reach_m": 0.0}))
    first_right = localized = 0
    for path, truth in zip(seq.scan_paths, seq.scan_poses.poses):
        obs = reloc.observe(read_points(path).xyz)
        scan = prepare_scan(obs.points, reloc.refine_config)
        hyps = reloc.rank(obs, scan.probe(reloc.search.prescore_points), 10).hypotheses
        ordered = reloc.coarse_order(scan, hyps)
        dt, dr = pose_error(ordered[0].seed, truth)
        first_right += bool(dt < 1.0 and dr < 5.0)  # moved by the coarse steps to within a metre
        res = reloc.locate_observation(obs)
        localized += bool(res.success and pose_error(res.pose, truth)[0] < 0.2)
    n = len(seq.scan_paths)
    assert first_right >= n - 1, (first_right, n)
    assert localized >= n - 1, (localized, n)


def test_places_beyond_the_pool_are_searched_when_the_pool_fails(tiny_world):
    """A descriptor that does not carry ranks the right place anywhere, beyond the pool too: when no seed of the
    pool (here 5 places) verifies, the next places in q are seeded, coarse-ordered and registered."""
    from threedeg.config import Settings
    from threedeg.geometry import pose_error
    from threedeg.io import read_points
    from threedeg.relocalize import Relocalizer

    seq, db_path = tiny_world
    db, blind = _with_random_q(db_path, seed=1)
    narrow = {"candidate_pool": 5, "max_attempts": 2, "reach_m": 0.0, "wide_attempts": 3}
    found = {}
    for wide in (len(db), 0):
        reloc = Relocalizer(blind, Settings().replace(search={**narrow, "wide_pool": wide}))
        found[wide] = sum(bool(r.success and pose_error(r.pose, truth)[0] < 0.2)
                          for r, truth in ((reloc.locate(read_points(p).xyz), t)
                                           for p, t in zip(seq.scan_paths, seq.scan_poses.poses)))
    n = len(seq.scan_paths)
    assert found[len(db)] >= n - 1, found
    assert found[0] < found[len(db)], found  # the pool alone misses some


def test_a_seed_off_across_the_drift_is_moved_back_by_the_shifted_pre_score(tiny_world):
    """A place's seed lies as far from the scan as the scan from the place. Put 1.5 m across the drift from the
    scan's true pose, a seed overlaps the map less than there; the shifted pre-score (search.prescore_shift_*,
    a 1.5 m grid) moves it back to within the grid's half diagonal (1.06 m) of the truth; a tunnel overlaps
    itself along its axis, so the best shift may also lie along it."""
    from threedeg.database import PlaceDatabase
    from threedeg.io import read_points
    from threedeg.relocalize import Relocalizer

    seq, db_path = tiny_world
    reloc = Relocalizer(PlaceDatabase.load(db_path))
    map_xy = seq.map_trajectory.poses[:, :2, 3]
    back = 0
    for path, truth in zip(seq.scan_paths, seq.scan_poses.poses):
        obs = reloc.observe(read_points(path).xyz)
        probe = prepare_scan(obs.points, reloc.refine_config).probe(reloc.search.prescore_points)
        k = int(np.argmin(np.linalg.norm(map_xy - truth[:2, 3], axis=1)))
        along = map_xy[min(k + 1, len(map_xy) - 1)] - map_xy[max(k - 1, 0)]
        across = np.array([-along[1], along[0]]) / np.linalg.norm(along)
        seed = truth.copy()
        seed[:2, 3] += 1.5 * across
        moved = reloc._shifted_seeds(probe, seed[None])[0]
        back += bool(np.linalg.norm(moved[:2, 3] - truth[:2, 3]) < 1.1)
    assert back >= len(seq.scan_paths) - 1, back
