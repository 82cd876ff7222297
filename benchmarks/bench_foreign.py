"""Foreign maps: re-localization on maps made the way other tools make them, queried as a user would.

    python benchmarks/bench_foreign.py [--json] [--work DIR] [--queries N] [--worlds NAME,...] [--data DIR]

A user's map is somebody else's map: a FAST-LIO / LIO-SAM voxel map, a drifting SLAM run with people walking
through it, a real scanned point cloud. Each world here is (geometry, map style, query sensor, platform, query
offset, place spacing). For each one this

1. makes the sequence with ``threedeg.sim.simulate_sequence`` (what ``threedeg simulate --map-style …`` runs):
   the map and its trajectory as the mapping tool would leave them, and query scans ray-cast against the true
   world with ground truth in the map's frame (threedeg.sim.map_styles);
2. builds the database with the CLI, as a user would: ``threedeg build-db --map … --trajectory … --lidar …``;
3. locates every query scan in-process (``Relocalizer(PlaceDatabase.load(db)).locate(points)``, default settings,
   top-k 10), timing each call.

Scored per world: ``success`` (localized within 0.5 m and 5° of the truth, of all queries), ``wrong_rate``
(localized but outside that, of the localized answers; ``wrong`` is the count), ``recall_at_10`` (a candidate
place within 3 m of the truth among the 10), ``median_ms`` / ``p95_ms`` (wall time of ``locate``), ``reasons``
(why the misses were not localized, plus ``wrong``), success by distance to the nearest place, and the build.

Blind worlds (``BLIND_WORLDS``) are for measuring only: never trained or tuned on, their failures not studied.
They are reported apart (``blind`` / ``open`` summaries). Generated worlds and databases are cached in ``--work``
(default ``work/foreign`` under the system temp folder) and reused while their recipe is unchanged.
Data (meshes, the Jinchuan scan, cave tiles): ``--data``, else ``$THREEDEG_DATA``, else ``../shared/data`` beside
the checkout; a world whose data is missing is reported as skipped.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OK_M, OK_DEG, RECALL_M = 0.5, 5.0, 3.0


@dataclass(frozen=True)
class ForeignWorld:
    name: str
    geometry: str  # a preset name, or a path under the data root
    style: dict  # threedeg.sim.map_styles.resolve_map_style keywords, with "name"
    lidar: str = "vlp16"
    platform: str = "ground"
    query_offset_m: float = 2.0
    spacing_m: float = 1.0
    seed: int = 0
    scale: float | None = None
    up_axis: str | None = None
    queries: int = 60
    note: str = ""
    extra: dict = field(default_factory=dict)
    survey: bool = False  # the geometry is first sampled as a survey scan (a .pcd), which then is the world


# Seeds 31–52 are used nowhere else (training, validation and other benchmarks use 0–9 and 101).
WORLDS: list[ForeignWorld] = [
    ForeignWorld("tiny-voxel", "tiny-tunnel", {"name": "voxel-centroid", "voxel_m": 0.2}, query_offset_m=2.0,
                 seed=31, queries=40, note="small and fast: a 70 m drift with a branch"),
    ForeignWorld("tunnel-slam-hdl32", "tunnel", {"name": "slam", "ghosts_per_100m": 2.0, "unmapped_per_100m": 1.0},
                 lidar="hdl32e", query_offset_m=3.0, spacing_m=2.0, seed=32),
    ForeignWorld("winding-voxel-os0-aerial", "winding", {"name": "voxel-centroid", "voxel_m": 0.1},
                 lidar="os0-64", platform="aerial", query_offset_m=2.0, seed=33),
    ForeignWorld("gm-kum-slam", "mines/gm-kum/GM-KUM.stl", {"name": "slam", "ghosts_per_100m": 2.0},
                 query_offset_m=3.0, seed=34),
    ForeignWorld("gm-kum-default", "mines/gm-kum/GM-KUM.stl", {"name": "default"}, query_offset_m=3.0, seed=34,
                 note="control: gm-kum-slam's world and queries, today's simulated map"),
    ForeignWorld("gm-kum-scanned", "mines/gm-kum/GM-KUM.stl", {"name": "scanned"}, query_offset_m=3.0, seed=37,
                 note="the mesh's surface sampled as a survey scan (8 cm, uneven, 1 cm noise): an open scanned map"),
    ForeignWorld("pittsburgh-voxel-5m", "mines/pittsburgh/pittsburgh_mine.dae", {"name": "voxel-centroid",
                 "voxel_m": 0.25}, query_offset_m=5.0, spacing_m=5.0, seed=35,
                 note="room and pillar: aliasing; places 5 m apart"),
    ForeignWorld("cave-slam-os1", "tiles/subt-cave/type_b", {"name": "slam", "unmapped_per_100m": 1.0},
                 lidar="os1-128", query_offset_m=2.0, spacing_m=2.0, seed=36, scale=0.311, up_axis="y"),
    ForeignWorld("tunnel-slam-os0-aerial", "tunnel", {"name": "slam", "voxel_m": 0.1}, lidar="os0-64",
                 platform="aerial", query_offset_m=3.0, spacing_m=3.0, seed=51,
                 note="an open world of blind-tunnel-slam-aerial's kind (another seed), to study that kind on"),
    ForeignWorld("mine-slam-vlp16", "mine", {"name": "slam", "ghosts_per_100m": 2.0, "unmapped_per_100m": 1.0},
                 query_offset_m=5.0, spacing_m=2.0, seed=52,
                 note="an open world of blind-mine-slam's kind (another seed), to study that kind on"),
    ForeignWorld("jinchuan-os1-128", "mines/jinchuan/2025-04-21-11-04-46.pcd", {"name": "scanned"},
                 lidar="os1-128", query_offset_m=3.0, seed=41,
                 note="the real scanned map itself; queries rendered from its splats (blind until 21 Dec)"),
    ForeignWorld("jinchuan-vlp16", "mines/jinchuan/2025-04-21-11-04-46.pcd", {"name": "scanned"},
                 query_offset_m=3.0, seed=42),
    ForeignWorld("blind-mine-slam", "mine", {"name": "slam", "ghosts_per_100m": 2.0, "unmapped_per_100m": 1.0},
                 query_offset_m=5.0, spacing_m=2.0, seed=47),
    ForeignWorld("blind-tunnel-slam-aerial", "tunnel", {"name": "slam", "voxel_m": 0.1}, lidar="os0-64",
                 platform="aerial", query_offset_m=3.0, spacing_m=3.0, seed=48),
    # Made when the Jinchuan worlds were opened for study: scanned point maps whose queries come from their
    # splats, as Jinchuan's do, of geometry no training used.
    ForeignWorld("blind-survey-winding-os1-128", "winding", {"name": "scanned"}, lidar="os1-128",
                 query_offset_m=3.0, seed=49, survey=True,
                 note="the winding preset sampled as a survey scan; queries rendered from its splats"),
    ForeignWorld("blind-survey-tunnel-vlp16", "tunnel", {"name": "scanned"}, query_offset_m=3.0, seed=50,
                 survey=True),
]
# Never trained or tuned on; their failures are not to be studied (scores only).
BLIND_WORLDS = ("blind-mine-slam", "blind-tunnel-slam-aerial", "blind-survey-winding-os1-128",
                "blind-survey-tunnel-vlp16")
OFF_BINS_M = (0.0, 1.0, 2.0, 3.0, 5.0, np.inf)


def data_root(arg: Path | None) -> Path:
    if arg is not None:
        return Path(arg)
    if os.environ.get("THREEDEG_DATA"):
        return Path(os.environ["THREEDEG_DATA"])
    return ROOT.parent / "shared" / "data"


def _recipe(w: ForeignWorld, queries: int) -> dict:
    """What a cached world was made from: its spec, the query count and the simulator's source (a change to the
    simulator remakes the worlds; one to the engine reuses them)."""
    import hashlib

    import threedeg.sim

    sim = hashlib.sha256()
    for f in sorted(Path(threedeg.sim.__file__).parent.glob("*.py")):
        sim.update(f.name.encode() + f.read_bytes())
    return {**asdict(w), "queries": queries, "simulator_sha256": sim.hexdigest()}


def _engine_sha256() -> str:
    """The source a database is made by (everything but the simulator, and the shipped model's files): a change to it
    rebuilds the cached databases, since their calibration is part of what is measured."""
    import hashlib

    import threedeg

    pkg = Path(threedeg.__file__).parent
    h = hashlib.sha256()
    model = pkg / "data" / "models" / "default"
    for f in [*sorted(pkg.rglob("*.py")), *sorted(p for p in model.iterdir() if p.suffix in (".json", ".onnx"))]:
        if "sim" not in f.relative_to(pkg).parts[:1]:
            h.update(str(f.relative_to(pkg)).encode() + f.read_bytes())
    return h.hexdigest()


def prepare(w: ForeignWorld, work: Path, data: Path, queries: int, log) -> tuple[Path, Path, float, float] | str:
    """The world's sequence and database (made, or reused when the recipe matches); a reason string to skip."""
    from threedeg.sim import simulate_sequence
    from threedeg.sim.map_styles import resolve_map_style
    from threedeg.sim.worlds import WORLD_PRESETS

    folder = work / w.name
    seq, db = folder / "seq", folder / "db"
    recipe = _recipe(w, queries)
    stamp = folder / "recipe.json"
    engine, engine_stamp = _engine_sha256(), folder / "engine.sha256"
    if stamp.exists() and json.loads(stamp.read_text()) == recipe and (seq / "meta.json").exists():
        times = json.loads((folder / "times.json").read_text())
        if (db / "database.json").exists() and engine_stamp.exists() and engine_stamp.read_text() == engine:
            return seq, db, times["simulate_s"], times["build_s"]
        build_s = _build_db(w, seq, db, log)
        if isinstance(build_s, str):
            return build_s
        times["build_s"] = build_s
        (folder / "times.json").write_text(json.dumps(times))
        engine_stamp.write_text(engine)
        return seq, db, times["simulate_s"], build_s
    if w.geometry in WORLD_PRESETS:
        source: str | Path = w.geometry
    else:
        source = data / w.geometry
        if not source.exists():
            return f"missing data: {source}"
    folder.mkdir(parents=True, exist_ok=True)
    stamp.unlink(missing_ok=True)
    if w.survey:
        source = survey_scan(source, w, folder / "survey.pcd")
    style = resolve_map_style(w.style["name"], **{k: v for k, v in w.style.items() if k != "name"})
    log(f"{w.name}: simulating ({w.geometry}, {style.name}, {w.lidar}, {w.platform})")
    t0 = time.perf_counter()
    simulate_sequence(source, seq, seed=w.seed, lidar=w.lidar, platform=w.platform, spacing=w.spacing_m,
                      scale=w.scale, up_axis=w.up_axis, queries=queries, map_style=style,
                      query_offset_m=w.query_offset_m)
    sim_s = time.perf_counter() - t0
    build_s = _build_db(w, seq, db, log)
    if isinstance(build_s, str):
        return build_s
    (folder / "times.json").write_text(json.dumps({"simulate_s": sim_s, "build_s": build_s}))
    stamp.write_text(json.dumps(recipe))
    engine_stamp.write_text(engine)
    return seq, db, sim_s, build_s


def survey_scan(source: str | Path, w: ForeignWorld, out: Path) -> Path:
    """The world's surface as a survey scanner leaves it, written as a point map (the world of a ``survey`` world)."""
    from threedeg.io.pointcloud import write_points
    from threedeg.sim.map_styles import SURVEY_SPACING_M, surface_scan
    from threedeg.sim.worlds import load_world

    world = load_world(source, seed=w.seed, scale=w.scale, up_axis=w.up_axis)
    write_points(out, surface_scan(world.mesh, np.random.default_rng([w.seed, 21]), SURVEY_SPACING_M))
    return out


def _build_db(w: ForeignWorld, seq: Path, db: Path, log) -> float | str:
    """``threedeg build-db`` as a user runs it; its wall time, or why it failed."""
    log(f"{w.name}: build-db")
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "threedeg.cli", "build-db", "--map", str(seq / "map.pcd"), "--trajectory",
           str(seq / "map_trajectory.tum"), "--out", str(db), "--lidar", w.lidar]
    run = subprocess.run(cmd, capture_output=True, text=True)
    if run.returncode != 0:
        return f"build-db failed: {run.stderr.strip()[-300:]}"
    return time.perf_counter() - t0


