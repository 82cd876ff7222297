"""ROS bags without ROS: ROS 1 ``.bag``, ROS 2 sqlite3 and mcap folders, through ``rosbags``' AnyReader.

- ``decode_pointcloud2(msg)``: any PointCloud2 field layout (packed or padded points, padded rows,
  big- or little-endian, float32/float64 xyz, intensity, ring, per-point time) through one numpy
  structured dtype built from the message's PointField list — no per-point Python loop.
- ``BagSource``: the scan-source adapter (``threedeg.io.scan_source``) over one PointCloud2 topic.
- ``read_poses(bag, spec, ...)``: a ``Trajectory`` from nav_msgs/Odometry, geometry_msgs/PoseStamped,
  PoseWithCovarianceStamped, or TF (tf2_msgs/TFMessage on /tf and /tf_static) for a frame pair,
  chaining static and dynamic transforms along the TF tree.
- ``poses_at(traj, times)``: SE(3) interpolation to the scans' stamps; refuses times the poses do not
  cover.

Message types are the ROS 2 names rosbags uses for both ROS versions ("sensor_msgs/msg/PointCloud2").
PointField datatypes 1…8 are INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64
(sensor_msgs/msg/PointField definition).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from threedeg.errors import InputError
from threedeg.io.pointcloud import PointCloud
from threedeg.io.scan_source import Scan, ScanSource
from threedeg.io.trajectory import Trajectory
from threedeg.lidar import LidarModel

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POSE_TYPES = (ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED, TF_MESSAGE)

_POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
# Driver field names → ours (Velodyne: ring/time; Ouster: ring/t (ns, uint32)/reflectivity;
# Hesai: ring/timestamp (absolute s, float64); Livox: line/offset_time (ns)).
_FIELD_ALIASES = {"channel": "ring", "laser_id": "ring", "line": "ring", "t": "time", "timestamp": "time",
                  "time_offset": "time", "offset_time": "time", "reflectivity": "intensity"}
# A tolerance on the pose span: stamps this close outside it are clamped, not refused.
COVER_TOLERANCE_S = 1e-3


def stamp_seconds(stamp) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


# ---------------------------------------------------------------- PointCloud2
def pointcloud2_dtype(fields, point_step: int, big_endian: bool, where: str = "PointCloud2") -> np.dtype:
    """A structured dtype that reads one point of the message, padding included (itemsize = point_step)."""
    order = ">" if big_endian else "<"
    names, formats, offsets = [], [], []
    for f in fields:
        if f.datatype not in _POINTFIELD_TYPES:
            raise InputError(f"{where}: field '{f.name}' has unknown PointField datatype {f.datatype}")
        base = np.dtype(order + _POINTFIELD_TYPES[f.datatype])
        count = max(int(f.count), 1)
        if f.offset + base.itemsize * count > point_step:
            raise InputError(f"{where}: field '{f.name}' (offset {f.offset}) runs past point_step {point_step}")
        if f.name in names or not f.name:
            continue  # a repeated or unnamed field is padding for our purposes
        names.append(f.name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(int(f.offset))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(point_step)})


def decode_pointcloud2(msg, where: str = "PointCloud2") -> PointCloud:
    """PointCloud2 → PointCloud (xyz float32 + fields); NaN points dropped. ``time`` is seconds relative
    to the message stamp (integer times are taken as nanoseconds; absolute float times are made relative).
    Points without a return (NaN, or exactly at the origin) are dropped."""
    names = [f.name for f in msg.fields]
    missing = [a for a in ("x", "y", "z") if a not in names]
    if missing:
        raise InputError(f"{where}: PointCloud2 has no {'/'.join(missing)} field "
                         f"(fields: {', '.join(names) or 'none'})")
    n_rows, width, step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    dtype = pointcloud2_dtype(msg.fields, step, bool(msg.is_bigendian), where)
    data = msg.data
    if isinstance(data, (bytes, bytearray, memoryview)):  # a DDS message's (threedeg.ros2): viewed, not copied
        data = np.frombuffer(data, np.uint8)
    data = np.asarray(data, dtype=np.uint8)
    if row_step < width * step or len(data) < n_rows * row_step:
        raise InputError(f"{where}: PointCloud2 data holds {len(data)} bytes, the header needs "
                         f"{n_rows} rows × {row_step} bytes with {width} points of {step} bytes")
    if n_rows * width == 0:
        return PointCloud(np.zeros((0, 3), np.float32))
    rows = data[: n_rows * row_step].reshape(n_rows, row_step)[:, : width * step]  # drop row padding
    points = np.ascontiguousarray(rows).view(dtype).reshape(-1)

    def column(name: str) -> np.ndarray:
        col = points[name]
        if col.ndim > 1:
            col = col[:, 0]
        return col.astype(col.dtype.newbyteorder("="))  # native order for everything downstream

    xyz = np.column_stack([column("x"), column("y"), column("z")]).astype(np.float32)
    fields: dict[str, np.ndarray] = {}
    for name in dtype.names:
        if name in ("x", "y", "z"):
            continue
        key = _FIELD_ALIASES.get(name, name)
        if key in fields:
            continue
        col = column(name)
        if key == "time":
            col = _relative_time(col, stamp_seconds(msg.header.stamp))
        elif key == "ring":
            col = col.astype(np.uint16)
        elif col.dtype.kind == "f":
            col = col.astype(np.float32)
        fields[key] = col
    cloud = PointCloud(xyz, fields).finite()
    # Organised clouds (Ouster, Hesai) mark pixels without a return as NaN or as the origin: drop both.
    hit = np.any(cloud.xyz != 0.0, axis=1)
    return cloud if hit.all() else cloud.select(hit)


def _relative_time(col: np.ndarray, stamp_s: float) -> np.ndarray:
    if col.dtype.kind in "iu":
        return (col.astype(np.float64) * 1e-9).astype(np.float32)
    t = col.astype(np.float64)
    if len(t) and np.nanmedian(t) > 1e6:  # absolute times (e.g. Hesai): make them relative
        t = t - stamp_s
    return t.astype(np.float32)


# ---------------------------------------------------------------- opening bags
def bag_paths(path: Path) -> list[Path]:
    """What AnyReader takes: a ROS 1 .bag file, or a ROS 2 bag folder (the one with metadata.yaml)."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() == ".bag":
        return [path]
    if path.is_file() and path.suffix.lower() in (".db3", ".mcap"):
        if (path.parent / "metadata.yaml").exists():
            return [path.parent]
        raise InputError(f"{path}: a ROS 2 bag file needs its folder's metadata.yaml beside it")
    if path.is_dir() and (path / "metadata.yaml").exists():
        return [path]
    raise InputError(f"{path}: not a ROS bag (a .bag file, or a ROS 2 folder with metadata.yaml)")


