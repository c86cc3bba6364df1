"""The flight record of ``relnav live --log FILE.tlog`` read back as a log: ``relnav estimate FILE.tlog``.

The record (:mod:`relnav.live.record`) holds, besides the MAVLink traffic, every measurement the live observer
was given, as record messages of relnav's generated dialect from component
:data:`relnav.live.record.RECORD_COMPONENT`; this reader takes exactly those, with the functions the bridge used
(:func:`relnav.live.record.imu_input`, :func:`~relnav.live.record.vision_input`), so the replay gets the very
values the live observer got:

* ``HIGHRES_IMU`` id 0 -> the UAV IMU (B, FRD), id 1 -> the pad IMU (T); times ``(time_usec - t0_us) / 1e6``;
* ``TARGET_RELATIVE`` -> bearing, normal, their tangent covariances, range and its sigma, at the capture time,
  arriving when the bridge gave it to the observer (the entry's time): the replay fuses late vision the same way;
* the configuration (``STATUSTEXT`` chunks): ``t0_us`` (the log's ``t_offset``), the camera lever arm ``p_BC``
  (``Log.camera_p_BC``, so the replay's bearings are the camera centre's) and the observer with its gains.

The gains do not travel through ``relnav estimate``'s arguments: a record made with non-default gains (a map's
``[noise]`` table) says in its notes which ``--observer`` and ``--gain`` options reproduce the live run.

A ``.tlog`` without a relnav configuration (QGroundControl's, MAVProxy's) is not a flight record:
:func:`is_record` is False and the reader keeps its older behaviour (``LANDING_TARGET`` as vision only).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError

Array = np.ndarray

#: entries scanned for the configuration (it is written first)
SCAN_ENTRIES = 64


def _record_module() -> Any:
    try:
        from ..live import record
    except ImportError as e:  # pragma: no cover - part of the package
        raise InputError(f"cannot read relnav flight records: {e}") from None
    return record


def _config(path: Path) -> dict[str, Any] | None:
    """The record's configuration, or None if the file does not start with one."""
    rec = _record_module()
    from ..live.link import dialect

    mav = dialect().MAVLink(None)
    text = b""
    for k, (_, buf) in enumerate(rec.entries(path)):
        if k >= SCAN_ENTRIES:
            return None
        if rec.packet_source(buf)[1] != rec.RECORD_COMPONENT:
            continue
        try:
            m = mav.decode(bytearray(buf))
        except Exception:  # noqa: BLE001 - pymavlink raises its own and struct errors on a damaged packet
            return None
        if m.get_type() != "STATUSTEXT" or int(getattr(m, "id", 0)) != rec.CONFIG_ID:
            continue
        chunk = m.text.encode() if isinstance(m.text, str) else bytes(m.text)
        chunk = chunk.rstrip(b"\0")
        text += chunk
        if len(chunk) < 50:
            break
    if not text.startswith(rec.CONFIG_PREFIX.encode()):
        return None
    try:
        cfg = json.loads(text[len(rec.CONFIG_PREFIX) :].decode())
    except (ValueError, UnicodeDecodeError):
        return None
    return cfg if isinstance(cfg, dict) and "t0_us" in cfg else None


def is_record(path: str | Path) -> bool:
    """True if ``path`` is a ``relnav live`` flight record."""
    try:
        return _config(Path(path)) is not None
    except (OSError, ImportError):
        return False


