"""Event trigger over a stream of scans (docs/design.md, "The pipeline"): when to spend a re-localization.

3DEG re-localizes at junctions, where the classifier says "junction": a place that is distinctive (unlike a
straight corridor) and where a robot most often loses track. The classifier's junction probability is
noisy scan to scan, so the trigger uses hysteresis (arm above ``on``, re-arm only after it falls below
``off``) and a debounce (``debounce`` consecutive scans above ``on`` before it fires). An external
"tracking lost" signal fires on the next scan regardless, and so does a re-localization that failed:
the trigger keeps asking on every scan until one succeeds (up to ``max_retries``). Mode ``request`` (the live node,
``threedeg ros2``) fires only when asked — ``request()`` once, or tracking lost — never at junctions.
"""

from __future__ import annotations

import json
import sys
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

from threedeg.errors import InputError
from threedeg.io.outputs import check_output_file, staged_file

MODES = ("junction", "always", "request")  # request: only when asked (threedeg ros2)


@dataclass(frozen=True)
class TriggerConfig:
    mode: str = "junction"
    on: float = 0.6  # junction probability that arms the trigger
    off: float = 0.4  # below this it re-arms (on > off: hysteresis)
    debounce: int = 2  # consecutive scans above `on` before firing
    max_retries: int = 20  # scans to keep retrying after a failed re-localization

    def __post_init__(self):
        if self.mode not in MODES:
            raise InputError(f"--trigger must be one of {', '.join(MODES)}, not '{self.mode}'")
        if not (0.0 <= self.off < self.on <= 1.0):
            raise InputError(f"trigger thresholds need 0 ≤ off < on ≤ 1 (got off={self.off}, on={self.on})")
        if self.debounce < 1:
            raise InputError("trigger debounce must be ≥ 1 scan")


class EventTrigger:
    """Feed it each scan's class probabilities; it says whether to re-localize on that scan."""

    def __init__(self, config: TriggerConfig = TriggerConfig()):
        self.config = config
        self._above = 0  # consecutive scans above `on`
        self._armed = True  # False after firing, until the probability falls below `off`
        self._lost = False  # external or internal "tracking lost": fire on the next scan
        self._retries = 0
        self._requested = False  # one re-localization asked for (threedeg ros2's request topic)
        self.reason = ""

    def request(self) -> None:
        """Someone asked for one re-localization: on the next scan, in any mode."""
        self._requested = True

    def tracking_lost(self) -> None:
        """External signal (odometry diverged, a long gap): re-localize on the next scan."""
        self._lost = True
        self._retries = 0

    def report(self, success: bool) -> None:
        """Outcome of the re-localization the trigger asked for; a failure keeps it asking."""
        if success:
            self._lost = False
            self._retries = 0
        else:
            self._retries += 1
            self._lost = self._retries <= self.config.max_retries

    def update(self, junction_prob: float | None) -> bool:
        cfg = self.config
        fire_junction = False
        if junction_prob is not None:
            if junction_prob >= cfg.on:
                self._above += 1
                if self._armed and self._above >= cfg.debounce:
                    fire_junction = True
                    self._armed = False
            else:
                self._above = 0
                if junction_prob < cfg.off:
                    self._armed = True
        if cfg.mode == "always":
            self.reason = "always"
            return True
        if self._requested:
            self._requested = False
            self.reason = "request"
            return True
        if self._lost:
            self.reason = "tracking-lost"
            return True
        if fire_junction and cfg.mode == "junction":
            self.reason = "junction"
            return True
        self.reason = ""
        return False


