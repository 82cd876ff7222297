"""`threedeg ros2` against a second process playing the robot, over loopback DDS: poses of a simulated tunnel's
scans within 0.5 m / 5° and stamped with the scans' stamps, malformed clouds skipped with a status entry while the
node stays up, the newest scan answered under overload with the drops counted, the request and lost topics, and a
clean stop on SIGINT / SIGTERM."""

from __future__ import annotations

import importlib.util
import itertools
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("cyclonedds", reason="needs the 'ros2' extra (cyclonedds)")

from threedeg.refine import relative_pose_error
from threedeg.ros2.pointcloud2 import Field, Layout, layout_of
from threedeg.ros2.robot import Robot

T0 = 1_700_000_000.0  # the scans' stamps: T0 + 0.1 s per scan


class Node:
    """`threedeg ros2` in its own process, on a domain of its own (no other run hears it)."""

    def __init__(self, db, *args: str):
        self.domain = 100 + random.randrange(100)
        self.proc = subprocess.Popen([sys.executable, "-m", "threedeg.cli", "ros2", "--db", str(db), "--domain-id",
                                      str(self.domain), *args], stderr=subprocess.PIPE, text=True,
                                     env={**os.environ, "ROS_DOMAIN_ID": "0"})
        self.robot = Robot(self.domain)
        assert self.robot.wait_for_node(60), self.stop()

    def stop(self, sig=signal.SIGTERM) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.communicate(timeout=30)[1]
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.communicate()[1] + "\n(killed)"


@pytest.fixture(scope="module")
def scans(tiny_world):
    seq, db = tiny_world
    return [(seq.scan(i).xyz, seq.scan_poses.poses[i]) for i in range(len(seq))], db


def _answered(robot: Robot, n: int):
    return lambda r: len(r.statuses) >= n


