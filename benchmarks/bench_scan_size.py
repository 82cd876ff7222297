"""Does a dense scan cost more? Locate latency per stage for the same places seen by sensors of 16 to 128 beams.

    python benchmarks/bench_scan_size.py [--world tunnel] [--seed 101] [--queries 40] [--lidars vlp16,os1-128]
                                         [--work /tmp/threedeg-bench-scan-size]

Simulates the world once (its map and query poses; cached in --work), then for each LiDAR: renders a scan at every
query pose against the world's mesh (the simulator's ray casting and noise, a seeded stream per scan), builds the
database of the same map for that LiDAR, and locates every scan in process after ``Relocalizer.prepare``. Prints one
JSON object: per LiDAR the points per scan, success (< 0.5 m, < 5°), wrong answers, and the median / p95 of the
whole locate and of its stages (``observe``: cleaning, range image and network; ``search``; ``refine``:
registrations and verification), with the registrations per query. The question is issue 17's: a 130k-point scan
should cost no more than a VLP-16 scan.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def percentiles(values) -> dict:
    v = np.asarray(values, dtype=float)
    return {"median": round(float(np.median(v)), 2), "p95": round(float(np.percentile(v, 95)), 2)} if len(v) else {}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="tunnel")
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--queries", type=int, default=40)
    ap.add_argument("--lidars", default="vlp16,os1-128")
    ap.add_argument("--work", type=Path, default=Path("/tmp/threedeg-bench-scan-size"))
    a = ap.parse_args(argv)

    from threedeg.geometry import rotation_error_deg, translation_error
    from threedeg.io.sequence import Sequence
    from threedeg.lidar import resolve_lidar
    from threedeg.pipeline import build_database
    from threedeg.relocalize import Relocalizer
    from threedeg.sim import simulate_sequence
    from threedeg.sim.raycast import Raycaster, ScanCaster, scan_rng
    from threedeg.sim.worlds import make_preset_world

    seq_dir = a.work / f"{a.world}-{a.seed}"
    if not (seq_dir / "meta.json").exists():
        simulate_sequence(a.world, seq_dir, seed=a.seed, queries=a.queries)
    seq = Sequence.open(seq_dir, need_map=True, need_poses=True)
    poses = seq.scan_poses.poses[: a.queries]
    raycaster = Raycaster(make_preset_world(a.world, a.seed).mesh)
    out = {"benchmark": "scan_size", "world": f"{a.world} seed {a.seed}", "places_map_points": len(seq.map),
           "queries": len(poses), "lidars": []}
    for name in a.lidars.split(","):
        lidar = resolve_lidar(name)
        caster = ScanCaster(raycaster, lidar)
        # Stream 7: apart from the simulator's own streams, the same scans for every run.
        scans = [caster.scan(p, scan_rng(a.seed, 7, i)).xyz for i, p in enumerate(poses)]
        t = time.perf_counter()
        db = build_database(seq.map.xyz, seq.map_trajectory, None, lidar=lidar)
        build_s = time.perf_counter() - t
        reloc = Relocalizer(db).prepare()
        reloc.locate(scans[0])  # first-call costs out of the timings
        totals, observe, search, refine, regs, ok, wrong = [], [], [], [], [], 0, 0
        for xyz, truth in zip(scans, poses):
            t = time.perf_counter()
            obs = reloc.observe(xyz)
            t_obs = time.perf_counter() - t
            res = reloc.locate_observation(obs, 10)
            totals.append(1000 * (time.perf_counter() - t))
            observe.append(1000 * t_obs)
            search.append(res.timing_ms["search"])
            refine.append(res.timing_ms["refine"])
            regs.append(res.attempts)
            if res.success:
                good = translation_error(res.pose, truth) < 0.5 and rotation_error_deg(res.pose, truth) < 5.0
                ok += good
                wrong += not good
        row = {"lidar": lidar.name, "beams": lidar.beams, "points_per_scan": int(np.median([len(s) for s in scans])),
               "success": round(ok / len(scans), 3), "wrong": wrong, "total_ms": percentiles(totals),
               "observe_ms": percentiles(observe), "search_ms": percentiles(search), "refine_ms": percentiles(refine),
               "registrations_per_query": round(float(np.mean(regs)), 2), "build_s": round(build_s, 1)}
        out["lidars"].append(row)
        print(json.dumps(row), flush=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
