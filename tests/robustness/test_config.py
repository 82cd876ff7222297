"""Settings as a file: `threedeg config` prints them, `--config FILE` reads them back, bad files are one line."""

from __future__ import annotations

import json

import pytest
import yaml
from robust_cli import assert_refused, cli


def test_printed_defaults_round_trip_to_the_same_settings():
    from threedeg.config import Settings

    r = cli("config")
    assert r.exit_code == 0, r.stderr
    assert Settings.from_dict(yaml.safe_load(r.stdout)) == Settings()


def test_locate_with_the_printed_config_file(db, scan_path, tmp_path):
    (tmp_path / "c.yaml").write_text(cli("config").stdout)
    plain = cli("locate", "--db", db, scan_path, "--json")
    with_file = cli("locate", "--db", db, scan_path, "--json", "--config", tmp_path / "c.yaml")
    assert with_file.exit_code == plain.exit_code and with_file.exit_code in (0, 1), with_file.stderr
    a, b = json.loads(plain.stdout), json.loads(with_file.stdout)
    assert a["success"] == b["success"] and a["place"] == b["place"] and a["pose"] == b["pose"]


def test_a_setting_changes_what_runs(db, scan_path, tmp_path):
    """A gate no pose can pass: the same scan is then not localized (exit 1), and says why."""
    (tmp_path / "strict.yaml").write_text("verification:\n  min_fitness: 1.01\n")
    r = cli("locate", "--db", db, scan_path, "--json", "--config", tmp_path / "strict.yaml")
    assert r.exit_code == 1, r.stderr
    out = json.loads(r.stdout)
    assert out["success"] is False and out["reason"] in ("low-fitness", "no-seed")


@pytest.mark.parametrize("text, named", [
    ("search:\n  max_atempts: 3\n", "max_atempts"),  # a typo is not silently ignored
    ("serach:\n  max_attempts: 3\n", "serach"),
    ("search:\n  max_attempts: three\n", "search.max_attempts"),
    ("search:\n  max_attempts: 2.5\n", "search.max_attempts"),
    ("search:\n  use_second_yaw: 1\n", "search.use_second_yaw"),
    ("registration:\n  coarse_range_m: [1.5]\n", "registration.coarse_range_m"),
    ("search: [1, 2]\n", "search"),
    ("- just\n- a list\n", "expected a mapping"),
    ("search: {max_attempts: 3\n", "not valid YAML"),
    ("search:\n  refiner: magic\n", "refiner"),
    ("search:\n  prescore_shift_step_m: 0.7\n", "prescore_shift_step_m"),  # not a whole number of grid cells
])
def test_a_bad_config_file_is_one_line(db, scan_path, tmp_path, text, named):
    (tmp_path / "bad.yaml").write_text(text)
    for command in (["locate", "--db", db, scan_path], ["evaluate", "--db", db, scan_path.parent.parent]):
        assert_refused(cli(*command, "--config", tmp_path / "bad.yaml"), named)


def test_build_db_refuses_a_bad_config_before_any_work(world, tmp_path):
    (tmp_path / "bad.yaml").write_text("partition:\n  radius: 30\n")
    out = tmp_path / "db"
    r = cli("build-db", "--map", world / "map.pcd", "--trajectory", world / "map_trajectory.tum", "--out", out,
            "--config", tmp_path / "bad.yaml")
    assert_refused(r, "radius", out=out)


def test_missing_or_odd_config_paths(db, scan_path, tmp_path):
    assert_refused(cli("locate", "--db", db, scan_path, "--config", tmp_path / "none.yaml"), "none.yaml")
    assert_refused(cli("locate", "--db", db, scan_path, "--config", tmp_path), "not a regular file")


def test_the_database_records_the_settings_it_was_built_with(world, tmp_path):
    (tmp_path / "c.yaml").write_text("build:\n  spacing_m: 3.0\npartition:\n  radius_m: 30.0\n")
    out = tmp_path / "db"
    r = cli("build-db", "--map", world / "map.pcd", "--trajectory", world / "map_trajectory.tum", "--out", out,
            "--config", tmp_path / "c.yaml")
    assert r.exit_code == 0, r.stderr
    header = json.loads((out / "database.json").read_text())
    recorded = header["meta"]["settings"]
    assert recorded["build"]["spacing_m"] == 3.0 and recorded["partition"]["radius_m"] == 30.0
    assert header["config"]["partition"]["radius_m"] == 30.0  # and it was used, not only written down
