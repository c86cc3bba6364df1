"""The error-state EKF baseline: Jacobians, noise integral, agreement with the observers' mean propagation,
streaming == offline, convergence from small errors and NEES consistency on noisy data."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.stats import chi2

from relnav.baselines import EKF, EKFParams, run_ekf_offline
from relnav.baselines import ekf as E
from relnav.lie import angle, exp_so3, log_so3
from relnav.observers import core
from relnav.observers.params import ObserverParams
from relnav.sim import scenarios
from relnav.sim.sensors import ImuNoise

RNG = np.random.default_rng(42)


def _rand_imu(rng: np.random.Generator) -> core.ImuSample:
    return core.ImuSample(rng.normal(size=3), rng.normal(size=3) * 3, rng.normal(size=3), rng.normal(size=3) * 3)


def _rand_state(rng: np.random.Generator, params: EKFParams) -> E.EKFState:
    R = exp_so3(rng.normal(size=3))
    A = rng.normal(size=(9, 9))
    return E.EKFState(t=0.0, R=R, xi=rng.normal(size=3) * 3, v=rng.normal(size=3), P=A @ A.T + np.eye(9), t0=0.0)


def _retract(s: E.EKFState, dx: np.ndarray) -> E.EKFState:
    return s.replace(R=exp_so3(dx[0:3]) @ s.R, xi=s.xi + dx[3:6], v=s.v + dx[6:9])


def _error(s: E.EKFState, ref: E.EKFState) -> np.ndarray:
    """Error of ``s`` with respect to ``ref`` in the filter's convention (R = exp(dth) R_ref)."""
    return np.concatenate([log_so3(s.R @ ref.R.T), s.xi - ref.xi, s.v - ref.v])


def test_mean_is_the_observers_propagation() -> None:
    p = EKFParams()
    op = ObserverParams.cascade()
    s = _rand_state(RNG, p)
    i0, i1 = _rand_imu(RNG), _rand_imu(RNG)
    e1 = E.propagate(s, p, 0.01, i0, i1)
    o = core.initial_state(op, 0.0, s.R, s.xi, s.v)
    o1 = core.propagate(o, op, 0.01, i0, i1)
    assert np.array_equal(e1.R, o1.R) and np.array_equal(e1.xi, o1.xi) and np.array_equal(e1.v, o1.v)


def test_transition_is_the_jacobian_of_the_mean_map() -> None:
    p = EKFParams()
    s = _rand_state(RNG, p)
    h = 0.02
    i0, i1 = _rand_imu(RNG), _rand_imu(RNG)
    ref = E.propagate(s, p, h, i0, i1)
    # P = e_j e_j^T with zero process noise isolates column j of Phi: compare with finite differences
    zero = dataclasses.replace(p, gyro_B=0.0, gyro_T=0.0, accel_B=0.0, accel_T=0.0)
    Phi_fd = np.zeros((9, 9))
    for j in range(9):
        d = np.zeros(9)
        d[j] = 1e-6
        Phi_fd[:, j] = (
            _error(E.propagate(_retract(s, d), p, h, i0, i1), ref)
            - _error(E.propagate(_retract(s, -d), p, h, i0, i1), ref)
        ) / 2e-6
    # recover Phi from the covariance map: P1 = Phi P Phi^T + Qd; use P = I and P = 0 (Qd small with floors)
    P_I = E.propagate(s.replace(P=np.eye(9)), zero, h, i0, i1).P
    P_0 = E.propagate(s.replace(P=np.zeros((9, 9))), zero, h, i0, i1).P
    assert np.allclose(P_I - P_0, Phi_fd @ Phi_fd.T, atol=1e-6)


