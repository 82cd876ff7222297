"""Where the shared data lives: the meshes, point maps and cave tiles that some simulated worlds are made from
(the training recipe's and the benchmarks'; users name their own files instead)."""

from __future__ import annotations

import os
from pathlib import Path

from threedeg.sim.worlds import WORLD_PRESETS

DATA_ENV = "THREEDEG_DATA"
# A checkout's src/threedeg/sim/ → the checkout itself.
_CHECKOUT = Path(__file__).resolve().parents[3]


def data_root(option: str | os.PathLike | None = None) -> Path:
    """The data folder: ``option`` when given, else ``$THREEDEG_DATA``, else ``../shared/data`` beside the
    checkout this package runs from."""
    if option:
        return Path(option)
    if os.environ.get(DATA_ENV):
        return Path(os.environ[DATA_ENV])
    return _CHECKOUT.parent / "shared" / "data"


def shared_world(world: str, option: str | os.PathLike | None = None) -> str:
    """A world the recipe or a benchmark names: a preset name as it is, anything else a path in the data folder."""
    return world if world in WORLD_PRESETS else str(data_root(option) / world)
