"""`threedeg ros2` against a robot over loopback DDS: messages in, answers out, latency, start-up and memory.

    python benchmarks/bench_ros2.py [--world tunnel] [--queries 40] [--located 100] [--messages 10000]
                                    [--rate 200] [--work DIR] [--db DB --seq SEQUENCE_DIR] [--starts 1]

Simulates WORLD (``tunnel``: a 500 m network; ``--queries`` scans with ground truth) and builds its database, or
takes ``--db`` and the first ``--queries`` scans of ``--seq`` (a sequence folder: scans and scans.tum), starts
``python -m threedeg.cli ros2 --db DB --trigger request`` on a random DDS domain (100–199) and plays the robot
from this process (threedeg.ros2.robot: PointCloud2 best effort, as a LiDAR driver publishes). What it measures:

- start-up: from launching the node to its ``ready`` line (the database loaded, the map prepared), and to its
  first answer (that scan published after a request, as soon as the node's readers matched); and, as a robot
  sees it, a node started with ``--trigger always`` while the robot streams the scans in turn at 10 Hz: from the
  launch to its first status and its first pose (``streaming_first_answer_s``; the robot already on the wire);
  with ``--starts N``, the first two over N starts of the node (``startups``: median, min, max); with
  ``--start-scans K`` the starts' first scans are the first K in turn, each beside what it costs the node once warm
  (``startups.per_scan``: a scan that one registration localizes and one that tries 24 places differ warm too);
- latency: ``--located`` scans, one at a time, each after a request on ``/threedeg/relocalize``: from the
  publish call to the PoseWithCovarianceStamped arriving on ``/initialpose`` (successes), and to the status
  (every attempt); median and p95, with the share localized within 0.5 m / 5° of the truth;
- memory over ``--messages`` messages at about ``--rate`` Hz: every one a real scan of the world, every 100th a
  requested (located) one, every 10th malformed (a header whose data is cut short); the node's VmRSS (from /proc) at
  the start, every tenth of the stream and the end, its peak (VmHWM), and what it counted (received, dropped for
  newer ones, skipped). Scans the trigger lets pass are decoded and counted, not located: that is what a node in
  request mode does with the scans between requests.

Prints one JSON object. Nothing is extrapolated: counts are those run. Timings include this process's own
publishing on the same cores (two here), so they are an upper bound of the node's own.
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from bench_stream import rss_mib  # the benchmarks folder is the script's own (sys.path[0])


def prepare(work: Path, world: str, queries: int, seq_dir: Path | None = None, db: Path | None = None):
    from threedeg.io.sequence import Sequence
    from threedeg.sim import simulate_sequence

    if seq_dir is not None and db is not None:  # your own database and the sequence folder of its scans
        seq = Sequence.open(seq_dir, need_poses=True)
        return [(seq.scan(i).xyz, seq.scan_poses.poses[i]) for i in range(min(len(seq), queries))], db
    seq_dir, db = work / f"{world}-seq", work / f"{world}-db"
    if not (seq_dir / "meta.json").exists():
        simulate_sequence(world, seq_dir, seed=11, queries=queries)
    if not (db / "database.json").exists():
        subprocess.run([sys.executable, "-m", "threedeg.cli", "build-db", "--map", str(seq_dir / "map.pcd"),
                        "--trajectory", str(seq_dir / "map_trajectory.tum"), "--out", str(db)], check=True,
                       stdout=sys.stderr)  # its summary line is not part of the JSON
    seq = Sequence.open(seq_dir, need_poses=True)
    return [(seq.scan(i).xyz, seq.scan_poses.poses[i]) for i in range(len(seq))], db


def start_node(db: Path, domain: int, log_path: Path):
    from threedeg.ros2.robot import Robot

    log = open(log_path, "w")
    robot = Robot(domain)  # on the wire before the node starts, as a robot's driver is
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "threedeg.cli", "ros2", "--db", str(db), "--domain-id",
                             str(domain), "--trigger", "request"], stderr=subprocess.PIPE, text=True)
    ready = None
    for line in proc.stderr:  # the node's first line says it is ready
        log.write(line)
        if "ready" in line:
            ready = time.monotonic() - t0
            break
    # Its stderr drained to the log from here on (a full pipe would stop the node).
    threading.Thread(target=lambda: [log.write(line) for line in proc.stderr], daemon=True).start()
    if ready is None or not robot.wait_for_node(60):
        raise SystemExit(f"the node did not start (see {log_path})")
    return proc, robot, t0, ready, log


def streaming_start(db: Path, domain: int, scans: list, log_path: Path, rate_hz: float = 10.0) -> dict:
    """A node launched into a robot's stream of the world's scans in turn (``--trigger always``): seconds from the
    launch to its first status (an attempt answered) and to its first pose."""
    from threedeg.ros2.robot import Robot

    robot = Robot(domain)
    stop, sent = threading.Event(), [0]

    def stream():
        while not stop.is_set():
            robot.publish(scans[sent[0] % len(scans)][0], 500.0 + sent[0] / rate_hz)
            sent[0] += 1
            stop.wait(1.0 / rate_hz)

    with open(log_path, "w") as log:
        t0 = time.monotonic()
        proc = subprocess.Popen([sys.executable, "-m", "threedeg.cli", "ros2", "--db", str(db), "--domain-id",
                                 str(domain), "--trigger", "always"], stderr=log, text=True)
        feeder = threading.Thread(target=stream, daemon=True)
        feeder.start()
        try:
            robot.wait_until(lambda r: bool(r.poses), 60.0)
        finally:
            stop.set()
            feeder.join()
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
    first_status = min((st["received_at"] for st in robot.statuses if st.get("triggered")), default=None)
    return {"streaming_first_answer_s": round(robot.poses[0][3] - t0, 3) if robot.poses else None,
            "streaming_first_status_s": None if first_status is None else round(first_status - t0, 3),
            "streaming_scans_sent": sent[0]}


def start_once(db: Path, domain: int, xyz: np.ndarray, log_path: Path) -> tuple[float, float | None, dict]:
    """One more start of the node, as the main run's: (seconds to ready, seconds to the first answer, its status)."""
    proc, robot, t0, ready, log = start_node(db, domain, log_path)
    try:
        _, _, got = one_answer(robot, xyz, 1.0)
        return ready, None if got is None else got[0]["received_at"] - t0, {} if got is None else got[0]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
        log.close()


