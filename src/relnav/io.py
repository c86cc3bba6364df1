"""Log and table files of ``relnav estimate`` / ``relnav simulate``: CSV (``.csv``, ``.csv.gz``), Parquet, ``.npz``.

The format is chosen by the file name's extension (:func:`table_format`); an unknown output extension is an
error, never a silent CSV.  CSV is read and written with polars (exact round trip: every double is written as
the shortest decimal that reads back to the same double); a file polars cannot parse, or whose values fail a
check, is re-read by a checking reader so that the error names the CSV row and column.  The rules for cells
(which strings are numbers, what is "no value") are in docs/io.md.

Input log columns (any order; other columns are ignored): ``t`` and the 12 IMU columns ``omega_B_x/_y/_z``,
``a_B_x/_y/_z``, ``omega_T_x/_y/_z``, ``a_T_x/_y/_z``.  Optional: ``bearing_x/_y/_z``, ``normal_x/_y/_z``,
``t_arrival``; an empty or NaN cell means no measurement of that kind on that row.

Result tables of ``relnav estimate`` go through :func:`write_result` (by extension: a table format, or ``.mcap``
through relnav.logs.mcap_out, with the ``OUT.json`` sidecar).  Every output is written atomically
(:func:`atomic_output`): to a temporary file in the same folder, renamed over
the target only when complete, so a failed or interrupted run leaves a previous file intact.

Reads are bounded (docs/io.md, "Limits"): only regular files are opened (a FIFO or a device could hang or never
end); a CSV line may hold at most :data:`MAX_LINE_BYTES`; a compressed input (``.csv.gz``, an ``.npz`` member,
Parquet pages) may expand to at most :func:`expansion_cap` bytes, checked as a gzip stream is decompressed and from
the sizes a zip directory or a Parquet footer declares before anything is decompressed.  Parquet is written with
page checksums and read with them verified (with pyarrow installed), so a damaged page is an error, not numbers.
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import math
import os
import re
import tempfile
import zlib
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

from .errors import InputError
from .filecheck import require_regular_file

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
#: longest CSV line read [bytes], the header included: a log row is ~300 bytes, an output row with every column
#: a few KB; a longer line (e.g. a gzip bomb holding one endless line) is refused as it is read
MAX_LINE_BYTES = 2**20
#: a compressed input may expand to at most ``MAX_EXPANSION`` times its size on disk, or ``MIN_EXPANDED_BYTES``,
#: whichever is more (gzip'ed logs expand 3-21x, the still level-static one most; a decompression bomb ~1000x)
MAX_EXPANSION = 100
MIN_EXPANDED_BYTES = 64 * 2**20
#: outputs that are not tables (written by relnav.logs): extension -> what it is
LOG_OUTPUTS = {".mcap": "MCAP (foxglove.PoseInFrame + health JSON)"}
#: key of an output's description in Parquet key-value metadata and MCAP metadata (JSON)
METADATA_KEY = "relnav"
#: shortest time step between two samples of one stream [s]: anything shorter is not a sensor's sampling (and
#: steps such as 5e-324 s overflow every rate computed from them)
MIN_TIME_STEP = 1e-9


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
        return (
            (self.has_uav is None or bool(self.has_uav.all()))
            and (self.has_target is None or bool(self.has_target.all()))
            and (self.t_arrival is None or bool(np.isnan(self.t_arrival).all()))
        )


# ------------------------------------------------------------------------------------------ formats, atomic output


def table_format(path: str | Path) -> str | None:
    """``".csv.gz"``, ``".csv"``, ``".parquet"``, ``".npz"`` from the name (case-insensitive), else None."""
    name = str(path).lower()
    return next((f for f in FORMATS if name.endswith(f)), None)


def output_format(path: str | Path) -> str:
    """The format of an output name; an unknown extension is an :class:`InputError` (never a silent CSV)."""
    fmt = table_format(path)
    if fmt is None:
        raise InputError(
            f"unknown output format {Path(path).name!r}: the name must end in {', '.join(FORMATS)}",
            where=str(path),
            reason="unknown_output_format",
        )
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


def _pyarrow_parquet() -> Any:
    """``pyarrow.parquet`` if installed (it writes and verifies Parquet page checksums; polars does neither)."""
    try:
        import pyarrow.parquet as pq
    except ImportError:
        return None
    return pq


def expansion_cap(path: str | Path) -> int:
    """The most bytes a compressed file may expand to (:data:`MAX_EXPANSION`, :data:`MIN_EXPANDED_BYTES`)."""
    return max(MIN_EXPANDED_BYTES, MAX_EXPANSION * os.stat(path).st_size)


def _too_big(path: Path, what: str, size: int | None = None) -> InputError:
    got = f"{size} bytes" if size is not None else "more"
    return InputError(
        f"{what} expands to {got}, over the cap of {expansion_cap(path)} bytes "
        f"({MAX_EXPANSION}x its size; docs/io.md, Limits)",
        where=str(path),
    )


def write_table(path: str | Path, columns: Mapping[str, Array], metadata: Mapping[str, str] | None = None) -> None:
    """Write named 1-D columns (floats, ints, bools or strings), atomically, in the format of the extension.

    CSV: shortest round-trip decimals, NaN as an empty cell, bools as 0/1; ``.csv.gz`` the same, gzip'ed.
    Parquet: one column each (zstd, page checksums when pyarrow is installed), ``metadata`` as the schema's
    key-value metadata.  ``.npz``: one array each (``np.savez``, no pickle).  ``metadata`` is kept by Parquet only.

    Every write is one native call on a path (polars, pyarrow) or Python code: no native writer calls back into
    Python, so a Ctrl-C during a write is a plain KeyboardInterrupt (and the previous file stays)."""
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
            pq = _pyarrow_parquet() if fmt == ".parquet" else None
            if pq is not None:
                table = df.to_arrow()
                if metadata:
                    table = table.replace_schema_metadata({**(table.schema.metadata or {}), **metadata})
                pq.write_table(table, tmp, compression="zstd", write_page_checksum=True)
            elif fmt == ".parquet":  # polars alone: no page checksums (docs/io.md)
                df.write_parquet(tmp, metadata=dict(metadata) if metadata else None)
            elif fmt == ".csv.gz":
                # polars' own gzip, on a path: polars writing into a Python gzip file calls back into Python
                # from its writer threads, and a Ctrl-C then aborted the interpreter (SIGABRT)
                df.write_csv(tmp, compression="gzip", compression_level=6, check_extension=False)
            else:
                df.write_csv(tmp)
        except OSError as e:
            raise OSError(f"cannot write {path}: {e.strerror or str(e).splitlines()[0][:120]}") from None
        except pl.exceptions.PolarsError as e:  # polars reports I/O errors (full disk, EFBIG) as ComputeError
            msg = str(e).split("\n")[0]
            m = re.search(r"underlying IO error: (.*)", msg)
            raise OSError(f"cannot write {path}: {m.group(1) if m else msg[:120]}") from None


def check_output(path: str | Path) -> str:
    """The output format of ``path`` (a table format, or ``.mcap``); InputError for anything else."""
    if str(path).lower().endswith(tuple(LOG_OUTPUTS)):
        if Path(path).is_dir():
            raise InputError("is a directory, not a file name", where=str(path))
        return ".mcap"
    try:
        return output_format(path)
    except InputError as e:
        if e.reason == "unknown_output_format":  # name every output format, the non-table ones too
            raise InputError(
                f"unknown output format {Path(path).name!r}: the name must end in "
                f"{', '.join(FORMATS + tuple(LOG_OUTPUTS))}",
                where=str(path),
                reason="unknown_output_format",
            ) from None
        raise


def sidecar(path: str | Path) -> Path:
    """``OUT.json``: the description of the output ``OUT`` (what relnav plot reads, e.g. ``P_is_covariance``)."""
    p = Path(path)
    return p.with_name(p.name + ".json")


def write_result(path: str | Path, table: Mapping[str, Array], metadata: Mapping[str, Any] | None = None) -> None:
    """Write a result table by extension, atomically; ``.mcap`` through ``relnav.logs.mcap_out.write_mcap``
    (the pose ``R``, ``xi`` plus every other column as health JSON).

    ``metadata`` (``relnav.pipeline.describe_output``) goes into the file where the format has a place for it
    (Parquet key-value metadata, an MCAP metadata record, both under :data:`METADATA_KEY`) and, for every format,
    into the sidecar ``OUT.json`` beside it.  The sidecar is written first and renamed into place right after the
    table, so that a failed write (a full disk, an interrupt) leaves both previous files as they were."""
    with ExitStack() as stack:
        if metadata is not None:
            side = stack.enter_context(atomic_output(sidecar(path)))
            side.write_text(json.dumps(metadata, indent=1, allow_nan=False) + "\n", encoding="utf-8")
        meta = None if metadata is None else {METADATA_KEY: json.dumps(metadata, allow_nan=False)}
        if check_output(path) == ".mcap":
            write_mcap_result(path, table, meta)
        else:
            write_table(path, table, metadata=meta)


def write_mcap_result(path: str | Path, table: Mapping[str, Array], metadata: Mapping[str, str] | None) -> None:
    """A result table as MCAP (atomically): the pose from ``t``, ``R_*``, ``xi_*``, every other numeric or text
    column on the health channel (relnav.logs.mcap_out, which needs the ``[mcap]`` extra)."""
    try:
        from .logs.mcap_out import write_mcap
    except ModuleNotFoundError as e:
        raise InputError(f"MCAP output needs the log readers (relnav.logs): {e}", where=str(path)) from None
    t = np.asarray(table["t"], float)
    R = np.column_stack([table[c] for c in R_COLUMNS]).reshape(-1, 3, 3)
    xi = np.column_stack([table[f"xi_{a}"] for a in AXES])
    pose = {"t", *R_COLUMNS, *(f"xi_{a}" for a in AXES)}
    health = {k: np.asarray(v) for k, v in table.items() if k not in pose and np.asarray(v).dtype.kind in "fiubU"}
    with atomic_output(path) as tmp:
        write_mcap(tmp, t, R, xi, health, metadata=metadata)


def _vision_columns(log: Log) -> dict[str, Array]:
    return {
        **{f"bearing_{a}": log.bearing[:, j] for j, a in enumerate(AXES)},
        **{f"normal_{a}": log.normal[:, j] for j, a in enumerate(AXES)},
    }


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


def streams_log(
    t_uav: Array,
    omega_B: Array,
    a_B: Array,
    t_tgt: Array | None,
    omega_T: Array,
    a_T: Array,
    t_vis: Array,
    bearing: Array,
    normal: Array,
    t_arrival: Array | None = None,
) -> Log:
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
    return Log(
        t=t_all,
        omega_B=imu_part[:, 0:3],
        a_B=imu_part[:, 3:6],
        omega_T=imu_part[:, 6:9],
        a_T=imu_part[:, 9:12],
        bearing=vis_part[:, 0:3],
        normal=vis_part[:, 3:6],
        has_uav=has_u,
        has_target=has_t,
        t_arrival=vis_part[:, 6] if t_arrival is not None else None,
    )


def write_streams(
    path: str | Path,
    t_uav: Array,
    omega_B: Array,
    a_B: Array,
    t_tgt: Array,
    omega_T: Array,
    a_T: Array,
    t_vis: Array,
    bearing: Array,
    normal: Array,
    t_arrival: Array | None = None,
) -> None:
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


def write_estimates(
    path: str | Path,
    t: Array,
    R: Array,
    xi: Array,
    v: Array,
    P_diag: Array | None = None,
    extra: dict[str, Array] | None = None,
) -> None:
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


_CR_ONLY = "the lines end in a lone CR (classic Mac OS line ends); save the file with LF or CRLF line ends"


def _long_line(path: Path, lineno: int, start: bytes) -> InputError:
    """A line over :data:`MAX_LINE_BYTES` (``start``: its first bytes): one endless line, or CR-only line ends."""
    if b"\r" in start.rstrip(b"\r\n"):
        return InputError(_CR_ONLY, where=str(path))
    return InputError(
        f"line {lineno} is longer than {MAX_LINE_BYTES} bytes (the cap; docs/io.md, Limits)", where=str(path)
    )


def _gzip_error(path: Path, e: Exception, rows: int) -> InputError:
    what = "truncated gzip data" if isinstance(e, EOFError) else f"damaged gzip data ({e})"
    return InputError(f"{what} after row {rows}", where=str(path), reason="damaged_file")


def _open_text_lines(path: Path, gz: bool) -> Iterator[tuple[int, str]]:
    """(line number, decoded line) of a UTF-8 text file (BOM dropped), plain or gzip; non-UTF-8 bytes are kept
    as lone surrogates (see :func:`_not_utf8`); a damaged gzip stream is an InputError naming the line.

    Lines are read at most :data:`MAX_LINE_BYTES` at a time and a gzip stream at most :func:`expansion_cap` bytes
    in all: a longer line or stream is an InputError as soon as it is seen, before it is held in memory."""
    lineno = 0
    try:
        f = gzip.open(path, "rb") if gz else path.open("rb")
        cap = expansion_cap(path) if gz else None
    except OSError as e:
        raise InputError(f"cannot open: {e.strerror or e}", where=str(path)) from None
    total = 0
    with f:
        try:
            while raw := f.readline(MAX_LINE_BYTES + 1):
                lineno += 1
                if len(raw) > MAX_LINE_BYTES:
                    raise _long_line(path, lineno, raw)
                total += len(raw)
                if cap is not None and total > cap:
                    raise _too_big(path, "the gzip stream")
                if lineno == 1:
                    if raw.startswith(b"\xef\xbb\xbf"):
                        raw = raw[3:]
                    if b"\r" in raw.rstrip(b"\r\n"):  # the csv module would call it a "new-line character"
                        raise InputError(_CR_ONLY, where=str(path))
                # undecodable bytes become lone surrogates: the cell holding one is reported with its column
                yield lineno, raw.decode("utf-8", errors="surrogateescape")
        except (gzip.BadGzipFile, EOFError, zlib.error) as e:
            raise _gzip_error(path, e, lineno) from None


def _gunzip(path: Path) -> io.BytesIO:
    """The decompressed bytes of a ``.csv.gz``, streamed under the caps of :func:`_open_text_lines` (for polars,
    which would otherwise decompress the whole stream into memory before looking at it)."""
    cap = expansion_cap(path)
    out = io.BytesIO()
    last = b""
    total = since_newline = rows = 0
    try:
        with gzip.open(path, "rb") as f:
            while chunk := f.read(MAX_LINE_BYTES // 2):
                first = chunk.find(b"\n")
                if first < 0:
                    since_newline += len(chunk)
                else:  # lines inside one chunk are shorter than the chunk: only the one running into it counts
                    since_newline += first + 1
                    if since_newline > MAX_LINE_BYTES:
                        raise _long_line(path, rows + 1, last + chunk[:first])
                    since_newline = len(chunk) - 1 - chunk.rfind(b"\n")
                    rows += chunk.count(b"\n")
                if since_newline > MAX_LINE_BYTES:
                    raise _long_line(path, rows + 1, chunk)
                total += len(chunk)
                if total > cap:
                    raise _too_big(path, "the gzip stream")
                out.write(chunk)
                last = chunk
    except (gzip.BadGzipFile, EOFError, zlib.error) as e:
        raise _gzip_error(path, e, rows) from None
    except OSError as e:
        raise InputError(f"cannot open: {e.strerror or e}", where=str(path)) from None
    out.seek(0)
    return out


def _not_utf8(cell: str) -> str | None:
    """The message for a cell holding bytes that are not UTF-8 (decoded with ``surrogateescape``), else None."""
    for ch in cell:
        if "\udc80" <= ch <= "\udcff":
            return f"not UTF-8 text (byte 0x{ord(ch) - 0xDC00:02x})"
    return None


def _detect_delimiter(header_line: str) -> str:
    """``,``, ``;`` or tab: the one that splits the header line into the most fields."""
    # a line is at most MAX_LINE_BYTES long: let the csv module take any field of one (its default is 131,072)
    csv.field_size_limit(max(csv.field_size_limit(), MAX_LINE_BYTES + 1))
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
            hint = "; delimiters recognised: ',', ';', tab"
        names = f"column {missing[0]!r}" if len(missing) == 1 else f"columns {_column_list(missing)} ({len(missing)})"
        raise InputError(
            f"missing {names}; docs/io.md lists the columns{hint}", where=str(path), reason="missing_columns"
        )


def _column_list(names: Sequence[str]) -> str:
    """Column names with the axes of a vector grouped: ``t, omega_B_x/_y/_z, a_B_x/_z``."""
    groups: dict[str, list[str] | None] = {}
    for n in names:
        stem, _, axis = n.rpartition("_")
        if stem and axis in AXES and groups.get(stem, []) is not None:
            groups.setdefault(stem, []).append(axis)  # type: ignore[union-attr]
        else:
            groups[n] = None
    return ", ".join(n if ax is None else f"{n}_" + "/_".join(ax) for n, ax in groups.items())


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
        raise InputError(f"non-finite value {_short(s)}", where=col, row=row, reason="non_finite")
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
    source = _gunzip(path) if table_format(path) == ".csv.gz" else path
    try:
        df = pl.read_csv(
            source,
            separator=delim,
            columns=cols,
            schema_overrides={c: pl.Float64 for c in cols},
            infer_schema=False,
            null_values=[""],
            quote_char='"',
            raise_if_empty=False,
            encoding="utf8",
        )
    except Exception:  # noqa: BLE001 - any refusal (a bad cell, ragged rows, bad bytes): the checking reader explains it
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


def _first_line(e: BaseException) -> str:
    lines = str(e).splitlines()
    return lines[0][:60] if lines else type(e).__name__


class _Parquet:
    """A Parquet file opened for reading: its column names (from the footer) and :meth:`read`.

    With pyarrow: the footer is parsed once, the declared uncompressed size of the columns read is checked
    against :func:`expansion_cap` before any page is decompressed, and every page that carries a checksum is
    verified (a file written without checksums cannot be checked).  Without pyarrow: polars, unchecked."""

    def __init__(self, path: Path) -> None:
        self.path = path
        with path.open("rb"):  # the operating system's own error (permissions) stays an OSError
            pass
        self.pq = _pyarrow_parquet()
        try:
            if self.pq is not None:
                self.file = self.pq.ParquetFile(path, page_checksum_verification=True)
                self.names = list(self.file.schema_arrow.names)
            else:
                self.names = list(_polars().read_parquet_schema(path))
        except Exception as e:  # noqa: BLE001 - a truncated or foreign file: pyarrow/polars errors of any type
            raise InputError(
                f"not a readable Parquet file ({_first_line(e)})", where=str(path), reason="damaged_file"
            ) from None

    def read(self, columns: Sequence[str] | None) -> Any:
        """A polars DataFrame of ``columns`` (None: all)."""
        pl = _polars()
        try:
            if self.pq is None:
                return pl.read_parquet(self.path, columns=None if columns is None else list(columns))
            meta = self.file.metadata
            want = set(self.names if columns is None else columns)
            # the top-level column of each leaf: the same list for a flat table (names may hold dots)
            top = (
                self.names
                if meta.num_columns == len(self.names)
                else [meta.schema.column(j).path.split(".")[0] for j in range(meta.num_columns)]
            )
            size = sum(
                rg.column(j).total_uncompressed_size
                for rg in map(meta.row_group, range(meta.num_row_groups))
                for j in range(meta.num_columns)
                if top[j] in want
            )
            if size > expansion_cap(self.path):
                raise _too_big(self.path, "the Parquet columns read", size)
            return pl.from_arrow(self.file.read(columns=None if columns is None else list(columns)))
        except InputError:
            raise
        except Exception as e:  # noqa: BLE001 - a damaged page; pyarrow reports a checksum mismatch as OSError
            raise InputError(
                f"damaged Parquet file ({_first_line(e)})", where=str(self.path), reason="damaged_file"
            ) from None


def _read_parquet(path: Path, wanted: Sequence[str], required: Sequence[str]) -> RawTable:
    pl = _polars()
    pf = _Parquet(path)
    header = pf.names
    _check_header(header, path, required)
    cols = [c for c in wanted if c in header]
    df = pf.read(cols)
    data = {}
    for c in cols:
        s = df.get_column(c)
        if not (s.dtype.is_numeric() or s.dtype == pl.Boolean):
            raise InputError(f"column is not real numbers (type {s.dtype})", where=f"{c} of {path.name}")
        data[c] = _numeric(c, s.to_numpy(), path, df.height)
    return RawTable(tuple(header), data, np.arange(1, df.height + 1, dtype=np.int64))


def _open_npz(path: Path) -> Any:
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise InputError("cannot open: No such file or directory", where=str(path)) from None
    except PermissionError:
        raise
    except Exception as e:  # noqa: BLE001 - not a zip archive, or a damaged directory
        raise InputError(
            f"not a readable .npz archive ({type(e).__name__})", where=str(path), reason="damaged_file"
        ) from None


def _npz_member(z: Any, name: str, path: Path) -> Array:
    """Member ``name`` of an open ``.npz``, its sizes checked before it is read: the zip directory's
    uncompressed size against :func:`expansion_cap`, the ``.npy`` header's shape against that size."""
    from numpy.lib import format as npy

    where = f"{name} of {path.name}"
    try:
        names = z.zip.namelist()
        info = z.zip.getinfo(f"{name}.npy" if f"{name}.npy" in names else name)
        if info.file_size > expansion_cap(path):
            raise _too_big(path, f"member {name!r}", info.file_size)
        with z.zip.open(info) as f:
            version = npy.read_magic(f)
            if version not in ((1, 0), (2, 0)):
                raise InputError(f".npy format version {version} is not read (1.0 and 2.0 are)", where=where)
            read_header = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
            shape, _, dtype = read_header(f)
            need, have = math.prod(shape) * dtype.itemsize, info.file_size - f.tell()
            if need > have:
                raise InputError(f"the header declares {need} bytes of data, the member holds {have}", where=where)
        return z[name]
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 - a damaged member: zipfile/zlib/numpy errors of any type
        raise InputError(f"damaged .npz member ({type(e).__name__})", where=where, reason="damaged_file") from None


