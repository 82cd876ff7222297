"""The ``World`` a simulation travels — a surface to ray-cast and the drift graph to walk and label — and the
file kinds a world is made from. Its own module so that the presets (``worlds``), mesh files (``mesh_world``)
and cave tiles (``tiles``) all build one without importing each other back."""

from __future__ import annotations

from dataclasses import dataclass, field

import trimesh

from threedeg.sim.network import DriftGraph

MESH_SUFFIXES = (".stl", ".obj", ".dae", ".ply", ".off", ".glb", ".gltf")
POINT_SUFFIXES = (".pcd",)


@dataclass
class World:
    name: str
    kind: str  # "preset", "mesh" or "points"
    mesh: trimesh.Trimesh
    graph: DriftGraph
    info: dict = field(default_factory=dict)
    max_route_m: float | None = None  # mesh worlds: how much of the network one mapping run covers
