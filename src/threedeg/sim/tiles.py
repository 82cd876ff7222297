"""Worlds composed of cave tiles (e.g. the DARPA SubT virtual cave tiles): a folder of tile meshes placed on
a square grid, each turned by a multiple of 90° so that its openings meet its neighbours' at the shared
cell edge, the way the tiles were made to connect (their connection points sit at ±half a cell).

    threedeg simulate ../shared/data/tiles/subt-cave/type_a --scale 0.191 --up-axis y --out DIR

A tile's openings are found from its own free space (drift cells within ``edge_band_m`` of a cell edge).
Tiles whose openings are at different floor heights (elevation pieces, shafts) are left out, as are
tiles without openings. Growth starts from a junction tile, adds tiles at open sockets until ``tiles``
are placed, then closes the remaining sockets with dead-end (one-opening) tiles where there is room.
The composed mesh then goes through the same free-space analysis as any mesh world.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from threedeg.errors import InputError
from threedeg.sim.mesh_world import MeshWorldConfig, drift_mask, load_surface, world_from_mesh
from threedeg.sim.world import World

SIDES = ((1, 0), (0, 1), (-1, 0), (0, -1))  # +x, +y, −x, −y


@dataclass(frozen=True)
class TileConfig:
    tiles: int = 7  # tiles placed before the open ends are capped
    edge_band_m: float = 1.5
    min_opening_m: float = 2.0
    max_step_m: float = 1.0  # largest floor-height difference between a tile's openings


@dataclass
class Tile:
    name: str
    mesh: trimesh.Trimesh
    openings: frozenset[int]  # sides (0..3) with an opening
    floor_z: float


def _tile_openings(mesh: trimesh.Trimesh, half: float, cfg: TileConfig, mcfg: MeshWorldConfig):
    xs, ys, floor, drift = drift_mask(mesh, "mesh", mcfg)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    sides, heights = [], []
    for k, (dx, dy) in enumerate(SIDES):
        coord = X if dx else Y
        band = drift & (np.abs(coord - half * (dx or dy)) < cfg.edge_band_m)
        along = (Y if dx else X)[band]
        if band.any() and np.ptp(along) >= cfg.min_opening_m:
            sides.append(k)
            heights.append(float(np.nanmedian(floor[band])))
    return sides, heights


def load_tiles(folder: Path, scale: float | None, up_axis: str | None, cfg: TileConfig,
               mcfg: MeshWorldConfig) -> tuple[list[Tile], float]:
    paths = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in (".obj", ".stl", ".dae", ".ply"))
    if not paths:
        raise InputError(f"{folder}: a tile folder needs mesh files (.obj .stl .dae .ply)")
    meshes = [(p.stem, load_surface(p, scale=scale, up_axis=up_axis)[0]) for p in paths]
    extents = [float(np.max(m.extents[:2])) for _, m in meshes]
    # Tiles overlap by a few centimetres rather than leave slits between them.
    cell = float(np.median(extents)) - 0.1
    if not 4.0 <= cell <= 500.0:
        raise InputError(f"{folder}: tiles are {cell:.1f} m across: is the scale right? (try --scale)")
    tiles = []
    for name, mesh in meshes:
        lo, hi = mesh.bounds
        centre = 0.5 * (lo + hi)
        if np.max(np.abs(centre[:2])) > 0.25 * cell:  # not centred on its cell: cannot be placed on a grid
            continue
        try:
            sides, heights = _tile_openings(mesh, 0.5 * cell, cfg, mcfg)
        except InputError:
            continue
        if not sides or np.ptp(heights) > cfg.max_step_m:
            continue
        tiles.append(Tile(name, mesh, frozenset(sides), float(np.median(heights))))
    if not any(len(t.openings) >= 2 for t in tiles):
        raise InputError(f"{folder}: no tile with two or more openings at one floor height")
    return tiles, cell


def _rotated(openings: frozenset[int], quarter_turns: int) -> frozenset[int]:
    return frozenset((s + quarter_turns) % 4 for s in openings)


def compose(tiles: list[Tile], cell: float, rng: np.random.Generator, cfg: TileConfig
            ) -> tuple[trimesh.Trimesh, list[tuple[str, int, int, int]]]:
    """Grow a grid of tiles; returns the mesh and the placements (tile name, i, j, quarter turns)."""
    junctions = [t for t in tiles if len(t.openings) >= 3] or [t for t in tiles if len(t.openings) >= 2]
    caps = [t for t in tiles if len(t.openings) == 1]
    grid: dict[tuple[int, int], tuple[Tile, int]] = {}
    first = junctions[int(rng.integers(len(junctions)))]
    grid[(0, 0)] = (first, int(rng.integers(4)))
    sockets = [((0, 0), s) for s in sorted(_rotated(first.openings, grid[(0, 0)][1]))]

    def fits(tile: Tile, turns: int, cell_ij) -> bool:
        ops = _rotated(tile.openings, turns)
        for s, (dx, dy) in enumerate(SIDES):
            nb = grid.get((cell_ij[0] + dx, cell_ij[1] + dy))
            if nb is None:
                continue
            nb_ops = _rotated(nb[0].openings, nb[1])
            if (s in ops) != (((s + 2) % 4) in nb_ops):  # openings must meet openings, walls walls
                return False
        return True

    def place(pool: list[Tile], cell_ij, need_side: int) -> bool:
        options = [(t, k) for t in pool for k in range(4)
                   if need_side in _rotated(t.openings, k) and fits(t, k, cell_ij)]
        if not options:
            return False
        t, k = options[int(rng.integers(len(options)))]
        grid[cell_ij] = (t, k)
        for s in sorted(_rotated(t.openings, k)):
            dx, dy = SIDES[s]
            if (cell_ij[0] + dx, cell_ij[1] + dy) not in grid:
                sockets.append((cell_ij, s))
        return True

    growers = [t for t in tiles if len(t.openings) >= 2]
    while sockets and len(grid) < cfg.tiles:
        (ij, s) = sockets.pop(int(rng.integers(len(sockets))))
        dx, dy = SIDES[s]
        target = (ij[0] + dx, ij[1] + dy)
        if target in grid:
            continue
        place(growers, target, (s + 2) % 4)
    for ij, s in sockets:
        dx, dy = SIDES[s]
        target = (ij[0] + dx, ij[1] + dy)
        if target not in grid and caps:
            place(caps, target, (s + 2) % 4)
    parts, placements = [], []
    for (i, j), (t, k) in sorted(grid.items(), key=lambda kv: kv[0]):
        m = t.mesh.copy()
        T = trimesh.transformations.rotation_matrix(k * np.pi / 2, [0, 0, 1])
        T[:3, 3] = [i * cell, j * cell, -t.floor_z]  # every tile's floor at z = 0 where it meets the next
        m.apply_transform(T)
        parts.append(m)
        placements.append((t.name, i, j, k))
    return trimesh.util.concatenate(parts), placements


def world_from_tiles(folder: Path, seed: int = 0, scale: float | None = None, up_axis: str | None = None,
                     config: TileConfig = TileConfig(), mesh_config: MeshWorldConfig = MeshWorldConfig()
                     ) -> World:
    folder = Path(folder)
    tiles, cell = load_tiles(folder, scale, up_axis, config, mesh_config)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 4]))
    mesh, placements = compose(tiles, cell, rng, config)
    info = {"tiles_folder": folder.name, "scale": scale, "up_axis": up_axis or "z", "cell_m": round(cell, 2),
            "placements": [{"tile": n, "i": i, "j": j, "quarter_turns": k} for n, i, j, k in placements]}
    def mend_seams(xs, ys, floor, drift):
        # Where two tiles meet, their edges can leave a one-cell line of wall cuts or a small floor step
        # right across the drift: reopen the cells near a seam whose cells 2–3 cells across are drift.
        out = drift.copy()
        h = mesh_config.cell_m
        k = 3
        for axis, coords in ((0, xs), (1, ys)):
            near = np.abs(((coords / cell) - 0.5) - np.round((coords / cell) - 0.5)) * cell < 1.5 * h
            for idx in np.nonzero(near)[0]:
                lo, hi = idx - k, idx + k
                if lo < 0 or hi >= len(coords):
                    continue
                a = drift[lo] if axis == 0 else drift[:, lo]
                b = drift[hi] if axis == 0 else drift[:, hi]
                both = a & b
                if axis == 0:
                    out[idx] |= both
                else:
                    out[:, idx] |= both
        return out

    world = world_from_mesh(mesh, str(folder), "tiles", info, mesh_config, mend=mend_seams)
    world.name = f"tiles-{folder.name}"
    return world
