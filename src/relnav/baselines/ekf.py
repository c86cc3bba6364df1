"""Multiplicative error-state EKF for ``(R, xi, v)``: the Kalman-filter baseline the observers are compared with.

Same state, inputs and integration scheme as the observers (see docs/baseline.md):

* mean: first-order hold of the IMU samples, Magnus rotation, Simpson specific-force integrals
  (:func:`relnav.observers.core.preintegrate`), ``xi``/``v`` in the body frame frozen at the step start --
  the formulas of :func:`relnav.observers.core.propagate`;
* error state ``dx = (dtheta, dxi, dv)`` (9), **left error in the target frame**:
  ``R = exp(dtheta^x) R_hat``, ``xi = xi_hat + dxi``, ``v = v_hat + dv`` (true minus estimate);
* transition: the exact Jacobian of the discrete mean map, ``Phi = T Phi_s`` with
  ``T = diag(G_T^T, G_B^T, G_B^T)`` and ``Phi_s = [[I,0,0], [-R^T dX_T^x, I, h I], [-R^T dV_T^x, 0, I]]``;
* process noise: continuous-time ``Q_c = G diag(q) G^T`` from the four noise densities (both gyros, both
  accelerometers), integrated over the step in closed form (the frozen error dynamics are nilpotent);
* updates: bearing and normal in the 2-D tangent planes of their predictions (geodesic residual; the bearing's
  shortened to the trust region ``max_bearing_residual``), joint when both come together, Joseph form, then the
  attitude error is reset into ``R_hat`` with the reset Jacobian (the left Jacobian of SO(3), applied once the
  attitude std is below ``reset_max_std``).

Arrays carry optional leading batch axes like :mod:`relnav.observers.core`; the IMU samples may too (one
noise realisation per batch member), which :func:`run_ekf_offline` uses for Monte Carlo.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ..errors import InputError
from ..lie import E3, exp_so3, hat, mv, rotation_between, sym, transpose
from ..observers.core import ImuSample, preintegrate
from ..observers.core import tangent_basis as _core_tangent_basis
from ..observers.offline import build_timeline, present_rows

Array = np.ndarray

#: floors added (in quadrature) to the noise figures so that noise-free data keep Q and R non-singular
GYRO_FLOOR = 1e-4  # rad/s/sqrt(Hz)
ACCEL_FLOOR = 1e-3  # m/s^2/sqrt(Hz)
VISION_FLOOR = 1e-3  # rad per tangent axis

#: E[theta^2] / 3 per axis of the rotation vector of a rotation uniform on SO(3): (pi^2/3 + 2) / 3
_UNIFORM_SO3_VAR = (math.pi**2 / 3.0 + 2.0) / 3.0


_mv, _T, _sym = mv, transpose, sym  # short local names for the many products below


# ------------------------------------------------------------------------------------------ parameters


@dataclass(frozen=True)
class EKFParams:
    """Noise figures and initial uncertainty of the EKF (all standard deviations / densities, SI units).

    ``gyro_*`` [rad/s/sqrt(Hz)] and ``accel_*`` [m/s^2/sqrt(Hz)] are white-noise densities of the UAV (``B``)
    and target (``T``) IMUs; ``bearing_std``/``normal_std`` [rad] per tangent axis of one vision sample;
    ``p0_*`` the initial standard deviations per axis (attitude in rad).
    """

    gyro_B: float = 5e-3
    gyro_T: float = 5e-3
    accel_B: float = 2e-2
    accel_T: float = 2e-2
    bearing_std: float = 5e-3
    normal_std: float = 5e-3
    p0_att: float = 0.1
    p0_xi: float = 0.5
    p0_v: float = 0.2
    #: Gauss-Newton iterations of the vision update (1: plain EKF, >1: iterated EKF)
    iterations: int = 1
    #: include the gyro noise's effect on xi and v (``-xi^x n_B``, ``-v^x n_B``) in Q
    gyro_lever: bool = True
    #: range used to initialise ``xi_hat`` along the first bearing when ``xi0`` is not given [m]
    init_range: float = 5.0
    #: largest IMU gap integrated by the streaming class [s]
    max_imu_gap: float = 0.5
    p_BC: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: trust region of the bearing update [rad]: a geodesic residual longer than this is shortened to it (0: off).
    #: The linear bearing model holds for small residuals; a far-off xi_hat(0) gives residuals up to pi, whose
    #: full linear correction throws xi_hat (and, one sample later, v_hat) tens of metres away
    max_bearing_residual: float = 0.5
    #: the reset Jacobian is applied when the largest attitude std is at most this [rad] (0: never)
    reset_max_std: float = 0.2

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name in ("gyro_lever", "p_BC", "iterations"):
                continue
            val = getattr(self, f.name)
            if not isinstance(val, (int, float)) or isinstance(val, bool) or not np.isfinite(val) or val < 0:
                raise InputError(f"must be a finite number >= 0, got {val!r}", where=f.name)
        for name in ("bearing_std", "normal_std", "p0_att", "p0_xi", "p0_v", "init_range", "max_imu_gap"):
            if getattr(self, name) <= 0:
                raise InputError(f"must be > 0, got {getattr(self, name)!r}", where=name)
        if not isinstance(self.iterations, int) or self.iterations < 1:
            raise InputError(f"must be an integer >= 1, got {self.iterations!r}", where="iterations")
        p = np.asarray(self.p_BC, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InputError("expected 3 finite numbers", where="p_BC")
        object.__setattr__(self, "p_BC", tuple(float(x) for x in p))

    @property
    def P0(self) -> Array:
        return np.diag([self.p0_att**2] * 3 + [self.p0_xi**2] * 3 + [self.p0_v**2] * 3)

    @property
    def q_gyro(self) -> tuple[float, float]:
        """Gyro noise power spectral densities (B, T) [rad^2/s], floor included."""
        return self.gyro_B**2 + GYRO_FLOOR**2, self.gyro_T**2 + GYRO_FLOOR**2

    @property
    def q_accel(self) -> float:
        """Sum of both accelerometers' PSDs [m^2/s^3], floor included."""
        return self.accel_B**2 + self.accel_T**2 + 2 * ACCEL_FLOOR**2

    @property
    def r_bearing(self) -> float:
        return self.bearing_std**2 + VISION_FLOOR**2

    @property
    def r_normal(self) -> float:
        return self.normal_std**2 + VISION_FLOOR**2

    @classmethod
    def from_sensors(cls, sensors: Any, initial: Any = None, **overrides: Any) -> "EKFParams":
        """The one tuning rule used for every scenario.

        Noise figures are the sensors' own (:class:`relnav.sim.sensors.SensorConfig`: the densities of both
        IMUs, ``bearing_noise``, ``normal_noise``), floors added in quadrature; the lever arm is the sensors'.
        ``initial`` gives ``P0``: either an :class:`relnav.sim.scenarios.InitialError` -- per-axis second
        moments (attitude: ``mean^2 + std^2`` of the Euler-angle errors, or that of a rotation uniform on
        SO(3); position/velocity: ``std^2 + |mean|^2/3`` of the initial estimate, whose truth the rule
        cannot know) -- or a tuple ``(att_std_rad, xi_std_m, v_std_mps)``; default: the class defaults.
        """
        kw: dict[str, Any] = dict(
            gyro_B=sensors.uav_imu.gyro_density,
            gyro_T=sensors.target_imu.gyro_density,
            accel_B=sensors.uav_imu.accel_density,
            accel_T=sensors.target_imu.accel_density,
            bearing_std=max(sensors.bearing_noise, 0.0) or VISION_FLOOR,
            normal_std=max(sensors.normal_noise, 0.0) or VISION_FLOOR,
            p_BC=tuple(sensors.p_BC),
        )
        if initial is not None:
            if isinstance(initial, (tuple, list, np.ndarray)):
                a, x, v = (float(z) for z in initial)
            elif getattr(initial, "uniform_attitude", False):
                a = math.sqrt(_UNIFORM_SO3_VAR)
                x = math.sqrt(initial.xi_std**2 + float(np.mean(np.square(initial.xi_mean))))
                v = math.sqrt(initial.v_std**2 + float(np.mean(np.square(initial.v_mean))))
            else:
                a = math.radians(math.hypot(initial.attitude_mean_deg, initial.attitude_std_deg))
                x = math.sqrt(initial.xi_std**2 + float(np.mean(np.square(initial.xi_mean))))
                v = math.sqrt(initial.v_std**2 + float(np.mean(np.square(initial.v_mean))))
            kw.update(p0_att=a, p0_xi=x, p0_v=v)
        return cls.from_overrides(kw, overrides)

    @classmethod
    def from_overrides(cls, base: dict[str, Any], overrides: dict[str, Any]) -> "EKFParams":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise InputError(f"unknown EKF option {unknown[0]!r}; known: {', '.join(sorted(names))}", where=unknown[0])
        return cls(**{**base, **overrides})

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["p_BC"] = list(self.p_BC)
        return d


