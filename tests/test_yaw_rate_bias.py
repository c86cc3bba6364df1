"""The coupled Riccati's relative yaw-rate bias state ``b_psi`` (``ObserverParams.yaw_rate_bias_state``: no
growth of what is observable): without it the yaw state, a random walk, lags a yaw-rate bias the
normal cannot see on a level platform by ``bias / gain``; with it the yaw is a double integrator and the lag goes.
Checked: the lag is removed and the bias is learnt with an honest standard deviation where the platform's
horizontal force reveals the yaw (paper-coupled); where nothing reveals it (level-static) the state is neither
moved nor taught; the read-out folds it into ``b_gT``."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from relnav.observers.core import biases_from_state, initial_state, target_gyro_bias
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams
from relnav.sim import scenarios
from relnav.sim.noise import preset
from relnav.tuning import tuned_gains

DEG = math.pi / 180.0
#: turn-on gyro biases with a large relative yaw-rate bias about the pad axis (0.5 + 0.4 = 0.9 deg/s while both
#: vehicles are near level); accelerometer biases as the long-run benchmark's
GB, GT = (0.2 * DEG, -0.3 * DEG, 0.5 * DEG), (0.3 * DEG, 0.2 * DEG, -0.4 * DEG)
AB, AT = (0.05, -0.05, 0.05), (-0.05, 0.05, 0.05)


def _run(name: str, seed: int, state: bool, duration: float = 300.0):
    base = scenarios.get(name)
    imu = lambda g, a: dataclasses.replace(preset("consumer", g, a), gyro_bias_rw=0.0, accel_bias_rw=0.0)
    sens = dataclasses.replace(
        base.sensors,
        uav_imu=imu(GB, AB),
        target_imu=imu(GT, AT),
        bearing_noise=0.005,
        normal_noise=0.005,
        outlier_rate=0.0,
        flip_rate=0.0,
        dropouts=(),
    )
    sc = dataclasses.replace(base, duration=duration, sensors=sens)
    d = sc.simulate(seed)
    p = ObserverParams.coupled_default(p_BC=sens.p_BC, estimate_bias=True, yaw_rate_bias_state=state)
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
        R0=d.R[0],
        xi0=d.xi[0] + np.array([1.0, -1.0, 0.5]),
        v0=d.v[0],
        record_every=20,
    )
    R = d.R[::20][: len(h.t)]
    E = h.R @ np.swapaxes(R, -1, -2)
    yaw = np.arctan2(E[:, 1, 0] - E[:, 0, 1], E[:, 0, 0] + E[:, 1, 1])  # twist about e3 of the error
    last = h.t >= duration - 60.0
    # the run's relative yaw-rate bias e3^T (R b_gB - b_gT) over the last minute (biases constant here)
    true_psi = float(np.mean(R[last][:, 2, :] @ np.array(GB)) - GT[2])
    return p, h, float(np.degrees(np.sqrt(np.mean(yaw[last] ** 2)))), true_psi


@pytest.mark.parametrize("seed", [0, 1])
def test_state_removes_the_yaw_lag_and_learns_the_bias(seed):
    """paper-coupled (level platform; the yaw seen only through its horizontal force), 300 s: the last minute's
    yaw error is at most 0.6 of that without the state (measured, seeds 0-3: 0.82-0.84 deg against 3.56-3.67 deg),
    and the whole relative yaw-rate bias the observer applies, ``eta_B^T b_gB - e3^T (b_gT - b_psi e3)``, is the
    true 0.9 deg/s within 0.05 deg/s (measured 0.002-0.006) and within 4 of ``b_psi``'s standard deviations (0.13
    deg/s: conservative here, as the model's bias random walk ``s_bg`` is absent from this simulation)."""
    _, _, yaw_off, _ = _run("paper-coupled", seed, False)
    p, h, yaw_on, true_psi = _run("paper-coupled", seed, True)
    assert yaw_on <= 0.6 * yaw_off, (yaw_on, yaw_off)
    bz = biases_from_state(h.final, p)
    eta_B = h.final.R[2]
    est = float(eta_B @ bz.b_gB - bz.b_gT[2])
    assert np.isfinite(bz.sd_psi) and 0.0 < bz.sd_psi < math.sqrt(2.0 * p.p0_bg)  # taught by the data
    assert abs(est - true_psi) <= min(4.0 * bz.sd_psi, 0.05 * DEG), (est / DEG, true_psi / DEG, bz.sd_psi / DEG)


def test_unrevealed_state_is_neither_moved_nor_taught():
    """level-static (a level, still platform: gravity only, nothing reveals the yaw): ``b_psi`` stays at 0 and its
    variance at the prior ``2 p0_bg`` (the gain and the yaw model are weighted by the platform's horizontal force,
    ``core.yaw_force_excitation``), so the yaw drifts at the run's own bias as without the state (measured, 120 s:
    ``b_psi`` 1e-5 deg/s, variance 1.004 x prior, yaw RMSE 79.91 deg against 79.90 deg)."""
    p, h, yaw_on, _ = _run("level-static", 0, True, duration=120.0)
    _, _, yaw_off, _ = _run("level-static", 0, False, duration=120.0)
    bz = biases_from_state(h.final, p)
    assert abs(bz.b_psi) < 0.01 * DEG
    assert bz.sd_psi**2 == pytest.approx(2.0 * p.p0_bg, rel=0.02)
    assert yaw_on == pytest.approx(yaw_off, rel=0.05, abs=0.05)