def bytecode_cached() -> bool:
    """Whether threedeg's modules start from compiled bytecode (as an installed wheel's do; ``make install``
    compiles them): without it every start compiles the package first, ~0.1 s of the figures here."""
    import importlib.util

    import threedeg

    def fresh(source: Path) -> bool:  # the .pyc header's source mtime and size (PEP 552, timestamp-based)
        cached = Path(importlib.util.cache_from_source(str(source)))
        if not cached.is_file():
            return False
        head, st = cached.read_bytes()[:16], source.stat()
        return (int.from_bytes(head[8:12], "little") == int(st.st_mtime) & 0xFFFFFFFF
                and int.from_bytes(head[12:16], "little") == st.st_size & 0xFFFFFFFF)

    return all(fresh(p) for p in Path(threedeg.__file__).parent.rglob("*.py"))


def spread(values) -> dict:
    v = [x for x in values if x is not None]
    return {"n": len(v), "median": round(float(np.median(v)), 3), "min": round(min(v), 3),
            "max": round(max(v), 3)} if v else {"n": 0}


def percentiles(values) -> dict:
    v = np.asarray(values, dtype=float)
    if not len(v):
        return {"n": 0}
    return {"n": len(v), "median": round(float(np.median(v)), 1), "p95": round(float(np.percentile(v, 95)), 1),
            "max": round(float(v.max()), 1)}


def one_answer(robot, xyz: np.ndarray, stamp: float, timeout_s: float = 30.0):
    """Request, publish, wait: (ms to the status, ms to the pose or None, the status)."""
    robot.request()
    time.sleep(0.01)  # the request is on its way before the scan (the node takes asks first): the scan answers it
    n = len(robot.statuses)
    t = time.monotonic()
    robot.publish(xyz, stamp)
    if not robot.wait_until(lambda r: len(r.statuses) > n, timeout_s):
        return None, None, None
    status = robot.statuses[-1]
    pose = next((p for p in robot.poses if abs(p[0] - stamp) < 1e-6), None)
    if status.get("success") and pose is None:
        robot.wait_until(lambda r: any(abs(p[0] - stamp) < 1e-6 for p in r.poses), 5.0)
        pose = next((p for p in robot.poses if abs(p[0] - stamp) < 1e-6), None)
    to_pose = None if pose is None else 1000 * (pose[3] - t)
    return 1000 * (status["received_at"] - t), to_pose, (status, pose)


def measure_latency(robot, scans, located: int) -> dict:
    from threedeg.refine import relative_pose_error

    to_status, to_pose, right, each = [], [], 0, []
    for k in range(located):
        xyz, truth = scans[k % len(scans)]
        s_ms, p_ms, got = one_answer(robot, xyz, 1000.0 + k)
        each.append(None if got is None else round(s_ms, 1))
        if got is None:
            continue
        to_status.append(s_ms)
        if p_ms is not None:
            to_pose.append(p_ms)
            dt, dr = relative_pose_error(got[1][1], truth)
            right += dt < 0.5 and dr < 5.0
    return {"publish_to_pose_ms": percentiles(to_pose), "publish_to_status_ms": percentiles(to_status),
            "attempts": len(to_status), "localized_right": right, "requested": located,
            "publish_to_status_each_ms": each}


