"""The ``relnav estimate`` pipeline as a library call: :func:`estimate_log`.

Read a log (CSV, ``.csv.gz``, Parquet, ``.npz``, or a flight log through :mod:`relnav.logs`), merge its
streams, pick the path (synchronous rows, asynchronous streams merged offline, or the streaming observer in
arrival order), reject vision later than ``max_delay``, run the observer, build the result table (lean default
columns plus the groups asked for) and write it atomically.  The command line is a thin layer over this.
"""

from __future__ import annotations

import inspect
import numbers
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .errors import InputError
from .io import AXES, FORMATS, TIME_UNITS, Log, estimate_columns, p_columns, read_columns, read_log, table_format

# the output writers live in relnav.io; these names stay importable from here
from .io import LOG_OUTPUTS, METADATA_KEY, check_output, sidecar, write_result  # noqa: F401 - re-exported

Array = np.ndarray

#: ``--columns`` groups (``valid`` is always written; ``all`` = every group)
COLUMN_GROUPS = ("cov", "health", "excitation")
#: names of flight-log formats by extension, for messages when relnav.logs is missing
LOG_FORMATS = {
    ".bag": "ROS 1 bag",
    ".mcap": "MCAP (ROS 2)",
    ".db3": "ROS 2 bag (sqlite3)",
    ".ulg": "PX4 ULog",
    ".bin": "ArduPilot DataFlash",
    ".log": "ArduPilot DataFlash",
    ".tlog": "MAVLink telemetry",
}
HEALTH_COLUMNS = ("dt_bearing", "dt_normal", "nis_bearing", "nis_normal", "fused_bearing", "fused_normal", "rejected")
DEFAULT_EXCITATION_WINDOW = 5.0
#: bound of the time arguments (excitation window, min_unobservable, max_delay) [s]
MAX_SECONDS = 1e6
#: the warning (one line) of a log without any vision sample
NO_VISION = (
    "no vision in {what}: 0 bearings and 0 normals, so the output is dead reckoning from the IMUs "
    "(valid = 0 on every row) and drifts; {needs}"
)


#: unit of each output column, by name pattern (first match)
_UNITS = (
    (r"t", "s"),
    (r"R_[123]{2}", "1 (rotation B -> T, row-major)"),
    (r"xi_[xyz]", "m (in B)"),
    (r"v_[xyz]", "m/s (in B)"),
    (r"valid|unobservable_.*|exc_.*_ok", "flag 0/1"),
    (r"fused_.*", "count (on this row)"),
    (r"n_fused_.*", "count (up to this row)"),
    (r"P_xi_[xyz]", "m^2"),
    (r"P_v_[xyz]", "(m/s)^2"),
    (r"P_theta", "rad^2"),
    (r"P_psi", "(rad/s)^2"),
    (r"P_ba[BT]_[xyz]", "(m/s^2)^2"),
    (r"dt_.*", "s (since the last fused sample)"),
    (r"nis_.*", "1 (normalised innovation squared)"),
    (r"rejected", "text (reason; empty: none)"),
    (r"(sd_)?b_g[BT]_[xyz]", "rad/s"),
    (r"(sd_)?b_a[BT]_[xyz]", "m/s^2"),
    (r"b_excitation_.*", "1 (weight in [0, 1])"),
    (r"exc_.*", "1 (margin, docs/excitation.md)"),
    (r"sigma_position", "m"),
)


def column_units(names: Sequence[str]) -> dict[str, str]:
    """The unit of each output column (``"?"`` for a name not known here)."""
    return {n: next((u for pat, u in _UNITS if re.fullmatch(pat, n)), "?") for n in names}


def _jsonable(x: Any) -> Any:
    if isinstance(x, (tuple, list, np.ndarray)):
        return (
            [_jsonable(v) for v in np.asarray(x).tolist()] if isinstance(x, np.ndarray) else [_jsonable(v) for v in x]
        )
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, numbers.Integral):
        return int(x)
    if isinstance(x, numbers.Real):
        return float(x) if np.isfinite(x) else str(float(x))
    return x if isinstance(x, (str, type(None))) else str(x)


def describe_output(
    table: Mapping[str, Array],
    *,
    params: Any,
    observer: str,
    source: Any,
    log_map: Any,
    mode: str,
    n_bearing: int,
    n_normal: int,
    relative_time: bool,
) -> dict[str, Any]:
    """What an output says about itself: relnav version, input, observer and every ObserverParams value, the
    frames and units of each column, the vision found (``dead_reckoning`` when none).  No time stamp, so that
    the same run gives the same file."""
    import dataclasses

    from . import __version__

    return {
        "relnav_version": __version__,
        "input": str(source) if not isinstance(source, Log) else "relnav.io.Log (in memory)",
        "log_map": None if log_map is None else str(log_map),
        "observer": observer,
        "mode": mode,
        "params": {f.name: _jsonable(getattr(params, f.name)) for f in dataclasses.fields(params)},
        "frames": "R = Q_T^T Q_B (B -> T); xi, v in B (docs/conventions.md)",
        "time": "from 0 (relative_time)" if relative_time else "the log's own clock",
        "rows": int(len(table["t"])) if "t" in table else 0,
        "vision": {
            "bearings": int(n_bearing),
            "normals": int(n_normal),
            "dead_reckoning": bool(n_bearing == 0 and n_normal == 0),
        },
        "units": column_units(list(table)),
    }


@dataclass(frozen=True)
class Timings:
    """Wall time [s] of each stage of :func:`estimate_log`."""

    read: float
    run: float
    write: float

    @property
    def total(self) -> float:
        return self.read + self.run + self.write


@dataclass(frozen=True)
class TruthErrors:
    """Errors against a truth file at the output times that it has: attitude [deg], position [m], velocity [m/s]."""

    t: Array
    attitude_deg: Array
    position_m: Array
    velocity_m_s: Array


