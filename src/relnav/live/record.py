"""The flight record of ``relnav live --log FILE.tlog`` and the observer inputs it carries.

A ``.tlog`` is a sequence of entries: an 8-byte big-endian arrival time [us, UNIX epoch] followed by one MAVLink
packet, as written by QGroundControl and MAVProxy and read by ``pymavlink.mavutil``.  The record holds:

* every message received (with its arrival time on the bridge clock) and every message sent (with its send
  time), as they went over the link;
* every measurement given to the observer, as a *record message* of the generated dialect sent from the bridge's
  system and component :data:`RECORD_COMPONENT`, at the time it was given:

  - ``HIGHRES_IMU``, ``id`` 0 (UAV IMU, body FRD) or 1 (pad IMU, pad frame T): ``time_usec`` = the sample time on
    the bridge clock [us] (the autopilot's stamp mapped through TIMESYNC), gyro and accelerometer in SI units;
  - ``TARGET_RELATIVE``: ``timestamp`` = the capture time on the bridge clock [us]; ``x, y, z`` = the pad centre
    from the *camera centre* in body FRD, ``-range * bearing`` (``-bearing`` when no range is measured);
    ``pos_std`` = (bearing sigma [rad], range sigma [m], normal sigma [rad]) with NaN for "not given" (the
    observer's fixed noise; for the range: no range); ``q_target`` rotates pad-frame vectors into FRD, its
    third column is the measured normal ``eta`` (all zero: no normal);

* a configuration written first, as ``STATUSTEXT`` chunks (``id`` :data:`CONFIG_ID`) holding JSON: the time
  origin ``t0_us``, the camera lever arm ``p_BC``, the observer and its gains.

The bridge builds each record message, packs it, decodes the packed bytes and gives the observer what
:func:`imu_input` / :func:`vision_input` read from the decoded message: the replay of the file
(:mod:`relnav.logs.tlog`, ``relnav estimate FILE.tlog``) reads the very same values, so it reproduces the live
estimates to round-off (float32 fields carry what the observer was given, not an approximation of it).
"""

from __future__ import annotations

import json
import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Iterator, Mapping

import numpy as np

from ..errors import InputError

#: the component id of record messages (MAV_COMP_ID_USER75): never sent over a link
RECORD_COMPONENT = 99
#: STATUSTEXT ``id`` of the configuration chunks
CONFIG_ID = 0x524E  # "RN"
CONFIG_PREFIX = "relnav-record "
FORMAT = 1
IMU_UAV, IMU_PAD = 0, 1
#: TARGET_OBS_FRAME_BODY_FRD (TARGET_RELATIVE's own frame enum; MAV_FRAME_BODY_FRD = 12 is LANDING_TARGET's)
OBS_FRAME_BODY_FRD = 1
#: LANDING_TARGET_TYPE_VISION_FIDUCIAL
TYPE_VISION_FIDUCIAL = 2

_HDR = struct.Struct(">Q")


def obs_time(t_us: int, t0_us: int) -> float:
    """The observer's time [s] of a bridge-clock time [us]: relative to the record's origin (full resolution)."""
    return (int(t_us) - int(t0_us)) / 1e6


