"""ArduPilot DataFlash logs (``.bin``, text ``.log``) and MAVLink telemetry logs (``.tlog``) through
``pymavlink`` (extra ``[ardupilot]``).

DataFlash ``IMU`` messages (FRD): ``TimeUS`` [µs since boot], ``GyrX/Y/Z`` [rad/s], ``AccX/Y/Z`` [m/s^2],
instance ``I`` (selected by ``instance``, default 0).  MAVLink ``LANDING_TARGET`` from a ``.tlog``: sample time
``time_usec`` (µs; the tlog's receive time when zero), arrival time the tlog's own stamp.
"""

from __future__ import annotations

import contextlib
import io
import re
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..errors import InputError
from ..filecheck import DamagedFileError, reader_errors, require_regular_file
from ._raw import ImuRaw, Records, require, warn

Array = np.ndarray

# pymavlink's diagnostics on stderr for skipped bytes: "bad header 0xa3 0x95 at 5902", "unknown msg type 0x7e (126)
# at 18502", "Skipped 12 bad bytes in log at offset 5902, ...": the first one gives where the damage starts
_SKIPPED = re.compile(r"(?:bad header|unknown msg type|bad bytes in log|bad msg)\b.*?\bat (?:offset )?(\d+)")


@lru_cache(maxsize=1)
def _binary_reader() -> Any:
    from pymavlink import DFReader

    class Binary(DFReader.DFReader_binary):  # type: ignore[misc, name-defined]
        def init_arrays_fast(self, progress_callback: Any = None) -> None:
            # the Cython indexer prints every skipped byte of a damaged log to the process's stderr, past
            # Python's redirection (thousands of lines); the Python indexer builds the same index
            self.init_arrays(progress_callback)

    return Binary


@contextlib.contextmanager
def _quiet(out: io.StringIO) -> Iterator[None]:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(out):
        yield


def _open(path: Path, diag: io.StringIO) -> Any:
    """A pymavlink reader constructed for the file itself.  Not ``mavutil.mavlink_connection``: it reads a name
    such as ``tcp:host:port``, ``udp:...`` or ``uds:...`` as an address to connect to, and a file under a ``bin/``
    folder as a program to run."""
    mavutil = require("pymavlink.mavutil", "ArduPilot DataFlash / MAVLink logs")
    from pymavlink import DFReader

    name, p = path.name.lower(), str(require_regular_file(path, "log"))
    with _quiet(diag), reader_errors(path, "pymavlink"):
        if name.endswith(".tlog"):
            if path.stat().st_size == 0:
                raise InputError("empty telemetry log", where=p)
            return mavutil.mavmmaplog(p)  # what mavlink_connection opens for a log file read in full
        if path.stat().st_size < 3:
            raise InputError("empty or truncated DataFlash log (no record)", where=p)
        with open(path, "rb") as f:
            text = name.endswith(".log") and b"FMT," in f.read(8000)  # pymavlink's own test of a text log
        return DFReader.DFReader_text(p) if text else _binary_reader()(p)


def _close(mlog: object) -> None:
    close = getattr(mlog, "close", None)
    if callable(close):
        try:
            close()
        except Exception:  # noqa: BLE001 - closing is best effort
            pass


def _messages(mlog: Any, path: Path, types: list[str], diag: io.StringIO) -> tuple[list[Any], DamagedFileError | None]:
    """The messages of ``types`` in file order, up to the first record pymavlink fails on (its error kept)."""
    out: list[Any] = []
    try:
        with _quiet(diag):
            while True:
                with reader_errors(path, "pymavlink", offset=lambda: getattr(mlog, "offset", None)):
                    m = mlog.recv_match(type=types)
                if m is None:
                    break
                out.append(m)
    except DamagedFileError as e:
        return out, e
    finally:
        _close(mlog)
    return out, None


