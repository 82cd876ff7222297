"""``threedeg ros2``: the resident node (docs/design.md, "ROS 2 node").

The database is loaded and the registration map prepared once, before the first scan. A receiver thread takes
every PointCloud2 as it arrives and leaves it in a one-scan mailbox; the worker (the main thread) always takes the
newest, so under overload it works on the latest scan and counts the ones replaced before it got to them. Each
scan is decoded (a malformed one is skipped with one log line and a status entry), offered to the trigger
(``always``, ``junction`` as in ``threedeg run``, or ``request``) and, when it fires, located; a localized scan
publishes its pose with the scan's stamp, every attempt and skip a JSON status. SIGINT and SIGTERM stop it
between scans.
"""

from __future__ import annotations

import json
import os
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from threedeg.errors import InputError

NEEDS_EXTRA = "threedeg ros2 needs the 'ros2' extra: pip install 'threedeg[ros2]'"
_TOPIC = re.compile(r"^/?[A-Za-z_~][A-Za-z0-9_/]*$")


@dataclass(frozen=True)
class Topics:
    points: str = "/points"
    pose: str = "/initialpose"
    status: str = "/threedeg/status"
    lost: str = "/threedeg/tracking_lost"
    request: str = "/threedeg/relocalize"

    def __post_init__(self):
        for name, value in vars(self).items():
            if not _TOPIC.match(value) or "//" in value or value.endswith("/"):
                raise InputError(f"--{name.replace('_', '-')} '{value}' is not a ROS 2 topic name")


def dds_topic(ros_topic: str) -> str:
    """rmw's DDS topic of a ROS 2 topic: "rt" before the fully qualified name ("/points" → "rt/points")."""
    return "rt" + (ros_topic if ros_topic.startswith("/") else "/" + ros_topic)


def domain_id_of(value: int | None) -> int:
    """--domain-id, else ROS_DOMAIN_ID, else 0; DDS domains are 0…232."""
    where = "--domain-id"
    if value is None:
        raw = os.environ.get("ROS_DOMAIN_ID", "").strip()
        if not raw:
            return 0
        where = "ROS_DOMAIN_ID"
        try:
            value = int(raw)
        except ValueError:
            raise InputError(f"ROS_DOMAIN_ID '{raw}' is not a number") from None
    if not 0 <= value <= 232:
        raise InputError(f"{where} {value} is out of the DDS range 0…232")
    return value


class Mailbox:
    """One slot: a new scan replaces an unprocessed one (counted as dropped)."""

    def __init__(self):
        self._cond = threading.Condition()
        self._item = None
        self.received = 0
        self.dropped = 0

    def put(self, msg) -> None:
        with self._cond:
            self.dropped += self._item is not None
            self._item = (self.received, time.monotonic(), msg)  # (index, when it came, the message)
            self.received += 1
            self._cond.notify()

    def take(self, timeout: float):
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item


