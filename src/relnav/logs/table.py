"""CSV / Parquet / npz tables: relnav's column layout (README) with a time unit and delimiter detection.

Columns (any order, any subset; one row per sample of any stream, empty cells where a stream has none):
``t`` (or ``timestamp``/``time``) in ``time_unit``; ``omega_<S>_x/y/z``, ``a_<S>_x/y/z`` for an IMU stream
with prefix ``S`` (``B`` the UAV, ``T`` the target by default: ``[uav_imu] source = "B"``); vision columns
by kind: ``bearing_*``/``normal_*`` (bearing_normal), ``p_CT_x/y/z`` + ``q_CT_x/y/z/w`` (pad_pose),
``angle_x, angle_y, distance`` [+ ``q_w, q_x, q_y, q_z, position_valid``] (landing_target),
``id, u, v`` one landmark per row (corners, rows of a frame share ``t``); ``t_arrival`` (same unit).
The delimiter (``,`` ``;`` tab, space) is detected from the header line.
"""

from __future__ import annotations

import contextlib
import csv
import gzip
import io
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..errors import InputError
from ..filecheck import reader_errors, require_regular_file
from ..io import expansion_cap
from ._raw import ImuRaw, Records
from .map import TIME_UNITS

Array = np.ndarray

TIME_NAMES = ("t", "timestamp", "time")
MAX_HEADER = 2**20  # characters of a header line: relnav's widest layout has about 60 columns


def detect_delimiter(path: Path) -> str:
    """The delimiter of a text table, from its first line (``,`` when undecidable)."""
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        require_regular_file(path, "table")
        with reader_errors(path, "CSV"), opener(path, "rt", newline="") as f:
            head = f.readline(MAX_HEADER + 1)  # a file of one endless line is not read whole
    except OSError as e:
        raise InputError(f"cannot open: {e.strerror or e}", where=str(path)) from None
    if len(head) > MAX_HEADER:
        raise InputError(f"the header line is over {MAX_HEADER} characters (not a table?)", where=str(path))
    if not head.strip():
        raise InputError("empty file (no header)", where=str(path))
    try:
        return csv.Sniffer().sniff(head, delimiters=",;\t ").delimiter
    except csv.Error:
        return ","


class _Capped(io.RawIOBase):
    """A decompressing stream that stops with an InputError past ``cap`` bytes: a gzip bomb is refused as it is
    read, before pandas holds it (the same cap as relnav.io's tables)."""

    def __init__(self, f: Any, cap: int, path: Path) -> None:
        self._f, self._cap, self._path, self._total = f, cap, path, 0

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        n = self._f.readinto(b)
        self._total += n
        if self._total > self._cap:
            raise InputError(
                f"the gzip stream expands to more than {self._cap} bytes, the cap (docs/io.md, Limits)",
                where=str(self._path),
            )
        return n


@contextlib.contextmanager
def _capped_gzip(path: Path) -> Iterator[Any]:
    """What pandas reads: the path of a plain text table, a capped stream of a ``.gz`` one."""
    if path.suffix.lower() != ".gz":
        yield path
        return
    with gzip.open(path, "rb") as f, io.BufferedReader(_Capped(f, expansion_cap(path), path)) as capped:
        yield capped


def table(path: Path, time_unit: str = "s") -> "Table":
    """A :class:`Table`, cached while the file is unchanged (a log is consulted several times per read)."""
    st = path.stat() if path.exists() else None
    return _cached(str(path), time_unit, None if st is None else (st.st_mtime_ns, st.st_size))


@lru_cache(maxsize=4)
def _cached(path: str, time_unit: str, stamp: object) -> "Table":
    return Table(Path(path), time_unit)