# --------------------------------------------------------------------------------------------- state


@dataclass(frozen=True)
class EKFState:
    """Estimate ``(R_hat, xi_hat, v_hat)`` and error covariance ``P`` (9x9, order dtheta, dxi, dv) at ``t``."""

    t: float
    R: Array
    xi: Array
    v: Array
    P: Array
    t0: float
    R_init: bool = True
    xi_init: bool = True

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.xi.shape[:-1]

    def replace(self, **kw: object) -> "EKFState":
        return dataclasses.replace(self, **kw)


def initial_state(
    params: EKFParams,
    t0: float,
    R0: Array | None = None,
    xi0: Array | None = None,
    v0: Array | None = None,
    batch_shape: tuple[int, ...] = (),
    P0: Array | None = None,
) -> EKFState:
    """State at the time origin; a missing ``R0``/``xi0`` is set from the first normal/bearing."""
    R = np.broadcast_to(np.eye(3) if R0 is None else np.asarray(R0, float), batch_shape + (3, 3)).copy()
    xi = np.broadcast_to(np.zeros(3) if xi0 is None else np.asarray(xi0, float), batch_shape + (3,)).copy()
    v = np.broadcast_to(np.zeros(3) if v0 is None else np.asarray(v0, float), batch_shape + (3,)).copy()
    P = np.broadcast_to(params.P0 if P0 is None else np.asarray(P0, float), batch_shape + (9, 9)).copy()
    return EKFState(t=float(t0), R=R, xi=xi, v=v, P=P, t0=float(t0), R_init=R0 is not None, xi_init=xi0 is not None)


