"""Closed-loop landing: vehicle model, onboard attitude filter, deck motion, scenarios, a short seeded
landing with truth feedback and with the relnav observer in the loop, summary.json, CLI errors."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from relnav.errors import ConfigError
from relnav.landing.attitude import AttitudeFilter
from relnav.landing.deck import transfer_to_pad
from relnav.landing.guidance import GuidanceParams
from relnav.landing.loop import run_landing
from relnav.landing.montecarlo import TOUCHDOWN_KEYS, run_campaign
from relnav.landing.scenarios import BUILTIN, InitialCondition, get_scenario, load_toml
from relnav.landing.vehicle import GRAVITY, VehicleParams, VehicleState, specific_force, step, trim
from relnav.lie import exp_so3

ZERO = np.zeros(3)


def _hover_state(p: VehicleParams) -> VehicleState:
    return VehicleState(
        t=0.0, p=np.array([1.0, 2.0, -3.0]), v=np.zeros(3), Q=np.eye(3), omega=np.zeros(3), thrust=p.hover_thrust
    )


# ------------------------------------------------------------------------------------------ vehicle


def test_hover_trim_holds_still() -> None:
    p = VehicleParams()
    s = _hover_state(p)
    for _ in range(400):  # 2 s
        s = step(p, s, 0.005, p.hover_thrust, ZERO, ZERO)
    assert np.abs(s.v).max() < 1e-9 and np.abs(s.p - [1.0, 2.0, -3.0]).max() < 1e-9
    np.testing.assert_allclose(specific_force(p, s, ZERO), [0.0, 0.0, -GRAVITY], atol=1e-12)
    assert p.max_thrust / p.hover_thrust == pytest.approx(p.twr)


def test_trim_in_wind_is_unaccelerated() -> None:
    p = VehicleParams()
    v, wind = np.array([5.0, -1.0, 0.0]), np.array([-2.0, 1.0, 0.0])
    Q, T = trim(p, v, wind, yaw=0.7)
    s = VehicleState(t=0.0, p=np.zeros(3), v=v, Q=Q, omega=np.zeros(3), thrust=T)
    s1 = step(p, s, 0.01, T, ZERO, wind)
    np.testing.assert_allclose(s1.v, v, atol=1e-9)
    assert math.degrees(math.acos(Q[2, 2])) > 1.0  # it does lean into the relative wind


@pytest.mark.parametrize("tau", [0.05, 0.08])
def test_thrust_step_is_first_order(tau: float) -> None:
    p = VehicleParams(tau_thrust=tau)
    s = _hover_state(p)
    T0, T1 = p.hover_thrust, 1.5 * p.hover_thrust
    h = 0.001
    for _ in range(int(round(tau / h))):
        s = step(p, s, h, T1, ZERO, ZERO)
    assert (s.thrust - T0) / (T1 - T0) == pytest.approx(1 - math.exp(-1), abs=1e-6)
    # commands beyond the limits are clipped
    s2 = step(p, _hover_state(p), 10.0, 10 * p.max_thrust, ZERO, ZERO)
    assert s2.thrust == pytest.approx(p.max_thrust, rel=1e-6)


def test_rate_step_time_constant_and_torque_limit() -> None:
    p = VehicleParams(tau_rate=0.07)
    s = _hover_state(p)
    h = 0.001
    cmd = np.array([0.5, -0.3, 0.1])  # small enough that the torque limit stays inactive
    for _ in range(70):
        s = step(p, s, h, p.hover_thrust, cmd, ZERO)
    np.testing.assert_allclose(s.omega / cmd, 1 - math.exp(-1), atol=1e-6)
    # a large step: the angular acceleration is capped by max_torque / inertia
    s = step(p, _hover_state(p), h, p.hover_thrust, np.array([4.0, 0.0, 0.0]), ZERO)
    assert s.omega[0] == pytest.approx(p.max_angular_accel[0] * h)
    with pytest.raises(ValueError):
        VehicleParams(twr=0.9)


# ------------------------------------------------------------------------------------- attitude filter


def test_attitude_filter_converges_with_noise_and_bias() -> None:
    rng = np.random.default_rng(3)
    Q_true = exp_so3([0.1, -0.05, 0.4])
    f_true = Q_true.T @ np.array([0.0, 0.0, -GRAVITY])  # hovering: the accelerometer sees gravity
    bias = np.array([0.01, -0.008, 0.004])
    f = AttitudeFilter(Q_true @ exp_so3([math.radians(10.0), 0.0, 0.0]))
    assert f.tilt_error_deg(Q_true) == pytest.approx(10.0, abs=0.1)
    h = 0.005
    for _ in range(int(40 / h)):
        f.update(h, bias + rng.normal(scale=3.4e-3, size=3), f_true + rng.normal(scale=0.025, size=3))
    assert f.tilt_error_deg(Q_true) < 0.3
    # the gyro bias is learnt in the plane orthogonal to gravity (the heading axis is unobservable)
    u = Q_true[2]
    d = f.bias - bias
    assert np.linalg.norm(d - (d @ u) * u) < 2e-3


def test_attitude_filter_level_matches_gravity() -> None:
    Q = exp_so3([0.2, -0.1, 0.0])
    a = Q.T @ np.array([0.0, 0.0, -GRAVITY])
    Ql = AttitudeFilter.level(a)
    np.testing.assert_allclose(Ql[2], Q[2], atol=1e-12)


# ------------------------------------------------------------------------------------------ deck


def test_ship_deck_amplitudes_and_band() -> None:
    deck = BUILTIN["ship-ss4"].deck
    t = np.arange(0.0, 900.0, 0.05)
    worst = np.zeros(3)
    for seed in range(3):
        tr = deck.realise(np.random.default_rng(seed)).sample(t)
        roll = np.degrees(np.arctan2(tr.Q[:, 2, 1], tr.Q[:, 2, 2]))
        pitch = np.degrees(-np.arcsin(tr.Q[:, 2, 0]))
        heave = tr.p[:, 2]
        worst = np.maximum(worst, [np.abs(roll).max(), np.abs(pitch).max(), np.abs(heave).max()])
        for x in (roll, pitch, heave):
            spec = np.abs(np.fft.rfft(x - x.mean()))
            fr = np.fft.rfftfreq(len(x), 0.05)
            assert 0.05 <= fr[np.argmax(spec)] <= 0.2
            assert spec[fr > 0.25].max() < 0.05 * spec.max()
        # kinematics consistent: velocity is the derivative of position
        dp = np.gradient(tr.p, t, axis=0)
        assert np.abs(dp - tr.v)[5:-5].max() < 1e-3
        speed = np.linalg.norm(tr.v[:, :2], axis=1).mean()
        assert speed == pytest.approx(5.0, abs=0.1)
    assert 4.0 < worst[0] <= 5.0 + 1e-9 and 1.5 < worst[1] <= 2.0 + 1e-9 and 0.6 < worst[2] <= 0.8 + 1e-9


def test_lever_arm_transfer_recovers_pad_specific_force() -> None:
    deck = BUILTIN["ship-ss4"].deck.realise(np.random.default_rng(0))
    t = np.arange(0.0, 120.0, 0.005)
    tr = deck.sample(t)
    a_imu, a_pad = tr.specific_force(), tr.specific_force(at=np.zeros(3))
    out = transfer_to_pad(tr.omega, a_imu, tr.imu_position, 200.0, deck.derivative_cutoff)
    raw_err = np.abs(a_imu - a_pad)[2000:].max()
    err = np.abs(out - a_pad)[2000:].max()
    assert raw_err > 0.2 and err < 0.35 * raw_err


# -------------------------------------------------------------------------------------- scenarios


def _short(name: str = "ship-ss4", **guidance: float) -> object:
    sc = BUILTIN[name]
    g = dataclasses.replace(GuidanceParams(), hover_height=3.0, hover_hold=0.5, **guidance)
    ic = InitialCondition(
        position=(-2.0, 0.0, -4.0), position_std=(0.3, 0.3, 0.2), xi_std=0.3, v_std=0.1, attitude_std_deg=2.0
    )
    return dataclasses.replace(sc, name="short", guidance=g, initial=ic, time_limit=30.0)


def test_toml_scenario_and_errors(tmp_path: Path) -> None:
    f = tmp_path / "my.toml"
    f.write_text(
        'base = "truck"\ntime_limit = 20.0\n[deck]\nspeed = 8.0\n[deck.roll]\namp = [0.01]\n'
        "freq = [2.0]\n[sensors]\nvision_rate = 20.0\n[gains]\nk_R = 2.0\n"
    )
    sc = load_toml(f)
    assert sc.name == "my" and sc.deck.speed == 8.0 and sc.sensors.vision_rate == 20.0
    assert sc.deck.roll.amp == (0.01,) and sc.gains == {"k_R": 2.0} and sc.time_limit == 20.0
    assert sc.deck.imu_position == BUILTIN["truck"].deck.imu_position  # untouched keys come from the base
    for body, key in [
        ("[deck]\nsped = 1.0\n", "deck.sped"),
        ("[sensors]\nvision_rate = 'x'\n", "sensors.vision_rate"),
        ("[gains]\nkR = 1.0\n", "gains.kR"),
        ("[ekf]\nfoo = 1.0\n", "ekf.foo"),
    ]:
        f.write_text('base = "ship-ss4"\n' + body)
        with pytest.raises(ConfigError) as e:
            load_toml(f)
        assert key in str(e.value)
    with pytest.raises(ConfigError):
        get_scenario("no-such-scenario")


# -------------------------------------------------------------------------------------- landings


# ------------------------------------------------------------------------------------------ guidance


def _controller_at(pos: np.ndarray, phase: str, params: GuidanceParams | None = None) -> Any:
    from relnav.landing.guidance import Controller

    c = Controller(params or GuidanceParams(), mass=1.5, max_tilt_deg=35.0, control_dt=0.02)
    c.target_imu(0.01, np.array([0.0, 0.0, -GRAVITY]))
    c.phase, c.ref, c.ref_v = phase, pos.copy(), np.zeros(3)
    return c


@pytest.mark.parametrize("phase", ["approach", "hover"])
def test_pad_out_of_view_holds_and_climbs(phase: str) -> None:
    """With no bearing for longer than lost_timeout while approaching or hovering, the reference keeps its
    horizontal position and climbs at climb_rate to search_height (it does not fly on a dead-reckoned estimate);
    once the pad is seen again the approach resumes."""
    from relnav.landing.guidance import Feedback

    g = GuidanceParams()
    pos = np.array([3.0, -2.0, -4.0])
    c = _controller_at(pos, phase)
    for k in range(400):  # 8 s, longer than the climb takes
        c.update(
            Feedback(t=0.02 * k, R=np.eye(3), xi=pos, v=ZERO, valid=True, time_since_bearing=g.lost_timeout + 0.1),
            np.eye(3),
        )
    assert np.allclose(c.ref[:2], pos[:2]) and c.ref[2] == pytest.approx(-g.search_height)
    assert c.wave_offs == 0
    c.update(Feedback(t=8.0, R=np.eye(3), xi=pos, v=ZERO, valid=True, time_since_bearing=0.0), np.eye(3))
    assert not np.allclose(c.ref, [pos[0], pos[1], -g.search_height])  # moving again


def test_feedforward_ignores_an_invalid_relative_attitude() -> None:
    """Before the estimate is valid the gravity feed-forward does not go through R_hat (an unconverged relative
    attitude would tilt it); once valid it does (f_L = a_rel + Q_hat R_hat^T a_T)."""
    from relnav.landing.guidance import Feedback
    from relnav.lie import rot_x

    pos = np.array([5.0, 0.0, -6.0])
    R_bad = rot_x(math.radians(20.0))  # 20 deg of relative-attitude error
    fs = {}
    for valid in (False, True):
        # approaching so slowly that the PID term vanishes: what is left is the feed-forward
        c = _controller_at(pos, "approach", GuidanceParams(approach_speed=1e-9))
        c.update(Feedback(t=0.0, R=R_bad, xi=pos, v=ZERO, valid=valid, time_since_bearing=0.0), np.eye(3))
        fs[valid] = c.f_L.copy()
    tilt = {k: math.degrees(math.atan2(math.hypot(f[0], f[1]), -f[2])) for k, f in fs.items()}
    assert tilt[False] < 0.5  # at its reference: no 20 deg feed-forward tilt
    assert tilt[True] > 15.0


def test_short_landing_truth_feedback_is_deterministic() -> None:
    sc = _short()
    a = run_landing(sc, "truth", seed=5)
    b = run_landing(sc, "truth", seed=5)
    assert a.touched_down and a.success and a.reason == "touchdown"
    assert a.position_error_m < 0.3 and 0.0 < a.vertical_speed_mps < 1.0 and a.attitude_mismatch_deg < 10.0
    assert a.metrics() == b.metrics()
    c = run_landing(sc, "truth", seed=6)
    assert c.metrics() != a.metrics()  # the seed matters (deck phase, sensors, start)


def test_short_landing_relnav_in_the_loop() -> None:
    sc = _short()
    r = run_landing(sc, "relnav", seed=1)
    assert r.touched_down and r.success, r.metrics()
    s = r.series
    err = s["pos_err"][np.isfinite(s["pos_err"])]
    assert err.size > 10 and err[-1] < 0.5  # the estimator really ran and stayed accurate to touchdown
    assert np.any(s["bearing_seen"]) and np.any(s["normal_seen"])


def test_short_landing_with_rendered_images() -> None:
    """--images: every capture is rendered and goes through detect + measure (pad layout Pad.landing(1.5)); the
    measured bearings agree with the truth and the vehicle lands on them (truth feedback keeps the test short
    and deterministic; the observer runs alongside on the image measurements)."""
    pytest.importorskip("cv2")
    sc = dataclasses.replace(_short(), sensors=dataclasses.replace(_short().sensors, vision_rate=10.0))
    r = run_landing(sc, "relnav", seed=1, images=True, truth_feedback=True)
    assert r.touched_down and r.success, r.metrics()
    s = r.series
    assert s["bearing_seen"].mean() > 0.5 and s["normal_seen"].mean() > 0.3
    err = s["pos_err"][np.isfinite(s["pos_err"])]
    assert err[-1] < 0.5  # the observer on image measurements tracked the truth to touchdown


def test_campaign_summary_keys_and_worker_independence(tmp_path: Path) -> None:
    sc = _short()
    r1 = run_campaign(sc, "truth", runs=2, seed=4, workers=1, record=False)
    r2 = run_campaign(sc, "truth", runs=2, seed=4, workers=2, record=False)
    s1, s2 = r1.summary(), r2.summary()
    for k in ("runs", "seed", "scenario", "estimator", "success_rate", "touchdown", "time_to_land_s", "wave_offs"):
        assert k in s1
    assert set(s1["touchdown"]) == set(TOUCHDOWN_KEYS)
    assert s1["runs"] == 2 and s1["seed"] == 4 and s1["estimator"] == "truth"
    p = s1["touchdown"]["position_error_m"]
    assert p is not None and p[0] <= p[1] <= p[2]
    assert s1["per_run"] == s2["per_run"]
    json.dumps(s1)  # serialisable


# -------------------------------------------------------------------------------------------- CLI


def _cli(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "relnav.cli", "land", *argv], capture_output=True, text=True, timeout=120
    )


def test_cli_list_and_errors(tmp_path: Path) -> None:
    r = _cli("--list")
    assert r.returncode == 0 and all(n in r.stdout for n in ("ship-ss4", "truck", "rover-turning"))
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "ship-ss4"\n[vehicle]\nmass = "heavy"\n')
    for argv, needle in [
        (("--runs", "0"), "--runs"),
        (("--scenario", "nope"), "nope"),
        (("--scenario", str(bad)), "vehicle.mass"),
        (("--estimator", "kalman"), "kalman"),
        (("--workers", "0"), "--workers"),
    ]:
        r = _cli(*argv, "--out", str(tmp_path / "o"))
        assert r.returncode == 2, argv
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("relnav: error:") and needle in lines[0], r.stderr


def test_cli_writes_summary(tmp_path: Path) -> None:
    f = tmp_path / "tiny.toml"
    f.write_text('base = "ship-ss4"\ntime_limit = 3.0\n')
    out = tmp_path / "out"
    r = _cli("--scenario", str(f), "--runs", "1", "--estimator", "truth", "--no-plot", "--quiet", "--out", str(out))
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["runs"] == 1 and s["scenario"] == "tiny" and s["success_rate"] == 0.0  # 3 s cannot be enough
    assert s["outcomes"] == {"time limit": 1} and s["touchdown"]["position_error_m"] is None


def test_image_capture_corrects_the_rolling_shutter_with_the_onboard_motion() -> None:
    """``_image_capture`` renders with the true motion and, given the on-board motion (the estimate's v, the
    measured rates), corrects the rolling shutter: on close, fast frames (2 m, 1.5 m/s sideways, 0.6 rad/s roll)
    the normal is nearer the truth than uncorrected in most frames and on the median (measured, 6 frames:
    0.20-0.35 deg against 0.39-0.95 deg; f = 201 px, so the corner noise is a larger share than at 550 px)."""
    pytest.importorskip("cv2")
    from relnav.landing.loop import _image_camera, _image_capture
    from relnav.vision import true_bearing_normal

    sn = _short().sensors
    cam, pad = _image_camera(sn)
    v, wB, wT = np.array([1.5, 0.0, 0.3]), np.array([0.6, 0.0, 0.0]), np.zeros(3)
    e0, e1 = [], []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        xi = np.array([0.3, -0.2, -2.0]) + rng.normal(scale=0.1, size=3)  # pad below the camera (body z down)
        R = np.eye(3)
        _, eta = true_bearing_normal(cam, R, xi)
        plain = _image_capture(cam, pad, R, xi, v, wB, wT, eta, np.random.default_rng(100 + seed), 0.02)
        fixed = _image_capture(
            cam, pad, R, xi, v, wB, wT, eta, np.random.default_rng(100 + seed), 0.02, onboard=(v, wB, wT)
        )
        assert plain is not None and fixed is not None and plain[1] is not None and fixed[1] is not None
        e0.append(math.degrees(math.acos(min(1.0, float(plain[1] @ eta)))))
        e1.append(math.degrees(math.acos(min(1.0, float(fixed[1] @ eta)))))
    assert np.median(e1) < 0.5 * np.median(e0), (e0, e1)
    assert sum(a < b for a, b in zip(e1, e0)) >= 5, (e0, e1)
