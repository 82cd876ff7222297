"""The model at run time: numpy + onnxruntime only (never torch), loaded from a model folder.

A model folder (written by threedeg.model.export) holds config.json (variant, image spec, LiDAR, input
encoding, net sizes, format version, sha256 of every other file), descriptor.onnx, yaw_head.onnx
(oreos/3deg), classifier.onnx (when present), weights.safetensors and MODEL_CARD.md. Loading checks every
hash, so a tampered or mixed-up folder is refused rather than silently giving wrong places.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from threedeg.errors import InputError
from threedeg.lidar import LidarModel
from threedeg.model.config import CLASSES, FORMAT_VERSION, VARIANTS, InputEncoding
from threedeg.model.yaw import YawEstimate, yaw_from_features, yaw_from_head
from threedeg.projection import RangeImageSpec, project

__all__ = ["DEFAULT_MODEL_DIR", "DescriptorModel", "Descriptors", "YawEstimate", "sha256_file"]

DEFAULT_MODEL_DIR = Path(__file__).resolve().parent.parent / "data" / "models" / "default"
# Images per onnxruntime call when describing many places. One: a 16 × 360 image's activations (the first
# conv's output alone is 0.75 MB) stay in the core's cache only one image at a time, so larger batches are
# slower per image on the CPU provider: 1.02 / 1.06 / 1.13 / 1.68 ms per image at 1 / 2 / 4 / 64 for 3deg-eq
# (CPU time, 1 thread, 128 map images; 3deg and oreos alike).
BATCH = 1


@dataclass
class Descriptors:
    q: np.ndarray  # (B, Dq) float32, L2-normalised
    w: np.ndarray  # (B, Dw) or (B, C, W) float32
    class_probs: np.ndarray | None  # (B, 3) over CLASSES, or None


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _session(path: Path, threads: int):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, int(threads))
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise InputError(f"{path}: not a loadable ONNX model ({exc.__class__.__name__})") from None


class DescriptorModel:
    """A loaded model folder; see DescriptorModel.load."""

    def __init__(self, folder: Path, config: dict, threads: int = 1):
        self.folder = folder
        self.config = config
        self.variant: str = config["variant"]
        self.lidar: LidarModel = LidarModel.from_dict(config["lidar"], source=str(folder / "config.json"))
        self.spec: RangeImageSpec = RangeImageSpec.from_dict(config["image"])
        self.encoding = InputEncoding.from_dict(config.get("encoding", {}))
        self.files: dict = config["files"]
        self.has_classifier: bool = "classifier.onnx" in self.files
        self.classes = tuple(config.get("classes", CLASSES))
        self._threads = threads
        self._open_sessions()

    # -- loading ---------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path | None = None) -> DescriptorModel:
        """Load a model folder (None: the shipped default). InputError for a missing, incomplete or
        tampered folder."""
        folder = Path(path) if path is not None else DEFAULT_MODEL_DIR
        cfg_path = folder / "config.json"
        if not folder.is_dir():
            raise InputError(f"{folder}: not a model folder (no such directory)")
        if not cfg_path.is_file():
            raise InputError(f"{folder}: not a model folder (no config.json)")
        try:
            config = json.loads(cfg_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise InputError(f"{cfg_path}: not valid JSON") from None
        if not isinstance(config, dict):
            raise InputError(f"{cfg_path}: expected a JSON object")
        missing = [k for k in ("format_version", "variant", "lidar", "image", "files") if k not in config]
        if missing:
            raise InputError(f"{cfg_path}: missing field(s) {', '.join(missing)}")
        if config["format_version"] != FORMAT_VERSION:
            raise InputError(f"{cfg_path}: model format version {config['format_version']} "
                             f"(this threedeg reads version {FORMAT_VERSION})")
        if config["variant"] not in VARIANTS:
            raise InputError(f"{cfg_path}: unknown variant '{config['variant']}'")
        needed = ["descriptor.onnx"] + ([] if config["variant"] == "3deg-eq" else ["yaw_head.onnx"])
        files = config["files"]
        if not isinstance(files, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                                  for k, v in files.items()):
            raise InputError(f"{cfg_path}: 'files' must map file names to sha256 strings")
        for name in needed:
            if name not in files:
                raise InputError(f"{cfg_path}: lists no {name}")
        for name, digest in files.items():
            p = folder / name
            if not p.is_file():
                raise InputError(f"{p}: missing from the model folder")
            if sha256_file(p) != digest:
                raise InputError(f"{p}: sha256 does not match config.json (tampered or mixed-up model folder)")
        # A config.json from a stranger: odd values must fail as one line, not reach a constructor's traceback.
        try:
            image = config["image"]
            if not isinstance(image, dict):
                raise TypeError("'image' is not a mapping")
            if int(image.get("rows", 0)) < 1 or int(image.get("cols", 0)) < 8:
                raise ValueError(f"image rows must be ≥ 1 and cols ≥ 8, not {image.get('rows')}×{image.get('cols')}")
            return cls(folder, config)
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise InputError(f"{cfg_path}: unexpected value ({exc})") from None

    def _open_sessions(self):
        self._desc = _session(self.folder / "descriptor.onnx", self._threads)
        self._yaw = (_session(self.folder / "yaw_head.onnx", self._threads)
                     if "yaw_head.onnx" in self.files else None)
        self._cls = (_session(self.folder / "classifier.onnx", self._threads) if self.has_classifier else None)

    def set_threads(self, n: int) -> None:
        """onnxruntime intra-op threads (default 1: latency on the robot's CPU)."""
        self._threads = max(1, int(n))
        self._open_sessions()

    # -- inference -------------------------------------------------------------------------------------
    def image(self, points_local: np.ndarray) -> np.ndarray:
        """(rows, cols) float32 range image of a sensor-frame cloud, EMPTY (−1) where no return."""
        return project(np.asarray(points_local, dtype=np.float32), self.spec)

    def describe(self, images: np.ndarray) -> Descriptors:
        """Descriptors of (B, rows, cols) range images (a single (rows, cols) image is taken as B = 1)."""
        images = np.asarray(images, dtype=np.float32)
        if images.ndim == 2:
            images = images[None]
        if images.shape[1:] != self.spec.shape:
            raise InputError(f"range images are {images.shape[1:]}, the model takes {self.spec.shape}")
        qs, ws, ps = [], [], []
        for start in range(0, len(images), BATCH):
            q, w = self._desc.run(["q", "w"], {"image": np.ascontiguousarray(images[start:start + BATCH])})
            qs.append(q)
            ws.append(w)
            if self._cls is not None:
                ps.append(self._cls.run(["probs"], {"q": q})[0])
        if not qs:
            raise InputError("describe: no images given")
        probs = np.concatenate(ps).astype(np.float32) if ps else None
        return Descriptors(np.concatenate(qs).astype(np.float32), np.concatenate(ws).astype(np.float32), probs)

    def yaw(self, w_query: np.ndarray, w_candidates: np.ndarray) -> YawEstimate:
        """δθ (K,) with T_place_query ≈ R_z(δθ) for one query's w against K places' w.

        3deg-eq: peak of the circular correlation (score = peak height, second peak as a second hypothesis);
        oreos/3deg: the yaw head on (w_query, w_candidate) in that order, decoded with atan2.
        """
        wq = np.asarray(w_query, dtype=np.float32)
        wc = np.asarray(w_candidates, dtype=np.float32)
        if wc.ndim == wq.ndim:
            wc = wc[None]
        if self._yaw is None:
            return yaw_from_features(wq, wc)
        cs = self._yaw.run(["cos_sin"], {"w_query": np.repeat(wq[None], len(wc), axis=0),
                                         "w_candidate": np.ascontiguousarray(wc)})[0]
        return YawEstimate(yaw_from_head(cs))

    def matches_lidar(self, lidar: LidarModel) -> bool:
        """Whether scans of `lidar` fit this model's image (same beams and elevations)."""
        return self.lidar.matches(lidar)

    def __repr__(self) -> str:
        return f"DescriptorModel({self.folder}, variant={self.variant}, image={self.spec.shape})"
