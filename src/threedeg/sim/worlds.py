"""Worlds: a surface to ray-cast and the drift graph to travel and label. Built-in presets and mesh files.

Presets (procedural, in the spirit of the 3DEG paper's three maps, plus tiny ones for tests and the demo):
  tunnel      a branching tunnel, ~0.5 km of travel, T/X/Y junctions, bends, ramps, niches, 4–6 m drifts
  mine        wide drifts (6–10 m) on a jittered room-and-pillar grid: many junctions, smooth walls
  mine-large  the same on an 8 x 6 grid, ~3 km of travel: a map the size of a working mine level, for scale
  corridor    a narrow (3–4 m) linear passage of ~150 m with bends and one turn
  tiny-tunnel ≈40 m drift with one branch (≈70 m of travel)
  t-junction  a straight drift with a perpendicular branch in the middle
  winding     a drift network of many sharp bends cut wide (bays at corners, stubs past them), passing bays, T/Y
              junctions: wide places that are not junctions, so a classifier learns the openings, not the width
  crosscuts   a 50–80 m drift with dead-end crosscuts of 5–12 m every 10–18 m: junctions whose side arms are short,
              as in real drives, for the classifier's data
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from threedeg.errors import InputError
from threedeg.sim import network as net
from threedeg.sim.mesh_world import world_from_file
from threedeg.sim.network import DriftGraph, DriftStyle, GrowthConfig
from threedeg.sim.props import PropConfig, make_props
from threedeg.sim.surface import SurfaceConfig, build_surface
from threedeg.sim.tiles import world_from_tiles
from threedeg.sim.world import MESH_SUFFIXES, POINT_SUFFIXES, World


@dataclass(frozen=True)
class WorldPreset:
    description: str
    make_graph: Callable[[np.random.Generator], DriftGraph]
    surface: SurfaceConfig = field(default_factory=SurfaceConfig)
    props: PropConfig = field(default_factory=PropConfig)
    # Sequence defaults of the preset: metres between mapping scans and between query scans.
    map_scan_step_m: float = 1.0
    query_step_m: float = 2.0
    tiny: bool = False


_TUNNEL_STYLE = DriftStyle(width_m=(4.0, 6.5), wall_height_m=(3.0, 4.2), roughness_m=(0.1, 0.3))
_MINE_STYLE = DriftStyle(width_m=(6.0, 10.0), wall_height_m=(3.5, 5.0), arch_rise_frac=(0.02, 0.08),
                         roughness_m=(0.02, 0.06), ramp_prob=0.0, niche_prob=0.0, rough_prob=0.0)
_CORRIDOR_STYLE = DriftStyle(width_m=(3.0, 4.0), wall_height_m=(2.4, 3.0), arch_rise_frac=(0.2, 0.35),
                             roughness_m=(0.08, 0.2), niche_prob=0.05)
_TINY_STYLE = DriftStyle(width_m=(4.0, 6.0), wall_height_m=(2.8, 3.6), roughness_m=(0.1, 0.25),
                         niche_prob=0.12)

_WINDING_STYLE = DriftStyle(width_m=(3.5, 6.0), wall_height_m=(2.8, 4.0), roughness_m=(0.1, 0.3), niche_prob=0.06,
                            bend_bay_prob=0.7, passing_bay_prob=0.03)
_CROSSCUT_STYLE = DriftStyle(width_m=(4.0, 6.0), wall_height_m=(2.8, 4.2), roughness_m=(0.1, 0.3), niche_prob=0.06)
_WINDING_GROWTH = GrowthConfig(target_length_m=220.0, drift_length_m=(10.0, 25.0), style=_WINDING_STYLE,
                               events=(("T", 0.22), ("X", 0.05), ("Y", 0.13), ("turn", 0.45), ("end", 0.15)))


def _best_growth(config: GrowthConfig, rng, attempts: int, score, good_enough) -> DriftGraph:
    """Growth can be blocked early by its own drifts: the best-scoring of up to `attempts` networks, stopping at
    the first that is good enough."""
    best, best_score = None, -np.inf
    for _ in range(attempts):
        g = net.grow_network(config, rng)
        g_score = score(g)
        if g_score > best_score:
            best, best_score = g, g_score
        if good_enough(g):
            break
    return best


def _tunnel(rng):
    # Length and junctions both count.
    return _best_growth(GrowthConfig(target_length_m=280.0, style=_TUNNEL_STYLE), rng, 8,
                        lambda g: min(g.total_length, 280.0) + 40.0 * min(len(g.junction_nodes()), 4),
                        lambda g: g.total_length >= 240.0 and len(g.junction_nodes()) >= 3)


def _winding(rng):
    return _best_growth(_WINDING_GROWTH, rng, 6, lambda g: g.total_length, lambda g: g.total_length >= 180.0)


WORLD_PRESETS: dict[str, WorldPreset] = {
    "tunnel": WorldPreset("branching tunnel, ~0.5 km of travel, T/X/Y junctions, bends, ramps", _tunnel),
    "mine": WorldPreset("wide drifts (6–10 m) on a room-and-pillar grid, many junctions, smooth walls",
                        lambda rng: net.room_and_pillar(rng, _MINE_STYLE),
                        SurfaceConfig(voxel_m=0.3, width_wobble=0.04),
                        PropConfig(per_10m=0.08, duct_prob=0.1, pipe_prob=0.05),  # featureless
                        map_scan_step_m=1.5, query_step_m=3.0),
    "mine-large": WorldPreset("the mine on an 8 x 6 grid, ~3 km of travel; for scale (database size, start-up)",
                              lambda rng: net.room_and_pillar(rng, _MINE_STYLE, nx=8, ny=6),
                              SurfaceConfig(voxel_m=0.3, width_wobble=0.04),
                              PropConfig(per_10m=0.08, duct_prob=0.1, pipe_prob=0.05),
                              map_scan_step_m=1.5, query_step_m=3.0),
    "corridor": WorldPreset("narrow linear passage, ~150 m, bends and one turn",
                            lambda rng: net.corridor(rng, _CORRIDOR_STYLE), SurfaceConfig(voxel_m=0.2),
                            PropConfig(per_10m=0.4, duct_prob=0.5)),
    "tiny-tunnel": WorldPreset("≈40 m drift with one branch (≈70 m of travel); for tests and the demo",
                               lambda rng: net.tiny_tunnel(rng, _TINY_STYLE), tiny=True),
    "t-junction": WorldPreset("a straight drift with a perpendicular branch; for tests",
                              lambda rng: net.t_junction(rng, _TINY_STYLE), tiny=True),
    "winding": WorldPreset("many sharp bends cut wide (bays, stubs past corners), passing bays, T/Y junctions",
                           _winding),
    "crosscuts": WorldPreset("a drift with dead-end crosscuts of 5–12 m: junctions with short side arms",
                             lambda rng: net.crosscut_drift(rng, _CROSSCUT_STYLE)),
}


@functools.lru_cache(maxsize=4)
def make_preset_world(name: str, seed: int) -> World:
    """The preset's world for a seed (cached: a world is rebuilt identically, and tests ask for the same
    few worlds again and again). Treat the result as read-only."""
    preset = WORLD_PRESETS[name]
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    graph = preset.make_graph(rng)
    surface = build_surface(graph, seed=int(seed) * 7 + 3, config=preset.surface)
    props = make_props(graph, np.random.default_rng(np.random.SeedSequence([seed, 3])), preset.props)
    mesh = trimesh.util.concatenate([surface, *props]) if props else surface
    return World(name, "preset", mesh, graph, {"preset": name, "description": preset.description,
                                               "surface_voxel_m": preset.surface.voxel_m, "props": len(props),
                                               "triangles": len(mesh.faces), "graph": graph.summary()})


def load_world(world: str | Path, seed: int = 0, scale: float | None = None, up_axis: str | None = None
               ) -> World:
    """A preset name, a mesh / point-map file, or a folder of cave tiles to compose (``tiles.py``)."""
    key = str(world).strip()
    if key.lower() in WORLD_PRESETS:
        if scale is not None or up_axis is not None:
            raise InputError(f"{key}: --scale and --up-axis apply to mesh files only")
        return make_preset_world(key.lower(), int(seed))
    path = Path(key)
    suffix = path.suffix.lower()
    if path.is_dir():
        return world_from_tiles(path, seed=seed, scale=scale, up_axis=up_axis)
    if suffix in MESH_SUFFIXES + POINT_SUFFIXES:
        return world_from_file(path, scale=scale, up_axis=up_axis)
    if path.exists():
        raise InputError(f"{path}: unknown world file type '{suffix}' "
                         f"(use {' '.join(MESH_SUFFIXES + POINT_SUFFIXES)})")
    raise InputError(f"unknown world '{key}': use a preset ({', '.join(WORLD_PRESETS)}) or a mesh file "
                     f"({' '.join(MESH_SUFFIXES)}) or a point map (.pcd)")
