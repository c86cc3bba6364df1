"""Noise-aware gains: ``relnav.tuned_gains`` (docs/real-sensors.md).

The paper's gains (§5) are tuned for convergence speed on noise-free data.  With the sensors' noise known, the
same observers can be tuned so that their Riccati matrix ``P`` is the covariance of the error (a Kalman-Bucy
reading of the Riccati observer) and the attitude gain is the steady-state Kalman gain of the tilt:

* relative attitude rate noise density (both IMUs alike): ``q = 2 gyro_noise^2``;
* the normal is a tilt measurement with noise density ``r = normal_noise^2 / vision_rate``; for ``eps_dot = w``,
  ``y = eps + n`` the steady-state Kalman filter has bandwidth ``sqrt(q / r)`` and error variance
  ``p_t = sqrt(q r)`` per axis; the attitude filter's tilt error decays at ``2 k_R``, so ``k_R = sqrt(q / r) / 2``;
* the velocity model ``v_dot = ... + a_B - R_hat^T a_T`` sees both accelerometers' noise and the tilt error
  times ``|a_T| ~ g``; the latter is coloured (correlation time ``1 / (2 k_R)``), entered as a white density of
  the same low-frequency power ``2 p_t g^2 / (2 k_R)``, the correlation time capped at ``TILT_NOISE_HORIZON``:
  ``s_v gamma = 2 accel_noise^2 + 2 g^2 p_t min(1 / (2 k_R), TILT_NOISE_HORIZON)`` at convergence, where
  ``gamma ~ g^2 gamma_floor`` (the §5 rule is kept: it inflates the velocity noise while the
  attitude has not converged, which large initial errors need);
* the bearing enters with its declared per-sample noise (``bearing_noise``: covariance ``(|xi_hat| sigma)^2``);
* the coupled observer's yaw state is a random walk of density ``q`` (``s_theta``), raised to ``S_THETA_MIN``
  (``s_theta_adapt``) by the share of the bearing innovations the model does not explain (``core.yaw_noise``); with
  bias estimation the relative yaw-rate bias is a Riccati state (``yaw_rate_bias_state``); with
  ``initial_yaw_unknown`` its prior is that of an unknown yaw (``P0_THETA = pi^2 / 3``);
* both observers take the normal's gain from the attitude-error covariance (``kalman_attitude``): the tilt's Kalman
  fraction, large while the tilt is uncertain and the Kalman gain at convergence, never below ``0.05 k_R`` (so
  Lemma 1's almost-global convergence stands), and near convergence the yaw row of the Kalman gain; the coupled
  observer's yaw variance there is its Riccati's (issue 26: with the fixed Kalman-Bucy ``k_R`` of the tilt,
  ~0.1 rad/s for consumer sensors, its attitude error grew from 15 to 42 degrees on a rolling deck);
* the cascade observer has no yaw state: the yaw row of its normal's Kalman gain (non-zero where the platform's
  rotation correlates the yaw with the tilt) is how it learns the yaw; with bias estimation (or ``estimate_bias`` not said) its velocity
  noise counts the yaw error as a share of the tilt variance (``CASCADE_YAW_FACTOR``) and it keeps the
  bias-compensated pseudo-linear bearing output with gain ``CASCADE_D`` (long runs, see there); without, its
  output is linearised near convergence and the attitude error enters the velocity noise through the platform's
  specific force (``attitude_noise_tau = CASCADE_ATTITUDE_TAU``); the constants' figures are in docs/real-sensors.md.

The gates and the tilt variance ``p_tilt`` get the same noise figures.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

from .errors import InputError

G = 9.81
#: the gamma rule of §5 is kept (it inflates the velocity noise while the normal disagrees with the estimate, which
#: is what lets large initial attitude errors converge); ``s_v`` is scaled so that ``s_v gamma`` is the noise
#: density at convergence (``gamma = |a_T|^2 (1 - e3^T R_hat eta + floor) ~ g^2 floor`` there)
GAMMA_FLOOR = 1e-2
#: floor of the coupled observer's yaw random walk while the bearings disagree [rad^2/s]: with the gyro-noise value
#: alone the yaw state locks before a large initial yaw error is removed; applied through the NIS
#: (``s_theta_adapt``) it switches off at convergence, where a fixed floor would make ``P`` conservative
#: (figures: docs/real-sensors.md, "Constants of tuned_gains")
S_THETA_MIN = 1e-4
#: the coupled observer's prior variance of the yaw state when the initial yaw is unknown (``initial_yaw_unknown``)
#: [rad^2]: that of a yaw error uniform on the circle, pi^2 / 3 (the paper's 0.1 rad^2 is over-confident about a
#: large initial yaw error and slow to remove it).  Not the default: from a good initial attitude it is a wrong
#: prior, and the first noisy bearings then knock the yaw off
P0_THETA = math.pi**2 / 3.0
#: longest correlation time [s] with which the tilt error enters the velocity noise as white (``s_v``): the
#: error of a fixed-gain tilt filter of bandwidth ``2 k_R`` is correlated over ``1 / (2 k_R)``, and its white
#: equivalent (the same low-frequency power, ``2 p_t g^2 / (2 k_R)``) holds only on longer time scales.  With precise
#: gyros and a noisy normal that time is minutes (tactical IMU, normal 1.7 deg at 5 Hz: 270 s), while the bearings
#: fix the range and velocity over seconds, where the error acts as a near-constant tilt of variance ``p_t``; the
#: white equivalent then overstated the velocity noise ~50-fold (the range wandered by metres where the EKF holds
#: it).  Chosen on the bank's development draws (seeds 0-199, tuned_gains from each draw's datasheet; coupled
#: observer without biases diverged on 28 of its 77 judged draws against 35 unbounded, 32 / 30 / 29 at 2 / 10 /
#: 20 s; docs/robustness.md)
TILT_NOISE_HORIZON = 5.0
#: nominal range for the gyro-noise term of ``s_xi`` (``xi_dot = -omega_B x xi + v``) [m]
NOMINAL_RANGE = 5.0
#: the cascade observer learns the yaw only through the platform's rotation (eq. PE eta), so with the paper's fixed
#: gain its best ``k_R`` is not the tilt's Kalman gain: the cascade's ``k_R`` is the Kalman one clipped to this
#: range, the fixed gain used without ``kalman_attitude`` (and for its floor)
CASCADE_K_R = (0.5, 1.0)
#: with the paper's fixed gain (``tuned_gains(..., kalman_attitude=False)``) the cascade's attitude error in the
#: velocity model, tilt *and* yaw (which it cannot estimate in the Riccati part), counts this many times the tilt
#: variance in ``s_v``: the value that puts the position NEES in its band
CASCADE_YAW_FACTOR_FIXED = 2.0
#: with ``kalman_attitude`` and bias estimation (the compensated pseudo-linear output): that share is this many tilt
#: variances, chosen for the position NEES.  The geometric share below fits the short runs as well but not the
#: 10-minute runs with biases, which ``P_att`` does not contain
CASCADE_YAW_FACTOR = 7.0
#: with ``kalman_attitude`` and no bias estimation (the output linearised near convergence) that share is
#: ``attitude_noise_tau`` instead, from ``P_att`` and the platform's specific force (its geometry: a yaw error counts
#: only while ``a_T`` has a component across the yaw axis): its correlation time [s], chosen for the position NEES
#: (a white noise for a coloured error: more of it helps the gain and inflates P)
CASCADE_ATTITUDE_TAU = 0.4
#: the cascade keeps the pseudo-linear bearing output everywhere (``linearize_deg = 0``) with the bias
#: compensation, and this gain ``D``: on 10-minute runs with accelerometer-bias estimation the output linearised
#: at the prediction lets the range drift outwards along the unobservable (range, radial accelerometer bias) mode
#: of a steady circle, which the compensated pseudo-linear form holds; with a larger D the pseudo-linear bias
#: outgrows its first-order compensation (docs/real-sensors.md)
CASCADE_D = 100.0


def _positive(x: Any, name: str) -> float:
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        raise InputError(f"must be a number, got {x!r}"[:120], where=name)
    try:
        v = float(x)
    except OverflowError:
        raise InputError("number too large", where=name) from None
    if not math.isfinite(v) or v <= 0:
        raise InputError(f"must be a finite number > 0, got {x!r}", where=name)
    return v


#: consecutive rejections after which the gates force a sample in (``ObserverParams.gate_reacquire``, whose
#: default is 20), with ``gating``: chosen on the scenario bank's development draws 0-199 (judged draws diverged,
#: coupled without / with biases, cascade without / with: 11 / 14 / 2 / 2 at 20, 14 / 11 / 1 / 1 at 10,
#: 9 / 9 / 1 / 1 at 5, 10 / 14 / 1 / 2 at 3).  A run of k independent outliers at the bank's rates (up to 2 %) has
#: probability below 1e-8 at k = 5, while a tilt or position error the covariance does not cover (a gyro-bias
#: drift, a wrong attitude's push) is re-acquired within 5 frames instead of 20 (3 s at 7 Hz)
GATE_REACQUIRE = 5


def tuned_gains(
    observer: str,
    *,
    gyro_noise: float,
    accel_noise: float,
    bearing_noise: float,
    normal_noise: float,
    vision_rate: float,
    initial_yaw_unknown: bool = False,
    initial_yaw_std: float | None = None,
    kalman_attitude: bool | None = None,
    estimate_bias: bool | None = None,
    gyro_bias: float | None = None,
    accel_bias: float | None = None,
    gyro_bias_rw: float | None = None,
    accel_bias_rw: float | None = None,
    gating: bool = True,
) -> dict[str, Any]:
    """Constructor overrides (``ObserverParams`` field -> value) of ``"cascade"`` or ``"coupled"`` for sensors of
    the given noise: ``gyro_noise`` [rad/s/sqrt(Hz)] and ``accel_noise`` [m/s^2/sqrt(Hz)] are each IMU's own
    white-noise density (the two IMUs alike), ``bearing_noise``/``normal_noise`` the per-axis angular sigma of one
    vision sample [rad], ``vision_rate`` [Hz].  Use as ``CascadeObserver(**tuned_gains("cascade", ...))`` or
    ``ObserverParams.cascade(**tuned_gains(...))``; see the module docstring for the derivation.
    ``initial_yaw_unknown`` (coupled observer): the yaw state's prior is that of an unknown yaw, ``P0_THETA``
    (``pi^2 / 3``), instead of the paper's 0.1 rad^2: use it when the initial relative yaw is not known (no
    ``R0``, or an ``R0`` whose yaw is a guess).
    ``initial_yaw_std`` (coupled observer) [rad]: the standard deviation of the initial relative yaw error when it
    is known (a compass, a previous fix, a known initial-error law): the yaw state's prior ``p0_theta`` is its
    square instead of the paper's 0.1 rad^2 (~18 deg), which from a good initial yaw lets the first noisy bearings
    knock it off where the yaw information is weak.  Not with ``initial_yaw_unknown``; no effect on the cascade
    (no yaw state).
    ``kalman_attitude`` (default True, both observers): the normal's gain from the attitude-error covariance
    (``ObserverParams.kalman_attitude``): large while the attitude is uncertain, the Kalman gain at convergence,
    never below ``0.05 k_R`` (Lemma 1's almost-global convergence stands); for the coupled observer the yaw
    variance it uses is its Riccati's. False keeps the paper's fixed gain (for the cascade tuned for it: ``k_R``
    within ``CASCADE_K_R``, ``CASCADE_YAW_FACTOR_FIXED``).
    ``estimate_bias``: whether the run estimates the IMU biases; when given (True or False) it is in the returned
    overrides, so the dict is the complete configuration.  ``None`` (not said) returns no ``estimate_bias`` (the
    constructor's default, off) but tunes as if biases may be estimated: for the cascade, the bias-compensated
    pseudo-linear output with ``CASCADE_D``, which holds the range on long runs where the range and an
    accelerometer bias trade; ``False`` linearises the cascade's output near convergence, the more accurate.
    With biases estimated the coupled observer carries the relative yaw-rate bias as a Riccati state
    (``yaw_rate_bias_state``): without it its yaw lags a yaw-rate bias by ``bias / gain``.
    Datasheet bias figures (optional; the defaults are the consumer preset's, ``relnav.sim.noise``):
    ``gyro_bias`` [rad/s] and ``accel_bias`` [m/s^2], the turn-on bias (1 sigma per axis) -> ``p0_bg``,
    ``p0_ba``; ``gyro_bias_rw`` [rad/s^2/sqrt(Hz)] and ``accel_bias_rw`` [m/s^3/sqrt(Hz)], the bias random walk
    (or bias instability read as one) -> ``s_bg``, ``s_ba``.  They are returned only when given.
    ``gating`` (default True): the chi-square gates of the vision (outliers, flipped normals, re-acquisition;
    ``ObserverParams.gating``) with the declared noise: a detector produces outliers, and on held-out bank draws
    with outliers or flipped normals the ungated configuration diverged two to three times as often
    (docs/robustness.md); ``False`` for vision known to be clean (the gates' 0.1 % false rejections are then a
    small loss).
    """
    if observer not in ("cascade", "coupled"):
        raise InputError(f"observer must be 'cascade' or 'coupled', got {observer!r}"[:120], where="observer")
    g_d = _positive(gyro_noise, "gyro_noise")
    a_d = _positive(accel_noise, "accel_noise")
    s_b = _positive(bearing_noise, "bearing_noise")
    s_n = _positive(normal_noise, "normal_noise")
    f = _positive(vision_rate, "vision_rate")
    if not isinstance(initial_yaw_unknown, bool):
        raise InputError("must be True or False", where="initial_yaw_unknown")
    yaw_std = None if initial_yaw_std is None else _positive(initial_yaw_std, "initial_yaw_std")
    if yaw_std is not None and initial_yaw_unknown:
        raise InputError("give initial_yaw_unknown=True or initial_yaw_std, not both", where="initial_yaw_std")
    if yaw_std is not None and yaw_std > math.pi:
        raise InputError(f"must be <= pi rad, got {initial_yaw_std!r}", where="initial_yaw_std")
    if kalman_attitude is not None and not isinstance(kalman_attitude, bool):
        raise InputError("must be True, False or None", where="kalman_attitude")
    if estimate_bias is not None and not isinstance(estimate_bias, bool):
        raise InputError("must be True, False or None", where="estimate_bias")
    if not isinstance(gating, bool):
        raise InputError("must be True or False", where="gating")
    bias_figures = {}
    for name, value, field, lo in (
        ("gyro_bias", gyro_bias, "p0_bg", 1e-12),
        ("accel_bias", accel_bias, "p0_ba", 1e-12),
        ("gyro_bias_rw", gyro_bias_rw, "s_bg", 1e-24),
        ("accel_bias_rw", accel_bias_rw, "s_ba", 1e-24),
    ):
        if value is not None:  # a variance (density) from the 1-sigma figure; floored where the observer needs > 0
            bias_figures[field] = max(_positive(value, name) ** 2, lo)
    kalman = kalman_attitude is not False
    linearised = observer == "cascade" and estimate_bias is False
    q = 2.0 * g_d**2
    r = s_n**2 / f
    k_R = 0.5 * math.sqrt(q / r)
    yaw = 1.0
    if observer == "cascade":  # no yaw state in the Riccati part: count the yaw error in the velocity noise
        # (with kalman_attitude and no bias estimation by its geometry, attitude_noise_tau, instead of s_v)
        yaw = (0.0 if linearised else CASCADE_YAW_FACTOR) if kalman else CASCADE_YAW_FACTOR_FIXED
        if not kalman:  # the fixed gain at its best for the cascade (its tilt loop at that gain below)
            k_R = min(max(k_R, CASCADE_K_R[0]), CASCADE_K_R[1])
    K = 2.0 * k_R
    p_t = (q + K * K * r) / (2.0 * K)  # steady tilt variance of the fixed-gain loop (sqrt(q r) at the optimum)
    # the tilt error as a white velocity noise of its low-frequency power over at most TILT_NOISE_HORIZON
    tau_c = min(0.5 / k_R, TILT_NOISE_HORIZON)
    s_v = 2.0 * a_d**2 + yaw * G**2 * p_t * 2.0 * tau_c
    if kalman and observer == "cascade":  # k_R is then only the floor of the Kalman fraction: the fixed gain's best
        k_R = min(max(k_R, CASCADE_K_R[0]), CASCADE_K_R[1])
    out: dict[str, Any] = dict(
        k_R=k_R,
        kalman_attitude=kalman,
        gamma_rule=True,
        gamma_floor=GAMMA_FLOOR,
        s_v=s_v / (G**2 * GAMMA_FLOOR),
        s_xi=q * NOMINAL_RANGE**2,
        bearing_noise=s_b,
        gate_bearing_noise=s_b,
        normal_noise=s_n,
        gyro_noise_density=math.sqrt(q),
        gating=gating,
    )
    if gating:
        out["gate_reacquire"] = GATE_REACQUIRE
    if observer == "coupled":
        # the yaw random walk is the gyros' q; the floor only while the bearings disagree (s_theta_adapt)
        out["s_theta"] = q
        out["s_theta_adapt"] = max(S_THETA_MIN - q, 0.0)
        # with biases, the relative yaw-rate bias as a Riccati state: without it the yaw lags a yaw-rate bias by
        # bias / gain, which with the noise-aware (small) yaw noise diverges on a level, turning rover
        # (docs/robustness.md).  Without bias estimation the field has no effect
        out["yaw_rate_bias_state"] = estimate_bias is not False
        if initial_yaw_unknown:
            out["p0_theta"] = P0_THETA
        elif yaw_std is not None:  # floored as ObserverParams requires
            out["p0_theta"] = max(yaw_std**2, 1e-12)
    else:
        if kalman and linearised:
            out["attitude_noise_tau"] = CASCADE_ATTITUDE_TAU
        if not linearised:
            out.update(linearize_deg=0.0, D=CASCADE_D)
    out.update(bias_figures)
    if estimate_bias is not None:
        out["estimate_bias"] = estimate_bias
    return out


__all__ = ["GATE_REACQUIRE", "TILT_NOISE_HORIZON", "tuned_gains"]
