"""The compiled observer: one source of the step maths for ``run_offline``, Monte Carlo and the streaming classes.

Each function here is the compiled twin of a numpy function of :mod:`.core` (the readable reference): same
discretisation, same order of operations wherever it matters, same branches (small-angle series of ``exp_so3``,
gating, re-acquisition, initialisation from the first normal/bearing, the ``dt_v`` rule).  They act in place on a
state record ``s`` (:data:`.layout.STATE_DTYPE`, generated from :class:`.core.ObserverState`) with a parameter
record ``p`` (:data:`.layout.PARAMS_DTYPE`, generated from :class:`.params.ObserverParams`) and a scratch record
``w`` (:data:`WORK_DTYPE`), so nothing is allocated per step.  ``tests/test_kernel.py`` checks every function
against its numpy twin on random inputs to 1e-12, and that every ``ObserverParams`` field is honoured by both.
The slots of the records both twins share (gate counters ``G_*``, health ``H_*``, bias record ``BIAS_*``, a frame's
extras ``X_*``) and their thresholds are named in :mod:`.layout`; the long twins are split into the same named
helpers (``propagate``: ``_transition``, ``_propagate_riccati``, ``_propagate_attitude_covariance``,
``_propagate_bias_sensitivity``, ``_low_pass_rates``; ``bearing_update``: ``_bearing_output``,
``_bearing_covariances``, ``_bearing_nis``, ``_bearing_gate``, ``_nis_low_pass``, ``_bias_trace``,
``_near_prediction``, ``_kalman_correct``).

=====================================  ==========================================
compiled (this module)                 numpy reference (:mod:`.core`)
=====================================  ==========================================
:func:`propagate`                      :func:`.core.propagate` (+ ``process_noise``)
:func:`normal_update`                  :func:`.core.normal_update`
:func:`bearing_update`                 :func:`.core.bearing_update`
:func:`fuse_vision`                    :func:`.core.fuse_vision` (initialisation included)
:func:`run_timeline`                   the loop of :func:`.offline.run_offline` (``backend="numpy"``)
=====================================  ==========================================
"""

from __future__ import annotations

import math

import numpy as np
from .._jit import njit

from .algebra_nb import (
    abat,
    copy3x3,
    dt_since,
    exp_so3,
    mm3,
    mtm3,
    mtv3,
    mv3,
    phi_p_phit,
    preintegrate,
    solve,
    tilt_nis,
)
from .core import COMPENSATE_DEG, KALMAN_YAW_DEG, NORMAL_GAIN_SCALE, PD_FLOOR
from .layout import (
    BIAS_AB,
    BIAS_AT,
    BIAS_GB,
    BIAS_GT,
    BIAS_SD,
    BIAS_W_EXC,
    G_BEARING_OUTLIER,
    G_BEARING_RUN,
    G_NORMAL_FLIPPED,
    G_NORMAL_OUTLIER,
    G_NORMAL_RUN,
    H_FLIP_N,
    H_FUSED_B,
    H_FUSED_N,
    H_NIS_B,
    H_NIS_N,
    H_OUT_B,
    H_OUT_N,
    H_T_BEARING,
    H_T_NORMAL,
    MIN_VISION_DT,
    N_EXT,
    N_HEALTH,
    NMAX,
    TILT_VAR0,
    X_BEARING_COV,
    X_BEARING_COV_STOP,
    X_NORMAL_VAR,
    X_RANGE,
    X_RANGE_SIGMA,
)

Array = np.ndarray

#: scratch arrays of one kernel call (allocated once per run or per streaming observer)
WORK_DTYPE = np.dtype(
    [
        ("u0", "f8", (4, 3)),
        ("u1", "f8", (4, 3)),
        ("wm", "f8", 3),
        ("am", "f8", 3),
        ("tv1", "f8", 3),
        ("tv2", "f8", 3),
        ("tv3", "f8", 3),
        ("GBm", "f8", (3, 3)),
        ("GB", "f8", (3, 3)),
        ("GTm", "f8", (3, 3)),
        ("GT", "f8", (3, 3)),
        ("dVB", "f8", 3),
        ("dXB", "f8", 3),
        ("dVT", "f8", 3),
        ("dXT", "f8", 3),
        ("V", "f8", 3),
        ("X", "f8", 3),
        ("M1", "f8", (3, 3)),
        ("M2", "f8", (3, 3)),
        ("M3", "f8", (3, 3)),
        ("R1", "f8", (3, 3)),
        ("Phi", "f8", (NMAX, NMAX)),
        ("Tn", "f8", (NMAX, NMAX)),
        ("Pn", "f8", (NMAX, NMAX)),
        ("Qm", "f8", (NMAX, NMAX)),
        ("b1", "f8", 3),
        ("c0", "f8", 3),
        ("cm", "f8", 3),
        ("c1", "f8", 3),
        ("ups1", "f8", (3, 6)),
        ("Pi", "f8", (3, 3)),
        ("cam", "f8", 3),
        ("z", "f8", 3),
        ("yp", "f8", 3),
        ("S2", "f8", (2, 2)),
        ("z2", "f8", (2, 1)),
        ("Bt", "f8", (2, 3)),
        ("Sinn", "f8", (3, 3)),
        ("KT", "f8", (3, NMAX)),
        ("dx", "f8", NMAX),
        ("IKC", "f8", (NMAX, NMAX)),
        ("Rm", "f8", (3, 3)),
        ("Rg", "f8", (3, 3)),
        ("db", "f8", 6),
        ("s_inn", "f8", 3),
        ("eta", "f8", 3),
        ("y", "f8", 3),
        ("Hb", "f8", (3, 6)),
        ("KbT", "f8", (3, 6)),
        ("Sb", "f8", (3, 3)),
        ("Lc", "f8", (NMAX, NMAX)),
        ("dc", "f8", NMAX),
    ],
    align=True,
)


def new_work() -> Array:
    """A scratch record array (1,) for the kernel functions."""
    return np.zeros(1, WORK_DTYPE)


# ------------------------------------------------------------------------------------------ propagation


@njit(cache=True, error_model="numpy")
def _phi_target_columns(s, p, w, h):
    """The coupled observer's theta column of Phi and ``b1 = R_hat(t1)^T a_T^x e3`` (core._phi_target_columns)."""
    R, GB, GT, GTm, R1 = s.R, w.GB, w.GT, w.GTm, w.R1
    aT0, aT1 = w.u0[3], w.u1[3]
    c0, cm, c1, tv1, tv2, tv3, wm = w.c0, w.cm, w.c1, w.tv1, w.tv2, w.tv3, w.wm
    c0[0], c0[1], c0[2] = aT0[1], -aT0[0], 0.0  # cross(a, e3) = (a1, -a0, 0)
    cm[0], cm[1], cm[2] = 0.5 * (aT0[1] + aT1[1]), -0.5 * (aT0[0] + aT1[0]), 0.0
    c1[0], c1[1], c1[2] = aT1[1], -aT1[0], 0.0
    mv3(GTm, cm, tv1)  # Gcm
    mv3(GT, c1, tv2)
    for i in range(3):
        tv3[i] = (h / 6.0) * (c0[i] + 4.0 * tv1[i] + tv2[i])  # dB
        wm[i] = (h * h / 6.0) * (c0[i] + 2.0 * tv1[i])  # dXb
    mtv3(R, tv3, tv1)
    mtv3(GB, tv1, tv2)
    for i in range(3):
        w.Phi[3 + i, 6] = tv2[i]
    mtv3(R, wm, tv1)
    mtv3(GB, tv1, tv2)
    for i in range(3):
        w.Phi[i, 6] = tv2[i]
    w.Phi[6, 6] = 1.0
    mtv3(R1, c1, w.b1)


@njit(cache=True, error_model="numpy")
def _phi_bias_columns(s, p, w, h):
    """Accelerometer-bias columns of Phi: ``-int Gamma_B`` and ``+R_hat^T int Gamma_T`` (core._phi_bias_columns)."""
    ib = p._i_bias
    M1, M2, M3, GB = w.M1, w.M2, w.M3, w.GB
    for side in range(2):
        G_m = w.GBm if side == 0 else w.GTm
        G_e = GB if side == 0 else w.GT
        sign = -1.0 if side == 0 else 1.0
        col = ib if side == 0 else ib + 3
        for i in range(3):
            for j in range(3):
                e = 1.0 if i == j else 0.0
                M1[i, j] = (h / 6.0) * (e + 4.0 * G_m[i, j] + G_e[i, j])  # iG
                M2[i, j] = (h * h / 6.0) * (e + 2.0 * G_m[i, j])  # iiG
        if side == 1:
            mtm3(s.R, M1, M3)
            copy3x3(M3, M1)
            mtm3(s.R, M2, M3)
            copy3x3(M3, M2)
        mtm3(GB, M1, M3)
        for i in range(3):
            for j in range(3):
                w.Phi[3 + i, col + j] = sign * M3[i, j]
        mtm3(GB, M2, M3)
        for i in range(3):
            for j in range(3):
                w.Phi[i, col + j] = sign * M3[i, j]
    for i in range(6):
        w.Phi[ib + i, ib + i] = 1.0