def _damage(diag: str, err: DamagedFileError | None) -> str | None:
    """Where the log is damaged and what was kept (from the reader's error or its skipped-bytes diagnostics),
    None for a whole log."""
    if err is not None:
        at = f" at byte {err.offset}" if err.offset is not None else ""
        return f"{at} ({err.reason}); read up to the damage"
    m = _SKIPPED.search(diag)
    return f" at byte {m.group(1)}; pymavlink skipped the damaged bytes" if m else None


def read_imu(path: Path, message: str, instance: int, key: str, notes: list[str]) -> ImuRaw:
    """IMU samples of DataFlash ``message`` (``IMU``), instance ``instance``."""
    diag = io.StringIO()
    mlog = _open(path, diag)
    msgs, err = _messages(mlog, path, [message], diag)
    t, w, a = [], [], []
    for m in msgs:
        d = m.to_dict()
        if int(d.get("I", 0)) != instance:
            continue
        try:
            t.append(d["TimeUS"] * 1e-6)
            w.append((d["GyrX"], d["GyrY"], d["GyrZ"]))
            a.append((d["AccX"], d["AccY"], d["AccZ"]))
        except KeyError as e:
            raise InputError(
                f"message {message!r} has no field {e.args[0]!r} (not an IMU message)", where=key
            ) from None
    if not msgs:
        names = sorted(getattr(mlog, "name_to_id", {}) or ())
        raise InputError(
            f"no {message!r} messages in the log"
            + (f" (it has: {', '.join(names[:12])})" if names else "")
            + (f"; the log is damaged{_damage(diag.getvalue(), err)}" if err else ""),
            where=key,
        )
    if not t:
        raise InputError(f"no {message!r} messages of instance {instance}", where=key)
    size = path.stat().st_size
    off = getattr(mlog, "offset", size)
    dmg = _damage(diag.getvalue(), err)
    if dmg is None and path.suffix.lower() == ".bin" and size - off > 0:
        dmg = f" at byte {off} (a record cut short); read up to the damage"
    if dmg is not None:
        warn(notes, f"{path}: damaged DataFlash log{dmg}, {message} stops at {t[-1]:.3f} s (boot time)")
    return ImuRaw(np.array(t), np.array(w, float), np.array(a, float), f"{key} {message!r}")


def read_landing_target(path: Path, key: str, notes: list[str]) -> Records:
    """MAVLink ``LANDING_TARGET`` messages of a telemetry log (``.tlog``) or DataFlash log."""
    diag = io.StringIO()
    mlog = _open(path, diag)
    rows, err = _messages(mlog, path, ["LANDING_TARGET"], diag)
    dmg = _damage(diag.getvalue(), err)
    bad = int(getattr(getattr(mlog, "mav", None), "total_receive_errors", 0) or 0)  # failed checksums, skipped
    if dmg is None and bad:
        dmg = f" ({bad} MAVLink messages failed their checksum and were skipped)"
    if dmg is not None:
        warn(notes, f"{path}: damaged log{dmg}, {len(rows)} LANDING_TARGET messages kept")
    if not rows:
        raise InputError("no LANDING_TARGET messages in the log", where=key)
    arr = np.array([getattr(m, "_timestamp", np.nan) for m in rows], float)
    tu = np.array([m.time_usec for m in rows], float)
    t = np.where(tu > 0, tu * 1e-6, arr)
    f = {
        "angle_x": np.array([m.angle_x for m in rows], float),
        "angle_y": np.array([m.angle_y for m in rows], float),
        "distance": np.array([m.distance for m in rows], float),
        "q": np.array([list(getattr(m, "q", [0, 0, 0, 0]) or [0, 0, 0, 0]) for m in rows], float),
        "position_valid": np.array([int(getattr(m, "position_valid", 0) or 0) for m in rows]),
    }
    # the tlog's stamps are the ground station's wall clock, not the vehicle's: no arrival times
    return Records(t, np.full(len(t), np.nan), f, "LANDING_TARGET", "LANDING_TARGET")