def score(w: ForeignWorld, seq_dir: Path, db_dir: Path, log) -> dict:
    from threedeg.database import PlaceDatabase
    from threedeg.errors import InputError
    from threedeg.evaluate.metrics import true_relative_yaw, yaw_error_deg
    from threedeg.geometry import rotation_error_deg, translation_error
    from threedeg.io.sequence import Sequence
    from threedeg.relocalize import Relocalizer

    seq = Sequence.open(seq_dir)
    meta = seq.meta
    db = PlaceDatabase.load(db_dir)
    t0 = time.perf_counter()
    reloc = Relocalizer(db).prepare()  # per-query latency below: the map's preparation is in ready_s
    ready_s = time.perf_counter() - t0
    places = seq.map_trajectory.poses
    truth = seq.scan_poses.poses
    off = np.asarray(meta["queries"][0].get("off_trajectory_m", [np.nan] * len(seq)), dtype=float)
    ms, ok, wrong, answered, recall, reasons, conf = [], [], [], [], [], {}, []
    labels, predicted, yaw_err = seq.labels, [], []
    for i in range(len(seq)):
        pts = seq.scan(i).xyz
        t = time.perf_counter()
        try:
            res = reloc.locate(pts, top_k=10)
        except InputError as exc:  # e.g. too few points in range
            ms.append(1000 * (time.perf_counter() - t))
            ok.append(False)
            wrong.append(False)
            answered.append(False)
            recall.append(False)
            reasons[type(exc).__name__] = reasons.get(type(exc).__name__, 0) + 1
            continue
        ms.append(1000 * (time.perf_counter() - t))
        T = truth[i]
        good = bool(res.success) and translation_error(res.pose, T) < OK_M and rotation_error_deg(res.pose, T) < OK_DEG
        ok.append(good)
        wrong.append(bool(res.success) and not good)
        answered.append(bool(res.success))
        near = [c for c in res.candidates[:10] if np.linalg.norm(places[c.place, :3, 3] - T[:3, 3]) <= RECALL_M]
        recall.append(bool(near))
        if near:  # the yaw head's δθ of the best-ranked right place, before refinement
            yaw_err.append(float(yaw_error_deg(near[0].yaw_rad, true_relative_yaw(places[near[0].place], T))))
        if labels is not None and res.classes:
            predicted.append((labels[i], max(res.classes, key=res.classes.get)))
        if res.success:
            conf.append((getattr(res, "confidence", None), good))
        key = "wrong" if (res.success and not good) else (None if good else (res.reason or "not-localized"))
        if key:
            reasons[key] = reasons.get(key, 0) + 1
    ok, wrong, answered, recall = map(np.asarray, (ok, wrong, answered, recall))
    n = len(ok)
    by_off = {}
    for lo, hi in itertools.pairwise(OFF_BINS_M):
        sel = (off >= lo) & (off < hi)
        if sel.any():
            by_off[f"{lo:g}-{hi:g}m" if np.isfinite(hi) else f">{lo:g}m"] = {"queries": int(sel.sum()),
                                                                           "success": round(float(ok[sel].mean()), 3)}
    style = meta["map"].get("style", {"name": "default"})
    out = {
        "name": w.name, "blind": w.name in BLIND_WORLDS, "lidar": w.lidar, "platform": w.platform,
        "geometry": w.geometry, "map_style": style.get("name"), "map_voxel_m": meta["map"].get("voxel_m"),
        "query_offset_m": w.query_offset_m, "spacing_m": w.spacing_m, "queries": n,
        "places": len(db), "map_points": int(meta["map"]["points"]),
        "success": round(float(ok.mean()), 4) if n else None,
        "wrong": int(wrong.sum()), "answered": int(answered.sum()),
        "wrong_rate": round(float(wrong.sum() / max(answered.sum(), 1)), 4),
        "recall_at_10": round(float(recall.mean()), 4) if n else None,
        "median_ms": round(float(np.median(ms)), 1) if n else None,
        "p95_ms": round(float(np.percentile(ms, 95)), 1) if n else None,
        "yaw_mae_deg": round(float(np.mean(yaw_err)), 2) if yaw_err else None,
        **classifier_scores(predicted),
        "reasons": dict(sorted(reasons.items())), "success_by_offset": by_off,
        "relocalizer_ready_s": round(ready_s, 2),
    }
    if "drift" in style:
        out["drift"] = style["drift"]
    cal = db.calibration
    out["calibration"] = {"gate": cal.gate, "max_rmse_m": cal.max_rmse_m, "min_lambda": cal.min_lambda,
                          "samples": list(cal.samples)}
    if conf and all(c is not None for c, _ in conf):
        hi = [g for c, g in conf if c >= 0.9]
        out["confident_answers"] = {"at_0.9": len(hi), "right": int(sum(hi))}
        out["reliability"] = reliability(conf)
    log(f"{w.name}: success {out['success']}, wrong {out['wrong']}, recall@10 {out['recall_at_10']}, "
        f"{out['median_ms']} / {out['p95_ms']} ms")
    return out


