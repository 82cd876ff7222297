"""Place-recognition figures from descriptors (numpy only; used by validation and the benchmark).

A query is a hit at k when one of its k nearest places in q lies within 3 m of its true position
(docs/design.md, "evaluate --json"). The yaw error is measured before any refinement, on the true nearest place
(so every variant is scored on the same pairs, independent of retrieval) and on top-1 hits.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from threedeg.geometry import invert, wrap_angle, yaw_of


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
    from threedeg.geometry import yaw_pose

    w = images.shape[-1]
    ks = rng.integers(0, w, len(images))
    rolled = np.stack([np.roll(im, int(k), axis=1) for im, k in zip(images, ks)])
    new_poses = np.stack([p @ yaw_pose(2.0 * np.pi * k / w) for p, k in zip(poses, ks)])
    return rolled, new_poses
