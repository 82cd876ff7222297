"""Triplets with yaw augmentation (docs/design.md, "The equations").

Anchors are scans; positives lie within 3 m of the anchor (submaps of the map first — the situation at query
time — or other scans); negatives lie beyond 3 m ("easy", any distance, or "hard", 3–6 m). Each image is
rolled by a random number of columns (an exact yaw rotation for this projection, threedeg.projection), and
the yaw target δθ (T_positive_anchor ≈ R_z(δθ)) follows the rolls:
rolling the anchor by k_a and the positive by k_p turns δθ into δθ + (k_a − k_p)·2π/W.

The rolls may be limited to ±roll_max·180° (the yaw-head curriculum of threedeg.train.loop): with any roll
from the first step, the paper's yaw head never leaves the saddle where it answers (0, 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from threedeg.geometry import invert, wrap_angle, yaw_of
from threedeg.train.augment import punch_some
from threedeg.train.data import SequenceImages


@dataclass(frozen=True)
class SamplingConfig:
    positive_m: float = 3.0
    hard_min_m: float = 3.0
    hard_max_m: float = 6.0
    map_positive_prob: float = 0.8  # share of positives drawn from the map's submaps
    yaw_augment: bool = True
    # Share of anchors (the query side) given blocks of no return (threedeg.train.augment); 0 draws nothing.
    no_return_prob: float = 0.0


@dataclass
class TripletBatch:
    anchor: np.ndarray  # (B, H, W)
    positive: np.ndarray
    negative: np.ndarray
    delta_theta: np.ndarray  # (B,) T_positive_anchor ≈ R_z(δθ), after the rolls
    anchor_label: np.ndarray  # (B,) int64, −1 unknown
    positive_label: np.ndarray
    anchor_shift: np.ndarray  # (B,) columns the anchor was rolled by


class TripletPool:
    """All sequences' items, with neighbour lists for positives and hard negatives."""

    def __init__(self, sequences: list[SequenceImages], config: SamplingConfig = SamplingConfig()):
        self.config = config
        self.images = np.concatenate([s.images for s in sequences]).astype(np.float32)
        self.poses = np.concatenate([s.poses for s in sequences])
        self.labels = np.concatenate([s.labels for s in sequences])
        self.is_scan = np.concatenate([s.is_scan for s in sequences])
        self.seq_id = np.concatenate([np.full(len(s.images), i) for i, s in enumerate(sequences)])
        self.cols = self.images.shape[-1]
        self.pos_map: list[np.ndarray] = []
        self.pos_scan: list[np.ndarray] = []
        self.hard: list[np.ndarray] = []
        self.far: list[np.ndarray] = []
        anchors = []
        for sid in range(len(sequences)):
            idx = np.nonzero(self.seq_id == sid)[0]
            tree = cKDTree(self.poses[idx, :3, 3])
            for i in idx[self.is_scan[idx]]:
                p = self.poses[i, :3, 3]
                near = idx[tree.query_ball_point(p, config.positive_m)]
                near = near[near != i]
                ring = idx[tree.query_ball_point(p, config.hard_max_m)]
                d = np.linalg.norm(self.poses[ring, :3, 3] - p, axis=1)
                hard = ring[d > config.hard_min_m]
                if len(near) == 0:
                    continue
                anchors.append(i)
                self.pos_map.append(near[~self.is_scan[near]])
                self.pos_scan.append(near[self.is_scan[near]])
                self.hard.append(hard)
        self.anchors = np.array(anchors, dtype=np.int64)
        self._within = [np.union1d(m, s) for m, s in zip(self.pos_map, self.pos_scan)]

    def __len__(self) -> int:
        return len(self.anchors)

    def _negative(self, rng, k: int, hard: bool) -> int:
        a = self.anchors[k]
        if hard and len(self.hard[k]) and rng.random() < 0.75:
            return int(rng.choice(self.hard[k]))
        # Anything beyond the positive radius (other sequences included).
        for _ in range(20):
            j = int(rng.integers(len(self.images)))
            if self.seq_id[j] != self.seq_id[a]:
                return j
            if np.linalg.norm(self.poses[j, :3, 3] - self.poses[a, :3, 3]) > self.config.positive_m:
                return j
        return int(rng.integers(len(self.images)))

    def sample(self, rng: np.random.Generator, anchor_slots: np.ndarray, hard: bool,
               roll_max: float = 1.0) -> TripletBatch:
        """One batch for the given anchor slots (indices into self.anchors); rolls within ±roll_max·180°."""
        cfg = self.config
        pos, neg = [], []
        for k in anchor_slots:
            use_map = len(self.pos_map[k]) and (rng.random() < cfg.map_positive_prob or not len(self.pos_scan[k]))
            pos.append(int(rng.choice(self.pos_map[k] if use_map else self.pos_scan[k])))
            neg.append(self._negative(rng, k, hard))
        a_idx, p_idx, n_idx = self.anchors[anchor_slots], np.array(pos), np.array(neg)
        b = len(a_idx)
        rel = np.array([yaw_of(invert(self.poses[p]) @ self.poses[a]) for a, p in zip(a_idx, p_idx)])
        if cfg.yaw_augment and roll_max >= 1.0:
            ka, kp, kn = (rng.integers(0, self.cols, b) for _ in range(3))
        elif cfg.yaw_augment:
            span = round(roll_max * self.cols / 2)
            ka, kp, kn = (rng.integers(-span, span + 1, b) for _ in range(3))
        else:
            ka = kp = kn = np.zeros(b, np.int64)
        def roll(imgs, ks):
            return np.stack([np.roll(im, int(k), axis=1) for im, k in zip(imgs, ks)])
        delta = wrap_angle(rel + (ka - kp) * 2.0 * np.pi / self.cols)
        anchor = punch_some(roll(self.images[a_idx], ka), rng, cfg.no_return_prob)
        return TripletBatch(anchor, roll(self.images[p_idx], kp),
                            roll(self.images[n_idx], kn), delta.astype(np.float32),
                            self.labels[a_idx], self.labels[p_idx], ka)

    def balanced_slots(self, rng: np.random.Generator, n: int, among: np.ndarray | None = None) -> np.ndarray:
        """n anchor slots, from `among` (default all), resampled so that each class is drawn equally often
        (stage 2)."""
        among = np.arange(len(self.anchors)) if among is None else among
        lab = self.labels[self.anchors[among]]
        classes = [c for c in np.unique(lab) if c >= 0]
        if not classes:
            return among[rng.integers(0, len(among), n)]
        weight = np.zeros(len(lab))
        for c in classes:
            weight[lab == c] = 1.0 / np.sum(lab == c)
        return among[rng.choice(len(lab), size=n, p=weight / weight.sum())]


# The stream of the shared shuffle, apart from the processes' own streams (seed, epoch, rank).
SHARE_STREAM = 2**31 - 1


def epoch_share(n_anchors: int, seed: int, epoch: int, rank: int, world: int) -> np.ndarray:
    """The anchor slots one process draws its triplets from in an epoch: one shuffle of all slots from the
    shared seed, dealt out by rank, so that the processes' shares are disjoint and together hold every slot.

    A share is a set, returned sorted: one process's share is then every slot in order, and it draws exactly
    the triplets a training draws without the split.
    """
    order = np.random.default_rng([seed, epoch, SHARE_STREAM]).permutation(n_anchors)
    return np.sort(order[rank::world])
