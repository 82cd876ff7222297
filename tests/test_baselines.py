"""Baselines behind the common interface, on a simulated T-junction, through the engine's refinement."""

import sys

import numpy as np
import pytest

from threedeg.evaluate import metrics as M
from threedeg.evaluate.baselines import (
    NOT_APPLICABLE,
    Candidate,
    FpfhRansacMethod,
    KissMatcherMethod,
    MethodUnavailable,
    ScanContextMethod,
)
from threedeg.evaluate.runner import CandidateRefiner, iter_queries, run_method
from threedeg.evaluate.summary import summarize
from threedeg.geometry import pose_error, rotation_error_deg, transform_points, translation_error, yaw_pose
from threedeg.io.sequence import Sequence


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from threedeg.sim import simulate_sequence

    folder = simulate_sequence("t-junction", tmp_path_factory.mktemp("tj") / "seq", seed=0, queries=6)
    seq = Sequence.open(folder, need_map=True)
    return folder, seq.map.xyz, seq.map_trajectory, seq.lidar


@pytest.fixture(scope="module")
def scan_context(world):
    _, pts, traj, lidar = world
    method = ScanContextMethod(lidar)
    method.set_map(pts, traj)
    return method


@pytest.fixture(scope="module")
def refiner(world):
    return CandidateRefiner(world[1])


def test_scan_context_finds_a_submap_turned_by_a_random_yaw(world, scan_context, refiner):
    _, _, traj, _ = world
    rng = np.random.default_rng(0)
    assert len(scan_context.index) == len(traj)
    from threedeg.partition import MapPartitioner

    part = MapPartitioner(world[1], world[3], scan_context.partition_config)
    for place in (5, len(traj) // 2, len(traj) - 5):
        yaw = rng.uniform(-np.pi, np.pi)
        # a "scan" at the place, turned: p_place = R_z(yaw) p_query
        query = transform_points(np.linalg.inv(yaw_pose(yaw)), part.submap(traj.poses[place]))
        cands = scan_context.query(query, k=5)
        assert cands[0].place == place
        assert M.yaw_error_deg(cands[0].yaw_rad, yaw) <= 3.0 + 1e-6  # half a 6° sector
        truth = traj.poses[place] @ yaw_pose(yaw)
        assert np.allclose(cands[0].initial_pose[:3, 3], truth[:3, 3])
        accepted, pose, _ = refiner(query, cands)
        assert accepted
        assert translation_error(pose, truth) < 0.2 and rotation_error_deg(pose, truth) < 2.0


def test_refiner_with_an_oracle_candidate_localizes_simulated_scans(world, refiner):
    folder, _, traj, _ = world
    place_pos = traj.positions
    for q in list(iter_queries([folder]))[:3]:
        place = int(np.argmin(np.linalg.norm(place_pos - q.true_pose[:3, 3], axis=1)))
        yaw = float(M.true_relative_yaw(traj.poses[place], q.true_pose))
        cand = Candidate(place, yaw, traj.poses[place] @ yaw_pose(yaw), 0.0)
        accepted, pose, _ = refiner(q.points, [cand])
        assert accepted
        assert M.is_success(*pose_error(pose, q.true_pose))


def test_run_method_records_and_summary(world, scan_context, refiner):
    folder, _, traj, _ = world
    queries = list(iter_queries([folder]))
    run = run_method(scan_context, queries, 5, refiner)
    assert len(run.records) == len(queries) and run.usage.wall_s > 0
    s = summarize(run.records, traj.poses, run.usage)
    assert s["queries"] == len(queries) and s["retrieved_k"] == min(25, len(traj))
    assert 0.0 <= s["recall_at_k"]["5"] <= 1.0 and s["timing_ms"]["median"] > 0
    # a method that returns nothing is simply not localized
    class Nothing:
        name = "nothing"

        def query(self, points, k):
            return []

    empty = summarize(run_method(Nothing(), queries[:2], 5, refiner).records, traj.poses)
    assert empty["success_rate"] == 0.0 and empty["recall_at_k"]["1"] in (0.0, None)


def test_missing_optional_libraries_are_reported_as_na(monkeypatch):
    monkeypatch.setitem(sys.modules, "open3d", None)  # import open3d → ImportError
    monkeypatch.setitem(sys.modules, "kiss_matcher", None)
    with pytest.raises(MethodUnavailable, match="Open3D"):
        FpfhRansacMethod()
    with pytest.raises(MethodUnavailable, match="kiss-matcher"):
        KissMatcherMethod()
    assert all("initial" in reason for reason in NOT_APPLICABLE.values())
