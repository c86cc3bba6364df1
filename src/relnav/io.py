"""CSV log format of ``relnav estimate`` / ``relnav simulate`` (documented in the README).

Input: a header row, any column order.  Required: ``t`` and the 12 IMU columns ``omega_B_x/_y/_z``,
``a_B_x/_y/_z``, ``omega_T_x/_y/_z``, ``a_T_x/_y/_z``.  Optional: ``bearing_x/_y/_z``, ``normal_x/_y/_z``,
``t_arrival``; an empty or NaN cell means no measurement of that kind on that row.  Other columns are ignored.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError

Array = np.ndarray

AXES = ("x", "y", "z")
IMU_GROUPS = ("omega_B", "a_B", "omega_T", "a_T")
VISION_GROUPS = ("bearing", "normal")
IMU_COLUMNS = tuple(f"{g}_{a}" for g in IMU_GROUPS for a in AXES)
VISION_COLUMNS = tuple(f"{g}_{a}" for g in VISION_GROUPS for a in AXES)
R_COLUMNS = tuple(f"R_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3))


@dataclass(frozen=True)
class Log:
    """A parsed input log.  Arrays are per row; a row may hold any of the streams (NaN rows where absent).

    ``has_uav``/``has_target`` mark the rows carrying each IMU; in a synchronous log every row has both.
    ``t_arrival`` is the arrival time of the row's vision sample (NaN: at its capture time ``t``).
    """

    t: Array
    omega_B: Array
    a_B: Array
    omega_T: Array
    a_T: Array
    bearing: Array
    normal: Array
    has_uav: Array | None = None
    has_target: Array | None = None
    t_arrival: Array | None = None

    @property
    def synchronous(self) -> bool:
        return (self.has_uav is None or bool(self.has_uav.all())) and \
            (self.has_target is None or bool(self.has_target.all())) and \
            (self.t_arrival is None or bool(np.isnan(self.t_arrival).all()))


def _parse_float(cell: str, row: int, col: str) -> float:
    try:
        return float(cell)
    except ValueError:
        raise InputError(f"not a number: {cell!r}", where=col, row=row) from None


_GROUPS = IMU_GROUPS + VISION_GROUPS


def _check_header(header: list[str], path: Path) -> None:
    missing = [c for c in ("t",) + IMU_COLUMNS if c not in header]
    if missing:
        raise InputError(f"missing column {missing[0]!r}", where=str(path))
    dup = {c for c in header if header.count(c) > 1 and c}
    if dup:
        raise InputError(f"duplicate column {sorted(dup)[0]!r}", where=str(path))
    for g in VISION_GROUPS:
        names = [f"{g}_{a}" for a in AXES]
        present = [n in header for n in names]
        if any(present) and not all(present):
            raise InputError(f"column {names[present.index(False)]!r} missing while other {g} columns exist",
                             where=str(path))


def _columns(header: list[str]) -> tuple[str, ...]:
    return ("t",) + IMU_COLUMNS + tuple(c for c in VISION_COLUMNS if c in header) + \
        (("t_arrival",) if "t_arrival" in header else ())


def _read_rows(path: Path) -> tuple[list[list[float]], list[int], tuple[str, ...]]:
    """The checking reader: every cell parsed on its own, errors name the row and column."""
    try:
        f = path.open(newline="")
    except OSError as e:
        raise InputError(f"cannot open: {e.strerror}", where=str(path)) from None
    with f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise InputError("empty file (no header)", where=str(path)) from None
        _check_header(header, path)
        cols = _columns(header)
        idx = [header.index(c) for c in cols]
        rows: list[list[float]] = []
        rownum: list[int] = []
        for rnum, rec in enumerate(reader, start=2):
            if not rec or all(not c.strip() for c in rec):
                continue
            if len(rec) < len(header):
                rec = rec + [""] * (len(header) - len(rec))
            vals = []
            for c, i in zip(cols, idx):
                cell = rec[i].strip()
                if cell == "" or cell.lower() == "nan":
                    if c == "t":
                        raise InputError("empty or NaN time", where=c, row=rnum)
                    vals.append(math.nan)
                    continue
                x = _parse_float(cell, rnum, c)
                if not math.isfinite(x):
                    raise InputError(f"non-finite value {cell!r}", where=c, row=rnum)
                vals.append(x)
            rows.append(vals)
            rownum.append(rnum)
    return rows, rownum, cols


def _read_numeric_fast(path: Path) -> tuple[list[str], Array] | None:
    """All cells as floats with pandas' C parser (empty cells -> NaN); None when pandas is missing or any cell
    is not a number, so that the exact row/column message comes from the checking reader."""
    try:
        import pandas as pd
    except ImportError:
        return None
    try:
        # only the tokens the checking reader accepts mean "missing" (pandas would also take NA, null, None...)
        df = pd.read_csv(path, dtype=np.float64, skip_blank_lines=True, keep_default_na=False,
                         na_values=["", "nan", "NaN", "NAN", "nAn"])
    except (ValueError, pd.errors.ParserError, pd.errors.EmptyDataError):
        return None
    header = [str(c).strip() for c in df.columns]
    if any(h.startswith("Unnamed") or "." in h for h in header):  # duplicates or empty names: let the slow path say
        return None
    return header, df.to_numpy()


def read_log(path: str | Path, *, max_imu_gap: float | None = None) -> Log:
    """Read and validate an input CSV (see :func:`_read_log`); pandas' parser is used when available and every
    error is reported by the checking reader, with its row and column."""
    path = Path(path)
    fast = _read_numeric_fast(path) if path.is_file() else None
    if fast is not None:
        header, table = fast
        try:
            return _read_log(path, max_imu_gap=max_imu_gap, parsed=(header, table))
        except InputError:
            pass  # re-read with the checking reader for the exact row number
    return _read_log(path, max_imu_gap=max_imu_gap)


def _read_log(path: str | Path, *, max_imu_gap: float | None = None,
              parsed: tuple[list[str], Array] | None = None) -> Log:
    """Read and validate an input CSV.  Every problem is an :class:`InputError` naming the row and column.

    Synchronous logs have both IMUs on every row (times strictly increasing).  Asynchronous logs leave the
    cells of a stream empty on rows that belong to other streams; rows are then in non-decreasing time order
    and each IMU stream's times strictly increase.  A vision row may carry ``t_arrival`` (when the sample
    reached the computer; fused by replaying the buffer, see docs/streaming.md).
    """
    path = Path(path)
    if parsed is not None:
        header, table = parsed
        _check_header(header, path)
        cols = _columns(header)
        data = table[:, [header.index(c) for c in cols]] if len(table) else np.zeros((0, len(cols)))
        if len(data) and (np.isnan(data[:, 0]).any() or not np.isfinite(data[~np.isnan(data)]).all()):
            raise InputError("non-finite cell", where=str(path))  # the checking reader names it
        rows, rownum = list(data), list(range(2, len(data) + 2))
    else:
        rows, rownum, cols = _read_rows(path)
    if not rows:
        raise InputError("no data rows", where=str(path))
    data = np.asarray(rows, dtype=float)
    rn = np.asarray(rownum)
    t = data[:, 0]
    groups: dict[str, Array] = {}
    present: dict[str, Array] = {}
    for g in _GROUPS:
        names = [f"{g}_{a}" for a in AXES]
        if names[0] not in cols:
            groups[g] = np.full((len(t), 3), np.nan)
            present[g] = np.zeros(len(t), bool)
            continue
        v = data[:, [cols.index(n) for n in names]]
        nan = np.isnan(v)
        partly = nan.any(axis=1) & ~nan.all(axis=1)
        if partly.any():
            r = int(np.nonzero(partly)[0][0])
            raise InputError(f"{g} given partly (all three cells or none)", where=names[int(np.argmax(nan[r]))],
                             row=int(rn[r]))
        groups[g] = v
        present[g] = ~nan[:, 0]
    has_uav = present["omega_B"] & present["a_B"]
    has_tgt = present["omega_T"] & present["a_T"]
    for g1, g2 in (("omega_B", "a_B"), ("omega_T", "a_T")):
        odd = present[g1] != present[g2]
        if odd.any():
            r = int(np.nonzero(odd)[0][0])
            g = g1 if not present[g1][r] else g2
            raise InputError(f"{g} missing on a row with {g2 if g == g1 else g1}", where=f"{g}_x", row=int(rn[r]))
    if not has_uav.any() or not has_tgt.any():
        raise InputError("no IMU rows for " + ("the UAV" if not has_uav.any() else "the target"), where=str(path))
    empty = ~(has_uav | has_tgt | present["bearing"] | present["normal"])
    if empty.any():
        raise InputError("row holds no measurement", where="t", row=int(rn[np.argmax(empty)]))
    sync = bool(has_uav.all() and has_tgt.all())
    dt = np.diff(t)
    bad = np.nonzero(dt <= 0 if sync else dt < 0)[0]
    if len(bad):
        raise InputError(f"time {t[bad[0] + 1]!r} is not after the previous row's {t[bad[0]]!r}", where="t",
                         row=int(rn[bad[0] + 1]))
    for mask, label in ((has_uav, "UAV"), (has_tgt, "target")):
        ts, rs = t[mask], rn[mask]
        d = np.diff(ts)
        if np.any(d <= 0):
            k = int(np.nonzero(d <= 0)[0][0]) + 1
            raise InputError(f"{label} IMU time {ts[k]!r} repeats the previous {label} sample", where="t", row=int(rs[k]))
        if max_imu_gap is not None and np.any(d > max_imu_gap):
            k = int(np.nonzero(d > max_imu_gap)[0][0]) + 1
            raise InputError(f"gap of {d[k - 1]:.3g} s between {label} IMU samples exceeds {max_imu_gap:g} s",
                             where="t", row=int(rs[k]))
    for g in VISION_GROUPS:
        v = groups[g]
        n = np.linalg.norm(v, axis=1)
        ok = present[g]
        badn = ok & (np.abs(n - 1.0) > 0.1)
        if badn.any():
            r = int(np.nonzero(badn)[0][0])
            raise InputError(f"{g} has length {n[r]:.3g}, not within 10% of 1", where=f"{g}_x", row=int(rn[r]))
        v[ok] /= n[ok, None]
    t_arr = data[:, cols.index("t_arrival")] if "t_arrival" in cols else None
    if t_arr is not None:
        early = ~np.isnan(t_arr) & (t_arr < t)
        if early.any():
            raise InputError("t_arrival before the capture time t", where="t_arrival", row=int(rn[np.argmax(early)]))
    return Log(t=t, omega_B=groups["omega_B"], a_B=groups["a_B"], omega_T=groups["omega_T"], a_T=groups["a_T"],
               bearing=groups["bearing"], normal=groups["normal"], has_uav=has_uav, has_target=has_tgt,
               t_arrival=t_arr)


def _write(path: str | Path, header: list[str], cols: list[Array]) -> None:
    """CSV (17 significant digits: exact round trip), or a compressed ``.npz`` of the same columns when the
    name ends in ``.npz`` (about 20x faster for long logs)."""
    data = np.column_stack(cols)
    if str(path).endswith(".npz"):
        np.savez_compressed(path, **{h: data[:, j] for j, h in enumerate(header)})
        return
    with Path(path).open("w", newline="") as f:
        f.write(",".join(header) + "\n")
        np.savetxt(f, data, delimiter=",", fmt="%.17g")


def write_log(path: str | Path, log: Log) -> None:
    """Write an input CSV; missing vision is written as empty cells."""
    header = ["t", *IMU_COLUMNS, *VISION_COLUMNS]
    data = np.column_stack([log.t, log.omega_B, log.a_B, log.omega_T, log.a_T, log.bearing, log.normal])
    with Path(path).open("w", newline="") as f:
        f.write(",".join(header) + "\n")
        for row in data:
            f.write(",".join("" if math.isnan(x) else repr(float(x)) for x in row) + "\n")


def write_streams(path: str | Path, t_uav: Array, omega_B: Array, a_B: Array, t_tgt: Array, omega_T: Array,
                  a_T: Array, t_vis: Array, bearing: Array, normal: Array, t_arrival: Array | None = None) -> None:
    """Write an asynchronous log: one row per sample of each stream, in time order (UAV, target, vision at
    equal times), other streams' cells empty; vision rows carry ``t_arrival`` when given."""
    nb = len(t_uav) + len(t_tgt) + len(t_vis)
    width = 1 + 12 + 6 + 1
    data = np.full((nb, width), np.nan)
    kind = np.concatenate([np.zeros(len(t_uav)), np.ones(len(t_tgt)), np.full(len(t_vis), 2)])
    data[:, 0] = np.concatenate([t_uav, t_tgt, t_vis])
    a, b = len(t_uav), len(t_uav) + len(t_tgt)
    data[:a, 1:4], data[:a, 4:7] = omega_B, a_B
    data[a:b, 7:10], data[a:b, 10:13] = omega_T, a_T
    data[b:, 13:16], data[b:, 16:19] = bearing, normal
    if t_arrival is not None:
        data[b:, 19] = t_arrival
    keep = ~((kind == 2) & np.isnan(data[:, 13]) & np.isnan(data[:, 16]))  # vision rows with nothing in them
    data, kind = data[keep], kind[keep]
    order = np.lexsort((kind, data[:, 0]))
    header = ["t", *IMU_COLUMNS, *VISION_COLUMNS, "t_arrival"]
    with Path(path).open("w", newline="") as f:
        f.write(",".join(header) + "\n")
        for row in data[order]:
            f.write(",".join("" if math.isnan(x) else repr(float(x)) for x in row) + "\n")


