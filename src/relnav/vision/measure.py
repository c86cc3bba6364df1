"""From pixels of pad landmarks to the bearing and the pad normal (the paper's hierarchical measurement),
with per-frame covariances.

Outputs, both in the body frame B (see ``docs/vision.md``):

* bearing ``y = (xi + p_BC) / |xi + p_BC|``: unit vector from the pad centre to the camera centre;
  from a pose ``(R_CT, t_C)`` it is ``-R_BC t_C / |t_C|``.
* normal ``eta = R^T e3 = R_BC R_CT e3``: the pad's +z axis (pointing into the pad) in B.

Method, by number of usable landmarks ``n`` (finite pixels, known distinct ids):

* outliers: on a pad of several markers, a RANSAC over markers (one pose hypothesis per marker, both
  planar branches) rejects markers that disagree with the consensus (misdetected or misidentified).
* bearing: the pad centre's image ray, from the centre landmark if there is one, else from the
  plane-to-image homography (``n >= 4``, exact on noise-free points), an affine fit (``n = 3``: weak
  perspective, error ``O((r/d)^2)`` rad for a pad of radius ``r`` at range ``d``), a similarity fit
  (``n = 2`` or collinear points: assumes a fronto-parallel pad, error up to ``~ (r/d) (1 - cos tilt)``)
  or the single landmark's own ray (``n = 1``: error up to ``r/d``).
* normal: planar pose by IPPE (:func:`cv2.solvePnPGeneric` with ``SOLVEPNP_IPPE``, both branches),
  each branch refined by Levenberg-Marquardt; the two-fold ambiguity is decided by the posterior
  probability of each branch (reprojection likelihood under the corner noise x the prior's density);
  the normal is kept when the chosen branch's probability is >= ``min_branch_probability``, otherwise
  dropped (``None``) with the reason in :attr:`MeasurementQuality.normal_dropped`.
* covariances: ``sigma^2 (J^T J)^-1`` of the pose (``J`` = Jacobian of the pixels w.r.t. a rotation
  and translation perturbation of the pad in the camera, distortion included), mapped to the normal
  and the bearing: 3x3, rank 2 (the tangent plane), rad^2.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ._util import InputError, angle_between, cv2, relative_pose_at, unit
from .camera import Camera
from .pad import Pad

__all__ = ["CameraMotion", "MeasureConfig", "MeasurementQuality", "VisionMeasurement", "measure"]

# reasons, as they appear in MeasurementQuality.normal_dropped / bearing_dropped
NO_POINTS = "no_valid_points"
TOO_FEW = "too_few_points"
COLLINEAR = "collinear_points"
SMALL_SPREAD = "small_pixel_spread"
SLANTED = "degenerate_image_shape"
AMBIGUOUS = "ambiguous_without_prior"
AMBIGUOUS_PRIOR = "ambiguous_with_prior"
REPROJECTION = "large_reprojection_error"
POSE_FAILED = "pose_failed"
BEHIND = "no_branch_with_pad_in_front_and_facing_camera"

#: a finite pixel farther than this many image sizes outside the image is bad input (InputError)
OUTSIDE_IMAGE_LIMIT = 1.0


def _nonneg(v: object) -> bool:
    return (
        isinstance(v, (int, float, np.integer, np.floating))
        and not isinstance(v, bool)
        and v >= 0
        and (math.isfinite(float(v)) or float(v) == math.inf)
    )


@dataclass(frozen=True)
class MeasureConfig:
    """Thresholds and noise model of :func:`measure` (all documented in ``docs/vision.md``).

    Attributes
    ----------
    pixel_sigma:
        Nominal corner noise ``sigma_0`` (px, per coordinate). Default 0.3 px: OpenCV's corner noise on
        rendered markers.
    pixel_sigma_dof:
        Weight ``nu_0`` of ``pixel_sigma`` against the frame's own residuals: the noise variance has a
        scaled-inverse-chi^2 prior with ``nu_0`` degrees of freedom. ``inf``: ``pixel_sigma`` is known
        and used as is; ``0``: estimated from the residuals alone. Default 4: a single marker (2
        residual degrees of freedom) leans on ``pixel_sigma``, a pad of 50 corners on its residuals.
    prior_sigma:
        Standard deviation (rad) of ``normal_prior`` when :func:`measure` is not given
        ``normal_prior_sigma`` (default 5 deg).
    prior_outlier_probability:
        Weight of a uniform density mixed with the prior's Gaussian: the probability that the prior is
        simply wrong (bounds its pull against clear pixels).
    min_branch_probability:
        The normal is kept only when the chosen branch's posterior probability is at least this.
    branch_merge_angle:
        When the two branches' normals are closer than this (rad), the ambiguity is harmless: the
        best branch is kept whatever its probability (``decided_by = "branches_agree"``), its
        covariance widened by the mixture of the two.
    min_spread_px:
        Minimum RMS distance of the used pixels from their centroid for a normal.
    min_aspect:
        Minimum ratio of the smaller to the larger principal axis of the pixel cloud for a normal.
    max_reprojection_px:
        Maximum RMS reprojection error of the chosen branch for a normal.
    ransac_threshold_px:
        A marker is an inlier of a pose when its corners' RMS reprojection error is at most this (px).
    refine:
        Refine each IPPE branch by Levenberg-Marquardt (the cost of :func:`cv2.solvePnPRefineLM`, compiled:
        :mod:`relnav.vision._pose_nb`).
    bearing_from:
        ``"pose"`` (default): the bearing of the chosen branch's pose whenever a pose is computed
        (``n >= 4``, not collinear), the maximum-likelihood ray, consistent with its covariance (the two
        branches' mixture when undecided); ``"homography"``: the plane-to-image homography's ray
        (ambiguity-free, 10-30 % noisier, its covariance is only the pose's first-order bound).
    """

    pixel_sigma: float = 0.3
    pixel_sigma_dof: float = 4.0
    prior_sigma: float = float(np.deg2rad(5.0))
    prior_outlier_probability: float = 0.01
    min_branch_probability: float = 0.99
    branch_merge_angle: float = float(np.deg2rad(1.0))
    min_spread_px: float = 5.0
    min_aspect: float = 0.05
    max_reprojection_px: float = 3.0
    ransac_threshold_px: float = 3.0
    refine: bool = True
    bearing_from: str = "pose"

    def __post_init__(self) -> None:
        if self.bearing_from not in ("homography", "pose"):
            raise InputError("bearing_from must be 'homography' or 'pose'", where="bearing_from")
        for name in ("pixel_sigma", "prior_sigma", "ransac_threshold_px"):
            v = getattr(self, name)
            if not (_nonneg(v) and 0 < float(v) < math.inf):
                raise InputError(f"{name} must be a finite number > 0", where=name)
        if not _nonneg(self.pixel_sigma_dof):
            raise InputError("pixel_sigma_dof must be a number >= 0 (inf: sigma known)", where="pixel_sigma_dof")
        e = self.prior_outlier_probability
        if not (_nonneg(e) and 0.0 < float(e) < 1.0):
            raise InputError("prior_outlier_probability must be in (0, 1)", where="prior_outlier_probability")
        p = self.min_branch_probability
        if not (_nonneg(p) and 0.5 <= float(p) < 1.0):
            raise InputError("min_branch_probability must be in [0.5, 1)", where="min_branch_probability")
        for name in ("branch_merge_angle", "min_spread_px", "min_aspect", "max_reprojection_px"):
            v = getattr(self, name)
            if not (_nonneg(v) and float(v) < math.inf):
                raise InputError(f"{name} must be a finite number >= 0", where=name)
        if not isinstance(self.refine, (bool, np.bool_)):
            raise InputError("refine must be True or False", where="refine")


@dataclass(frozen=True)
class CameraMotion:
    """The relative motion during a frame's read-out, for the rolling-shutter correction of :func:`measure`.

    The same quantities as the observers' and :func:`relnav.vision.render`'s (eqs. R_dynamics, dyn_p):
    ``R(tau) = exp(-tau omega_T^) R exp(tau omega_B^)``, ``xi(tau) = xi + tau (v - omega_B x xi)``, constant over
    the frame.

    Attributes
    ----------
    v:
        Relative velocity in B (m/s): the observers' ``v`` (``xi_dot = -omega_B x xi + v``).
    omega_B, omega_T:
        Angular velocities of the UAV (in B) and of the pad (in T), rad/s: the (bias-corrected) gyro rates.
    line_time:
        Delay between the starts of consecutive image rows (s); 0 is a global shutter (nothing to correct).
    ref_row:
        Row whose exposure middle is the frame's timestamp; ``None``: the middle row ``(h - 1) / 2``, the
        convention of :func:`relnav.vision.render`. Row ``r`` is exposed around ``(r - ref_row) line_time``.
    """

    v: tuple[float, float, float] = (0.0, 0.0, 0.0)
    omega_B: tuple[float, float, float] = (0.0, 0.0, 0.0)
    omega_T: tuple[float, float, float] = (0.0, 0.0, 0.0)
    line_time: float = 0.0
    ref_row: float | None = None

    def __post_init__(self) -> None:
        for name in ("v", "omega_B", "omega_T"):
            try:
                a = np.array(getattr(self, name), dtype=np.float64)
            except (TypeError, ValueError, OverflowError) as exc:
                raise InputError(f"{name} must be a 3-vector", where=name) from exc
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise InputError(f"{name} must be a finite 3-vector", where=name)
            object.__setattr__(self, name, tuple(float(x) for x in a))
        if not (_nonneg(self.line_time) and math.isfinite(float(self.line_time))):
            raise InputError("line_time must be a finite number >= 0 (s)", where="line_time")
        if self.ref_row is not None and not (
            isinstance(self.ref_row, (int, float, np.integer, np.floating))
            and not isinstance(self.ref_row, bool)
            and math.isfinite(self.ref_row)
        ):
            raise InputError("ref_row must be a finite row index or None", where="ref_row")

    @property
    def moving(self) -> bool:
        """True when a rolling shutter sees any motion (something to correct)."""
        return self.line_time > 0 and any(x != 0.0 for x in self.v + self.omega_B + self.omega_T)


@dataclass(frozen=True)
class MeasurementQuality:
    """What :func:`measure` used and why it dropped what it dropped.

    Attributes
    ----------
    n_input: rows of ``image_points`` given.
    n_points: landmarks used (finite pixels, known and unique ids, not in a rejected marker).
    n_nonfinite, n_unknown_id, n_duplicate_id: rows rejected for each cause.
    bearing_method: ``"centre_landmark" | "homography" | "pose" | "affine3" | "similarity" |
        "single_landmark" | "none"``.
    spread_px: RMS distance of the used pixels from their centroid.
    aspect: smaller / larger principal axis of the used pixels (0 = collinear).
    reprojection_error_px: RMS reprojection error of the chosen IPPE branch (or the best one if none).
    reprojection_error_alt_px: the same for the other branch.
    ratio: ``reprojection_error_alt_px / reprojection_error_px`` of the best and the other branch.
    branch_angle_rad: angle between the two branches' normals.
    branch: 0 if the branch with the lower reprojection error was chosen (or, when the normal is
        dropped as ambiguous, is the more probable), 1 for the other one.
    branch_probability: posterior probability of the chosen branch (reprojection likelihood x prior).
    branch_probability_reprojection: the same from the reprojection likelihood alone (flat prior).
    pixel_sigma_px: corner noise sigma used for the likelihood and the covariances (px).
    decided_by: ``"reprojection"`` (the likelihood alone reaches the threshold), ``"posterior"`` (it
        takes the prior too), ``"branches_agree"`` or ``"single_valid_branch"``.
    prior_angle_rad: angle between the chosen normal and ``normal_prior``.
    n_markers: markers with at least one used corner (marker pads).
    rejected_markers: marker ids rejected by the RANSAC across markers (inconsistent with the others).
    rolling_shutter_shift_px: with ``motion``, the largest correction applied to a corner (px); None without.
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
    branch_angle_rad: float | None = None
    branch: int | None = None
    branch_probability: float | None = None
    branch_probability_reprojection: float | None = None
    pixel_sigma_px: float | None = None
    decided_by: str | None = None
    prior_angle_rad: float | None = None
    n_markers: int = 0
    rejected_markers: tuple[int, ...] = ()
    rolling_shutter_shift_px: float | None = None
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

    ``bearing_cov`` and ``normal_cov`` (3x3, rad^2, rank 2: the tangent plane of the unit vector, i.e.
    ``cov @ bearing = 0``) are the first-order covariances of the directions, from the pose Jacobian and
    the corner noise (``quality.pixel_sigma_px``); None when the direction is None (and for a bearing
    from a single landmark, whose error is dominated by the unknown pad geometry). ``attitude`` (``R``,
    B -> T) and ``position`` (``xi``, pad centre -> body origin in B, m) are the full planar pose of the
    chosen branch, given only together with ``normal``. ``normal_candidates`` holds both IPPE branches'
    normals (best reprojection first) whenever a pose was computed, so a caller can apply its own
    disambiguation.
    """

    bearing: np.ndarray | None
    normal: np.ndarray | None
    quality: MeasurementQuality
    attitude: np.ndarray | None = None
    position: np.ndarray | None = None
    normal_candidates: tuple[np.ndarray, ...] = field(default=())
    bearing_cov: np.ndarray | None = None
    normal_cov: np.ndarray | None = None
    #: camera-to-pad-centre distance of the chosen pose [m] and its first-order standard deviation (from the
    #: pose Jacobian and the corner noise, widened by the other branch's distance like the covariances); given
    #: with ``normal``
    range: float | None = None
    range_sigma: float | None = None


# ---------------------------------------------------------------------------------------------- helpers
def _ro(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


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
    _, S, Vt = np.linalg.svd(A, full_matrices=False)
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
    n = len(points)
    if n == 0:
        return 0.0, 0.0
    c = points - points.mean(axis=0)
    # second moments in closed form (a 2x2 eigvalsh costs more in call overhead than the whole cloud)
    sxx, syy, sxy = float(c[:, 0] @ c[:, 0]) / n, float(c[:, 1] @ c[:, 1]) / n, float(c[:, 0] @ c[:, 1]) / n
    tr = sxx + syy
    spread = math.sqrt(tr)
    if n < 2 or spread == 0.0:
        return spread, 0.0
    half_gap = math.hypot(0.5 * (sxx - syy), sxy)
    l_max, l_min = 0.5 * tr + half_gap, 0.5 * tr - half_gap
    return spread, math.sqrt(max(l_min, 0.0) / l_max) if l_max > 0 else 0.0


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
    sq: np.ndarray  # squared pixel residual of each point (inf behind the camera)
    rss: float
    err_px: float
    valid: bool
    normal_B: np.ndarray


def _residuals(cam: Camera, R_CT: np.ndarray, t: np.ndarray, X: np.ndarray, uv: np.ndarray) -> np.ndarray:
    X_C = X @ R_CT.T + t
    if cam.distortion is None and np.all(X_C[:, 2] > 1e-9):  # the usual case, without the masks
        K = cam.K
        x, y = X_C[:, 0] / X_C[:, 2], X_C[:, 1] / X_C[:, 2]
        du = K[0, 0] * x + K[0, 1] * y + K[0, 2] - uv[:, 0]
        dv = K[1, 1] * y + K[1, 2] - uv[:, 1]
        return du * du + dv * dv
    proj, front = cam.project_camera_points(X_C)
    sq = np.full(len(X), np.inf)
    sq[front] = np.sum((proj[front] - uv[front]) ** 2, axis=1)
    return sq


#: the pose refinement's stopping rule: at most this many LM iterations, or a step below this (rad, and m relative
#: to |t|). Where the minimum near the start is unique it ends at least as low as solvePnPRefineLM run to 50 / 1e-14
#: (which stops early on some far 4-corner frames, up to 9 % higher; tests/test_vision_pose_refine.py)
LM_MAX_ITERATIONS, LM_TOLERANCE = 50, 1e-12


def _ippe(cam: Camera, X: np.ndarray, uv: np.ndarray, xy: np.ndarray, refine: bool, notes: list[str]) -> list[_Branch]:
    """Both IPPE branches of the planar pose (each refined by LM on the normalised points)."""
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
    starts = [
        (np.asarray(rvecs[k], dtype=np.float64).reshape(3, 1), np.asarray(tvecs[k], dtype=np.float64).reshape(3, 1))
        for k in range(int(n))
    ]
    starts = [(r, t) for r, t in starts if np.all(np.isfinite(r)) and np.all(np.isfinite(t))]
    if not starts:
        # OpenCV's IPPE returns NaN for some exactly fronto-parallel views (no ambiguity there): fall
        # back to the decomposition of the plane-to-image homography, refined below.
        H = _homography(X[:, :2], xy)
        if H is not None:
            notes.append("IPPE returned no finite pose; used the homography decomposition")
            starts = [_pose_from_homography(H, X[:, :2])]
    for rvec, tvec in starts:
        R_CT, _ = cv.Rodrigues(rvec)
        t = tvec.ravel()
        if refine:  # the compiled LM (the cost of solvePnPRefineLM with K = I); it keeps a finite start finite
            from ._pose_nb import refine_pose  # numba only when a pose is refined

            try:
                R_CT, t, _ = refine_pose(
                    obj.reshape(-1, 3),
                    img.reshape(-1, 2),
                    np.ascontiguousarray(R_CT),
                    np.ascontiguousarray(t),
                    LM_MAX_ITERATIONS,
                    LM_TOLERANCE,
                )
            except np.linalg.LinAlgError:  # a degenerate configuration: keep IPPE's pose, and say so
                notes.append("pose refinement: singular normal equations; IPPE's pose kept")
        sq = _residuals(cam, R_CT, t, X, uv)
        rss = float(np.sum(sq))
        err = float(np.sqrt(rss / len(X)))
        c_T = -R_CT.T @ t  # camera centre in T: must be on the printed (-z) side
        valid = bool(np.isfinite(rss) and c_T[2] < 0)
        out.append(_Branch(R_CT, t, sq, rss, err, valid, cam.R_BC @ R_CT[:, 2]))
    return out


def _group_rms(sq: np.ndarray, groups: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """RMS (px) of the squared residuals ``sq`` of the points of each group label (labels sorted)."""
    k = np.searchsorted(labels, groups)
    tot = np.bincount(k, weights=sq, minlength=len(labels))
    cnt = np.bincount(k, minlength=len(labels))
    with np.errstate(invalid="ignore"):
        return np.sqrt(tot / cnt)


def _ransac_markers(
    cam: Camera,
    X: np.ndarray,
    uv: np.ndarray,
    xy: np.ndarray,
    mk: np.ndarray,
    cfg: MeasureConfig,
    notes: list[str],
    branches: list[_Branch],
) -> tuple[np.ndarray, tuple[int, ...]]:
    """Inlier mask of the points and the rejected marker ids: markers whose corners disagree with the
    pose agreed by most markers (one hypothesis per complete marker, both branches; then a joint refit).
    ``branches`` is the joint fit of all points (reused when every marker agrees with it)."""
    labels, counts = np.unique(mk, return_counts=True)
    keep_all = np.ones(len(X), dtype=bool)
    if len(labels) < 3:
        return keep_all, ()
    thr = cfg.ransac_threshold_px
    ok = [b for b in branches if b.valid]
    if ok and np.all(_group_rms(min(ok, key=lambda b: b.rss).sq, mk, labels) <= thr):
        return keep_all, ()  # consistent: the usual case, no hypotheses needed
    best: tuple[int, float, np.ndarray] | None = None
    for g in labels[counts == 4]:
        sel = mk == g
        for h in _ippe(cam, X[sel], uv[sel], xy[sel], False, notes):
            if not np.all(np.isfinite(h.R_CT)) or not np.all(np.isfinite(h.t)):
                continue
            sq = _residuals(cam, h.R_CT, h.t, X, uv)
            inl = _group_rms(sq, mk, labels) <= 2.0 * thr
            score = (int(np.sum(inl)), -float(np.sum(sq[np.isin(mk, labels[inl])])))
            if best is None or score > (best[0], best[1]):
                best = (score[0], score[1], labels[inl])
    if best is None or best[0] < 2:
        return keep_all, ()
    mask = np.isin(mk, best[2])
    br = [b for b in _ippe(cam, X[mask], uv[mask], xy[mask], cfg.refine, notes) if b.valid]
    if not br:
        return keep_all, ()
    b = min(br, key=lambda b: b.rss)
    sq = _residuals(cam, b.R_CT, b.t, X, uv)
    inl = _group_rms(sq, mk, labels) <= thr
    if np.sum(inl) < 2:
        inl = np.isin(labels, best[2])
    rejected = tuple(int(g) for g in labels[~inl])
    return np.isin(mk, labels[inl]), rejected


def _log_likelihood(rss: float, N: int, cfg: MeasureConfig) -> float:
    """Log marginal likelihood of a branch's residuals (pose profiled, sigma^2 marginalised over its
    scaled-inverse-chi^2 prior ``(nu_0, sigma_0^2)``): ``-(nu_0 + N)/2 log(nu_0 sigma_0^2 + RSS)``;
    ``-RSS / (2 sigma_0^2)`` for ``nu_0 = inf`` (sigma known)."""
    s0, nu = float(cfg.pixel_sigma), float(cfg.pixel_sigma_dof)
    if math.isinf(nu):
        return -rss / (2.0 * s0 * s0)
    return -0.5 * (nu + N) * math.log(nu * s0 * s0 + rss + 1e-24 * N)


def _sigma_hat(rss: float, N: int, cfg: MeasureConfig) -> float:
    """Corner noise sigma (px): the posterior mean of sigma^2 given the best fit's residuals."""
    s0, nu = float(cfg.pixel_sigma), float(cfg.pixel_sigma_dof)
    if math.isinf(nu):
        return s0
    return math.sqrt((nu * s0 * s0 + rss) / (nu + max(N - 6, 1)))


def _log_prior(theta: np.ndarray, sigma: float, eps: float) -> np.ndarray:
    """Log density on the sphere of a normal ``theta`` (rad) from the prior: a tangent-plane Gaussian
    of std ``sigma`` mixed with a uniform density of weight ``eps`` (a prior that is plain wrong, e.g.
    an observer not yet converged, must not override clear pixels: the prior's log ratio between the
    branches is bounded by about ``log(2 / (eps sigma^2))``)."""
    g = (1.0 - eps) * np.exp(-(theta**2) / (2.0 * sigma * sigma)) / (2.0 * np.pi * sigma * sigma)
    return np.log(g + eps / (4.0 * np.pi))


def _softmax(logw: np.ndarray) -> np.ndarray:
    w = np.exp(logw - np.max(logw))
    return w / np.sum(w)


def _pose_cov(cam: Camera, R_CT: np.ndarray, t: np.ndarray, X: np.ndarray, sigma: float) -> np.ndarray | None:
    """``sigma^2 (J^T J)^-1`` (6x6) of ``(delta, delta_t)``: the pad pose perturbed as
    ``X_C = exp(delta^) R_CT X + t + delta_t`` (rotation in C, rad; translation in C, m)."""
    if cam.distortion is None and cam.model == "pinhole":  # compiled, without the (N, 2, 6) Jacobian
        K = cam.K
        from ._pose_nb import pixel_information  # numba only when a covariance is computed

        # contiguous float64 arguments: another layout would make numba compile a new specialisation mid-flight
        A = pixel_information(
            np.ascontiguousarray(X, dtype=np.float64),
            np.ascontiguousarray(R_CT, dtype=np.float64),
            np.ascontiguousarray(t, dtype=np.float64),
            float(K[0, 0]),
            float(K[0, 1]),
            float(K[1, 1]),
        )
        if not np.all(np.isfinite(A)):
            return None
    else:
        RX = X @ R_CT.T
        _, front, Jp = cam.project_jacobian(RX + t)
        if Jp is None or not np.all(front) or not np.all(np.isfinite(Jp)):
            return None
        n = len(X)
        H = np.zeros((n, 3, 3))  # -hat(RX): d X_C / d delta
        H[:, 0, 1], H[:, 0, 2] = RX[:, 2], -RX[:, 1]
        H[:, 1, 0], H[:, 1, 2] = -RX[:, 2], RX[:, 0]
        H[:, 2, 0], H[:, 2, 1] = RX[:, 1], -RX[:, 0]
        J = np.concatenate([Jp @ H, Jp], axis=2).reshape(2 * n, 6)
        A = J.T @ J
    try:
        ev, V = np.linalg.eigh(A)  # one decomposition: the conditioning test and the inverse
    except np.linalg.LinAlgError:
        return None
    if not ev[0] > 1e-12 * ev[-1]:
        return None
    C = (V / ev) @ V.T * (sigma * sigma)
    return 0.5 * (C + C.T)


def _tangent_cov(P: np.ndarray) -> np.ndarray:
    C = 0.5 * (P + P.T)
    return _ro(C)


def _normal_cov(cam: Camera, b: _Branch, C6: np.ndarray) -> np.ndarray:
    n_C = b.R_CT[:, 2]
    G = cam.R_BC @ _hat(n_C)  # d n_B = -R_BC hat(n_C) delta (the sign does not matter)
    return G @ C6[:3, :3] @ G.T


def _bearing_cov_pose(cam: Camera, t: np.ndarray, C6: np.ndarray) -> np.ndarray:
    r = float(np.linalg.norm(t))
    u = t / r
    G = cam.R_BC @ (np.eye(3) - np.outer(u, u)) / r  # d(-R_BC t/|t|) = -R_BC pi_u d t / |t|
    return G @ C6[3:, 3:] @ G.T


# ---------------------------------------------------------------------------------------------- main
def _check_inputs(
    cam: Camera, pad: Pad, image_points: object, ids: object, normal_prior: object, normal_prior_sigma: object
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, float | None]:
    if not isinstance(cam, Camera):
        raise InputError(f"cam must be a relnav.vision.Camera, got {type(cam).__name__}", where="cam")
    if not isinstance(pad, Pad):
        raise InputError(f"pad must be a relnav.vision.Pad, got {type(pad).__name__}", where="pad")
    try:
        raw = np.asarray(image_points)
        if np.iscomplexobj(raw) or raw.dtype.kind in "USOb" and raw.size:
            raise TypeError
        uv = np.array(raw, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError("image_points must be a real numeric (N, 2) array", where="image_points") from exc
    if uv.ndim == 3 and uv.shape[1] == 1 and uv.shape[2] == 2:  # OpenCV's (N, 1, 2)
        uv = uv.reshape(-1, 2)
    if uv.size == 0:
        uv = uv.reshape(0, 2)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise InputError(f"image_points must have shape (N, 2), got {uv.shape}", where="image_points")
    w, h = cam.size
    lim = OUTSIDE_IMAGE_LIMIT
    with np.errstate(invalid="ignore"):
        far = np.isfinite(uv).all(axis=1) & (
            (uv[:, 0] < -lim * w) | (uv[:, 0] > (1 + lim) * w) | (uv[:, 1] < -lim * h) | (uv[:, 1] > (1 + lim) * h)
        )
    if np.any(far):
        k = int(np.flatnonzero(far)[0])
        raise InputError(
            f"image_points row {k} = ({uv[k, 0]:.6g}, {uv[k, 1]:.6g}) is far outside the "
            f"{w}x{h} image (more than {lim:g} image size beyond its border)",
            where="image_points",
        )
    if ids is None:
        if len(uv) != len(pad):
            raise InputError(
                f"without ids, image_points must give all {len(pad)} pad landmarks in order, got {len(uv)}", where="ids"
            )
        id_arr = np.asarray(pad.ids)
    else:
        id_arr = np.asarray(ids)
        if id_arr.ndim == 2 and id_arr.shape[1] == 1:
            id_arr = id_arr.ravel()
        if id_arr.shape != (len(uv),) or (id_arr.size and not np.issubdtype(id_arr.dtype, np.integer)):
            raise InputError(
                f"ids must be {len(uv)} integers (one per image point), got {id_arr.shape} {id_arr.dtype}", where="ids"
            )
        id_arr = id_arr.astype(np.int64)
    prior = None
    if normal_prior is not None:
        try:
            prior = np.array(normal_prior, dtype=np.float64)
        except (TypeError, ValueError, OverflowError) as exc:
            raise InputError("normal_prior must be a 3-vector", where="normal_prior") from exc
        if prior.shape != (3,) or not np.all(np.isfinite(prior)) or np.linalg.norm(prior) == 0:
            raise InputError("normal_prior must be a finite non-zero 3-vector", where="normal_prior")
        prior = unit(prior)
    ps = None
    if normal_prior_sigma is not None:
        # below 1e-9 rad the prior's density underflows and the branch posterior becomes NaN
        if not (_nonneg(normal_prior_sigma) and 1e-9 <= float(normal_prior_sigma) < math.inf):  # type: ignore[arg-type]
            raise InputError("normal_prior_sigma must be a finite angle >= 1e-9 rad", where="normal_prior_sigma")
        ps = float(normal_prior_sigma)  # type: ignore[arg-type]
    return uv, id_arr, prior, ps


def measure(
    cam: Camera,
    pad: Pad,
    image_points: np.ndarray,
    ids: np.ndarray | None = None,
    normal_prior: np.ndarray | None = None,
    *,
    normal_prior_sigma: float | None = None,
    config: MeasureConfig | None = None,
    motion: CameraMotion | None = None,
) -> VisionMeasurement:
    """Bearing and normal (body frame) with their covariances, from pixel coordinates of pad landmarks.

    Parameters
    ----------
    cam, pad:
        The camera (intrinsics, distortion, mounting) and the landmark layout.
    image_points:
        (N, 2) pixel coordinates (distorted, as detected). Rows with NaN/inf are ignored (missing); a
        finite pixel more than one image size outside the image is bad input (InputError).
    ids:
        (N,) landmark ids mapping rows to ``pad`` (unknown or repeated ids are ignored); None means the
        rows are all of ``pad``'s landmarks in order.
    normal_prior:
        Predicted normal in B (unit vector): its density enters the posterior of the two planar branches.
    normal_prior_sigma:
        Standard deviation (rad) of that prediction (e.g. the observer's tilt standard deviation);
        default ``config.prior_sigma``.
    config:
        Thresholds and noise model (:class:`MeasureConfig`).
    motion:
        The relative motion during the read-out (:class:`CameraMotion`): with a rolling shutter each row sees
        the pad at its own time. The corners are moved to where they would be at the frame's reference time
        (row ``ref_row``) along the image motion predicted from a first pose fit, and the pose refitted. The
        result then refers to the reference row's time (``quality.rolling_shutter_shift_px``: the largest
        correction). Markers that the skew made disagree are no longer rejected by the RANSAC.

    Returns
    -------
    VisionMeasurement
        Never raises for bad *data* (the reasons are in ``quality``); raises :class:`InputError` for
        arguments of the wrong type or shape and for pixels far outside the image.
    """
    cfg = MeasureConfig() if config is None else config
    if not isinstance(cfg, MeasureConfig):
        raise InputError("config must be a relnav.vision.MeasureConfig", where="config")
    if motion is not None and not isinstance(motion, CameraMotion):
        raise InputError("motion must be a relnav.vision.CameraMotion", where="motion")
    uv, id_arr, prior, prior_sigma = _check_inputs(cam, pad, image_points, ids, normal_prior, normal_prior_sigma)
    sink: list[tuple[np.ndarray, np.ndarray]] = []
    m = _measure(cam, pad, uv, id_arr, prior, prior_sigma, cfg, sink)
    if motion is None or not motion.moving:
        return m
    shift = 0.0
    for _ in range(ROLLING_SHUTTER_ITERATIONS):
        if not sink:  # no pose (too few points): nothing to predict the image motion from
            break
        R_CT, t = sink[-1]
        uv_c, shift = _rolling_shutter_correct(cam, pad, uv, id_arr, R_CT, t, motion)
        sink = []
        m = _measure(cam, pad, uv_c, id_arr, prior, prior_sigma, cfg, sink)
    return dataclasses.replace(m, quality=dataclasses.replace(m.quality, rolling_shutter_shift_px=shift))


#: pose refits of the rolling-shutter correction.  The image motion is predicted from the previous (at first, skewed)
#: fit, so the error contracts geometrically: one refit takes it far below the corner noise's effect, and on
#: rendered frames a second changes nothing (docs/vision.md)
ROLLING_SHUTTER_ITERATIONS = 1


def _rolling_shutter_correct(
    cam: Camera, pad: Pad, uv: np.ndarray, id_arr: np.ndarray, R_CT: np.ndarray, t: np.ndarray, motion: CameraMotion
) -> tuple[np.ndarray, float]:
    """``uv`` moved to the reference row's time: ``uv - (pi(X_C(tau_i)) - pi(X_C(0)))`` for each landmark ``i`` of
    the pad, with ``tau_i = (v_i - ref_row) line_time`` and the pose ``(R_CT, t)`` propagated as in
    :class:`CameraMotion`; rows that are not pad landmarks (or not finite) are left as they are."""
    rows = pad.lookup(id_arr) if len(uv) else np.zeros(0, dtype=np.int64)
    ok = (rows >= 0) & np.all(np.isfinite(uv), axis=1)
    out = uv.copy()
    if not np.any(ok):
        return out, 0.0
    h = cam.size[1]
    ref = (h - 1) / 2.0 if motion.ref_row is None else float(motion.ref_row)
    tau = (uv[ok, 1] - ref) * motion.line_time
    X = pad.points_T[rows[ok]]
    R = (cam.R_BC @ R_CT).T  # B -> T
    xi = -(cam.R_BC @ t) - cam.p_BC
    R_tau, xi_tau = relative_pose_at(
        R, xi, tau, np.asarray(motion.v), np.asarray(motion.omega_B), np.asarray(motion.omega_T)
    )  # (N, 3, 3), (N, 3)
    # X_C = R_BC^T (R^T X_T - xi - p_BC), at each landmark's own time and at the reference time
    Xb = np.einsum("nji,nj->ni", R_tau, X) - xi_tau - cam.p_BC
    X_tau = Xb @ cam.R_BC
    X_0 = X @ R_CT.T + t
    u_tau, f1 = cam.project_camera_points(X_tau)
    u_0, f0 = cam.project_camera_points(X_0)
    d = np.where((f0 & f1)[:, None], u_tau - u_0, 0.0)
    out[ok] = uv[ok] - d
    return out, float(np.max(np.linalg.norm(d, axis=1)))


@dataclass(frozen=True)
class _Points:
    """The usable landmarks of a frame (finite pixels, known and unique ids): normalised image points ``xy``, their
    pixels ``uv``, their pad coordinates ``X`` (T) and their marker ids ``mk`` (0 on a pad of points);
    ``counts``: the rows given and those rejected for each cause (:class:`MeasurementQuality` fields)."""

    xy: np.ndarray
    uv: np.ndarray
    X: np.ndarray
    mk: np.ndarray
    counts: dict


def _usable_points(cam: Camera, pad: Pad, uv: np.ndarray, id_arr: np.ndarray) -> _Points:
    """Drop the rows with a non-finite pixel (or one that does not normalise), an unknown or a repeated id."""
    n_input = len(uv)
    rows = pad.lookup(id_arr) if n_input else np.zeros(0, dtype=np.int64)
    unknown = rows < 0
    _, inv, counts = np.unique(id_arr, return_inverse=True, return_counts=True)
    dup = (counts[inv] > 1) & ~unknown if n_input else np.zeros(0, dtype=bool)
    finite = np.all(np.isfinite(uv), axis=1)
    keep = finite & ~unknown & ~dup
    xy = cam.normalize(uv[keep]) if np.any(keep) else np.zeros((0, 2))
    ok_xy = np.all(np.isfinite(xy), axis=1)
    idx = np.flatnonzero(keep)[ok_xy]
    mk = (np.asarray(pad.ids)[rows[idx]] // 4) if pad.is_marker_pad else np.zeros(len(idx), dtype=np.int64)
    return _Points(
        xy=xy[ok_xy],
        uv=uv[idx],
        X=pad.points_T[rows[idx]],
        mk=mk,
        counts=dict(
            n_input=n_input,
            n_nonfinite=int(np.sum(~finite) + np.sum(~ok_xy)),
            n_unknown_id=int(np.sum(unknown & finite)),
            n_duplicate_id=int(np.sum(dup & finite)),
        ),
    )


@dataclass(frozen=True)
class _Fit:
    """The points kept after the RANSAC across markers (``rejected``: the marker ids dropped), whether they are
    collinear, and both branches of the planar pose fitted to them (none below 4 points or when collinear)."""

    points: _Points
    collinear: bool
    branches: list[_Branch]
    rejected: tuple[int, ...]


def _collinear(X: np.ndarray) -> bool:
    """Fewer than 3 points, or all on a line: no planar pose, no affine fit."""
    return len(X) < 3 or _shape(X[:, :2])[1] < 1e-6


def _fit_pose(cam: Camera, pad: Pad, pts: _Points, cfg: MeasureConfig, notes: list[str]) -> _Fit:
    """The planar pose of all points (both branches); on a pad of many markers, a RANSAC across markers drops
    those that disagree with the consensus and the pose is refitted without them."""
    collinear = _collinear(pts.X)
    n = len(pts.X)
    branches = _ippe(cam, pts.X, pts.uv, pts.xy, cfg.refine, notes) if n >= 4 and not collinear else []
    rejected: tuple[int, ...] = ()
    if pad.is_marker_pad and n >= 12 and branches:
        inl, rejected = _ransac_markers(cam, pts.X, pts.uv, pts.xy, pts.mk, cfg, notes, branches)
        if rejected:
            pts = dataclasses.replace(pts, xy=pts.xy[inl], uv=pts.uv[inl], X=pts.X[inl], mk=pts.mk[inl])
            n = len(pts.X)
            collinear = _collinear(pts.X)
            branches = _ippe(cam, pts.X, pts.uv, pts.xy, cfg.refine, notes) if n >= 4 and not collinear else []
    return _Fit(points=pts, collinear=collinear, branches=branches, rejected=rejected)


def _centre_ray(fit: _Fit, cfg: MeasureConfig) -> tuple[np.ndarray, str]:
    """The pad centre's ray in C and its method: the centre landmark's own ray if there is one, else the best
    valid branch's (``bearing_from="pose"``; refined with the chosen branch later), else the best model that
    the points allow (homography, affine, similarity), else the single landmark's ray."""
    XY, xy = fit.points.X[:, :2], fit.points.xy
    n, collinear = len(XY), fit.collinear
    centre = np.flatnonzero(np.linalg.norm(XY, axis=1) < 1e-12)
    if len(centre):
        return unit(np.array([xy[centre[0], 0], xy[centre[0], 1], 1.0])), "centre_landmark"
    best_valid = min((b for b in fit.branches if b.valid), key=lambda b: b.rss, default=None)
    if cfg.bearing_from == "pose" and best_valid is not None:
        return unit(best_valid.t), "pose"
    if n >= 4 and not collinear:
        ray = _centre_ray_homography(XY, xy)
        if ray is not None:
            return ray, "homography"
    if n >= 3 and not collinear:
        return _centre_ray_affine(XY, xy), "affine3"
    if n >= 2:
        return _centre_ray_similarity(XY, xy), "similarity"
    return unit(np.array([xy[0, 0], xy[0, 1], 1.0])), "single_landmark"


@dataclass(frozen=True)
class _Choice:
    """The decision between the valid branches (best reprojection first in ``valid``): the corner noise
    ``sigma`` (px), the posterior ``probs`` and the reprojection-only ``p_lik`` of the two best, the ``choice``
    and its branch ``b`` (None without a valid one), the ``other`` branch and its probability ``p_other``, and the
    chosen pose's covariance ``Cb`` (6x6; None without a chosen branch or when singular)."""

    valid: list[_Branch]
    sigma: float
    probs: np.ndarray
    p_lik: np.ndarray
    choice: int
    b: _Branch | None
    other: _Branch | None
    p_other: float
    Cb: np.ndarray | None


def _choose_branch(cam: Camera, fit: _Fit, prior: np.ndarray | None, sig_p: float, cfg: MeasureConfig) -> _Choice:
    """The branch posterior: reprojection likelihood (sigma marginalised) x the prior's density on the normal."""
    X = fit.points.X
    valid = sorted((b for b in fit.branches if b.valid), key=lambda b: b.rss)
    N = 2 * len(X)
    sigma = _sigma_hat(valid[0].rss, N, cfg) if valid else float(cfg.pixel_sigma)
    probs = p_lik = np.array([1.0])
    if len(valid) > 1:
        loglik = np.array([_log_likelihood(b.rss, N, cfg) for b in valid[:2]])
        p_lik = _softmax(loglik)
        probs = p_lik
        if prior is not None:
            th = np.array([angle_between(b.normal_B, prior) for b in valid[:2]])
            probs = _softmax(loglik + _log_prior(th, sig_p, float(cfg.prior_outlier_probability)))
    choice = int(np.argmax(probs))
    b = valid[choice] if valid else None
    other = valid[1 - choice] if len(valid) > 1 else None
    return _Choice(
        valid=valid,
        sigma=sigma,
        probs=probs,
        p_lik=p_lik,
        choice=choice,
        b=b,
        other=other,
        p_other=float(probs[1 - choice]) if other is not None else 0.0,
        Cb=_pose_cov(cam, b.R_CT, b.t, X, sigma) if b is not None else None,
    )


def _mix(cov: np.ndarray, u: np.ndarray, u_alt: np.ndarray, p_other: float) -> np.ndarray:
    """Second moment of the two-branch mixture about the chosen direction ``u`` (the other branch's ``u_alt``
    has probability ``p_other``)."""
    d = u_alt - u
    d = d - u * float(u @ d)
    return cov + p_other * np.outer(d, d)


def _bearing(
    cam: Camera, fit: _Fit, ch: _Choice, ray: np.ndarray, method: str, cfg: MeasureConfig
) -> tuple[np.ndarray, str, np.ndarray | None]:
    """The bearing (B), its method and its covariance: the chosen pose's ray and covariance (with the other
    branch's mixture) for ``bearing_from="pose"``; else the model fit's ray, with the pose's covariance as its
    first-order bound, or without a pose the ray's noise plus the fit's model error."""
    bearing = -(cam.R_BC @ ray)
    b, other, Cb = ch.b, ch.other, ch.Cb
    bearing_cov: np.ndarray | None = None
    if cfg.bearing_from == "pose" and Cb is not None and method != "centre_landmark":
        bearing, method = unit(-(cam.R_BC @ b.t)), "pose"
        bearing_cov = _bearing_cov_pose(cam, b.t, Cb)
        if other is not None:
            bearing_cov = _mix(bearing_cov, bearing, unit(-(cam.R_BC @ other.t)), ch.p_other)
    elif Cb is not None:  # a model fit's ray: the pose's covariance is its first-order bound
        bearing_cov = _bearing_cov_pose(cam, b.t, Cb)
    elif method != "single_landmark":
        # no pose: the ray's noise (sigma / f per point, averaged) plus the model error of the fit,
        # of the order of (angular radius rho of the points)^2 (affine) or rho (similarity)
        xy = fit.points.xy
        rho = float(np.sqrt(np.mean(np.sum((xy - xy.mean(axis=0)) ** 2, axis=1))))
        bias = {"affine3": rho * rho, "similarity": rho}.get(method, 0.0)
        var = (ch.sigma / cam.focal_px) ** 2 / len(xy) + bias * bias
        bearing_cov = var * (np.eye(3) - np.outer(bearing, bearing))
    return bearing, method, bearing_cov


def _normal(
    cam: Camera, fit: _Fit, ch: _Choice, spread: float, aspect: float, prior: np.ndarray | None, cfg: MeasureConfig
) -> tuple[str | None, dict]:
    """The normal's gates, then the ambiguity: ``(why the normal is dropped or None, the result's fields)`` --
    the quality fields of the branches and, with the normal, the pose's outputs (:func:`_pose_outputs`)."""
    n = len(fit.points.X)
    if n < 4:
        return TOO_FEW, {}
    if fit.collinear:
        return COLLINEAR, {}
    if spread < cfg.min_spread_px:
        return SMALL_SPREAD, {}
    if aspect < cfg.min_aspect:
        return SLANTED, {}
    if not fit.branches:
        return POSE_FAILED, {}
    valid, other, choice, b = ch.valid, ch.other, ch.choice, ch.b
    if not valid:
        return BEHIND, dict(reprojection_error_px=min(b.err_px for b in fit.branches))
    cands = tuple(_ro(v.normal_B) for v in valid)
    e0 = valid[0].err_px
    info: dict = dict(reprojection_error_px=e0, cands=cands)
    if other is not None:
        info.update(
            reprojection_error_alt_px=valid[1].err_px,
            ratio=valid[1].err_px / max(e0, 1e-300),
            branch_angle_rad=angle_between(valid[0].normal_B, valid[1].normal_B),
        )
    if e0 > cfg.max_reprojection_px:  # even the best branch does not explain the pixels
        return REPROJECTION, info
    thr = float(cfg.min_branch_probability)
    info.update(
        branch=choice,
        branch_probability=float(ch.probs[choice]),
        branch_probability_reprojection=float(ch.p_lik[choice]),
    )
    if other is None:
        decided = "single_valid_branch"
    elif info["branch_angle_rad"] < cfg.branch_merge_angle:
        decided = "branches_agree"
    elif ch.p_lik[choice] >= thr:
        decided = "reprojection"
    elif ch.probs[choice] >= thr:
        decided = "posterior"
    else:
        return (AMBIGUOUS if prior is None else AMBIGUOUS_PRIOR), info
    info.update(
        branch=choice,
        decided_by=decided,
        reprojection_error_px=b.err_px,
        reprojection_error_alt_px=other.err_px if other is not None else None,
    )
    if prior is not None:
        info["prior_angle_rad"] = angle_between(b.normal_B, prior)
    if b.err_px > cfg.max_reprojection_px:
        return REPROJECTION, info
    info.update(_pose_outputs(cam, ch))
    return None, info


def _pose_outputs(cam: Camera, ch: _Choice) -> dict:
    """The chosen pose as the result gives it: the normal and its covariance (with the other branch's mixture),
    the attitude, the position, the range and its standard deviation."""
    b, other, Cb = ch.b, ch.other, ch.Cb
    normal = unit(b.normal_B)
    normal_cov = None
    if Cb is not None:
        normal_cov = _normal_cov(cam, b, Cb)
        if other is not None:
            normal_cov = _mix(normal_cov, normal, other.normal_B, ch.p_other)
    R_BT = cam.R_BC @ b.R_CT  # maps T-vectors to B, i.e. R^T
    xi = -(cam.R_BC @ b.t) - cam.p_BC
    rng = float(np.linalg.norm(b.t))
    rng_sigma = None
    if Cb is not None:
        u = b.t / rng
        var = float(u @ Cb[3:, 3:] @ u)
        if other is not None:  # second moment of the two-branch mixture, as for the directions
            var += ch.p_other * (float(np.linalg.norm(other.t)) - rng) ** 2
        rng_sigma = math.sqrt(max(var, 0.0))
    return dict(
        normal=_ro(normal),
        attitude=_ro(R_BT.T),
        position=_ro(xi),
        normal_cov=normal_cov,
        range=rng,
        range_sigma=rng_sigma,
    )


def _result(
    base: dict, notes: list[str], bearing: np.ndarray, bearing_cov: np.ndarray | None, reason: str | None, kw: dict
) -> VisionMeasurement:
    """The :class:`VisionMeasurement`: quality from ``base`` and the quality fields of ``kw``, outputs from
    ``kw`` (covariances restricted to their tangent planes)."""
    q = MeasurementQuality(
        **base,
        normal_dropped=reason,
        notes=tuple(notes),
        **{k: v for k, v in kw.items() if k in MeasurementQuality.__dataclass_fields__},
    )
    bc = None if bearing_cov is None else _tangent_cov(bearing_cov)
    nc = kw.get("normal_cov")
    return VisionMeasurement(
        _ro(bearing),
        kw.get("normal"),
        q,
        kw.get("attitude"),
        kw.get("position"),
        kw.get("cands", ()),
        bc,
        None if nc is None else _tangent_cov(nc),
        kw.get("range"),
        kw.get("range_sigma"),
    )


def _measure(
    cam: Camera,
    pad: Pad,
    uv: np.ndarray,
    id_arr: np.ndarray,
    prior: np.ndarray | None,
    prior_sigma: float | None,
    cfg: MeasureConfig,
    sink: list,
) -> VisionMeasurement:
    """:func:`measure` on checked inputs; appends the chosen (or best valid) branch's pose ``(R_CT, t)`` to
    ``sink`` when there is one."""
    sig_p = cfg.prior_sigma if prior_sigma is None else prior_sigma
    notes: list[str] = []
    pts = _usable_points(cam, pad, uv, id_arr)
    if len(pts.X) == 0:
        q = MeasurementQuality(**pts.counts, n_points=0, normal_dropped=NO_POINTS, bearing_dropped=NO_POINTS)
        return VisionMeasurement(None, None, q)
    fit = _fit_pose(cam, pad, pts, cfg, notes)
    spread, aspect = _shape(fit.points.uv)
    ray, method = _centre_ray(fit, cfg)
    ch = _choose_branch(cam, fit, prior, sig_p, cfg)
    if ch.b is not None:
        sink.append((ch.b.R_CT, ch.b.t))
    bearing, method, bearing_cov = _bearing(cam, fit, ch, ray, method, cfg)
    mk = fit.points.mk
    base = dict(
        pts.counts,
        n_points=len(fit.points.X),
        rejected_markers=fit.rejected,
        n_markers=len(np.unique(mk)) if pad.is_marker_pad else 0,
        bearing_method=method,
        spread_px=spread,
        aspect=aspect,
        pixel_sigma_px=ch.sigma,
    )
    reason, info = _normal(cam, fit, ch, spread, aspect, prior, cfg)
    return _result(base, notes, bearing, bearing_cov, reason, info)
