"""Tests of relnav.excitation: the paper's excitation conditions (eqs. PE eta, PE pv, secondPEcondition).

All signals are built analytically from closed-form trajectories (inertial z down, g = 9.81):
``omega = vee(Q^T Q_dot)``, ``a = Q^T (p_ddot - g e3)``, ``y = Q_B^T (p_B - p_T)/|.|``, ``R = Q_T^T Q_B``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from relnav.errors import InputError
from relnav.excitation import ExcitationMonitor, ExcitationThresholds, margins

G = 9.81
E3 = np.array([0.0, 0.0, 1.0])


def rx(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 0, 0] = 1.0
    out[..., 1, 1], out[..., 1, 2], out[..., 2, 1], out[..., 2, 2] = c, -s, s, c
    return out


def rz(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 2, 2] = 1.0
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    return out


def rot(axis: np.ndarray, angle: float) -> np.ndarray:
    u = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def scenario(
    t: np.ndarray,
    target: str,
    uav: str,
    C: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Closed-form scenario; ``C`` pre-rotates the whole trajectory (attitudes and positions) in {I}."""
    n = t.shape[0]
    z = np.zeros(n)
    # --- target: attitude Q_T, rate omega_T, position p_T and acceleration p_T''
    if target == "rolling":  # paper cascade scenario: omega_T = (-1.5 sin t, 0, 0), no translation
        QT = rx(1.5 * (np.cos(t) - 1.0))
        wT = np.stack([-1.5 * np.sin(t), z, z], axis=1)
        pT, aTI = np.zeros((n, 3)), np.zeros((n, 3))
    elif target == "level":
        QT = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        wT, pT, aTI = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    elif target.startswith("circle"):  # yawing at rate -w with constant body speed V (paper coupled: 0.8)
        w, V = {"circle_fast": (0.8, 2.0), "circle_slow": (0.1, 5.0)}[target]
        r = V / w
        QT = rz(-w * t)
        wT = np.stack([z, z, -w * np.ones(n)], axis=1)
        pT = np.stack([r * np.sin(w * t), r * (np.cos(w * t) - 1.0), z], axis=1)
        aTI = np.stack([-r * w * w * np.sin(w * t), -r * w * w * np.cos(w * t), z], axis=1)
    elif target == "accelerating":  # level, constant heading, 1 m/s^2 along x plus a small surge
        QT = np.broadcast_to(rz(np.array(0.4)), (n, 3, 3)).copy()
        wT = np.zeros((n, 3))
        acc = 1.0 + 0.1 * np.sin(0.7 * t)
        pT = np.stack([0.5 * t**2 - 0.1 / 0.49 * np.sin(0.7 * t), z, z], axis=1)
        aTI = np.stack([acc, z, z], axis=1)
    else:
        raise ValueError(target)
    # --- UAV relative to the pad
    if uav == "circling":  # radius 5 m, 0.5 rad/s, altitude 3 m, yaw following the circle
        QB = rz(0.5 * t)
        wB = np.stack([z, z, 0.5 * np.ones(n)], axis=1)
        d = np.stack([5 * np.cos(0.5 * t), 5 * np.sin(0.5 * t), -3.0 * np.ones(n)], axis=1)
    elif uav == "circling_bobbing":  # the same circle with the altitude oscillating: a varying relative force
        QB = rz(0.5 * t)
        wB = np.stack([z, z, 0.5 * np.ones(n)], axis=1)
        d = np.stack([5 * np.cos(0.5 * t), 5 * np.sin(0.5 * t), -3.0 + 1.0 * np.sin(0.9 * t)], axis=1)
    elif uav == "circling_fixed_heading":  # the same circle, the UAV holding its heading: its force turns in B
        QB = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        wB = np.zeros((n, 3))
        d = np.stack([5 * np.cos(0.5 * t), 5 * np.sin(0.5 * t), -3.0 * np.ones(n)], axis=1)
    elif uav == "hover_yawing":  # constant relative position, UAV yawing at 0.5 rad/s
        QB = rz(0.5 * t)
        wB = np.stack([z, z, 0.5 * np.ones(n)], axis=1)
        d = np.broadcast_to(np.array([2.0, -1.0, -4.0]), (n, 3)).copy()
    else:
        raise ValueError(uav)
    if C is not None:
        QT, QB = C @ QT, C @ QB
        pT, d, aTI = pT @ C.T, d @ C.T, aTI @ C.T
    y = np.einsum("kji,kj->ki", QB, d)
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    aT = np.einsum("kji,kj->ki", QT, aTI - G * E3)
    R = np.einsum("kji,kjl->kil", QT, QB)
    return dict(t=t, omega_B=wB, omega_T=wT, a_T=aT, bearing=y, R=R, QT=QT, QB=QB)