def _read_npz(path: Path, wanted: Sequence[str], required: Sequence[str]) -> RawTable:
    with _open_npz(path) as z:
        header = list(z.files)
        _check_header(header, path, required)
        cols = [c for c in wanted if c in header]
        data = {}
        n = None
        for c in cols:
            data[c] = _numeric(c, _npz_member(z, c, path), path, n)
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
    require_regular_file(path, "the table")  # a FIFO would hang the read (opened by two readers in turn)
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
            raise InputError(
                f"column {names[have.index(False)]!r} missing while other {g} columns exist",
                where=g,
                reason="missing_columns",
            )
        if all(have):
            C = np.column_stack([np.asarray(raw.columns[c], float) for c in names]).reshape(n, 3, 3)
            if np.isinf(C).any():
                r = int(np.argmax(np.isinf(C).reshape(n, 9).any(axis=1)))
                raise InputError("infinite value", where=g, row=int(raw.row[r]), reason="non_finite")
            out[g] = C
    for c in ("range", "range_sigma"):
        if c in raw.columns:
            x = np.asarray(raw.columns[c], float)
            bad = np.isinf(x) | (x <= 0)
            if bad.any():
                r = int(np.argmax(bad))
                raise InputError(
                    f"must be a positive number of metres, got {float(x[r]):g}", where=c, row=int(raw.row[r])
                )
            out[c] = x
    return dataclasses.replace(log, extras=out) if out else log


