"""Cold start and build: what a user pays before the first answer, and to make a database.

    python benchmarks/bench_cold.py --map MAP --trajectory TRAJ --scan SCAN [SCAN ...] [--work DIR] [--runs 5]
                                    [--reuse] [--json]

1. ``threedeg build-db`` on the map in a subprocess: wall time, places per second, peak RSS (the child's).
2. ``threedeg locate --db DB SCAN --json`` as a fresh process, ``--runs`` times: wall time per process (median),
   and the same steps timed in-process in a fresh interpreter: imports, ``PlaceDatabase.load``, the
   ``Relocalizer`` (the map prepared for registration), the first ``locate``. With several scans, each is its own
   set of runs (``per_scan``: a scan the first seed localizes costs less than one that tries many places), and
   the medians are over all of them.

Any map works. The issue's figure is for a 2.8 km mine layout at ~5 M points; the scale analog here is
``threedeg simulate mine-large`` (2.3 km of drifts, 3.75 km of route, 3108 places, 8.9 M points; the ``mine``
preset is 0.5 km). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STEPS = r"""
import json, sys, time
t0 = time.perf_counter()
from threedeg.database import PlaceDatabase
from threedeg.io import read_points
from threedeg.relocalize import Relocalizer
t1 = time.perf_counter()
db = PlaceDatabase.load(sys.argv[1], defer=True)  # as `threedeg locate` loads it
t2 = time.perf_counter()
reloc = Relocalizer(db)
t3 = time.perf_counter()
res = reloc.locate(read_points(sys.argv[2]).xyz)
t4 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "load_s": t2 - t1, "prepare_s": t3 - t2, "first_locate_s": t4 - t3,
                  "places": len(db), "registration_points": len(db.map_points), "localized": res.success,
                  "registrations": res.attempts}))
"""


def threedeg(*args) -> list[str]:
    return [sys.executable, "-m", "threedeg.cli", *map(str, args)]


def child_peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0  # Linux: KiB


def build(map_path: Path, traj: Path, db: Path) -> dict:
    t = time.perf_counter()
    p = subprocess.run(threedeg("build-db", "--map", map_path, "--trajectory", traj, "--out", db),
                       capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise SystemExit(p.stderr.strip())
    header = json.loads((db / "database.json").read_text())
    places = header["places"]
    return {"places": places, "map_points_input": header["meta"]["map_points_input"],
            "build_s": round(wall, 2), "build_places_per_s": round(places / wall, 1),
            "build_seconds": header["meta"]["build_seconds"], "build_peak_rss_mb": round(child_peak_rss_mb(), 1),
            "fitness_gate": header["calibration"]["gate"]}


def cold(db: Path, scans: list[Path], runs: int) -> dict:
    walls, steps, per_scan = [], [], []
    for scan in scans:
        mine_walls, mine_steps = [], []
        for _ in range(runs):
            t = time.perf_counter()
            p = subprocess.run(threedeg("locate", "--db", db, scan, "--json"), capture_output=True, text=True)
            mine_walls.append(time.perf_counter() - t)
            if p.returncode not in (0, 1):
                raise SystemExit(p.stderr.strip())
            s = subprocess.run([sys.executable, "-c", STEPS, str(db), str(scan)], capture_output=True, text=True,
                               check=True)
            mine_steps.append(json.loads(s.stdout))
        walls += mine_walls
        steps += mine_steps
        per_scan.append({"scan": scan.name, "cold_locate_s": round(statistics.median(mine_walls), 3),
                         "first_locate_s": round(statistics.median(x["first_locate_s"] for x in mine_steps), 3),
                         "registrations": mine_steps[0]["registrations"], "localized": mine_steps[0]["localized"]})
    med = {k: round(statistics.median(s[k] for s in steps), 3) for k in steps[0] if k.endswith("_s")}
    return {"cold_locate_s": {"median": round(statistics.median(walls), 3), "min": round(min(walls), 3)},
            "in_process_s": med, "registration_points": steps[0]["registration_points"],
            "localized": steps[0]["localized"], "per_scan": per_scan,
            "load_average_1min": round(os.getloadavg()[0], 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", type=Path, required=True)
    ap.add_argument("--trajectory", type=Path, required=True)
    ap.add_argument("--scan", type=Path, nargs="+", required=True, help="one or more scans (each a cold process)")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "threedeg-cold")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--reuse", action="store_true", help="keep the database in --work when it is there")
    ap.add_argument("--json", action="store_true", help="(the output is always JSON)")
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    db = a.work / "db"
    out = {}
    if not (a.reuse and (db / "database.json").exists()):
        out["build"] = build(a.map, a.trajectory, db)
    out.update(cold(db, a.scan, a.runs))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
