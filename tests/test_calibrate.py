"""The verification calibrated per map: build-db measures right and wrong fits, stores a gate and a confidence curve."""

from __future__ import annotations

import json

import numpy as np
import pytest

from threedeg.calibrate import FitnessSamples, corrupt_view, fit_calibration
from threedeg.config import CalibrationConfig, Settings
from threedeg.refine import FitnessCalibration


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    from threedeg.io.sequence import Sequence
    from threedeg.pipeline import build_database
    from threedeg.sim import simulate_sequence

    root = tmp_path_factory.mktemp("calibrated")
    seq = Sequence.open(simulate_sequence("tiny-tunnel", root / "seq", seed=5, queries=3), need_map=True,
                        need_poses=True)
    db = build_database(seq.map.xyz, seq.map_trajectory, None, lidar=seq.lidar)
    db.save(root / "db")
    return root, seq, db


def test_the_gate_separates_this_maps_right_and_wrong_fits(calibrated):
    _, _, db = calibrated
    cal, cfg = db.calibration, CalibrationConfig()
    right_n, wrong_n = cal.samples
    assert right_n >= cfg.min_samples and wrong_n > 0
    assert cfg.min_gate <= cal.gate <= cfg.max_gate
    assert cal.right[2] > cal.gate  # most right poses pass (median above the gate)…
    assert cal.wrong[-1] < cal.gate  # …and the wrong ones' 95th percentile does not
    assert cal.p_right(cal.right[2]) > 0.9 and cal.p_right(cal.wrong[2]) < 0.1


def test_calibration_round_trips_and_is_used(calibrated):
    from threedeg.database import PlaceDatabase
    from threedeg.relocalize import Relocalizer

    root, _, db = calibrated
    loaded = PlaceDatabase.load(root / "db")
    assert loaded.calibration == db.calibration
    reloc = Relocalizer(loaded)
    assert reloc.verification.min_fitness == db.calibration.gate
    assert reloc.verification.max_rmse_m == db.calibration.max_rmse_m
    assert reloc.verification.min_lambda == db.calibration.min_lambda
    # a gate in the settings wins over the map's
    strict = Settings().replace(verification={"min_fitness": 0.99})
    assert Relocalizer(loaded, strict).verification.min_fitness == 0.99


def test_a_located_scan_reports_a_calibrated_confidence(calibrated, tmp_path, capsys):
    from threedeg.io import write_points
    from threedeg.refine import relative_pose_error
    from threedeg.relocalize import cmd_locate

    root, seq, db = calibrated
    write_points(tmp_path / "scan.pcd", seq.scan(1))
    code = cmd_locate(tmp_path / "scan.pcd", root / "db", json_out=True)
    out = json.loads(capsys.readouterr().out)
    assert code == 0, out["reason"]
    dt, dr = relative_pose_error(np.array(out["pose"]), seq.scan_poses.poses[1])
    assert dt < 0.2 and dr < 2.0
    assert 0.5 < out["confidence"] <= 1.0
    assert out["margin"] > 0 and out["fitness"] >= db.calibration.gate


@pytest.mark.parametrize("edit, message", [
    (lambda h: h.update(format_version=1), "rebuild"),
    (lambda h: h.update(calibration=None), "rebuild"),
    (lambda h: h.update(calibration={"gate": 2.0}), "calibration"),
    (lambda h: h["calibration"].update(gate=float("nan")), "calibration"),
    (lambda h: h["calibration"].update(samples=[3]), "calibration"),
    (lambda h: h["calibration"].update(max_rmse_m=-1), "calibration"),
    (lambda h: h["calibration"].pop("max_rmse_m"), "calibration"),
    (lambda h: h["calibration"].update(min_lambda=0.5), "calibration"),
    (lambda h: h["calibration"]["right"].__setitem__(2, -90.5), "calibration"),
])
def test_an_uncalibrated_or_tampered_calibration_is_refused(calibrated, tmp_path, edit, message):
    import shutil

    from typer.testing import CliRunner

    from threedeg.cli import app

    root, _, _ = calibrated
    db = shutil.copytree(root / "db", tmp_path / "db")
    header = json.loads((db / "database.json").read_text())
    edit(header)
    (db / "database.json").write_text(json.dumps(header))
    r = CliRunner().invoke(app, ["locate", "--db", str(db), str(root / "seq" / "scans" / "000000.pcd")])
    assert r.exit_code == 2 and isinstance(r.exception, SystemExit), r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], lines


