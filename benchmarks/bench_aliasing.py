"""False accepts under aliasing and degeneracy: the room-and-pillar mine and a featureless straight tunnel.

    python benchmarks/bench_aliasing.py [--work /tmp/aliasing] [--queries 200] [--worlds pittsburgh,straight]

A re-localizer that answers with a confident wrong pose is worse than one that says "not localized". For
each world this simulates a sequence (``threedeg.sim.simulate_sequence``, what ``threedeg simulate`` runs),
builds the place database with the shipped model and locates every query scan with the engine's
``Relocalizer`` (default settings, top-k 10). Each query is one of

    success          accepted, within 0.5 m and 5° of the ground truth
    false accept     accepted, but more than 0.5 m or 5° off (the failure this benchmark is about)
    not localized    rejected by the engine's verification

Worlds: ``pittsburgh`` — the NIOSH-style room-and-pillar mine (mines/pittsburgh in the shared data folder, 252 × 327 m
of identical pillars and 4-way junctions: aliasing); ``straight`` — a generated 300 m straight box corridor
(4 m × 3 m, no features: translation along the axis is unobservable, degeneracy).

For every accepted pose it also measures three verification signals, computed here with the engine's own map
and registration; the engine now gates on fitness and λ_min (threedeg.refine.verify) and runs its own rival
search (the `rivals` settings group), and these re-scorings show how much margin each signal leaves:

    inlier fitness / rmse      what the engine accepts on (threedeg.refine.verify)
    degeneracy λ_min           smallest eigenvalue of the point-to-plane Hessian's translation block
                               H_t = (1/N) Σ n_i n_iᵀ over the inliers' map normals (Gelfand et al., "Geometrically
                               stable sampling for the ICP algorithm", 3DIM 2003; Zhang et al., "On degeneracy of
                               optimization-based state estimation problems", ICRA 2016): ≈ 0 along a direction
                               no surface constrains, e.g. the axis of a straight tunnel; ≤ 1/3 by construction
    top-k ambiguity            the best fitness of a verified pose from the other top-5 candidates (both yaw
                               hypotheses) that lies > 1 m or > 10° away from the accepted one, divided by the
                               accepted fitness: ≈ 1 when another place explains the scan as well (aliasing)

and prints, per world and over both, the false-accept and success rates the engine gets and would get with
each extra gate, plus the signals' quantiles for correct and false accepts (the separation).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

# In the shared data folder (threedeg.sim.data_root: --data-root, else $THREEDEG_DATA, else ../shared/data).
PITTSBURGH = "mines/pittsburgh/pittsburgh_mine.dae"
# Extra gates tried on the accepted poses: (signal, keep if ≥ or <, thresholds).
GATES = [("fitness", "≥", (0.8, 0.9, 0.93, 0.95)), ("rmse", "<", (0.04, 0.035, 0.03)),
         ("lambda_min", "≥", (0.005, 0.02, 0.05, 0.1)), ("ambiguity", "<", (0.98, 0.95, 0.9))]
# Combinations: (name, {signal: (op, threshold)}).
COMBINED = [("fitness ≥ 0.93 and rmse < 0.035", {"fitness": ("≥", 0.93), "rmse": ("<", 0.035)}),
            ("fitness ≥ 0.93 and lambda_min ≥ 0.05", {"fitness": ("≥", 0.93), "lambda_min": ("≥", 0.05)}),
            ("fitness ≥ 0.93 and rmse < 0.035 and lambda_min ≥ 0.05",
             {"fitness": ("≥", 0.93), "rmse": ("<", 0.035), "lambda_min": ("≥", 0.05)})]


def straight_corridor(path: Path, length_m: float = 300.0, width_m: float = 4.0, height_m: float = 3.0) -> Path:
    """A closed box corridor, faces turned inwards (the sensor is inside)."""
    import trimesh

    box = trimesh.creation.box(extents=[length_m, width_m, height_m])
    box.apply_translation([length_m / 2, 0.0, height_m / 2])
    box.invert()
    path.parent.mkdir(parents=True, exist_ok=True)
    box.export(path)
    return path


def simulate(world: str, work: Path, queries: int, seed: int, data_root: Path | None = None) -> Path:
    from threedeg.sim import shared_world, simulate_sequence

    out = work / world
    if (out / "meta.json").exists():
        return out
    if world == "pittsburgh":
        source = Path(shared_world(PITTSBURGH, data_root))
    else:
        source = straight_corridor(work / "straight.ply")
    if not source.exists():
        raise SystemExit(f"{source}: not found")
    return simulate_sequence(source, out, seed=seed, spacing=2.0, queries=queries)


def hessian_lambda_min(prepared, points_map: np.ndarray, inlier_m: float) -> tuple[float, list[float]]:
    """λ_min of (1/N) Σ n nᵀ over the scan points' nearest map normals within inlier_m; and its eigenvector."""
    d, _, idx = prepared.nearest(points_map, inlier_m)
    ok = np.isfinite(d)
    if ok.sum() < 10:
        return 0.0, [0.0, 0.0, 0.0]
    n = prepared.normals_of(idx[ok])
    H = n.T @ n / len(n)
    w, v = np.linalg.eigh(H)
    return float(w[0]), [round(float(x), 3) for x in np.abs(v[:, 0])]


