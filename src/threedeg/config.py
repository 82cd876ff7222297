"""Settings: the typed groups every command runs with, and their YAML form.

``threedeg config`` prints ``Settings()`` as YAML; ``--config FILE`` reads such a file back (any subset of
the keys; the rest keep their defaults). An unknown key or a value of the wrong type is bad input. A database
records the settings it was built with, an evaluation report those it ran with. Why each default is what it
is (the measurements behind it) is in docs/tuning.md, keyed by group and field.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from threedeg.clean import CleaningConfig
from threedeg.errors import InputError
from threedeg.partition import PartitionConfig
from threedeg.refine import RefineConfig, VerificationConfig


@dataclass(frozen=True)
class SearchConfig:
    """Rank the hypotheses (place × yaw) and register the best until one is confidently verified."""

    min_points: int = 100  # a cleaned scan with fewer points in range is bad input
    candidate_pool: int = 100  # places nearest in q that bring seeds (at least top_k)
    descriptor_weight: float = 1.0  # pre-score penalty per unit of descriptor distance beyond the nearest
    max_attempts: int = 12  # registrations before giving up
    use_second_yaw: bool = True  # the yaw head's second peak also brings a seed
    second_yaw_apart_deg: float = 20.0  # …unless it is this close to the yaw or its half turn
    prescore_points: int = 300  # scan points the cheap overlap tests look at
    prescore_m: float = 1.0  # "near the map" radius of the pre-score
    # A place's seed lies as far from the scan as the scan from the place (a query off the trajectory, places
    # metres apart), and a seed metres off overlaps less than a wrong place's: each seed is also pre-scored moved
    # on a horizontal grid of prescore_shift_step_m (a multiple of prescore_m / 2, the grid's cell) out to
    # prescore_shift_m, and moved where that overlaps more by prescore_shift_gain at least.
    prescore_shift_m: float = 1.5  # 0: off
    prescore_shift_step_m: float = 1.5
    prescore_shift_gain: float = 0.05
    prescore_shift_points: int = 150  # probe points the shifts are scored on
    min_prescore: float = 0.25  # a seed overlapping less than this is hopeless: stop
    same_seed_m: float = 0.5  # a seed this near an earlier registration's result is skipped
    same_seed_deg: float = 3.0
    give_up_below: float = 0.4  # probe fitness before the fine stage under which a registration stops
    confident_fitness: float = 0.85  # accept at once a verified pose this good
    settle_attempts: int = 3  # …otherwise, with a verified pose in hand, stop once this many registrations ran
    max_shift_m: float = 15.0  # a pose this far from its place slid along a corridor: rejected
    # After this many registrations without a verified pose, the next seeds (up to coarse_seeds, one per
    # basin) are re-ordered by the fit of a few coarse VGICP steps each: where the descriptor and the pre-score
    # both mislead (another map style, a tunnel near the map from anywhere), the right seed comes first.
    coarse_after: int = 2  # 0: off
    coarse_seeds: int = 48
    coarse_apart_m: float = 0.5  # seeds nearer than this (and turned less than coarse_apart_deg) count once
    coarse_apart_deg: float = 3.0
    coarse_voxel_m: float = 1.5  # the scan thinned to this
    coarse_resolution_m: float = 2.0  # VGICP voxels
    coarse_iterations: int = 3
    coarse_probe_points: int = 150  # fit measured on this many scan points
    stop_when_degenerate: bool = True  # a fitting but degenerate pose ends the search
    # Off the trajectory: when no place seed verifies, the best places' seeds are moved on a grid this wide.
    reach_m: float = 5.0  # 0: off
    reach_step_m: float = 1.5  # grid step: within the coarse registration's basin
    reach_places: int = 10  # the best-ranked places whose seeds are moved
    reach_attempts: int = 8  # registrations of moved seeds at most
    # When nothing verified still: the best places turned in steps, where the yaw head missed by more than the
    # registration's basin (a drifted map's yaw features), coarse-ordered (coarse_*).
    sweep_places: int = 2  # the best-ranked places turned
    sweep_step_deg: float = 30.0  # the turns' step (yaws within half a step of a tried seed are left out)
    sweep_attempts: int = 6  # registrations of turned seeds at most (0: off)
    # When nothing verified still: the places after the pool in q, to wide_pool, coarse-ordered (coarse_*).
    wide_pool: int = 400  # ≤ candidate_pool: off
    wide_attempts: int = 4  # registrations of their seeds at most
    max_height_offset_m: float = 5.0  # largest seed height correction (scan vs place floor height)
    height_deadband_m: float = 0.3  # floor heights closer than this count as equal
    yaw_consensus_sigma_m: float = 0.0  # 3deg-eq: sum the trajectory neighbours' correlations (0: off)
    spectra_cache_mb: float = 64.0  # keep the places' yaw spectra up to this size
    refiner: str = "engine"  # "engine", or "paper" (the authors' settings, for comparison only)

    def __post_init__(self):
        if self.refiner not in ("engine", "paper"):
            raise ValueError(f"refiner must be 'engine' or 'paper', not {self.refiner!r}")
        cells = self.prescore_shift_step_m / (self.prescore_m / 2.0) if self.prescore_m > 0 else 0.0
        if self.prescore_shift_m < 0 or self.prescore_shift_step_m <= 0 or abs(cells - round(cells)) > 1e-6:
            raise ValueError("prescore_shift_m must be ≥ 0 and prescore_shift_step_m a positive multiple of "
                             f"prescore_m / 2 ({self.prescore_m / 2:g} m), not {self.prescore_shift_step_m:g}")
        if self.prescore_shift_points < 1:
            raise ValueError(f"prescore_shift_points must be ≥ 1, not {self.prescore_shift_points}")


@dataclass(frozen=True)
class RivalConfig:
    """After a pose is accepted, register a few seeds away from it: a map that repeats itself is ambiguous."""

    attempts: int = 2  # rival registrations at most
    candidates: int = 8  # untried seeds away from the accepted pose whose exact overlap is compared
    seed_m: float = 4.0  # a seed nearer than this (and turned less than seed_deg) converges to the same pose
    seed_deg: float = 45.0
    descriptor_margin: float = 0.3  # a rival's place is at most this much farther from the scan in q
    prescore_ratio: float = 0.8  # a rival seed must overlap the scan this well relative to the accepted seed
    give_up: float = 0.7  # a rival registration stops early below this share of the accepted fitness
    apart_m: float = 1.0  # poses farther apart than this (or apart_deg) are different answers
    apart_deg: float = 10.0
    ambiguity_ratio: float = 0.95  # a different pose fitting this well relative to the best: ambiguous
    near_miss_fitness: float = 0.8  # a rejected pose fitting this well can still be a rival
    # The accepted pose slid sideways: a map that repeats on a grid (room and pillar) fits the scan one period
    # over, at a place the descriptor never ranked. Shifts up to shift_m, on a shift_step_m grid, pre-scored.
    shift_m: float = 15.0
    shift_step_m: float = 1.0
    shift_attempts: int = 2  # shifted registrations at most (beside ``attempts``)
    shift_candidates: int = 12  # best pre-scored shifts whose exact overlap is compared
    shift_probe_points: int = 100  # scan points the shifts are pre-scored on
    # A grid alias is a translation of the whole view: it overlaps the scan before registration nearly as well
    # as the answer does, where a drift's own shifted views (a tunnel moved along its axis) overlap less.
    shift_overlap_ratio: float = 0.95


@dataclass(frozen=True)
class CalibrationConfig:
    """How ``build-db`` measures this map's fitness of right and wrong poses (threedeg.calibrate)."""

    places: int = 40  # sample places, evenly along the trajectory
    view_offset_m: float = 2.0  # a view's sensor is moved up to this far from its place
    noise_m: float = 0.015  # Gaussian noise on the view's points (a LiDAR's range noise)
    dropout: float = 0.2  # share of the view's points dropped
    clutter: float = 0.03  # returns added short of the walls (people, dust), as a share of the points
    seed_error_m: float = 0.5  # a right seed's distance from the view's true pose
    seed_error_deg: float = 5.0
    right_m: float = 0.3  # a registration this near the truth is a right pose
    right_deg: float = 2.0
    wrong_min_m: float = 5.0  # a wrong seed lies this far from the truth at least
    wrong_per_place: int = 3  # the engine's best-ranked far seeds registered per view
    wrong_quantile: float = 0.99  # the gate sits above this quantile of the wrong poses' fitness…
    margin: float = 0.03  # …by this much,
    right_quantile: float = 0.05  # and no lower than this quantile of the right poses' fitness…
    right_margin: float = 0.05  # …less this
    rmse_quantile: float = 0.95  # the residual bound: this quantile of the right poses' residuals…
    rmse_factor: float = 1.25  # …times this (never below verification.fallback_max_rmse_m)
    lambda_quantile: float = 0.05  # the degeneracy bound: this quantile of the right poses' λ_min…
    lambda_factor: float = 0.8  # …times this, within [lambda_floor, verification.fallback_min_lambda]
    lambda_floor: float = 0.025  # a featureless straight corridor's poses have λ_min ≤ 0.021
    min_gate: float = 0.6  # never trust a pose with fewer inliers than this, whatever the map
    max_gate: float = 0.95  # a map whose wrong poses fit better than this is left to the rival search
    min_samples: int = 5  # right poses needed for a calibration