# --------------------------------------------------------------------------------------- propagation


def discrete_noise(params: EKFParams, h: float, R: Array, xi: Array, v: Array, B: Array) -> Array:
    """``Q_d = int_0^h e^{A s} Q_c e^{A^T s} ds`` in the frames of the step start.

    Frozen error dynamics ``dtheta' = w_th``, ``dxi' = dv + w_xi``, ``dv' = B dtheta + w_v`` with
    ``B = -R_hat^T (dV_T/h)^x``: ``A`` is nilpotent (``A^3 = 0``), so
    ``Q_d = sum_{i,j<=2} A^i Q_c A^{jT} h^{i+j+1} / (i! j! (i+j+1))`` exactly.  ``Q_c = G diag(q) G^T`` with the
    noise inputs ``dtheta: n_T - R_hat n_B``, ``dxi: -xi^x n_B``, ``dv: -v^x n_B - n_aB + R_hat^T n_aT``.
    """
    qB, qT = params.q_gyro
    qa = params.q_accel
    batch = xi.shape[:-1]
    I3 = np.eye(3)
    Qc = np.zeros(batch + (9, 9))
    Qc[..., 6:9, 6:9] = qa * I3
    if params.gyro_lever:
        Qc[..., 0:3, 0:3] = qT * I3
        L = np.concatenate([-R, -hat(xi), -hat(v)], axis=-2)  # (9, 3): input matrix of n_B
        Qc = Qc + qB * (L @ _T(L))
    else:
        Qc[..., 0:3, 0:3] = (qB + qT) * I3
    # A Qc, A2 Qc with A[3:6, 6:9] = I, A[6:9, 0:3] = B, A2[3:6, 0:3] = B  (row operations, no 9x9 products)
    AQ = np.zeros_like(Qc)
    AQ[..., 3:6, :] = Qc[..., 6:9, :]
    AQ[..., 6:9, :] = B @ Qc[..., 0:3, :]
    A2Q = np.zeros_like(Qc)
    A2Q[..., 3:6, :] = AQ[..., 6:9, :]

    def right(M: Array) -> Array:  # M A^T, from (A M^T)^T
        out = np.zeros_like(M)
        out[..., :, 3:6] = M[..., :, 6:9]
        out[..., :, 6:9] = M[..., :, 0:3] @ _T(B)
        return out

    def right2(M: Array) -> Array:  # M A2^T
        out = np.zeros_like(M)
        out[..., :, 3:6] = M[..., :, 0:3] @ _T(B)
        return out

    AQA = right(AQ)
    A2QA = right(A2Q)
    A2QA2 = right2(A2Q)
    Q = (
        h * Qc
        + (h**2 / 2) * (AQ + _T(AQ))
        + (h**3 / 3) * AQA
        + (h**3 / 6) * (A2Q + _T(A2Q))
        + (h**4 / 8) * (A2QA + _T(A2QA))
        + (h**5 / 20) * A2QA2
    )
    return _sym(Q)


