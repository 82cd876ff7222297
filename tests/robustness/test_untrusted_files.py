"""Database and model folders from strangers: loading runs no code, and a tampered, mismatched or oddly
typed file is refused with one line and exit 2 (through ``threedeg locate`` / ``build-db``)."""

from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest
from robust_cli import assert_refused, cli

from threedeg.model.runtime import DEFAULT_MODEL_DIR


def sha256(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class _Payload:
    """Unpickling this object calls open(marker, "w"): a stand-in for arbitrary code."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _rehash(db, name):
    """Update database.json's checksum for `name`, as an attacker who edits both files would."""
    header = json.loads((db / "database.json").read_text())
    header["files"][name] = sha256(db / name)
    (db / "database.json").write_text(json.dumps(header))


def test_pickle_in_database_is_refused_not_run(db_copy, scan_path, tmp_path):
    marker = tmp_path / "pwned"
    np.save(db_copy / "q.npy", np.array([_Payload(marker)] * 3, dtype=object), allow_pickle=True)
    _rehash(db_copy, "q.npy")
    assert_refused(cli("locate", scan_path, "--db", db_copy), "q.npy")
    assert not marker.exists(), "loading the database ran the pickle"


def test_tampered_database_array_is_refused(db_copy, scan_path):
    poses = np.load(db_copy / "poses.npy")
    poses[0, 0, 3] += 1.0  # a place moved by a metre, checksum left as it was
    np.save(db_copy / "poses.npy", poses)
    assert_refused(cli("locate", scan_path, "--db", db_copy), "poses.npy", "checksum")


def test_tampered_yaw_features_are_refused(db_copy, scan_path):
    """w.npy is read beside the map's preparation (a deferred read): its checksum still stops the answer."""
    w = np.load(db_copy / "w.npy")
    w[len(w) // 2] *= 1.01
    np.save(db_copy / "w.npy", w)
    r = cli("locate", scan_path, "--db", db_copy, "--json")
    assert_refused(r, "w.npy", "checksum")
    assert r.stdout == ""


def test_database_array_of_the_wrong_shape_is_refused(db_copy, scan_path):
    np.save(db_copy / "poses.npy", np.zeros((3, 3)))
    _rehash(db_copy, "poses.npy")
    assert_refused(cli("locate", scan_path, "--db", db_copy))


def test_database_missing_array_and_json(db_copy, scan_path):
    (db_copy / "w.npy").unlink()
    assert_refused(cli("locate", scan_path, "--db", db_copy), "w.npy")
    (db_copy / "database.json").write_text("{not json")
    assert_refused(cli("locate", scan_path, "--db", db_copy), "database.json", "JSON")
    (db_copy / "database.json").unlink()
    assert_refused(cli("locate", scan_path, "--db", db_copy), "database.json")


@pytest.mark.parametrize("edit", [
    pytest.param(lambda h: h.update(format_version=3), id="future-version"),
    pytest.param(lambda h: h.update(format_version="1"), id="version-as-string"),
    pytest.param(lambda h: h.update(format="something-else"), id="other-format"),
    pytest.param(lambda h: h.update(lidar="vlp16"), id="lidar-not-a-mapping"),
    pytest.param(lambda h: h["lidar"].update(beams="sixteen"), id="lidar-beams-a-string"),
    pytest.param(lambda h: h["lidar"].update(columns=-1), id="lidar-negative-columns"),
    pytest.param(lambda h: h["model"].update(config_sha256="0" * 64), id="model-mismatch"),
    pytest.param(lambda h: h.update(model={"folder": "../../"}), id="model-folder-outside"),
    pytest.param(lambda h: h.update(files=["q.npy"]), id="files-a-list"),
    pytest.param(lambda h: h["config"].update(spacing_m={"a": 1}), id="spacing-a-mapping"),
    pytest.param(lambda h: h["config"]["partition"].update(surprise=1), id="unknown-partition-key"),
    pytest.param(lambda h: h["config"].update(refine={"map_voxel_m": "big"}), id="voxel-a-string"),
    pytest.param(lambda h: h["config"].update(refine={"map_voxel_m": -1}), id="voxel-negative"),
])
def test_database_json_with_unexpected_values_is_refused(db_copy, scan_path, edit):
    header = json.loads((db_copy / "database.json").read_text())
    edit(header)
    (db_copy / "database.json").write_text(json.dumps(header))
    assert_refused(cli("locate", scan_path, "--db", db_copy))


# ------------------------------------------------------------------------------------------- models
@pytest.fixture
def model_copy(tmp_path):
    return shutil.copytree(DEFAULT_MODEL_DIR, tmp_path / "model")


def _build(world, model, tmp_path):
    out = tmp_path / "db-out"
    r = cli("build-db", "--map", world / "map.pcd", "--trajectory", world / "map_trajectory.tum", "--out", out,
            "--model", model)
    return r, out


@pytest.mark.parametrize("name", ["descriptor.onnx", "weights.safetensors", "classifier.onnx"])
def test_tampered_model_file_is_refused(world, model_copy, tmp_path, name):
    path = model_copy / name
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01  # one flipped bit
    path.write_bytes(bytes(data))
    r, out = _build(world, model_copy, tmp_path)
    assert_refused(r, name, "sha256", out=out)


def test_crafted_onnx_with_matching_hash_is_refused(world, model_copy, tmp_path):
    """A stranger who rewrites config.json's hashes too still cannot hand over a non-ONNX file."""
    (model_copy / "descriptor.onnx").write_bytes(b"\x08\x07" + b"not a graph" * 50)
    cfg = json.loads((model_copy / "config.json").read_text())
    cfg["files"]["descriptor.onnx"] = sha256(model_copy / "descriptor.onnx")
    (model_copy / "config.json").write_text(json.dumps(cfg))
    r, out = _build(world, model_copy, tmp_path)
    assert_refused(r, "descriptor.onnx", out=out)


def test_database_with_a_tampered_model_is_refused(db_copy, scan_path):
    cfg_path = db_copy / "model" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["variant"] = "oreos"
    cfg_path.write_text(json.dumps(cfg))
    assert_refused(cli("locate", scan_path, "--db", db_copy), "model")


@pytest.mark.parametrize("edit", [
    pytest.param(lambda c: c.update(format_version=99), id="future-version"),
    pytest.param(lambda c: c.update(variant="resnet"), id="unknown-variant"),
    pytest.param(lambda c: c.pop("files"), id="no-files"),
    pytest.param(lambda c: c.update(lidar=[1, 2]), id="lidar-a-list"),
    pytest.param(lambda c: c["files"].update({"../../etc/passwd": "0" * 64}), id="file-outside-folder"),
    pytest.param(lambda c: c.update(files=["descriptor.onnx"]), id="files-a-list"),
    pytest.param(lambda c: c.update(image="16x360"), id="image-a-string"),
    pytest.param(lambda c: c["image"].update(rows=-4), id="image-negative-rows"),
    pytest.param(lambda c: c.update(encoding={"range_max_m": "far"}), id="encoding-a-string"),
])
def test_model_config_with_unexpected_values_is_refused(world, model_copy, tmp_path, edit):
    cfg = json.loads((model_copy / "config.json").read_text())
    edit(cfg)
    (model_copy / "config.json").write_text(json.dumps(cfg))
    r, out = _build(world, model_copy, tmp_path)
    assert_refused(r, out=out)


def test_lidar_yaml_cannot_run_code(world, tmp_path):
    """yaml.safe_load refuses python tags; the tag would create `marker`."""
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.yaml"
    evil.write_text(f"!!python/object/apply:builtins.open ['{marker}', 'w']\n")
    out = tmp_path / "db-out"
    r = cli("build-db", "--map", world / "map.pcd", "--trajectory", world / "map_trajectory.tum", "--out", out,
            "--lidar", evil)
    assert_refused(r, "evil.yaml", out=out)
    assert not marker.exists()
