"""Your own data, end to end on a bag: simulate → bag → import → build-db → run, with the figures measured.

    python benchmarks/bench_own_data.py [--world tiny-tunnel] [--format ros1|sqlite3|mcap] [--work DIR]

Prints (and writes as JSON to DIR/own_data.json): PointCloud2 decode speed, import time, the LiDAR
detected, how the topology-derived labels agree with the simulator's, and for ``run --trigger always`` on
the bag: scans localized correctly (< 0.5 m and < 5° from the ground truth), and the time per scan.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--world", default="tiny-tunnel")
    ap.add_argument("--format", default="ros1", choices=["ros1", "sqlite3", "mcap"])
    ap.add_argument("--work", type=Path, default=None)
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="threedeg-own-data-"))
    work.mkdir(parents=True, exist_ok=True)

    from threedeg.evaluate.metrics import CLASSES, is_success
    from threedeg.geometry import pose_error, translation_error
    from threedeg.io.bag_writer import sequence_to_bag
    from threedeg.io.bags import BagSource
    from threedeg.io.importer import cmd_import
    from threedeg.io.sequence import Sequence
    from threedeg.sim import simulate_sequence

    sim = work / "sim"
    if not (sim / "meta.json").exists():
        simulate_sequence(a.world, sim, seed=0)
    bag = work / ("tunnel.bag" if a.format == "ros1" else f"tunnel-{a.format}")
    if not bag.exists():
        sequence_to_bag(sim, bag, a.format)

    src = BagSource(bag, "/points")
    t0 = time.perf_counter()
    n_points = sum(len(s.cloud) for s in src)
    decode_s = time.perf_counter() - t0

    imported = work / f"imported-{a.format}"
    if imported.exists():
        import shutil

        shutil.rmtree(imported)
    t0 = time.perf_counter()
    cmd_import(bag, imported, lidar_topic="/points", pose_topic="/odom", map=sim / "map.pcd")
    import_s = time.perf_counter() - t0
    seq, truth = Sequence.open(imported), Sequence.open(sim)
    derived, sim_labels = np.array(seq.labels), np.array(truth.labels)
    pose_err = max(translation_error(a_, b_) for a_, b_ in zip(seq.scan_poses.poses, truth.scan_poses.poses))

    from threedeg.pipeline import build_database
    from threedeg.relocalize import Relocalizer
    from threedeg.trigger import EventTrigger, TriggerConfig, run_stream

    t0 = time.perf_counter()
    db = build_database(seq.map.xyz, seq.map_trajectory, lidar=seq.lidar)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    records = list(run_stream(BagSource(bag, "/points"), Relocalizer(db), EventTrigger(TriggerConfig(mode="always"))))
    run_s = time.perf_counter() - t0
    correct = 0
    for r in records:
        if r.get("success"):
            T, G = np.array(r["pose"]), truth.scan_poses.poses[r["scan"]]
            correct += bool(is_success(*pose_error(T, G)))
    out = {
        "world": a.world, "format": a.format, "scans": len(records), "points": int(n_points),
        "decode_points_per_s": n_points / decode_s, "import_s": import_s,
        "lidar_detected": seq.lidar.name, "lidar_beams": seq.lidar.beams,
        "imported_pose_max_error_m": pose_err,
        "label_agreement": float(np.mean(derived == sim_labels)),
        "labels_sim": {k: int(np.sum(sim_labels == k)) for k in CLASSES},
        "labels_derived": {k: int(np.sum(derived == k)) for k in CLASSES},
        "build_db_s": build_s, "run_s_per_scan": run_s / max(len(records), 1),
        "run_correct": int(correct), "run_correct_rate": correct / max(len(records), 1),
    }
    (work / "own_data.json").write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