def test_poses_match_the_truth_and_carry_the_scans_stamps(scans, tmp_path):
    data, db = scans
    record = importlib.util.find_spec("rerun") is not None  # the 'viz' extra: the node records its answers too
    node = Node(db, "--trigger", "always", "--frame-id", "world", *(["--rerun", str(tmp_path / "live.rrd")] * record))
    robot = node.robot
    _check_what_a_ros2_node_would_match(robot.node_endpoints())
    layouts = [dict(), dict(float64=True, big_endian=True), dict(height=4, pad=6)]  # drivers differ
    for i, (xyz, _) in enumerate(data):
        xyz = xyz[: len(xyz) // 4 * 4]  # the organized layout needs whole rows
        robot.publish(xyz, T0 + 0.1 * i, **layouts[i % len(layouts)])
        assert robot.wait_until(_answered(robot, i + 1), 30), node.stop()
    err = node.stop(signal.SIGINT)
    assert node.proc.returncode == 0, err
    assert "stopped: 6 scans received" in err
    assert [s["stamp"] for s in robot.statuses] == pytest.approx([T0 + 0.1 * i for i in range(len(data))], abs=1e-6)
    assert all(s["dropped"] == 0 and s["triggered"] and "timing_ms" in s for s in robot.statuses)
    assert len(robot.poses) >= len(data) - 1  # a tiny tunnel may leave one scan ambiguous, never wrong
    for stamp, T, cov, _, frame in robot.poses:
        i = round((stamp - T0) / 0.1)
        assert stamp == pytest.approx(T0 + 0.1 * i, abs=1e-6) and frame == "world"
        dt, dr = relative_pose_error(T, data[i][1])
        assert dt < 0.5 and dr < 5.0, (i, dt, dr)
        assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
        assert robot.statuses[i]["success"] and robot.statuses[i]["covariance_diagonal"] == pytest.approx(
            np.diag(cov), rel=1e-5)
    if record:
        rrd = tmp_path / "live.rrd"
        assert rrd.stat().st_size > 1000 and rrd.read_bytes()[:3] == b"RRF" and not list(tmp_path.glob(".live*"))


def _check_what_a_ros2_node_would_match(found: dict) -> None:
    """rmw_cyclonedds matches by DDS topic and type name (rt/…, pkg::msg::dds_::T_), plain CDR, and QoS."""
    from cyclonedds.core import Policy

    names = {"points": ("rt/points", "sensor_msgs::msg::dds_::PointCloud2_"),
             "lost": ("rt/threedeg/tracking_lost", "std_msgs::msg::dds_::Bool_"),
             "request": ("rt/threedeg/relocalize", "std_msgs::msg::dds_::Empty_"),
             "pose": ("rt/initialpose", "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"),
             "status": ("rt/threedeg/status", "std_msgs::msg::dds_::String_")}
    assert {k: (e.topic_name, e.type_name) for k, e in found.items()} == names
    xcdr1 = Policy.DataRepresentation(use_cdrv0_representation=True)
    for key, e in found.items():
        assert e.qos[Policy.DataRepresentation] == xcdr1 and Policy.Durability.Volatile in e.qos, key
        out = key in ("pose", "status")
        assert isinstance(e.qos[Policy.Reliability], Policy.Reliability.Reliable) == out, key
        assert e.qos[Policy.History] == Policy.History.KeepLast(1 if key == "points" else 10), key


def _malformed(xyz: np.ndarray) -> dict[str, Layout]:
    good = layout_of(xyz)
    same = vars(good)
    return {
        "no x field": Layout(**{**same, "fields": [f for f in good.fields if f.name != "x"]}),
        "short data": Layout(**{**same, "data": good.data[: len(good.data) // 2]}),
        "point_step 0": Layout(**{**same, "point_step": 0, "row_step": 0, "data": b""}),
        "10^8 points": Layout(**{**same, "height": 10_000, "width": 10_000}),
        "a field past the point": Layout(**{**same, "fields": [*good.fields, Field("t", good.point_step, 6)]}),
    }


def test_malformed_clouds_get_a_status_and_the_next_scan_is_answered(scans):
    data, db = scans
    node = Node(db, "--trigger", "always")
    robot = node.robot
    bad = _malformed(data[0][0])
    sent = 0
    for what, lay in bad.items():
        robot.publish_layout(lay, T0 + sent)
        sent += 1
        assert robot.wait_until(_answered(robot, sent), 20), (what, node.stop())
    robot.publish(np.full((5000, 3), np.nan), T0 + sent)  # a blocked sensor
    assert robot.wait_until(_answered(robot, sent + 1), 20), node.stop()
    robot.publish(data[1][0], T0 + sent + 1)
    assert robot.wait_until(_answered(robot, sent + 2), 30), node.stop()
    err = node.stop()
    assert node.proc.returncode == 0, err
    reasons = [s["reason"] for s in robot.statuses]
    assert reasons[: len(bad)] == ["malformed"] * len(bad)
    assert reasons[len(bad)] == "too-few-points"
    assert all(s["skipped"] and not s["success"] for s in robot.statuses[:-1])
    assert "point_step is 0" in robot.statuses[2]["skipped"] and "10000 × 10000" in robot.statuses[3]["skipped"]
    assert robot.statuses[-1]["success"] and robot.statuses[-1]["stamp"] == pytest.approx(T0 + sent + 1)
    assert err.count("skipped (malformed)") == len(bad)  # one log line each


def test_under_overload_the_newest_scan_is_answered_and_drops_are_counted(scans, tmp_path):
    data, db = scans
    # Registration at 4 cm scan voxels: 150–400 ms a scan here, against one every 50 ms.
    (tmp_path / "slow.yaml").write_text("registration:\n  scan_voxel_m: 0.04\n")
    node = Node(db, "--trigger", "always", "--config", str(tmp_path / "slow.yaml"))
    robot = node.robot
    n = 40
    for i in range(n):
        robot.publish(data[i % len(data)][0], T0 + 0.05 * i)
        time.sleep(0.05)
        robot.collect()
    # The node finishes what it holds, then answers the newest scan: the last one it received (best effort over
    # loopback may lose a few on a busy machine).
    time.sleep(1.0)
    assert robot.wait_until(lambda r: r.statuses and r.statuses[-1]["scan"] == r.statuses[-1]["received"] - 1,
                            20), node.stop()
    err = node.stop()
    assert node.proc.returncode == 0, err
    st = robot.statuses
    assert 2 <= len(st) < n / 2, len(st)
    # Newest first: each answer after the first is about a scan that came no earlier than the last one the node
    # had received when it finished the answer before (a queue would answer the very next scan).
    for prev, cur in itertools.pairwise(st):
        assert cur["scan"] >= prev["received"] - 1, (prev, cur)
    assert sum(cur["scan"] > prev["scan"] + 1 for prev, cur in itertools.pairwise(st)) >= len(st) // 2
    last = st[-1]
    assert last["dropped"] == last["received"] - len(st) > n / 2 and last["received"] > 0.75 * n
    assert f"{last['received']} scans received, {last['dropped']} dropped" in err


def test_request_mode_answers_only_when_asked(scans):
    data, db = scans
    node = Node(db, "--trigger", "request")
    robot = node.robot
    for i in range(3):
        robot.publish(data[i][0], T0 + i)
        time.sleep(0.2)
    assert not robot.wait_until(_answered(robot, 1), 1.0)  # nobody asked
    robot.request()
    time.sleep(0.3)
    robot.publish(data[3][0], T0 + 3)
    assert robot.wait_until(_answered(robot, 1), 20), node.stop()
    robot.tracking_lost()
    time.sleep(0.3)
    robot.publish(data[4][0], T0 + 4)
    assert robot.wait_until(_answered(robot, 2), 20), node.stop()
    node.stop()
    assert [(s["stamp"], s["trigger"]) for s in robot.statuses] == [(T0 + 3, "request"), (T0 + 4, "tracking-lost")]


def test_without_the_extras_it_is_one_line_and_exit_2(tmp_path):
    # In a fresh interpreter where cyclonedds and rerun cannot be imported: what a user without the extras sees.
    code = ("import sys\n"
            "sys.modules['cyclonedds'] = sys.modules['rerun'] = None  # import raises ImportError\n"
            "from threedeg.cli import main\n"
            "sys.argv = ['threedeg', *sys.argv[1:]]\n"
            "main()\n")
    for args, needs in ((["ros2", "--db", str(tmp_path)], "'ros2' extra"),
                        (["locate", "--db", str(tmp_path), str(tmp_path / "s.pcd"), "--rerun", "x.rrd"],
                         "'viz' extra")):
        p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and needs in p.stderr, p.stderr


def _os1_64_like_scan() -> np.ndarray:
    """Points on an Ouster OS1-64's 64 beams (a sensor the database was not built for)."""
    from threedeg.lidar import PRESETS

    el = np.radians(PRESETS["os1-64"].beam_elevations_deg())
    az = np.linspace(-np.pi, np.pi, 1024, endpoint=False)
    e, a = np.meshgrid(el, az, indexing="ij")
    r = 8 + np.random.default_rng(0).uniform(0, 4, e.shape)
    return np.stack([r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)], -1).reshape(-1, 3)


def test_scans_of_another_lidar_are_refused_as_run_refuses_them(scans):
    data, db = scans
    node = Node(db, "--trigger", "always")
    robot = node.robot
    robot.publish(_os1_64_like_scan(), T0)
    assert robot.wait_until(_answered(robot, 1), 20), node.stop()
    # The check runs beside the answers: from the scan after it ends, scans are refused.
    for k in range(1, 20):
        robot.publish(data[0][0], T0 + k)
        if robot.wait_until(lambda r, k=k: r.statuses[-1]["stamp"] == T0 + k, 20) and robot.statuses[-1].get("skipped"):
            break
        time.sleep(0.3)
    err = node.stop()
    second = robot.statuses[-1]
    assert second["reason"] == "lidar-mismatch" and not second["success"]
    assert "os1-64" in second["skipped"] and "vlp16" in second["skipped"] and "--lidar" in second["skipped"]
    assert node.proc.returncode == 0 and err.count("skipped (lidar-mismatch)") == 1, err