def test_read_out_folds_the_state_into_the_platform_bias():
    """``Biases.b_gT`` is what the observer subtracts, ``b_gT - b_psi e3``; its z variance adds ``P_psi``."""
    p = ObserverParams.coupled_default(estimate_bias=True)
    assert p.has_yaw_rate_bias and p.n == 14 and p.P0[13, 13] == 2.0 * p.p0_bg
    s = initial_state(p, 0.0).replace(b_gT=np.array([0.01, 0.02, 0.03]), b_psi=np.array(0.005))
    b, var = target_gyro_bias(s.b_gT, s.b_psi, s.P_bg, s.P, p)
    np.testing.assert_allclose(b, [0.01, 0.02, 0.025])
    np.testing.assert_allclose(var, [p.p0_bg, p.p0_bg, 3.0 * p.p0_bg])
    bz = biases_from_state(s, p)
    np.testing.assert_allclose(bz.b_gT, b)
    assert bz.b_psi == 0.005 and bz.sd_psi == pytest.approx(math.sqrt(2.0 * p.p0_bg))
    # off: the 13 states of before, and nothing folded in
    q = ObserverParams.coupled_default(estimate_bias=True, yaw_rate_bias_state=False)
    assert not q.has_yaw_rate_bias and q.n == 13
    assert not ObserverParams.cascade(estimate_bias=True).has_yaw_rate_bias
    # tuned_gains: the state whenever biases may be estimated (issue 26: without it the yaw lags a yaw-rate bias)
    noise = dict(gyro_noise=2e-4, accel_noise=2e-3, bearing_noise=0.005, normal_noise=0.005, vision_rate=30.0)
    assert tuned_gains("coupled", **noise)["yaw_rate_bias_state"] is True
    assert tuned_gains("coupled", **noise, estimate_bias=False)["yaw_rate_bias_state"] is False


def test_discretisation_matches_van_loan():
    """``core.propagate``/``core.process_noise`` for the (theta, b_psi) block against Van Loan's exact
    discretisation of ``theta_dot = c b_psi``, ``b_psi_dot = w`` (density ``2 s_bg``) with the weight ``c`` of the
    platform's force (here 0.5: ``|a_T,xy|^2 = 2 p0_ba``): ``Phi = [[1, c h], [0, 1]]``,
    ``Q = s [[c^2 h^3/3, c h^2/2], [c h^2/2, h]]``.  A level, non-rotating platform keeps the rest of ``Phi``
    simple; the checked entries do not depend on it (tolerance: rounding)."""
    from scipy.linalg import expm

    from relnav.observers import core

    p = ObserverParams.coupled_default(estimate_bias=True, s_bg=1e-6)
    j, h = p.n - 1, 0.01
    q_a = 2.0 * p.p0_ba
    w_exc = np.zeros((3, 3))
    w_exc[2] = [math.sqrt(q_a), 0.0, -9.81]  # low-passed platform force with |a_xy|^2 = 2 p0_ba: c = 0.5
    c = float(core.yaw_force_excitation(w_exc, p))
    assert c == pytest.approx(0.5)
    s = initial_state(p, 0.0, R0=np.eye(3)).replace(P=np.zeros((p.n, p.n)), w_exc=w_exc)
    imu = core.ImuSample(np.zeros(3), np.array([0.0, 0.0, -9.81]), np.zeros(3), np.array([0.0, 0.0, -9.81]))
    out = core.propagate(s, p, h, imu, imu)
    A = np.array([[0.0, c], [0.0, 0.0]])
    S = np.diag([0.0, 2.0 * p.s_bg])
    V = expm(np.block([[-A, S], [np.zeros((2, 2)), A.T]]) * h)  # Van Loan
    Phi = V[2:, 2:].T
    Q = Phi @ V[:2, 2:]
    Q_obs = out.P[np.ix_([6, j], [6, j])] - np.diag([p.s_theta * h, 0.0])  # theta's own random walk aside
    np.testing.assert_allclose(Q_obs, Q, rtol=1e-9, atol=1e-30)
    # Phi's theta-b_psi entry, through the propagation of a unit b_psi variance
    s1 = s.replace(P=np.diag(np.r_[np.zeros(p.n - 1), 1.0]))
    P1 = core.propagate(s1, p, h, imu, imu).P
    assert P1[6, j] == pytest.approx(Phi[0, 1] + Q[0, 1], rel=1e-12)


def test_gain_row_is_weighted_by_the_platform_force():
    """The bearing update's correction of ``b_psi`` is ``c`` times the unweighted one (the consider form of the
    excitation gate), from a state whose ``P`` correlates ``b_psi`` with the position; ``c = 0`` leaves it."""
    from relnav.observers import core

    rng = np.random.default_rng(3)
    for c_target in (0.0, 0.3, 1.0):
        p = ObserverParams.coupled_default(estimate_bias=True, bearing_noise=0.005)
        n = p.n
        A = rng.normal(size=(n, n))
        P = 1e-2 * (A @ A.T + 0.1 * np.eye(n))
        w_exc = np.zeros((3, 3))
        q = 2.0 * p.p0_ba * c_target / (1.0 - c_target) if c_target < 1 else 1e12
        w_exc[2] = [math.sqrt(q), 0.0, -9.81]
        xi = np.array([0.5, -1.0, -6.0])
        s = initial_state(p, 0.0, R0=np.eye(3), xi0=xi).replace(P=P, w_exc=w_exc)
        y = -(xi + rng.normal(scale=0.05, size=3))
        y /= np.linalg.norm(y)
        on = core.bearing_update(s, p, y, 1 / 30)
        off = core.bearing_update(s, dataclasses.replace(p, bias_excitation_gate=False), y, 1 / 30)
        d_on, d_off = float(on.b_psi - s.b_psi), float(off.b_psi - s.b_psi)
        assert abs(d_off) > 1e-6
        assert d_on == pytest.approx(c_target * d_off, rel=1e-9, abs=1e-15)