class Bus:
    """The DDS side: the participant, the readers with the receiver thread, and the writers."""

    def __init__(self, domain_id: int, topics: Topics, mailbox: Mailbox, on_lost, on_request):
        from cyclonedds.core import (
            GuardCondition,
            InstanceState,
            Policy,
            Qos,
            ReadCondition,
            SampleState,
            ViewState,
            WaitSet,
        )
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic
        from cyclonedds.util import duration

        from threedeg.ros2 import messages as m

        xcdr1 = Policy.DataRepresentation(use_cdrv0_representation=True)  # what rmw_cyclonedds writes and reads
        # Best effort in: any publisher matches (a reliable one too). Keep-last 1 for scans: only the newest counts.
        scans_in = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1), Policy.Durability.Volatile, xcdr1)
        control_in = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(10), Policy.Durability.Volatile, xcdr1)
        # RViz's "2D Pose Estimate" QoS, which localization stacks subscribe with: reliable, volatile, depth 10.
        out = Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
                  Policy.History.KeepLast(10), Policy.Durability.Volatile, xcdr1)
        self.participant = dp = DomainParticipant(domain_id)
        # The asks first: a request that came with a scan is taken before it, so that scan answers it.
        self._readers = [
            (DataReader(dp, Topic(dp, dds_topic(topics.lost), m.Bool), qos=control_in),
             lambda msg: msg.data and on_lost()),
            (DataReader(dp, Topic(dp, dds_topic(topics.request), m.Empty), qos=control_in), lambda msg: on_request()),
            (DataReader(dp, Topic(dp, dds_topic(topics.points), m.PointCloud2), qos=scans_in), mailbox.put),
        ]
        self.pose_writer = DataWriter(dp, Topic(dp, dds_topic(topics.pose), m.PoseWithCovarianceStamped), qos=out)
        self.status_writer = DataWriter(dp, Topic(dp, dds_topic(topics.status), m.String), qos=out)
        self._waitset = WaitSet(dp)
        every = SampleState.Any | ViewState.Any | InstanceState.Any
        self._conditions = [ReadCondition(r, every) for r, _ in self._readers]
        for c in self._conditions:
            self._waitset.attach(c)
        self._wake = GuardCondition(dp)
        self._waitset.attach(self._wake)
        self._stop = threading.Event()
        self.undecodable = 0
        self._thread = threading.Thread(target=self._receive, name="threedeg-ros2-receiver", daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        from cyclonedds.util import duration

        while not self._stop.is_set():
            self._waitset.wait(duration(milliseconds=500))
            for reader, handle in self._readers:
                while not self._stop.is_set():
                    try:
                        got = reader.take(N=1)
                    except Exception:  # a message its type cannot decode (a truncated CDR stream): gone, counted
                        self.undecodable += 1
                        break
                    if not got:
                        break
                    if getattr(got[0], "sample_info", None) is not None and got[0].sample_info.valid_data:
                        handle(got[0])

    def close(self) -> None:
        self._stop.set()
        self._wake.set(True)
        self._thread.join(timeout=5)


def publish_pose(bus: Bus, stamp, frame_id: str, pose: np.ndarray, covariance: np.ndarray) -> None:
    from threedeg.geometry import matrix_to_quat
    from threedeg.ros2 import messages as m

    qx, qy, qz, qw = matrix_to_quat(pose[:3, :3])
    x, y, z = (float(v) for v in pose[:3, 3])
    msg = m.PoseWithCovarianceStamped(
        header=m.Header(stamp=m.Time(sec=int(stamp.sec), nanosec=int(stamp.nanosec)), frame_id=frame_id),
        pose=m.PoseWithCovariance(pose=m.Pose(position=m.Point(x, y, z),
                                              orientation=m.Quaternion(float(qx), float(qy), float(qz), float(qw))),
                                  covariance=[float(v) for v in np.asarray(covariance).reshape(36)]))
    bus.pose_writer.write(msg)


def publish_status(bus: Bus, record: dict) -> None:
    from threedeg.ros2 import messages as m

    bus.status_writer.write(m.String(data=json.dumps(record)))


def log(line: str) -> None:
    print(f"threedeg ros2: {line}", file=sys.stderr, flush=True)


class Asks:
    """What the lost and request topics asked for since the last scan (set by the receiver thread)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._lost = self._request = False

    def on_lost(self) -> None:
        with self._lock:
            self._lost = True

    def on_request(self) -> None:
        with self._lock:
            self._request = True

    def apply(self, trigger) -> None:
        with self._lock:
            lost, request, self._lost, self._request = self._lost, self._request, False, False
        if lost:
            trigger.tracking_lost()
        if request:
            trigger.request()


class Worker:
    """Decode, trigger, locate and answer one scan at a time (the main thread)."""

    def __init__(self, reloc, trigger, asks: Asks, topics: Topics, frame_id: str, top_k: int, recorder=None,
                 check_lidar: bool = True):
        self.reloc, self.trigger, self.asks, self.topics = reloc, trigger, asks, topics
        self.frame_id, self.top_k, self.recorder = frame_id, top_k, recorder
        self._lidar_tries = 0 if check_lidar else 3
        self._checking = threading.Lock()
        self.lidar_problem: str | None = None
        self.counts = {"attempts": 0, "localized": 0, "skipped": 0}

    def handle(self, item, bus: Bus, mailbox: Mailbox) -> dict | None:
        """The status record of one scan (None when the trigger let it pass), published with its pose."""
        from threedeg.ros2.messages import seconds_of
        from threedeg.ros2.pointcloud2 import cloud_of

        index, came, msg = item
        base = {"stamp": round(seconds_of(msg.header.stamp), 9), "scan": index, "frame_id": msg.header.frame_id}
        where = f"{self.topics.points} message {index}"
        try:
            cloud = cloud_of(msg, where)
        except InputError as exc:
            return self._skip(bus, mailbox, base, came, "malformed", str(exc))
        if self.lidar_problem:
            return self._skip(bus, mailbox, base, came, "lidar-mismatch", self.lidar_problem)
        record = self._answer(bus, mailbox, base, came, cloud.xyz, msg.header.stamp, where)
        self._check_lidar_aside(cloud)
        return record

    def _answer(self, bus: Bus, mailbox: Mailbox, base: dict, came: float, xyz: np.ndarray, stamp,
                where: str) -> dict | None:
        from threedeg.relocalize import TooFewPoints

        self.asks.apply(self.trigger)
        try:
            obs, fired = self._observe(xyz, where)
        except TooFewPoints as exc:
            return self._skip(bus, mailbox, base, came, "too-few-points", str(exc))
        if not fired:
            return None
        result = self.reloc.locate_observation(obs, self.top_k)
        self.trigger.report(result.success)
        record = {**base, "triggered": True, "trigger": self.trigger.reason, **result.to_json()}
        if result.success:
            record["covariance_diagonal"] = self._publish_pose(bus, stamp, obs, result)
        if self.recorder is not None:
            self.recorder.log_answer(base["scan"], base["stamp"], obs.points, result)
        self.counts["attempts"] += 1
        self.counts["localized"] += bool(result.success)
        self._finish(bus, mailbox, record, came)
        log(f"scan {base['scan']} (stamp {base['stamp']:.3f}): " + _describe(result))
        return record

    def _observe(self, xyz: np.ndarray, where: str):
        """(observation or None, whether the trigger fired); the descriptor runs only when the trigger needs it."""
        from threedeg.relocalize import TooFewPoints

        trig = self.trigger
        if trig.config.mode == "junction":
            obs = self.reloc.observe(xyz, where)
            return obs, trig.update(None if obs.classes is None else obs.classes.get("junction"))
        if not trig.update(None):
            return None, False
        try:
            return self.reloc.observe(xyz, where), True
        except TooFewPoints:
            if trig.reason == "request":
                trig.request()  # a blank scan is no attempt: the next one answers the request
            raise

    def _check_lidar_aside(self, cloud) -> None:
        """``_check_lidar`` in a thread of its own, one at a time: its first call imports for a second or more,
        which the worker must not wait for (under load it answered 2 scans of 40 at 20 Hz)."""
        if self._lidar_tries >= 3 or self._checking.locked():
            return

        def check() -> None:
            with self._checking:
                self._check_lidar(cloud)

        threading.Thread(target=check, name="threedeg-ros2-lidar-check", daemon=True).start()

    def _check_lidar(self, cloud) -> None:
        """As ``run`` does: scans of another sensor than the database's are refused (the first scans that show a
        known sensor decide)."""
        if self._lidar_tries >= 3:
            return
        from threedeg.io.lidar_detect import check_lidar_match, detect_lidar_or_none
        from threedeg.lidar import PRESETS

        self._lidar_tries += 1
        shown = detect_lidar_or_none([cloud])
        if shown is None or shown.name not in PRESETS:
            return
        self._lidar_tries = 3
        try:
            check_lidar_match(self.reloc.db.lidar, shown, f"{self.topics.points}: the database")
        except InputError as exc:
            self.lidar_problem = f"{exc} (give the robot's sensor with --lidar, or rebuild the database)"
            log(self.lidar_problem)

    def _publish_pose(self, bus: Bus, stamp, obs, result) -> list[float]:
        from threedeg.ros2.covariance import pose_covariance

        v = self.reloc.verification
        cov = pose_covariance(self.reloc.prepared, obs.points, result.pose, v.inlier_m, v.plane_m)
        publish_pose(bus, stamp, self.frame_id, result.pose, cov)
        return [float(f"{c:.6g}") for c in np.diag(cov)]

    def _skip(self, bus: Bus, mailbox: Mailbox, base: dict, came: float, reason: str, why: str) -> dict:
        record = {**base, "triggered": False, "success": False, "reason": reason, "skipped": why}
        self.counts["skipped"] += 1
        if self.recorder is not None:
            self.recorder.log_line(base["scan"], base["stamp"], f"scan {base['scan']} skipped: {why}")
        self._finish(bus, mailbox, record, came)
        log(f"scan {base['scan']} skipped ({reason}): {why}")
        return record

    def _finish(self, bus: Bus, mailbox: Mailbox, record: dict, came: float) -> None:
        record.update(received=mailbox.received, dropped=mailbox.dropped, undecodable=bus.undecodable,
                      latency_ms=round(1000 * (time.monotonic() - came), 3))
        publish_status(bus, record)


def _describe(result) -> str:
    if not result.success:
        return f"not localized ({result.reason}), {result.timing_ms.get('total', 0):.0f} ms"
    x, y, z = result.pose[:3, 3]
    return (f"localized at x={x:.2f} y={y:.2f} z={z:.2f} m, fitness {result.fitness:.2f}, "
            f"{result.timing_ms.get('total', 0):.0f} ms")


def serve(worker: Worker, bus: Bus, mailbox: Mailbox, stop: threading.Event, prepare_after_s: float = 1.0) -> None:
    """Answer scans until ``stop`` is set (by SIGINT or SIGTERM). The whole map's registration target is made
    after the first re-localization (which regional targets serve) or after ``prepare_after_s`` without a scan."""
    prepared, idle_since = worker.reloc.prepared, time.monotonic()
    while not stop.is_set():
        item = mailbox.take(timeout=0.2)
        if item is not None:
            worker.handle(item, bus, mailbox)
            idle_since = time.monotonic()
        if not prepared.registration_ready and prepared.preparing is None and (
                worker.counts["attempts"] or time.monotonic() - idle_since >= prepare_after_s):
            prepared.prepare_voxelmaps(background=True)


def _stop_on_signals(stop: threading.Event) -> dict:
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda *_: stop.set())
    return previous


def cmd_ros2(db: Path, domain_id: int | None = None, points: str = "/points", pose_topic: str = "/initialpose",
             status_topic: str = "/threedeg/status", lost_topic: str = "/threedeg/tracking_lost",
             request_topic: str = "/threedeg/relocalize", trigger: str = "junction", frame_id: str = "map",
             lidar: str | None = None, top_k: int = 10, config: Path | None = None, rerun: Path | None = None,
             rerun_spawn: bool = False) -> int:
    """``threedeg ros2``: serve until SIGINT/SIGTERM; exit 0 then."""
    from threedeg.config import load_settings
    from threedeg.database import PlaceDatabase
    from threedeg.relocalize import Relocalizer
    from threedeg.trigger import EventTrigger, TriggerConfig
    from threedeg.viz import check_recording_output, recording

    try:
        import cyclonedds  # noqa: F401
    except ImportError:
        raise InputError(NEEDS_EXTRA) from None
    topics = Topics(points, pose_topic, status_topic, lost_topic, request_topic)
    domain = domain_id_of(domain_id)
    trig = EventTrigger(TriggerConfig(mode=trigger))
    if top_k < 1:
        raise InputError(f"--top-k must be ≥ 1, not {top_k}")
    if not frame_id.strip():
        raise InputError("--frame-id must not be empty")
    if rerun is not None or rerun_spawn:
        rerun = check_recording_output(rerun, inputs=(db,), spawn=rerun_spawn)
    settings = load_settings(config)
    t0 = time.monotonic()
    mailbox, asks, stop, previous = Mailbox(), Asks(), threading.Event(), {}
    # On the wire first: DDS discovery runs while the database loads, and early scans wait in the mailbox.
    bus = Bus(domain, topics, mailbox, asks.on_lost, asks.on_request)
    try:
        database = PlaceDatabase.load(db, lidar=lidar, defer=True)  # every answer waits for its checks
        if trig.config.mode == "junction" and not database.model.has_classifier:
            raise InputError(f"{db}: the database's model ({database.model.variant}) has no classifier; "
                             "use --trigger always or request")
        reloc = Relocalizer(database, settings)
        with recording(rerun, rerun_spawn, database) as recorder:
            worker = Worker(reloc, trig, asks, topics, frame_id, top_k, recorder, check_lidar=lidar is None)
            log(f"ready in {time.monotonic() - t0:.2f} s: {len(database)} places, {dds_topic(topics.points)} on "
                f"domain {domain}, trigger {trig.config.mode}, poses on {topics.pose}")
            previous = _stop_on_signals(stop)  # from here on Ctrl-C and SIGTERM end it between scans
            serve(worker, bus, mailbox, stop)
    finally:
        bus.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    c = worker.counts
    log(f"stopped: {mailbox.received} scans received, {mailbox.dropped} dropped for newer ones, "
        f"{c['attempts']} re-localizations ({c['localized']} localized), {c['skipped']} skipped")
    return 0
