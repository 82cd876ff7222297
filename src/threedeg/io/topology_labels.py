"""Scan labels (straight / junction / turn) from a trajectory's shape alone, for recordings without labels.

What a single trajectory can show:
- a **turn**: the direction of travel changes by more than ``turn_deg`` between the ``window_m`` of path
  before a pose and the ``window_m`` after it;
- a **junction**: only where the trajectory comes back — two stretches of the path pass within
  ``radius_m`` of each other, at least ``revisit_gap_m`` of travel apart, in directions that differ by more
  than ``branch_deg`` as undirected lines (so driving the same corridor back is not a junction, crossing it
  or leaving it through a side branch is); every pose within ``junction_radius_m`` of such a crossing is
  labelled junction.
What it cannot show: a junction passed once, straight through, looks like a straight corridor (the branch
is in the map, not in the path); a turn taken at a junction visited once is labelled a turn. Label such
recordings from the map (or give ``--labels``) when junction recall matters.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from threedeg.labels import ASSUMED_HALF_WIDTH_M, LabelRule, is_turn

_RULE = LabelRule()


@dataclass(frozen=True)
class TopologyLabelConfig:
    # The turn test and the junction radius are the labels' one rule (threedeg.labels).
    turn_deg: float = _RULE.turn_angle_deg
    window_m: float = _RULE.turn_window_m
    radius_m: float = 3.0  # two passes this close (3D) can be in the same junction
    revisit_gap_m: float = 10.0
    branch_deg: float = 35.0
    # Poses this close to a crossing are labelled junction (the drift's width unknown from a trajectory alone).
    junction_radius_m: float = ASSUMED_HALF_WIDTH_M + _RULE.junction_margin_m

    def to_dict(self) -> dict:
        return asdict(self)


def _arc_length(p: np.ndarray) -> np.ndarray:
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]


def _direction(p: np.ndarray, s: np.ndarray, s_from: np.ndarray, s_to: np.ndarray, widen: bool = False):
    """Unit xy direction of the path from arc length s_from to s_to (zero where it does not move), and the
    length it spans. ``widen``: at least one pose either side, for poses sparser than the window."""
    a = np.clip(np.searchsorted(s, s_from, side="left"), 0, len(p) - 1)
    b = np.clip(np.searchsorted(s, s_to, side="right") - 1, 0, len(p) - 1)
    if widen:
        k = np.arange(len(p))
        a = np.clip(np.minimum(a, k - 1), 0, len(p) - 1)
        b = np.clip(np.maximum(b, k + 1), 0, len(p) - 1)
    d = p[b, :2] - p[a, :2]
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return np.where(n > 1e-6, d / np.maximum(n, 1e-12), 0.0), (s[b] - s[a])


def derive_labels(poses: np.ndarray, config: TopologyLabelConfig = TopologyLabelConfig()) -> list[str]:
    """One label per pose (module docstring); poses (N, 4, 4) T_map_sensor in time order."""
    p = np.asarray(poses)[:, :3, 3]
    n = len(p)
    if n == 0:
        return []
    s = _arc_length(p)
    L = config.window_m
    before, len_b = _direction(p, s, s - L, s)
    after, len_a = _direction(p, s, s, s + L)
    moving = (len_b > 0.5 * L) & (len_a > 0.5 * L)
    turn = moving & is_turn(before, after, replace(_RULE, turn_angle_deg=config.turn_deg))
    # Travel direction at each pose (1 m either side) for the junction test.
    tangent, _ = _direction(p, s, s - 1.0, s + 1.0, widen=True)
    junction = np.zeros(n, dtype=bool)
    pairs = cKDTree(p).query_pairs(config.radius_m, output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        far_in_travel = np.abs(s[i] - s[j]) > config.revisit_gap_m
        both_move = (np.linalg.norm(tangent[i], axis=1) > 0) & (np.linalg.norm(tangent[j], axis=1) > 0)
        line_cos = np.abs(np.einsum("ij,ij->i", tangent[i], tangent[j]))  # undirected: |cos|
        crossing = far_in_travel & both_move & (line_cos < np.cos(np.radians(config.branch_deg)))
        if crossing.any():
            centres = 0.5 * (p[i[crossing]] + p[j[crossing]])
            d, _ = cKDTree(centres).query(p, k=1)
            junction = d <= config.junction_radius_m
    return ["junction" if junction[k] else "turn" if turn[k] else "straight" for k in range(n)]