def inputs(sc: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: sc[k] for k in ("omega_B", "omega_T", "a_T", "bearing", "R")}


def reference_inertial(sc: dict[str, np.ndarray], j: int, window: float) -> tuple[float, float, float]:
    """Margins of the window ending at sample j computed from the *inertial truth* (no gyro integration)."""
    t = sc["t"]
    i = np.searchsorted(t, t[j] - window - 1e-9)
    tw = t[i : j + 1]
    w = np.zeros(tw.size)
    w[:-1] += 0.5 * np.diff(tw)
    w[1:] += 0.5 * np.diff(tw)
    w /= w.sum()
    eta = sc["QT"][i : j + 1, :, 2]
    yI = np.einsum("kij,kj->ki", sc["QB"][i : j + 1], sc["bearing"][i : j + 1])
    bI = np.cross(np.einsum("kij,kj->ki", sc["QT"][i : j + 1], sc["a_T"][i : j + 1]), eta)
    pe_eta = np.linalg.eigvalsh(np.eye(3) - np.einsum("k,ki,kj->ij", w, eta, eta))[0]
    Mpv = np.eye(3) - np.einsum("k,ki,kj->ij", w, yI, yI)
    mu = np.linalg.eigvalsh(Mpv)[0]
    b0 = w @ bI
    Pi = np.eye(3) - yI[:, :, None] * yI[:, None, :]
    pb1 = np.einsum("kij,kj->ki", Pi, bI - b0)
    lhs = w @ np.sum(pb1**2, axis=1)
    b2 = w @ np.sum(bI**2, axis=1)
    a1 = (0.25 * mu * b0 @ b0 - lhs) / b2 if b2 > 1e-12 else 0.0
    return float(pe_eta), float(mu), float(a1)


T = np.arange(0.0, 20.0 + 1e-9, 0.01)  # 100 Hz, 20 s
WIN = 5.0
STEP = 0.5


def run(target: str, uav: str, C: np.ndarray | None = None, **kw):
    sc = scenario(T, target, uav, C)
    return sc, margins(T, **inputs(sc), window=WIN, step=STEP, **kw)


def full(m, attr: str) -> np.ndarray:
    """Values on the fully covered windows."""
    cov = m.coverage >= 1.0
    assert cov.sum() > 10
    return getattr(m, attr)[cov]


# ------------------------------------------------------------------------------------------ (1) PE eta


def test_pe_eta_rolling_target_is_exciting() -> None:
    _, m = run("rolling", "circling")
    v = full(m, "pe_eta")
    assert v.min() > 0.1, v.min()
    assert full(m, "pe_eta_ok").all()
    assert not m.pe_eta_ok[m.coverage < 1.0].any()  # not before a full window


@pytest.mark.parametrize("target", ["level", "circle_fast"])
def test_pe_eta_level_or_yawing_target_is_not_exciting(target: str) -> None:
    _, m = run(target, "circling")
    assert np.abs(m.pe_eta).max() < 1e-9
    assert not m.pe_eta_ok.any()
    if target == "circle_fast":
        # the unobservable relative-attitude axis is the platform normal (yaw)
        ax = full(m, "pe_eta_axis")
        assert np.allclose(np.abs(ax @ E3), 1.0, atol=1e-9)


def test_pe_eta_gyro_bias_stays_below_threshold() -> None:
    """A 0.5 deg/s per axis bias on the target gyro of a yawing target must not fake excitation."""
    sc = scenario(T, "circle_fast", "circling")
    bias = np.deg2rad(0.5) * np.ones(3)
    inp = inputs(sc)
    inp["omega_T"] = inp["omega_T"] + bias
    m = margins(T, **inp, window=WIN, step=STEP)
    assert full(m, "pe_eta").max() < 0.05 * ExcitationThresholds().pe_eta
    assert not m.pe_eta_ok.any()


