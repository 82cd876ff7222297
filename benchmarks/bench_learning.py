"""Learning benchmark: `oreos`, `3deg` and `3deg-eq` side by side on held-out simulated worlds.

    python benchmarks/bench_learning.py --data DATA --models MODELS [--json OUT.json] [--refine]

DATA holds the sequence folders of the recipe (`python benchmarks/recipe.py data DATA`);
MODELS holds one model folder per variant (MODELS/oreos, MODELS/3deg, MODELS/3deg-eq, trained with
`python benchmarks/recipe.py train DATA MODELS/<variant> --variant <variant>`; oreos is 3deg's stage 1).
Every figure comes from the exported ONNX models through threedeg.model.runtime (what the engine runs):
recall@1/5/25 (3 m), yaw MAE/STD before refinement (on the true nearest place; and on top-1 hits; for 3deg-eq
also with the neighbouring places' consensus — the engine's search.yaw_consensus_sigma_m),
classifier macro recall, descriptor latency (one scan, 1 thread, the variants taking turns), model size and
training time per epoch (of the model's last training run: a fine-tune's epochs, when it was fine-tuned).
Queries are scored twice: as recorded by the simulator, and turned by a random yaw (seeded).
With --refine, also the success rate after refinement (< 0.5 m, < 5°) through threedeg.relocalize.
The blind worlds of the recipe (recipe.BLIND_WORLDS, when simulated into DATA) are scored apart at a random yaw:
worlds nobody trained on or studied, a check on the held-out figures (--no-blind skips them).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
from recipe import BLIND_WORLDS, VAL_WORLDS

from threedeg.evaluate.metrics import classifier_recall, confusion, consensus_yaw_errors, recall_and_yaw, roll_queries
from threedeg.model.config import CLASSES
from threedeg.model.runtime import DescriptorModel
from threedeg.train.data import load_sequence_images

PAPER = {"yaw_mae_deg": "14.7–17.4", "classifier_recall": "0.89–0.92"}
VARIANTS = ("oreos", "3deg", "3deg-eq")
# σ of the neighbour-consensus yaw printed for 3deg-eq (chosen on the training worlds, threedeg.model.yaw).
CONSENSUS_SIGMA_M = 2.0
# Classifier recall is also printed on the scans farther than this from a label change (see evaluate_variant).
CORE_DISTANCE_M = 3.0


def latency_ms(models: dict[str, DescriptorModel], image: np.ndarray, rounds: int = 9,
               repeats: int = 100) -> dict[str, float]:
    """describe() of one image (descriptor + classifier), 1 thread, per variant: the median over `rounds` of
    each round's median of `repeats` calls. The variants take turns round by round, so that load from other
    processes on a shared machine falls on all of them alike instead of on whichever ran during a burst."""
    for m in models.values():
        m.set_threads(1)
    per_round: dict[str, list[float]] = {v: [] for v in models}
    for _ in range(rounds):
        for v, m in models.items():
            for _ in range(10):  # warm caches after the other variants' turn
                m.describe(image[None])
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                m.describe(image[None])
                times.append(time.perf_counter() - t0)
            per_round[v].append(1000.0 * float(np.median(times)))
    return {v: float(np.median(t)) for v, t in per_round.items()}


def label_change_distance(positions: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Per scan, the distance (m) to the nearest scan of the same sequence with another label (inf if none)."""
    d = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)
    d[labels[:, None] == labels[None, :]] = np.inf
    return d.min(axis=1) if len(d) else np.zeros(0)


def world_kinds(dirs) -> dict[str, str]:
    """Folder name → "mesh" (a real mine's surface), "point-map" (a scanned map, splatted) or "procedural"
    (threedeg.sim's presets), from meta.json."""
    return {Path(d).name: {"mesh": "mesh", "points": "point-map"}.get(
        json.loads((Path(d) / "meta.json").read_text()).get("world_kind"), "procedural") for d in dirs}


