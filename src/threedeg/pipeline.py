"""The one-call API and the ``build-db`` command: a map and its trajectory in, a calibrated place database out.

``build_database`` partitions the map at the trajectory's poses and describes every place
(``PlaceDatabase.build``), then measures how this map fits right and wrong poses (``threedeg.calibrate``), so
that the database carries its own verification gate and confidence curve. Preprocess once, locate many times.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from threedeg.calibrate import calibrate
from threedeg.config import Settings, load_settings
from threedeg.database import DatabaseConfig, PlaceDatabase, load_model
from threedeg.errors import InputError
from threedeg.io import read_points, read_trajectory
from threedeg.io.outputs import check_output_dir
from threedeg.io.trajectory import Trajectory


def build_database(map_points: np.ndarray, trajectory: Trajectory, model=None, lidar=None,
                   settings: Settings | None = None, progress=None) -> PlaceDatabase:
    """Build the place database of a map and calibrate its verification (what ``build-db`` does)."""
    settings = settings or Settings()
    db = PlaceDatabase.build(map_points, trajectory, model, lidar, DatabaseConfig.from_settings(settings),
                             progress=progress)
    t = time.perf_counter()
    db.calibration = calibrate(db, map_points, settings)
    db.partitioner = None  # only the calibration needed it
    db.meta["build_seconds"]["calibrate"] = round(time.perf_counter() - t, 3)
    db.meta["settings"] = settings.to_dict()  # what it was built with, for the record
    return db


def cmd_build_db(map: Path, trajectory: Path, out: Path, model: Path | None = None, lidar: str | None = None,
                 spacing: float | None = None, config: Path | None = None) -> int:
    """``threedeg build-db``: read the map and trajectory, build, calibrate, save atomically, print a summary."""
    from threedeg.model.runtime import DEFAULT_MODEL_DIR

    # Before any work: --out is new, empty or an earlier database, and holds none of the inputs.
    out = check_output_dir(out, "database", inputs=(map, trajectory, model or DEFAULT_MODEL_DIR, lidar))
    settings = load_settings(config)
    if spacing is not None:
        settings = settings.replace(build={"spacing_m": spacing})
    if settings.build.spacing_m < 0:
        raise InputError(f"--spacing must be ≥ 0, not {settings.build.spacing_m}")
    points = read_points(map).xyz  # the map's other fields are not needed: let them go before the build
    traj = read_trajectory(trajectory)
    mdl = load_model(model)
    t0 = time.perf_counter()
    progress = None
    if sys.stderr.isatty():
        from rich.progress import Progress

        bar = Progress(transient=True)
        task = bar.add_task("describing places", total=len(traj))
        bar.start()

        def progress(done, total):
            bar.update(task, completed=done, total=total)
    try:
        db = build_database(points, traj, mdl, lidar, settings, progress=progress)
    finally:
        if progress is not None:
            bar.stop()
    db.save(out)
    dt = time.perf_counter() - t0
    cal = db.calibration
    if cal.samples[0] < settings.calibration.min_samples:
        print(f"note: only {cal.samples[0]} views of the map registered back onto it: the default fitness gate "
              f"{cal.gate:.2f} and residual bound {cal.max_rmse_m:.3f} m are used", file=sys.stderr)
    print(f"{out}: {len(db)} places, {len(db.map_points)} map points for registration, "
          f"LiDAR {db.lidar.name}, model {getattr(mdl, 'variant', '?')}, fitness gate {cal.gate:.2f} "
          f"(right poses {_span(cal.right)}, wrong {_span(cal.wrong)}), "
          f"{dt:.1f} s ({len(db) / dt:.0f} places/s)")
    return 0


def _span(percentiles) -> str:
    return f"{percentiles[0]:.2f}–{percentiles[-1]:.2f}" if percentiles else "none measured"
