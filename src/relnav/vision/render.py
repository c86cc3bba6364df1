"""Render the pad as the camera sees it: real marker bitmaps on a white plate, blur and pixel noise.

Each layer (the plate, then every marker bitmap from :func:`cv2.aruco.generateImageMarker`) is mapped
to the image by the plane-to-image homography ``K [r1 r2 t]`` (:func:`cv2.warpPerspective`), on an
image ``supersample`` times larger that is then area-averaged to the camera resolution (anti-aliasing,
unbiased corner positions). With lens distortion, or when part of a layer lies behind the camera, the
same homography is applied per pixel by :func:`cv2.remap` from the undistorted rays of the pixels.
Bitmaps are sized to the marker's projected size, so they are neither aliased nor blurry. Only the window
that holds the plate's part inside the view frustum is drawn (:func:`_window`, :func:`_clip_to_view`); outside
it every pixel is the background, so the images are those of the whole frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._util import InputError, cv2, relative_pose_at
from .camera import Camera
from .pad import Pad

__all__ = ["render"]

_RAY_CACHE: dict[tuple, np.ndarray] = {}
#: ArUco bitmaps (float32, read-only) by (dictionary, marker id, side in pixels): the same every frame
_MARKER_CACHE: dict[tuple[str, int, int], np.ndarray] = {}


_ONES_CACHE: dict[tuple[int, ...], np.ndarray] = {}


def _ones(shape: tuple[int, ...]) -> np.ndarray:
    """A read-only float32 array of ones (a bitmap's coverage), shared between frames."""
    a = _ONES_CACHE.get(shape)
    if a is None:
        if len(_ONES_CACHE) > 512:
            _ONES_CACHE.clear()
        a = np.ones(shape, np.float32)
        a.setflags(write=False)
        _ONES_CACHE[shape] = a
    return a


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
        # larger markers first: a marker nested in a white cell of a larger one is drawn over it
        for size, m in sorted(zip(pad.marker_sizes, pad.marker_ids), key=lambda p: -p[0]):
            c = pad.marker_corners_T(m)
            mx0, my0 = float(c[0, 0]), float(c[0, 1])
            Lm = projected_size(mx0, my0, mx0 + size, my0 + size)
            cell = int(np.clip(np.ceil(Lm / cells), 1, 64))
            key = (str(pad.dictionary), int(m), cells * cell)
            bmp = _MARKER_CACHE.get(key)
            if bmp is None:
                bmp = cv.aruco.generateImageMarker(d, int(m), cells * cell, borderBits=1).astype(np.float32)
                bmp.setflags(write=False)
                if len(_MARKER_CACHE) > 512:
                    _MARKER_CACHE.clear()
                _MARKER_CACHE[key] = bmp
            out.append((bmp, src_to_T(mx0, my0, size / (cells * cell), size / (cells * cell))))
    return out


def _vec3(value: object, name: str) -> np.ndarray:
    from ._util import as_matrix

    return np.zeros(3) if value is None else np.asarray(as_matrix(value, (3,), name))


def _draw(
    cam: Camera,
    pad: Pad,
    R: np.ndarray,
    xi: np.ndarray,
    s: int,
    background: float,
    rows: tuple[int, int],
    layers: list[tuple[np.ndarray, np.ndarray]] | None = None,
    cols: tuple[int, int] | None = None,
) -> np.ndarray:
    """Hi-res canvas (float32) of the image rows ``rows[0] .. rows[1]-1`` and columns ``cols`` (default all;
    camera resolution) at one pose (``layers``: the bitmaps, when already made for a nearby pose)."""
    cv = cv2()
    w, h = cam.size
    r0, r1 = rows
    c0, c1 = (0, w) if cols is None else cols
    R_CT, t = cam.pad_pose(R, xi)
    G = np.column_stack([R_CT[:, 0], R_CT[:, 1], t])  # T-plane (x, y, 1) -> camera frame
    K_hi = _hi_K(cam.K, s)
    shift = np.array([[1.0, 0.0, -c0 * s], [0.0, 1.0, -r0 * s], [0.0, 0.0, 1.0]])
    size = ((c1 - c0) * s, (r1 - r0) * s)
    canvas = np.full((size[1], size[0]), float(background), np.float32)
    rays = None
    if layers is None:
        layers = _layers(cam, pad, G, K_hi)
    if (-R_CT.T @ t)[2] >= 0:  # camera on the +z (back) side: a blank plate, no markers
        layers = layers[:1]
    for src, A in layers:
        hs, ws = src.shape
        corners = np.array([[-0.5, -0.5, 1], [ws - 0.5, -0.5, 1], [ws - 0.5, hs - 0.5, 1], [-0.5, hs - 0.5, 1]])
        depth = (corners @ A.T) @ G.T
        # wholly behind the camera, with the bilinear support one source pixel around it: no ray meets it in front
        ring = np.array([[-1.5, -1.5, 1], [ws + 0.5, -1.5, 1], [ws + 0.5, hs + 0.5, 1], [-1.5, hs + 0.5, 1]])
        if np.all(((ring @ A.T) @ G.T)[:, 2] <= 0.0):
            continue
        ones = _ones(src.shape)
        if cam.distortion is None and np.all(depth[:, 2] > 1e-6):
            H = shift @ K_hi @ G @ A
            q = corners @ H.T
            pc = q[:, :2] / q[:, 2:3]  # the layer's outline on the canvas: warp only its bounding box
            x0, y0 = (max(int(np.floor(v)) - 2, 0) for v in pc.min(axis=0))
            x1, y1 = int(min(np.ceil(pc[:, 0].max()) + 3, size[0])), int(min(np.ceil(pc[:, 1].max()) + 3, size[1]))
            if x1 <= x0 or y1 <= y0:
                continue
            Hr = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ H
            roi = (x1 - x0, y1 - y0)
            warped = cv.warpPerspective(
                src, Hr, roi, flags=cv.INTER_LINEAR, borderMode=cv.BORDER_CONSTANT, borderValue=0
            )
            mask = cv.warpPerspective(
                ones, Hr, roi, flags=cv.INTER_LINEAR, borderMode=cv.BORDER_CONSTANT, borderValue=0
            )
            sub = canvas[y0:y1, x0:x1]
            canvas[y0:y1, x0:x1] = sub * (1.0 - mask) + warped
            continue
        else:
            if rays is None:
                rays = _pixel_rays(cam, s)[r0 * s : r1 * s, c0 * s : c1 * s]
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
    return canvas


def _nonneg(value: object, name: str) -> float:
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not ok or not np.isfinite(value) or value < 0:
        raise InputError(f"{name} must be a finite number >= 0", where=name)
    return float(value)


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
    v: np.ndarray | None = None,
    omega_B: np.ndarray | None = None,
    omega_T: np.ndarray | None = None,
    exposure: float = 0.0,
    line_time: float = 0.0,
    shot_noise: float = 0.0,
    gradient: tuple[float, float] = (0.0, 0.0),
    vignetting: float = 0.0,
    max_subframes: int = 48,
) -> np.ndarray:
    """Grey image (h, w) uint8 of ``pad`` seen by ``cam`` at relative pose ``(R, xi)``.

    The plate is white (255), the markers are drawn on its ``-z`` face (seen from the back, the plate
    is blank). Pixel centres are at integer coordinates, as in :func:`relnav.vision.project`.

    Motion (all optional): the relative pose moves at the constant relative velocity ``v`` (B, m/s),
    body rate ``omega_B`` (B, rad/s) and target rate ``omega_T`` (T, rad/s) of the paper's relative
    dynamics; ``(R, xi)`` is the pose at the middle of the exposure of the middle row.

    Parameters
    ----------
    blur_sigma:
        Standard deviation (px) of a Gaussian blur (optics), applied at camera resolution.
    noise_std:
        Standard deviation of additive Gaussian pixel noise (read noise, grey levels); needs ``rng``.
    rng:
        Seeded :class:`numpy.random.Generator` (required when any noise is requested).
    background:
        Grey level outside the plate.
    supersample:
        Rendering oversampling factor (integer >= 1).
    exposure:
        Exposure time (s): motion blur, by averaging frames rendered at instants along the motion (as
        many as needed for steps of at most 0.5 px of the pad's image motion over the exposure and the
        read-out, up to ``max_subframes``: beyond that the blur is a sum of shifted copies).
    line_time:
        Rolling shutter: delay (s) between the starts of consecutive rows (e.g. 30e-6 for a 480-row
        sensor read out in 15 ms); each band of rows is rendered at its own time. 0: global shutter.
    shot_noise:
        Signal-dependent (photon) noise: variance ``shot_noise * level`` (grey levels^2); needs ``rng``.
    gradient:
        Lighting gradient: the illumination changes by the fractions ``(gx, gy)`` across the image width
        and height (a factor ``1 + gx (u/w - 1/2) + gy (v/h - 1/2)``).
    vignetting:
        Fractional fall-off of the illumination in the image corners (a factor ``1 - vignetting r^2``,
        ``r`` = distance from the centre over the half-diagonal).
    """
    a = _RenderArgs.check(
        cam,
        pad,
        R,
        xi,
        blur_sigma=blur_sigma,
        noise_std=noise_std,
        rng=rng,
        background=background,
        supersample=supersample,
        v=v,
        omega_B=omega_B,
        omega_T=omega_T,
        exposure=exposure,
        line_time=line_time,
        shot_noise=shot_noise,
        gradient=gradient,
        vignetting=vignetting,
        max_subframes=max_subframes,
    )
    R = np.asarray(R, dtype=np.float64)
    xi = np.asarray(xi, dtype=np.float64)
    cv = cv2()
    s = a.supersample
    w, h = cam.size
    moving = a.moving
    R_CT0, t0 = cam.pad_pose(R, xi)
    layers = _layers(cam, pad, np.column_stack([R_CT0[:, 0], R_CT0[:, 1], t0]), _hi_K(cam.K, s))
    half_read = a.line_time * (h - 1) / 2.0 if moving else 0.0
    span = (a.exposure if moving else 0.0) + 2.0 * half_read  # first row opens .. last row closes
    if span <= 0:
        win = _window(cam, pad, [(R, xi)])
        rows, cols = ((0, h), None) if win is None else win
        canvas = _draw(cam, pad, R, xi, s, float(a.background), rows, layers, cols)
    else:
        canvas, win = _draw_exposure(cam, pad, R, xi, a, span, layers)
    part = (
        cv.resize(canvas, (canvas.shape[1] // s, canvas.shape[0] // s), interpolation=cv.INTER_AREA)
        if s > 1
        else canvas
    )
    if win is None:
        img = part
    else:  # outside the plate's outline every pixel is the background: render the window only
        img = np.full((h, w), float(a.background), np.float32)
        (r0, r1), (c0, c1) = win
        img[r0:r1, c0:c1] = part
    return _sensor(img, a, w, h)


#: with the plate's outline covering more than this fraction of the image, the whole image is rendered
_WINDOW_MAX_FRACTION = 0.95
#: margin of the window around the plate's outline [camera pixels] (the bitmaps' linear interpolation)
_WINDOW_MARGIN = 3


def _clip_to_view(cam: Camera, poly: np.ndarray, margin: float) -> np.ndarray:
    """The part of the convex polygon ``poly`` (camera frame, (n, 3)) inside the camera's view frustum -- in front
    of the near plane ``z = 1e-6`` and within the image rectangle widened by ``margin`` pixels -- by
    Sutherland-Hodgman clipping against the five half-spaces ``a . X >= 0``: pixel ``u >= u_min`` is
    ``(K_0 - u_min e_3) . X >= 0`` for ``X_z > 0``, and so on.  (k, 3), k = 0 when nothing is in view."""
    w, h = cam.size
    K = cam.K
    e3 = np.array([0.0, 0.0, 1.0])
    planes = [
        (e3, -1e-6),
        (K[0] - (-0.5 - margin) * e3, 0.0),
        ((w - 0.5 + margin) * e3 - K[0], 0.0),
        (K[1] - (-0.5 - margin) * e3, 0.0),
        ((h - 0.5 + margin) * e3 - K[1], 0.0),
    ]
    pts = [np.asarray(p, dtype=np.float64) for p in poly]
    for a, b in planes:
        if not pts:
            break
        d = [float(a @ p) + b for p in pts]
        out: list[np.ndarray] = []
        for i, p in enumerate(pts):
            q, dp, dq = pts[i - 1], d[i], d[i - 1]
            if (dp >= 0) != (dq >= 0):  # the edge q -> p crosses the plane
                out.append(q + (p - q) * (dq / (dq - dp)))
            if dp >= 0:
                out.append(p)
        pts = out
    return np.array(pts).reshape(-1, 3)


def _window(
    cam: Camera, pad: Pad, poses: list[tuple[np.ndarray, np.ndarray]]
) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """``(rows, cols)`` (camera pixels, half-open) that hold the visible part of the plate at every one of
    ``poses``, with a margin; outside it the canvas is the background, so only the window need be drawn (the
    images are the same).  The plate is clipped to the view frustum first (:func:`_clip_to_view`), so a plate
    partly behind the camera -- seen edge-on from beside the pad, where the per-pixel path of :func:`_draw` runs
    -- still gets a window (before, that drew the whole image per layer and subframe: ~1 s a frame).  None (draw
    the whole image) with lens distortion (straight edges do not stay straight) or when the window would cover
    most of the image anyway."""
    if cam.distortion is not None:
        return None
    w, h = cam.size
    x0, y0, x1, y1 = pad.plate
    corners = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    lo, hi = np.array([np.inf, np.inf]), np.array([-np.inf, -np.inf])
    m = _WINDOW_MARGIN
    for R, xi in poses:
        R_CT, t = cam.pad_pose(R, xi)
        pc = corners @ R_CT.T + t
        if np.any(pc[:, 2] <= 1e-6):  # partly behind the camera: its part in view
            pc = _clip_to_view(cam, pc, m + 1.0)
            if len(pc) == 0:
                continue
        uv = (pc @ cam.K.T)[:, :2] / pc[:, 2:3]
        lo, hi = np.minimum(lo, uv.min(axis=0)), np.maximum(hi, uv.max(axis=0))
    if not np.all(np.isfinite(lo)):  # nothing of the plate in view at any instant
        return (0, 1), (0, 1)
    c0, r0 = (max(int(np.floor(v)) - m, 0) for v in lo)
    c1, r1 = int(min(np.ceil(hi[0]) + m + 1, w)), int(min(np.ceil(hi[1]) + m + 1, h))
    if c1 <= c0 or r1 <= r0:  # the plate is outside the image: a window of one pixel (all background)
        r0, r1, c0, c1 = 0, 1, 0, 1
    if (c1 - c0) * (r1 - r0) > _WINDOW_MAX_FRACTION * w * h:
        return None
    return (r0, r1), (c0, c1)


@dataclass(frozen=True)
class _RenderArgs:
    """The checked options of :func:`render` (see there); ``v``, ``omega_B``, ``omega_T`` as 3-vectors."""

    blur_sigma: float
    noise_std: float
    rng: np.random.Generator | None
    background: float
    supersample: int
    v: np.ndarray
    omega_B: np.ndarray
    omega_T: np.ndarray
    exposure: float
    line_time: float
    shot_noise: float
    gx: float
    gy: float
    vignetting: float
    max_subframes: int

    @property
    def moving(self) -> bool:
        """Whether the relative pose moves during the frame."""
        return bool(np.any(self.v) or np.any(self.omega_B) or np.any(self.omega_T))

    @classmethod
    def check(
        cls,
        cam: object,
        pad: object,
        R: np.ndarray,
        xi: np.ndarray,
        *,
        blur_sigma: float,
        noise_std: float,
        rng: np.random.Generator | None,
        background: float,
        supersample: int,
        v: np.ndarray | None,
        omega_B: np.ndarray | None,
        omega_T: np.ndarray | None,
        exposure: float,
        line_time: float,
        shot_noise: float,
        gradient: tuple[float, float],
        vignetting: float,
        max_subframes: int,
    ) -> _RenderArgs:
        """Check every argument of :func:`render` in turn (the first bad one raises :class:`InputError`)."""
        if not isinstance(cam, Camera) or not isinstance(pad, Pad):
            raise InputError("render(cam: Camera, pad: Pad, R, xi, ...)")
        blur_sigma, noise_std = _nonneg(blur_sigma, "blur_sigma"), _nonneg(noise_std, "noise_std")
        if not (isinstance(background, (int, float, np.integer, np.floating)) and 0 <= background <= 255):
            raise InputError("background must be a grey level in [0, 255]", where="background")
        exposure, line_time = _nonneg(exposure, "exposure"), _nonneg(line_time, "line_time")
        shot_noise, vignetting = _nonneg(shot_noise, "shot_noise"), _nonneg(vignetting, "vignetting")
        if vignetting >= 1:
            raise InputError("vignetting must be < 1", where="vignetting")
        try:
            gx, gy = (float(g) for g in gradient)
        except (TypeError, ValueError) as exc:
            raise InputError("gradient must be two numbers (gx, gy)", where="gradient") from exc
        if not (np.isfinite(gx) and np.isfinite(gy) and abs(gx) < 2 and abs(gy) < 2):
            raise InputError("gradient fractions must be finite and within (-2, 2)", where="gradient")
        if (noise_std > 0 or shot_noise > 0) and rng is None:
            raise InputError("pass a seeded numpy Generator as rng when noise_std or shot_noise > 0", where="rng")
        if isinstance(supersample, bool) or int(supersample) != supersample or supersample < 1:
            raise InputError("supersample must be an integer >= 1", where="supersample")
        if isinstance(max_subframes, bool) or int(max_subframes) != max_subframes or max_subframes < 1:
            raise InputError("max_subframes must be an integer >= 1", where="max_subframes")
        v_, wB, wT = _vec3(v, "v"), _vec3(omega_B, "omega_B"), _vec3(omega_T, "omega_T")
        cam.pad_pose(R, xi)  # validates R and xi
        return cls(
            blur_sigma=blur_sigma,
            noise_std=noise_std,
            rng=rng,
            background=background,
            supersample=int(supersample),
            v=v_,
            omega_B=wB,
            omega_T=wT,
            exposure=exposure,
            line_time=line_time,
            shot_noise=shot_noise,
            gx=gx,
            gy=gy,
            vignetting=vignetting,
            max_subframes=max_subframes,
        )


def _image_motion(cam: Camera, pad: Pad, R: np.ndarray, xi: np.ndarray, tau: float, a: _RenderArgs) -> float:
    """Pixels moved by the pad's landmarks over ``tau`` seconds either side of the pose (max over the landmarks
    in front of the camera and near the image)."""
    w = cam.size[0]
    P = pad.points_T
    out = 0.0
    uv0, f0 = cam.project_camera_points(P @ cam.pad_pose(R, xi)[0].T + cam.pad_pose(R, xi)[1])
    for sgn in (-1.0, 1.0):
        Rt, xt = relative_pose_at(R, xi, sgn * tau, a.v, a.omega_B, a.omega_T)
        R_CT, t = cam.pad_pose(Rt, xt)
        uv1, f1 = cam.project_camera_points(P @ R_CT.T + t)
        ok = f0 & f1 & cam.in_image(uv0, -w) & cam.in_image(uv1, -w)
        if np.any(ok):
            out = max(out, float(np.max(np.linalg.norm(uv1[ok] - uv0[ok], axis=1))))
    return out


def _draw_exposure(
    cam: Camera,
    pad: Pad,
    R: np.ndarray,
    xi: np.ndarray,
    a: _RenderArgs,
    span: float,
    layers: list[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, tuple[tuple[int, int], tuple[int, int]] | None]:
    """Hi-res canvas of a moving pose over the ``span`` from the first row's opening to the last row's closing:
    full frames at ``K`` instants (steps of <= 0.5 px of image motion, at most ``max_subframes``); each row
    averages the instants inside its own exposure window (rolling shutter: row r is exposed around
    ``(r - (h-1)/2) line_time``), or takes the nearest one.  Only the window (:func:`_window`) holding the plate
    at every instant is drawn; returns the canvas and the window (None: the whole image)."""
    w, h = cam.size
    s = a.supersample
    exposure, line_time = a.exposure, a.line_time
    K = int(np.clip(np.ceil(2.0 * _image_motion(cam, pad, R, xi, span / 2.0, a) / 0.5) + 1, 1, int(a.max_subframes)))
    step = span / K
    taus = -span / 2.0 + step * (np.arange(K) + 0.5)
    t_rows = line_time * (np.arange(h) - (h - 1) / 2.0) if a.moving else np.zeros(h)
    if exposure > 0:
        lo = np.maximum(taus[None, :] - step / 2, t_rows[:, None] - exposure / 2)
        hi = np.minimum(taus[None, :] + step / 2, t_rows[:, None] + exposure / 2)
        W = np.clip(hi - lo, 0.0, None)
    else:
        W = np.zeros((h, K))
        W[np.arange(h), np.clip(np.round((t_rows + span / 2.0) / step - 0.5).astype(int), 0, K - 1)] = 1.0
    W /= W.sum(axis=1, keepdims=True)
    W_hi = np.repeat(W, s, axis=0).astype(np.float32)  # (h s, K): weight of instant k in each hi-res row
    poses = [relative_pose_at(R, xi, float(tau), a.v, a.omega_B, a.omega_T) for tau in taus]
    win = _window(cam, pad, poses)
    (wr0, wr1), cols = ((0, h), None) if win is None else win
    wc0, wc1 = (0, w) if cols is None else cols
    canvas = np.zeros(((wr1 - wr0) * s, (wc1 - wc0) * s), np.float32)
    for k in range(K):
        rows = np.flatnonzero(W[wr0:wr1, k] > 0)
        if len(rows) == 0:
            continue
        r0, r1 = wr0 + int(rows[0]), wr0 + int(rows[-1]) + 1
        Rt, xt = poses[k]
        layer = _draw(cam, pad, Rt, xt, s, float(a.background), (r0, r1), layers, cols)
        canvas[(r0 - wr0) * s : (r1 - wr0) * s] += W_hi[r0 * s : r1 * s, k : k + 1] * layer
    return canvas, win


def _sensor(img: np.ndarray, a: _RenderArgs, w: int, h: int) -> np.ndarray:
    """The camera-resolution image through the lighting (gradient, vignetting), the optics' blur and the pixel
    noise (shot, then read), rounded to uint8."""
    cv = cv2()
    gx, gy, vignetting = a.gx, a.gy, a.vignetting
    if gx or gy or vignetting:
        U, Vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        light = 1.0 + gx * (U / w - 0.5) + gy * (Vv / h - 0.5)
        if vignetting:
            r2 = ((U - (w - 1) / 2) ** 2 + (Vv - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
            light = light * (1.0 - vignetting * r2)
        img = img * light.astype(np.float32)
    if a.blur_sigma > 0:
        img = cv.GaussianBlur(img, (0, 0), float(a.blur_sigma))
    rng = a.rng
    if a.shot_noise > 0:
        img = img + (rng.normal(size=img.shape) * np.sqrt(a.shot_noise * np.clip(img, 0, None))).astype(np.float32)
    if a.noise_std > 0:
        img = img + rng.normal(0.0, a.noise_std, size=img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
