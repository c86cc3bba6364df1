"""PX4 ULog through ``pyulog`` (extra ``[px4]``).

Default IMU: ``sensor_combined`` (FRD, ``gyro_rad``, ``accelerometer_m_s2``); times are the boot time in µs,
returned in seconds on that clock.  The accelerometer of ``sensor_combined`` is stamped
``timestamp + accelerometer_timestamp_relative``: it is interpolated linearly onto the gyro stamps when the
relative stamp is not zero.  A truncated file is read up to the damage (pyulog stops there), a damaged one as
far as pyulog can parse it (it skips to the next sync marker), with a one-line warning naming the first damaged byte.
"""

from __future__ import annotations

import contextlib
import io
import mmap
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..filecheck import reader_errors, require_regular_file
from ._raw import ImuRaw, require, warn

Array = np.ndarray

GYRO_FIELDS = ("gyro_rad", "x", "xyz")
ACC_FIELDS = ("accelerometer_m_s2",)
ULOG_TYPES = frozenset(b"FDIMPQARSOLCB")  # the message types of the ULog format (pyulog's MSG_TYPE_*)


def damage(path: Path) -> tuple[int | None, bool]:
    """``(offset, cut)``: the byte offset of the first ULog message that is cut short (``cut``) or of no ULog
    message type (None, False when every message is whole and known).

    ULog messages after the 16-byte file header are ``uint16 size, uint8 type, payload[size]``.  The file is
    memory-mapped, not copied."""
    with open(path, "rb") as f:
        n = f.seek(0, 2)
        if n <= 16:
            return (n, True) if n < 16 else (None, False)
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            pos, first_unknown = 16, None
            while pos + 3 <= n:
                size = data[pos] | (data[pos + 1] << 8)
                if first_unknown is None and data[pos + 2] not in ULOG_TYPES:
                    first_unknown = pos
                if pos + 3 + size > n:
                    return (first_unknown if first_unknown is not None else pos), True
                pos += 3 + size
    if pos != n:
        return (first_unknown if first_unknown is not None else pos), True
    return first_unknown, False


def damaged_at(path: Path) -> int | None:
    """Byte offset of the first incomplete (or unknown) message of a ULog file, None when the file is whole."""
    at, cut = damage(path)
    return at if cut else None


def read_imu(path: Path, topic: str, instance: int, key: str, notes: list[str]) -> ImuRaw:
    """The IMU samples of ULog ``topic`` (multi-instance id ``instance``)."""
    pyulog = require("pyulog", "PX4 ULog files")
    require_regular_file(path, "log")
    # pyulog prints "File corruption detected" on stdout: relnav says it in one warning instead
    with contextlib.redirect_stdout(io.StringIO()), reader_errors(path, "ULog (pyulog)"):
        ulog = pyulog.ULog(str(path), message_name_filter_list=[topic], disable_str_exceptions=True)
    ds = [d for d in ulog.data_list if d.name == topic]
    if not ds:
        raise InputError(f"topic {topic!r} not in the ULog file", where=key)
    d = next((x for x in ds if x.multi_id == instance), None)
    if d is None:
        raise InputError(
            f"topic {topic!r} has no instance {instance} (has {sorted(x.multi_id for x in ds)})", where=key
        )
    f = d.data
    if not all(f"gyro_rad[{i}]" in f and f"accelerometer_m_s2[{i}]" in f for i in range(3)):
        raise InputError(
            f"topic {topic!r} has no gyro_rad[0..2] / accelerometer_m_s2[0..2] fields (not an IMU "
            f"topic such as sensor_combined)",
            where=key,
        )
    if len(f["timestamp"]) == 0:
        raise InputError(f"no samples on topic {topic!r}", where=key)
    t = np.asarray(f["timestamp"], dtype=np.float64) * 1e-6
    w = np.stack([np.asarray(f[f"gyro_rad[{i}]"], float) for i in range(3)], axis=1)
    a = np.stack([np.asarray(f[f"accelerometer_m_s2[{i}]"], float) for i in range(3)], axis=1)
    rel = f.get("accelerometer_timestamp_relative")
    if rel is not None and np.any(rel != 0) and len(t) > 1:
        ta = t + np.asarray(rel, float) * 1e-6
        if np.all(np.diff(ta) > 0):
            a = np.stack([np.interp(t, ta, a[:, j]) for j in range(3)], axis=1)
    at, cut = damage(path)
    if ulog.file_corruption or cut:
        where = f" at byte {at}" if at is not None else ""
        how = "read up to the damage" if cut and not ulog.file_corruption else "pyulog skipped what it could not parse"
        warn(notes, f"{path}: damaged ULog file{where}; {how}, {topic} stops at {t[-1]:.3f} s (boot time)")
    return ImuRaw(t, w, a, f"{key} {topic!r}")
