"""Re-localization: scan → descriptor → top-k places → yaw → T0 → registration → verified pose (DESIGN.md §1).

For each retrieved place i (nearest in q first) the yaw head gives δθ with T_place_query ≈ R_z(δθ) (3deg-eq:
the correlation peak; optionally with the place's trajectory neighbours' correlations summed in,
yaw_consensus_sigma_m), so the seed is T0 = T_map_place_i @ R_z(δθ). Registration (threedeg.refine) moves the
scan from T0 onto the map; the verification (inlier fraction and point-to-plane residual) accepts or rejects
it, and a rejected candidate passes the turn to the next one. A corridor looks alike from both ends, so every
candidate also brings the yaw + 180° hypothesis (and the model's second yaw peak, when it gives one). The seeds of the
`candidate_pool` places nearest in q (the top-k and beyond) are pre-scored together at their seed — how
much of the scan lands near the map, one grid lookup per point (refine.NearMapGrid) — and registered best
first, by pre-score less a penalty for descriptor distance, a few at most: a weak descriptor then costs a
registration or two rather than the answer, and a scan no seed explains costs a bounded time. Each
seed's height is corrected by the difference between the scan's and the place's height above the floor
(a drone in a ground-made map). After a pose is accepted, a few rival seeds far from it are registered
(`rival_attempts`) to catch a map that repeats itself (RelocalizerConfig.rival_*).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from threedeg.database import PlaceDatabase, floor_height
from threedeg.errors import InputError
from threedeg.geometry import pose_to_tum, wrap_angle, yaw_of, yaw_poses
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
    RefineConfig,
    RefineOutcome,
    Verification,
    prepare_scan,
    refine,
    refine_paper,
    relative_pose_error,
    verify,
)


class TooFewPoints(InputError):
    """A scan with too few valid points in range (all NaN, a blocked or dusty sensor): bad input for
    ``locate``, but a stream skips it and goes on."""


@dataclass(frozen=True)
class RelocalizerConfig:
    refine: RefineConfig | None = None  # None: the database's settings
    min_points: int = 100  # a cleaned scan with fewer points in range is bad input
    use_second_yaw: bool = True
    # Pre-scoring of the hypotheses at T0: share of `prescore_points` scan points with a map point within
    # about `prescore_m` (refine.NearMapGrid; wide enough for a seed a place spacing and a few degrees off).
    prescore_points: int = 300
    prescore_m: float = 1.0
    min_prescore: float = 0.25  # below this a seed is hopeless: stop trying
    # The places nearest in q, up to `candidate_pool` of them (at least top_k), bring seeds; all are
    # pre-scored in one pass (refine.NearMapGrid: ~2 ms for 300 seeds) and registered best first, by
    # pre-score minus `descriptor_weight` per unit of descriptor distance beyond the nearest place's, at
    # most `max_attempts` of them. A weak descriptor then costs a registration or two, not the answer.
    # Measured on all 496 queries of the unseen tunnel (benchmarks/bench_engine.py world, quiet machine,
    # the model before the stage-2 fine-tune; success / p95 ms): weight 0.5 with 10 attempts 0.956 / 47;
    # 1.0 with 10 0.958 / 49, with 12 0.966 / 55, with 15 0.968 / 61; the engine before (top 10 by
    # pre-score, then 5 of the next 90) 0.962 / ~160. With the shipped model and 12: 0.970 / 48.
    candidate_pool: int = 100
    descriptor_weight: float = 1.0
    max_attempts: int = 12
    # A seed within this of where an earlier registration of the same query converged is skipped.
    same_seed_m: float = 0.5
    same_seed_deg: float = 3.0
    # A registration gives up before its fine stage when its fitness on 300 points is below this
    # (refine.refine's give_up_below). Measured after the VGICP stages on the unseen tunnel, the
    # room-and-pillar mine and the straight corridor: registrations that end accepted ≥ 0.50, rejected
    # ones 0.41 / 0.27 / 0.97 (median); a failed seed then costs ~3 ms instead of ~8.
    give_up_below: float = 0.4
    max_height_offset_m: float = 5.0  # largest seed height correction (floor heights of scan and place)
    # Accept at once a verified pose this good; otherwise keep the best verified one over a few more tries.
    confident_fitness: float = 0.85
    attempts_after_accept: int = 2
    max_shift_m: float = 15.0  # a refined pose this far from its place slid along a corridor: reject
    # A pose that fits (fitness ≥ the verification's min_fitness) but is degenerate (refine.verify's λ_min)
    # says the scan's own surfaces leave a direction unconstrained (a featureless straight corridor): any
    # other place it fits would be degenerate alike, so stop rather than register the remaining seeds.
    stop_when_degenerate: bool = True
    # Aliasing: a map that repeats itself (a symmetric corridor's two ends, identical junctions) can fit a
    # scan equally well at two places. After a pose is accepted, up to `rival_attempts` seeds not yet
    # registered that lie away from it (farther than rival_seed_m or turned more than rival_seed_deg:
    # nearer ones converge to the same pose) are registered too (chosen as in _look_for_rivals); when
    # another pose more than rival_m / rival_deg away fits at least `ambiguity_ratio` as well — verified, or
    # rejected with a fitness ≥ 0.8 — the answer is "ambiguous", not localized. Measured
    # (benchmarks/bench_aliasing.py): in a 300 m box corridor a scan near one end fits the other end turned
    # 180° with a ratio of 1.00; correct poses in the room-and-pillar mine had no verified rival. Two rival
    # registrations: with one, the model trained longer (13 Dec, R@1 0.63) accepted the far end of the
    # straight corridor once (seed 1, 1 of 60; ambiguity 0.999 offline); with two, 0 false accepts on both
    # worlds and seeds, at 2.05 instead of 1.75 registrations per query and the same median / p95
    # (20.2 / 32.1 ms vs 20.7 / 31.4 ms, bench_engine.py, 120 queries).
    rival_attempts: int = 2
    rival_seed_m: float = 4.0
    rival_seed_deg: float = 45.0
    rival_m: float = 1.0
    rival_deg: float = 10.0
    ambiguity_ratio: float = 0.95
    # A rival seed is registered only if it overlaps the scan (exact share of probe points within
    # prescore_m of the map) nearly as well as the accepted seed:
    # an alias that fits as well after registration fits about as well before it, and skipping the rest
    # keeps the common case to one or two registrations.
    rival_prescore_ratio: float = 0.8
    # A rival registration gives up before its fine stage when its fitness on 300 points is below this
    # share of the accepted fitness. Measured after the VGICP stages (refine.probe_fitness): registrations
    # that end accepted had ≥ 0.94 in the room-and-pillar mine and the straight corridor, ≥ 0.62 (1st
    # percentile; 0.5 at worst, the GICP stage then fixes it) in the unseen tunnel; rejected ones ≤ 0.60
    # (99th percentile) in the tunnel, ≤ 0.89 in the mine. A rival counts only at ≥ 0.95 of the accepted
    # fitness, so 0.7 spares the fine stage of almost every non-rival and of no verified rival seen.
    rival_give_up: float = 0.7
    rival_candidates: int = 8  # untried seeds away from the accepted pose whose exact overlap is compared
    # A rival's place is at most this much farther from the scan in q than the accepted one. Measured with
    # 8 rival registrations per query (100 queries per world): the two aliases found in the straight box
    # corridor of bench_aliasing.py were 0.03 and 0.24 farther; non-aliases 0.11 (median) and 0.56 (p90).
    rival_descriptor_margin: float = 0.3
    spectra_cache_mb: float = 64.0  # keep the places' yaw-feature spectra up to this size (3deg-eq)
    # 3deg-eq: each place's correlation the Gaussian-weighted mean of its trajectory neighbours' (σ in metres),
    # threedeg.model.yaw.consensus_correlation; 0: the place's own. Off by default: it lowers the yaw error
    # before refinement (bench_learning.py, shipped model: 1.60° → 1.50° at σ 2 m; 3.41° → 2.54° for the
    # model before), but the engine tries the half turn and the second peak anyway — success on the 120
    # held-out queries of bench_learning --refine was 98 with and without it — and it cost 3 ms more per
    # query in the search stage (bench_engine.py, unseen tunnel: median 4.9 vs 1.9 ms).
    yaw_consensus_sigma_m: float = 0.0
    threads: int = 1  # registration threads
    # "engine": the prepared map, coarse-to-fine GICP (threedeg.refine.refine); "paper": the authors'
    # later settings, target rebuilt per query (threedeg.refine.refine_paper), for comparison only.
    refiner: str = "engine"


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
    pose: np.ndarray | None
    place: int | None
    fitness: float | None
    rmse: float | None
    candidates: list[Candidate] = field(default_factory=list)
    classes: dict | None = None
    timing_ms: dict = field(default_factory=dict)
    attempts: int = 0  # registrations run
    # Why it is not localized (None when it is): "no-seed" (no hypothesis brought the scan near the map),
    # "ambiguous" (two verified poses far apart fit alike), or the rejection of the best-fitting
    # registered pose: "low-fitness", "high-rmse", "degenerate" (refine.REJECTIONS), "slid" (moved more
    # than max_shift_m from its place).
    reason: str | None = None
    rejected: Verification | None = None  # the verification of that best rejected pose
    rejections: dict = field(default_factory=dict)  # reason → count over all registrations
    rival_pose: np.ndarray | None = None  # "ambiguous": the other pose that fits alike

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
        return f"best pose {self.reason}"

    def to_json(self) -> dict:
        """The ``locate --json`` object of DESIGN.md §3."""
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


class Relocalizer:
    def __init__(self, db: PlaceDatabase, config: RelocalizerConfig = RelocalizerConfig()):
        self.db = db
        self.config = config
        base = config.refine or db.config.refine
        if base.num_threads != config.threads:
            from dataclasses import replace

            base = replace(base, num_threads=config.threads)
        self.refine_config = base
        self.paper_config = PaperRefineConfig(num_threads=config.threads)
        self.prepared = db.prepared_map  # built once here, not on the first query
        self.prepared.prepare_voxelmaps()
        self.prepared.near_grid(config.prescore_m)
        # The correlation yaw (3deg-eq) of a query against its pool of places needs each place's feature
        # spectrum: computing them per query was 2.3 ms of 2.9 for 100 places, so keep them (when small).
        self._w_spectra = None
        if getattr(db.model, "variant", None) == "3deg-eq" and db.w.ndim == 3:
            cols = db.w.shape[-1]
            if db.w.shape[0] * db.w.shape[1] * (cols // 2 + 1) * 8 <= config.spectra_cache_mb * 2 ** 20:
                self._w_spectra = spectra(db.w)
        self._neighbours = self._map_spectra = None
        if getattr(db.model, "variant", None) == "3deg-eq" and db.w.ndim == 3 and config.yaw_consensus_sigma_m > 0:
            self._neighbours = nb = place_neighbours(db.poses, config.yaw_consensus_sigma_m)
            self._map_spectra = ((lambda ix: to_map_frame(spectra(db.w[ix]), nb.heading[ix]))
                                 if self._w_spectra is None else to_map_frame(self._w_spectra, nb.heading))
            self._w_spectra = None  # _yaws uses the map-frame copy alone: don't keep both
        self.class_names = tuple(getattr(db.model, "classes", ("straight", "junction", "turn")))

    # ------------------------------------------------------------------------------------ stages
    def clean(self, points: np.ndarray, source: str = "scan") -> np.ndarray:
        """Finite points within the LiDAR's range limits; InputError when too few remain."""
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise InputError(f"{source}: expected an (N, 3) point array, got shape {pts.shape}")
        pts = pts[:, :3].astype(np.float32, copy=False)
        # A NaN or inf coordinate makes r² NaN or inf, which neither range test lets through: one pass
        # instead of an isfinite mask (0.36 ms for a 30k-point scan). np.compress is ~6× faster than a
        # boolean index on (N, 3) arrays.
        r2 = np.einsum("ij,ij->i", pts, pts)
        lid = self.db.lidar
        keep = r2 >= lid.range_min_m ** 2
        keep &= r2 <= lid.range_max_m ** 2
        if not np.isfinite(lid.range_max_m):
            keep &= np.isfinite(r2)
        pts = pts.copy() if keep.all() else np.compress(keep, pts, axis=0)
        if len(pts) < self.config.min_points:
            raise TooFewPoints(f"{source}: only {len(pts)} finite points within the LiDAR's range "
                             f"{lid.range_min_m:g}–{lid.range_max_m:g} m (need {self.config.min_points})")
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
        db = self.db
        pool = max(top_k, self.config.candidate_pool)
        dist, idx = db.index.query(obs.q, pool)
        k = min(top_k, len(idx))
        yaw, second = self._yaws(obs, idx)
        candidates = [Candidate(int(db.place_ids[i]), float(d), float(y))
                      for i, d, y in zip(idx[:k], dist[:k], yaw)]
        t1 = time.perf_counter()

        scan = prepare_scan(obs.points, self.refine_config)
        probe = scan.probe(self.config.prescore_points)
        search = _Search()
        self._try(obs, scan, probe, idx, dist, yaw, second, candidates, self.config.max_attempts, search)
        if search.verified and self.config.rival_attempts > 0:
            self._look_for_rivals(obs, scan, probe, search)
        best, rival = search.decide(self.config)
        t2 = time.perf_counter()
        timing = {"descriptor": obs.descriptor_ms, "search": 1000 * (t1 - t0), "refine": 1000 * (t2 - t1)}
        timing["total"] = timing["descriptor"] + timing["search"] + timing["refine"]
        counts = dict(search.counts)
        if best is not None and rival is not None:
            counts["ambiguous"] = counts.get("ambiguous", 0) + 1
            return RelocalizationResult(False, None, None, None, None, candidates, obs.classes, timing,
                                        search.attempts, "ambiguous", best[1].verification, counts, rival[1].pose)
        if best is None:
            reason = search.best_rejected[0] if search.best_rejected is not None else "no-seed"
            rejected = search.best_rejected[1] if search.best_rejected is not None else None
            return RelocalizationResult(False, None, None, None, None, candidates, obs.classes, timing,
                                        search.attempts, reason, rejected, counts)
        place, out, _ = best
        return RelocalizationResult(True, out.pose, place, out.verification.fitness, out.verification.rmse,
                                    candidates, obs.classes, timing, search.attempts, None, None, counts)

    def _height_offsets(self, obs: Observation, idx: np.ndarray) -> np.ndarray:
        """How much higher the scan's sensor sits above the floor than each place's (0 when either is
        unknown or the two agree within 0.3 m): a drone querying a map made by a ground robot, or the
        reverse."""
        if self.db.floor_heights is None or not np.isfinite(obs.floor_height):
            return np.zeros(len(idx))
        dz = obs.floor_height - np.asarray(self.db.floor_heights, dtype=np.float64)[idx]
        dz = np.where(np.isfinite(dz) & (np.abs(dz) >= 0.3), dz, 0.0)
        return np.clip(dz, -self.config.max_height_offset_m, self.config.max_height_offset_m)

    def _yaws(self, obs: Observation, idx: np.ndarray):
        if self._neighbours is not None:
            est = yaw_from_correlation(consensus_correlation(spectra(obs.w), self._map_spectra, self._neighbours,
                                                             np.asarray(idx), self.db.w.shape[-1]))
        elif self._w_spectra is not None:
            est = yaw_from_correlation(correlation_from_spectra(spectra(obs.w), self._w_spectra[idx],
                                                                self.db.w.shape[-1]))
        else:
            est = self.db.model.yaw(obs.w, self.db.w[idx])
        yaw = np.asarray(est.yaw_rad, dtype=np.float64).reshape(-1)
        second = None
        if self.config.use_second_yaw and getattr(est, "second_yaw_rad", None) is not None:
            second = np.asarray(est.second_yaw_rad, dtype=np.float64).reshape(-1)
        return yaw, second

    def _try(self, obs, scan, probe, idx, dist, yaw, second, candidates, max_attempts: int,
             search: _Search) -> None:
        """Register the seeds of places ``idx`` best pre-score first, into ``search``: the verified poses,
        the rejections, and the seeds left untried (for the rival search)."""
        db = self.db
        # Hypotheses: every place's yaw, its half turn (corridors look alike from both ends) and the
        # model's second yaw peak. Each is pre-scored by how much of the scan lands near the map at T0
        # (cheap: a few hundred points, one grid lookup each), and registered best first.
        # Built for all places at once (a pool of 100 places has ~300 hypotheses): per rank y, y + π, then
        # the second peak where it differs from both by more than 20° (in a corridor the second peak is
        # often the half turn itself, and registering it twice wasted an attempt).
        angles = np.stack([yaw, yaw + np.pi, yaw if second is None else second], axis=1)
        use = np.ones_like(angles, dtype=bool)
        if second is None:
            use[:, 2] = False
        else:
            apart = np.radians(20)
            use[:, 2] = (np.abs(wrap_angle(second - yaw)) > apart) & (np.abs(wrap_angle(second - yaw - np.pi)) > apart)
        ranks = np.nonzero(use)[0]
        angles = angles[use]
        seeds = db.poses[np.asarray(idx)[ranks]] @ yaw_poses(angles)
        seeds[:, 2, 3] += self._height_offsets(obs, np.asarray(idx))[ranks]
        hypotheses = list(zip(ranks.tolist(), seeds))  # (rank, T0)
        scores = _prescore(self.prepared, probe, seeds, self.config.prescore_m)
        priority = scores - self.config.descriptor_weight * (np.asarray(dist)[ranks] - float(np.min(dist)))
        order = np.lexsort((np.arange(len(hypotheses)), -np.round(priority, 3)))
        attempts = 0
        first_verified = len(search.verified)
        stop = len(order)
        landed: list[np.ndarray] = []  # where this query's registrations converged
        skipped: list[int] = []
        for n, h in enumerate(order):
            if scores[h] < self.config.min_prescore or attempts >= max_attempts:
                stop = n
                break
            rank, T0 = hypotheses[h]
            # Neighbouring places bring seeds that converge to the same pose: a seed next to a pose an
            # earlier registration of this query landed on would only repeat it, so the attempt goes to
            # the next, different seed.
            if any(_near(T0, pose, self.config.same_seed_m, self.config.same_seed_deg) for pose in landed):
                skipped.append(h)
                continue
            attempts += 1
            out, ok = self._register(obs, scan, idx[rank], T0, float(dist[rank]), self.config.give_up_below)
            landed.append(out.pose)
            v = out.verification
            if candidates is not None and rank < len(candidates):
                c = candidates[rank]
                if c.fitness is None or v.fitness > c.fitness:
                    c.fitness = v.fitness
            if ok:
                search.verified.append((int(db.place_ids[idx[rank]]), out, float(dist[rank])))
                if search.best_seed is None or scores[h] > search.best_prescore:
                    search.best_prescore, search.best_seed = float(scores[h]), T0
            else:
                search.reject(v.reason or "slid", v, out)
                if v.reason == "degenerate" and self.config.stop_when_degenerate and not search.verified:
                    search.degenerate_stop = True
                    stop = n + 1
                    break
            found = search.verified[first_verified:]
            if found and (max(o.verification.fitness for _, o, _ in found) >= self.config.confident_fitness
                          or attempts >= self.config.attempts_after_accept + 1):
                stop = n + 1
                break
        search.attempts += attempts
        for h in [*skipped, *order[stop:]]:
            rank, T0 = hypotheses[h]
            if scores[h] >= self.config.min_prescore:
                search.untried.append((float(scores[h]), int(idx[rank]), float(dist[rank]), T0))

    def _register(self, obs, scan, i: int, T0: np.ndarray, distance: float,
                  give_up_below: float = 0.0) -> tuple[RefineOutcome, bool]:
        """Register the scan from seed T0 at place index i; (outcome, verified and not slid away)."""
        db, cfg = self.db, self.refine_config
        if self.config.refiner == "paper":
            pose = refine_paper(db.map_points, obs.points, T0, db.poses[i][:3, 3], self.paper_config)
            out = RefineOutcome(pose, True, verify(self.prepared, scan, pose, cfg), 0)
        else:
            out = refine(self.prepared, scan, T0, distance, cfg, give_up_below)
        shift = float(np.linalg.norm(out.pose[:3, 3] - db.poses[i][:3, 3]))
        return out, bool(out.verification.accepted and shift <= self.config.max_shift_m)

    def _look_for_rivals(self, obs, scan, probe, search: _Search) -> None:
        """Register a few untried seeds away from the best verified pose (see RelocalizerConfig.rival_*)."""
        cfg = self.config
        accepted_place, accepted, accepted_distance = max(search.verified, key=lambda r: r[1].verification.fitness)
        best = accepted.pose
        accepted_q = self.db.q[int(np.flatnonzero(self.db.place_ids == accepted_place)[0])]
        away = []
        # An alias looks alike to the descriptor too, so rival seeds are gathered nearest in q first (then
        # by pre-score), and a place much farther from the scan in q than the accepted one is none. In a
        # featureless corridor every seed along it overlaps the scan about as well (exact overlaps
        # 0.96–0.97 at 1 m), so an order by overlap alone registered a seed from the middle while the other
        # end, turned 180° and the second place in q, fitted as well (bench_aliasing.py, straight, seed 0).
        # "Nearest in q" is to the scan or to the accepted place, whichever is nearer: where the descriptor
        # ranked the true place low (its seed accepted late in the pool), its twin in a repeating map is as
        # far from the scan but next to the accepted place (test_relocalize's twin tunnels).
        untried = search.untried
        to_accepted = np.linalg.norm(self.db.q[[u[1] for u in untried]] - accepted_q, axis=1) if untried else []
        nearness = [(min(u[2], float(a)), -u[0]) for u, a in zip(untried, to_accepted)]
        for n in sorted(range(len(untried)), key=nearness.__getitem__):
            _score, i, distance, T0 = untried[n]
            if distance > accepted_distance + cfg.rival_descriptor_margin:
                continue
            dt, dr = relative_pose_error(T0, best)
            if dt >= cfg.rival_seed_m or dr >= cfg.rival_seed_deg:  # nearer ones converge to the same pose
                away.append((i, distance, T0))
                if len(away) >= cfg.rival_candidates:
                    break
        if not away:
            return
        # The grid's pre-score is coarse (a tunnel is "near the map" from almost any seed in it), so the
        # gate compares exact overlaps (k-d tree, ~0.2 ms a seed) of the accepted seed and the rivals.
        exact = _overlap(self.prepared, probe, np.stack([search.best_seed] + [T0 for _, _, T0 in away]),
                         cfg.prescore_m)
        # Best first by overlap less the descriptor penalty of the main search: the same place turned
        # 180° (nearest in q, but overlapping less) comes after the other end of a symmetric corridor.
        priority = exact[1:] - cfg.descriptor_weight * (np.array([d for _, d, _ in away]) - accepted_distance)
        tried = 0
        for j in np.argsort(-priority, kind="stable"):
            i, distance, T0 = away[j]
            if tried >= cfg.rival_attempts:
                break
            if exact[1 + j] < cfg.rival_prescore_ratio * exact[0]:
                continue  # it overlaps the scan much less than the accepted seed did: not an alias
            tried += 1
            # Only a pose that fits about as well as the accepted one matters here: give up early on the
            # rest (see rival_give_up).
            out, ok = self._register(obs, scan, i, T0, distance,
                                     cfg.rival_give_up * accepted.verification.fitness)
            if ok:
                search.verified.append((int(self.db.place_ids[i]), out, distance))
            else:
                search.reject(out.verification.reason or "slid", out.verification, out)
        search.attempts += tried


