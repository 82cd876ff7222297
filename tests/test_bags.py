"""ROS 1 / ROS 2 (sqlite3, mcap) bags written with rosbags, read back through threedeg.io.bags."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from box_lidar import box_scan, corridor_drive, pose_at_time

from threedeg.errors import InputError
from threedeg.geometry import invert
from threedeg.io.bag_writer import BagWriter, _typestore, pointcloud2_message, write_bag
from threedeg.io.bags import Bag, BagSource, decode_pointcloud2, poses_at, read_poses
from threedeg.io.datasets import open_scan_source
from threedeg.io.lidar_detect import check_lidar_match, detect_lidar
from threedeg.io.pointcloud import PointCloud
from threedeg.lidar import PRESETS

VLP16 = PRESETS["vlp16"]
N_SCANS = 6
COLS = 450  # a quarter of the VLP-16's columns keeps the bags small


def _T_body_lidar():
    T = np.eye(4)
    T[:3, 3] = [0.2, 0.0, 0.6]
    return T


@pytest.fixture(scope="module")
def drive():
    times, poses = corridor_drive(N_SCANS)
    scans = [box_scan(VLP16, T, columns=COLS, seed=i) for i, T in enumerate(poses)]
    # Odometry at 20 Hz, offset from the scans by 13 ms: every scan pose needs interpolation.
    pose_t = np.arange(times[0] - 0.087, times[-1] + 0.1, 0.05)
    body = pose_at_time(pose_t) @ invert(_T_body_lidar())[None]
    return scans, times, poses, pose_t, body


@pytest.fixture(scope="module", params=["ros1", "sqlite3", "mcap"])
def bag(request, tmp_path_factory, drive):
    scans, times, _, pose_t, body = drive
    path = tmp_path_factory.mktemp(request.param) / ("run.bag" if request.param == "ros1" else "run")
    write_bag(path, scans, times, pose_t, body, fmt=request.param, T_body_lidar=_T_body_lidar(),
              lidar_frame="velodyne")
    return path


def test_bag_scans_round_trip(bag, drive):
    scans, times, *_ = drive
    src = open_scan_source(bag, "/points")
    assert isinstance(src, BagSource) and len(src) == N_SCANS
    got = list(src)
    assert [s.index for s in got] == list(range(N_SCANS))
    np.testing.assert_allclose([s.timestamp for s in got], times, atol=1e-6)
    for want, s in zip(scans, got):
        np.testing.assert_array_equal(s.cloud.xyz, want.xyz)
        np.testing.assert_array_equal(s.cloud.fields["ring"], want.fields["ring"])
        np.testing.assert_array_equal(s.cloud.fields["time"], want.fields["time"])
        np.testing.assert_array_equal(s.cloud.fields["intensity"], want.fields["intensity"])


@pytest.mark.parametrize("spec", [None, "/odom", "/tf", "/tf:map:velodyne"])
def test_bag_poses_time_matched(bag, drive, spec):
    """Odometry of base_link + the static base_link → velodyne TF, or TF alone, give the LiDAR's poses
    at the scan stamps (interpolated from 20 Hz; exact for this motion, to 1e-6)."""
    _, times, poses, *_ = drive
    with Bag(bag) as b:
        traj, info = read_poses(b, spec, "velodyne")
    got = poses_at(traj, times, "test")
    np.testing.assert_allclose(got, poses, atol=1e-6)
    if info["pose_type"].endswith("Odometry"):
        assert "extrinsic" in info  # base_link → velodyne was applied


def test_tf_frame_pair_body(bag, drive):
    _, times, poses, *_ = drive
    with Bag(bag) as b:
        traj, _ = read_poses(b, "/tf:map:base_link", "velodyne")
    np.testing.assert_allclose(poses_at(traj, times, "t"), poses @ invert(_T_body_lidar())[None], atol=1e-6)


def test_poses_not_covering_scans_refused(drive):
    _, times, poses, *_ = drive
    from threedeg.io.trajectory import Trajectory

    half = Trajectory(poses[:3], times[:3])
    with pytest.raises(InputError, match=r"poses cover .* but the scans span .*3 of 6 scans outside"):
        poses_at(half, times, "bag: /odom")


def test_missing_topic_lists_topics(bag):
    with pytest.raises(InputError) as err:
        open_scan_source(bag, "/velodyne_points")
    msg = str(err.value)
    assert "no LiDAR topic '/velodyne_points'" in msg and "/points [sensor_msgs/msg/PointCloud2]" in msg
    assert "/odom" in msg and "\n" not in msg


@pytest.mark.parametrize("big_endian,xyz_dtype,pad", [(True, "f4", 0), (False, "f8", 3), (True, "f8", 2)])
def test_pointcloud2_layouts(big_endian, xyz_dtype, pad):
    rng = np.random.default_rng(1)
    cloud = PointCloud(rng.normal(size=(500, 3)) * 10, {
        "intensity": rng.random(500).astype(np.float32), "ring": rng.integers(0, 64, 500).astype(np.uint16),
        "t": rng.integers(0, 100_000_000, 500).astype(np.uint32)})  # Ouster-style per-point ns
    ts = _typestore("ros1")
    msg = pointcloud2_message(ts, cloud, 5.25, "os", big_endian=big_endian, xyz_dtype=xyz_dtype, pad_bytes=pad)
    # Pad the rows too (row_step > width · point_step) and split into 2 rows: organised cloud.
    step = msg.point_step
    data = msg.data.reshape(2, 250 * step)
    rows = np.concatenate([data, np.zeros((2, 5), np.uint8)], axis=1).reshape(-1)
    msg = dataclasses.replace(msg, height=2, width=250, row_step=250 * step + 5, data=rows)
    got = decode_pointcloud2(msg)
    np.testing.assert_allclose(got.xyz, cloud.xyz, atol=0, rtol=0)
    np.testing.assert_array_equal(got.fields["ring"], cloud.fields["ring"])
    np.testing.assert_array_equal(got.fields["intensity"], cloud.fields["intensity"])
    np.testing.assert_allclose(got.fields["time"], cloud.fields["t"] * 1e-9, rtol=1e-6)


def test_pointcloud2_no_return_points_dropped():
    """Organised clouds mark pixels without a return as NaN or (0, 0, 0); both are dropped with their fields."""
    xyz = np.array([[1.0, 2.0, 3.0], [np.nan, np.nan, np.nan], [0.0, 0.0, 0.0], [4.0, 5.0, 6.0]])
    cloud = PointCloud(xyz, {"ring": np.array([0, 1, 2, 3], np.uint16)})
    got = decode_pointcloud2(pointcloud2_message(_typestore("mcap"), cloud, 1.0, "os", "mcap"))
    np.testing.assert_array_equal(got.xyz, xyz[[0, 3]])
    np.testing.assert_array_equal(got.fields["ring"], [0, 3])


def test_pointcloud2_without_xyz_is_refused():
    ts = _typestore("ros1")
    cloud = PointCloud(np.ones((10, 3)), {"intensity": np.ones(10, np.float32)})
    msg = pointcloud2_message(ts, cloud, 1.0, "lidar")
    PointField = ts.types["sensor_msgs/msg/PointField"]
    msg = dataclasses.replace(msg, fields=[PointField(name=n, offset=f.offset, datatype=f.datatype, count=1)
                                           for n, f in zip(["a", "b", "z", "intensity"], msg.fields)])
    with pytest.raises(InputError, match=r"has no x/y field \(fields: a, b, z, intensity\)"):
        decode_pointcloud2(msg, "bag.bag: /points message 0")


def test_pose_stamped_topic(tmp_path, drive):
    from threedeg.io.bag_writer import pose_stamped_message

    scans, times, poses, *_ = drive
    path = tmp_path / "ps"
    with BagWriter(path, "mcap") as w:
        for t, T in zip(times, poses):
            w.write("/pose", pose_stamped_message(w.ts, T, t, "map", "mcap"), t)
        for t, s in zip(times, scans):
            w.write("/cloud", pointcloud2_message(w.ts, s, t, "lidar", "mcap"), t)
    with Bag(path) as b:
        traj, info = read_poses(b, None, "lidar")
    assert info["pose_type"] == "geometry_msgs/msg/PoseStamped"
    np.testing.assert_allclose(poses_at(traj, times, "t"), poses, atol=1e-9)


@pytest.mark.parametrize("preset,cols", [("vlp16", 900), ("hdl64e", 1042)])
@pytest.mark.parametrize("use_ring", [True, False])
def test_lidar_detected_16_and_64_beams(preset, cols, use_ring):
    """The sensor is told from the ring field, or without it from the elevation histogram's peaks
    (beam pitches jittered by 0.02°, as calibration spread would)."""
    lidar = PRESETS[preset]
    _, poses = corridor_drive(2)
    clouds = [box_scan(lidar, T, columns=cols, pitch_noise_deg=0.0 if use_ring else 0.02, seed=k)
              for k, T in enumerate(poses)]
    if not use_ring:
        clouds = [PointCloud(c.xyz, {"intensity": c.fields["intensity"]}) for c in clouds]
    got = detect_lidar(clouds)
    assert got.name == preset and got.beams == lidar.beams
    assert abs(got.columns - cols) <= 0.02 * cols
    check_lidar_match(lidar, got, "db")  # no exception: same sensor


def test_lidar_mismatch_message():
    with pytest.raises(InputError, match=r"db: made for LiDAR 'hdl64e' \(64 beams.*'vlp16' \(16 beams"):
        check_lidar_match(PRESETS["hdl64e"], PRESETS["vlp16"], "db")


def test_lidar_hint_from_bag(bag):
    hint = open_scan_source(bag).lidar_hint  # the only PointCloud2 topic is taken when none is named
    assert hint is not None and hint.name == "vlp16" and hint.beams == 16


def test_custom_lidar_detected_and_recorded():
    """A sensor that is no preset (24 beams, two spacings) comes back as a custom model with its measured
    elevations (within 0.05°), which meta.json can carry as a LiDAR file's object."""
    from threedeg.lidar import LidarModel

    elev = tuple(np.r_[np.linspace(-10, 0, 12), np.linspace(1, 13, 12)])
    custom = LidarModel("x", 24, -10.0, 13.0, 1000, 0.5, 80.0, elev)
    _, poses = corridor_drive(2)
    clouds = [PointCloud(box_scan(custom, T, pitch_noise_deg=0.02, seed=k).xyz) for k, T in enumerate(poses)]
    got = detect_lidar(clouds)
    assert got.name == "detected-24" and got.beams == 24 and abs(got.columns - 1000) <= 10
    np.testing.assert_allclose(got.beam_elevations_deg(), elev, atol=0.05)
    assert LidarModel.from_dict(got.to_dict()).matches(custom)


