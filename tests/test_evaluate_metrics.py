"""Metrics against hand-computed values (threedeg.evaluate.metrics / summary)."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from threedeg.evaluate import metrics as M
from threedeg.evaluate.runner import QueryRecord
from threedeg.evaluate.summary import summarize
from threedeg.geometry import make_pose, pose_error, rotation_error_deg, translation_error, yaw_pose

# Five places on a line, 10 m apart.
PLACES = np.stack([yaw_pose(0.0, (10.0 * i, 0.0, 0.0)) for i in range(5)])
PLACE_POS = PLACES[:, :3, 3]


def test_first_hit_rank_and_recall_by_hand():
    truth = np.array([20.5, 1.0, 0.0])  # 1.1 m from place 2, 9.6 m from place 3
    assert M.first_hit_rank([2, 0], PLACE_POS, truth) == 1
    assert M.first_hit_rank([0, 4, 2], PLACE_POS, truth) == 3
    assert M.first_hit_rank([0, 4], PLACE_POS, truth) == math.inf
    assert M.first_hit_rank([], PLACE_POS, truth) == math.inf
    assert M.first_hit_rank([-1, 2], PLACE_POS, truth) == 2  # a candidate without a place never hits
    # exactly 3 m counts as a hit, 3.01 m does not
    assert M.first_hit_rank([1], PLACE_POS, np.array([13.0, 0, 0])) == 1
    assert M.first_hit_rank([1], PLACE_POS, np.array([13.01, 0, 0])) == math.inf
    # ranks 1, 3, 7, miss → recall@1 = 1/4, @3 = 2/4, @5 = 2/4, @7..25 = 3/4
    r = M.recall_at_k([1, 3, 7, math.inf])
    assert r[1] == 0.25 and r[2] == 0.25 and r[3] == 0.5 and r[5] == 0.5 and r[7] == 0.75 and r[25] == 0.75
    assert list(r) == list(range(1, 26))
    # places a database skipped (NaN rows) are never hits and do not break the evaluable test
    gappy = PLACE_POS.copy()
    gappy[1] = np.nan
    assert M.first_hit_rank([1, 2], gappy, truth) == 2
    assert M.evaluable_queries(gappy, [truth, [10.0, 0, 0], [500.0, 0, 0]]).tolist() == [True, False, False]


def test_yaw_wraps_at_180():
    assert M.yaw_error_deg(np.radians(179.0), np.radians(-179.0)) == pytest.approx(2.0)
    assert M.yaw_error_deg(np.radians(-170.0), np.radians(170.0)) == pytest.approx(20.0)
    assert M.yaw_error_deg(np.radians(90.0), np.radians(-90.0)) == pytest.approx(180.0)
    assert M.yaw_error_deg(np.radians(370.0), np.radians(5.0)) == pytest.approx(5.0)
    assert M.wrap_deg(180.0) == pytest.approx(-180.0)


def test_true_relative_yaw_is_relative_to_the_place():
    # Place heading 170°, query heading −170°: the query is turned +20° relative to the place
    # (T_place_query = R_z(20°)); its map yaw (−170°) is not the answer.
    place = yaw_pose(np.radians(170.0), (0, 0, 0))
    query = yaw_pose(np.radians(-170.0), (1.0, 0.5, 0))
    assert np.degrees(M.true_relative_yaw(place, query)) == pytest.approx(20.0)
    # T0 = T_map_place · R_z(δθ) reproduces the query's rotation
    T0 = place @ yaw_pose(M.true_relative_yaw(place, query))
    assert np.allclose(T0[:3, :3], query[:3, :3])


def test_rotation_geodesic_and_translation_error():
    T_true = make_pose(Rotation.from_euler("xyz", [10, -20, 30], degrees=True), (1, 2, 3))
    delta = Rotation.from_rotvec(np.radians(7.0) * np.array([1.0, 2.0, 2.0]) / 3.0)  # 7° about a tilted axis
    T_est = make_pose(Rotation.from_matrix(T_true[:3, :3]) * delta, (1.3, 2.4, 3.0))
    assert rotation_error_deg(T_est, T_true) == pytest.approx(7.0, abs=1e-9)
    assert translation_error(T_est, T_true) == pytest.approx(0.5)
    assert pose_error(T_est, T_true) == (translation_error(T_est, T_true), rotation_error_deg(T_est, T_true))
    # geodesic, so 190° about z is 170°
    assert rotation_error_deg(yaw_pose(np.radians(190.0)), np.eye(4)) == pytest.approx(170.0)
    stack = rotation_error_deg(np.stack([T_est, T_true]), np.stack([T_true, T_true]))
    assert stack.shape == (2,) and stack[1] == pytest.approx(0.0, abs=1e-6)
    assert translation_error(np.stack([T_est, T_true]), np.stack([T_true, T_true])).tolist() == pytest.approx([0.5, 0])


def test_success_false_accept_confusion_latency():
    ok = M.is_success([0.1, 0.49, 0.6, 0.1, np.nan], [1.0, 4.9, 1.0, 6.0, np.nan], [True, True, True, True, False])
    assert ok.tolist() == [True, True, False, False, False]
    assert M.false_accept_rate([True, True, True, True, False], ok) == pytest.approx(0.5)
    assert math.isnan(M.false_accept_rate([False], [False]))
    C = M.confusion_matrix(["straight", "straight", "junction", "turn", "turn", "turn"],
                           ["straight", "junction", "junction", "turn", "straight", "turn"])
    assert C.tolist() == [[1, 1, 0], [0, 1, 0], [1, 0, 2]]
    rec = M.per_class_recall(C)
    assert rec["straight"] == 0.5 and rec["junction"] == 1.0 and rec["turn"] == pytest.approx(2 / 3)
    assert rec["mean"] == pytest.approx((0.5 + 1.0 + 2 / 3) / 3)
    lat = M.latency_summary([10, 20, 30, 40, 50])
    assert lat["median"] == 30 and lat["p95"] == pytest.approx(48.0)


def _record(scan, true_pose, places, yaws_deg, accepted, pose, label=None, pred=None, t=10.0):
    return QueryRecord(scan, true_pose, label, np.array(places), np.radians(np.array(yaws_deg, float)),
                       accepted, pose, pred, t, t)


def test_summary_by_hand():
    q0 = yaw_pose(np.radians(-179.0), (10.5, 0, 0))  # near place 1 (heading 0): true δθ = −179°
    q1 = yaw_pose(np.radians(30.0), (31.0, 0, 0))  # near place 3: true δθ = 30°
    q2 = yaw_pose(0.0, (40.0, 0.0, 0))  # near place 4
    recs = [
        _record(0, q0, [1, 2], [179.0, 0.0], True, q0 @ yaw_pose(np.radians(1.0), (0.1, 0, 0)),
                "straight", "straight", 10),  # rank 1, yaw err 2°, success
        _record(1, q1, [0, 3], [0.0, 40.0], True, yaw_pose(0.0, (0, 0, 0)), "turn", "junction", 20),
        # rank 2, yaw err 10°, accepted but 31 m off: a false accept
        _record(2, q2, [0, 1], [0.0, 0.0], False, None, "junction", "junction", 30),  # miss, not accepted
        _record(3, None, [2], [0.0], True, yaw_pose(0.0, (20, 0, 0)), None, None, 40),  # no ground truth
    ]
    s = summarize(recs, PLACES)
    assert s["queries"] == 4 and s["queries_with_ground_truth"] == 3 and s["recall_queries"] == 3
    assert s["recall_at_k"] == {"1": pytest.approx(1 / 3), "5": pytest.approx(2 / 3),
                                "10": pytest.approx(2 / 3), "25": pytest.approx(2 / 3)}
    assert s["yaw_mae_deg"] == pytest.approx(6.0) and s["yaw_std_deg"] == pytest.approx(4.0)
    assert s["success_rate"] == pytest.approx(1 / 3)
    assert s["false_accept_rate"] == pytest.approx(0.5)
    assert s["translation_error_mean_m"] == pytest.approx((0.1 + 31.0) / 2)
    assert s["classifier_recall"]["junction"] == 1.0 and s["classifier_recall"]["turn"] == 0.0
    assert s["timing_ms"]["median"] == pytest.approx(25.0)
    assert any("no ground truth" in line for line in s["skipped"])
