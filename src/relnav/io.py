"""Log and table files of ``relnav estimate`` / ``relnav simulate``: CSV (``.csv``, ``.csv.gz``), Parquet, ``.npz``.

The format is chosen by the file name's extension (:func:`table_format`); an unknown output extension is an
error, never a silent CSV.  CSV is read and written with polars (exact round trip: every double is written as
the shortest decimal that reads back to the same double); a file polars cannot parse, or whose values fail a
check, is re-read by a checking reader so that the error names the CSV row and column.  The rules for cells
(which strings are numbers, what is "no value") are in docs/io.md.

Input log columns (any order; other columns are ignored): ``t`` and the 12 IMU columns ``omega_B_x/_y/_z``,
``a_B_x/_y/_z``, ``omega_T_x/_y/_z``, ``a_T_x/_y/_z``.  Optional: ``bearing_x/_y/_z``, ``normal_x/_y/_z``,
``t_arrival``; an empty or NaN cell means no measurement of that kind on that row.

Every output is written atomically (:func:`atomic_output`): to a temporary file in the same folder, renamed over
the target only when complete, so a failed or interrupted run leaves a previous file intact.
"""

from __future__ import annotations

import csv
import gzip
import math
import os
import re
import tempfile
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

from .errors import InputError

Array = np.ndarray

