"""The paper's properties of the cascade (§4.1-4.3, Theorem 1) and coupled (§4.4) observers on noise-free data.

Scenarios follow §5: the UAV circles at 0.5 rad/s with its yaw along the velocity; the cascade target rolls
with omega_T = (-1.5 sin t, 0, 0) (normal persistently exciting, eq. PE eta); the coupled target drives on a
circle with omega_T = (0, 0, -0.8) (normal constant: only the coupled observer recovers the yaw).
Initial errors as in §5 (attitude 30-140 deg, xi0 around (-4.5, -5, 6), v0 around (2, -1.5, 0.5)).

Expensive simulations are cached per process (``lru_cache``) and batch runs cover several initial conditions
at the cost of one.  Every numeric bound below states what was measured and why the bound is what it is.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from relnav import CascadeObserver, CoupledObserver, FusionStatus
from relnav.lie import E3, angle, exp_so3, hat, proj, rotation_between
from relnav.observers.core import normal_flow
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams
from relnav.sim.sensors import SensorConfig, relative_truth, simulate
from relnav.sim.trajectory import BodyMotion, Signal

UAV = BodyMotion(p0=(0, 0, -5), circle_radius=4, circle_rate=0.5, yaw_follows_velocity=True)
TARGET_ROLL = BodyMotion(roll=Signal(amp=(1.5,), freq=(1.0,), phase=(np.pi / 2,)))
TARGET_YAW = BodyMotion(circle_radius=5, circle_rate=-0.8, yaw_follows_velocity=True)
TARGET_STATIC = BodyMotion()
TARGETS = {"roll": TARGET_ROLL, "yaw": TARGET_YAW, "static": TARGET_STATIC}

XI0 = np.array([-4.5, -5.0, 6.0])
V0 = np.array([2.0, -1.5, 0.5])
DEG = np.pi / 180


@functools.lru_cache(maxsize=None)
def sim(
    target: str,
    duration: float,
    vision_rate: float,
    imu_rate: float = 200.0,
    p_BC: tuple[float, float, float] = (0.0, 0.0, 0.0),
):
    return simulate(
        UAV, TARGETS[target], duration, SensorConfig(imu_rate=imu_rate, vision_rate=vision_rate, p_BC=p_BC), seed=0
    )


def initial_errors(angles_deg, seed):
    """Attitude errors R_tilde(0) with the given angles about seeded random axes; xi0, v0 per §5."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(len(angles_deg), 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    Rerr = exp_so3(u * (np.asarray(angles_deg, float) * DEG)[:, None])
    xi0 = XI0 + rng.normal(scale=3.0, size=(len(angles_deg), 3))
    v0 = V0 + rng.normal(scale=1.0, size=(len(angles_deg), 3))
    xi0[0], v0[0] = XI0, V0
    return Rerr, xi0, v0


def run(params, d, Rerr, xi0, v0, batch=None, keep=False, **kw):
    """run_offline from R0 = Rerr R(0); with ``keep`` also return the full state at every event."""
    states = []
    cb = (lambda k, s: states.append((s.t, s.R, s.P))) if keep else None
    R0 = Rerr @ d.R[0]
    h = run_offline(
        params,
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
        batch_shape=() if batch is None else (batch,),
        callback=cb,
        **kw,
    )
    return h, states


def errors(h, d, stride=1):
    """Attitude angle of R_hat R^T [deg], position [m] and velocity [m/s] errors at the recorded times."""
    R, xi, v = d.R[::stride], d.xi[::stride], d.v[::stride]
    extra = h.R.ndim - R.ndim
    Rb = R.reshape(R.shape[:1] + (1,) * extra + (3, 3))
    ea = angle(h.R @ np.swapaxes(Rb, -1, -2)) / DEG
    ex = np.linalg.norm(h.xi - xi.reshape(xi.shape[:1] + (1,) * extra + (3,)), axis=-1)
    ev = np.linalg.norm(h.v - v.reshape(v.shape[:1] + (1,) * extra + (3,)), axis=-1)
    return ea, ex, ev


# 60 s runs of §5 (IMU and vision at 200 Hz), cached: used by several tests below.
CASCADE_ANGLES = [70.0, 30.0, 100.0, 140.0, 170.0]
COUPLED_ANGLES = [70.0, 30.0, 100.0]