@njit(cache=True, error_model="numpy")
def _process_noise(s, p, w, h, sv, c_psi):
    """``Q_d`` of core.process_noise into ``w.Qm`` (built in the same order as there); ``c_psi`` the weight of
    ``b_psi`` in the yaw model (used only with the yaw-rate bias state)."""
    n, Qm, b1 = p._n, w.Qm, w.b1
    st = p.s_theta  # + the unexplained share of the bearing innovations (core.yaw_noise)
    if p.estimate_bias and not (p.coupled and p.yaw_rate_bias_state):  # the unmodelled yaw-rate bias error: the
        st += p.s_theta_adapt  # whole share always (core.yaw_noise)
    elif p.s_theta_adapt > 0.0:
        st += p.s_theta_adapt * max(0.0, 1.0 - 2.0 / max(s.nis_lp, 1e-300))
    for i in range(n):
        for j in range(n):
            Qm[i, j] = 0.0
    h2, h3 = h**2, h**3
    q11, q12, q22 = p.s_xi * h + sv * h3 / 3.0, sv * h2 / 2.0, sv * h
    for i in range(3):
        Qm[i, i] = q11
        Qm[i, 3 + i] = q12
        Qm[3 + i, i] = q12
        Qm[3 + i, 3 + i] = q22
    if p.coupled:
        f11, f12, f22 = st * h**5 / 20.0, st * h**4 / 8.0, st * h3 / 3.0
        for i in range(3):
            for j in range(3):
                bb = b1[i] * b1[j]
                Qm[i, j] += f11 * bb
                Qm[i, 3 + j] += f12 * bb
                Qm[3 + i, j] += f12 * bb
                Qm[3 + i, 3 + j] += f22 * bb
        for i in range(3):
            Qm[i, 6] = st * h3 / 6.0 * b1[i]
            Qm[3 + i, 6] = st * h2 / 2.0 * b1[i]
            Qm[6, i] = Qm[i, 6]
            Qm[6, 3 + i] = Qm[3 + i, 6]
        Qm[6, 6] = st * h
    if p.estimate_bias:
        ib = p._i_bias
        for i in range(6):
            Qm[ib + i, ib + i] = p.s_ba * h
        if p.coupled and p.yaw_rate_bias_state:  # b_psi's random walk integrated by theta (core.process_noise)
            j, sb, c = n - 1, 2.0 * p.s_bg, c_psi
            Qm[6, 6] += c * c * sb * h3 / 3.0
            Qm[6, j] = c * sb * h2 / 2.0
            Qm[j, 6] = Qm[6, j]
            Qm[j, j] = sb * h
    if p.attitude_noise_tau > 0.0 and not p.coupled:  # core.attitude_noise: 2 tau M P_att M^T, M = -R^T a_T^x
        a0 = 0.5 * (w.u0[3, 0] + w.u1[3, 0])
        a1 = 0.5 * (w.u0[3, 1] + w.u1[3, 1])
        a2 = 0.5 * (w.u0[3, 2] + w.u1[3, 2])
        R, Pa, M, T = s.R, s.P_att, w.M1, w.M2
        for i in range(
            3
        ):  # M = R^T a^x: M[i, :] = R[:, i]^T a^x, with a^x = [[0, -a2, a1], [a2, 0, -a0], [-a1, a0, 0]]
            r0, r1, r2 = R[0, i], R[1, i], R[2, i]
            M[i, 0] = r1 * a2 - r2 * a1
            M[i, 1] = -r0 * a2 + r2 * a0
            M[i, 2] = r0 * a1 - r1 * a0
        for i in range(3):  # T = M P_att
            for j in range(3):
                T[i, j] = M[i, 0] * Pa[0, j] + M[i, 1] * Pa[1, j] + M[i, 2] * Pa[2, j]
        c = 2.0 * p.attitude_noise_tau
        for i in range(3):
            for j in range(3):
                sa = c * (T[i, 0] * M[j, 0] + T[i, 1] * M[j, 1] + T[i, 2] * M[j, 2])
                Qm[i, j] += sa * h3 / 3.0
                Qm[i, 3 + j] += sa * h2 / 2.0
                Qm[3 + i, j] += sa * h2 / 2.0
                Qm[3 + i, 3 + j] += sa * h


@njit(cache=True, error_model="numpy")
def _shrunk_transport(h, u0, u1, var, small, out):
    """``out <- exp(h (c w_x, c w_y, w_z)^x)`` for the platform's mid-step rate ``w`` (row 2 of the corrected
    samples) with ``c = |w_xy|^2 / (|w_xy|^2 + var)`` (core.transport_rotation)."""
    wx = 0.5 * (u0[2, 0] + u1[2, 0])
    wy = 0.5 * (u0[2, 1] + u1[2, 1])
    wz = 0.5 * (u0[2, 2] + u1[2, 2])
    q2 = wx * wx + wy * wy
    c = q2 / (q2 + var)
    exp_so3(h * c * wx, h * c * wy, h * wz, small, out)


@njit(cache=True, error_model="numpy")
def _yaw_force_weight(s, p):
    """``|a_T,xy|^2 / (|a_T,xy|^2 + 2 p0_ba)`` of the low-passed platform force (:func:`.core.yaw_force_excitation`)."""
    qa = s.w_exc[2, 0] * s.w_exc[2, 0] + s.w_exc[2, 1] * s.w_exc[2, 1]
    return qa / (qa + 2.0 * p.p0_ba)


@njit(cache=True, error_model="numpy")
def _tilt_rotation_weight(s, p):
    """``|w_T,xy|^2 / (|w_T,xy|^2 + p0_bg)`` of the low-passed platform rate (core.bias_excitation's rotation
    part of ``c_yaw``)."""
    qT = s.w_exc[0, 0] * s.w_exc[0, 0] + s.w_exc[0, 1] * s.w_exc[0, 1]
    return qT / (qT + p.p0_bg)


@njit(cache=True, error_model="numpy")
def _gyro_bias_model(s, p, h):
    """Gauss-Markov model of the gyro biases over ``h`` (:func:`.core.gyro_bias_model`)."""
    f2 = math.exp(-h * p.s_bg / p.p0_bg)
    f = math.sqrt(f2)
    q = (1.0 - f2) * p.p0_bg
    P = s.P_bg
    for i in range(6):
        for j in range(6):
            P[i, j] = f2 * P[i, j] + (q if i == j else 0.0)
    for i in range(3):
        s.b_gB[i] = f * s.b_gB[i]
        s.b_gT[i] = f * s.b_gT[i]


@njit(cache=True, error_model="numpy")
def propagate(s, p, t1, imu0, imu1, w):
    """Propagate the state record ``s`` from ``s.t`` to ``t1`` with the IMU samples ``imu0``, ``imu1`` (4, 3) at
    both ends (:func:`.core.propagate`: eqs. R_observer, pv_observer, cre without innovation; the same named steps
    as there, in the same order)."""
    h = t1 - s.t
    if h == 0.0:
        return
    small = p._small
    u0, u1 = w.u0, w.u1
    _correct_imu(s, p, imu0, imu1, w)
    preintegrate(h, u0[0], u1[0], u0[1], u1[1], small, w.wm, w.am, w.tv1, w.tv2, w.GBm, w.GB, w.dVB, w.dXB)
    preintegrate(h, u0[2], u1[2], u0[3], u1[3], small, w.wm, w.am, w.tv1, w.tv2, w.GTm, w.GT, w.dVT, w.dXT)
    R, xi, v, GB = s.R, s.xi, s.v, w.GB
    mtv3(R, w.dVT, w.tv1)
    mtv3(R, w.dXT, w.tv2)
    for i in range(3):
        w.V[i] = v[i] + w.dVB[i] - w.tv1[i]
        w.X[i] = xi[i] + h * v[i] + w.dXB[i] - w.tv2[i]
    mtm3(w.GT, R, w.M1)
    mm3(w.M1, GB, w.R1)
    c_psi = _transition(s, p, w, h)
    _propagate_riccati(s, p, w, h, c_psi)
    _propagate_attitude_covariance(s, p, w, h)
    if p.estimate_bias:
        _propagate_bias_sensitivity(s, p, w, h)
    if p.estimate_bias or p.kalman_attitude:
        _low_pass_rates(s, p, w, h)
    if _range_gate_on(p) and s.R_init:  # (before the first normal R_hat is a guess: nothing to low-pass)
        _low_pass_force(s, p, w, h)
    mtv3(GB, w.X, xi)
    mtv3(GB, w.V, v)
    copy3x3(w.R1, R)
    s.t = t1


@njit(cache=True, error_model="numpy")
def _correct_imu(s, p, imu0, imu1, w):
    """The samples at both ends into ``w.u0``, ``w.u1`` (rows: w_B, a_B, w_T, a_T), minus the bias estimates with
    ``estimate_bias`` (:func:`.core.correct_imu`)."""
    u0, u1 = w.u0, w.u1
    if p.estimate_bias:
        for i in range(3):
            u0[0, i], u1[0, i] = imu0[0, i] - s.b_gB[i], imu1[0, i] - s.b_gB[i]
            u0[1, i], u1[1, i] = imu0[1, i] - s.b_aB[i], imu1[1, i] - s.b_aB[i]
            u0[2, i], u1[2, i] = imu0[2, i] - s.b_gT[i], imu1[2, i] - s.b_gT[i]
            u0[3, i], u1[3, i] = imu0[3, i] - s.b_aT[i], imu1[3, i] - s.b_aT[i]
        if p.coupled and p.yaw_rate_bias_state:  # + b_psi e3
            u0[2, 2] += s.b_psi
            u1[2, 2] += s.b_psi
    else:
        for r in range(4):
            for i in range(3):
                u0[r, i], u1[r, i] = imu0[r, i], imu1[r, i]


