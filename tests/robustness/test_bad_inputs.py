"""Inputs that are not what they claim: FIFOs and devices instead of files, trajectories too long or not
made of rotations, a trajectory outside its map, a map of a few points, a database too large to build, a
sensor other than the database's, damaged bags. Each is one line on stderr and exit 2, never a hang."""

from __future__ import annotations

import json
import os
import random
import shutil
import struct
import threading
import time
import zlib
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from robust_cli import assert_refused, cli

from threedeg.geometry import yaw_pose
from threedeg.io import read_points, read_trajectory, write_points, write_tum
from threedeg.io.trajectory import MAX_POSES


@contextmanager
def fifo(path: Path):
    """A FIFO at ``path``. Should a reader open it after all, a writer comes after 20 s and closes at once,
    so that the reader sees an empty file and the test fails instead of hanging."""
    os.mkfifo(path)
    done = threading.Event()

    def release():
        if not done.wait(20):
            try:
                os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass  # nobody is reading: nothing to release

    t = threading.Thread(target=release, daemon=True)
    t.start()
    try:
        yield path
    finally:
        done.set()
        t.join()


def _build(world, out, map_path=None, trajectory=None, *extra):
    return cli("build-db", "--map", map_path or world / "map.pcd",
               "--trajectory", trajectory or world / "map_trajectory.tum", "--out", out, *extra)


# ---------------------------------------------------------------- regular files only
def test_fifo_as_scan_map_trajectory_or_lidar_file(world, db, tmp_path):
    out = tmp_path / "out"
    with fifo(tmp_path / "scan.pcd") as f:
        assert_refused(cli("locate", f, "--db", db), "scan.pcd", "not a regular file", "FIFO")
    with fifo(tmp_path / "map.pcd") as f:
        assert_refused(_build(world, out, map_path=f), "map.pcd", "not a regular file", out=out)
    with fifo(tmp_path / "traj.tum") as f:
        assert_refused(_build(world, out, trajectory=f), "traj.tum", "not a regular file", out=out)
    with fifo(tmp_path / "sensor.json") as f:
        assert_refused(_build(world, out, None, None, "--lidar", f), "sensor.json", "not a regular file", out=out)


def test_a_link_to_dev_zero_is_not_read(world, db, tmp_path):
    """A symlink is followed; what it points to must be a regular file (/dev/zero would be read forever)."""
    out = tmp_path / "out"
    for name in ("zero.pcd", "zero.tum", "zero.json"):
        (tmp_path / name).symlink_to("/dev/zero")
    t0 = time.perf_counter()
    assert_refused(cli("locate", tmp_path / "zero.pcd", "--db", db), "zero.pcd", "character device")
    assert_refused(_build(world, out, trajectory=tmp_path / "zero.tum"), "zero.tum", "character device", out=out)
    assert_refused(_build(world, out, None, None, "--lidar", tmp_path / "zero.json"), "zero.json",
                   "character device", out=out)
    assert time.perf_counter() - t0 < 60


def test_a_folder_as_trajectory(world, tmp_path):
    (tmp_path / "traj.tum").mkdir()
    assert_refused(_build(world, tmp_path / "out", trajectory=tmp_path / "traj.tum"), "traj.tum", "a folder")


@pytest.fixture
def seq_copy(world, tmp_path) -> Path:
    return Path(shutil.copytree(world, tmp_path / "seq"))


@pytest.mark.parametrize("meta,words", [
    ({"lidar": "vlp16"}, ["'lidar' must be a LiDAR object", "not str"]),
    ({"lidar": [16, -15, 15]}, ["'lidar' must be a LiDAR object"]),
    (["lidar"], ["expected a JSON object"]),
    ("lidar", ["expected a JSON object"]),
])
def test_sequence_meta_of_the_wrong_shape(seq_copy, db, meta, words):
    (seq_copy / "meta.json").write_text(json.dumps(meta))
    assert_refused(cli("run", seq_copy, "--db", db, "--trigger", "always"), "meta.json", *words)


def test_sequence_labels_and_meta_not_regular(seq_copy, db):
    (seq_copy / "labels.csv").unlink()
    with fifo(seq_copy / "labels.csv"):
        assert_refused(cli("evaluate", seq_copy, "--db", db), "labels.csv", "not a regular file")
    (seq_copy / "labels.csv").unlink()
    (seq_copy / "meta.json").unlink()
    (seq_copy / "meta.json").symlink_to("/dev/zero")
    assert_refused(cli("run", seq_copy, "--db", db, "--trigger", "always"), "meta.json", "not a regular file")


