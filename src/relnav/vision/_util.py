"""Small shared helpers of :mod:`relnav.vision` (private)."""

from __future__ import annotations

import math
from types import ModuleType
from typing import Any

import numpy as np

try:  # the lead's typed errors; fall back to ValueError if the module is absent
    from relnav.errors import InputError
except ImportError:  # pragma: no cover - only without relnav.errors

    class InputError(ValueError):  # type: ignore[no-redef]
        """Bad argument type or shape."""

        def __init__(self, message: str, *, where: str | None = None, row: int | None = None) -> None:
            super().__init__(message)
            self.where = where
            self.row = row


_CV2: ModuleType | None = None


def cv2() -> ModuleType:
    """Import OpenCV lazily, with a helpful message when the ``[vision]`` extra is missing."""
    global _CV2
    if _CV2 is None:
        try:
            import cv2 as _cv
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError(
                "relnav.vision needs OpenCV: pip install 'relnav[vision]' (opencv-python-headless>=4.8)"
            ) from exc
        if not hasattr(_cv, "aruco") or not hasattr(_cv.aruco, "ArucoDetector"):
            raise ImportError("relnav.vision needs OpenCV >= 4.7 (cv2.aruco.ArucoDetector)")
        _CV2 = _cv
    return _CV2


def as_matrix(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """Return ``value`` as a read-only float64 array of exactly ``shape``; raise InputError otherwise."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be numeric, got {type(value).__name__}", where=name) from exc
    if arr.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {arr.shape}", where=name)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite", where=name)
    arr.setflags(write=False)
    return arr


def as_rotation(value: Any, name: str) -> np.ndarray:
    """Return a 3x3 rotation matrix (checked orthonormal, det +1 to 1e-6)."""
    R = as_matrix(value, (3, 3), name)
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.0:
        raise InputError(f"{name} must be a rotation matrix (orthonormal, det +1)", where=name)
    return R


def unit(v: np.ndarray) -> np.ndarray:
    """``v / |v|`` (no check)."""
    return v / np.linalg.norm(v)


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (rad) between two non-zero 3-vectors, accurate for small angles."""
    a0, a1, a2 = (float(x) for x in a)
    b0, b1, b2 = (float(x) for x in b)
    c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    return math.atan2(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), a0 * b0 + a1 * b1 + a2 * b2)


def relative_pose_at(
    R: np.ndarray, xi: np.ndarray, tau: Any, v: np.ndarray, w_B: np.ndarray, w_T: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Relative pose ``tau`` seconds after ``(R, xi)`` at constant rates (eqs. R_dynamics, dyn_p):
    ``R(tau) = exp(-tau w_T^) R exp(tau w_B^)``, ``xi(tau) = xi + tau (v - w_B x xi)``; ``tau`` a scalar or an
    (N,) array (then (N, 3, 3) and (N, 3)).  The model of :func:`relnav.vision.render`'s motion and of
    :func:`relnav.vision.measure`'s rolling-shutter correction."""
    from ..lie import exp_so3

    t = np.asarray(tau, dtype=np.float64)[..., None]
    return exp_so3(-t * w_T) @ R @ exp_so3(t * w_B), xi + t * (v - np.cross(w_B, xi))
