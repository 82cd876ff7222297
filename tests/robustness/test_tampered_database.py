"""Databases and model folders whose checksums were re-computed after tampering (a buggy writer, or a stranger who
rewrote an array and its sha256 in database.json / config.json): ``threedeg locate`` refuses each with one line
and exit 2, naming the file, never a traceback and never a silent use; and a short structure-aware fuzz run of
both loaders (benchmarks/fuzz_loaders.py) ends only in a load or InputError."""

from __future__ import annotations

import hashlib
import json
import resource
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from robust_cli import assert_refused, cli

from threedeg.model.runtime import DEFAULT_MODEL_DIR, DescriptorModel

ROOT = Path(__file__).resolve().parents[2]


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _rehash(db: Path) -> None:
    """Every checksum of the database made to match again: the arrays', the model files' and the model's identity."""
    model = db / "model"
    cfg = json.loads((model / "config.json").read_text())
    cfg["files"] = {name: sha256(model / name) for name in cfg["files"]}
    (model / "config.json").write_text(json.dumps(cfg))
    header = json.loads((db / "database.json").read_text())
    header["files"] = {name: sha256(db / name) for name in header["files"]}
    header["model"]["config_sha256"] = sha256(model / "config.json")
    (db / "database.json").write_text(json.dumps(header))


def _array(db: Path, name: str) -> np.ndarray:
    return np.load(db / f"{name}.npy")


def _swap(db: Path, a: str, b: str) -> None:
    da, dbytes = (db / f"{a}.npy").read_bytes(), (db / f"{b}.npy").read_bytes()
    (db / f"{a}.npy").write_bytes(dbytes)
    (db / f"{b}.npy").write_bytes(da)