CONFIDENCE_BINS = (0.0, 0.5, 0.8, 0.9, 0.95, 1.0000001)


def classifier_scores(pairs: list[tuple[str, str]]) -> dict:
    """The straight/junction/turn classifier against the simulator's labels (threedeg.sim.labels, the one label
    rule): macro recall over the classes present, recall per class, and the confusion matrix (rows: true)."""
    from threedeg.labels import CLASSES

    if not pairs:
        return {"classifier_macro_recall": None}
    m = np.zeros((len(CLASSES), len(CLASSES)), int)
    for true, pred in pairs:
        m[CLASSES.index(true), CLASSES.index(pred)] += 1
    present = m.sum(1) > 0
    per = {c: round(float(m[k, k] / m[k].sum()), 4) for k, c in enumerate(CLASSES) if present[k]}
    return {"classifier_macro_recall": round(float(np.mean(list(per.values()))), 4), "classifier_recall": per,
            "classifier_confusion": {"classes": list(CLASSES), "rows_true_cols_predicted": m.tolist()}}


def reliability(conf: list[tuple[float, bool]]) -> list[dict]:
    """Answers by confidence bin: how many, and the share of them that were right (a calibrated confidence
    has right shares at or above the bin's lower edge)."""
    rows = []
    for lo, hi in itertools.pairwise(CONFIDENCE_BINS):
        sel = [g for c, g in conf if lo <= c < hi]
        if sel:
            rows.append({"confidence": f"{lo:g}-{min(hi, 1.0):g}", "answers": len(sel),
                         "right": round(sum(sel) / len(sel), 4)})
    return rows


