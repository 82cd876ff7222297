"""Synthetic subterranean worlds, LiDAR ray casting and simulated sequences (docs/design.md, "Sequence folder").

Worlds: procedural presets (``WORLD_PRESETS``: tunnel, mine, mine-large, corridor, tiny-tunnel, t-junction,
winding, crosscuts), mesh files (.stl .obj .dae .ply), scanned point maps (.pcd, splatted into a surface) and folders
of cave tiles composed on a grid. Each world is a surface (ray-cast with Embree) and a drift graph (routes and
topology labels).

    from threedeg.sim import simulate_sequence, WORLD_PRESETS
    simulate_sequence("tiny-tunnel", Path("seq"), seed=0)
"""

from threedeg.sim.raycast import NO_NOISE, NoiseConfig, Raycaster, ScanCaster, ScanFarm, beam_directions
from threedeg.sim.sequence import SequenceConfig, simulate_sequence, simulate_world
from threedeg.sim.shared_data import data_root, shared_world
from threedeg.sim.worlds import WORLD_PRESETS, World, load_world

__all__ = [
    "NO_NOISE",
    "WORLD_PRESETS",
    "NoiseConfig",
    "Raycaster",
    "ScanCaster",
    "ScanFarm",
    "SequenceConfig",
    "World",
    "beam_directions",
    "data_root",
    "load_world",
    "shared_world",
    "simulate_sequence",
    "simulate_world",
]
