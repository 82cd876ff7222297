"""`threedeg evaluate` end to end on a simulated T-junction with the shipped model: JSON fields, the report,
queries without ground truth, bad input."""

import json
import shutil
import subprocess
import sys

import pytest

from threedeg.errors import InputError
from threedeg.evaluate.command import cmd_evaluate

DESIGN_FIELDS = ("queries", "recall_at_k", "yaw_mae_deg", "yaw_std_deg", "translation_error_mean_m",
                 "translation_error_std_m", "rotation_error_mean_deg", "success_rate", "classifier_recall",
                 "timing_ms")


def _shipped_model_or_skip():
    from threedeg.model.runtime import DEFAULT_MODEL_DIR

    if not (DEFAULT_MODEL_DIR / "config.json").exists():
        pytest.skip("the shipped default model is not in this checkout yet")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    _shipped_model_or_skip()
    from threedeg.io.sequence import Sequence
    from threedeg.pipeline import build_database
    from threedeg.sim import simulate_sequence

    root = tmp_path_factory.mktemp("eval")
    folder = simulate_sequence("t-junction", root / "seq", seed=1, queries=4)
    seq = Sequence.open(folder, need_map=True)
    db = build_database(seq.map.xyz, seq.map_trajectory)
    db.save(root / "db")
    return root, folder, root / "db"


def test_json_has_the_design_fields(setup, capsys):
    root, folder, db = setup
    assert cmd_evaluate([folder], db, json_out=True, report=root / "report", top_k=5) == 0
    out = json.loads(capsys.readouterr().out)
    for key in DESIGN_FIELDS:
        assert key in out
    assert out["queries"] == 4 and set(out["recall_at_k"]) == {"1", "5", "10", "25"}
    assert out["recall_at_k"]["1"] is None or 0.0 <= out["recall_at_k"]["1"] <= out["recall_at_k"]["5"] <= 1.0
    assert out["timing_ms"]["median"] > 0 and out["timing_ms"]["p95"] >= out["timing_ms"]["median"]
    assert out["peak_rss_mib"] > 0 and 0 <= out["success_rate"] <= 1
    report = root / "report"
    for name in ("index.md", "map_topdown.png", "latency.png"):
        assert (report / name).stat().st_size > 0
    from threedeg.config import Settings

    recorded = json.loads((report / "summary.json").read_text())
    assert [Settings.from_dict(s["settings"]) for s in recorded.values()] == [Settings()]  # what it ran with
    assert out["settings"] == Settings().to_dict()
    if out["recall_queries"]:
        assert (report / "recall_at_k.png").exists()


def test_queries_without_ground_truth_give_what_needs_none(setup, capsys):
    root, folder, db = setup
    bare = root / "bare"
    shutil.copytree(folder / "scans", bare / "scans")
    assert cmd_evaluate([bare], db, json_out=True, report=root / "bare-report", top_k=3) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["queries"] == 4 and out["queries_with_ground_truth"] == 0
    assert out["recall_at_k"]["1"] is None and out["success_rate"] is None
    assert out["timing_ms"]["median"] > 0
    assert any("no ground truth" in s for s in out["skipped"])
    assert (root / "bare-report" / "latency.png").exists()
    assert not (root / "bare-report" / "recall_at_k.png").exists()


def test_bad_input_is_one_line_and_exit_2(setup, tmp_path):
    _, folder, db = setup
    with pytest.raises(InputError, match="no such directory"):
        cmd_evaluate([tmp_path / "missing"], db)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no scans"):
        cmd_evaluate([tmp_path / "empty"], db)
    r = subprocess.run([sys.executable, "-m", "threedeg.cli", "evaluate", "--db", str(tmp_path / "nodb"),
                        str(folder)], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