def test_discrete_noise_matches_van_loan() -> None:
    p = EKFParams(gyro_B=0.3, gyro_T=0.2, accel_B=0.5, accel_T=0.4)
    R = exp_so3(RNG.normal(size=3))
    xi, v = RNG.normal(size=3) * 3, RNG.normal(size=3)
    B = RNG.normal(size=(3, 3)) * 3
    h = 0.05
    Qd = E.discrete_noise(p, h, R, xi, v, B)
    A = np.zeros((9, 9))
    A[3:6, 6:9] = np.eye(3)
    A[6:9, 0:3] = B
    qB, qT = p.q_gyro
    L = np.concatenate([-R, -E.hat(xi), -E.hat(v)], axis=0)
    Qc = qB * L @ L.T
    Qc[0:3, 0:3] += qT * np.eye(3)
    Qc[6:9, 6:9] += p.q_accel * np.eye(3)
    M = np.zeros((18, 18))
    M[:9, :9] = -A
    M[:9, 9:] = Qc
    M[9:, 9:] = A.T
    F = expm(M * h)
    Q_vl = F[9:, 9:].T @ F[:9, 9:]
    assert np.allclose(Qd, Q_vl, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("which", ["bearing", "normal"])
def test_measurement_jacobians(which: str) -> None:
    p = EKFParams()
    s = _rand_state(RNG, p)
    model = E.bearing_model if which == "bearing" else E.normal_model
    u = (s.xi / np.linalg.norm(s.xi)) if which == "bearing" else s.R.T[:, 2]
    _, H, _ = model(s, p, u)
    Eb = E.tangent_basis(u)
    fd = np.zeros((2, 9))
    for j in range(9):
        d = np.zeros(9)
        d[j] = 1e-6
        up = (lambda q: q.xi / np.linalg.norm(q.xi)) if which == "bearing" else (lambda q: q.R.T[:, 2])
        fd[:, j] = Eb.T @ (up(_retract(s, d)) - up(_retract(s, -d))) / 2e-6
    assert np.allclose(H, fd, atol=1e-7)


def _short(name: str, duration: float, **sensor_kw: object) -> scenarios.Scenario:
    sc = scenarios.get(name)
    return dataclasses.replace(sc, duration=duration, sensors=dataclasses.replace(sc.sensors, **sensor_kw))


@pytest.mark.parametrize("name", ["paper-cascade", "paper-coupled"])
def test_converges_from_small_errors(name: str) -> None:
    sc = _short(name, 20.0)
    d = sc.simulate(0)
    p = EKFParams.from_sensors(sc.sensors, initial=(np.deg2rad(5.0), 0.5, 0.2))
    u = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    R0 = exp_so3(np.deg2rad(5.0) * u) @ d.R[0]
    h = run_ekf_offline(
        p,
        d.t,
        d.omega_B,
        d.a_B,
        d.omega_T,
        d.a_T,
        d.t_vis,
        d.bearing,
        d.normal,
        R0=R0,
        xi0=d.xi[0] + 0.5 * u,
        v0=d.v[0] - 0.2 * u,
        record_every=100,
    )
    k = -1
    assert np.rad2deg(angle(h.R[k] @ d.R[::100][k].T)) < 0.01
    assert np.linalg.norm(h.xi[k] - d.xi[::100][k]) < 0.01
    assert np.linalg.norm(h.v[k] - d.v[::100][k]) < 0.01


def test_streaming_equals_offline() -> None:
    sc = _short("paper-cascade", 2.0)
    d = sc.simulate(0)
    p = EKFParams.from_sensors(sc.sensors)
    R0, xi0, v0 = exp_so3([0.05, -0.03, 0.02]) @ d.R[0], d.xi[0] + 0.3, d.v[0] - 0.1
    h = run_ekf_offline(p, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal, R0=R0, xi0=xi0, v0=v0)
    f = EKF(R0, xi0, v0, sensors=sc.sensors)
    vis = {float(t): j for j, t in enumerate(d.t_vis)}
    for k, t in enumerate(d.t):
        f.add_imu(t, d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
        j = vis.get(float(t))
        if j is not None:
            f.add_vision(t, d.bearing[j], d.normal[j])
    assert f.t == h.t[-1]
    assert np.allclose(f.R, h.R[-1], atol=1e-12) and np.allclose(f.xi, h.xi[-1], atol=1e-12)
    assert np.allclose(f.v, h.v[-1], atol=1e-12)
    assert np.allclose(np.diag(f.P), h.P_diag[-1], atol=1e-12)


def test_same_data_as_the_observers() -> None:
    """The EKF and the observers are run on one SimData; a batch of one equals the unbatched run."""
    sc = _short("paper-cascade", 1.0)
    d = sc.simulate(3)
    p = EKFParams.from_sensors(sc.sensors)
    args = (d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal)
    h1 = run_ekf_offline(p, *args, R0=d.R[0], xi0=d.xi[0], v0=d.v[0])
    stack = [x[:, None] for x in args[1:5]]
    hb = run_ekf_offline(
        p,
        d.t,
        *stack,
        d.t_vis,
        d.bearing[:, None],
        d.normal[:, None],
        R0=d.R[0][None],
        xi0=d.xi[0][None],
        v0=d.v[0][None],
        batch_shape=(1,),
    )
    assert np.allclose(hb.xi[:, 0], h1.xi, atol=1e-12) and np.allclose(hb.R[:, 0], h1.R, atol=1e-12)
    from relnav.observers.offline import run_offline

    ho = run_offline(sc.params(), *args, R0=d.R[0], xi0=d.xi[0], v0=d.v[0])
    assert np.array_equal(ho.t, h1.t)


def test_nees_consistent_on_noisy_data() -> None:
    """N seeded noisy runs, initial errors drawn from P0: the run-averaged NEES of the 9-state error, averaged
    after a burn-in, lies in the two-sided 95% band of chi2(9N)/N, and so do most time points."""
    imu = ImuNoise(gyro_density=0.005, accel_density=0.02)
    sc = _short("paper-cascade", 16.0, uav_imu=imu, target_imu=imu, bearing_noise=0.005, normal_noise=0.005)
    N, every = 20, 20
    runs = [sc.simulate(100 + s) for s in range(N)]
    d = runs[0]  # the trajectory is the same in every run; noise differs

    def st(f: str) -> np.ndarray:
        return np.stack([getattr(x, f) for x in runs], axis=1)

    p = EKFParams.from_sensors(sc.sensors, initial=(np.deg2rad(5.0), 0.5, 0.2))
    e0 = np.random.default_rng(7).normal(size=(N, 9)) * np.sqrt(np.diag(p.P0))
    R0 = exp_so3(-e0[:, 0:3]) @ d.R[0]  # R = exp(dth) R_hat
    h = run_ekf_offline(
        p,
        d.t,
        st("omega_B"),
        st("a_B"),
        st("omega_T"),
        st("a_T"),
        d.t_vis,
        st("bearing"),
        st("normal"),
        R0=R0,
        xi0=d.xi[0] - e0[:, 3:6],
        v0=d.v[0] - e0[:, 6:9],
        batch_shape=(N,),
        record_every=every,
        record_cov=True,
    )
    assert h.P is not None
    idx = np.arange(0, len(d.t), every)
    R, xi, v = st("R")[idx], st("xi")[idx], st("v")[idx]
    e = np.concatenate([log_so3(R @ np.swapaxes(h.R, -1, -2)), xi - h.xi, v - h.v], axis=-1)
    nees = np.einsum("kni,knij,knj->kn", e, np.linalg.inv(h.P), e).mean(axis=1)
    lo, hi = chi2.ppf([0.025, 0.975], 9 * N) / N
    after = nees[h.t >= 5.0]
    assert lo < after.mean() < hi, (after.mean(), lo, hi)
    assert np.mean((after > lo) & (after < hi)) > 0.8


def test_reset_carries_the_covariance_by_the_left_jacobian() -> None:
    """After an update ``R_hat <- exp(dth) R_hat`` the error is ``e' = log(exp(e) exp(-dth))``.  Sampled errors
    ``e ~ N(dth, P)`` mapped exactly have the covariance ``J_l(dth) P J_l(dth)^T`` (to sampling error), which the
    filter's reset now applies; the former ``I - dth^x/2`` had the wrong sign (the EKF's failures in the 15-30 deg
    bin of the region of attraction)."""
    rng = np.random.default_rng(0)
    dth = np.array([0.6, -0.3, 0.2])
    L = rng.normal(size=(3, 3)) * 0.01
    P = L @ L.T
    e = dth + rng.multivariate_normal(np.zeros(3), P, size=20000)
    ep = log_so3(exp_so3(e) @ exp_so3(-dth)[None])
    C = np.cov(ep.T)
    G = E.left_jacobian(dth)
    assert np.abs(G @ P @ G.T - C).max() < 0.02 * np.abs(C).max()
    wrong = np.eye(3) - 0.5 * E.hat(dth)
    assert np.abs(wrong @ P @ wrong.T - C).max() > 0.3 * np.abs(C).max()  # the test can tell the two apart
    # series branch and first order: J_l(phi) = I + phi^x / 2 + O(|phi|^2), continuous at the switch
    assert np.allclose(E.left_jacobian(np.array([1e-5, 0, 0])), E.left_jacobian(np.array([1.0001e-4, 0, 0])), atol=1e-4)
    small = np.array([1e-3, -2e-3, 5e-4])
    assert np.allclose(E.left_jacobian(small), np.eye(3) + 0.5 * E.hat(small), atol=1e-5)
    # the filter's update uses it: a Kalman update's P equals J_l (I-KH) P (I-KH)^T J_l^T (+ K R K^T) by hand
    p = EKFParams()
    s0 = _rand_state(RNG, p)
    s = s0.replace(P=s0.P * (0.01 / np.max(np.diag(s0.P))))  # attitude std 0.1 rad: the reset applies
    y = s.xi / np.linalg.norm(s.xi)
    eta = exp_so3([0.3, -0.2, 0.1]) @ s.R.T[:, 2]
    s1 = E.fuse_vision(s.replace(R_init=True, xi_init=True), p, y, eta)
    z, H, Rn = E.normal_model(s, p, eta)
    zb, Hb, Rb = E.bearing_model(s, p, y)
    H = np.concatenate([H, Hb])
    z = np.concatenate([z, zb])
    Rn = np.diag([p.r_normal] * 2 + [p.r_bearing] * 2)
    K = s.P @ H.T @ np.linalg.inv(H @ s.P @ H.T + Rn)
    IKH = np.eye(9) - K @ H
    P1 = IKH @ s.P @ IKH.T + K @ Rn @ K.T
    G9 = np.eye(9)
    G9[:3, :3] = E.left_jacobian(K[:3] @ z)
    assert np.allclose(s1.P, G9 @ P1 @ G9.T, atol=1e-9 * np.abs(P1).max())
    assert not np.allclose(s1.P, P1, atol=1e-9 * np.abs(P1).max())


def test_bearing_residuals_are_shortened_to_the_trust_region() -> None:
    """A bearing 170 deg from its prediction moves xi_hat as a 0.5 rad residual would (the linear
    correction of a residual near pi threw xi_hat tens of metres off, the EKF's failures in the 15-30 deg bin)."""
    p = EKFParams()
    s = _rand_state(RNG, p).replace(R_init=True, xi_init=True)
    u = s.xi / np.linalg.norm(s.xi)
    Eb = E.tangent_basis(u)
    far = exp_so3(np.deg2rad(170.0) * Eb[:, 0]) @ u
    near = exp_so3(0.5 * Eb[:, 0]) @ u
    a, b = E.fuse_vision(s, p, far, None), E.fuse_vision(s, p, near, None)
    assert np.allclose(a.xi, b.xi, atol=1e-9) and np.allclose(a.P, b.P)
    off = E.fuse_vision(s, dataclasses.replace(p, max_bearing_residual=0.0), far, None)
    assert np.linalg.norm(off.xi - s.xi) > 2.0 * np.linalg.norm(a.xi - s.xi)
