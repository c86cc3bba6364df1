"""Pure step functions of the cascade (§4.1-4.3) and coupled (§4.4) observers.

Everything here is a function of a frozen :class:`ObserverState` and returns a new one; arrays may carry a
leading batch axis (Monte Carlo runs share one time line and one ``ObserverParams``).  This is the readable
reference: ``run_offline(backend="numpy")`` loops over these functions, while the streaming classes, Monte Carlo
and the default ``run_offline`` run their compiled twins in :mod:`relnav.observers.kernel`, which keep the same
helpers under the same names (``tests/test_kernel*.py`` hold them equal to 1e-12).  The record slots both
share (gate counters, thresholds) are declared in :mod:`relnav.observers.layout`.

Discretisation (see docs/conventions.md and the design notes): between two IMU samples the rates and specific
forces are a first-order hold of the samples; rotations are integrated with the exponential of the 4th-order
Magnus vector (exact for a constant rate), ``xi`` and ``v`` in the body frame frozen at the step start, the
Riccati matrix with the exact transition matrix of ``A(t)``.  A vision sample is fused *after* propagating to its
time, in Kalman form with covariance ``(D dt_v)^-1`` for the bearing and with the exact flow of the attitude
innovation over ``dt_v`` for the normal, so the gains keep their continuous-time meaning at any vision rate.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..lie import E3, cross, exp_so3, hat, mv, proj, rotation_between, sym, transpose
from .layout import (
    G_BEARING_OUTLIER,
    G_BEARING_RUN,
    G_NORMAL_FLIPPED,
    G_NORMAL_OUTLIER,
    G_NORMAL_RUN,
    MIN_VISION_DT,
    N_GATE,
    NMAX,
    TILT_VAR0,
)
from .params import ObserverParams

Array = np.ndarray


_mv, _T, _sym = mv, transpose, sym  # short local names for the many products below


@dataclass(frozen=True)
class ImuSample:
    """Both IMUs at one instant: rates [rad/s] and specific forces [m/s^2] in their own body frames."""

    omega_B: Array
    a_B: Array
    omega_T: Array
    a_T: Array

    @staticmethod
    def lerp(t0: float, s0: "ImuSample", t1: float, s1: "ImuSample", t: float) -> "ImuSample":
        """Linear interpolation (the first-order hold) between two samples."""
        if t1 == t0:
            return s1
        u = (t - t0) / (t1 - t0)
        return ImuSample(*(a + u * (b - a) for a, b in zip(dataclasses.astuple(s0), dataclasses.astuple(s1))))


def _f(shape: tuple[int, ...], kind: str = "f8", **kw: object) -> object:
    """A state field with the per-member shape (and element type) of the compiled layout (observers.layout)."""
    return dataclasses.field(metadata={"shape": shape, "kind": kind}, **kw)  # type: ignore[call-overload]


@dataclass(frozen=True)
class ObserverState:
    """Estimate ``(R_hat, xi_hat, v_hat, P)`` at time ``t`` plus the bookkeeping the next step needs.

    ``R`` maps body to target vectors (``R = Q_T^T Q_B``), ``xi`` and ``v`` are in the body frame.
    ``normal_err`` is the last ``1 - e3^T R_hat eta`` (drives ``gamma`` in ``S(t)``; 1 before any normal).
    ``t_bearing``/``t_normal`` are the times of the last consumed bearing/normal (NaN: none yet), ``t0`` the
    time origin; they give the interval ``dt_v`` a vision sample stands for.
    ``b_gB``/``b_gT`` (gyro) and ``b_aB``/``b_aT`` (accelerometer) are the bias estimates of both IMUs in their
    own frames (zero unless ``estimate_bias``); ``ups`` (3x6) is the sensitivity of the attitude error to the
    gyro-bias errors used to adapt them and ``P_bg`` (6x6) the covariance of the gyro-bias errors
    ``(b_gB, b_gT)`` that weights the adaptation (docs/biases.md); ``w_exc`` (3x3) holds the low-passed
    bias-corrected platform rate ``w_T``, relative rate ``R_hat w_B - w_T`` and platform specific force ``a_T``
    (all in T) that decide which gyro-bias combinations the motion excites (:func:`bias_excitation`); ``a_exc``
    (12) the low-passed relative specific force ``a_rel = a_B - R_hat^T a_T`` (0:3, in B, over
    ``bias_excitation_tau``) and, over ``range_excitation_tau``, its mean in B (3:6), the mean of ``R_hat a_rel`` in T
    (6:9) and the mean of ``|a_rel|^2`` (9), with the weights both exponential means have had (10, 11), which decide
    whether the range is told apart from an accelerometer bias along that force (:func:`range_bias_excitation`);
    zeros restart them (done when ``R_hat`` is set: the first normal, a rest start, a recovery).
    ``P_att`` (3x3) is the covariance of the attitude error ``eps`` (target frame) of the attitude filter (the
    paper's fixed gain, or the Kalman one with ``kalman_attitude``): gyro noise, the platform's rotation (which
    turns a yaw error into a tilt error, eq. PE eta) and the normal's correction of the tilt; for the coupled
    observer its yaw entry is the Riccati's ``P_theta theta`` after each bearing.  :attr:`p_tilt` (derived) is its
    tilt block's variance per axis, used by the normal's gate and the gyro-bias adaptation; ``gate`` counts, per
    batch member, (bearing outliers, normal outliers, flipped normals, consecutive bearing rejections,
    consecutive normal rejections), in the slots ``layout.G_*``.  ``nis_bearing``/``nis_normal`` are the
    normalised innovation squares (2 dof, against the sensor noise) of the last bearing/normal update (NaN before
    any), kept for inspection as filterpy keeps its innovations.

    Each field's metadata gives its per-member shape: the compiled kernel's record layout is generated from it.
    """

    t: float = _f(())
    R: Array = _f((3, 3))
    xi: Array = _f((3,))
    v: Array = _f((3,))
    P: Array = _f((NMAX, NMAX))  # n x n used (ObserverParams.n)
    normal_err: Array = _f(())
    t0: float = _f(())
    b_gB: Array = _f((3,))
    b_gT: Array = _f((3,))
    b_aB: Array = _f((3,))
    b_aT: Array = _f((3,))
    P_att: Array = _f((3, 3))
    gate: Array = _f((N_GATE,), "i8")
    ups: Array = _f((3, 6))
    P_bg: Array = _f((6, 6))
    w_exc: Array = _f((3, 3))
    t_bearing: float = _f((), default=float("nan"))
    t_normal: float = _f((), default=float("nan"))
    R_init: bool = _f((), "?", default=True)
    xi_init: bool = _f((), "?", default=True)
    nis_range: Array | float = _f((), default=float("nan"))
    nis_bearing: Array | float = _f((), default=float("nan"))
    nis_normal: Array | float = _f((), default=float("nan"))
    #: the bearing NIS low-passed over ``nis_tau`` (inf before any bearing): drives ``s_theta_adapt``
    nis_lp: Array | float = _f((), default=float("inf"))
    #: the relative yaw-rate bias about the platform axis learnt by the coupled Riccati (0 unless
    #: ``params.has_yaw_rate_bias``) [rad/s]: the platform rate is corrected by ``-b_gT + b_psi e3``
    b_psi: Array | float = _f((), default=0.0)
    #: see above (zeros: no force seen yet; optional so that states built field by field keep working)
    a_exc: Array = _f((12,), default_factory=lambda: np.zeros(12))

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.xi.shape[:-1]

    @property
    def p_tilt(self) -> Array:
        """Per-axis variance of the tilt error: the tilt block of :attr:`P_att` (:func:`tilt_variance`)."""
        return tilt_variance(self.P_att)

    def replace(self, **kw: object) -> "ObserverState":
        return dataclasses.replace(self, **kw)


def initial_state(
    params: ObserverParams,
    t0: float,
    R0: Array | None = None,
    xi0: Array | None = None,
    v0: Array | None = None,
    batch_shape: tuple[int, ...] = (),
) -> ObserverState:
    """State at the time origin; missing ``R0``/``xi0`` are set from the first normal/bearing (§ init)."""
    if R0 is None:
        R = np.broadcast_to(np.eye(3), batch_shape + (3, 3)).copy()
    else:
        R = np.array(np.broadcast_to(R0, batch_shape + (3, 3)), dtype=float)
    xi = np.zeros(batch_shape + (3,)) if xi0 is None else np.array(np.broadcast_to(xi0, batch_shape + (3,)), float)
    v = np.zeros(batch_shape + (3,)) if v0 is None else np.array(np.broadcast_to(v0, batch_shape + (3,)), float)
    P = np.broadcast_to(params.P0, batch_shape + (params.n, params.n)).copy()
    z3 = np.zeros(batch_shape + (3,))
    return ObserverState(
        t=float(t0),
        R=R,
        xi=xi,
        v=v,
        P=P,
        normal_err=np.ones(batch_shape),
        t0=float(t0),
        b_gB=z3,
        b_gT=z3.copy(),
        b_aB=z3.copy(),
        b_aT=z3.copy(),
        P_att=np.broadcast_to(TILT_VAR0 * np.eye(3), batch_shape + (3, 3)).copy(),
        gate=np.zeros(batch_shape + (N_GATE,), dtype=np.int64),
        ups=np.zeros(batch_shape + (3, 6)),
        P_bg=np.broadcast_to(params.p0_bg * np.eye(6), batch_shape + (6, 6)).copy(),
        w_exc=np.zeros(batch_shape + (3, 3)),
        a_exc=np.zeros(batch_shape + (12,)),
        b_psi=np.zeros(batch_shape),
        R_init=R0 is not None,
        xi_init=xi0 is not None,
        nis_bearing=np.full(batch_shape, np.nan),
        nis_normal=np.full(batch_shape, np.nan),
        nis_range=np.full(batch_shape, np.nan),
        nis_lp=np.full(batch_shape, np.inf),
    )


# ----------------------------------------------------------------------------------------- propagation


def magnus_rotvec(h: float, w0: Array, w1: Array) -> Array:
    """Rotation vector of ``Gamma(h)`` for ``Gamma_dot = Gamma w(t)^x`` with ``w`` linear from ``w0`` to ``w1``.

    4th-order Magnus expansion: ``h (w0 + w1)/2 + h^2/12 (w0 x w1)`` (local error O(h^5)).
    """
    return 0.5 * h * (w0 + w1) + (h * h / 12.0) * cross(w0, w1)


def preintegrate(h: float, w0: Array, w1: Array, a0: Array, a1: Array) -> tuple[Array, Array, Array, Array]:
    """Rotation and specific-force integrals of one IMU over a step of length ``h`` (first-order hold).

    Returns ``(G_mid, G, dV, dX)``: the rotations ``Gamma(h/2)``, ``Gamma(h)`` from the body frame at the end
    (resp. middle) to the frame at the step start, ``dV = int_0^h Gamma a`` and
    ``dX = int_0^h int_0^s Gamma a = int_0^h (h - s) Gamma(s) a(s) ds``, both by Simpson's rule
    (exact for cubic integrands, local error O(h^5)).
    """
    wm = 0.5 * (w0 + w1)
    am = 0.5 * (a0 + a1)
    G_mid = exp_so3(magnus_rotvec(0.5 * h, w0, wm))
    G = exp_so3(magnus_rotvec(h, w0, w1))
    Ga_mid = _mv(G_mid, am)
    dV = (h / 6.0) * (a0 + 4.0 * Ga_mid + _mv(G, a1))
    dX = (h * h / 6.0) * (a0 + 2.0 * Ga_mid)
    return G_mid, G, dV, dX


def _gamma(state: ObserverState, params: ObserverParams, a_T: Array) -> Array:
    """``gamma = |a_T|^2 (1 - e3^T R_hat eta + floor)`` of §5 (1 if the rule is off)."""
    if not params.gamma_rule:
        return np.ones(state.batch_shape)
    return np.sum(a_T * a_T, axis=-1) * (state.normal_err + params.gamma_floor)


def yaw_noise(state: ObserverState, params: ObserverParams) -> Array:
    """The coupled observer's yaw random-walk density ``s_theta + s_theta_adapt * max(0, 1 - 2 / nis_lp)``: the
    model's density plus the share of the bearing innovations' variance it does not explain (covariance
    matching with the low-passed NIS, 2 dof; 1 before any bearing).  With ``estimate_bias`` but no yaw-rate bias
    state (``params.has_yaw_rate_bias``) the whole ``s_theta_adapt`` always: the yaw then also drifts at the error
    of the relative yaw-rate bias, which the normal does not see on a level pad and which the yaw state does not
    model, so the adaptive share alone would under-state the yaw's growth on long runs; with the state that drift is
    modelled and the rule above applies (docs/biases.md)."""
    if params.estimate_bias and not params.has_yaw_rate_bias:
        return np.full(np.shape(state.nis_lp), params.s_theta + params.s_theta_adapt)
    lp = np.asarray(state.nis_lp, dtype=float)
    return params.s_theta + params.s_theta_adapt * np.maximum(0.0, 1.0 - 2.0 / np.maximum(lp, 1e-300))


def process_noise(
    params: ObserverParams,
    h: float,
    s_v: Array,
    b: Array | None,
    s_theta: Array | None = None,
    s_att: Array | None = None,
    c_psi: Array | None = None,
) -> Array:
    """``Q_d = int_0^h Phi(h, s) S Phi(h, s)^T ds`` for ``S = diag(s_xi I3, s_v I3[, s_theta])``.

    Exact for the 6-state block (the rotation in ``Phi`` cancels on isotropic blocks); for the coupled
    observer the ``theta`` column of ``Phi`` is taken with ``b`` (the column ``A[3:6, 6]``) frozen over the step.
    ``s_theta``: the yaw density per batch member (:func:`yaw_noise`; default ``params.s_theta``).
    ``s_att`` (3x3): a velocity noise density added to ``s_v I3`` (:func:`attitude_noise`), with the rotation over
    the step neglected (it is anisotropic; the steps are milliseconds).
    ``c_psi``: the weight with which ``b_psi`` drives ``theta`` (:func:`yaw_force_excitation`; 1 if not given).
    """
    s_v = np.asarray(s_v, dtype=float)
    batch = s_v.shape
    n = params.n
    Q = np.zeros(batch + (n, n))
    I3 = np.eye(3)
    sx, sv = params.s_xi, s_v[..., None, None]
    Q[..., 0:3, 0:3] = (sx * h + sv * h**3 / 3.0) * I3
    Q[..., 0:3, 3:6] = (sv * h**2 / 2.0) * I3
    Q[..., 3:6, 0:3] = Q[..., 0:3, 3:6]
    Q[..., 3:6, 3:6] = (sv * h) * I3
    if s_att is not None:
        Q[..., 0:3, 0:3] += s_att * h**3 / 3.0
        Q[..., 0:3, 3:6] += s_att * h**2 / 2.0
        Q[..., 3:6, 0:3] += s_att * h**2 / 2.0
        Q[..., 3:6, 3:6] += s_att * h
    if params.coupled:
        st = np.broadcast_to(np.asarray(params.s_theta if s_theta is None else s_theta, dtype=float), batch)
        stm, stv = st[..., None, None], st[..., None]
        assert b is not None
        bb = b[..., :, None] * b[..., None, :]
        Q[..., 0:3, 0:3] += stm * h**5 / 20.0 * bb
        Q[..., 0:3, 3:6] += stm * h**4 / 8.0 * bb
        Q[..., 3:6, 0:3] += stm * h**4 / 8.0 * bb
        Q[..., 3:6, 3:6] += stm * h**3 / 3.0 * bb
        Q[..., 0:3, 6] = stv * h**3 / 6.0 * b
        Q[..., 3:6, 6] = stv * h**2 / 2.0 * b
        Q[..., 6, 0:3] = Q[..., 0:3, 6]
        Q[..., 6, 3:6] = Q[..., 3:6, 6]
        Q[..., 6, 6] = st * h
    if params.estimate_bias:
        i = params.i_bias
        Q[..., i : i + 6, i : i + 6] = params.s_ba * h * np.eye(6)
    if params.has_yaw_rate_bias:  # b_psi a random walk integrated by theta (exact; the v, xi terms, through the small
        # theta column b, are neglected: c s b h^3 / 6 and smaller)
        j, sb = n - 1, 2.0 * params.s_bg
        c = np.ones(batch) if c_psi is None else np.broadcast_to(c_psi, batch)
        Q[..., 6, 6] += c * c * sb * h**3 / 3.0
        Q[..., 6, j] = Q[..., j, 6] = c * sb * h**2 / 2.0
        Q[..., j, j] = sb * h
    return Q


def attitude_noise(state: ObserverState, params: ObserverParams, a_T: Array) -> Array | None:
    """The velocity noise density of the cascade's attitude error (``attitude_noise_tau``; None when 0): the error
    ``eps`` (target frame, covariance ``P_att``) enters ``v_dot`` as ``R_hat^T (eps x a_T) = -M eps`` with
    ``M = R_hat^T a_T^x``; as a white noise of correlation time ``tau`` its density is ``2 tau M P_att M^T``."""
    if params.attitude_noise_tau <= 0 or params.coupled:
        return None
    M = _T(state.R) @ hat(a_T)
    return 2.0 * params.attitude_noise_tau * (M @ state.P_att @ _T(M))


class _Step(NamedTuple):
    """What the named steps of :func:`propagate` share (the numpy twin of the kernel's scratch record): the step
    length, the (bias-corrected) IMU samples at both ends, the preintegrated rotations of both IMUs
    (:func:`preintegrate`), ``GBt = GB^T``, ``Rt = R_hat^T`` at the step start and ``R1 = R_hat`` at its end."""

    h: float
    imu0: ImuSample
    imu1: ImuSample
    GBm: Array
    GB: Array
    GTm: Array
    GT: Array
    GBt: Array
    Rt: Array
    R1: Array


def propagate(
    state: ObserverState, params: ObserverParams, t1: float, imu0: ImuSample, imu1: ImuSample
) -> ObserverState:
    """Propagate from ``state.t`` to ``t1`` with the IMU samples at both ends (eqs. R_observer, pv_observer, cre
    without innovation; the innovations are applied by :func:`fuse_vision` at the measurement times).

    ``R_hat(t1) = Gamma_T^T R_hat Gamma_B`` (exact solution of ``R_dot = -w_T^x R + R w_B^x``), and in the body
    frame at the step start ``V = v + dV_B - R_hat^T dV_T``, ``X = xi + h v + dX_B - R_hat^T dX_T`` (the target's
    specific force enters through ``Gamma_B R_hat(s)^T = R_hat^T Gamma_T(s)``).  ``P <- Phi P Phi^T + Q_d``.

    The named steps are those of the compiled twin :func:`.kernel.propagate`: :func:`correct_imu`,
    :func:`_transition` (with :func:`_phi_target_columns`, :func:`_phi_bias_columns`), :func:`_propagate_riccati`,
    :func:`_propagate_attitude_covariance`, :func:`_propagate_bias_sensitivity`, :func:`_low_pass_rates`,
    :func:`_low_pass_force`.
    """
    h = float(t1) - state.t
    if h == 0.0:
        return state
    if params.estimate_bias:
        imu0, imu1 = (correct_imu(imu0, state), correct_imu(imu1, state))
    GBm, GB, dVB, dXB = preintegrate(h, imu0.omega_B, imu1.omega_B, imu0.a_B, imu1.a_B)
    GTm, GT, dVT, dXT = preintegrate(h, imu0.omega_T, imu1.omega_T, imu0.a_T, imu1.a_T)
    R, xi, v = state.R, state.xi, state.v
    Rt = _T(R)
    V = v + dVB - _mv(Rt, dVT)
    X = xi + h * v + dXB - _mv(Rt, dXT)
    GBt = _T(GB)
    R1 = _T(GT) @ R @ GB
    st = _Step(h, imu0, imu1, GBm, GB, GTm, GT, GBt, Rt, R1)
    Phi, b1, c_psi = _transition(state, params, st)
    P1 = _propagate_riccati(state, params, st, Phi, b1, c_psi)
    P_att = _propagate_attitude_covariance(state, params, st)
    extra = {}
    if params.estimate_bias:
        extra.update(_propagate_bias_sensitivity(state, params, st))
    if params.estimate_bias or params.kalman_attitude:
        extra["w_exc"] = _low_pass_rates(state, params, st)
    if _range_gate_on(params) and state.R_init:  # (before the first normal R_hat is a guess: nothing to low-pass)
        extra["a_exc"] = _low_pass_force(state, params, st)
    return state.replace(t=float(t1), R=R1, xi=_mv(GBt, X), v=_mv(GBt, V), P=P1, P_att=P_att, **extra)


def _transition(state: ObserverState, params: ObserverParams, st: _Step) -> tuple[Array, Array | None, Array | None]:
    """The Riccati transition matrix ``Phi`` over the step, ``b1 = R_hat(t1)^T a_T^x e3`` (coupled observer, for
    :func:`process_noise`; else None) and the weight ``c_psi`` of the yaw-rate bias in the yaw model (None without
    that state)."""
    n, h, GBt = params.n, st.h, st.GBt
    Phi = np.zeros(state.batch_shape + (n, n))
    Phi[..., 0:3, 0:3] = GBt
    Phi[..., 0:3, 3:6] = h * GBt
    Phi[..., 3:6, 3:6] = GBt
    b1 = None
    if params.coupled:
        b1 = _phi_target_columns(st, Phi)
    if params.estimate_bias:
        _phi_bias_columns(params, st, Phi)
    c_psi = None
    if params.has_yaw_rate_bias:
        # theta_dot = c b_psi: theta(s) = theta + c s b_psi, so b_psi's columns are theta's weighted by c s (to first
        # order in h: int f(s) s ds = h/2 int f, int (h - s) f(s) s ds = h/3 int (h - s) f).  c = c_acc: b_psi drives
        # the yaw model only as far as the platform's horizontal force reveals the yaw; unrevealed, the yaw stays the
        # plain random walk, whose variance grows linearly, not as P_psi t^2, so that regressors made of noise in
        # the theta column (a_T x e3 of a level platform) carry no weight (docs/biases.md)
        j = n - 1
        c_psi = yaw_force_excitation(state.w_exc, params)
        c = c_psi[..., None]
        Phi[..., 6, j] = h * c_psi
        Phi[..., 3:6, j] = (0.5 * h) * c * Phi[..., 3:6, 6]
        Phi[..., 0:3, j] = (h / 3.0) * c * Phi[..., 0:3, 6]
        Phi[..., j, j] = 1.0
    return Phi, b1, c_psi


def _phi_target_columns(st: _Step, Phi: Array) -> Array:
    """The coupled observer's theta column of ``Phi`` (in place) and ``b1 = R_hat(t1)^T a_T^x e3``.

    ``int Gamma_B R_hat^T (a_T x e3) = R_hat^T int Gamma_T (a_T x e3)``, by Simpson's rule."""
    h, a0, a1 = st.h, st.imu0.a_T, st.imu1.a_T
    c0 = cross(a0, E3)
    cm = cross(0.5 * (a0 + a1), E3)
    c1 = cross(a1, E3)
    Gcm = _mv(st.GTm, cm)
    dB = (h / 6.0) * (c0 + 4.0 * Gcm + _mv(st.GT, c1))
    dXb = (h * h / 6.0) * (c0 + 2.0 * Gcm)
    Phi[..., 3:6, 6] = _mv(st.GBt, _mv(st.Rt, dB))
    Phi[..., 0:3, 6] = _mv(st.GBt, _mv(st.Rt, dXb))
    Phi[..., 6, 6] = 1.0
    return _mv(_T(st.R1), c1)  # A_theta[3:6, 6] = R_hat^T a_T^x e3 at the step end


def _phi_bias_columns(params: ObserverParams, st: _Step, Phi: Array) -> None:
    """The accelerometer-bias columns of ``Phi`` (in place): ``v_tilde_dot = ... - b_aB_tilde + R_hat^T b_aT_tilde``,
    i.e. in the frame frozen at the step start ``-int Gamma_B`` and ``+R_hat^T int Gamma_T`` (Simpson's rule, as
    for ``dV``, ``dX``)."""
    h, i = st.h, params.i_bias
    I3 = np.eye(3)
    for G_m, G_e, sign, M, col in ((st.GBm, st.GB, -1.0, None, i), (st.GTm, st.GT, 1.0, st.Rt, i + 3)):
        iG = (h / 6.0) * (I3 + 4.0 * G_m + G_e)
        iiG = (h * h / 6.0) * (I3 + 2.0 * G_m)
        if M is not None:
            iG, iiG = M @ iG, M @ iiG
        Phi[..., 3:6, col : col + 3] = sign * (st.GBt @ iG)
        Phi[..., 0:3, col : col + 3] = sign * (st.GBt @ iiG)
    Phi[..., i : i + 6, i : i + 6] = np.eye(6)


def _propagate_riccati(
    state: ObserverState, params: ObserverParams, st: _Step, Phi: Array, b1: Array | None, c_psi: Array | None
) -> Array:
    """``P <- sym(Phi P Phi^T + Q_d)`` with the ``gamma`` rule on the mid-step ``a_T`` (:func:`process_noise`)."""
    a_Tm = 0.5 * (st.imu0.a_T + st.imu1.a_T)
    s_v = params.s_v * _gamma(state, params, a_Tm)
    s_theta = yaw_noise(state, params) if params.coupled else None
    return _sym(
        Phi @ state.P @ _T(Phi)
        + process_noise(params, st.h, s_v, b1, s_theta, attitude_noise(state, params, a_Tm), c_psi)
    )


def _propagate_attitude_covariance(state: ObserverState, params: ObserverParams, st: _Step) -> Array:
    """Attitude-error covariance: ``eps(t + h) = Gamma_T^T eps(t)`` + gyro noise (the transport that makes the yaw
    observable under PE eta also moves its variance into the tilt)."""
    h = st.h
    G_att = st.GT
    if params.kalman_attitude:
        # its yaw-tilt correlation sets the yaw row of the normal's gain: the tilt part of a measured rate is shrunk
        # where it is of the gyro noise's size (a level platform does not correlate them; with the noisy rate it
        # would, at random, and the yaw would wander: transport_rotation)
        G_att = transport_rotation(
            h, st.imu0.omega_T, st.imu1.omega_T, params, max(params.gyro_noise_density**2 / (2.0 * h), 1e-300)
        )
    return _sym(_T(G_att) @ state.P_att @ G_att) + params.gyro_noise_density**2 * h * np.eye(3)


def _propagate_bias_sensitivity(state: ObserverState, params: ObserverParams, st: _Step) -> dict[str, Array]:
    """The sensitivity ``Upsilon`` of the attitude error ``eps`` (``R_tilde ~ I + eps^x``, target frame) to the
    gyro-bias errors, ``eps_dot = -w_T x eps + [R_hat, -I] (b_gB_tilde, b_gT_tilde)`` between normals, with its
    yaw row leaking (bounded, docs/biases.md); and the gyro biases' own model (:func:`gyro_bias_model`)."""
    h, R1 = st.h, st.R1
    G = np.concatenate([R1, np.broadcast_to(-np.eye(3), R1.shape)], axis=-1)
    G_ups = transport_rotation(h, st.imu0.omega_T, st.imu1.omega_T, params) if params.ups_transport_shrink else st.GT
    ups = _T(G_ups) @ state.ups + h * G
    ups[..., 2, :] *= np.exp(-params.ups_leak * h)  # bounded yaw row (docs/biases.md)
    return dict(ups=ups, **gyro_bias_model(state, params, h))


def _low_pass_rates(state: ObserverState, params: ObserverParams, st: _Step) -> Array:
    """``w_exc`` low-passed over ``bias_excitation_tau``: the platform rate, the relative rate and the platform's
    specific force at the step middle, for the excitation weights (:func:`bias_excitation`); white gyro noise
    averages out of them."""
    imu0, imu1 = st.imu0, st.imu1
    wT = 0.5 * (imu0.omega_T + imu1.omega_T)
    wr = _mv(state.R, 0.5 * (imu0.omega_B + imu1.omega_B)) - wT
    a = -np.expm1(-st.h / params.bias_excitation_tau)
    aT = 0.5 * (imu0.a_T + imu1.a_T)
    wT, wr, aT = np.broadcast_arrays(wT, wr, aT)  # shared IMU rows, batched R
    return state.w_exc + a * (np.stack([wT, wr, aT], axis=-2) - state.w_exc)


def _range_gate_on(params: ObserverParams) -> bool:
    """Whether the (range, accelerometer bias along the relative force) gate is in use (:func:`range_bias_excitation`)."""
    return params.estimate_bias and params.bias_excitation_gate and params.range_excitation_tau > 0


def _low_pass_force(state: ObserverState, params: ObserverParams, st: _Step) -> Array:
    """``a_exc`` after the step: the bias-corrected relative specific force ``a_rel = a_B - R_hat^T a_T`` at the step
    middle (``R_hat`` at the step start) low-passed over ``bias_excitation_tau`` (which averages the accelerometers'
    white noise and vibration out), then, over ``range_excitation_tau``, the means of it (in B), of ``R_hat a_rel``
    (in T) and of its square.  The means are exponential and normalised by the weight they have had since they
    were last zero (slots 10, 11: ``w <- w + a (1 - w)``), so a constant force has zero variance from the first
    step after any restart."""
    imu0, imu1, h = st.imu0, st.imu1, st.h
    ax = state.a_exc
    ar = 0.5 * (imu0.a_B + imu1.a_B) - _mv(st.Rt, 0.5 * (imu0.a_T + imu1.a_T))
    a1 = -np.expm1(-h / params.bias_excitation_tau)
    f = ax[..., 0:3] + a1 * (ar - ax[..., 0:3])
    w1 = ax[..., 10] + a1 * (1.0 - ax[..., 10])
    fh = f / w1[..., None]
    a2 = -np.expm1(-h / params.range_excitation_tau)
    mB = ax[..., 3:6] + a2 * (fh - ax[..., 3:6])
    mT = ax[..., 6:9] + a2 * (_mv(state.R, fh) - ax[..., 6:9])
    s2 = ax[..., 9] + a2 * (np.sum(fh * fh, axis=-1) - ax[..., 9])
    w2 = ax[..., 11] + a2 * (1.0 - ax[..., 11])
    return np.concatenate([f, mB, mT, s2[..., None], w1[..., None], w2[..., None]], axis=-1)


def range_bias_excitation(a_exc: Array, params: ObserverParams) -> tuple[Array, Array]:
    """The two accelerometer-bias directions that trade with the range while the relative specific force stays
    constant in one IMU's frame, and their excitation weights: ``d`` (..., 2, 6) in ``(b_aB, b_aT)``, the unit mean
    ``m`` of ``a_rel`` in B (placed at ``b_aB``) and of ``R_hat a_rel`` in T (at ``b_aT``); ``c`` (..., 2) =
    ``1 - n (1 - q / (q + 2 p0_ba)) |m|^4 / (|m|^4 + p0_ba^2)``: ``q`` the variance of that force in that frame over
    ``range_excitation_tau`` (its Wiener weight against the bias prior, as the other gates), the second factor
    whether ``m`` is a force at all rather than a bias error (two IMUs moving together leave only their bias
    difference in ``a_rel``, which bias estimation must stay free to remove; squared, because the mode must be held
    almost completely to stop the drift), ``n`` the weight the window's mean has had (slot 11, ``1 - exp(-t /
    range_excitation_tau)`` ``t`` s after a restart): open while there is too little of the run to judge.

    A range scale ``(lambda xi, lambda v)`` makes the same bearings as the true state if a constant bias makes up
    the force it changes.  With ``a_rel`` constant in B (a steady circle flown heading along the velocity over a
    platform that holds its course) a UAV accelerometer bias ``(1 - lambda) a_rel`` does, and likewise the
    platform's while ``R_hat a_rel`` is constant in T: the mode is unobservable, and any small systematic pull on the
    range (the pseudo-linear output's, a misdeclared bearing noise) moves the estimate along it for as long as that
    lasts (docs/biases.md).  Where the mean force is below 1e-6 m/s^2 (or nothing was seen yet), ``c = 1``: no
    direction to gate."""
    batch = a_exc.shape[:-1]
    n2 = a_exc[..., 11]
    safe = np.where(n2 > 0, n2, 1.0)
    s2 = a_exc[..., 9] / safe
    d = np.zeros(batch + (2, 6))
    c = np.ones(batch + (2,))
    for side in range(2):
        m = a_exc[..., 3 + 3 * side : 6 + 3 * side] / safe[..., None]
        mm = np.sum(m * m, axis=-1)
        q = np.maximum(s2 - mm, 0.0)
        ok = (n2 > 0) & (mm > 1e-12)
        gate = n2 * (1.0 - q / (q + 2.0 * params.p0_ba)) * mm * mm / (mm * mm + params.p0_ba * params.p0_ba)
        c[..., side] = np.where(ok, 1.0 - gate, 1.0)
        d[..., side, 3 * side : 3 * side + 3] = m / np.sqrt(np.where(ok, mm, 1.0))[..., None]
    return d, c


def tilt_variance(P_att: Array) -> Array:
    """Per-axis variance of the tilt error: the mean of ``P_att``'s two tangent (e1, e2) diagonal entries."""
    return 0.5 * (P_att[..., 0, 0] + P_att[..., 1, 1])


def transport_rotation(
    h: float, omega0: Array, omega1: Array, params: ObserverParams, var: float | None = None
) -> Array:
    """Rotation that transports the sensitivity ``Upsilon`` over ``h`` (``eps_dot = -w_T x eps``): the platform's
    mid-step rate (bias-corrected) with its tilt part shrunk by ``c = |w_xy|^2 / (|w_xy|^2 + p0_bg)``.

    The transport is what makes the relative yaw-rate bias observable from the normal (a platform that rolls or
    pitches turns a yaw error into a tilt error, eq. PE eta).  The rate it uses is the *estimated* one, whose error
    is the target's gyro-bias error: its tilt part is not observable (only ``R b_gB - b_gT`` is), so it stays at
    the prior's size ``sqrt(p0_bg)``, persistently.  Transported with it, the yaw row of ``Upsilon`` leaks into
    the tilt rows and the normal then "observes" a yaw-rate bias that a still platform does not reveal (on a
    level, still platform the learnt bias then takes the wrong sign and the yaw drifts).  A rate well above the bias prior passes (``c -> 1``; a ship deck rolling at 3 deg/s:
    0.90), one of the bias's size counts half, a still platform's residual (~0.3 deg/s) 0.08; the yaw part (about
    ``e3``, which only rotates the tilt rows among themselves) is kept.  Shrinking the regressor is the Bayesian (Wiener) estimate of
    the true rate's tilt part under a prior of that size: the adaptation then uses only excitation it can trust,
    which is the dead-zone idea of robust adaptive control in a smooth form (docs/biases.md).  ``var`` replaces
    ``p0_bg`` as the error variance of the tilt rate (``kalman_attitude``: the mid-step rate's white noise, for
    ``P_att``)."""
    w = 0.5 * (omega0 + omega1)
    q2 = w[..., 0] ** 2 + w[..., 1] ** 2
    c = q2 / (q2 + (params.p0_bg if var is None else var))
    return exp_so3(h * np.stack([c * w[..., 0], c * w[..., 1], w[..., 2]], axis=-1))


def gyro_bias_model(state: ObserverState, params: ObserverParams, h: float) -> dict[str, Array]:
    """Gauss-Markov model of the gyro biases over ``h``: ``b_dot = -b/tau + w``, ``tau = 2 p0_bg / s_bg``, so the
    random-walk density is ``s_bg`` and the stationary variance ``p0_bg``.  ``P_bg <- f^2 P_bg + (1 - f^2) p0_bg I``
    and ``b <- f b`` with ``f = exp(-h / tau)``: ``P_bg`` stays bounded by ``max(P_bg(0), p0_bg I)`` whatever the
    excitation as long as the measurement update only decreases it, which the Kalman update does; the gated one
    (``bias_excitation_gate``, a Schmidt-Kalman "consider" update) keeps the unexcited directions' variance and
    can move some between correlated excited directions (docs/biases.md)."""
    f2 = np.exp(-h * params.s_bg / params.p0_bg)
    f = np.sqrt(f2)
    return dict(P_bg=f2 * state.P_bg + (1.0 - f2) * params.p0_bg * np.eye(6), b_gB=f * state.b_gB, b_gT=f * state.b_gT)


def target_gyro_bias(b_gT: Array, b_psi: Array, P_bg: Array, P: Array, params: ObserverParams) -> tuple[Array, Array]:
    """The platform gyro's bias as the observer subtracts it, ``b_gT - b_psi e3`` (:func:`correct_imu`), and the
    variances of its components: ``P_bg``'s, plus ``b_psi``'s Riccati variance on the axis ``e3``
    (``params.has_yaw_rate_bias``; the two estimates taken as independent).  Batched like ``b_gT``."""
    b = np.array(b_gT, dtype=float)
    var = np.array(np.diagonal(P_bg, axis1=-2, axis2=-1)[..., 3:6], dtype=float)
    if params.has_yaw_rate_bias:
        j = params.n - 1
        b[..., 2] -= b_psi
        var[..., 2] += P[..., j, j]
    return b, var


def correct_imu(imu: ImuSample, state: ObserverState) -> ImuSample:
    """Measured rates and specific forces minus the current bias estimates (the platform rate also plus
    ``b_psi e3``, the coupled Riccati's relative yaw-rate bias: zero unless ``params.has_yaw_rate_bias``)."""
    b_gT = state.b_gT - np.asarray(state.b_psi)[..., None] * E3
    return ImuSample(imu.omega_B - state.b_gB, imu.a_B - state.b_aB, imu.omega_T - b_gT, imu.a_T - state.b_aT)


# ------------------------------------------------------------------------------------------ innovation


def normal_flow(R: Array, eta: Array, k_R: float, dt: float) -> tuple[Array, Array]:
    """Attitude correction by the normal (eqs. R_observer, sigma_R) over ``dt`` with ``eta`` held.

    The innovation ``sigma_R = 2 k_R (R_hat eta) x e3`` rotates ``R_hat eta`` towards ``e3`` about a fixed axis
    with ``theta_dot = -2 k_R sin(theta)``, whose exact solution is ``tan(theta/2) e^(-2 k_R dt)``; applying that
    rotation is rate independent and keeps Lemma 1's ``tr(I - R_tilde)`` non-increasing.
    Returns ``(R_new, 1 - e3^T R_hat eta)`` (the latter before the correction).
    """
    return _normal_flow(R, eta, np.exp(-2.0 * np.asarray(k_R) * dt))


def _normal_flow(R: Array, eta: Array, contraction: Array) -> tuple[Array, Array]:
    """:func:`normal_flow` with the contraction ``tan(theta_1/2) / tan(theta_0/2)`` in (0, 1] given (any
    value keeps Lemma 1's argument: the rotation is about the same axis, by a fraction of the angle)."""
    r = _mv(R, eta)
    c = r[..., 2]
    axis = cross(r, E3)
    s = np.linalg.norm(axis, axis=-1)
    th0 = np.arctan2(s, c)
    th1 = 2.0 * np.arctan(np.tan(0.5 * th0) * contraction)
    scale = np.where(s > 1e-300, (th0 - th1) / np.where(s > 1e-300, s, 1.0), 0.0)
    return exp_so3(scale[..., None] * axis) @ R, 1.0 - c


def tangent_basis(y: Array) -> Array:
    """Orthonormal basis (..., 2, 3) of the plane orthogonal to the unit vectors ``y``."""
    a = np.where(np.abs(y[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    e1 = cross(y, a)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    return np.stack([e1, cross(y, e1)], axis=-2)


def _where(mask: Array, a: Array, b: Array) -> Array:
    """Per-batch-member select of two arrays with trailing dimensions."""
    m = np.asarray(mask)
    return np.where(m.reshape(m.shape + (1,) * (np.ndim(a) - m.ndim)), a, b)


def _count(gate: Array, rejected: Array, slot: int, run_slot: int, reason: Array | None = None) -> Array:
    """``gate`` with the rejections counted in ``slot`` (``reason``: the share of them counted there) and the run
    of consecutive rejections in ``run_slot`` advanced or reset (slots ``layout.G_*``)."""
    g = gate.copy()
    g[..., slot] += rejected if reason is None else reason
    g[..., run_slot] = np.where(rejected, g[..., run_slot] + 1, 0)
    return g


#: with ``kalman_attitude``, the yaw row of the normal's gain applies while the normal is within this angle of its
#: prediction [deg] (and, for the coupled observer, its yaw standard deviation within it too): the linearisation it
#: rests on holds there; farther away only the tilt flow (Lemma 1's argument) corrects the attitude
KALMAN_YAW_DEG = 10.0

#: bounds of the per-frame gain scale ``(normal_noise / sigma_frame)^2`` of the attitude filter (normal_cov given):
#: a noisy frame slows the filter down (Kalman-like, gain ~ 1/variance), a clean one never speeds it up beyond k_R
NORMAL_GAIN_SCALE = (0.05, 1.0)


def frame_normal_var(normal_cov: Array | None, params: ObserverParams) -> tuple[float, float]:
    """Per-axis variance of the normal and the gain ``k_R`` for one frame: ``(normal_noise^2, k_R)`` without a
    frame covariance; with one (3x3, rank 2, tangent plane) ``sigma_f^2 = tr/2`` and ``k_R`` scaled by
    ``normal_noise^2 / sigma_f^2`` clipped to :data:`NORMAL_GAIN_SCALE` (docs/vision.md: the exact normal flow with
    any gain ``k >= k_min > 0`` keeps Lemma 1's ``tr(I - R_tilde)`` non-increasing, so almost-global convergence
    stands; the lower bound keeps its rate at least ``0.05 k_R``)."""
    if normal_cov is None:
        return params.normal_noise**2, params.k_R
    v = max(0.5 * float(np.trace(normal_cov)), 1e-18)
    lo, hi = NORMAL_GAIN_SCALE
    scale = min(max(params.normal_noise**2 / v, lo), hi)
    return v, params.k_R * scale


def normal_update(
    state: ObserverState, params: ObserverParams, eta: Array, dt: float, normal_cov: Array | None = None
) -> ObserverState:
    """Attitude correction by one normal sample (eqs. R_observer, sigma_R), with the optional gyro-bias integral
    terms and the optional gate.

    With ``estimate_bias`` the innovation ``s = (R_hat eta) x e3`` also adapts the gyro biases through the
    sensitivity ``Upsilon`` of the attitude error to them, weighted by their covariance (:func:`gyro_bias_update`).  With ``gating`` the angle between ``R_hat eta`` and
    ``e3`` is tested against its predicted variance ``p_tilt + normal_noise^2`` (chi-square, 2 dof); a rejected
    sample whose mirror image about the predicted line of sight, or whose opposite, passes is counted as a
    flipped normal (the planar-pose ambiguity).
    With ``kalman_attitude`` the tilt's fraction is the Kalman one from ``P_att`` and, near convergence, the yaw row
    of the Kalman gain corrects the yaw too (docs/real-sensors.md); for the coupled observer the yaw variance used
    is its Riccati's ``P[6, 6]`` (:func:`_yaw_from_riccati`), and the corrected one goes back there
    (:func:`_yaw_to_riccati`).
    """
    R = state.R
    r = _mv(R, eta)
    s_inn = cross(r, E3)
    nv, k_R = frame_normal_var(normal_cov, params)
    # the tilt's Kalman fraction and the yaw row, for both observers; the coupled observer's yaw variance is its
    # Riccati's theta's (taken in here, given back below)
    kalman = params.kalman_attitude
    Pa0 = state.P_att
    if kalman and params.coupled:
        Pa0 = _yaw_from_riccati(Pa0, state.P)
    if kalman:  # the tilt's Kalman fraction from P_att (floored at the rate of 0.05 k_R)
        nv = max(nv, 1e-18)  # a noise-free normal (normal_noise 0): S_tt stays invertible
        pt = tilt_variance(Pa0)
        kappa = np.maximum(pt / (pt + nv), -math.expm1(-2.0 * NORMAL_GAIN_SCALE[0] * params.k_R * dt))
    else:  # the flow with the fixed gain k_R removes this fraction of the linearised tilt error per sample
        kappa = np.asarray(-math.expm1(-2.0 * k_R * dt))
    R1, nerr = _normal_flow(R, eta, 1.0 - kappa)
    var = state.p_tilt + nv
    # the correction as a gain on s = -pi_e3 eps (eps the attitude error, target frame): K = [[-kappa I2, 0],
    # [k_z, 0]] with the yaw row k_z = 0 for the paper's flow; Joseph form P <- (I + K pi) P (I + K pi)^T +
    # nv K pi K^T, which for k_z = 0 is p_tilt <- (1 - kappa)^2 p_tilt + kappa^2 nv per axis, the yaw untouched
    K = np.zeros(Pa0.shape)
    K[..., 0, 0] = K[..., 1, 1] = -kappa
    if kalman:
        # near convergence, the yaw row of the Kalman gain: the platform's rotation correlates the yaw error with
        # the tilt (P_att's transport), so a normal also tells the yaw (the optimal row whatever the tilt gain)
        Stt = Pa0[..., 0:2, 0:2] + nv * np.eye(2)
        kz = -np.linalg.solve(Stt, Pa0[..., 0:2, 2:3])[..., 0]
        near = np.arccos(np.clip(r[..., 2], -1.0, 1.0)) <= math.radians(KALMAN_YAW_DEG)
        if params.coupled:  # and the yaw known to that angle: its prior may be an unknown yaw's (P0_THETA), where
            # the linearised yaw-tilt correlation does not hold (a 20 deg start once ended 180 deg off in yaw)
            near = near & (Pa0[..., 2, 2] <= math.radians(KALMAN_YAW_DEG) ** 2)
        # weighted by the square of the yaw's excitation by the platform's tilt rotation (bias_excitation's c_yaw):
        # with noisy rates the transport also correlates them at random, and a yaw the motion does not reveal must
        # not be corrected from that; the square weights it down further where the excitation is partial
        # (docs/real-sensors.md has the attitude errors with and without it)
        c_rot = tilt_rotation_weight(state.w_exc, params) ** 2
        kz = np.where(near[..., None], c_rot[..., None] * kz, 0.0)
        K[..., 2, 0:2] = kz
        ez = np.sum(kz * s_inn[..., 0:2], axis=-1)  # estimated yaw error
        R1 = exp_so3(-ez[..., None] * E3) @ R1
    KPi = K @ proj(E3)
    IKH = np.eye(3) + KPi
    P_att = _sym(IKH @ Pa0 @ _T(IKH) + np.asarray(nv)[..., None, None] * (KPi @ _T(K)))
    gate = state.gate
    accept = np.ones(state.batch_shape, dtype=bool)

    def nis(e: Array) -> Array:
        rr = _mv(R, e)
        return np.arctan2(np.linalg.norm(cross(rr, E3), axis=-1), rr[..., 2]) ** 2 / var

    nis_n = nis(eta)
    if params.gating:
        ok = (nis_n <= params.gate_chi2) | ~_gates_apply(state, params)
        y = state.xi + np.asarray(params.p_BC)
        y = y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), 1e-12)
        mirror = 2.0 * np.sum(y * eta, axis=-1, keepdims=True) * y - eta
        flipped = ~ok & ((nis(mirror) <= params.gate_chi2) | (nis(-eta) <= params.gate_chi2))
        force = ~ok & (gate[..., G_NORMAL_RUN] + 1 >= params.gate_reacquire)
        accept = ok | force
        rejected = ~accept
        gate = _count(gate, rejected, G_NORMAL_OUTLIER, G_NORMAL_RUN, rejected & ~flipped)
        gate[..., G_NORMAL_FLIPPED] += rejected & flipped
        # re-acquired: the tilt is uncertain again (tilt block 0.25 rad^2, uncorrelated with the yaw)
        reset = P_att.copy()
        reset[..., 0:2, :] = 0.0
        reset[..., :, 0:2] = 0.0
        reset[..., 0, 0] = reset[..., 1, 1] = TILT_VAR0
        P_att = _where(force, reset, P_att)
    out = dict(
        R=_where(accept, R1, R),
        normal_err=np.where(accept, nerr, state.normal_err),
        P_att=_where(accept, P_att, state.P_att),
        gate=gate,
        nis_normal=nis_n,
    )
    if params.coupled and kalman:
        out["P"] = _where(accept, _yaw_to_riccati(state.P, P_att), state.P)
    if params.estimate_bias:
        out.update(gyro_bias_update(state, params, s_inn, var, accept, out["R"], IKH))
    return state.replace(**out)


def _yaw_from_riccati(P_att: Array, P: Array) -> Array:
    """``P_att`` with the coupled observer's yaw variance taken from its Riccati ``P[6, 6]`` (the owner: its
    propagation has the yaw noise ``s_theta``, adapted, and the yaw-rate bias), and the yaw-tilt covariances
    scaled alike, a congruence by ``diag(1, 1, c)`` that keeps ``P_att`` definite."""
    p22, t = P_att[..., 2, 2], P[..., 6, 6]
    c = np.where(p22 > 0.0, np.sqrt(np.maximum(t, 0.0) / np.where(p22 > 0.0, p22, 1.0)), 0.0)
    out = P_att.copy()
    out[..., 0:2, 2] *= c[..., None]
    out[..., 2, 0:2] *= c[..., None]
    out[..., 2, 2] = t
    return out


def _yaw_to_riccati(P: Array, P_att: Array) -> Array:
    """The Riccati ``P`` with its yaw variance from the normal's correction of ``P_att`` (the yaw row) and theta's
    covariances with the other states scaled alike (the congruence of :func:`_yaw_from_riccati`)."""
    t, p22 = P[..., 6, 6], P_att[..., 2, 2]
    c = np.where(t > 0.0, np.sqrt(np.maximum(p22, 0.0) / np.where(t > 0.0, t, 1.0)), 1.0)
    out = P.copy()
    out[..., :, 6] *= c[..., None]
    out[..., 6, :] *= c[..., None]
    out[..., 6, 6] = np.where(t > 0.0, p22, t)
    return out


def gyro_bias_update(
    state: ObserverState, params: ObserverParams, s_inn: Array, var: Array, accept: Array, R: Array, att_IKH: Array
) -> dict[str, Array]:
    """Covariance-weighted gyro-bias adaptation by one normal sample (docs/biases.md).

    The innovation ``s = (R_hat eta) x e3 = -pi_e3 eps`` and ``eps = Upsilon b_tilde + e`` make a linear
    measurement ``s = H b_tilde + noise`` of the bias errors with ``H = -pi_e3 Upsilon``, noise variance ``var``
    (tilt variance plus the normal's noise) per tangent axis.  Kalman form: ``S = H P_bg H^T + var I3`` (``H``'s
    e3 row is zero, so ``S`` is invertible), ``K = P_bg H^T S^-1``, ``db = K s``, Joseph form for ``P_bg``; then
    ``R_hat <- exp(-(Upsilon db)^x) R_hat`` removes the error the old estimate caused.  An unobservable combination
    (``H`` blind to it) gets no gain, so it cannot random-walk; ``K`` is normalised by ``S``, so a large ``Upsilon``
    cannot make the discrete update overshoot (as a fixed adaptation gain does when ``Upsilon`` grows large).
    ``att_IKH`` (3x3) is what the attitude correction did to the error, ``eps <- att_IKH eps``
    (:func:`normal_update`): ``Upsilon <- att_IKH Upsilon``.
    """
    ups, P = state.ups, state.P_bg
    Pi = proj(E3)
    H = -(Pi @ ups)  # (3, 6)
    Ht = _T(H)
    vb = np.maximum(var, 1e-12)[..., None, None]  # floor: a noise-free normal with a converged tilt
    S = H @ P @ Ht + vb * np.eye(3)
    K = _T(np.linalg.solve(S, H @ P))  # S symmetric
    if params.bias_excitation_gate:
        K = excitation_projector(state.w_exc, R, params) @ K
    db = accept[..., None] * _mv(K, s_inn)
    IKH = np.eye(6) - K @ H
    P1 = _sym(IKH @ P @ _T(IKH) + vb * (K @ _T(K)))
    return dict(
        b_gB=state.b_gB + db[..., 0:3],
        b_gT=state.b_gT + db[..., 3:6],
        R=exp_so3(-_mv(ups, db)) @ R,
        ups=_where(accept, att_IKH @ ups, ups),
        P_bg=_where(accept, P1, P),
    )


def bias_excitation(w_exc: Array, params: ObserverParams) -> Array:
    """Excitation weights ``(c_yaw, c_tilt_null, c_yaw_null)`` in [0, 1] of the gyro-bias directions that the
    normal sees only through motion (docs/biases.md), from the low-passed ``w_exc`` = (platform rate ``w_T``,
    relative rate ``w_r = R_hat w_B - w_T``, platform specific force ``a_T``, all in T).  Each is a Wiener
    weight ``|x|^2 / (|x|^2 + var)`` with ``var`` the prior variance of the error of ``x`` (as in
    :func:`transport_rotation`):

    * ``c_yaw``: the relative yaw-rate bias ``(eta_B, -e3)``, revealed by the platform's tilt rotation ``w_T,xy``
      (which turns a yaw error into tilt, eq. PE eta; ``var = p0_bg``) and, for the coupled observer, by the
      platform's horizontal specific force ``a_T,xy``, from which it estimates the yaw (Assumption 1;
      ``var = 2 p0_ba``, the accelerometer-bias prior): ``c_yaw = 1 - (1 - c_rot)(1 - c_acc)``; with
      ``params.has_yaw_rate_bias`` that route is the Riccati's ``b_psi`` and ``c_yaw = c_rot``;
    * ``c_tilt_null``: ``(eta_B, e3)``, in the null space of ``[R_hat, -I]`` (no effect on the attitude error at
      all while the relative attitude is still), revealed by the relative tilt rotation ``w_r,xy``;
      ``var = 2 p0_bg``;
    * ``c_yaw_null``: ``(R_hat^T e_k, e_k)``, k = 1, 2, the rest of that null space, revealed by the relative
      yaw rotation ``w_r,z``; ``var = 2 p0_bg``."""
    wT, wr = w_exc[..., 0, :], w_exc[..., 1, :]
    q = np.stack([wT[..., 0] ** 2 + wT[..., 1] ** 2, wr[..., 0] ** 2 + wr[..., 1] ** 2, wr[..., 2] ** 2], axis=-1)
    c = q / (q + np.array([1.0, 2.0, 2.0]) * params.p0_bg)
    if params.coupled and not params.has_yaw_rate_bias:  # with b_psi that route is the Riccati's
        c_acc = yaw_force_excitation(w_exc, params)
        c[..., 0] = 1.0 - (1.0 - c[..., 0]) * (1.0 - c_acc)
    return c


def tilt_rotation_weight(w_exc: Array, params: ObserverParams) -> Array:
    """``|w_T,xy|^2 / (|w_T,xy|^2 + p0_bg)`` of the low-passed platform rate: how far the platform's tilt rotation
    reveals the yaw through the normal (eq. PE eta), the rotation part of :func:`bias_excitation`'s ``c_yaw``."""
    q = w_exc[..., 0, 0] ** 2 + w_exc[..., 0, 1] ** 2
    return q / (q + params.p0_bg)


def yaw_force_excitation(w_exc: Array, params: ObserverParams) -> Array:
    """``c_acc = q_a / (q_a + 2 p0_ba)``, ``q_a = |a_T,xy|^2`` of the low-passed platform specific force: how far
    the platform's horizontal force reveals the coupled observer's yaw, and with it the relative yaw-rate bias
    (Assumption 1); the denominator is the prior variance of that force's error (the accelerometer biases)."""
    qa = w_exc[..., 2, 0] ** 2 + w_exc[..., 2, 1] ** 2
    return qa / (qa + 2.0 * params.p0_ba)


def _null_pair(R: Array, k: int, sign: float = 1.0) -> Array:
    """The 6-vector ``(R_hat^T e_k, sign e_k) / sqrt 2`` of a (B-frame, T-frame) bias pair (``R_hat^T e_k`` is the
    k-th row of ``R_hat``), batched like ``R``."""
    eT = np.zeros(R.shape[:-1])
    eT[..., k] = sign
    return np.concatenate([R[..., k, :], eT], axis=-1) / np.sqrt(2.0)


def _deflated(size: int, offset: int, dirs: list[tuple[Array, Array]], batch: tuple[int, ...]) -> Array:
    """``I - sum (1 - c) d d^T`` (size x size), each 6-vector ``d`` placed at rows/columns ``offset:offset + 6``."""
    M = np.broadcast_to(np.eye(size), batch + (size, size)).copy()
    o = slice(offset, offset + 6)
    for d, c in dirs:
        M[..., o, o] -= (1.0 - c)[..., None, None] * (d[..., :, None] * d[..., None, :])
    return M


def excitation_projector(w_exc: Array, R: Array, params: ObserverParams) -> Array:
    """``M = I6 - sum_k (1 - c_k) d_k d_k^T`` (symmetric, 6x6) over the orthonormal directions ``d_k`` of
    :func:`bias_excitation` (built from ``R_hat``): the gyro-bias gain ``K`` is replaced by ``M K``, so a direction
    the motion does not excite is not adapted.  Any gain keeps the Joseph-form ``P_bg`` an honest covariance;
    projecting the *gain* rather than ``H`` keeps an unexcited direction fixed whatever correlations ``P_bg`` has
    built up (projecting ``H`` does not: ``K`` also acts through ``P_bg``'s cross terms)."""
    c = bias_excitation(w_exc, params)
    dirs = [
        (_null_pair(R, 2, -1.0), c[..., 0]),
        (_null_pair(R, 2), c[..., 1]),
        (_null_pair(R, 0), c[..., 2]),
        (_null_pair(R, 1), c[..., 2]),
    ]
    return _deflated(6, 0, dirs, R.shape[:-2])


def accel_excitation_projector(w_exc: Array, R: Array, params: ObserverParams, a_exc: Array | None = None) -> Array:
    """``M`` (n x n) for the Riccati gain of the bearing update: identity but on the accelerometer-bias rows, where
    it is ``I6 - sum_k (1 - c_k) d_k d_k^T`` over ``d_k = (R_hat^T e_k, e_k) / sqrt 2``, k = 1..3 (in
    ``(b_aB, b_aT)``).  Those directions are the null space of the biases' effect on the relative acceleration
    (``-b_aB + R_hat^T b_aT``) while the relative attitude is still; a relative rotation ``w_r`` reveals ``d_k`` as far
    as ``w_r x e_k`` is not zero, so ``c_k = |w_r x e_k|^2 / (|w_r x e_k|^2 + 2 p0_bg)`` (the low-passed ``w_r`` of
    ``w_exc``, its error prior as for the gyro biases).  Unexcited, they are neither corrected nor taught (the
    Schmidt-Kalman consider form, as :func:`excitation_projector` for the gyro biases).  With ``a_exc`` the two
    directions of :func:`range_bias_excitation` are deflated before those (B
    first): ``M = M_null (I - (1 - c_T) d_T d_T^T) (I - (1 - c_B) d_B d_B^T)``."""
    w2 = w_exc[..., 1, :] ** 2
    q = np.sum(w2, axis=-1, keepdims=True) - w2  # |w_r x e_k|^2
    c = q / (q + 2.0 * params.p0_bg)
    M = _deflated(params.n, params.i_bias, [(_null_pair(R, k), c[..., k]) for k in range(3)], R.shape[:-2])
    if a_exc is not None:  # first the biases along the relative force, as far as that force varies; the null
        # pairs last, so that their gating stays exact (the force's directions are not orthogonal to them)
        d, c = range_bias_excitation(a_exc, params)
        for side in (1, 0):
            M = M @ _deflated(params.n, params.i_bias, [(d[..., side, :], c[..., side])], R.shape[:-2])
    if params.has_yaw_rate_bias:  # b_psi only as far as the platform's horizontal force reveals the yaw
        j = params.n - 1
        M[..., j, j] = yaw_force_excitation(w_exc, params)
    return M


#: the pseudo-linear bias compensation of :func:`bearing_update` applies within this angle of the predicted
#: bearing [deg]
COMPENSATE_DEG = 10.0


def bearing_update(
    state: ObserverState, params: ObserverParams, y: Array, dt: float, bearing_cov: Array | None = None
) -> ObserverState:
    """Riccati correction by the bearing (eqs. sigma_pv, pv output) in discrete Kalman form.

    Output ``pi_y xi_tilde = -pi_y (xi_hat + p_BC)`` with ``C = [pi_y, 0]``; the sample stands for ``dt``
    seconds, so its covariance is ``(D dt)^-1 I3`` and ``C P C^T + (D dt)^-1`` is invertible although ``C`` has
    rank 2.  Joseph form keeps ``P`` symmetric positive definite.  For the coupled observer the 7th component
    of the correction is the yaw angle ``sigma_theta`` applied as ``R_hat <- exp(-sigma_theta e3^x) R_hat``
    (eq. attitude_obs_theta); with ``estimate_bias`` the last six are the accelerometer biases.
    With ``bearing_noise > 0`` (a declared sensor noise) and the measured bearing within ``linearize_deg`` of
    the predicted one ``y_hat``, the output is linearised at the prediction instead: ``C = [pi_yhat, 0]``,
    innovation ``|xi_hat + p_BC| pi_yhat y``, covariance ``(|xi_hat + p_BC| bearing_noise)^2``; farther away the
    paper's form and covariance ``(D dt)^-1`` are kept (with the pseudo-linear output, a covariance scaled by the
    range estimate shrinks with it and lets the range collapse towards the pad).  With noisy
    bearings the pseudo-linear form correlates ``C`` with the noise, and each update shortens the range estimate
    by ~``|xi| sigma^2 / 2`` (a known bias of pseudo-linear bearing estimators); the paper's form is kept away
    from convergence, where it is the globally convergent LTV observer.
    With ``gating`` the innovation, which lies in the tangent plane, is tested in a 2-D basis of that plane
    against ``pi P_xixi pi + (|xi_hat + p_BC| sigma)^2`` (chi-square, 2 dof) with ``sigma = bearing_noise`` or,
    when that is 0, ``gate_bearing_noise``: the gate uses the sensor's noise, not the gain ``D``.  A bearing
    pointing away from the predicted camera position (``y . (xi_hat + p_BC) <= 0``, to which ``pi_y`` is blind)
    is rejected too.
    With ``bearing_bias_compensation`` and a known bearing noise (``bearing_noise`` > 0, or the frame's
    ``bearing_cov``) the pseudo-linear form's first-order range-shortening bias is added back to the correction
    (a bias-compensated pseudo-linear Kalman update; ``P`` is unchanged): see the comment in the code.
    With a per-frame ``bearing_cov`` (3x3, rank 2, in the tangent plane of ``y``, rad^2) the measurement covariance
    is ``|xi_hat + p_BC|^2 (bearing_cov + tr(bearing_cov)/2 y y^T)`` in the Riccati update and in the gate (the
    ``y y^T`` term only makes it invertible: ``pi_y`` is blind along ``y``, so it does not change the update).

    The named steps are those of the compiled twin :func:`.kernel.bearing_update`, in its order:
    :func:`_bearing_output`, :func:`_bearing_covariances`, :func:`_bearing_nis`, :func:`_bearing_gate`,
    :func:`_nis_low_pass`, :func:`_bias_trace` with :func:`_near_prediction`, :func:`_kalman_correct`.
    """
    if dt < MIN_VISION_DT:
        return state
    Pi, z, y_plane, cam, rng2, r_d, pseudo_linear = _bearing_output(state, params, y, dt)
    Rm, Rg = _bearing_covariances(params, y, rng2, r_d, bearing_cov)
    nis = _bearing_nis(state.P, z, y_plane, Rg)
    gate, accept, P = _bearing_gate(state, params, y, cam, nis, z, y_plane)
    if accept is not None and not np.any(accept):
        return state.replace(gate=gate, nis_bearing=nis)
    nis_lp = _nis_low_pass(state, params, nis, dt)
    tr_noise = _bias_trace(params, bearing_cov)
    compensate = pseudo_linear & _near_prediction(y, cam, rng2) if tr_noise > 0 else None
    out = _kalman_correct(state, params, P, Pi, z, Rm, y, cam, tr_noise, compensate)
    if params.coupled and params.kalman_attitude:
        # the yaw variance is the Riccati's; the yaw-tilt covariance that the platform's rotation built (the yaw
        # row of the normal's gain) is scaled with it (a congruence: P_att stays definite)
        out["P_att"] = _yaw_from_riccati(state.P_att, out["P"])
    elif params.coupled:  # the yaw variance is the Riccati's, and its correction is not correlated with the tilt's
        Pa = state.P_att.copy()
        Pa[..., 2, 0:2] = 0.0
        Pa[..., 0:2, 2] = 0.0
        Pa[..., 2, 2] = out["P"][..., 6, 6]
        out["P_att"] = Pa
    out["nis_lp"] = nis_lp
    if accept is not None:
        old = dict(
            xi=state.xi,
            v=state.v,
            P=state.P,
            R=state.R,
            b_aB=state.b_aB,
            b_aT=state.b_aT,
            b_psi=state.b_psi,
            P_att=state.P_att,
            nis_lp=state.nis_lp,
        )
        out = {k: _where(accept, val, old[k]) for k, val in out.items()}
    return state.replace(gate=gate, nis_bearing=nis, **out)


def _bearing_output(
    state: ObserverState, params: ObserverParams, y: Array, dt: float
) -> tuple[Array, Array, Array, Array, Array, Array, Array]:
    """Output matrix ``Pi``, innovation ``z``, the normal ``y_plane`` of the innovation's plane, the camera position
    ``cam = xi_hat + p_BC`` and ``|cam|^2``, the covariance ``r_d`` and where the output is the paper's
    pseudo-linear ``pi_y`` (not linearised at the prediction ``y_hat``)."""
    cam = state.xi + np.asarray(params.p_BC)
    rng2 = np.sum(cam * cam, axis=-1)
    Pi = proj(y)
    z = -_mv(Pi, cam)
    y_plane = y  # the innovation lies in the plane orthogonal to this
    pseudo_linear = np.ones(state.batch_shape, bool)  # where the output is pi_y (not linearised at y_hat)
    if params.bearing_noise > 0:  # per-sample covariance of the position-equivalent noise, near convergence
        y_hat = cam / np.sqrt(np.maximum(rng2, 1e-300))[..., None]
        near = np.sum(y * y_hat, axis=-1) > np.cos(np.deg2rad(params.linearize_deg))
        # far from convergence the paper's (D dt)^-1: the range-scaled covariance with the pseudo-linear output
        # shrinks with the range estimate and makes it collapse towards the pad
        r_d = np.where(near, np.maximum(rng2, 1e-6) * params.bearing_noise**2, 1.0 / (params.D * dt))[..., None, None]
        if np.any(near):
            Pi_hat = proj(y_hat)
            z_hat = np.sqrt(rng2)[..., None] * _mv(Pi_hat, y)
            Pi = _where(near, Pi_hat, np.broadcast_to(Pi, Pi_hat.shape))
            z = _where(near, z_hat, np.broadcast_to(z, z_hat.shape))
            y_plane = _where(near, y_hat, np.broadcast_to(y, y_hat.shape))
            pseudo_linear = ~near
    else:
        r_d = 1.0 / (params.D * dt)
    return Pi, z, y_plane, cam, rng2, r_d, pseudo_linear


def _bearing_covariances(
    params: ObserverParams, y: Array, rng2: Array, r_d: Array | float, bearing_cov: Array | None
) -> tuple[Array, Array]:
    """Measurement covariance ``Rm`` of the Riccati update and the gate's sensor noise ``Rg`` (both
    position-equivalent, 3x3): from the frame's ``bearing_cov`` when given."""
    sigma = params.bearing_noise if params.bearing_noise > 0 else params.gate_bearing_noise
    Rm = r_d * np.eye(3)  # r_d is a scalar or (..., 1, 1)
    Rg = (rng2 * sigma**2)[..., None, None] * np.eye(3)  # the gate's sensor noise (position-equivalent)
    if bearing_cov is not None:
        C = np.asarray(bearing_cov, float)
        Cf = C + 0.5 * np.trace(C) * np.outer(y, y)
        Rm = np.maximum(rng2, 1e-6)[..., None, None] * Cf
        Rg = rng2[..., None, None] * Cf
    return Rm, Rg


def _bearing_nis(P: Array, z: Array, y_plane: Array, Rg: Array) -> Array:
    """NIS (2 dof) of the innovation ``z`` in the tangent plane of ``y_plane`` against the sensor's noise ``Rg``
    (not the gain ``D``)."""
    Bt = tangent_basis(y_plane)
    z2 = _mv(Bt, z)
    S2 = Bt @ (P[..., 0:3, 0:3] + Rg) @ _T(Bt)
    return np.sum(z2 * np.linalg.solve(S2, z2[..., None])[..., 0], axis=-1)


def _gates_apply(state: ObserverState, params: ObserverParams) -> Array:
    """Whether the chi-square gates test (per member): the tilt's standard deviation is below
    ``gate_tilt_sigma_deg`` (:class:`ObserverParams`: before, the tests' Gaussian model does not hold)."""
    return np.asarray(state.p_tilt <= math.radians(params.gate_tilt_sigma_deg) ** 2)


def _bearing_gate(
    state: ObserverState, params: ObserverParams, y: Array, cam: Array, nis: Array, z: Array, y_plane: Array
) -> tuple[Array, Array | None, Array]:
    """The chi-square gate (with ``gating``; else ``accept`` None): the counted ``gate``, the members accepted, and
    ``P`` re-opened where a run of rejections forces re-acquisition (below).  No test while the tilt is not known
    (:func:`_gates_apply`)."""
    gate, P = state.gate, state.P
    if not params.gating:
        return gate, None, P
    ok = ((nis <= params.gate_chi2) & (np.sum(y * cam, axis=-1) > 0.0)) | ~_gates_apply(state, params)
    force = ~ok & (gate[..., G_BEARING_RUN] + 1 >= params.gate_reacquire)
    accept = ok | force
    gate = _count(gate, ~accept, G_BEARING_OUTLIER, G_BEARING_RUN)
    if np.any(force):
        # re-acquisition: re-open the gain so that a drifted estimate can be pulled back.  A run of rejections
        # means the innovation is inconsistent with P (the estimate drifted while its covariance did not say so,
        # e.g. through a wrong attitude during convergence): P0 alone does not cover a drift of hundreds of metres,
        # so the position-velocity block is first scaled by c = NIS_P / gate_chi2 (a congruence: P stays definite),
        # NIS_P the innovation's NIS against P alone: then its NIS against c P plus the sensor noise is at most the
        # gate (the noise only lowers it), the forced innovation is consistent.  Then every variance is raised to
        # at least its prior P0 (a non-negative diagonal added: definite still), not P0 added, so that repeated
        # re-acquisitions cannot grow the coupled observer's linearised yaw variance beyond its prior (they grew
        # it to 250 deg)
        nis_p = _bearing_nis(P, z, y_plane, np.zeros(3))
        c = np.where(force & np.isfinite(nis_p), np.maximum(nis_p / params.gate_chi2, 1.0), 1.0)
        sc = np.ones(state.batch_shape + (params.n,))
        sc[..., 0:6] = np.sqrt(c)[..., None]
        P = sc[..., :, None] * P * sc[..., None, :]
        lift = np.maximum(np.diagonal(params.P0) - np.diagonal(P, axis1=-2, axis2=-1), 0.0)
        P = P + (force[..., None] * lift)[..., :, None] * np.eye(params.n)
    return gate, accept, P


def _nis_low_pass(state: ObserverState, params: ObserverParams, nis: Array, dt: float) -> Array:
    """The bearing NIS low-passed over ``nis_tau`` (:func:`yaw_noise`); the first fused bearing starts it, and a
    non-finite NIS leaves it as it is."""
    lp = np.asarray(state.nis_lp, dtype=float)
    a = -math.expm1(-dt / params.nis_tau)
    ok = np.isfinite(nis)
    nis_ok = np.where(ok, nis, 0.0)
    start = np.where(np.isfinite(lp), lp, nis_ok)  # the first fused bearing starts the average
    return np.where(ok, start + a * (nis_ok - start), lp)


def _bias_trace(params: ObserverParams, bearing_cov: Array | None) -> float:
    """``tr(Sigma_y)`` for the pseudo-linear bias compensation, 0 where it does not apply: compensation off or the
    bearing noise not declared."""
    if not params.bearing_bias_compensation:
        return 0.0
    return float(np.trace(bearing_cov)) if bearing_cov is not None else 2.0 * params.bearing_noise**2


def _near_prediction(y: Array, cam: Array, rng2: Array) -> Array:
    """Whether ``y`` is within :data:`COMPENSATE_DEG` of the predicted bearing ``cam / |cam|``."""
    yc = np.sum(y * cam, axis=-1)
    return yc > math.cos(math.radians(COMPENSATE_DEG)) * np.sqrt(np.maximum(rng2, 1e-300))


def _kalman_correct(
    state: ObserverState,
    params: ObserverParams,
    P: Array,
    Pi: Array,
    z: Array,
    Rm: Array,
    y: Array,
    cam: Array,
    tr_noise: float,
    compensate: Array | None,
) -> dict[str, Array]:
    """Kalman gain, Joseph-form covariance ``P`` (measurement covariance ``Rm``) and the state correction
    (:func:`_apply_correction`); ``tr_noise`` > 0: the trace of the bearing's noise covariance, whose
    range-shortening bias is removed from the correction where ``compensate``."""
    n = params.n
    PCt = P[..., :, 0:3] @ Pi  # P C^T, (n, 3)
    Sinn = Pi @ P[..., 0:3, 0:3] @ Pi + Rm
    K = _T(np.linalg.solve(Sinn, _T(PCt)))  # Sinn symmetric
    dx = _mv(K, z)
    if tr_noise > 0:
        # bias-compensated pseudo-linear form: for y = (y_true + n)/|.| with tangent noise n ~ (0, Sigma_y),
        # E[pi_y] xi = tr(Sigma_y) (y y^T) xi to first order, so each update pulls the range in by
        # K E[pi_y] xi ~ sbar tr(Sigma_y) P[:, :3] y (y . xi) (sbar: the mean tangent eigenvalue of S^-1); adding it
        # back makes the correction unbiased to first order.  Along an unobservable mode (e.g. range against the
        # UAV's accelerometer bias on a steady circle) nothing else balances this pull (docs/biases.md).  Only
        # near convergence (COMPENSATE_DEG), where the first-order analysis holds and the bias matters; far away
        # the paper's form is kept as it is (the first-order correction would then be wrong, and can lose a run
        # from a large initial error)
        ySy = np.einsum("...i,...ij,...j->...", y, Sinn, y)
        sbar = 2.0 / (np.trace(Sinn, axis1=-2, axis2=-1) - ySy)
        yc = np.sum(y * cam, axis=-1)
        c = np.where(compensate, sbar * tr_noise * yc, 0.0)
        dx = dx + c[..., None] * _mv(P[..., :, 0:3], np.broadcast_to(y, cam.shape))
    if params.estimate_bias and params.bias_excitation_gate:  # the accelerometer biases' null space (docs/biases.md)
        a_exc = state.a_exc if _range_gate_on(params) else None
        M = accel_excitation_projector(state.w_exc, state.R, params, a_exc)
        K = M @ K
        dx = _mv(M, dx)
    KC = np.zeros(state.batch_shape + (n, n))
    KC[..., :, 0:3] = K @ Pi
    IKC = np.eye(n) - KC
    P1 = keep_pd(_sym(IKC @ P @ _T(IKC) + K @ Rm @ _T(K)))  # Joseph form
    out: dict[str, Array] = _apply_correction(state, params, dx)
    out["P"] = P1
    return out


#: smallest eigenvalue kept in the correlation matrix ``D^-1/2 P D^-1/2`` (``D = diag P``) after a measurement
#: update.  The Joseph form is positive semi-definite in exact arithmetic, but a measurement far more precise than
#: the prior (a bearing covariance or range sigma many orders of magnitude below ``P``) leaves a direction whose
#: variance is below the roundoff of the products, where an eigenvalue can come out slightly negative.  Scaled by
#: the diagonal the test is unit free (metres, m/s, rad, biases).
PD_FLOOR = 1e-12


def pd_margin_ok(P: Array) -> Array:
    """Whether each (batched) ``P`` is positive definite with the margin :data:`PD_FLOOR`: the Cholesky
    factorisation of ``D^-1/2 P D^-1/2 - PD_FLOOR I`` succeeds (plain loops, in the order of the compiled twin
    ``kernel._pd_margin_ok``, so both decide alike)."""
    n = P.shape[-1]
    d = np.sqrt(np.maximum(np.diagonal(P, axis1=-2, axis2=-1), 0.0))
    ok = np.all(np.diagonal(P, axis1=-2, axis2=-1) > 0.0, axis=-1)
    dd = np.where(ok[..., None], d, 1.0)
    A = P / (dd[..., :, None] * dd[..., None, :])
    L = np.zeros_like(A)
    for j in range(n):
        sj = A[..., j, j] - PD_FLOOR
        for k in range(j):
            sj = sj - L[..., j, k] * L[..., j, k]
        ok = ok & (sj > 0.0)
        L[..., j, j] = np.sqrt(np.where(ok, sj, 1.0))
        for i in range(j + 1, n):
            si = A[..., i, j]
            for k in range(j):
                si = si - L[..., i, k] * L[..., j, k]
            L[..., i, j] = si / L[..., j, j]
    return ok


def keep_pd(P: Array) -> Array:
    """``P`` unchanged when :func:`pd_margin_ok`, else its diagonal inflated by the relative factor
    ``PD_FLOOR * 4^k`` (k = 0, 1, ...: the smallest that passes; a non-positive diagonal entry first set to
    ``PD_FLOOR`` times the largest): a stated eigenvalue floor where roundoff would break positive definiteness.
    Well-conditioned matrices (those of a normal run) pass unchanged, to the bit."""
    ok = pd_margin_ok(P)
    if np.all(ok):
        return P
    P = np.array(P, dtype=float, copy=True)
    n = P.shape[-1]
    idx = np.arange(n)
    diag = P[..., idx, idx]
    floor = PD_FLOOR * np.maximum(np.max(diag, axis=-1, keepdims=True), 1e-300)
    fix = ~ok[..., None] & ~(diag > 0.0)
    P[..., idx, idx] = np.where(fix, floor, diag)
    c = PD_FLOOR
    for _ in range(24):
        ok = pd_margin_ok(P)
        if np.all(ok):
            break
        diag = P[..., idx, idx]
        P[..., idx, idx] = np.where(ok[..., None], diag, diag + c * diag)
        c *= 4.0
    return P


def _apply_correction(state: ObserverState, params: ObserverParams, dx: Array) -> dict[str, Array]:
    """The state correction ``dx`` of a Riccati update: ``xi``, ``v``, the yaw ``sigma_theta`` rotating ``R_hat``
    about the platform axis (eq. attitude_obs_theta), the accelerometer biases."""
    out: dict[str, Array] = dict(xi=state.xi + dx[..., 0:3], v=state.v + dx[..., 3:6])
    if params.coupled:
        out["R"] = exp_so3(-dx[..., 6, None] * E3) @ state.R
    if params.estimate_bias:
        i = params.i_bias
        out["b_aB"] = state.b_aB + dx[..., i : i + 3]
        out["b_aT"] = state.b_aT + dx[..., i + 3 : i + 6]
    if params.has_yaw_rate_bias:
        out["b_psi"] = state.b_psi + dx[..., params.n - 1]
    return out


def range_update(state: ObserverState, params: ObserverParams, r: float, sigma: float) -> ObserverState:
    """Fuse a measured range ``r = |xi + p_BC|`` (camera to pad centre, e.g. a pad pose's translation or
    MAVLink LANDING_TARGET distance) with standard deviation ``sigma``: an extended-Kalman update of the
    Riccati state linearised at the prediction, ``H = [u^T, 0]`` with ``u = (xi_hat + p_BC)/|xi_hat + p_BC|``,
    in Joseph form.  With ``gating`` an innovation whose NIS (1 dof) exceeds ``range_gate_chi2`` is not fused.
    It is what a bearing cannot see in a vertical final descent (PE pv fails)."""
    n = params.n
    P = state.P
    cam = state.xi + np.asarray(params.p_BC)
    rng = np.sqrt(np.maximum(np.sum(cam * cam, axis=-1), 1e-300))
    u = cam / rng[..., None]
    H = np.zeros(state.batch_shape + (n,))
    H[..., 0:3] = u
    PH = _mv(P, H)  # (n,)
    var = max(float(sigma), 1e-6) ** 2
    S = np.sum(H * PH, axis=-1) + var
    z = float(r) - rng
    nis = z * z / S
    K = PH / S[..., None]
    dx = K * z[..., None]
    IKH = np.eye(n) - K[..., :, None] * H[..., None, :]
    P1 = keep_pd(_sym(IKH @ P @ _T(IKH) + var * (K[..., :, None] * K[..., None, :])))
    out = _apply_correction(state, params, dx)
    out["P"] = P1
    if params.gating:
        accept = nis <= params.range_gate_chi2
        old = dict(xi=state.xi, v=state.v, P=state.P, R=state.R, b_aB=state.b_aB, b_aT=state.b_aT, b_psi=state.b_psi)
        out = {k: _where(accept, val, old[k]) for k, val in out.items()}
    return state.replace(nis_range=nis, **out)


def _dt_since(state: ObserverState, t_last: float, params: ObserverParams) -> float:
    ref = state.t0 if np.isnan(t_last) else t_last
    return float(min(max(state.t - ref, 0.0), params.max_vision_dt))


def fuse_vision(
    state: ObserverState,
    params: ObserverParams,
    bearing: Array | None = None,
    normal: Array | None = None,
    *,
    bearing_cov: Array | None = None,
    normal_cov: Array | None = None,
    range: float | None = None,
    range_sigma: float | None = None,
) -> ObserverState:
    """Fuse a vision sample taken at ``state.t`` (propagate first).  Normal first, then bearing, then range.

    ``bearing_cov``/``normal_cov`` are the frame's covariances (3x3, rank 2, tangent plane, rad^2; see
    :func:`bearing_update`, :func:`frame_normal_var`); ``range`` [m] with ``range_sigma`` [m] is a measured
    camera-to-pad distance (:func:`range_update`, after the bearing so that a first bearing initialises ``xi``).

    A sample stands for the time since the previous one of its kind (at most ``max_vision_dt``; the first one
    since the time origin).  Where the observer was started without ``R0``/``xi0`` the first normal sets
    ``R_hat`` to the smallest rotation taking ``eta`` onto ``e3`` (zero yaw) and the first bearing sets
    ``xi_hat = init_range * y - p_BC``.
    """
    s = state
    if normal is not None:
        eta = np.asarray(normal, dtype=float)
        if not s.R_init:
            s = s.replace(
                R=np.broadcast_to(rotation_between(eta, E3), s.R.shape).copy(),
                R_init=True,
                a_exc=np.zeros_like(s.a_exc),
            )
        s = normal_update(s, params, eta, _dt_since(s, s.t_normal, params), normal_cov).replace(t_normal=s.t)
    if bearing is not None:
        y = np.asarray(bearing, dtype=float)
        if not s.xi_init:
            xi = params.init_range * y - np.asarray(params.p_BC)
            s = s.replace(xi=np.broadcast_to(xi, s.xi.shape).copy(), xi_init=True)
        s = bearing_update(s, params, y, _dt_since(s, s.t_bearing, params), bearing_cov).replace(t_bearing=s.t)
    if range is not None and s.xi_init:
        s = range_update(s, params, range, params.range_sigma if range_sigma is None else range_sigma)
    return s


def step(
    state: ObserverState,
    params: ObserverParams,
    t1: float,
    imu0: ImuSample,
    imu1: ImuSample,
    bearing: Array | None = None,
    normal: Array | None = None,
) -> ObserverState:
    """One observer step: propagate to ``t1``, then fuse the vision sample taken at ``t1`` (if any)."""
    s = propagate(state, params, t1, imu0, imu1)
    if bearing is not None or normal is not None:
        s = fuse_vision(s, params, bearing, normal)
    return s


# ------------------------------------------------------------------------------------------ bias read-out


@dataclass(frozen=True)
class Biases:
    """IMU bias estimates in each IMU's own frame with their standard deviations (zeros/NaN without
    ``estimate_bias``): gyro biases ``b_gB``, ``b_gT`` [rad/s] (from ``P_bg``), accelerometer biases ``b_aB``,
    ``b_aT`` [m/s^2] (from the Riccati matrix ``P``); ``b_gT`` is the bias the observer subtracts from the platform's
    rate (:func:`target_gyro_bias`).  ``observable_gB``/``observable_gT`` say per axis whether the
    data have taught the estimate anything: its standard deviation is below half the prior's ``sqrt(p0_bg)``.
    ``excitation`` (``estimate_bias`` only) is :func:`bias_excitation` now: how far the motion currently excites the
    combinations it alone reveals (0: that combination is not being adapted)."""

    b_gB: Array
    b_gT: Array
    b_aB: Array
    b_aT: Array
    sd_gB: Array
    sd_gT: Array
    sd_aB: Array
    sd_aT: Array
    observable_gB: Array
    observable_gT: Array
    excitation: Array | None = None
    #: the coupled observer's relative yaw-rate bias about the platform axis (``params.has_yaw_rate_bias``), already
    #: included in ``b_gT[2]`` with the opposite sign, and its standard deviation [rad/s] (0 and NaN otherwise)
    b_psi: float = 0.0
    sd_psi: float = float("nan")


def biases_from_state(state: "ObserverState | np.void | Array", params: ObserverParams) -> Biases:
    """:class:`Biases` of one observer state: an :class:`ObserverState` (unbatched) or a record of the compiled
    layout (``observers.layout.STATE_DTYPE``, a 1-element record array or one record)."""

    def get(name: str) -> Array:
        if isinstance(state, ObserverState):
            return np.array(getattr(state, name), dtype=float)
        rec = state[0] if isinstance(state, np.ndarray) and state.shape else state
        return np.array(rec[name], dtype=float)

    nan3 = np.full(3, np.nan)
    if not params.estimate_bias:
        z = np.zeros(3)
        f = np.zeros(3, dtype=bool)
        return Biases(z, z.copy(), z.copy(), z.copy(), nan3, nan3.copy(), nan3.copy(), nan3.copy(), f, f.copy())
    if get("xi").shape != (3,):
        raise ValueError("biases_from_state takes one (unbatched) state")
    P_bg, P = get("P_bg"), get("P")
    b_gT, var_gT = target_gyro_bias(get("b_gT"), get("b_psi"), P_bg, P, params)
    sd_g = np.sqrt(np.maximum(np.concatenate([np.diagonal(P_bg)[0:3], var_gT]), 0.0))
    i = params.i_bias
    sd_a = np.sqrt(np.maximum(np.diagonal(P)[i : i + 6], 0.0))
    obs = sd_g < 0.5 * np.sqrt(params.p0_bg)
    b_psi, sd_psi = (
        (float(get("b_psi")), float(np.sqrt(max(P[params.n - 1, params.n - 1], 0.0))))
        if params.has_yaw_rate_bias
        else (0.0, float("nan"))
    )
    return Biases(
        get("b_gB"),
        b_gT,
        get("b_aB"),
        get("b_aT"),
        sd_g[0:3],
        sd_g[3:6],
        sd_a[0:3],
        sd_a[3:6],
        obs[0:3],
        obs[3:6],
        bias_excitation(get("w_exc"), params),
        b_psi,
        sd_psi,
    )