class Table:
    """A numeric table by column name, times converted to seconds."""

    def __init__(self, path: Path, time_unit: str = "s") -> None:
        import pandas as pd

        self.path = path
        name = path.name.lower()
        try:
            require_regular_file(path, "table")
            if name.endswith(".parquet"):
                with reader_errors(path, "Parquet (pandas)"):
                    df = pd.read_parquet(path)
            elif name.endswith(".npz"):
                with reader_errors(path, "npz (numpy)"), np.load(path, allow_pickle=False) as z:
                    cap = expansion_cap(path)
                    big = next((i for i in z.zip.infolist() if i.file_size > cap), None)
                    if big is not None:  # checked in the zip directory, before the member is read
                        raise InputError(
                            f"member {big.filename!r} expands to {big.file_size} bytes, over the cap "
                            f"of {cap} bytes (docs/io.md, Limits)",
                            where=str(path),
                        )
                    df = pd.DataFrame({k: z[k] for k in z.files})
            else:
                sep = detect_delimiter(path)
                with reader_errors(path, "CSV (pandas)"), _capped_gzip(path) as src:
                    df = pd.read_csv(src, sep=sep, skipinitialspace=True)
        except (OSError, ImportError) as e:
            raise InputError(f"cannot read the table ({' '.join(str(e).split())})", where=str(path)) from None
        df.columns = [str(c).strip() for c in df.columns]
        self.cols = {c: df[c] for c in df.columns}
        tname = next((n for n in TIME_NAMES if n in self.cols), None)
        if tname is None:
            raise InputError(
                f"missing time column (one of {', '.join(TIME_NAMES)}); columns: {', '.join(list(self.cols)[:10])}",
                where=str(path),
            )
        scale = TIME_UNITS[time_unit]
        self.t = self.num(tname) * scale
        if not np.all(np.isfinite(self.t)):
            raise InputError("empty or non-numeric time", where=tname, row=int(np.argmax(~np.isfinite(self.t))) + 2)
        self.scale = scale

    def has(self, *names: str) -> bool:
        return all(n in self.cols for n in names)

    def num(self, name: str) -> Array:
        import pandas as pd

        x = pd.to_numeric(self.cols[name], errors="coerce").to_numpy(dtype=float)
        bad = np.isnan(x) & self.cols[name].notna().to_numpy() & (self.cols[name].astype(str).str.strip() != "")
        if bad.any():
            raise InputError(
                f"not a number: {self.cols[name].iloc[int(np.argmax(bad))]!r}", where=name, row=int(np.argmax(bad)) + 2
            )
        return x

    def vec(self, names: list[str], key: str) -> Array:
        missing = [n for n in names if n not in self.cols]
        if missing:
            raise InputError(f"missing column {missing[0]!r}", where=key)
        return np.stack([self.num(n) for n in names], axis=1)

    def imu(self, prefix: str, key: str) -> ImuRaw:
        w = self.vec([f"omega_{prefix}_{a}" for a in "xyz"], key)
        a = self.vec([f"a_{prefix}_{a}" for a in "xyz"], key)
        rows = np.all(np.isfinite(w), axis=1) & np.all(np.isfinite(a), axis=1)
        if not rows.any():
            raise InputError(f"no rows with all of omega_{prefix}_* and a_{prefix}_*", where=key)
        return ImuRaw(self.t[rows], w[rows], a[rows], f"{key} {prefix!r}")

    def arrival(self, rows: Array) -> Array:
        if "t_arrival" not in self.cols:
            return np.full(int(np.sum(rows)), np.nan)
        return self.num("t_arrival")[rows] * self.scale

    def records(self, kind: str, key: str) -> Records:
        """The rows of a vision kind (rows where its first column is present)."""
        if kind == "bearing_normal":
            b = self.vec([f"bearing_{a}" for a in "xyz"], key) if self.has("bearing_x") else None
            n = self.vec([f"normal_{a}" for a in "xyz"], key) if self.has("normal_x") else None
            if b is None and n is None:
                raise InputError("no bearing_* or normal_* columns", where=key)
            m = len(self.t)
            b = np.full((m, 3), np.nan) if b is None else b
            n = np.full((m, 3), np.nan) if n is None else n
            rows = np.all(np.isfinite(b), axis=1) | np.all(np.isfinite(n), axis=1)
            return Records(self.t[rows], self.arrival(rows), {"bearing": b[rows], "normal": n[rows]}, key)
        if kind == "pad_pose":
            p = self.vec([f"p_CT_{a}" for a in "xyz"], key)
            q = self.vec([f"q_CT_{a}" for a in "xyzw"], key)
            rows = np.all(np.isfinite(p), axis=1)
            return Records(self.t[rows], self.arrival(rows), {"p": p[rows], "q": q[rows]}, key)
        if kind == "landing_target":
            ang = self.vec(["angle_x", "angle_y"], key)
            rows = np.all(np.isfinite(ang), axis=1)
            f = {
                "angle_x": ang[rows, 0],
                "angle_y": ang[rows, 1],
                "distance": self.num("distance")[rows] if self.has("distance") else np.full(rows.sum(), np.nan),
            }
            if self.has("q_w", "q_x", "q_y", "q_z"):
                f["q"] = self.vec(["q_w", "q_x", "q_y", "q_z"], key)[rows]
                f["position_valid"] = (
                    self.num("position_valid")[rows] if self.has("position_valid") else np.ones(rows.sum())
                )
            return Records(self.t[rows], self.arrival(rows), f, key)
        if kind == "corners":
            uv = self.vec(["u", "v"], key)
            ids = self.vec(["id"], key)[:, 0]
            rows = np.all(np.isfinite(uv), axis=1) & np.isfinite(ids)
            return Records(self.t[rows], self.arrival(rows), {"uv": uv[rows], "id": ids[rows].astype(np.int64)}, key)
        raise InputError(f"vision kind {kind!r} cannot come from a table (use a bag for images)", where=key)
