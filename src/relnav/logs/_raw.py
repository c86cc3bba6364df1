"""Raw streams as the format readers return them (log axes, log clock, seconds), and shared helpers."""

from __future__ import annotations

import importlib
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError

Array = np.ndarray

EXTRAS = {"rosbags": "ros", "pyulog": "px4", "pymavlink": "ardupilot", "mcap": "mcap"}


class LogWarning(UserWarning):
    """A log was read with a caveat (truncated file, dropped samples, synthetic target IMU...)."""


def require(module: str, what: str) -> Any:
    """Import an optional dependency or raise InputError naming the extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError:
        extra = EXTRAS.get(module.split(".")[0], module)
        raise InputError(
            f"reading {what} needs {module.split('.')[0]}: pip install 'relnav[{extra}]'", where=what
        ) from None


def warn(notes: list[str], msg: str) -> None:
    """Record a one-line note and emit it as a :class:`LogWarning`."""
    notes.append(msg)
    warnings.warn(msg, LogWarning, stacklevel=3)


@dataclass(frozen=True)
class ImuRaw:
    """IMU samples in the log's own axes: times ``t`` [s] on the log's clock, ``omega`` [rad/s], ``acc``
    [m/s^2] (N, 3); ``name`` is the stream for messages."""

    t: Array
    omega: Array
    acc: Array
    name: str


@dataclass(frozen=True)
class Records:
    """Samples of a non-IMU stream: ``t`` (header stamps / sample times [s]), ``t_arrival`` (log/receive
    times [s], NaN: unknown) and named per-sample fields (arrays or lists for images)."""

    t: Array
    t_arrival: Array
    fields: dict[str, Any] = field(default_factory=dict)
    name: str = ""
    msgtype: str = ""


def check_imu(raw: ImuRaw, notes: list[str]) -> ImuRaw:
    """Sorted, duplicate-free, finite samples (dropping the others with a note); InputError when empty."""
    t, w, a = np.asarray(raw.t, float), np.asarray(raw.omega, float), np.asarray(raw.acc, float)
    if len(t) == 0:
        raise InputError("no samples", where=raw.name)
    ok = np.isfinite(t) & np.all(np.isfinite(w), axis=1) & np.all(np.isfinite(a), axis=1)
    if not ok.all():
        warn(notes, f"{raw.name}: {int((~ok).sum())} samples with non-finite values dropped")
        t, w, a = t[ok], w[ok], a[ok]
    if len(t) and np.any(np.diff(t) <= 0):
        order = np.argsort(t, kind="stable")
        t, w, a = t[order], w[order], a[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        n_dup, n_ooo = int((~keep).sum()), int(np.sum(np.diff(order) < 0))
        what = ([f"{n_ooo} samples out of time order sorted"] if n_ooo else []) + (
            [f"{n_dup} samples repeating a time stamp dropped"] if n_dup else []
        )
        warn(notes, f"{raw.name}: {', '.join(what)}")
        t, w, a = t[keep], w[keep], a[keep]
    if len(t) == 0:
        raise InputError("no valid samples", where=raw.name)
    return ImuRaw(t, w, a, raw.name)
