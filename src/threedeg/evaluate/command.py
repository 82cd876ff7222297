"""``threedeg evaluate --db DB DIR... [--json] [--report OUT_DIR] [--top-k K]``.

Runs ``Relocalizer.locate`` on every scan of the sequence folder(s) and scores it against the ground truth
(scans.tum, labels.csv) with ``threedeg.evaluate.summary``. Scans without ground truth are still located
and timed; the figures that need ground truth leave them out and say so in one line.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from threedeg.errors import InputError
from threedeg.evaluate.metrics import CLASSES
from threedeg.evaluate.report import SUMMARY_ROWS, _fmt, lookup, write_report
from threedeg.evaluate.resources import ResourceMonitor, cpu_seconds
from threedeg.evaluate.runner import MethodRun, QueryRecord, iter_queries
from threedeg.evaluate.summary import summarize
from threedeg.io.outputs import check_output_dir
from threedeg.io.sequence import Sequence


def place_pose_table(db) -> np.ndarray:
    """Poses indexed by place id (the line in the map trajectory); NaN rows for ids the database skipped."""
    ids = np.asarray(db.place_ids, dtype=np.int64)
    table = np.full((int(ids.max()) + 1 if len(ids) else 0, 4, 4), np.nan)
    table[ids] = db.poses
    return table


def evaluate_database(db, dirs, top_k: int = 25, progress=None, settings=None, stride: int = 1,
                      recall_k: int = 25):
    """Locate every scan of ``dirs`` with the engine; returns (MethodRun, notes).

    ``Relocalizer.locate`` is run as its two stages (``observe``, then ``locate_observation``), timed together;
    the recall curve up to ``recall_k`` is read from the same descriptor (one more index query, not timed),
    so that recall@25 is measured even when only ``top_k`` candidates are refined.
    """
    import time

    from threedeg.relocalize import Relocalizer

    reloc = Relocalizer(db, settings).prepare()  # the usage measured is the queries'
    records, notes = [], []
    unusable = 0
    with ResourceMonitor() as mon:
        for q in iter_queries(dirs, stride=stride):
            t0, c0 = time.perf_counter(), cpu_seconds()
            try:
                obs = reloc.observe(q.points, source=f"{q.sequence}/scans/{q.scan:06d}")
                res = reloc.locate_observation(obs, top_k=top_k)
            except InputError:
                # A scan the engine refuses (e.g. nearly empty) is a query it did not localize.
                unusable += 1
                obs = res = None
            wall, cpu = (time.perf_counter() - t0) * 1e3, (cpu_seconds() - c0) * 1e3
            places = np.array([c.place for c in res.candidates], dtype=np.int64) if res else np.zeros(0, np.int64)
            yaws = np.array([c.yaw_rad for c in res.candidates], dtype=float) if res else np.zeros(0)
            if res is not None and recall_k > len(places) and len(db) > len(places):
                _, idx = db.index.query(obs.q, min(recall_k, len(db)))
                idx = np.atleast_1d(idx)
                places = np.asarray(db.place_ids, dtype=np.int64)[idx]
                yaws = np.asarray(db.model.yaw(obs.w, db.w[idx]).yaw_rad, dtype=float).reshape(-1)
            classes = res.classes if res is not None else None
            records.append(QueryRecord(
                q.scan, q.true_pose, q.label, places, yaws, bool(res is not None and res.success),
                None if res is None or res.pose is None else np.asarray(res.pose, float),
                max(classes, key=classes.get) if classes else None, wall, cpu,
                float(res.fitness) if res is not None and res.fitness is not None else float("nan"), q.sequence))
            if progress:
                progress()
    if unusable:
        notes.append(f"{unusable} scans were refused by the engine as unusable (too few points in range): "
                     "counted as not localized")
    return MethodRun(f"threedeg ({db.model.variant})", records, mon.usage), notes


def _open_sequences(dirs) -> int:
    total = 0
    for d in dirs:
        seq = Sequence.open(d)
        if len(seq) == 0:
            raise InputError(f"{d}: no scans (expected {Path(d) / 'scans'}/NNNNNN.pcd)")
        total += len(seq)
    return total


def print_tables(name: str, summary: dict, notes: list[str], console=None) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = console or Console()
    t = Table(title=f"evaluate: {name}")
    t.add_column("figure")
    t.add_column("value", justify="right")
    for key, label, kind in SUMMARY_ROWS:
        t.add_row(escape(label), _fmt(lookup(summary, key), pct=kind == "pct"))
    console.print(t)
    if summary.get("classifier_recall"):
        c = Table(title="classifier recall per class")
        for cls in (*CLASSES, "mean"):
            c.add_column(cls, justify="right")
        c.add_row(*[_fmt(summary["classifier_recall"].get(k), pct=True) for k in ("straight", "junction",
                                                                               "turn", "mean")])
        console.print(c)
    for line in notes + summary.get("skipped", []):
        console.print(f"[yellow]skipped:[/yellow] {escape(line)}")


def cmd_evaluate(dirs: list[Path], db: Path, json_out: bool = False, report: Path | None = None,
                 top_k: int = 25, config: Path | None = None) -> int:
    from threedeg.config import load_settings
    from threedeg.database import PlaceDatabase

    if top_k < 1:
        raise InputError(f"--top-k must be ≥ 1, not {top_k}")
    if not dirs:
        raise InputError("evaluate: give at least one sequence folder")
    if report is not None:  # before any work: new, empty or an earlier report, holding none of the inputs
        report = check_output_dir(report, "report", inputs=(*dirs, db, config), option="--report")
    settings = load_settings(config)
    total = _open_sequences(dirs)
    database = PlaceDatabase.load(db)

    progress = None
    bar = None
    if sys.stderr.isatty() and not json_out:
        from rich.progress import Progress

        bar = Progress(transient=True)
        task = bar.add_task("locating", total=total)
        bar.start()

        def progress():
            bar.advance(task)
    try:
        run, notes = evaluate_database(database, dirs, top_k=top_k, progress=progress, settings=settings)
    finally:
        if bar is not None:
            bar.stop()
    place_poses = place_pose_table(database)
    summary = summarize(run.records, place_poses, run.usage)
    summary["skipped"] = notes + summary["skipped"]
    summary["top_k"] = top_k
    summary["settings"] = settings.to_dict()  # what it ran with, so a figure can be reproduced
    if report is not None:
        cmd = "threedeg evaluate --db " + str(db) + " " + " ".join(map(str, dirs)) + f" --top-k {top_k}"
        write_report(report, [run], {run.name: summary}, place_poses, database.map_points,
                     title=f"threedeg evaluation: {', '.join(Path(d).name for d in dirs)}", command=cmd)
    if json_out:
        print(json.dumps(summary))
    else:
        print_tables(run.name, summary, [])
        if report is not None:
            print(f"report: {report / 'index.md'}")
    return 0