@dataclass(frozen=True)
class EstimateResult:
    """What :func:`estimate_log` returns: the result table (ordered column name -> 1-D array, one row per UAV
    IMU sample) and what was done."""

    columns: dict[str, Array]
    mode: str
    n_imu: int
    n_bearing: int
    n_normal: int
    n_late_rejected: int
    timings: Timings
    history: Any = field(repr=False)
    output: Path | None = None
    truth_errors: TruthErrors | None = None
    #: one line each, e.g. "yaw cannot be estimated over 2.0-60.0 s ..." (with the excitation group)
    warnings: tuple[str, ...] = ()
    #: what the output says about itself (:func:`describe_output`; Parquet/MCAP metadata and OUT.json)
    metadata: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def dead_reckoning(self) -> bool:
        """No vision sample in the log: the estimate is the IMUs integrated from the initial values."""
        return self.n_bearing == 0 and self.n_normal == 0

    def __getitem__(self, name: str) -> Array:
        return self.columns[name]

    @property
    def names(self) -> list[str]:
        return list(self.columns)

    def summary(self) -> str:
        """The one line ``relnav estimate`` prints."""
        tm = self.timings
        return (
            f"{self.n_imu} UAV IMU samples, {self.n_bearing} bearings, {self.n_normal} normals ({self.mode}) -> "
            f"{self.output if self.output is not None else '(not written)'} (read {tm.read:.2f} s, estimate "
            f"{tm.run:.2f} s = {self.n_imu / max(tm.run, 1e-9):,.0f} samples/s, write {tm.write:.2f} s)"
        )


# ------------------------------------------------------------------------------------------ reading


def is_table_file(path: str | Path) -> bool:
    """A file read by :mod:`relnav.io` itself (not a flight log)."""
    p = Path(path)
    return table_format(p) is not None and not p.is_dir()


def load_log(
    source: str | Path, *, log_map: str | Path | None = None, time_unit: str = "s", max_imu_gap: float | None = None
) -> Log:
    """A :class:`relnav.io.Log` from a table file, or through ``relnav.logs.read`` for a flight log (ROS bag,
    MCAP, ULog, DataFlash, a bag directory) or when a log map is given."""
    p = Path(source)
    if log_map is None and is_table_file(p):
        return read_log(p, max_imu_gap=max_imu_gap, time_unit=time_unit)
    fmt = "ROS 2 bag directory" if p.is_dir() else LOG_FORMATS.get(p.suffix.lower(), f"{p.suffix or p.name!r}")
    if not p.exists():
        raise InputError("cannot open: No such file or directory", where=str(p))
    import importlib

    try:
        logs = importlib.import_module("relnav.logs")  # the flight-log readers (an optional part)
    except ModuleNotFoundError as e:
        if e.name not in ("relnav.logs",):
            raise
        known = ", ".join(FORMATS)
        raise InputError(
            f"cannot read {fmt} logs: the log readers (relnav.logs) are not installed; "
            f"tables ({known}) are read directly",
            where=str(p),
        ) from None
    data = logs.read_full(p, log_map=None if log_map is None else Path(log_map))
    log = data.log
    if not isinstance(log, Log):
        raise TypeError(f"relnav.logs.read returned {type(log).__name__}, not relnav.io.Log")
    import dataclasses

    extras = dict(log.extras or {})
    if data.use_range:  # the map opted in: a measured range (pad pose translation, LANDING_TARGET distance)
        extras["range"] = np.asarray(data.range, float)
        extras["range_sigma"] = np.asarray(data.range_sigma, float)
    # the camera's mounting travels with the log: the bearings are the camera centre's (ObserverParams.p_BC)
    return dataclasses.replace(log, extras=extras or None, camera_p_BC=tuple(float(x) for x in data.p_BC))


