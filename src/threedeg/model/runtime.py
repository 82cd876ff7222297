"""The model at run time: numpy + onnxruntime only (never torch), loaded from a model folder.

A model folder (written by threedeg.model.export) holds config.json (variant, image spec, LiDAR, input
encoding, net sizes, format version, sha256 of every other file), descriptor.onnx, yaw_head.onnx
(oreos/3deg), classifier.onnx (when present), weights.safetensors and MODEL_CARD.md. Loading checks every
hash, so a tampered or mixed-up folder is refused rather than silently giving wrong places.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from threedeg.errors import InputError
from threedeg.lidar import MAX_RANGE_M, LidarModel
from threedeg.model.config import CLASSES, FORMAT_VERSION, VARIANTS, InputEncoding, NetConfig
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
    # Fatal only: a graph that fails is an exception turned into one line; its log lines would break that line.
    opts.log_severity_level = 4
    try:
        # onnxruntime prints its provider fallback notice to stdout (which may be locate's JSON) for a bad file
        with contextlib.redirect_stdout(io.StringIO()):
            return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise InputError(f"{path}: not a loadable ONNX model ({exc.__class__.__name__})") from None


# The files the runtime gives a meaning to. One of them in the folder but not in the manifest is a mixed-up
# folder (refused); any other unlisted file or folder (notes, training checkpoints) is never opened, so it may stay.
RUNTIME_FILES = ("descriptor.onnx", "yaw_head.onnx", "classifier.onnx", "weights.safetensors")
# Physical ranges of config.json's values (no hash covers config.json itself, and the image size alone decides
# what every projection and inference allocates: cols 1e8 grew to 23.6 GB before this bound).
IMAGE_ROWS = (1, 1024)
IMAGE_COLS = (8, 16384)
MAX_FEATURES = 65536  # q_dim, w_dim
MAX_CLASSES = 64
_SHA256_HEX = frozenset("0123456789abcdef")


def _manifest(folder: Path, config: dict) -> dict[str, str]:
    """config.json's `files` (plain file names of this folder → sha256), every entry an existing regular file,
    and no runtime file present but unlisted."""
    cfg_path = folder / "config.json"
    files = config["files"]
    if not isinstance(files, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
        raise InputError(f"{cfg_path}: 'files' must map file names to sha256 strings")
    for name, digest in files.items():
        if name in ("", ".", "..", "config.json") or "/" in name or "\\" in name:
            raise InputError(f"{cfg_path}: 'files' lists {name!r}, not a file of the model folder")
        if len(digest) != 64 or not set(digest) <= _SHA256_HEX:
            raise InputError(f"{cfg_path}: the sha256 of {name} is not 64 hex digits")
        if not (folder / name).is_file():
            raise InputError(f"{folder / name}: missing from the model folder (or not a regular file)")
    for name in RUNTIME_FILES:
        if name not in files and (folder / name).exists():
            raise InputError(f"{folder / name}: not in config.json's manifest (mixed-up model folder)")
    return files


def integer_in(value, lo: int, hi: int, what: str) -> int:
    """`value` if it is an integer (not a bool) in [lo, hi]; ValueError naming `what` otherwise."""
    if type(value) is not int or not lo <= value <= hi:
        raise ValueError(f"{what} must be an integer in [{lo}, {hi}], not {value!r}")
    return value


def number_in(value, lo: float, hi: float, what: str) -> float:
    """float(`value`) if it is a number (not a bool) in [lo, hi] (NaN is not); ValueError naming `what` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= float(value) <= hi:
        raise ValueError(f"{what} must be a number in [{lo:g}, {hi:g}], not {value!r}")
    return float(value)


