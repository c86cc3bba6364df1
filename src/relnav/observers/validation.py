"""Input rules shared by the streaming classes, ``run_offline`` and the file readers (one definition each).

Accepted numbers are real numbers: Python ``int``/``float``, numpy integer and floating scalars, ``bool`` is not
a number.  Strings, complex values and ``None`` are rejected (``InputError``), also inside vectors; integers too
large for a double (``10**400``) are an ``InputError``, never an ``OverflowError``.  Checks of single samples are
plain Python on at most a dozen floats (about a microsecond), so validation stays cheap on the streaming hot path.

Every accepted value leaves here as float64 (Python ``float`` or a float64 array), so nothing of another type
reaches the compiled kernel:

* numpy floating values of any width are converted: ``float16``/``float32`` exactly (they are subsets of the
  double), ``longdouble`` rounded to the nearest double (what ``float()`` does); a ``longdouble`` beyond the
  double's range is an InputError ("too large for a double"), never an infinity;
* a masked array with any masked entry is an InputError (a masked value is missing data, not a number); without a
  mask it is its data;
* ``datetime64``/``timedelta64`` (scalars or arrays; numpy counts ``timedelta64`` as an integer), dicts, sets,
  object arrays and anything else that is not a number or a list/tuple/array of numbers are an InputError.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Set
from typing import Any

import numpy as np

from ..errors import InputError

Array = np.ndarray

#: IMU readings beyond these are not physical for a UAV or a platform (a sensor fault or a unit error)
MAX_RATE = 1e3  # rad/s
MAX_SPECIFIC_FORCE = 1e4  # m/s^2
#: a direction must have a length within this of 1 (then it is normalised)
UNIT_TOLERANCE = 0.1
#: positions (an initial ``xi0``, the camera lever arm ``p_BC``) beyond this per axis [m] are not a landing problem
#: (100 km, the largest measured range accepted); far larger ones overflow ``|xi|^2`` in the bearing update
MAX_POSITION = 1e5
#: speeds (an initial ``v0``) beyond this per axis [m/s] are not physical for a UAV or a platform
MAX_SPEED = 1e4

#: numpy scalars that ``numbers.Real`` accepts (or that look like numbers) but are not quantities in our units
_NOT_NUMBERS = (bool, np.bool_, np.timedelta64, np.datetime64)


def real(x: Any, name: str) -> float:
    """A finite real number as a float (InputError otherwise)."""
    if type(x) is float and x - x == 0.0:  # the hot path: a finite float (x - x is NaN for NaN and inf)
        return x
    if isinstance(x, _NOT_NUMBERS) or not isinstance(x, numbers.Real):
        raise InputError(f"expected a real number, got {type(x).__name__} {_short(x)}", where=name)
    try:
        if isinstance(x, np.floating):  # a longdouble beyond the double's range: no RuntimeWarning, checked below
            with np.errstate(over="ignore"):
                v = float(x)
        else:
            v = float(x)
    except OverflowError:
        raise InputError(f"number too large for a double: {_short(x)}", where=name) from None
    except (TypeError, ValueError):
        raise InputError(f"expected a real number, got {type(x).__name__} {_short(x)}", where=name) from None
    if not math.isfinite(v):
        if isinstance(x, np.floating) and np.isfinite(x):  # a longdouble beyond the double's range
            raise InputError(f"number too large for a double: {_short(x)}", where=name)
        raise InputError(f"must be finite, got {v}", where=name)
    return v


def _float64(a: Array, name: str) -> Array:
    """A numpy array of real numbers as float64 (the module's rules: masks, dtypes, longdouble overflow)."""
    if isinstance(a, np.ma.MaskedArray):
        if np.ma.getmaskarray(a).any():
            raise InputError("masked (missing) values are not numbers", where=name)
        a = np.asarray(a.data)
    if a.dtype.kind not in "iuf":  # bool, complex, strings, objects, datetime64, timedelta64
        raise InputError(f"expected real numbers, got dtype {a.dtype}", where=name)
    if a.dtype == np.float64:
        return np.asarray(a)
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.asarray(a, dtype=np.float64)
    if a.dtype.kind == "f" and np.any(np.isinf(out) & np.isfinite(a)):
        raise InputError(f"value too large for a double (dtype {a.dtype})", where=name)
    return out


def vec3(x: Any, name: str) -> tuple[float, float, float]:
    """Three finite real numbers (a list, tuple or array of shape (3,))."""
    tx = type(x)
    if (tx is list or tx is tuple) and len(x) == 3:  # the hot path: three finite floats, plain Python
        a, b, c = x
        if (
            type(a) is float
            and type(b) is float
            and type(c) is float
            and a - a == 0.0
            and b - b == 0.0
            and c - c == 0.0
        ):
            return a, b, c
    if isinstance(x, np.ndarray):
        if x.shape != (3,):
            raise InputError(f"expected shape (3,), got {x.shape}", where=name)
        a, b, c = _float64(x, name).tolist()  # Python floats: a longdouble never reaches the kernel
        if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
            raise InputError(f"non-finite value {[a, b, c]}", where=name)
        return a, b, c
    if isinstance(x, (list, tuple)):
        if len(x) != 3:
            raise InputError(f"expected 3 numbers, got {len(x)}", where=name)
        return real(x[0], name), real(x[1], name), real(x[2], name)
    if x is None or isinstance(x, (str, bytes, bytearray, Mapping, Set)) or not hasattr(x, "__len__"):
        raise InputError(f"expected 3 numbers, got {type(x).__name__} {_short(x)}", where=name)
    try:  # another array-like (a deque, a range, a buffer): as numpy reads it
        arr = np.asarray(x)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"expected 3 numbers, got {type(x).__name__} {_short(x)}", where=name) from None
    if arr.dtype.kind == "O":
        raise InputError(f"expected 3 numbers, got {type(x).__name__} {_short(x)}", where=name)
    return vec3(arr, name)