def test_tf_chain_static_and_two_dynamic_edges(tmp_path, drive):
    """map → odom (1 Hz, ROS 1 style "/map"), odom → base_link (20 Hz), base_link → lidar (static):
    /tf:map:lidar chains all three at the scan stamps."""
    from threedeg.geometry import yaw_pose
    from threedeg.io.bag_writer import tf_message

    scans, times, *_ = drive
    T_base_lidar = _T_body_lidar()

    def map_odom(t):  # a constant rotation, a drift linear in time
        return yaw_pose(0.3, (0.02 * (t - 100), -0.01 * (t - 100), 0.1))

    path = tmp_path / "chain.bag"
    with BagWriter(path, "ros1") as w:
        w.write("/tf_static", tf_message(w.ts, [(T_base_lidar, "base_link", "lidar")], 99.0, "ros1"), 99.0)
        for t in np.arange(99.0, 102.01, 1.0):
            w.write("/tf", tf_message(w.ts, [(map_odom(t), "/map", "odom")], t, "ros1"), t)
        for t in np.arange(99.5, 101.0, 0.05):
            w.write("/tf", tf_message(w.ts, [(pose_at_time(t)[0], "odom", "base_link")], t, "ros1"), t)
        for t, s in zip(times, scans):
            w.write("/points", pointcloud2_message(w.ts, s, t, "lidar", "ros1"), t)
    expected = np.stack([map_odom(t) for t in times]) @ pose_at_time(times) @ T_base_lidar[None]
    with Bag(path) as b:
        traj, info = read_poses(b, "/tf:map:lidar", "lidar")
        assert info["parent_frame"] == "map" and info["child_frame"] == "lidar"
        np.testing.assert_allclose(poses_at(traj, times, "t"), expected, atol=1e-6)
        with pytest.raises(InputError, match=r"frame 'camera' is not in the TF tree \(frames: base_link, lidar"):
            read_poses(b, "/tf", "camera")


def test_ring_ids_are_np_uniques():
    """detect_lidar's ring ids without np.unique's first-call import: the same sorted unique values."""
    from threedeg.geometry import sorted_unique as _sorted_unique

    rng = np.random.default_rng(3)
    for dtype in (np.uint16, np.int32, np.int64, np.float32):
        for n in (0, 1, 7, 5000):
            rings = rng.integers(0, 128, n).astype(dtype)
            assert np.array_equal(_sorted_unique(rings), np.unique(rings))
    with_nan = np.array([3.0, np.nan, 1.0, np.nan, 3.0])
    assert np.array_equal(_sorted_unique(with_nan), np.unique(with_nan), equal_nan=True)