# ---------------------------------------------------------------- trajectories: size and rotations
def test_a_trajectory_of_more_than_ten_million_poses_is_refused_before_parsing(world, tmp_path):
    path = tmp_path / "long.txt"
    with open(path, "wb") as f:
        f.write(b"0 0 0\n" * (MAX_POSES + 1))
    t0 = time.perf_counter()
    assert_refused(_build(world, tmp_path / "out", trajectory=path), "long.txt", "10,000,001 lines",
                   "10,000,000 poses", out=tmp_path / "out")
    assert time.perf_counter() - t0 < 30  # counted, not parsed (parsing took minutes)


def _kitti_line(R, t=(0.0, 0.0, 0.0), fmt="{:.9g}"):
    M = np.hstack([np.asarray(R, float), np.asarray(t, float)[:, None]])
    return " ".join(fmt.format(v) for v in M.reshape(-1)) + "\n"


@pytest.mark.parametrize("R,words", [
    (np.diag([1.0, 1.0, -1.0]), ["k.txt:2", "reflection", "determinant -1"]),
    (np.diag([2.0, 1.0, 1.0]), ["k.txt:2", "not a rotation", "RᵀR"]),
    (np.zeros((3, 3)), ["k.txt:2", "not a rotation"]),
])
def test_kitti_rows_that_are_not_rotations(world, tmp_path, R, words):
    path = tmp_path / "k.txt"
    path.write_text(_kitti_line(np.eye(3)) + _kitti_line(R, (1, 0, 0)))
    assert_refused(_build(world, tmp_path / "out", trajectory=path), *words)


def test_kitti_rotations_written_with_few_digits_are_accepted(tmp_path):
    R = yaw_pose(0.5)[:3, :3] @ np.array([[1, 0, 0], [0, np.cos(0.1), -np.sin(0.1)], [0, np.sin(0.1), np.cos(0.1)]])
    path = tmp_path / "k.txt"
    path.write_text(_kitti_line(R, fmt="{:.3f}") * 3)
    T = read_trajectory(path).poses
    assert np.allclose(T[0, :3, :3].T @ T[0, :3, :3], np.eye(3), atol=1e-9)
    assert np.allclose(T[0, :3, :3], R, atol=2e-3)


@pytest.mark.parametrize("scale,words", [(1e200, ["q.tum:3", "not a unit quaternion"]),
                                         (1.5, ["q.tum:3", "length 1.5"]),
                                         (0.9, ["q.tum:3", "length 0.9"])])
def test_quaternions_far_from_unit_length(world, tmp_path, scale, words):
    q = np.array([0.0, 0.0, np.sin(0.2), np.cos(0.2)])
    rows = [[i, i, 0.0, 0.0, *(q * (scale if i == 1 else 1.0))] for i in range(3)]
    lines = ["# t x y z qx qy qz qw"] + [" ".join(repr(float(v)) for v in row) for row in rows]
    (tmp_path / "q.tum").write_text("\n".join(lines) + "\n")
    assert_refused(_build(world, tmp_path / "out", trajectory=tmp_path / "q.tum"), *words)


def test_quaternions_nearly_unit_are_normalised(tmp_path):
    q = np.array([0.0, 0.0, np.sin(0.2), np.cos(0.2)]) * 1.005
    (tmp_path / "q.tum").write_text(" ".join(repr(float(v)) for v in [0, 1, 2, 3, *q]) + "\n")
    T = read_trajectory(tmp_path / "q.tum").poses[0]
    assert np.allclose(T[:3, :3], yaw_pose(0.4)[:3, :3], atol=1e-12)


# ---------------------------------------------------------------- a trajectory and a map that belong together
def test_a_trajectory_outside_the_map(world, tmp_path):
    traj = read_trajectory(world / "map_trajectory.tum")
    far = traj.poses.copy()
    far[:, :3, 3] += [1e6, 0.0, 0.0]
    write_tum(tmp_path / "far.tum", far, traj.timestamps)
    assert_refused(_build(world, tmp_path / "out", trajectory=tmp_path / "far.tum"),
                   "does not lie in the map", f"none of its {len(far)} places", out=tmp_path / "out")
    most = traj.poses.copy()
    k = 3 * len(most) // 4
    most[:k, :3, 3] += [0.0, 1e6, 0.0]
    write_tum(tmp_path / "most.tum", most, traj.timestamps)
    assert_refused(_build(world, tmp_path / "out", trajectory=tmp_path / "most.tum"),
                   "does not lie in the map", f"{k} of its {len(most)} places have no map point")


@pytest.mark.parametrize("n", [1, 999])
def test_a_map_of_too_few_points(world, tmp_path, n):
    pts = read_points(world / "map.pcd").xyz[:: 97][:n]
    write_points(tmp_path / "few.pcd", pts)
    assert_refused(_build(world, tmp_path / "out", map_path=tmp_path / "few.pcd"), f"has {n} valid points",
                   "at least 1,000")


