"""Fuzz the database and model loaders with structure-aware tampering: every case must load or give InputError.

    python benchmarks/fuzz_loaders.py [--cases 10000] [--loaders database,model] [--seed 0] [--json]

The seeds are a real tiny database (the tiny simulated tunnel, built as tests/conftest.py does) and the
shipped model folder. Each case applies 1–3 mutations, the way a buggy writer or a careful stranger would:

- database arrays: another dtype, flattened / extra axis / truncated or widened last dimension, fewer or more
  rows, transposed, NaN / ±inf / huge / −5 entries, two arrays swapped or one copied over another, a 0-d or
  empty array, a structured dtype, bytes that are no .npy or a truncated .npy, a missing file or a folder in its
  place, broken rotations, reversed or duplicated place ids; the database's model edited too (and re-identified);
- model folders: another graph in place of one (the other shipped graph, or a small ONNX graph made here with
  wrong sizes, NaN, integer outputs or other names, when the onnx package is installed), truncated or flipped
  graph bytes, an extra file listed or unlisted, a listed file removed, the variant changed;
- JSON (database.json, config.json): any field set to another type, a huge or negative number, NaN, a long
  string, removed, or an unknown key added; targeted edits of image rows/cols, FOV and sizes.

Then it RE-HASHES (every listed file's sha256 in database.json / config.json, and the model's identity in
database.json), so the checksums pass, and loads through ``PlaceDatabase.load`` / ``DescriptorModel.load``. A
database that loads is also used (one ``locate`` of a scan), a model that loads describes a scan. Any outcome
other than success or ``threedeg.errors.InputError`` is a crash: its type, message and the case (its seed and
mutations, replayable with ``--replay LOADER:SEED``) are kept.

Prints per loader the cases, loaded, InputError and other counts, the rate and the distinct crashes (JSON with
``--json``).
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import os
import random
import resource
import shutil
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

from threedeg.errors import InputError

ARRAYS = ("poses", "place_ids", "q", "w", "classes", "map_points", "floor_heights")
WEIRD = [None, True, False, "x", "", [], {}, [1, 2], -1, 0, 1, 2, 0.5, -5, 10 ** 30, 2 ** 63, 1e308, -1e308,
         float("nan"), float("inf"), float("-inf"), "16", {"a": 1}, "a" * 5000, 1e8, 32, 360, -90.5]


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _write(path: Path, data: bytes) -> None:
    """Replace `path` by new bytes (unlink first: the case folders hard-link the pristine files)."""
    _remove(path)
    path.write_bytes(data)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _save(path: Path, arr: np.ndarray) -> None:
    _remove(path)
    with open(path, "wb") as f:
        np.save(f, arr, allow_pickle=False)


def _link_tree(src: Path, dst: Path) -> None:
    dst.mkdir()
    for p in src.iterdir():
        if p.is_dir():
            _link_tree(p, dst / p.name)
        else:
            os.link(p, dst / p.name)


# ------------------------------------------------------------------------------------------------- seeds
def make_seeds(root: Path) -> tuple[Path, Path, np.ndarray]:
    """(tiny database folder, shipped model folder copy, one query scan's points): the tiny simulated tunnel,
    its database built through ``threedeg build-db`` as the robustness tests do."""
    from typer.testing import CliRunner

    from threedeg.cli import app
    from threedeg.io import read_points
    from threedeg.model.runtime import DEFAULT_MODEL_DIR
    from threedeg.sim import simulate_sequence

    seq = simulate_sequence("tiny-tunnel", root / "seq", seed=1, queries=2)
    r = CliRunner().invoke(app, ["build-db", "--map", str(seq / "map.pcd"), "--trajectory",
                                 str(seq / "map_trajectory.tum"), "--out", str(root / "db"), "--spacing", "2"])
    if r.exit_code != 0:
        raise SystemExit(f"building the seed database failed: {r.output}")
    model = Path(shutil.copytree(DEFAULT_MODEL_DIR, root / "model"))
    scan = read_points(sorted((seq / "scans").glob("*.pcd"))[0]).xyz
    return root / "db", model, scan


def crafted_graphs(rows: int, cols: int, q_dim: int, classes: int) -> dict[str, bytes]:
    """Small valid ONNX graphs that are not a threedeg descriptor/classifier (empty without the onnx package)."""
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        return {}

    def graph(name, inputs, outputs, nodes, inits=()):
        g = helper.make_graph(nodes, name, inputs, outputs, [numpy_helper.from_array(a, n) for n, a in inits])
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])
        m.ir_version = 8
        return m.SerializeToString()

    f = TensorProto.FLOAT

    def image(r=rows, c=cols, name="image"):
        return helper.make_tensor_value_info(name, f, ["batch", r, c])

    def out(name, shape, t=f):
        return helper.make_tensor_value_info(name, t, shape)

    def desc(d, scale=1.0, r=rows, q_name="q", w_name="w", in_name="image", q_type=f, declared=None):
        mat = np.full((cols, d), scale, np.float32)
        nodes = [helper.make_node("ReduceMean", [in_name], ["m"], axes=[1], keepdims=0),
                 helper.make_node("MatMul", ["m", "mat"], ["q0"]),
                 (helper.make_node("Cast", ["q0"], [q_name], to=q_type) if q_type != f
                  else helper.make_node("Identity", ["q0"], [q_name])),
                 helper.make_node("Identity", [in_name], [w_name])]
        return graph("desc", [image(r, name=in_name)],
                     [out(q_name, declared or ["batch", d], q_type), out(w_name, ["batch", r, cols])],
                     nodes, [("mat", mat)])

    return {
        "desc-q10": desc(10),
        "desc-q10-symbolic": desc(10, declared=["batch", "d"]),
        "desc-nan": desc(q_dim, scale=float("nan")),
        "desc-ok-shapes": desc(q_dim, scale=0.01),
        "desc-int-q": desc(q_dim, q_type=TensorProto.INT64),
        "desc-rows32": desc(q_dim, r=32),
        "desc-names": desc(q_dim, q_name="z", w_name="y", in_name="x"),
        "cls-wrong-width": graph("cls", [out("q", ["batch", q_dim])], [out("probs", ["batch", classes + 2])],
                                 [helper.make_node("MatMul", ["q", "m"], ["probs"])],
                                 [("m", np.full((q_dim, classes + 2), 0.1, np.float32))]),
        "cls-nan": graph("cls", [out("q", ["batch", q_dim])], [out("probs", ["batch", classes])],
                         [helper.make_node("MatMul", ["q", "m"], ["probs"])],
                         [("m", np.full((q_dim, classes), np.nan, np.float32))]),
        "cls-above-one": graph("cls", [out("q", ["batch", q_dim])], [out("probs", ["batch", classes])],
                               [helper.make_node("MatMul", ["q", "m"], ["p0"]),
                                helper.make_node("Add", ["p0", "c"], ["probs"])],
                               [("m", np.zeros((q_dim, classes), np.float32)),
                                ("c", np.full(classes, 3.0, np.float32))]),
        "not-a-model": onnx.helper.make_tensor("t", f, [1], [1.0]).SerializeToString(),
    }


# --------------------------------------------------------------------------------------------- JSON edits
def _json_paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _json_paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:8]):
            yield from _json_paths(v, (*prefix, i))


def _get(obj, path):
    for k in path:
        obj = obj[k]
    return obj


def edit_json(obj, rng: random.Random, targeted: list[tuple[tuple, list]]) -> str:
    """Mutate a JSON document in place; returns what was done."""
    if targeted and rng.random() < 0.4:
        path, values = rng.choice(targeted)
        try:
            parent = _get(obj, path[:-1])
        except (KeyError, IndexError, TypeError):
            return "targeted edit on a path no longer there"
        if isinstance(parent, (dict, list)):
            value = rng.choice(values)
            try:
                parent[path[-1]] = value
            except (IndexError, TypeError):
                return "targeted edit on a path no longer there"
            return f"{'.'.join(map(str, path))} = {value!r:.40}"
    paths = [p for p in _json_paths(obj) if p]
    if not paths:
        return "nothing to edit"
    path = rng.choice(paths)
    parent, key = _get(obj, path[:-1]), path[-1]
    old = parent[key]
    kind = rng.random()
    name = ".".join(map(str, path))
    if kind < 0.2 and isinstance(parent, dict):
        del parent[key]
        return f"del {name}"
    if kind < 0.3 and isinstance(parent, dict):
        parent[f"surprise{rng.randrange(100)}"] = rng.choice(WEIRD)
        return f"unknown key beside {name}"
    if kind < 0.55 and isinstance(old, (int, float)) and not isinstance(old, bool):
        factor = rng.choice([-1, 0, 2, 0.5, 1e8, 1e300, -1e300, 1 + 1e-9])
        new = old * factor
        if isinstance(old, int) and rng.random() < 0.5:
            new = int(new) if abs(new) < 1e300 else new
        parent[key] = new
        return f"{name} ×{factor}"
    if kind < 0.65 and isinstance(old, list) and old:
        if rng.random() < 0.5:
            del old[rng.randrange(len(old))]
            return f"{name}: one item removed"
        old.append(copy.deepcopy(rng.choice(old)))
        return f"{name}: one item repeated"
    parent[key] = rng.choice(WEIRD)
    return f"{name} = {parent[key]!r:.40}"


# --------------------------------------------------------------------------------------------- DB cases
def mutate_array(arr: np.ndarray, rng: random.Random, name: str) -> tuple[np.ndarray, str]:
    a = arr.copy()
    op = rng.choice(["dtype", "flatten", "axis", "cut-last", "widen-last", "fewer-rows", "more-rows", "transpose",
                     "nan", "inf", "huge", "minus5", "all-nan", "zeros", "scalar", "empty", "random-shape",
                     "structured", "fortran", "rotation", "ids"])
    if op == "dtype":
        dt = rng.choice(["float16", "float32", "float64", "int32", "int64", "uint8", "bool", "complex64", ">f8",
                         ">i8", ">f4"])
        with np.errstate(all="ignore"):
            return a.astype(dt), f"{name} as {dt}"
    if op == "flatten":
        return a.ravel(), f"{name} flattened"
    if op == "axis":
        return (a[..., None] if rng.random() < 0.5 else a[None]), f"{name} with an extra axis"
    if op == "cut-last" and a.ndim >= 2 and a.shape[-1] > 0:
        k = rng.randrange(a.shape[-1])
        return np.ascontiguousarray(a[..., :k]), f"{name} cut to {k} in its last axis"
    if op == "widen-last" and a.ndim >= 2:
        k = rng.choice([1, 2, 7])
        return np.concatenate([a, np.zeros((*a.shape[:-1], k), a.dtype)], axis=-1), f"{name} +{k} in last axis"
    if op == "fewer-rows" and len(a):
        k = rng.randrange(len(a))
        return a[:k].copy(), f"{name} cut to {k} rows"
    if op == "more-rows" and a.ndim:
        return np.concatenate([a, a[: rng.choice([1, 3])]]), f"{name} with rows repeated"
    if op == "transpose" and a.ndim >= 2:
        return np.ascontiguousarray(np.swapaxes(a, 0, -1)), f"{name} transposed"
    if op in ("nan", "inf", "huge", "minus5") and a.size:
        value = {"nan": np.nan, "inf": rng.choice([np.inf, -np.inf]), "huge": 1e30, "minus5": -5}[op]
        if a.dtype.kind in "iub" and op in ("nan", "inf"):
            value = np.iinfo(np.int64).max if a.dtype.kind == "i" else 1
        flat = a.reshape(-1)
        idx = rng.sample(range(flat.size), min(flat.size, rng.choice([1, 3])))
        with np.errstate(all="ignore"):
            flat[idx] = np.asarray(value).astype(a.dtype) if a.dtype.kind in "iub" else value
        return a, f"{name}: {len(idx)} entries = {value}"
    if op == "all-nan" and a.dtype.kind == "f":
        a[...] = np.nan
        return a, f"{name} all NaN"
    if op == "zeros":
        return np.zeros_like(a), f"{name} all zero"
    if op == "scalar":
        return np.asarray(a.reshape(-1)[0] if a.size else 1.0), f"{name} a 0-d array"
    if op == "empty":
        return a[:0].copy(), f"{name} with 0 rows"
    if op == "random-shape":
        shape = tuple(rng.randrange(0, 6) for _ in range(rng.randrange(1, 4)))
        return np.random.default_rng(rng.randrange(2 ** 32)).random(shape).astype(a.dtype), f"{name} random {shape}"
    if op == "structured":
        return np.zeros(max(1, len(a) if a.ndim else 1), dtype=[("x", "<f4"), ("y", "<i8")]), f"{name} structured"
    if op == "fortran" and a.ndim >= 2:
        return np.asfortranarray(a), f"{name} in Fortran order"
    if op == "rotation" and name == "poses" and len(a):
        i = rng.randrange(len(a))
        choice = rng.choice(["scale", "reflect", "last-row", "shear"])
        if choice == "scale":
            a[i, :3, :3] *= 2
        elif choice == "reflect":
            a[i, :3, 0] *= -1
        elif choice == "last-row":
            a[i, 3, 0] = 1.0
        else:
            a[i, 0, 1] += 0.3
        return a, f"poses[{i}] {choice}"
    if op == "ids" and name == "place_ids" and len(a):
        choice = rng.choice(["reverse", "duplicate", "minus5", "huge"])
        if choice == "reverse":
            a = a[::-1].copy()
        elif choice == "duplicate" and len(a) > 1:
            a[1] = a[0]
        elif choice == "minus5":
            a[0] = -5
        else:
            a[-1] = 2 ** 62
        return a, f"place_ids {choice}"
    return a.astype(np.float64) if a.dtype != np.float64 else a.astype(np.float32), f"{name} dtype flipped"


def db_case(pristine: Path, model_seed: Path, case: Path, rng: random.Random, graphs: dict) -> list[str]:
    """Write a tampered, re-hashed copy of the database at `case`; returns the mutations."""
    _link_tree(pristine, case)
    header = json.loads((case / "database.json").read_text())
    ops = []
    model_edited = False
    for _ in range(rng.randint(1, 3)):
        kind = rng.random()
        listed = [n[:-4] for n in header.get("files", {}) if n[:-4] in ARRAYS] if isinstance(
            header.get("files"), dict) else []
        if kind < 0.45 and listed:
            name = rng.choice(listed)
            path = case / f"{name}.npy"
            try:
                arr = np.load(path, allow_pickle=False)
            except Exception:  # an earlier mutation left no readable array here
                arr = np.zeros(3)
            if not isinstance(arr, np.ndarray):
                arr = np.zeros(3)
            try:
                new, what = mutate_array(arr, rng, name)
            except (IndexError, ValueError, TypeError, OverflowError):  # a shape or dtype this one cannot take
                new, what = np.zeros(3), f"{name} replaced by zeros(3)"
            _save(path, new)
            ops.append(what)
        elif kind < 0.55 and len(listed) >= 2:
            a, b = rng.sample(listed, 2)
            pa, pb = case / f"{a}.npy", case / f"{b}.npy"
            da, db = pa.read_bytes() if pa.is_file() else b"", pb.read_bytes() if pb.is_file() else b""
            if rng.random() < 0.6:
                _write(pa, db)
                _write(pb, da)
                ops.append(f"{a} and {b} swapped")
            else:
                _write(pa, db)
                ops.append(f"{b} copied over {a}")
        elif kind < 0.62 and listed:
            name = rng.choice(listed)
            path = case / f"{name}.npy"
            choice = rng.choice(["garbage", "truncated", "missing", "folder", "unlisted", "npz"])
            if choice == "npz":
                _remove(path)
                np.savez(path.with_suffix(".tmp.npz"), a=np.zeros(3))
                path.with_suffix(".tmp.npz").rename(path)
            elif choice == "garbage":
                _write(path, rng.randbytes(rng.choice([0, 10, 200])))
            elif choice == "truncated" and path.is_file():
                data = path.read_bytes()
                _write(path, data[: rng.randrange(max(1, len(data)))])
            elif choice == "missing":
                _remove(path)
            elif choice == "folder":
                _remove(path)
                path.mkdir()
            else:
                header["files"].pop(f"{name}.npy", None)
            ops.append(f"{name}.npy {choice}")
        elif kind < 0.72:
            if not model_edited:
                _remove(case / "model")
                _link_tree(model_seed, case / "model")
                model_edited = True
            ops.extend(f"model: {op}" for op in model_mutations(case / "model", rng, graphs, count=1))
        else:
            ops.append(edit_json(header, rng, DB_TARGETED))
    if model_edited:
        rehash_model(case / "model")
        mhead = header.get("model")
        if isinstance(mhead, dict) and (case / "model" / "config.json").is_file():
            mhead["config_sha256"] = sha256(case / "model" / "config.json")
    files = header.get("files")
    if isinstance(files, dict):
        for name in list(files):
            if isinstance(name, str) and "/" not in name and (case / name).is_file():
                files[name] = sha256(case / name)
    _write(case / "database.json", json.dumps(header).encode())
    return ops


DB_TARGETED = [
    (("places",), [0, -1, 1, 31, 29, 10 ** 12, "30", 30.0, None, True]),
    (("format_version",), [True, 1.0, "1", 2, None]),
    (("lidar", "beams"), [0, -1, 10 ** 9, 1e8, 64, 32, "16"]),
    (("lidar", "columns"), [10 ** 9, 7, 1e8, -1]),
    (("lidar", "fov_up_deg"), [1e9, -20, float("nan"), 89.0]),
    (("lidar", "range_max_m"), [1e300, 0, float("inf")]),
    (("model", "folder"), ["..", "/", "../model", "", "model/..", 3]),
    (("model",), [None, [], "model"]),
    (("config", "partition", "radius_m"), [0, -1, 1e9, float("nan")]),
    (("config", "partition", "levels"), [[], [[1, 0]], [[1e9, 1e-9]], [[5, 0.05, 3]]]),
    (("config", "partition", "visibility_cols"), [10 ** 9, 1e8, 7, 0]),
    (("config", "refine", "map_voxel_m"), [1e-9, 1e9, 0]),
    (("config", "spacing_m"), [1e300, -1]),
    (("meta",), [[], "x", None]),
]


# ------------------------------------------------------------------------------------------ model cases
MODEL_TARGETED = [
    (("image", "rows"), [32, 8, 0, -1, 10 ** 8, 16.5, "16", 1024, 1025]),
    (("image", "cols"), [10 ** 8, 720, 180, 7, 8, 16384, 1e8, 361]),
    (("image", "fov_down_deg"), [-1e9, 16, float("nan"), -90.5, "x"]),
    (("image", "fov_up_deg"), [1e9, -16, float("nan"), 90.0]),
    (("image", "range_max_m"), [1e300, 0, -1, float("inf")]),
    (("image", "row_elevations_deg"), [[], [0.0], list(range(32)), [1e9] * 16, "x"]),
    (("net", "q_dim"), [10, 0, 10 ** 9, 65, "64"]),
    (("net", "w_dim"), [10, 0, 10 ** 9, 17]),
    (("classes",), [[], ["a"], ["a", "b", "c", "d", "e"], ["a", "a", "b"], "abc", [1, 2, 3]]),
    (("lidar", "beams"), [10 ** 9, 0, 64, 15]),
    (("lidar", "columns"), [10 ** 9, 7]),
    (("variant",), ["3deg", "oreos", "resnet", None, 3]),
    (("format_version",), [True, 1.0, 2]),
    (("encoding", "range_max_m"), [0, -1, 1e300, float("nan")]),
    (("encoding", "kind"), ["raw", None]),
]


def model_mutations(folder: Path, rng: random.Random, graphs: dict, count: int | None = None) -> list[str]:
    cfg_path = folder / "config.json"
    cfg = json.loads(cfg_path.read_text())
    ops = []
    for _ in range(count or rng.randint(1, 3)):
        kind = rng.random()
        onnx_files = ["descriptor.onnx", "classifier.onnx"]
        if kind < 0.2:
            target = rng.choice(onnx_files)
            sources = [f for f in onnx_files if f != target and (folder / f).is_file()] + list(graphs)
            src = rng.choice(sources) if sources else None
            if src is None:
                continue
            data = (folder / src).read_bytes() if src in onnx_files else graphs[src]
            _write(folder / target, data)
            ops.append(f"{target} ← {src}")
        elif kind < 0.3:
            target = rng.choice(onnx_files)
            if (folder / target).is_file():
                data = bytearray((folder / target).read_bytes())
                if rng.random() < 0.5:
                    data = data[: rng.randrange(len(data))]
                    ops.append(f"{target} truncated")
                else:
                    for _ in range(rng.choice([1, 8, 64])):
                        data[rng.randrange(len(data))] = rng.randrange(256)
                    ops.append(f"{target} bytes flipped")
                _write(folder / target, bytes(data))
        elif kind < 0.4:
            choice = rng.choice(["notes", "unlisted-graph", "listed-extra", "remove-file", "unlist", "yaw-head"])
            if choice == "notes":
                (folder / "notes.txt").write_text("mine\n")
            elif choice == "unlisted-graph":
                shutil.copyfile(folder / "classifier.onnx", folder / "yaw_head.onnx") if (
                    folder / "classifier.onnx").is_file() else None
            elif choice == "listed-extra":
                (folder / "extra.bin").write_bytes(rng.randbytes(100))
                if isinstance(cfg.get("files"), dict):
                    cfg["files"]["extra.bin"] = ""
            elif choice == "remove-file":
                _remove(folder / rng.choice(["descriptor.onnx", "classifier.onnx", "MODEL_CARD.md",
                                             "weights.safetensors"]))
            elif choice == "unlist" and isinstance(cfg.get("files"), dict) and cfg["files"]:
                cfg["files"].pop(rng.choice(sorted(cfg["files"])))
            elif choice == "yaw-head" and (folder / "classifier.onnx").is_file():
                shutil.copyfile(folder / "classifier.onnx", folder / "yaw_head.onnx")
                if isinstance(cfg.get("files"), dict):
                    cfg["files"]["yaw_head.onnx"] = ""
            ops.append(choice)
        else:
            ops.append(edit_json(cfg, rng, MODEL_TARGETED))
    _write(cfg_path, json.dumps(cfg).encode())
    return ops


def rehash_model(folder: Path) -> None:
    cfg_path = folder / "config.json"
    try:
        cfg = json.loads(cfg_path.read_text())
    except ValueError:
        return
    files = cfg.get("files") if isinstance(cfg, dict) else None
    if isinstance(files, dict):
        for name in list(files):
            if isinstance(name, str) and "/" not in name and name not in ("", ".", "..") and (folder / name).is_file():
                files[name] = sha256(folder / name)
        _write(cfg_path, json.dumps(cfg).encode())


def model_case(pristine: Path, case: Path, rng: random.Random, graphs: dict) -> list[str]:
    _link_tree(pristine, case)
    ops = model_mutations(case, rng, graphs)
    rehash_model(case)
    return ops


# ----------------------------------------------------------------------------------------------- runner
class Outcomes:
    def __init__(self):
        self.cases = self.loaded = self.input_error = self.other = 0
        self.crashes: dict[str, dict] = {}
        self.errors: dict[str, int] = {}
        self.slowest = (0.0, None)
        self.generator_errors: list[str] = []

    def crash(self, key: str, exc: BaseException, seed: int, ops: list[str]):
        self.other += 1
        entry = self.crashes.setdefault(key, {"type": type(exc).__name__, "message": str(exc)[:300],
                                              "seed": seed, "mutations": ops, "count": 0,
                                              "traceback": traceback.format_exc()[-1500:]})
        entry["count"] += 1

    def summary(self, seconds: float) -> dict:
        return {"cases": self.cases, "loaded": self.loaded, "InputError": self.input_error, "other": self.other,
                "seconds": round(seconds, 1), "cases_per_s": round(self.cases / max(seconds, 1e-9), 1),
                "slowest_case_s": round(self.slowest[0], 3), "slowest_case_seed": self.slowest[1],
                "crashes": list(self.crashes.values()), "generator_errors": self.generator_errors[:20]}


def run_case(loader: str, seed: int, seeds: tuple, work: Path, graphs: dict, out: Outcomes) -> tuple[str, list]:
    from threedeg.database import PlaceDatabase
    from threedeg.model.runtime import DescriptorModel
    from threedeg.relocalize import Relocalizer

    db_seed, model_seed, scan = seeds
    rng = random.Random(f"{loader}:{seed}")
    case = work / f"case-{seed}"
    ops: list[str] = []
    t0 = time.perf_counter()
    outcome, stage = "other", "load"
    try:
        try:
            ops = db_case(db_seed, model_seed, case, rng, graphs) if loader == "database" else \
                model_case(model_seed, case, rng, graphs)
        except Exception as exc:  # a bug of this script, not of the loader: counted apart, the run goes on
            out.generator_errors.append(f"seed {seed}: {type(exc).__name__}: {exc}"[:200])
            out.cases -= 1
            return "generator error", ops
        try:
            if loader == "database":
                db = PlaceDatabase.load(case)
                stage = "locate"
                Relocalizer(db).locate(scan, top_k=5)
            else:
                model = DescriptorModel.load(case)
                stage = "describe"
                model.describe(model.image(scan))
            out.loaded += 1
            outcome = "loaded"
        except InputError as exc:
            out.input_error += 1
            outcome = "InputError"
            key = str(exc).split(":")[-1].strip()[:60]
            out.errors[key] = out.errors.get(key, 0) + 1
        except Exception as exc:  # MemoryError and RecursionError included: all are crashes here
            out.crash(f"{stage}:{type(exc).__name__}:{str(exc)[:80]}", exc, seed, ops)
    finally:
        out.cases += 1
        dt = time.perf_counter() - t0
        if dt > out.slowest[0]:
            out.slowest = (dt, seed)
        shutil.rmtree(case, ignore_errors=True)
    return outcome, ops


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=10_000, help="cases per loader")
    ap.add_argument("--loaders", default="database,model")
    ap.add_argument("--seed", type=int, default=0, help="first case seed (case i uses seed + i)")
    ap.add_argument("--json", action="store_true", help="print one JSON object only")
    ap.add_argument("--replay", default="", help="LOADER:SEED — run one case and print its mutations and outcome")
    ap.add_argument("--mem-limit-gb", type=float, default=8.0,
                    help="address-space limit, so a runaway allocation is a MemoryError (a crash), not the OOM killer")
    a = ap.parse_args(argv)
    if a.mem_limit_gb > 0:
        limit = int(a.mem_limit_gb * 2 ** 30)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    base = Path(tempfile.mkdtemp(prefix="fuzz-loaders-", dir="/dev/shm" if Path("/dev/shm").is_dir() else None))
    try:
        seeds = make_seeds(base / "seeds")
        from threedeg.model.runtime import DescriptorModel

        m = DescriptorModel.load(seeds[1])
        graphs = crafted_graphs(m.spec.rows, m.spec.cols, m.q_dim, len(m.classes))
        work = base / "work"
        work.mkdir()
        if a.replay:
            loader, seed = a.replay.split(":")
            out = Outcomes()
            outcome, ops = run_case(loader, int(seed), seeds, work, graphs, out)
            print(json.dumps({"loader": loader, "seed": int(seed), "mutations": ops, "outcome": outcome,
                              "crashes": list(out.crashes.values())}, indent=2))
            return 0
        report = {}
        for loader in a.loaders.split(","):
            out = Outcomes()
            t0 = time.perf_counter()
            for i in range(a.cases):
                run_case(loader, a.seed + i, seeds, work, graphs, out)
                if not a.json and sys.stderr.isatty() and i % 100 == 99:
                    print(f"\r{loader}: {i + 1}/{a.cases}", end="", file=sys.stderr)
            report[loader] = out.summary(time.perf_counter() - t0)
            report[loader]["top_errors"] = dict(sorted(out.errors.items(), key=lambda kv: -kv[1])[:12])
        report["onnx_graphs_crafted"] = sorted(graphs)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    if a.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"{'loader':10} {'cases':>7} {'loaded':>7} {'InputError':>10} {'other':>6} {'cases/s':>8}")
        for loader, r in report.items():
            if isinstance(r, dict):
                print(f"{loader:10} {r['cases']:7d} {r['loaded']:7d} {r['InputError']:10d} {r['other']:6d} "
                      f"{r['cases_per_s']:8.1f}")
                for c in r["crashes"]:
                    print(f"  crash ×{c['count']}: {c['type']}: {c['message'][:120]} (--replay {loader}:{c['seed']}: "
                          f"{'; '.join(c['mutations'])})")
        print(json.dumps({k: {f: v[f] for f in ("cases", "loaded", "InputError", "other")}
                          for k, v in report.items() if isinstance(v, dict)}))
    return 1 if any(isinstance(r, dict) and r["other"] for r in report.values()) else 0


if __name__ == "__main__":
    raise SystemExit(main())
