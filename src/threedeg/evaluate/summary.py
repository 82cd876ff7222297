"""Per-query records → the figures of ``threedeg evaluate`` (docs/design.md, "evaluate --json", plus extras).

Which queries each figure uses (so that a figure never silently mixes populations):

* recall@k: queries with ground truth that have a map place within 3 m (``recall_queries``).
* yaw error (before refinement): for each query, the best-ranked candidate that is a hit (within 3 m),
  its yaw against the true relative yaw ``yaw(T_map_place⁻¹ · T_map_query)``; the yaw of a wrong place
  means nothing. ``yaw_std_deg`` is the spread of the same absolute errors.
* translation / rotation error (after refinement): accepted results with ground truth — what a user
  would act on. ``success_rate`` is over all queries with ground truth (a query left unlocalized fails).
* false-accept rate: accepted results that are not successes, over accepted results.
* classifier recall and confusion matrix: queries with a label and a classifier output.
* latency, CPU, memory: every query (no ground truth needed).
"""

from __future__ import annotations

import math

import numpy as np

from threedeg.evaluate import metrics as M
from threedeg.geometry import rotation_error_deg, translation_error

JSON_RECALL_KS = ("1", "5", "10", "25")


def _clean(x):
    """NaN/inf → None, numpy scalars → Python, recursively (strict JSON)."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def per_query_errors(records, place_poses: np.ndarray) -> dict[str, np.ndarray]:
    """Arrays over records: rank of the first hit, yaw error of that candidate, pose errors, flags."""
    place_poses = np.asarray(place_poses, float)
    place_pos = place_poses[:, :3, 3]
    n = len(records)
    out = {k: np.full(n, np.nan) for k in ("rank", "yaw_err_deg", "t_err_m", "r_err_deg")}
    out["has_gt"] = np.array([r.true_pose is not None for r in records], dtype=bool)
    out["accepted"] = np.array([bool(r.accepted) for r in records], dtype=bool)
    for i, r in enumerate(records):
        if r.true_pose is None:
            continue
        rank = M.first_hit_rank(r.candidate_places, place_pos, r.true_pose[:3, 3])
        out["rank"][i] = rank
        if math.isfinite(rank):
            j = int(rank) - 1
            true_yaw = M.true_relative_yaw(place_poses[r.candidate_places[j]], r.true_pose)
            out["yaw_err_deg"][i] = M.yaw_error_deg(r.candidate_yaw_rad[j], true_yaw)
        if r.pose is not None:
            out["t_err_m"][i] = translation_error(r.pose, r.true_pose)
            out["r_err_deg"][i] = rotation_error_deg(r.pose, r.true_pose)
    gt = out["has_gt"]
    out["evaluable"] = np.zeros(n, dtype=bool)
    if gt.any():
        out["evaluable"][gt] = M.evaluable_queries(place_pos, np.stack([records[i].true_pose[:3, 3]
                                                                        for i in np.nonzero(gt)[0]]))
    out["success"] = M.is_success(out["t_err_m"], out["r_err_deg"], out["accepted"]) & gt
    return out


def summarize(records, place_poses: np.ndarray, usage=None, ks=M.RECALL_KS) -> dict:
    """The figures of one method on one set of queries, as a JSON-ready dict (NaN → null)."""
    e = per_query_errors(records, place_poses)
    gt, acc = e["has_gt"], e["accepted"]
    n, n_gt = len(records), int(gt.sum())
    skipped = []
    if n_gt < n:
        skipped.append(f"{n - n_gt} of {n} queries have no ground truth: recall, yaw and pose errors and "
                       "success use the other " + str(n_gt))
    ranks = e["rank"][e["evaluable"]]
    if n_gt and not len(ranks):
        skipped.append("no query lies within 3 m of a map place: recall@k not computed")
    if n_gt > len(ranks) > 0:
        skipped.append(f"{n_gt - len(ranks)} queries with ground truth have no map place within 3 m: "
                       "left out of recall@k")
    recall = M.recall_at_k(ranks, ks)
    yaw_mae, yaw_std = M.mean_std(e["yaw_err_deg"])
    acc_gt = acc & gt
    t_mean, t_std = M.mean_std(e["t_err_m"][acc_gt])
    r_mean, r_std = M.mean_std(e["r_err_deg"][acc_gt])
    t_fin = e["t_err_m"][acc_gt]
    t_fin = t_fin[np.isfinite(t_fin)]

    labelled = [(r.label, r.predicted_class) for r in records if r.label is not None and r.predicted_class]
    if labelled:
        confusion = M.confusion_matrix(*zip(*labelled))
        cls_recall = M.per_class_recall(confusion)
    else:
        confusion, cls_recall = None, None
        if any(r.label is not None for r in records):
            skipped.append("the model has no classifier output: classifier recall not computed")
        else:
            skipped.append("no labels.csv: classifier recall not computed")

    out = {
        "queries": n,
        "queries_with_ground_truth": n_gt,
        "recall_queries": len(ranks),
        "recall_at_k": {k: recall.get(int(k), float("nan")) for k in JSON_RECALL_KS},
        "recall_curve": {str(k): v for k, v in recall.items()},
        "retrieved_k": int(max((len(r.candidate_places) for r in records), default=0)),
        "yaw_mae_deg": yaw_mae,
        "yaw_std_deg": yaw_std,
        "yaw_queries": int(np.isfinite(e["yaw_err_deg"]).sum()),
        "translation_error_mean_m": t_mean,
        "translation_error_std_m": t_std,
        "translation_error_median_m": float(np.median(t_fin)) if t_fin.size else float("nan"),
        "rotation_error_mean_deg": r_mean,
        "rotation_error_std_deg": r_std,
        "success_rate": float(e["success"][gt].mean()) if n_gt else float("nan"),
        "accepted_rate": float(acc.mean()) if n else float("nan"),
        "false_accept_rate": M.false_accept_rate(acc[gt], e["success"][gt]) if n_gt else float("nan"),
        "classifier_recall": cls_recall,
        "confusion_matrix": None if confusion is None else {"classes": list(M.CLASSES),
                                                            "counts": confusion.tolist()},
        "timing_ms": M.latency_summary([r.time_ms for r in records]),
        "cpu_ms_per_query": M.latency_summary([r.cpu_ms for r in records]),
        "cpu_percent": None if usage is None else usage.cpu_percent,
        "peak_rss_mib": None if usage is None else usage.peak_rss_mib,
        "skipped": skipped,
    }
    return _clean(out)