def _validate(raw: RawTable, path: Path, max_imu_gap: float | None, time_unit: str) -> Log:
    with np.errstate(all="ignore"):  # overflow in a norm of huge values is reported as an error below
        return _validate_columns(raw, path, max_imu_gap, time_unit)


def _first(mask: Array) -> int:
    return int(np.argmax(mask))


def _validate_columns(raw: RawTable, path: Path, max_imu_gap: float | None, time_unit: str) -> Log:
    """The checks of :func:`read_log` on whole columns (one (N, C) matrix; vectorised, each failure located).

    The steps run in this order, so that a file with several faults is reported by its first check: vision
    header, cells (finite, groups whole, IMU bounds, IMU pairs), rows (a measurement each), time line, vision
    lengths (and normalised), arrival times."""
    _check_vision_header(raw.header, path)
    rn = raw.row
    if len(rn) == 0:
        raise InputError("no data rows", where=str(path))
    M, col = _column_matrix(raw, TIME_UNITS[time_unit])
    _check_cells_finite(M, list(col), rn)
    present = _groups_present(M, rn)
    has_uav, has_tgt = present[:, 0], present[:, 2]
    if not has_uav.any() or not has_tgt.any():
        raise InputError("no IMU rows for " + ("the UAV" if not has_uav.any() else "the target"), where=str(path))
    has_vis = present[:, 4] | present[:, 5]
    empty = ~(has_uav | has_tgt | has_vis)
    if empty.any():
        raise InputError("row holds no measurement", where="t", row=int(rn[_first(empty)]))
    t = M[:, 0]
    _check_time_line(t, rn, has_uav, has_tgt, has_vis, max_imu_gap, time_unit)
    vec: dict[str, Array] = {g: M[:, 1 + 3 * i : 4 + 3 * i] for i, g in enumerate(_GROUPS)}
    for i, g in ((4, "bearing"), (5, "normal")):
        if f"{g}_x" in raw.columns:
            _normalise_unit_vectors(vec[g], present[:, i], g, rn)
    t_arr = M[:, col["t_arrival"]] if "t_arrival" in col else None
    if t_arr is not None:
        early = t_arr < t  # NaN compares False
        if early.any():
            raise InputError("t_arrival before the capture time t", where="t_arrival", row=int(rn[_first(early)]))
    return Log(
        t=t,
        omega_B=vec["omega_B"],
        a_B=vec["a_B"],
        omega_T=vec["omega_T"],
        a_T=vec["a_T"],
        bearing=vec["bearing"],
        normal=vec["normal"],
        has_uav=has_uav,
        has_target=has_tgt,
        t_arrival=t_arr,
        row=rn,
    )