def propagate(state: EKFState, params: EKFParams, t1: float, imu0: ImuSample, imu1: ImuSample) -> EKFState:
    """Mean by the observers' scheme (``core.propagate``), covariance ``P <- T (Phi_s P Phi_s^T + Q_d) T^T``."""
    h = float(t1) - state.t
    if h == 0.0:
        return state
    _, GB, dVB, dXB = preintegrate(h, imu0.omega_B, imu1.omega_B, imu0.a_B, imu1.a_B)
    _, GT, dVT, dXT = preintegrate(h, imu0.omega_T, imu1.omega_T, imu0.a_T, imu1.a_T)
    R, xi, v = state.R, state.xi, state.v
    Rt = _T(R)
    V = v + dVB - _mv(Rt, dVT)
    X = xi + h * v + dXB - _mv(Rt, dXT)
    GBt = _T(GB)
    GTt = _T(GT)
    R1 = GTt @ R @ GB
    xi1 = _mv(GBt, X)
    v1 = _mv(GBt, V)

    batch = np.broadcast_shapes(state.batch_shape, GB.shape[:-2], GT.shape[:-2])
    P = np.broadcast_to(state.P, batch + (9, 9))
    # Phi_s = I + N with N[3:6,0:3] = -R^T dX_T^x, N[3:6,6:9] = h I, N[6:9,0:3] = -R^T dV_T^x
    Cx = -Rt @ hat(dXT)
    Cv = -Rt @ hat(dVT)
    NP = np.zeros(batch + (9, 9))
    NP[..., 3:6, :] = Cx @ P[..., 0:3, :] + h * P[..., 6:9, :]
    NP[..., 6:9, :] = Cv @ P[..., 0:3, :]
    M = P + NP  # Phi_s P
    MN = np.zeros_like(M)  # M N^T
    MN[..., :, 3:6] = M[..., :, 0:3] @ _T(Cx) + h * M[..., :, 6:9]
    MN[..., :, 6:9] = M[..., :, 0:3] @ _T(Cv)
    Ps = (
        M
        + MN
        + discrete_noise(
            params,
            h,
            np.broadcast_to(R, batch + (3, 3)),
            np.broadcast_to(xi, batch + (3,)),
            np.broadcast_to(v, batch + (3,)),
            -Rt @ hat(dVT / h),
        )
    )
    Tm = np.zeros(batch + (9, 9))
    Tm[..., 0:3, 0:3] = GTt
    Tm[..., 3:6, 3:6] = GBt
    Tm[..., 6:9, 6:9] = GBt
    P1 = _sym(Tm @ Ps @ _T(Tm))
    return state.replace(t=float(t1), R=R1, xi=xi1, v=v1, P=P1)


# -------------------------------------------------------------------------------------------- updates


def tangent_basis(u: Array) -> Array:
    """(..., 3, 2) orthonormal basis (as columns) of the plane orthogonal to the unit vector ``u``: the observers'
    :func:`relnav.observers.core.tangent_basis` (one definition; the EKF's update is invariant to the choice)."""
    return np.swapaxes(_core_tangent_basis(np.asarray(u, dtype=float)), -1, -2)


def geodesic_residual(u_hat: Array, y: Array, E: Array) -> Array:
    """Tangent coordinates (in basis ``E`` at ``u_hat``) of the log map of ``y`` at ``u_hat``: ``theta * dir``."""
    c = np.sum(u_hat * y, axis=-1)
    d = y - c[..., None] * u_hat
    s = np.linalg.norm(d, axis=-1)
    th = np.arctan2(s, c)
    g = np.where((s > 1e-15)[..., None], d * (th / np.where(s > 1e-15, s, 1.0))[..., None], 0.0)
    return (_T(E) @ g[..., None])[..., 0]


def bearing_model(state: EKFState, params: EKFParams, y: Array) -> tuple[Array, Array, Array]:
    """Residual (2), Jacobian (2x9) and noise (2x2) of ``y = (xi + p_BC)/|xi + p_BC|``."""
    c = state.xi + np.asarray(params.p_BC)
    r = np.linalg.norm(c, axis=-1)
    u = c / r[..., None]
    E = tangent_basis(u)
    z = geodesic_residual(u, np.broadcast_to(y, u.shape), E)
    if params.max_bearing_residual > 0:  # trust region of the linearisation (see EKFParams)
        nz = np.linalg.norm(z, axis=-1, keepdims=True)
        z = z * np.minimum(1.0, params.max_bearing_residual / np.maximum(nz, 1e-300))
    H = np.zeros(state.batch_shape + (2, 9))
    H[..., :, 3:6] = _T(E) / r[..., None, None]
    return z, H, params.r_bearing * np.eye(2)


