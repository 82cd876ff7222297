"""sensor_msgs/PointCloud2 ↔ points, for the node (numpy only: no DDS needed).

``cloud_of(msg)`` reads any layout — x y z as float32 or float64 among any other fields, padded points or rows,
either endianness, organized (height > 1) or not — through ``threedeg.io.bags.decode_pointcloud2``, the same
reader the bags use; a message it cannot read is an ``InputError`` naming the problem in one line.
``layout_of(xyz)`` makes the fields of a message from points (what the tests and the benchmark publish).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from threedeg.errors import InputError
from threedeg.io.bags import decode_pointcloud2
from threedeg.io.pointcloud import PointCloud

# No spinning LiDAR sends more points in one sweep (an OS1-128 at 2048 columns: 262 144); a header claiming more
# is refused before anything is allocated for it.
MAX_POINTS = 1 << 22

FLOAT32, FLOAT64 = 7, 8  # sensor_msgs/PointField datatypes


@dataclass(frozen=True)
class Field:
    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass
class Layout:
    """A PointCloud2's fields but the header, as plain values."""

    height: int
    width: int
    fields: list[Field]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: bytes
    is_dense: bool = False


def cloud_of(msg, where: str = "PointCloud2") -> PointCloud:
    """The points of a PointCloud2 (xyz float32 and the other fields; points without a return dropped);
    InputError when unreadable."""
    height, width, step = int(msg.height), int(msg.width), int(msg.point_step)
    if height * width > MAX_POINTS:
        raise InputError(f"{where}: the header claims {height} × {width} = {height * width} points "
                         f"(more than {MAX_POINTS} in one scan)")
    if step == 0 and height * width > 0:
        raise InputError(f"{where}: point_step is 0")
    return decode_pointcloud2(msg, where)


def layout_of(xyz: np.ndarray, *, float64: bool = False, big_endian: bool = False, height: int = 1,
              intensity: bool = True, pad: int = 0) -> Layout:
    """A PointCloud2 layout of ``xyz``: x y z (float32 or float64), an optional float32 intensity, ``pad`` bytes
    after each point; ``height`` > 1 makes it organized (the points' count must divide by it)."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if len(xyz) % height:
        raise ValueError(f"{len(xyz)} points do not make {height} rows")
    order = ">" if big_endian else "<"
    coord = np.dtype(order + ("f8" if float64 else "f4"))
    names, formats, offsets = ["x", "y", "z"], [coord] * 3, [0, coord.itemsize, 2 * coord.itemsize]
    if intensity:
        names.append("intensity")
        formats.append(np.dtype(order + "f4"))
        offsets.append(3 * coord.itemsize)
    step = 3 * coord.itemsize + 4 * intensity + pad
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    rec = np.zeros(len(xyz), dtype)
    for a, name in enumerate("xyz"):
        rec[name] = xyz[:, a]
    if intensity:
        rec["intensity"] = np.linalg.norm(xyz, axis=1)
    kind = FLOAT64 if float64 else FLOAT32
    fields = [Field(n, o, kind if n in "xyz" else FLOAT32) for n, o in zip(names, offsets)]
    width = len(xyz) // height
    return Layout(height, width, fields, big_endian, step, step * width, rec.tobytes(),
                  bool(np.isfinite(xyz).all()))