def _check_config(config: dict) -> None:
    """Every value of config.json the runtime uses, within its physical range (ValueError/TypeError else)."""
    image = config["image"]
    if not isinstance(image, dict):
        raise TypeError("'image' is not a mapping")
    rows = integer_in(image.get("rows"), *IMAGE_ROWS, "image.rows")
    integer_in(image.get("cols"), *IMAGE_COLS, "image.cols")
    down = number_in(image.get("fov_down_deg"), -90.0, 90.0, "image.fov_down_deg")
    up = number_in(image.get("fov_up_deg"), -90.0, 90.0, "image.fov_up_deg")
    if not up > down:
        raise ValueError(f"image.fov_up_deg ({up}) must exceed fov_down_deg ({down})")
    rmin = number_in(image.get("range_min_m", 0.0), 0.0, MAX_RANGE_M, "image.range_min_m")
    rmax = number_in(image.get("range_max_m", MAX_RANGE_M), 0.0, MAX_RANGE_M, "image.range_max_m")
    if not rmax > rmin:
        raise ValueError(f"image.range_max_m ({rmax}) must exceed range_min_m ({rmin})")
    elev = image.get("row_elevations_deg", [])
    if not isinstance(elev, list) or len(elev) not in (0, rows):
        raise ValueError(f"image.row_elevations_deg must list one elevation per row ({rows}) or none")
    for e in elev:
        number_in(e, -90.0, 90.0, "image.row_elevations_deg[…]")
    encoding = config.get("encoding", {})
    if not isinstance(encoding, dict):
        raise TypeError("'encoding' is not a mapping")
    if encoding.get("kind", "log-range+mask") != "log-range+mask":
        raise ValueError(f"encoding.kind {encoding.get('kind')!r} is not 'log-range+mask'")
    number_in(encoding.get("range_max_m", 100.0), 1e-3, MAX_RANGE_M, "encoding.range_max_m")
    net = config.get("net", {})
    if not isinstance(net, dict):
        raise TypeError("'net' is not a mapping")
    if net:
        _check_net(net, config["variant"])
    classes = config.get("classes", list(CLASSES))
    if (not isinstance(classes, list) or not 1 <= len(classes) <= MAX_CLASSES
            or not all(isinstance(c, str) and 0 < len(c) <= 64 for c in classes) or len(set(classes)) != len(classes)):
        raise ValueError(f"'classes' must list 1 to {MAX_CLASSES} distinct names")


def _check_net(net: dict, variant: str) -> None:
    """config.json's network sizes (read by fine-tuning to rebuild the network): the variant's, in range."""
    if net.get("variant", variant) != variant:
        raise ValueError(f"net.variant {net.get('variant')!r} is not the model's variant {variant!r}")
    for key in ("q_dim", "w_dim", "fc_hidden", "yaw_hidden", "cls_hidden"):
        if key in net:
            integer_in(net[key], 1, MAX_FEATURES, f"net.{key}")
    for key, hi in (("conv_channels", 4096), ("conv_kernels", 31)):
        if key in net and (not isinstance(net[key], list) or len(net[key]) != 3):
            raise ValueError(f"net.{key} must list 3 integers")
        for v in net.get(key, []):
            integer_in(v, 1, hi, f"net.{key}[…]")
    pools = net.get("pools", [])
    if not isinstance(pools, list) or len(pools) > 3 or not all(isinstance(p, list) and len(p) == 2 for p in pools):
        raise ValueError("net.pools must list up to 3 (rows, cols) pairs")
    for p in pools:
        integer_in(p[0], 1, 64, "net.pools[…]")
        integer_in(p[1], 1, 64, "net.pools[…]")
    if "first_stride_rows" in net:
        integer_in(net["first_stride_rows"], 1, 64, "net.first_stride_rows")
    if "spectrum_freqs" in net:
        integer_in(net["spectrum_freqs"], 0, MAX_FEATURES, "net.spectrum_freqs")
    if "gem_p" in net:
        number_in(net["gem_p"], 1e-3, 100.0, "net.gem_p")
    NetConfig.from_dict(net)  # unknown keys (TypeError), padding and q_pool names (InputError)


def _declared(session, path: Path, inputs: dict, outputs: dict) -> None:
    """The graph's declared inputs are exactly `inputs` and it has at least `outputs` (name → shape per item,
    None: any), all float tensors; symbolic dimensions are left to the probe."""
    def check(args, want, kind, exact):
        have = {a.name: a for a in args}
        if (set(have) != set(want)) if exact else not set(want) <= set(have):
            raise InputError(f"{path}: the graph's {kind} are {sorted(have)}, a threedeg model's are {sorted(want)}")
        for name, shape in want.items():
            arg = have[name]
            dims = list(arg.shape) if arg.shape is not None else None
            if arg.type != "tensor(float)" or (shape is not None and dims is not None and (
                    len(dims) != 1 + len(shape)
                    or any(isinstance(d, int) and d != s for d, s in zip(dims[1:], shape)))):
                raise InputError(f"{path}: {kind[:-1]} '{name}' is {arg.type} {dims}, config.json says "
                                 f"float [batch, {', '.join(map(str, shape))}]")
    check(session.get_inputs(), inputs, "inputs", True)
    check(session.get_outputs(), outputs, "outputs", False)