def _check_vision_header(header: Sequence[str], path: Path) -> None:
    """A vision group is in the header whole (x, y, z) or not at all."""
    for g in VISION_GROUPS:
        names = [f"{g}_{a}" for a in AXES]
        present = [n in header for n in names]
        if any(present) and not all(present):
            raise InputError(
                f"column {names[present.index(False)]!r} missing while other {g} columns exist",
                where=str(path),
                reason="missing_columns",
            )


def _column_matrix(raw: RawTable, div: float) -> tuple[Array, dict[str, int]]:
    """The (N, C) matrix ``t``, the 12 IMU columns, the 6 vision columns (NaN for an absent group) and
    ``t_arrival`` when given, times in seconds; and the column index of each name."""
    n = len(raw.row)
    layout = ["t", *IMU_COLUMNS, *VISION_COLUMNS, "t_arrival"]
    names = [c for c in layout if c in raw.columns or c in VISION_COLUMNS]
    M = np.empty((n, len(names)), order="F")  # columns contiguous: each column written and checked in one pass
    for j, c in enumerate(names):
        if c in raw.columns:
            x = raw.columns[c]
            M[:, j] = _to_seconds(x, div) if c in ("t", "t_arrival") else x
        else:
            M[:, j] = np.nan  # an absent vision group
    return M, {c: j for j, c in enumerate(names)}


