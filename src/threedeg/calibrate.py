"""Calibration of the verification for one map: how a right pose fits it, how a wrong one does.

A user's map is somebody else's map: a voxel-centroid map, a drifted SLAM map, a sparse handheld scan. How
well a right pose fits depends on it, so no single inlier fraction serves every map. ``build-db`` therefore
measures it on the map itself: at sample places it renders sensor views from the map (the partitioner's
nearest point per beam and column, at a pose moved off the place and turned), corrupts them as a real scan
differs from a map (range noise, dropouts, clutter that no map holds), and registers each view

- from a seed near its true pose: the fitness of right poses;
- from the engine's own best-ranked seeds far from the truth: the fitness of the wrong poses the engine
  would meet (those that converge far from the truth and are not rejected for other reasons).

The gate is set just above the wrong poses' fitness and no lower than the right poses' allow (the views fit a
little worse than real scans do, so that bound is a conservative one); the residual bound follows the right poses'
residuals (a blurred SLAM map is a thick surface); P(right | fitness) is a logistic fit to both samples,
which ``locate`` reports as the answer's confidence (times the chance that its best rival is wrong).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from threedeg.config import CalibrationConfig, Settings
from threedeg.database import PlaceDatabase
from threedeg.errors import InputError
from threedeg.geometry import yaw_pose
from threedeg.partition import MapPartitioner
from threedeg.refine import FitnessCalibration, prepare_scan, relative_pose_error
from threedeg.relocalize import Hypothesis, Relocalizer

PERCENTILES = (5, 25, 50, 75, 95)


@dataclass
class FitnessSamples:
    right: list[float]
    wrong: list[float]
    right_rmse: list[float] = field(default_factory=list)
    right_lambda: list[float] = field(default_factory=list)


def corrupt_view(view: np.ndarray, rng: np.random.Generator, cfg: CalibrationConfig) -> np.ndarray:
    """A map view made to differ from the map as a real scan does: range noise, dropouts, and clutter
    (returns from things the map does not hold, short of the wall behind them)."""
    pts = view[rng.random(len(view)) >= cfg.dropout]
    pts = pts + rng.normal(0.0, cfg.noise_m, pts.shape).astype(pts.dtype)
    n_clutter = round(cfg.clutter * len(pts))
    if n_clutter and len(pts):
        base = pts[rng.integers(0, len(pts), n_clutter)]
        clutter = base * rng.uniform(0.3, 0.9, (n_clutter, 1)).astype(pts.dtype)
        pts = np.concatenate([pts, clutter])
    return pts


def sample_fitness(db: PlaceDatabase, map_points: np.ndarray, settings: Settings, seed: int = 0) -> FitnessSamples:
    """Register corrupted map views from right and wrong seeds at sample places; their fitness values."""
    cfg = settings.calibration
    reloc = Relocalizer(db, settings)
    partitioner = db.partitioner or MapPartitioner(np.asarray(map_points, dtype=np.float32), db.lidar,
                                                   _single_worker(settings.partition))
    rng = np.random.default_rng(seed)
    rows = np.unique(np.linspace(0, len(db) - 1, min(cfg.places, len(db))).round().astype(int))
    samples = FitnessSamples([], [])
    for row in rows:
        truth = _view_pose(db.poses[row], rng, cfg)
        view = corrupt_view(partitioner.submap(truth, fill_gaps=False), rng, cfg)
        try:
            obs = reloc.observe(view, source="calibration view")
        except InputError:
            continue  # too few points seen from here (a dead end's wall): no sample
        scan = prepare_scan(obs.points, reloc.refine_config)
        right = reloc.register(obs, scan, _hypothesis(row, _perturbed(truth, rng, cfg)))
        dt, dr = relative_pose_error(right.pose, truth)
        if dt <= cfg.right_m and dr <= cfg.right_deg:
            samples.right.append(right.fitness)
            samples.right_rmse.append(right.verification.rmse)
            samples.right_lambda.append(right.verification.lambda_min)
        samples.wrong.extend(_wrong_fitness(reloc, obs, scan, truth, cfg, settings))
    return samples


def _wrong_fitness(reloc: Relocalizer, obs, scan, truth: np.ndarray, cfg: CalibrationConfig,
                   settings: Settings) -> list[float]:
    """Fitness of the poses the engine's best-ranked far seeds converge to, when they stay far from the truth
    and are rejected for nothing but their fit (a degenerate or slid pose never reaches the gate)."""
    ranking = reloc.rank(obs, scan.probe(settings.search.prescore_points), settings.search.candidate_pool)
    out: list[float] = []
    tried = 0
    for h in ranking.hypotheses:
        if tried >= cfg.wrong_per_place:
            break
        if relative_pose_error(h.seed, truth)[0] < cfg.wrong_min_m:
            continue
        tried += 1
        # Seeds that clearly do not fit stop early (their probe fitness is still a sample, far below any gate).
        attempt = reloc.register(obs, scan, h, settings.search.give_up_below)
        dt, dr = relative_pose_error(attempt.pose, truth)
        far = dt > settings.rivals.apart_m or dr > settings.rivals.apart_deg
        if far and attempt.reason in ("", "low-fitness"):
            out.append(attempt.fitness)
    return out


def fit_calibration(samples: FitnessSamples, settings: Settings) -> FitnessCalibration:
    """The bounds a pose needs on this map (fitness gate, residual, degeneracy) and P(right | fitness)."""
    cfg = settings.calibration
    right, wrong = np.asarray(samples.right, float), np.asarray(samples.wrong, float)
    if len(right) < cfg.min_samples:
        # Too few views came back (a sensor that sees little of this map, a tiny map): the default bounds,
        # said so by the samples it records (build-db prints a note).
        gate, ver = settings.verification.fallback_min_fitness, settings.verification
        slope, offset = _logistic(right, wrong, gate)
        return FitnessCalibration(gate, ver.fallback_max_rmse_m, ver.fallback_min_lambda, round(slope, 4),
                                  round(offset, 4), (), (), (len(right), len(wrong)))
    # Just above the wrong poses' fit, and no lower than a right pose's fit on this map allows.
    gate = float(np.quantile(right, cfg.right_quantile)) - cfg.right_margin
    if len(wrong):
        gate = max(gate, float(np.quantile(wrong, cfg.wrong_quantile)) + cfg.margin)
    gate = float(np.clip(gate, cfg.min_gate, max(cfg.max_gate, cfg.min_gate)))
    # A blurred or drifted map is a thick surface: its right poses' residual sets the bound, never below the default.
    rmse = np.asarray(samples.right_rmse, float)
    max_rmse = settings.verification.fallback_max_rmse_m
    if len(rmse):
        max_rmse = max(max_rmse, float(np.quantile(rmse, cfg.rmse_quantile)) * cfg.rmse_factor)
    # A long drift's right poses are weakly constrained along it: the bound follows them, never down to what
    # a featureless corridor gives, nor above the default.
    lam = np.asarray(samples.right_lambda, float)
    min_lambda = settings.verification.fallback_min_lambda
    if len(lam):
        min_lambda = float(np.clip(np.quantile(lam, cfg.lambda_quantile) * cfg.lambda_factor, cfg.lambda_floor,
                                   min_lambda))
    slope, offset = _logistic(right, wrong, gate)
    return FitnessCalibration(round(gate, 4), round(max_rmse, 4), round(min_lambda, 4), round(slope, 4),
                              round(offset, 4), _percentiles(right), _percentiles(wrong), (len(right), len(wrong)))


def _percentiles(x: np.ndarray) -> tuple[float, ...]:
    return tuple(round(float(v), 4) for v in np.percentile(x, PERCENTILES)) if len(x) else ()


def calibrate(db: PlaceDatabase, map_points: np.ndarray, settings: Settings | None = None,
              seed: int = 0) -> FitnessCalibration:
    settings = settings or Settings()
    return fit_calibration(sample_fitness(db, map_points, settings, seed), settings)


def _logistic(right: np.ndarray, wrong: np.ndarray, gate: float) -> tuple[float, float]:
    """P(right | f) by logistic regression (Newton's method, a weak prior centred on the gate so that one
    class alone or separable samples still give a finite, monotone curve)."""
    f = np.concatenate([right, wrong])
    y = np.concatenate([np.ones(len(right)), np.zeros(len(wrong))])
    # Prior pseudo-samples a little either side of the gate keep the fit finite.
    f = np.concatenate([f, [gate - 0.05, gate + 0.05]])
    y = np.concatenate([y, [0.0, 1.0]])
    X = np.stack([f, np.ones_like(f)], axis=1)
    beta = np.array([20.0, -20.0 * gate])
    ridge = np.diag([1e-3, 1e-6])
    for _ in range(50):
        p = 1.0 / (1.0 + np.exp(-np.clip(X @ beta, -50, 50)))
        grad = X.T @ (p - y) + ridge @ beta
        H = (X * (p * (1 - p))[:, None]).T @ X + ridge
        step = np.linalg.solve(H, grad)
        beta -= step
        if np.abs(step).max() < 1e-8:
            break
    if not 1.0 <= beta[0] <= 500.0:  # more fitness never means less likely right; nor a step function
        slope = float(np.clip(beta[0], 1.0, 500.0))
        return slope, -slope * gate
    return float(beta[0]), float(beta[1])


def _view_pose(place: np.ndarray, rng: np.random.Generator, cfg: CalibrationConfig) -> np.ndarray:
    """A sensor pose near a place: moved up to view_offset_m horizontally, turned to any yaw."""
    r, a = cfg.view_offset_m * np.sqrt(rng.random()), rng.uniform(-np.pi, np.pi)
    return place @ yaw_pose(rng.uniform(-np.pi, np.pi), (r * np.cos(a), r * np.sin(a), 0.0))


def _perturbed(pose: np.ndarray, rng: np.random.Generator, cfg: CalibrationConfig) -> np.ndarray:
    d = rng.normal(0.0, 1.0, 2)
    d *= cfg.seed_error_m / max(np.linalg.norm(d), 1e-9)
    return pose @ yaw_pose(np.radians(rng.uniform(-cfg.seed_error_deg, cfg.seed_error_deg)), (d[0], d[1], 0.0))


def _hypothesis(row: int, seed: np.ndarray) -> Hypothesis:
    return Hypothesis(row=int(row), rank=0, distance=0.0, seed=seed, prescore=1.0, priority=1.0)


def _single_worker(partition):
    from dataclasses import replace

    return replace(partition, workers=1)
