"""Record layouts shared by the numpy observer (:mod:`.core`) and its compiled twin (:mod:`.kernel`).

Two kinds of layout live here, so that neither twin indexes a record by a bare number:

* **Declared slots** (plain module constants, which numba reads as compile-time globals): the gate counters of
  ``ObserverState.gate`` (``G_*``), the columns of the per-row health record (``H_*``) and of the per-row bias
  record (``BIAS_*``) of :func:`.offline.run_offline`, the per-frame extras vector of the kernel (``X_*``), the
  largest Riccati dimension :data:`NMAX` and the thresholds both twins apply (:data:`MIN_VISION_DT`).  A slice is
  a start constant and a stop constant.
* **Generated records**: ``PARAMS_DTYPE`` has one field per :class:`~relnav.observers.params.ObserverParams`
  field (type from its annotation) plus a few derived constants (prefixed ``_``), and ``STATE_DTYPE`` one field
  per :class:`~relnav.observers.core.ObserverState` field with the per-member shape recorded in that field's
  metadata.  Adding a field to either dataclass adds it to the record, and numba compiles against the record type,
  so its on-disk cache can never run a stale layout (the dtype is part of every compiled signature).

This module imports nothing from :mod:`.core` at import time (``core`` reads its slots from here); the state
record is generated on first use.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ..lie import _SMALL
from .params import ObserverParams

if TYPE_CHECKING:
    from .core import ObserverState

# ------------------------------------------------------------------------------------------ declared slots

#: largest Riccati dimension: (xi, v, theta, b_aB, b_aT, b_psi); the compiled layout stores P in an NMAX x NMAX
#: block
NMAX = 14

#: a bearing standing for less time than this [s] carries no information; it is skipped (its covariance
#: 1/(D dt) would overflow)
MIN_VISION_DT = 1e-9

#: initial per-axis variance of the tilt error in ``P_att`` [rad^2], also its value after a normal is re-acquired
TILT_VAR0 = 0.25

#: slots of ``ObserverState.gate``: outliers rejected (bearing, normal), flipped normals, and the runs of
#: consecutive rejections (bearing, normal) that trigger re-acquisition
G_BEARING_OUTLIER = 0
G_NORMAL_OUTLIER = 1
G_NORMAL_FLIPPED = 2
G_BEARING_RUN = 3
G_NORMAL_RUN = 4
N_GATE = 5

#: columns of the per-row health record (``record_health``): times of the last processed bearing/normal, their
#: NIS, and per recorded row the counts fused, rejected as outliers and rejected as flipped normals
H_T_BEARING = 0
H_T_NORMAL = 1
H_NIS_B = 2
H_NIS_N = 3
H_FUSED_B = 4
H_FUSED_N = 5
H_OUT_B = 6
H_OUT_N = 7
H_FLIP_N = 8
N_HEALTH = 9

#: columns of the per-row bias record (``record_health`` with ``estimate_bias``): the 12 estimates (3 each, in
#: each IMU's frame), their 12 standard deviations in the same order, then ``w_exc`` (9, row-major)
BIAS_GB = 0
BIAS_GT = 3
BIAS_AB = 6
BIAS_AT = 9
BIAS_SD = 12  #: start of the standard deviations (BIAS_SD + BIAS_GB ... BIAS_SD + BIAS_AT)
BIAS_W_EXC = 24
BIAS_W_EXC_STOP = 33
BIAS_RECORD = 33

#: slots of a frame's extras vector (kernel.fuse_vision; NaN where absent): the measured range and its standard
#: deviation [m], the normal's per-axis variance ``tr(normal_cov)/2`` [rad^2], the bearing's covariance (9,
#: row-major) [rad^2]
X_RANGE = 0
X_RANGE_SIGMA = 1
X_NORMAL_VAR = 2
X_BEARING_COV = 3
X_BEARING_COV_STOP = 12
N_EXT = 12

# ------------------------------------------------------------------------------------------ generated records

Array = np.ndarray

_KINDS = {"bool": "?", "int": "i8", "float": "f8", "tuple[float, float, float]": ("f8", (3,))}


def _param_fields() -> list[tuple[Any, ...]]:
    out: list[tuple[Any, ...]] = []
    for f in dataclasses.fields(ObserverParams):
        kind = _KINDS.get(str(f.type))
        if kind is None:  # a new field of a type the layout cannot hold: fail at import, not silently
            raise TypeError(f"ObserverParams.{f.name}: no record type for annotation {f.type!r}")
        out.append((f.name, kind) if isinstance(kind, str) else (f.name, *kind))
    return out


#: derived constants the kernel needs (computed once per parameter set by :func:`pack_params`)
_DERIVED: list[tuple[Any, ...]] = [
    ("_n", "i8"),
    ("_i_bias", "i8"),
    ("_cos_lin", "f8"),
    ("_small", "f8"),
    ("_P0", "f8", (NMAX,)),
]

PARAMS_DTYPE = np.dtype(_param_fields() + _DERIVED, align=True)


def _state_fields() -> list[tuple[Any, ...]]:
    from .core import ObserverState

    out: list[tuple[Any, ...]] = []
    for f in dataclasses.fields(ObserverState):
        shape, kind = f.metadata["shape"], f.metadata["kind"]
        out.append((f.name, kind, shape) if shape else (f.name, kind))
    return out


@functools.cache
def _state_layout() -> tuple[np.dtype, tuple[str, ...]]:
    from .core import ObserverState

    return (np.dtype(_state_fields(), align=True), tuple(f.name for f in dataclasses.fields(ObserverState)))


def __getattr__(name: str) -> Any:
    """``STATE_DTYPE`` and ``STATE_FIELDS``, generated from :class:`.core.ObserverState` on first use."""
    if name == "STATE_DTYPE":
        return _state_layout()[0]
    if name == "STATE_FIELDS":
        return _state_layout()[1]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def pack_params(params: ObserverParams) -> Array:
    """``params`` as a 1-element record array of :data:`PARAMS_DTYPE`."""
    rec = np.zeros(1, PARAMS_DTYPE)
    for f in dataclasses.fields(ObserverParams):
        rec[0][f.name] = getattr(params, f.name)
    rec[0]["_n"] = params.n
    rec[0]["_i_bias"] = params.i_bias
    rec[0]["_cos_lin"] = math.cos(math.radians(params.linearize_deg))
    rec[0]["_small"] = _SMALL
    d = np.zeros(NMAX)
    d[: params.n] = np.diagonal(params.P0)
    rec[0]["_P0"] = d
    return rec


def pack_states(state: "ObserverState", n: int) -> Array:
    """A (possibly batched) :class:`ObserverState` as a flat record array (B,) of :data:`STATE_DTYPE`."""
    batch = state.batch_shape
    B = int(np.prod(batch)) if batch else 1
    rec = np.zeros(B, _state_layout()[0])
    for f in dataclasses.fields(state):
        val = getattr(state, f.name)
        shape = f.metadata["shape"]
        if f.name == "P":
            P = np.zeros((B, NMAX, NMAX))
            P[:, :n, :n] = np.broadcast_to(val, batch + (n, n)).reshape(B, n, n)
            rec["P"] = P
        else:
            rec[f.name] = np.broadcast_to(np.asarray(val), batch + shape).reshape((B,) + shape)
    return rec


def unpack_states(rec: Array, n: int, batch_shape: tuple[int, ...]) -> "ObserverState":
    """Inverse of :func:`pack_states` (scalar time fields are taken from the first member: the batch shares one
    time line)."""
    from .core import ObserverState

    kw: dict[str, Any] = {}
    for f in dataclasses.fields(ObserverState):
        shape = f.metadata["shape"]
        col = rec[f.name]
        if f.name == "P":
            kw["P"] = np.array(col[:, :n, :n]).reshape(batch_shape + (n, n))
        elif f.type in ("float", "bool"):  # shared by the batch (time line, initialisation flags)
            kw[f.name] = float(col[0]) if f.type == "float" else bool(col[0])
        else:
            kw[f.name] = np.array(col).reshape(batch_shape + shape)
    return ObserverState(**kw)


__all__ = [
    "BIAS_AB",
    "BIAS_AT",
    "BIAS_GB",
    "BIAS_GT",
    "BIAS_RECORD",
    "BIAS_SD",
    "BIAS_W_EXC",
    "BIAS_W_EXC_STOP",
    "G_BEARING_OUTLIER",
    "G_BEARING_RUN",
    "G_NORMAL_FLIPPED",
    "G_NORMAL_OUTLIER",
    "G_NORMAL_RUN",
    "H_FLIP_N",
    "H_FUSED_B",
    "H_FUSED_N",
    "H_NIS_B",
    "H_NIS_N",
    "H_OUT_B",
    "H_OUT_N",
    "H_T_BEARING",
    "H_T_NORMAL",
    "MIN_VISION_DT",
    "NMAX",
    "N_EXT",
    "N_GATE",
    "N_HEALTH",
    "PARAMS_DTYPE",
    "STATE_DTYPE",  # noqa: F822 - built on first access by the module __getattr__
    "STATE_FIELDS",  # noqa: F822 - same
    "TILT_VAR0",
    "X_BEARING_COV",
    "X_BEARING_COV_STOP",
    "X_NORMAL_VAR",
    "X_RANGE",
    "X_RANGE_SIGMA",
    "pack_params",
    "pack_states",
    "unpack_states",
]
