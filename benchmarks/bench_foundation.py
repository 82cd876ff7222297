"""Foundation speed: projecting a 30k-point scan, partitioning a 1.6 M-point map into 1000 submaps.

    python benchmarks/bench_foundation.py [--submaps 1000] [--points 1600000]

Prints JSON, with the load average beside the times (other work on the machine slows them). Goals (issue 2):
projection ≤ 2 ms; partition ≤ 10 s on 2 cores. "cut_ms_per_submap_1_thread" is the median over the submaps
cut one at a time on one thread (the cost per place that bounds the database build rate, issue 5).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from threedeg.lidar import resolve_lidar
from threedeg.partition import MapPartitioner, PartitionConfig
from threedeg.projection import RangeImageSpec, project


def tunnel_map(n_points: int, length: float, seed: int = 0) -> np.ndarray:
    """Points on a 5 m × 4 m box tunnel with a sinuous centre-line (a stand-in for a SLAM map)."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(0, length, n_points)
    side = rng.integers(0, 4, n_points)
    a = rng.uniform(0, 1, n_points)
    lateral = np.where(side == 0, -2.5, np.where(side == 1, 2.5, -2.5 + 5 * a))
    z = np.where(side < 2, 4 * a, np.where(side == 2, 0.0, 4.0))
    bend = 15.0 * np.sin(s / 40.0)
    return np.column_stack([s, bend + lateral, z + rng.normal(0, 0.02, n_points)]).astype(np.float32)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=1_600_000)
    ap.add_argument("--submaps", type=int, default=1000)
    ap.add_argument("--length", type=float, default=500.0)
    args = ap.parse_args()
    lidar = resolve_lidar("vlp16")

    rng = np.random.default_rng(1)
    scan = tunnel_map(30_000, 60.0)
    scan[:, 0] -= 30.0
    scan[:, 2] -= 0.6
    times = {}
    for name, spec in (("44x720", RangeImageSpec.from_lidar(lidar)), ("16x1800", RangeImageSpec.beams(lidar))):
        project(scan, spec)
        reps = []
        for _ in range(200):
            t = time.perf_counter()
            project(scan, spec)
            reps.append(time.perf_counter() - t)
        times[name] = round(1e3 * float(np.median(reps)), 3)

    pts = tunnel_map(args.points, args.length)
    s = np.linspace(0, args.length, args.submaps)
    poses = np.tile(np.eye(4), (args.submaps, 1, 1))
    poses[:, 0, 3] = s
    poses[:, 1, 3] = 15.0 * np.sin(s / 40.0) + rng.normal(0, 0.3, args.submaps)
    poses[:, 2, 3] = 0.6
    t0 = time.perf_counter()
    part = MapPartitioner(pts, lidar, PartitionConfig(workers=2))
    t1 = time.perf_counter()
    subs = part.submaps(poses)
    t2 = time.perf_counter()
    one = []
    for pose in poses[:: max(1, len(poses) // 200)]:
        t = time.perf_counter()
        part.submap(pose)
        one.append(time.perf_counter() - t)
    print(json.dumps({
        "cpu_count": os.cpu_count(),
        "project_30k_ms_median": times,
        "partition": {"map_points": args.points, "submaps": args.submaps, "prepare_s": round(t1 - t0, 2),
                      "cut_s": round(t2 - t1, 2), "total_s": round(t2 - t0, 2),
                      "cut_ms_per_submap_1_thread": round(1e3 * float(np.median(one)), 2),
                      "mean_points_per_submap": int(np.mean([len(x) for x in subs]))},
        "load_average_1min": round(os.getloadavg()[0], 2),
        "goals": {"project_ms": 2.0, "partition_total_s": 10.0},
    }, indent=2))


if __name__ == "__main__":
    main()