@functools.lru_cache(maxsize=None)
def cascade_60s():
    d = sim("roll", 60.0, 200.0)
    Rerr, xi0, v0 = initial_errors(CASCADE_ANGLES, seed=1)
    h, states = run(ObserverParams.cascade(), d, Rerr, xi0, v0, batch=len(Rerr), keep=True)
    return d, h, states


@functools.lru_cache(maxsize=None)
def coupled_60s():
    d = sim("yaw", 60.0, 200.0)
    Rerr, xi0, v0 = initial_errors(COUPLED_ANGLES, seed=2)
    # last member: a pure 30 deg yaw error about the platform normal (unobservable for the cascade)
    Rerr = np.concatenate([Rerr, exp_so3(30 * DEG * E3)[None]])
    xi0 = np.concatenate([xi0, XI0[None]])
    v0 = np.concatenate([v0, V0[None]])
    h, states = run(ObserverParams.coupled_default(), d, Rerr, xi0, v0, batch=len(Rerr), keep=True)
    return d, h, states


# ------------------------------------------------------------------------------------------ Lemma 1


def test_lemma1_trace_error_non_increasing_and_vanishing():
    """V = tr(I - R_hat R^T) at every vision fusion (200 Hz, one IMU step between fusions).

    Between fusions the observer's rotation is the exact flow of its *sampled* rates; the truth is the exact
    flow of the continuous rates.  With omega_B constant and omega_T along the fixed x axis the only
    difference is the trapezoid error of the roll angle, delta <= h^3/12 max|omega_T''| = 1.6e-8 rad per
    step; it changes V = tr(I - R~) by at most 2 sin(theta) delta + delta^2 <= 2 sqrt(V) delta + delta^2.
    The normal correction (exact flow of the innovation) never increases V.  So the allowed increase per
    step is 2 sqrt(V) delta + delta^2 + 1e-14 (rounding of a trace of 3).  Measured largest increase:
    2.2e-15 (the correction's decrease dominates).  Final V: measured 2.3e-13..1.5e-10 (the largest for the
    170 deg start, which leaves the unstable equilibrium set slowly); bound 1e-9.  V(40 s)/V(0): measured
    8e-10..3.1e-7; bound 1e-6.
    """
    d, h, states = cascade_60s()
    R_true = d.R
    t_index = {t: k for k, t in enumerate(d.t)}
    V = np.array([3.0 - np.trace(R @ R_true[t_index[t]].T[None], axis1=-2, axis2=-1) for t, R, _ in states])
    assert len(V) == len(d.t_vis)
    hstep = 1.0 / 200.0
    delta = hstep**3 / 12.0 * 1.5
    allowed = 2.0 * np.sqrt(np.maximum(V[:-1], 0.0)) * delta + delta**2 + 1e-14
    inc = np.diff(V, axis=0)
    assert np.all(inc <= allowed), (inc.max(), np.unravel_index(np.argmax(inc - allowed), inc.shape))
    # from 30..170 deg initial errors (V0 up to ~4) to ~0
    assert V[0].max() > 3.9
    assert np.all(V[-1] < 1e-9), V[-1]
    # not only the end: V drops by 1e6 within 40 s for every member
    k40 = int(np.searchsorted(d.t, 40.0))
    assert np.all(V[k40] < 1e-6 * V[0]), V[k40] / V[0]


def _random_rotation(rng):
    w = rng.normal(size=3)
    return exp_so3(w / np.linalg.norm(w) * rng.uniform(0, np.pi))


def test_normal_flow_never_increases_trace_error():
    """A single normal correction with the exact eta = R^T e3 never increases tr(I - R_hat R^T) and moves
    R_hat eta towards e3 by exactly tan(theta1/2) = tan(theta0/2) exp(-2 k_R dt) (eq. sigma_R's flow)."""
    rng = np.random.default_rng(7)
    n = 2000
    R = np.stack([_random_rotation(rng) for _ in range(n)])
    Rh = np.stack([_random_rotation(rng) for _ in range(n)])
    k_R = rng.uniform(0.1, 10.0, size=n)
    dt = np.exp(rng.uniform(np.log(1e-4), np.log(1.0), size=n))
    eta = R[:, 2, :]  # R^T e3 = third row of R
    worst = -np.inf
    for i in range(n):
        R1, nerr = normal_flow(Rh[i], eta[i], k_R[i], dt[i])
        V0 = 3.0 - np.trace(Rh[i] @ R[i].T)
        V1 = 3.0 - np.trace(R1 @ R[i].T)
        worst = max(worst, V1 - V0)
        assert V1 <= V0 + 1e-13, (i, V0, V1)
        r0, r1 = Rh[i] @ eta[i], R1 @ eta[i]
        th0 = np.arctan2(np.linalg.norm(np.cross(r0, E3)), r0[2])  # well conditioned near 0 (arccos is not)
        th1 = np.arctan2(np.linalg.norm(np.cross(r1, E3)), r1[2])
        assert abs(np.tan(th1 / 2) - np.tan(th0 / 2) * np.exp(-2 * k_R[i] * dt[i])) < 1e-9 * (1 + np.tan(th0 / 2))
        assert abs(nerr - (1 - np.cos(th0))) < 1e-12
        np.testing.assert_allclose(R1.T @ R1, np.eye(3), atol=1e-13)
    assert worst <= 1e-13