class Bag:
    """An open bag: topics, types, message stream. Use as a context manager."""

    def __init__(self, path: Path):
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        try:
            # Bags without embedded definitions (older ROS 2 sqlite3) fall back on the latest ROS 2 types.
            self.reader = AnyReader(bag_paths(self.path), default_typestore=get_typestore(Stores.LATEST))
            self.reader.open()
        except InputError:
            raise
        except (AnyReaderError, FileNotFoundError, OSError, ValueError, KeyError) as exc:
            raise InputError(f"{self.path}: cannot open the bag ({exc})") from None
        except Exception as exc:
            raise InputError(f"{self.path}: cannot open the bag ({exc.__class__.__name__}: {exc})") from None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        try:
            self.reader.close()
        except Exception as exc:
            raise InputError(f"{self.path}: cannot read the bag ({exc.__class__.__name__}: {exc})") from None

    @property
    def topics(self) -> dict[str, str]:
        return {c.topic: c.msgtype for c in self.reader.connections}

    def describe_topics(self) -> str:
        topics = self.topics
        return ", ".join(f"{t} [{m}]" for t, m in sorted(topics.items())) or "none"

    def connections(self, topic: str, types: tuple[str, ...] | None = None, what: str = "topic"):
        conns = [c for c in self.reader.connections if c.topic == topic]
        if not conns:
            raise InputError(f"{self.path}: no {what} '{topic}' (topics: {self.describe_topics()})")
        if types is not None and conns[0].msgtype not in types:
            raise InputError(f"{self.path}: topic '{topic}' is {conns[0].msgtype}, expected "
                             f"{' or '.join(types)}")
        return conns

    def topics_of(self, types: tuple[str, ...]) -> list[str]:
        return sorted({c.topic for c in self.reader.connections if c.msgtype in types})

    def messages(self, conns):
        stream = iter(self.reader.messages(connections=conns))
        while True:
            # A damaged bag fails here, mid-stream: apsw.CorruptError from a ROS 2 sqlite3 page, rosbags'
            # ReaderError from an mcap chunk whose CRC does not match, struct errors from a cut ROS 1 record.
            try:
                conn, t_ns, raw = next(stream)
            except StopIteration:
                return
            except Exception as exc:
                raise InputError(f"{self.path}: cannot read the bag ({exc.__class__.__name__}: {exc})") from None
            try:
                msg = self.reader.deserialize(raw, conn.msgtype)
            except Exception as exc:
                raise InputError(f"{self.path}: cannot decode a {conn.msgtype} message on {conn.topic} "
                                 f"({exc})") from None
            yield conn, t_ns, msg

    def count(self, conns) -> int:
        return int(sum(c.msgcount for c in conns))