def read_record(path: str | Path) -> Any:
    """:class:`relnav.logs.reader.LogData` of a flight record (see the module docstring)."""
    from ..live.link import dialect
    from ._raw import warn
    from .reader import LogData, _assemble
    from .vision import VisionSamples

    rec = _record_module()
    p = Path(path)
    cfg = _config(p)
    if cfg is None:
        raise InputError("not a relnav live flight record (no configuration at its start)", where=str(p))
    if cfg.get("format") != rec.FORMAT:
        raise InputError(f"flight record format {cfg.get('format')!r}, this relnav reads {rec.FORMAT}", where=str(p))
    t0 = int(cfg["t0_us"])
    mav = dialect().MAVLink(None)
    imu: dict[int, list[Any]] = {rec.IMU_UAV: [], rec.IMU_PAD: []}
    vis: list[tuple[Any, int]] = []
    notes: list[str] = []
    bad = 0
    for t_entry, buf in rec.entries(p):
        if rec.packet_source(buf)[1] != rec.RECORD_COMPONENT:
            continue
        try:
            m = mav.decode(bytearray(buf))
        except Exception:  # noqa: BLE001 - a damaged entry: counted, the rest is read
            bad += 1
            continue
        typ = m.get_type()
        if typ == "HIGHRES_IMU":
            x = rec.imu_input(m)
            if x.which in imu:
                imu[x.which].append(x)
        elif typ == "TARGET_RELATIVE":
            vis.append((rec.vision_input(m), t_entry))
    if bad:
        warn(notes, f"flight record: {bad} damaged record entries skipped")
    if not imu[rec.IMU_UAV]:
        raise InputError("the flight record holds no UAV IMU sample", where=str(p))
    if not imu[rec.IMU_PAD]:
        raise InputError("the flight record holds no pad IMU sample", where=str(p))

    def stream(xs: list[Any]) -> tuple[Array, Array, Array]:
        t = np.array([rec.obs_time(x.t_us, t0) for x in xs])
        return t, np.array([x.omega for x in xs], float), np.array([x.acc for x in xs], float)

    tu, wB, aB = stream(imu[rec.IMU_UAV])
    tt, wT, aT = stream(imu[rec.IMU_PAD])
    vis = [(v, ta) for v, ta in vis if v.bearing is not None]
    tv = np.array([rec.obs_time(v.t_us, t0) for v, _ in vis])
    order = np.argsort(tv, kind="stable") if len(tv) else np.zeros(0, int)
    vis = [vis[i] for i in order]
    tv = tv[order] if len(tv) else tv
    keep = np.ones(len(vis), bool)
    if len(vis):
        keep[1:] = np.diff(tv) > 0
        keep &= (tv >= tu[0]) & (tv <= tu[-1])
    vis = [v for v, k in zip(vis, keep) if k]
    tv = tv[keep] if len(tv) else tv
    m_vis = len(vis)
    nan3 = np.full((m_vis, 3), np.nan)
    bearing, normal = nan3.copy(), nan3.copy()
    rng, rsig = np.full(m_vis, np.nan), np.full(m_vis, np.nan)
    bcov, ncov = np.full((m_vis, 3, 3), np.nan), np.full((m_vis, 3, 3), np.nan)
    t_arr = np.array([max(rec.obs_time(ta, t0), tv[i]) for i, (_, ta) in enumerate(vis)]) if m_vis else np.zeros(0)
    for i, (v, _) in enumerate(vis):
        bearing[i] = v.bearing
        if v.normal is not None:
            normal[i] = v.normal
        kw = v.kwargs
        if "range" in kw:
            rng[i] = kw["range"]
            rsig[i] = kw.get("range_sigma", math.nan)
        if "bearing_cov" in kw:
            bcov[i] = kw["bearing_cov"]
        if "normal_cov" in kw:
            ncov[i] = kw["normal_cov"]
    vs = VisionSamples(tv, t_arr, bearing, normal, rng, nan3.copy(), rsig) if m_vis else None
    log, rows_rng, _, rows_sig = _assemble(tu, wB, aB, tt, wT, aT, vs, notes)
    extras: dict[str, Array] = {}
    if m_vis:
        k = np.searchsorted(log.t, tv)
        for name, x in (("bearing_cov", bcov), ("normal_cov", ncov)):
            if np.isfinite(x).any():
                full = np.full((len(log.t), 3, 3), np.nan)
                full[k] = x
                extras[name] = full
    import dataclasses

    log = dataclasses.replace(log, t_offset=t0 / 1e6, extras=extras or None)
    p_BC = np.asarray(cfg.get("p_BC", [0.0, 0.0, 0.0]), float)
    gains = cfg.get("gains") or {}
    observer = cfg.get("observer", "cascade")
    if observer != "cascade" or any(k != "p_BC" for k in gains):
        opts = " ".join(f"--gain {k}={_gain_text(v)}" for k, v in gains.items() if k != "p_BC")
        warn(
            notes,
            f"flight record of a {observer} observer with gains: replay with --observer {observer} {opts}".strip(),
        )
    return LogData(
        log=log,
        range=rows_rng,
        range_sigma=rows_sig,
        xi_meas=np.full((len(log.t), 3), np.nan),
        use_range=bool(np.isfinite(rows_rng).any()),
        R_BC=np.eye(3),
        p_BC=p_BC,
        target="imu",
        notes=tuple(notes),
        streams={
            "uav_imu": "record HIGHRES_IMU id 0",
            "target_imu": "record HIGHRES_IMU id 1",
            "vision": "record TARGET_RELATIVE",
        },  # fmt: skip
        format="tlog",
    )


def _gain_text(v: Any) -> str:
    if isinstance(v, list):
        return ",".join(repr(float(x)) for x in v)
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v)


__all__ = ["is_record", "read_record"]
