"""Real-world sensors: IMU biases, outliers and gating, excitation margins, noise consistency, and a
real-data check of the attitude filter on RepoIMU (Vicon truth).

Figures printed by these tests (run with ``-s``) are collected in docs/notes-issue4-5-measurements.md.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from helpers import run_offline_on, scenario_with_sensors

from relnav import CascadeObserver
from relnav.lie import angle
from relnav.observers.layout import G_BEARING_OUTLIER, G_NORMAL_FLIPPED, G_NORMAL_OUTLIER
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams
from relnav.observers.replay import replay
from relnav.sim import scenarios
from relnav.sim.noise import preset
from relnav.sim.sensors import ImuNoise
from relnav.tuning import tuned_gains

DEG = math.pi / 180.0
DATA = Path(__file__).parent / "data" / "repoimu" / "repoIMU.csv"

# acceptance biases: 0.5 deg/s per axis on both gyros, 0.1 m/s^2 per axis on both accelerometers, signs varied
G_B = (0.5 * DEG, -0.5 * DEG, 0.5 * DEG)
G_T = (-0.5 * DEG, 0.5 * DEG, 0.5 * DEG)
A_B = (0.1, -0.1, 0.1)
A_T = (-0.1, 0.1, 0.1)


_scenario = scenario_with_sensors


def _errors(h, d, every):
    R = d.R[::every][: len(h.t)]
    xi = d.xi[::every][: len(h.t)]
    assert np.allclose(d.t[::every][: len(h.t)], h.t)
    att = np.degrees(angle(h.R @ np.swapaxes(R, -1, -2)))
    pos = np.linalg.norm(h.xi - xi, axis=-1)
    return att, pos


_run = run_offline_on


# ----------------------------------------------------------------------------------- bias acceptance


@functools.lru_cache(maxsize=None)
def _acceptance(estimate_bias: bool):
    sc = _scenario(
        uav_imu=preset("consumer", G_B, A_B),
        target_imu=preset("consumer", G_T, A_T),
        bearing_noise=0.005,
        normal_noise=0.005,
    )
    d = sc.simulate(0)
    p = ObserverParams.cascade(estimate_bias=estimate_bias)
    # started at the true attitude, 1.5 m position error (see the notes: a large initial attitude error with
    # estimate_bias=True leaves the transient in the accelerometer-bias states and the position off by ~5 m)
    h = _run(d, p, d.R[0], d.xi[0] + np.array([1.0, -1.0, 0.5]), d.v[0])
    att, pos = _errors(h, d, 10)
    last = h.t >= 55.0
    return float(att[last].mean()), float(pos[last].mean()), h.final


def test_bias_acceptance_attitude():
    att_on, pos_on, f = _acceptance(True)
    att_off, pos_off, _ = _acceptance(False)
    print(
        f"\n[biases/outliers bias acceptance, mean over 55-60 s] estimate_bias=True: att {att_on:.3f} deg, pos {pos_on:.3f} m;"
        f" False: att {att_off:.3f} deg, pos {pos_off:.3f} m; b_gB {np.round(f.b_gB / DEG, 3)} deg/s "
        f"b_gT {np.round(f.b_gT / DEG, 3)} deg/s b_aB {np.round(f.b_aB, 3)} b_aT {np.round(f.b_aT, 3)} m/s^2"
    )
    # bias estimation must at least halve the attitude error the biases cause (position: the xfail below)
    assert att_on < 0.5
    assert att_on < 0.6 * att_off
    # the gyro biases are recovered to ~0.05 deg/s; b_aT and the x, z components of b_aB to ~0.02 m/s^2
    assert np.abs(f.b_gB - np.array(G_B)).max() < 0.15 * DEG
    assert np.abs(f.b_gT - np.array(G_T)).max() < 0.15 * DEG
    assert np.abs(f.b_aT - np.array(A_T)).max() < 0.05
    assert abs(f.b_aB[0] - A_B[0]) < 0.05 and abs(f.b_aB[2] - A_B[2]) < 0.05


@pytest.mark.xfail(
    strict=True,
    reason="the target is < 10 cm; 1.11 m with the "
    "paper's gains (1.01-1.14 m over seeds 0-3; 0.41 m with estimate_bias=False; attitude 0.10 deg "
    "against 0.73) and 0.48 m with tuned_gains (bias-compensated bearing update, attitude gain from "
    "P_att; 0.22-0.48 m over seeds 0-3; 0.33-0.47 m with its fixed attitude gain). On "
    "paper-cascade the relative specific force a_B - R^T a_T is constant in the UAV frame (steady "
    "circle, platform fixed in space), so a constant b_aB along it trades against the range: "
    "(xi, v, b_aB) -> (l xi, l v, b_aB + (l-1) a_rel) leaves the bearings unchanged; the body-y "
    "(radial) component of b_aB is unobservable: the paper's form pulls it to +0.08, the compensated "
    "one leaves it at -0.04 (true -0.1); 10 cm would need that bias known. The mode is the "
    "trajectory's: with the UAV holding its heading on the same circle the same run gives 0.05-0.13 m "
    "(seeds 0-3; test_fixed_heading_separates_the_range_from_the_accelerometer_bias)",
)
def test_bias_acceptance_position_10cm():
    _, pos_on, _ = _acceptance(True)
    assert pos_on < 0.10


def _acceptance_position(fixed_heading: bool, seed: int, **kw: object) -> float:
    """Mean position error over 55-60 s of the acceptance run (paper's gains, bias estimation on, ``kw`` besides),
    the UAV turning its heading with its velocity (the paper's scenario) or holding it."""
    sc = _scenario(
        uav_imu=preset("consumer", G_B, A_B),
        target_imu=preset("consumer", G_T, A_T),
        bearing_noise=0.005,
        normal_noise=0.005,
    )
    if fixed_heading:
        sc = dataclasses.replace(sc, uav=dataclasses.replace(sc.uav, yaw_follows_velocity=False))
    d = sc.simulate(seed)
    p = ObserverParams.cascade(estimate_bias=True, **kw)
    h = _run(d, p, d.R[0], d.xi[0] + np.array([1.0, -1.0, 0.5]), d.v[0])
    _, pos = _errors(h, d, 10)
    return float(pos[h.t >= 55.0].mean())


@pytest.mark.parametrize("seed", [0, 1])
def test_fixed_heading_separates_the_range_from_the_accelerometer_bias(seed):
    """The mode behind the 10 cm xfail is the trajectory's, not the estimator's: on the same circle with the UAV
    holding its heading, its specific force turns in its own frame, a constant ``b_aB`` can no longer mimic a range
    scale, and the acceptance run's position error drops from 1.01-1.14 m to 0.05-0.13 m (measured, seeds 0-3,
    the steady circle without the range gate, ``range_excitation_tau = 0``; bounds 0.25 m and 0.8 m: about twice
    the largest of the one and 0.8 times the smallest of the other).  The gate, which holds the bias along the
    force while the mode lasts, leaves the steady circle between the two (0.61-0.65 m, seeds 0-1)."""
    assert _acceptance_position(True, seed) < 0.25
    assert _acceptance_position(False, seed, range_excitation_tau=0.0) > 0.8
    assert 0.25 < _acceptance_position(False, seed) < 0.8


# ------------------------------------------------------------------------------ gyro biases under PE


def test_gyro_biases_converge_under_pe_noise_free():
    d = _scenario(duration=60.0, uav_imu=ImuNoise(gyro_bias=G_B), target_imu=ImuNoise(gyro_bias=G_T)).simulate(0)
    p = ObserverParams.cascade(estimate_bias=True)
    h = _run(d, p, d.R[0], d.xi[0], d.v[0], every=200)
    f = h.final
    eB0, eT0 = np.linalg.norm(G_B), np.linalg.norm(G_T)
    eB, eT = np.linalg.norm(f.b_gB - np.array(G_B)), np.linalg.norm(f.b_gT - np.array(G_T))
    att, pos = _errors(h, d, 200)
    print(
        f"\n[biases/outliers gyro bias PE, noise free 60 s] |b_gB err| {eB0 / DEG:.3f} -> {eB / DEG:.4f} deg/s, "
        f"|b_gT err| {eT0 / DEG:.3f} -> {eT / DEG:.4f} deg/s; final att {att[-1]:.4f} deg"
    )
    assert eB < 0.05 * eB0 and eT < 0.05 * eT0


# ---------------------------------------------------------- bounded without excitation, tuned gains


@functools.lru_cache(maxsize=None)
def _unexcited(observer: str):
    """level-static (platform level and still: the relative yaw-rate bias is unobservable), consumer noise and
    biases, 120 s, bias estimation on."""
    sc = _scenario(
        "level-static",
        duration=120.0,
        uav_imu=preset("consumer", G_B, A_B),
        target_imu=preset("consumer", G_T, A_T),
        bearing_noise=0.005,
        normal_noise=0.005,
    )
    d = sc.simulate(2)
    mk = ObserverParams.coupled_default if observer == "coupled" else ObserverParams.cascade
    p = mk(estimate_bias=True)
    h = _run(d, p, d.R[0], d.xi[0], d.v[0], every=200)
    return d, p, h


@pytest.mark.parametrize("observer", ["cascade", "coupled"])
def test_bias_estimates_and_sensitivity_bounded_without_excitation(observer):
    d, p, h = _unexcited(observer)
    f = h.final
    # the yaw row of Upsilon is driven by [R_hat, -I] (row norm sqrt 2) and leaks at ups_leak: |row| <= sqrt2/leak
    # (without the leak it grows linearly: ~170 after 120 s)
    assert np.linalg.norm(f.ups[2]) <= math.sqrt(2.0) / p.ups_leak * (1 + 1e-9)
    # tilt rows: contracted by the normal at 2 k_R
    assert np.linalg.norm(f.ups[:2], axis=1).max() <= math.sqrt(2.0) / (2.0 * p.k_R) * 1.05
    # covariance of the gyro biases: symmetric positive definite, never above its prior (Gauss-Markov bound)
    ev = np.linalg.eigvalsh(f.P_bg)
    assert ev.min() > 0 and ev.max() <= p.p0_bg * (1 + 1e-9)
    # the estimates stay within 4 sigma of the truth, axis by axis (the unobservable ones near the prior)
    b_true = np.concatenate([G_B, G_T])
    b_hat = np.concatenate([f.b_gB, f.b_gT])
    assert np.all(np.abs(b_hat - b_true) <= 4.0 * np.sqrt(np.diagonal(f.P_bg)))
    att, pos = _errors(h, d, 200)
    print(
        f"\n[bias without excitation level-static {observer}, 120 s] |ups_yaw| {np.linalg.norm(f.ups[2]):.1f}, "
        f"max |b err| {np.abs(b_hat - b_true).max() / DEG:.3f} deg/s, att {att[-1]:.2f} deg, pos {pos[-1]:.2f} m"
    )
    # the tilt part of the attitude stays converged
    E = h.R[-1] @ d.R[::200][len(h.t) - 1].T
    assert math.degrees(math.acos(min(1.0, E[2, 2]))) < 0.5


def test_estimate_bias_does_not_diverge_on_noise():
    """Ship deck, consumer noise, no bias at all: bias estimation on must not be much worse than off
    (a fixed-gain adaptation reached 27 deg attitude RMSE over 60-90 s against 0.36 deg)."""
    base = scenarios.get(str(Path(__file__).parents[1] / "examples" / "ship_deck.toml"))
    sc = dataclasses.replace(
        base,
        duration=90.0,
        sensors=dataclasses.replace(base.sensors, uav_imu=preset("consumer"), target_imu=preset("consumer")),
    )
    d = sc.simulate(0)
    out = []
    for eb in (False, True):
        p = ObserverParams.coupled_default(estimate_bias=eb, p_BC=sc.sensors.p_BC)
        h = _run(d, p, d.R[0], d.xi[0], d.v[0], every=20)
        att, _ = _errors(h, d, 20)
        out.append(float(np.sqrt(np.mean(att[h.t >= 60.0] ** 2))))
    print(
        f"\n[bias without excitation ship deck, consumer noise, no bias] att RMSE 60-90 s: off {out[0]:.3f}, on {out[1]:.3f} deg"
    )
    assert out[1] < 1.0 and out[1] < 2.0 * out[0] + 0.1


@pytest.mark.parametrize("name, observer", [("paper-cascade", "cascade"), ("paper-coupled", "coupled")])
def test_tuned_gains_nees_in_band(name, observer):
    """relnav.tuned_gains for the accuracy benchmark's noise: position NEES (diagonal of P) averaged over 12 runs
    and the scored times inside the 95 % band of a 12-run average (measured 3.2 cascade, 2.1 coupled; band
    1.68-4.7 for 10 runs)."""
    from relnav.bench import accuracy as A
    from relnav.bench.common import ACCEL_DENSITY, GYRO_DENSITY, VISION_NOISE, errors, realistic_sensors
    from relnav.lie import exp_so3
    from relnav.tuning import tuned_gains

    M, T = 12, 15.0
    base = scenarios.get(name)
    sc = dataclasses.replace(base, duration=T, sensors=realistic_sensors(base.sensors))
    data = [sc.simulate(500 + i) for i in range(M)]
    rng = np.random.default_rng(5)
    e0 = rng.normal(size=(M, 9)) * np.repeat(A.P0_STD, 3)
    d0 = data[0]
    R0 = exp_so3(-e0[:, 0:3]) @ d0.R[0]
    mk = ObserverParams.coupled_default if observer == "coupled" else ObserverParams.cascade
    p = mk(
        p_BC=sc.sensors.p_BC,
        **tuned_gains(
            observer,
            gyro_noise=GYRO_DENSITY,
            accel_noise=ACCEL_DENSITY,
            bearing_noise=VISION_NOISE,
            normal_noise=VISION_NOISE,
            vision_rate=sc.sensors.vision_rate,
        ),
    )
    h = A._run_observers(p, data, R0, d0.xi[0] - e0[:, 3:6], d0.v[0] - e0[:, 6:9], 20)
    idx = np.arange(0, len(d0.t), 20)
    ang, ex, ev = errors(
        h,
        np.stack([d.R[idx] for d in data], 1),
        np.stack([d.xi[idx] for d in data], 1),
        np.stack([d.v[idx] for d in data], 1),
    )
    nees = A.nees_position(h, ex, h.t >= 5.0, M)
    print(
        f"\n[bias without excitation tuned {observer} on {name}] position NEES {nees['mean']:.2f} "
        f"(band {nees['band95_lo']:.2f}-{nees['band95_hi']:.2f})"
    )
    assert nees["band95_lo"] <= nees["mean"] <= nees["band95_hi"]


def test_noise_aware_bearing_does_not_collapse_the_range():
    """With bearing_noise > 0 and §5-size initial errors the pseudo-linear update with the
    range-scaled covariance let the range estimate collapse towards the pad (final error 6.8 m on paper-cascade;
    6.7 m worst of 8 with tuned gains); far from convergence the paper's (D dt)^-1 is used now."""
    from relnav.lie import exp_so3

    d = _scenario(duration=40.0, bearing_noise=0.005, normal_noise=0.005).simulate(0)
    rng = np.random.default_rng(1)
    M = 6
    u = rng.normal(size=(M, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    R0 = exp_so3(u * np.deg2rad(rng.uniform(40, 100, M))[:, None]) @ d.R[0]
    xi0 = d.xi[0] + rng.normal(scale=3.0, size=(M, 3))
    v0 = d.v[0] + rng.normal(scale=1.0, size=(M, 3))
    for kw in (dict(bearing_noise=0.005, linearize_deg=0.0), dict(bearing_noise=0.005)):
        p = ObserverParams.cascade(**kw)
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
            xi0=xi0,
            v0=v0,
            batch_shape=(M,),
            record_every=200,
        )
        pos = np.linalg.norm(h.xi[-1] - d.xi[::200][len(h.t) - 1], axis=-1)
        assert pos.max() < 1.0, (kw, pos)


def _one_bearing_update(compensate: bool, sigma: float, M: int, seed: int):
    """One pseudo-linear bearing update of M states sitting at the true position, each with its own noisy
    bearing of the true direction: the range change along the true bearing, per member."""
    from relnav.observers import core

    rng = np.random.default_rng(seed)
    p = ObserverParams.cascade(bearing_noise=sigma, linearize_deg=0.0, D=100.0, bearing_bias_compensation=compensate)
    xi = np.array([2.0, -1.0, 6.0])
    yb = xi / np.linalg.norm(xi)
    e1 = np.cross(yb, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(yb, e1)
    n = rng.normal(scale=sigma, size=(M, 2))
    y = yb + n[:, :1] * e1 + n[:, 1:] * e2
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    st = core.initial_state(p, 0.0, np.eye(3), xi, np.zeros(3), batch_shape=(M,))
    out = core.bearing_update(st, p, y, 1.0 / 30.0)
    return (out.xi - xi) @ yb


@pytest.mark.parametrize("sigma", [0.005, 0.02])
def test_pseudo_linear_bias_compensation_removes_the_range_pull(sigma):
    """Bias-compensated pseudo-linear update (core.bearing_update): at the true position, with P0 = 2 I (range
    uncertain), E[pi_y] xi = tr(Sigma) xi makes the plain update pull the range in on average; compensated, the
    mean range change is zero within 4 standard errors of the M-sample mean (the residual bias is O(sigma^4))."""
    M = 40000
    plain = _one_bearing_update(False, sigma, M, 3)
    comp = _one_bearing_update(True, sigma, M, 3)
    se = comp.std() / math.sqrt(M)
    assert plain.mean() < -8 * plain.std() / math.sqrt(M)  # the shortening is real and resolved by this M
    assert abs(comp.mean()) < 4 * se, (plain.mean(), comp.mean(), se)
    assert abs(comp.mean()) < 0.1 * abs(plain.mean())


def _long_cascade(tuned: bool, seed: int, duration: float, **extra: object):
    sc = _scenario(
        duration=duration,
        uav_imu=preset("consumer", G_B, A_B),
        target_imu=preset("consumer", G_T, A_T),
        bearing_noise=0.005,
        normal_noise=0.005,
    )
    d = sc.simulate(seed)
    kw = (
        tuned_gains(
            "cascade",
            gyro_noise=0.014 * DEG,
            accel_noise=175e-6 * 9.81,
            bearing_noise=0.005,
            normal_noise=0.005,
            vision_rate=sc.sensors.vision_rate,
        )
        if tuned
        else {}
    )
    h = _run(
        d,
        ObserverParams.cascade(estimate_bias=True, **kw, **extra),
        d.R[0],
        d.xi[0] + np.array([1.0, -1.0, 0.5]),
        d.v[0],
        every=20,
    )
    _, pos = _errors(h, d, 20)
    return h.t, pos


def test_long_run_range_holds_with_the_compensated_bearing():
    """Long run without drift on paper-cascade (10 minutes, consumer IMUs with turn-on biases and random walks, bias
    estimation on): the (range, radial accelerometer bias) mode is unobservable on the steady circle, so any bias
    of the bearing update moves the range along it.  With the paper's gains (noise undeclared, no compensation)
    the range shrinks (measured seed 0: 0.80 m in minute 1 -> 4.10 m in minute 10, |xi| 6.4 -> 2.2 m); with
    ``tuned_gains`` (declared noise: compensated pseudo-linear output) it holds (0.36 -> 0.33 m; seeds 0-3:
    0.15-0.5 m in every minute).  Those two figures are without the range gate (``range_excitation_tau = 0``),
    which since holds the paper's uncompensated form as well (measured 0.52 -> 0.61 m; test_range_bias_gate.py)."""
    t, pos = _long_cascade(True, 0, 600.0)
    first, last = (t >= 60) & (t < 120), t >= 540
    rms = lambda m: float(np.sqrt(np.mean(pos[m] ** 2)))
    assert rms(last) < 0.6 and rms(last) < 1.5 * rms(first) + 0.1, (rms(first), rms(last))
    t, pos = _long_cascade(False, 0, 600.0, range_excitation_tau=0.0)
    assert rms(last) > 2.0  # the paper's uncompensated form: the drift this guards against (measured 4.1 m)
    t, pos = _long_cascade(False, 0, 600.0)
    assert rms(last) < 1.0 and rms(last) < 1.5 * rms(first) + 0.2, (rms(first), rms(last))


def _level_static_yaw(
    seed: int,
    *,
    shrink: bool = True,
    gate: bool = True,
    tuned: str | None = None,
    observer: str = "cascade",
    **extra: object,
) -> tuple[float, float, float]:
    """level-static, 300 s, gyro noise and constant turn-on biases (no random walk, so the truth is a constant
    rate): (slope of the yaw error over 60-300 s, the run's relative yaw-rate bias e3^T(R b_gB - b_gT) there
    [deg/min], the estimate of that combination at the end [deg/s]).  ``tuned``: ``relnav.tuned_gains`` of that
    observer for these sensors instead of the paper's gains."""
    g_b, g_t = (0.3 * DEG, -0.4 * DEG, 0.4 * DEG), (-0.5 * DEG, 0.3 * DEG, 0.5 * DEG)
    g_d, a_d = 0.014 * DEG, 175e-6 * 9.81

    def imu(b):
        return ImuNoise(gyro_density=g_d, accel_density=a_d, gyro_bias=b)

    sc = _scenario(
        "level-static", duration=300.0, uav_imu=imu(g_b), target_imu=imu(g_t), bearing_noise=0.005, normal_noise=0.005
    )
    d = sc.simulate(seed)
    kw: dict = dict(estimate_bias=True, ups_transport_shrink=shrink, bias_excitation_gate=gate)
    if tuned:
        kw.update(
            tuned_gains(
                tuned,
                gyro_noise=g_d,
                accel_noise=a_d,
                bearing_noise=0.005,
                normal_noise=0.005,
                vision_rate=sc.sensors.vision_rate,
            )
        )
    kw.update(extra)
    make = ObserverParams.coupled_default if observer == "coupled" else ObserverParams.cascade
    h = _run(d, make(**kw), d.R[0], d.xi[0], d.v[0], every=20)
    R = d.R[::20][: len(h.t)]
    E = h.R @ np.swapaxes(R, -1, -2)
    yaw = np.arctan2(E[:, 1, 0] - E[:, 0, 1], E[:, 0, 0] + E[:, 1, 1])  # twist about e3 (the tilt is < 0.2 deg)
    m = h.t >= 60.0
    slope = np.polyfit(h.t[m] / 60.0, np.unwrap(yaw[m]), 1)[0] / DEG
    eta = R[:, 2, :]  # R^T e3
    true = float(np.mean(eta[m] @ np.array(g_b) - g_t[2])) * 60.0 / DEG
    est = float(eta[-1] @ np.asarray(h.final.b_gB) - np.asarray(h.final.b_gT)[2]) / DEG
    return slope, true, est


def test_unobservable_yaw_rate_bias_stays_at_its_prior():
    """The relative yaw-rate bias: on a level platform at rest the relative yaw-rate bias ``e3^T (R b_gB - b_gT)`` is
    not observable from the normal (docs/biases.md), so the estimator must leave it at its prior and the yaw must
    drift at exactly that bias (-6 deg/min here).  The transport of Upsilon by the *estimated* platform rate (whose
    tilt part is the target's unobservable gyro-bias error, ~0.3 deg/s here) used to make it look observable;
    with the shrunk transport (``ups_transport_shrink``) and the excitation gate (``bias_excitation_gate``) the
    estimate stays within 0.02 deg/s of zero (measured seeds 0-3: 0.000-0.002) and the yaw drift within 1 deg/min
    of the bias (0.00-0.16; either alone, seed 0: 0.06 with the gate, 0.21 with the shrink).  With neither the
    estimate wanders (seed 0: 0.077 deg/s, drift 2.7 deg/min off)."""
    for seed in (0, 1, 2):
        slope, true, est = _level_static_yaw(seed)
        assert abs(est) < 0.02, (seed, est)
        assert abs(slope - true) < 1.0, (seed, slope, true)
    slope, true, est = _level_static_yaw(0, shrink=False, gate=False)
    assert abs(est) > 0.04 and abs(slope - true) > 2.0, (est, slope, true)  # the channel this guards against


@pytest.mark.parametrize("observer", ["cascade", "coupled"])
def test_excitation_gate_keeps_unobservable_yaw_rate_bias_with_tuned_gains(observer):
    """The relative yaw-rate bias with ``relnav.tuned_gains`` (a small declared normal noise, so each normal carries
    ~16 times the paper gains' information): the spurious second-order regressors that remain with the shrunk
    transport alone (the tilt error of ``R_hat`` in ``[R_hat, -I]``, gyro noise in the transport) are then enough
    for the Kalman gain to move the unexcited combinations, and the yaw drifts at a rate unrelated to the bias.
    ``bias_excitation_gate`` projects the gain off the directions the motion does not excite; the estimate then
    stays at its prior and the yaw drifts at the run's own bias.  Measured on seeds 0-3: the estimate within
    0.002 deg/s of zero, the drift 0.03-0.16 (cascade) and 0.15-1.25 deg/min (coupled) off the bias; without the
    gate the estimate reaches 0.10-0.45 deg/s and the drift is 5.8-17.8 deg/min off.  Bounds: 0.02 deg/s and
    2 deg/min; more than 3 deg/min without the gate (seed 0: 8.0 and 12.5).  Since ``tuned_gains`` gives the coupled
    observer the yaw-rate bias state with biases (issue 26), the state itself absorbs that drift there (seed 0
    without the gate: 0.3 deg/min off); the channel is shown for it without the state."""
    slope, true, est = _level_static_yaw(0, tuned=observer, observer=observer)
    assert abs(est) < 0.02, (est, slope, true)
    assert abs(slope - true) < 2.0, (slope, true, est)
    off = dict(yaw_rate_bias_state=False) if observer == "coupled" else {}
    slope, true, est = _level_static_yaw(0, tuned=observer, observer=observer, gate=False, **off)
    assert abs(slope - true) > 3.0, (slope, true, est)  # the failure this guards against


# ------------------------------------------------------------------------------------------- outliers


@functools.lru_cache(maxsize=None)
def _outlier_case(outliers: bool, gating: bool):
    kw = dict(bearing_noise=0.005, normal_noise=0.005)
    if outliers:
        kw.update(outlier_rate=0.05, flip_rate=0.03)
    d = _scenario(duration=30.0, **kw).simulate(4)
    p = ObserverParams.cascade(gating=gating, normal_noise=0.005, p0_xi=0.01, p0_v=0.01)
    h = _run(d, p, d.R[0], d.xi[0], d.v[0])  # started at the truth: outliers hit a converged filter
    att, pos = _errors(h, d, 10)
    last = h.t >= 25.0
    return d, float(att[last].mean()), float(pos[last].mean()), h.final


def _report_outliers():
    _, att0, pos0, _ = _outlier_case(False, False)
    d, att_g, pos_g, fg = _outlier_case(True, True)
    _, att_u, pos_u, _ = _outlier_case(True, False)
    g = fg.gate
    print(
        f"\n[biases/outliers outliers 5% random + 3% flipped, mean 25-30 s, paper gains D=50] clean: att {att0:.3f} deg "
        f"pos {pos0:.3f} m; gated: att {att_g:.3f} deg pos {pos_g:.3f} m; ungated: att {att_u:.3f} deg "
        f"pos {pos_u:.3f} m; {len(d.outliers)} injected of {len(d.t_vis)}; gate counts bearing "
        f"{g[G_BEARING_OUTLIER]} normal {g[G_NORMAL_OUTLIER]} flipped {g[G_NORMAL_FLIPPED]}"
    )
    return att0, pos0, att_g, pos_g, att_u, pos_u


def test_outliers_without_gating_much_worse():
    att0, pos0, att_g, pos_g, att_u, pos_u = _report_outliers()
    # measured: clean 0.087 deg 0.046 m; ungated 5.39 deg 6.22 m
    assert att0 < 0.2 and pos0 < 0.1
    assert att_u > 10 * att0 and pos_u > 10 * pos0
    assert att_g <= max(1.5 * att0, 0.05)  # the normal gate works: gated attitude 0.097 deg


def test_outliers_gated_within_1_5x_of_clean_position():
    att0, pos0, att_g, pos_g, att_u, pos_u = _report_outliers()
    assert pos_g <= max(1.5 * pos0, 0.02)


def test_flipped_normals_counted_as_flipped():
    d = _scenario(duration=20.0, bearing_noise=0.005, normal_noise=0.005, flip_rate=0.05).simulate(4)
    p = ObserverParams.cascade(gating=True, normal_noise=0.005, p0_xi=0.01, p0_v=0.01)
    h = _run(d, p, d.R[0], d.xi[0], d.v[0])
    att, pos = _errors(h, d, 10)
    g = h.final.gate
    print(
        f"\n[biases/outliers flipped normals 5%] injected {len(d.outliers)}, counted flipped {g[G_NORMAL_FLIPPED]}, "
        f"normal outliers {g[G_NORMAL_OUTLIER]}, bearing outliers {g[G_BEARING_OUTLIER]}; "
        f"final att {att[-1]:.3f} deg pos {pos[-1]:.3f} m"
    )
    assert g[G_NORMAL_FLIPPED] >= 0.9 * len(d.outliers)
    assert g[G_NORMAL_OUTLIER] <= 0.01 * len(d.t_vis) and g[G_BEARING_OUTLIER] <= 0.01 * len(d.t_vis)
    assert att[-1] < 0.3 and pos[-1] < 0.05


def test_gate_counts_in_streaming_status():
    d = _scenario(duration=8.0, bearing_noise=0.005, normal_noise=0.005, outlier_rate=0.05, flip_rate=0.03).simulate(5)
    obs = CascadeObserver(d.R[0], d.xi[0], d.v[0], gating=True, normal_noise=0.005, p0_xi=0.01, p0_v=0.01)
    replay(obs, d.t, d.omega_B, d.a_B, d.t, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal, record=False)
    st, g = obs.status, obs.state.gate
    assert st.rejected["bearing_outlier"] == g[G_BEARING_OUTLIER]
    assert st.rejected["normal_outlier"] == g[G_NORMAL_OUTLIER] > 0
    assert st.rejected["normal_flipped"] == g[G_NORMAL_FLIPPED] > 0
    assert st.rejected["stale"] == st.rejected["future"] == 0


def test_gating_reacquires_after_large_position_error():
    d = _scenario(duration=30.0, bearing_noise=0.005, normal_noise=0.005).simulate(6)
    p = ObserverParams.cascade(gating=True, normal_noise=0.005, gate_reacquire=20)
    h = _run(d, p, d.R[0], d.xi[0] + np.array([6.0, -5.0, 4.0]), d.v[0] + np.array([1.0, 1.0, 0.0]))
    att, pos = _errors(h, d, 10)
    g = h.final.gate
    print(
        f"\n[biases/outliers re-acquisition, 8.8 m initial error, gate_reacquire=20] bearing rejections "
        f"{g[G_BEARING_OUTLIER]} of {len(d.t_vis)}; pos error 0 s {pos[0]:.2f} m, 10 s {pos[h.t <= 10][-1]:.3f} m, "
        f"30 s {pos[-1]:.3f} m"
    )
    assert g[G_BEARING_OUTLIER] < 0.2 * len(d.t_vis)  # does not reject everything forever
    assert pos[-1] < 0.1


# --------------------------------------------------------------------------------------------- real data


def _repoimu():
    raw = np.genfromtxt(DATA, delimiter=";", skip_header=2)
    t, q, acc, gyr = raw[:, 0], raw[:, 1:5], raw[:, 5:8], raw[:, 8:11]
    w, x, y, z = q.T
    Q = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    return t, Q, acc, gyr


def test_repoimu_real_data_inclination_rmse():
    t, Q, acc, gyr = _repoimu()
    assert len(t) == 8993
    # Vicon's z axis points up and Q maps body to Vicon vectors: the static accelerometer reads +g Q^T e_up,
    # so the body-frame DOWN vector is -a/|a| (checked: mean angle to Q^T e_up 1.68 deg)
    eta_meas = -acc / np.linalg.norm(acc, axis=1, keepdims=True)
    down_true = -Q[:, 2, :]  # Q^T (0, 0, -1)
    assert np.degrees(np.arccos(np.clip(np.sum(eta_meas * down_true, 1), -1, 1))).mean() < 3.0
    F = np.diag([1.0, -1.0, -1.0])  # target frame = Vicon frame with z down: R = F Q, R^T e3 = Q^T (0,0,-1)
    zero, aT = np.zeros(3), np.array([0.0, 0.0, -9.81])
    res = {}
    for k_R in (2.5, 0.25):
        for eb in (False, True):
            obs = CascadeObserver(F @ Q[0], zero, zero, k_R=k_R, estimate_bias=eb)
            down = np.empty((len(t), 3))
            for k in range(len(t)):
                obs.add_imu(t[k], gyr[k], acc[k], zero, aT)
                obs.add_vision(t[k], None, eta_meas[k])
                down[k] = obs.state.R[2, :]  # R_hat^T e3
            e = np.degrees(np.arccos(np.clip(np.sum(down * down_true, 1), -1.0, 1.0)))
            res[(k_R, eb)] = (float(np.sqrt(np.mean(e**2))), float(e.max()))
    print(
        "\n[biases/outliers RepoIMU inclination RMSE / max vs Vicon] "
        + "; ".join(f"k_R={k} bias={'on' if eb else 'off'}: {r:.2f} / {m:.2f} deg" for (k, eb), (r, m) in res.items())
        + " (ahrs Mahony k_P=0.5: 1.67 deg)"
    )
    # bounds: measured value + 0.3 deg (the figures are deterministic on this file; the margin absorbs
    # round-off and small discretisation changes, and keeps the k_R=0.25 filter at the Mahony reference level)
    MEASURED = {(2.5, False): 1.54, (2.5, True): 1.51, (0.25, False): 1.84, (0.25, True): 1.70}
    for key, (rmse, _) in res.items():
        assert rmse < MEASURED[key] + 0.3, (key, rmse)
    assert all(np.isfinite(m) and m < 10.0 for _, m in res.values())


# --------------------------------------------------------------------------------- excitation margins


@pytest.mark.parametrize("name, excited", [("paper-cascade", True), ("level-static", False)])
def test_excitation_margin_pe_eta_in_status(name, excited):
    d = _scenario(name, duration=8.0).simulate(0)
    obs = CascadeObserver(d.R[0], d.xi[0], d.v[0], excitation_window=5.0)
    replay(obs, d.t, d.omega_B, d.a_B, d.t, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal, record=False)
    ex = obs.status.excitation
    print(
        f"\n[biases/outliers excitation {name}, window 5 s at t={ex.t:.2f}] pe_eta {ex.pe_eta:.3e} "
        f"(ok {ex.pe_eta_ok}), pe_pv {ex.pe_pv:.3e}, coverage {ex.coverage:.2f}"
    )
    assert ex.covered
    if excited:
        assert ex.pe_eta > 0.05 and ex.pe_eta_ok
    else:
        assert abs(ex.pe_eta) < 1e-6 and not ex.pe_eta_ok


# ---------------------------------------------------------------------------------------- NEES


def test_nees_consistent_kalman_bucy_reading():
    """(xi, v) NEES over N independent seeded runs inside the two-sided 99% chi-square band.

    Exact attitude (zero gyro and normal noise, started at the truth), accelerometer white noise of density
    sigma_a on both IMUs, bearing noise sigma_y; observer with bearing_noise = sigma_y, S = diag(~0, 2 sigma_a^2),
    gamma_rule off, P0 = the covariance the initial errors are drawn from.  Each run has its own simulation
    (IMU noise is shared inside a run_offline batch, so batch members would be correlated).
    """
    N, sig_a, sig_y, p0_xi, p0_v = 30, 0.02, 0.005, 0.25, 0.04
    imu = ImuNoise(accel_density=sig_a)
    sc = _scenario(duration=12.0, imu_rate=100.0, vision_rate=25.0, uav_imu=imu, target_imu=imu, bearing_noise=sig_y)
    p = ObserverParams.cascade(
        bearing_noise=sig_y, gamma_rule=False, s_v=2 * sig_a**2, s_xi=1e-10, p0_xi=p0_xi, p0_v=p0_v
    )
    t_eval = (4.0, 8.0, 10.0, 11.0, 12.0)
    nees = np.zeros((N, len(t_eval)))
    rng = np.random.default_rng(123)
    for r in range(N):
        d = sc.simulate(1000 + r)
        xi0 = d.xi[0] + rng.normal(scale=math.sqrt(p0_xi), size=3)
        v0 = d.v[0] + rng.normal(scale=math.sqrt(p0_v), size=3)
        got = {}

        def cb(k, s, got=got):
            if s.t in t_eval:
                got[s.t] = s

        run_offline(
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
            xi0=xi0,
            v0=v0,
            record_every=10_000,
            callback=cb,
        )
        for j, te in enumerate(t_eval):
            s = got[te]
            i = np.searchsorted(d.t, te)
            e = np.concatenate([d.xi[i] - s.xi, d.v[i] - s.v])
            nees[r, j] = e @ np.linalg.solve(s.P[:6, :6], e)
    avg = nees.mean(axis=0)
    lo, hi = chi2.ppf([0.005, 0.995], 6 * N) / N
    print(
        f"\n[biases/outliers NEES, N={N}, 6 dof] band [{lo:.2f}, {hi:.2f}]; average NEES at t={t_eval}: "
        f"{np.round(avg, 2).tolist()}"
    )
    late = [j for j, te in enumerate(t_eval) if te >= 10.0]
    assert np.all((avg[late] > lo) & (avg[late] < hi)), avg
