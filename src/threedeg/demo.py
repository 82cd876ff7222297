"""``threedeg demo``: the whole pipeline on a built-in world with the shipped model, in well under a minute.

Simulates a tiny tunnel (threedeg.sim), builds the place database from its map and map trajectory,
locates every query scan with no initial guess, prints a table of successes, errors and latency, and
writes a top-down PNG of the map with the true and the estimated poses.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEMO_WORLD = "tiny-tunnel"
# A seed the shipped model was not trained on (see the model card's list of training worlds).
DEMO_SEED = 2026


@dataclass
class QueryOutcome:
    scan: int
    success: bool  # the engine said "localized"
    correct: bool  # ... and the pose is within 0.5 m and 5° of the truth (evaluate.metrics.is_success)
    translation_error_m: float | None
    rotation_error_deg: float | None
    latency_ms: float
    place: int | None


def run_demo(out: Path, world: str = DEMO_WORLD, seed: int = DEMO_SEED, model=None, queries: int | None = 30,
             console=None) -> dict:
    """Write the demo folder ``out`` whole (staged, then swapped in; marked as a demo folder so that the next
    demo may replace it) and return the summary."""
    from rich.console import Console

    from threedeg.io.outputs import staged_dir, write_marker

    console = console or Console()
    out = Path(out)
    with staged_dir(out) as stage:
        summary = _demo_into(stage, world, seed, model, queries, console)
        write_marker(stage, "demo")
    console.print(f"wrote {out / 'demo.png'} and {out / 'summary.json'} (database in {out / 'database'})")
    return summary


def _demo_into(out: Path, world: str, seed: int, model, queries: int | None, console) -> dict:
    from threedeg.database import load_model
    from threedeg.evaluate.metrics import is_success
    from threedeg.geometry import pose_error
    from threedeg.io.sequence import Sequence
    from threedeg.pipeline import build_database
    from threedeg.relocalize import Relocalizer
    from threedeg.sim import simulate_sequence

    timings = {}

    t = time.perf_counter()
    with console.status(f"simulating '{world}' (seed {seed}) with a VLP-16 …"):
        seq_dir = simulate_sequence(world, out / "sequence", seed=seed, queries=queries)
    seq = Sequence.open(seq_dir, need_map=True, need_poses=True)
    timings["simulate_s"] = time.perf_counter() - t

    t = time.perf_counter()
    with console.status(f"building the place database ({len(seq.map_trajectory)} places) …"):
        mdl = load_model(None) if model is None else model
        db = build_database(seq.map.xyz, seq.map_trajectory, mdl, lidar=seq.lidar)
        db.save(out / "database")
    timings["build_s"] = time.perf_counter() - t

    reloc = Relocalizer(db)
    outcomes: list[QueryOutcome] = []
    estimates = []
    t = time.perf_counter()
    with console.status(f"locating {len(seq)} scans …"):
        for i in range(len(seq)):
            res = reloc.locate(seq.scan(i).xyz, top_k=10)
            truth = seq.scan_poses.poses[i]
            if res.success:
                dt, dr = pose_error(res.pose, truth)
                correct = bool(is_success(dt, dr))
                estimates.append(res.pose)
            else:
                dt = dr = None
                correct = False
                estimates.append(None)
            outcomes.append(QueryOutcome(i, res.success, correct, dt, dr, res.timing_ms["total"], res.place))
    timings["locate_s"] = time.perf_counter() - t

    summary = summarize(outcomes)
    summary.update({k: round(v, 2) for k, v in timings.items()})
    summary.update(world=world, seed=seed, places=len(db), model=getattr(mdl, "variant", None))
    print_table(console, outcomes, summary)
    png = out / "demo.png"
    plot_top_down(png, db.map_points, db.poses, seq.scan_poses.poses, estimates, outcomes, world)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def summarize(outcomes: list[QueryOutcome]) -> dict:
    n = len(outcomes)
    lat = np.array([o.latency_ms for o in outcomes]) if outcomes else np.zeros(1)
    te = np.array([o.translation_error_m for o in outcomes if o.success])
    re = np.array([o.rotation_error_deg for o in outcomes if o.success])
    return {
        "queries": n,
        "localized": int(sum(o.success for o in outcomes)),
        "correct": int(sum(o.correct for o in outcomes)),
        "wrong": int(sum(o.success and not o.correct for o in outcomes)),
        "success_rate": round(sum(o.correct for o in outcomes) / max(n, 1), 4),
        "translation_error_median_m": round(float(np.median(te)), 4) if len(te) else None,
        "rotation_error_median_deg": round(float(np.median(re)), 4) if len(re) else None,
        "latency_median_ms": round(float(np.median(lat)), 2),
        "latency_p95_ms": round(float(np.percentile(lat, 95)), 2),
    }


def print_table(console, outcomes: list[QueryOutcome], summary: dict, max_rows: int = 40) -> None:
    from rich.table import Table

    table = Table(title=f"threedeg demo: {summary['world']} (seed {summary['seed']}), {summary['places']} places, "
                        f"model {summary['model']}")
    for col in ("scan", "result", "place", "Δt [m]", "Δθ [°]", "latency [ms]"):
        table.add_column(col, justify="right")
    for o in outcomes[:max_rows]:
        result = ("[green]ok[/]" if o.correct else "[red]wrong[/]") if o.success else "[yellow]not localized[/]"
        table.add_row(str(o.scan), result, "" if o.place is None else str(o.place),
                      "" if o.translation_error_m is None else f"{o.translation_error_m:.3f}",
                      "" if o.rotation_error_deg is None else f"{o.rotation_error_deg:.2f}", f"{o.latency_ms:.1f}")
    if len(outcomes) > max_rows:
        table.add_row("…", f"{len(outcomes) - max_rows} more", "", "", "", "")
    console.print(table)
    from threedeg.evaluate import metrics as M

    s = summary
    te = s["translation_error_median_m"]
    re = s["rotation_error_median_deg"]
    console.print(
        f"[bold]{s['correct']}/{s['queries']} located correctly[/] (< {M.SUCCESS_TRANSLATION_M} m and "
        f"< {M.SUCCESS_ROTATION_DEG}°), "
        f"{s['wrong']} wrong, {s['queries'] - s['localized']} not localized; median error "
        f"{'–' if te is None else f'{te:.3f} m'} / {'–' if re is None else f'{re:.2f}°'}; latency median "
        f"{s['latency_median_ms']:.0f} ms, p95 {s['latency_p95_ms']:.0f} ms; simulate {s['simulate_s']:.1f} s, "
        f"build {s['build_s']:.1f} s, locate {s['locate_s']:.1f} s")


def plot_top_down(path: Path, map_points, place_poses, true_poses, estimates, outcomes, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from threedeg.io.pointcloud import atomic_write_bytes

    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    pts = np.asarray(map_points)
    if len(pts) > 60000:
        pts = pts[np.random.default_rng(0).choice(len(pts), 60000, replace=False)]
    ax.scatter(pts[:, 0], pts[:, 1], s=0.3, c="0.75", linewidths=0, label="map", rasterized=True)
    ax.plot(place_poses[:, 0, 3], place_poses[:, 1, 3], ".", ms=3, c="0.35", label="database places")

    def arrows(poses, color, label, marker):
        poses = np.asarray(poses)
        if len(poses) == 0:
            return
        x, y = poses[:, 0, 3], poses[:, 1, 3]
        ax.scatter(x, y, s=28, marker=marker, c=color, label=label, zorder=3)
        ax.quiver(x, y, poses[:, 0, 0], poses[:, 1, 0], color=color, scale=35, width=0.003, zorder=3)

    arrows(true_poses, "tab:green", "true pose", "o")
    good = [e for e, o in zip(estimates, outcomes) if e is not None and o.correct]
    bad = [e for e, o in zip(estimates, outcomes) if e is not None and not o.correct]
    arrows(good, "tab:blue", "estimated (correct)", "x")
    arrows(bad, "tab:red", "estimated (wrong)", "x")
    missed = [t for t, o in zip(true_poses, outcomes) if not o.success]
    if missed:
        m = np.asarray(missed)
        ax.scatter(m[:, 0, 3], m[:, 1, 3], s=80, facecolors="none", edgecolors="tab:orange",
                   label="not localized", zorder=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"threedeg demo: {title}, top-down")
    ax.legend(loc="best", fontsize=8, markerscale=1.5)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())


def cmd_demo(out: Path = Path("threedeg-demo")) -> int:
    """``threedeg demo``: exit 0 when every query that was localized is correct and most are localized."""
    from threedeg.io.outputs import check_output_dir
    from threedeg.model.runtime import DEFAULT_MODEL_DIR

    # Before any work: --out is new, empty or an earlier demo folder (not the shipped model's folder).
    out = check_output_dir(Path(out), "demo", inputs=(DEFAULT_MODEL_DIR,))
    summary = run_demo(out)
    return 0 if summary["wrong"] == 0 and summary["success_rate"] >= 0.5 else 1
