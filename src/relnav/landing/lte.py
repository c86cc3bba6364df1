"""``--estimator lte``: a re-implementation of the published *structure* of PX4's landing target estimator.

What autopilots fly today models the target's position only.  PX4's ``landing_target_estimator`` module (PX4
user guide, *Precision Landing*; parameter group *Landing target estimator*; uORB ``landing_target_pose`` and
``landing_target_innovations``) filters the target's position relative to the vehicle with two decoupled
two-state Kalman filters (relative position and velocity) for the north and east axes of the vehicle-carried
NED frame, each driven by the vehicle's NED acceleration from its own estimator.  Its measurement is the camera
ray to the target rotated into NED with the vehicle's attitude and scaled so that its down component equals the
height above ground (``dist_bottom``, from a downward rangefinder); the down axis is not filtered.  Its
parameters: ``LTEST_MODE`` (moving or stationary target), ``LTEST_ACC_UNC`` (acceleration uncertainty),
``LTEST_MEAS_UNC`` (measurement uncertainty, relative: scaled by the squared height), ``LTEST_POS_UNC_IN`` and
``LTEST_VEL_UNC_IN`` (initial variances), ``LTEST_BTOUT`` (timeout of the target).  No PX4 code is copied; the
equations below are the textbook constant-velocity Kalman filter that this structure describes.

Per axis ``x = (r, r_dot)``, ``r`` the target's position relative to the vehicle (``p_T - p_B``, NED), input
``u = -a_B`` (the vehicle's NED acceleration; a target of constant velocity does not enter):

* prediction over ``dt``: ``F = [[1, dt], [0, 1]]``, ``G = (dt^2/2, dt)``, ``x <- F x + G u``,
  ``P <- F P F^T + G G^T q`` with ``q = LTEST_ACC_UNC`` -- white acceleration noise of that variance,
  which covers the vehicle's acceleration error and, for a moving target, its unknown acceleration (the target's
  velocity a random walk);
* update with the scaled ray: ``H = (1, 0)``, ``R_meas = LTEST_MEAS_UNC * dist_bottom^2`` (a bearing noise
  turns into a position noise growing with the height), a normalised-innovation gate (chi-square, 1 dof);
* ``LTEST_MODE`` *moving*: the above; *static* (target velocity 0): the relative velocity is minus the vehicle's
  own NED velocity, so the vehicle's navigation velocity (GNSS-aided in PX4, where the stationary mode couples
  the two filters; here a simulated velocity measurement of ``nav_velocity_noise``) is fused as a measurement of
  ``-r_dot``.  On a moving deck that model is wrong by the deck's speed -- as documented for PX4, the stationary
  mode is for stationary targets.

The platform's attitude and IMU are unknown to it: the estimate has no relative attitude (``R = None``) and
the guidance then feeds gravity forward and holds its heading.  The height above the deck comes from the
vehicle's own height filter (the same two-state filter on the down axis, driven by the NED acceleration and
corrected by the rangefinder -- in PX4 this is the navigation filter's range-aided height, not the target
estimator), ``dist_bottom = range * cos(tilt)`` with the onboard tilt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .estimators import Estimator

Array = np.ndarray
GRAVITY = 9.81
E3 = np.array([0.0, 0.0, 1.0])
LTE_MODES = ("moving", "static")


@dataclass(frozen=True)
class LTEParams:
    """Parameters of :class:`LTEEstimator` (the PX4 parameter each stands for in brackets).

    ``mode`` [LTEST_MODE]: ``"moving"`` or ``"static"``; ``acc_unc`` [LTEST_ACC_UNC] variance of the white
    acceleration noise (m/s^2)^2; ``meas_unc`` [LTEST_MEAS_UNC] relative measurement variance (m/m)^2, the
    position variance is ``meas_unc * dist_bottom^2``; ``pos_unc_in`` [LTEST_POS_UNC_IN] m^2 and ``vel_unc_in``
    [LTEST_VEL_UNC_IN] (m/s)^2 initial variances; ``timeout`` [LTEST_BTOUT] s without a measurement after which
    the estimate is not valid.  ``gate``: normalised innovation squared beyond which a measurement is rejected
    (per axis, chi-square 1 dof; 0 = no gate); ``max_rejections``: consecutive rejections after which the
    filter is re-initialised at the next measurement.  The vehicle's height filter: ``height_acc_unc``
    (m/s^2)^2, rangefinder timeout ``range_timeout`` s.  ``nav_velocity_noise`` is the sigma (m/s) of the
    vehicle's own NED velocity used in the static mode.

    Defaults: ``acc_unc`` and ``meas_unc`` tuned on development seeds (campaign seed 100, 20 runs each of
    ``ship-ss4`` and ``ship-ss5``, grid ``acc_unc`` in {0.5, 2, 8}, ``meas_unc`` in {5e-4, 3e-3}: every point
    landed 38-40 of 40; this one 40 of 40 with the smallest touchdown p95 over both decks); ``pos_unc_in`` and
    ``vel_unc_in`` are the hand-over estimate's spreads (1 m, 0.3 m/s per axis)."""

    mode: str = "moving"
    acc_unc: float = 2.0
    meas_unc: float = 5e-4
    pos_unc_in: float = 1.0
    vel_unc_in: float = 0.1
    timeout: float = 2.0
    gate: float = 25.0
    max_rejections: int = 15
    height_acc_unc: float = 2.0
    range_timeout: float = 0.5
    nav_velocity_noise: float = 0.1
    #: the attitude the vehicle flies and rotates its measurements with: ``"navigation"`` (a GNSS-aided
    #: filter, PX4's EKF2; ``LandingSensors.nav_*``) or ``"onboard"`` (the complementary filter on the IMU alone,
    #: the attitude relnav's vehicle has: the same sensors as relnav)
    attitude: str = "navigation"

    def __post_init__(self) -> None:
        if self.mode not in LTE_MODES:
            raise ValueError(f"lte.mode must be one of {', '.join(LTE_MODES)}, got {self.mode!r}")
        for name in ("acc_unc", "meas_unc", "pos_unc_in", "vel_unc_in", "timeout", "height_acc_unc", "range_timeout"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"lte.{name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.gate) and self.gate >= 0) or self.max_rejections < 1:
            raise ValueError("lte.gate must be >= 0 and lte.max_rejections >= 1")
        if not (math.isfinite(self.nav_velocity_noise) and self.nav_velocity_noise > 0):
            raise ValueError("lte.nav_velocity_noise must be > 0")
        if self.attitude not in ("navigation", "onboard"):
            raise ValueError(f"lte.attitude must be 'navigation' or 'onboard', got {self.attitude!r}")


@dataclass(frozen=True)
class AxisKF:
    """One axis: state ``x = (r, r_dot)`` and its 2x2 covariance ``P`` (immutable: each step returns a new one)."""

    x: Array
    P: Array

    @classmethod
    def init(cls, r: float, r_dot: float, pos_var: float, vel_var: float) -> AxisKF:
        return cls(np.array([r, r_dot], dtype=float), np.diag([pos_var, vel_var]).astype(float))

    def predict(self, dt: float, u: float, q: float) -> AxisKF:
        """Constant-velocity prediction with input acceleration ``u`` and white acceleration noise of variance
        ``q`` over ``dt`` (``G = (dt^2/2, dt)``, ``P <- F P F^T + G G^T q``)."""
        if dt <= 0:
            return self
        F = np.array([[1.0, dt], [0.0, 1.0]])
        G = np.array([0.5 * dt * dt, dt])
        return AxisKF(F @ self.x + G * u, F @ self.P @ F.T + np.outer(G, G) * q)

    def update(self, z: float, var: float, index: int = 0, gate: float = 0.0) -> tuple[AxisKF, bool, float]:
        """Scalar update of component ``index`` with measurement ``z`` of variance ``var``; ``(new, accepted,
        normalised innovation squared)`` -- rejected (unchanged) when the NIS exceeds ``gate`` (> 0)."""
        innov = z - self.x[index]
        S = self.P[index, index] + var
        nis = innov * innov / S
        if gate > 0 and nis > gate:
            return self, False, nis
        K = self.P[:, index] / S
        x = self.x + K * innov
        IKH = np.eye(2)
        IKH[:, index] -= K
        P = IKH @ self.P @ IKH.T + np.outer(K, K) * var  # Joseph form: stays symmetric positive definite
        return AxisKF(x, P), True, nis


class LTEEstimator(Estimator):
    """PX4-structure landing target estimator behind the landing loop's estimator interface (see the module
    docstring).  Inputs: ``add_onboard`` (the onboard attitude and the body specific force, i.e. the NED
    acceleration, and the vehicle's NED velocity for the static mode), ``add_range`` (the rangefinder),
    ``add_vision`` (the bearing; normals and pose ranges are not used); ``onboard_attitude`` before each
    ``estimate`` so that the body-frame output uses the controller's attitude."""

    name = "lte"
    #: the vehicle has no platform IMU here (the controller feeds gravity forward)
    uses_platform = False

    def __init__(self, params: LTEParams, p_BC: Array, xi0: Array, v0: Array) -> None:
        self.p = params
        self.p_BC = np.asarray(p_BC, dtype=float)
        self._xi0, self._v0 = np.asarray(xi0, float), np.asarray(v0, float)
        self.kf: list[AxisKF] | None = None  # north, east
        self.kz: AxisKF | None = None  # vehicle height filter (down axis: r_z = height above the deck)
        self.t: float = math.nan
        self.Q = np.eye(3)
        self.a_L = np.zeros(3)
        self.v_nav: Array | None = None
        self.t_meas = -math.inf  # last accepted bearing
        self.t_range = -math.inf
        self.measured = False  # a bearing has initialised the position
        self.rejections = 0
        self.accepted = 0
        self.rejected = 0
        self.last_nis = (math.nan, math.nan)

    # ------------------------------------------------------------------------------------------ inputs
    def add_onboard(self, t: float, Q_hat: Array, acc_B: Array, v_ned: Array | None = None) -> None:
        """Predict to ``t`` with the NED acceleration of the onboard filter, ``Q_hat a_B + g e3``."""
        self.Q = np.asarray(Q_hat, dtype=float)
        self.a_L = self.Q @ np.asarray(acc_B, float) + GRAVITY * E3
        self.v_nav = None if v_ned is None else np.asarray(v_ned, float)
        if self.kf is None:
            # before the first bearing: the hand-over estimate (as the other estimators), position variance
            # pos_unc_in; the first bearing re-initialises the position (PX4 initialises at the first report)
            r0 = -(self.Q @ self._xi0)
            rd0 = -(self.Q @ self._v0)
            self.kf = [AxisKF.init(r0[i], rd0[i], self.p.pos_unc_in, self.p.vel_unc_in) for i in (0, 1)]
            self.kz = AxisKF.init(r0[2], rd0[2], self.p.pos_unc_in, self.p.vel_unc_in)
            self.t = t
            return
        self._predict(t)
        if self.p.mode == "static" and self.v_nav is not None:
            var = self.p.nav_velocity_noise**2
            self.kf = [self.kf[i].update(-float(self.v_nav[i]), var, index=1)[0] for i in (0, 1)]

    def _predict(self, t: float) -> None:
        dt = t - self.t
        if self.kf is None or self.kz is None or dt <= 0:
            return
        u = -self.a_L
        self.kf = [self.kf[i].predict(dt, float(u[i]), self.p.acc_unc) for i in (0, 1)]
        self.kz = self.kz.predict(dt, float(u[2]), self.p.height_acc_unc)
        self.t = t

    def add_range(self, t: float, range_m: float, sigma: float) -> None:
        """A rangefinder reading along the body z axis: ``dist_bottom = range cos(tilt)`` corrects the height."""
        if self.kz is None:
            return
        self._predict(t)
        cos_tilt = float(self.Q[2, 2])
        if cos_tilt < 0.5:
            return
        h = range_m * cos_tilt
        self.kz = self.kz.update(h, (sigma * cos_tilt) ** 2)[0]
        self.t_range = t

    def onboard_attitude(self, Q_hat: Array) -> None:
        """The onboard attitude at the control instant (the output is expressed in its body frame)."""
        self.Q = np.asarray(Q_hat, dtype=float)

    def add_vision(
        self,
        t: float,
        bearing: Array | None,
        normal: Array | None,
        range_m: float | None = None,
        range_sigma: float | None = None,
        bearing_cov: Array | None = None,
        normal_cov: Array | None = None,
    ) -> None:
        """A bearing (pad centre -> camera, body frame) fused at its arrival with the current attitude and
        height, as the PX4 module does with a sensor report (no latency compensation)."""
        if bearing is None or self.kf is None or self.kz is None or self.t_now_range() is None:
            return
        h = float(self.kz.x[0])  # vehicle height above the deck (r_z of the target)
        cam_L = self.Q @ self.p_BC  # camera relative to the vehicle centre, NED
        d = -(self.Q @ np.asarray(bearing, float))  # camera -> pad, NED
        h_cam = h - cam_L[2]
        if d[2] < 0.2 or h_cam <= 0:  # the ray must point down towards the deck
            return
        r = cam_L + d * (h_cam / d[2])  # the ray scaled to the height: target relative to the vehicle
        var = self.p.meas_unc * h * h
        if not self.measured or self.rejections >= self.p.max_rejections:
            pv = self.p.pos_unc_in
            self.kf = [
                AxisKF(np.array([r[i], self.kf[i].x[1]]), np.diag([min(pv, var + 1e-4), self.kf[i].P[1, 1]]))
                for i in (0, 1)
            ]
            self.measured, self.rejections, self.t_meas = True, 0, self.t
            return
        new = [self.kf[i].update(float(r[i]), var, gate=self.p.gate) for i in (0, 1)]
        self.last_nis = (new[0][2], new[1][2])
        if new[0][1] and new[1][1]:
            self.kf = [new[0][0], new[1][0]]
            self.rejections = 0
            self.accepted += 1
            self.t_meas = self.t
        else:
            self.rejections += 1
            self.rejected += 1

    def t_now_range(self) -> float | None:
        """Time of the last rangefinder reading within ``range_timeout`` of the filter time, else None."""
        return self.t_range if self.t - self.t_range <= self.p.range_timeout else None

    # ------------------------------------------------------------------------------------------ output
    def state_ned(self, t: float) -> tuple[Array, Array]:
        """Target relative to the vehicle and its rate (NED, ``p_T - p_B``), extrapolated to ``t``."""
        assert self.kf is not None and self.kz is not None
        dt = max(0.0, t - self.t)
        kfs = [*self.kf, self.kz]
        r = np.array([k.x[0] + k.x[1] * dt for k in kfs])
        rd = np.array([k.x[1] for k in kfs])
        return r, rd

    def estimate(self, t: float) -> tuple[Array | None, Array, Array, bool] | None:
        """``(None, xi, v, valid)``: no relative attitude; ``xi = -Q_hat^T r`` (vehicle relative to the pad,
        body), ``v = -Q_hat^T r_dot``; valid while a bearing was accepted within ``timeout`` and the
        rangefinder is fresh."""
        if self.kf is None:
            return None
        r, rd = self.state_ned(t)
        valid = self.measured and (t - self.t_meas) <= self.p.timeout and (t - self.t_range) <= self.p.range_timeout
        return None, -(self.Q.T @ r), -(self.Q.T @ rd), bool(valid)


def deck_range(p_B: Array, Q_B: Array, p_T: Array, Q_T: Array) -> float:
    """Distance along the body z axis from the vehicle centre to the deck plane (inf when the beam does not hit
    it: pointing away or parallel)."""
    n = Q_T[:, 2]
    b = Q_B[:, 2]
    den = float(b @ n)
    if den <= 1e-6:
        return math.inf
    s = float((p_T - p_B) @ n) / den
    return s if s > 0 else math.inf


__all__ = ["AxisKF", "LTEEstimator", "LTEParams", "LTE_MODES", "deck_range"]