def test_a_build_too_large_for_memory_points_to_spacing(world, tmp_path):
    """10⁶ places at 1 mm would make ~ 23 GB of yaw features: refused before any place is cut."""
    n = 1_000_000
    xyz = np.column_stack([np.linspace(0.0, 1000.0, n), np.zeros(n), np.zeros(n)])
    np.savetxt(tmp_path / "dense.txt", xyz, fmt="%.4f")
    t0 = time.perf_counter()
    line = assert_refused(_build(world, tmp_path / "out", trajectory=tmp_path / "dense.txt"),
                          "1,000,000 places", "GB", "--spacing", out=tmp_path / "out")
    assert "at most 16 GB" in line
    assert time.perf_counter() - t0 < 120


# ---------------------------------------------------------------- commands
def test_simulate_negative_seed(tmp_path):
    assert_refused(cli("simulate", "tiny-tunnel", "--out", tmp_path / "s", "--seed", "-1"), "--seed", "-1",
                   out=tmp_path / "s")


def test_locate_refuses_a_scan_of_another_lidar_as_run_does(world, scan_path, tmp_path):
    """A database built for an OS1-64: a VLP-16 scan is refused by locate (it was located, exit 0) and run."""
    os1 = tmp_path / "db-os1"
    r = _build(world, os1, None, None, "--lidar", "os1-64", "--spacing", "4")
    assert r.exit_code == 0, r.stderr
    line = assert_refused(cli("locate", scan_path, "--db", os1), "os1-64", "vlp16")
    assert assert_refused(cli("run", world, "--db", os1, "--trigger", "always"), "os1-64", "vlp16") == line


# ---------------------------------------------------------------- damaged bags
@pytest.fixture(scope="module")
def bags(world, tmp_path_factory) -> dict[str, Path]:
    from threedeg.io.bag_writer import sequence_to_bag

    root = tmp_path_factory.mktemp("bags")
    return {fmt: sequence_to_bag(world, root / fmt, fmt=fmt) for fmt in ("sqlite3", "mcap")}


def _copy(bag: Path, dest: Path) -> tuple[Path, Path]:
    shutil.copytree(bag, dest)
    data = next(p for p in dest.iterdir() if p.suffix in (".db3", ".mcap"))
    return dest, data


@pytest.mark.parametrize("where", ["header pages", "a data page"])
def test_ros2_sqlite3_bag_with_a_corrupted_page(bags, db, tmp_path, where):
    bag, db3 = _copy(bags["sqlite3"], tmp_path / "bag")
    pages = db3.stat().st_size // 4096
    with open(db3, "r+b") as f:
        f.seek(4096 * (3 if where == "header pages" else pages // 2))
        f.write(b"\xa5" * 4096)
    out = tmp_path / "seq"
    assert_refused(cli("import", bag, "--out", out), str(bag), "cannot", out=out)
    assert_refused(cli("run", bag, "--db", db, "--trigger", "always"), str(bag), "cannot")


def _add_chunk_crcs(data: bytearray) -> list[tuple[int, int]]:
    """rosbags writes mcap chunks without a CRC (0: none); rosbag2's writer fills it in. Fill it in here, as
    a recorded bag has it, and return the (offset, size) of each chunk's records. Chunk record: opcode 0x06,
    u64 length, then start/end time u64, uncompressed size u64, CRC32 u32, compression string, records."""
    spans, pos = [], 8  # after the magic
    while pos + 9 <= len(data) - 8:
        op, n = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        if op == 0x06:
            body = pos + 9
            assert struct.unpack_from("<I", data, body + 28)[0] == 0, "a compressed chunk"
            size = struct.unpack_from("<Q", data, body + 32)[0]
            struct.pack_into("<I", data, body + 24, zlib.crc32(data[body + 40:body + 40 + size]))
            spans.append((body + 40, size))
        pos += 9 + n
    return spans


def test_mcap_bag_with_flipped_bytes_and_chunk_crcs(bags, db, tmp_path):
    bag, mcap = _copy(bags["mcap"], tmp_path / "bag")
    data = bytearray(mcap.read_bytes())
    spans = _add_chunk_crcs(data)
    assert spans
    mcap.write_bytes(data)
    out = tmp_path / "ok"
    assert cli("import", bag, "--out", out).exit_code == 0  # the CRCs written are right
    start, size = max(spans, key=lambda s: s[1])
    rng = random.Random(0)
    for _ in range(64):
        data[start + rng.randrange(size)] ^= 0xFF
    mcap.write_bytes(data)
    out = tmp_path / "seq"
    assert_refused(cli("import", bag, "--out", out), str(bag), "checksum", out=out)
    assert_refused(cli("run", bag, "--db", db, "--trigger", "always"), str(bag), "checksum")
