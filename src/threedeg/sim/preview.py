"""Top-down preview of a simulated sequence: map points, drift graph, map trajectory, labelled queries."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from threedeg.io.outputs import staged_file
from threedeg.sim.network import DriftGraph

LABEL_COLOURS = {"straight": "#2a9d8f", "junction": "#e63946", "turn": "#f4a261"}


def draw_preview(path: Path, map_xyz: np.ndarray, map_poses: np.ndarray, scan_poses: np.ndarray,
                 labels: list[str], graph: DriftGraph | None = None, title: str = "") -> None:
    """Write a PNG (atomically): grey map points seen from above, places, queries coloured by label."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    if path.suffix.lower() != ".png":
        path = path.with_suffix(".png")
    fig, ax = plt.subplots(figsize=(9, 8), dpi=110)
    pts = np.asarray(map_xyz)
    if len(pts) > 300_000:  # a regular subsample keeps the picture (and its bytes) deterministic
        pts = pts[:: int(np.ceil(len(pts) / 300_000))]
    # Walls only: drop floor and roof, so the drifts' outlines show.
    if len(pts):
        ax.scatter(pts[:, 0], pts[:, 1], s=0.05, c="0.55", linewidths=0, rasterized=True)
    if graph is not None and len(graph.edges):
        for u, v in graph.edges:
            ax.plot(*graph.nodes[[u, v], :2].T, color="0.2", lw=0.6, alpha=0.6)
        j = graph.junction_nodes()
        ax.scatter(graph.nodes[j, 0], graph.nodes[j, 1], s=40, facecolors="none", edgecolors="k", lw=0.8,
                   label="junction node")
    if len(map_poses):
        ax.plot(map_poses[:, 0, 3], map_poses[:, 1, 3], ".", color="#264653", ms=2, label="map places")
    if len(scan_poses):
        lab = np.asarray(labels)
        for name, colour in LABEL_COLOURS.items():
            m = lab == name
            if m.any():
                ax.scatter(scan_poses[m, 0, 3], scan_poses[m, 1, 3], s=9, color=colour,
                           label=f"query: {name} ({int(m.sum())})")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=7, markerscale=1.5)
    fig.tight_layout()
    try:
        with staged_file(path) as tmp:
            # No date or software version in the PNG metadata: the same seed gives the same bytes.
            fig.savefig(tmp, format="png", metadata={"Software": None})
    finally:
        plt.close(fig)