def write_estimates(path: str | Path, t: Array, R: Array, xi: Array, v: Array, P_diag: Array,
                    extra: dict[str, Array] | None = None) -> None:
    """Output CSV: ``t, R_11..R_33`` (row-major), ``xi_x/_y/_z``, ``v_x/_y/_z``, then the diagonal of the
    Riccati matrix ``P_xi_x .. P_v_z`` (``P_theta`` for the coupled observer, ``P_baB_x .. P_baT_z`` with bias
    states), then the ``extra`` columns (e.g. the excitation margins ``exc_*``)."""
    n = P_diag.shape[1]
    pn = [f"P_xi_{a}" for a in AXES] + [f"P_v_{a}" for a in AXES] + (["P_theta"] if n in (7, 13) else [])
    if n >= 12:
        pn += [f"P_baB_{a}" for a in AXES] + [f"P_baT_{a}" for a in AXES]
    extra = extra or {}
    header = ["t", *R_COLUMNS, *(f"xi_{a}" for a in AXES), *(f"v_{a}" for a in AXES), *pn, *extra]
    _write(path, header, [t, R.reshape(len(t), 9), xi, v, P_diag, *(np.asarray(c, float) for c in extra.values())])


def write_truth(path: str | Path, t: Array, R: Array, xi: Array, v: Array) -> None:
    """Ground truth in the output layout (``t, R_11..R_33, xi_*, v_*``)."""
    header = ["t", *R_COLUMNS, *(f"xi_{a}" for a in AXES), *(f"v_{a}" for a in AXES)]
    _write(path, header, [t, R.reshape(len(t), 9), xi, v])


def read_table(path: str | Path) -> tuple[list[str], Array]:
    """A numeric CSV with a header (e.g. a truth or output file)."""
    with Path(path).open() as f:
        header = f.readline().strip().split(",")
    return header, np.atleast_2d(np.loadtxt(path, delimiter=",", skiprows=1))