def normal_model(state: EKFState, params: EKFParams, eta: Array) -> tuple[Array, Array, Array]:
    """Residual, Jacobian and noise of ``eta = R^T e3``: ``d eta = R_hat^T e3^x dtheta``."""
    Rt = _T(state.R)
    u = Rt[..., :, 2]
    E = tangent_basis(u)
    z = geodesic_residual(u, np.broadcast_to(eta, u.shape), E)
    H = np.zeros(state.batch_shape + (2, 9))
    H[..., :, 0:3] = _T(E) @ Rt @ hat(E3)
    return z, H, params.r_normal * np.eye(2)


def left_jacobian(phi: Array) -> Array:
    """Left Jacobian of SO(3), ``J_l(phi) = I + (1 - cos t)/t^2 phi^x + (t - sin t)/t^3 (phi^x)^2``, ``t = |phi|``:
    ``exp(phi + d) = exp(J_l(phi) d) exp(phi)`` to first order in ``d`` (series below 1e-4 rad)."""
    phi = np.asarray(phi, dtype=float)
    t = np.linalg.norm(phi, axis=-1)[..., None, None]
    small = t < 1e-4
    ts = np.where(small, 1.0, t)
    a = np.where(small, 0.5 - t**2 / 24.0, (1.0 - np.cos(ts)) / ts**2)
    b = np.where(small, 1.0 / 6.0 - t**2 / 120.0, (ts - np.sin(ts)) / ts**3)
    W = hat(phi)
    return np.eye(3) + a * W + b * (W @ W)


def kalman_update(state: EKFState, z: Array, H: Array, Rn: Array, reset_max_std: float = 0.2) -> EKFState:
    """Joseph-form update with residual ``z``, then reset of the error into the mean (reset Jacobian applied)."""
    P = state.P
    PHt = P @ _T(H)
    S = H @ PHt + Rn
    K = _T(np.linalg.solve(S, _T(PHt)))
    return _apply(state, _mv(K, z), K, H, Rn, reset_max_std)


def _apply(state: EKFState, dx: Array, K: Array, H: Array, Rn: Array, reset_max_std: float) -> EKFState:
    P = state.P
    IKH = np.eye(9) - K @ H
    P1 = IKH @ P @ _T(IKH) + K @ Rn @ _T(K)
    dth = dx[..., 0:3]
    # reset: R_hat <- exp(dth) R_hat.  The new error e' has exp(e') = exp(e) exp(-dth); with e = dth + d,
    # exp(dth + d) = exp(J_l(dth) d) exp(dth) to first order in d, so e' = J_l(dth) d: the covariance is carried
    # by the left Jacobian of SO(3), exact in dth (its first order is I + dth^x / 2; this filter used to apply
    # I - dth^x / 2).  First order in d only: while the attitude is poorly known (largest prior std above
    # reset_max_std, e.g. the unobserved yaw at start-up) it would mix that variance into the tilt, which the
    # next normal then "measures", collapsing the yaw variance without yaw information; the reset is skipped then.
    G = np.broadcast_to(np.eye(9), P1.shape).copy()
    if reset_max_std > 0:
        sd = np.sqrt(np.max(np.diagonal(P[..., 0:3, 0:3], axis1=-2, axis2=-1), axis=-1))[..., None, None]
        G[..., 0:3, 0:3] = np.where(sd <= reset_max_std, left_jacobian(dth), np.eye(3))
    P1 = _sym(G @ P1 @ _T(G))
    return state.replace(R=exp_so3(dth) @ state.R, xi=state.xi + dx[..., 3:6], v=state.v + dx[..., 6:9], P=P1)


