"""Re-localization: scan → descriptor → ranked hypotheses → registration → verified pose (docs/design.md,
"The pipeline").

``Relocalizer.locate`` is four named steps over named types:

1. ``rank``: the ``candidate_pool`` places nearest in q each bring hypotheses — the yaw head's δθ, its half
   turn (a corridor looks alike from both ends) and the second yaw peak — as seeds T0 = T_map_place @ R_z(δθ),
   height-corrected by the scan's and the place's height above the floor (a drone in a ground-made map). Each
   ``Hypothesis`` is pre-scored in one pass by how much of the scan lands near the map at its seed
   (refine.NearMapGrid), and ordered by pre-score less a penalty for descriptor distance.
2. ``register_until_confident``: register (threedeg.refine) best first, a few at most, until a pose is
   verified confidently; each registration is an ``Attempt``. A weak descriptor costs a registration or two,
   not the answer, and a scan no seed explains costs a bounded time.
3. ``look_for_rivals``: after a pose is verified, register a few seeds far from it that overlap the scan as
   well — a map that repeats itself fits a scan at two places.
4. ``decide``: the best verified attempt, unless another pose far from it fits alike (``Decision``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from threedeg.config import Settings
from threedeg.database import PlaceDatabase, floor_height
from threedeg.errors import InputError
from threedeg.geometry import pose_to_tum, sorted_unique, wrap_angle, yaw_of, yaw_of_rotation, yaw_pose, yaw_poses
from threedeg.labels import CLASSES
from threedeg.model.yaw import (
    consensus_correlation,
    correlation_from_spectra,
    place_neighbours,
    spectra,
    to_map_frame,
    yaw_from_correlation,
)
from threedeg.refine import (
    PaperRefineConfig,
    RefineOutcome,
    Verification,
    coarse_poses,
    prepare_scan,
    probe_fitnesses,
    probe_overlaps,
    probe_points,
    refine,
    refine_paper,
    relative_pose_error,
    verify,
)


class TooFewPoints(InputError):
    """A scan with too few valid points in range (all NaN, a blocked or dusty sensor): bad input for
    ``locate``, but a stream skips it and goes on."""


# ------------------------------------------------------------------------------------ named types
@dataclass(frozen=True, eq=False)  # identity: it holds an array
class Hypothesis:
    """One seed: a place (a row of the database) turned by one yaw, with its cheap scores."""

    row: int  # row in the database's arrays
    rank: int  # position of its place in the descriptor ranking (0: nearest in q)
    distance: float  # descriptor distance ‖q − q_place‖
    seed: np.ndarray  # T0, T_map_sensor
    prescore: float  # share of the probe points near the map at the seed
    priority: float  # the registration order: prescore less the descriptor penalty


@dataclass(eq=False)
class Attempt:
    """One registration of a hypothesis and its verification."""

    hypothesis: Hypothesis
    outcome: RefineOutcome
    accepted: bool  # verified, and did not slide away from its place
    rival: bool = False  # registered by the rival search
    shifted: bool = False  # …from the accepted pose moved sideways (RivalConfig.shift_m)

    @property
    def verification(self) -> Verification:
        return self.outcome.verification

    @property
    def fitness(self) -> float:
        return self.outcome.verification.fitness

    @property
    def pose(self) -> np.ndarray:
        return self.outcome.pose

    @property
    def reason(self) -> str:
        """Why it was rejected ("" when accepted)."""
        return "" if self.accepted else (self.outcome.verification.reason or "slid")


@dataclass
class Trail:
    """What the registrations of one query found."""

    attempts: list[Attempt] = field(default_factory=list)
    untried: list[Hypothesis] = field(default_factory=list)  # seeds still worth a registration
    degenerate_stop: bool = False

    @property
    def verified(self) -> list[Attempt]:
        return [a for a in self.attempts if a.accepted]

    @property
    def rejected(self) -> list[Attempt]:
        return [a for a in self.attempts if not a.accepted]

    def best_verified(self, rivals: bool = True) -> Attempt | None:
        found = [a for a in self.verified if rivals or not a.rival]
        return max(found, key=lambda a: a.fitness) if found else None

    def best_rejected(self) -> Attempt | None:
        rejected = self.rejected
        return max(rejected, key=lambda a: a.fitness) if rejected else None

    def reason_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for a in self.rejected:
            counts[a.reason] = counts.get(a.reason, 0) + 1
        return counts


@dataclass(frozen=True)
class Decision:
    """The answer of one query: the accepted attempt, or why there is none."""

    accepted: Attempt | None
    rival: Attempt | None = None  # another pose that fits alike (the answer is then "ambiguous")
    reason: str | None = None  # None when localized


@dataclass
class Candidate:
    place: int  # line index in the map trajectory
    distance: float  # descriptor distance ‖q − q_i‖
    yaw_rad: float  # δθ before refinement
    fitness: float | None = None  # verification fitness of its best hypothesis (None: not tried)

    def to_json(self) -> dict:
        return {"place": int(self.place), "distance": _num(self.distance),
                "yaw_deg": _num(np.degrees(self.yaw_rad)), "fitness": _num(self.fitness)}


@dataclass
class RelocalizationResult:
    success: bool
    pose: np.ndarray | None = None
    place: int | None = None
    fitness: float | None = None
    rmse: float | None = None
    candidates: list[Candidate] = field(default_factory=list)
    classes: dict | None = None
    timing_ms: dict = field(default_factory=dict)
    attempts: int = 0  # registrations run
    # Why it is not localized (None when it is): "no-seed" (no hypothesis brought the scan near the map),
    # "ambiguous" (two verified poses far apart fit alike), or the rejection of the best-fitting
    # registered pose: "low-fitness", "high-rmse", "degenerate" (refine.REJECTIONS), "slid" (moved more
    # than search.max_shift_m from its place), "uncertain" (its calibrated confidence is under
    # verification.min_confidence).
    reason: str | None = None
    rejected: Verification | None = None  # the verification of that best rejected pose
    rejections: dict = field(default_factory=dict)  # reason → count over all registrations
    rival_pose: np.ndarray | None = None  # "ambiguous": the other pose that fits alike
    # P(right) from the database's calibration: the fit's, times the chance that the best rival is wrong.
    confidence: float | None = None
    margin: float | None = None  # fitness over the best registered pose far from the answer (the fitness: none)

    def describe_reason(self) -> str:
        """One human line on why the scan was not localized ("" when it was)."""
        if self.success or self.reason is None:
            return ""
        v = self.rejected
        if self.reason == "no-seed" or v is None:
            return "no seed brought the scan near the map"
        if self.reason == "ambiguous" and self.rival_pose is not None:
            x, y, z = self.rival_pose[:3, 3]
            return (f"ambiguous: another pose, x={x:.2f} y={y:.2f} z={z:.2f} m, fits as well "
                    f"(fitness {v.fitness:.2f})")
        if self.reason == "degenerate":
            ax = ", ".join(f"{x:.2f}" for x in v.weak_axis)
            return (f"degenerate geometry: λ_min {v.lambda_min:.3f} (fitness {v.fitness:.2f}), the position "
                    f"along ({ax}) is not observable")
        if self.reason == "low-fitness":
            return f"best fitness {v.fitness:.2f} too low"
        if self.reason == "high-rmse":
            return f"best pose's residual {v.rmse:.3f} m too high"
        if self.reason == "uncertain":
            return (f"best pose fits {v.fitness:.2f} (margin {self.margin:.2f} over the best rival), confidence "
                    f"{self.confidence:.2f} too low for this map")
        return f"best pose {self.reason}"

    def to_json(self) -> dict:
        """The ``locate --json`` object (docs/design.md, "locate --json")."""
        out = {"success": bool(self.success)}
        if self.pose is not None:
            tum = pose_to_tum(self.pose)[0]
            out["pose"] = [[_num(v) for v in row] for row in self.pose]
            out["translation"] = [_num(v) for v in tum[:3]]
            out["quaternion_xyzw"] = [_num(v) for v in tum[3:]]
            out["yaw_deg"] = _num(np.degrees(yaw_of(self.pose)))
        else:
            out.update(pose=None, translation=None, quaternion_xyzw=None, yaw_deg=None)
        out["place"] = None if self.place is None else int(self.place)
        out["fitness"] = _num(self.fitness)
        out["rmse"] = _num(self.rmse)
        out["candidates"] = [c.to_json() for c in self.candidates]
        out["classes"] = None if self.classes is None else {k: _num(v) for k, v in self.classes.items()}
        out["timing_ms"] = {k: _num(self.timing_ms.get(k, 0.0), 3) for k in ("total", "descriptor", "search",
                                                                           "refine")}
        out["reason"] = self.reason
        out["confidence"] = _num(self.confidence, 4)
        out["margin"] = _num(self.margin, 4)
        return out


def _num(v, digits: int = 6):
    if v is None:
        return None
    v = float(v)
    if not np.isfinite(v):
        return None
    return round(v, digits)


@dataclass
class Observation:
    """A cleaned scan and its descriptors: what the trigger looks at for every scan."""

    points: np.ndarray  # (N, 3) float32, finite and within the LiDAR's range
    image: np.ndarray
    q: np.ndarray
    w: np.ndarray
    classes: dict | None
    descriptor_ms: float
    floor_height: float = float("nan")  # sensor height above the floor under it (threedeg.database.floor_height)


@dataclass(frozen=True)
class Ranking:
    """Step 1's output: the top-k candidates reported to the user, and every hypothesis in registration order."""

    candidates: list[Candidate]
    hypotheses: list[Hypothesis]