def quat_wxyz_to_matrix(q: Any) -> np.ndarray:
    """Rotation matrix of a MAVLink quaternion (w, x, y, z), normalised; the identity if it is zero."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0 or not math.isfinite(n):
        return np.eye(3)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat_wxyz(R: Any) -> tuple[float, float, float, float]:
    """MAVLink quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s)
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = ((R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s)
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = ((R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = ((R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s)
    if q[0] < 0:
        q = tuple(-v for v in q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def rotation_with_normal(normal: Any) -> np.ndarray:
    """A rotation (T -> B) whose third column is ``normal``: the smallest rotation taking e3 onto it."""
    from ..lie import rotation_between

    return np.asarray(rotation_between(np.array([0.0, 0.0, 1.0]), np.asarray(normal, float)), float)


# ------------------------------------------------------------------------------------------ record messages


def imu_record(mav: Any, t_us: int, which: int, omega: Any, acc: Any) -> Any:
    """The record ``HIGHRES_IMU`` of one IMU sample given to the observer (``which``: IMU_UAV or IMU_PAD)."""
    w, a = [float(x) for x in omega], [float(x) for x in acc]
    return mav.highres_imu_encode(int(t_us), a[0], a[1], a[2], w[0], w[1], w[2], 0, 0, 0, 0, 0, 0, 0, 0x3F, which)


def vision_record(
    mav: Any,
    t_us: int,
    bearing: Any,
    normal: Any = None,
    *,
    range: float | None = None,
    bearing_sigma: float | None = None,
    range_sigma: float | None = None,
    normal_sigma: float | None = None,
) -> Any:
    """The record ``TARGET_RELATIVE`` of one vision sample (see the module docstring for the fields)."""
    b = np.asarray(bearing, float)
    r = float(range) if range is not None and math.isfinite(range) and range > 0 else None
    pos = -b * (r if r is not None else 1.0)
    nan = float("nan")
    std = [
        nan if bearing_sigma is None else float(bearing_sigma),
        nan if r is None else (nan if range_sigma is None else float(range_sigma)),
        nan if normal is None or normal_sigma is None else float(normal_sigma),
    ]
    if r is not None and not math.isfinite(std[1]):
        std[1] = 0.0  # a range with the observer's default sigma
    q = (0.0, 0.0, 0.0, 0.0) if normal is None else matrix_to_quat_wxyz(rotation_with_normal(normal))
    return mav.target_relative_encode(
        int(t_us),
        0,
        OBS_FRAME_BODY_FRD,
        pos[0],
        pos[1],
        pos[2],
        std,
        nan,
        q,
        (1.0, 0.0, 0.0, 0.0),
        TYPE_VISION_FIDUCIAL,
    )


@dataclass(frozen=True)
class ImuInput:
    t_us: int
    which: int
    omega: tuple[float, float, float]
    acc: tuple[float, float, float]


@dataclass(frozen=True)
class VisionInput:
    """One vision sample as the observer takes it: ``add_vision(t, bearing, normal, **kwargs)``."""

    t_us: int
    bearing: np.ndarray | None
    normal: np.ndarray | None
    kwargs: Mapping[str, Any]


def imu_input(msg: Any) -> ImuInput:
    """The observer input of a record ``HIGHRES_IMU``."""
    return ImuInput(
        int(msg.time_usec),
        int(msg.id),
        (float(msg.xgyro), float(msg.ygyro), float(msg.zgyro)),
        (float(msg.xacc), float(msg.yacc), float(msg.zacc)),
    )


def vision_input(msg: Any) -> VisionInput:
    """The observer input of a record ``TARGET_RELATIVE``: bearing ``-(x,y,z)/|.|``, range ``|(x,y,z)|`` when
    ``pos_std[1]`` is not NaN (with that sigma when > 0), tangent covariances ``sigma^2 (I - u u^T)``."""
    p = np.array([float(msg.x), float(msg.y), float(msg.z)])
    n = float(np.linalg.norm(p))
    if not n > 0 or not math.isfinite(n):
        return VisionInput(int(msg.timestamp), None, None, {})
    b = -p / n
    q = [float(v) for v in msg.q_target]
    eta = None if not any(q) else quat_wxyz_to_matrix(q)[:, 2].copy()
    sb, sr, sn = (float(v) for v in msg.pos_std)
    kw: dict[str, Any] = {}
    if math.isfinite(sb) and sb > 0:
        kw["bearing_cov"] = sb * sb * (np.eye(3) - np.outer(b, b))
    if eta is not None and math.isfinite(sn) and sn > 0:
        kw["normal_cov"] = sn * sn * (np.eye(3) - np.outer(eta, eta))
    if math.isfinite(sr):
        kw["range"] = n
        if sr > 0:
            kw["range_sigma"] = sr
    return VisionInput(int(msg.timestamp), b, eta, kw)


# ------------------------------------------------------------------------------------------ the file


def config_chunks(mav: Any, config: Mapping[str, Any]) -> list[Any]:
    """The configuration as STATUSTEXT messages (50-byte chunks of ``CONFIG_PREFIX + JSON``)."""
    text = (CONFIG_PREFIX + json.dumps({"format": FORMAT, **config}, sort_keys=True)).encode()
    if len(text) > 50 * 255:
        raise InputError("the record's configuration is too long (more than 255 STATUSTEXT chunks)", where="--log")
    parts = [text[i : i + 50] for i in range(0, len(text), 50)]
    if len(parts[-1]) == 50:
        parts.append(b"")  # a chunk shorter than 50 bytes ends the text
    return [mav.statustext_encode(6, p, CONFIG_ID, k) for k, p in enumerate(parts)]


class FlightRecord:
    """The ``.tlog`` writer: :meth:`write` appends one entry; :meth:`record` packs a record message, writes it and
    returns it *decoded from its bytes* (what the observer is then given).  Flushed every ``flush_every`` s of
    record time and at :meth:`close`."""

    def __init__(self, path: str | Path, dialect: Any, system: int, *, flush_every: float = 1.0) -> None:
        self.path = Path(path)
        try:
            self._f: IO[bytes] | None = open(self.path, "wb")
        except OSError as e:
            raise InputError(f"cannot write the flight record: {e.strerror or e}", where=f"--log {path}") from None
        self._mav = dialect.MAVLink(None, srcSystem=system, srcComponent=RECORD_COMPONENT)
        self._flush_us = int(flush_every * 1e6)
        self._last_flush = 0
        self.entries = 0

    def write(self, t_us: int, buf: bytes | bytearray) -> None:
        f = self._f
        if f is None:
            return
        f.write(_HDR.pack(int(t_us)))
        f.write(bytes(buf))
        self.entries += 1
        if t_us - self._last_flush >= self._flush_us:
            f.flush()
            self._last_flush = int(t_us)

    def write_msg(self, t_us: int, msg: Any) -> None:
        buf = msg.get_msgbuf()
        if buf:
            self.write(t_us, buf)

    def record(self, t_us: int, msg: Any) -> Any:
        buf = msg.pack(self._mav)
        self.write(t_us, buf)
        return self._mav.decode(bytearray(buf))

    def encoder(self) -> Any:
        """The record's own MAVLink object (for ``*_encode``)."""
        return self._mav

    def write_config(self, t_us: int, config: Mapping[str, Any]) -> None:
        for m in config_chunks(self._mav, config):
            self.record(t_us, m)

    def close(self) -> None:
        if self._f is not None:
            try:
                self._f.flush()
                self._f.close()
            finally:
                self._f = None


def entries(path: str | Path) -> Iterator[tuple[int, bytes]]:
    """``(arrival time us, packet bytes)`` of each entry of a ``.tlog`` (a truncated last entry is dropped).
    The file is mapped, not read: a scan of the first entries of a long record costs nothing."""
    import mmap

    with open(path, "rb") as f:
        if os.fstat(f.fileno()).st_size < 16:
            return
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            yield from _entries(data)


def _entries(data: Any) -> Iterator[tuple[int, bytes]]:
    i, n = 0, len(data)
    while i + 8 + 8 <= n:
        (t_us,) = _HDR.unpack_from(data, i)
        j = i + 8
        stx = data[j]
        if stx == 0xFD:
            length = 12 + data[j + 1] + (13 if data[j + 2] & 1 else 0)
        elif stx == 0xFE:
            length = 8 + data[j + 1]
        else:  # not a packet start: resynchronise on the next byte
            i += 1
            continue
        if j + length > n:
            return
        yield int(t_us), data[j : j + length]
        i = j + length


def packet_source(buf: bytes) -> tuple[int, int]:
    """``(system, component)`` from a packet's header."""
    return (buf[5], buf[6]) if buf[0] == 0xFD else (buf[3], buf[4])
