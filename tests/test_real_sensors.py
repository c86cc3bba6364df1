"""Real IMUs.  Both observers on the BROAD pairs (real IMU samples, motion-capture truth, synthesised
vision; see the shared data README), bias estimation on and off; the rest detector; the bias read-out.

Scoring (the data README's rule): attitude and position RMSE over ``valid`` rows from 30 s after both bodies move.
The BROAD figures are regression bounds: the value measured when this file was written plus a margin (the
margins are stated with each bound).  The data live outside the repository (13 MB); the tests look in
``tests/data/broad-pairs`` and ``$RELNAV_SHARED_DATA/broad-pairs`` and skip when absent.
"""

from __future__ import annotations

import functools
import math
import os
from pathlib import Path

import numpy as np
import pytest

from relnav.errors import InputError
from relnav.lie import angle
from relnav.observers.core import biases_from_state
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams
from relnav.observers.rest import RestThresholds, detect_rest

DEG = math.pi / 180.0
#: file time at which both bodies move (BROAD's movement flags) + 30 s
SCORE_FROM = {"16-09": 29.4 + 30.0, "18-08": 30.8 + 30.0}
#: measured rest ends (last still window before the first motion): the target moves first, at 24.3 / 27.2 s
TARGET_MOVES = {"16-09": 24.3, "18-08": 27.2}


def _data_dir() -> Path | None:
    # the repo's own copy, an explicit location, or the shared folder beside the clone (as CI lays it out)
    bases = [Path(__file__).parent / "data", Path(__file__).resolve().parents[2] / "shared" / "data"]
    if os.environ.get("RELNAV_SHARED_DATA"):
        bases.insert(1, Path(os.environ["RELNAV_SHARED_DATA"]))
    for base in bases:
        d = base / "broad-pairs"
        if (d / "broad-16-09.csv.gz").exists():
            return d
    return None


DATA = _data_dir()
needs_data = pytest.mark.skipif(DATA is None, reason="BROAD pairs not available (see the module docstring)")


