"""``threedeg simulate``: the CLI's entry into the simulator."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from threedeg.errors import InputError
from threedeg.io.outputs import check_output_dir, check_output_file


def check_outputs(world: str, out: Path, lidar: str, preview: Path | None) -> tuple[Path, Path | None]:
    """Before any work: --out is new, empty or an earlier simulated sequence and --preview a new or regular file,
    neither of them the world or the LiDAR file given."""
    inputs = (world, lidar)  # names of presets are no files: the guard passes over what does not exist
    out = check_output_dir(out, "simulate", inputs=inputs)
    if preview is not None:
        if os.path.realpath(preview) == os.path.realpath(out):
            raise InputError(f"{preview}: --preview names the --out folder; give a PNG file")
        preview = check_output_file(preview, "png", inputs=inputs, option="--preview")
    return out, preview


def cmd_simulate(world: str, out: Path, seed: int = 0, lidar: str = "vlp16", platform: str = "ground",
                 spacing: float = 1.0, preview: Path | None = None, scale: float | None = None,
                 up_axis: str | None = None, map_style: str = "default", map_voxel: float | None = None,
                 drift: float | None = None, drift_deg: float | None = None, blur: float | None = None,
                 ghosts: float = 0.0, unmapped: float = 0.0, query_offset_m: float | None = None,
                 queries: int | None = None) -> int:
    from threedeg.sim.map_styles import resolve_map_style
    from threedeg.sim.sequence import simulate_sequence

    out, preview = check_outputs(world, Path(out), lidar, preview)
    if seed < 0:
        raise InputError(f"--seed must be ≥ 0 (got {seed})")
    if scale is not None and not scale > 0:
        raise InputError(f"--scale must be positive (got {scale})")
    style = None
    if map_style != "default" or any(v is not None for v in (map_voxel, drift, drift_deg, blur)) or ghosts or unmapped:
        style = resolve_map_style(map_style, voxel_m=map_voxel, drift_m_per_m=drift, drift_deg_per_m=drift_deg,
                                  blur=blur, ghosts_per_100m=ghosts, unmapped_per_100m=unmapped)
        if style.name != "slam" and any(v is not None for v in (drift, drift_deg, blur)):
            raise InputError("--drift, --drift-deg and --blur need --map-style slam")
    path = simulate_sequence(world, Path(out), seed=seed, lidar=lidar, platform=platform, spacing=spacing,
                             scale=scale, up_axis=up_axis, preview=preview, progress=sys.stderr.isatty(),
                             map_style=style, query_offset_m=query_offset_m, queries=queries)
    import json

    meta = json.loads((path / "meta.json").read_text())
    print(f"{path}: {meta['map']['places']} places, {sum(q['scans'] for q in meta['queries'])} query scans, "
          f"{meta['map']['points']} map points; labels {meta['label_counts']}")
    return 0