@njit(cache=True, error_model="numpy")
def _transition(s, p, w, h):
    """The Riccati transition matrix into ``w.Phi`` (and ``w.b1`` for the coupled observer); returns the weight
    ``c_psi`` of the yaw-rate bias in the yaw model (1 without that state) (core._transition)."""
    n, Phi, GB = p._n, w.Phi, w.GB
    for i in range(n):
        for j in range(n):
            Phi[i, j] = 0.0
    for i in range(3):
        for j in range(3):
            g = GB[j, i]
            Phi[i, j] = g
            Phi[i, 3 + j] = h * g
            Phi[3 + i, 3 + j] = g
    if p.coupled:
        _phi_target_columns(s, p, w, h)
    c_psi = 1.0
    if p.estimate_bias:
        _phi_bias_columns(s, p, w, h)
        if p.coupled and p.yaw_rate_bias_state:  # theta_dot = c b_psi (core._transition)
            j, c_psi = n - 1, _yaw_force_weight(s, p)
            Phi[6, j] = h * c_psi
            for i in range(3):
                Phi[3 + i, j] = 0.5 * h * c_psi * Phi[3 + i, 6]
                Phi[i, j] = (h / 3.0) * c_psi * Phi[i, 6]
            Phi[j, j] = 1.0
    return c_psi


@njit(cache=True, error_model="numpy")
def _propagate_riccati(s, p, w, h, c_psi):
    """``P <- sym(Phi P Phi^T + Q_d)`` with the ``gamma`` rule on the mid-step (bias-corrected) ``a_T``
    (core._propagate_riccati)."""
    n, u0, u1 = p._n, w.u0, w.u1
    gam = 1.0
    if p.gamma_rule:
        q0 = 0.5 * (u0[3, 0] + u1[3, 0])
        q1 = 0.5 * (u0[3, 1] + u1[3, 1])
        q2 = 0.5 * (u0[3, 2] + u1[3, 2])
        gam = (q0 * q0 + q1 * q1 + q2 * q2) * (s.normal_err + p.gamma_floor)
    P, Pn = s.P, w.Pn
    phi_p_phit(w.Phi, P, n, w.Tn, Pn)
    _process_noise(s, p, w, h, p.s_v * gam, c_psi)
    for i in range(n):
        for j in range(n):
            Pn[i, j] += w.Qm[i, j]
    for i in range(n):
        for j in range(n):
            P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])


@njit(cache=True, error_model="numpy")
def _propagate_attitude_covariance(s, p, w, h):
    """``P_att <- Gamma_T^T P_att Gamma_T + q h I`` (core._propagate_attitude_covariance)."""
    Pa, M2 = s.P_att, w.M2
    GA = w.GT
    if p.kalman_attitude:  # transported by the rate with its noise-level tilt part shrunk
        _shrunk_transport(h, w.u0, w.u1, max(p.gyro_noise_density**2 / (2.0 * h), 1e-300), p._small, w.M3)
        GA = w.M3
    mm3(Pa, GA, M2)
    mtm3(GA, M2, Pa)
    qh = p.gyro_noise_density**2 * h
    for i in range(3):
        for j in range(i + 1, 3):
            a = 0.5 * (Pa[i, j] + Pa[j, i])
            Pa[i, j] = a
            Pa[j, i] = a
        Pa[i, i] += qh


@njit(cache=True, error_model="numpy")
def _propagate_bias_sensitivity(s, p, w, h):
    """The sensitivity ``Upsilon`` of the attitude error to the gyro-bias errors, with its leaking yaw row, and the
    gyro biases' own model (core._propagate_bias_sensitivity)."""
    GT, ups, ups1 = w.GT, s.ups, w.ups1
    if p.ups_transport_shrink:  # tilt part of the platform rate shrunk (core.transport_rotation)
        _shrunk_transport(h, w.u0, w.u1, p.p0_bg, p._small, w.M1)
        GT = w.M1
    for i in range(3):
        for j in range(6):
            ups1[i, j] = GT[0, i] * ups[0, j] + GT[1, i] * ups[1, j] + GT[2, i] * ups[2, j]
    for i in range(3):
        for j in range(3):
            ups[i, j] = ups1[i, j] + h * w.R1[i, j]
            ups[i, 3 + j] = ups1[i, 3 + j] + h * (-1.0 if i == j else 0.0)
    leak = math.exp(-p.ups_leak * h)  # bounded yaw row
    for j in range(6):
        ups[2, j] *= leak
    _gyro_bias_model(s, p, h)


@njit(cache=True, error_model="numpy")
def _low_pass_rates(s, p, w, h):
    """The low-passed platform rate, relative rate and platform force of the excitation weights, with ``R_hat`` at
    the step start (core._low_pass_rates)."""
    u0, u1, R = w.u0, w.u1, s.R
    a = -math.expm1(-h / p.bias_excitation_tau)
    we = s.w_exc
    for i in range(3):
        wTi = 0.5 * (u0[2, i] + u1[2, i])
        wri = -wTi
        for k in range(3):
            wri += R[i, k] * 0.5 * (u0[0, k] + u1[0, k])
        we[0, i] += a * (wTi - we[0, i])
        we[1, i] += a * (wri - we[1, i])
        we[2, i] += a * (0.5 * (u0[3, i] + u1[3, i]) - we[2, i])


@njit(cache=True, error_model="numpy")
def _range_gate_on(p):
    """core._range_gate_on."""
    return p.estimate_bias and p.bias_excitation_gate and p.range_excitation_tau > 0


@njit(cache=True, error_model="numpy")
def _low_pass_force(s, p, w, h):
    """``a_exc`` over the step (core._low_pass_force): the relative specific force, low-passed, and the normalised
    means over ``range_excitation_tau`` of it in B and T and of its square, with ``R_hat`` at the step start."""
    u0, u1, R, ax = w.u0, w.u1, s.R, s.a_exc
    a1 = -math.expm1(-h / p.bias_excitation_tau)
    for i in range(3):
        ar = 0.5 * (u0[1, i] + u1[1, i])
        for k in range(3):
            ar -= R[k, i] * (0.5 * (u0[3, k] + u1[3, k]))
        ax[i] += a1 * (ar - ax[i])
    ax[10] += a1 * (1.0 - ax[10])
    n1 = ax[10]
    f0, f1, f2 = ax[0] / n1, ax[1] / n1, ax[2] / n1
    a2 = -math.expm1(-h / p.range_excitation_tau)
    for i in range(3):
        fi = f0 if i == 0 else (f1 if i == 1 else f2)
        ax[3 + i] += a2 * (fi - ax[3 + i])
        ax[6 + i] += a2 * (R[i, 0] * f0 + R[i, 1] * f1 + R[i, 2] * f2 - ax[6 + i])
    ax[9] += a2 * (f0 * f0 + f1 * f1 + f2 * f2 - ax[9])
    ax[11] += a2 * (1.0 - ax[11])


# ------------------------------------------------------------------------------------------ innovation


@njit(cache=True, error_model="numpy")
def _init_attitude(s, p, eta):
    """``R_hat = rotation_between(eta, e3)`` (zero yaw), the antipodal case included (core.fuse_vision)."""
    cx0, cx1 = eta[1], -eta[0]
    sn = math.sqrt(cx0 * cx0 + cx1 * cx1)
    cs = eta[2]
    ang = math.atan2(sn, cs)
    safe = 1.0 if sn < 1e-12 else sn
    ax0, ax1, ax2 = cx0 / safe, cx1 / safe, 0.0
    if sn < 1e-12 and cs < 0:
        if abs(eta[0]) < 0.9:  # cross(a, e1) = (0, a2, -a1)
            al0, al1, al2 = 0.0, eta[2], -eta[1]
        else:  # cross(a, e2) = (-a2, 0, a0)
            al0, al1, al2 = -eta[2], 0.0, eta[0]
        nal = math.sqrt(al0 * al0 + al1 * al1 + al2 * al2)
        ax0, ax1, ax2 = al0 / nal, al1 / nal, al2 / nal
    exp_so3(ax0 * ang, ax1 * ang, ax2 * ang, p._small, s.R)
    s.R_init = True
    for i in range(s.a_exc.shape[0]):  # the force's means restart with the attitude (core.fuse_vision)
        s.a_exc[i] = 0.0


@njit(cache=True, error_model="numpy")
def _gates_apply(s, p):
    """Whether the chi-square gates test: the tilt's standard deviation below ``gate_tilt_sigma_deg``
    (core._gates_apply)."""
    return 0.5 * (s.P_att[0, 0] + s.P_att[1, 1]) <= math.radians(p.gate_tilt_sigma_deg) ** 2