@functools.lru_cache(maxsize=None)
def _load(pair: str) -> tuple[np.ndarray, ...]:
    import pandas as pd

    assert DATA is not None
    df = pd.read_csv(DATA / f"broad-{pair}.csv.gz")
    tr = pd.read_csv(DATA / f"broad-{pair}-truth.csv.gz")

    def c(p: str) -> np.ndarray:
        return df[[p + "_x", p + "_y", p + "_z"]].to_numpy()

    vis = df[["bearing_x", "normal_x"]].notna().any(axis=1).to_numpy()
    t = df.t.to_numpy()
    R = tr[[f"R_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]].to_numpy().reshape(-1, 3, 3)
    return (
        t,
        c("omega_B"),
        c("a_B"),
        c("omega_T"),
        c("a_T"),
        t[vis],
        c("bearing")[vis],
        c("normal")[vis],
        R,
        tr[["xi_x", "xi_y", "xi_z"]].to_numpy(),
        tr.valid.to_numpy() > 0,
    )


#: the bearing noise declared to the observer (the pairs' synthetic 0.2 deg) with the compensated pseudo-linear
#: output, as ``tuned_gains("cascade")`` configures it
DECLARED = (("bearing_noise", 0.2 * DEG), ("linearize_deg", 0.0), ("D", 100.0))


@functools.lru_cache(maxsize=None)
def _score(pair: str, observer: str, bias: bool, declared: bool = False) -> tuple[float, float, object]:
    t, wB, aB, wT, aT, tv, b, n, R, xi, valid = _load(pair)
    mk = ObserverParams.coupled_default if observer == "coupled" else ObserverParams.cascade
    p = mk(estimate_bias=bias, **(dict(DECLARED) if declared else {}))
    h = run_offline(p, t, wB, aB, wT, aT, tv, b, n)
    ok = valid & (h.t >= SCORE_FROM[pair])
    att = np.degrees(angle(h.R @ np.swapaxes(R, -1, -2)))[ok]
    pos = np.linalg.norm(h.xi - xi, axis=-1)[ok]
    return float(np.sqrt(np.mean(att**2))), float(np.sqrt(np.mean(pos**2))), (h, p)


# measured (numpy 2.4, numba 0.68): attitude deg / position m, bias off -> on
#   16-09 cascade 1.78/0.42 -> 1.75/0.31, coupled 1.89/0.58 -> 1.76/0.50
#   18-08 cascade 5.02/2.74 -> 1.45/1.19, coupled 4.91/3.12 -> 1.41/0.82
# (before the noise-aware bias adaptation: bias on gave 32 deg / 2.7 m and 86 deg / 3.4 m for the coupled observer)
ATT_ON_BOUND = 2.0  # the target; measured at most 1.76 deg
POS_ON_BOUND = {"16-09": 0.45, "18-08": 1.4}  # measured 0.31 (cascade) and 1.19 m, + ~20 %; coupled below


@needs_data
@pytest.mark.parametrize("pair", ["16-09", "18-08"])
@pytest.mark.parametrize("observer", ["cascade", "coupled"])
def test_broad_bias_estimation_helps_and_meets_targets(pair, observer):
    att_off, pos_off, _ = _score(pair, observer, False)
    att_on, pos_on, (h, p) = _score(pair, observer, True)
    print(
        f"\n[BROAD {pair} {observer}] bias off: {att_off:.2f} deg {pos_off:.2f} m; on: {att_on:.2f} deg {pos_on:.2f} m"
    )
    assert att_on <= ATT_ON_BOUND
    # bias estimation is never worse than without it (2 % margin: rounding of a figure already equal)
    assert att_on <= 1.02 * att_off and pos_on <= 1.02 * pos_off
    bound = POS_ON_BOUND[pair] if observer == "cascade" else max(POS_ON_BOUND[pair], 0.6)  # 16-09 coupled: 0.50
    assert pos_on <= bound
    # the rest start found the still interval, ending before the first motion
    assert h.rest is not None and 15.0 < h.rest.t_end < TARGET_MOVES[pair]
    # gyro biases where BROAD's are (0.1-0.45 deg/s), with honest standard deviations
    bz = biases_from_state(h.final, p)
    assert np.abs(bz.b_gB).max() < 0.6 * DEG and np.abs(bz.b_gT).max() < 0.6 * DEG
    assert np.all(bz.sd_gB > 0) and np.all(bz.sd_gB < 0.1 * DEG)


@needs_data
@pytest.mark.parametrize("pair", ["16-09", "18-08"])
@pytest.mark.parametrize("observer", ["cascade", "coupled"])
def test_broad_declared_bearing_noise(pair, observer):
    """The bearing noise declared (bias-compensated pseudo-linear update, docs/biases.md): bias estimation still
    never worse than without it, and the position no worse than with the paper's configuration (measured,
    attitude / position: 16-09 cascade 1.75 deg / 0.29 m, coupled 1.74 / 0.34; 18-08 cascade 1.45 / 1.03,
    coupled 1.48 / 0.85; paper configuration 0.31, 0.50, 1.19, 0.82 m)."""
    att_off, pos_off, _ = _score(pair, observer, False, True)
    att_on, pos_on, _ = _score(pair, observer, True, True)
    _, pos_paper, _ = _score(pair, observer, True)
    print(
        f"\n[BROAD {pair} {observer}, declared noise] bias off: {att_off:.2f} deg {pos_off:.2f} m; on: "
        f"{att_on:.2f} deg {pos_on:.2f} m (paper configuration {pos_paper:.2f} m)"
    )
    assert att_on <= ATT_ON_BOUND
    assert att_on <= 1.02 * att_off and pos_on <= 1.02 * pos_off
    assert pos_on <= 1.06 * pos_paper  # 18-08 coupled: 0.85 against 0.81 m


@needs_data
def test_rest_detector_on_real_imus():
    t, wB, aB, wT, aT, *_ = _load("18-08")
    r = detect_rest(t, wB, aB, wT, aT)
    assert r is not None and r.t_start == t[0]
    assert TARGET_MOVES["18-08"] - 1.5 < r.t_end < TARGET_MOVES["18-08"]
    m = t <= r.t_end
    np.testing.assert_allclose(r.b_gB, wB[m].mean(axis=0))
    # a 2 s window once the target moves is not still
    s = (t > 28.0) & (t < 31.0)
    assert detect_rest(t[s], wB[s], aB[s], wT[s], aT[s]) is None


def test_rest_detector_synthetic():
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 10.0, 0.005)
    bg = np.array([0.004, -0.003, 0.002])
    w = bg + rng.normal(scale=0.003, size=(len(t), 3))
    a = np.array([0.0, 0.0, -9.81]) + rng.normal(scale=0.03, size=(len(t), 3))
    wT, aT = w.copy(), a.copy()
    moving = t >= 6.0
    wT[moving, 0] += 0.5 * np.sin(3 * t[moving])  # the target starts rolling at 6 s
    r = detect_rest(t, w, a, wT, aT)
    assert r is not None and 5.0 <= r.t_end < 6.0
    assert np.abs(r.b_gB - bg).max() < 4 * r.sd_gB.max()
    np.testing.assert_allclose(r.R0_tilt, np.eye(3), atol=0.02)
    # too short a rest: none
    assert detect_rest(t, w, a, np.where(t[:, None] > 1.0, wT + 0.3, wT), aT) is None
    with pytest.raises(InputError):
        RestThresholds(window=0.0)
    with pytest.raises(InputError):
        detect_rest(t, w[:5], a, wT, aT)


@pytest.mark.parametrize("motion", ["fixed_heading_circle", "slow_turn", "still"])
def test_rest_detector_sees_motion_the_window_scatter_hides(motion):
    """Motion that no 0.5 s window shows in its own scatter, found by the drift of the window means: a UAV circling
    at a fixed heading (its gyros read only the bias; its 1 m/s^2 centripetal force turns at 0.5 rad/s, a per-window
    RMS deviation of ~0.07 m/s^2 against ``accel_std`` 0.3) was taken for 60 s of rest, and so was a turn at
    0.03 rad/s starting at 5 s (below ``gyro_mean``, so it went into the gyro bias).  Neither is rest now; the same
    IMU noise without the motion still is (the whole log)."""
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 60.0, 0.005)
    bg = np.array([0.004, -0.003, 0.002])
    w = bg + rng.normal(scale=0.003, size=(len(t), 3))
    a = np.array([0.0, 0.0, -9.81]) + rng.normal(scale=0.03, size=(len(t), 3))
    wT, aT = bg + rng.normal(scale=0.003, size=(len(t), 3)), a + rng.normal(scale=0.03, size=(len(t), 3))
    if motion == "fixed_heading_circle":
        a[:, 0] += np.cos(0.5 * t)
        a[:, 1] += np.sin(0.5 * t)
    elif motion == "slow_turn":
        w[t >= 5.0, 2] += 0.03
    r = detect_rest(t, w, a, wT, aT)
    if motion == "fixed_heading_circle":
        assert r is None
    elif motion == "slow_turn":
        assert r is not None and 4.0 <= r.t_end < 5.0
    else:
        assert r is not None and r.t_end == t[-1]
    # the window scatter alone (drift thresholds out of the way) misses both
    loose = RestThresholds(gyro_drift=1e3, accel_drift=1e3)
    r_loose = detect_rest(t, w, a, wT, aT, loose)
    assert r_loose is not None and r_loose.t_end == t[-1]