def fuse_vision(
    state: EKFState, params: EKFParams, bearing: Array | None = None, normal: Array | None = None
) -> EKFState:
    """Fuse a vision sample taken at ``state.t`` (propagate first); both parts in one joint 4-D update.

    Without ``R0``/``xi0`` the first normal sets ``R_hat`` to the smallest rotation taking ``eta`` onto ``e3``
    and the first bearing sets ``xi_hat = init_range y - p_BC`` (as the observers do).
    """
    s = state
    if normal is not None and not s.R_init:
        R = rotation_between(np.asarray(normal, float), E3)
        s = s.replace(R=np.broadcast_to(R, s.R.shape).copy(), R_init=True)
    if bearing is not None and not s.xi_init:
        xi = params.init_range * np.asarray(bearing, float) - np.asarray(params.p_BC)
        s = s.replace(xi=np.broadcast_to(xi, s.xi.shape).copy(), xi_init=True)
    if normal is None and bearing is None:
        return s

    def model(x: EKFState) -> tuple[Array, Array, Array]:
        parts = []
        if normal is not None:
            parts.append(normal_model(x, params, np.asarray(normal, float)))
        if bearing is not None:
            parts.append(bearing_model(x, params, np.asarray(bearing, float)))
        if len(parts) == 1:
            return parts[0]
        Rn = np.zeros((4, 4))
        Rn[0:2, 0:2] = parts[0][2]
        Rn[2:4, 2:4] = parts[1][2]
        return (np.concatenate([p[0] for p in parts], axis=-1), np.concatenate([p[1] for p in parts], axis=-2), Rn)

    z, H, Rn = model(s)
    if params.iterations <= 1:
        return kalman_update(s, z, H, Rn, params.reset_max_std)
    # iterated EKF (Gauss-Newton on the MAP cost): relinearise at x_i = x_hat [+] d_i,
    # d_{i+1} = K_i (z_i + H_i d_i); the covariance of the last linearisation (Joseph form), then the reset.
    P = s.P
    d = np.zeros(s.batch_shape + (9,))
    for _ in range(params.iterations):
        xi_ = s.replace(R=exp_so3(d[..., 0:3]) @ s.R, xi=s.xi + d[..., 3:6], v=s.v + d[..., 6:9])
        z, H, Rn = model(xi_)
        PHt = P @ _T(H)
        K = _T(np.linalg.solve(H @ PHt + Rn, _T(PHt)))
        d = _mv(K, z + _mv(H, d))
    return _apply(s, d, K, H, Rn, params.reset_max_std)


def step(
    state: EKFState,
    params: EKFParams,
    t1: float,
    imu0: ImuSample,
    imu1: ImuSample,
    bearing: Array | None = None,
    normal: Array | None = None,
) -> EKFState:
    """Propagate to ``t1``, then fuse the vision sample taken at ``t1`` (if any)."""
    s = propagate(state, params, t1, imu0, imu1)
    if bearing is not None or normal is not None:
        s = fuse_vision(s, params, bearing, normal)
    return s


# ---------------------------------------------------------------------------------------- batch driver


@dataclass(frozen=True)
class EKFHistory:
    """Estimates at the recorded IMU times, like :class:`relnav.observers.offline.History`.

    ``P_diag`` (K, ..., 9); ``P`` the full covariances (K, ..., 9, 9) when ``record_cov`` was set, else None.
    """

    t: Array
    R: Array
    xi: Array
    v: Array
    P_diag: Array
    final: Any
    P: Array | None = None


def timeline(t_imu: Array, imu: Array, t_vis: Array | None) -> tuple[Array, Array, Array, Array]:
    """Union of IMU and vision times with the IMU (first-order hold) there: the observers' time line
    (:func:`relnav.observers.offline.build_timeline`).  ``imu`` is (N, 4, ..., 3) (omega_B, a_B, omega_T, a_T,
    optionally per batch member).  Returns ``(t_all, imu_all, vis_index, is_imu)``."""
    tl = build_timeline(t_imu, imu[:, 0], imu[:, 1], imu[:, 2], imu[:, 3], t_vis)
    return tl.t, tl.imu, tl.vis, tl.is_imu


