"""Synthetic measurements: project a pad at a known pose, or render -> detect -> measure."""

from __future__ import annotations

from typing import Any

import numpy as np

from ._util import InputError, as_matrix, as_rotation
from .camera import Camera
from .detect import detect
from .measure import CameraMotion, MeasureConfig, VisionMeasurement, measure
from .pad import Pad
from .render import render

__all__ = ["project", "pad_in_camera", "true_bearing_normal", "vision_from_pose"]


def pad_in_camera(cam: Camera, R: np.ndarray, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose of the pad in the camera, ``(R_CT, t_C)`` with ``X_C = R_CT X_T + t_C``.

    From ``X_C = R_BC^T (R^T X_T - xi - p_BC)``: ``R_CT = R_BC^T R^T``, ``t_C = -R_BC^T (xi + p_BC)``.
    """
    if not isinstance(cam, Camera):
        raise InputError("pad_in_camera(cam: Camera, R, xi)", where="cam")
    return cam.pad_pose(R, xi)


def true_bearing_normal(cam: Camera, R: np.ndarray, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth ``(bearing, normal)`` in B: ``(xi + p_BC)/|xi + p_BC|`` and ``R^T e3``."""
    R = as_rotation(R, "R")
    xi = as_matrix(xi, (3,), "xi")
    c = xi + cam.p_BC
    return c / np.linalg.norm(c), R.T[:, 2].copy()


def project(cam: Camera, pad: Pad, R: np.ndarray, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of all pad landmarks seen at relative pose ``(R, xi)``.

    Returns ``uv`` (N, 2) in the order of ``pad.points_T`` (NaN for points behind the camera) and
    ``visible`` (N,), True for points in front of the camera and inside the image.
    """
    if not isinstance(cam, Camera) or not isinstance(pad, Pad):
        raise InputError("project(cam: Camera, pad: Pad, R, xi)")
    R_CT, t = pad_in_camera(cam, R, xi)
    X_C = pad.points_T @ R_CT.T + t
    uv, front = cam.project_camera_points(X_C)
    return uv, front & cam.in_image(uv)


def vision_from_pose(
    cam: Camera,
    pad: Pad,
    R: np.ndarray,
    xi: np.ndarray,
    rng: np.random.Generator | None = None,
    pixel_noise: float = 0.0,
    image: bool = False,
    *,
    normal_prior: np.ndarray | None = None,
    normal_prior_sigma: float | None = None,
    config: MeasureConfig | None = None,
    blur_sigma: float = 0.8,
    image_noise: float = 2.0,
    backend: str = "opencv",
    render_options: dict[str, Any] | None = None,
    motion: CameraMotion | None = None,
) -> VisionMeasurement:
    """A vision measurement at relative pose ``(R, xi)``, for the simulator.

    * ``image=False``: project the landmarks, keep the visible ones, add i.i.d. Gaussian noise of
      standard deviation ``pixel_noise`` (px) to each coordinate and call :func:`measure`.
    * ``image=True``: :func:`relnav.vision.render.render` (Gaussian blur ``blur_sigma`` px, image noise
      ``image_noise`` grey levels) -> :func:`relnav.vision.detect.detect` (``backend``) -> (plus
      ``pixel_noise`` on the detected corners, if > 0) -> :func:`measure`. Needs a marker pad
      (:meth:`Pad.aruco_grid`). The range at which bearing and normal appear then follows from the pixels.

    ``render_options`` go to :func:`relnav.vision.render` (motion: ``v``, ``omega_B``, ``omega_T``,
    ``exposure``, ``line_time``; lighting: ``shot_noise``, ``gradient``, ``vignetting``).
    ``normal_prior`` (the observer's predicted normal, body frame), ``normal_prior_sigma``, ``config`` and
    ``motion`` (the motion as known on board, for the rolling-shutter correction) go to :func:`measure`.
    ``rng`` (a seeded :class:`numpy.random.Generator`) is required whenever noise is requested.
    """
    if pixel_noise < 0 or image_noise < 0 or blur_sigma < 0:
        raise InputError("pixel_noise, image_noise and blur_sigma must be >= 0")
    if rng is None and (pixel_noise > 0 or (image and image_noise > 0)):
        raise InputError("pass a seeded numpy Generator as rng when noise is requested", where="rng")
    if image:
        img = render(cam, pad, R, xi, blur_sigma=blur_sigma, noise_std=image_noise, rng=rng, **(render_options or {}))
        pts, ids = detect(img, pad, backend=backend)
    else:
        uv, vis = project(cam, pad, R, xi)
        pts, ids = uv[vis], np.asarray(pad.ids)[vis]
    if pixel_noise > 0 and len(pts):
        pts = pts + rng.normal(0.0, pixel_noise, size=pts.shape)
    return measure(
        cam, pad, pts, ids, normal_prior, normal_prior_sigma=normal_prior_sigma, config=config, motion=motion
    )
