"""The (range, accelerometer bias) excitation gate (``ObserverParams.range_excitation_tau``,
core.range_bias_excitation): while the relative specific force ``a_rel = a_B - R_hat^T a_T`` is constant in the
UAV's frame, a UAV accelerometer bias along it trades with a range scale and nothing in the bearings separates them;
the gate stops the bias from following the range along that mode.  Checked here: the weights' limits on the
motions that make or break the mode, the consider-form property (the gated direction is neither moved nor taught
by a bearing update), both twins alike, and the 10-minute drift it exists for (issue 26, item 4)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from relnav.observers import core
from relnav.observers.params import ObserverParams
from relnav.sim import scenarios
from relnav.sim.noise import preset

DEG = math.pi / 180.0


def _propagated(a_of_t, R_of_t, seconds: float = 30.0, rate: float = 40.0, **kw) -> core.ObserverState:
    """The core state after ``seconds`` of IMU steps whose relative force in B is ``a_of_t(t)`` (UAV accelerometer;
    the platform's reads zero) and relative attitude ``R_of_t(t)`` (set before each step; the gyros read zero)."""
    p = ObserverParams.cascade(estimate_bias=True, **kw)
    st = core.initial_state(p, 0.0, R0=np.eye(3), xi0=np.array([1.0, 2.0, -6.0]), v0=np.zeros(3))
    h = 1.0 / rate
    for k in range(int(seconds * rate)):
        t0, t1 = k * h, (k + 1) * h
        st = st.replace(R=R_of_t(t0))
        i0 = core.ImuSample(np.zeros(3), a_of_t(t0), np.zeros(3), np.zeros(3))
        i1 = core.ImuSample(np.zeros(3), a_of_t(t1), np.zeros(3), np.zeros(3))
        st = core.propagate(st, p, t1, i0, i1)
    return st


def _weights(st: core.ObserverState, **kw) -> tuple[np.ndarray, np.ndarray]:
    p = ObserverParams.cascade(estimate_bias=True, **kw)
    return core.range_bias_excitation(st.a_exc, p)


def _closed(a: float, p0_ba: float, n2: float) -> float:
    """The weight of a direction whose force (magnitude ``a``) does not vary: ``1 - n2 a^4 / (a^4 + p0_ba^2)``,
    ``n2 = 1 - exp(-t / range_excitation_tau)`` the window's weight ``t`` s after its start."""
    return 1.0 - n2 * a**4 / (a**4 + p0_ba**2)


def test_constant_force_in_B_is_gated_along_it():
    """A constant force in B with a still relative attitude: both weights at their closed value (the variance is 0
    to rounding: the normalised means; the force is constant in T as well), the directions that force's."""
    A = np.array([0.6, -0.8, 0.0])
    st = _propagated(lambda t: A, lambda t: np.eye(3))
    d, c = _weights(st)
    n2 = -np.expm1(-st.t / 10.0)
    np.testing.assert_allclose(c, _closed(1.0, 0.05, n2), rtol=0, atol=1e-12)
    assert np.all(c < 0.1)
    np.testing.assert_allclose(d[0, 0:3], A, atol=1e-12)
    np.testing.assert_allclose(d[1, 3:6], A, atol=1e-12)


def test_a_mean_of_the_order_of_a_bias_is_not_gated():
    """A constant relative force of 0.05 m/s^2 (two IMUs moving together: what is left is a bias error, which
    bias estimation must be free to remove) is not taken for the mode: weight above 0.5 with ``p0_ba = 0.05``."""
    st = _propagated(lambda t: np.array([0.03, 0.04, 0.0]), lambda t: np.eye(3))
    _, c = _weights(st)
    assert np.all(c > 0.5), c


def test_force_constant_in_B_but_turning_in_T_gates_only_B():
    """A steady circle flown heading along the velocity over a level pad: ``a_rel`` constant in B, the relative yaw
    turning at 0.5 rad/s, so ``R_hat a_rel`` turns in T: the B direction is gated, the T one open."""
    A = np.array([1.0, 0.0, 0.0])
    st = _propagated(lambda t: A, lambda t: Rotation.from_rotvec([0.0, 0.0, 0.5 * t]).as_matrix())
    _, c = _weights(st)
    np.testing.assert_allclose(c[0], _closed(1.0, 0.05, -np.expm1(-st.t / 10.0)), rtol=0, atol=1e-9)
    # variance of a unit vector turning 5 rad over the window vs 2 p0_ba = 0.1 (m/s^2)^2
    assert c[1] > 0.8, c


def test_varying_force_opens_the_gate():
    """A force whose magnitude and direction vary by ~1 m/s^2 over the window (a UAV manoeuvring): both open."""
    st = _propagated(lambda t: np.array([np.sin(0.7 * t), np.cos(0.4 * t), 0.3]), lambda t: np.eye(3))
    _, c = _weights(st)
    assert np.all(c > 0.75), c


def test_the_means_restart_with_the_attitude():
    """The weights are the means' own (slots 10, 11): zeros restart them cleanly wherever they are set (a first
    normal, a rest start, a recovery), and the window's weight follows ``1 - exp(-t / tau)`` from there."""
    A = np.array([0.0, 1.5, 0.0])
    st = _propagated(lambda t: A, lambda t: np.eye(3), seconds=20.0)
    np.testing.assert_allclose(st.a_exc[11], -np.expm1(-20.0 / 10.0), rtol=1e-12)
    p = ObserverParams.cascade(estimate_bias=True)
    # a first normal sets R_hat and restarts the means
    fresh = st.replace(R_init=False)
    after = core.fuse_vision(fresh, p, None, np.array([0.0, 0.0, 1.0]))
    assert np.all(after.a_exc == 0.0)
    # and a restarted window closes again on the same constant force within it (no stale means)
    h = 1.0 / 40.0
    s = after
    for _ in range(400):
        i0 = core.ImuSample(np.zeros(3), A, np.zeros(3), np.zeros(3))
        s = core.propagate(s, p, s.t + h, i0, i0)
    _, c = core.range_bias_excitation(s.a_exc, p)
    np.testing.assert_allclose(c[0], _closed(1.5, 0.05, -np.expm1(-10.0 / 10.0)), atol=1e-9)


def test_window_and_off_switch():
    """A slow variation (period 120 s) counts as more excitation over a 60 s window than over 3 s (the force's
    variance over the window, against ``2 p0_ba``); with ``range_excitation_tau = 0`` the state is not even
    low-passed."""
    a = lambda t: np.array([np.cos(2 * np.pi * t / 120.0), np.sin(2 * np.pi * t / 120.0), 0.0])
    long = _weights(
        _propagated(a, lambda t: np.eye(3), seconds=60.0, range_excitation_tau=60.0), range_excitation_tau=60.0
    )[1]
    short = _weights(
        _propagated(a, lambda t: np.eye(3), seconds=60.0, range_excitation_tau=3.0), range_excitation_tau=3.0
    )[1]
    assert long[0] > 0.5 and short[0] < 0.5 * long[0], (long, short)
    off = _propagated(a, lambda t: np.eye(3), seconds=5.0, range_excitation_tau=0.0)
    assert np.all(off.a_exc == 0.0)


@pytest.mark.parametrize("seed", range(3))
def test_gated_direction_is_neither_moved_nor_taught(seed):
    """The bearing update of a state whose force has been constant in B (weight ~0): the bias direction along it
    keeps its estimate and its variance in ``P``, whatever ``P`` correlates it with (the consider form); with the
    gate off, from the same state and bearing, both change.  Tolerance: the gated change is at most 1e-5 of the
    ungated one (the weight left is ~1e-8: the rounding of a constant force's variance, ~1e-14 (m/s^2)^2 after
    2400 steps, against ``2 p0_ba = 2e-7``; the null pairs, applied after, leak ~3e-12 here)."""
    rng = np.random.default_rng(40 + seed)
    A = rng.normal(size=3)
    # a small bias prior, so that the force stands out from any bias (the weight's p0_ba^2 / |A|^4 is ~1e-14)
    kw = dict(estimate_bias=True, bearing_noise=0.005, p0_ba=1e-7)
    # (a 1 s window seen 60 times over: its warm-up factor 1 - exp(-60) is 1)
    base = _propagated(lambda t: A, lambda t: np.eye(3), seconds=60.0, p0_ba=1e-7, range_excitation_tau=1.0)
    R = Rotation.random(random_state=300 + seed).as_matrix()
    n, i = base.P.shape[-1], ObserverParams.cascade(**kw).i_bias
    M = rng.normal(size=(n, n))
    P = 1e-2 * (M @ M.T + 0.1 * np.eye(n))
    # a fast relative rotation opens the null pairs' gate, so only the force's own direction is unexcited
    st = base.replace(R=R, P=P, w_exc=np.full((3, 3), 1e4))
    y = -(st.xi + rng.normal(scale=0.05, size=3))
    y /= np.linalg.norm(y)
    dB = np.zeros(n)
    dB[i : i + 3] = A / np.linalg.norm(A)
    change = {}
    for gate_tau in (1.0, 0.0):
        p = ObserverParams.cascade(range_excitation_tau=gate_tau, **kw)
        out = core.bearing_update(st, p, y, 1 / 30)
        b0 = np.concatenate([st.b_aB, st.b_aT])
        b1 = np.concatenate([out.b_aB, out.b_aT])
        change[gate_tau] = (abs(dB[i : i + 6] @ (b1 - b0)), abs(dB @ out.P @ dB - dB @ P @ dB))
        assert np.all(np.linalg.eigvalsh(out.P) > 0)
    _, c = core.range_bias_excitation(st.a_exc, ObserverParams.cascade(range_excitation_tau=1.0, **kw))
    assert c[0] < 1e-7, c
    (m_on, t_on), (m_off, t_off) = change[1.0], change[0.0]
    assert m_off > 1e-7 and t_off > 1e-8, change
    assert m_on < 1e-5 * m_off and t_on < 1e-5 * t_off, change


def _long_run(name: str, observer: str, seconds: float, seed: int, **kw) -> np.ndarray:
    """Position error [m] at 1 Hz of a run with consumer IMUs with turn-on biases (both vehicles), bearing and
    normal noise 0.005 rad, the paper's gains with ``estimate_bias`` (as benchmarks/long_runs.py)."""
    from helpers import run_offline_on

    base = scenarios.get(name)
    gb, ab = (0.3 * DEG, -0.4 * DEG, 0.4 * DEG), (0.05, -0.05, 0.05)
    gt, at = (-0.5 * DEG, 0.3 * DEG, 0.5 * DEG), (-0.05, 0.05, 0.05)
    sens = dataclasses.replace(
        base.sensors,
        uav_imu=preset("consumer", gb, ab),
        target_imu=preset("consumer", gt, at),
        bearing_noise=0.005,
        normal_noise=0.005,
        outlier_rate=0.0,
        flip_rate=0.0,
        dropouts=(),
    )
    d = dataclasses.replace(base, duration=seconds, sensors=sens).simulate(seed)
    make = ObserverParams.coupled_default if observer == "coupled" else ObserverParams.cascade
    p = make(p_BC=sens.p_BC, estimate_bias=True, **kw)
    every = int(round(1.0 / (d.t[1] - d.t[0])))
    h = run_offline_on(d, p, d.R[0], d.xi[0] + np.array([1.0, -1.0, 0.5]), d.v[0], every=every)
    return np.linalg.norm(h.xi - d.xi[::every][: len(h.t)], axis=1)


@pytest.mark.parametrize("seed", [0, 1])
def test_default_gains_with_bias_estimation_do_not_drift_on_a_steady_circle(seed):
    """paper-cascade for 10 minutes (the UAV circles heading along the velocity: ``a_rel`` constant in B), the
    paper's gains with ``estimate_bias`` and no declared bearing noise: the position RMSE of the last minute is
    within issue 26's 0.2 m of minute 2's.  Measured (seeds 0, 1): 0.33 -> 0.44 m and 0.47 -> 0.20 m; without the
    gate (``range_excitation_tau = 0``) 1.2-1.4 m -> 3.8-4.0 m, the drift it removes (checked on seed 0 only)."""
    err = _long_run("paper-cascade", "cascade", 600.0, seed)
    rms = lambda a, b: float(np.sqrt(np.mean(err[a:b] ** 2)))
    assert rms(540, 600) - rms(60, 120) <= 0.2, (rms(60, 120), rms(540, 600))
    if seed == 0:
        off = _long_run("paper-cascade", "cascade", 600.0, seed, range_excitation_tau=0.0)
        assert np.sqrt(np.mean(off[540:600] ** 2)) - np.sqrt(np.mean(off[60:120] ** 2)) > 1.0


def test_misdeclared_bearing_noise_does_not_run_away():
    """The bias-compensated pseudo-linear update with the bearing noise declared twice too large (0.01 rad for
    0.005): without the gate it pushes the range outwards along the mode (measured: 6.0 m RMS in minute 2, 94.8 m
    in the last minute); with it the error stays near a metre (measured 0.88 -> 1.22 m).  Bounds: 2 m and 20 m."""
    kw = dict(bearing_noise=0.01, linearize_deg=0.0)
    last = lambda e: float(np.sqrt(np.mean(e[540:600] ** 2)))
    assert last(_long_run("paper-cascade", "cascade", 600.0, 0, **kw)) < 2.0
    assert last(_long_run("paper-cascade", "cascade", 600.0, 0, range_excitation_tau=0.0, **kw)) > 20.0


def test_a_recovery_restarts_the_means():
    """Streaming: after the UAV IMU stream is lost beyond ``max_imu_gap`` and returns, the observer restarts from
    its last estimate at a new time origin; the relative force's means restart with it (kept, their normalisation
    by the weight since ``t0`` had read a constant force as excited for more than a minute: found by review)."""
    from relnav import CascadeObserver

    G = [0.0, 0.0, -9.81]
    o = CascadeObserver(estimate_bias=True, R0=np.eye(3), xi0=[1.0, 2.0, -6.0], v0=[0.0, 0.0, 0.0])
    aB = [1.5, 0.0, -9.81]
    for k in range(4000):  # 20 s at 200 Hz, a constant force in B
        o.add_imu(0.005 * k, [0.0, 0.0, 0.0], aB, [0.0, 0.0, 0.0], G)
    assert o.state.a_exc[11] > 0.8  # the window's weight after 20 s: 1 - exp(-2)
    t_end = 0.005 * 3999
    for k in range(1, 2001):  # 10 s of target samples only: the UAV stream is lost
        o.add_imu_target(t_end + 0.005 * k, [0.0, 0.0, 0.0], G)
    t1 = t_end + 10.0 + 0.005
    o.add_imu_uav(t1, [0.0, 0.0, 0.0], aB)
    o.add_imu_target(t1 + 0.001, [0.0, 0.0, 0.0], G)
    o.add_imu_uav(t1 + 0.005, [0.0, 0.0, 0.0], aB)
    assert o.status.recoveries == 1
    assert o.state.a_exc[11] < 0.01, o.state.a_exc  # restarted: a few steps' weight
