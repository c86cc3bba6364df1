"""Named scenarios (the paper's §5 and variations) and TOML scenario files with strict validation.

A scenario fixes both trajectories, the sensors, the observer and its gains, the initial-error distribution
of the Monte Carlo, the number of runs and the seed.  Values the paper leaves open are chosen here and
documented in the README (UAV circle radius 4 m at 5 m above the pad, 0.5 rad/s, i.e. 2 m/s; platform circle
5 m at -0.8 rad/s, i.e. 4 m/s; 60 s; IMU 200 Hz, vision 50 Hz).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import check_table, check_unknown_keys, convert, did_you_mean, unknown_keys
from ..errors import ConfigError
from ..filecheck import read_toml, require_shallow
from ..observers.params import ObserverParams
from .sensors import ImuNoise, SensorConfig, SimData, simulate
from .trajectory import BodyMotion, Path as MotionPath, Segment, Signal


@dataclass(frozen=True)
class InitialError:
    """Distribution of the initial estimates (§5): ZYX Euler-angle attitude errors ``N(mean, std)`` per axis
    (in degrees, independent signs not drawn: the paper states a mean error of 45 deg per axis),
    ``xi_hat(0) ~ N(xi_mean, xi_std^2)`` and ``v_hat(0) ~ N(v_mean, v_std^2)`` per axis.
    With ``uniform_attitude`` the attitude error is uniform on SO(3) instead, conditioned on its angle lying in
    ``attitude_range_deg`` (default: the whole of SO(3); a range is one stratum of a stratified design, e.g.
    the 15-degree bins of the region-of-attraction benchmark)."""

    attitude_mean_deg: float = 45.0
    attitude_std_deg: float = 30.0
    xi_mean: tuple[float, float, float] = (-4.5, -5.0, 6.0)
    xi_std: float = 5.0
    v_mean: tuple[float, float, float] = (2.0, -1.5, 0.5)
    v_std: float = 2.0
    uniform_attitude: bool = False
    attitude_range_deg: tuple[float, float] = (0.0, 180.0)

    def __post_init__(self) -> None:
        lo, hi = (float(x) for x in self.attitude_range_deg)
        if not 0.0 <= lo < hi <= 180.0:
            raise ConfigError(
                f"attitude_range_deg must satisfy 0 <= low < high <= 180, got {[lo, hi]}",
                where="initial.attitude_range_deg",
            )
        if (lo, hi) != (0.0, 180.0) and not self.uniform_attitude:
            raise ConfigError("attitude_range_deg needs uniform_attitude = true", where="initial.attitude_range_deg")
        object.__setattr__(self, "attitude_range_deg", (lo, hi))
        for name in ("attitude_std_deg", "xi_std", "v_std"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ConfigError(f"must be a finite number >= 0, got {getattr(self, name)!r}", where=f"initial.{name}")


@dataclass(frozen=True)
class Scenario:
    """Everything one Monte Carlo experiment needs.

    ``tags`` says what a generated scenario was drawn as (:func:`relnav.sim.random_scenario`: platform, sea
    state, UAV path, sensor class, biases...), for grouping results; empty for the named scenarios."""

    name: str
    description: str = ""
    uav: BodyMotion = field(default_factory=BodyMotion)
    target: BodyMotion = field(default_factory=BodyMotion)
    duration: float = 60.0
    sensors: SensorConfig = field(default_factory=SensorConfig)
    observer: str = "cascade"
    gains: dict[str, Any] = field(default_factory=dict)
    initial: InitialError = field(default_factory=InitialError)
    runs: int = 50
    seed: int = 0
    tags: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.observer not in ("cascade", "coupled"):
            raise ConfigError(f"observer must be 'cascade' or 'coupled', got {self.observer!r}", where="observer")
        if self.duration <= 0:
            raise ConfigError("duration must be > 0", where="duration")
        if self.runs < 1:
            raise ConfigError("runs must be >= 1", where="runs")
        self.params()  # validates the gains

    def params(self) -> ObserverParams:
        base = ObserverParams.coupled_default if self.observer == "coupled" else ObserverParams.cascade
        gains = dict(self.gains)
        gains.setdefault("p_BC", self.sensors.p_BC)
        return base(**gains)

    def simulate(self, seed: int | None = None) -> SimData:
        return simulate(self.uav, self.target, self.duration, self.sensors, self.seed if seed is None else seed)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON-able); fields added after 0.3.0 are left out at their defaults, so that the
        parameters recorded for (and the sweep hashes of) the existing scenarios do not change."""
        return _to_plain(self, compact=True)