# ------------------------------------------------------------------------------------------- (2) PE pv


def test_pe_pv_circling_uav_is_exciting() -> None:
    _, m = run("rolling", "circling")
    v = full(m, "pe_pv")
    assert v.min() > 0.02, v.min()
    assert full(m, "pe_pv_ok").all()


def test_pe_pv_hovering_uav_is_not_exciting_even_when_yawing() -> None:
    """Bearing rotates in {B} (the UAV yaws) but is constant in {I}: the gyro compensation must see it."""
    _, m = run("rolling", "hover_yawing")
    assert np.abs(m.pe_pv).max() < 1e-9
    assert not m.pe_pv_ok.any()
    # the unobservable direction is along the bearing, in the current UAV frame
    sc = scenario(T, "rolling", "hover_yawing")
    y = sc["bearing"][m.index]
    assert np.allclose(np.abs(np.sum(m.pe_pv_axis * y, axis=1)), 1.0, atol=1e-9)


def test_pe_pv_skips_missing_bearings() -> None:
    """Vision at 10 Hz with NaN rows in between gives (nearly) the same margin as vision at 100 Hz."""
    sc = scenario(T, "rolling", "circling")
    inp = inputs(sc)
    rng = np.random.default_rng(5)
    mask = np.ones(T.size, dtype=bool)
    mask[::10] = False
    mask[rng.integers(0, T.size, 50)] = True  # some of the 10 Hz samples dropped too
    inp["bearing"] = np.where(mask[:, None], np.nan, inp["bearing"])
    m_sparse = margins(T, **inp, window=WIN, step=STEP)
    _, m = run("rolling", "circling")
    cov = m.coverage >= 1.0
    np.testing.assert_allclose(m_sparse.pe_pv[cov], m.pe_pv[cov], rtol=0.05)
    assert np.isfinite(m_sparse.assumption1[cov]).all()


# ------------------------------------------------------------------------------------- (3) Assumption 1


@pytest.mark.parametrize("target", ["accelerating", "circle_slow"])
def test_assumption1_holds_for_nearly_constant_in_plane_acceleration(target: str) -> None:
    _, m = run(target, "circling")
    a1 = full(m, "assumption1")
    assert a1.min() > 0.01, a1.min()
    assert full(m, "assumption1_ok").all()
    assert full(m, "b0_norm").min() > 0.4
    assert full(m, "yaw_info").min() > 0.05


def test_assumption1_fails_for_static_level_target() -> None:
    _, m = run("level", "circling")
    # a_T = -g Q_T^T e3 -> a_T x e3 = 0 -> b = 0
    assert np.abs(m.b0_norm).max() < 1e-12
    assert np.abs(m.assumption1).max() < 1e-12
    assert np.abs(m.yaw_info).max() < 1e-9
    assert not m.assumption1_ok.any()


def test_assumption1_fails_for_fast_yawing_target_on_window() -> None:
    """Paper's coupled scenario (yaw rate 0.8 rad/s): b turns 4 rad per 5 s window, so b1 dominates b0.

    The sufficient condition fails on every 5 s window although yaw remains observable (yaw_info > 0).
    """
    _, m = run("circle_fast", "circling")
    assert full(m, "assumption1").max() < 0.0
    assert not m.assumption1_ok.any()
    assert full(m, "yaw_info").min() > 0.1


def test_assumption1_needs_R_and_bearing() -> None:
    sc = scenario(T, "accelerating", "circling")
    inp = inputs(sc)
    inp.pop("R")
    m = margins(T, **inp, window=WIN, step=STEP)
    assert np.isnan(m.assumption1).all() and not m.assumption1_ok.any()
    assert np.isfinite(m.b0_norm).all()


def test_assumption1_with_initial_R_only_matches_R_samples() -> None:
    sc = scenario(T, "circle_slow", "circling")
    inp = inputs(sc)
    m = margins(T, **inp, window=WIN, step=STEP)
    inp["R"] = sc["R"][0]
    m0 = margins(T, **inp, window=WIN, step=STEP)
    np.testing.assert_allclose(m0.assumption1, m.assumption1, atol=1e-9)
    np.testing.assert_allclose(m0.mu_a1, m.pe_pv, atol=1e-9)