def _nan(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a[...] = np.nan
    return a


def _ids_minus_5(ids: np.ndarray) -> np.ndarray:
    ids = ids.copy()
    ids[0] = -5
    return ids


def _nan_pose(poses: np.ndarray) -> np.ndarray:
    poses = poses.copy()
    poses[1, 0, 3] = np.nan
    return poses


ARRAY_CASES = {
    "q-cut-to-10": ("q", lambda q: np.ascontiguousarray(q[:, :10]), "q.npy"),
    "q-nan": ("q", _nan, "q.npy"),
    "map-nan": ("map_points", _nan, "map_points.npy"),
    "map-1d": ("map_points", np.ravel, "map_points.npy"),
    "map-m-by-4": ("map_points", lambda m: np.column_stack([m, np.ones(len(m), m.dtype)]), "map_points.npy"),
    "w-wrong-width": ("w", lambda w: np.ascontiguousarray(w[..., : w.shape[-1] // 2]), "w.npy"),
    "w-nan": ("w", _nan, "w.npy"),  # locate reads w in a thread of its own: its checks must hold there too
    "ids-minus-5": ("place_ids", _ids_minus_5, "place_ids.npy"),
    "classes-n-by-5": ("classes", lambda c: np.full((len(c), 5), 0.2, c.dtype), "classes.npy"),
    "poses-nan": ("poses", _nan_pose, "poses.npy"),
    "poses-float32": ("poses", lambda p: p.astype(np.float32), "poses.npy"),
    "poses-reflected": ("poses", lambda p: p * np.diag([-1.0, 1, 1, 1]), "poses.npy"),
    "ids-repeated": ("place_ids", lambda i: np.r_[i[:1], i[:-1]], "place_ids.npy"),
    "classes-not-probabilities": ("classes", lambda c: c * 0, "classes.npy"),
    "fewer-places": ("floor_heights", lambda h: h[:-1].copy(), "floor_heights.npy"),
}


@pytest.mark.parametrize("case", list(ARRAY_CASES))
def test_re_hashed_inconsistent_array_is_refused(db_copy, scan_path, case):
    name, change, named = ARRAY_CASES[case]
    np.save(db_copy / f"{name}.npy", change(_array(db_copy, name)))
    _rehash(db_copy)
    assert_refused(cli("locate", scan_path, "--db", db_copy), named)


def test_q_and_w_swapped_is_refused(db_copy, scan_path):
    _swap(db_copy, "q", "w")
    _rehash(db_copy)
    assert_refused(cli("locate", scan_path, "--db", db_copy), "q.npy")


def test_places_count_disagreeing_with_database_json_is_refused(db_copy, scan_path):
    header = json.loads((db_copy / "database.json").read_text())
    header["places"] += 1
    (db_copy / "database.json").write_text(json.dumps(header))
    assert_refused(cli("locate", scan_path, "--db", db_copy), "database.json", "places")


def test_npz_archive_in_place_of_an_array_is_refused(db_copy, scan_path):
    q = _array(db_copy, "q")
    with open(db_copy / "q.npy", "wb") as f:
        np.savez(f, q=q)
    _rehash(db_copy)
    assert_refused(cli("locate", scan_path, "--db", db_copy), "q.npy")


# ------------------------------------------------------------------------------ the database's model
def test_another_onnx_graph_re_hashed_is_refused(db_copy, scan_path):
    model = db_copy / "model"
    shutil.copyfile(model / "classifier.onnx", model / "descriptor.onnx")  # a valid graph, not a descriptor
    _rehash(db_copy)
    assert_refused(cli("locate", scan_path, "--db", db_copy), "descriptor.onnx")


def test_garbage_graph_re_hashed_leaves_stdout_clean(db_copy, scan_path):
    """onnxruntime prints a provider-fallback notice to stdout for a file it cannot parse: not into --json."""
    graph = bytearray((db_copy / "model" / "descriptor.onnx").read_bytes())
    graph[58] = 0xB1  # a byte of a name that is no UTF-8 any more: onnxruntime retries, printing why
    (db_copy / "model" / "descriptor.onnx").write_bytes(bytes(graph))
    _rehash(db_copy)
    r = cli("locate", scan_path, "--db", db_copy, "--json")
    assert_refused(r, "descriptor.onnx")
    assert r.stdout == ""


@pytest.mark.parametrize("field,value", [("rows", 32), ("cols", 720), ("fov_up_deg", 95.0)])
def test_image_config_the_graph_does_not_take_is_refused(db_copy, scan_path, field, value):
    cfg_path = db_copy / "model" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["image"][field] = value
    if field == "rows":
        cfg["image"]["row_elevations_deg"] = [15.0 - i for i in range(32)]
    cfg_path.write_text(json.dumps(cfg))
    _rehash(db_copy)
    line = assert_refused(cli("locate", scan_path, "--db", db_copy))
    assert "config.json" in line or "descriptor.onnx" in line, line


def test_huge_image_cols_are_refused_before_any_allocation(db_copy, scan_path):
    cfg_path = db_copy / "model" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["image"]["cols"] = 100_000_000  # one 16-row image alone would be 6.4 GB
    cfg_path.write_text(json.dumps(cfg))
    _rehash(db_copy)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    assert_refused(cli("locate", scan_path, "--db", db_copy), "config.json", "image.cols")
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 500_000  # kB


def test_model_folder_manifest_covers_what_the_runtime_reads(tmp_path):
    model = Path(shutil.copytree(DEFAULT_MODEL_DIR, tmp_path / "model"))
    (model / "notes.txt").write_text("my notes\n")  # never opened: the folder still loads
    (model / "checkpoints").mkdir()
    assert DescriptorModel.load(model).q_dim == 64
    cfg = json.loads((model / "config.json").read_text())
    del cfg["files"]["classifier.onnx"]  # the classifier on disk, but outside the manifest
    (model / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(Exception, match="classifier.onnx: not in config.json's manifest"):
        DescriptorModel.load(model)


# ---------------------------------------------------------------------------------------- fuzzing
@pytest.fixture(scope="module")
def fuzz_loaders():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import fuzz_loaders
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    return fuzz_loaders


@pytest.mark.parametrize("loader,cases", [("database", 50), ("model", 60)])
def test_fuzzed_loaders_only_load_or_refuse(fuzz_loaders, db, scan_path, tmp_path, loader, cases):
    from threedeg.io import read_points

    model = DescriptorModel.load(DEFAULT_MODEL_DIR)
    graphs = fuzz_loaders.crafted_graphs(model.spec.rows, model.spec.cols, model.q_dim, len(model.classes))
    seeds = (db, Path(shutil.copytree(DEFAULT_MODEL_DIR, tmp_path / "model")), read_points(scan_path).xyz)
    work = tmp_path / "work"
    work.mkdir()
    out = fuzz_loaders.Outcomes()
    before = {p: sha256(p) for p in db.rglob("*") if p.is_file()}
    for seed in range(cases):
        fuzz_loaders.run_case(loader, seed, seeds, work, graphs, out)
    assert out.cases == cases and out.loaded + out.input_error == cases, out.summary(0.0)["crashes"]
    assert out.input_error > cases // 2  # the mutations reach the checks, not only harmless fields
    assert {p: sha256(p) for p in db.rglob("*") if p.is_file()} == before  # cases are copies of the seed