@njit(cache=True, error_model="numpy")
def _normal_gate(s, p, eta, var):
    """Chi-square gate of the normal (core.normal_update): returns (accept, force); counts the rejection."""
    R, xi, gate, chi2 = s.R, s.xi, s.gate, p.gate_chi2
    ok = tilt_nis(R, eta[0], eta[1], eta[2], var) <= chi2 or not _gates_apply(s, p)
    y0, y1, y2 = xi[0] + p.p_BC[0], xi[1] + p.p_BC[1], xi[2] + p.p_BC[2]
    ny = max(math.sqrt(y0 * y0 + y1 * y1 + y2 * y2), 1e-12)
    y0, y1, y2 = y0 / ny, y1 / ny, y2 / ny
    ye = 2.0 * (y0 * eta[0] + y1 * eta[1] + y2 * eta[2])
    flipped = False
    if not ok:  # the mirror image about the line of sight, or the opposite, passes: a flipped normal
        flipped = (
            tilt_nis(R, ye * y0 - eta[0], ye * y1 - eta[1], ye * y2 - eta[2], var) <= chi2
            or tilt_nis(R, -eta[0], -eta[1], -eta[2], var) <= chi2
        )
    force = (not ok) and (gate[G_NORMAL_RUN] + 1 >= p.gate_reacquire)
    accept = ok or force
    if not accept:
        gate[G_NORMAL_FLIPPED if flipped else G_NORMAL_OUTLIER] += 1
        gate[G_NORMAL_RUN] += 1
    else:
        gate[G_NORMAL_RUN] = 0
    return accept, force


@njit(cache=True, error_model="numpy")
def _null_pair(R, k, sign, d):
    """``d <- (R_hat^T e_k, sign e_k) / sqrt 2`` (core._null_pair)."""
    r = 1.0 / math.sqrt(2.0)
    for j in range(3):
        d[j] = r * R[k, j]
        d[3 + j] = r * sign if j == k else 0.0


@njit(cache=True, error_model="numpy")
def _deflate_rows(KT, off, d, g):
    """``K <- (I - g d d^T) K`` on the 6 rows of ``K`` (columns of the 3-row ``KT``) from ``off`` (core._deflated)."""
    for a in range(3):
        acc = 0.0
        for j in range(6):
            acc += KT[a, off + j] * d[j]
        for j in range(6):
            KT[a, off + j] -= g * acc * d[j]


@njit(cache=True, error_model="numpy")
def _excitation_project(s, p, KT, d):
    """``K <- M K`` (:func:`.core.excitation_projector`) over the four directions ``(R_hat^T e_j, +-e_j) / sqrt 2``
    with the weights of :func:`.core.bias_excitation`."""
    we, R = s.w_exc, s.R
    qxy = we[1, 0] * we[1, 0] + we[1, 1] * we[1, 1]
    qz = we[1, 2] * we[1, 2]
    c_yaw = _tilt_rotation_weight(s, p)
    if p.coupled and not p.yaw_rate_bias_state:  # the coupled observer also sees the yaw through the platform's
        c_yaw = 1.0 - (1.0 - c_yaw) * (1.0 - _yaw_force_weight(s, p))  # force (with b_psi: the Riccati's route)
    c_tilt = qxy / (qxy + 2.0 * p.p0_bg)
    c_null = qz / (qz + 2.0 * p.p0_bg)
    _null_pair(R, 2, -1.0, d)
    _deflate_rows(KT, 0, d, 1.0 - c_yaw)
    _null_pair(R, 2, 1.0, d)
    _deflate_rows(KT, 0, d, 1.0 - c_tilt)
    for k in range(2):
        _null_pair(R, k, 1.0, d)
        _deflate_rows(KT, 0, d, 1.0 - c_null)


@njit(cache=True, error_model="numpy")
def _gyro_bias_adapt(s, p, w, dt, accept, kap, kz0, kz1, var):
    """Covariance-weighted gyro-bias step of :func:`.core.gyro_bias_update`: ``H = -pi_e3 Ups``,
    ``K = P_bg H^T (H P_bg H^T + var I)^-1``, ``db = K s``, Joseph form, ``R <- exp(-(Ups db)^x) R``; then
    ``Ups <- (I + K_att pi_e3) Ups`` with the attitude gain's tilt fraction ``kap`` and yaw row ``(kz0, kz1)``."""
    ups, P, H, KT, Sb, db, s_inn, tv2 = s.ups, s.P_bg, w.Hb, w.KbT, w.Sb, w.db, w.s_inn, w.tv2
    vb = max(var, 1e-12)
    for j in range(6):
        H[0, j] = -ups[0, j]
        H[1, j] = -ups[1, j]
        H[2, j] = 0.0
    for i in range(3):  # K^T = S^-1 H P
        for j in range(6):
            acc = 0.0
            for k in range(6):
                acc += H[i, k] * P[k, j]
            KT[i, j] = acc
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(6):
                acc += KT[i, k] * H[j, k]
            Sb[i, j] = acc + (vb if i == j else 0.0)
    solve(Sb, 3, KT, 6)
    if p.bias_excitation_gate:
        _excitation_project(s, p, KT, w.db)
    fac = 1.0 if accept else 0.0
    for j in range(6):
        db[j] = fac * (KT[0, j] * s_inn[0] + KT[1, j] * s_inn[1] + KT[2, j] * s_inn[2])
    for i in range(3):
        acc = 0.0
        for j in range(6):
            acc += ups[i, j] * db[j]
        tv2[i] = -acc
    for i in range(3):
        s.b_gB[i] += db[i]
        s.b_gT[i] += db[3 + i]
    exp_so3(tv2[0], tv2[1], tv2[2], p._small, w.M1)
    mm3(w.M1, s.R, w.M2)
    copy3x3(w.M2, s.R)
    if accept:
        IKH, Pn = w.IKC, w.Pn
        for i in range(6):
            for j in range(6):
                IKH[i, j] = (1.0 if i == j else 0.0) - (KT[0, i] * H[0, j] + KT[1, i] * H[1, j] + KT[2, i] * H[2, j])
        abat(IKH, P, 6, w.Tn, Pn)
        for i in range(6):
            for j in range(6):
                Pn[i, j] += vb * (KT[0, i] * KT[0, j] + KT[1, i] * KT[1, j] + KT[2, i] * KT[2, j])
        for i in range(6):
            for j in range(6):
                P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
        for j in range(6):  # the attitude correction's effect on the error: eps <- (I + K_att pi_e3) eps
            u0, u1 = ups[0, j], ups[1, j]
            ups[2, j] += kz0 * u0 + kz1 * u1
            ups[0, j] = (1.0 - kap) * u0
            ups[1, j] = (1.0 - kap) * u1