def evaluate_variant(model: DescriptorModel, seqs, rolled: bool, seed: int = 1234,
                     consensus_sigma_m: float = CONSENSUS_SIGMA_M, kinds: dict[str, str] | None = None) -> dict:
    rng = np.random.default_rng(seed)
    per, probs, labels, far = [], [], [], []
    consensus = model.variant == "3deg-eq" and consensus_sigma_m > 0
    for s in seqs:
        q_imgs, q_poses = roll_queries(s.scan_images, s.scan_poses, rng) if rolled else (s.scan_images,
                                                                                           s.scan_poses)
        places = model.describe(s.map_images)
        queries = model.describe(q_imgs)
        per.append(recall_and_yaw(places.q, places.w, s.map_poses, queries.q, queries.w, q_poses,
                                  lambda wq, wc: model.yaw(wq, wc).yaw_rad))
        if consensus:  # with the neighbouring places' correlations (the engine's option)
            per[-1].update(consensus_yaw_errors(places.w, s.map_poses, queries.w, q_poses, consensus_sigma_m))
        if queries.class_probs is not None:
            probs.append(queries.class_probs)
            labels.append(s.scan_labels)
            far.append(label_change_distance(s.scan_poses[:, :3, 3], s.scan_labels) > CORE_DISTANCE_M)
    n = np.array([r["queries"] for r in per], float)
    avg = lambda key: float(np.nansum([r[key] * k for r, k in zip(per, n)]) / n.sum())  # noqa: E731
    out = {"queries": int(n.sum()),
           "recall_at_k": {k: float(sum(r["recall_at_k"][k] * c for r, c in zip(per, n)) / n.sum())
                           for k in per[0]["recall_at_k"]},
           "yaw_mae_deg": avg("yaw_mae_deg"), "yaw_std_deg": avg("yaw_std_deg"),
           "top1_yaw_mae_deg": avg("top1_yaw_mae_deg"),
           "yaw_flip_share": avg("yaw_flip_share"), "yaw_mae_unflipped_deg": avg("yaw_mae_unflipped_deg"),
           **({k: avg(k) for k in ("consensus_yaw_mae_deg", "consensus_yaw_std_deg", "consensus_yaw_flip_share",
                                   "consensus_yaw_mae_unflipped_deg")} if consensus else {}),
           "per_world": {s.name: r for s, r in zip(seqs, per)}}
    out.update(classifier_recall(np.concatenate(probs) if probs else None,
                                 np.concatenate(labels) if labels else np.zeros(0, int)))
    if probs:  # where the classifier fails: per held-out world, and the pooled confusion matrix
        out["classifier_per_world"] = {s.name: classifier_recall(p, lab)["classifier_recall"]
                                       for s, p, lab in zip(seqs, probs, labels)}
        # Pooled by world kind: the procedural presets' labels follow their drift graph exactly; a mesh's come
        # from a skeleton of its free space (threedeg.sim.mesh_world), so the two are told apart.
        kind_of = [(kinds or {}).get(s.name, "procedural") for s in seqs]
        out["classifier_per_kind"] = {
            k: classifier_recall(np.concatenate([p for p, kk in zip(probs, kind_of) if kk == k]),
                                 np.concatenate([lab for lab, kk in zip(labels, kind_of) if kk == k]))
            ["classifier_recall"] for k in sorted(set(kind_of))}
        # The same away from label changes: a scan within CORE_DISTANCE_M of a scan labelled otherwise sees both
        # (the rule's boundary is a line drawn through a gradual change), so misses there say less.
        out["classifier_core_per_kind"] = {
            k: classifier_recall(np.concatenate([p[f] for p, f, kk in zip(probs, far, kind_of) if kk == k]),
                                 np.concatenate([lab[f] for lab, f, kk in zip(labels, far, kind_of) if kk == k]))
            ["classifier_recall"] for k in sorted(set(kind_of))}
        out["classifier_confusion"] = confusion(np.argmax(np.concatenate(probs), axis=1),
                                                np.concatenate(labels)).tolist()
    return out