def test_rest_detector_on_the_fixed_heading_circle_of_the_long_runs():
    """The case that found the gap: level-static with the UAV circling at a fixed heading (``benchmarks/long_runs.py``,
    ``level-static+fixed-heading``), consumer IMUs with turn-on biases.  The whole log used to be taken for rest
    (the drift thresholds out of the way reproduce it); now there is none."""
    import dataclasses

    from relnav.sim import scenarios
    from relnav.sim.noise import preset

    base = scenarios.get("level-static")
    sens = dataclasses.replace(
        base.sensors,
        uav_imu=preset("consumer", (0.005, -0.007, 0.007), (0.05, -0.05, 0.05)),
        target_imu=preset("consumer", (-0.009, 0.005, 0.009), (-0.05, 0.05, 0.05)),
    )
    sc = dataclasses.replace(
        base, duration=60.0, sensors=sens, uav=dataclasses.replace(base.uav, yaw_follows_velocity=False)
    )
    d = sc.simulate(0)
    assert detect_rest(d.t, d.omega_B, d.a_B, d.omega_T, d.a_T) is None
    old = detect_rest(d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, RestThresholds(gyro_drift=1e3, accel_drift=1e3))
    assert old is not None and old.t_end >= d.t[-1] - 1.0  # all but the last window(s)