@njit(cache=True, error_model="numpy")
def normal_update(s, p, eta, dt, w, nvar=math.nan):
    """Attitude correction by one normal sample (:func:`.core.normal_update`: eqs. R_observer, sigma_R, the exact
    flow over ``dt``), with the optional gyro-bias adaptation and gate.  ``nvar``: the frame's per-axis variance
    ``tr(normal_cov)/2`` (NaN: none; then ``normal_noise^2`` and ``k_R``, else :func:`.core.frame_normal_var`)."""
    k_R, nn2 = p.k_R, p.normal_noise**2
    if nvar == nvar:  # a frame covariance: its variance, and the gain scaled within core.NORMAL_GAIN_SCALE
        v = max(nvar, 1e-18)
        k_R = p.k_R * min(max(nn2 / v, NORMAL_GAIN_SCALE[0]), NORMAL_GAIN_SCALE[1])
        nn2 = v
    R, R1, M1 = s.R, w.R1, w.M1
    Pa = s.P_att
    mv3(R, eta, w.tv1)  # r = R_hat eta
    r0, r1, r2 = w.tv1[0], w.tv1[1], w.tv1[2]
    w.s_inn[0], w.s_inn[1], w.s_inn[2] = r1, -r0, 0.0
    sn = math.sqrt(r1 * r1 + r0 * r0)
    th0 = math.atan2(sn, r2)
    kalman = p.kalman_attitude  # the tilt's Kalman fraction and the yaw row (both observers)
    pt = 0.5 * (Pa[0, 0] + Pa[1, 1])  # core.ObserverState.p_tilt
    pa02, pa12, pa22 = Pa[0, 2], Pa[1, 2], Pa[2, 2]
    if kalman and p.coupled:  # the yaw variance is the Riccati's (core._yaw_from_riccati)
        c_in = math.sqrt(max(s.P[6, 6], 0.0) / pa22) if pa22 > 0.0 else 0.0
        pa02, pa12, pa22 = c_in * pa02, c_in * pa12, s.P[6, 6]
    if kalman:  # the tilt's Kalman fraction, floored at the rate of 0.05 k_R (core.normal_update)
        nn2 = max(nn2, 1e-18)  # a noise-free normal (normal_noise 0): S_tt stays invertible
        kap = max(pt / (pt + nn2), -math.expm1(-2.0 * NORMAL_GAIN_SCALE[0] * p.k_R * dt))
    else:
        kap = -math.expm1(-2.0 * k_R * dt)
    th1 = 2.0 * math.atan(math.tan(0.5 * th0) * (1.0 - kap))
    scale = (th0 - th1) / sn if sn > 1e-300 else 0.0
    exp_so3(scale * r1, scale * -r0, 0.0, p._small, M1)
    mm3(M1, R, R1)  # flowed attitude
    kz0, kz1 = 0.0, 0.0
    near = th0 <= math.radians(KALMAN_YAW_DEG)
    if p.coupled:  # and the yaw known to that angle (core.normal_update)
        near = near and pa22 <= math.radians(KALMAN_YAW_DEG) ** 2
    if kalman and near:  # the yaw row of the Kalman gain, -S_tt^-1 P_att[0:2, 2]
        a, b, d = Pa[0, 0] + nn2, Pa[0, 1], Pa[1, 1] + nn2
        det = a * d - b * b
        c_rot = _tilt_rotation_weight(s, p) ** 2  # the yaw's excitation by the platform's tilt rotation, squared
        kz0 = -c_rot * (d * pa02 - b * pa12) / det
        kz1 = -c_rot * (a * pa12 - b * pa02) / det
        ez = kz0 * r1 - kz1 * r0  # k_z . s_inn
        exp_so3(0.0, 0.0, -ez, p._small, M1)
        mm3(M1, R1, w.M2)
        copy3x3(w.M2, R1)
    nerr_new = 1.0 - r2
    var = pt + nn2  # the tilt variance + the normal's noise
    s.nis_normal = th0 * th0 / var
    accept = True
    force = False
    if p.gating:
        accept, force = _normal_gate(s, p, eta, var)
    if accept:
        copy3x3(R1, R)
        s.normal_err = nerr_new
        # Joseph form of the gain K = [[-kap I2, 0], [kz, 0]] on s = -pi_e3 eps (core.normal_update):
        # P <- A P A^T + nv K pi K^T, A = I + K pi = [[1 - kap, 0, 0], [0, 1 - kap, 0], [kz0, kz1, 1]]
        mk = 1.0 - kap
        p00, p01, p02, p11, p12, p22 = Pa[0, 0], Pa[0, 1], pa02, Pa[1, 1], pa12, pa22
        q02 = mk * (kz0 * p00 + kz1 * p01 + p02)
        q12 = mk * (kz0 * p01 + kz1 * p11 + p12)
        q22 = kz0 * kz0 * p00 + 2.0 * kz0 * kz1 * p01 + kz1 * kz1 * p11 + 2.0 * (kz0 * p02 + kz1 * p12) + p22
        Pa[0, 0] = mk * mk * p00 + kap * kap * nn2
        Pa[1, 1] = mk * mk * p11 + kap * kap * nn2
        Pa[0, 1] = Pa[1, 0] = mk * mk * p01
        Pa[0, 2] = Pa[2, 0] = q02 - kap * kz0 * nn2
        Pa[1, 2] = Pa[2, 1] = q12 - kap * kz1 * nn2
        Pa[2, 2] = q22 + (kz0 * kz0 + kz1 * kz1) * nn2
        if kalman and p.coupled:  # given back to the Riccati, theta's covariances scaled alike (core._yaw_to_riccati)
            P, t = s.P, s.P[6, 6]
            if t > 0.0:
                c = math.sqrt(max(Pa[2, 2], 0.0) / t)
                for i in range(P.shape[0]):
                    P[i, 6] *= c
                for i in range(P.shape[0]):
                    P[6, i] *= c
                P[6, 6] = Pa[2, 2]
        if force:  # re-acquired: the tilt is uncertain again (tilt block TILT_VAR0, uncorrelated with the yaw)
            for i in range(3):
                Pa[0, i] = Pa[i, 0] = Pa[1, i] = Pa[i, 1] = 0.0
            Pa[0, 0] = Pa[1, 1] = TILT_VAR0
    if p.estimate_bias:
        _gyro_bias_adapt(s, p, w, dt, accept, kap, kz0, kz1, var)


@njit(cache=True, error_model="numpy")
def _bearing_nis(s, p, w, rng2):
    """NIS (2 dof) of the innovation ``w.z`` in the tangent plane of ``w.yp`` against the sensor noise."""
    yp, Bt, z, z2, S2, P, M1 = w.yp, w.Bt, w.z, w.z2, w.S2, s.P, w.M1
    if abs(yp[0]) < 0.9:  # tangent_basis(yp): cross(yp, e1)
        e0, e1_, e2 = 0.0, yp[2], -yp[1]
    else:  # cross(yp, e2)
        e0, e1_, e2 = -yp[2], 0.0, yp[0]
    ne = math.sqrt(e0 * e0 + e1_ * e1_ + e2 * e2)
    e0, e1_, e2 = e0 / ne, e1_ / ne, e2 / ne
    Bt[0, 0], Bt[0, 1], Bt[0, 2] = e0, e1_, e2
    Bt[1, 0] = yp[1] * e2 - yp[2] * e1_
    Bt[1, 1] = yp[2] * e0 - yp[0] * e2
    Bt[1, 2] = yp[0] * e1_ - yp[1] * e0
    Rg = w.Rg  # the gate's sensor noise, position-equivalent (3x3)
    for i in range(2):
        z2[i, 0] = Bt[i, 0] * z[0] + Bt[i, 1] * z[1] + Bt[i, 2] * z[2]
        for j in range(3):
            M1[i, j] = (
                Bt[i, 0] * (P[0, j] + Rg[0, j]) + Bt[i, 1] * (P[1, j] + Rg[1, j]) + Bt[i, 2] * (P[2, j] + Rg[2, j])
            )
    for i in range(2):
        for j in range(2):
            S2[i, j] = M1[i, 0] * Bt[j, 0] + M1[i, 1] * Bt[j, 1] + M1[i, 2] * Bt[j, 2]
    zz0, zz1 = z2[0, 0], z2[1, 0]
    solve(S2, 2, z2, 1)
    return zz0 * z2[0, 0] + zz1 * z2[1, 0]


@njit(cache=True, error_model="numpy")
def _bearing_nis_p(s, w):
    """The NIS of ``w.z`` against ``P`` alone (no sensor noise), in the plane ``w.Bt`` of :func:`_bearing_nis`."""
    Bt, z, P = w.Bt, w.z, s.P
    z0 = Bt[0, 0] * z[0] + Bt[0, 1] * z[1] + Bt[0, 2] * z[2]
    z1 = Bt[1, 0] * z[0] + Bt[1, 1] * z[1] + Bt[1, 2] * z[2]
    S = w.S2
    for i in range(2):
        for j in range(2):
            acc = 0.0
            for k in range(3):
                acc += Bt[i, k] * (P[k, 0] * Bt[j, 0] + P[k, 1] * Bt[j, 1] + P[k, 2] * Bt[j, 2])
            S[i, j] = acc
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    if not det > 0.0:
        return math.inf
    return (S[1, 1] * z0 * z0 - (S[0, 1] + S[1, 0]) * z0 * z1 + S[0, 0] * z1 * z1) / det


@njit(cache=True, error_model="numpy")
def _bearing_output(s, p, w, dt):
    """Output matrix ``w.Pi``, innovation ``w.z``, plane normal ``w.yp``; returns ``|cam|^2``, the covariance r_d
    and whether the output was linearised at the prediction (core.bearing_update)."""
    y, Pi, cam, z, yp = w.y, w.Pi, w.cam, w.z, w.yp
    for i in range(3):
        for j in range(3):
            Pi[i, j] = (1.0 if i == j else 0.0) - y[i] * y[j]
        cam[i] = s.xi[i] + p.p_BC[i]
    rng2 = cam[0] * cam[0] + cam[1] * cam[1] + cam[2] * cam[2]
    mv3(Pi, cam, z)
    for i in range(3):
        z[i] = -z[i]
        yp[i] = y[i]
    r_d = 1.0 / (p.D * dt)
    if p.bearing_noise > 0:  # per-sample covariance of the position-equivalent noise, near convergence
        rr = math.sqrt(max(rng2, 1e-300))
        yh0, yh1, yh2 = cam[0] / rr, cam[1] / rr, cam[2] / rr
        if y[0] * yh0 + y[1] * yh1 + y[2] * yh2 > p._cos_lin:  # linearise at the prediction
            r_d = max(rng2, 1e-6) * p.bearing_noise**2
            yp[0], yp[1], yp[2] = yh0, yh1, yh2
            for i in range(3):
                for j in range(3):
                    Pi[i, j] = (1.0 if i == j else 0.0) - yp[i] * yp[j]
            mv3(Pi, y, w.tv1)
            sr = math.sqrt(rng2)
            for i in range(3):
                z[i] = sr * w.tv1[i]
            return rng2, r_d, True
    return rng2, r_d, False


@njit(cache=True, error_model="numpy")
def _deflate_gain_and_correction(KT, dx, off, d, g):
    """``K <- (I - g d d^T) K`` and ``dx <- (I - g d d^T) dx`` on the 6 rows from ``off`` (one direction of
    :func:`.core._deflated` applied to the Riccati gain and its correction)."""
    _deflate_rows(KT, off, d, g)
    acc = 0.0
    for j in range(6):
        acc += dx[off + j] * d[j]
    for j in range(6):
        dx[off + j] -= g * acc * d[j]