def pick_lidar_topic(bag: Bag, lidar_topic: str | None) -> str:
    if lidar_topic:
        bag.connections(lidar_topic, (POINTCLOUD2,), what="LiDAR topic")
        return lidar_topic
    clouds = bag.topics_of((POINTCLOUD2,))
    if len(clouds) == 1:
        return clouds[0]
    if not clouds:
        raise InputError(f"{bag.path}: no sensor_msgs/PointCloud2 topic (topics: {bag.describe_topics()})")
    raise InputError(f"{bag.path}: several PointCloud2 topics ({', '.join(clouds)}); choose one with --lidar-topic")


def _msg_time(msg, t_ns: int) -> float:
    """The header stamp (the sensor's time); the bag's receive time where the stamp is unset."""
    stamp = stamp_seconds(msg.header.stamp)
    return stamp if stamp > 0 else t_ns * 1e-9


class BagSource(ScanSource):
    """Scans from one PointCloud2 topic of a bag, streamed in bag order (the scan-source contract)."""

    kind = "bag"

    def __init__(self, path: Path, lidar_topic: str | None = None, poses: Trajectory | None = None):
        self.path = Path(path)
        with Bag(self.path) as bag:
            self.lidar_topic = pick_lidar_topic(bag, lidar_topic)
            conns = bag.connections(self.lidar_topic)
            self._count = bag.count(conns)
        self._poses = poses  # time-matched scan poses, when the caller attached them
        self.frame_id: str | None = None
        self._hint: LidarModel | bool | None = False

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[Scan]:
        with Bag(self.path) as bag:
            conns = bag.connections(self.lidar_topic)
            for i, (_, t_ns, msg) in enumerate(bag.messages(conns)):
                where = f"{self.path}: {self.lidar_topic} message {i}"
                cloud = decode_pointcloud2(msg, where)
                self.frame_id = self.frame_id or msg.header.frame_id
                pose = self._poses.poses[i] if self._poses is not None else None
                yield Scan(i, _msg_time(msg, t_ns), cloud, pose)

    def stamps(self) -> tuple[np.ndarray, str]:
        """The scans' times (s) and the LiDAR frame id, without decoding the points."""
        times, frame = [], ""
        with Bag(self.path) as bag:
            for _, t_ns, msg in bag.messages(bag.connections(self.lidar_topic)):
                times.append(_msg_time(msg, t_ns))
                frame = frame or msg.header.frame_id
        return np.asarray(times, dtype=float), frame

    @property
    def trajectory(self) -> Trajectory | None:
        return self._poses

    @property
    def lidar_hint(self) -> LidarModel | None:
        if self._hint is False:
            from threedeg.io.lidar_detect import detect_lidar_or_none

            clouds = []
            for scan in self:
                clouds.append(scan.cloud)
                if len(clouds) == 3:
                    break
            self._hint = detect_lidar_or_none(clouds)
        return self._hint