def test_normal_flow_batch_and_fixed_points():
    rng = np.random.default_rng(8)
    R = np.stack([_random_rotation(rng) for _ in range(6)])
    Rh = np.stack([_random_rotation(rng) for _ in range(6)])
    eta = R[:, 2, :]
    R1, nerr = normal_flow(Rh, eta, 2.5, 0.01)
    for i in range(6):
        r1, e1 = normal_flow(Rh[i], eta[i], 2.5, 0.01)
        np.testing.assert_allclose(R1[i], r1, atol=1e-15)
        assert abs(nerr[i] - e1) < 1e-15
    # already aligned: untouched; dt = 0: untouched
    Ra = rotation_between(eta[0], E3)
    np.testing.assert_allclose(normal_flow(Ra, eta[0], 2.5, 0.1)[0], Ra, atol=1e-15)
    np.testing.assert_allclose(normal_flow(Rh[0], eta[0], 2.5, 0.0)[0], Rh[0], atol=1e-15)


# ------------------------------------------------------------------------------------------ Riccati


def _P_stats(states):
    P = np.array([p for _, _, p in states])  # (K, B, n, n)
    asym = np.abs(P - np.swapaxes(P, -1, -2)).max() / np.abs(P).max()
    ev = np.linalg.eigvalsh(P)
    return asym, ev.min(), ev.max(), ev[len(ev) // 2 :].max()


def test_riccati_P_spd_and_bounded_cascade():
    """Measured along the 60 s cascade run (5 initial conditions): asymmetry 0, min eig 7.3e-3, max eig 6.2
    (transient), 0.41 over the second half.  Bounds: 1e-12, > 1e-3, < 20, < 2 (P0 = 2 I6; the bound comes
    from uniform observability under the circling bearing, Lemma 2)."""
    asym, lo, hi, hi_late = _P_stats(cascade_60s()[2])
    assert asym <= 1e-12
    assert lo > 1e-3, lo
    assert hi < 20.0, hi
    assert hi_late < 2.0, hi_late


def test_riccati_P_spd_and_bounded_coupled():
    """Measured along the 60 s coupled run: asymmetry 0, min eig 8.9e-4, max eig 17.7 (transient while the
    theta column builds up from the large initial errors), 0.95 over the second half.  Bounds: > 2e-4,
    < 50 (25 P0), < 2 (Lemma 3: uniform observability of (A_theta, C_theta))."""
    asym, lo, hi, hi_late = _P_stats(coupled_60s()[2])
    assert asym <= 1e-12
    assert lo > 2e-4, lo
    assert hi < 50.0, hi
    assert hi_late < 2.0, hi_late


def _continuous_riccati(params, target, T):
    """dP/dt = A P + P A^T - P C^T D C P + S on the continuous truth (eq. cre), S constant (gamma_rule=False).

    A = [[-w_B^x, I, 0], [0, -w_B^x, R^T (a_T x e3)], [0, 0, 0]] (the last row/column for the coupled
    observer, with the true R: the filter starts from the truth on noise-free data, so R_hat = R), C = [pi_y, 0].
    """
    n = params.n
    S = np.diag([params.s_xi] * 3 + [params.s_v] * 3 + ([params.s_theta] if params.coupled else []))
    tgt = TARGETS[target]

    def f(t, p):
        P = p.reshape(n, n)
        ku, kt = UAV.sample(np.array([t])), tgt.sample(np.array([t]))
        R, xi, _ = relative_truth(ku, kt)
        y = xi[0] / np.linalg.norm(xi[0])
        A = np.zeros((n, n))
        W = hat(ku.omega[0])
        A[0:3, 0:3] = -W
        A[0:3, 3:6] = np.eye(3)
        A[3:6, 3:6] = -W
        if params.coupled:
            A[3:6, 6] = R[0].T @ np.cross(kt.specific_force[0], E3)
        C = np.zeros((3, n))
        C[:, 0:3] = proj(y)
        return (A @ P + P @ A.T - params.D * P @ C.T @ C @ P + S).ravel()

    sol = solve_ivp(f, (0.0, T), params.P0.ravel(), method="DOP853", rtol=1e-10, atol=1e-12, dense_output=True)
    assert sol.success
    return sol


@pytest.mark.parametrize("kind", ["cascade", "coupled"])
def test_riccati_matches_continuous_equation(kind):
    """The discrete P (exact transition + Kalman update with covariance (D dt_v)^-1) against the continuous
    Riccati equation integrated to rtol 1e-10, compared at the vision times over 5 s (IMU 400 Hz).

    The Kalman update standing for the interval dt_v is a first-order splitting of -P C^T D C P, so the
    relative difference must be O(dt_v).  Measured max ||P_d - P_c||_F / ||P_c||_F:
    cascade 9.4e-3, 4.7e-3, 2.4e-3, 1.2e-3 and coupled 2.7e-2, 1.4e-2, 7.0e-3, 3.5e-3 at 50, 100, 200, 400 Hz
    (ratio 1.99 per doubling).  Bounds: every doubling divides it by 1.7..2.3, 400 Hz below 2e-3 / 5e-3.
    """
    T = 5.0
    params = (
        ObserverParams.cascade(gamma_rule=False)
        if kind == "cascade"
        else ObserverParams.coupled_default(gamma_rule=False)
    )
    target = "roll" if kind == "cascade" else "yaw"
    sol = _continuous_riccati(params, target, T)
    rel = []
    for rate in (50.0, 100.0, 200.0, 400.0):
        d = sim(target, T, rate, imu_rate=400.0)
        Ps = {}
        run_offline(
            params,
            d.t,
            d.omega_B,
            d.a_B,
            d.omega_T,
            d.a_T,
            d.t_vis,
            d.bearing,
            d.normal,
            R0=d.R[0],
            xi0=d.xi[0],
            v0=d.v[0],
            callback=lambda k, s, Ps=Ps: Ps.__setitem__(s.t, s.P),
        )
        tv = d.t_vis[1:]
        Pd = np.array([Ps[t] for t in tv])
        Pc = sol.sol(tv).T.reshape(-1, params.n, params.n)
        rel.append((np.linalg.norm(Pd - Pc, axis=(1, 2)) / np.linalg.norm(Pc, axis=(1, 2))).max())
    rel = np.array(rel)
    ratios = rel[:-1] / rel[1:]
    assert np.all((ratios > 1.7) & (ratios < 2.3)), (rel, ratios)
    assert rel[-1] < (2e-3 if kind == "cascade" else 5e-3), rel


# ------------------------------------------------------------------------------------------ convergence


def test_cascade_converges_on_rolling_platform():
    """§5 cascade, 60 s, 5 initial conditions (30-170 deg).  Required: < 0.01 deg, < 2 cm, < 1 cm/s.
    Measured worst: 7.0e-4 deg (the 170 deg start; 6e-5 deg for 30-140 deg), 0.42 mm, 0.12 mm/s.  Also a
    tighter noise-free bound (what is left is the O(h^2) IMU hold, see test_integration, plus the slow escape
    of the 170 deg start): < 3e-3 deg, 3 mm, 1 mm/s."""
    d, h, _ = cascade_60s()
    f = h.final
    ea = angle(f.R @ d.R[-1].T) / DEG
    ex = np.linalg.norm(f.xi - d.xi[-1], axis=-1)
    ev = np.linalg.norm(f.v - d.v[-1], axis=-1)
    assert np.all(ea < 0.01) and np.all(ex < 0.02) and np.all(ev < 0.01), (ea, ex, ev)
    assert np.all(ea < 3e-3) and np.all(ex < 3e-3) and np.all(ev < 1e-3), (ea, ex, ev)
    # started far: the initial errors really were §5-like
    assert np.rad2deg(angle(h.R[0] @ d.R[0].T)).max() > 150
    assert np.linalg.norm(h.xi[0] - d.xi[0], axis=-1).min() > 5.0


def test_coupled_converges_on_yawing_platform_and_recovers_yaw():
    """§5 coupled, 60 s, 4 initial conditions incl. a pure 30 deg yaw error.  Required: < 0.2 deg, < 5 cm,
    < 2 cm/s.  Measured worst: 1.3e-8 deg, 5.6e-9 m, 7.0e-9 m/s.  Discretisation-level bound (IMU hold exact for
    this trajectory): < 1e-5 deg, 1e-5 m, 1e-5 m/s."""
    d, h, _ = coupled_60s()
    f = h.final
    ea = angle(f.R @ d.R[-1].T) / DEG
    ex = np.linalg.norm(f.xi - d.xi[-1], axis=-1)
    ev = np.linalg.norm(f.v - d.v[-1], axis=-1)
    assert np.all(ea < 0.2) and np.all(ex < 0.05) and np.all(ev < 0.02), (ea, ex, ev)
    assert np.all(ea < 1e-5) and np.all(ex < 1e-5) and np.all(ev < 1e-5), (ea, ex, ev)
    # the yaw-only member: the normal is right from the start, the yaw is fixed by the Riccati theta state
    assert angle(h.R[0, -1] @ d.R[0].T) / DEG == pytest.approx(30.0, abs=1e-9)
    assert ea[-1] < 1e-5


def test_cascade_yaw_unobservable_without_excitation():
    """Level, non-rotating, static target (BodyMotion()): eta_I is constant, (PE eta) fails, the yaw about the
    platform normal is invisible to the attitude observer.  Starting from a 30 deg yaw error (alone and combined
    with a 20 deg tilt), after 60 s the normal error 1 - e3^T R_hat eta is ~0 (measured <= 3.3e-16, bound 1e-9)
    but the yaw of R_tilde stays at 30 deg (measured 30.000; bound: within 3 deg).  Because a_T = -g e3 is along
    the normal, the residual R_hat^T (I - R_tilde) a_T vanishes and position still converges (measured 3e-7 m;
    bound 1 cm)."""
    d = sim("static", 60.0, 50.0)
    y30 = exp_so3(30 * DEG * E3)
    tilt = exp_so3(20 * DEG * np.array([1.0, 0.0, 0.0]))
    Rerr = np.stack([y30, y30 @ tilt, tilt @ y30])
    h, _ = run(ObserverParams.cascade(), d, Rerr, XI0, V0, batch=3, record_every=200)
    f = h.final
    Rt = f.R @ d.R[-1].T
    nerr = 1.0 - (f.R @ d.normal[-1])[:, 2]
    yaw = np.arctan2(Rt[:, 1, 0], Rt[:, 0, 0]) / DEG
    assert np.all(np.abs(nerr) < 1e-9), nerr
    np.testing.assert_allclose(Rt[:, :, 2], np.broadcast_to(E3, (3, 3)), atol=1e-6)  # R_tilde e3 = e3
    assert np.all(np.abs(yaw - 30.0) < 3.0), yaw
    assert np.all(np.abs(angle(Rt) / DEG - 30.0) < 3.0)
    assert np.all(np.linalg.norm(f.xi - d.xi[-1], axis=-1) < 0.01)
    # (the coupled observer's recovery of a 30 deg yaw error on the yawing, accelerating platform is checked in
    # test_coupled_converges_on_yawing_platform_and_recovers_yaw)


# ------------------------------------------------------------------------------------------ vision rate


def _milestones(h, d, att_deg=1.0, pos_m=0.1):
    ea, ex, _ = errors(h, d)
    t = d.t
    t_att = t[np.argmax(ea < att_deg)]
    t_pos = t[np.argmax(ex < pos_m)]
    t_att_last = t[np.nonzero(ea >= att_deg)[0][-1] + 1]
    w = (t >= t_att_last + 1.0) & (t <= t_att_last + 6.0)
    rate = np.polyfit(t[w], np.log(ea[w]), 1)[0]
    return t_att, t_pos, t_att_last, rate


@pytest.mark.parametrize("kind", ["cascade", "coupled"])
def test_convergence_speed_independent_of_vision_rate(kind):
    """Same trajectory and initial error (70 deg, xi0, v0 of §5), vision at 10, 30 (off the IMU grid), 200 Hz.

    Measured (cascade): first time attitude < 1 deg 13.80 / 14.04 / 14.09 s, position < 10 cm 17.50 / 17.54 /
    17.53 s, fitted decay rate of log attitude error over 5 s after the last 1-deg crossing -0.224 / -0.219 /
    -0.219 1/s.  Coupled: 3.90 / 3.94 / 3.95 s, 10.90 / 10.97 / 11.01 s, last crossing 13.50 / 13.50 / 13.53 s,
    rate -0.118 / -0.126 / -0.127 1/s.  Bounds: times within 10% of the 200 Hz values (spread measured <= 2%:
    the gains keep their continuous-time meaning); rates within 10% for the cascade (measured 2.5%) and 15%
    for the coupled (measured 7.1% at 10 Hz, where the O(dt_v) splitting of the 7-state Riccati shows).
    """
    target, params, T = (
        ("roll", ObserverParams.cascade(), 30.0)
        if kind == "cascade"
        else ("yaw", ObserverParams.coupled_default(), 25.0)
    )
    w = 70 * DEG * np.array([1.0, -1.0, 0.5]) / 1.5
    res = {}
    for rate in (10.0, 30.0, 200.0, 1000.0):  # 1 kHz vision lies between the 200 Hz IMU samples
        d = sim(target, T, rate)
        h, _ = run(params, d, exp_so3(w), XI0, V0)
        res[rate] = _milestones(h, d)
    ref = np.array(res[200.0])
    rate_tol = 0.10 if kind == "cascade" else 0.15
    for rate in (10.0, 30.0, 1000.0):
        got = np.array(res[rate])
        rel = np.abs(got / ref - 1.0)
        assert np.all(rel[:3] < 0.10), (rate, got, ref)
        assert rel[3] < rate_tol, (rate, got, ref)
    assert ref[3] < -0.05  # it really converges exponentially


# ------------------------------------------------------------------------------------------ streaming


def _feed(obs, d, delays=None, record=None):
    """Feed IMU sample by sample; each vision sample once the IMU has reached its arrival time
    (t_vis + delay); anything still pending after the last IMU sample is fed at the end."""
    M = len(d.t_vis)
    arrival = d.t_vis + (0.0 if delays is None else delays)
    order = np.argsort(arrival, kind="stable")
    q = 0
    statuses = []
    for k, t in enumerate(d.t):
        obs.add_imu(t, d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
        while q < M and arrival[order[q]] <= t + 1e-12:
            i = order[q]
            statuses.append(obs.add_vision(d.t_vis[i], d.bearing[i], d.normal[i]))
            q += 1
        if record is not None:
            record.append((obs.R, obs.xi, obs.v, obs.P))
    while q < M:
        i = order[q]
        statuses.append(obs.add_vision(d.t_vis[i], d.bearing[i], d.normal[i]))
        q += 1
    return statuses


KINDS = {
    "cascade": (CascadeObserver, "roll", ObserverParams.cascade),
    "coupled": (CoupledObserver, "yaw", ObserverParams.coupled_default),
}


@pytest.mark.parametrize("kind", ["cascade", "coupled"])
def test_streaming_matches_offline(kind):
    """Sample-by-sample streaming == run_offline at every IMU time (vision at 30 Hz, off the IMU grid, so the
    IMU interpolation at vision times is exercised).  Measured max difference 5e-14; bound 1e-10."""
    cls, target, pf = KINDS[kind]
    d = sim(target, 3.0, 30.0)
    R0 = exp_so3([0.5, -0.4, 0.7]) @ d.R[0]
    h = run_offline(pf(), d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal, R0=R0, xi0=XI0, v0=V0)
    obs = cls(R0=R0, xi0=XI0, v0=V0)
    rec = []
    statuses = _feed(obs, d, record=rec)
    assert set(statuses) == {FusionStatus.FUSED}
    R = np.array([r[0] for r in rec])
    xi = np.array([r[1] for r in rec])
    v = np.array([r[2] for r in rec])
    np.testing.assert_allclose(R, h.R, atol=1e-10, rtol=0)
    np.testing.assert_allclose(xi, h.xi, atol=1e-10, rtol=0)
    np.testing.assert_allclose(v, h.v, atol=1e-10, rtol=0)
    np.testing.assert_allclose(np.array([np.diag(r[3]) for r in rec]), h.P_diag, atol=1e-10, rtol=0)
    f = h.final
    assert obs.t == f.t == d.t[-1]
    for a, b in [(obs.R, f.R), (obs.xi, f.xi), (obs.v, f.v), (obs.P, f.P)]:
        np.testing.assert_allclose(a, b, atol=1e-10, rtol=0)
    assert obs.status.n_fused_bearing == obs.status.n_fused_normal == len(d.t_vis)


@pytest.mark.parametrize("kind", ["cascade", "coupled"])
@pytest.mark.parametrize("delay", ["fixed_0.1", "random_0_0.3"])
def test_delayed_vision_equals_in_order(kind, delay):
    """Vision delayed by 0.1 s, or by seeded uniform 0-0.3 s (so samples also arrive out of order), within the
    default max_delay of 0.5 s: once everything is in, the estimate equals in-order feeding.
    Measured: identical to the bit (difference 0.0); bound 1e-9."""
    cls, target, _ = KINDS[kind]
    d = sim(target, 3.0, 30.0)
    R0 = exp_so3([0.5, -0.4, 0.7]) @ d.R[0]
    ref = cls(R0=R0, xi0=XI0, v0=V0)
    _feed(ref, d)
    M = len(d.t_vis)
    delays = np.full(M, 0.1) if delay == "fixed_0.1" else np.random.default_rng(5).uniform(0.0, 0.3, M)
    if delay != "fixed_0.1":
        assert np.any(np.diff(np.argsort(d.t_vis + delays)) < 0)  # really out of order
    obs = cls(R0=R0, xi0=XI0, v0=V0)
    statuses = _feed(obs, d, delays)
    assert statuses.count(FusionStatus.FUSED) == M, {s: statuses.count(s) for s in set(statuses)}
    assert obs.t == ref.t
    for a, b in [(obs.R, ref.R), (obs.xi, ref.xi), (obs.v, ref.v), (obs.P, ref.P)]:
        np.testing.assert_allclose(a, b, atol=1e-9, rtol=0)
    s, r = obs.status, ref.status
    assert (s.n_fused_bearing, s.n_fused_normal) == (r.n_fused_bearing, r.n_fused_normal) == (M, M)
    assert sum(s.rejected.values()) == 0


# ------------------------------------------------------------------------------------------ initialisation


def test_streaming_initialisation_from_measurements():
    """Without R0/xi0/v0: before any vision only propagation from (I, 0, 0); the first normal sets
    R_hat = rotation_between(eta, e3) (so R_hat eta = e3, zero yaw), the first bearing xi_hat = 5 m * y."""
    d = sim("roll", 1.0, 200.0)
    k_half = int(np.searchsorted(d.t, 0.5))
    obs = CascadeObserver(valid_position_sigma=10.0, valid_tilt_sigma_deg=90.0)  # initialisation, not sigma
    for k in range(k_half + 1):
        obs.add_imu(d.t[k], d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
    # pure propagation from the default initial state
    hp = run_offline(
        ObserverParams.cascade(),
        d.t[: k_half + 1],
        d.omega_B[: k_half + 1],
        d.a_B[: k_half + 1],
        d.omega_T[: k_half + 1],
        d.a_T[: k_half + 1],
        None,
        R0=np.eye(3),
        xi0=np.zeros(3),
        v0=np.zeros(3),
    )
    for a, b in [(obs.R, hp.final.R), (obs.xi, hp.final.xi), (obs.v, hp.final.v), (obs.P, hp.final.P)]:
        np.testing.assert_allclose(a, b, atol=1e-12, rtol=0)
    st = obs.status
    assert not st.valid and st.n_fused_bearing == 0 and st.n_fused_normal == 0
    assert not obs.state.R_init and not obs.state.xi_init
    # first vision sample at t = 0.5
    j = int(np.searchsorted(d.t_vis, d.t[k_half]))
    assert d.t_vis[j] == d.t[k_half]
    y, eta = d.bearing[j], d.normal[j]
    v_before = obs.v
    assert obs.add_vision(d.t_vis[j], bearing=y, normal=eta) == FusionStatus.FUSED
    np.testing.assert_allclose(obs.R @ eta, E3, atol=1e-12)
    np.testing.assert_allclose(obs.R, rotation_between(eta, E3), atol=1e-12)
    np.testing.assert_allclose(obs.xi, 5.0 * y, atol=1e-12)
    np.testing.assert_allclose(obs.v, v_before, atol=1e-12)  # the bearing innovation is zero along y
    assert obs.status.valid


def test_streaming_initialisation_normal_and_bearing_separately_with_lever_arm():
    d = sim("roll", 1.0, 200.0)
    obs = CascadeObserver(init_range=7.0, p_BC=(0.1, 0.0, 0.05), valid_position_sigma=10.0, valid_tilt_sigma_deg=90.0)
    for k in range(2):
        obs.add_imu(d.t[k], d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
    eta = d.normal[1]
    assert obs.add_vision(d.t_vis[1], normal=eta) == FusionStatus.FUSED
    assert obs.state.R_init and not obs.state.xi_init and not obs.status.valid
    np.testing.assert_allclose(obs.R @ eta, E3, atol=1e-12)
    obs.add_imu(d.t[2], d.omega_B[2], d.a_B[2], d.omega_T[2], d.a_T[2])
    y = d.bearing[2]
    assert obs.add_vision(d.t_vis[2], bearing=y) == FusionStatus.FUSED
    np.testing.assert_allclose(obs.xi, 7.0 * y - np.array([0.1, 0.0, 0.05]), atol=1e-12)
    assert obs.state.xi_init and obs.status.valid


def test_offline_initialisation_from_measurements_batch():
    d = sim("roll", 1.0, 200.0)
    h = run_offline(
        ObserverParams.cascade(),
        d.t,
        d.omega_B,
        d.a_B,
        d.omega_T,
        d.a_T,
        d.t_vis,
        d.bearing,
        d.normal,
        batch_shape=(2,),
    )
    # vision at t = 0 is fused at the first record
    for b in range(2):
        np.testing.assert_allclose(h.R[0, b] @ d.normal[0], E3, atol=1e-12)
        np.testing.assert_allclose(h.xi[0, b], 5.0 * d.bearing[0], atol=1e-12)
    np.testing.assert_array_equal(h.v[0], np.zeros((2, 3)))


# ------------------------------------------------------------------------------------------ lever arm


@functools.lru_cache(maxsize=None)
def _lever_run(sim_pbc, obs_pbc):
    d = sim("roll", 40.0, 50.0, p_BC=sim_pbc)
    h, _ = run(ObserverParams.cascade(p_BC=obs_pbc), d, exp_so3([0.5, -0.5, 0.6]), XI0, V0, record_every=20)
    return d, h


def test_lever_arm_compensated_and_uncompensated():
    """Camera at p_BC = (0.1, 0, 0.05) m in the body frame, 40 s at 50 Hz vision.

    Compensated (observer p_BC = truth): measured final position error 0.8 mm (0.8 mm without any offset);
    bound < 2 cm and < 3x the no-offset error + 0.1 mm.  Uncompensated (observer p_BC = 0): the error stays
    biased, measured 0.24-0.25 m over the last 10 s; bound: > |p_BC|/2 = 5.6 cm all the time after 30 s.
    It is of the order of the offset but not equal to it: the camera-centre position the observer then tracks
    obeys xi_dot = -w_B x xi + v + w_B x p_BC, an unmodelled 5 cm/s input here; bound: < 5 |p_BC|.
    """
    pbc = (0.1, 0.0, 0.05)
    d0, h0 = _lever_run((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    d1, h1 = _lever_run(pbc, pbc)
    d2, h2 = _lever_run(pbc, (0.0, 0.0, 0.0))
    _, ex0, _ = errors(h0, d0, 20)
    ea1, ex1, ev1 = errors(h1, d1, 20)
    ea2, ex2, _ = errors(h2, d2, 20)
    assert ex1[-1] < 0.02 and ev1[-1] < 0.01 and ea1[-1] < 0.01
    assert ex1[-1] < 3 * ex0[-1] + 1e-4, (ex1[-1], ex0[-1])
    late = h2.t >= 30.0
    assert ex2[late].min() > 0.5 * np.linalg.norm(pbc), ex2[late].min()
    assert ex2[late].min() > 50 * ex1[-1]
    # the attitude does not depend on the bearing: identical in both runs
    np.testing.assert_allclose(ea2, ea1, atol=1e-12)
    # biased, not divergent: of the order of the offset (measured max 0.253 m = 2.3 |p_BC|)
    assert ex2[late].max() < 5 * np.linalg.norm(pbc), ex2[late].max()
