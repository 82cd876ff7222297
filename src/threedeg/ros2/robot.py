"""The robot's side of the wire, for the tests and the benchmark (and to try a node without a robot): it publishes
PointCloud2 as a LiDAR driver does and collects what the node answers. Needs the ``ros2`` extra."""

from __future__ import annotations

import json
import time

import numpy as np

from threedeg.ros2 import messages as m
from threedeg.ros2.node import Topics, dds_topic
from threedeg.ros2.pointcloud2 import Layout, layout_of


class Robot:
    def __init__(self, domain_id: int, topics: Topics = Topics()):
        from cyclonedds.core import Policy, Qos
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic
        from cyclonedds.util import duration

        xcdr1 = Policy.DataRepresentation(use_cdrv0_representation=True)
        reliable = Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100))
        sensor = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(5), Policy.Durability.Volatile, xcdr1)
        control = Qos(reliable, Policy.History.KeepLast(10), Policy.Durability.Volatile, xcdr1)
        answers = Qos(reliable, Policy.History.KeepLast(1000), Policy.Durability.Volatile, xcdr1)
        self.participant = dp = DomainParticipant(domain_id)
        self.clouds = DataWriter(dp, Topic(dp, dds_topic(topics.points), m.PointCloud2), qos=sensor)
        self.lost = DataWriter(dp, Topic(dp, dds_topic(topics.lost), m.Bool), qos=control)
        self.requests = DataWriter(dp, Topic(dp, dds_topic(topics.request), m.Empty), qos=control)
        self._poses = DataReader(dp, Topic(dp, dds_topic(topics.pose), m.PoseWithCovarianceStamped), qos=answers)
        self._status = DataReader(dp, Topic(dp, dds_topic(topics.status), m.String), qos=answers)
        self.poses: list = []
        self.statuses: list[dict] = []

    def wait_for_node(self, timeout_s: float = 20.0) -> bool:
        """True once the node's readers and writers have matched ours."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if (self.clouds.get_matched_subscriptions() and self._status.get_matched_publications()
                    and self.requests.get_matched_subscriptions() and self._poses.get_matched_publications()):
                return True
            time.sleep(0.005)  # fine enough not to add to a measured start
        return False

    def node_endpoints(self) -> dict:
        """What the node announced for each of its topics (cyclonedds DcpsEndpoint: topic_name, type_name, qos), as
        seen from here: what a ROS 2 node on the other side matches against."""
        mine = {"points": self.clouds, "lost": self.lost, "request": self.requests}
        found = {k: [w.get_matched_subscription_data(h) for h in w.get_matched_subscriptions()]
                 for k, w in mine.items()}
        for k, r in (("pose", self._poses), ("status", self._status)):
            found[k] = [r.get_matched_publication_data(h) for h in r.get_matched_publications()]
        return {k: v[0] for k, v in found.items() if v}

    def publish(self, xyz: np.ndarray, stamp_s: float, frame_id: str = "lidar", **layout) -> None:
        """The points as a PointCloud2 (``layout``: threedeg.ros2.pointcloud2.layout_of's options)."""
        self.publish_layout(layout_of(xyz, **layout), stamp_s, frame_id)

    def publish_layout(self, lay: Layout, stamp_s: float, frame_id: str = "lidar") -> None:
        fields = [m.PointField(f.name, int(f.offset), int(f.datatype), int(f.count)) for f in lay.fields]
        self.clouds.write(m.PointCloud2(header=m.Header(stamp=m.time_of(stamp_s), frame_id=frame_id),
                                        height=lay.height, width=lay.width, fields=fields,
                                        is_bigendian=lay.is_bigendian, point_step=lay.point_step,
                                        row_step=lay.row_step, data=lay.data, is_dense=lay.is_dense))

    def request(self) -> None:
        self.requests.write(m.Empty())

    def tracking_lost(self) -> None:
        self.lost.write(m.Bool(data=True))

    def collect(self) -> None:
        """Take what arrived: ``poses`` gains (stamp s, T_map_sensor, covariance 6×6, time received), ``statuses``
        the JSON objects with ``"received_at"`` added (time.monotonic())."""
        from threedeg.geometry import quat_to_matrix

        now = time.monotonic()
        for msg in self._poses.take(N=1000):
            p = msg.pose.pose
            T = np.eye(4)
            T[:3, :3] = quat_to_matrix([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w])
            T[:3, 3] = [p.position.x, p.position.y, p.position.z]
            self.poses.append((m.seconds_of(msg.header.stamp), T, np.reshape(msg.pose.covariance, (6, 6)), now,
                               msg.header.frame_id))
        for msg in self._status.take(N=1000):
            self.statuses.append({**json.loads(msg.data), "received_at": now})

    def wait_until(self, done, timeout_s: float) -> bool:
        """Collect until ``done(self)`` or the timeout."""
        end = time.monotonic() + timeout_s
        while True:
            self.collect()
            if done(self):
                return True
            if time.monotonic() > end:
                return False
            time.sleep(0.02)
