"""From pixels of pad landmarks to the bearing and the pad normal (the paper's hierarchical measurement).

Outputs, both in the body frame B (see ``docs/vision.md``):

* bearing ``y = (xi + p_BC) / |xi + p_BC|``: unit vector from the pad centre to the camera centre;
  from a pose ``(R_CT, t_C)`` it is ``-R_BC t_C / |t_C|``.
* normal ``eta = R^T e3 = R_BC R_CT e3``: the pad's +z axis (pointing into the pad) in B.

Method, by number of usable landmarks ``n`` (finite pixels, known distinct ids):

* bearing: the pad centre's image ray, from the centre landmark if there is one, else from the
  plane-to-image homography (``n >= 4``, exact on noise-free points), an affine fit (``n = 3``: weak
  perspective, error ``O((r/d)^2)`` rad for a pad of radius ``r`` at range ``d``), a similarity fit
  (``n = 2`` or collinear points: assumes a fronto-parallel pad, error up to ``~ (r/d) (1 - cos tilt)``)
  or the single landmark's own ray (``n = 1``: error up to ``r/d``).
* normal: planar pose by IPPE (:func:`cv2.solvePnPGeneric` with ``SOLVEPNP_IPPE``, both branches),
  each branch refined by Levenberg-Marquardt; the two-fold ambiguity is resolved by the ratio of the
  branches' RMS reprojection errors (an F-test, see :class:`MeasureConfig`), else by ``normal_prior``; the normal is dropped (``None``) with the
  reason in :attr:`MeasurementQuality.normal_dropped` when it cannot be trusted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ._util import InputError, angle_between, cv2, unit
from .camera import Camera
from .pad import Pad

__all__ = ["MeasureConfig", "MeasurementQuality", "VisionMeasurement", "measure"]

# reasons, as they appear in MeasurementQuality.normal_dropped / bearing_dropped
NO_POINTS = "no_valid_points"
TOO_FEW = "too_few_points"
COLLINEAR = "collinear_points"
SMALL_SPREAD = "small_pixel_spread"
SLANTED = "degenerate_image_shape"
AMBIGUOUS = "ambiguous_without_prior"
REPROJECTION = "large_reprojection_error"
POSE_FAILED = "pose_failed"
BEHIND = "no_branch_with_pad_in_front_and_facing_camera"


@dataclass(frozen=True)
class MeasureConfig:
    """Thresholds of :func:`measure` (all documented in ``docs/vision.md``).

    Attributes
    ----------
    ambiguity_alpha:
        Significance of the ambiguity test. The IPPE branch with the lower RMS reprojection error ``e0``
        is taken without a prior when the other's ``e1`` satisfies ``e1 >= k * max(e0, noise_floor_px)``
        with ``k = sqrt(F^-1(1 - alpha; d, d))``, ``d = 2 n - 6`` the residual degrees of freedom of a
        pose from ``n`` points (``k`` = 9.95 for n = 4, 3.1 for n = 8, 1.6 for n = 16 at alpha = 0.01):
        under pure noise the squared error ratio is roughly F(d, d)-distributed.
    ambiguity_ratio:
        If given, a fixed ``k`` replacing the F-quantile.
    noise_floor_px:
        Floor on ``e0`` in that test (px): a branch is only preferred when the other's error is large
        compared with the corner noise, not merely with a best fit that happens to be near-perfect
        (which 2 residual degrees of freedom for a single marker make common). Default 0.3 px, the
        corner noise of OpenCV's detector on rendered markers; 0 makes noise-free data always decide.
    branch_merge_angle:
        When the two branches' normals are closer than this (rad), the ambiguity is harmless: the best
        branch is kept whatever the ratio (``decided_by = "branches_agree"``).
    min_spread_px:
        Minimum RMS distance of the used pixels from their centroid for a normal.
    min_aspect:
        Minimum ratio of the smaller to the larger principal axis of the pixel cloud for a normal.
    max_reprojection_px:
        Maximum RMS reprojection error of the chosen branch for a normal.
    refine:
        Refine each IPPE branch by Levenberg-Marquardt (:func:`cv2.solvePnPRefineLM`).
    bearing_from:
        ``"homography"`` (default: ambiguity-free) or ``"pose"`` (the chosen branch's translation, when a
        normal is kept) for ``n >= 4``.
    """

    ambiguity_alpha: float = 0.01
    ambiguity_ratio: float | None = None
    noise_floor_px: float = 0.3
    branch_merge_angle: float = np.deg2rad(1.0)
    min_spread_px: float = 5.0
    min_aspect: float = 0.05
    max_reprojection_px: float = 3.0
    refine: bool = True
    bearing_from: str = "homography"

    def __post_init__(self) -> None:
        if self.bearing_from not in ("homography", "pose"):
            raise InputError("bearing_from must be 'homography' or 'pose'", where="bearing_from")
        if not (0 < self.ambiguity_alpha < 1):
            raise InputError("ambiguity_alpha must be in (0, 1)", where="ambiguity_alpha")
        if self.ambiguity_ratio is not None and not (np.isfinite(self.ambiguity_ratio) and self.ambiguity_ratio >= 1):
            raise InputError("ambiguity_ratio must be >= 1 (or None)", where="ambiguity_ratio")
        for name in ("noise_floor_px", "branch_merge_angle", "min_spread_px", "min_aspect",
                     "max_reprojection_px"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise InputError(f"{name} must be a finite number >= 0", where=name)


@dataclass(frozen=True)
class MeasurementQuality:
    """What :func:`measure` used and why it dropped what it dropped.

    Attributes
    ----------
    n_input: rows of ``image_points`` given.
    n_points: landmarks used (finite pixels, known and unique ids).
    n_nonfinite, n_unknown_id, n_duplicate_id: rows rejected for each cause.
    bearing_method: ``"centre_landmark" | "homography" | "pose" | "affine3" | "similarity" |
        "single_landmark" | "none"``.
    spread_px: RMS distance of the used pixels from their centroid.
    aspect: smaller / larger principal axis of the used pixels (0 = collinear).
    reprojection_error_px: RMS reprojection error of the chosen IPPE branch (or the best one if none).
    reprojection_error_alt_px: the same for the other branch.
    ratio: ``reprojection_error_alt_px / max(best error, noise floor)`` as tested.
    ratio_threshold: the ``k`` it was tested against.
    branch_angle_rad: angle between the two branches' normals.
    branch: 0 if the branch with the lower reprojection error was chosen, 1 for the other one.
    decided_by: ``"reprojection" | "prior" | "branches_agree" | "single_valid_branch"``.
    prior_angle_rad: angle between the chosen normal and ``normal_prior``.
    normal_dropped: why ``normal`` is None (None if it is given).
    bearing_dropped: why ``bearing`` is None (None if it is given).
    notes: free-form remarks (e.g. ``"opencv: ..."``).
    """

    n_input: int
    n_points: int
    n_nonfinite: int = 0
    n_unknown_id: int = 0
    n_duplicate_id: int = 0
    bearing_method: str = "none"
    spread_px: float | None = None
    aspect: float | None = None
    reprojection_error_px: float | None = None
    reprojection_error_alt_px: float | None = None
    ratio: float | None = None
    ratio_threshold: float | None = None
    branch_angle_rad: float | None = None
    branch: int | None = None
    decided_by: str | None = None
    prior_angle_rad: float | None = None
    normal_dropped: str | None = None
    bearing_dropped: str | None = None
    notes: tuple[str, ...] = ()

    @property
    def has_bearing(self) -> bool:
        """True when a bearing was produced."""
        return self.bearing_dropped is None

    @property
    def has_normal(self) -> bool:
        """True when a normal was produced."""
        return self.normal_dropped is None


@dataclass(frozen=True, eq=False)
class VisionMeasurement:
    """Result of :func:`measure` (body-frame unit vectors, or None).

    ``attitude`` (``R``, B -> T) and ``position`` (``xi``, pad centre -> body origin in B, m) are the
    full planar pose of the chosen branch, given only together with ``normal``. ``normal_candidates``
    holds both IPPE branches' normals (best reprojection first) whenever a pose was computed, so a
    caller can apply its own disambiguation.
    """

    bearing: np.ndarray | None
    normal: np.ndarray | None
    quality: MeasurementQuality
    attitude: np.ndarray | None = None
    position: np.ndarray | None = None
    normal_candidates: tuple[np.ndarray, ...] = field(default=())


# ---------------------------------------------------------------------------------------------- helpers
def _ro(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@lru_cache(maxsize=256)
def _f_quantile(q: float, d: int) -> float:
    from scipy.stats import f as f_dist  # noqa: PLC0415 - scipy is a core dependency; imported lazily

    return float(f_dist.ppf(q, d, d))


def _ratio_threshold(n: int, cfg: MeasureConfig) -> float:
    if cfg.ambiguity_ratio is not None:
        return float(cfg.ambiguity_ratio)
    return float(np.sqrt(_f_quantile(1.0 - cfg.ambiguity_alpha, max(2 * n - 6, 1))))


def _hartley(p: np.ndarray) -> np.ndarray:
    c = p.mean(axis=0)
    d = np.sqrt(np.mean(np.sum((p - c) ** 2, axis=1)))
    s = np.sqrt(2.0) / d if d > 0 else 1.0
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def _homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """Normalised DLT homography ``dst ~ H src`` (both (n, 2), n >= 4); None if degenerate."""
    Ts, Td = _hartley(src), _hartley(dst)
    s = src @ Ts[:2, :2].T + Ts[:2, 2]
    d = dst @ Td[:2, :2].T + Td[:2, 2]
    n = len(s)
    A = np.zeros((2 * n, 9))
    A[0::2, 0:2], A[0::2, 2] = -s, -1.0
    A[1::2, 3:5], A[1::2, 5] = -s, -1.0
    A[0::2, 6:8], A[0::2, 8] = d[:, :1] * s, d[:, 0]
    A[1::2, 6:8], A[1::2, 8] = d[:, 1:] * s, d[:, 1]
    _, S, Vt = np.linalg.svd(A)
    if S[7] <= 1e-10 * S[0]:  # a second null direction: three or more points collinear
        return None
    H = np.linalg.solve(Td, Vt[-1].reshape(3, 3)) @ Ts
    return H


def _centre_ray_homography(XY: np.ndarray, xy: np.ndarray) -> np.ndarray | None:
    H = _homography(XY, xy)
    if H is None:
        return None
    w = H[2, :2] @ XY.T + H[2, 2]
    sgn = np.sign(np.sum(np.sign(w)))
    d = sgn * H[:, 2]
    if sgn == 0 or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
        return None
    return unit(d)


def _centre_ray_affine(XY: np.ndarray, xy: np.ndarray) -> np.ndarray:
    A = np.column_stack([XY, np.ones(len(XY))])
    sol, *_ = np.linalg.lstsq(A, xy, rcond=None)
    b = sol[2]
    return unit(np.array([b[0], b[1], 1.0]))


def _centre_ray_similarity(XY: np.ndarray, xy: np.ndarray) -> np.ndarray:
    # xy = a * XY + c in complex numbers (rotation + scale, no reflection: the pad is seen from -z)
    z = XY[:, 0] + 1j * XY[:, 1]
    w = xy[:, 0] + 1j * xy[:, 1]
    zc, wc = z - z.mean(), w - w.mean()
    den = np.vdot(zc, zc).real
    a = np.vdot(zc, wc) / den if den > 0 else 0.0
    c = w.mean() - a * z.mean()
    return unit(np.array([c.real, c.imag, 1.0]))


def _shape(points: np.ndarray) -> tuple[float, float]:
    """RMS radius and aspect (sqrt(l_min / l_max)) of a 2-D point cloud."""
    c = points - points.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.sum(c**2, axis=1))))
    if len(points) < 2 or spread == 0.0:
        return spread, 0.0
    ev = np.linalg.eigvalsh(c.T @ c / len(points))
    return spread, float(np.sqrt(max(ev[0], 0.0) / ev[1])) if ev[1] > 0 else 0.0


def _pose_from_homography(H: np.ndarray, XY: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[r1 r2 t] ~ H`` -> (rvec, tvec), with the sign that puts the landmarks in front."""
    w = H[2, :2] @ XY.T + H[2, 2]
    H = H * np.sign(np.sum(np.sign(w)) or 1.0)
    lam = 2.0 / (np.linalg.norm(H[:, 0]) + np.linalg.norm(H[:, 1]))
    r1, r2, t = lam * H[:, 0], lam * H[:, 1], lam * H[:, 2]
    U, _, Vt = np.linalg.svd(np.column_stack([r1, r2, np.cross(r1, r2)]))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    rvec, _ = cv2().Rodrigues(R)
    return rvec.reshape(3, 1), t.reshape(3, 1)


