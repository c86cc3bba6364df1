"""Observer gains and options (paper §5 defaults) as frozen dataclasses."""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InputError
from .validation import MAX_POSITION


def _vec3(x: Any, name: str) -> np.ndarray:
    from .validation import vec3

    return np.array(vec3(x, name))


#: upper limit of ``max_imu_gap`` [s]: beyond this the held-IMU propagation is meaningless and P loses precision
MAX_IMU_GAP = 10.0


#: upper limit of the prior variances ``p0_*``: P's Joseph update in double precision loses its positive
#: definiteness with priors some 1e30 times the measurement noise (a diagonal entry can turn negative)
MAX_P0 = 1e8
#: the coupled observer's least yaw random-walk density [rad^2/s] with the yaw-rate bias state and the compensated
#: pseudo-linear output when ``s_theta_adapt`` is 0 (tuning.S_THETA_MIN; below it that combination diverged on
#: paper-cascade's 10-minute runs, docs/real-sensors.md "Tried later")
SAFE_YAW_NOISE = 1e-4

#: upper limits of the noise figures, far beyond any sensor (a density of 1e300 made every step non-finite, so the
#: observer refused every sample): angular sigmas [rad], densities as MAX_P0, the gyro density [rad/s/sqrt(Hz)]
#: The rates (``k_R``, ``ups_leak`` [1/s]) and times (``max_vision_dt``, ``nis_tau``, ``bias_excitation_tau`` [s])
#: are bounded so that their products with a time step stay finite and meaningful (``k_R = 1e308`` made
#: ``2 k_R dt`` infinite and ``inf * 0`` NaN at the first normal): a rate of 1e6 /s is a microsecond time constant,
#: far beyond any camera or IMU rate; a time constant of 1e6 s is eleven days
_UPPER = {
    "normal_noise": 10.0,
    "bearing_noise": 10.0,
    "gate_bearing_noise": 10.0,
    "gyro_noise_density": 10.0,
    "s_xi": MAX_P0,
    "s_v": MAX_P0,
    "s_theta": MAX_P0,
    "s_theta_adapt": MAX_P0,
    "s_bg": MAX_P0,
    "s_ba": MAX_P0,
    "range_sigma": 1e5,
    "attitude_noise_tau": 1e3,
    "D": MAX_P0,
    "gamma_floor": 1e3,
    "init_range": 1e5,
    "k_R": 1e6,
    "ups_leak": 1e6,
    "max_vision_dt": 1e3,
    "nis_tau": 1e6,
    "bias_excitation_tau": 1e6,
    "range_excitation_tau": 1e6,
    "linearize_deg": 180.0,
    "gate_tilt_sigma_deg": 180.0,
    "gate_chi2": 1e12,
    "range_gate_chi2": 1e12,
}

#: lower limits of the positive gains whose reciprocal enters the step maths: ``(D dt)^-1`` with dt >= 1e-9 s
#: stays below 1e21 (a bearing of no weight, not an overflow), and ``P0`` entries at least 1e-12 keep ``P``'s
#: condition number within what double precision can hold against the other states (``MAX_P0 / 1e-12 = 1e20``)
_LOWER = {
    "D": 1e-12,
    "p0_xi": 1e-12,
    "p0_v": 1e-12,
    "p0_theta": 1e-12,
    "p0_bg": 1e-12,
    "p0_ba": 1e-12,
    "nis_tau": 1e-9,
    "bias_excitation_tau": 1e-9,
    "max_vision_dt": 1e-9,
}

#: largest ``gate_reacquire`` (a count of consecutive samples; stored as a 64-bit integer in the compiled kernel)
MAX_GATE_REACQUIRE = 10**9

#: the boolean fields of ObserverParams
_FLAGS = (
    "coupled",
    "gamma_rule",
    "estimate_bias",
    "gating",
    "bearing_bias_compensation",
    "ups_transport_shrink",
    "bias_excitation_gate",
    "kalman_attitude",
    "yaw_rate_bias_state",
)


