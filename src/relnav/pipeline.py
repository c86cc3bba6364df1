"""The ``relnav estimate`` pipeline as a library call: :func:`estimate_log`.

Read a log (CSV, ``.csv.gz``, Parquet, ``.npz``, or a flight log through :mod:`relnav.logs`), merge its
streams, pick the path (synchronous rows, asynchronous streams merged offline, or the streaming observer in
arrival order), reject vision later than ``max_delay``, run the observer, build the result table (lean default
columns plus the groups asked for) and write it atomically.  The command line is a thin layer over this.
"""

from __future__ import annotations

import inspect
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .errors import InputError
from .io import (AXES, FORMATS, Log, estimate_columns, output_format, p_columns, read_columns, read_log, table_format,
                 write_table)

Array = np.ndarray

#: ``--columns`` groups (``valid`` is always written; ``all`` = every group)
COLUMN_GROUPS = ("cov", "health", "excitation")
#: names of flight-log formats by extension, for messages when relnav.logs is missing
LOG_FORMATS = {".bag": "ROS 1 bag", ".mcap": "MCAP (ROS 2)", ".db3": "ROS 2 bag (sqlite3)", ".ulg": "PX4 ULog",
               ".bin": "ArduPilot DataFlash", ".log": "ArduPilot DataFlash", ".tlog": "MAVLink telemetry"}
HEALTH_COLUMNS = ("dt_bearing", "dt_normal", "nis_bearing", "nis_normal", "fused_bearing", "fused_normal", "rejected")
DEFAULT_EXCITATION_WINDOW = 5.0
#: outputs written by relnav.logs (not tables): extension -> what it is
LOG_OUTPUTS = {".mcap": "MCAP (foxglove.PoseInFrame + health JSON)"}


def check_output(path: str | Path) -> str:
    """The output format of ``path`` (a table format, or ``.mcap``); InputError for anything else."""
    if str(path).lower().endswith(tuple(LOG_OUTPUTS)):
        if Path(path).is_dir():
            raise InputError("is a directory, not a file name", where=str(path))
        return ".mcap"
    try:
        return output_format(path)
    except InputError as e:
        if "unknown output format" in str(e):
            raise InputError(f"unknown output format {Path(path).name!r}: the name must end in "
                             f"{', '.join(FORMATS + tuple(LOG_OUTPUTS))}", where=str(path)) from None
        raise


def write_result(path: str | Path, table: Mapping[str, Array]) -> None:
    """Write a result table by extension, atomically; ``.mcap`` through ``relnav.logs.mcap_out.write_mcap``
    (the pose ``R``, ``xi`` plus every other numeric column as health JSON)."""
    if check_output(path) != ".mcap":
        write_table(path, table)
        return
    from .io import R_COLUMNS, atomic_output

    try:
        from .logs.mcap_out import write_mcap
    except ModuleNotFoundError as e:
        raise InputError(f"MCAP output needs the log readers (relnav.logs): {e}", where=str(path)) from None
    t = np.asarray(table["t"], float)
    R = np.column_stack([table[c] for c in R_COLUMNS]).reshape(-1, 3, 3)
    xi = np.column_stack([table[f"xi_{a}"] for a in AXES])
    pose = {"t", *R_COLUMNS, *(f"xi_{a}" for a in AXES)}
    health = {k: np.asarray(v, float) for k, v in table.items()
              if k not in pose and np.asarray(v).dtype.kind in "fiub"}
    with atomic_output(path) as tmp:
        write_mcap(tmp, t, R, xi, health)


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

    def __getitem__(self, name: str) -> Array:
        return self.columns[name]

    @property
    def names(self) -> list[str]:
        return list(self.columns)

    def summary(self) -> str:
        """The one line ``relnav estimate`` prints."""
        tm = self.timings
        return (f"{self.n_imu} UAV IMU samples, {self.n_bearing} bearings, {self.n_normal} normals ({self.mode}) -> "
                f"{self.output if self.output is not None else '(not written)'} (read {tm.read:.2f} s, estimate "
                f"{tm.run:.2f} s = {self.n_imu / max(tm.run, 1e-9):,.0f} samples/s, write {tm.write:.2f} s)")


# ------------------------------------------------------------------------------------------ reading


def is_table_file(path: str | Path) -> bool:
    """A file read by :mod:`relnav.io` itself (not a flight log)."""
    p = Path(path)
    return table_format(p) is not None and not p.is_dir()