@dataclass
class _Branch:
    R_CT: np.ndarray
    t: np.ndarray
    err_px: float
    valid: bool
    normal_B: np.ndarray


def _ippe(cam: Camera, X: np.ndarray, uv: np.ndarray, xy: np.ndarray, refine: bool,
          notes: list[str]) -> list[_Branch]:
    cv = cv2()
    obj = np.ascontiguousarray(X, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 1, 2)
    K = np.eye(3)
    dist = np.zeros(5)
    try:
        n, rvecs, tvecs, _ = cv.solvePnPGeneric(obj, img, K, dist, flags=cv.SOLVEPNP_IPPE)
    except cv.error as exc:
        notes.append(f"opencv solvePnPGeneric: {str(exc).strip().splitlines()[-1]}")
        return []
    out: list[_Branch] = []
    crit = (cv.TERM_CRITERIA_COUNT | cv.TERM_CRITERIA_EPS, 50, 1e-14)
    starts = [(np.asarray(rvecs[k], dtype=np.float64).reshape(3, 1), np.asarray(tvecs[k], dtype=np.float64).reshape(3, 1))
              for k in range(int(n))]
    starts = [(r, t) for r, t in starts if np.all(np.isfinite(r)) and np.all(np.isfinite(t))]
    if not starts:
        # OpenCV's IPPE returns NaN for some exactly fronto-parallel views (no ambiguity there): fall
        # back to the decomposition of the plane-to-image homography, refined below.
        H = _homography(X[:, :2], xy)
        if H is not None:
            notes.append("IPPE returned no finite pose; used the homography decomposition")
            starts = [_pose_from_homography(H, X[:, :2])]
    for rvec, tvec in starts:
        if refine:
            try:
                r2, t2 = cv.solvePnPRefineLM(obj, img, K, dist, rvec.copy(), tvec.copy(), criteria=crit)
                if np.all(np.isfinite(r2)) and np.all(np.isfinite(t2)):
                    rvec, tvec = r2.reshape(3, 1), t2.reshape(3, 1)
            except cv.error as exc:
                notes.append(f"opencv solvePnPRefineLM: {str(exc).strip().splitlines()[-1]}")
        R_CT, _ = cv.Rodrigues(rvec)
        t = tvec.ravel()
        X_C = X @ R_CT.T + t
        proj, front = cam.project_camera_points(X_C)
        err = float(np.sqrt(np.mean(np.sum((proj - uv) ** 2, axis=1)))) if np.all(front) else np.inf
        c_T = -R_CT.T @ t  # camera centre in T: must be on the printed (-z) side
        valid = bool(np.all(front) and c_T[2] < 0 and np.isfinite(err))
        out.append(_Branch(R_CT, t, err, valid, cam.R_BC @ R_CT[:, 2]))
    return out


