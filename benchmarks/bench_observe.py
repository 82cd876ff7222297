"""Per-stage cost of the engine's descriptor stage (threedeg.relocalize.Relocalizer.observe) on real scans.

    python benchmarks/bench_observe.py --data SEQUENCE [--model MODEL] [--scans 40] [--rounds 5]

SEQUENCE is a sequence folder with a map (e.g. a held-out world of threedeg.train.recipe's data). A place
database is built from its map once (not timed); then for every scan, each stage observe() runs is timed on
its own, through the same functions observe() calls, and observe() itself end to end:

    clean         Relocalizer.clean (finite points within the LiDAR's range)
    project       DescriptorModel.image (the range image, threedeg.projection)
    describe      DescriptorModel.describe (descriptor.onnx + classifier.onnx)
      descriptor    the descriptor.onnx run alone
      classifier    the classifier.onnx run alone
    floor_height  threedeg.database.floor_height
    observe       Relocalizer.observe end to end

Figures are medians over scans × rounds, onnxruntime on 1 thread; the load average is printed beside them.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from threedeg.database import PlaceDatabase, floor_height
from threedeg.io.sequence import Sequence
from threedeg.model.runtime import DescriptorModel
from threedeg.relocalize import Relocalizer


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return 1000.0 * (time.perf_counter() - t0)


def stage_times(reloc: Relocalizer, scans: list[np.ndarray], rounds: int) -> dict[str, float]:
    model = reloc.db.model
    times: dict[str, list[float]] = {k: [] for k in ("clean", "project", "describe", "descriptor", "classifier",
                                                      "floor_height", "observe")}
    for _ in range(rounds):
        for raw in scans:
            pts = reloc.clean(raw)
            image = model.image(pts)[None]
            q, _ = model._desc.run(["q", "w"], {"image": image})
            times["clean"].append(_timed(reloc.clean, raw))
            times["project"].append(_timed(model.image, pts))
            times["describe"].append(_timed(model.describe, image))
            times["descriptor"].append(_timed(model._desc.run, ["q", "w"], {"image": image}))
            if model._cls is not None:
                times["classifier"].append(_timed(model._cls.run, ["probs"], {"q": q}))
            times["floor_height"].append(_timed(floor_height, pts))
            times["observe"].append(_timed(reloc.observe, raw))
    return {k: float(np.median(v)) for k, v in times.items() if v}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="a sequence folder with map.pcd and scans")
    ap.add_argument("--model", type=Path, default=None, help="model folder (default: the shipped one)")
    ap.add_argument("--scans", type=int, default=40, help="scans spread over the sequence")
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args(argv)
    seq = Sequence.open(a.data, need_map=True, need_poses=False)
    model = DescriptorModel.load(a.model)
    model.set_threads(1)
    db = PlaceDatabase.build(seq.map.xyz, seq.map_trajectory, model=model, lidar=seq.lidar)
    reloc = Relocalizer(db)
    idx = np.linspace(0, len(seq) - 1, min(a.scans, len(seq))).astype(int)
    scans = [seq.scan(int(i)).xyz for i in idx]
    for raw in scans[:3]:  # warm up
        reloc.observe(raw)
    load = os.getloadavg()[0]
    t = stage_times(reloc, scans, a.rounds)
    print(f"{a.data.name}: {len(scans)} scans × {a.rounds} rounds, {np.median([len(s) for s in scans]):.0f} points "
          f"per scan, model {model.folder}")
    for k, v in t.items():
        indent = "  " if k in ("descriptor", "classifier") else ""
        print(f"  {indent}{k:<{14 - len(indent)}} {v:7.3f} ms")
    print(f"  load average {load:.2f} → {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
