"""Maps made the way other tools make them (voxel centroids; a drifting, blurred SLAM run): a database built the way
build-db builds it locates scans taken metres off the map's trajectory, and gives no wrong pose."""

from __future__ import annotations

import numpy as np
import pytest

from threedeg.geometry import pose_error

SPACING_M = 6.0  # places this far apart: a scan between two of them is ~3 m from either
OFF_M = 2.5


@pytest.fixture(scope="module", params=["voxel-centroid", "slam"])
def styled(request, tmp_path_factory):
    from threedeg.config import Settings
    from threedeg.io.sequence import Sequence
    from threedeg.pipeline import build_database
    from threedeg.sim import simulate_sequence

    root = tmp_path_factory.mktemp(request.param)
    seq = Sequence.open(simulate_sequence("tiny-tunnel", root / "seq", seed=3, queries=30,
                                          map_style=request.param, query_offset_m=3.0),
                        need_map=True, need_poses=True)
    settings = Settings().replace(build={"spacing_m": SPACING_M})
    return seq, build_database(seq.map.xyz, seq.map_trajectory, None, lidar=seq.lidar, settings=settings), settings


def test_scans_metres_off_the_trajectory_are_located(styled):
    from threedeg.relocalize import Relocalizer

    seq, db, settings = styled
    reloc = Relocalizer(db, settings)
    far = [i for i in range(len(seq))
           if np.linalg.norm(db.poses[:, :3, 3] - seq.scan_poses.poses[i][:3, 3], axis=1).min() >= OFF_M]
    assert len(far) >= 3, "the world should hold scans that far off the places"
    located = 0
    for i in far:
        res = reloc.locate(seq.scan(i).xyz)
        if not res.success:
            continue
        dt, dr = pose_error(res.pose, seq.scan_poses.poses[i])
        assert dt < 0.2 and dr < 2.0, f"scan {i}: a wrong pose, {dt:.2f} m / {dr:.1f}°"
        located += 1
    assert located >= 1, f"none of {len(far)} scans {OFF_M} m or more off the trajectory was located"


def test_the_calibration_follows_the_map(styled):
    """A blurred SLAM map is a thick surface: its residual bound is above the default, a voxel map's need not be."""
    seq, db, _ = styled
    cal = db.calibration
    assert cal.samples[0] >= 5 and 0.6 <= cal.gate <= 0.95
    assert cal.right[2] > cal.gate > cal.wrong[-1]
    if seq.meta["map"].get("style", {}).get("name") == "slam":
        assert cal.max_rmse_m > 0.05