# ---------------------------------------------------------------------------------------------- main
def _check_inputs(cam: Camera, pad: Pad, image_points: object, ids: object,
                  normal_prior: object) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    if not isinstance(cam, Camera):
        raise InputError(f"cam must be a relnav.vision.Camera, got {type(cam).__name__}", where="cam")
    if not isinstance(pad, Pad):
        raise InputError(f"pad must be a relnav.vision.Pad, got {type(pad).__name__}", where="pad")
    try:
        uv = np.array(image_points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError("image_points must be a numeric (N, 2) array", where="image_points") from exc
    if uv.ndim == 3 and uv.shape[1] == 1 and uv.shape[2] == 2:  # OpenCV's (N, 1, 2)
        uv = uv.reshape(-1, 2)
    if uv.size == 0:
        uv = uv.reshape(0, 2)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise InputError(f"image_points must have shape (N, 2), got {uv.shape}", where="image_points")
    if ids is None:
        if len(uv) != len(pad):
            raise InputError(
                f"without ids, image_points must give all {len(pad)} pad landmarks in order, got {len(uv)}",
                where="ids")
        id_arr = np.asarray(pad.ids)
    else:
        id_arr = np.asarray(ids)
        if id_arr.ndim == 2 and id_arr.shape[1] == 1:
            id_arr = id_arr.ravel()
        if id_arr.shape != (len(uv),) or (id_arr.size and not np.issubdtype(id_arr.dtype, np.integer)):
            raise InputError(f"ids must be {len(uv)} integers (one per image point), got {id_arr.shape} "
                             f"{id_arr.dtype}", where="ids")
        id_arr = id_arr.astype(np.int64)
    prior = None
    if normal_prior is not None:
        try:
            prior = np.array(normal_prior, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError("normal_prior must be a 3-vector", where="normal_prior") from exc
        if prior.shape != (3,) or not np.all(np.isfinite(prior)) or np.linalg.norm(prior) == 0:
            raise InputError("normal_prior must be a finite non-zero 3-vector", where="normal_prior")
        prior = unit(prior)
    return uv, id_arr, prior


def measure(
    cam: Camera,
    pad: Pad,
    image_points: np.ndarray,
    ids: np.ndarray | None = None,
    normal_prior: np.ndarray | None = None,
    *,
    config: MeasureConfig | None = None,
) -> VisionMeasurement:
    """Bearing and normal (body frame) from pixel coordinates of pad landmarks.

    Parameters
    ----------
    cam, pad:
        The camera (intrinsics, distortion, mounting) and the landmark layout.
    image_points:
        (N, 2) pixel coordinates (distorted, as detected). Rows with NaN/inf are ignored.
    ids:
        (N,) landmark ids mapping rows to ``pad`` (unknown or repeated ids are ignored); None means the
        rows are all of ``pad``'s landmarks in order.
    normal_prior:
        Predicted normal in B (unit vector), used only when the reprojection errors do not resolve the
        planar two-fold ambiguity.
    config:
        Thresholds (:class:`MeasureConfig`).

    Returns
    -------
    VisionMeasurement
        Never raises for bad *data* (the reasons are in ``quality``); raises :class:`InputError` for
        arguments of the wrong type or shape.
    """
    cfg = MeasureConfig() if config is None else config
    if not isinstance(cfg, MeasureConfig):
        raise InputError("config must be a relnav.vision.MeasureConfig", where="config")
    uv, id_arr, prior = _check_inputs(cam, pad, image_points, ids, normal_prior)
    n_input = len(uv)
    notes: list[str] = []

    rows = pad.lookup(id_arr) if n_input else np.zeros(0, dtype=np.int64)
    unknown = rows < 0
    _, inv, counts = np.unique(id_arr, return_inverse=True, return_counts=True)
    dup = (counts[inv] > 1) & ~unknown if n_input else np.zeros(0, dtype=bool)
    finite = np.all(np.isfinite(uv), axis=1)
    keep = finite & ~unknown & ~dup
    xy = cam.normalize(uv[keep]) if np.any(keep) else np.zeros((0, 2))
    ok_xy = np.all(np.isfinite(xy), axis=1)
    idx = np.flatnonzero(keep)[ok_xy]
    xy = xy[ok_xy]
    uv_k = uv[idx]
    X = pad.points_T[rows[idx]]
    n = len(idx)
    counts_kw = dict(n_input=n_input, n_points=n, n_nonfinite=int(np.sum(~finite) + np.sum(~ok_xy)),
                     n_unknown_id=int(np.sum(unknown & finite)), n_duplicate_id=int(np.sum(dup & finite)))
    if n == 0:
        q = MeasurementQuality(**counts_kw, normal_dropped=NO_POINTS, bearing_dropped=NO_POINTS)
        return VisionMeasurement(None, None, q)

    XY = X[:, :2]
    _, aspect_T = _shape(XY)
    collinear = n < 3 or aspect_T < 1e-6
    spread, aspect = _shape(uv_k)

    # ---- bearing: ray to the pad centre in C
    centre = np.flatnonzero(np.linalg.norm(XY, axis=1) < 1e-12)
    ray = None
    if len(centre):
        ray, method = unit(np.array([xy[centre[0], 0], xy[centre[0], 1], 1.0])), "centre_landmark"
    if ray is None and n >= 4 and not collinear:
        ray, method = _centre_ray_homography(XY, xy), "homography"
    if ray is None and n >= 3 and not collinear:
        ray, method = _centre_ray_affine(XY, xy), "affine3"
    if ray is None and n >= 2:
        ray, method = _centre_ray_similarity(XY, xy), "similarity"
    if ray is None:
        ray, method = unit(np.array([xy[0, 0], xy[0, 1], 1.0])), "single_landmark"
    bearing = -(cam.R_BC @ ray)

    base = dict(counts_kw, bearing_method=method, spread_px=spread, aspect=aspect)

    def done(reason: str | None, **kw: object) -> VisionMeasurement:
        q = MeasurementQuality(**base, normal_dropped=reason, notes=tuple(notes),
                               **{k: v for k, v in kw.items() if k in MeasurementQuality.__dataclass_fields__})
        return VisionMeasurement(_ro(bearing), kw.get("normal"), q, kw.get("attitude"), kw.get("position"),
                                 kw.get("cands", ()))

    # ---- normal: planar pose
    if n < 4:
        return done(TOO_FEW)
    if collinear:
        return done(COLLINEAR)
    if spread < cfg.min_spread_px:
        return done(SMALL_SPREAD)
    if aspect < cfg.min_aspect:
        return done(SLANTED)
    branches = _ippe(cam, X, uv_k, xy, cfg.refine, notes)
    valid = sorted((b for b in branches if b.valid), key=lambda b: b.err_px)
    if not branches:
        return done(POSE_FAILED)
    if not valid:
        return done(BEHIND, reprojection_error_px=min(b.err_px for b in branches))
    cands = tuple(_ro(b.normal_B) for b in valid)
    e0 = valid[0].err_px
    info: dict = dict(reprojection_error_px=e0, cands=cands)
    if e0 > cfg.max_reprojection_px:  # even the best branch does not explain the pixels
        if len(valid) > 1:
            info["reprojection_error_alt_px"] = valid[1].err_px
        return done(REPROJECTION, **info)
    if len(valid) == 1:
        choice, decided = 0, "single_valid_branch"
    else:
        e1 = valid[1].err_px
        den = max(e0, cfg.noise_floor_px, 1e-300)
        ratio = e1 / den
        bang = angle_between(valid[0].normal_B, valid[1].normal_B)
        thr = _ratio_threshold(len(X), cfg)
        info.update(reprojection_error_alt_px=e1, ratio=ratio, ratio_threshold=thr, branch_angle_rad=bang)
        if bang < cfg.branch_merge_angle:
            choice, decided = 0, "branches_agree"
        elif ratio >= thr:
            choice, decided = 0, "reprojection"
        elif prior is not None:
            angles = [angle_between(b.normal_B, prior) for b in valid[:2]]
            choice, decided = int(np.argmin(angles)), "prior"
        else:
            return done(AMBIGUOUS, **info)
    b = valid[choice]
    info.update(branch=choice, decided_by=decided, reprojection_error_px=b.err_px,
                reprojection_error_alt_px=valid[1 - choice].err_px if len(valid) > 1 else None)
    if prior is not None:
        info["prior_angle_rad"] = angle_between(b.normal_B, prior)
    if b.err_px > cfg.max_reprojection_px:
        return done(REPROJECTION, **info)
    if cfg.bearing_from == "pose":
        bearing = unit(-(cam.R_BC @ b.t))
        base["bearing_method"] = "pose"
    R_BT = cam.R_BC @ b.R_CT  # maps T-vectors to B, i.e. R^T
    xi = -(cam.R_BC @ b.t) - cam.p_BC
    return done(None, normal=_ro(unit(b.normal_B)), attitude=_ro(R_BT.T), position=_ro(xi), **info)
