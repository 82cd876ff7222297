"""Search latency against the number of places: is ranking a scan's hypotheses flat from 10³ to 10⁵ places?

    python benchmarks/bench_scaling.py [--places 1000,10000,100000] [--queries 50]

The place database is synthetic (what is measured is the search, not the map): N places along a line, their q
random unit vectors and w random yaw features of the shipped model's shapes, over a small corridor map; the
query is a real scan described by the shipped model. Timed per query: the index lookup (top candidate_pool in
q) and ``Relocalizer.rank`` (the lookup, the yaw of every pooled place, the seeds and their pre-scores) — the
steps whose cost could grow with N. Registration costs the same whatever N. Prints one JSON object. (Random q
are the index's worst case: real descriptors lie near a low-dimensional set, where a tree prunes better.)
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def corridor(length_m: float) -> np.ndarray:
    """A 4 × 3 m box corridor along x, 0.2 m point spacing (floor, walls, roof)."""
    x = np.arange(0.0, length_m, 0.2)
    s = np.arange(-2.0, 2.0, 0.2)
    h = np.arange(-1.0, 2.0, 0.2)
    grid = [(x, s, [-1.0]), (x, s, [2.0]), (x, [-2.0], h), (x, [2.0], h)]
    parts = [np.stack(np.meshgrid(*axes, indexing="ij"), -1) for axes in grid]
    return np.concatenate([p.reshape(-1, 3) for p in parts]).astype(np.float32)


def synthetic_db(n: int, model, rng):
    from threedeg.database import PlaceDatabase, model_folder
    from threedeg.refine import FitnessCalibration

    probe = model.describe(model.image(np.zeros((0, 3), np.float32)))
    q = rng.normal(size=(n, probe.q.shape[1])).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w = rng.normal(size=(n, *probe.w.shape[1:])).astype(np.float32)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * 0.5  # 0.5 m apart along the corridor
    cal = FitnessCalibration(0.85, 0.05, 0.05, 40.0, -34.0)
    return PlaceDatabase(poses, np.arange(n, dtype=np.int64), q, w, None, corridor(n * 0.5 + 40.0), model.lidar,
                         model, model_folder(model), floor_heights=np.full(n, 1.0, np.float32), calibration=cal)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--places", default="1000,10000,100000")
    ap.add_argument("--queries", type=int, default=50)
    a = ap.parse_args()
    import tempfile
    from pathlib import Path

    from threedeg.database import load_model
    from threedeg.io.sequence import Sequence
    from threedeg.refine import prepare_scan
    from threedeg.relocalize import Relocalizer
    from threedeg.sim import simulate_sequence

    rng = np.random.default_rng(0)
    model = load_model(None)
    with tempfile.TemporaryDirectory() as tmp:  # three real query scans to describe
        seq = Sequence.open(simulate_sequence("tiny-tunnel", Path(tmp) / "seq", seed=0, queries=3))
        scans = [seq.scan(i).xyz for i in range(len(seq))]
    rows = []
    for n in map(int, a.places.split(",")):
        db = synthetic_db(n, model, rng)
        t = time.perf_counter()
        reloc = Relocalizer(db)
        ready = time.perf_counter() - t
        obs = [reloc.observe(s) for s in scans]
        lookup, rank = [], []
        for i in range(a.queries):
            o = obs[i % len(obs)]
            probe = prepare_scan(o.points, reloc.refine_config).probe(reloc.search.prescore_points)
            t = time.perf_counter()
            db.index.query(o.q, reloc.search.candidate_pool)
            lookup.append(time.perf_counter() - t)
            t = time.perf_counter()
            reloc.rank(o, probe, 10)
            rank.append(time.perf_counter() - t)
        rows.append({"places": n, "index_ms_median": round(1e3 * float(np.median(lookup)), 3),
                     "rank_ms_median": round(1e3 * float(np.median(rank)), 3),
                     "rank_ms_p95": round(1e3 * float(np.percentile(rank, 95)), 3),
                     "spectra_cached": reloc._w_spectra is not None, "relocalizer_ready_s": round(ready, 2)})
        print(json.dumps(rows[-1]), flush=True)
        del db, reloc
    print(json.dumps({"benchmark": "scaling", "rows": rows}))


if __name__ == "__main__":
    main()
