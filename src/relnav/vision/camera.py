"""Pinhole camera with OpenCV (radial-tangential / rational) or equidistant fisheye distortion, mounted on
the UAV body.

Frames (fixed by the project): ``C`` is the OpenCV camera frame (x right, y down, z along the optical
axis), ``B`` the UAV body. ``R_BC`` maps camera vectors to the body (``v_B = R_BC v_C``) and ``p_BC`` is
the camera centre in ``B``. Pixel coordinates follow OpenCV: the centre of pixel ``(row i, column j)`` is
at ``(u, v) = (j, i)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._util import InputError, as_matrix, as_rotation, cv2

__all__ = ["Camera"]

_DIST_LENGTHS = (4, 5, 8, 12, 14)
MODELS = ("pinhole", "fisheye")


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated camera and its mounting on the body.

    Parameters
    ----------
    K:
        3x3 intrinsic matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
    distortion:
        ``model="pinhole"``: OpenCV distortion coefficients (4, 5, 8, 12 or 14 values:
        ``k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]]``, i.e. radial-tangential "plumb bob" and its
        extensions) or ``None`` for an ideal pinhole. ``model="fisheye"``: the four coefficients
        ``k1..k4`` of the equidistant model (:mod:`cv2.fisheye`, Kalibr's ``equidistant``), ``None`` = all zero.
    R_BC:
        Rotation camera -> body (``v_B = R_BC v_C``). The default identity is a camera looking along the
        body z axis (down, for a body frame with z down).
    p_BC:
        Camera centre in the body frame (m).
    size:
        Image size ``(width, height)`` in pixels.
    model:
        ``"pinhole"`` (default) or ``"fisheye"`` (equidistant projection ``r = f theta (1 + k1 theta^2 + ...)``).

    :meth:`from_file` reads ROS ``camera_info`` YAML, OpenCV ``FileStorage`` YAML/XML and Kalibr camchain
    YAML files.
    """

    K: np.ndarray
    distortion: np.ndarray | None = None
    R_BC: np.ndarray = field(default_factory=lambda: np.eye(3))
    p_BC: np.ndarray = field(default_factory=lambda: np.zeros(3))
    size: tuple[int, int] = (640, 480)
    model: str = "pinhole"

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise InputError(f"model must be one of {MODELS}, got {self.model!r}", where="model")
        K = as_matrix(self.K, (3, 3), "K")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise InputError("K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0", where="K")
        object.__setattr__(self, "K", K)
        if self.distortion is not None:
            try:
                d = np.array(self.distortion, dtype=np.float64).ravel()
            except (TypeError, ValueError) as exc:
                raise InputError("distortion must be numeric", where="distortion") from exc
            lengths = (4,) if self.model == "fisheye" else _DIST_LENGTHS
            if d.size not in lengths or not np.all(np.isfinite(d)):
                raise InputError(
                    f"{self.model} distortion must hold {lengths} finite coefficients, got {d.size}", where="distortion"
                )
            d.setflags(write=False)
            object.__setattr__(self, "distortion", None if not np.any(d) else d)
        if self.model == "fisheye" and self.distortion is None:
            z = np.zeros(4)
            z.setflags(write=False)
            object.__setattr__(self, "distortion", z)  # the equidistant model is not the pinhole one
        object.__setattr__(self, "R_BC", as_rotation(self.R_BC, "R_BC"))
        object.__setattr__(self, "p_BC", as_matrix(self.p_BC, (3,), "p_BC"))
        try:
            w, h = (int(s) for s in self.size)
        except (TypeError, ValueError) as exc:
            raise InputError("size must be (width, height)", where="size") from exc
        if w <= 0 or h <= 0 or (w, h) != tuple(self.size):
            raise InputError("size must be two positive integers (width, height)", where="size")
        object.__setattr__(self, "size", (w, h))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def default(cls, *, f: float = 550.0, size: tuple[int, int] = (640, 480), **kw: Any) -> "Camera":
        """A 640x480 pinhole with ``fx = fy = f`` (default 550 px, ~60 deg horizontal field of view)
        and the principal point at the image centre; ``kw`` are passed on (``distortion``, ``R_BC``, ``p_BC``)."""
        w, h = size
        K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(K, size=size, **kw)

    @classmethod
    def from_file(cls, path: str | Any, *, camera: str | int | None = None, **kw: Any) -> "Camera":
        """Read a calibration file: ROS ``camera_info`` YAML, OpenCV ``FileStorage`` YAML/XML (as written
        by OpenCV's calibration tools), a camodocal / VINS-Mono / VINS-Fusion camera file or configuration
        (``PINHOLE``, ``KANNALA_BRANDT``) or a Kalibr camchain YAML (pinhole-radtan / -equidistant / -none).

        ``camera`` picks the camera of a multi-camera camchain (``"cam1"`` or ``1``; default the first).
        With a camchain's ``T_cam_imu`` the mounting is ``R_BC = R_cam_imu^T``, ``p_BC = -R_cam_imu^T
        t_cam_imu`` (the IMU frame is the body frame B); with VINS' ``body_T_cam0`` or ``extrinsicRotation`` /
        ``extrinsicTranslation`` (camera -> IMU) they are ``R_BC``, ``p_BC`` as written. ``kw`` (``R_BC``, ``p_BC``...) override what the
        file gives. Unreadable files, unknown formats or models and inconsistent values raise
        :class:`relnav.errors.ConfigError` naming the file and the field.
        """
        from ._calib import read_calibration

        fields = read_calibration(path, camera=camera)
        fields.update(kw)
        return cls(**fields)

    # ------------------------------------------------------------------ properties
    @property
    def width(self) -> int:
        """Image width in pixels."""
        return self.size[0]

    @property
    def height(self) -> int:
        """Image height in pixels."""
        return self.size[1]

    @property
    def focal_px(self) -> float:
        """Mean focal length ``(fx + fy) / 2`` in pixels (used to convert angles to pixels)."""
        return 0.5 * float(self.K[0, 0] + self.K[1, 1])

    def _dist_arg(self) -> np.ndarray:
        return np.zeros(5) if self.distortion is None else np.asarray(self.distortion)

    # ------------------------------------------------------------------ geometry
    def normalize(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> undistorted normalised coordinates (N, 2) (``x = X_C/Z_C``, ``y = Y_C/Z_C``).

        Without distortion this is ``K^-1``; with distortion it is :func:`cv2.undistortPoints` run to
        convergence (up to 100 iterations, 1e-15), not OpenCV's default five iterations. Non-finite rows
        stay NaN.
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        out = np.full(uv.shape, np.nan)
        ok = np.all(np.isfinite(uv), axis=1)
        if not np.any(ok):
            return out
        if self.distortion is None:
            fx, s, cx = self.K[0]
            fy, cy = self.K[1, 1], self.K[1, 2]
            y = (uv[ok, 1] - cy) / fy
            x = (uv[ok, 0] - cx - s * y) / fx
            out[ok] = np.column_stack([x, y])
            return out
        cv = cv2()
        crit = (cv.TERM_CRITERIA_COUNT | cv.TERM_CRITERIA_EPS, 100, 1e-15)
        if self.model == "fisheye":
            und = cv.fisheye.undistortPoints(uv[ok].reshape(-1, 1, 2), self.K, self._dist_arg(), criteria=crit)
        else:
            und = cv.undistortPoints(uv[ok].reshape(-1, 1, 2), self.K, self._dist_arg(), None, None, criteria=crit)
        out[ok] = und.reshape(-1, 2)
        return out

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> unit viewing rays in the camera frame (N, 3)."""
        xy = self.normalize(uv)
        d = np.column_stack([xy, np.ones(len(xy))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def project_camera_points(self, X_C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (N, 3) -> pixels (N, 2) and a mask of points in front (``Z_C > 0``).

        Points behind the camera get NaN pixels. Distortion is applied with :func:`cv2.projectPoints`.
        """
        uv, front, _ = self.project_jacobian(X_C, jacobian=False)
        return uv, front

    def project_jacobian(
        self, X_C: np.ndarray, *, jacobian: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Pixels (N, 2), the in-front mask and the Jacobians ``d uv / d X_C`` (N, 2, 3) (NaN behind the
        camera; None if ``jacobian`` is False). Distortion included (from :func:`cv2.projectPoints` /
        :func:`cv2.fisheye.projectPoints`, whose Jacobian w.r.t. a translation is exactly ``d uv / d X_C``)."""
        X_C = np.asarray(X_C, dtype=np.float64).reshape(-1, 3)
        front = X_C[:, 2] > 1e-9
        uv = np.full((len(X_C), 2), np.nan)
        J = np.full((len(X_C), 2, 3), np.nan) if jacobian else None
        if np.any(front):
            Xf = X_C[front]
            if self.distortion is None:
                iz = 1.0 / Xf[:, 2]
                x, y = Xf[:, 0] * iz, Xf[:, 1] * iz
                fx, s, cx = self.K[0]
                fy, cy = self.K[1, 1], self.K[1, 2]
                uv[front, 0] = fx * x + s * y + cx
                uv[front, 1] = fy * y + cy
                if J is not None:
                    Jf = np.zeros((len(Xf), 2, 3))
                    Jf[:, 0, 0] = fx * iz
                    Jf[:, 0, 1] = s * iz
                    Jf[:, 0, 2] = -(fx * x + s * y) * iz
                    Jf[:, 1, 1] = fy * iz
                    Jf[:, 1, 2] = -fy * y * iz
                    J[front] = Jf
            else:
                cv = cv2()
                obj = Xf.reshape(-1, 1, 3)
                if self.model == "fisheye":
                    pts, jac = cv.fisheye.projectPoints(
                        obj, np.zeros((3, 1)), np.zeros((3, 1)), self.K, self._dist_arg()
                    )
                    cols = slice(11, 14)  # f(2) c(2) k(4) om(3) T(3) alpha(1)
                else:
                    pts, jac = cv.projectPoints(obj, np.zeros(3), np.zeros(3), self.K, self._dist_arg())
                    cols = slice(3, 6)  # rvec(3) tvec(3) f(2) c(2) dist
                uv[front] = pts.reshape(-1, 2)
                if J is not None:
                    J[front] = np.asarray(jac, dtype=np.float64)[:, cols].reshape(-1, 2, 3)
        return uv, front, J

    def pad_pose(self, R: np.ndarray, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pose of the pad in the camera, ``(R_CT, t_C)`` with ``X_C = R_CT X_T + t_C``.

        From ``X_C = R_BC^T (R^T X_T - xi - p_BC)``: ``R_CT = R_BC^T R^T``, ``t_C = -R_BC^T (xi + p_BC)``.
        """
        R = as_rotation(R, "R")
        xi = as_matrix(xi, (3,), "xi")
        return self.R_BC.T @ R.T, -self.R_BC.T @ (xi + self.p_BC)

    def in_image(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Mask of pixels inside the image (pixel centres from 0 to size-1, edges at -0.5, size-0.5)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        w, h = self.size
        with np.errstate(invalid="ignore"):
            return (
                np.isfinite(uv).all(axis=1)
                & (uv[:, 0] >= -0.5 + margin)
                & (uv[:, 0] <= w - 0.5 - margin)
                & (uv[:, 1] >= -0.5 + margin)
                & (uv[:, 1] <= h - 0.5 - margin)
            )