def read_truth(path: str | Path) -> tuple[Array, Array, Array, Array]:
    """``t, R, xi, v`` of a truth file (the output layout of ``relnav simulate --truth``)."""
    names = [
        "t",
        *(f"R_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)),
        *(f"xi_{a}" for a in AXES),
        *(f"v_{a}" for a in AXES),
    ]
    cols = read_columns(path)
    for c in names:
        if c not in cols:
            raise InputError(f"missing column {c!r}", where=str(path))
        if cols[c].dtype.kind != "f":
            raise InputError(f"column {c!r} is not numbers", where=str(path))
    t = cols["t"]
    R = np.column_stack([cols[c] for c in names[1:10]]).reshape(-1, 3, 3)
    xi = np.column_stack([cols[c] for c in names[10:13]])
    v = np.column_stack([cols[c] for c in names[13:16]])
    if len(t) == 0 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise InputError("times must be finite and strictly increasing", where=f"t of {Path(path).name}")
    return t, R, xi, v


def truth_errors(
    truth: tuple[Array, Array, Array, Array], t: Array, R: Array, xi: Array, v: Array, where: str = "truth"
) -> TruthErrors:
    """Errors of the estimate at the output times found in the truth (exactly equal times)."""
    from .lie import angle

    tt, Rt, xit, vt = truth
    idx = np.searchsorted(tt, t)
    ok = (idx < len(tt)) & (tt[np.minimum(idx, len(tt) - 1)] == t)
    k = np.nonzero(ok)[0]
    if len(k) == 0:
        raise InputError("no output time matches a time of the truth file", where=where)
    att = np.rad2deg(angle(R[k] @ np.swapaxes(Rt[idx[k]], -1, -2)))
    return TruthErrors(
        t=t[k],
        attitude_deg=att,
        position_m=np.linalg.norm(xi[k] - xit[idx[k]], axis=1),
        velocity_m_s=np.linalg.norm(v[k] - vt[idx[k]], axis=1),
    )


# ------------------------------------------------------------------------------------------ running


def _params(observer: str, gains: Mapping[str, Any] | None, params: Any) -> Any:
    import dataclasses

    from .observers.params import ObserverParams

    if params is not None:
        if gains:
            raise InputError("give either params or gains, not both", where="gains")
        if not isinstance(params, ObserverParams):
            raise InputError(f"params must be a relnav.ObserverParams, got {type(params).__name__}", where="params")
        return params
    if observer not in ("cascade", "coupled"):
        raise InputError(f"observer must be 'cascade' or 'coupled', got {observer!r}", where="--observer")
    fields = {f.name: f.default for f in dataclasses.fields(ObserverParams)}
    for k, v in dict(gains or {}).items():
        if k not in fields:
            raise InputError(
                f"unknown gain {k!r}{did_you_mean(str(k), list(fields))}; known: {', '.join(sorted(fields))}",
                where="--gain",
            )
        d = fields[k]
        # the compiled kernel stores integers as int64: a larger one is an error here, not an OverflowError there
        if (
            isinstance(d, int)
            and not isinstance(d, bool)
            and isinstance(v, numbers.Integral)
            and not -(2**63) <= int(v) < 2**63
        ):
            raise InputError(
                f"{k}: must be an integer in [-2^63, 2^63), got {len(str(abs(int(v))))} digits", where="--gain"
            )
    base = ObserverParams.coupled_default if observer == "coupled" else ObserverParams.cascade
    try:
        return base(**dict(gains or {}))
    except TypeError as e:
        raise InputError(str(e), where="--gain") from None


def did_you_mean(name: str, known: Sequence[str]) -> str:
    """`` (did you mean 'k_R'?)`` for a misspelt name (another case, or difflib's closest), else ``""``."""
    import difflib

    same = [k for k in known if k.lower() == name.lower()]
    close = same or difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _is_path(x: Any) -> bool:
    return isinstance(x, (str, os.PathLike))


def _seconds(x: Any, where: str, *, positive: bool = False) -> float:
    """A real number of seconds in [0, MAX_SECONDS] ((0, ..] with ``positive``), else InputError."""
    ok = (
        isinstance(x, numbers.Real)
        and not isinstance(x, (bool, np.bool_))
        and np.isfinite(x)
        and (x > 0 if positive else x >= 0)
        and x <= MAX_SECONDS
    )
    if not ok:
        low = "> 0" if positive else ">= 0"
        raise InputError(f"must be a number of seconds {low} and <= {MAX_SECONDS:.0f}, got {x!r}", where=where)
    return float(x)


def _initial(x: Any, where: str) -> Any:
    """An initial value as given (shapes and rotation are checked by the observer), but never complex or text:
    numpy would silently drop an imaginary part."""
    if x is None:
        return None
    try:
        a = np.asarray(x)
    except (TypeError, ValueError):
        raise InputError("expected an array of real numbers", where=where) from None
    if a.dtype.kind not in "fiu" or a.dtype == np.float16:
        raise InputError(f"expected real numbers, got {a.dtype} values", where=where)
    return x


def _check_arguments(
    source: Any,
    output: Any,
    observer: Any,
    gains: Any,
    columns: Any,
    time_unit: Any,
    log_map: Any,
    truth: Any,
    flags: Mapping[str, Any],
) -> None:
    """Types of estimate_log's arguments: a wrong one is an InputError naming it, not a TypeError deep inside."""
    if not (isinstance(source, Log) or _is_path(source)):
        raise InputError(f"expected a file path or a relnav.io.Log, got {type(source).__name__}", where="source")
    for name, x in (("output", output), ("log_map", log_map), ("truth", truth)):
        if x is not None and not _is_path(x):
            raise InputError(f"expected a file path or None, got {type(x).__name__}", where=name)
    if not isinstance(observer, str):
        raise InputError(f"observer must be 'cascade' or 'coupled', got {observer!r}", where="--observer")
    if gains is not None and not (isinstance(gains, Mapping) and all(isinstance(k, str) for k in gains)):
        raise InputError(
            f"expected a mapping of ObserverParams names to values (e.g. {{'k_R': 2.5}}), got {gains!r:.60}",
            where="gains",
        )
    if columns is not None and not (
        isinstance(columns, str) or (isinstance(columns, Sequence) and all(isinstance(c, str) for c in columns))
    ):
        raise InputError(
            f"expected group names (a string or a list of strings), got {columns!r:.60}", where="--columns"
        )
    if time_unit not in TIME_UNITS:
        raise InputError(f"must be one of {', '.join(TIME_UNITS)}, got {time_unit!r}", where="--time-unit")
    for name, x in flags.items():
        if not isinstance(x, (bool, np.bool_)):
            raise InputError(f"expected True or False, got {x!r}", where=name)


def _check_finite(
    t: Array, R: Array, xi: Array, v: Array, P: Array, gains: Mapping[str, Any], given: Sequence[str]
) -> None:
    """The observer's output must be numbers on every row: with gains or initial values beyond what double
    precision carries (e.g. k_R = 1e308) it overflows to inf/NaN, and such a table must never be written as a
    result."""
    bad = ~(
        np.isfinite(R).all(axis=(1, 2))
        & np.isfinite(xi).all(axis=1)
        & np.isfinite(v).all(axis=1)
        & np.isfinite(P).all(axis=1)
    )
    if not bad.any():
        return
    k = int(np.argmax(bad))
    which = [n for n, x in (("R", R[k]), ("xi", xi[k]), ("v", v[k]), ("P", P[k])) if not np.isfinite(x).all()]
    cause = ", ".join([f"{n}={_short(x)}" for n, x in gains.items()] + list(given))
    raise InputError(
        f"the estimate is not finite ({', '.join(which)}) from t = {float(t[k]):.6g} s (output row "
        f"{k + 1} of {len(t)}): the observer overflowed; "
        + (f"check the values given ({cause})" if cause else "the log's values are out of range")
        + "; nothing was written",
        where="estimate",
    )


def _short(x: Any) -> str:
    text = (
        ",".join(f"{v:g}" for v in x)
        if isinstance(x, (tuple, list, np.ndarray))
        else (f"{x:g}" if isinstance(x, float) else str(x))
    )
    return text if len(text) <= 40 else text[:37] + "..."


_SAMPLE = re.compile(r"\s*(?:at |before )?sample (\d+)")


def _with_row(e: InputError, log: Log, times: Mapping[str, Array]) -> InputError:
    """An error of the observer run that names a sample index, re-pointed at the file row of that sample."""
    m = _SAMPLE.search(str(e.args[0]) if e.args else "")
    if m is None or log.row is None or e.row is not None:
        return e
    key = e.where if e.where in times else "imu"
    ts = times[key]
    i = int(m.group(1))
    if not 0 <= i < len(ts):
        return e
    j = int(np.clip(np.searchsorted(log.t, ts[i]), 0, len(log.t) - 1))
    msg = (e.args[0][: m.start()] + e.args[0][m.end() :]).strip(" ,")
    return InputError(msg, where=e.where or "t", row=int(log.row[j]))


def _run_offline(
    params: Any,
    args: tuple[Array, ...],
    R0: Any,
    xi0: Any,
    v0: Any,
    health: bool,
    log: Log,
    names: Mapping[str, Array],
    extras: Mapping[str, Array] | None = None,
) -> Any:
    from .observers.offline import run_offline

    kw: dict[str, Any] = {"R0": R0, "xi0": xi0, "v0": v0, **(extras or {})}
    if health and "record_health" in inspect.signature(run_offline).parameters:
        kw["record_health"] = True
    try:
        return run_offline(params, *args, **kw)
    except InputError as e:
        raise _with_row(e, log, names) from None


def _fold_health(health: dict[str, Array] | None, keep: Array) -> dict[str, Array] | None:
    """Health of the merged time line on the kept (UAV) rows: what happened on dropped rows (target-only times)
    is reported on the next kept row (counts summed, the last NIS and rejection kept)."""
    if health is None:
        return None
    n = len(keep)
    kept = np.nonzero(keep)[0]
    # group g of row i: the first kept row at or after i
    grp = np.searchsorted(kept, np.arange(n))
    inside = grp < len(kept)
    out: dict[str, Array] = {}
    for k, x in health.items():
        x = np.asarray(x)
        if k.startswith("fused"):
            acc = np.zeros(len(kept), dtype=x.dtype)
            np.add.at(acc, grp[inside], x[inside])
            out[k] = acc
        elif k.startswith("nis") or k == "rejected":
            present = ~np.isnan(x) if x.dtype.kind == "f" else (x != 0) if x.dtype.kind in "iub" else (x != "")
            last = np.full(len(kept), -1)
            idx = np.nonzero(present & inside)[0]
            np.maximum.at(last, grp[idx], idx)
            fill = np.nan if x.dtype.kind == "f" else (0 if x.dtype.kind in "iub" else "")
            res = np.full(len(kept), fill, dtype=x.dtype)
            res[last >= 0] = x[last[last >= 0]]
            out[k] = res
        else:
            out[k] = x[kept]
    return out


def _rejected_text(codes: Array) -> Array:
    """The ``rejected`` health column as text (empty when none)."""
    if codes.dtype.kind in "US":
        return codes
    try:
        from .observers.offline import REJECTED_CODES
    except ImportError:  # pragma: no cover - older observers
        REJECTED_CODES = {0: ""}
    lut = {int(k): v for k, v in REJECTED_CODES.items()}
    u, inv = np.unique(codes.astype(np.int64), return_inverse=True)
    return np.asarray([lut.get(int(c), str(int(c))) for c in u], dtype=str)[inv] if len(u) else np.zeros(0, dtype=str)


def _mark_late(rejected: Array, t_out: Array, t_late: Array) -> Array:
    """Vision dropped for arriving later than max_delay, reported on the first output row at or after its time."""
    if len(t_late) == 0:
        return rejected
    k = np.searchsorted(t_out, t_late)
    k = k[k < len(t_out)]
    out = rejected.astype(object)
    for i in k:
        out[i] = "late" if not out[i] else out[i]
    return out.astype(str)


def _parse_columns(columns: Sequence[str] | str | None) -> list[str]:
    if columns is None:
        return []
    items = [columns] if isinstance(columns, str) else list(columns)
    groups: list[str] = []
    for it in items:
        for g in (x.strip() for x in str(it).split(",")):
            if not g:
                continue
            if g == "all":
                groups += list(COLUMN_GROUPS)
            elif g in COLUMN_GROUPS:
                groups.append(g)
            else:
                raise InputError(
                    f"unknown column group {g!r}; known: {', '.join(COLUMN_GROUPS)}, all", where="--columns"
                )
    return list(dict.fromkeys(groups))


def estimate_log(
    source: str | Path | Log,
    output: str | Path | None = None,
    *,
    observer: str = "cascade",
    gains: Mapping[str, Any] | None = None,
    params: Any = None,
    R0: Any = None,
    xi0: Any = None,
    v0: Any = None,
    max_delay: float = 0.5,
    streaming: bool = False,
    time_unit: str = "s",
    log_map: str | Path | None = None,
    relative_time: bool = False,
    columns: Sequence[str] | str | None = None,
    excitation_window: float | None = None,
    truth: str | Path | None = None,
    min_unobservable: float = 5.0,
    check_observability: bool = True,
) -> EstimateResult:
    """Run an observer over a log and return (and, with ``output``, write) the result table.

    Args:
        source: a table file (``.csv``, ``.csv.gz``, ``.parquet``, ``.npz``; see docs/io.md), a flight log or bag
            directory (read by ``relnav.logs.read``), or a :class:`relnav.io.Log`.
        output: where to write the table (format by extension; atomic: a failure leaves a previous file intact),
            with ``OUT.json`` beside it and the same description inside Parquet and MCAP files
            (:func:`describe_output`).  ``.mcap`` always carries the ``cov`` and ``health`` groups.
        observer, gains, params: ``"cascade"``/``"coupled"`` with gain overrides, or a full ``ObserverParams``.
        R0, xi0, v0: initial estimate (default: from the first measurements).
        max_delay: vision arriving later than this after its capture [s] is rejected (asynchronous logs).
        streaming: asynchronous logs: feed the streaming observer in arrival order instead of the merged run.
        time_unit: unit of the file's times (``s``, ``ms``, ``us``, ``ns``).
        log_map: a log map (TOML) for ``relnav.logs``.
        relative_time: output ``t`` starts at zero (default: the log's own clock, ``t + log.t_offset``).
        columns: groups added to the lean default (``t, R_11..R_33, xi_*, v_*, valid``): ``cov`` (diagonal of
            P), ``health`` (per-sample fusion record), ``excitation`` (margins ``exc_*``), ``all``.
        excitation_window: window [s] of the excitation margins (implies the group; default 5 s).
        truth: a truth file: compared at the output times (read and checked before anything is written).
        min_unobservable: a span of at least this many seconds where yaw (or range) is unobservable gives a
            warning line (in ``EstimateResult.warnings``; the CLI prints it); with the excitation group also the
            columns ``unobservable_yaw``/``unobservable_range``.  With ``estimate_bias`` also where the range and
            the UAV accelerometer's bias form one mode over 30 s (``unobservable_range_bias``;
            relnav.logs.observability.range_bias_mode).
        check_observability: run that check also without the excitation group (a coarse, cheap evaluation of the
            margins: every 1 s on a 50 Hz decimation).

    Bad arguments are an :class:`InputError` naming the argument; an estimate that is not finite on some row
    (an overflow from extreme gains or initial values) is an InputError and nothing is written.  A log
    without any vision sample is estimated (dead reckoning, ``EstimateResult.dead_reckoning``) with a
    warning line saying so first.
    """
    job = _prepare(
        source,
        output,
        observer=observer,
        gains=gains,
        params=params,
        R0=R0,
        xi0=xi0,
        v0=v0,
        max_delay=max_delay,
        streaming=streaming,
        time_unit=time_unit,
        log_map=log_map,
        relative_time=relative_time,
        columns=columns,
        excitation_window=excitation_window,
        truth=truth,
        min_unobservable=min_unobservable,
        check_observability=check_observability,
    )
    log, prm, gains = job.log, job.prm, job.gains
    has_b, has_n, vis, vis_extras = _vision_rows(log)
    t1 = time.perf_counter()
    if log.synchronous and not streaming:
        run = _run_synchronous(prm, log, vis, vis_extras, job.R0, job.xi0, job.v0)
    elif not streaming:
        run = _run_merged(prm, log, vis, vis_extras, job.R0, job.xi0, job.v0, job.max_delay)
    else:
        run = _run_streaming(observer, params, gains, log, vis, vis_extras, job.R0, job.xi0, job.v0, job.max_delay)
    t_run = time.perf_counter() - t1
    given = [n for n, x in (("R0", job.R0), ("xi0", job.xi0), ("v0", job.v0)) if x is not None]
    _check_finite(run.t, run.R, run.xi, run.v, run.P, gains, [f"{n} given" for n in given])
    return _finish(
        job,
        run,
        has_b,
        has_n,
        t_run,
        source=source,
        output=output,
        observer=observer,
        log_map=log_map,
        relative_time=relative_time,
        truth=truth,
        check_observability=check_observability,
    )


@dataclass(frozen=True)
class _Job:
    """What :func:`estimate_log` runs on, once its arguments are checked and the log is read."""

    groups: list[str]
    window: float | None
    max_delay: float
    min_unobservable: float
    R0: Any
    xi0: Any
    v0: Any
    out_fmt: str | None
    prm: Any
    truth_data: Any
    log: Log
    t_read: float
    gains: dict[str, Any]


def _prepare(
    source: str | Path | Log,
    output: str | Path | None,
    *,
    observer: str,
    gains: Mapping[str, Any] | None,
    params: Any,
    R0: Any,
    xi0: Any,
    v0: Any,
    max_delay: float,
    streaming: bool,
    time_unit: str,
    log_map: str | Path | None,
    relative_time: bool,
    columns: Sequence[str] | str | None,
    excitation_window: float | None,
    truth: str | Path | None,
    min_unobservable: float,
    check_observability: bool,
) -> _Job:
    """Check every argument (an unknown output extension fails now, not after the run), read the truth and the
    log, and take the camera's lever arm from the log map unless the caller gave one."""
    _check_arguments(
        source,
        output,
        observer,
        gains,
        columns,
        time_unit,
        log_map,
        truth,
        {"streaming": streaming, "relative_time": relative_time, "check_observability": check_observability},
    )
    groups, window = _groups_and_window(columns, excitation_window)
    max_delay = _seconds(max_delay, "--max-delay")
    min_unobservable = _seconds(min_unobservable, "--min-unobservable")
    R0, xi0, v0 = _initial(R0, "R0"), _initial(xi0, "xi0"), _initial(v0, "v0")
    out_fmt = None if output is None else check_output(output)
    if out_fmt == ".mcap":  # MCAP's health channel carries every status field the run records
        groups += [g for g in ("cov", "health") if g not in groups]
    prm = _params(observer, gains, params)
    truth_data = read_truth(truth) if truth is not None else None
    t0 = time.perf_counter()
    log = (
        source
        if isinstance(source, Log)
        else load_log(source, log_map=log_map, time_unit=time_unit, max_imu_gap=prm.max_imu_gap)
    )
    t_read = time.perf_counter() - t0
    gains = dict(gains or {})
    if log.camera_p_BC is not None and params is None and "p_BC" not in gains and any(log.camera_p_BC):
        gains["p_BC"] = log.camera_p_BC  # from the log map's [camera] table
        prm = _params(observer, gains, None)
    return _Job(groups, window, max_delay, min_unobservable, R0, xi0, v0, out_fmt, prm, truth_data, log, t_read, gains)


def _finish(
    job: _Job,
    run: Any,
    has_b: Array,
    has_n: Array,
    t_run: float,
    *,
    source: str | Path | Log,
    output: str | Path | None,
    observer: str,
    log_map: str | Path | None,
    relative_time: bool,
    truth: str | Path | None,
    check_observability: bool,
) -> EstimateResult:
    """The result table, its warnings (no vision first: the others follow from it) and description; written when
    ``output`` is given."""
    log, prm = job.log, job.prm
    tbl = _table(
        log,
        run.t,
        run.R,
        run.xi,
        run.v,
        run.P,
        run.health,
        job.groups,
        run.late_t,
        job.window,
        relative_time,
        prm.gate_chi2,
    )
    if job.out_fmt == ".mcap":
        _add_mcap_columns(tbl, run.P)
    notes = _observability_notes(
        log, run, tbl, job.groups, observer, prm, job.window, job.min_unobservable, check_observability
    )
    n_b, n_n = int(has_b.sum()), int(has_n.sum())
    if n_b == 0 and n_n == 0:  # said first: the other warnings follow from it
        notes = (_no_vision(source, log_map),) + tuple(notes)
    terr = None
    if job.truth_data is not None:
        terr = truth_errors(job.truth_data, run.t, run.R, run.xi, run.v, where=str(truth))
    meta = describe_output(
        tbl,
        params=prm,
        observer="coupled" if prm.coupled else "cascade",
        source=source,
        log_map=log_map,
        mode=run.mode,
        n_bearing=n_b,
        n_normal=n_n,
        relative_time=relative_time,
    )
    t2 = time.perf_counter()
    if output is not None:
        write_result(output, tbl, meta)
    t_write = time.perf_counter() - t2
    n_imu = int(np.sum(log.has_uav)) if log.has_uav is not None else len(log.t)
    return EstimateResult(
        columns=tbl,
        mode=run.mode,
        n_imu=n_imu,
        n_bearing=n_b,
        n_normal=n_n,
        n_late_rejected=run.n_late,
        timings=Timings(job.t_read, t_run, t_write),
        history=run.history,
        output=None if output is None else Path(output),
        truth_errors=terr,
        warnings=notes,
        metadata=meta,
    )


def _groups_and_window(columns: Sequence[str] | str | None, excitation_window: Any) -> tuple[list[str], float]:
    """The column groups asked for (a window for the margins implies the excitation group) and that window."""
    groups = _parse_columns(columns)
    if excitation_window is not None:
        excitation_window = _seconds(excitation_window, "--excitation", positive=True)
        if "excitation" not in groups:
            groups.append("excitation")
    return groups, excitation_window or DEFAULT_EXCITATION_WINDOW


def _vision_rows(log: Log) -> tuple[Array, Array, Array, dict[str, Array]]:
    """Rows with a bearing, with a normal, with any vision (a range counts), and the extras on the vision rows."""
    has_b = np.isfinite(log.bearing).all(axis=1)
    has_n = np.isfinite(log.normal).all(axis=1)
    ext = log.extras or {}
    has_r = np.isfinite(ext["range"]) if "range" in ext else np.zeros(len(log.t), bool)
    vis = has_b | has_n | has_r
    return has_b, has_n, vis, {k: np.asarray(x)[vis] for k, x in ext.items()}


@dataclass
class _Run:
    """What one observer run gives the table: the history, its output rows (the UAV IMU times) and a mode line."""

    history: Any
    t: Array
    R: Array
    xi: Array
    v: Array
    P: Array
    health: dict[str, Array] | None
    mode: str
    n_late: int = 0
    #: capture times of the vision rejected as later than max_delay (marked "late" in the rejected column)
    late_t: Array = field(default_factory=lambda: np.zeros(0))


def _run_synchronous(prm: Any, log: Log, vis: Array, extras: Mapping[str, Array], R0: Any, xi0: Any, v0: Any) -> _Run:
    """Rows holding both IMUs (and the vision of that instant): the offline driver on the rows as they are."""
    names = {"imu": log.t, "t": log.t, "t_vis": log.t[vis], "bearing": log.t[vis], "normal": log.t[vis]}
    h = _run_offline(
        prm,
        (log.t, log.omega_B, log.a_B, log.omega_T, log.a_T, log.t[vis], log.bearing[vis], log.normal[vis]),
        R0,
        xi0,
        v0,
        True,
        log,
        names,
        extras,
    )
    return _Run(h, h.t, h.R, h.xi, h.v, h.P_diag, getattr(h, "health", None), "synchronous")


def _run_merged(
    prm: Any, log: Log, vis: Array, extras: Mapping[str, Array], R0: Any, xi0: Any, v0: Any, max_delay: float
) -> _Run:
    """Separate streams merged onto the union of their times (the streaming observers' time line), then the
    offline driver.  Late vision is fused at its capture time either way; a sample arriving more than
    ``max_delay`` after its capture is rejected, as the streaming observer would."""
    from .observers.offline import merge_streams

    u, g = _mask(log.has_uav, log), _mask(log.has_target, log)
    tm, wB, aB, wT, aT, is_uav = merge_streams(
        log.t[u], log.omega_B[u], log.a_B[u], log.t[g], log.omega_T[g], log.a_T[g]
    )
    tv, bv, nv = log.t[vis], log.bearing[vis], log.normal[vis]
    keep = (tv >= tm[0]) & (tv <= tm[-1])
    late_t = np.zeros(0)
    n_late = 0
    if log.t_arrival is not None:
        late = np.nan_to_num(log.t_arrival[vis] - tv, nan=0.0) > max_delay
        n_late = int(np.sum(late & keep))
        late_t = tv[late & keep]
        keep &= ~late
    names = {"imu": tm, "t": tm, "t_vis": tv[keep], "bearing": tv[keep], "normal": tv[keep]}
    h = _run_offline(
        prm,
        (tm, wB, aB, wT, aT, tv[keep], bv[keep], nv[keep]),
        R0,
        xi0,
        v0,
        True,
        log,
        names,
        {k: x[keep] for k, x in extras.items()},
    )
    health = _fold_health(getattr(h, "health", None), is_uav)
    mode = f"asynchronous streams merged; vision later than --max-delay rejected: {n_late}"
    return _Run(h, h.t[is_uav], h.R[is_uav], h.xi[is_uav], h.v[is_uav], h.P_diag[is_uav], health, mode, n_late, late_t)


def _run_streaming(
    observer: str,
    params: Any,
    gains: Mapping[str, Any],
    log: Log,
    vis: Array,
    extras: Mapping[str, Array],
    R0: Any,
    xi0: Any,
    v0: Any,
    max_delay: float,
) -> _Run:
    """The streaming observer fed in arrival order, exactly as on the vehicle."""
    from .observers.replay import replay
    from .observers.streaming import CascadeObserver, CoupledObserver

    cls = CoupledObserver if observer == "coupled" else CascadeObserver
    if params is not None:
        raise InputError("streaming takes gains, not a params object", where="params")
    obs = cls(R0, xi0, v0, max_delay=max_delay, **gains)
    u, g = _mask(log.has_uav, log), _mask(log.has_target, log)
    arr = None if log.t_arrival is None else np.where(np.isnan(log.t_arrival), log.t, log.t_arrival)[vis]
    h = replay(
        obs,
        log.t[u],
        log.omega_B[u],
        log.a_B[u],
        log.t[g],
        log.omega_T[g],
        log.a_T[g],
        log.t[vis],
        log.bearing[vis],
        log.normal[vis],
        t_vis_arrival=arr,
        extras=dict(extras) or None,
    )
    st = obs.status
    mode = f"asynchronous, streaming replay; vision rejected: {sum(st.rejected.values())} {dict(st.rejected)}"
    return _Run(h, h.t, h.R, h.xi, h.v, h.P_diag, getattr(h, "health", None), mode)


def _add_mcap_columns(tbl: dict[str, Array], P: Array) -> None:
    """The status fields MCAP's health channel carries beyond the table groups: the position sigma and the
    fused counts so far."""
    if "sigma_position" in tbl:
        return
    tbl["sigma_position"] = np.sqrt(np.max(np.clip(P[:, :3], 0, None), axis=1))
    for k in ("fused_bearing", "fused_normal"):
        if k in tbl:
            tbl[f"n_{k}"] = np.cumsum(np.asarray(tbl[k], np.int64))


def _observability_notes(
    log: Log,
    run: _Run,
    tbl: dict[str, Array],
    groups: Sequence[str],
    observer: str,
    prm: Any,
    window: float,
    min_unobservable: float,
    check_observability: bool,
) -> tuple[str, ...]:
    """The warnings of what the log cannot make observable (yaw, range, range with the accelerometer bias)."""
    t_out, R = run.t, run.R
    if "excitation" in groups:
        notes = _unobservable(tbl, observer, min_unobservable, prm.estimate_bias)
    elif check_observability and len(t_out) > 1:
        # say what cannot be estimated even when the margins are not asked for as columns: a coarse check
        # (margins every 1 s on a 50 Hz decimation, the yaw Gramian only where it is used), warnings only
        gram = observer == "coupled" and prm.estimate_bias
        probe = {"t": tbl["t"], **excitation_columns(log, t_out, R, window, step=1.0, yaw_gramian=gram)}
        notes = _unobservable(probe, observer, min_unobservable, prm.estimate_bias)
    else:
        notes = ()
    if prm.estimate_bias and len(t_out) > 1 and ("excitation" in groups or check_observability):
        notes = notes + _range_bias_mode(log, t_out, R, tbl, min_unobservable, flag="excitation" in groups)
    return notes


def _no_vision(source: Any, log_map: Any) -> str:
    """The warning line of a log without vision: what was read and what would bring vision in."""
    if isinstance(source, Log):
        return NO_VISION.format(what="the Log", needs="give bearing and/or normal rows (docs/io.md)")
    if log_map is None and is_table_file(source):
        return NO_VISION.format(
            what=Path(source).name, needs="the table needs bearing_* and/or normal_* columns (docs/io.md)"
        )
    what = Path(source).name
    if log_map is None:
        return NO_VISION.format(
            what=what,
            needs="name the vision source in a log map's [vision] table (source, "
            "kind) and pass it with --map (docs/logs.md)",
        )
    return NO_VISION.format(
        what=what,
        needs=f"the [vision] table of {Path(log_map).name} found no samples; check its source and kind (docs/logs.md)",
    )


def _unobservable(
    tbl: dict[str, Array], observer: str, min_duration: float, estimate_bias: bool = False
) -> tuple[str, ...]:
    """Flags and warning lines of relnav.logs.observability from the ``exc_*`` columns (added to ``tbl``)."""
    try:
        from .logs.observability import unobservable, warning_lines
    except ModuleNotFoundError:
        return ()
    found, flags = unobservable(tbl, observer=observer, min_duration=min_duration, estimate_bias=estimate_bias)
    tbl.update(flags)
    lines = warning_lines(found, bias_mimics_yaw=observer == "coupled" and estimate_bias)
    return tuple(line.removeprefix("warning: ") for line in lines)


def _range_bias_mode(
    log: Log, t: Array, R: Array, tbl: dict[str, Array], min_duration: float, flag: bool
) -> tuple[str, ...]:
    """With bias estimation: warning lines (and, with ``flag``, the column ``unobservable_range_bias``) where the
    range and the UAV accelerometer's bias are one mode (relnav.logs.observability.range_bias_mode), from margins
    over RANGE_AB_WINDOW s every 10 s."""
    try:
        from .logs.observability import range_bias_mode, warning_lines
    except ModuleNotFoundError:
        return ()
    from .excitation import RANGE_AB_WINDOW

    cols = excitation_columns(log, t, R, RANGE_AB_WINDOW, step=10.0)
    found, bad = range_bias_mode({"t": tbl["t"], **cols}, min_duration)
    if flag:
        tbl["unobservable_range_bias"] = bad
    return tuple(line.removeprefix("warning: ") for line in warning_lines(found))


def _mask(m: Array | None, log: Log) -> Array:
    return np.ones(len(log.t), bool) if m is None else m


def _table(
    log: Log,
    t: Array,
    R: Array,
    xi: Array,
    v: Array,
    P: Array,
    health: dict[str, Array] | None,
    groups: Sequence[str],
    late_t: Array,
    window: float,
    relative_time: bool,
    gate_chi2: float = 13.8,
) -> dict[str, Array]:
    """The output columns: lean default, ``valid``, then the groups in the order asked."""
    t_col = t - t[0] if relative_time and len(t) else t + log.t_offset
    tbl = estimate_columns(t_col, R, xi, v)
    if health is not None and "valid" in health:
        tbl["valid"] = np.asarray(health["valid"]).astype(np.uint8)
    elif health is not None and "dt_bearing" in health:
        tbl["valid"] = valid_rows(health, P, gate_chi2)
    else:  # the observer run did not say: unknown (empty cells), never a guess
        tbl["valid"] = np.full(len(t), np.nan)
    for g in groups:
        if g == "cov":
            tbl.update({c: P[:, j] for j, c in enumerate(p_columns(P.shape[1]))})
        elif g == "health":
            if health is None:
                raise InputError(
                    "the observer run did not record health (per-sample fusion record); drop 'health' from --columns",
                    where="--columns",
                )
            for k in HEALTH_COLUMNS:
                if k not in health:
                    raise InputError(f"the observer run did not record health column {k!r}", where="--columns")
                x = np.asarray(health[k])
                tbl[k] = _mark_late(_rejected_text(x), t, late_t) if k == "rejected" else x
            tbl.update({k: np.asarray(x) for k, x in health.items() if k.startswith(("b_", "sd_b_"))})
        elif g == "excitation":
            tbl.update(excitation_columns(log, t, R, window))
    return tbl


def valid_rows(health: dict[str, Array], P_diag: Array, gate_chi2: float) -> Array:
    """The streaming observers' ``status.valid`` rule on recorded rows (0/1): a bearing fused within
    ``VALID_TIMEOUT`` s, the position sigma ``sqrt(max P_xi,ii)`` at most ``VALID_POSITION_SIGMA`` m, and the last
    normal consistent (NIS at most ``gate_chi2``; carried over rows without a normal).  The tilt-variance bound of
    the streaming rule is not recorded offline and is not applied here."""
    from .observers.streaming import VALID_POSITION_SIGMA, VALID_TIMEOUT

    dt_b = np.asarray(health["dt_bearing"], float)
    sig = np.sqrt(np.max(np.asarray(P_diag, float)[:, :3], axis=1))
    nis = np.asarray(health["nis_normal"], float).copy()
    idx = np.where(np.isfinite(nis), np.arange(len(nis)), 0)  # last normal's NIS carried forward
    nis = nis[np.maximum.accumulate(idx)] if len(nis) else nis
    ok = (dt_b <= VALID_TIMEOUT) & (sig <= VALID_POSITION_SIGMA) & ~(nis > gate_chi2)
    return ok.astype(np.uint8)


def excitation_columns(
    log: Log, t: Array, R: Array, window: float, step: float = 0.1, max_rate: float = 50.0, yaw_gramian: bool = True
) -> dict[str, Array]:
    """Excitation margins (relnav.excitation) over ``window`` s, evaluated every ``step`` s and held on the rows.

    The margins are windowed integrals of slowly varying directions, so they are evaluated on the rows decimated
    to at most ``max_rate`` Hz (the gyros' rotation still integrated by the monitor's first-order hold between the
    kept rows); each bearing goes to the kept row at or after its time.  On a 1 kHz log this is ~20x cheaper and
    changes the margins by far less than their thresholds' spacing."""
    from .excitation import margins

    stride = 1
    if len(t) > 2:
        dt = float(np.median(np.diff(t)))
        if dt > 0:  # a subnormal median step would overflow 1/(rate dt): no decimation is then the answer
            stride = max(1, min(len(t), int(round(min(1.0 / (max_rate * dt), float(len(t)))))))
    td, Rd = t[::stride], R[::stride]

    def at(mask: Array | None, x: Array) -> Array:
        m = _mask(mask, log)
        return np.stack([np.interp(td, log.t[m], x[m, j]) for j in range(3)], axis=1)

    wB, wT, aT = at(log.has_uav, log.omega_B), at(log.has_target, log.omega_T), at(log.has_target, log.a_T)
    bearing = np.full((len(td), 3), np.nan)
    ok = np.isfinite(log.bearing).all(axis=1)
    k = np.searchsorted(td, log.t[ok])  # each bearing on the kept row at or after its time
    keep = k < len(td)
    bearing[k[keep]] = log.bearing[ok][keep]
    m = margins(td, wB, wT, aT, bearing, Rd, window=window, step=step, yaw_gramian=yaw_gramian)
    cols = m.as_columns()
    row = np.clip(np.searchsorted(m.t, t, side="right") - 1, 0, len(m.t) - 1)
    return {k: np.asarray(x, float)[row] for k, x in cols.items() if k != "t"}


__all__ = [
    "COLUMN_GROUPS",
    "EstimateResult",
    "Timings",
    "TruthErrors",
    "estimate_log",
    "excitation_columns",
    "load_log",
    "read_truth",
    "truth_errors",
]