# ------------------------------------------------------------------------------------------- invariance


def test_gyro_margins_equal_inertial_truth_and_invariant_to_prerotation() -> None:
    C = rot(np.array([0.3, -1.0, 0.5]), 1.1)
    for target in ("rolling", "accelerating", "circle_fast"):
        sc0, m0 = run(target, "circling")
        scC, mC = run(target, "circling", C)
        # pe_eta and pe_pv depend only on gyros and bearings, which the pre-rotation leaves unchanged
        np.testing.assert_allclose(mC.pe_eta, m0.pe_eta, atol=1e-12)
        np.testing.assert_allclose(mC.pe_pv, m0.pe_pv, atol=1e-12)
        # and all three equal the margins computed from the inertial truth (Q_T, Q_B known)
        for sc, m in ((sc0, m0), (scC, mC)):
            for k in np.flatnonzero(m.coverage >= 1.0)[::5]:
                ref = reference_inertial(sc, int(m.index[k]), WIN)
                got = (m.pe_eta[k], m.pe_pv[k], m.assumption1[k])
                # mean-rate exponential: O(dt^2) angle error over the window (~2e-6 here at 100 Hz)
                np.testing.assert_allclose(got, ref, atol=2e-5)


# ------------------------------------------------------------------------------------- online == batch


def test_online_monitor_agrees_with_batch() -> None:
    rng = np.random.default_rng(42)
    sc = scenario(T, "circle_slow", "circling")
    inp = inputs(sc)
    inp["omega_B"] = inp["omega_B"] + 0.01 * rng.standard_normal((T.size, 3))
    inp["omega_T"] = inp["omega_T"] + 0.01 * rng.standard_normal((T.size, 3))
    drop = rng.random(T.size) < 0.7
    inp["bearing"] = np.where(drop[:, None], np.nan, inp["bearing"])
    m = margins(T, **inp, window=WIN, step=STEP)
    mon = ExcitationMonitor(window=WIN)
    assert mon.margins is None
    eval_at = set(int(i) for i in m.index)
    k = 0
    for j in range(T.size):
        y = inp["bearing"][j]
        mon.update(
            T[j],
            inp["omega_B"][j],
            inp["omega_T"][j],
            a_T=inp["a_T"][j],
            bearing=None if np.isnan(y).any() else y,
            R=inp["R"][j],
        )
        if j in eval_at:
            s, r = mon.margins, m.at(k)
            assert s is not None
            for name in (
                "pe_eta",
                "pe_pv",
                "assumption1",
                "b0_norm",
                "b1_proj_rms",
                "mu_a1",
                "yaw_info",
                "yaw_info_ab",
                "pe_pv_ab",
                "coverage",
            ):
                a, b = getattr(s, name), getattr(r, name)
                # yaw_info_ab is the sqrt of a Schur complement that cancels to ~0 on some of these windows (W's
                # entries up to ~1e2, its nuisance block conditioned ~1e8): the two anchorings' rounding leaves
                # ~1e-9 in it and its sqrt ~3e-5; the observers compare it with 0.05 (pe_pv_ab likewise)
                tol = 1e-4 if name in ("yaw_info_ab", "pe_pv_ab") else 1e-9
                assert (np.isnan(a) and np.isnan(b)) or a == pytest.approx(b, abs=tol, rel=1e-9), name
            assert (s.pe_eta_ok, s.pe_pv_ok, s.assumption1_ok) == (r.pe_eta_ok, r.pe_pv_ok, r.assumption1_ok)
            assert s.covered == r.covered
            k += 1
    assert k == len(m)
    # bounded memory: only the window is kept
    assert len(mon._buf) <= int(WIN / 0.01) + 2
    assert set(mon.status) >= {"exc_pe_eta", "exc_pe_pv", "exc_assumption1", "exc_pe_eta_ok"}


def test_every_sample_default_and_columns() -> None:
    t = T[:700]
    sc = scenario(t, "rolling", "circling")
    m = margins(t, **inputs(sc), window=WIN)
    assert len(m) == t.size and np.array_equal(m.index, np.arange(t.size))
    cols = m.as_columns()
    assert all(c.shape == (t.size,) for c in cols.values())


