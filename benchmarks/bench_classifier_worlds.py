"""Why the straight / junction / turn classifier fails on real geometry: per world, its confusion matrices and its
junction recall by distance from the junction.

    python benchmarks/bench_classifier_worlds.py [--model DIR ...] [--worlds a,b] [--own DATA] [--blind] [--work DIR]
                                                  [--stale] [--json F]

For each open world of benchmarks/bench_foreign.py (the sequences it simulated and cached in --work; made the
same way when missing) and, with --own, each validation world of benchmarks/recipe.py in DATA, every model's
classifier is applied to the q of the world's query scans (what bench_foreign scores through ``locate``'s
classes: the same figures) and of its map places. Printed per world and model: macro recall, recall per class
and the confusion matrix (rows true, columns predicted) of scans and of places; and, of the samples labelled
junction, the share called junction / straight / turn by how far they are from the junction's node past the
half width of its widest drift (the label rule's radius is that half width + ``junction_margin_m``,
threedeg.sim.labels). Blind worlds are not studied: --blind scores them alone (scans only), for the one
measurement after every choice is made.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from threedeg.labels import CLASSES

DIST_BINS_M = (-np.inf, -1.0, 0.0, 1.0, 2.0, np.inf)


def _sequence(w, work: Path, data: Path, queries: int, stale: bool = False) -> Path | str:
    """The world's cached sequence (bench_foreign's, when its recipe matches; with `stale`, also when only the
    simulator's source differs), else bench_foreign.prepare's."""
    import bench_foreign as bf

    seq, stamp = work / w.name / "seq", work / w.name / "recipe.json"
    if stamp.exists() and (seq / "meta.json").exists():
        have, want = json.loads(stamp.read_text()), bf._recipe(w, queries)
        if have == want:
            return seq
        if stale and {k: v for k, v in have.items() if k != "simulator_sha256"} == \
                {k: v for k, v in want.items() if k != "simulator_sha256"}:
            print(f"{w.name}: reusing the sequence of an older simulator source (--stale)")
            return seq
    made = bf.prepare(w, work, data, queries, print)
    return made if isinstance(made, str) else made[0]


def _world_graph(seq: Path, data: Path):
    """The drift graph the sequence was labelled from (threedeg.sim.load_world with the meta's source and seed)."""
    from threedeg.sim.worlds import load_world

    meta = json.loads((seq / "meta.json").read_text())
    info = meta.get("world_info", {})
    if meta.get("world_kind") == "preset":
        return load_world(meta["world"], seed=meta["seed"]).graph
    name = info.get("file") or info.get("tiles_folder")  # a mesh file, or a folder of cave tiles
    hits = sorted(data.rglob(name)) if name else []
    if not hits:
        return None
    source = hits[0]
    return load_world(Path(source), seed=meta["seed"], scale=info.get("scale"), up_axis=info.get("up_axis")).graph


def past_half_width(graph, xyz: np.ndarray) -> np.ndarray:
    """Distance (m) of each position from the nearest junction node (same floor, as the label rule) less half the
    widest drift there; inf without junctions."""
    adj, junctions = graph.adjacency(), np.nonzero(graph.degree >= 3)[0]
    if len(junctions) == 0:
        return np.full(len(xyz), np.inf)
    half = np.array([0.5 * graph.width[[e for _, e in adj[j]]].max() for j in junctions])
    nodes = graph.nodes[junctions]
    d = np.linalg.norm(xyz[:, None, :2] - nodes[None, :, :2], axis=2) - half[None]
    same_floor = np.abs(xyz[:, None, 2] - nodes[None, :, 2]) < 6.0
    return np.where(same_floor, d, np.inf).min(axis=1)


def junction_by_distance(pred: np.ndarray, labels: np.ndarray, dist: np.ndarray) -> list[dict]:
    j = CLASSES.index("junction")
    rows = []
    for lo, hi in itertools.pairwise(DIST_BINS_M):
        sel = (labels == j) & (dist >= lo) & (dist < hi)
        if sel.any():
            rows.append({"from_m": lo, "to_m": hi, "n": int(sel.sum()),
                         **{c: round(float(np.mean(pred[sel] == k)), 3) for k, c in enumerate(CLASSES)}})
    return rows


def score_world(name: str, seq: Path, models: dict, data: Path, cache: Path, study: bool = True) -> dict:
    """Each model's scores on the world's scans and places; without `study` (blind worlds) scans only, and no
    distances to junctions."""
    from threedeg.train.classifier import describe_sequences, scores_summary
    from threedeg.train.data import load_sequence_images

    graph = _world_graph(seq, data) if study else None
    out = {}
    for label, model in models.items():
        images = load_sequence_images(seq, model.spec, cache, workers=1)
        lq = describe_sequences(model, [images])
        xyz = np.concatenate([images.scan_poses, images.map_poses])[:, :3, 3]
        dist = past_half_width(graph, xyz) if graph is not None else np.full(len(xyz), np.nan)
        pred = np.argmax(lq.probs, axis=1)
        r = {}
        for kind, m in (("scans", lq.is_scan), ("places", ~lq.is_scan))[:2 if study else 1]:
            known = m & (lq.labels >= 0)
            if known.any():
                r[kind] = {**scores_summary(lq.probs[known], lq.labels[known]), "n": int(known.sum()),
                           "junction_by_distance": junction_by_distance(pred[known], lq.labels[known], dist[known])
                           if study else []}
        out[label] = r
    return out


def show(name: str, res: dict) -> None:
    for label, r in res.items():
        for kind, s in r.items():
            per = " ".join(f"{c} {v:.2f}" for c, v in s["recall_per_class"].items())
            conf = "; ".join(" ".join(str(x) for x in row) for row in s["confusion"])
            print(f"{name:<26} {label:<14} {kind:<6} n={s['n']:<4} macro {s['macro_recall']:.3f} ({per}) "
                  f"confusion [{conf}]")
            if not s["junction_by_distance"]:
                continue
            jb = " | ".join(f"{b['from_m']:g}..{b['to_m']:g} m n={b['n']}: J {b['junction']:.2f} S {b['straight']:.2f}"
                            f" T {b['turn']:.2f}" for b in s["junction_by_distance"])
            print(f"{'':<26} {'':<14} {'':<6} junction-labelled, by distance past the half width: {jb}")


def _args(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, nargs="*", default=[], help="model folders (default: the shipped one)")
    ap.add_argument("--worlds", default=None, help="comma-separated open worlds of bench_foreign (default: all open)")
    ap.add_argument("--own", type=Path, default=None, help="DATA folder: add recipe.VAL_WORLDS found in it")
    ap.add_argument("--blind", action="store_true",
                    help="score the blind worlds instead (scans only, no study): once, after every choice is made")
    ap.add_argument("--work", type=Path, default=None, help="bench_foreign's cache of worlds")
    ap.add_argument("--data", type=Path, default=None, help="meshes and tiles (as bench_foreign)")
    ap.add_argument("--queries", type=int, default=40)
    ap.add_argument("--cache", type=Path, default=None, help="range-image cache (default WORK/.images)")
    ap.add_argument("--stale", action="store_true",
                    help="reuse cached worlds made by another simulator source (labels as they were made)")
    ap.add_argument("--json", type=Path, default=None)
    return ap.parse_args(argv)


def main(argv=None) -> int:
    import tempfile

    import bench_foreign as bf

    from threedeg.model.runtime import DescriptorModel

    a = _args(argv)
    work = a.work or Path(tempfile.gettempdir()) / "work" / "foreign"
    data = bf.data_root(a.data)
    if a.blind:
        names = list(bf.BLIND_WORLDS)
    else:
        names = a.worlds.split(",") if a.worlds else [w.name for w in bf.WORLDS if w.name not in bf.BLIND_WORLDS]
        blind = [n for n in names if n in bf.BLIND_WORLDS]
        if blind:
            raise SystemExit(f"blind worlds are not studied here: {', '.join(blind)} (--blind scores them)")
    folders = [m for m in a.model] or [Path(__file__).resolve().parents[1] / "src/threedeg/data/models/default"]
    models = {f.name: DescriptorModel.load(f) for f in folders}
    for m in models.values():
        m.set_threads(1)
    by_name = {w.name: w for w in bf.WORLDS}
    seqs = {}
    for n in names:
        if n not in by_name:
            raise SystemExit(f"unknown world {n!r}")
        seq = _sequence(by_name[n], work, data, a.queries, a.stale)
        if isinstance(seq, str):
            print(f"{n}: skipped ({seq})")
            continue
        seqs[n] = seq
    if a.own is not None and not a.blind:
        from recipe import VAL_WORLDS

        seqs.update({n: a.own / n for n, *_ in VAL_WORLDS if (a.own / n / "meta.json").exists()})
    results = {}
    for n, seq in seqs.items():
        results[n] = score_world(n, seq, models, data, a.cache or work / ".images", study=not a.blind)
        show(n, results[n])
    if a.json:
        a.json.write_text(json.dumps(results, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
