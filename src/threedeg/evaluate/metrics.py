"""Evaluation metrics as pure numpy functions (no engine, no I/O), so that tests can check them by hand.

Conventions (docs/design.md, "Poses"): a pose is ``T_map_sensor``; a *place* is a pose of the map trajectory.

* Recall@k: a query is a hit at k when one of its first k retrieved places lies within ``HIT_RADIUS_M``
  (3 m, the paper's positive threshold) of the query's true position. Recall@k is the fraction of
  *evaluable* queries (those with at least one map place within 3 m: the others cannot be hit by any
  method) that are hits. For k beyond the number of places a method retrieved, the first-hit rank is
  still well defined (it never improves), so recall@k simply stays flat.
* Yaw error before refinement: a candidate's yaw δθ is, by the runtime's contract, the rotation with
  ``T_place_query ≈ R_z(δθ)``, so that ``T0 = T_map_place · R_z(δθ)``. The true value for that candidate
  is therefore ``yaw(T_map_place⁻¹ · T_map_query_true)`` — the query's heading *relative to the place it was
  matched to*, not its heading in the map (they differ by the place's own heading). The error is the
  difference wrapped into [−180°, 180°), so 179° vs −179° is 2°, not 358°.
* Pose error after refinement: translation ‖t_est − t_true‖ and the geodesic rotation angle
  ∠(R_estᵀ R_true) ∈ [0°, 180°].
* Success: the result was accepted and its error is under 0.5 m and 5° (docs/design.md, "The pipeline"). A
  false accept is an accepted result that is not a success.

The last section scores descriptors alone (no registration), for the training's validation and
benchmarks/bench_learning.py: recall@k in q and the yaw error on the true nearest place (every variant scored
on the same pairs, independent of retrieval) and on top-1 hits, and the classifier on integer labels.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from threedeg.geometry import invert, wrap_angle, yaw_of, yaw_of_rotation, yaw_pose
from threedeg.labels import CLASSES

HIT_RADIUS_M = 3.0
SUCCESS_TRANSLATION_M = 0.5
SUCCESS_ROTATION_DEG = 5.0
RECALL_KS = tuple(range(1, 26))


# ----------------------------------------------------------------------------------------- retrieval
def first_hit_rank(candidate_places: np.ndarray, place_positions: np.ndarray, true_position: np.ndarray,
                   radius_m: float = HIT_RADIUS_M) -> float:
    """1-based rank of the first retrieved place within ``radius_m`` of the truth; ``inf`` when none is."""
    places = np.asarray(candidate_places, dtype=np.int64).reshape(-1)
    if places.size == 0:
        return float("inf")
    known = places >= 0  # a candidate with no place (−1) is never a hit
    d = np.full(places.size, np.inf)
    d[known] = np.linalg.norm(np.asarray(place_positions)[places[known], :3] - np.asarray(true_position)[:3],
                              axis=1)
    hits = np.nonzero(d <= radius_m)[0]
    return float(hits[0] + 1) if hits.size else float("inf")


def evaluable_queries(place_positions: np.ndarray, true_positions: np.ndarray,
                      radius_m: float = HIT_RADIUS_M) -> np.ndarray:
    """Mask of queries that have at least one map place within ``radius_m`` (only those can be hits)."""
    true_positions = np.asarray(true_positions, dtype=float).reshape(-1, 3)
    places = np.asarray(place_positions, dtype=float).reshape(-1, 3)
    places = places[np.isfinite(places).all(axis=1)]  # ids a database skipped are NaN rows
    if len(true_positions) == 0 or len(places) == 0:
        return np.zeros(len(true_positions), dtype=bool)
    d, _ = cKDTree(places).query(true_positions, k=1)
    return d <= radius_m


def recall_at_k(ranks: np.ndarray, ks=RECALL_KS) -> dict[int, float]:
    """Fraction of queries whose first-hit rank is ≤ k, for each k. ``ranks`` holds ``inf`` for misses."""
    ranks = np.asarray(ranks, dtype=float).reshape(-1)
    if ranks.size == 0:
        return {int(k): float("nan") for k in ks}
    return {int(k): float(np.mean(ranks <= k)) for k in ks}


# ----------------------------------------------------------------------------------------- yaw
def wrap_deg(a):
    """Wrap degrees into [−180, 180)."""
    return (np.asarray(a, dtype=float) + 180.0) % 360.0 - 180.0


def true_relative_yaw(T_map_place: np.ndarray, T_map_query: np.ndarray) -> np.ndarray:
    """True δθ (radians) of a query relative to a place: yaw of T_map_place⁻¹ · T_map_query.

    Only rotations matter: yaw(R_placeᵀ R_query). Accepts single poses (4, 4) or stacks (N, 4, 4).
    """
    Rp = np.asarray(T_map_place, dtype=float)[..., :3, :3]
    Rq = np.asarray(T_map_query, dtype=float)[..., :3, :3]
    return yaw_of_rotation(np.swapaxes(Rp, -1, -2) @ Rq)


def yaw_error_deg(estimated_rad, true_rad) -> np.ndarray:
    """Absolute wrapped yaw error in degrees, in [0, 180]."""
    return np.abs(wrap_deg(np.degrees(np.asarray(estimated_rad, float) - np.asarray(true_rad, float))))


def mean_std(values) -> tuple[float, float]:
    """(mean, population std) of finite values; NaN when there are none."""
    v = np.asarray(values, dtype=float).reshape(-1)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std())


# ----------------------------------------------------------------------------------------- pose
# translation_error and rotation_error_deg (single poses or stacks) are threedeg.geometry's.


def is_success(translation_err_m, rotation_err_deg, accepted=True) -> np.ndarray:
    """Accepted and within 0.5 m and 5° (NaN errors, i.e. no pose, are failures)."""
    t = np.asarray(translation_err_m, float)
    r = np.asarray(rotation_err_deg, float)
    with np.errstate(invalid="ignore"):
        ok = (t < SUCCESS_TRANSLATION_M) & (r < SUCCESS_ROTATION_DEG)
    return ok & np.asarray(accepted, dtype=bool)


def false_accept_rate(accepted, success) -> float:
    """Share of accepted results that are wrong (NaN when nothing was accepted)."""
    accepted = np.asarray(accepted, dtype=bool)
    success = np.asarray(success, dtype=bool)
    n = int(accepted.sum())
    return float(np.sum(accepted & ~success) / n) if n else float("nan")


# ----------------------------------------------------------------------------------------- classifier
def confusion_matrix(true_labels, predicted_labels, classes=CLASSES) -> np.ndarray:
    """Counts, rows = true class, columns = predicted class, in the order of ``classes``."""
    index = {c: i for i, c in enumerate(classes)}
    M = np.zeros((len(classes), len(classes)), dtype=np.int64)
    for t, p in zip(true_labels, predicted_labels):
        if t in index and p in index:
            M[index[t], index[p]] += 1
    return M


def per_class_recall(confusion: np.ndarray, classes=CLASSES) -> dict[str, float]:
    """Recall of each class (diagonal / row sum; NaN for a class with no true sample) and their mean."""
    confusion = np.asarray(confusion, dtype=float)
    rows = confusion.sum(axis=1)
    out = {}
    for i, c in enumerate(classes):
        out[c] = float(confusion[i, i] / rows[i]) if rows[i] > 0 else float("nan")
    present = [v for v in out.values() if np.isfinite(v)]
    out["mean"] = float(np.mean(present)) if present else float("nan")
    return out


# ----------------------------------------------------------------------------------------- timing
def latency_summary(times_ms) -> dict[str, float]:
    """Median and 95th percentile (linear interpolation, numpy's default) of per-query latencies."""
    t = np.asarray(times_ms, dtype=float).reshape(-1)
    t = t[np.isfinite(t)]
    if t.size == 0:
        return {"median": float("nan"), "p95": float("nan")}
    return {"median": float(np.median(t)), "p95": float(np.percentile(t, 95))}


# ----------------------------------------------------------------------------------------- descriptors alone
def recall_and_yaw(place_q: np.ndarray, place_w: np.ndarray, place_poses: np.ndarray,
                   query_q: np.ndarray, query_w: np.ndarray, query_poses: np.ndarray,
                   yaw_fn: Callable[[np.ndarray, np.ndarray], np.ndarray], ks=(1, 5, 25),
                   radius_m: float = 3.0) -> dict:
    """recall@k, and yaw MAE/STD in degrees. yaw_fn(w_query, w_places (K, ...)) → δθ (K,)."""
    place_xyz = place_poses[:, :3, 3]
    d_true, nearest = cKDTree(place_xyz).query(query_poses[:, :3, 3])
    valid = d_true <= radius_m
    kmax = min(max(ks), len(place_q))
    sim = query_q @ place_q.T
    top = np.argsort(-sim, axis=1)[:, :kmax]
    hit = np.linalg.norm(place_xyz[top] - query_poses[:, None, :3, 3], axis=2) <= radius_m
    out = {"queries": int(valid.sum()), "places": len(place_q)}
    out["recall_at_k"] = {str(k): float(np.mean(np.any(hit[valid, :k], axis=1))) if valid.any() else 0.0
                          for k in ks}
    err_true, err_top1 = [], []
    for i in np.nonzero(valid)[0]:
        for place, store in ((nearest[i], err_true), (top[i, 0], err_top1)):
            if store is err_top1 and not hit[i, 0]:
                continue
            truth = yaw_of(invert(place_poses[place]) @ query_poses[i])
            est = float(yaw_fn(query_w[i], place_w[place][None])[0])
            store.append(abs(float(wrap_angle(est - truth))))
    out.update(yaw_error_stats(err_true))
    out.update(yaw_error_stats(err_top1, "top1_", flips=False))
    return out


def yaw_error_stats(errors_rad, prefix: str = "", flips: bool = True) -> dict:
    """MAE, STD and median in degrees of absolute yaw errors; with `flips`, the share of half turns (> 90°)
    and the MAE without them — where the mean comes from: a symmetric drift seen from its other end costs ~180°."""
    e = np.degrees(np.asarray(errors_rad, dtype=float)) if len(errors_rad) else np.array([np.nan])
    out = {f"{prefix}yaw_mae_deg": float(np.mean(e)), f"{prefix}yaw_std_deg": float(np.std(e)),
           f"{prefix}yaw_median_deg": float(np.median(e))}
    if flips:
        out[f"{prefix}yaw_flip_share"] = float(np.mean(e > 90.0)) if len(errors_rad) else float("nan")
        out[f"{prefix}yaw_mae_unflipped_deg"] = float(np.mean(e[e <= 90.0])) if np.any(e <= 90.0) else float("nan")
    return out


def consensus_yaw_errors(place_w: np.ndarray, place_poses: np.ndarray, query_w: np.ndarray,
                         query_poses: np.ndarray, sigma_m: float, radius_m: float = 3.0) -> dict:
    """yaw_error_stats (prefix ``consensus_``) of the correlation yaw on the true nearest place with its
    neighbours' consensus (threedeg.model.yaw.consensus_correlation, as the engine computes it); 3deg-eq."""
    from threedeg.model.yaw import (
        consensus_correlation,
        place_neighbours,
        spectra,
        to_map_frame,
        yaw_from_correlation,
    )

    d_true, nearest = cKDTree(place_poses[:, :3, 3]).query(query_poses[:, :3, 3])
    neighbours = place_neighbours(place_poses, sigma_m)
    f_map = to_map_frame(spectra(place_w), neighbours.heading)
    errs = []
    for i in np.nonzero(d_true <= radius_m)[0]:
        p = int(nearest[i])
        est = yaw_from_correlation(consensus_correlation(spectra(query_w[i]), f_map, neighbours, np.array([p]),
                                                         place_w.shape[-1]))
        truth = yaw_of(invert(place_poses[p]) @ query_poses[i])
        errs.append(abs(float(wrap_angle(est.yaw_rad[0] - truth))))
    return yaw_error_stats(errs, "consensus_")


def classifier_recall(probs: np.ndarray | None, labels: np.ndarray, n_classes: int = 3) -> dict:
    """Macro recall (mean over classes present of the share of that class predicted right) and accuracy."""
    if probs is None:
        return {"classifier_recall": None, "classifier_accuracy": None}
    ok = labels >= 0
    pred = np.argmax(probs[ok], axis=1)
    lab = labels[ok]
    per = {int(c): float(np.mean(pred[lab == c] == c)) for c in range(n_classes) if np.any(lab == c)}
    return {"classifier_recall": float(np.mean(list(per.values()))) if per else None,
            "classifier_accuracy": float(np.mean(pred == lab)) if len(lab) else None,
            "classifier_recall_per_class": per}


def confusion(pred: np.ndarray, labels: np.ndarray, n_classes: int = 3) -> np.ndarray:
    """(n, n) counts, rows the true class, columns the predicted one; unknown labels (−1) left out."""
    ok = labels >= 0
    m = np.zeros((n_classes, n_classes), np.int64)
    np.add.at(m, (labels[ok], pred[ok]), 1)
    return m


def roll_queries(images: np.ndarray, poses: np.ndarray, rng: np.random.Generator):
    """Random yaw per query as a column roll; returns (images, poses) with the poses turned to match.

    Rolling by k turns the cloud by α = −2πk/W, so the sensor pose becomes T · R_z(2πk/W).
    """
    w = images.shape[-1]
    ks = rng.integers(0, w, len(images))
    rolled = np.stack([np.roll(im, int(k), axis=1) for im, k in zip(images, ks)])
    new_poses = np.stack([p @ yaw_pose(2.0 * np.pi * k / w) for p, k in zip(poses, ks)])
    return rolled, new_poses