def imu_vec(x: Any, name: str, bound: float) -> tuple[float, float, float]:
    """An IMU reading: three finite numbers, each within +-bound."""
    a, b, c = vec3(x, name)
    if abs(a) > bound or abs(b) > bound or abs(c) > bound:
        raise InputError(f"value {[a, b, c]} beyond the plausible +-{bound:g}", where=name)
    return a, b, c


def imu_sample(omega: Any, a: Any, names: tuple[str, str]) -> tuple[float, ...]:
    """An IMU sample (rate, specific force) as six floats, each within its plausible bound: :func:`imu_vec` on
    both, with a hot path for lists or tuples of Python floats (a NaN or infinity fails the bound test and takes
    the general path, which names it)."""
    to, ta = type(omega), type(a)
    if (to is list or to is tuple) and (ta is list or ta is tuple) and len(omega) == 3 and len(a) == 3:
        w0, w1, w2 = omega
        a0, a1, a2 = a
        if (
            type(w0) is float
            and type(w1) is float
            and type(w2) is float
            and type(a0) is float
            and type(a1) is float
            and type(a2) is float
            and -MAX_RATE <= w0 <= MAX_RATE
            and -MAX_RATE <= w1 <= MAX_RATE
            and -MAX_RATE <= w2 <= MAX_RATE
            and -MAX_SPECIFIC_FORCE <= a0 <= MAX_SPECIFIC_FORCE
            and -MAX_SPECIFIC_FORCE <= a1 <= MAX_SPECIFIC_FORCE
            and -MAX_SPECIFIC_FORCE <= a2 <= MAX_SPECIFIC_FORCE
        ):
            return w0, w1, w2, a0, a1, a2
    return imu_vec(omega, names[0], MAX_RATE) + imu_vec(a, names[1], MAX_SPECIFIC_FORCE)


def unit_vector(x: Any, name: str) -> tuple[float, float, float]:
    """A direction: three finite numbers with length within :data:`UNIT_TOLERANCE` of 1, normalised."""
    a, b, c = vec3(x, name)
    n = math.sqrt(a * a + b * b + c * c)
    if n == 0.0:
        raise InputError("zero-length direction", where=name)
    if abs(n - 1.0) > UNIT_TOLERANCE:
        raise InputError(f"direction has length {n:.3g}, not within {UNIT_TOLERANCE:g} of 1", where=name)
    return a / n, b / n, c / n


def unit_rows(x: Array, name: str) -> tuple[Array, Array]:
    """Rows of directions (N, ..., 3) with NaN meaning 'no measurement': the normalised rows (NaN kept) and the
    (N, ...) mask of present ones; a present row whose length is not within :data:`UNIT_TOLERANCE` of 1, or an
    infinite value, is an InputError naming the row."""
    if np.any(np.isinf(x)):
        raise InputError("infinite value", where=name)
    with np.errstate(over="ignore"):
        nrm = np.linalg.norm(x, axis=-1, keepdims=True)
    ok = ~np.any(np.isnan(x), axis=-1, keepdims=True)  # a row without NaN is a measurement: never silently absent
    bad = ok & ~(np.abs(nrm - 1.0) <= UNIT_TOLERANCE)  # also a length that overflows (1e308 entries)
    if np.any(bad):
        i = int(np.nonzero(bad.reshape(len(x), -1).any(axis=1))[0][0])
        raise InputError(
            f"sample {i} has length {float(nrm.reshape(len(x), -1)[i].max()):.3g}, not within {UNIT_TOLERANCE:g} of 1",
            where=name,
        )
    return np.where(ok, x / np.where(ok, nrm, 1.0), np.nan), ok[..., 0]


def real_array(x: Any, name: str) -> Array:
    """An array of real numbers as float64 (the module's rules: strings, complex, objects, masked values, dates,
    dicts and sets are an InputError)."""
    if x is None or isinstance(x, (str, bytes, bytearray, Mapping, Set)):
        raise InputError(f"expected an array of numbers, got {type(x).__name__}", where=name)
    if isinstance(x, np.ndarray):
        return _float64(x, name)
    try:
        a = np.asarray(x)
    except (TypeError, ValueError, OverflowError):
        raise InputError("expected an array of numbers", where=name) from None
    if a.dtype.kind == "O":  # a nested list numpy could not type: each element by the scalar rule (10**400, None)
        flat = [real(v, name) for v in a.ravel().tolist()]
        a = np.array(flat, dtype=np.float64).reshape(a.shape)
    return _float64(a, name)


def _short(x: Any) -> str:
    r = repr(x)
    return r if len(r) <= 40 else r[:37] + "..."


__all__ = [
    "MAX_POSITION",
    "MAX_RATE",
    "MAX_SPEED",
    "MAX_SPECIFIC_FORCE",
    "UNIT_TOLERANCE",
    "imu_vec",
    "real",
    "real_array",
    "unit_rows",
    "unit_vector",
    "vec3",
]