def drive(
    init: Any,
    propagate_fn: Callable[..., Any],
    fuse_fn: Callable[..., Any],
    t_imu: Array,
    omega_B: Array,
    a_B: Array,
    omega_T: Array,
    a_T: Array,
    t_vis: Array | None,
    bearing: Array | None,
    normal: Array | None,
    *,
    n_cov: int,
    batch_shape: tuple[int, ...],
    record_every: int = 1,
    record_cov: bool = False,
    callback: Callable[[int, Any], None] | None = None,
) -> EKFHistory:
    """Generic offline loop (same time line and ordering as :func:`relnav.observers.offline.run_offline`).

    ``init`` is the initial state; ``propagate_fn(state, t1, imu0, imu1)`` and ``fuse_fn(state, b, n)`` the
    step functions.  IMU arrays are (N, 3) or per batch member (N, *batch, 3); vision (M, 3) or
    (M, *batch, 3), a row with any non-finite value being no measurement.
    """
    imu = np.stack([np.asarray(x, float) for x in np.broadcast_arrays(omega_B, a_B, omega_T, a_T)], axis=1)
    t_all, imu_all, vis, is_imu = timeline(t_imu, imu, t_vis)
    bearing, ok_b = present_rows(bearing)
    normal, ok_n = present_rows(normal)
    rec_idx = np.nonzero(is_imu)[0][::record_every]
    K = len(rec_idx)
    out_R = np.empty((K,) + batch_shape + (3, 3))
    out_xi = np.empty((K,) + batch_shape + (3,))
    out_v = np.empty_like(out_xi)
    out_P = np.empty((K,) + batch_shape + (n_cov,))
    out_C = np.empty((K,) + batch_shape + (n_cov, n_cov)) if record_cov else None
    record = np.full(len(t_all), -1)
    record[rec_idx] = np.arange(K)
    state = init

    def sample(k: int) -> ImuSample:
        x = imu_all[k]
        return ImuSample(x[0], x[1], x[2], x[3])

    prev = sample(0)
    for k in range(len(t_all)):
        cur = sample(k)
        if k > 0:
            state = propagate_fn(state, t_all[k], prev, cur)
        j = vis[k]
        if j >= 0:
            b = bearing[j] if ok_b is not None and ok_b[j] else None
            n = normal[j] if ok_n is not None and ok_n[j] else None
            if b is not None or n is not None:
                state = fuse_fn(state, b, n)
        prev = cur
        r = record[k]
        if r >= 0:
            out_R[r], out_xi[r], out_v[r] = state.R, state.xi, state.v
            out_P[r] = np.diagonal(state.P, axis1=-2, axis2=-1)
            if out_C is not None:
                out_C[r] = state.P
        if callback is not None:
            callback(k, state)
    return EKFHistory(t=t_all[rec_idx], R=out_R, xi=out_xi, v=out_v, P_diag=out_P, final=state, P=out_C)


def run_ekf_offline(
    params: EKFParams,
    t_imu: Array,
    omega_B: Array,
    a_B: Array,
    omega_T: Array,
    a_T: Array,
    t_vis: Array | None = None,
    bearing: Array | None = None,
    normal: Array | None = None,
    *,
    R0: Array | None = None,
    xi0: Array | None = None,
    v0: Array | None = None,
    P0: Array | None = None,
    batch_shape: tuple[int, ...] = (),
    record_every: int = 1,
    record_cov: bool = False,
    callback: Callable[[int, EKFState], None] | None = None,
) -> EKFHistory:
    """Run the EKF over whole streams (signature of :func:`relnav.observers.offline.run_offline`).

    Extras: ``P0`` (default ``params.P0``), ``record_cov`` (keep full covariances), and IMU arrays that may be
    per batch member (N, *batch_shape, 3) -- one noise realisation per run.
    """
    init = initial_state(params, float(np.asarray(t_imu, float)[0]), R0, xi0, v0, batch_shape, P0)
    return drive(
        init,
        lambda s, t1, i0, i1: propagate(s, params, t1, i0, i1),
        lambda s, b, n: fuse_vision(s, params, b, n),
        t_imu,
        omega_B,
        a_B,
        omega_T,
        a_T,
        t_vis,
        bearing,
        normal,
        n_cov=9,
        batch_shape=batch_shape,
        record_every=record_every,
        record_cov=record_cov,
        callback=callback,
    )


# -------------------------------------------------------------------------------------------- streaming


def _vec(x: Any, name: str) -> Array:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"expected 3 numbers, got {x!r}", where=name) from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"expected 3 finite numbers, got {x!r}", where=name)
    return a


def _unit(x: Any, name: str) -> Array:
    a = _vec(x, name)
    n = float(np.linalg.norm(a))
    if n == 0.0 or abs(n - 1.0) > 0.1:
        raise InputError(f"direction has length {n:.3g}, not within 10% of 1", where=name)
    return a / n