def test_input_validation() -> None:
    sc = scenario(T[:50], "rolling", "circling")
    with pytest.raises(InputError):
        margins(T[:50][::-1], **{k: sc[k] for k in ("omega_B", "omega_T")})
    with pytest.raises(InputError):
        margins(T[:50], sc["omega_B"][:10], sc["omega_T"])
    with pytest.raises(InputError):
        margins(T[:50], sc["omega_B"], sc["omega_T"], window=0.0)
    mon = ExcitationMonitor()
    mon.update(0.0, np.zeros(3), np.zeros(3))
    with pytest.raises(InputError):
        mon.update(0.0, np.zeros(3), np.zeros(3))


# ------------------------------------------------------------------- yaw with the accelerometer bias a nuisance


@pytest.mark.parametrize("target", ["circle_fast", "circle_slow", "rolling", "accelerating"])
def test_yaw_info_with_the_platform_accelerometer_bias_as_a_nuisance(target: str) -> None:
    """``yaw_info_ab`` is a Schur complement against a superset of ``yaw_info``'s nuisances, so never larger.  On a
    platform driving a circle heading along its velocity (the paper's coupled scenario) its specific force is
    constant in its own frame and a yaw error is exactly a bias across it: ~0 (measured <= 7.5e-6) while
    ``yaw_info`` is 0.09-0.54; a rolling platform moves gravity in its own frame and keeps it (measured 0.19-0.48);
    a constant acceleration with a small surge keeps a little (0.001-0.004)."""
    _, m = run(target, "circling")
    plain, ab = full(m, "yaw_info"), full(m, "yaw_info_ab")
    assert np.all(np.isfinite(ab)) and np.all(ab <= plain * (1.0 + 1e-9) + 1e-12)
    if target.startswith("circle"):
        assert ab.max() < 1e-4 < 0.09 < plain.min()
    elif target == "rolling":
        assert ab.min() > 0.1
    else:
        assert 0.0 < ab.min() and ab.max() < 0.05  # below the observers' YAW_INFO_MIN


def _straight_pass(t: np.ndarray, accel: float = 0.0) -> dict[str, np.ndarray]:
    """The UAV passing a still, level pad in a straight line at 2 m/s (plus ``accel`` m/s^2 along the pass), 4 m up
    and 3 m to the side, holding its attitude."""
    n = t.shape[0]
    d = np.stack([-10.0 + 2.0 * t + 0.5 * accel * t**2, 3.0 * np.ones(n), -4.0 * np.ones(n)], axis=1)
    y = d / np.linalg.norm(d, axis=1, keepdims=True)
    eye = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    return dict(
        omega_B=np.zeros((n, 3)), omega_T=np.zeros((n, 3)), a_T=np.tile([0.0, 0.0, -G], (n, 1)), bearing=y, R=eye
    )


@pytest.mark.parametrize("uav", ["straight_pass", "circling", "circling_bobbing"])
def test_pe_pv_is_not_enough_without_relative_acceleration(uav: str) -> None:
    """On a straight pass at constant velocity the bearings turn and PE pv (the paper's Lemma 2 condition) holds over
    the middle windows (measured up to 0.21), yet ``(l xi, l v)`` gives the same bearings: the position block's Schur
    complement against the velocity, ``pe_pv_v``, is 0 to rounding (measured <= 1.1e-15, ratio to ``pe_pv`` <= 1.1e-12
    where ``pe_pv`` is smallest).  On the
    circles, whose relative acceleration is known and not zero, the ratio is 0.014-0.055 (measured), well above
    RANGE_V_RATIO_MIN."""
    from relnav.excitation import RANGE_V_RATIO_MIN

    t = np.arange(0.0, 20.0 + 1e-9, 0.01)
    sc = _straight_pass(t) if uav == "straight_pass" else inputs(scenario(t, "level", uav))
    m = margins(t, **sc, window=5.0, step=1.0, yaw_gramian=False)
    ok = m.coverage >= 1.0
    assert np.all(m.pe_pv_v[ok] <= m.pe_pv[ok] * (1.0 + 1e-9) + 1e-12)
    ratio = m.pe_pv_v[ok] / m.pe_pv[ok]
    if uav == "straight_pass":
        assert m.pe_pv_ok[ok].any() and m.pe_pv[ok].max() > 0.1
        assert np.all(m.pe_pv_v[ok] < 1e-12) and ratio.max() < 1e-6 * RANGE_V_RATIO_MIN  # rounding: 1e-12
    else:
        assert ratio.min() > 10.0 * RANGE_V_RATIO_MIN


