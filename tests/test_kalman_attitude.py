"""``ObserverParams.kalman_attitude`` (cascade observer): the normal's gain from the attitude-error
covariance ``P_att`` -- the tilt's Kalman fraction in the paper's exact flow and, near convergence, the yaw row of
the Kalman gain.  Checked: ``P_att`` stays a symmetric positive-definite covariance and is honest (tilt and yaw
NEES within their bands, bounds from the sample size), the attitude beats the fixed gain under noise, Lemma 1's
``tr(I - R_tilde)`` never increases far from convergence, and without the platform's rotation (no excitation) the
yaw is not learnt at all."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from relnav.bench.common import ACCEL_DENSITY, GYRO_DENSITY, VISION_NOISE, realistic_sensors, stack_runs
from relnav.lie import exp_so3, log_so3
from relnav.observers import core
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams
from relnav.sim import scenarios
from relnav.tuning import tuned_gains

M = 60  # seeded noisy runs per check
T = 20.0


def _tuned(**kw: object) -> ObserverParams:
    g = tuned_gains(
        "cascade",
        gyro_noise=GYRO_DENSITY,
        accel_noise=ACCEL_DENSITY,
        bearing_noise=VISION_NOISE,
        normal_noise=VISION_NOISE,
        vision_rate=30.0,
    )
    return ObserverParams.cascade(**{**g, **kw})


@functools.lru_cache(maxsize=None)
def _runs() -> tuple[list, np.ndarray]:
    base = scenarios.get("paper-cascade")
    sc = dataclasses.replace(base, duration=T, sensors=realistic_sensors(base.sensors))
    runs = [sc.simulate(100 + i) for i in range(M)]
    rng = np.random.default_rng(5)
    R0 = exp_so3(rng.normal(scale=np.deg2rad(2.0), size=(M, 3))) @ runs[0].R[0]
    return runs, R0


def _run(p: ObserverParams):
    runs, R0 = _runs()
    d = runs[0]
    st = {f: stack_runs(runs, f) for f in ("omega_B", "a_B", "omega_T", "a_T", "bearing", "normal")}
    return run_offline(
        p,
        d.t,
        st["omega_B"],
        st["a_B"],
        st["omega_T"],
        st["a_T"],
        d.t_vis,
        st["bearing"],
        st["normal"],
        R0=R0,
        xi0=d.xi[0],
        v0=d.v[0],
        batch_shape=(M,),
        record_every=20,
    )


def _att_errors(h) -> np.ndarray:
    """Final attitude errors ``eps = log(R_hat R^T)`` (target frame), (M, 3)."""
    runs, _ = _runs()
    R = np.stack([d.R[-1] for d in runs])
    return log_so3(np.asarray(h.final.R) @ np.swapaxes(R, -1, -2))


def test_p_att_is_an_honest_covariance():
    """At the end of 60 noisy runs: ``P_att`` symmetric positive definite; the tilt NEES (2 dof) and the yaw NEES
    (1 dof) averaged over the runs within their two-sided 99 % bands ``chi2(k M) / M`` (the runs are independent)."""
    h = _run(_tuned())
    P = np.asarray(h.final.P_att)
    np.testing.assert_allclose(P, np.swapaxes(P, -1, -2), atol=0.0)
    assert np.all(np.linalg.eigvalsh(P) > 0.0)
    eps = _att_errors(h)
    tilt = np.mean(np.sum(eps[:, 0:2] ** 2, axis=-1) / core.tilt_variance(P))
    yaw = np.mean(eps[:, 2] ** 2 / P[:, 2, 2])
    lo2, hi2 = chi2.ppf([0.005, 0.995], 2 * M) / M
    lo1, hi1 = chi2.ppf([0.005, 0.995], M) / M
    assert lo2 <= tilt <= hi2, tilt
    assert lo1 <= yaw <= hi1, yaw


def test_kalman_gain_beats_the_fixed_gain_under_noise():
    """Attitude RMSE over 5-20 s of the same 60 runs: the gain from ``P_att`` against the paper's fixed flow with its
    best ``k_R`` (1.0, measured; tuning.py).  Measured 0.46 against 0.61 deg on the accuracy benchmark; asserted with
    a 10 % margin."""
    runs, _ = _runs()

    def rmse(p: ObserverParams) -> float:
        h = _run(p)
        k = np.arange(0, len(runs[0].t), 20)[: len(h.t)]
        R = np.stack([d.R[k] for d in runs], axis=1)
        ang = np.linalg.norm(log_so3(R @ np.swapaxes(h.R, -1, -2)), axis=-1)
        return float(np.sqrt(np.mean(ang[h.t >= 5.0] ** 2)))

    kal, fixed = rmse(_tuned()), rmse(_tuned(kalman_attitude=False, k_R=1.0))
    assert kal < 0.9 * fixed, (np.rad2deg(kal), np.rad2deg(fixed))


def _tuned_coupled(**kw: object) -> ObserverParams:
    g = tuned_gains(
        "coupled",
        gyro_noise=GYRO_DENSITY,
        accel_noise=ACCEL_DENSITY,
        bearing_noise=VISION_NOISE,
        normal_noise=VISION_NOISE,
        vision_rate=30.0,
    )
    return ObserverParams.coupled_default(**{**g, **kw})


@pytest.mark.parametrize("observer", ["cascade", "coupled"])
@pytest.mark.parametrize("seed", range(4))
def test_far_from_convergence_the_flow_keeps_lemma_1(seed, observer):
    """A normal more than ``KALMAN_YAW_DEG`` from its prediction gets no yaw correction: the update is the paper's
    exact flow with a gain in (0, 1], so ``tr(I - R_tilde)`` does not increase (Lemma 1), whatever ``P_att``.
    For the coupled observer the yaw variance is its Riccati's ``P[6, 6]``: taken in, given back, the Riccati
    ``P`` kept symmetric positive definite (a congruence); and the yaw row acts only while that variance is within
    ``KALMAN_YAW_DEG`` too (an unknown yaw's prior is outside the linearisation)."""
    rng = np.random.default_rng(seed)
    p = _tuned() if observer == "cascade" else _tuned_coupled()
    w_exc = np.zeros((3, 3))
    w_exc[0] = (1.0, 0.5, 0.0)  # a platform that rolls and pitches: the yaw row is fully weighted (c_yaw ~ 1)
    near = 0
    for _ in range(50):
        R_true = Rotation.random(random_state=rng).as_matrix()
        eta = R_true.T @ np.array([0.0, 0.0, 1.0])  # noise-free normal in B
        R_hat = (
            Rotation.from_rotvec(
                rng.uniform(0.2, 3.0) * Rotation.random(random_state=rng).as_rotvec() / np.pi
            ).as_matrix()
            @ R_true
        )
        tilt = np.arccos(np.clip((R_hat @ eta)[2], -1.0, 1.0))
        A = rng.normal(size=(3, 3))
        s = core.initial_state(p, 0.0).replace(R=R_hat, P_att=A @ A.T + 1e-3 * np.eye(3), w_exc=w_exc)
        if p.coupled:  # a Riccati P with theta correlated to (xi, v), its yaw variance unlike P_att's: known to
            # within a few degrees on some draws, an unknown yaw's on others (the yaw row then stays off)
            B = rng.normal(size=(p.n, p.n))
            B[6] *= 10.0 ** rng.uniform(-2.5, 0.5)
            s = s.replace(P=B @ B.T / p.n + 1e-6 * np.eye(p.n))
        yaw_var = s.P[6, 6] if p.coupled else s.P_att[2, 2]
        yaw_known = not p.coupled or yaw_var <= np.deg2rad(core.KALMAN_YAW_DEG) ** 2
        out = core.normal_update(s, p, eta, 1.0 / 30.0)
        v0 = np.trace(np.eye(3) - R_hat @ R_true.T)
        v1 = np.trace(np.eye(3) - out.R @ R_true.T)
        if tilt > np.deg2rad(core.KALMAN_YAW_DEG) or not yaw_known:
            assert v1 <= v0 + 1e-12
            # a tilt-only correction: R_hat eta moves towards e3 about the axis (R_hat eta) x e3, the yaw untouched
            np.testing.assert_allclose(np.asarray(out.P_att)[2, 2], yaw_var, rtol=1e-12)
        else:  # near convergence the yaw row acts: the yaw variance falls (Joseph form of a Kalman row)
            near += 1
            assert np.asarray(out.P_att)[2, 2] < yaw_var
        if p.coupled:
            P1 = np.asarray(out.P)
            assert P1[6, 6] == pytest.approx(np.asarray(out.P_att)[2, 2], rel=1e-12)
            np.testing.assert_array_equal(P1, P1.T)
            assert np.linalg.eigvalsh(P1).min() > 0.0
            np.testing.assert_array_equal(P1[:6, :6], s.P[:6, :6])  # only theta's row and column change
    assert near > 0  # both regimes were drawn


def test_no_yaw_learning_without_the_platforms_rotation():
    """Level and still platform (``level-static``, noise-free): nothing correlates the yaw error with the tilt, so
    the yaw row of the gain is zero and an initial yaw error stays (the paper's non-convergence without PE)."""
    sc = dataclasses.replace(scenarios.get("level-static"), duration=20.0)
    d = sc.simulate(0)
    R0 = exp_so3(np.array([0.0, 0.0, np.deg2rad(20.0)])) @ d.R[0]
    p = ObserverParams.cascade(kalman_attitude=True)
    h = run_offline(
        p, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal, R0=R0, xi0=d.xi[0], v0=d.v[0]
    )
    eps = log_so3(np.asarray(h.final.R) @ d.R[-1].T)
    assert abs(np.rad2deg(eps[2]) - 20.0) < 1e-6
    assert np.max(np.abs(np.asarray(h.final.P_att)[2, 0:2])) == 0.0


def test_yaw_converges_with_the_platforms_rotation():
    """Noise-free paper-cascade from a 20 deg yaw error: the fixed flow learns the yaw only through the tilt it
    becomes, the Kalman row also from the correlation; both converge (PE eta holds), the Kalman one faster."""
    sc = dataclasses.replace(scenarios.get("paper-cascade"), duration=15.0)
    d = sc.simulate(0)
    R0 = exp_so3(np.array([0.0, 0.0, np.deg2rad(20.0)])) @ d.R[0]
    yaw = {}
    for kal in (False, True):
        p = _tuned(kalman_attitude=kal, k_R=1.0)
        h = run_offline(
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
            xi0=d.xi[0],
            v0=d.v[0],
            record_every=10,
        )
        k = np.arange(0, len(d.t), 10)[: len(h.t)]
        err = np.rad2deg(np.linalg.norm(log_so3(h.R @ np.swapaxes(d.R[k], -1, -2)), axis=-1))
        yaw[kal] = err[h.t >= 5.0][0], err[-1]
    assert yaw[True][1] < 0.5 and yaw[False][1] < 0.5
    assert yaw[True][0] < yaw[False][0]


def test_attitude_noise_follows_the_geometry():
    """``core.attitude_noise``: the velocity error ``R_hat^T (eps x a_T)`` as a white noise of density
    ``2 tau Cov``.  Checked against a Monte Carlo of ``eps ~ N(0, P_att)`` (2e5 draws: the sample covariance's
    relative error is ~ sqrt(2 / 2e5) = 0.3 %, asserted at 2 %), and its geometry: a pure yaw error does not
    count while the platform's specific force is along its yaw axis, and does once it is not."""
    rng = np.random.default_rng(3)
    p = ObserverParams.cascade(attitude_noise_tau=0.4)
    R = Rotation.random(random_state=rng).as_matrix()
    A = rng.normal(size=(3, 3))
    s = core.initial_state(p, 0.0).replace(R=R, P_att=A @ A.T * 1e-4)
    a_T = np.array([1.0, -2.0, 9.5])
    eps = rng.multivariate_normal(np.zeros(3), s.P_att, size=200_000)
    dv = (R.T @ np.cross(eps, a_T).T).T
    np.testing.assert_allclose(
        core.attitude_noise(s, p, a_T),
        2 * 0.4 * np.cov(dv.T),
        rtol=0.02,
        atol=0.02 * 2 * 0.4 * np.abs(np.cov(dv.T)).max(),
    )
    yaw_only = s.replace(P_att=np.diag([0.0, 0.0, 1e-2]))
    np.testing.assert_allclose(core.attitude_noise(yaw_only, p, np.array([0.0, 0.0, 9.81])), 0.0, atol=1e-15)
    assert np.trace(core.attitude_noise(yaw_only, p, np.array([3.0, 0.0, 9.3]))) > 1e-3
    assert core.attitude_noise(s, ObserverParams.cascade(), a_T) is None  # off by default


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_noise_free_declarations_and_shared_imu_batches(backend):
    """Zero declared gyro and normal noise on a still, level platform (the shrunk transport's weight and the yaw
    row's ``S_tt`` at their limits) stay finite; a batch over a shared IMU runs in both backends and they agree."""
    sc = dataclasses.replace(scenarios.get("level-static"), duration=3.0)
    d = sc.simulate(0)
    p = ObserverParams.cascade(kalman_attitude=True, attitude_noise_tau=0.3, gyro_noise_density=0.0, normal_noise=0.0)
    h = run_offline(p, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal, backend=backend)
    assert np.all(np.isfinite(h.R)) and np.all(np.isfinite(np.asarray(h.final.P_att)))
    pb = ObserverParams.cascade(kalman_attitude=True)
    R0 = np.stack([d.R[0], exp_so3(np.array([0.0, 0.0, 0.2])) @ d.R[0]])
    runs = [
        run_offline(
            pb,
            d.t,
            d.omega_B,
            d.a_B,
            d.omega_T,
            d.a_T,
            d.t_vis,
            d.bearing,
            d.normal,
            R0=R0,
            batch_shape=(2,),
            backend=b,
        )
        for b in ("numpy", "numba")
    ]
    np.testing.assert_allclose(runs[0].R, runs[1].R, atol=1e-10)