class _Search:
    """What the registrations of one query found: verified poses, why the others were rejected."""

    def __init__(self):
        self.verified: list[tuple[int, RefineOutcome, float]] = []  # (place id, outcome, descriptor distance)
        self.counts: dict[str, int] = {}
        self.best_rejected: tuple[str, Verification] | None = None  # the best-fitting rejected pose
        self.untried: list[tuple[float, int, float, np.ndarray]] = []  # (pre-score, place index, distance, T0)
        self.best_prescore = 0.0  # pre-score of the best-overlapping seed that verified
        self.best_seed: np.ndarray | None = None  # that seed
        self.near_misses: list[tuple[None, RefineOutcome, float]] = []  # rejected poses with fitness ≥ 0.8
        self.attempts = 0
        self.degenerate_stop = False

    def reject(self, reason: str, v: Verification, outcome: RefineOutcome | None = None) -> None:
        self.counts[reason] = self.counts.get(reason, 0) + 1
        if self.best_rejected is None or v.fitness > self.best_rejected[1].fitness:
            self.best_rejected = (reason, v)
        if outcome is not None and v.fitness >= 0.8:  # fits, if not well enough to accept: a possible rival
            self.near_misses.append((None, outcome, float("nan")))

    def decide(self, cfg: RelocalizerConfig):
        """(best verified (place, outcome) or None, a rival that fits alike far from it or None)."""
        if not self.verified:
            return None, None
        best = max(self.verified, key=lambda r: r[1].verification.fitness)
        f = best[1].verification.fitness
        # A pose rejected only for falling just below the fitness gate still fits about as well: in a
        # symmetric corridor the true place fitted 0.917 while the other end, turned 180°, passed at 0.953
        # (bench_aliasing.py, straight, seed 1); that is an ambiguity, not a win for the other end.
        for other in [*self.verified, *self.near_misses]:
            if other is best or other[1].verification.fitness < cfg.ambiguity_ratio * f:
                continue
            dt, dr = relative_pose_error(other[1].pose, best[1].pose)
            if dt > cfg.rival_m or dr > cfg.rival_deg:
                return best, other
        return best, None


