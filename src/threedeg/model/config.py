"""Model configuration shared by training, export and the runtime (numpy only, no torch).

The config is written into the model folder's config.json so that the runtime rebuilds exactly the image
the network was trained on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from threedeg.errors import InputError
from threedeg.labels import CLASSES  # noqa: F401 (the model's classes: runtime, export, training)
from threedeg.lidar import LidarModel, resolve_lidar
from threedeg.projection import RangeImageSpec

VARIANTS = ("oreos", "3deg", "3deg-eq")
FORMAT_VERSION = 1


@dataclass(frozen=True)
class InputEncoding:
    """How a range image becomes network input, inside the ONNX graph (so training and runtime agree).

    Channel 0: log(1 + r) / log(1 + range_max) for a return, 0 for an empty pixel; channel 1: 1 for a
    return, 0 for EMPTY. The mask channel keeps "nothing there" distinct from "very near" (r → 0).
    """

    kind: str = "log-range+mask"
    range_max_m: float = 100.0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> InputEncoding:
        return cls(str(d.get("kind", "log-range+mask")), float(d.get("range_max_m", 100.0)))


@dataclass(frozen=True)
class NetConfig:
    """Network sizes. Defaults follow the paper (conv 64@5×5, 32@3×3, 32@3×3, max pooling, two FC,
    q and w of 64); what it leaves open (FC widths, pooling, padding) is ours, chosen by measurement."""

    variant: str = "3deg"
    conv_channels: tuple[int, int, int] = (64, 32, 32)
    conv_kernels: tuple[int, int, int] = (5, 3, 3)
    # Pooling after each conv as (rows, cols). The eq variant never pools columns (azimuth kept).
    pools: tuple[tuple[int, int], ...] = ((2, 2), (2, 2), (2, 4))
    first_stride_rows: int = 1  # stride of the first conv along elevation (eq: 2 keeps latency low)
    padding: str = "circular"  # along azimuth: "circular" or "zeros" (elevation is always zero-padded)
    fc_hidden: int = 256
    q_dim: int = 64
    w_dim: int = 64  # oreos/3deg: 64-d yaw vector; 3deg-eq: channels per column of w
    yaw_hidden: int = 128
    cls_hidden: int = 64
    gem_p: float = 3.0
    # 3deg-eq: how q pools the per-column features over azimuth, both exactly shift-invariant:
    # "gem" (generalised mean), or "gem+spectrum" (GeM plus the magnitudes of the lowest azimuthal DFT
    # frequencies of each channel, which keep how features are arranged around the sensor).
    q_pool: str = "gem"
    spectrum_freqs: int = 8

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise InputError(f"unknown model variant '{self.variant}': use one of {', '.join(VARIANTS)}")
        if self.q_pool not in ("gem", "gem+spectrum"):
            raise InputError(f"q_pool must be 'gem' or 'gem+spectrum', not '{self.q_pool}'")
        if self.padding not in ("circular", "zeros"):
            raise InputError(f"padding must be 'circular' or 'zeros', not '{self.padding}'")

    @property
    def has_classifier(self) -> bool:
        return self.variant != "oreos"

    @property
    def equivariant(self) -> bool:
        return self.variant == "3deg-eq"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["conv_channels"] = list(self.conv_channels)
        d["conv_kernels"] = list(self.conv_kernels)
        d["pools"] = [list(p) for p in self.pools]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> NetConfig:
        d = dict(d)
        d["conv_channels"] = tuple(int(c) for c in d["conv_channels"])
        d["conv_kernels"] = tuple(int(c) for c in d["conv_kernels"])
        d["pools"] = tuple(tuple(int(x) for x in p) for p in d["pools"])
        return cls(**d)


def default_net_config(variant: str) -> NetConfig:
    if variant == "3deg-eq":
        # Azimuth kept at full resolution (exact shift equivariance); elevation 16 → 8 (stride) → 4 → 2 → 1.
        # q pools GeM + azimuthal spectrum: GeM alone retrieved far worse (docs/tuning.md, "model").
        return NetConfig(variant=variant, pools=((2, 1), (2, 1), (2, 1)), first_stride_rows=2, w_dim=16,
                         q_pool="gem+spectrum")
    return NetConfig(variant=variant)


def default_spec(lidar: LidarModel | str | None = None, cols: int = 360) -> RangeImageSpec:
    """One row per beam, `cols` columns (16 × 360 for a VLP-16: 1° per column)."""
    return RangeImageSpec.beams(resolve_lidar(lidar), cols)


@dataclass(frozen=True)
class ModelConfig:
    net: NetConfig
    spec: RangeImageSpec
    lidar: LidarModel
    encoding: InputEncoding = field(default_factory=InputEncoding)

    @property
    def variant(self) -> str:
        return self.net.variant