def ambiguity(reloc, obs, res, top_k: int, others: int = 5) -> float:
    """Best verified fitness among the top candidates' hypotheses that land away from the accepted pose,
    relative to the accepted fitness (0: no rival)."""
    from threedeg.geometry import yaw_pose
    from threedeg.refine import prepare_scan, refine, relative_pose_error

    db = reloc.db
    cfg = reloc.refine_config
    scan = prepare_scan(obs.points, cfg)
    dist, idx = db.index.query(obs.q, top_k)
    yaws = np.asarray(db.model.yaw(obs.w, db.w[idx]).yaw_rad, dtype=float).reshape(-1)
    rival = 0.0
    for rank in range(min(others, len(idx))):
        for h in (yaws[rank], yaws[rank] + np.pi):
            out = refine(reloc.prepared, scan, db.poses[idx[rank]] @ yaw_pose(h), float(dist[rank]), cfg,
                         verification=reloc.verification)
            if not out.verification.accepted:
                continue
            dt, dr = relative_pose_error(out.pose, res.pose)
            if dt > 1.0 or dr > 10.0:
                rival = max(rival, out.verification.fitness)
    return rival / max(res.fitness, 1e-9)


def run_world(world: str, work: Path, queries: int, top_k: int, seed: int, data_root: Path | None = None
              ) -> tuple[dict, list[dict]]:
    from threedeg.evaluate.metrics import is_success
    from threedeg.io.sequence import Sequence
    from threedeg.pipeline import build_database
    from threedeg.refine import prepare_scan, relative_pose_error
    from threedeg.relocalize import Relocalizer

    t0 = time.perf_counter()
    seq = Sequence.open(simulate(world, work, queries, seed, data_root), need_map=True, need_poses=True)
    t_sim = time.perf_counter() - t0
    db = build_database(seq.map.xyz, seq.map_trajectory, lidar=seq.lidar)
    reloc = Relocalizer(db)
    t_db = time.perf_counter() - t0 - t_sim
    rows = []
    for i in range(min(len(seq), queries)):
        obs = reloc.observe(seq.scan(i).xyz, source=str(seq.scan_paths[i]))
        res = reloc.locate_observation(obs, top_k)
        row = {"world": world, "scan": i, "label": seq.labels[i] if seq.labels else None, "accepted": res.success}
        if res.success:
            dt, dr = relative_pose_error(res.pose, seq.scan_poses.poses[i])
            scan = prepare_scan(obs.points, reloc.refine_config)
            moved = scan.points @ res.pose[:3, :3].T + res.pose[:3, 3]
            lam, axis = hessian_lambda_min(reloc.prepared, moved, reloc.verification.inlier_m)
            row.update(err_m=round(dt, 3), err_deg=round(dr, 2), correct=bool(is_success(dt, dr)),
                       fitness=round(res.fitness, 4), rmse=round(res.rmse, 4), lambda_min=round(lam, 5),
                       weak_axis=axis, ambiguity=round(ambiguity(reloc, obs, res, top_k), 4))
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    summary = summarize(rows)
    summary.update(places=len(db), queries=len(rows), seconds={"simulate": round(t_sim, 1),
                   "build_db": round(t_db, 1), "locate": round(time.perf_counter() - t0 - t_sim - t_db, 1)})
    return summary, rows


def rates(rows, gate=lambda r: True) -> dict:
    n = max(len(rows), 1)
    acc = [r for r in rows if r["accepted"] and gate(r)]
    fa = sum(not r["correct"] for r in acc)
    return {"false_accept_rate": round(fa / n, 4), "success_rate": round((len(acc) - fa) / n, 4),
            "not_localized_rate": round(1 - len(acc) / n, 4), "false_accepts": fa}


def quantiles(vals) -> dict | None:
    if not vals:
        return None
    q = np.quantile(vals, [0.0, 0.1, 0.5, 0.9, 1.0])
    return dict(zip(("min", "p10", "median", "p90", "max"), (round(float(x), 4) for x in q)))


def _passes(r: dict, tests: dict) -> bool:
    return all(r[sig] >= tau if op == "≥" else r[sig] < tau for sig, (op, tau) in tests.items())


def summarize(rows) -> dict:
    out = {"engine": rates(rows)}
    for sig, op, taus in GATES:
        for tau in taus:
            out[f"with {sig} {op} {tau}"] = rates(rows, lambda r, t={sig: (op, tau)}: _passes(r, t))
    for name, tests in COMBINED:
        out[f"with {name}"] = rates(rows, lambda r, t=tests: _passes(r, t))
    acc = [r for r in rows if r["accepted"]]
    out["separation"] = {sig: {"correct": quantiles([r[sig] for r in acc if r["correct"]]),
                               "false": quantiles([r[sig] for r in acc if not r["correct"]])}
                         for sig in ("fitness", "rmse", "lambda_min", "ambiguity")}
    out["false_accept_errors_m"] = quantiles([r["err_m"] for r in acc if not r["correct"]])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/threedeg-aliasing"))
    ap.add_argument("--worlds", default="pittsburgh,straight")
    ap.add_argument("--data-root", type=Path, default=None, help="shared data folder holding the pittsburgh mesh")
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--top-k", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rows", type=Path, help="also write every query's row as JSON Lines here")
    ap.add_argument("--summarize", type=Path, help="only summarize rows written earlier with --rows")
    args = ap.parse_args(argv)
    if args.summarize:
        rows = [json.loads(ln) for ln in args.summarize.read_text().splitlines() if ln.strip()]
        report = {w: summarize([r for r in rows if r["world"] == w]) for w in dict.fromkeys(r["world"] for r in rows)}
        report["all"] = summarize(rows)
        print(json.dumps(report, indent=1, ensure_ascii=False))
        return 0
    report, all_rows = {}, []
    for world in args.worlds.split(","):
        report[world], rows = run_world(world, args.work, args.queries, args.top_k, args.seed, args.data_root)
        all_rows += rows
    report["all"] = summarize(all_rows)
    if args.rows:
        args.rows.write_text("".join(json.dumps(r) + "\n" for r in all_rows))
    print(json.dumps(report, indent=1, ensure_ascii=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