class EKF:
    """Streaming error-state EKF with the streaming contract of :class:`relnav.CascadeObserver`.

    ``EKF(R0=None, xi0=None, v0=None, sensors=None, initial=None, **overrides)``: noise figures from
    ``EKFParams.from_sensors(sensors, initial)`` when ``sensors`` is given, else the :class:`EKFParams`
    defaults; keyword overrides are :class:`EKFParams` fields.  ``add_imu`` propagates to each new IMU time
    (fusing queued vision at its own time on the way: propagate-then-correct); a vision sample at the latest
    IMU time is fused there, a late one (older than the latest IMU time) is fused at the latest time
    (no replay), a future one is queued until the IMU passes it.
    """

    def __init__(
        self,
        R0: Any = None,
        xi0: Any = None,
        v0: Any = None,
        *,
        sensors: Any = None,
        initial: Any = None,
        **overrides: Any,
    ) -> None:
        if sensors is not None:
            self.params = EKFParams.from_sensors(sensors, initial, **overrides)
        else:
            self.params = EKFParams.from_overrides({}, overrides)
            if initial is not None:
                self.params = EKFParams.from_sensors(_NoSensors(self.params), initial, **overrides)
        self._R0 = None if R0 is None else np.asarray(R0, dtype=float)
        if self._R0 is not None and (
            self._R0.shape != (3, 3) or np.abs(self._R0.T @ self._R0 - np.eye(3)).max() > 1e-6
        ):
            raise InputError("R0 is not a rotation matrix", where="R0")
        self._xi0 = None if xi0 is None else _vec(xi0, "xi0")
        self._v0 = None if v0 is None else _vec(v0, "v0")
        self._state: EKFState | None = None
        self._imu: ImuSample | None = None
        self._queue: list[tuple[float, Array | None, Array | None]] = []
        self.n_late = 0

    def add_imu(self, t: float, omega_B: Any, a_B: Any, omega_T: Any, a_T: Any) -> None:
        """Both IMUs sampled at ``t`` (strictly increasing).  The first call sets the time origin."""
        t = float(t)
        imu = ImuSample(_vec(omega_B, "omega_B"), _vec(a_B, "a_B"), _vec(omega_T, "omega_T"), _vec(a_T, "a_T"))
        if self._state is None:
            self._state = initial_state(self.params, t, self._R0, self._xi0, self._v0)
            self._imu = imu
            return
        s, prev = self._state, self._imu
        if not math.isfinite(t) or t <= s.t:
            raise InputError(f"IMU time {t!r} is not after the previous sample {s.t!r}", where="t")
        if t - s.t > self.params.max_imu_gap:
            raise InputError(f"IMU gap of {t - s.t:.3g} s exceeds max_imu_gap", where="t")
        t_prev = s.t
        while self._queue and self._queue[0][0] <= t:
            tv, b, n = self._queue.pop(0)
            mid = ImuSample.lerp(t_prev, prev, t, imu, tv)
            s = fuse_vision(propagate(s, self.params, tv, prev, mid), self.params, b, n)
            prev, t_prev = mid, tv
        s = propagate(s, self.params, t, prev, imu)
        self._state, self._imu = s, imu

    def add_vision(self, t: float, bearing: Any = None, normal: Any = None) -> None:
        """Vision captured at ``t``: bearing ``y`` and/or normal ``eta`` (body frame unit vectors)."""
        t = float(t)
        y = None if bearing is None else _unit(bearing, "bearing")
        eta = None if normal is None else _unit(normal, "normal")
        if y is None and eta is None:
            return
        if self._state is None or t > self._state.t:
            self._queue.append((t, y, eta))
            self._queue.sort(key=lambda e: e[0])
            return
        if t < self._state.t:
            self.n_late += 1
        self._state = fuse_vision(self._state, self.params, y, eta)

    def _s(self) -> EKFState:
        if self._state is None:
            raise InputError("no estimate yet: add IMU samples first", where="t")
        return self._state

    @property
    def state(self) -> EKFState:
        return self._s()

    @property
    def t(self) -> float:
        return self._s().t

    @property
    def R(self) -> Array:
        return self._s().R.copy()

    @property
    def xi(self) -> Array:
        return self._s().xi.copy()

    @property
    def v(self) -> Array:
        return self._s().v.copy()

    @property
    def P(self) -> Array:
        """Error covariance (9x9, order dtheta [rad], dxi [m], dv [m/s])."""
        return self._s().P.copy()


class _NoSensors:
    """Adapter: the noise figures of existing params in the shape ``from_sensors`` reads."""

    def __init__(self, p: EKFParams) -> None:
        from types import SimpleNamespace as NS

        self.uav_imu = NS(gyro_density=p.gyro_B, accel_density=p.accel_B)
        self.target_imu = NS(gyro_density=p.gyro_T, accel_density=p.accel_T)
        self.bearing_noise = p.bearing_std
        self.normal_noise = p.normal_std
        self.p_BC = p.p_BC


__all__ = [
    "EKF",
    "EKFHistory",
    "EKFParams",
    "EKFState",
    "discrete_noise",
    "drive",
    "fuse_vision",
    "initial_state",
    "kalman_update",
    "propagate",
    "run_ekf_offline",
    "step",
    "tangent_basis",
    "timeline",
]
