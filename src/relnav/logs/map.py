"""The log map (``MAP.toml``): where each stream of a log is, in which frame and unit.

Strict: an unknown table or key, or a value of the wrong type, is a :class:`~relnav.errors.ConfigError`
naming it (``target_imu.p_TI``).  Every table and key is optional; :func:`defaults_for` fills in what a
format's logs usually hold (PX4's ``sensor_combined``, ArduPilot's ``IMU``, the one ``sensor_msgs/Imu`` topic
of a bag...).  Layout (see docs/logs.md)::

    time_unit = "s"                # CSV/Parquet logs only: s, ms, us, ns
    [uav_imu]
    source = "/uav/imu"            # ROS topic, ULog topic, DataFlash message, or CSV column prefix
    frame = "flu"                  # "flu" (ROS REP-103) or "frd" (PX4, ArduPilot, relnav's own CSV)
    instance = 0                   # ULog multi-instance id / DataFlash IMU instance
    [target_imu]
    source = "/pad/imu"            # or "static" / "level" (a pad without an IMU)
    frame = "flu"
    log = "pad.ulg"                # optional second log holding the target IMU (its own clock)
    R_TI = [[1,0,0],[0,1,0],[0,0,1]]   # target IMU axes (after the frame conversion) in the pad frame T
    p_TI = [0, 0, 0]               # target IMU position in T [m]
    clock_offset = 0.12            # optional: fix the second log's clock instead of estimating it [s]
    clock_drift_ppm = 20           # optional: its linear drift [ppm]
    max_clock_offset = 1.0         # search range of the estimated offset [s]
    [vision]
    source = "/camera/pad_pose"
    kind = "pad_pose"              # pad_pose, landing_target, corners, image, bearing_normal
    time_unit = "s"                # CSV sources only
    log = "detections.csv"         # optional: vision in its own file (same clock as the log)
    pad_frame_rotation = [[...]]   # pad_pose / landing_target: R_DT, relnav's T in the detector's tag frame D
    use_range = false              # opt in: hand the measured range / position to the observers
    range_sigma = 0.05             # 1-sigma of the range [m] (default: a pose covariance's, else 2 % of it)
    [camera]
    R_BC = [[...], [...], [...]]   # camera optical frame (x right, y down, z forward) in B
    p_BC = [x, y, z]
    file = "camera_info.yaml"
    [pad]
    layout = "aruco_grid"          # built-in name or a TOML file
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..filecheck import read_toml, require_shallow

Array = np.ndarray

FRAMES = ("flu", "frd")
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
VISION_KINDS = ("pad_pose", "landing_target", "corners", "image", "bearing_normal")
SYNTHETIC_TARGETS = ("static", "level")


def _rotation(x: Any, where: str) -> Array:
    try:
        R = np.array(x, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError("expected a 3x3 matrix of numbers", where=where) from None
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ConfigError(f"expected a 3x3 matrix, got shape {R.shape}", where=where)
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) <= 0:
        raise ConfigError("not a rotation matrix (orthonormal rows, determinant +1)", where=where)
    return R


def _vec3(x: Any, where: str) -> Array:
    try:
        v = np.array(x, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError("expected 3 numbers", where=where) from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ConfigError(f"expected 3 finite numbers, got {x!r}", where=where)
    return v


def _str(x: Any, where: str, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(x, str):
        raise ConfigError(f"expected a string, got {type(x).__name__}", where=where)
    if choices is not None and x not in choices:
        raise ConfigError(f"must be one of {', '.join(choices)}; got {x!r}", where=where)
    return x


def _num(x: Any, where: str, *, positive: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise ConfigError(f"expected a finite number, got {x!r}", where=where)
    if positive and x <= 0:
        raise ConfigError(f"must be > 0, got {x!r}", where=where)
    return float(x)


def _int(x: Any, where: str) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or x < 0:
        raise ConfigError(f"expected a non-negative integer, got {x!r}", where=where)
    return int(x)


def _bool(x: Any, where: str) -> bool:
    if not isinstance(x, bool):
        raise ConfigError(f"expected true or false, got {x!r}", where=where)
    return x


@dataclass(frozen=True)
class ImuMap:
    """One IMU stream: ``source`` (topic / message / column prefix), its axes ``frame`` and ``instance``."""

    source: str | None = None
    frame: str | None = None
    instance: int = 0


@dataclass(frozen=True, eq=False)
class TargetImuMap(ImuMap):
    """The target IMU: a stream (possibly in a second ``log``) or a synthetic ``static``/``level`` pad.

    ``R_TI`` maps the IMU's (FRD-converted) axes to the pad frame T; ``p_TI`` is its position in T (the
    specific force is transported to the pad centre, :func:`relnav.logs.frames.transport_to_pad`).
    ``clock_offset``/``clock_drift_ppm`` fix the second log's clock (:mod:`relnav.logs.clock`); None: estimate.
    """

    log: str | None = None
    R_TI: Array = field(default_factory=lambda: np.eye(3))
    p_TI: Array = field(default_factory=lambda: np.zeros(3))
    clock_offset: float | None = None
    clock_drift_ppm: float | None = None
    max_clock_offset: float = 1.0

    @property
    def synthetic(self) -> bool:
        """True for a pad without an IMU (``static`` or ``level``)."""
        return self.source in SYNTHETIC_TARGETS


@dataclass(frozen=True, eq=False)
class VisionMap:
    """The vision stream (see :mod:`relnav.logs.vision` for each ``kind``)."""

    source: str | None = None
    kind: str | None = None
    time_unit: str = "s"
    log: str | None = None
    pad_frame_rotation: Array = field(default_factory=lambda: np.eye(3))
    use_range: bool = False
    range_sigma: float | None = None


@dataclass(frozen=True, eq=False)
class CameraMap:
    """Camera mounting (``R_BC``: optical frame C -> B, ``p_BC``: camera centre in B) and intrinsics file."""

    R_BC: Array = field(default_factory=lambda: np.eye(3))
    p_BC: Array = field(default_factory=lambda: np.zeros(3))
    file: str | None = None


@dataclass(frozen=True)
class PadMap:
    """Marker layout for the kinds ``corners`` and ``image``: a built-in name or a TOML file."""

    layout: str | None = None


@dataclass(frozen=True, eq=False)
class LogMap:
    """A parsed ``MAP.toml``; ``base`` is the map file's directory (relative paths are taken from it)."""

    uav_imu: ImuMap = field(default_factory=ImuMap)
    target_imu: TargetImuMap = field(default_factory=TargetImuMap)
    vision: VisionMap = field(default_factory=VisionMap)
    camera: CameraMap = field(default_factory=CameraMap)
    pad: PadMap = field(default_factory=PadMap)
    time_unit: str = "s"
    base: Path = field(default_factory=Path)

    def resolve(self, name: str) -> Path:
        """A path the map names, relative to the map's folder.  Absolute paths and ``..`` are allowed: a map is
        trusted input, like a command line, since it says which files relnav reads (docs/logs.md)."""
        p = Path(name)
        return p if p.is_absolute() else self.base / p


