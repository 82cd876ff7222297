"""LiDAR sensor models: beam elevations (or a uniform vertical FOV), columns, range limits.

``--lidar`` everywhere takes a preset name (``vlp16`` …) or a JSON/YAML file with the fields of
``LidarModel`` (docs/design.md, "LiDAR file"). Preset figures are taken from the makers' data sheets.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from threedeg.errors import InputError
from threedeg.io.files import require_regular_file

MAX_BEAMS = 1024
MAX_COLUMNS = 65536
MAX_RANGE_M = 10_000.0

@dataclass(frozen=True)
class LidarModel:
    name: str
    beams: int
    fov_down_deg: float
    fov_up_deg: float
    columns: int
    range_min_m: float
    range_max_m: float
    # Beam elevations in degrees, bottom to top; empty means uniformly spaced over the FOV.
    elevations_deg: tuple[float, ...] = field(default=())

    def __post_init__(self):
        problems = []
        # Upper bounds are physical (no sensor has more): beams and columns size every image made for the sensor.
        if not 1 <= self.beams <= MAX_BEAMS:
            problems.append(f"beams must be in [1, {MAX_BEAMS}]")
        if not 8 <= self.columns <= MAX_COLUMNS:
            problems.append(f"columns must be in [8, {MAX_COLUMNS}]")
        if not self.fov_up_deg > self.fov_down_deg:
            problems.append("fov_up_deg must exceed fov_down_deg")
        if not (-90 <= self.fov_down_deg and self.fov_up_deg <= 90):
            problems.append("the FOV must lie within −90°…+90°")
        if not (0 <= self.range_min_m < self.range_max_m <= MAX_RANGE_M):
            problems.append(f"need 0 ≤ range_min_m < range_max_m ≤ {MAX_RANGE_M:g}")
        if not all(-90 <= e <= 90 for e in self.elevations_deg):
            problems.append("elevations_deg must lie within −90°…+90°")
        if self.elevations_deg and len(self.elevations_deg) != self.beams:
            problems.append(f"elevations_deg has {len(self.elevations_deg)} values for {self.beams} beams")
        if problems:
            raise InputError(f"LiDAR model '{self.name}': " + "; ".join(problems))
        if self.elevations_deg:
            object.__setattr__(self, "elevations_deg", tuple(sorted(float(e) for e in self.elevations_deg)))

    @property
    def fov_deg(self) -> float:
        return self.fov_up_deg - self.fov_down_deg

    def beam_elevations_deg(self) -> np.ndarray:
        """Elevation of each beam, bottom to top."""
        if self.elevations_deg:
            return np.asarray(self.elevations_deg, dtype=float)
        if self.beams == 1:
            return np.array([0.5 * (self.fov_up_deg + self.fov_down_deg)])
        return np.linspace(self.fov_down_deg, self.fov_up_deg, self.beams)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["elevations_deg"] = list(self.elevations_deg)
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = "LiDAR file") -> LidarModel:
        required = ["beams", "fov_down_deg", "fov_up_deg", "columns", "range_min_m", "range_max_m"]
        if not isinstance(d, dict):
            raise InputError(f"{source}: expected a mapping of LiDAR fields")
        missing = [k for k in required if k not in d]
        if missing:
            raise InputError(f"{source}: missing field(s) {', '.join(missing)}")
        try:
            return cls(
                name=str(d.get("name", "custom")),
                beams=int(d["beams"]),
                fov_down_deg=float(d["fov_down_deg"]),
                fov_up_deg=float(d["fov_up_deg"]),
                columns=int(d["columns"]),
                range_min_m=float(d["range_min_m"]),
                range_max_m=float(d["range_max_m"]),
                elevations_deg=tuple(float(e) for e in (d.get("elevations_deg") or ())),
            )
        except (TypeError, ValueError, OverflowError) as exc:  # OverflowError: int(inf)
            if isinstance(exc, InputError):
                raise
            raise InputError(f"{source}: bad LiDAR field value ({exc})") from None

    @classmethod
    def from_file(cls, path: str | Path) -> LidarModel:
        path = Path(path)
        require_regular_file(path)
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: cannot read LiDAR file ({getattr(exc, 'strerror', None) or exc})") from None
        try:
            if path.suffix.lower() == ".json":
                data = json.loads(text)
            else:
                import yaml

                data = yaml.safe_load(text)
        except Exception as exc:
            raise InputError(f"{path}: not valid JSON/YAML ({exc.__class__.__name__})") from None
        return cls.from_dict(data, source=str(path))

    def matches(self, other: LidarModel, tol_deg: float = 0.5) -> bool:
        """Same vertical geometry (beams and elevations) within tol_deg; columns may differ."""
        if self.beams != other.beams:
            return False
        return bool(np.allclose(self.beam_elevations_deg(), other.beam_elevations_deg(), atol=tol_deg))


def _uniform(name, beams, down, up, columns, rmin, rmax) -> LidarModel:
    return LidarModel(name, beams, down, up, columns, rmin, rmax)


# HDL-64E S2: 64 beams from +2.0° to −24.9° (upper block 1/3°, lower block 1/2° spacing).
_HDL64_ELEV = tuple(np.r_[np.linspace(-24.9, -8.83, 32), np.linspace(-8.5, 2.0, 32)].round(3))

PRESETS: dict[str, LidarModel] = {
    # VLP-16: 16 beams −15°…+15° in 2° steps, 0.2° azimuth at 10 Hz → 1800 columns, 0.3–100 m.
    "vlp16": LidarModel("vlp16", 16, -15.0, 15.0, 1800, 0.3, 100.0,
                        tuple(float(e) for e in np.arange(-15, 16, 2))),
    # HDL-32E: 32 beams −30.67°…+10.67° (1.33° spacing), ~0.16° azimuth at 10 Hz, 80–100 m.
    "hdl32e": _uniform("hdl32e", 32, -30.67, 10.67, 2250, 1.0, 100.0),
    "hdl64e": LidarModel("hdl64e", 64, -24.9, 2.0, 2083, 0.9, 120.0, _HDL64_ELEV),
    # Ouster OS0: 90° vertical FOV (±45°), 1024 columns (10 Hz mode), 0.3–50 m (reflectivity-dependent).
    "os0-64": _uniform("os0-64", 64, -45.0, 45.0, 1024, 0.3, 50.0),
    "os0-128": _uniform("os0-128", 128, -45.0, 45.0, 1024, 0.3, 50.0),
    # Ouster OS1: 45° vertical FOV (±22.5°), 1024 columns, 0.3–120 m.
    "os1-64": _uniform("os1-64", 64, -22.5, 22.5, 1024, 0.3, 120.0),
    "os1-128": _uniform("os1-128", 128, -22.5, 22.5, 1024, 0.3, 120.0),
}
ALIASES = {"vlp-16": "vlp16", "velodyne-vlp16": "vlp16", "hdl-32e": "hdl32e", "hdl-64e": "hdl64e",
           "ouster-os0-64": "os0-64", "ouster-os1-64": "os1-64", "ouster-os1-128": "os1-128"}


def resolve_lidar(spec: str | LidarModel | None) -> LidarModel:
    """A preset name, a path to a JSON/YAML LiDAR file, or a LidarModel; None gives the VLP-16."""
    if spec is None:
        return PRESETS["vlp16"]
    if isinstance(spec, LidarModel):
        return spec
    key = str(spec).strip().lower()
    key = ALIASES.get(key, key)
    if key in PRESETS:
        return PRESETS[key]
    path = Path(spec)
    if path.suffix.lower() in (".json", ".yaml", ".yml") or path.exists():
        return LidarModel.from_file(path)
    raise InputError(f"unknown LiDAR '{spec}': use one of {', '.join(PRESETS)} or a JSON/YAML file")