def _check_cells_finite(M: Array, names: Sequence[str], rn: Array) -> None:
    """No infinite cell anywhere, and a time on every row (NaN elsewhere means "no measurement")."""
    for j, c in enumerate(names):
        x = M[:, j]
        bad = np.isinf(x) | np.isnan(x) if j == 0 else np.isinf(x)
        if bad.any():
            r = _first(bad)
            what = "empty or NaN time" if np.isnan(x[r]) else f"non-finite value {float(x[r])!r}"
            raise InputError(what, where=c, row=int(rn[r]), reason="non_finite")


def _groups_present(M: Array, rn: Array) -> Array:
    """(N, 6) which groups (omega_B, a_B, omega_T, a_T, bearing, normal) each row holds, after checking that
    each is given whole, the IMU values are plausible, and each IMU's rate and force come together."""
    n = len(rn)
    nan = np.stack([np.isnan(M[:, j]) for j in range(1, 19)], axis=1).reshape(n, 6, 3)
    cnt = nan.sum(axis=2, dtype=np.uint8)  # per row and group
    partly = (cnt > 0) & (cnt < 3)
    if partly.any():
        r = _first(partly.any(axis=1))
        k = int(np.argmax(partly[r]))
        g = _GROUPS[k]
        raise InputError(
            f"{g} given partly (all three cells or none)",
            where=f"{g}_{AXES[int(np.argmax(nan[r, k]))]}",
            row=int(rn[r]),
        )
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
    return present