@dataclass(frozen=True)
class ObserverParams:
    """Gains of the cascade (§4.1-4.3) and coupled (§4.4) observers, continuous-time.

    ``S(t) = diag(s_xi I3, s_v * gamma(t) I3[, s_theta])`` with
    ``gamma = |a_T|^2 (1 - e3^T R_hat eta + gamma_floor)`` (§5); set ``gamma_rule=False`` for a constant
    ``S = diag(s_xi I3, s_v I3[, s_theta])``.  ``D`` is the inverse measurement-noise density of the bearing
    (a scalar times I3); a bearing sample standing for ``dt`` seconds is fused with covariance ``(D dt)^-1``.
    """

    coupled: bool = False
    k_R: float = 2.5
    D: float = 50.0
    p0_xi: float = 2.0
    p0_v: float = 2.0
    p0_theta: float = 0.1
    s_xi: float = 0.005
    s_v: float = 0.01
    s_theta: float = 0.001
    #: extra yaw random-walk density while the bearings disagree with the estimate (coupled observer) [rad^2/s]:
    #: the density is ``s_theta + s_theta_adapt * max(0, 1 - 2 / nis_lp)``, ``nis_lp`` the bearing's normalised
    #: innovation squared (2 dof) low-passed over ``nis_tau`` s: the fraction of the innovation variance the model
    #: does not explain (covariance matching), 0 at consistency, 1 before any bearing; with ``estimate_bias`` and no
    #: ``yaw_rate_bias_state`` the whole ``s_theta_adapt`` always (core.yaw_noise; docs/real-sensors.md)
    s_theta_adapt: float = 0.0
    nis_tau: float = 2.0
    gamma_rule: bool = True
    gamma_floor: float = 1e-2
    #: range used to initialise ``xi_hat`` along the first bearing when ``xi0`` is not given [m]
    init_range: float = 5.0
    #: a vision sample stands for the time since the previous one, at most this long [s]
    max_vision_dt: float = 0.2
    #: largest gap between IMU samples that is integrated; a longer one is an input error [s]
    max_imu_gap: float = 0.5
    #: camera centre in the body frame (lever arm) [m]; output equation pi_y (xi + p_BC) = 0
    p_BC: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: estimate IMU biases (docs/biases.md): gyro biases by integral terms of the attitude filter, accelerometer
    #: biases as 6 extra states of the Riccati observer
    estimate_bias: bool = False
    #: gyro biases (docs/biases.md): a Kalman covariance ``P_bg`` (6x6) weights their adaptation.  Prior variance
    #: of each gyro-bias component, also the stationary variance of its Gauss-Markov model [(rad/s)^2]
    #: (default (1 deg/s)^2, the consumer preset's turn-on bias spread, relnav.sim.noise)
    p0_bg: float = 3.0e-4
    #: random-walk density of the gyro biases [(rad/s)^2/s] (the process noise of ``P_bg``; default the consumer
    #: preset's bias random walk, 1e-4 rad/s^2/sqrt(Hz))
    s_bg: float = 1e-8
    #: leakage rate of the yaw row of the sensitivity ``Upsilon`` [1/s]: bounds it (by ~2/ups_leak s) where the
    #: yaw-rate bias is unobservable (docs/biases.md)
    ups_leak: float = 0.05
    #: transport ``Upsilon`` with the platform rate's tilt part shrunk by ``|w_xy|^2 / (|w_xy|^2 + p0_bg)``: a
    #: tilt rotation below the gyro-bias prior is indistinguishable from a bias error and must not make the
    #: relative yaw-rate bias look observable (docs/biases.md)
    ups_transport_shrink: bool = True
    #: coupled observer with ``estimate_bias``: a Riccati state for the relative yaw-rate bias about the platform
    #: axis, ``theta_dot = c b_psi``, learnt from the yaw the platform's horizontal force reveals (Assumption 1;
    #: ``c = core.yaw_force_excitation``, also on its bearing-update gain with ``bias_excitation_gate``); without it
    #: the yaw state lags a yaw-rate bias by
    #: ``bias / gain`` (docs/biases.md).  Prior ``2 p0_bg``, random walk ``2 s_bg`` (both gyros)
    yaw_rate_bias_state: bool = True
    #: adapt a bias combination only as far as the motion excites it (docs/biases.md): the gyro-bias gain's
    #: components along the relative yaw-rate bias (seen only through the platform's tilt rotation) and along the
    #: null space of ``[R_hat, -I]`` (seen only through the relative rotation), and the Riccati gain's along the
    #: accelerometer biases' null space ``(R_hat^T d, d)`` (seen only through the relative rotation), are weighted by
    #: ``|w|^2 / (|w|^2 + prior)`` of the low-passed rates that reveal them
    bias_excitation_gate: bool = True
    #: the normal's gain from the attitude-error covariance ``P_att`` instead of the fixed ``k_R``: the tilt's
    #: Kalman fraction ``p_tilt / (p_tilt + normal variance)`` (floored at the rate of ``0.05 k_R``, so Lemma 1's
    #: almost-global convergence stands) in the paper's exact flow, and, while the normal is within
    #: ``core.KALMAN_YAW_DEG`` of its prediction, the yaw row of the Kalman gain (the yaw-tilt correlation that the
    #: platform's rotation builds in ``P_att``); docs/real-sensors.md.  For the coupled observer the yaw variance it
    #: uses is its Riccati's ``P[6, 6]``, given back after the update with theta's covariances scaled alike
    kalman_attitude: bool = False
    #: cascade observer: the attitude error's effect on the velocity model, ``R_hat^T (eps x a_T)``, entered as a
    #: white velocity noise of density ``2 tau R_hat^T a_T^x P_att a_T^x^T R_hat`` (``tau`` its correlation time,
    #: this field [s]; 0: off).  It follows the geometry: a yaw error counts only while the platform's specific
    #: force has a component across its yaw axis (docs/real-sensors.md)
    attitude_noise_tau: float = 0.0
    #: time constant of those low-passed rates [s]
    bias_excitation_tau: float = 1.0
    #: with ``estimate_bias`` and ``bias_excitation_gate``: the window [s] over which the relative specific force
    #: ``a_rel = a_B - R_hat^T a_T`` (low-passed over ``bias_excitation_tau``) must vary for the range to be told
    #: apart from an accelerometer bias along it.  While ``a_rel`` is constant in the body frame (a steady circle
    #: flown heading along the velocity) a UAV accelerometer bias along it trades with a range scale (``lambda xi,
    #: lambda v`` with the bias ``(1 - lambda) a_rel``) and nothing in the bearings tells them apart; any small
    #: systematic pull on the range (the pseudo-linear output's, a misdeclared bearing noise) then moves the
    #: estimate along that mode for as long as the run lasts.  The Riccati gain's components along the mean ``m``
    #: of ``a_rel`` in B (``b_aB``) and of ``R_hat a_rel`` in T (``b_aT``) are deflated as far as the force does not
    #: vary over this window and stands out from a bias error (core.range_bias_excitation; docs/biases.md).  0: off
    range_excitation_tau: float = 10.0
    #: initial covariance and random-walk density of the accelerometer-bias states [(m/s^2)^2, (m/s^2)^2/s]
    p0_ba: float = 0.05
    s_ba: float = 1e-6
    #: bearing noise per tangent axis [rad]; when > 0 a bearing sample is fused with the covariance
    #: (|xi_hat + p_BC| bearing_noise)^2 I3 of its position-equivalent noise (Kalman-Bucy reading of the Riccati
    #: observer, docs/real-sensors.md) instead of (D dt)^-1
    bearing_noise: float = 0.0
    #: with bearing_noise > 0: linearise the bearing output at the prediction when within this angle [deg]
    linearize_deg: float = 10.0
    #: remove the pseudo-linear output's range-shortening bias (E[pi_y] xi = tr(Sigma_y) xi for a noisy bearing)
    #: from each update where the bearing noise is known (``bearing_noise`` > 0 or a frame's ``bearing_cov``):
    #: the bias-compensated pseudo-linear Kalman form (core.bearing_update)
    bearing_bias_compensation: bool = True
    #: outlier gating of vision innovations (chi-square test with 2 degrees of freedom in the tangent plane)
    gating: bool = False
    #: chi-square threshold (2 dof): 13.8 is the 99.9% quantile
    gate_chi2: float = 13.8
    #: after this many consecutive rejections a sample is accepted anyway (re-acquisition; P is re-opened)
    gate_reacquire: int = 20
    #: angular noise of the bearing per tangent axis [rad] assumed by its gate when bearing_noise is 0
    gate_bearing_noise: float = 0.01
    #: the gates test only once the tilt's standard deviation (``P_att``) is below this [deg]: before, the attitude
    #: is far from the regime where the chi-square tests hold, and the position's ``P`` does not know the error a
    #: wrong attitude feeds it (the cascade's second stage takes ``R_hat`` as true), so a Gaussian test rejects
    #: good samples (measured: a 160 deg start with gating let the position run away by 100 m/s while the gates
    #: rejected the normals and bearings that would have fixed it).  The streaming classes' default
    #: ``valid_tilt_sigma_deg``: a sample is tested against the estimate once the estimate could be called valid
    gate_tilt_sigma_deg: float = 10.0
    #: angular noise of the normal per tangent axis [rad], for its gate
    normal_noise: float = 0.02
    #: gyro noise density of both IMUs together [rad/s/sqrt(Hz)]: growth of the tilt variance for the gate
    gyro_noise_density: float = 0.005

    #: default standard deviation of a fused range measurement [m] (add_vision(range=...) without range_sigma)
    range_sigma: float = 0.1
    #: chi-square threshold of the range gate (1 dof; 10.83 is the 99.9% quantile), with ``gating``
    range_gate_chi2: float = 10.83

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name in ("p_BC",) + _FLAGS:
                continue
            val = getattr(self, f.name)
            if isinstance(val, (bool, np.bool_, np.timedelta64, np.datetime64)) or not isinstance(val, numbers.Real):
                raise InputError(f"must be a finite number, got {val!r}"[:120], where=f.name)
            try:
                with np.errstate(over="ignore"):
                    fval = float(val)
            except OverflowError:
                raise InputError(f"number too large: {val!r}"[:80], where=f.name) from None
            except (TypeError, ValueError):
                raise InputError(f"must be a finite number, got {val!r}"[:120], where=f.name) from None
            if not math.isfinite(fval):
                raise InputError(f"must be a finite number, got {val!r}", where=f.name)
            if f.type == "int":
                if not isinstance(val, numbers.Integral):
                    raise InputError(f"must be an integer, got {val!r}", where=f.name)
                object.__setattr__(self, f.name, int(val))
            else:
                object.__setattr__(self, f.name, fval)  # numpy scalars become plain floats
        positive = (
            "k_R",
            "D",
            "p0_xi",
            "p0_v",
            "p0_theta",
            "init_range",
            "max_vision_dt",
            "max_imu_gap",
            "p0_bg",
            "bias_excitation_tau",
            "nis_tau",
            "gate_tilt_sigma_deg",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise InputError(f"must be > 0, got {getattr(self, name)!r}", where=name)
        for name in (
            "attitude_noise_tau",
            "range_excitation_tau",
            "range_sigma",
            "range_gate_chi2",
            "s_xi",
            "s_v",
            "s_theta",
            "s_theta_adapt",
            "gamma_floor",
            "s_bg",
            "ups_leak",
            "p0_ba",
            "s_ba",
            "gate_chi2",
            "normal_noise",
            "gyro_noise_density",
            "bearing_noise",
            "linearize_deg",
            "gate_bearing_noise",
        ):
            if getattr(self, name) < 0:
                raise InputError(f"must be >= 0, got {getattr(self, name)!r}", where=name)
        for name in ("p0_xi", "p0_v", "p0_theta", "p0_bg", "p0_ba"):
            if getattr(self, name) > MAX_P0:
                raise InputError(
                    f"must be <= {MAX_P0:g} (a larger prior loses the precision of P's update), got "
                    f"{getattr(self, name)!r}",
                    where=name,
                )
        for name, bound in _UPPER.items():  # absurd noise figures make every step non-finite
            if getattr(self, name) > bound:
                raise InputError(f"must be <= {bound:g}, got {getattr(self, name)!r}", where=name)
        for name, bound in _LOWER.items():  # so small that a reciprocal overflows or P loses its precision
            if getattr(self, name) < bound:
                raise InputError(f"must be >= {bound:g}, got {getattr(self, name)!r}", where=name)
        if 0.0 < self.bearing_noise < 1e-9:  # (|xi| sigma)^2 underflows: a singular bearing update
            raise InputError(
                f"must be 0 (not declared) or >= 1e-9 rad, got {self.bearing_noise!r}", where="bearing_noise"
            )
        if self.max_imu_gap > MAX_IMU_GAP:
            raise InputError(
                f"must be <= {MAX_IMU_GAP:g} s (longer gaps cannot be integrated: the IMUs are "
                f"the model), got {self.max_imu_gap!r}",
                where="max_imu_gap",
            )
        for name in _FLAGS:
            val = getattr(self, name)
            if not isinstance(val, (bool, np.bool_)):
                raise InputError(f"must be True or False, got {val!r}"[:80], where=name)
            object.__setattr__(self, name, bool(val))
        object.__setattr__(self, "p_BC", tuple(float(x) for x in _vec3(self.p_BC, "p_BC")))
        if max(abs(x) for x in self.p_BC) > MAX_POSITION:
            raise InputError(
                f"the camera lever arm must be within +-{MAX_POSITION:g} m per axis, got {list(self.p_BC)!r}"[:160],
                where="p_BC",
            )
        if self.attitude_noise_tau > 0 and self.coupled:
            raise InputError(
                "the coupled observer's Riccati part models its yaw error; attitude_noise_tau is for "
                "the cascade observer",
                where="attitude_noise_tau",
            )
        if (
            self.has_yaw_rate_bias
            and self.s_theta_adapt == 0.0
            and self.s_theta < SAFE_YAW_NOISE
            and self.linearize_deg == 0.0
            and self.bearing_bias_compensation
            and self.bearing_noise > 0.0
        ):
            # measured unsafe (docs/real-sensors.md, "Tried later"): this combination diverged on paper-cascade
            raise InputError(
                "the coupled observer with the yaw-rate bias state and the compensated pseudo-linear output "
                f"(linearize_deg=0, bearing_noise > 0) needs s_theta >= {SAFE_YAW_NOISE:g} or s_theta_adapt > 0: "
                "with less yaw noise it diverged on 10-minute runs",
                where="s_theta_adapt",
            )
        if not 1 <= self.gate_reacquire <= MAX_GATE_REACQUIRE:
            raise InputError(
                f"must be an integer in [1, {MAX_GATE_REACQUIRE:g}], got {self.gate_reacquire!r}"[:120],
                where="gate_reacquire",
            )

    @property
    def n(self) -> int:
        """Dimension of the Riccati state ``(xi, v[, theta][, b_aB, b_aT][, b_psi])``: 6, 7 with the yaw error of
        the coupled observer, +6 with the accelerometer biases, +1 with the relative yaw-rate bias
        (:attr:`has_yaw_rate_bias`)."""
        return 6 + int(self.coupled) + 6 * int(self.estimate_bias) + int(self.has_yaw_rate_bias)

    @property
    def has_yaw_rate_bias(self) -> bool:
        """Whether the Riccati state ends with the relative yaw-rate bias ``b_psi`` (coupled, ``estimate_bias``,
        ``yaw_rate_bias_state``); its index is ``n - 1``."""
        return self.coupled and self.estimate_bias and self.yaw_rate_bias_state

    @property
    def i_bias(self) -> int:
        """Index of the first accelerometer-bias state (``b_aB`` then ``b_aT``)."""
        return 6 + int(self.coupled)

    @property
    def P0(self) -> np.ndarray:
        d = [self.p0_xi] * 3 + [self.p0_v] * 3 + ([self.p0_theta] if self.coupled else [])
        d += [self.p0_ba] * 6 if self.estimate_bias else []
        d += [2.0 * self.p0_bg] if self.has_yaw_rate_bias else []
        return np.diag(d)

    @classmethod
    def cascade(cls, **overrides: Any) -> "ObserverParams":
        """Paper §5, first scenario: k_R=2.5, P0=2 I6, D=50 I3, S=diag(0.005 I3, 0.01 gamma I3)."""
        return cls.from_overrides(dict(coupled=False), overrides)

    @classmethod
    def coupled_default(cls, **overrides: Any) -> "ObserverParams":
        """Paper §5, second scenario: P0=diag(2 I6, 0.1), D=30 I3, S=diag(0.005 I3, 0.005 gamma I3, 0.001)."""
        return cls.from_overrides(dict(coupled=True, D=30.0, s_v=0.005), overrides)

    @classmethod
    def from_overrides(cls, base: dict[str, Any], overrides: dict[str, Any]) -> "ObserverParams":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise InputError(
                f"unknown gain or option {unknown[0]!r}; known: {', '.join(sorted(names))}", where=unknown[0]
            )
        kw = {**base, **overrides}
        return cls(**kw)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["p_BC"] = list(self.p_BC)
        return d


__all__ = ["ObserverParams"]
