"""Engine benchmark: database build rate, locate latency, peak memory, success rate, and the paper's
refinement settings on the same queries (issue 5).

    python benchmarks/bench_engine.py [--world tunnel] [--seed 101] [--work /tmp/threedeg-bench] [--threads 1]

Simulates the world once (cached in --work), builds the database in one subprocess and locates every
query scan in another (so each phase's peak RSS is its own, as on the robot), then prints one JSON object.
Goals: median ≤ 30 ms and p95 ≤ 60 ms on 2 cores, ≤ 400 MB RSS, ≥ 100 places/s build, success ≥ 0.95
(< 0.5 m and < 5°) on worlds the model was not trained on.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from threedeg.evaluate.metrics import is_success


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def phase_build(seq_dir: Path, db_dir: Path, threads: int) -> dict:
    from threedeg.database import load_model
    from threedeg.io.sequence import Sequence
    from threedeg.pipeline import build_database

    seq = Sequence.open(seq_dir, need_map=True)
    model = load_model(None)
    model.set_threads(threads)
    cloud = seq.map.xyz
    t, c = time.perf_counter(), time.process_time()
    db = build_database(cloud, seq.map_trajectory, model, lidar=seq.lidar)
    build_s = time.perf_counter() - t
    build_cpu_s = time.process_time() - c
    db.save(db_dir)
    return {"places": len(db), "map_points": len(cloud), "registration_map_points": len(db.map_points),
            "build_s": round(build_s, 3), "build_places_per_s": round(len(db) / build_s, 1),
            "build_cpu_ms_per_place": round(1000 * build_cpu_s / len(db), 2), "load_average_1min": os.getloadavg()[0],
            "build_peak_rss_mb": round(_peak_rss_mb(), 1)}


def phase_locate(seq_dir: Path, db_dir: Path, threads: int, top_k: int, refiner: str, limit: int) -> dict:
    from threedeg.config import Settings
    from threedeg.database import PlaceDatabase
    from threedeg.io.sequence import Sequence
    from threedeg.refine import relative_pose_error
    from threedeg.relocalize import Relocalizer

    seq = Sequence.open(seq_dir, need_poses=True)
    t = time.perf_counter()
    db = PlaceDatabase.load(db_dir)
    db.model.set_threads(threads)
    reloc = Relocalizer(db, Settings().replace(search={"refiner": refiner}, registration={"num_threads": threads}))
    reloc.prepare()  # per-query latency below: the map's preparation is in load_s
    load_s = time.perf_counter() - t
    n = len(seq) if limit <= 0 else min(limit, len(seq))
    scans = [seq.scan(i).xyz for i in range(n)]  # read before timing: latency is the engine's, not the disk's
    lat, cpu, parts, ok, wrong, missed, attempts, t_err, r_err = [], [], [], 0, 0, 0, [], [], []
    load_before = os.getloadavg()[0]
    for i in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        res = reloc.locate(scans[i], top_k=top_k)
        lat.append(1000 * (time.perf_counter() - t0))
        cpu.append(1000 * (time.process_time() - c0))
        parts.append([res.timing_ms[k] for k in ("descriptor", "search", "refine")])
        attempts.append(res.attempts)
        if not res.success:
            missed += 1
            continue
        dt, dr = relative_pose_error(res.pose, seq.scan_poses.poses[i])
        if is_success(dt, dr):
            ok += 1
            t_err.append(dt)
            r_err.append(dr)
        else:
            wrong += 1
    lat = np.asarray(lat)
    cpu = np.asarray(cpu)
    parts = np.asarray(parts)
    return {
        "refiner": refiner, "queries": n, "success_rate": round(ok / n, 4), "wrong": wrong, "not_localized": missed,
        "latency_ms": {"median": round(float(np.median(lat)), 2), "p95": round(float(np.percentile(lat, 95)), 2),
                       "mean": round(float(lat.mean()), 2), "max": round(float(lat.max()), 2)},
        # CPU time of this process per query (all its threads): what the latency would be on an idle machine
        # with one thread; the wall-clock figures above include waiting for cores other programs hold.
        "cpu_ms": {"median": round(float(np.median(cpu)), 2), "p95": round(float(np.percentile(cpu, 95)), 2)},
        "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "median_ms_by_stage": dict(zip(("descriptor", "search", "refine"),
                                       np.round(np.median(parts, axis=0), 2).tolist())),
        "registrations_per_query": {"mean": round(float(np.mean(attempts)), 2), "max": int(np.max(attempts))},
        "translation_error_median_m": round(float(np.median(t_err)), 4) if t_err else None,
        "rotation_error_median_deg": round(float(np.median(r_err)), 4) if r_err else None,
        "load_s": round(load_s, 3), "locate_peak_rss_mb": round(_peak_rss_mb(), 1),
    }


def phase_seeded(seq_dir: Path, db_dir: Path, limit: int) -> dict:
    """Refinement alone, engine vs the paper's settings, from the same good seeds: the nearest database place
    with the true relative yaw off by N(0, 3°) and the engine's floor-height correction, i.e. what a right
    retrieval and yaw would give. Separates the
    registration's cost and accuracy from the descriptor's (whose recall decides the success rate above)."""
    from threedeg.database import PlaceDatabase
    from threedeg.geometry import invert, yaw_of, yaw_pose
    from threedeg.refine import PaperRefineConfig, prepare_scan, refine, refine_paper, relative_pose_error, verify
    from threedeg.relocalize import Relocalizer

    seq = _open_sequence(seq_dir)
    db = PlaceDatabase.load(db_dir)
    reloc = Relocalizer(db)
    cfg, prepared = reloc.refine_config, reloc.prepared
    gate = reloc.verification
    rng = np.random.default_rng(0)
    n = len(seq) if limit <= 0 else min(limit, len(seq))
    rows = {"engine": [], "paper": []}
    for i in np.linspace(0, len(seq) - 1, n).astype(int):
        truth = seq.scan_poses.poses[i]
        points = reloc.clean(seq.scan(i).xyz)
        j = int(np.argmin(np.linalg.norm(db.poses[:, :3, 3] - truth[:3, 3], axis=1)))
        rel_yaw = yaw_of(invert(db.poses[j]) @ truth) + np.radians(rng.normal(0, 3.0))
        T0 = db.poses[j] @ yaw_pose(rel_yaw)
        T0[2, 3] += float(reloc._height_offsets(reloc.observe(points), np.array([j]))[0])  # the engine's seed height
        for name in rows:
            t, c = time.perf_counter(), time.process_time()
            scan = prepare_scan(points, cfg)
            if name == "engine":
                out = refine(prepared, scan, T0, 0.2, cfg, verification=gate)
                pose, ok = out.pose, out.verification.accepted
            else:
                pose = refine_paper(db.map_points, points, T0, db.poses[j][:3, 3], PaperRefineConfig())
                ok = verify(prepared, scan, pose, gate).accepted
            wall, cpu = 1000 * (time.perf_counter() - t), 1000 * (time.process_time() - c)
            dt, dr = relative_pose_error(pose, truth)
            rows[name].append((wall, cpu, ok and bool(is_success(dt, dr)), dt))
    out = {"queries": n}
    for name, r in rows.items():
        a = np.asarray(r, dtype=float)
        out[name] = {"wall_ms_median": round(float(np.median(a[:, 0])), 2),
                     "wall_ms_p95": round(float(np.percentile(a[:, 0], 95)), 2),
                     "cpu_ms_median": round(float(np.median(a[:, 1])), 2),
                     "success_rate": round(float(a[:, 2].mean()), 4),
                     "translation_error_median_m": round(float(np.median(a[:, 3])), 4)}
    out["paper_over_engine_cpu_median"] = round(out["paper"]["cpu_ms_median"] / out["engine"]["cpu_ms_median"], 2)
    return out


def _open_sequence(seq_dir: Path):
    from threedeg.io.sequence import Sequence

    return Sequence.open(seq_dir, need_poses=True)


def _sub(args: list[str]) -> dict:
    p = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    if p.returncode != 0:
        sys.stderr.write(p.stderr)
        raise SystemExit(f"phase {args[1]} failed")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--world", default="tunnel")
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--work", type=Path, default=Path("/tmp/threedeg-bench"))
    ap.add_argument("--threads", type=int, default=1, help="registration and onnxruntime threads per query")
    ap.add_argument("--top-k", type=int, default=10)
    ap.add_argument("--queries", type=int, default=0, help="locate at most this many scans (0: all)")
    ap.add_argument("--paper-queries", type=int, default=100, help="scans for the paper-settings run (0: all)")
    ap.add_argument("--seeded-queries", type=int, default=60, help="scans for the refinement-only comparison")
    ap.add_argument("--rebuild", action="store_true", help="rebuild the database even when it is cached")
    ap.add_argument("--phase", choices=["simulate", "build", "locate", "seeded"], help=argparse.SUPPRESS)
    ap.add_argument("--refiner", default="engine", help=argparse.SUPPRESS)
    a = ap.parse_args()
    seq_dir = a.work / f"{a.world}-{a.seed}" / "sequence"
    db_dir = a.work / f"{a.world}-{a.seed}" / "database"
    if a.phase == "simulate":
        from threedeg.sim import simulate_sequence

        simulate_sequence(a.world, seq_dir, seed=a.seed)
        print(json.dumps({"simulated": str(seq_dir)}))
        return
    if a.phase == "build":
        print(json.dumps(phase_build(seq_dir, db_dir, a.threads)))
        return
    if a.phase == "seeded":
        print(json.dumps(phase_seeded(seq_dir, db_dir, a.queries)))
        return
    if a.phase == "locate":
        print(json.dumps(phase_locate(seq_dir, db_dir, a.threads, a.top_k, a.refiner, a.queries)))
        return

    common = ["--world", a.world, "--seed", str(a.seed), "--work", str(a.work), "--threads", str(a.threads),
              "--top-k", str(a.top_k)]
    if not (seq_dir / "scans.tum").exists():
        # In a child too: Linux keeps a process's peak RSS across fork and exec, so a world simulated here
        # would be counted in every phase's peak.
        t = time.perf_counter()
        _sub(["--phase", "simulate", *common])
        print(f"simulated {a.world} (seed {a.seed}) in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    cached = db_dir.parent / "build.json"
    fresh = a.rebuild or not (db_dir / "database.json").exists() or not cached.exists()
    build = _sub(["--phase", "build", *common]) if fresh else json.loads(cached.read_text())
    cached.write_text(json.dumps(build))
    ours = _sub(["--phase", "locate", *common, "--queries", str(a.queries)])
    paper = _sub(["--phase", "locate", *common, "--refiner", "paper", "--queries", str(a.paper_queries)])
    ours_same = ours if a.paper_queries == a.queries else _sub(
        ["--phase", "locate", *common, "--queries", str(a.paper_queries)])
    seeded = _sub(["--phase", "seeded", *common, "--queries", str(a.seeded_queries)])
    meta = json.loads((seq_dir / "meta.json").read_text())
    travel = float(np.sum(np.linalg.norm(np.diff(np.loadtxt(seq_dir / "map_trajectory.tum")[:, 1:4], axis=0),
                                         axis=1)))
    from threedeg.database import load_model

    card = load_model(None).config.get("training", {})
    out = {
        "world": a.world, "seed": a.seed, "map_trajectory_m": round(travel, 1), "threads": a.threads,
        "top_k": a.top_k, "model_trained_on": card.get("train"), "generator": meta.get("generator"),
        **build,
        "locate": ours,
        "paper_refinement": paper,
        "paper_vs_engine_on_same_queries": {
            "queries": paper["queries"],
            "median_latency_ratio": round(paper["latency_ms"]["median"] / ours_same["latency_ms"]["median"], 2),
            "p95_latency_ratio": round(paper["latency_ms"]["p95"] / ours_same["latency_ms"]["p95"], 2),
            "refine_median_ratio": round(paper["median_ms_by_stage"]["refine"]
                                         / max(ours_same["median_ms_by_stage"]["refine"], 1e-6), 2),
            "success_rate": {"engine": ours_same["success_rate"], "paper": paper["success_rate"]},
            "wrong": {"engine": ours_same["wrong"], "paper": paper["wrong"]},
            "not_localized": {"engine": ours_same["not_localized"], "paper": paper["not_localized"]},
            "latency_ms": {"engine": ours_same["latency_ms"], "paper": paper["latency_ms"]},
        },
        "refinement_from_good_seeds": seeded,
        "goals": {"median_ms<=30": ours["latency_ms"]["median"] <= 30, "p95_ms<=60": ours["latency_ms"]["p95"] <= 60,
                  "rss_mb<=400": ours["locate_peak_rss_mb"] <= 400,
                  "build_places_per_s>=100": build["build_places_per_s"] >= 100,
                  "success>=0.95": ours["success_rate"] >= 0.95},
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
