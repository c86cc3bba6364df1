"""Render the pad as the camera sees it: real marker bitmaps on a white plate, blur and pixel noise.

Each layer (the plate, then every marker bitmap from :func:`cv2.aruco.generateImageMarker`) is mapped
to the image by the plane-to-image homography ``K [r1 r2 t]`` (:func:`cv2.warpPerspective`), on an
image ``supersample`` times larger that is then area-averaged to the camera resolution (anti-aliasing,
unbiased corner positions). With lens distortion, or when part of a layer lies behind the camera, the
same homography is applied per pixel by :func:`cv2.remap` from the undistorted rays of the pixels.
Bitmaps are sized to the marker's projected size, so they are neither aliased nor blurry.
"""

from __future__ import annotations

import numpy as np

from ._util import InputError, cv2
from .camera import Camera
from .pad import Pad
from .synth import pad_in_camera

__all__ = ["render"]

_RAY_CACHE: dict[tuple, np.ndarray] = {}


def _hi_K(K: np.ndarray, s: int) -> np.ndarray:
    # hi-res pixel centre U of low-res pixel coordinate u: U = s (u + 0.5) - 0.5
    S = np.array([[s, 0.0, (s - 1) / 2.0], [0.0, s, (s - 1) / 2.0], [0.0, 0.0, 1.0]])
    return S @ K


def _pixel_rays(cam: Camera, s: int) -> np.ndarray:
    """Undistorted normalised coordinates (H, W, 2) of the hi-res pixel centres (cached)."""
    key = (cam.K.tobytes(), None if cam.distortion is None else cam.distortion.tobytes(), cam.size, s)
    if key not in _RAY_CACHE:
        w, h = cam.size
        U, V = np.meshgrid(np.arange(w * s, dtype=np.float64), np.arange(h * s, dtype=np.float64))
        u = (U + 0.5) / s - 0.5
        v = (V + 0.5) / s - 0.5
        xy = cam.normalize(np.column_stack([u.ravel(), v.ravel()]))
        if len(_RAY_CACHE) > 4:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = xy.reshape(h * s, w * s, 2)
    return _RAY_CACHE[key]