def test_rest_detector_drift_test_tolerates_a_noisy_imu():
    """A noisy IMU at rest (0.008 rad/s and 0.1 m/s^2 per axis and sample at 100 Hz: window means scatter by
    ~1.1e-3 rad/s per axis, a fifth of ``gyro_drift``) stays at rest for the whole log: the drift tolerance is at
    least 7 standard deviations of the difference of two window means.  With the fixed 0.005 rad/s alone, 8 of 40
    seeds lost or cut the interval (measured)."""
    t = np.arange(0.0, 30.0, 0.01)
    for seed in range(20):
        rng = np.random.default_rng(seed)
        bg = np.array([0.004, -0.003, 0.002])
        imu = [
            bg + rng.normal(scale=0.008, size=(len(t), 3)),
            np.array([0.0, 0.0, -9.81]) + rng.normal(scale=0.1, size=(len(t), 3)),
        ]
        imu += [
            bg + rng.normal(scale=0.008, size=(len(t), 3)),
            np.array([0.0, 0.0, -9.81]) + rng.normal(scale=0.1, size=(len(t), 3)),
        ]
        r = detect_rest(t, *imu)
        assert r is not None and r.t_end == t[-1], (seed, r)


def test_biases_from_state_both_layouts():
    from relnav.observers.core import initial_state
    from relnav.observers.layout import pack_states

    p = ObserverParams.coupled_default(estimate_bias=True, p0_bg=4e-6, p0_ba=0.01)
    s = initial_state(p, 0.0).replace(b_gB=np.array([1e-3, 0, 0]), b_aT=np.array([0, 0.2, 0]))
    b1, b2 = biases_from_state(s, p), biases_from_state(pack_states(s, p.n), p)
    for f in ("b_gB", "b_gT", "b_aT", "sd_gB", "sd_gT", "sd_aT", "b_psi", "sd_psi"):
        np.testing.assert_array_equal(getattr(b1, f), getattr(b2, f))
    # the platform's z axis also carries the Riccati's relative yaw-rate bias (prior 2 p0_bg)
    np.testing.assert_allclose(b1.sd_gT, [2e-3, 2e-3, math.sqrt(3.0) * 2e-3])
    np.testing.assert_allclose(b1.sd_aB, 0.1)
    assert not b1.observable_gB.any()  # nothing learnt yet: prior standard deviation
    off = biases_from_state(initial_state(ObserverParams.cascade(), 0.0), ObserverParams.cascade())
    assert np.all(off.b_gB == 0) and np.all(np.isnan(off.sd_gB))


def test_rest_start_record_matches_state_version():
    from relnav.observers.core import initial_state
    from relnav.observers.layout import pack_states, unpack_states
    from relnav.observers.rest import apply_rest_start, apply_rest_start_record

    rng = np.random.default_rng(4)
    t = np.arange(0.0, 4.0, 0.01)
    w = np.array([0.003, 0.001, -0.002]) + rng.normal(scale=0.002, size=(len(t), 3))
    a = np.array([0.5, 0.0, -9.8]) + rng.normal(scale=0.02, size=(len(t), 3))
    r = detect_rest(t, w, a, w, np.array([0.0, 0.0, -9.81]) + 0 * a)
    assert r is not None
    for p in (ObserverParams.cascade(estimate_bias=True), ObserverParams.coupled_default(estimate_bias=True)):
        s = initial_state(p, 0.0)
        ref = apply_rest_start(s, p, r, set_tilt=True)
        rec = pack_states(s, p.n)
        apply_rest_start_record(rec, p, r, set_tilt=True)
        got = unpack_states(rec, p.n, ())
        for f in ("b_gB", "b_gT", "P_bg", "R", "P", "b_psi"):
            np.testing.assert_array_equal(getattr(ref, f), getattr(got, f))
    # the coupled Riccati's relative yaw-rate bias starts from the rest interval's figures, not 2 p0_bg
    j = p.n - 1
    assert ref.P[j, j] == pytest.approx(np.max(r.sd_gB) ** 2 + r.sd_gT[2] ** 2) and ref.P[j, j] < 0.01 * p.p0_bg
    assert got.R_init
    # the tilt maps the UAV's measured down direction onto the target's
    gB = -a[t <= r.t_end].mean(axis=0)
    np.testing.assert_allclose(got.R @ (gB / np.linalg.norm(gB)), [0, 0, 1], atol=1e-12)
