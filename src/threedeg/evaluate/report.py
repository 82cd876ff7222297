"""The evaluation report: a Markdown page with PNG plots (matplotlib, Agg backend, no display needed).

    OUT_DIR/index.md            the figures as a table, the plots, what was skipped and why
    OUT_DIR/recall_at_k.png     recall@k for k = 1…25 (the paper's recall curve), one line per method
    OUT_DIR/yaw_error.png       histogram of the yaw error before refinement
    OUT_DIR/map_topdown.png     the map from above with each query: success, false accept, not localized
    OUT_DIR/confusion.png       classifier confusion matrix (rows: true class)
    OUT_DIR/latency.png         per-query latency histogram (needs no ground truth)

A plot that needs ground truth (or labels, or a classifier) that the queries lack is left out and the page
says so in one line. The folder is written to a temporary sibling and renamed, so a failed run never
leaves a half-written report.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from threedeg.evaluate import metrics as M
from threedeg.evaluate.summary import per_query_errors
from threedeg.io.outputs import staged_dir, write_marker


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _fmt(v, digits=3, pct=False):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if pct:
        return f"{100 * v:.1f} %"
    if isinstance(v, float):
        return f"{v:.0f}" if abs(v) >= 100 else f"{v:.{digits}g}"
    return str(v)


def plot_recall(path: Path, curves: dict[str, dict]) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for name, curve in curves.items():
        ks = sorted(int(k) for k in curve)
        ax.plot(ks, [100 * (curve[str(k)] if curve[str(k)] is not None else np.nan) for k in ks],
                marker="o", ms=3, label=name)
    ax.set_xlabel("k (top-k retrieved places)")
    ax.set_ylabel("recall@k [%]  (hit: a place within 3 m)")
    ax.set_xlim(1, 25)
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_yaw_hist(path: Path, errors_deg: dict[str, np.ndarray]) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    bins = np.linspace(0, 180, 37)
    for name, e in errors_deg.items():
        ax.hist(e[np.isfinite(e)], bins=bins, alpha=0.6, label=f"{name} (MAE {np.nanmean(e):.1f}°)")
    ax.set_xlabel("|yaw error| before refinement [deg]")
    ax.set_ylabel("queries")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_topdown(path: Path, map_points: np.ndarray | None, place_poses: np.ndarray, records, errors) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 7))
    if map_points is not None and len(map_points):
        pts = np.asarray(map_points)[:, :3]
        if len(pts) > 200_000:
            pts = pts[np.random.default_rng(0).choice(len(pts), 200_000, replace=False)]
        ax.scatter(pts[:, 0], pts[:, 1], s=0.5, c="0.6", lw=0, rasterized=True)
    ax.plot(place_poses[:, 0, 3], place_poses[:, 1, 3], "-", c="0.4", lw=0.8, label="map trajectory")
    gt = errors["has_gt"]
    truth = np.array([r.true_pose[:3, 3] if r.true_pose is not None else [np.nan] * 3 for r in records])
    est = np.array([r.pose[:3, 3] if (r.pose is not None and r.accepted) else [np.nan] * 3 for r in records])
    if len(records):
        succ, acc = errors["success"], errors["accepted"]
        groups = [(gt & succ, "tab:green", "o", "success (<0.5 m, <5°)"),
                  (gt & acc & ~succ, "tab:red", "x", "accepted but wrong"),
                  (gt & ~acc, "tab:orange", "^", "not localized")]
        for mask, colour, marker, label in groups:
            if mask.any():
                ax.scatter(truth[mask, 0], truth[mask, 1], c=colour, marker=marker, s=22, label=label, zorder=3)
        wrong = gt & acc & ~succ
        for i in np.nonzero(wrong)[0]:
            ax.plot([truth[i, 0], est[i, 0]], [truth[i, 1], est[i, 1]], c="tab:red", lw=0.5, alpha=0.6)
        no_gt = ~gt & acc
        if no_gt.any():
            ax.scatter(est[no_gt, 0], est[no_gt, 1], c="tab:blue", marker=".", s=20,
                       label="estimate (no ground truth)", zorder=3)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_confusion(path: Path, counts: np.ndarray, classes=M.CLASSES) -> None:
    plt = _plt()
    counts = np.asarray(counts)
    rows = counts.sum(axis=1, keepdims=True)
    frac = np.divide(counts, rows, out=np.zeros(counts.shape, float), where=rows > 0)
    fig, ax = plt.subplots(figsize=(4.5, 4))
    ax.imshow(frac, vmin=0, vmax=1, cmap="Blues")
    for i in range(len(classes)):
        for j in range(len(classes)):
            ax.text(j, i, f"{counts[i, j]}\n{100 * frac[i, j]:.0f} %", ha="center", va="center",
                    color="white" if frac[i, j] > 0.5 else "black", fontsize=9)
    ax.set_xticks(range(len(classes)), classes)
    ax.set_yticks(range(len(classes)), classes)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_latency(path: Path, times_ms: dict[str, np.ndarray]) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for name, t in times_ms.items():
        t = t[np.isfinite(t)]
        if t.size:
            ax.hist(t, bins=30, alpha=0.6, label=f"{name} (median {np.median(t):.0f} ms)")
    ax.set_xlabel("latency per query [ms]")
    ax.set_ylabel("queries")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


SUMMARY_ROWS = [
    ("queries", "queries", None), ("queries_with_ground_truth", "with ground truth", None),
    ("recall_at_k.1", "recall@1", "pct"), ("recall_at_k.5", "recall@5", "pct"),
    ("recall_at_k.10", "recall@10", "pct"), ("recall_at_k.25", "recall@25", "pct"),
    ("yaw_mae_deg", "yaw MAE before refinement [deg]", None), ("yaw_std_deg", "yaw STD [deg]", None),
    ("translation_error_mean_m", "translation error mean [m]", None),
    ("translation_error_std_m", "translation error std [m]", None),
    ("rotation_error_mean_deg", "rotation error mean [deg]", None),
    ("success_rate", "success (<0.5 m, <5°)", "pct"), ("false_accept_rate", "false accepts (of accepted)", "pct"),
    ("classifier_recall.mean", "classifier recall (mean of classes)", "pct"),
    ("timing_ms.median", "latency median [ms]", None), ("timing_ms.p95", "latency p95 [ms]", None),
    ("cpu_percent", "CPU [% of one core]", None), ("peak_rss_mib", "peak memory [MiB]", None),
]


def lookup(summary: dict, dotted: str):
    v = summary
    for part in dotted.split("."):
        if not isinstance(v, dict) or part not in v:
            return None
        v = v[part]
    return v


def write_report(out_dir: str | Path, runs, summaries: dict[str, dict], place_poses: np.ndarray,
                 map_points: np.ndarray | None = None, title: str = "threedeg evaluation",
                 command: str | None = None) -> Path:
    """Write the report folder atomically (with the marker by which a later ``evaluate --report`` recognises and
    replaces it); ``runs`` are MethodRun objects, the first one drives the map plot."""
    out_dir = Path(out_dir)
    with staged_dir(out_dir) as tmp:
        plots, skipped = _write_plots(tmp, runs, summaries, np.asarray(place_poses, float), map_points)
        lines = [f"# {title}", ""]
        if command:
            lines += ["```", command, "```", ""]
        names = list(summaries)
        lines += ["| figure | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for key, label, kind in SUMMARY_ROWS:
            lines.append(f"| {label} | " + " | ".join(_fmt(lookup(summaries[n], key), pct=kind == "pct")
                                                   for n in names) + " |")
        lines.append("")
        for fname, caption in plots:
            lines += [f"## {caption}", "", f"![{caption}]({fname})", ""]
        notes = skipped + [f"{n}: {s}" for n in names for s in summaries[n].get("skipped", [])]
        if notes:
            lines += ["## Skipped", ""] + [f"- {s}" for s in notes] + [""]
        (tmp / "index.md").write_text("\n".join(lines))
        # The figures as numbers, with the settings each run used: a report can be reproduced from itself.
        (tmp / "summary.json").write_text(json.dumps(summaries, indent=2, default=float) + "\n")
        write_marker(tmp, "report")
    return out_dir


def _write_plots(folder: Path, runs, summaries, place_poses, map_points):
    plots, skipped = [], []
    errors = {run.name: per_query_errors(run.records, place_poses) for run in runs}
    curves = {n: s["recall_curve"] for n, s in summaries.items()
              if s.get("recall_queries") and s.get("recall_curve")}
    if curves:
        plot_recall(folder / "recall_at_k.png", curves)
        plots.append(("recall_at_k.png", "Recall@k"))
    else:
        skipped.append("recall@k plot: no query with ground truth within 3 m of a map place")
    yaw = {n: e["yaw_err_deg"] for n, e in errors.items() if np.isfinite(e["yaw_err_deg"]).any()}
    if yaw:
        plot_yaw_hist(folder / "yaw_error.png", yaw)
        plots.append(("yaw_error.png", "Yaw error before refinement"))
    else:
        skipped.append("yaw-error histogram: no retrieved place within 3 m of a ground-truth pose")
    if runs:
        plot_topdown(folder / "map_topdown.png", map_points, place_poses, runs[0].records, errors[runs[0].name])
        plots.append(("map_topdown.png", f"Map from above: {runs[0].name}"))
    first = summaries[runs[0].name] if runs else {}
    if first.get("confusion_matrix"):
        plot_confusion(folder / "confusion.png", np.array(first["confusion_matrix"]["counts"]))
        plots.append(("confusion.png", "Classifier confusion matrix"))
    else:
        skipped.append("confusion matrix: no labels or no classifier output")
    times = {run.name: np.array([r.time_ms for r in run.records], float) for run in runs}
    if any(np.isfinite(t).any() for t in times.values()):
        plot_latency(folder / "latency.png", times)
        plots.append(("latency.png", "Latency per query"))
    return plots, skipped
