"""The paper's Table II and Table III in form, on simulated worlds, with the paper's own figures beside ours.

    python benchmarks/paper_tables.py                 # full: tunnel / mine / GM-KUM mesh, 40 queries a map
    python benchmarks/paper_tables.py --quick         # tiny worlds, a few minutes on 2 cores
    python benchmarks/paper_tables.py --write-docs docs/results.md

Table II (3DEG paper: yaw error before refinement, pose error after it, classifier recall on Maps A, B, C)
— three worlds in the paper's roles:
  * Map A: a world the model was trained on (the shipped model's recipe, benchmarks/recipe.py, trains on
    the *mapping* traversal of "tunnel" seed 0); we evaluate on its *query* traversals (other lateral
    offsets, reversed heading), i.e. "train on part of A, evaluate on the rest";
  * Map B: the same kind of world with a layout never trained on ("mine", seed 5 — a validation world);
  * Map C: another environment never trained on (the GM-KUM real-mine mesh).
  With --quick, tiny worlds in the same roles (tiny-tunnel 0 trained on; tiny-tunnel 9 and t-junction 3 not).
Table III (time, CPU, memory, error per method) — the engine, our network's variants through the common
baseline interface, Scan Context, FPFH + RANSAC, KISS-Matcher, and the NA rows, on Map B's queries; every
baseline's candidates go through the engine's refinement (threedeg.evaluate.runner.CandidateRefiner).

Timing: wall time per query in this process (perf_counter), CPU = process CPU time / wall time (100 % = one
core), memory = peak RSS (VmHWM, reset before each method's map setup; it includes the interpreter and the
libraries loaded so far, printed as "base"). The machine is shared: rerun before comparing small differences.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from threedeg.evaluate.baselines import NOT_APPLICABLE, MethodUnavailable, build_method
from threedeg.evaluate.resources import current_rss_mib, peak_rss_mib, reset_peak_rss
from threedeg.evaluate.runner import CandidateRefiner, iter_queries, run_method
from threedeg.evaluate.summary import summarize

# A world is a preset name or a path in the shared data folder (threedeg.sim.data_root: --data-root, $THREEDEG_DATA).
FULL_WORLDS = {"A": ("tunnel", 0), "B": ("mine", 5), "C": ("mines/gm-kum/GM-KUM.stl", 0)}
QUICK_WORLDS = {"A": ("tiny-tunnel", 0), "B": ("tiny-tunnel", 9), "C": ("t-junction", 3)}

# The paper's figures, as quoted in the project's issues and docs/design.md (arXiv 2210.07285): only what we have.
PAPER_TABLE_II = {
    "yaw_mae_deg": "14.7–17.4 (Maps A–C)",
    "classifier_recall": "89–92 %",
}
PAPER_TABLE_III = {
    "3DEG (paper)": {"time": "1.1–1.3 s", "memory": "5 GB VRAM", "note": "per re-localization, GPU"},
}
# Measured on real mine maps (docs/design.md, "The pipeline": 2 cores, no initial guess, success < 0.5 m and < 5°).
REFERENCE_TABLE_III = {
    "KISS-Matcher": {"time": "1.3–7 s", "success": "7–28 %"},
    "FPFH + RANSAC": {"time": "1.3–7 s", "success": "7–28 %"},
    "Scan Context": {"time": "~0.1 s", "success": "3–15 %"},
}


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def simulate(world: str, seed: int, cache: Path) -> Path:
    from threedeg.sim import simulate_sequence

    name = f"{Path(world).stem if '/' in world else world}-{seed}"
    folder = cache / name
    if not (folder / "meta.json").exists():
        t0 = time.perf_counter()
        simulate_sequence(world, folder, seed=seed)
        log(f"simulated {name} in {time.perf_counter() - t0:.0f} s")
    return folder


def split_map_a(folder: Path, cache: Path, train_fraction: float = 0.6, margin_m: float = 10.0):
    """Split Map A along its map trajectory: the first ``train_fraction`` of its length (places and the scans
    nearest to them) is the training part; the scans nearest to places more than ``margin_m`` beyond it are
    the evaluation queries ("train on part of A, evaluate on the rest"). The map and its full trajectory stay
    whole in the evaluation folder, so the database covers all of A; the training folder holds the map too
    (a submap near the cut sees a little of the rest's walls, never its scans).

    Returns (training folder, evaluation folder)."""
    from scipy.spatial import cKDTree

    from threedeg.io.sequence import Sequence, write_sequence

    train_dir, rest_dir = cache / f"{folder.name}-train", cache / f"{folder.name}-rest"
    if (train_dir / "meta.json").exists() and (rest_dir / "meta.json").exists():
        return train_dir, rest_dir
    seq = Sequence.open(folder, need_map=True, need_poses=True)
    places = seq.map_trajectory.positions
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(places, axis=0), axis=1))]
    cut = train_fraction * arc[-1]
    _, nearest = cKDTree(places).query(seq.scan_poses.positions)
    train_scans = np.nonzero(arc[nearest] <= cut)[0]
    rest_scans = np.nonzero(arc[nearest] > cut + margin_m)[0]
    in_train = arc <= cut
    meta = dict(seq.meta)
    for out, places_mask, scans, role in ((train_dir, in_train, train_scans, "train"),
                                          (rest_dir, np.ones(len(places), bool), rest_scans, "rest")):
        meta["split"] = {"of": folder.name, "role": role, "train_fraction": train_fraction, "margin_m": margin_m}
        write_sequence(out, seq.map, seq.map_trajectory.poses[places_mask], [seq.scan(i) for i in scans],
                       seq.scan_poses.poses[scans], [seq.labels[i] for i in scans] if seq.labels else None, meta)
    log(f"split {folder.name}: {len(train_scans)} training scans, {len(rest_scans)} evaluation scans")
    return train_dir, rest_dir


def train_on_part_of_a(train_dir: Path, cache: Path, epochs: int, seed: int = 0) -> dict:
    """Train the 3deg network on A's training part; its stage 1 is exported as the OREOS model (the paper's
    comparison: the same network without the classifier)."""
    from threedeg.train.command import run_training

    out3, outo = cache / f"model-3deg-{train_dir.name}-e{epochs}", cache / f"model-oreos-{train_dir.name}-e{epochs}"
    if not (out3 / "config.json").exists() or not (outo / "config.json").exists():
        t0 = time.perf_counter()
        run_training([train_dir], out3, variant="3deg", epochs=epochs, seed=seed, progress=False,
                     log=log, oreos_out=outo, note="benchmarks/paper_tables.py: trained on part of Map A")
        log(f"trained 3deg + oreos on {train_dir.name} in {time.perf_counter() - t0:.0f} s")
    return {"oreos (A-part)": outo, "3deg (A-part)": out3}


def stride_for(folder: Path, n: int) -> int:
    from threedeg.io.sequence import Sequence

    total = len(Sequence.open(folder))
    return max(1, math.ceil(total / n)) if n else 1


def load_map(folder: Path):
    from threedeg.io.sequence import Sequence

    seq = Sequence.open(folder, need_map=True)
    return seq.map.xyz, seq.map_trajectory


def build_database(folder: Path, model_dir):
    from threedeg.database import PlaceDatabase
    from threedeg.model.runtime import DescriptorModel

    pts, traj = load_map(folder)
    t0 = time.perf_counter()
    db = PlaceDatabase.build(pts, traj, DescriptorModel.load(model_dir))
    return db, time.perf_counter() - t0


def place_table(db) -> np.ndarray:
    from threedeg.evaluate.command import place_pose_table

    return place_pose_table(db)


def run_engine(db, folder: Path, n_queries: int, top_k: int):
    from threedeg.evaluate.command import evaluate_database

    gc.collect()
    reset_peak_rss()
    base = current_rss_mib()
    t0 = time.perf_counter()
    # evaluate_database builds the Relocalizer (prepared map) inside, so its setup is in the peak.
    run, notes = evaluate_database(db, [folder], top_k=top_k, stride=stride_for(folder, n_queries))
    s = summarize(run.records, place_table(db), run.usage)
    s["peak_rss_mib"] = peak_rss_mib()
    s["base_rss_mib"] = base
    s["wall_s"] = time.perf_counter() - t0
    s["skipped"] = notes + s["skipped"]
    return run, s


def table_ii(worlds: dict, cache: Path, models: dict, n_queries: int, top_k: int,
             a_eval: Path | None = None) -> list[dict]:
    rows = []
    for role, (world, seed) in worlds.items():
        folder = simulate(world, seed, cache)
        if role == "A" and a_eval is not None:
            folder = a_eval
        for label, model_dir in models.items():
            db, build_s = build_database(folder, model_dir)
            _, s = run_engine(db, folder, n_queries, top_k)
            rows.append({"map": role, "world": folder.name, "model": label, "variant": db.model.variant,
                         "places": len(db), "build_s": build_s, **s})
            log(f"Table II {role} {folder.name} {label}: recall@1 {s['recall_at_k']['1']}, "
                f"yaw MAE {s['yaw_mae_deg']}, success {s['success_rate']}")
            del db
            gc.collect()
    return rows


BASELINES = ("scan-context", "fpfh-ransac", "kiss-matcher")


def table_iii(folder: Path, models: dict, n_queries: int, n_global: int, top_k: int,
              baselines=BASELINES) -> list[dict]:
    rows = []
    first_model = next(iter(models.values()))
    db, _ = build_database(folder, first_model)
    place_poses = place_table(db)
    _, s = run_engine(db, folder, n_queries, top_k)
    rows.append({"method": f"threedeg engine ({db.model.variant})", **s})
    log(f"Table III engine: {s['timing_ms']}")
    map_points, traj = load_map(folder)
    lidar = db.lidar
    methods = [(label, dict(model_dir=d), n_queries) for label, d in models.items()]
    methods += [(b, {}, n_queries if b == "scan-context" else n_global) for b in baselines]
    for name, kwargs, n in methods:
        gc.collect()
        reset_peak_rss()
        base = current_rss_mib()
        try:
            method = build_method(name if "model_dir" not in kwargs else "network", lidar=lidar, **kwargs)
        except MethodUnavailable as exc:
            rows.append({"method": name, "na": str(exc)})
            log(f"Table III {name}: NA ({exc})")
            continue
        if "model_dir" in kwargs:
            method.name = f"network {name} via baseline interface ({method.model.variant})"
        t0 = time.perf_counter()
        method.set_map(map_points, traj)
        setup_s = time.perf_counter() - t0
        refiner = CandidateRefiner.from_database(db)
        queries = list(iter_queries([folder], stride=stride_for(folder, n)))
        run = run_method(method, queries, top_k, refiner)
        s = summarize(run.records, place_poses, run.usage)
        s.update(peak_rss_mib=peak_rss_mib(), base_rss_mib=base, setup_s=setup_s)
        rows.append({"method": method.name, **s})
        log(f"Table III {method.name}: {s['timing_ms']}, success {s['success_rate']}")
        del method
    for name, reason in NOT_APPLICABLE.items():
        rows.append({"method": name, "na": reason})
    return rows


# ----------------------------------------------------------------------------------------- rendering
def f(v, fmt="{:.2f}", pct=False):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{100 * v:.1f} %" if pct else fmt.format(v)


def render_table_ii(rows) -> str:
    head = ("| map | world | model | queries | recall@1 | recall@5 | recall@25 | yaw MAE [°] | yaw STD [°] | "
            "transl. err. mean / std [m] | rot. err. mean [°] | success | false acc. | classifier recall |")
    lines = [head, "|" + "---|" * 14]
    for r in rows:
        cr = (r.get("classifier_recall") or {}).get("mean")
        lines.append(f"| {r['map']} | {r['world']} | {r['model']} | {r['queries']} | "
                     f"{f(r['recall_at_k']['1'], pct=True)} | {f(r['recall_at_k']['5'], pct=True)} | "
                     f"{f(r['recall_at_k']['25'], pct=True)} | {f(r['yaw_mae_deg'], '{:.1f}')} | "
                     f"{f(r['yaw_std_deg'], '{:.1f}')} | {f(r['translation_error_mean_m'], '{:.3f}')} / "
                     f"{f(r['translation_error_std_m'], '{:.3f}')} | {f(r['rotation_error_mean_deg'], '{:.2f}')} | "
                     f"{f(r['success_rate'], pct=True)} | {f(r['false_accept_rate'], pct=True)} | {f(cr, pct=True)} |")
    lines.append(f"| paper (3DEG) | Maps A–C | 3DEG | | | | | {PAPER_TABLE_II['yaw_mae_deg']} | | | | | | "
                 f"{PAPER_TABLE_II['classifier_recall']} |")
    return "\n".join(lines)


def render_table_iii(rows) -> str:
    head = ("| method | queries | time median / p95 [ms] | CPU [% of a core] | peak RSS [MiB] (base) | "
            "transl. err. mean [m] | rot. err. mean [°] | recall@1 | success | paper / reference |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        ref = REFERENCE_TABLE_III.get(r["method"], {})
        ref_s = ", ".join(f"{k} {v}" for k, v in ref.items())
        if "na" in r:
            lines.append(f"| {r['method']} | NA: {r['na']} | | | | | | | | {ref_s} |")
            continue
        t = r["timing_ms"]
        lines.append(f"| {r['method']} | {r['queries']} | {f(t['median'], '{:.0f}')} / {f(t['p95'], '{:.0f}')} | "
                     f"{f(r.get('cpu_percent'), '{:.0f}')} | {f(r.get('peak_rss_mib'), '{:.0f}')} "
                     f"({f(r.get('base_rss_mib'), '{:.0f}')}) | {f(r['translation_error_mean_m'], '{:.3f}')} | "
                     f"{f(r['rotation_error_mean_deg'], '{:.2f}')} | {f(r['recall_at_k']['1'], pct=True)} | "
                     f"{f(r['success_rate'], pct=True)} | {ref_s} |")
    for name, p in PAPER_TABLE_III.items():
        lines.append(f"| {name} | | {p['time']} | | {p['memory']} | | | | | {p['note']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny worlds in the roles of Maps A/B/C")
    ap.add_argument("--data-root", type=Path, default=None,
                    help="shared data folder holding Map C's mesh (default: $THREEDEG_DATA, else ../shared/data)")
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("THREEDEG_BENCH_CACHE", "/tmp/threedeg-bench")),
                    help="where simulated sequence folders are kept between runs")
    ap.add_argument("--model", action="append", default=[], metavar="LABEL=DIR",
                    help="a model folder to evaluate (repeatable); default: the shipped model")
    ap.add_argument("--queries", type=int, default=40, help="queries per map (evenly strided)")
    ap.add_argument("--global-queries", type=int, default=8, help="queries for the slow global registrations")
    ap.add_argument("--top-k", type=int, default=10)
    ap.add_argument("--skip-table2", action="store_true")
    ap.add_argument("--skip-table3", action="store_true")
    ap.add_argument("--baselines", default=",".join(BASELINES), help="comma-separated, of " + ", ".join(BASELINES))
    ap.add_argument("--train", action="store_true",
                    help="also train 3deg (and its stage-1 OREOS) on part of Map A and evaluate them")
    ap.add_argument("--train-epochs", type=int, default=4)
    ap.add_argument("--json", type=Path, help="write every figure as JSON here")
    ap.add_argument("--write-docs", type=Path, help="write the tables into this Markdown page")
    a = ap.parse_args(argv)

    models = {}
    for spec in a.model:
        label, _, d = spec.partition("=")
        models[label] = Path(d) if d else Path(label)
    if not models:
        models = {"shipped": None}
    from threedeg.sim import shared_world

    worlds = {role: (shared_world(world, a.data_root), seed)
              for role, (world, seed) in (QUICK_WORLDS if a.quick else FULL_WORLDS).items()}
    a.cache.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    a_eval = None
    if a.train:
        train_dir, a_eval = split_map_a(simulate(*worlds["A"], a.cache), a.cache)
        models = {**models, **train_on_part_of_a(train_dir, a.cache, a.train_epochs)}
    t2 = [] if a.skip_table2 else table_ii(worlds, a.cache, models, a.queries, a.top_k, a_eval)
    baselines = [b for b in a.baselines.split(",") if b]
    t3 = [] if a.skip_table3 else table_iii(simulate(*worlds["B"], a.cache), models, a.queries,
                                            a.global_queries, a.top_k, baselines)
    elapsed = time.perf_counter() - t0
    cmd = "python benchmarks/paper_tables.py " + " ".join(argv if argv is not None else sys.argv[1:])
    md = (f"Models: {describe_models(models)}\n\n"
          + (f"#### Table II (in form): yaw, pose and classifier figures on Maps A/B/C\n\n{render_table_ii(t2)}\n\n"
             if t2 else "")
          + (f"#### Table III (in form): time, CPU, memory and error per method (Map B)\n\n{render_table_iii(t3)}\n\n"
             if t3 else "")
          + f"Command: `{cmd.strip()}` — {elapsed / 60:.1f} min on {platform.processor() or platform.machine()}, "
            f"{os.cpu_count()} cores, top-k {a.top_k}.\n")
    print(md)
    if a.json:
        a.json.write_text(json.dumps({"table_ii": t2, "table_iii": t3, "command": cmd, "elapsed_s": elapsed},
                                     indent=1, default=str))
    if a.write_docs:
        block = ("quick" if a.quick else "full") + ("-table3" if a.skip_table2 else "")
        write_docs(a.write_docs, md, block)
    return 0


def describe_models(models: dict) -> str:
    """One phrase per model: its label, variant and the first line of its model card."""
    from threedeg.model.runtime import DEFAULT_MODEL_DIR

    parts = []
    for label, d in models.items():
        folder = Path(d) if d is not None else DEFAULT_MODEL_DIR
        card = folder / "MODEL_CARD.md"
        lines = [ln.strip() for ln in card.read_text().splitlines() if ln.strip()] if card.exists() else []
        variant = json.loads((folder / "config.json").read_text()).get("variant", "?")
        headline = next((ln for ln in lines if not ln.startswith("#")), "")[:300]
        parts.append(f"**{label}** (`{variant}`{', shipped' if d is None else ''}): {headline}")
    return "; ".join(parts)


def write_docs(path: Path, tables_md: str, block: str = "full") -> None:
    """Replace one generated block of the results page (between its markers), keeping the rest of the page."""
    begin, end = f"<!-- paper_tables:{block}:begin -->", f"<!-- paper_tables:{block}:end -->"
    text = path.read_text() if path.exists() else f"# Results\n\n{begin}\n{end}\n"
    if begin not in text:
        text += f"\n{begin}\n{end}\n"
    pre, rest = text.split(begin, 1)
    post = rest.split(end, 1)[1] if end in rest else ""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(f"{pre}{begin}\n{tables_md}\n{end}{post}")
    tmp.replace(path)


if __name__ == "__main__":
    sys.exit(main())