@pytest.mark.parametrize("uav", ["circling", "circling_fixed_heading"])
def test_range_with_accelerometer_bias_needs_the_force_to_turn_in_the_uav_frame(uav: str) -> None:
    """Over 30 s windows ``pe_pv_ab`` tells the two circles apart: with the heading along the velocity the relative
    specific force is constant in B and the range trades exactly against ``b_aB`` (measured <= 1.1e-12); with the
    heading held the force turns in B once per lap and the range is separated (measured 0.039 on this 5 m, 0.5 rad/s circle,
    above PE pv's threshold 0.01).  Over 5 s windows even the held heading leaves little (a constant bias is then
    close to a quadratic in time, which position and velocity already absorb: measured 1.2e-5), so the bias-aware
    range figure needs the longer window."""
    t = np.arange(0.0, 60.0 + 1e-9, 0.02)
    sc = scenario(t, "level", uav)
    m30 = margins(t, **inputs(sc), window=30.0, step=5.0)
    ab30 = m30.pe_pv_ab[m30.coverage >= 1.0]
    m5 = margins(t, **inputs(sc), window=5.0, step=5.0)
    ab5 = m5.pe_pv_ab[m5.coverage >= 1.0]
    if uav == "circling":
        assert ab30.max() < 1e-9 and ab5.max() < 1e-9
    else:
        assert ab30.min() > ExcitationThresholds().pe_pv
        assert ab5.max() < 0.1 * ab30.min()


def test_observer_status_yaw_with_bias_estimation() -> None:
    """The streaming coupled observer's ``status.observable.yaw`` on the paper's coupled scenario: True without
    bias estimation (Assumption 1 / the yaw Gramian), False with it (the accelerometer bias mimics the yaw)."""
    from relnav import CoupledObserver
    from relnav.sim import scenarios

    d = dataclasses.replace(scenarios.get("paper-coupled"), duration=12.0).simulate(0)
    seen = {}
    for bias in (False, True):
        o = CoupledObserver(R0=d.R[0], xi0=d.xi[0], v0=d.v[0], excitation_window=5.0, estimate_bias=bias)
        iv = 0
        for k in range(len(d.t)):
            o.add_imu(d.t[k], d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
            while iv < len(d.t_vis) and d.t_vis[iv] <= d.t[k]:
                o.add_vision(d.t_vis[iv], bearing=d.bearing[iv], normal=d.normal[iv])
                iv += 1
        seen[bias] = o.status.observable.yaw
    assert seen == {False: True, True: False}


@pytest.mark.parametrize("uav", ["circling", "circling_bobbing", "hover_yawing"])
def test_range_with_the_uav_accelerometer_bias_as_a_nuisance(uav: str) -> None:
    """``pe_pv_ab`` (the position block's Schur complement against the velocity and a constant UAV accelerometer
    bias) is at most ``pe_pv`` (fewer directions left) and ~0 on a steady circle with the heading along the
    velocity, where the relative specific force is constant in the UAV frame and a range error is a radial bias
    (measured <= 2.7e-13 against ``pe_pv`` 0.29); a 1 m altitude oscillation on the same circle separates them,
    weakly over 5 s windows (measured 5.0e-5 to 8.3e-4: a 1 m range error leaves 7-29 mm of bias-free signal)."""
    _, m = run("level", uav)
    pv, ab = full(m, "pe_pv"), full(m, "pe_pv_ab")
    assert np.all(ab <= pv + 1e-12)
    if uav == "circling":
        assert ab.max() < 1e-9 < 0.2 < pv.min()
    elif uav == "circling_bobbing":
        assert ab.min() > 1e-5
    else:
        assert ab.max() < 1e-9