@njit(cache=True, error_model="numpy")
def _accel_excitation_project(s, p, KT, dx, d):
    """``K <- M K``, ``dx <- M dx`` on the accelerometer-bias rows (:func:`.core.accel_excitation_projector`):
    ``d_k = (R_hat^T e_k, e_k) / sqrt 2``, ``c_k = |w_r x e_k|^2 / (|w_r x e_k|^2 + 2 p0_bg)``, and before those
    the two directions of :func:`.core.range_bias_excitation`."""
    ib, wr = p._i_bias, s.w_exc[1]
    if _range_gate_on(p):  # first the biases along the relative force, as far as it varies
        # (core.range_bias_excitation); the null pairs after, so their gating stays exact
        ax = s.a_exc
        n2 = ax[11]
        if n2 > 0:
            s2 = ax[9] / n2
            for side in range(2):
                m0, m1, m2 = ax[3 + 3 * side] / n2, ax[4 + 3 * side] / n2, ax[5 + 3 * side] / n2
                mm = m0 * m0 + m1 * m1 + m2 * m2
                if mm > 1e-12:
                    q = max(s2 - mm, 0.0)
                    g = n2 * (1.0 - q / (q + 2.0 * p.p0_ba)) * mm * mm / (mm * mm + p.p0_ba * p.p0_ba)
                    nm = math.sqrt(mm)
                    for j in range(6):
                        d[j] = 0.0
                    d[3 * side], d[3 * side + 1], d[3 * side + 2] = m0 / nm, m1 / nm, m2 / nm
                    _deflate_gain_and_correction(KT, dx, ib, d, g)
    for k in range(3):
        q = wr[0] * wr[0] + wr[1] * wr[1] + wr[2] * wr[2] - wr[k] * wr[k]
        g = 1.0 - q / (q + 2.0 * p.p0_bg)
        _null_pair(s.R, k, 1.0, d)
        _deflate_gain_and_correction(KT, dx, ib, d, g)
    if p.coupled and p.yaw_rate_bias_state:  # b_psi as far as the platform's force reveals the yaw (core)
        j, c = p._n - 1, _yaw_force_weight(s, p)
        for a in range(3):
            KT[a, j] *= c
        dx[j] *= c


@njit(cache=True, error_model="numpy")
def _kalman_correct(s, p, w, tr_noise):
    """Kalman gain, Joseph-form covariance (measurement covariance ``w.Rm``) and the state correction
    (core.bearing_update); ``tr_noise`` > 0: the trace of the bearing's noise covariance, whose range-shortening
    bias is removed from the correction (pseudo-linear form)."""
    n, P, Pi, KT, Sinn, dx, IKC, Pn, z, Rm = p._n, s.P, w.Pi, w.KT, w.Sinn, w.dx, w.IKC, w.Pn, w.z, w.Rm
    mm3(Pi, P, w.M1)  # Pi P33 (reads P[0:3, 0:3])
    mm3(w.M1, Pi, Sinn)
    for i in range(3):
        for j in range(3):
            Sinn[i, j] += Rm[i, j]
    comp = 0.0
    if tr_noise > 0:  # before the solve, which factorises Sinn in place
        y, cam = w.y, w.cam
        ySy = 0.0
        for i in range(3):
            for j in range(3):
                ySy += y[i] * Sinn[i, j] * y[j]
        comp = (
            2.0
            / (Sinn[0, 0] + Sinn[1, 1] + Sinn[2, 2] - ySy)
            * tr_noise
            * (y[0] * cam[0] + y[1] * cam[1] + y[2] * cam[2])
        )
    for i in range(3):  # K^T = Sinn^-1 Pi P[:3, :]
        for j in range(n):
            KT[i, j] = P[j, 0] * Pi[0, i] + P[j, 1] * Pi[1, i] + P[j, 2] * Pi[2, i]
    solve(Sinn, 3, KT, n)
    for i in range(n):
        dx[i] = KT[0, i] * z[0] + KT[1, i] * z[1] + KT[2, i] * z[2]
    if tr_noise > 0:  # + sbar tr(Sigma_y) (y . cam) P[:, :3] y (core.bearing_update)
        y = w.y
        for i in range(n):
            dx[i] += comp * (P[i, 0] * y[0] + P[i, 1] * y[1] + P[i, 2] * y[2])
    if p.estimate_bias and p.bias_excitation_gate:
        _accel_excitation_project(s, p, KT, dx, w.db)
    for i in range(n):  # I - [K Pi, 0]
        for j in range(n):
            IKC[i, j] = 1.0 if i == j else 0.0
        for j in range(3):
            IKC[i, j] = IKC[i, j] - (KT[0, i] * Pi[0, j] + KT[1, i] * Pi[1, j] + KT[2, i] * Pi[2, j])
    abat(IKC, P, n, w.Tn, Pn)
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for a in range(3):
                acc += KT[a, i] * (Rm[a, 0] * KT[0, j] + Rm[a, 1] * KT[1, j] + Rm[a, 2] * KT[2, j])
            Pn[i, j] += acc
    for i in range(n):
        for j in range(n):
            P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
    _keep_pd(P, n, w)
    _apply_dx(s, p, w)


@njit(cache=True, error_model="numpy")
def _pd_margin_ok(P, n, w):
    """:func:`.core.pd_margin_ok`: the Cholesky factorisation of ``D^-1/2 P D^-1/2 - PD_FLOOR I`` succeeds."""
    d, L = w.dc, w.Lc
    for i in range(n):
        if not P[i, i] > 0.0:
            return False
        d[i] = math.sqrt(P[i, i])
    for j in range(n):
        sj = P[j, j] / (d[j] * d[j]) - PD_FLOOR
        for k in range(j):
            sj = sj - L[j, k] * L[j, k]
        if not sj > 0.0:
            return False
        L[j, j] = math.sqrt(sj)
        for i in range(j + 1, n):
            si = P[i, j] / (d[i] * d[j])
            for k in range(j):
                si = si - L[i, k] * L[j, k]
            L[i, j] = si / L[j, j]
    return True


@njit(cache=True, error_model="numpy")
def _keep_pd(P, n, w):
    """:func:`.core.keep_pd` in place: the stated eigenvalue floor after a measurement update."""
    if _pd_margin_ok(P, n, w):
        return
    big = 1e-300
    for i in range(n):
        big = max(big, P[i, i])
    for i in range(n):
        if not P[i, i] > 0.0:
            P[i, i] = PD_FLOOR * big
    c = PD_FLOOR
    for _ in range(24):
        if _pd_margin_ok(P, n, w):
            return
        for i in range(n):
            P[i, i] = P[i, i] + c * P[i, i]
        c *= 4.0


@njit(cache=True, error_model="numpy")
def _apply_dx(s, p, w):
    """The state correction ``w.dx`` of a Riccati update (core._apply_correction)."""
    dx = w.dx
    for i in range(3):
        s.xi[i] += dx[i]
        s.v[i] += dx[3 + i]
    if p.coupled:  # sigma_theta rotates R_hat about the platform axis (eq. attitude_obs_theta)
        exp_so3(0.0, 0.0, -dx[6], p._small, w.M1)
        mm3(w.M1, s.R, w.M2)
        copy3x3(w.M2, s.R)
    if p.estimate_bias:
        ib = p._i_bias
        for i in range(3):
            s.b_aB[i] += dx[ib + i]
            s.b_aT[i] += dx[ib + 3 + i]
        if p.coupled and p.yaw_rate_bias_state:
            s.b_psi += dx[p._n - 1]


@njit(cache=True, error_model="numpy")
def _bearing_covariances(p, w, rng2, r_d, bc):
    """Measurement covariance ``w.Rm`` (Riccati update) and the gate's ``w.Rg`` (core.bearing_update); ``bc``
    (3, 3) is the frame's bearing covariance (NaN in ``bc[0, 0]``: none)."""
    Rm, Rg, y = w.Rm, w.Rg, w.y
    if bc[0, 0] == bc[0, 0]:
        half_tr = 0.5 * (bc[0, 0] + bc[1, 1] + bc[2, 2])
        rf = max(rng2, 1e-6)
        for i in range(3):
            for j in range(3):
                c = bc[i, j] + half_tr * y[i] * y[j]
                Rm[i, j] = rf * c
                Rg[i, j] = rng2 * c
        return
    sig = p.bearing_noise if p.bearing_noise > 0 else p.gate_bearing_noise
    for i in range(3):
        for j in range(3):
            Rm[i, j] = r_d if i == j else 0.0
            Rg[i, j] = rng2 * sig**2 if i == j else 0.0


#: the pseudo-linear bias compensation applies within this angle of the predicted bearing (core.COMPENSATE_DEG)
COS_COMPENSATE = math.cos(math.radians(COMPENSATE_DEG))


@njit(cache=True, error_model="numpy")
def bearing_update(s, p, y, dt, w, bc):
    """Riccati correction by the bearing ``y`` standing for ``dt`` seconds (:func:`.core.bearing_update`: eqs.
    sigma_pv, pv output, Kalman form with covariance ``(D dt)^-1`` or the frame's ``bc``, Joseph form), with the
    optional gate; the same named steps as there, in the same order."""
    if dt < MIN_VISION_DT:  # no information, and 1/(D dt) would overflow
        return
    for i in range(3):
        w.y[i] = y[i]
    rng2, r_d, linearised = _bearing_output(s, p, w, dt)
    _bearing_covariances(p, w, rng2, r_d, bc)
    nis = _bearing_nis(s, p, w, rng2)
    s.nis_bearing = nis
    if not _bearing_gate(s, p, y, w.cam, nis, w):
        return
    _nis_low_pass(s, p, nis, dt)
    tr_noise = 0.0 if linearised else _bias_trace(p, bc)
    if tr_noise > 0 and not _near_prediction(y, w.cam, rng2):
        tr_noise = 0.0  # far from the prediction: the paper's form as it is
    _kalman_correct(s, p, w, tr_noise)
    if p.coupled and p.kalman_attitude:  # the yaw variance is the Riccati's, the yaw-tilt covariance scaled with it
        Pa = s.P_att
        c = math.sqrt(max(s.P[6, 6], 0.0) / Pa[2, 2]) if Pa[2, 2] > 0.0 else 0.0
        Pa[0, 2] *= c
        Pa[1, 2] *= c
        Pa[2, 0], Pa[2, 1], Pa[2, 2] = Pa[0, 2], Pa[1, 2], s.P[6, 6]
    elif p.coupled:  # the yaw variance is the Riccati's (core.bearing_update)
        Pa = s.P_att
        Pa[2, 0] = Pa[2, 1] = Pa[0, 2] = Pa[1, 2] = 0.0
        Pa[2, 2] = s.P[6, 6]