@dataclass(frozen=True)
class BuildConfig:
    """How ``build-db`` turns a map and its trajectory into places."""

    spacing_m: float = 0.0  # keep trajectory poses at least this far apart (0: all)
    batch_size: int = 16  # places per describe() call while building
    min_fov_overlap: float = 0.5  # the model's image must cover this share of the scan LiDAR's vertical FOV


@dataclass(frozen=True)
class Settings:
    search: SearchConfig = field(default_factory=SearchConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    rivals: RivalConfig = field(default_factory=RivalConfig)
    registration: RefineConfig = field(default_factory=RefineConfig)
    partition: PartitionConfig = field(default_factory=PartitionConfig)
    build: BuildConfig = field(default_factory=BuildConfig)
    cleaning: CleaningConfig = field(default_factory=CleaningConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)

    def replace(self, **groups) -> Settings:
        """A copy with fields of groups changed: ``s.replace(search={"max_attempts": 4})``."""
        changed = {name: dataclasses.replace(getattr(self, name), **values) for name, values in groups.items()}
        return dataclasses.replace(self, **changed)

    def to_dict(self) -> dict:
        """Plain values that JSON can hold (an infinite range is the string "inf"; from_dict reads it back)."""
        return to_plain(self, json_safe=True)

    @classmethod
    def from_dict(cls, data, source: str = "config") -> Settings:
        """Settings from nested plain values; InputError naming ``source`` and the key for anything unexpected."""
        try:
            return from_plain(cls, data, "")
        except _SettingError as exc:
            raise InputError(f"{source}: {exc}") from None


# ------------------------------------------------------------------------------------- plain ⇄ typed
def to_plain(obj, json_safe: bool = False):
    """A dataclass as nested dicts, lists and numbers; ``json_safe``: infinities as "inf" / "-inf" strings."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name), json_safe) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_plain(v, json_safe) for v in obj]
    if json_safe and isinstance(obj, float) and math.isinf(obj):
        return "inf" if obj > 0 else "-inf"
    return obj


class _SettingError(ValueError):
    """A bad value at a key path ("search.max_attempts: expected an integer …")."""


def _key(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def from_plain(cls, data, where: str = ""):
    """``cls`` (a dataclass) from nested plain values; _SettingError naming the key for anything unexpected."""
    import difflib

    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise _SettingError(f"{where or 'settings'}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    for key in data:
        if key not in names:
            near = difflib.get_close_matches(str(key), names, n=1)
            hint = f" (did you mean '{_key(where, near[0])}'?)" if near else f" (known: {', '.join(names)})"
            raise _SettingError(f"unknown key '{_key(where, str(key))}'{hint}")
    values = {name: _coerce(hints[name], value, _key(where, name)) for name, value in data.items()}
    try:
        return cls(**values)
    except (InputError, TypeError, ValueError) as exc:
        raise _SettingError(f"{where or 'settings'}: {exc}") from None


def _coerce(tp, value, where: str):
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        return _coerce(next(a for a in args if a is not type(None)), value, where)
    if dataclasses.is_dataclass(tp):
        return from_plain(tp, value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise _SettingError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise _SettingError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is bool:
        if not isinstance(value, bool):
            raise _SettingError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _SettingError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str) and value.strip().lower() in (".inf", "inf", "+.inf", "-.inf", "-inf"):
            return -math.inf if value.strip().startswith("-") else math.inf
        if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
            raise _SettingError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise _SettingError(f"{where}: expected a string, got {value!r}")
        return value
    raise _SettingError(f"{where}: unsupported setting type {tp}")  # a new field type needs a rule here


# ----------------------------------------------------------------------------------------- YAML
def dump_yaml(settings: Settings) -> str:
    import yaml

    header = "# threedeg settings (threedeg config): every key is optional; docs/tuning.md says why each default\n"
    return header + yaml.safe_dump(to_plain(settings), sort_keys=False, default_flow_style=False, width=100)


def load_settings(path: str | Path | None) -> Settings:
    """The settings of a ``--config`` file (None: the defaults)."""
    if path is None:
        return Settings()
    import yaml

    from threedeg.io.files import require_regular_file

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such config file")
    require_regular_file(path)
    size = path.stat().st_size
    if size > 1 << 20:
        raise InputError(f"{path}: a config file of {size} bytes is not a settings file")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise InputError(f"{path}: not UTF-8 text") from None
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    return Settings.from_dict(data, source=str(path))


def cmd_config() -> int:
    """``threedeg config``: the full default settings as YAML on stdout."""
    print(dump_yaml(Settings()), end="")
    return 0