def _summary(rows: list[dict]) -> dict:
    rows = [r for r in rows if r.get("queries")]
    if not rows:
        return {}
    return {"worlds": len(rows), "min_success": min(r["success"] for r in rows),
            "mean_success": round(float(np.mean([r["success"] for r in rows])), 4),
            "max_wrong_rate": max(r["wrong_rate"] for r in rows),
            "min_recall_at_10": min(r["recall_at_10"] for r in rows),
            "max_median_ms": max(r["median_ms"] for r in rows), "max_p95_ms": max(r["p95_ms"] for r in rows),
            "min_classifier_macro_recall": min((r["classifier_macro_recall"] for r in rows
                                                if r.get("classifier_macro_recall") is not None), default=None),
            "reliability": _pooled_reliability(rows)}


def _pooled_reliability(rows: list[dict]) -> list[dict]:
    pooled: dict[str, list[float]] = {}
    for r in rows:
        for b in r.get("reliability", []):
            n, right = pooled.setdefault(b["confidence"], [0, 0.0])
            pooled[b["confidence"]] = [n + b["answers"], right + b["right"] * b["answers"]]
    return [{"confidence": k, "answers": n, "right": round(right / n, 4)} for k, (n, right) in pooled.items()]


def _commit() -> str | None:
    try:
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "work" / "foreign")
    ap.add_argument("--queries", type=int, default=None, help="query scans per world (default: each world's)")
    ap.add_argument("--worlds", default=None, help="comma-separated names (default: all): " +
                    ", ".join(w.name for w in WORLDS))
    ap.add_argument("--data", type=Path, default=None)
    a = ap.parse_args(argv)
    chosen = WORLDS
    if a.worlds:
        names = [n.strip() for n in a.worlds.split(",") if n.strip()]
        unknown = [n for n in names if n not in {w.name for w in WORLDS}]
        if unknown:
            ap.error(f"unknown world(s) {', '.join(unknown)}: use {', '.join(w.name for w in WORLDS)}")
        chosen = [w for w in WORLDS if w.name in names]
    data = data_root(a.data)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    rows, skipped = [], {}
    for w in chosen:
        made = prepare(w, a.work, data, a.queries or w.queries, log)
        if isinstance(made, str):
            skipped[w.name] = made
            log(f"{w.name}: skipped ({made})")
            continue
        seq, db, sim_s, build_s = made
        row = score(w, seq, db, log)
        row.update(simulate_s=round(sim_s, 1), build_s=round(build_s, 1))
        rows.append(row)
    result = {"benchmark": "foreign", "commit": _commit(), "ok_m": OK_M, "ok_deg": OK_DEG, "recall_m": RECALL_M,
              "worlds": rows, "skipped": skipped,
              "open": _summary([r for r in rows if not r["blind"]]),
              "blind": _summary([r for r in rows if r["blind"]])}
    if a.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{'world':28s} {'lidar':8s} {'style':15s} {'n':>4s} {'success':>8s} {'wrong':>6s} {'R@10':>6s} "
              f"{'med ms':>7s} {'p95 ms':>7s}")
        for r in rows:
            print(f"{r['name'] + (' *' if r['blind'] else ''):28s} {r['lidar']:8s} {r['map_style']:15s} "
                  f"{r['queries']:4d} {r['success']:8.3f} {r['wrong_rate']:6.3f} {r['recall_at_10']:6.3f} "
                  f"{r['median_ms']:7.1f} {r['p95_ms']:7.1f}")
        print("* blind world (scores only)")
        for name, why in skipped.items():
            print(f"{name}: skipped ({why})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