_KEYS: dict[str, dict[str, Any]] = {
    "uav_imu": {"source": _str, "frame": lambda x, w: _str(x, w, FRAMES), "instance": _int},
    "target_imu": {
        "source": _str,
        "frame": lambda x, w: _str(x, w, FRAMES),
        "instance": _int,
        "log": _str,
        "R_TI": _rotation,
        "p_TI": _vec3,
        "clock_offset": _num,
        "clock_drift_ppm": _num,
        "max_clock_offset": lambda x, w: _num(x, w, positive=True),
    },
    "vision": {
        "source": _str,
        "kind": lambda x, w: _str(x, w, VISION_KINDS),
        "time_unit": lambda x, w: _str(x, w, tuple(TIME_UNITS)),
        "log": _str,
        "pad_frame_rotation": _rotation,
        "use_range": _bool,
        "range_sigma": lambda x, w: _num(x, w, positive=True),
    },
    "camera": {"R_BC": _rotation, "p_BC": _vec3, "file": _str},
    "pad": {"layout": _str},
}
_CLASSES = {"uav_imu": ImuMap, "target_imu": TargetImuMap, "vision": VisionMap, "camera": CameraMap, "pad": PadMap}


def _unknown(name: str, known: list[str], where: str) -> str:
    """``where`` (did you mean ...?) for an unknown key ``name`` among ``known``."""
    import difflib

    near = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    return f"{where!r}" + (f" (did you mean {near[0]!r}?)" if near else "")