class AtomicLines:
    """Write lines to a temp file next to ``path`` as they come (memory stays flat over a long stream) and
    rename it onto ``path`` when the block ends without error; on an error the temp file is deleted, so
    ``path`` is either the whole output or untouched."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.count = 0

    def __enter__(self) -> AtomicLines:
        with ExitStack() as stack:
            tmp = stack.enter_context(staged_file(self.path))
            self._file = stack.enter_context(open(tmp, "w"))
            self._stack = stack.pop_all()
        return self

    def write(self, line: str) -> None:
        self._file.write(line + "\n")
        self.count += 1

    def __exit__(self, exc_type, exc, tb) -> None:
        self._stack.__exit__(exc_type, exc, tb)  # closes the file, then renames it onto path or removes it


def run_stream(source, relocalizer, trigger: EventTrigger, top_k: int = 10, recorder=None):
    """Yield one JSON object per scan: "scan", "triggered" (and "trigger": why it fired), and the locate fields when
    triggered. A scan with too few valid points (a dusty or blocked sensor) gets ``"skipped": "<why>"``
    and ``"triggered": false`` and the stream goes on; a scan the reader cannot read still ends it. ``recorder``
    (threedeg.viz.Recording, ``--rerun``) gets every answer."""
    from threedeg.relocalize import TooFewPoints

    for scan in source:
        name = str(getattr(scan, "name", None) or scan.index)
        try:
            obs = relocalizer.observe(scan.cloud.xyz, source=f"{getattr(source, 'path', 'source')} scan {name}")
        except TooFewPoints as exc:
            yield {"scan": int(scan.index), "timestamp": float(scan.timestamp), "triggered": False,
                   "skipped": str(exc)}
            continue
        junction = None if obs.classes is None else obs.classes.get("junction")
        fired = trigger.update(junction)
        rec = {"scan": int(scan.index), "timestamp": float(scan.timestamp), "triggered": bool(fired)}
        if fired:
            rec["trigger"] = trigger.reason  # not "reason": the locate fields' "reason" says why not localized
            res = relocalizer.locate_observation(obs, top_k)
            trigger.report(res.success)
            rec.update(res.to_json())
            if recorder is not None:
                recorder.log_answer(int(scan.index), float(scan.timestamp), obs.points, res)
        else:
            rec["classes"] = obs.classes
        yield rec


def cmd_run(source: Path, db: Path, trigger: str = "junction", out: Path | None = None, top_k: int = 10,
            lidar_topic: str | None = None, config: Path | None = None, rerun: Path | None = None,
            rerun_spawn: bool = False) -> int:
    """``threedeg run``: JSON Lines over a scan source; exit 1 when re-localizations were triggered and none
    succeeded, else 0."""
    from threedeg.config import load_settings
    from threedeg.database import PlaceDatabase
    from threedeg.io.datasets import open_scan_source
    from threedeg.relocalize import Relocalizer

    settings = load_settings(config)
    config = TriggerConfig(mode=trigger)
    if config.mode == "request":
        raise InputError("--trigger request needs someone to ask: it is for the live node (threedeg ros2)")
    if top_k < 1:
        raise InputError(f"--top-k must be ≥ 1, not {top_k}")
    if out is not None:  # before any work: a new or regular file that is none of the inputs; '-' is stdout
        out = check_output_file(out, "run", inputs=(source, db), stdout_ok=True)
    if rerun is not None or rerun_spawn:
        from threedeg.viz import check_recording_output

        rerun = check_recording_output(rerun, inputs=(source, db, out), spawn=rerun_spawn)
    src = open_scan_source(Path(source), lidar_topic=lidar_topic)
    hint = src.lidar_hint
    database = PlaceDatabase.load(db, lidar=hint, defer=True)  # read beside the map's preparation
    if config.mode == "junction" and not database.model.has_classifier:
        raise InputError(f"{db}: the database's model ({database.model.variant}) has no classifier; "
                         "use --trigger always")
    reloc = Relocalizer(database, settings)
    database.wait_checked()  # before the first record: a damaged database must not leave half an output
    trig = EventTrigger(config)
    counts = {"scans": 0, "fired": 0, "failed": 0, "skipped": 0}

    def emit(write) -> None:
        for rec in run_stream(src, reloc, trig, top_k, recorder):
            counts["scans"] += 1
            counts["fired"] += rec["triggered"]
            counts["failed"] += rec["triggered"] and not rec.get("success")
            counts["skipped"] += "skipped" in rec
            write(json.dumps(rec))

    from threedeg.viz import recording

    with recording(rerun, rerun_spawn, database) as recorder:
        if out is None:
            emit(lambda line: print(line, flush=True))
        else:
            with AtomicLines(Path(out)) as sink:
                emit(sink.write)
            print(f"{out}: {counts['scans']} scans, {counts['fired']} re-localizations, {counts['failed']} not "
                  f"localized, {counts['skipped']} skipped (too few valid points)", file=sys.stderr)
    return 1 if counts["fired"] and counts["failed"] == counts["fired"] else 0