def _check_time_line(
    t: Array, rn: Array, has_uav: Array, has_tgt: Array, has_vis: Array, max_imu_gap: float | None, time_unit: str
) -> None:
    """Rows in time order (strictly when synchronous), and per stream: no repeated time, no step shorter than
    :data:`MIN_TIME_STEP`, no IMU gap over ``max_imu_gap``."""
    sync = bool(has_uav.all() and has_tgt.all())
    dt = np.diff(t)
    bad_t = np.nonzero(dt <= 0 if sync else dt < 0)[0]
    if len(bad_t):
        raise InputError(
            f"time {float(t[bad_t[0] + 1])!r} is not after the previous row's {float(t[bad_t[0]])!r}",
            where="t",
            row=int(rn[bad_t[0] + 1]),
        )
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
                raise InputError(
                    f"{label} time {float(ts[k])!r} repeats the previous {label} sample", where="t", row=int(rs[k])
                )
        if np.any(d < MIN_TIME_STEP):  # every d > 0 here
            k = int(np.nonzero(d < MIN_TIME_STEP)[0][0]) + 1
            raise InputError(
                f"{label} time step {float(d[k - 1]):.3g} s is shorter than {MIN_TIME_STEP:g} s: not "
                "a sensor's sampling",
                where="t",
                row=int(rs[k]),
            )
        if label != "vision" and max_imu_gap is not None and np.any(d > max_imu_gap):
            k = int(np.nonzero(d > max_imu_gap)[0][0]) + 1
            raise InputError(
                f"gap of {d[k - 1]:.3g} s between {label} samples exceeds {max_imu_gap:g} s" + hint,
                where="t",
                row=int(rs[k]),
            )


