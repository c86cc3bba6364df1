"""CSV log format of ``relnav estimate`` / ``relnav simulate`` (documented in the README).

Input: a header row, any column order.  Required: ``t`` and the 12 IMU columns ``omega_B_x/_y/_z``,
``a_B_x/_y/_z``, ``omega_T_x/_y/_z``, ``a_T_x/_y/_z``.  Optional: ``bearing_x/_y/_z``, ``normal_x/_y/_z``; an
empty or NaN cell means no measurement on that row.  Other columns are ignored.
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
    """A parsed input log; vision arrays hold NaN rows where there is no measurement."""

    t: Array
    omega_B: Array
    a_B: Array
    omega_T: Array
    a_T: Array
    bearing: Array
    normal: Array


def _parse_float(cell: str, row: int, col: str) -> float:
    try:
        return float(cell)
    except ValueError:
        raise InputError(f"not a number: {cell!r}", where=col, row=row) from None


def read_log(path: str | Path, *, max_imu_gap: float | None = None) -> Log:
    """Read and validate an input CSV.  Every problem is an :class:`InputError` naming the row and column."""
    path = Path(path)
    try:
        f = path.open(newline="")
    except OSError as e:
        raise InputError(f"cannot open {path}: {e.strerror}", where=str(path)) from None
    with f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise InputError("empty file (no header)", where=str(path)) from None
        missing = [c for c in ("t",) + IMU_COLUMNS if c not in header]
        if missing:
            raise InputError(f"missing column {missing[0]!r}", where=str(path))
        dup = {c for c in header if header.count(c) > 1 and c}
        if dup:
            raise InputError(f"duplicate column {sorted(dup)[0]!r}", where=str(path))
        cols = ("t",) + IMU_COLUMNS + tuple(c for c in VISION_COLUMNS if c in header)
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
                    if c in VISION_COLUMNS:
                        vals.append(math.nan)
                        continue
                    raise InputError("empty or NaN value", where=c, row=rnum)
                x = _parse_float(cell, rnum, c)
                if not math.isfinite(x):
                    raise InputError(f"non-finite value {cell!r}", where=c, row=rnum)
                vals.append(x)
            rows.append(vals)
            rownum.append(rnum)
    if not rows:
        raise InputError("no data rows", where=str(path))
    data = np.asarray(rows)
    t = data[:, 0]
    dt = np.diff(t)
    bad = np.nonzero(dt <= 0)[0]
    if len(bad):
        raise InputError(f"time {t[bad[0] + 1]!r} is not after the previous row's {t[bad[0]]!r}", where="t",
                         row=rownum[int(bad[0]) + 1])
    if max_imu_gap is not None:
        gap = np.nonzero(dt > max_imu_gap)[0]
        if len(gap):
            raise InputError(f"gap of {dt[gap[0]]:.3g} s between IMU samples exceeds {max_imu_gap:g} s",
                             where="t", row=rownum[int(gap[0]) + 1])
    out = {g: data[:, 1 + 3 * k: 4 + 3 * k] for k, g in enumerate(IMU_GROUPS)}
    vis = {}
    for g in VISION_GROUPS:
        names = [f"{g}_{a}" for a in AXES]
        present = [n in cols for n in names]
        if not any(present):
            vis[g] = np.full((len(t), 3), np.nan)
            continue
        if not all(present):
            raise InputError(f"column {names[present.index(False)]!r} missing while other {g} columns exist",
                             where=str(path))
        v = data[:, [cols.index(n) for n in names]]
        some = np.isnan(v).any(axis=1) & ~np.isnan(v).all(axis=1)
        if some.any():
            r = int(np.nonzero(some)[0][0])
            raise InputError(f"{g} given partly", where=names[int(np.argmax(np.isnan(v[r])))], row=rownum[r])
        n = np.linalg.norm(v, axis=1)
        ok = ~np.isnan(n)
        badn = ok & (np.abs(n - 1.0) > 0.1)
        if badn.any():
            r = int(np.nonzero(badn)[0][0])
            raise InputError(f"{g} has length {n[r]:.3g}, not within 10% of 1", where=f"{g}_x", row=rownum[r])
        v[ok] /= n[ok, None]
        vis[g] = v
    return Log(t=t, bearing=vis["bearing"], normal=vis["normal"], **out)


def _write(path: str | Path, header: list[str], cols: list[Array]) -> None:
    data = np.column_stack(cols)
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


def write_estimates(path: str | Path, t: Array, R: Array, xi: Array, v: Array, P_diag: Array) -> None:
    """Output CSV: ``t, R_11..R_33`` (row-major), ``xi_x/_y/_z``, ``v_x/_y/_z``, then the diagonal of the
    Riccati matrix ``P_xi_x .. P_v_z`` (and ``P_theta`` for the coupled observer)."""
    pn = [f"P_xi_{a}" for a in AXES] + [f"P_v_{a}" for a in AXES] + (["P_theta"] if P_diag.shape[1] == 7 else [])
    header = ["t", *R_COLUMNS, *(f"xi_{a}" for a in AXES), *(f"v_{a}" for a in AXES), *pn]
    _write(path, header, [t, R.reshape(len(t), 9), xi, v, P_diag])


def write_truth(path: str | Path, t: Array, R: Array, xi: Array, v: Array) -> None:
    """Ground truth in the output layout (``t, R_11..R_33, xi_*, v_*``)."""
    header = ["t", *R_COLUMNS, *(f"xi_{a}" for a in AXES), *(f"v_{a}" for a in AXES)]
    _write(path, header, [t, R.reshape(len(t), 9), xi, v])


def read_table(path: str | Path) -> tuple[list[str], Array]:
    """A numeric CSV with a header (e.g. a truth or output file)."""
    with Path(path).open() as f:
        header = f.readline().strip().split(",")
    return header, np.atleast_2d(np.loadtxt(path, delimiter=",", skiprows=1))
