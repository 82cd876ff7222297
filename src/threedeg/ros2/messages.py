"""The five ROS 2 message types the node speaks, as Cyclone DDS IDL structs with ROS 2's names on the wire.

rmw_cyclonedds names a ROS 2 type ``pkg::msg::dds_::Type_`` (a dot here becomes ``::`` on the wire), offers no
XTypes type information (so DDS matches by that name) and writes plain CDR (XCDR1), little-endian. Field order
and types are those of the ``.msg`` definitions. ``uint8[] data`` is declared a sequence<uint8> (the type
description DDS exchanges) but encoded and decoded as bytes — the same octets on the wire — rather than as a
Python list of one int per byte (``_octets_as_bytes``). An empty message (std_msgs/Empty) carries rosidl's one
placeholder byte, ``structure_needs_at_least_one_member``.
tests/test_ros2_messages.py checks every type against rosbags' independent CDR serializer. No
``from __future__ import annotations`` here: cyclonedds reads the field types from the annotations.
"""

from dataclasses import dataclass, field

from cyclonedds.idl import IdlStruct
from cyclonedds.idl._machinery import BytesMachine, StructMachine
from cyclonedds.idl.types import array, float64, int32, sequence, uint8, uint32


@dataclass
class Time(IdlStruct, typename="builtin_interfaces.msg.dds_.Time_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
class Header(IdlStruct, typename="std_msgs.msg.dds_.Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class PointField(IdlStruct, typename="sensor_msgs.msg.dds_.PointField_"):
    name: str = ""
    offset: uint32 = 0
    datatype: uint8 = 0
    count: uint32 = 1


@dataclass
class PointCloud2(IdlStruct, typename="sensor_msgs.msg.dds_.PointCloud2_"):
    header: Header = field(default_factory=Header)
    height: uint32 = 0
    width: uint32 = 0
    fields: sequence[PointField] = field(default_factory=list)
    is_bigendian: bool = False
    point_step: uint32 = 0
    row_step: uint32 = 0
    data: sequence[uint8] = b""
    is_dense: bool = False


@dataclass
class Point(IdlStruct, typename="geometry_msgs.msg.dds_.Point_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs.msg.dds_.Quaternion_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0


@dataclass
class Pose(IdlStruct, typename="geometry_msgs.msg.dds_.Pose_"):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs.msg.dds_.PoseWithCovariance_"):
    pose: Pose = field(default_factory=Pose)
    covariance: array[float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
class PoseWithCovarianceStamped(IdlStruct, typename="geometry_msgs.msg.dds_.PoseWithCovarianceStamped_"):
    header: Header = field(default_factory=Header)
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)


@dataclass
class Bool(IdlStruct, typename="std_msgs.msg.dds_.Bool_"):
    data: bool = False


@dataclass
class String(IdlStruct, typename="std_msgs.msg.dds_.String_"):
    data: str = ""


@dataclass
class Empty(IdlStruct, typename="std_msgs.msg.dds_.Empty_"):
    structure_needs_at_least_one_member: uint8 = 0


def time_of(seconds: float) -> Time:
    """builtin_interfaces/Time of a stamp in seconds (nanoseconds rounded, carried into the seconds)."""
    ns = round(float(seconds) * 1e9)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def seconds_of(stamp: Time) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def _octets_as_bytes(struct, member: str) -> None:
    """Encode and decode ``member`` (a sequence<uint8>) as bytes: a 1 MB cloud is one copy, not 10⁶ ints. Where
    cyclonedds' machinery is not as expected, the member stays a list of ints (slower, still right)."""
    idl = struct.__idl__
    idl.populate()
    machines = [getattr(idl, "v1_machine", None), getattr(idl, "v2_machine", None)]
    if all(isinstance(mc, StructMachine) and member in mc.members_machines for mc in machines):
        for mc in machines:
            mc.members_machines[member] = BytesMachine()


_octets_as_bytes(PointCloud2, "data")
