"""`threedeg import`: real bags → sequence folders, through the CLI; bad input is one line and exit 2."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from box_lidar import BOX_HI, BOX_LO, box_scan, corridor_drive, pose_at_time
from typer.testing import CliRunner

from threedeg.cli import app
from threedeg.geometry import invert, yaw_pose
from threedeg.io.bag_writer import BagWriter, odometry_message, pointcloud2_message, write_bag
from threedeg.io.sequence import Sequence
from threedeg.io.topology_labels import derive_labels
from threedeg.lidar import PRESETS

VLP16 = PRESETS["vlp16"]
N = 8
COLS = 450


def _T_body_lidar():
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, 0.5]
    return T


@pytest.fixture(scope="module")
def drive():
    times, poses = corridor_drive(N)
    scans = [box_scan(VLP16, T, columns=COLS, seed=i) for i, T in enumerate(poses)]
    pose_t = np.arange(times[0] - 0.031, times[-1] + 0.1, 0.05)
    return scans, times, poses, pose_t, pose_at_time(pose_t) @ invert(_T_body_lidar())[None]


def _write(path, drive, fmt, **kw):
    scans, times, _, pose_t, body = drive
    return write_bag(path, scans, times, pose_t, body, fmt=fmt, T_body_lidar=_T_body_lidar(), **kw)


def _run(*args):
    result = CliRunner().invoke(app, ["import", *map(str, args)])
    return result.exit_code, result.stdout, result.stderr


def _box_face_distance(points):
    d = np.minimum(np.abs(points - BOX_LO), np.abs(points - BOX_HI))
    return d.min(axis=1)


@pytest.mark.parametrize("fmt,pose_args", [("ros1", ["--pose-topic", "/odom"]),
                                           ("sqlite3", []),
                                           ("mcap", ["--pose-topic", "/tf:map:lidar"])])
def test_import_bag_round_trip(tmp_path, drive, fmt, pose_args):
    scans, times, poses, *_ = drive
    bag = _write(tmp_path / ("in.bag" if fmt == "ros1" else "in"), drive, fmt)
    out = tmp_path / "seq"
    code, stdout, stderr = _run(bag, "--out", out, "--lidar-topic", "/points", *pose_args)
    assert code == 0, stderr
    assert "imported 8 scans" in stdout
    seq = Sequence.open(out, need_map=True, need_poses=True)
    assert len(seq) == N and seq.labels is not None and len(seq.labels) == N
    for want, got in zip(scans, seq.scans()):
        np.testing.assert_array_equal(got.xyz, want.xyz)
        np.testing.assert_array_equal(got.fields["ring"], want.fields["ring"])
    np.testing.assert_allclose(seq.scan_poses.poses, poses, atol=1e-6)
    np.testing.assert_allclose(seq.scan_poses.timestamps, times, atol=1e-6)
    # The accumulated map lies on the corridor's faces (voxel centroids: within 0.1 m).
    assert len(seq.map) > 1000
    assert np.percentile(_box_face_distance(seq.map.xyz), 99) < 0.1
    # Map trajectory: one pose per metre of travel (the drive covers 0.7 m: just the first).
    assert len(seq.map_trajectory) >= 1
    meta = json.loads((out / "meta.json").read_text())
    assert meta["lidar"]["name"] == "vlp16" and meta["lidar"]["beams"] == 16 and meta["lidar_source"] == "detected"
    assert meta["source"]["lidar_topic"] == "/points"
    assert not list(tmp_path.glob(".seq.importing-*"))


def test_import_with_map_labels_and_lidar(tmp_path, drive):
    from threedeg.io.pointcloud import PointCloud, write_points

    bag = _write(tmp_path / "in.bag", drive, "ros1")
    map_path = tmp_path / "given.pcd"
    write_points(map_path, PointCloud(np.random.default_rng(0).random((300, 3))))
    labels = tmp_path / "labels.csv"
    labels.write_text("scan,label\n" + "".join(f"{i},{'turn' if i == 3 else 'straight'}\n" for i in range(N)))
    out = tmp_path / "seq"
    code, _, stderr = _run(bag, "--out", out, "--map", map_path, "--labels", labels, "--lidar", "hdl64e")
    assert code == 0, stderr
    seq = Sequence.open(out)
    assert len(seq.map) == 300 and seq.labels[3] == "turn" and seq.labels.count("straight") == N - 1
    assert seq.lidar.name == "hdl64e"  # given wins over detected


def test_missing_topic_exit_2_lists_topics(tmp_path, drive):
    bag = _write(tmp_path / "in.bag", drive, "ros1")
    code, _, stderr = _run(bag, "--out", tmp_path / "seq", "--lidar-topic", "/velodyne_points")
    assert code == 2
    assert stderr.count("\n") == 1 and "Traceback" not in stderr
    assert "no LiDAR topic '/velodyne_points'" in stderr and "/points [sensor_msgs/msg/PointCloud2]" in stderr
    assert not (tmp_path / "seq").exists()


def test_pointcloud2_without_xyz_exit_2(tmp_path, drive):
    scans, times, _, pose_t, body = drive
    bag = tmp_path / "noxyz"
    with BagWriter(bag, "mcap") as w:
        PointField = w.ts.types["sensor_msgs/msg/PointField"]
        for t, T in zip(pose_t, body):
            w.write("/odom", odometry_message(w.ts, T, t, "map", "base_link", "mcap"), t)
        for t, s in zip(times, scans):
            msg = pointcloud2_message(w.ts, s, t, "lidar", "mcap")
            renamed = [PointField(name={"x": "u", "y": "v", "z": "w"}.get(f.name, f.name), offset=f.offset,
                                  datatype=f.datatype, count=f.count) for f in msg.fields]
            w.write("/points", dataclasses.replace(msg, fields=renamed), t)
    code, _, stderr = _run(bag, "--out", tmp_path / "seq", "--lidar", "vlp16")
    assert code == 2 and stderr.count("\n") == 1
    assert "PointCloud2 has no x/y/z field (fields: u, v, w, intensity, ring, time)" in stderr
    assert not (tmp_path / "seq").exists() and not list(tmp_path.glob(".seq.*"))


def test_poses_not_covering_scans_exit_2(tmp_path, drive):
    scans, times, _, pose_t, body = drive
    half = pose_t < times[N // 2]
    bag = write_bag(tmp_path / "short.bag", scans, times, pose_t[half], body[half], tf=False)
    code, _, stderr = _run(bag, "--out", tmp_path / "seq")
    assert code == 2 and stderr.count("\n") == 1
    assert "short.bag: /odom: poses cover" in stderr and "scans outside" in stderr
    assert not (tmp_path / "seq").exists()


def test_out_not_empty_refused(tmp_path, drive):
    bag = _write(tmp_path / "in.bag", drive, "ros1")
    (tmp_path / "seq").mkdir()
    (tmp_path / "seq" / "keep.txt").write_text("mine")
    code, _, stderr = _run(bag, "--out", tmp_path / "seq")
    assert code == 2 and "not an empty folder" in stderr
    assert (tmp_path / "seq" / "keep.txt").read_text() == "mine"


def test_import_kitti_folder(tmp_path):
    """KITTI odometry: camera-frame poses.txt + calib Tr → velodyne-frame poses in scans.tum."""
    from threedeg.io.pointcloud import write_points
    from threedeg.io.trajectory import write_kitti

    root = tmp_path / "08"
    (root / "velodyne").mkdir(parents=True)
    _, velo_poses = corridor_drive(4)
    for i, T in enumerate(velo_poses):
        write_points(root / "velodyne" / f"{i:06d}.bin", box_scan(PRESETS["hdl64e"], T, columns=300))
    Tr = np.array([[0, -1, 0, 0.0], [0, 0, -1, -0.08], [1, 0, 0, -0.27], [0, 0, 0, 1.0]])  # KITTI-like
    cam = Tr[None] @ velo_poses @ invert(Tr)[None]  # T_c0_ci = Tr · T_v0_vi · Tr⁻¹
    write_kitti(root / "poses.txt", cam)
    (root / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " +
                                    " ".join(f"{v:.12g}" for v in Tr[:3].reshape(-1)) + "\n")
    code, _, stderr = _run(root, "--out", tmp_path / "seq")
    assert code == 0, stderr
    seq = Sequence.open(tmp_path / "seq", need_poses=True)
    np.testing.assert_allclose(seq.scan_poses.poses, velo_poses, atol=1e-6)
    assert seq.lidar.name == "hdl64e" and len(seq) == 4


def test_topology_labels_crossing_and_turn():
    """A drive east along y = 0, a left turn north at x = 30, back west along y = 20, then south down
    x = 10 across the first leg: the crossing at (10, 0) is a junction, the corners are turns."""
    legs = [((0, 0), (30, 0)), ((30, 0), (30, 20)), ((30, 20), (10, 20)), ((10, 20), (10, -15))]
    pts = []
    for (a, b) in legs:
        a, b = np.array(a, float), np.array(b, float)
        k = int(np.linalg.norm(b - a) / 0.5)
        pts.extend(a + (b - a) * f for f in np.arange(k) / k)
    pts = np.array(pts)
    poses = np.stack([yaw_pose(0.0, (x, y, 0.0)) for x, y in pts])
    labels = np.array(derive_labels(poses))

    def at(x, y):
        return int(np.argmin(np.linalg.norm(pts - (x, y), axis=1)))

    assert labels[at(10, 0)] == "junction"  # first pass, east-bound, over the later crossing
    crossing_second = np.flatnonzero((np.abs(pts[:, 0] - 10) < 0.1) & (np.abs(pts[:, 1]) < 0.3))
    assert set(labels[crossing_second]) == {"junction"}
    assert labels[at(30, 0)] == "turn" and labels[at(30, 20)] == "turn" and labels[at(10, 20)] == "turn"
    assert labels[at(20, 0)] == "straight" and labels[at(30, 10)] == "straight" and labels[at(10, -10)] == "straight"
    # Driving the same corridor back (a U-turn at the far end) is not a junction.
    back = np.r_[np.linspace(0, 30, 61), np.linspace(30, 0, 61)[1:]]
    there_and_back = np.stack([yaw_pose(0.0, (x, 0.05 * (i > 60), 0.0)) for i, x in enumerate(back)])
    assert "junction" not in derive_labels(there_and_back)


def test_run_streams_a_bag_and_refuses_another_lidar(tmp_path, drive):
    """`threedeg run --db DB BAG --lidar-topic T`: one JSON line per PointCloud2 message, with its stamp;
    a database built for another LiDAR is refused from the bag's detected sensor (exit 2, one line)."""
    from threedeg.pipeline import build_database

    _, times, *_ = drive
    bag = _write(tmp_path / "in", drive, "mcap")
    code, _, stderr = _run(bag, "--out", tmp_path / "seq", "--lidar-topic", "/points")
    assert code == 0, stderr
    seq = Sequence.open(tmp_path / "seq")
    for name, lidar in (("db", seq.lidar), ("db64", PRESETS["hdl64e"])):
        build_database(seq.map.xyz, seq.map_trajectory, lidar=lidar).save(tmp_path / name)
    runner = CliRunner()
    out = tmp_path / "run.jsonl"
    res = runner.invoke(app, ["run", str(bag), "--db", str(tmp_path / "db"), "--lidar-topic", "/points",
                              "--trigger", "always", "--out", str(out)])
    assert res.exit_code in (0, 1), res.stderr
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["scan"] for r in records] == list(range(N))
    np.testing.assert_allclose([r["timestamp"] for r in records], times, atol=1e-6)
    assert all(r["triggered"] for r in records)
    res = runner.invoke(app, ["run", str(bag), "--db", str(tmp_path / "db64"), "--lidar-topic", "/points"])
    assert res.exit_code == 2 and res.stderr.count("\n") == 1
    assert "hdl64e" in res.stderr and "vlp16" in res.stderr


def test_import_without_tf_says_extrinsic_missing(tmp_path, drive):
    """Odometry of base_link with no TF to the LiDAR: imported as the LiDAR's poses, with a note on stderr."""
    _, _, poses, *_ = drive
    bag = _write(tmp_path / "notf.bag", drive, "ros1", tf=False)
    code, _, stderr = _run(bag, "--out", tmp_path / "seq")
    assert code == 0 and "note: none: no TF links base_link to the LiDAR frame lidar" in stderr
    seq = Sequence.open(tmp_path / "seq")
    np.testing.assert_allclose(seq.scan_poses.poses, poses @ invert(_T_body_lidar())[None], atol=1e-6)