def load_log(source: str | Path, *, log_map: str | Path | None = None, time_unit: str = "s",
             max_imu_gap: float | None = None) -> Log:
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
        raise InputError(f"cannot read {fmt} logs: the log readers (relnav.logs) are not installed; "
                         f"tables ({known}) are read directly", where=str(p)) from None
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
    names = ["t", *(f"R_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)), *(f"xi_{a}" for a in AXES),
             *(f"v_{a}" for a in AXES)]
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


def truth_errors(truth: tuple[Array, Array, Array, Array], t: Array, R: Array, xi: Array, v: Array,
                 where: str = "truth") -> TruthErrors:
    """Errors of the estimate at the output times found in the truth (exactly equal times)."""
    from .lie import angle

    tt, Rt, xit, vt = truth
    idx = np.searchsorted(tt, t)
    ok = (idx < len(tt)) & (tt[np.minimum(idx, len(tt) - 1)] == t)
    k = np.nonzero(ok)[0]
    if len(k) == 0:
        raise InputError("no output time matches a time of the truth file", where=where)
    att = np.rad2deg(angle(R[k] @ np.swapaxes(Rt[idx[k]], -1, -2)))
    return TruthErrors(t=t[k], attitude_deg=att, position_m=np.linalg.norm(xi[k] - xit[idx[k]], axis=1),
                       velocity_m_s=np.linalg.norm(v[k] - vt[idx[k]], axis=1))


# ------------------------------------------------------------------------------------------ running


def _params(observer: str, gains: Mapping[str, Any] | None, params: Any) -> Any:
    from .observers.params import ObserverParams

    if params is not None:
        if gains:
            raise InputError("give either params or gains, not both", where="gains")
        return params
    if observer not in ("cascade", "coupled"):
        raise InputError(f"observer must be 'cascade' or 'coupled', got {observer!r}", where="--observer")
    base = ObserverParams.coupled_default if observer == "coupled" else ObserverParams.cascade
    try:
        return base(**dict(gains or {}))
    except TypeError as e:
        raise InputError(str(e), where="--gain") from None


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
    msg = (e.args[0][:m.start()] + e.args[0][m.end():]).strip(" ,")
    return InputError(msg, where=e.where or "t", row=int(log.row[j]))


def _run_offline(params: Any, args: tuple[Array, ...], R0: Any, xi0: Any, v0: Any, health: bool,
                 log: Log, names: Mapping[str, Array], extras: Mapping[str, Array] | None = None) -> Any:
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
    return np.asarray([lut.get(int(c), str(int(c))) for c in u], dtype=str)[inv] if len(u) else \
        np.zeros(0, dtype=str)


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
                raise InputError(f"unknown column group {g!r}; known: {', '.join(COLUMN_GROUPS)}, all",
                                 where="--columns")
    return list(dict.fromkeys(groups))


def estimate_log(source: str | Path | Log, output: str | Path | None = None, *, observer: str = "cascade",
                 gains: Mapping[str, Any] | None = None, params: Any = None, R0: Any = None, xi0: Any = None,
                 v0: Any = None, max_delay: float = 0.5, streaming: bool = False, time_unit: str = "s",
                 log_map: str | Path | None = None, relative_time: bool = False,
                 columns: Sequence[str] | str | None = None, excitation_window: float | None = None,
                 truth: str | Path | None = None, min_unobservable: float = 5.0,
                 check_observability: bool = True) -> EstimateResult:
    """Run an observer over a log and return (and, with ``output``, write) the result table.

    Args:
        source: a table file (``.csv``, ``.csv.gz``, ``.parquet``, ``.npz``; see docs/io.md), a flight log or bag
            directory (read by ``relnav.logs.read``), or a :class:`relnav.io.Log`.
        output: where to write the table (format by extension; atomic: a failure leaves a previous file intact).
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
    """
    groups = _parse_columns(columns)
    if excitation_window is not None:
        if not (isinstance(excitation_window, (int, float)) and np.isfinite(excitation_window)
                and excitation_window > 0):
            raise InputError(f"must be a positive number of seconds, got {excitation_window!r}", where="--excitation")
        if "excitation" not in groups:
            groups.append("excitation")
    if not (isinstance(max_delay, (int, float)) and np.isfinite(max_delay) and max_delay >= 0):
        raise InputError(f"must be a finite number >= 0, got {max_delay!r}", where="--max-delay")
    if output is not None:
        check_output(output)  # an unknown extension fails now, not after the run
    prm = _params(observer, gains, params)
    truth_data = read_truth(truth) if truth is not None else None
    t0 = time.perf_counter()
    log = source if isinstance(source, Log) else load_log(source, log_map=log_map, time_unit=time_unit,
                                                          max_imu_gap=prm.max_imu_gap)
    t_read = time.perf_counter() - t0
    gains = dict(gains or {})
    if log.camera_p_BC is not None and params is None and "p_BC" not in gains and any(log.camera_p_BC):
        gains["p_BC"] = log.camera_p_BC  # from the log map's [camera] table
        prm = _params(observer, gains, None)
    want_health = True  # `valid` is always written; health is cheap to record
    has_b = np.isfinite(log.bearing).all(axis=1)
    has_n = np.isfinite(log.normal).all(axis=1)
    ext = log.extras or {}
    has_r = np.isfinite(ext["range"]) if "range" in ext else np.zeros(len(log.t), bool)
    vis = has_b | has_n | has_r

    def extras_at(rows: Array) -> dict[str, Array]:
        return {k: np.asarray(x)[rows] for k, x in ext.items()}
    t1 = time.perf_counter()
    late_t = np.zeros(0)
    n_late = 0
    if log.synchronous and not streaming:
        names = {"imu": log.t, "t": log.t, "t_vis": log.t[vis], "bearing": log.t[vis], "normal": log.t[vis]}
        h = _run_offline(prm, (log.t, log.omega_B, log.a_B, log.omega_T, log.a_T, log.t[vis], log.bearing[vis],
                               log.normal[vis]), R0, xi0, v0, want_health, log, names, extras_at(vis))
        health = getattr(h, "health", None)
        mode = "synchronous"
        t_out, R, xi, v, P = h.t, h.R, h.xi, h.v, h.P_diag
    elif not streaming:
        # separate streams: merged onto the union of their times (the streaming observers' time line), then the
        # offline driver.  Late vision is fused at its capture time either way; a sample arriving more than
        # max_delay after its capture is rejected, as the streaming observer would.
        from .observers.offline import merge_streams

        u, g = _mask(log.has_uav, log), _mask(log.has_target, log)
        tm, wB, aB, wT, aT, is_uav = merge_streams(log.t[u], log.omega_B[u], log.a_B[u], log.t[g], log.omega_T[g],
                                                   log.a_T[g])
        tv, bv, nv = log.t[vis], log.bearing[vis], log.normal[vis]
        keep = (tv >= tm[0]) & (tv <= tm[-1])
        if log.t_arrival is not None:
            late = np.nan_to_num(log.t_arrival[vis] - tv, nan=0.0) > max_delay
            n_late = int(np.sum(late & keep))
            late_t = tv[late & keep]
            keep &= ~late
        names = {"imu": tm, "t": tm, "t_vis": tv[keep], "bearing": tv[keep], "normal": tv[keep]}
        h = _run_offline(prm, (tm, wB, aB, wT, aT, tv[keep], bv[keep], nv[keep]), R0, xi0, v0, want_health, log,
                         names, {k: x[keep] for k, x in extras_at(vis).items()})
        health = _fold_health(getattr(h, "health", None), is_uav)
        t_out, R, xi, v, P = h.t[is_uav], h.R[is_uav], h.xi[is_uav], h.v[is_uav], h.P_diag[is_uav]
        mode = f"asynchronous streams merged; vision later than --max-delay rejected: {n_late}"
    else:  # streaming: the streaming observer fed in arrival order, exactly as on the vehicle
        from .observers.replay import replay
        from .observers.streaming import CascadeObserver, CoupledObserver

        cls = CoupledObserver if observer == "coupled" else CascadeObserver
        if params is not None:
            raise InputError("streaming takes gains, not a params object", where="params")
        obs = cls(R0, xi0, v0, max_delay=max_delay, **gains)
        u, g = _mask(log.has_uav, log), _mask(log.has_target, log)
        arr = None if log.t_arrival is None else np.where(np.isnan(log.t_arrival), log.t, log.t_arrival)[vis]
        h = replay(obs, log.t[u], log.omega_B[u], log.a_B[u], log.t[g], log.omega_T[g], log.a_T[g], log.t[vis],
                   log.bearing[vis], log.normal[vis], t_vis_arrival=arr, extras=extras_at(vis) or None)
        st = obs.status
        health = getattr(h, "health", None)
        t_out, R, xi, v, P = h.t, h.R, h.xi, h.v, h.P_diag
        mode = f"asynchronous, streaming replay; vision rejected: {sum(st.rejected.values())} {dict(st.rejected)}"
    t_run = time.perf_counter() - t1
    tbl = _table(log, t_out, R, xi, v, P, health, groups, late_t,
                 excitation_window or DEFAULT_EXCITATION_WINDOW, relative_time, prm.gate_chi2)
    if "excitation" in groups:
        notes = _unobservable(tbl, observer, min_unobservable, prm.estimate_bias)
    elif check_observability and len(t_out) > 1:
        # say what cannot be estimated even when the margins are not asked for as columns: a coarse check
        # (margins every 1 s on a 50 Hz decimation, the yaw Gramian only where it is used), warnings only
        gram = observer == "coupled" and prm.estimate_bias
        probe = {"t": tbl["t"], **excitation_columns(log, t_out, R, excitation_window or DEFAULT_EXCITATION_WINDOW,
                                                     step=1.0, yaw_gramian=gram)}
        notes = _unobservable(probe, observer, min_unobservable, prm.estimate_bias)
    else:
        notes = ()
    if prm.estimate_bias and len(t_out) > 1 and ("excitation" in groups or check_observability):
        notes = notes + _range_bias_mode(log, t_out, R, tbl, min_unobservable, flag="excitation" in groups)
    terr = None
    if truth_data is not None:
        terr = truth_errors(truth_data, t_out, R, xi, v, where=str(truth))
    t2 = time.perf_counter()
    if output is not None:
        write_result(output, tbl)
    t_write = time.perf_counter() - t2
    n_imu = int(np.sum(log.has_uav)) if log.has_uav is not None else len(log.t)
    return EstimateResult(columns=tbl, mode=mode, n_imu=n_imu, n_bearing=int(has_b.sum()), n_normal=int(has_n.sum()),
                          n_late_rejected=n_late, timings=Timings(t_read, t_run, t_write), history=h,
                          output=None if output is None else Path(output), truth_errors=terr, warnings=notes)


def _unobservable(tbl: dict[str, Array], observer: str, min_duration: float,
                  estimate_bias: bool = False) -> tuple[str, ...]:
    """Flags and warning lines of relnav.logs.observability from the ``exc_*`` columns (added to ``tbl``)."""
    try:
        from .logs.observability import unobservable, warning_lines
    except ModuleNotFoundError:
        return ()
    found, flags = unobservable(tbl, observer=observer, min_duration=min_duration, estimate_bias=estimate_bias)
    tbl.update(flags)
    lines = warning_lines(found, bias_mimics_yaw=observer == "coupled" and estimate_bias)
    return tuple(line.removeprefix("warning: ") for line in lines)


def _range_bias_mode(log: Log, t: Array, R: Array, tbl: dict[str, Array], min_duration: float,
                     flag: bool) -> tuple[str, ...]:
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


def _table(log: Log, t: Array, R: Array, xi: Array, v: Array, P: Array, health: dict[str, Array] | None,
           groups: Sequence[str], late_t: Array, window: float, relative_time: bool,
           gate_chi2: float = 13.8) -> dict[str, Array]:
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
                raise InputError("the observer run did not record health (per-sample fusion record); "
                                 "drop 'health' from --columns", where="--columns")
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


def excitation_columns(log: Log, t: Array, R: Array, window: float, step: float = 0.1,
                       max_rate: float = 50.0, yaw_gramian: bool = True) -> dict[str, Array]:
    """Excitation margins (relnav.excitation) over ``window`` s, evaluated every ``step`` s and held on the rows.

    The margins are windowed integrals of slowly varying directions, so they are evaluated on the rows decimated
    to at most ``max_rate`` Hz (the gyros' rotation still integrated by the monitor's first-order hold between the
    kept rows); each bearing goes to the kept row at or after its time.  On a 1 kHz log this is ~20x cheaper and
    changes the margins by far less than their thresholds' spacing."""
    from .excitation import margins

    stride = 1
    if len(t) > 2:
        dt = float(np.median(np.diff(t)))
        if dt > 0:
            stride = max(1, int(round(1.0 / (max_rate * dt))))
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


__all__ = ["COLUMN_GROUPS", "EstimateResult", "Timings", "TruthErrors", "estimate_log", "excitation_columns",
           "load_log", "read_truth", "truth_errors"]