def refine_success(model_dir: Path, data_dirs, max_queries: int = 40) -> dict:
    """Success rate after refinement through the engine (threedeg.relocalize), on a subset of queries."""
    from threedeg.database import PlaceDatabase
    from threedeg.evaluate.metrics import is_success
    from threedeg.geometry import pose_error
    from threedeg.io.sequence import Sequence
    from threedeg.relocalize import Relocalizer

    model = DescriptorModel.load(model_dir)
    ok, total, times = 0, 0, []
    for d in data_dirs:
        seq = Sequence.open(d, need_map=True, need_poses=True)
        db = PlaceDatabase.build(seq.map.xyz, seq.map_trajectory, model=model, lidar=seq.lidar)
        reloc = Relocalizer(db)
        idx = np.linspace(0, len(seq) - 1, min(max_queries, len(seq))).astype(int)
        for i in idx:
            res = reloc.locate(seq.scan(int(i)).xyz)
            total += 1
            times.append(res.timing_ms["total"])
            truth = seq.scan_poses.poses[i]
            if res.success and is_success(*pose_error(res.pose, truth)):
                ok += 1
    return {"success_rate": ok / max(total, 1), "queries": total, "locate_ms_median": float(np.median(times))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--models", type=Path, required=True)
    ap.add_argument("--cache", type=Path, default=None, help="range-image cache (default DATA/.cache)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--refine", action="store_true")
    ap.add_argument("--refine-queries", type=int, default=30, help="queries per world for --refine")
    ap.add_argument("--worlds", nargs="*", default=None, help="only these held-out worlds (folder names)")
    ap.add_argument("--no-blind", action="store_true", help="skip the blind worlds (recipe.BLIND_WORLDS)")
    ap.add_argument("--consensus-sigma", type=float, default=CONSENSUS_SIGMA_M,
                    help="σ (m) of the neighbour-consensus yaw of 3deg-eq (0: off; the engine's "
                         "search.yaw_consensus_sigma_m, off there by default)")
    a = ap.parse_args(argv)
    val_dirs = [a.data / n for n, _, _ in VAL_WORLDS if (a.data / n / "meta.json").exists()
                and (a.worlds is None or n in a.worlds)]
    models = {v: DescriptorModel.load(a.models / v) for v in VARIANTS if (a.models / v / "config.json").exists()}
    blind_dirs = [] if a.no_blind else [a.data / n for n, _, _ in BLIND_WORLDS if (a.data / n / "meta.json").exists()]
    kinds = world_kinds(val_dirs)
    if not models or not val_dirs:
        raise SystemExit(f"need model folders under {a.models} and validation worlds under {a.data}")
    cache = a.cache or (a.data / ".cache")
    results = {}
    latency_image = None
    for v, m in models.items():
        seqs = [load_sequence_images(d, m.spec, cache) for d in val_dirs]
        hist = m.config.get("training", {}).get("history", [])
        if latency_image is None:
            latency_image = seqs[0].scan_images[0]
        r = {"recorded": evaluate_variant(m, seqs, False, consensus_sigma_m=a.consensus_sigma, kinds=kinds),
             "random_yaw": evaluate_variant(m, seqs, True, consensus_sigma_m=a.consensus_sigma, kinds=kinds),
             "size_mb": sum(p.stat().st_size for p in m.folder.iterdir() if p.is_file()) / 1e6,
             "epoch_seconds": float(np.mean([h["seconds"] for h in hist])) if hist else None,
             "epochs": len(hist)}
        if blind_dirs:  # scored apart: not pooled with the held-out worlds
            r["blind"] = evaluate_variant(m, [load_sequence_images(d, m.spec, cache) for d in blind_dirs], True,
                                          consensus_sigma_m=a.consensus_sigma, kinds=world_kinds(blind_dirs))
        if a.refine:
            r["refine"] = refine_success(m.folder, val_dirs, a.refine_queries)
        results[v] = r
    load_before = os.getloadavg()[0]
    for v, ms in latency_ms(models, latency_image).items():
        results[v]["latency_ms"] = ms
    load = (load_before, os.getloadavg()[0])
    names = list(results)

    def row(label, fn, fmt="{:.3f}", paper=""):
        cells = []
        for v in names:
            try:
                val = fn(results[v])
                cells.append("–" if val is None else fmt.format(val))
            except (KeyError, TypeError):
                cells.append("–")
        print(f"{label:<34}" + "".join(f"{c:>14}" for c in cells) + f"   {paper}")

    print(f"held-out worlds: {', '.join(d.name for d in val_dirs)}")
    print(f"{'':<34}" + "".join(f"{v:>14}" for v in names) + "   paper")
    for cond in ("recorded", "random_yaw"):
        print(f"-- queries {cond.replace('_', ' ')} ({results[names[0]][cond]['queries']} queries)")
        for k in ("1", "5", "25"):
            row(f"recall@{k} (3 m)", lambda r, k=k, c=cond: r[c]["recall_at_k"][k])
        row("yaw MAE before refinement (°)", lambda r, c=cond: r[c]["yaw_mae_deg"], "{:.2f}", PAPER["yaw_mae_deg"])
        row("yaw STD before refinement (°)", lambda r, c=cond: r[c]["yaw_std_deg"], "{:.2f}")
        row("yaw MAE on top-1 hits (°)", lambda r, c=cond: r[c]["top1_yaw_mae_deg"], "{:.2f}")
        row("  share of yaw errors > 90° (flips)", lambda r, c=cond: r[c]["yaw_flip_share"], "{:.3f}")
        row("  yaw MAE without them (°)", lambda r, c=cond: r[c]["yaw_mae_unflipped_deg"], "{:.2f}")
        row("yaw MAE, neighbour consensus (°)", lambda r, c=cond: r[c]["consensus_yaw_mae_deg"], "{:.2f}",
            f"σ {a.consensus_sigma:g} m")
        row("yaw STD, neighbour consensus (°)", lambda r, c=cond: r[c]["consensus_yaw_std_deg"], "{:.2f}")
        row("  flips (consensus)", lambda r, c=cond: r[c]["consensus_yaw_flip_share"], "{:.3f}")
        row("  MAE without them (consensus, °)", lambda r, c=cond: r[c]["consensus_yaw_mae_unflipped_deg"], "{:.2f}")
        row("classifier macro recall", lambda r, c=cond: r[c]["classifier_recall"], "{:.3f}",
            PAPER["classifier_recall"])
        for i, cls in enumerate(CLASSES):
            row(f"  recall {cls}", lambda r, c=cond, i=i: r[c]["classifier_recall_per_class"][i], "{:.3f}")
        for k in sorted(set(kinds.values())):
            row(f"  macro recall {k} worlds", lambda r, c=cond, k=k: r[c]["classifier_per_kind"][k], "{:.3f}")
            row(f"    > {CORE_DISTANCE_M:g} m from a label change", lambda r, c=cond, k=k:
                r[c]["classifier_core_per_kind"][k], "{:.3f}")
        for d in val_dirs:
            row(f"  macro recall {d.name}", lambda r, c=cond, n=d.name: r[c]["classifier_per_world"][n], "{:.3f}")
    if blind_dirs:
        conf = next((results[v]["blind"]["classifier_confusion"] for v in names
                     if "classifier_confusion" in results[v]["blind"]), [])
        per_class = [sum(r) for r in conf]
        print(f"-- blind worlds, random yaw ({results[names[0]]['blind']['queries']} queries; labelled "
              f"{' / '.join(map(str, per_class))} straight / junction / turn; not pooled above): "
              + ", ".join(d.name for d in blind_dirs))
        for k in ("1", "25"):
            row(f"recall@{k} (3 m)", lambda r, k=k: r["blind"]["recall_at_k"][k])
        row("yaw MAE before refinement (°)", lambda r: r["blind"]["yaw_mae_deg"], "{:.2f}")
        row("classifier macro recall", lambda r: r["blind"]["classifier_recall"], "{:.3f}")
        for i, cls in enumerate(CLASSES):
            row(f"  recall {cls}", lambda r, i=i: r["blind"]["classifier_recall_per_class"][i], "{:.3f}")
    print("-- cost")
    row("descriptor latency, 1 thread (ms)", lambda r: r["latency_ms"], "{:.2f}",
        f"load average {load[0]:.2f} → {load[1]:.2f}")
    row("model size (MB)", lambda r: r["size_mb"], "{:.2f}")
    row("s per epoch, last training run", lambda r: r["epoch_seconds"], "{:.0f}")
    row("epochs", lambda r: r["epochs"], "{:d}")
    if a.refine:
        row("success after refinement", lambda r: r["refine"]["success_rate"], "{:.3f}")
        row("locate median (ms)", lambda r: r["refine"]["locate_ms_median"], "{:.1f}")
    for v in names:
        conf = results[v]["random_yaw"].get("classifier_confusion")
        if conf is not None:
            print(f"classifier confusion of {v}, random yaw (rows true, columns predicted: straight junction turn): "
                  + "; ".join(" ".join(str(x) for x in row) for row in conf))
    if a.json:
        a.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