def test_fit_puts_the_gate_above_the_wrong_fits_within_bounds():
    rng = np.random.default_rng(0)
    settings = Settings()
    cfg = settings.calibration
    right, wrong = rng.uniform(0.85, 0.95, 60).tolist(), rng.uniform(0.2, 0.7, 120).tolist()
    rmse = rng.uniform(0.03, 0.06, 60).tolist()
    cal = fit_calibration(FitnessSamples(right, wrong, rmse), settings)
    by_wrong = np.quantile(wrong, cfg.wrong_quantile) + cfg.margin
    by_right = np.quantile(right, cfg.right_quantile) - cfg.right_margin
    assert by_right > by_wrong and cal.gate == pytest.approx(by_right, abs=1e-3)
    assert cal.max_rmse_m == pytest.approx(np.quantile(rmse, cfg.rmse_quantile) * cfg.rmse_factor, abs=1e-3)
    # where wrong poses fit nearly as well as right ones, the wrong side sets the gate
    close = fit_calibration(FitnessSamples(right, (np.array(wrong) + 0.15).tolist(), rmse), settings)
    assert close.gate == pytest.approx(by_wrong + 0.15, abs=1e-2)
    f = np.linspace(0, 1, 101)
    p = [cal.p_right(x) for x in f]
    assert np.all(np.diff(p) >= 0) and p[30] < 0.05 and p[90] > 0.95
    # rivals: a far pose that fits as well makes it a coin toss at best; one that fits like a wrong pose barely
    # matters (two poses that far apart are never both right: P(right) of each is conditioned on that)
    assert cal.confidence(0.9, 0.9) <= 0.5 < cal.confidence(0.9)
    assert cal.confidence(0.9, 0.5) == pytest.approx(cal.confidence(0.9), abs=0.01)
    p, q = cal.p_right(0.9), cal.p_right(0.85)
    assert cal.confidence(0.9, 0.85) == pytest.approx(p * (1 - q) / (1 - p * q))
    # a map whose wrong poses fit like right ones: the gate stops at its bound, the rival search does the rest
    alias = fit_calibration(FitnessSamples(right, (np.array(wrong) + 0.4).tolist()), settings)
    assert alias.gate == cfg.max_gate
    assert fit_calibration(FitnessSamples(right, wrong, [0.01] * 60), settings).max_rmse_m == 0.05  # never below
    # the degeneracy bound follows a long drift's weakly constrained right poses, never down to a featureless
    # corridor's (λ_min ≤ 0.021) nor above the default
    lam = rng.uniform(0.035, 0.2, 60).tolist()
    drift = fit_calibration(FitnessSamples(right, wrong, rmse, lam), settings)
    assert drift.min_lambda == pytest.approx(cfg.lambda_factor * np.quantile(lam, cfg.lambda_quantile), abs=1e-4)
    assert cfg.lambda_floor <= drift.min_lambda < 0.05
    corridor = fit_calibration(FitnessSamples(right, wrong, rmse, rng.uniform(0.005, 0.02, 60).tolist()), settings)
    assert corridor.min_lambda == cfg.lambda_floor
    assert fit_calibration(FitnessSamples(right, wrong, rmse, [0.2] * 60), settings).min_lambda == 0.05
    few = fit_calibration(FitnessSamples(right[:2], wrong), settings)  # too few right views: the defaults
    assert few.gate == settings.verification.fallback_min_fitness and few.samples == (2, len(wrong))
    assert FitnessCalibration.from_dict(json.loads(json.dumps(cal.to_dict()))) == cal


def test_a_corrupted_view_differs_from_the_map_as_configured():
    rng = np.random.default_rng(1)
    view = rng.uniform(-10, 10, (10000, 3)).astype(np.float32)
    cfg = CalibrationConfig(dropout=0.2, clutter=0.05, noise_m=0.03)
    out = corrupt_view(view, rng, cfg)
    kept = round(0.8 * len(view))
    assert abs(len(out) - kept * 1.05) < 0.03 * len(view)
    assert np.linalg.norm(out, axis=1).max() <= np.linalg.norm(view, axis=1).max() + 0.2


def test_a_pose_the_calibration_doubts_is_not_an_answer(calibrated):
    """Past every bound but under verification.min_confidence: "uncertain", not localized, and says why."""
    from threedeg.relocalize import Relocalizer, format_result

    _, seq, db = calibrated
    sure = Relocalizer(db).locate(seq.scan(1).xyz)
    assert sure.success and sure.confidence >= 0.8
    doubtful = Relocalizer(db, Settings().replace(verification={"min_confidence": 1.01})).locate(seq.scan(1).xyz)
    assert not doubtful.success and doubtful.reason == "uncertain" and doubtful.pose is None
    assert doubtful.confidence == pytest.approx(sure.confidence) and "confidence" in format_result(doubtful)