AXES = ("x", "y", "z")
IMU_GROUPS = ("omega_B", "a_B", "omega_T", "a_T")
VISION_GROUPS = ("bearing", "normal")
IMU_COLUMNS = tuple(f"{g}_{a}" for g in IMU_GROUPS for a in AXES)
VISION_COLUMNS = tuple(f"{g}_{a}" for g in VISION_GROUPS for a in AXES)
R_COLUMNS = tuple(f"R_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3))
#: table formats by extension (checked in this order: ``.csv.gz`` before ``.csv``)
FORMATS = (".csv.gz", ".csv", ".parquet", ".npz")
#: ``--time-unit``: the divisor that turns the file's times into seconds
TIME_UNITS = {"s": 1.0, "ms": 1e3, "us": 1e6, "ns": 1e9}
#: plausible IMU magnitudes (the streaming observers' bounds: rad/s, m/s^2)
MAX_RATE = 1e3
MAX_SPECIFIC_FORCE = 1e4
#: cells longer than this cannot be numbers; they are reported (shortened), never parsed
_MAX_CELL = 100
_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_MISSING = re.compile(r"[+-]?nan", re.IGNORECASE)
_INFINITE = re.compile(r"[+-]?inf(?:inity)?", re.IGNORECASE)
_GROUPS = IMU_GROUPS + VISION_GROUPS


@dataclass(frozen=True)
class Log:
    """A parsed input log.  Arrays are per row; a row may hold any of the streams (NaN rows where absent).

    ``has_uav``/``has_target`` mark the rows carrying each IMU; in a synchronous log every row has both.
    ``t_arrival`` is the arrival time of the row's vision sample (NaN: at its capture time ``t``).
    ``row`` is the file row of each entry (CSV: the line, header = 1; Parquet/npz: the record, first = 1), used
    to name rows in error messages.  ``t_offset`` [s] is added to ``t`` to give the log's own clock (a reader may
    subtract a large epoch, e.g. ROS time, to keep the resolution of the arithmetic); ``relnav estimate`` writes
    ``t + t_offset`` unless ``--relative-time``.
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
    row: Array | None = None
    t_offset: float = 0.0
    #: optional per-row vision extras (NaN where absent): ``bearing_cov``/``normal_cov`` (N, 3, 3) rad^2,
    #: ``range``/``range_sigma`` (N,) m (columns ``bearing_cov_11 .. _33``, ``normal_cov_11 .. _33``, ``range``,
    #: ``range_sigma``; from the log readers: a pad pose's range when the map opts in with ``use_range``)
    extras: dict[str, Array] | None = None
    #: the camera centre in B [m] when the source says it (a log map's [camera] p_BC); None: not given
    camera_p_BC: tuple[float, float, float] | None = None

    @property
    def synchronous(self) -> bool:
        return (self.has_uav is None or bool(self.has_uav.all())) and \
            (self.has_target is None or bool(self.has_target.all())) and \
            (self.t_arrival is None or bool(np.isnan(self.t_arrival).all()))


# ------------------------------------------------------------------------------------------ formats, atomic output


def table_format(path: str | Path) -> str | None:
    """``".csv.gz"``, ``".csv"``, ``".parquet"``, ``".npz"`` from the name (case-insensitive), else None."""
    name = str(path).lower()
    return next((f for f in FORMATS if name.endswith(f)), None)


def output_format(path: str | Path) -> str:
    """The format of an output name; an unknown extension is an :class:`InputError` (never a silent CSV)."""
    fmt = table_format(path)
    if fmt is None:
        raise InputError(f"unknown output format {Path(path).name!r}: the name must end in "
                         f"{', '.join(FORMATS)}", where=str(path))
    if Path(path).is_dir():
        raise InputError("is a directory, not a file name", where=str(path))
    return fmt


@contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path in ``path``'s folder; on success it replaces ``path`` (``os.replace``), on any
    exception (a write error, a full disk, KeyboardInterrupt) it is removed and ``path`` is left untouched."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=folder)
    except OSError as exc:  # name the user's path, not the temporary one
        raise InputError(f"cannot write here: {exc.strerror or exc}", where=str(path)) from None
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        try:
            mode = path.stat().st_mode & 0o7777  # keep an existing file's permissions
        except OSError:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise


def _short(text: str, n: int = 24) -> str:
    """A cell for an error message: repr, cut to ``n`` characters."""
    r = repr(text)
    return r if len(r) <= n else r[: n - 4] + "...'" + f" ({len(text)} characters)"


# ------------------------------------------------------------------------------------------ writing


def _polars() -> Any:
    import polars as pl

    return pl


def write_table(path: str | Path, columns: Mapping[str, Array]) -> None:
    """Write named 1-D columns (floats, ints, bools or strings), atomically, in the format of the extension.

    CSV: shortest round-trip decimals, NaN as an empty cell, bools as 0/1; ``.csv.gz`` the same, gzip'ed.
    Parquet: one column each (zstd).  ``.npz``: one array each (``np.savez``, no pickle)."""
    fmt = output_format(path)
    cols = {k: np.asarray(v) for k, v in columns.items()}
    lengths = {len(v) for v in cols.values()}
    if len(lengths) > 1:
        raise ValueError(f"columns of different lengths: {sorted(lengths)}")
    with atomic_output(path) as tmp:
        if fmt == ".npz":
            try:
                with tmp.open("wb") as f:
                    np.savez(f, **cols)
            except OSError as e:
                raise OSError(f"cannot write {path}: {e.strerror or e}") from None
            return
        pl = _polars()
        series = []
        for k, v in cols.items():
            if v.dtype == bool:
                v = v.astype(np.uint8)
            if v.dtype.kind == "f":
                series.append(pl.Series(k, np.ascontiguousarray(v, dtype=np.float64), nan_to_null=fmt != ".parquet"))
            elif v.dtype.kind in "US":
                series.append(pl.Series(k, v.astype(str).tolist(), dtype=pl.String))
            else:
                series.append(pl.Series(k, v))
        df = pl.DataFrame(series)
        try:
            if fmt == ".parquet":
                df.write_parquet(tmp)
            elif fmt == ".csv.gz":
                with gzip.open(tmp, "wb", compresslevel=6) as f:
                    df.write_csv(f)
            else:
                df.write_csv(tmp)
        except OSError as e:
            raise OSError(f"cannot write {path}: {e.strerror or str(e).splitlines()[0][:120]}") from None
        except pl.exceptions.PolarsError as e:  # polars reports I/O errors (full disk, EFBIG) as ComputeError
            msg = str(e).split("\n")[0]
            m = re.search(r"underlying IO error: (.*)", msg)
            raise OSError(f"cannot write {path}: {m.group(1) if m else msg[:120]}") from None


def _vision_columns(log: Log) -> dict[str, Array]:
    return {**{f"bearing_{a}": log.bearing[:, j] for j, a in enumerate(AXES)},
            **{f"normal_{a}": log.normal[:, j] for j, a in enumerate(AXES)}}


def write_log(path: str | Path, log: Log) -> None:
    """Write an input log (any format by extension); absent values (NaN) are empty CSV cells; ``t_arrival`` is
    written when the log has one with a finite value."""
    cols: dict[str, Array] = {"t": log.t}
    for g in IMU_GROUPS:
        x = getattr(log, g)
        cols.update({f"{g}_{a}": x[:, j] for j, a in enumerate(AXES)})
    cols.update(_vision_columns(log))
    if log.t_arrival is not None and np.isfinite(log.t_arrival).any():
        cols["t_arrival"] = log.t_arrival
    write_table(path, cols)


def streams_log(t_uav: Array, omega_B: Array, a_B: Array, t_tgt: Array | None, omega_T: Array, a_T: Array,
                t_vis: Array, bearing: Array, normal: Array, t_arrival: Array | None = None) -> Log:
    """The row layout of a log from separate streams, each sample at its own time.

    With ``t_tgt`` None (or equal to ``t_uav``) the two IMUs share rows.  A vision sample whose time is an IMU
    row's time goes on that row; any other gets a row of its own (only its vision cells filled), so nothing
    is moved to a nearby time.  With two IMU clocks each stream has its own rows (UAV, target, vision at equal
    times).  Vision samples with neither a bearing nor a normal are left out."""
    t_uav, t_vis = np.asarray(t_uav, float), np.asarray(t_vis, float)
    bearing, normal = np.asarray(bearing, float).reshape(-1, 3), np.asarray(normal, float).reshape(-1, 3)
    arr = np.full(len(t_vis), np.nan) if t_arrival is None else np.asarray(t_arrival, float)
    some = ~(np.isnan(bearing).all(axis=1) & np.isnan(normal).all(axis=1))
    t_vis, bearing, normal, arr = t_vis[some], bearing[some], normal[some], arr[some]
    shared = t_tgt is None or (len(t_tgt) == len(t_uav) and np.array_equal(np.asarray(t_tgt, float), t_uav))
    if shared:
        imu_t = [t_uav]
        imu = [np.column_stack([omega_B, a_B, omega_T, a_T])]
    else:
        t_tgt = np.asarray(t_tgt, float)
        nan6u, nan6t = np.full((len(t_uav), 6), np.nan), np.full((len(t_tgt), 6), np.nan)
        imu_t = [t_uav, t_tgt]
        imu = [np.column_stack([omega_B, a_B, nan6u]), np.column_stack([nan6t, omega_T, a_T])]
    t_imu = np.concatenate(imu_t)
    imu_all = np.concatenate(imu)
    kind = np.concatenate([np.full(len(x), i) for i, x in enumerate(imu_t)])
    vis_rows = np.full((len(t_imu), 7), np.nan)
    on_row = np.zeros(len(t_vis), bool)
    if shared and len(t_vis):
        k = np.clip(np.searchsorted(t_uav, t_vis), 0, len(t_uav) - 1)
        on_row = t_uav[k] == t_vis
        vis_rows[k[on_row]] = np.column_stack([bearing, normal, arr])[on_row]
    own = ~on_row
    t_all = np.concatenate([t_imu, t_vis[own]])
    imu_part = np.concatenate([imu_all, np.full((int(own.sum()), 12), np.nan)])
    vis_part = np.concatenate([vis_rows, np.column_stack([bearing, normal, arr])[own]])
    kind = np.concatenate([kind, np.full(int(own.sum()), 2)])
    order = np.lexsort((kind, t_all))
    imu_part, vis_part, t_all = imu_part[order], vis_part[order], t_all[order]
    has_u = ~np.isnan(imu_part[:, 0])
    has_t = ~np.isnan(imu_part[:, 6])
    return Log(t=t_all, omega_B=imu_part[:, 0:3], a_B=imu_part[:, 3:6], omega_T=imu_part[:, 6:9],
               a_T=imu_part[:, 9:12], bearing=vis_part[:, 0:3], normal=vis_part[:, 3:6], has_uav=has_u,
               has_target=has_t, t_arrival=vis_part[:, 6] if t_arrival is not None else None)


def write_streams(path: str | Path, t_uav: Array, omega_B: Array, a_B: Array, t_tgt: Array, omega_T: Array,
                  a_T: Array, t_vis: Array, bearing: Array, normal: Array, t_arrival: Array | None = None) -> None:
    """Write an asynchronous log (see :func:`streams_log`): one row per sample of each stream, in time order,
    other streams' cells empty; vision rows carry ``t_arrival`` when given."""
    write_log(path, streams_log(t_uav, omega_B, a_B, t_tgt, omega_T, a_T, t_vis, bearing, normal, t_arrival))


def p_columns(n: int) -> list[str]:
    """Names of the Riccati diagonal entries for an ``n``-state observer (6, 7, 12, 13 or 14: cascade, coupled, each
    with the accelerometer biases, and the coupled one also with the relative yaw-rate bias ``b_psi``)."""
    pn = [f"P_xi_{a}" for a in AXES] + [f"P_v_{a}" for a in AXES] + (["P_theta"] if n in (7, 13, 14) else [])
    if n >= 12:
        pn += [f"P_baB_{a}" for a in AXES] + [f"P_baT_{a}" for a in AXES]
    if n == 14:
        pn += ["P_psi"]
    return pn[:n] if len(pn) >= n else pn + [f"P_{i}" for i in range(len(pn), n)]


def estimate_columns(t: Array, R: Array, xi: Array, v: Array) -> dict[str, Array]:
    """The lean output columns ``t, R_11..R_33`` (row-major), ``xi_x/_y/_z``, ``v_x/_y/_z``."""
    R9 = np.asarray(R).reshape(len(t), 9)
    cols: dict[str, Array] = {"t": np.asarray(t, float)}
    cols.update({c: R9[:, j] for j, c in enumerate(R_COLUMNS)})
    cols.update({f"xi_{a}": xi[:, j] for j, a in enumerate(AXES)})
    cols.update({f"v_{a}": v[:, j] for j, a in enumerate(AXES)})
    return cols


def write_estimates(path: str | Path, t: Array, R: Array, xi: Array, v: Array, P_diag: Array | None = None,
                    extra: dict[str, Array] | None = None) -> None:
    """Output table: ``t, R_11..R_33``, ``xi_*``, ``v_*``, the Riccati diagonal ``P_xi_x .. P_v_z`` (``P_theta``
    for the coupled observer, ``P_baB_x .. P_baT_z`` with bias states) when ``P_diag`` is given, then ``extra``."""
    cols = estimate_columns(t, R, xi, v)
    if P_diag is not None:
        cols.update({c: P_diag[:, j] for j, c in enumerate(p_columns(P_diag.shape[1]))})
    cols.update(extra or {})
    write_table(path, cols)


def write_truth(path: str | Path, t: Array, R: Array, xi: Array, v: Array) -> None:
    """Ground truth in the output layout (``t, R_11..R_33, xi_*, v_*``), atomically."""
    write_table(path, estimate_columns(t, R, xi, v))


# ------------------------------------------------------------------------------------------ reading: raw columns


@dataclass(frozen=True)
class RawTable:
    """Columns read from a file: float64 arrays (NaN = no value) and the file row of each entry."""

    header: tuple[str, ...]
    columns: dict[str, Array]
    row: Array
    strings: dict[str, Array] | None = None


def _open_text_lines(path: Path, gz: bool) -> Iterator[tuple[int, str]]:
    """(line number, decoded line) of a UTF-8 text file (BOM dropped), plain or gzip; non-UTF-8 bytes are kept
    as lone surrogates (see :func:`_not_utf8`); a damaged gzip stream is an InputError naming the line."""
    lineno = 0
    try:
        f = gzip.open(path, "rb") if gz else path.open("rb")
    except OSError as e:
        raise InputError(f"cannot open: {e.strerror or e}", where=str(path)) from None
    with f:
        try:
            for lineno, raw in enumerate(f, start=1):
                if lineno == 1 and raw.startswith(b"\xef\xbb\xbf"):
                    raw = raw[3:]
                # undecodable bytes become lone surrogates: the cell holding one is reported with its column
                yield lineno, raw.decode("utf-8", errors="surrogateescape")
        except (gzip.BadGzipFile, EOFError, zlib.error) as e:
            what = "truncated gzip data" if isinstance(e, EOFError) else f"damaged gzip data ({e})"
            raise InputError(f"{what} after row {lineno}", where=str(path)) from None


def _not_utf8(cell: str) -> str | None:
    """The message for a cell holding bytes that are not UTF-8 (decoded with ``surrogateescape``), else None."""
    for ch in cell:
        if "\udc80" <= ch <= "\udcff":
            return f"not UTF-8 text (byte 0x{ord(ch) - 0xdc00:02x})"
    return None


def _detect_delimiter(header_line: str) -> str:
    """``,``, ``;`` or tab: the one that splits the header line into the most fields."""
    counts = {d: len(next(csv.reader([header_line], delimiter=d))) for d in (",", ";", "\t")}
    return max(counts, key=lambda d: (counts[d], d == ","))


def _check_header(header: Sequence[str], path: Path, required: Sequence[str]) -> None:
    for h in header:
        bad = _not_utf8(h)
        if bad:
            raise InputError(f"{bad} in the header", where=str(path))
    seen: set[str] = set()
    for c in header:
        if c and c in seen:
            raise InputError(f"duplicate column {c!r}", where=str(path), row=None)
        seen.add(c)
    missing = [c for c in required if c not in seen]
    if missing:
        hint = ""
        if len(header) == 1 and any(d in header[0] for d in " |"):
            hint = " (delimiters recognised: ',', ';', tab)"
        raise InputError(f"missing column {missing[0]!r}{hint}", where=str(path))


def _parse_cell(cell: str, row: int, col: str) -> float:
    """A cell by the rules of docs/io.md: a decimal number, or empty/NaN for no value."""
    if len(cell) > _MAX_CELL:
        raise InputError(f"not a number: {_short(cell)}", where=col, row=row)
    bad = _not_utf8(cell)
    if bad:
        raise InputError(bad, where=col, row=row)
    s = cell.strip()
    if s == "" or _MISSING.fullmatch(s):
        return math.nan
    if _NUMBER.fullmatch(s):
        return float(s)
    if _INFINITE.fullmatch(s):
        raise InputError(f"non-finite value {_short(s)}", where=col, row=row)
    if "\n" in cell or "\r" in cell:
        raise InputError("unterminated quote (a cell runs over several lines)", where=col, row=row)
    raise InputError(f"not a number: {_short(s)}", where=col, row=row)


def _read_csv_checked(path: Path, wanted: Sequence[str], required: Sequence[str]) -> RawTable:
    """The checking CSV reader: every cell parsed on its own; errors name the row (line) and column."""
    gz = table_format(path) == ".csv.gz"
    lines = _open_text_lines(path, gz)
    first = next(lines, None)
    if first is None:
        raise InputError("empty file (no header)", where=str(path))
    delim = _detect_delimiter(first[1])
    line_of = [first[0]]

    def feed() -> Iterator[str]:
        yield first[1]
        for n, text in lines:
            line_of.append(n)
            yield text

    csv.field_size_limit(1 << 30)  # long cells are reported by _parse_cell, not by the csv module
    reader = csv.reader(feed(), delimiter=delim, strict=True)
    try:
        header = [h.strip() for h in next(reader)]
    except csv.Error as e:
        raise InputError(f"bad header: {e}", where=str(path), row=1) from None
    if not any(header):
        raise InputError("empty file (no header)", where=str(path))
    _check_header(header, path, required)
    cols = [c for c in wanted if c in header]
    idx = [header.index(c) for c in cols]
    rows: list[list[float]] = []
    rownum: list[int] = []
    while True:
        start = len(line_of) + 1
        try:
            rec = next(reader)
        except StopIteration:
            break
        except csv.Error as e:
            msg = str(e)
            if "EOF" in msg or "end of data" in msg or "newline" in msg:
                msg = "unterminated quote"
            raise InputError(msg, row=start) from None
        rnum = line_of[-1] if len(line_of) >= start else start
        if rnum != start:  # a quoted cell ran over several lines
            raise InputError("unterminated quote (a cell runs over several lines)", row=start)
        if not rec or all(not c.strip() for c in rec):
            continue
        if len(rec) > len(header):
            raise InputError(f"{len(rec)} cells but {len(header)} columns in the header", row=rnum)
        rec = rec + [""] * (len(header) - len(rec))
        rows.append([_parse_cell(rec[i], rnum, c) for c, i in zip(cols, idx)])
        rownum.append(rnum)
    data = np.asarray(rows, dtype=float).reshape(len(rows), len(cols))
    return RawTable(tuple(header), {c: data[:, j] for j, c in enumerate(cols)}, np.asarray(rownum, dtype=np.int64))


def _sniff(path: Path) -> tuple[str, list[str]]:
    """Delimiter and header of a CSV (plain or gzip), read from its first line only."""
    for _, line in _open_text_lines(path, table_format(path) == ".csv.gz"):
        delim = _detect_delimiter(line)
        try:
            return delim, [h.strip() for h in next(csv.reader([line], delimiter=delim))]
        except csv.Error:
            return delim, []
    raise InputError("empty file (no header)", where=str(path))


def _read_csv_fast(path: Path, wanted: Sequence[str], required: Sequence[str]) -> RawTable | None:
    """polars' parser; None when it refuses the file (the checking reader then names the row and column)."""
    delim, header = _sniff(path)
    if not header or not any(header):
        return None
    _check_header(header, path, required)
    cols = [c for c in wanted if c in header]
    pl = _polars()
    try:
        df = pl.read_csv(path, separator=delim, columns=cols, schema_overrides={c: pl.Float64 for c in cols},
                         infer_schema=False, null_values=[""], quote_char='"', raise_if_empty=False,
                         encoding="utf8")
    except Exception:  # any refusal (a bad cell, ragged rows, bad bytes): the checking reader explains it
        return None
    if list(df.columns) != cols:
        return None
    data = {c: df.get_column(c).to_numpy().astype(np.float64, copy=False) for c in cols}
    n = df.height
    if n == 0:
        return RawTable(tuple(header), data, np.zeros(0, np.int64))
    blank = np.ones(n, bool)
    for c in cols:
        blank &= np.isnan(data[c])
    row = np.arange(2, n + 2, dtype=np.int64)
    if blank.any():  # blank lines
        keep = ~blank
        data = {c: v[keep] for c, v in data.items()}
        row = row[keep]
    return RawTable(tuple(header), data, row)


def _numeric(name: str, x: Any, path: Path, n: int | None) -> Array:
    a = np.asarray(x)
    if a.dtype.kind not in "fiu" and a.dtype != bool:
        kind = "complex" if a.dtype.kind == "c" else str(a.dtype)
        raise InputError(f"column is not real numbers (type {kind})", where=f"{name} of {path.name}")
    if a.ndim != 1 or (n is not None and len(a) != n):
        raise InputError(f"expected a 1-D column of {n} values, got shape {a.shape}", where=f"{name} of {path.name}")
    return a


def _read_parquet(path: Path, wanted: Sequence[str], required: Sequence[str]) -> RawTable:
    pl = _polars()
    try:
        schema = pl.read_parquet_schema(path)
    except FileNotFoundError:
        raise InputError("cannot open: No such file or directory", where=str(path)) from None
    except Exception as e:
        raise InputError(f"not a readable Parquet file ({str(e).splitlines()[0][:80]})", where=str(path)) from None
    header = list(schema)
    _check_header(header, path, required)
    cols = [c for c in wanted if c in header]
    try:
        df = pl.read_parquet(path, columns=cols)
    except Exception as e:
        raise InputError(f"damaged Parquet file ({str(e).splitlines()[0][:80]})", where=str(path)) from None
    data = {}
    for c in cols:
        s = df.get_column(c)
        if not (s.dtype.is_numeric() or s.dtype == pl.Boolean):
            raise InputError(f"column is not real numbers (type {s.dtype})", where=f"{c} of {path.name}")
        data[c] = _numeric(c, s.to_numpy(), path, df.height)
    return RawTable(tuple(header), data, np.arange(1, df.height + 1, dtype=np.int64))


def _read_npz(path: Path, wanted: Sequence[str], required: Sequence[str]) -> RawTable:
    try:
        z = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise InputError("cannot open: No such file or directory", where=str(path)) from None
    except Exception as e:
        raise InputError(f"not a readable .npz archive ({type(e).__name__})", where=str(path)) from None
    with z:
        header = list(z.files)
        _check_header(header, path, required)
        cols = [c for c in wanted if c in header]
        data = {}
        n = None
        for c in cols:
            try:
                arr = z[c]
            except Exception as e:
                raise InputError(f"damaged .npz member ({type(e).__name__})", where=f"{c} of {path.name}") from None
            data[c] = _numeric(c, arr, path, n)
            n = len(data[c])
    n = 0 if n is None else n
    return RawTable(tuple(header), data, np.arange(1, n + 1, dtype=np.int64))


def read_raw(path: str | Path, wanted: Sequence[str], required: Sequence[str] = ()) -> RawTable:
    """The ``wanted`` columns of a table file (those present), as float64 or the integer type of a binary file,
    with the file row of each entry.  ``required`` columns must exist.  CSV: polars, else the checking reader."""
    path = Path(path)
    fmt = table_format(path)
    if fmt is None:
        raise InputError(f"unknown table format {path.name!r} (use {', '.join(FORMATS)})", where=str(path))
    if not path.exists():
        raise InputError("cannot open: No such file or directory", where=str(path))
    if path.is_dir():
        raise InputError("cannot open: is a directory", where=str(path))
    if fmt == ".parquet":
        return _read_parquet(path, wanted, required)
    if fmt == ".npz":
        return _read_npz(path, wanted, required)
    fast = _read_csv_fast(path, wanted, required)
    return fast if fast is not None else _read_csv_checked(path, wanted, required)


# ------------------------------------------------------------------------------------------ reading: input logs


def _to_seconds(x: Array, divisor: float) -> Array:
    """Times in a unit -> seconds; integer times are split first so that large counts stay exact to 1 ulp."""
    if x.dtype.kind in "iu" and divisor != 1.0:
        d = int(divisor)
        q, r = np.divmod(x.astype(np.int64), d)
        return q.astype(np.float64) + r.astype(np.float64) / divisor
    x = x.astype(np.float64, copy=False)
    return x if divisor == 1.0 else x / divisor


def read_log(path: str | Path, *, max_imu_gap: float | None = None, time_unit: str = "s") -> Log:
    """Read and validate an input log (CSV, ``.csv.gz``, Parquet or ``.npz``).  Every problem is an
    :class:`InputError` naming the row and column.

    ``time_unit`` (``s``, ``ms``, ``us``, ``ns``) is the unit of ``t`` and ``t_arrival`` in the file.
    Synchronous logs have both IMUs on every row (times strictly increasing).  Asynchronous logs leave the
    cells of a stream empty on rows that belong to other streams; rows are then in non-decreasing time order
    and each stream's times strictly increase.  A vision row may carry ``t_arrival`` (when the sample reached
    the computer; see docs/streaming.md)."""
    path = Path(path)
    if time_unit not in TIME_UNITS:
        raise InputError(f"unknown time unit {time_unit!r} (use {', '.join(TIME_UNITS)})", where="--time-unit")
    wanted = ("t",) + IMU_COLUMNS + VISION_COLUMNS + ("t_arrival",) + EXTRA_COLUMNS
    raw = read_raw(path, wanted, ("t",) + IMU_COLUMNS)
    try:
        return _with_extras(_validate(raw, path, max_imu_gap, time_unit), raw)
    except InputError:
        if table_format(path) not in (".csv", ".csv.gz") or raw.strings is not None:
            raise
        checked = _read_csv_checked(path, wanted, ("t",) + IMU_COLUMNS)  # exact row numbers
        return _with_extras(_validate(checked, path, max_imu_gap, time_unit), checked)


#: optional per-frame vision columns: covariances (row-major 3x3, rad^2) and a measured range with its sigma [m]
COV_COLUMNS = {g: tuple(f"{g}_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)) for g in ("bearing_cov", "normal_cov")}
EXTRA_COLUMNS = COV_COLUMNS["bearing_cov"] + COV_COLUMNS["normal_cov"] + ("range", "range_sigma")


def _with_extras(log: Log, raw: RawTable) -> Log:
    """Attach the optional extras columns present in ``raw`` (all nine of a covariance, or none)."""
    import dataclasses

    out: dict[str, Array] = {}
    n = len(log.t)
    for g, names in COV_COLUMNS.items():
        have = [c in raw.columns for c in names]
        if any(have) and not all(have):
            raise InputError(f"column {names[have.index(False)]!r} missing while other {g} columns exist",
                             where=g)
        if all(have):
            C = np.column_stack([np.asarray(raw.columns[c], float) for c in names]).reshape(n, 3, 3)
            if np.isinf(C).any():
                r = int(np.argmax(np.isinf(C).reshape(n, 9).any(axis=1)))
                raise InputError("infinite value", where=g, row=int(raw.row[r]))
            out[g] = C
    for c in ("range", "range_sigma"):
        if c in raw.columns:
            x = np.asarray(raw.columns[c], float)
            bad = np.isinf(x) | (x <= 0)
            if bad.any():
                r = int(np.argmax(bad))
                raise InputError(f"must be a positive number of metres, got {float(x[r]):g}", where=c, row=int(raw.row[r]))
            out[c] = x
    return dataclasses.replace(log, extras=out) if out else log


def _validate(raw: RawTable, path: Path, max_imu_gap: float | None, time_unit: str) -> Log:
    with np.errstate(all="ignore"):  # overflow in a norm of huge values is reported as an error below
        return _validate_columns(raw, path, max_imu_gap, time_unit)


def _first(mask: Array) -> int:
    return int(np.argmax(mask))


def _validate_columns(raw: RawTable, path: Path, max_imu_gap: float | None, time_unit: str) -> Log:
    """The checks of :func:`read_log` on whole columns (one (N, C) matrix; vectorised, each failure located)."""
    header = raw.header
    for g in VISION_GROUPS:
        names = [f"{g}_{a}" for a in AXES]
        present = [n in header for n in names]
        if any(present) and not all(present):
            raise InputError(f"column {names[present.index(False)]!r} missing while other {g} columns exist",
                             where=str(path))
    rn = raw.row
    n = len(rn)
    if n == 0:
        raise InputError("no data rows", where=str(path))
    div = TIME_UNITS[time_unit]
    has_vision = {g: f"{g}_x" in raw.columns for g in VISION_GROUPS}
    layout = ["t", *IMU_COLUMNS, *VISION_COLUMNS, "t_arrival"]
    names = [c for c in layout if c in raw.columns or c in VISION_COLUMNS]
    M = np.empty((n, len(names)), order="F")  # columns contiguous: each column written and checked in one pass
    for j, c in enumerate(names):
        if c in raw.columns:
            x = raw.columns[c]
            M[:, j] = _to_seconds(x, div) if c in ("t", "t_arrival") else x
        else:
            M[:, j] = np.nan  # an absent vision group
    col = {c: j for j, c in enumerate(names)}
    for j, c in enumerate(names):
        x = M[:, j]
        bad = np.isinf(x) | np.isnan(x) if j == 0 else np.isinf(x)
        if bad.any():
            r = _first(bad)
            what = "empty or NaN time" if np.isnan(x[r]) else f"non-finite value {float(x[r])!r}"
            raise InputError(what, where=c, row=int(rn[r]))
    t = M[:, 0]
    nan = np.stack([np.isnan(M[:, j]) for j in range(1, 19)], axis=1).reshape(n, 6, 3)
    cnt = nan.sum(axis=2, dtype=np.uint8)  # per row and group (omega_B, a_B, omega_T, a_T, bearing, normal)
    partly = (cnt > 0) & (cnt < 3)
    if partly.any():
        r = _first(partly.any(axis=1))
        k = int(np.argmax(partly[r]))
        g = _GROUPS[k]
        raise InputError(f"{g} given partly (all three cells or none)", where=f"{g}_{AXES[int(np.argmax(nan[r, k]))]}",
                         row=int(rn[r]))
    present = cnt == 0
    for j, c in enumerate(IMU_COLUMNS):
        bound, unit = (MAX_RATE, "rad/s") if c.startswith("omega") else (MAX_SPECIFIC_FORCE, "m/s^2")
        big = np.abs(M[:, 1 + j]) > bound  # NaN compares False
        if big.any():
            r = _first(big)
            raise InputError(f"{M[r, 1 + j]:.6g} is beyond the plausible +-{bound:g} {unit}", where=c, row=int(rn[r]))
    for k1, k2 in ((0, 1), (2, 3)):
        odd = present[:, k1] != present[:, k2]
        if odd.any():
            r = _first(odd)
            g, other = (_GROUPS[k1], _GROUPS[k2]) if not present[r, k1] else (_GROUPS[k2], _GROUPS[k1])
            raise InputError(f"{g} missing on a row with {other}", where=f"{g}_x", row=int(rn[r]))
    has_uav, has_tgt = present[:, 0], present[:, 2]
    if not has_uav.any() or not has_tgt.any():
        raise InputError("no IMU rows for " + ("the UAV" if not has_uav.any() else "the target"), where=str(path))
    has_vis = present[:, 4] | present[:, 5]
    empty = ~(has_uav | has_tgt | has_vis)
    if empty.any():
        raise InputError("row holds no measurement", where="t", row=int(rn[_first(empty)]))
    sync = bool(has_uav.all() and has_tgt.all())
    dt = np.diff(t)
    bad_t = np.nonzero(dt <= 0 if sync else dt < 0)[0]
    if len(bad_t):
        raise InputError(f"time {float(t[bad_t[0] + 1])!r} is not after the previous row's "
                         f"{float(t[bad_t[0]])!r}", where="t", row=int(rn[bad_t[0] + 1]))
    hint = "" if time_unit != "s" else " (times not in seconds? see --time-unit)"
    streams = [(None if sync else has_uav, "UAV IMU"), (None if sync else has_tgt, "target IMU"), (has_vis, "vision")]
    for mask, label in streams:
        if mask is None and label == "target IMU":
            continue  # the same times as the UAV's
        ts, rs = (t, rn) if mask is None else (t[mask], rn[mask])
        d = dt if mask is None else np.diff(ts)
        if label == "vision" or not sync:
            if np.any(d <= 0):
                k = int(np.nonzero(d <= 0)[0][0]) + 1
                raise InputError(f"{label} time {float(ts[k])!r} repeats the previous {label} sample", where="t",
                                 row=int(rs[k]))
        if label != "vision" and max_imu_gap is not None and np.any(d > max_imu_gap):
            k = int(np.nonzero(d > max_imu_gap)[0][0]) + 1
            raise InputError(f"gap of {d[k - 1]:.3g} s between {label} samples exceeds {max_imu_gap:g} s" + hint,
                             where="t", row=int(rs[k]))
    vec: dict[str, Array] = {g: M[:, 1 + 3 * i:4 + 3 * i] for i, g in enumerate(_GROUPS)}
    for i, g in ((4, "bearing"), (5, "normal")):
        ok = present[:, i]
        if not has_vision[g] or not ok.any():
            continue
        v = vec[g]
        nrm = np.sqrt(np.einsum("ij,ij->i", v[ok], v[ok]))
        badn = ~(np.abs(nrm - 1.0) <= 0.1)
        if badn.any():
            r = int(np.nonzero(ok)[0][_first(badn)])
            raise InputError(f"{g} has length {nrm[_first(badn)]:.3g}, not within 10% of 1", where=f"{g}_x",
                             row=int(rn[r]))
        v[ok] /= nrm[:, None]
    t_arr = M[:, col["t_arrival"]] if "t_arrival" in col else None
    if t_arr is not None:
        early = t_arr < t  # NaN compares False
        if early.any():
            raise InputError("t_arrival before the capture time t", where="t_arrival", row=int(rn[_first(early)]))
    return Log(t=t, omega_B=vec["omega_B"], a_B=vec["a_B"], omega_T=vec["omega_T"], a_T=vec["a_T"],
               bearing=vec["bearing"], normal=vec["normal"], has_uav=has_uav, has_target=has_tgt,
               t_arrival=t_arr, row=rn)


# ------------------------------------------------------------------------------------------ reading: result tables


def read_columns(path: str | Path, columns: Iterable[str] | None = None) -> dict[str, Array]:
    """Every column (or those named) of a table file, in file order: numbers as float64 (an empty CSV cell is
    NaN), text columns (e.g. ``rejected``) as ``str`` arrays."""
    path = Path(path)
    fmt = table_format(path)
    if fmt is None:
        raise InputError(f"unknown table format {path.name!r} (use {', '.join(FORMATS)})", where=str(path))
    if not path.is_file():
        raise InputError("cannot open: No such file or directory", where=str(path))
    want = None if columns is None else list(columns)
    if fmt == ".npz":
        with np.load(path, allow_pickle=False) as z:
            names = z.files if want is None else [c for c in want if c in z.files]
            return {c: (z[c] if z[c].dtype.kind in "US" else z[c].astype(np.float64)) for c in names}
    pl = _polars()
    try:
        if fmt == ".parquet":
            df = pl.read_parquet(path, columns=want)
        else:
            delim, header = _sniff(path)
            df = pl.read_csv(path, separator=delim, infer_schema_length=None, null_values=[""], columns=want)
    except Exception as e:
        raise InputError(f"cannot read the table ({str(e).splitlines()[0][:100]})", where=str(path)) from None
    out: dict[str, Array] = {}
    for c in df.columns:
        s = df.get_column(c)
        if s.null_count() == len(s):  # an empty column (e.g. `valid` when unknown) reads as numbers
            out[c] = np.full(len(s), np.nan)
        elif s.dtype.is_numeric() or s.dtype == pl.Boolean:
            out[c] = s.cast(pl.Float64).fill_null(float("nan")).to_numpy()
        else:
            out[c] = np.asarray(s.fill_null("").to_list(), dtype=str)
    return out


def read_table(path: str | Path) -> tuple[list[str], Array]:
    """The numeric columns of a table file (a truth or output file) as ``(header, (N, C) float array)``; text
    columns are left out (use :func:`read_columns` for them)."""
    cols = {k: v for k, v in read_columns(path).items() if v.dtype.kind == "f"}
    if not cols:
        return [], np.zeros((0, 0))
    return list(cols), np.column_stack(list(cols.values()))