def _layers(cam: Camera, pad: Pad, G: np.ndarray, K_hi: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(source image float32, homography source-pixel -> T-plane) for the plate and every marker."""
    cv = cv2()

    def projected_size(x0: float, y0: float, x1: float, y1: float) -> float:
        c = np.array([[x0, y0, 1], [x1, y0, 1], [x1, y1, 1], [x0, y1, 1]], dtype=np.float64)
        p = c @ G.T
        if np.any(p[:, 2] <= 1e-9):
            return 4096.0
        uv = (p @ K_hi.T)[:, :2] / p[:, 2:3]
        return float(np.max(np.linalg.norm(uv - np.roll(uv, 1, axis=0), axis=1)))

    def src_to_T(x0: float, y0: float, sx: float, sy: float) -> np.ndarray:
        # source pixel centre (a, b) -> T (x0 + (a + 0.5) sx, y0 + (b + 0.5) sy)
        return np.array([[sx, 0.0, x0 + 0.5 * sx], [0.0, sy, y0 + 0.5 * sy], [0.0, 0.0, 1.0]])

    out = []
    x0, y0, x1, y1 = pad.plate
    L = int(np.clip(projected_size(x0, y0, x1, y1), 16, 2048))
    out.append((np.full((L, L), 255.0, np.float32), src_to_T(x0, y0, (x1 - x0) / L, (y1 - y0) / L)))
    if pad.is_marker_pad:
        d = cv.aruco.getPredefinedDictionary(getattr(cv.aruco, pad.dictionary))
        cells = int(d.markerSize) + 2
        size = float(pad.marker_size)
        for m in pad.marker_ids:
            c = pad.marker_corners_T(m)
            mx0, my0 = float(c[0, 0]), float(c[0, 1])
            Lm = projected_size(mx0, my0, mx0 + size, my0 + size)
            cell = int(np.clip(np.ceil(Lm / cells), 1, 64))
            bmp = cv.aruco.generateImageMarker(d, int(m), cells * cell, borderBits=1).astype(np.float32)
            out.append((bmp, src_to_T(mx0, my0, size / (cells * cell), size / (cells * cell))))
    return out


def render(
    cam: Camera,
    pad: Pad,
    R: np.ndarray,
    xi: np.ndarray,
    *,
    blur_sigma: float = 0.0,
    noise_std: float = 0.0,
    rng: np.random.Generator | None = None,
    background: float = 128,
    supersample: int = 2,
) -> np.ndarray:
    """Grey image (h, w) uint8 of ``pad`` seen by ``cam`` at relative pose ``(R, xi)``.

    The plate is white (255), the markers are drawn on its ``-z`` face (seen from the back, the plate
    is blank). Pixel centres are at integer coordinates, as in :func:`relnav.vision.project`.

    Parameters
    ----------
    blur_sigma:
        Standard deviation (px) of a Gaussian blur (optics / motion), applied at camera resolution.
    noise_std:
        Standard deviation of additive Gaussian pixel noise (grey levels); needs ``rng``.
    rng:
        Seeded :class:`numpy.random.Generator` (required when ``noise_std > 0``).
    background:
        Grey level outside the plate.
    supersample:
        Rendering oversampling factor (integer >= 1).
    """
    if not isinstance(cam, Camera) or not isinstance(pad, Pad):
        raise InputError("render(cam: Camera, pad: Pad, R, xi, ...)")
    if blur_sigma < 0 or noise_std < 0 or not (0 <= background <= 255):
        raise InputError("blur_sigma, noise_std must be >= 0 and background in [0, 255]")
    if noise_std > 0 and rng is None:
        raise InputError("pass a seeded numpy Generator as rng when noise_std > 0", where="rng")
    if int(supersample) != supersample or supersample < 1:
        raise InputError("supersample must be an integer >= 1", where="supersample")
    cv = cv2()
    s = int(supersample)
    w, h = cam.size
    R_CT, t = pad_in_camera(cam, R, xi)
    G = np.column_stack([R_CT[:, 0], R_CT[:, 1], t])  # T-plane (x, y, 1) -> camera frame
    K_hi = _hi_K(cam.K, s)
    canvas = np.full((h * s, w * s), float(background), np.float32)
    rays = None
    layers = _layers(cam, pad, G, K_hi)
    if (-R_CT.T @ t)[2] >= 0:  # camera on the +z (back) side: a blank plate, no markers
        layers = layers[:1]
    for src, A in layers:
        hs, ws = src.shape
        corners = np.array([[-0.5, -0.5, 1], [ws - 0.5, -0.5, 1], [ws - 0.5, hs - 0.5, 1], [-0.5, hs - 0.5, 1]])
        depth = (corners @ A.T) @ G.T
        ones = np.ones_like(src)
        if cam.distortion is None and np.all(depth[:, 2] > 1e-6):
            H = K_hi @ G @ A
            warped = cv.warpPerspective(src, H, (w * s, h * s), flags=cv.INTER_LINEAR,
                                        borderMode=cv.BORDER_CONSTANT, borderValue=0)
            mask = cv.warpPerspective(ones, H, (w * s, h * s), flags=cv.INTER_LINEAR,
                                      borderMode=cv.BORDER_CONSTANT, borderValue=0)
        else:
            if rays is None:
                rays = _pixel_rays(cam, s)
            Hinv = np.linalg.inv(G @ A)  # camera ray (x, y, 1) -> source pixel, homogeneous
            q = rays[..., 0:1] * Hinv[:, 0] + rays[..., 1:2] * Hinv[:, 1] + Hinv[:, 2]
            ok = q[..., 2] > 1e-12  # the ray meets the plane in front of the camera
            with np.errstate(divide="ignore", invalid="ignore"):
                mx = np.where(ok, q[..., 0] / q[..., 2], -10.0).astype(np.float32)
                my = np.where(ok, q[..., 1] / q[..., 2], -10.0).astype(np.float32)
            mx[~np.isfinite(mx)] = -10.0
            my[~np.isfinite(my)] = -10.0
            warped = cv.remap(src, mx, my, cv.INTER_LINEAR, borderMode=cv.BORDER_CONSTANT, borderValue=0)
            mask = cv.remap(ones, mx, my, cv.INTER_LINEAR, borderMode=cv.BORDER_CONSTANT, borderValue=0)
        canvas = canvas * (1.0 - mask) + warped
    img = cv.resize(canvas, (w, h), interpolation=cv.INTER_AREA) if s > 1 else canvas
    if blur_sigma > 0:
        img = cv.GaussianBlur(img, (0, 0), float(blur_sigma))
    if noise_std > 0:
        img = img + rng.normal(0.0, noise_std, size=img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