@njit(cache=True, error_model="numpy")
def _bearing_gate(s, p, y, cam, nis, w):
    """The chi-square gate (with ``gating``; else True): counts a rejection and returns False, or accepts (a run of
    rejections forces re-acquisition, re-opening ``P``) and returns True (core._bearing_gate)."""
    if not p.gating:
        return True
    gate = s.gate
    ok = (nis <= p.gate_chi2 and y[0] * cam[0] + y[1] * cam[1] + y[2] * cam[2] > 0.0) or not _gates_apply(s, p)
    force = (not ok) and (gate[G_BEARING_RUN] + 1 >= p.gate_reacquire)
    if not (ok or force):
        gate[G_BEARING_OUTLIER] += 1
        gate[G_BEARING_RUN] += 1
        return False
    gate[G_BEARING_RUN] = 0
    if force:  # re-acquisition: the position-velocity block scaled by NIS_P / gate_chi2 (the NIS against P alone),
        # then every variance raised to at least its prior (core._bearing_gate)
        nis_p = _bearing_nis_p(s, w)
        c = nis_p / p.gate_chi2 if math.isfinite(nis_p) else 1.0
        if c > 1.0:
            r = math.sqrt(c)
            for i in range(p._n):
                fi = r if i < 6 else 1.0
                for j in range(p._n):
                    s.P[i, j] = (fi * s.P[i, j]) * (r if j < 6 else 1.0)
        for i in range(p._n):
            s.P[i, i] = s.P[i, i] + max(p._P0[i] - s.P[i, i], 0.0)
    return True


@njit(cache=True, error_model="numpy")
def _nis_low_pass(s, p, nis, dt):
    """The bearing NIS low-passed over ``nis_tau`` (core._nis_low_pass); the first one starts it."""
    if math.isfinite(nis):  # a non-finite NIS (not expected: P + Rg > 0) must not reach the process noise
        if math.isinf(s.nis_lp):
            s.nis_lp = nis
        else:
            s.nis_lp += -math.expm1(-dt / p.nis_tau) * (nis - s.nis_lp)


@njit(cache=True, error_model="numpy")
def _bias_trace(p, bc):
    """``tr(Sigma_y)`` for the pseudo-linear bias compensation, 0 where it does not apply (core._bias_trace):
    compensation off or the bearing noise not declared."""
    if not p.bearing_bias_compensation:
        return 0.0
    if bc[0, 0] == bc[0, 0]:
        return bc[0, 0] + bc[1, 1] + bc[2, 2]
    return 2.0 * p.bearing_noise * p.bearing_noise


@njit(cache=True, error_model="numpy")
def _near_prediction(y, cam, rng2):
    """Whether ``y`` is within core.COMPENSATE_DEG of the predicted bearing ``cam / |cam|`` (core._near_prediction)."""
    return y[0] * cam[0] + y[1] * cam[1] + y[2] * cam[2] > COS_COMPENSATE * math.sqrt(max(rng2, 1e-300))


@njit(cache=True, error_model="numpy")
def range_update(s, p, r, sigma, w):
    """Extended-Kalman update by a measured range ``r = |xi + p_BC|`` with std ``sigma`` (core.range_update)."""
    n, P, dx, IKC, Pn, KT = p._n, s.P, w.dx, w.IKC, w.Pn, w.KT
    cam = w.cam
    for i in range(3):
        cam[i] = s.xi[i] + p.p_BC[i]
    rng = math.sqrt(max(cam[0] * cam[0] + cam[1] * cam[1] + cam[2] * cam[2], 1e-300))
    u0, u1, u2 = cam[0] / rng, cam[1] / rng, cam[2] / rng
    var = max(sigma, 1e-6) ** 2
    for i in range(n):  # P H^T into KT[0]
        KT[0, i] = P[i, 0] * u0 + P[i, 1] * u1 + P[i, 2] * u2
    S = (u0 * KT[0, 0] + u1 * KT[0, 1] + u2 * KT[0, 2]) + var
    z = r - rng
    nis = z * z / S
    s.nis_range = nis
    if p.gating and nis > p.range_gate_chi2:
        return
    for i in range(n):
        KT[0, i] = KT[0, i] / S  # the gain K
        dx[i] = KT[0, i] * z
    for i in range(n):  # I - K H
        for j in range(n):
            IKC[i, j] = 1.0 if i == j else 0.0
        IKC[i, 0] -= KT[0, i] * u0
        IKC[i, 1] -= KT[0, i] * u1
        IKC[i, 2] -= KT[0, i] * u2
    abat(IKC, P, n, w.Tn, Pn)
    for i in range(n):
        for j in range(n):
            Pn[i, j] += var * (KT[0, i] * KT[0, j])
    for i in range(n):
        for j in range(n):
            P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
    _keep_pd(P, n, w)
    _apply_dx(s, p, w)


@njit(cache=True, error_model="numpy")
def fuse_vision(s, p, has_b, y, has_n, eta, w, ext):
    """Fuse a vision sample taken at ``s.t`` (:func:`.core.fuse_vision`): the normal first, then the bearing, then
    a range; the first normal/bearing initialises ``R_hat`` (zero yaw) / ``xi_hat`` (``init_range`` along the
    bearing) if unset.  ``ext`` (``layout.N_EXT``,) holds the frame's extras in the slots ``layout.X_*``, NaN
    where absent: range, range_sigma, ``tr(normal_cov)/2``, bearing_cov (9, row-major) (:func:`pack_extras`)."""
    if has_n:
        if not s.R_init:
            _init_attitude(s, p, eta)
        normal_update(s, p, eta, dt_since(s.t, s.t_normal, s.t0, p.max_vision_dt), w, ext[X_NORMAL_VAR])
        s.t_normal = s.t
    if has_b:
        if not s.xi_init:
            for i in range(3):
                s.xi[i] = p.init_range * y[i] - p.p_BC[i]
            s.xi_init = True
        bearing_update(
            s,
            p,
            y,
            dt_since(s.t, s.t_bearing, s.t0, p.max_vision_dt),
            w,
            ext[X_BEARING_COV:X_BEARING_COV_STOP].reshape(3, 3),
        )
        s.t_bearing = s.t
    rs = ext[X_RANGE_SIGMA]
    if ext[X_RANGE] == ext[X_RANGE] and s.xi_init:  # a measured range
        range_update(s, p, ext[X_RANGE], rs if rs == rs else p.range_sigma, w)


def pack_extras(
    range_m: float | None = None,
    range_sigma: float | None = None,
    normal_cov: Array | None = None,
    bearing_cov: Array | None = None,
) -> Array:
    """The extras vector of one frame for :func:`fuse_vision` (NaN where absent)."""
    e = np.full(N_EXT, np.nan)
    if range_m is not None:
        e[X_RANGE] = range_m
        if range_sigma is not None:
            e[X_RANGE_SIGMA] = range_sigma
    if normal_cov is not None:
        e[X_NORMAL_VAR] = 0.5 * float(np.trace(normal_cov))
    if bearing_cov is not None:
        e[X_BEARING_COV:X_BEARING_COV_STOP] = np.asarray(bearing_cov, float).reshape(9)
    return e


# ------------------------------------------------------------------------------------------ whole runs


@njit(cache=True, error_model="numpy")
def _record(s, p, r, b, out_R, out_xi, out_v, out_P, out_bias):
    """Row ``r`` of member ``b``: the estimate, ``P``'s diagonal and (when recorded) the bias record, in the
    columns ``layout.BIAS_*``."""
    for i in range(3):
        for j in range(3):
            out_R[r, b, i, j] = s.R[i, j]
        out_xi[r, b, i] = s.xi[i]
        out_v[r, b, i] = s.v[i]
    for i in range(p._n):
        out_P[r, b, i] = s.P[i, i]
    if out_bias.shape[0] > r:  # the 12 bias estimates, their standard deviations (P_bg, P diagonals), w_exc
        ib = p._i_bias
        for i in range(3):
            out_bias[r, b, BIAS_GB + i] = s.b_gB[i]
            out_bias[r, b, BIAS_GT + i] = s.b_gT[i]
            out_bias[r, b, BIAS_AB + i] = s.b_aB[i]
            out_bias[r, b, BIAS_AT + i] = s.b_aT[i]
        for i in range(6):  # the gyro biases' (P_bg) then the accelerometer biases' (P)
            out_bias[r, b, BIAS_SD + BIAS_GB + i] = math.sqrt(max(s.P_bg[i, i], 0.0))
            out_bias[r, b, BIAS_SD + BIAS_AB + i] = math.sqrt(max(s.P[ib + i, ib + i], 0.0))
        if (
            p.coupled and p.yaw_rate_bias_state
        ):  # the platform bias as subtracted: b_gT - b_psi e3 (core.target_gyro_bias)
            j = p._n - 1
            out_bias[r, b, BIAS_GT + 2] = s.b_gT[2] - s.b_psi
            out_bias[r, b, BIAS_SD + BIAS_GT + 2] = math.sqrt(max(s.P_bg[5, 5] + s.P[j, j], 0.0))
        for i in range(3):  # the low-passed rates of the excitation weights
            for j in range(3):
                out_bias[r, b, BIAS_W_EXC + 3 * i + j] = s.w_exc[i, j]


