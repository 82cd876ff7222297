"""``--rerun out.rrd`` / ``--rerun-spawn`` on ``locate``, ``run`` and ``ros2``: a recording for the Rerun viewer.

What it holds (entity paths): ``map`` (the registration map, thinned to at most ``MAP_POINTS`` points) and
``map/places`` (the map trajectory) once; per answer, on the timelines ``scan`` (its index) and ``stamp`` (its
time), ``scan`` (the scan placed at the estimate), ``candidates`` (the top-k places, labelled with their
fitness), ``answers`` (the estimate) and ``trajectory`` (the last answers joined), ``fitness`` (a scalar) and
``log`` (one line per scan). The file is written like every output (threedeg.io.outputs): the guard first, then
a temporary renamed into place when the command ends. Needs the ``viz`` extra (``rerun-sdk``).
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np

from threedeg.errors import InputError

MAP_POINTS = 200_000  # the viewer stays fluid; the map's shape is all it needs
SCAN_POINTS = 20_000
TRAJECTORY_ANSWERS = 1000  # the trajectory line joins this many last answers
NEEDS_EXTRA = "--rerun needs the 'viz' extra: pip install 'threedeg[viz]'"


def check_recording_output(path: Path | None, inputs: Iterable = (), spawn: bool = False) -> Path | None:
    """The guard for ``--rerun`` / ``--rerun-spawn`` (before any work): the extra is there, a viewer can open, and
    the file is new or an earlier recording."""
    import os

    try:
        import rerun  # noqa: F401
    except ImportError:
        raise InputError(NEEDS_EXTRA) from None
    if spawn and sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or
                                                           os.environ.get("WAYLAND_DISPLAY")):
        raise InputError("--rerun-spawn needs a display (no DISPLAY or WAYLAND_DISPLAY here): write a file with "
                         "--rerun OUT.rrd and open it with `rerun OUT.rrd` where there is one")
    if path is None:
        return None
    from threedeg.io.outputs import check_output_file

    return check_output_file(path, "rrd", inputs=inputs, option="--rerun")


@contextmanager
def recording(path: Path | None, spawn: bool = False, db=None) -> Iterator[Recording | None]:
    """A ``Recording`` to ``path`` (staged, renamed into place at the end) and/or a spawned viewer; None when
    neither is asked for. ``db``: its map and places are logged first."""
    if path is None and not spawn:
        yield None
        return
    try:
        import rerun as rr
    except ImportError:
        raise InputError(NEEDS_EXTRA) from None
    from threedeg.io.outputs import staged_file

    with ExitStack() as stack:
        stream = rr.RecordingStream("threedeg")
        sinks = [rr.GrpcSink()] if spawn else []
        if spawn:
            stream.spawn(connect=False)
        if path is not None:
            sinks.append(rr.FileSink(str(stack.enter_context(staged_file(Path(path))))))
        stream.set_sinks(*sinks)
        rec = Recording(rr, stream)
        if db is not None:
            rec.log_database(db)
        yield rec
        try:
            stream.flush(timeout_sec=10.0)
        except RuntimeError as exc:  # the viewer was closed: the file sink has what was logged
            print(f"threedeg: the Rerun viewer did not take the last data ({exc})", file=sys.stderr)
        stream.disconnect()  # the file is complete before staged_file renames it


class Recording:
    def __init__(self, rr, stream):
        self.rr, self.stream = rr, stream
        self._answers: list[np.ndarray] = []
        self._place_positions: dict[int, np.ndarray] = {}

    def log_database(self, db) -> None:
        rr, s = self.rr, self.stream
        pts = np.asarray(db.map_points, dtype=np.float32)[:, :3]
        if len(pts) > MAP_POINTS:
            pts = pts[np.linspace(0, len(pts) - 1, MAP_POINTS).astype(np.int64)]
        s.log("map", rr.Points3D(pts, colors=[150, 150, 150], radii=0.03), static=True)
        places = np.asarray(db.poses)[:, :3, 3]
        s.log("map/places", rr.Points3D(places, colors=[70, 110, 230], radii=0.08), static=True)
        self._place_positions = {int(p): places[i] for i, p in enumerate(np.asarray(db.place_ids))}

    def log_answer(self, index: int, stamp: float | None, points: np.ndarray | None, result) -> None:
        """One scan's answer: ``result`` is a RelocalizationResult (or None for a scan skipped before it)."""
        rr, s = self.rr, self.stream
        s.set_time("scan", sequence=int(index))
        if stamp is not None and np.isfinite(stamp):
            s.set_time("stamp", timestamp=float(stamp))
        if result is None:
            return
        self._log_candidates(result)
        if not result.success:
            s.log("log", rr.TextLog(f"scan {index}: not localized ({result.reason})", level="WARN"))
            return
        pose = np.asarray(result.pose)
        if points is not None and len(points):
            pts = np.asarray(points, dtype=np.float64)[:, :3]
            if len(pts) > SCAN_POINTS:
                pts = pts[np.linspace(0, len(pts) - 1, SCAN_POINTS).astype(np.int64)]
            s.log("scan", rr.Points3D(pts @ pose[:3, :3].T + pose[:3, 3], colors=[40, 200, 80], radii=0.04))
        self._answers = [*self._answers[-(TRAJECTORY_ANSWERS - 1):], pose[:3, 3].copy()]
        s.log("answers", rr.Points3D(pose[:3, 3][None], colors=[230, 60, 40], radii=0.25))
        s.log("trajectory", rr.LineStrips3D([np.asarray(self._answers)], colors=[230, 60, 40]))
        s.log("fitness", rr.Scalars(float(result.fitness)))
        s.log("log", rr.TextLog(f"scan {index}: localized at place {result.place}, fitness {result.fitness:.2f}"))

    def _log_candidates(self, result) -> None:
        rr = self.rr
        known = [c for c in result.candidates if int(c.place) in self._place_positions]
        if not known:
            return
        pos = np.asarray([self._place_positions[int(c.place)] for c in known])
        fit = np.asarray([0.0 if c.fitness is None else float(c.fitness) for c in known])
        colors = np.stack([255 * (1 - fit), 255 * fit, np.full_like(fit, 60)], axis=1).astype(np.uint8)
        labels = [f"place {c.place}: " + ("not registered" if c.fitness is None else f"fitness {c.fitness:.2f}")
                  for c in known]
        self.stream.log("candidates", rr.Points3D(pos, colors=colors, radii=0.3, labels=labels))

    def log_line(self, index: int, stamp: float | None, line: str) -> None:
        self.stream.set_time("scan", sequence=int(index))
        if stamp is not None and np.isfinite(stamp):
            self.stream.set_time("stamp", timestamp=float(stamp))
        self.stream.log("log", self.rr.TextLog(line, level="WARN"))