# ------------------------------------------------------------------------------------ the engine
class Relocalizer:
    def __init__(self, db: PlaceDatabase, settings: Settings | None = None):
        self.db = db
        self.settings = settings = settings or Settings()
        self.search = settings.search
        self.rivals = settings.rivals
        self.calibration = db.calibration
        self.verification = settings.verification.resolved(db.calibration)  # the map's bounds, unless set
        # The stored map was thinned with the database's voxel: registration keeps that, the rest is ours.
        self.refine_config = replace(settings.registration, map_voxel_m=db.config.refine.map_voxel_m)
        self.paper_config = PaperRefineConfig(num_threads=self.refine_config.num_threads)
        # Built once here, not on the first query: the k-d tree and the grids; the covariances and voxel maps
        # when a registration needs them (regions of the map first, for a cold start; ``prepare``).
        self.prepared = db.prepared_map
        self.prepared.near_grid(self.search.prescore_m)
        self.prepared.near_grid(self.verification.inlier_m, cover=True)  # verify's nearest-point lookups
        self.prepared.near_grid(self.search.prescore_m, cover=True)  # the rival search's exact overlaps
        self._prepare_yaw_spectra()
        self.class_names = tuple(getattr(db.model, "classes", CLASSES))

    def prepare(self) -> Relocalizer:
        """Make now what a query may need later: the whole map's covariances and voxel maps. For a caller that
        times queries or runs many; a cold start without it answers its first scans from regional targets."""
        self.prepared.prepare_voxelmaps()
        return self

    def _prepare_yaw_spectra(self) -> None:
        # The correlation yaw (3deg-eq) of a query against its pool needs each place's feature spectrum:
        # computing them per query is most of the search step's time, so keep them (when small).
        db, cfg = self.db, self.search
        self._w_spectra = self._neighbours = self._map_spectra = None
        shape = db.w_shape  # (not db.w: a deferred read goes on beside the start)
        if getattr(db.model, "variant", None) != "3deg-eq" or len(shape) != 3:
            return
        cols = shape[-1]
        if shape[0] * shape[1] * (cols // 2 + 1) * 8 <= cfg.spectra_cache_mb * 2 ** 20:
            # Filled as queries ask (_place_spectra): a query's pool is ~100 places, and a cold start should not
            # pay for all of them (np.zeros reserves the memory without touching it).
            self._w_spectra = np.zeros((shape[0], shape[1], cols // 2 + 1), np.complex64)
            self._have_spectra = np.zeros(shape[0], dtype=bool)
        if cfg.yaw_consensus_sigma_m > 0:
            if self._w_spectra is not None:
                self._w_spectra = spectra(db.w)
            self._neighbours = nb = place_neighbours(db.poses, cfg.yaw_consensus_sigma_m)
            self._map_spectra = ((lambda ix: to_map_frame(spectra(db.w[ix]), nb.heading[ix]))
                                 if self._w_spectra is None else to_map_frame(self._w_spectra, nb.heading))
            self._w_spectra = None  # _yaws uses the map-frame copy alone: don't keep both

    # ------------------------------------------------------------------------------- the scan
    def clean(self, points: np.ndarray, source: str = "scan") -> np.ndarray:
        """Finite points within the LiDAR's range limits; InputError when too few remain."""
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise InputError(f"{source}: expected an (N, 3) point array, got shape {pts.shape}")
        pts = pts[:, :3].astype(np.float32, copy=False)
        # A NaN or inf coordinate makes r² NaN or inf, which neither range test lets through: one pass
        # instead of an isfinite mask.
        r2 = np.einsum("ij,ij->i", pts, pts)
        lid = self.db.lidar
        keep = r2 >= lid.range_min_m ** 2
        keep &= r2 <= lid.range_max_m ** 2
        if not np.isfinite(lid.range_max_m):
            keep &= np.isfinite(r2)
        pts = pts.copy() if keep.all() else np.compress(keep, pts, axis=0)
        if len(pts) < self.search.min_points:
            raise TooFewPoints(f"{source}: only {len(pts)} finite points within the LiDAR's range "
                               f"{lid.range_min_m:g}–{lid.range_max_m:g} m (need {self.search.min_points})")
        return pts

    def observe(self, points: np.ndarray, source: str = "scan") -> Observation:
        t0 = time.perf_counter()
        pts = self.clean(points, source)
        image = self.db.model.image(pts)
        desc = self.db.model.describe(image[None])
        classes = None
        if desc.class_probs is not None:
            classes = {name: float(p) for name, p in zip(self.class_names, desc.class_probs[0])}
        return Observation(pts, image, desc.q[0], desc.w[0], classes, 1000 * (time.perf_counter() - t0),
                           floor_height(pts))

    def locate(self, points: np.ndarray, top_k: int = 10, source: str = "scan") -> RelocalizationResult:
        """The pose of a sensor-frame scan in the map, with no initial guess."""
        return self.locate_observation(self.observe(points, source), top_k)

    def locate_observation(self, obs: Observation, top_k: int = 10) -> RelocalizationResult:
        if top_k < 1:
            raise InputError(f"--top-k must be ≥ 1, not {top_k}")
        t0 = time.perf_counter()
        scan = prepare_scan(obs.points, self.refine_config)
        probe = scan.probe(self.search.prescore_points)
        ranking = self.rank(obs, probe, top_k)
        t1 = time.perf_counter()
        trail = self.register_until_confident(obs, scan, ranking.hypotheses)
        if not trail.verified and not trail.degenerate_stop and self.search.reach_m > 0:
            # No place's own pose was near enough: the scan may lie off the trajectory.
            self.register_until_confident(obs, scan, self.reach(ranking, probe), trail, self.search.reach_attempts)
        if not trail.verified and not trail.degenerate_stop and self.search.sweep_attempts > 0:
            self.register_until_confident(obs, scan, self.coarse_order(scan, self.sweep(ranking, probe, trail)), trail,
                                          self.search.sweep_attempts, ordered=True)
        if not trail.verified and not trail.degenerate_stop and self.search.wide_pool > self.search.candidate_pool:
            self.register_until_confident(obs, scan, self.widen(obs, scan, probe), trail, self.search.wide_attempts,
                                          ordered=True)
        if trail.verified and self.rivals.attempts > 0:
            self.look_for_rivals(obs, scan, probe, trail)
        decision = decide(trail, self.rivals)
        t2 = time.perf_counter()
        timing = {"descriptor": obs.descriptor_ms, "search": 1000 * (t1 - t0), "refine": 1000 * (t2 - t1)}
        timing["total"] = timing["descriptor"] + timing["search"] + timing["refine"]
        self.db.wait_checked()  # no answer from a database whose deferred checks fail
        return self._result(obs, ranking, trail, decision, timing)

    # ------------------------------------------------------------------------------- 1. rank
    def rank(self, obs: Observation, probe: np.ndarray, top_k: int) -> Ranking:
        """The top-k candidates and every hypothesis of the pool, in registration order."""
        db, cfg = self.db, self.search
        dist, idx = db.index.query(obs.q, max(top_k, cfg.candidate_pool))
        dist, idx = np.atleast_1d(dist).astype(np.float64), np.atleast_1d(idx)
        yaw, hypotheses = self._hypotheses(obs, probe, dist, idx, 0)
        k = min(top_k, len(idx))
        candidates = [Candidate(int(db.place_ids[i]), float(d), float(y))
                      for i, d, y in zip(idx[:k], dist[:k], yaw)]
        return Ranking(candidates, hypotheses)

    def _hypotheses(self, obs: Observation, probe: np.ndarray, dist: np.ndarray, idx: np.ndarray,
                    first_rank: int) -> tuple[np.ndarray, list[Hypothesis]]:
        """(the yaw of each place, the hypotheses of places ``idx`` at descriptor distances ``dist``, ranked from
        ``first_rank``, in registration order)."""
        db, cfg = self.db, self.search
        yaw, second = self._yaws(obs, idx)
        ranks, angles = self._seed_angles(yaw, second)
        seeds = db.poses[idx[ranks]] @ yaw_poses(angles)
        seeds[:, 2, 3] += self._height_offsets(obs, idx)[ranks]
        seeds = self._shifted_seeds(probe, seeds)
        scores = self.prepared.near_grid(cfg.prescore_m).share_near(probe, seeds)
        priority = scores - cfg.descriptor_weight * (dist[ranks] - float(np.min(dist)))
        order = np.lexsort((np.arange(len(ranks)), -np.round(priority, 3)))  # stable: ties by rank
        return yaw, [Hypothesis(int(idx[ranks[h]]), first_rank + int(ranks[h]), float(dist[ranks[h]]), seeds[h],
                                float(scores[h]), float(priority[h])) for h in order]

    def _shifted_seeds(self, probe: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        """Each seed moved to the shift of its pre-score grid (search.prescore_shift_*) that overlaps the map
        best, where that beats the seed's own overlap by prescore_shift_gain."""
        cfg = self.search
        grid = self.prepared.near_grid(cfg.prescore_m)
        step = round(cfg.prescore_shift_step_m / grid.cell)  # ≥ 1: SearchConfig checks it is whole cells
        reach = int(cfg.prescore_shift_m // cfg.prescore_shift_step_m)
        if reach < 1 or len(seeds) == 0:
            return seeds
        scores = grid.share_near_shifted(probe_points(probe, cfg.prescore_shift_points), seeds, step, reach)
        own = scores.shape[1] // 2
        best = np.argmax(scores, axis=1)
        best = np.where(scores[np.arange(len(seeds)), best] - scores[:, own] > cfg.prescore_shift_gain, best, own)
        side = 2 * reach + 1
        moved = seeds.copy()
        moved[:, 0, 3] += (best // side - reach) * step * grid.cell
        moved[:, 1, 3] += (best % side - reach) * step * grid.cell
        return moved

    def widen(self, obs: Observation, scan, probe: np.ndarray) -> list[Hypothesis]:
        """The places after the pool in q (to search.wide_pool), their seeds coarse-ordered (``coarse_order``):
        where the descriptor does not carry, the right place can rank beyond the pool."""
        cfg = self.search
        dist, idx = self.db.index.query(obs.q, cfg.wide_pool)
        dist, idx = np.atleast_1d(dist).astype(np.float64), np.atleast_1d(idx)
        if len(idx) <= cfg.candidate_pool:
            return []
        _, hypotheses = self._hypotheses(obs, probe, dist[cfg.candidate_pool:], idx[cfg.candidate_pool:],
                                         cfg.candidate_pool)
        return self.coarse_order(scan, [h for h in hypotheses if h.prescore >= cfg.min_prescore])

    def _seed_angles(self, yaw: np.ndarray, second: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(rank, yaw) of every hypothesis: per rank δθ, δθ + π, and the second peak where it differs from
        both (in a corridor the second peak is often the half turn itself)."""
        angles = np.stack([yaw, yaw + np.pi, yaw if second is None else second], axis=1)
        use = np.ones_like(angles, dtype=bool)
        if second is None:
            use[:, 2] = False
        else:
            apart = np.radians(self.search.second_yaw_apart_deg)
            use[:, 2] = (np.abs(wrap_angle(second - yaw)) > apart) & (np.abs(wrap_angle(second - yaw - np.pi)) > apart)
        return np.nonzero(use)[0], angles[use]

    def _height_offsets(self, obs: Observation, idx: np.ndarray) -> np.ndarray:
        """How much higher the scan's sensor sits above the floor than each place's (0 when either is
        unknown or the two agree within the dead-band): a drone querying a map made by a ground robot."""
        cfg = self.search
        if self.db.floor_heights is None or not np.isfinite(obs.floor_height):
            return np.zeros(len(idx))
        dz = obs.floor_height - np.asarray(self.db.floor_heights, dtype=np.float64)[idx]
        dz = np.where(np.isfinite(dz) & (np.abs(dz) >= cfg.height_deadband_m), dz, 0.0)
        return np.clip(dz, -cfg.max_height_offset_m, cfg.max_height_offset_m)

    def _place_spectra(self, idx) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64)
        missing = sorted_unique(idx[~self._have_spectra[idx]])
        if len(missing):
            self._w_spectra[missing] = spectra(self.db.w[missing])
            self._have_spectra[missing] = True
        return self._w_spectra[idx]

    def _yaws(self, obs: Observation, idx: np.ndarray):
        if self._neighbours is not None:
            est = yaw_from_correlation(consensus_correlation(spectra(obs.w), self._map_spectra, self._neighbours,
                                                             np.asarray(idx), self.db.w.shape[-1]))
        elif self._w_spectra is not None:
            est = yaw_from_correlation(correlation_from_spectra(spectra(obs.w), self._place_spectra(idx),
                                                                self.db.w.shape[-1]))
        else:
            est = self.db.model.yaw(obs.w, self.db.w[idx])
        yaw = np.asarray(est.yaw_rad, dtype=np.float64).reshape(-1)
        second = None
        if self.search.use_second_yaw and getattr(est, "second_yaw_rad", None) is not None:
            second = np.asarray(est.second_yaw_rad, dtype=np.float64).reshape(-1)
        return yaw, second

    # ------------------------------------------------------------------------------- 2. register
    def register_until_confident(self, obs: Observation, scan, hypotheses: list[Hypothesis], trail: Trail | None = None,
                                 budget: int | None = None, ordered: bool = False) -> Trail:
        """Register hypotheses best first (into ``trail``, a new one by default) until one verifies
        confidently, ``budget`` registrations ran (search.max_attempts), or the remaining seeds are hopeless."""
        cfg = self.search
        trail = Trail() if trail is None else trail
        budget = cfg.max_attempts if budget is None else budget
        first = len(trail.attempts)
        landed = [a.pose for a in trail.attempts]  # where this query's registrations converged
        skipped: list[Hypothesis] = []
        # The first hopeless seed ends the search; later ones that overlap better stay for the rival search.
        cut = next((k for k, h in enumerate(hypotheses) if h.prescore < cfg.min_prescore), len(hypotheses))
        later = [h for h in hypotheses[cut:] if h.prescore >= cfg.min_prescore]
        hypotheses = list(hypotheses[:cut])
        stop, n, reordered = len(hypotheses), 0, ordered  # ordered: coarse-ordered already
        while n < len(hypotheses):
            if len(trail.attempts) - first >= budget:
                stop = n
                break
            if not reordered and cfg.coarse_after and len(trail.attempts) - first >= cfg.coarse_after \
                    and not trail.verified:
                hypotheses[n:] = self.coarse_order(scan, hypotheses[n:])
                reordered = True
            h = hypotheses[n]
            n += 1
            # A seed next to where an earlier registration landed would only repeat it.
            if any(_near(h.seed, pose, cfg.same_seed_m, cfg.same_seed_deg) for pose in landed):
                skipped.append(h)
                continue
            attempt = self.register(obs, scan, h, cfg.give_up_below)
            trail.attempts.append(attempt)
            landed.append(attempt.pose)
            if not attempt.accepted and attempt.reason == "degenerate" and cfg.stop_when_degenerate \
                    and not trail.verified:
                # Any other place this scan fits would be degenerate alike (a featureless corridor).
                trail.degenerate_stop = True
                stop = n
                break
            best = trail.best_verified()
            if best is not None and (best.fitness >= cfg.confident_fitness
                                     or len(trail.attempts) - first >= cfg.settle_attempts):
                stop = n
                break
        trail.untried.extend([*skipped, *hypotheses[stop:], *later])
        return trail

    def coarse_order(self, scan, hypotheses: list[Hypothesis]) -> list[Hypothesis]:
        """The first search.coarse_seeds of ``hypotheses`` that lie apart (one per registration basin), each
        moved by a few coarse VGICP steps and re-ordered by the share of the scan's probe points that then lie on
        the map; the rest follow as they were. A moved seed keeps its place, rank and descriptor distance."""
        cfg = self.search
        picked = _apart(np.stack([h.seed for h in hypotheses]) if hypotheses else np.zeros((0, 4, 4)),
                        cfg.coarse_seeds, cfg.coarse_apart_m, cfg.coarse_apart_deg)
        if len(picked) < 2:
            return hypotheses
        poses = coarse_poses(self.prepared, scan.coarse(cfg.coarse_voxel_m), np.stack([hypotheses[k].seed
                             for k in picked]), cfg.coarse_resolution_m, cfg.coarse_iterations)
        fit = probe_fitnesses(self.prepared, scan.probe(cfg.coarse_probe_points), poses, self.verification)
        moved = [replace(hypotheses[k], seed=poses[i], priority=float(fit[i])) for i, k in enumerate(picked)]
        order = np.lexsort((np.arange(len(moved)), -np.round(fit, 3)))
        chosen = set(picked)
        rest = [h for k, h in enumerate(hypotheses) if k not in chosen]
        return [moved[i] for i in order] + rest

    def reach(self, ranking: Ranking, probe: np.ndarray) -> list[Hypothesis]:
        """Seeds off the trajectory: the best-ranked places' seeds moved on a horizontal grid around them (a
        scan up to reach_m from any map pose, farther than registration converges from), pre-scored and ordered
        like the others."""
        cfg = self.search
        base = [h for h in ranking.hypotheses if h.rank < cfg.reach_places]
        r = np.arange(-cfg.reach_m, cfg.reach_m + 1e-9, cfg.reach_step_m)
        grid = np.stack(np.meshgrid(r, r, indexing="ij"), -1).reshape(-1, 2)
        norm = np.linalg.norm(grid, axis=1)
        grid = grid[(norm <= cfg.reach_m) & (norm >= cfg.reach_step_m / 2)]  # the place's own seed was tried
        if not base or not len(grid):
            return []
        seeds = np.repeat(np.stack([h.seed for h in base]), len(grid), axis=0)
        seeds[:, :2, 3] += np.tile(grid, (len(base), 1))
        scores = self.prepared.near_grid(cfg.prescore_m).share_near(probe, seeds)
        parent = np.repeat(np.arange(len(base)), len(grid))
        distance = np.array([h.distance for h in base])[parent]
        priority = scores - cfg.descriptor_weight * (distance - min(h.distance for h in base))
        order = np.lexsort((np.arange(len(seeds)), -np.round(priority, 3)))
        return [Hypothesis(base[parent[j]].row, base[parent[j]].rank, float(distance[j]), seeds[j], float(scores[j]),
                           float(priority[j])) for j in order]

    def sweep(self, ranking: Ranking, probe: np.ndarray, trail: Trail) -> list[Hypothesis]:
        """Seeds at other yaws: each of the best-ranked places at its first seed's position, turned to every
        multiple of search.sweep_step_deg from the place's own heading but those within half a step of a seed this
        query registered there, pre-scored like the others (the caller coarse-orders them)."""
        cfg = self.search
        step = np.radians(cfg.sweep_step_deg)
        if cfg.sweep_places <= 0 or step <= 0:
            return []
        first: dict[int, Hypothesis] = {}
        for h in ranking.hypotheses:
            if h.rank < cfg.sweep_places:
                first.setdefault(h.row, h)
        seeds, parents = [], []
        for row, h in first.items():
            tried = np.array([yaw_of(a.hypothesis.seed) for a in trail.attempts if a.hypothesis.row == row])
            heading = yaw_of(self.db.poses[row])
            for k in range(round(2 * np.pi / step)):
                yaw = heading + k * step
                if len(tried) and np.min(np.abs(wrap_angle(yaw - tried))) < step / 2:
                    continue
                seed = h.seed @ yaw_pose(float(yaw - yaw_of(h.seed)))
                seeds.append(seed)
                parents.append(h)
        if not seeds:
            return []
        seeds = np.stack(seeds)
        scores = self.prepared.near_grid(cfg.prescore_m).share_near(probe, seeds)
        distance = np.array([h.distance for h in parents])
        priority = scores - cfg.descriptor_weight * (distance - float(distance.min()))
        order = np.lexsort((np.arange(len(seeds)), -np.round(priority, 3)))
        return [Hypothesis(parents[j].row, parents[j].rank, float(distance[j]), seeds[j], float(scores[j]),
                           float(priority[j])) for j in order]

    def register(self, obs: Observation, scan, h: Hypothesis, give_up_below: float = 0.0,
                 rival: bool = False) -> Attempt:
        """Register the scan from the hypothesis's seed and verify it."""
        db, cfg = self.db, self.refine_config
        if self.search.refiner == "paper":
            pose = refine_paper(db.map_points, obs.points, h.seed, db.poses[h.row][:3, 3], self.paper_config)
            out = RefineOutcome(pose, True, verify(self.prepared, scan, pose, self.verification), 0)
        else:
            out = refine(self.prepared, scan, h.seed, h.distance, cfg, give_up_below, self.verification)
        shift = float(np.linalg.norm(out.pose[:3, 3] - db.poses[h.row][:3, 3]))
        attempt = Attempt(h, out, bool(out.verification.accepted and shift <= self.search.max_shift_m), rival)
        if not attempt.accepted and not rival and not self.prepared.registration_ready:
            # A search that goes on past its first seed tries many places: regions would cost it more than the
            # whole map (a cold start's regional targets pay off for scans the first seed localizes).
            self.prepared.prepare_registration()
        return attempt

    # ------------------------------------------------------------------------------- 3. rivals
    def look_for_rivals(self, obs: Observation, scan, probe: np.ndarray, trail: Trail) -> None:
        """Register a few untried seeds away from the best verified pose that overlap the scan about as
        well as its seed did: an alias that fits as well after registration fits about as well before."""
        cfg = self.rivals
        accepted = trail.best_verified()
        # The grid's pre-score is coarse (a tunnel is "near the map" from almost any seed in it), so the
        # gate compares exact overlaps (k-d tree) of the accepted seed and the rivals.
        reference = max((a for a in trail.verified if not a.rival), key=lambda a: a.hypothesis.prescore)
        # Best first by overlap less the main search's descriptor penalty: the same place turned 180° (nearest in
        # q, overlapping less) comes after the other end of a symmetric corridor. Shifts by overlap alone: they
        # look for the aliases the descriptor did not rank.
        for away, attempts, weight, ratio, shifted in (
                (self._rival_seeds(trail, accepted), cfg.attempts, self.search.descriptor_weight, cfg.prescore_ratio,
                 False),
                (self._shift_seeds(obs, probe, accepted), cfg.shift_attempts, 0.0, cfg.shift_overlap_ratio, True)):
            if not away or attempts <= 0:
                continue
            exact = probe_overlaps(self.prepared, probe,
                                   np.stack([reference.hypothesis.seed] + [h.seed for h in away]),
                                   self.search.prescore_m)
            penalty = weight * (np.array([h.distance for h in away]) - accepted.hypothesis.distance)
            tried = 0
            for j in np.argsort(-(exact[1:] - penalty), kind="stable"):
                if tried >= attempts:
                    break
                if exact[1 + j] < ratio * exact[0]:
                    continue  # it overlaps the scan much less than the accepted seed did: not an alias
                tried += 1
                attempt = self.register(obs, scan, away[j], cfg.give_up * accepted.fitness, rival=True)
                attempt.shifted = shifted
                trail.attempts.append(attempt)

    def _shift_seeds(self, obs: Observation, probe: np.ndarray, accepted: Attempt) -> list[Hypothesis]:
        """The accepted pose moved sideways on a horizontal grid (rivals.shift_m), at the shifts the scan lands
        on the map about as well as there, farther apart than a registration converges from (rivals.seed_m),
        best pre-scored first; each is given the place nearest it."""
        cfg = self.rivals
        if cfg.shift_m <= 0 or cfg.shift_candidates <= 0:
            return []
        r = np.arange(-cfg.shift_m, cfg.shift_m + 1e-9, cfg.shift_step_m)
        grid = np.stack(np.meshgrid(r, r, indexing="ij"), -1).reshape(-1, 2)
        norm = np.linalg.norm(grid, axis=1)
        grid = grid[(norm <= cfg.shift_m) & (norm >= cfg.seed_m)]
        if not len(grid):
            return []
        seeds = np.repeat(accepted.pose[None], len(grid), axis=0)
        seeds[:, :2, 3] += grid
        near = self.prepared.near_grid(self.search.prescore_m)
        few = probe_points(probe, cfg.shift_probe_points)
        scores = near.share_near(few, seeds)
        floor = cfg.prescore_ratio * float(near.share_near(few, accepted.pose[None])[0])
        order = np.lexsort((np.arange(len(grid)), -scores))
        order = order[scores[order] >= floor]
        # one seed per basin: registration from seeds this near each other lands alike
        picked = [int(order[k]) for k in _apart(seeds[order], cfg.shift_candidates, cfg.seed_m, 180.0)]
        if not picked:
            return []
        positions = self.db.poses[:, :3, 3]
        rows = [int(np.argmin(np.linalg.norm(positions - seeds[j, :3, 3], axis=1))) for j in picked]
        dist = np.linalg.norm(np.asarray(self.db.q)[rows] - obs.q.reshape(1, -1), axis=1)
        return [Hypothesis(row, len(self.db), float(d), seeds[j], float(scores[j]), float(scores[j]))
                for row, d, j in zip(rows, dist, picked)]

    def _rival_seeds(self, trail: Trail, accepted: Attempt) -> list[Hypothesis]:
        """Untried seeds away from the accepted pose, nearest in q first (to the scan or to the accepted
        place, whichever is nearer: a twin in a repeating map is as far from the scan as the true place but
        next to it in q); a place much farther from the scan in q than the accepted one is no alias."""
        cfg, q = self.rivals, self.db.q
        untried = trail.untried
        if not untried:
            return []
        to_accepted = np.linalg.norm(q[[h.row for h in untried]] - q[accepted.hypothesis.row], axis=1)
        nearness = [(min(h.distance, float(a)), -h.prescore) for h, a in zip(untried, to_accepted)]
        away: list[Hypothesis] = []
        for n in sorted(range(len(untried)), key=nearness.__getitem__):
            h = untried[n]
            if h.distance > accepted.hypothesis.distance + cfg.descriptor_margin:
                continue
            dt, dr = relative_pose_error(h.seed, accepted.pose)
            if dt >= cfg.seed_m or dr >= cfg.seed_deg:  # nearer ones converge to the same pose
                away.append(h)
                if len(away) >= cfg.candidates:
                    break
        return away

    # ------------------------------------------------------------------------------- the answer
    def _result(self, obs: Observation, ranking: Ranking, trail: Trail, decision: Decision,
                timing: dict) -> RelocalizationResult:
        candidates = ranking.candidates
        for a in trail.attempts:  # a candidate's fitness: the best of its main-search registrations
            c = candidates[a.hypothesis.rank] if a.hypothesis.rank < len(candidates) and not a.rival else None
            if c is not None and (c.fitness is None or a.fitness > c.fitness):
                c.fitness = a.fitness
        counts = trail.reason_counts()
        common = dict(candidates=candidates, classes=obs.classes, timing_ms=timing, attempts=len(trail.attempts),
                      rejections=counts)
        if decision.accepted is None:
            worst = trail.best_rejected()
            return RelocalizationResult(False, reason=decision.reason,
                                        rejected=None if worst is None else worst.verification, **common)
        best = decision.accepted
        if decision.rival is not None:
            counts["ambiguous"] = counts.get("ambiguous", 0) + 1
            return RelocalizationResult(False, reason="ambiguous", rejected=best.verification,
                                        rival_pose=decision.rival.pose, **common)
        rival = best_rival(trail, best, self.rivals)
        rival_fitness = None if rival is None else rival.fitness
        confidence = None if self.calibration is None else self.calibration.confidence(best.fitness, rival_fitness)
        margin = best.fitness - (rival_fitness or 0.0)
        if confidence is not None and confidence < self.verification.min_confidence:
            # It passed every bound, but this map's calibration says a pose that fits so would often be wrong.
            counts["uncertain"] = counts.get("uncertain", 0) + 1
            return RelocalizationResult(False, reason="uncertain", rejected=best.verification, confidence=confidence,
                                        margin=margin, **common)
        return RelocalizationResult(True, pose=best.pose, place=int(self.db.place_ids[best.hypothesis.row]),
                                    fitness=best.fitness, rmse=best.verification.rmse, confidence=confidence,
                                    margin=margin, **common)


# ------------------------------------------------------------------------------------ 4. decide
def decide(trail: Trail, cfg) -> Decision:
    """The best verified attempt, unless another pose far from it fits about as well. A pose rejected only
    for falling just below the gate still fits about as well: that is an ambiguity, not a win for the other."""
    best = trail.best_verified()
    if best is None:
        worst = trail.best_rejected()
        return Decision(None, reason="no-seed" if worst is None else worst.reason)
    near_misses = [a for a in trail.rejected if a.fitness >= cfg.near_miss_fitness]
    for other in [*trail.verified, *near_misses]:
        if other is best or other.fitness < cfg.ambiguity_ratio * best.fitness:
            continue
        dt, dr = relative_pose_error(other.pose, best.pose)
        if dt > cfg.apart_m or dr > cfg.apart_deg:
            return Decision(best, other, "ambiguous")
    return Decision(best)


def best_rival(trail: Trail, best: Attempt, cfg) -> Attempt | None:
    """The best-fitting registered pose far from ``best`` that was not rejected for its geometry alone. A pose
    slid from the answer (Attempt.shifted) fits part of the scan by construction (its own drift's walls): it
    makes the answer ambiguous when it fits alike (``decide``) but does not lower the confidence below that."""
    far = [a for a in trail.attempts if a is not best and a.reason in ("", "low-fitness") and not a.shifted
           and not _near(a.pose, best.pose, cfg.apart_m, cfg.apart_deg)]
    return max(far, key=lambda a: a.fitness) if far else None


def _apart(seeds: np.ndarray, most: int, min_m: float, min_deg: float) -> list[int]:
    """Indices of up to ``most`` of (H, 4, 4) ``seeds``, in order, none within min_m and min_deg of one picked
    before it (``_near``'s test, on positions and headings, for a few hundred seeds at once)."""
    picked: list[int] = []
    seeds = seeds[:most * 4]  # enough to find `most` apart (few seeds repeat one another); the tests are pairwise
    if len(seeds) == 0 or most <= 0:
        return picked
    pos, heading = seeds[:, :3, 3], yaw_of_rotation(seeds[:, :3, :3])
    near = np.linalg.norm(pos[:, None] - pos[None], axis=2) <= min_m
    near &= np.degrees(np.abs(wrap_angle(heading[:, None] - heading[None]))) <= min_deg
    gone = np.zeros(len(seeds), dtype=bool)
    for k in range(len(seeds)):
        if gone[k]:
            continue
        picked.append(k)
        if len(picked) >= most:
            break
        gone |= near[k]
    return picked


def _near(a: np.ndarray, b: np.ndarray, max_m: float, max_deg: float) -> bool:
    dt, dr = relative_pose_error(a, b)
    return dt <= max_m and dr <= max_deg


def cmd_locate(scan: Path, db: Path, top_k: int = 10, json_out: bool = False, config: Path | None = None,
               rerun: Path | None = None, rerun_spawn: bool = False) -> int:
    """``threedeg locate``: exit 0 localized, 1 not localized (the result is printed either way)."""
    from threedeg.config import load_settings
    from threedeg.io import read_points
    from threedeg.io.lidar_detect import detect_lidar_or_none
    from threedeg.lidar import PRESETS

    if top_k < 1:
        raise InputError(f"--top-k must be ≥ 1, not {top_k}")
    if rerun is not None or rerun_spawn:
        from threedeg.viz import check_recording_output

        rerun = check_recording_output(rerun, inputs=(scan, db), spawn=rerun_spawn)
    settings = load_settings(config)
    cloud = read_points(scan)
    # As `run` does, a scan from another sensor than the database's is refused. One scan is judged only when it
    # shows a known sensor: noise or a single beam in range makes up custom ones (a 36-beam VLP-16).
    shown = detect_lidar_or_none([cloud])
    # Deferred: the yaw features are read and checked while the map is prepared; locate waits for them.
    database = PlaceDatabase.load(db, lidar=shown if shown is not None and shown.name in PRESETS else None,
                                  defer=True)
    result = Relocalizer(database, settings).locate(cloud.xyz, top_k=top_k, source=str(scan))
    from threedeg.viz import recording

    with recording(rerun, rerun_spawn, database) as rec:  # None unless --rerun / --rerun-spawn
        if rec is not None:
            rec.log_answer(0, None, cloud.xyz, result)
    if json_out:
        print(json.dumps(result.to_json()))
    else:
        print(format_result(result))
    return 0 if result.success else 1


def format_result(result: RelocalizationResult) -> str:
    t = result.timing_ms
    if not result.success:
        # The pose a reason is about may come from a place of the pool beyond the top-k candidates.
        best = max([c.fitness or 0.0 for c in result.candidates]
                   + ([result.rejected.fitness] if result.rejected is not None else []), default=0.0)
        why = result.describe_reason()
        return (f"not localized: {len(result.candidates)} candidates, {result.attempts} registrations, "
                f"best fitness {best:.2f}{': ' + why if why else ''} ({t['total']:.0f} ms)")
    x, y, z = result.pose[:3, 3]
    return (f"localized at place {result.place}: x={x:.2f} y={y:.2f} z={z:.2f} m, "
            f"yaw={np.degrees(yaw_of(result.pose)):.1f}°, fitness {result.fitness:.2f}"
            f"{'' if result.confidence is None else f', confidence {result.confidence:.2f}'}, "
            f"rmse {result.rmse:.3f} m ({t['total']:.0f} ms: descriptor {t['descriptor']:.0f}, "
            f"search {t['search']:.0f}, refine {t['refine']:.0f})")
