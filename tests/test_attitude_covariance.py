"""The attitude-error covariance ``P_att`` of the fixed-gain attitude filter (core.propagate, core.normal_update):
exact transport by the platform's rotation, the flow's Joseph form, and a Monte Carlo consistency check of the
tilt variance ``p_tilt`` on a rolling platform (P and the tilt variance honest)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from relnav.bench import accuracy as A
from relnav.bench.common import ACCEL_DENSITY, GYRO_DENSITY, VISION_NOISE, realistic_sensors, with_
from relnav.lie import exp_so3
from relnav.observers import core
from relnav.observers.params import ObserverParams
from relnav.sim import scenarios
from relnav.tuning import tuned_gains


def _still_imu(omega_T):
    return core.ImuSample(
        np.zeros(3), np.array([0.0, 0.0, 9.81]), np.asarray(omega_T, float), np.array([0.0, 0.0, 9.81])
    )


@pytest.mark.parametrize("axis", [np.array([1.0, 0.0, 0.0]), np.array([0.3, -0.8, 0.5])])
def test_platform_rotation_moves_yaw_variance_into_the_tilt(axis):
    """No gyro noise, no normals, the platform turning at a constant rate w about ``axis``: the error ``eps`` (target
    frame) obeys eps_dot = -w x eps, so P_att(t) = G^T P_att(0) G with G = exp(t w^); from a pure yaw variance the
    tilt block receives sigma^2 (1 - (e3 . G e3)^2) in total. Stepped at 200 Hz, exact to rounding."""
    p = ObserverParams.cascade(gyro_noise_density=0.0)
    st = core.initial_state(p, 0.0, np.eye(3), np.array([0.0, 0.0, -5.0]), np.zeros(3))
    st = st.replace(P_att=np.diag([0.0, 0.0, 0.04]))
    w = 0.7 * axis / np.linalg.norm(axis)
    imu = _still_imu(w)
    h, n = 0.005, 300
    for k in range(n):
        st = core.propagate(st, p, (k + 1) * h, imu, imu)
    G = exp_so3(n * h * w)
    expect = G.T @ np.diag([0.0, 0.0, 0.04]) @ G
    np.testing.assert_allclose(st.P_att, expect, atol=1e-13)
    assert np.allclose(st.P_att, st.P_att.T, atol=0)
    assert math.isclose(float(st.p_tilt), 0.5 * (expect[0, 0] + expect[1, 1]), abs_tol=1e-13)
    assert float(st.p_tilt) > 0.01 * 0.04  # the yaw's variance did reach the tilt


def test_normal_flow_joseph_form():
    """One normal: the tilt block contracts by (1 - kappa)^2 and gains kappa^2 nv, the yaw is untouched and the
    tilt-yaw cross terms scale by (1 - kappa), kappa = 1 - exp(-2 k_R dt): the covariance of the linearised
    fixed-gain correction eps+ = (I - kappa pi) eps + kappa pi n."""
    p = ObserverParams.cascade(normal_noise=0.01)
    st = core.initial_state(p, 0.0, np.eye(3), np.array([0.0, 0.0, -5.0]), np.zeros(3))
    P0 = np.array([[4e-4, 1e-4, 2e-4], [1e-4, 3e-4, -1e-4], [2e-4, -1e-4, 9e-4]])
    st = st.replace(P_att=P0)
    dt = 1.0 / 30.0
    out = core.normal_update(st, p, np.array([0.0, 0.0, 1.0]), dt)
    kap = 1.0 - math.exp(-2.0 * p.k_R * dt)
    M = np.diag([1.0 - kap, 1.0 - kap, 1.0])
    expect = M @ P0 @ M + kap**2 * 1e-4 * np.diag([1.0, 1.0, 0.0])
    np.testing.assert_allclose(out.P_att, expect, rtol=1e-12, atol=1e-18)
    assert math.isclose(float(out.p_tilt), 0.5 * (expect[0, 0] + expect[1, 1]), rel_tol=1e-12)


@pytest.mark.parametrize("name,observer", [("paper-cascade", "cascade"), ("paper-coupled", "coupled")])
def test_tilt_variance_is_consistent(name, observer):
    """Monte Carlo (60 seeded runs with the accuracy benchmark's noise and tuned gains, cut at 10, 15 and 20 s): the
    pooled tilt NEES (2 dof) lies in its 99 % band chi2(2 M K) / (M K).  On paper-cascade the platform rolls and turns
    the cascade's unobserved yaw error into tilt error; the scalar tilt variance that ignored this was over-confident
    (these runs: 2.55 / 2.69 / 3.36, pooled 2.87, above the band's 2.40; with P_att 2.41 / 1.75 / 2.03, pooled 2.06;
    paper-coupled, level, 2.00 either way)."""
    M, T = 60, 20.0
    base = scenarios.get(name)
    sc = with_(base, duration=T, sensors=realistic_sensors(base.sensors))
    runs = [sc.simulate(3000 + i) for i in range(M)]
    truth = with_(base, duration=T).simulate(0)
    rng = np.random.default_rng([3000, 7])
    e0 = rng.normal(size=(M, 9)) * np.asarray([A.P0_STD[0]] * 3 + [A.P0_STD[1]] * 3 + [A.P0_STD[2]] * 3)
    R0 = exp_so3(-e0[:, 0:3]) @ truth.R[0]
    tg = dict(
        gyro_noise=GYRO_DENSITY,
        accel_noise=ACCEL_DENSITY,
        bearing_noise=VISION_NOISE,
        normal_noise=VISION_NOISE,
        vision_rate=sc.sensors.vision_rate,
    )
    make = ObserverParams.cascade if observer == "cascade" else ObserverParams.coupled_default
    prm = make(p_BC=sc.sensors.p_BC, **tuned_gains(observer, **tg))
    times = (0.5, 0.75, 1.0)
    r = A.nees_tilt(prm, runs, R0, truth.xi[0] - e0[:, 3:6], truth.v[0] - e0[:, 6:9], T, times)
    K = len(times)
    lo, hi = chi2.ppf([0.005, 0.995], 2 * M * K) / (M * K)
    assert lo < r["pooled_mean"] < hi, (r["mean_at_time"], lo, hi)
