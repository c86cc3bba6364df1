"""Image landings that land (issue 30): the guidance and camera changes that keep the pad in view, each with
a unit test of the property and a regression on the ship-ss4 image run (campaign seed 0) that showed it."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from relnav.landing.guidance import Controller, Feedback, GuidanceParams

GRAVITY = 9.81
ZERO = np.zeros(3)


def _controller(params: GuidanceParams, phase: str, ref: np.ndarray) -> Controller:
    c = Controller(params, mass=1.5, max_tilt_deg=35.0, control_dt=0.02)
    c.target_imu(0.01, np.array([0.0, 0.0, -GRAVITY]))
    c.phase, c.ref, c.ref_v = phase, ref.copy(), np.zeros(3)
    return c


def _fb(t: float, xi: np.ndarray, valid: bool = True, since: float = 0.0) -> Feedback:
    return Feedback(t=t, R=np.eye(3), xi=xi, v=ZERO, valid=valid, time_since_bearing=since)


@pytest.mark.parametrize("anti_windup", [True, False])
def test_integrator_holds_while_the_pad_is_lost_or_the_pid_saturates(anti_windup: bool) -> None:
    """Conditional integration: with the pad out of view (a dead-reckoned error) or the PID saturated (an
    approach's error) the integrator does not move; with the pad tracked and a small error it does."""
    g = GuidanceParams(anti_windup=anti_windup)
    hover = np.array([0.0, 0.0, -g.hover_height])
    moved = {}
    for case, (off, since) in {"lost": (0.3, 1.0), "saturated": (6.0, 0.0), "tracked": (0.3, 0.0)}.items():
        c = _controller(g, "approach", hover)
        for k in range(50):  # 1 s
            c.update(_fb(0.02 * k, hover + np.array([off, 0.0, 0.0]), since=since), np.eye(3))
        moved[case] = float(np.linalg.norm(c.integ))
    assert moved["tracked"] > 0.1
    if anti_windup:
        assert moved["lost"] == 0.0 and moved["saturated"] == 0.0
    else:  # the former behaviour: it winds up in both
        assert moved["lost"] > 0.1 and moved["saturated"] > 1.0


def test_pitch_limited_until_the_estimate_is_valid() -> None:
    """With ``max_accel_unconverged`` (opt-in; inf by default) the horizontal specific force (the lean) stays
    within it before the estimate is valid; once valid the PID may use ``max_accel``."""
    assert GuidanceParams().max_accel_unconverged == math.inf
    g = GuidanceParams(max_accel_unconverged=1.5)
    far = np.array([-10.0, 2.0, -7.0])
    lean = {}
    for valid in (False, True):
        c = _controller(g, "approach", np.array([0.0, 0.0, -g.hover_height]))
        c.update(_fb(0.0, far, valid=valid), np.eye(3))
        lean[valid] = math.hypot(c.f_L[0], c.f_L[1])
    assert lean[False] == pytest.approx(g.max_accel_unconverged, rel=1e-6)
    assert lean[True] > g.max_accel_unconverged + 1.0


def test_long_image_side_is_along_the_approach() -> None:
    """The rendered camera's long side (58 deg half-angle) lies along the body x axis: a pad 54 deg ahead of
    the camera axis is in the image with it and not with the short side forward."""
    from relnav.landing.loop import _image_camera
    from relnav.landing.scenarios import LandingSensors

    sn = LandingSensors()
    assert sn.image_long_side_forward
    tilt = math.radians(sn.camera_tilt_deg)
    a = tilt + math.radians(54.0)  # from the body z axis towards body x
    X_B = 10.0 * np.array([math.sin(a), 0.0, math.cos(a)]) + np.asarray(sn.p_BC)
    seen = {}
    for forward in (True, False):
        cam, _ = _image_camera(dataclasses.replace(sn, image_long_side_forward=forward))
        X_C = cam.R_BC.T @ (X_B - cam.p_BC)
        uv, front = cam.project_camera_points(X_C[None, :])
        seen[forward] = bool(front[0] and cam.in_image(uv, 0.0)[0])
    assert seen == {True: True, False: False}


class _PeakIntegral(Controller):
    """The controller, recording the largest integral acceleration it commanded (any axis) [m/s^2]."""

    peak = 0.0

    def update(self, fb: Feedback | None, Q_hat: np.ndarray) -> None:
        super().update(fb, Q_hat)
        _PeakIntegral.peak = max(_PeakIntegral.peak, float(np.max(np.abs(self.integ))) * self.p.k_i)


def _seed0_run(i: int, seconds: float, old: bool, anti_windup: bool | None = None, **sensors: Any) -> Any:
    from relnav.landing.loop import run_landing
    from relnav.landing.scenarios import get_scenario

    # issue 30's second-round defaults, where these runs were measured (the third round's feed-forwards,
    # levelled hand-over and approach before the first bearing change the flights the regressions describe)
    sc = get_scenario("ship-ss4")
    g = dataclasses.replace(
        sc.guidance, spiral_feedforward=False, drag_feedforward_tau=0.0, approach_before_first_bearing=False
    )
    sc = dataclasses.replace(sc, initial=dataclasses.replace(sc.initial, level_handover=False))
    sn = dataclasses.replace(sc.sensors, **sensors)
    if old:  # as before: short image side forward, integrator always on
        sn = dataclasses.replace(sn, image_long_side_forward=False)
        g = dataclasses.replace(g, anti_windup=False)
    if anti_windup is not None:
        g = dataclasses.replace(g, anti_windup=anti_windup)
    sc = dataclasses.replace(sc, sensors=sn, guidance=g)
    return run_landing(sc, "relnav", np.random.SeedSequence(0).spawn(20)[i], run=i, images=True, stop_at=seconds)


def _horizontal(r: Any) -> np.ndarray:
    return np.hypot(r.series["p_rel"][:, 0], r.series["p_rel"][:, 1])


def test_run0_keeps_the_pad_in_view_with_the_long_side_forward() -> None:
    """Regression, ship-ss4 image run 0 (seed 0) with the normal gated at 8 m (the variant that "never
    finished"): leaning into the approach the pad left the image's short side, the estimate dead-reckoned 8 m
    off, and the onboard filter, 2 s at 20-27 deg of lean, took the thrust axis for the vertical (14 deg of
    error): the vehicle overshot the pad to 15 m beyond it.  With the long side forward the pad stays in view
    and the vehicle closes in from its 9.7 m start."""
    old = _seed0_run(0, 8.0, True, image_normal_max_range=8.0)
    new = _seed0_run(0, 8.0, False, image_normal_max_range=8.0)
    assert _horizontal(old).max() > 12.0 and float(np.nanmax(old.series["pos_err"])) > 5.0
    start = float(_horizontal(new)[0])
    assert _horizontal(new).max() < start + 0.5 and float(np.nanmax(new.series["pos_err"])) < 2.0


def test_run0_integrator_does_not_wind_up(monkeypatch: pytest.MonkeyPatch) -> None:
    """Regression, ship-ss4 image run 0 (seed 0, the defaults): integrating through the approach and the
    searches wound the PID's integrator to its 2.5 m/s^2 limit and held the vehicle 17 m off the pad at 10 s
    (it landed at 48 s); with conditional integration it is within a few metres of the pad (landed at 23 s)."""
    import relnav.landing.loop as loop

    monkeypatch.setattr(loop, "Controller", _PeakIntegral)
    out = {}
    for aw in (False, True):
        _PeakIntegral.peak = 0.0
        r = _seed0_run(0, 10.0, False, anti_windup=aw)
        out[aw] = (_PeakIntegral.peak, float(_horizontal(r)[-1]))
    assert out[False][0] > 2.4 and out[False][1] > 8.0, out
    assert out[True][0] < 1.5 and out[True][1] < 3.0, out


@pytest.mark.parametrize("gate", [1.5, math.inf])
def test_attitude_filter_is_not_fooled_by_a_commanded_lean(gate: float) -> None:
    """Leaning 20 deg at constant height the accelerometer reads the thrust along the body -z axis
    (``|a| = g / cos 20 deg``, inside the ``|a|`` gate).  Without the manoeuvre gate the filter takes the thrust
    axis for the vertical within seconds; with the commanded acceleration (``g tan 20 deg``) beyond the gate
    it holds the attitude on the gyro."""
    from relnav.landing.attitude import AttitudeFilter, AttitudeFilterParams
    from relnav.lie import rot_y

    Q = rot_y(math.radians(20.0))  # leaning; constant
    a_B = np.array([0.0, 0.0, -GRAVITY / math.cos(math.radians(20.0))])  # thrust only: what the IMU measures
    f = AttitudeFilter(Q, AttitudeFilterParams(maneuver_gate=gate))
    rng = np.random.default_rng(2)
    for _ in range(600):  # 3 s at 200 Hz
        f.update(0.005, rng.normal(scale=1e-3, size=3), a_B + rng.normal(scale=0.02, size=3), maneuver=3.57)
    err = f.tilt_error_deg(Q)
    if math.isfinite(gate):
        assert err < 1.0
    else:
        assert err > 10.0


def test_flying_the_same_seed_sequence_twice_draws_the_same_world() -> None:
    """``run_landing(seed=ss)`` is a function of ``ss``: it used to ``ss.spawn(7)``, which advances the
    sequence, so a second flight on the same object drew another world (ablations that reused a campaign's
    children compared different worlds)."""
    from relnav.landing.loop import run_landing
    from relnav.landing.scenarios import get_scenario

    sc = get_scenario("ship-ss4")
    ss = np.random.SeedSequence(0).spawn(3)[2]
    a = run_landing(sc, "truth", ss, stop_at=1.0)
    b = run_landing(sc, "truth", ss, stop_at=1.0)
    np.testing.assert_array_equal(a.series["p_rel"], b.series["p_rel"])
    fresh = run_landing(sc, "truth", np.random.SeedSequence(0).spawn(3)[2], stop_at=1.0)
    np.testing.assert_array_equal(a.series["p_rel"], fresh.series["p_rel"])  # as a fresh child: the same seeds
    other = run_landing(sc, "truth", np.random.SeedSequence(0).spawn(3)[1], stop_at=1.0)
    assert not np.array_equal(a.series["p_rel"], other.series["p_rel"])