@njit(cache=True, error_model="numpy")
def _run_member(
    S, b, p, t, imu, vis, bear, has_b, nrm, has_n, ext, record, out_R, out_xi, out_v, out_P, out_h, out_bias, w
):
    s = S[b]
    jb = b if bear.shape[1] > 1 else 0
    jn = b if nrm.shape[1] > 1 else 0
    ji = b if imu.shape[1] > 1 else 0  # imu (K, 1 or B, 4, 3): shared or per-member IMU samples
    # health accumulated since the previous recorded row (a vision sample between IMU rows reports on the next)
    nis_b = nis_n = math.nan
    fb = fn = ob = on = fl = 0
    for k in range(t.shape[0]):
        if k > 0:
            propagate(s, p, t[k], imu[k - 1, ji], imu[k, ji], w)
        jv = vis[k]
        je = jv if ext.shape[0] > 1 else 0
        if jv >= 0 and (has_b[jv] or has_n[jv] or ext[je, X_RANGE] == ext[je, X_RANGE]):
            g0, g1, g2 = s.gate[G_BEARING_OUTLIER], s.gate[G_NORMAL_OUTLIER], s.gate[G_NORMAL_FLIPPED]
            for i in range(3):
                w.eta[i] = nrm[jv, jn, i]
            fuse_vision(s, p, has_b[jv], bear[jv, jb], has_n[jv], w.eta, w, ext[je])
            if has_b[jv]:
                nis_b = s.nis_bearing
                ob += s.gate[G_BEARING_OUTLIER] - g0
                fb += 1 - (s.gate[G_BEARING_OUTLIER] - g0)
            if has_n[jv]:
                nis_n = s.nis_normal
                on += s.gate[G_NORMAL_OUTLIER] - g1
                fl += s.gate[G_NORMAL_FLIPPED] - g2
                fn += 1 - (s.gate[G_NORMAL_OUTLIER] - g1) - (s.gate[G_NORMAL_FLIPPED] - g2)
        r = record[k]
        if r >= 0:
            _record(s, p, r, b, out_R, out_xi, out_v, out_P, out_bias)
            if out_h.shape[0] > r:
                out_h[r, b, H_T_BEARING] = s.t_bearing
                out_h[r, b, H_T_NORMAL] = s.t_normal
                out_h[r, b, H_NIS_B] = nis_b
                out_h[r, b, H_NIS_N] = nis_n
                out_h[r, b, H_FUSED_B] = fb
                out_h[r, b, H_FUSED_N] = fn
                out_h[r, b, H_OUT_B] = ob
                out_h[r, b, H_OUT_N] = on
                out_h[r, b, H_FLIP_N] = fl
            nis_b = nis_n = math.nan
            fb = fn = ob = on = fl = 0


@njit(cache=True, error_model="numpy")
def run_timeline(
    S, P, t, imu, vis, bear, has_b, nrm, has_n, ext, record, out_R, out_xi, out_v, out_P, out_h, out_bias, W
):
    """Run every member of the state records ``S`` (B,) with the parameter record ``P[0]`` over a merged time line
    (the loop of :func:`.offline.run_offline`); ``imu`` is (K, 1 or B, 4, 3), indexed like ``bear``; ``ext`` (M or
    1, N_EXT) the frames' extras (:func:`pack_extras`).  Propagate to each event, fuse the vision sample there,
    record at the rows ``record[k] >= 0``.  ``out_h``/``out_bias`` with a leading length 0 are not recorded."""
    p, w = P[0], W[0]
    for b in range(S.shape[0]):
        _run_member(
            S, b, p, t, imu, vis, bear, has_b, nrm, has_n, ext, record, out_R, out_xi, out_v, out_P, out_h, out_bias, w
        )


# ------------------------------------------------------------------------------------------ streaming entry points


@njit(cache=True, error_model="numpy")
def _finite(s, n):
    acc = 0.0
    for i in range(3):
        acc += s.xi[i] + s.v[i] + s.R[i, 0] + s.R[i, 1] + s.R[i, 2]
        for j in range(3):  # P_att sets the normal's gain (kalman_attitude) and the gates
            acc += s.P_att[i, j]
        for j in range(6):  # the gyro-bias sensitivity and covariance (zeros without estimate_bias)
            acc += s.ups[i, j] + s.P_bg[i, j] + s.P_bg[3 + i, j]
    for i in range(n):
        for j in range(n):
            acc += s.P[i, j]
    return math.isfinite(acc + s.b_psi)


@njit(cache=True, error_model="numpy")
def copy_record(dst, i, src, j):
    """``dst[i] = src[j]`` for state records, as their raw 8-byte words: numba's record assignment copies the
    nested arrays field by field, ~1.6 us per 2.5 kB record here against ~0.1 us (measured; bit-exact either way,
    the padding bytes included here)."""
    d = dst.view(np.int64).reshape((dst.shape[0], -1))
    s = src.view(np.int64).reshape((src.shape[0], -1))
    for k in range(d.shape[1]):
        d[i, k] = s[j, k]


@njit(cache=True, error_model="numpy")
def stream_fuse(pre, post, P, has_b, y, has_n, eta, ext, W):
    """``post = fuse_vision(pre)`` (re-fusing the vision at a snapshot's own time); False if not finite."""
    copy_record(post, 0, pre, 0)
    if has_b or has_n or ext[X_RANGE] == ext[X_RANGE]:
        fuse_vision(post[0], P[0], has_b, y, has_n, eta, W[0], ext)
    return _finite(post[0], P[0]._n)


@njit(cache=True, error_model="numpy")
def predict(src, out, P, t, knots, imu_knots, imu0, W):
    """``out = src`` propagated through the IMU samples ``imu_knots`` (K, 4, 3) at ``knots`` (K,) (the last knot is
    the prediction time), starting from the sample ``imu0`` at ``src.t``; used by ``estimate_at``."""
    copy_record(out, 0, src, 0)
    prev = imu0
    for k in range(knots.shape[0]):
        propagate(out[0], P[0], knots[k], prev, imu_knots[k], W[0])
        prev = imu_knots[k]
    return _finite(out[0], P[0]._n)


# ------------------------------------------------------------------------------------------ coverage

#: the ObserverParams fields the compiled code above reads (``p.<field>``), declared: ``tests/test_kernel.py`` checks
#: that this is exactly the set the source reads, so a field read but not declared (or declared but no longer read)
#: fails there, and :func:`unsupported_fields` makes any other field an error rather than a silent no-op
PARAMS_READ = frozenset(
    {
        "D",
        "attitude_noise_tau",
        "bearing_bias_compensation",
        "bearing_noise",
        "bias_excitation_gate",
        "bias_excitation_tau",
        "coupled",
        "estimate_bias",
        "gamma_floor",
        "gamma_rule",
        "gate_bearing_noise",
        "gate_chi2",
        "gate_reacquire",
        "gate_tilt_sigma_deg",
        "gating",
        "gyro_noise_density",
        "init_range",
        "k_R",
        "kalman_attitude",
        "max_vision_dt",
        "nis_tau",
        "normal_noise",
        "p0_ba",
        "p0_bg",
        "p_BC",
        "range_excitation_tau",
        "range_gate_chi2",
        "range_sigma",
        "s_ba",
        "s_bg",
        "s_theta",
        "s_theta_adapt",
        "s_v",
        "s_xi",
        "ups_leak",
        "ups_transport_shrink",
        "yaw_rate_bias_state",
    }
)

#: ObserverParams fields used outside the step maths: checked by the input validation of run_offline and of the
#: streaming classes (the same code for both paths), or read through the derived constants of the parameter
#: record (``_P0`` and the initial ``P`` from the ``p0_*``, ``_cos_lin`` from ``linearize_deg``)
VALIDATION_FIELDS = frozenset({"max_imu_gap", "p0_xi", "p0_v", "p0_theta", "p0_ba", "linearize_deg"})


def unsupported_fields(params_fields: frozenset[str] | set[str]) -> list[str]:
    """ObserverParams fields the compiled path does not implement (empty: it implements all)."""
    return sorted(set(params_fields) - PARAMS_READ - VALIDATION_FIELDS)


__all__ = [
    "N_EXT",
    "copy_record",
    "N_HEALTH",
    "PARAMS_READ",
    "WORK_DTYPE",
    "bearing_update",
    "fuse_vision",
    "new_work",
    "normal_update",
    "predict",
    "propagate",
    "run_timeline",
    "stream_fuse",
    "unsupported_fields",
]
