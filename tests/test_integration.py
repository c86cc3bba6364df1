"""Discretisation of the observers' propagation: Magnus rotation, specific-force integrals, pure propagation.

References are computed independently with scipy's ``solve_ivp`` (DOP853, rtol 1e-13) on
``Gamma_dot = Gamma w(t)^x``, ``V_dot = Gamma a(t)``, ``X_dot = V`` with ``w``, ``a`` linear in ``t`` (the
first-order hold the observer assumes), so ``dV = int_0^h Gamma a`` and ``dX = int_0^h int_0^s Gamma a``.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from relnav.lie import exp_so3, hat, log_so3
from relnav.observers.core import magnus_rotvec, preintegrate
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams
from relnav.sim.sensors import SensorConfig, simulate
from relnav.sim.trajectory import BodyMotion, Signal

UAV = BodyMotion(p0=(0, 0, -5), circle_radius=4, circle_rate=0.5, yaw_follows_velocity=True)
TARGET_ROLL = BodyMotion(roll=Signal(amp=(1.5,), freq=(1.0,), phase=(np.pi / 2,)))
TARGET_YAW = BodyMotion(circle_radius=5, circle_rate=-0.8, yaw_follows_velocity=True)

# a generic linear rate/force (non-parallel w0 and w_dot, so the commutator term of Magnus matters)
W0 = np.array([1.0, -2.0, 0.5])
WD = np.array([-3.0, 4.0, 2.0])
A0 = np.array([1.0, 2.0, -9.0])
AD = np.array([-5.0, 2.0, 3.0])


def reference(h, w0, w1, a0, a1):
    """High-accuracy ``Gamma(h/2), Gamma(h), dV, dX`` for the first-order hold of (w, a) over [0, h]."""

    def f(t, y):
        G = y[:9].reshape(3, 3)
        u = t / h
        w = w0 + u * (w1 - w0)
        a = a0 + u * (a1 - a0)
        return np.concatenate([(G @ hat(w)).ravel(), G @ a, y[9:12]])

    y0 = np.concatenate([np.eye(3).ravel(), np.zeros(6)])
    sol = solve_ivp(f, (0.0, h), y0, method="DOP853", rtol=1e-13, atol=1e-15, dense_output=True)
    assert sol.success
    y, ym = sol.y[:, -1], sol.sol(0.5 * h)
    return ym[:9].reshape(3, 3), y[:9].reshape(3, 3), y[9:12], y[12:15]


def errors(h):
    w1, a1 = W0 + h * WD, A0 + h * AD
    Gm, G, dV, dX = preintegrate(h, W0, w1, A0, a1)
    rGm, rG, rdV, rdX = reference(h, W0, w1, A0, a1)
    return np.array(
        [
            np.linalg.norm(log_so3(G.T @ rG)),
            np.linalg.norm(log_so3(Gm.T @ rGm)),
            np.linalg.norm(dV - rdV),
            np.linalg.norm(dX - rdX),
        ]
    )


def test_magnus_matches_preintegrate_rotation():
    h = 0.01
    w1 = W0 + h * WD
    _, G, _, _ = preintegrate(h, W0, w1, A0, A0)
    np.testing.assert_allclose(G, exp_so3(magnus_rotvec(h, W0, w1)), atol=1e-15, rtol=0)


def test_magnus_exact_for_constant_rate():
    # a constant rate: Gamma(h) = exp(h w^x) exactly, the commutator term vanishes
    w = np.array([0.3, -1.2, 2.5])
    for h in (0.005, 0.1, 1.0):
        _, rG, _, _ = reference(h, w, w, A0, A0)
        np.testing.assert_allclose(exp_so3(magnus_rotvec(h, w, w)), rG, atol=1e-12, rtol=0)
        np.testing.assert_array_equal(magnus_rotvec(h, w, w), h * w)


def test_preintegrate_accuracy_at_imu_step():
    # at a 200 Hz step the one-step errors are at the level of the reference's own accuracy
    e = errors(0.005)
    # measured: [5.3e-12, 1.7e-13, 1.7e-11, 1.4e-11]; bound = C h^5 with the C fitted below, times 2
    assert np.all(e < 1e-10), e


def test_local_error_order_is_five():
    """Halving h divides the one-step errors by ~2^5 = 32 (4th-order Magnus and Simpson: local O(h^5)).

    Measured ratios for h = 0.2 -> 0.1 -> 0.05 -> 0.025: rotation 31.6, 31.8, 31.9 (Gamma(h)) and 31.8-31.9
    (Gamma(h/2)); dV 28.6, 30.0, 30.9; dX 28.4, 30.2, 31.1 (the O(h^6) term still shows at the largest h).
    Tolerance: ratios in [24, 40] (a local error O(h^4) would give 16, O(h^6) 64, so the order is pinned).
    The errors at h = 0.025 (~1.7e-9 rad) stay three orders above the reference's accuracy.
    """
    hs = [0.2, 0.1, 0.05, 0.025]
    E = np.array([errors(h) for h in hs])
    ratios = E[:-1] / E[1:]
    assert np.all(ratios > 24.0) and np.all(ratios < 40.0), ratios
    # asymptotic ratio of the rotation is the cleanest: within 5% of 32
    assert np.all(np.abs(ratios[1:, 0] / 32.0 - 1.0) < 0.05), ratios[:, 0]


def test_magnus_commutator_term_is_needed():
    # without the h^2/12 w0 x w1 term the local rotation error is O(h^3): ratio ~8, not ~32
    def err(h):
        w1 = W0 + h * WD
        _, rG, _, _ = reference(h, W0, w1, A0, A0)
        G = exp_so3(0.5 * h * (W0 + w1))
        return np.linalg.norm(log_so3(G.T @ rG))

    r = err(0.1) / err(0.05)
    assert 6.0 < r < 10.0
    # and the implemented one is far better at the same step
    assert errors(0.05)[0] < 1e-3 * err(0.05)


# ----------------------------------------------------------------------------------- pure propagation


@functools.lru_cache(maxsize=None)
def propagate_only(target_name: str, imu_rate: float):
    target = {"roll": TARGET_ROLL, "yaw": TARGET_YAW}[target_name]
    params = ObserverParams.cascade() if target_name == "roll" else ObserverParams.coupled_default()
    d = simulate(UAV, target, 10.0, SensorConfig(imu_rate=imu_rate, vision_rate=10.0), seed=0)
    h = run_offline(params, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, None, R0=d.R[0], xi0=d.xi[0], v0=d.v[0])
    e_R = np.linalg.norm(log_so3(h.R @ np.swapaxes(d.R, -1, -2)), axis=-1)
    e_xi = np.linalg.norm(h.xi - d.xi, axis=-1)
    e_v = np.linalg.norm(h.v - d.v, axis=-1)
    return e_R.max(), e_xi.max(), e_v.max()


def test_propagation_exact_when_imu_signals_are_linear():
    """Yawing target on a circle, UAV on a circle with yaw along the velocity: both IMUs read constants in
    their body frames, so the first-order hold is exact and propagation must reproduce the truth to rounding.

    Measured over 10 s at 200 Hz: 3e-15 rad, 5e-12 m, 8e-13 m/s.  Bounds 1e-12 rad / 1e-9 m / 1e-9 m/s
    (rounding accumulated over 2000 steps, with ~1e3 margin).
    """
    e_R, e_xi, e_v = propagate_only("yaw", 200.0)
    assert e_R < 1e-12 and e_xi < 1e-9 and e_v < 1e-9, (e_R, e_xi, e_v)


def test_propagation_reproduces_relative_motion_rolling_target():
    """Rolling target (omega_T = -1.5 sin t): the only error left is the first-order hold of the sampled IMU.

    The trapezoid-type hold of omega_T has a local error h^3/12 |omega_T''| (<= 1.6e-8 rad per 5 ms step), which
    cancels partly over a roll period: measured max over 10 s at 200 Hz: 6.3e-6 rad, 1.9 mm, 0.38 mm/s
    (a_T = -g Q_T^T e3 turns at up to 1.5 rad/s, so its hold error is ~g times that).  The suggested
    1e-6 rad / 1e-5 m is not reachable with a first-order hold of 200 Hz samples; the bounds are the measured
    values x1.6 and the convergence order is checked in the next test.
    """
    e_R, e_xi, e_v = propagate_only("roll", 200.0)
    assert e_R < 1e-5 and e_xi < 3e-3 and e_v < 6e-4, (e_R, e_xi, e_v)


def test_propagation_error_is_second_order_in_imu_step():
    # global error O(h^2) of the first-order hold: 200 Hz -> 400 Hz divides the errors by 4 (measured 4.00)
    e200 = np.array(propagate_only("roll", 200.0))
    e400 = np.array(propagate_only("roll", 400.0))
    ratio = e200 / e400
    assert np.all(np.abs(ratio / 4.0 - 1.0) < 0.1), ratio


@pytest.mark.parametrize("h", [1e-4, 0.005, 0.05])
def test_preintegrate_constant_rate_and_force_closed_form(h):
    # constant w, a: dV = int_0^h exp(s w^x) a ds and dX = int_0^h (h - s) exp(s w^x) a ds in closed form
    w = np.array([0.0, 0.0, 2.0])
    a = np.array([1.0, -0.5, 3.0])
    _, G, dV, dX = preintegrate(h, w, w, a, a)
    wz = 2.0
    c, s = np.cos(wz * h), np.sin(wz * h)
    # rotation about z: int cos, int sin
    Ic, Is = s / wz, (1 - c) / wz
    Jc = (1 - c) / wz**2  # int (h - s) cos(wz s) ds
    Js = (wz * h - s) / wz**2  # int (h - s) sin(wz s) ds
    dV_ref = np.array([Ic * a[0] - Is * a[1], Is * a[0] + Ic * a[1], h * a[2]])
    dX_ref = np.array([Jc * a[0] - Js * a[1], Js * a[0] + Jc * a[1], 0.5 * h * h * a[2]])
    # Simpson's error bound h^5 max|g''''| / 2880 with g = Gamma a (|g''''| <= |w|^4 |a|) for dV and
    # g = (h - s) Gamma a (|g''''| <= (h |w|^4 + 4 |w|^3) |a|) for dX; x2 margin.  Measured at h = 0.05:
    # 1.8e-9 and 3.5e-9 (bounds 4.7e-9 and 1.2e-8).
    na = np.linalg.norm(a)
    tol_v = 1e-15 + 2 * h**5 * wz**4 * na / 2880
    tol_x = 1e-15 + 2 * h**5 * (h * wz**4 + 4 * wz**3) * na / 2880
    np.testing.assert_allclose(dV, dV_ref, atol=tol_v, rtol=0)
    np.testing.assert_allclose(dX, dX_ref, atol=tol_x, rtol=0)
    np.testing.assert_allclose(G, exp_so3(h * w), atol=1e-15, rtol=0)