def stream(robot, proc, scans, messages: int, rate: float) -> dict:
    from threedeg.ros2.pointcloud2 import Layout, layout_of

    layouts = [layout_of(xyz) for xyz, _ in scans]
    robot.collect()
    before = robot.statuses[-1] if robot.statuses else {}
    samples = [(0, *rss_mib(proc.pid))]
    period, t_next = 1.0 / rate, time.monotonic()
    for i in range(messages):
        lay = layouts[i % len(layouts)]
        if i % 10 == 5:
            lay = Layout(**{**vars(lay), "data": lay.data[: len(lay.data) // 3]})  # malformed: cut short
        if i % 100 == 50:
            robot.request()
        robot.publish_layout(lay, 10_000.0 + 0.01 * i)
        if (i + 1) % max(messages // 10, 1) == 0:
            samples.append((i + 1, *rss_mib(proc.pid)))
        if i % 50 == 0:
            robot.collect()  # keep the robot's own reader drained
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))
    time.sleep(2.0)
    robot.collect()
    samples.append((messages, *rss_mib(proc.pid)))
    last = robot.statuses[-1] if robot.statuses else {}
    rss = [s[1] for s in samples]
    def delta(key):
        return None if key not in last else last[key] - before.get(key, 0)

    return {"messages": messages, "rate_hz": rate, "received": delta("received"), "dropped": delta("dropped"),
            "attempts": sum(s.get("triggered", False) for s in robot.statuses if s["scan"] > before.get("scan", -1)),
            "rss_mib": {"start": rss[0], "middle": rss[len(rss) // 2], "end": rss[-1], "peak": samples[-1][2],
                        "growth": round(rss[-1] - rss[1], 1)},
            "rss_samples": [{"messages": s[0], "rss": s[1]} for s in samples]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", default="tunnel")
    ap.add_argument("--queries", type=int, default=40)
    ap.add_argument("--located", type=int, default=100)
    ap.add_argument("--messages", type=int, default=10_000)
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "threedeg-bench-ros2")
    ap.add_argument("--db", type=Path, help="an existing database (with --seq: no simulation)")
    ap.add_argument("--seq", type=Path, help="the sequence folder of its scans (scans.tum: the truth)")
    ap.add_argument("--starts", type=int, default=1, help="starts measured (this machine's start varies by a third)")
    ap.add_argument("--start-scans", type=int, default=1,
                    help="the starts' first scans taken in turn from the first N (an easy scan and a hard one differ)")
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    scans, db = prepare(args.work, args.world, args.queries, args.seq, args.db)
    domain = 100 + random.randrange(100)
    streaming = streaming_start(db, domain, scans, args.work / "node-streaming.log")
    domain = 100 + (domain - 99) % 100  # a fresh domain: nothing of the first node's left on the wire
    starts, kinds = [], max(1, min(args.start_scans, len(scans)))
    for k in range(args.starts - 1):
        starts.append((k % kinds, *start_once(db, domain, scans[k % kinds][0], args.work / "node-start.log")))
        domain = 100 + (domain - 99) % 100
    proc, robot, t0, ready, log = start_node(db, domain, args.work / "node.log")
    try:
        last = (args.starts - 1) % kinds
        _, _, got = one_answer(robot, scans[last][0], 1.0)
        first = None if got is None else round(got[0]["received_at"] - t0, 3)
        out = {"world": str(args.seq) if args.seq else args.world, "scans": len(scans), "domain": domain,
               "bytecode_cached": bytecode_cached(), "startup_ready_s": round(ready, 3),
               "startup_first_answer_s": first, **streaming}
        starts.append((last, ready, first, {} if got is None else got[0]))
        out["startups"] = {"starts": len(starts), "ready_s": spread([r for _, r, _, _ in starts]),
                           "first_answer_s": spread([f for _, _, f, _ in starts])}
        out.update(measure_latency(robot, scans, max(args.located, kinds)))
        warm = out.pop("publish_to_status_each_ms")
        # Each first scan's start beside what the same scan costs the node once warm (its registrations differ).
        out["startups"]["per_scan"] = [
            {"scan": i, "first_answer_s": [round(f, 3) for j, _, f, _ in starts if j == i and f is not None],
             "localized": next((st.get("success") for j, _, _, st in starts if j == i), None),
             "warm_publish_to_status_ms": warm[i] if i < len(warm) else None} for i in range(kinds)]
        out["stream"] = stream(robot, proc, scans, args.messages, args.rate)
        out["stream"]["skipped_malformed"] = sum(s.get("reason") == "malformed" for s in robot.statuses)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
        time.sleep(0.5)  # the drain thread writes the last lines
        log.close()
    out["node_exit"] = proc.returncode
    lines = (args.work / "node.log").read_text().splitlines()
    out["node_summary"] = next((ln.strip() for ln in lines if "stopped:" in ln), None)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