# ---------------------------------------------------------------- poses
def _pose_matrix(position, orientation) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    q = np.array([orientation.x, orientation.y, orientation.z, orientation.w], dtype=float)
    if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise ValueError("zero or non-finite quaternion")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = [position.x, position.y, position.z]
    return T


@dataclass
class _Edge:
    """A TF edge parent → child: one static transform, or a time series (sorted)."""

    static: np.ndarray | None
    times: list[float]
    poses: list[np.ndarray]


class TfTree:
    """TF transforms gathered from /tf and /tf_static, looked up between any two connected frames."""

    def __init__(self):
        self.edges: dict[tuple[str, str], _Edge] = {}
        self.parent_of: dict[str, str] = {}

    @staticmethod
    def _norm(frame: str) -> str:
        return frame.lstrip("/")  # ROS 1 frames may carry a leading slash

    def add(self, parent: str, child: str, T: np.ndarray, t: float, static: bool) -> None:
        parent, child = self._norm(parent), self._norm(child)
        edge = self.edges.setdefault((parent, child), _Edge(None, [], []))
        self.parent_of[child] = parent
        if static:
            edge.static = T
        else:
            edge.times.append(t)
            edge.poses.append(T)

    def frames(self) -> set[str]:
        return set(self.parent_of) | set(self.parent_of.values())

    def roots(self) -> list[str]:
        return sorted(f for f in self.frames() if f not in self.parent_of)

    def _chain(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self.parent_of and len(chain) < 256:
            chain.append(self.parent_of[chain[-1]])
        return chain

    def connected(self, a: str, b: str) -> bool:
        a, b = self._norm(a), self._norm(b)
        return bool(set(self._chain(a)) & set(self._chain(b)))

    def _edge_at(self, parent: str, child: str, times: np.ndarray, where: str) -> np.ndarray:
        e = self.edges[(parent, child)]
        if e.static is not None and not e.times:
            return np.broadcast_to(e.static, (len(times), 4, 4))
        order = np.argsort(e.times, kind="stable")
        t = np.asarray(e.times)[order]
        P = np.asarray(e.poses)[order]
        t, keep = np.unique(t, return_index=True)
        return poses_at(Trajectory(P[keep], t), times, f"{where} (TF {parent} → {child})")

    def lookup(self, parent: str, child: str, times: np.ndarray, where: str) -> np.ndarray:
        """T_parent_child at each time (N, 4, 4)."""
        from threedeg.geometry import invert

        parent, child = self._norm(parent), self._norm(child)
        up_child, up_parent = self._chain(child), self._chain(parent)
        common = next((f for f in up_child if f in up_parent), None)
        if common is None:
            raise InputError(f"{where}: no TF path from '{parent}' to '{child}' "
                             f"(frames: {', '.join(sorted(self.frames())) or 'none'})")
        n = len(times)
        T_common_child = np.tile(np.eye(4), (n, 1, 1))
        for f in up_child[: up_child.index(common)]:  # child → … → common, composed from the top down
            T_common_child = self._edge_at(self.parent_of[f], f, times, where) @ T_common_child
        T_common_parent = np.tile(np.eye(4), (n, 1, 1))
        for f in up_parent[: up_parent.index(common)]:
            T_common_parent = self._edge_at(self.parent_of[f], f, times, where) @ T_common_parent
        return invert(T_common_parent) @ T_common_child


def read_tf(bag: Bag) -> TfTree:
    tree = TfTree()
    for topic in bag.topics_of((TF_MESSAGE,)):
        static = "static" in topic
        for _, _, msg in bag.messages(bag.connections(topic)):
            for tr in msg.transforms:
                try:
                    T = _pose_matrix(tr.transform.translation, tr.transform.rotation)
                except ValueError as exc:
                    raise InputError(f"{bag.path}: {topic}: bad transform {tr.header.frame_id} → "
                                     f"{tr.child_frame_id} ({exc})") from None
                tree.add(tr.header.frame_id, tr.child_frame_id, T, stamp_seconds(tr.header.stamp), static)
    return tree


def parse_pose_spec(spec: str) -> tuple[str, str | None, str | None]:
    """``TOPIC`` or ``TOPIC:PARENT:CHILD`` (frames for TF; for odometry, CHILD names the frame the poses
    are of when it differs from the message's child_frame_id)."""
    parts = spec.split(":")
    if len(parts) == 1:
        return spec, None, None
    if len(parts) == 3 and all(parts):
        return parts[0], parts[1], parts[2]
    raise InputError(f"--pose-topic '{spec}': use TOPIC or TOPIC:PARENT_FRAME:CHILD_FRAME")


def pick_pose_topic(bag: Bag, pose_topic: str | None) -> str:
    if pose_topic:
        return pose_topic
    direct = bag.topics_of((ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED))
    if len(direct) == 1:
        return direct[0]
    if not direct and bag.topics_of((TF_MESSAGE,)):
        return "/tf"
    listing = ", ".join(direct) if direct else f"none (topics: {bag.describe_topics()})"
    raise InputError(f"{bag.path}: choose the poses with --pose-topic (pose topics: {listing})")


def read_poses(bag: Bag, pose_spec: str | None, lidar_frame: str | None = None) -> tuple[Trajectory, dict]:
    """Poses of the LiDAR (T_map_lidar) over time, and a dict saying where they came from.

    Odometry/PoseStamped give the pose of their child frame (e.g. base_link); when the TF tree connects
    that frame to the LiDAR's frame, the extrinsic T_child_lidar is applied. TF gives T_parent_child for
    the chosen pair; the defaults are the TF tree's root and the LiDAR's frame.
    """
    topic, parent, child = parse_pose_spec(pick_pose_topic(bag, pose_spec))
    conns = bag.connections(topic, POSE_TYPES, what="pose topic")
    msgtype = conns[0].msgtype
    where = f"{bag.path}: {topic}"
    info: dict = {"pose_topic": topic, "pose_type": msgtype}
    tf = read_tf(bag) if bag.topics_of((TF_MESSAGE,)) else TfTree()
    if msgtype == TF_MESSAGE:
        child = child or lidar_frame
        if not child:
            raise InputError(f"{where}: name the frames: --pose-topic {topic}:PARENT_FRAME:CHILD_FRAME")
        roots = [r for r in tf.roots() if tf.connected(r, child)]
        parent = parent or (roots[0] if roots else None)
        if parent is None or not tf.connected(parent, child):
            raise InputError(f"{where}: frame '{child}' is not in the TF tree "
                             f"(frames: {', '.join(sorted(tf.frames())) or 'none'})")
        times = _dynamic_times(tf, parent, child)
        if len(times) == 0:
            raise InputError(f"{where}: the TF path {parent} → {child} has only static transforms (no motion)")
        poses = tf.lookup(parent, child, times, where)
        info.update(parent_frame=tf._norm(parent), child_frame=tf._norm(child))
        return Trajectory(poses, times), info
    times, poses, child_frames = [], [], set()
    for _, t_ns, msg in bag.messages(conns):
        pose = msg.pose.pose if msgtype in (ODOMETRY, POSE_COV_STAMPED) else msg.pose
        try:
            poses.append(_pose_matrix(pose.position, pose.orientation))
        except ValueError as exc:
            raise InputError(f"{where}: bad pose ({exc})") from None
        times.append(_msg_time(msg, t_ns))
        if msgtype == ODOMETRY and msg.child_frame_id:
            child_frames.add(msg.child_frame_id)
    if not poses:
        raise InputError(f"{where}: the pose topic has no messages")
    t = np.asarray(times)
    order = np.argsort(t, kind="stable")
    t, keep = np.unique(t[order], return_index=True)
    traj = Trajectory(np.asarray(poses)[order][keep], t)
    body = child or (next(iter(child_frames)) if len(child_frames) == 1 else None)
    info["body_frame"] = body
    if body and lidar_frame and tf._norm(body) != tf._norm(lidar_frame) and tf.connected(body, lidar_frame):
        # Poses of the body; the scans are in the LiDAR frame: T_map_lidar = T_map_body · T_body_lidar.
        T_body_lidar = tf.lookup(body, lidar_frame, traj.timestamps, where)
        traj = Trajectory(traj.poses @ T_body_lidar, traj.timestamps)
        info["extrinsic"] = f"TF {tf._norm(body)} → {tf._norm(lidar_frame)} applied"
    elif body and lidar_frame and tf._norm(body) != tf._norm(lidar_frame):
        info["extrinsic"] = (f"none: no TF links {tf._norm(body)} to the LiDAR frame {tf._norm(lidar_frame)}, "
                             "so the poses are taken as the LiDAR's")
    return traj, info


def _dynamic_times(tf: TfTree, parent: str, child: str) -> np.ndarray:
    """Stamps of the dynamic edges on the path between the frames (the times poses can be had at)."""
    p, c = tf._norm(parent), tf._norm(child)
    up_c, up_p = tf._chain(c), tf._chain(p)
    common = next(f for f in up_c if f in up_p)
    path = up_c[: up_c.index(common)] + up_p[: up_p.index(common)]
    stamps = [tf.edges[(tf.parent_of[f], f)].times for f in path if tf.edges[(tf.parent_of[f], f)].times]
    if not stamps:
        return np.zeros(0)
    # The busiest dynamic edge sets the times; all others get interpolated to them.
    t = np.unique(np.asarray(max(stamps, key=len), dtype=float))
    lo = max(min(s) for s in stamps)
    hi = min(max(s) for s in stamps)
    return t[(t >= lo) & (t <= hi)]


def poses_at(traj: Trajectory, times: np.ndarray, where: str) -> np.ndarray:
    """SE(3)-interpolated poses at ``times``; InputError when a time lies outside the poses' span."""
    from threedeg.geometry import interpolate_poses

    times = np.asarray(times, dtype=float)
    t = traj.timestamps
    if len(times) == 0:
        return np.zeros((0, 4, 4))
    lo, hi = float(times.min()), float(times.max())
    if len(t) == 0 or lo < t[0] - COVER_TOLERANCE_S or hi > t[-1] + COVER_TOLERANCE_S:
        span = f"{t[0]:.3f}…{t[-1]:.3f} s" if len(t) else "nothing"
        outside = int(np.sum((times < t[0] - COVER_TOLERANCE_S) | (times > t[-1] + COVER_TOLERANCE_S)))
        raise InputError(f"{where}: poses cover {span} but the scans span {lo:.3f}…{hi:.3f} s "
                         f"({outside} of {len(times)} scans outside)")
    if len(t) == 1:
        return np.broadcast_to(traj.poses[0], (len(times), 4, 4)).copy()
    return interpolate_poses(t, traj.poses, np.clip(times, t[0], t[-1]))