def _normalise_unit_vectors(v: Array, ok: Array, g: str, rn: Array) -> None:
    """Scale the rows ``ok`` of ``v`` (a view into the log matrix) to length 1, after checking each is within
    10% of it (a bearing or normal of another length is a unit or frame error, not noise)."""
    if not ok.any():
        return
    nrm = np.sqrt(np.einsum("ij,ij->i", v[ok], v[ok]))
    badn = ~(np.abs(nrm - 1.0) <= 0.1)
    if badn.any():
        r = int(np.nonzero(ok)[0][_first(badn)])
        raise InputError(f"{g} has length {nrm[_first(badn)]:.3g}, not within 10% of 1", where=f"{g}_x", row=int(rn[r]))
    v[ok] /= nrm[:, None]


# ------------------------------------------------------------------------------------------ reading: result tables


def read_columns(path: str | Path, columns: Iterable[str] | None = None) -> dict[str, Array]:
    """Every column (or those named) of a table file, in file order: numbers as float64 (an empty CSV cell is
    NaN), text columns (e.g. ``rejected``) as ``str`` arrays."""
    path = Path(path)
    fmt = table_format(path)
    if fmt is None:
        raise InputError(f"unknown table format {path.name!r} (use {', '.join(FORMATS)})", where=str(path))
    if not path.exists():
        raise InputError("cannot open: No such file or directory", where=str(path))
    require_regular_file(path, "the table")
    want = None if columns is None else list(columns)
    if fmt == ".npz":
        with _open_npz(path) as z:
            names = z.files if want is None else [c for c in want if c in z.files]
            arrays = {c: _npz_member(z, c, path) for c in names}
        try:
            return {c: (a if a.dtype.kind in "US" else a.astype(np.float64)) for c, a in arrays.items()}
        except (TypeError, ValueError) as e:  # a complex or object member
            raise InputError(f"cannot read the table ({type(e).__name__}: {e})", where=str(path)) from None
    pl = _polars()
    if fmt == ".parquet":
        pf = _Parquet(path)
        df = pf.read(None if want is None else [c for c in want if c in pf.names])
    else:
        delim, header = _sniff(path)
        source = _gunzip(path) if fmt == ".csv.gz" else path
        try:
            df = pl.read_csv(source, separator=delim, infer_schema_length=None, null_values=[""], columns=want)
        except Exception as e:  # noqa: BLE001 - polars' own error types for a table it cannot parse
            raise InputError(f"cannot read the table ({_first_line(e)})", where=str(path)) from None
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