def _near(a: np.ndarray, b: np.ndarray, max_m: float, max_deg: float) -> bool:
    dt, dr = relative_pose_error(a, b)
    return dt <= max_m and dr <= max_deg


def _overlap(prepared, probe: np.ndarray, seeds: np.ndarray, radius_m: float) -> np.ndarray:
    """(H,) share of the probe points within radius_m of a map point at each of H seeds (exact, k-d tree)."""
    moved = probe[None] @ np.swapaxes(seeds[:, :3, :3], 1, 2) + seeds[:, None, :3, 3]
    d, _ = prepared.nearest_distances(moved.reshape(-1, 3), radius_m)
    return np.mean(d.reshape(len(seeds), -1) <= radius_m, axis=1)


def _prescore(prepared, probe: np.ndarray, seeds: np.ndarray, radius_m: float) -> np.ndarray:
    """(H,) share of the probe points near the map (within about radius_m, refine.NearMapGrid) at each of H
    seeds: one lookup per moved point."""
    return prepared.near_grid(radius_m).share_near(probe, seeds)


def cmd_locate(scan: Path, db: Path, top_k: int = 10, json_out: bool = False) -> int:
    """``threedeg locate``: exit 0 localized, 1 not localized (the result is printed either way)."""
    from threedeg.io import read_points

    if top_k < 1:
        raise InputError(f"--top-k must be ≥ 1, not {top_k}")
    cloud = read_points(scan)
    database = PlaceDatabase.load(db)
    result = Relocalizer(database).locate(cloud.xyz, top_k=top_k, source=str(scan))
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
            f"yaw={np.degrees(yaw_of(result.pose)):.1f}°, fitness {result.fitness:.2f}, "
            f"rmse {result.rmse:.3f} m ({t['total']:.0f} ms: descriptor {t['descriptor']:.0f}, "
            f"search {t['search']:.0f}, refine {t['refine']:.0f})")
