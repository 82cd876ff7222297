"""The node's wire types against rosbags' CDR serializer (written from the ROS 2 message definitions, independently
of Cyclone DDS), and PointCloud2 layouts read back (any x y z float layout; one-line refusals)."""

from __future__ import annotations

import numpy as np
import pytest

from threedeg.errors import InputError
from threedeg.ros2.pointcloud2 import MAX_POINTS, Field, Layout, cloud_of, layout_of


def _ros_typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.LATEST)


def _cases(m, T):
    """(ours, rosbags', ROS type name) for each type the node speaks."""
    stamp, ros_stamp = m.Time(sec=1700000000, nanosec=123456789), T["builtin_interfaces/msg/Time"](
        sec=1700000000, nanosec=123456789)
    hdr, ros_hdr = m.Header(stamp=stamp, frame_id="os_lidar"), T["std_msgs/msg/Header"](stamp=ros_stamp,
                                                                                        frame_id="os_lidar")
    lay = layout_of(np.random.default_rng(0).normal(size=(10, 3)), float64=True, pad=3)
    ros_fields = [T["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                  for f in lay.fields]
    cloud = m.PointCloud2(header=hdr, height=lay.height, width=lay.width,
                          fields=[m.PointField(f.name, f.offset, f.datatype, f.count) for f in lay.fields],
                          is_bigendian=False, point_step=lay.point_step, row_step=lay.row_step, data=lay.data,
                          is_dense=True)
    ros_cloud = T["sensor_msgs/msg/PointCloud2"](header=ros_hdr, height=lay.height, width=lay.width,
                                                 fields=ros_fields, is_bigendian=False, point_step=lay.point_step,
                                                 row_step=lay.row_step, data=np.frombuffer(lay.data, np.uint8),
                                                 is_dense=True)
    cov = [0.1 * i for i in range(36)]
    pose = m.PoseWithCovarianceStamped(header=hdr, pose=m.PoseWithCovariance(
        pose=m.Pose(m.Point(1.5, -2.0, 0.25), m.Quaternion(0.0, 0.0, 0.6, 0.8)), covariance=cov))
    ros_pose = T["geometry_msgs/msg/PoseWithCovarianceStamped"](header=ros_hdr, pose=T[
        "geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=1.5, y=-2.0, z=0.25),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.6, w=0.8)),
            covariance=np.array(cov)))
    return [
        (cloud, ros_cloud, "sensor_msgs/msg/PointCloud2"),
        (pose, ros_pose, "geometry_msgs/msg/PoseWithCovarianceStamped"),
        (m.Bool(data=True), T["std_msgs/msg/Bool"](data=True), "std_msgs/msg/Bool"),
        (m.String(data='{"success": true, "é": 1}'), T["std_msgs/msg/String"](data='{"success": true, "é": 1}'),
         "std_msgs/msg/String"),
        (m.Empty(), T["std_msgs/msg/Empty"](), "std_msgs/msg/Empty"),
    ]


def test_every_message_is_byte_for_byte_what_ros2_sends():
    pytest.importorskip("cyclonedds", reason="needs the 'ros2' extra (cyclonedds)")
    from threedeg.ros2 import messages as m

    ts = _ros_typestore()
    for ours, theirs, name in _cases(m, ts.types):
        wire = bytes(ts.serialize_cdr(theirs, name))
        mine = ours.serialize()
        # DDS pads a sample to 4 bytes; rosbags does not.
        assert mine[: len(wire)] == wire and not mine[len(wire):].strip(b"\0"), name
        assert type(ours).deserialize(wire) == ours, name
        # The DDS type name rmw_cyclonedds uses: pkg::msg::dds_::Type_.
        pkg, _, typ = name.split("/")
        assert type(ours).__idl__.idl_transformed_typename == f"{pkg}::msg::dds_::{typ}_"
    assert isinstance(m.PointCloud2.deserialize(m.PointCloud2(data=b"\x01\x02").serialize()).data, bytes)
    assert m.seconds_of(m.time_of(1700000000.1234567891)) == pytest.approx(1700000000.123456789, abs=1e-6)


@pytest.mark.parametrize("kw", [dict(), dict(float64=True), dict(big_endian=True), dict(height=4, pad=5),
                                dict(float64=True, big_endian=True, height=2, intensity=False)])
def test_any_float_xyz_layout_reads_back(kw):
    xyz = np.random.default_rng(1).uniform(-20, 20, (400, 3))
    xyz[7] = np.nan  # a pixel without a return
    cloud = cloud_of(layout_of(xyz, **kw))
    keep = np.isfinite(xyz).all(axis=1)
    np.testing.assert_allclose(cloud.xyz, xyz[keep].astype(np.float32), rtol=1e-6)


def _with(lay: Layout, **changes) -> Layout:
    return Layout(**{**vars(lay), **changes})


def test_malformed_clouds_are_one_line_refusals():
    lay = layout_of(np.random.default_rng(2).uniform(-5, 5, (100, 3)))
    bad = {
        "no x": _with(lay, fields=[f for f in lay.fields if f.name != "x"]),
        "short": _with(lay, data=lay.data[:-17]),
        "step 0": _with(lay, point_step=0, row_step=0, data=b""),
        "claims 10^8": _with(lay, height=10_000, width=10_000),
        "field past the point": _with(lay, fields=[*lay.fields, Field("ring", lay.point_step - 1, 4)]),
        "unknown datatype": _with(lay, fields=[*lay.fields[:3], Field("intensity", 12, 42)]),
    }
    for what, msg in bad.items():
        with pytest.raises(InputError) as err:
            cloud_of(_header(msg), "points")
        line = str(err.value)
        assert line.startswith("points: ") and "\n" not in line, what
    assert 10_000 * 10_000 > MAX_POINTS
    assert len(cloud_of(_header(_with(lay, data=bytes(len(lay.data))))).xyz) == 0  # all at the origin: no returns


def _header(lay: Layout):
    """The layout as a message-like object (what decode reads: the ROS field names, a header with a stamp)."""
    from types import SimpleNamespace

    return SimpleNamespace(**vars(lay), header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=0)))