#: fields added after 0.3.0: left out of :meth:`Scenario.to_dict` when at their default
_LATER_FIELDS: dict[type, tuple[str, ...]] = {Scenario: ("tags",), BodyMotion: ("path", "yaw_follows_heading")}


def _is_default(obj: Any, name: str) -> bool:
    f = next(f for f in dataclasses.fields(obj) if f.name == name)
    default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
    return bool(getattr(obj, name) == default)


def _to_plain(x: Any, compact: bool = False, nonfinite_text: bool = True) -> Any:
    """``x`` as plain data: dataclasses as dicts, tuples as lists, non-finite floats as text (``"inf"``) unless
    ``nonfinite_text=False``; ``compact`` leaves out the :data:`_LATER_FIELDS` at their defaults."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        skip = _LATER_FIELDS.get(type(x), ()) if compact else ()
        return {
            f.name: _to_plain(getattr(x, f.name), compact, nonfinite_text)
            for f in dataclasses.fields(x)
            if not (f.name in skip and _is_default(x, f.name))
        }
    if isinstance(x, (tuple, list)):
        return [_to_plain(v, compact, nonfinite_text) for v in x]
    if isinstance(x, dict):
        return {k: _to_plain(v, compact, nonfinite_text) for k, v in x.items()}
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x) and nonfinite_text:
        return str(x)
    return x


# ------------------------------------------------------------------------------------------ TOML writer

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def scenario_to_toml(scenario: Scenario) -> str:
    """The scenario as a TOML file that :func:`load_toml` reads back to an equal :class:`Scenario` (so the same
    simulation, bit for bit).  Only values that differ from the defaults are written (a table all at its
    defaults is left out); floats by ``repr``, the shortest text that parses back to the same double, and
    ``inf``/``nan`` as TOML's own; paths as ``[uav.path]`` with one ``[[uav.path.segments]]`` table per segment;
    ``tags`` as a table."""
    plain = _diff(scenario, None)
    plain = {"name": scenario.name, **{k: v for k, v in plain.items() if k != "name"}}
    lines = [f"# relnav scenario {scenario.name!r} (relnav.sim.scenario_to_toml; read with load_toml)", ""]
    _emit_table(plain, [], lines)
    return "\n".join(lines).rstrip() + "\n"


_SAME = object()


def _diff(x: Any, default: Any) -> Any:
    """Plain data of ``x`` without what equals ``default`` (a dataclass: field by field, recursively; ``None``:
    the class's own defaults), or :data:`_SAME`."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type) and (default is None or type(default) is type(x)):
        out = {}
        for f in dataclasses.fields(x):
            if default is not None:
                d = getattr(default, f.name)
            elif f.default_factory is not dataclasses.MISSING:
                d = f.default_factory()
            elif f.default is not dataclasses.MISSING:
                d = f.default
            else:
                d = _SAME  # required: always written
            v = _diff(getattr(x, f.name), d) if d is not _SAME else _to_plain(getattr(x, f.name), nonfinite_text=False)
            if v is not _SAME:
                out[f.name] = v
        return out if out or default is None else _SAME
    plain = _to_plain(x, nonfinite_text=False)
    if default is not _SAME and _same_plain(plain, _to_plain(default, nonfinite_text=False)):
        return _SAME
    return plain


def _same_plain(a: Any, b: Any) -> bool:
    """Equal plain data, NaN equal to NaN (so a default NaN is not written out)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same_plain(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_plain(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


def save_toml(scenario: Scenario, path: str | Path) -> Path:
    """Write :func:`scenario_to_toml` of ``scenario`` to ``path`` (returned as a :class:`~pathlib.Path`)."""
    p = Path(path)
    p.write_text(scenario_to_toml(scenario), encoding="utf-8")
    return p


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.fullmatch(k) else _toml_str(k)


def _toml_str(s: str) -> str:
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(v: Any, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return ("nan" if math.isnan(v) else "inf" if v > 0 else "-inf") if not math.isfinite(v) else repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x, f"{where}[]") for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(str(k))} = {_toml_value(x, where)}" for k, x in v.items()) + "}"
    raise ConfigError(f"cannot write a {type(v).__name__} to TOML", where=where)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _emit_table(d: dict[str, Any], path: list[str], lines: list[str]) -> None:
    """Key/value lines of ``d`` first, then its sub-tables and arrays of tables (TOML's order rule)."""
    for k, v in d.items():
        if not isinstance(v, dict) and not _is_table_array(v):
            lines.append(f"{_toml_key(str(k))} = {_toml_value(v, '.'.join([*path, str(k)]))}")
    for k, v in d.items():
        sub = [*path, _toml_key(str(k))]
        if isinstance(v, dict):
            lines += ["", f"[{'.'.join(sub)}]"]
            _emit_table(v, sub, lines)
        elif _is_table_array(v):
            for item in v:
                lines += ["", f"[[{'.'.join(sub)}]]"]
                _emit_table(item, sub, lines)


# ------------------------------------------------------------------------------------------ built-ins

_UAV_CIRCLE = BodyMotion(p0=(0.0, 0.0, -5.0), circle_radius=4.0, circle_rate=0.5, yaw_follows_velocity=True)

BUILTIN: dict[str, Scenario] = {
    "paper-cascade": Scenario(
        name="paper-cascade",
        description="§5 first scenario: UAV on a horizontal circle (omega_B=(0,0,0.5)), platform fixed in space "
        "and rolling with omega_T=(-1.5 sin t,0,0); cascade observer, §5 gains.",
        uav=_UAV_CIRCLE,
        target=BodyMotion(roll=Signal(amp=(1.5,), freq=(1.0,), phase=(np.pi / 2,))),
        observer="cascade",
    ),
    "paper-coupled": Scenario(
        name="paper-coupled",
        description="§5 second scenario: platform yawing at omega_T=(0,0,-0.8) while driving a 5 m circle "
        "(a_T = omega_T x v_T - g Q_T^T e3); coupled observer, §5 gains.",
        uav=_UAV_CIRCLE,
        target=BodyMotion(circle_radius=5.0, circle_rate=-0.8, yaw_follows_velocity=True),
        observer="coupled",
    ),
    "level-static": Scenario(
        name="level-static",
        description="No excitation: platform level and still. The cascade observer cannot recover the yaw.",
        uav=_UAV_CIRCLE,
        target=BodyMotion(),
        observer="cascade",
    ),
}


def get(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a scenario read from a TOML file."""
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path]
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return load_toml(p)
    raise ConfigError(
        f"unknown scenario {name_or_path!r}; built-in: {', '.join(BUILTIN)} (or a .toml file)", where="scenario"
    )


# ---------------------------------------------------------------------------------------- TOML loader


#: an IMU table may name a preset besides the ImuNoise fields
_PRESET_KEY = {ImuNoise: frozenset({"preset"})}


def load_toml(path: str | Path) -> Scenario:
    """Read a scenario file.  Unknown keys and values of the wrong type are :class:`ConfigError` naming the key.

    Layout (every table optional; ``base`` starts from a built-in scenario)::

        name = "my-run"
        base = "paper-cascade"
        duration = 30.0
        runs = 20
        seed = 1
        observer = "cascade"
        [uav]     # BodyMotion fields; [uav.roll] etc. are Signal tables (offset, rate, amp, freq, phase)
        [target]
        [uav.path]          # heading0, speed0, yaw_rate0, vz0: a piecewise path (trajectory.Path)
        [[uav.path.segments]]   # duration, speed, yaw_rate, ramp, vz (one table per segment, in order)
        [sensors] # imu_rate, vision_rate, p_BC, bearing_noise, normal_noise, normal_max_range, dropouts
        [sensors.uav_imu]   # gyro_density, accel_density, gyro_bias, accel_bias, gyro_bias_std, accel_bias_std,
                            # gyro_bias_rw, accel_bias_rw; or preset = "consumer" | "tactical" (+ overrides)
        [gains]   # ObserverParams fields, e.g. k_R = 2.5, D = 50.0
        [initial] # InitialError fields
        [tags]    # free table: what a generated scenario was drawn as

    :func:`scenario_to_toml` writes this layout.
    """
    p = Path(path)
    raw = read_toml(p, "scenario")
    require_shallow(raw, p, "scenario")
    check_unknown_keys(
        p,
        unknown_keys(
            Scenario, {k: v for k, v in raw.items() if k != "base"}, tables={"gains": ObserverParams}, extra=_PRESET_KEY
        ),
    )
    try:
        return scenario_from_dict(raw, default_name=p.stem)
    except ConfigError as e:
        raise ConfigError(str(e), where=str(p)) from None


def scenario_from_dict(raw: dict[str, Any], default_name: str = "custom") -> Scenario:
    raw = dict(raw)
    base_name = raw.pop("base", None)
    if base_name is not None:
        if base_name not in BUILTIN:
            raise ConfigError(f"unknown base scenario {base_name!r}", where="base")
        base = _to_plain(BUILTIN[base_name])
        merged = _deep_merge(base, raw)
    else:
        merged = raw
    merged.setdefault("name", default_name)
    if "gains" in merged:
        _check_gains(merged["gains"])
    try:
        return build_from_table(Scenario, merged, "")
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(str(e), where="scenario") from None


def _deep_merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """``b`` over ``a``, table by table; ``gains`` and a table naming an IMU ``preset`` replace, not merge."""
    out = dict(a)
    for k, v in b.items():
        merge = isinstance(v, dict) and isinstance(out.get(k), dict) and k != "gains" and "preset" not in v
        out[k] = _deep_merge(out[k], v) if merge else v
    return out


def with_overrides(scenario: Scenario, overrides: dict[str, Any]) -> Scenario:
    """``scenario`` with dotted keys set (``{"gains.k_R": 3.0, "sensors.uav_imu.gyro_density": 1e-3}``), validated
    like a scenario file: an unknown key or a value of the wrong type is a :class:`ConfigError` naming the
    dotted key."""
    plain = _to_plain(scenario)
    for key, value in overrides.items():
        parts = key.split(".")
        node = plain
        for i, part in enumerate(parts[:-1]):
            nxt = node.get(part) if isinstance(node, dict) else None
            if not isinstance(nxt, dict):
                raise ConfigError(
                    "not a table" if part in node else f"unknown key (known: {', '.join(sorted(node))})",
                    where=".".join(parts[: i + 1]),
                )
            node = nxt
        if parts[0] != "gains" and parts[-1] not in node:
            known = ", ".join(sorted(node))
            raise ConfigError(f"unknown key (known: {known})", where=key)
        node[parts[-1]] = _to_plain(value)
    try:
        return scenario_from_dict(plain, default_name=scenario.name)
    except ConfigError as e:
        raise ConfigError(str(e.args[0]) if e.args else str(e), where=_where(e, overrides)) from None


def _where(e: ConfigError, overrides: dict[str, Any]) -> str:
    """The dotted key of ``overrides`` an error is about (else the error's own ``where``)."""
    where = e.where or ""
    for key in overrides:
        if where and (where == key or where.startswith((key + ".", key + "[")) or key.startswith(where + ".")):
            return key
    return where or "scenario"


def _check_gains(gains: Any) -> None:
    check_table(gains, typing.get_type_hints(ObserverParams), "gains")


def _from_preset(v: dict[str, Any], key: str) -> dict[str, Any]:
    """An IMU table naming ``preset = "consumer"``: the preset's figures (with its per-run turn-on bias spread,
    :data:`relnav.sim.noise.TURN_ON_BIAS_STD`) under the table's own keys."""
    from .noise import PRESETS, preset

    v = dict(v)
    name = v.pop("preset")
    if name not in PRESETS:
        raise ConfigError(f"unknown IMU preset {name!r} (known: {', '.join(PRESETS)})", where=f"{key}.preset")
    return {**_to_plain(preset(name, turn_on=True)), **v}


def build_from_table(cls: type, data: Any, path: str) -> Any:
    """The frozen dataclass ``cls`` from a TOML table ``data`` (at ``path``, for the messages): unknown keys and
    wrongly typed values are a one-line :class:`ConfigError` naming the key (also used by ``relnav.landing``)."""
    if not isinstance(data, dict):
        raise ConfigError(f"must be a table, got {type(data).__name__}", where=path or "scenario")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kw = {}
    for k, v in data.items():
        key = f"{path}.{k}" if path else k
        if k not in names:
            raise ConfigError(
                f"unknown key{did_you_mean(k, sorted(names))} (known: {', '.join(sorted(names))})", where=key
            )
        kw[k] = convert_value(hints[k], v, key)
    try:
        return cls(**kw)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(str(e), where=path or "scenario") from None


def convert_value(tp: Any, v: Any, key: str) -> Any:
    """``v`` checked and converted to the annotation ``tp``: nested dataclasses (an IMU table may name a
    ``preset``) here, every other value by the one rule of :func:`relnav.config.convert`."""
    if tp is ImuNoise and isinstance(v, dict) and "preset" in v:
        v = _from_preset(v, key)
    if dataclasses.is_dataclass(tp):
        return build_from_table(tp, v, key)
    args = typing.get_args(tp)
    if typing.get_origin(tp) is tuple and len(args) == 2 and args[1] is Ellipsis and dataclasses.is_dataclass(args[0]):
        if not isinstance(v, (list, tuple)):
            raise ConfigError(f"expected a list of tables, got {v!r}", where=key)
        return tuple(build_from_table(args[0], x, f"{key}[{i}]") for i, x in enumerate(v))
    return convert(v, tp, where=key)


__all__ = [
    "BUILTIN",
    "ImuNoise",
    "InitialError",
    "MotionPath",
    "Scenario",
    "Segment",
    "SensorConfig",
    "build_from_table",
    "check_unknown_keys",
    "convert_value",
    "get",
    "load_toml",
    "save_toml",
    "scenario_from_dict",
    "scenario_to_toml",
    "unknown_keys",
    "with_overrides",
]