def _probe(session, path: Path, names: list[str], feeds: dict) -> list[np.ndarray]:
    """One inference; its outputs must be finite float arrays."""
    try:
        outs = session.run(names, feeds)
    except Exception as exc:  # onnxruntime raises its own (pybind) classes for a graph that cannot run
        raise InputError(f"{path}: the graph does not run on the input config.json describes "
                         f"({exc.__class__.__name__})") from None
    outs = [np.asarray(o) for o in outs]
    for name, out in zip(names, outs):
        if out.dtype != np.float32 or not np.isfinite(out).all():
            raise InputError(f"{path}: output '{name}' is not finite float32 on a probe image")
    return outs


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
        """Load a model folder (None: the shipped default). InputError for a missing, incomplete, tampered or
        inconsistent folder: every file it reads is in config.json's sha256 manifest, every config value
        within its physical range (checked before anything is allocated for it), and the graphs' inputs and
        outputs agree with config.json (declared shapes, then one probe inference)."""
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
        if type(config["format_version"]) is not int or config["format_version"] != FORMAT_VERSION:
            raise InputError(f"{cfg_path}: model format version {config['format_version']!r} "
                             f"(this threedeg reads version {FORMAT_VERSION})")
        if not isinstance(config["variant"], str) or config["variant"] not in VARIANTS:
            raise InputError(f"{cfg_path}: unknown variant {config['variant']!r}")
        files = _manifest(folder, config)
        needed = ["descriptor.onnx"] + ([] if config["variant"] == "3deg-eq" else ["yaw_head.onnx"])
        for name in needed:
            if name not in files:
                raise InputError(f"{cfg_path}: lists no {name}")
        # A config.json from a stranger (no hash covers it): odd values must fail as one line, not reach a
        # constructor's traceback or an allocation sized by them.
        try:
            _check_config(config)
        except (TypeError, ValueError, KeyError, AttributeError) as exc:  # InputError too (a ValueError)
            raise InputError(f"{cfg_path}: unexpected value ({exc})") from None
        for name, digest in files.items():
            if sha256_file(folder / name) != digest:
                raise InputError(f"{folder / name}: sha256 does not match config.json "
                                 "(tampered or mixed-up model folder)")
        try:
            return cls(folder, config)
        except InputError:
            raise
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise InputError(f"{cfg_path}: unexpected value ({exc})") from None

    def _open_sessions(self):
        self._desc = _session(self.folder / "descriptor.onnx", self._threads)
        self._yaw = (_session(self.folder / "yaw_head.onnx", self._threads)
                     if "yaw_head.onnx" in self.files else None)
        self._cls = (_session(self.folder / "classifier.onnx", self._threads) if self.has_classifier else None)
        if not hasattr(self, "q_dim"):
            self.q_dim, self.w_shape = self._check_graphs()

    def _check_graphs(self) -> tuple[int, tuple[int, ...]]:
        """(Dq, w's shape per image) of the graphs, after checking their declared inputs and outputs against
        config.json and one probe inference (a wall 5 m away all round) for output shapes and finiteness:
        another valid ONNX graph put in a model folder and re-hashed is refused here, not at the first scan."""
        net = self.config.get("net") or {}
        rows, cols = self.spec.shape
        eq = self.variant == "3deg-eq"
        want_q = net.get("q_dim")
        want_w = None if "w_dim" not in net else ((net["w_dim"], cols) if eq else (net["w_dim"],))
        desc = self.folder / "descriptor.onnx"
        _declared(self._desc, desc, {"image": (rows, cols)}, {"q": None if want_q is None else (want_q,),
                                                              "w": want_w})
        image = np.full((1, rows, cols), 5.0, dtype=np.float32)
        q, w = _probe(self._desc, desc, ["q", "w"], {"image": image})
        if q.shape[:1] != (1,) or q.ndim != 2 or (want_q is not None and q.shape[1] != want_q):
            raise InputError(f"{desc}: q is {q.shape[1:]} per image, config.json says ({want_q},)")
        if w.shape[:1] != (1,) or w.ndim != (3 if eq else 2) or (want_w is not None and w.shape[1:] != want_w) \
                or (eq and w.shape[2] != cols):
            raise InputError(f"{desc}: w is {w.shape[1:]} per image, config.json says {want_w or 'another shape'}")
        if self._cls is not None:
            path = self.folder / "classifier.onnx"
            _declared(self._cls, path, {"q": (q.shape[1],)}, {"probs": (len(self.classes),)})
            (probs,) = _probe(self._cls, path, ["probs"], {"q": q})
            if probs.shape != (1, len(self.classes)) or not ((probs >= 0) & (probs <= 1)).all():
                raise InputError(f"{path}: gives {probs.shape[1:]} probabilities in [0, 1] per place, config.json "
                                 f"lists {len(self.classes)} classes")
        if self._yaw is not None:
            path = self.folder / "yaw_head.onnx"
            _declared(self._yaw, path, {"w_query": w.shape[1:], "w_candidate": w.shape[1:]}, {"cos_sin": (2,)})
            (cs,) = _probe(self._yaw, path, ["cos_sin"], {"w_query": w, "w_candidate": w})
            if cs.shape != (1, 2):
                raise InputError(f"{path}: cos_sin is {cs.shape[1:]} per pair, not (2,)")
        return int(q.shape[1]), tuple(int(d) for d in w.shape[1:])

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
