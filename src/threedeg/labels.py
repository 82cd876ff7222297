"""The topology classes a place or a scan is labelled with, in the classifier's output order: the values of
labels.csv and map_labels.csv, the classes of a model's config.json and of ``locate --json``'s "classes"; and the one
rule that decides them, wherever a label is made (the simulator from a world's drift graph, threedeg.sim.labels; the
importer from a recorded trajectory, threedeg.io.topology_labels).

junction: within (half the width of the widest drift at a node of degree ≥ 3 + ``junction_margin_m``) of that node —
  the scan sees the branch openings there; where the width is unknown (a trajectory alone), ASSUMED_HALF_WIDTH_M.
turn: the heading changes by more than ``turn_angle_deg`` between ``turn_window_m`` of path behind and ahead.
straight: everything else (dead ends included). A junction is a junction even where the path turns.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

CLASSES = ("straight", "junction", "turn")

# Half the width of a drift when only a trajectory is known: about the simulator's drifts (3–4 m wide).
ASSUMED_HALF_WIDTH_M = 1.5


@dataclass(frozen=True)
class LabelRule:
    junction_margin_m: float = 3.0
    turn_window_m: float = 6.0
    turn_angle_deg: float = 35.0
    min_arm_m: float = 1.5  # a side shorter than this (next to a dead end or junction) cannot make a turn

    def to_dict(self) -> dict:
        return asdict(self)


def heading_change_deg(before_xy: np.ndarray, after_xy: np.ndarray) -> np.ndarray:
    """|change of heading| in degrees (0–180) from each direction before to the one after (xy; a zero vector
    has no heading: 0)."""
    b = np.asarray(before_xy, dtype=np.float64).reshape(-1, 2)
    a = np.asarray(after_xy, dtype=np.float64).reshape(-1, 2)
    cross = b[:, 0] * a[:, 1] - b[:, 1] * a[:, 0]
    dot = np.einsum("ij,ij->i", b, a)
    return np.abs(np.degrees(np.arctan2(cross, dot)))


def is_turn(before_xy: np.ndarray, after_xy: np.ndarray, rule: LabelRule = LabelRule()) -> np.ndarray:
    """The rule's turn test on directions of travel behind and ahead."""
    return heading_change_deg(before_xy, after_xy) > rule.turn_angle_deg