def parse_map(doc: dict[str, Any], base: Path | str = ".") -> LogMap:
    """A :class:`LogMap` from a parsed TOML document (strict: unknown keys are a ConfigError naming every one)."""
    kw: dict[str, Any] = {"base": Path(base)}
    top = ["time_unit", *_KEYS]
    unknown: list[tuple[str, str]] = []  # (where, message part), all of them reported at once
    for key, value in doc.items():
        if key not in top:
            unknown.append((key, "unknown table or key " + _unknown(key, top, key) + f"; known: {', '.join(top)}"))
        elif key in _KEYS and isinstance(value, dict):
            for k in value:
                if k not in _KEYS[key]:
                    unknown.append(
                        (
                            f"{key}.{k}",
                            f"unknown key {_unknown(k, list(_KEYS[key]), k)} in [{key}]; "
                            f"known: {', '.join(_KEYS[key])}",
                        )
                    )
    if unknown:
        raise ConfigError("; ".join(m for _, m in unknown), where=", ".join(w for w, _ in unknown))
    for key, value in doc.items():
        if key == "time_unit":
            kw["time_unit"] = _str(value, "time_unit", tuple(TIME_UNITS))
            continue
        if not isinstance(value, dict):
            raise ConfigError("expected a table", where=key)
        fields = {k: _KEYS[key][k](v, f"{key}.{k}") for k, v in value.items()}
        kw[key] = _CLASSES[key](**fields)
    m = LogMap(**kw)
    t = m.target_imu
    if t.synthetic and (t.log is not None or t.frame is not None):
        bad = "log" if t.log is not None else "frame"
        raise ConfigError(f"a synthetic target IMU ({t.source!r}) takes no {bad}", where=f"target_imu.{bad}")
    if (t.clock_offset is not None or t.clock_drift_ppm is not None) and t.log is None:
        raise ConfigError(
            "clock_offset / clock_drift_ppm apply to a target IMU in its own log (target_imu.log)",
            where="target_imu.clock_offset",
        )
    return m


def load_map(path: str | Path) -> LogMap:
    """Read a ``MAP.toml`` (strict, see :func:`parse_map`); every error names the file.

    The file must be a regular file of at most :data:`relnav.filecheck.MAX_CONFIG_BYTES`, UTF-8 TOML.  The paths
    it names are taken relative to its folder (:meth:`LogMap.resolve`)."""
    p = Path(path)
    doc = read_toml(p, "log map")
    require_shallow(doc, p, "log map")  # dotted keys nest tables without deep parsing; messages repr() values
    try:
        return parse_map(doc, p.absolute().parent)
    except ConfigError as e:  # name the file: "MAP.toml: vision.use_rnage: unknown key ..."
        raise ConfigError(e.args[0], where=f"{p}: {e.where}" if e.where else str(p)) from None


def with_defaults(
    m: LogMap, uav: ImuMap | None = None, target: TargetImuMap | None = None, vision: VisionMap | None = None
) -> LogMap:
    """Fill the unset ``source``/``frame``/``kind`` fields of ``m`` from a format's defaults."""

    def fill(cur: Any, dft: Any, names: tuple[str, ...]) -> Any:
        if dft is None:
            return cur
        return replace(cur, **{n: getattr(dft, n) for n in names if getattr(cur, n) is None})

    return replace(
        m,
        uav_imu=fill(m.uav_imu, uav, ("source", "frame")),
        target_imu=fill(m.target_imu, target, ("source", "frame")),
        vision=fill(m.vision, vision, ("source", "kind")),
    )
