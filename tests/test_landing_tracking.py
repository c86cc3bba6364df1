"""The controller's own tracking error in the descent (issue 30, touchdown spread): the closing cone of the
excitation reference is fed forward, and the drag the accelerometer reads is made up by the thrust at once.

Measured on ship-ss4, development seed 100 (40 truth-fed runs): without the cone's closing rate in the reference
the vehicle lagged it by 0.26-0.45 m when the final descent began, and that lag was the truth loop's 0.12 m median
touchdown error; with it 0.06-0.17 m.  Without the drag feed-forward the integrator carried 0.3-0.6 m/s^2 of drag
at touchdown (poles -0.55 +- 0.13j: it converges in seconds).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from relnav.landing.guidance import Controller, Feedback, GuidanceParams
from relnav.landing.loop import run_landing
from relnav.landing.scenarios import get_scenario
from relnav.landing.vehicle import GRAVITY, VehicleParams, VehicleState, specific_force, step, trim

#: a development-seed run (campaign seed 100, never the reported test seed 0)
DEV_RUN = np.random.SeedSequence(100).spawn(40)[0]


def _descending(params: GuidanceParams, height: float) -> Controller:
    c = Controller(params, 1.5, 35.0, 0.02)
    c.phase = "descend"
    c.ref = np.array([0.0, 0.0, -height])
    c.ref_v = np.array([0.0, 0.0, params.descent_rate])
    return c


@pytest.mark.parametrize("height", [3.5, 2.0, 1.2])
def test_spiral_reference_velocity_and_acceleration_are_its_derivatives(height: float) -> None:
    """While the cone closes (radius 0.25 (h - 0.6) < 1 m) the reference's velocity and acceleration are the
    time derivatives of its position (central differences along the descent): the closing rate is in them."""
    g = GuidanceParams()
    c = _descending(g, height)
    t, dt = 3.7, 1e-4

    def at(tt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ref = c.ref + c.ref_v * (tt - t)
        return c._with_spiral(tt, ref, c.ref_v)

    p0, v0, a0 = at(t)
    pm, vm, _ = at(t - dt)
    pp, vp, _ = at(t + dt)
    np.testing.assert_allclose(v0, (pp - pm) / (2 * dt), atol=1e-6)
    np.testing.assert_allclose(a0, (vp - vm) / (2 * dt), atol=1e-5)
    # the closing rate is not negligible: 0.25 x 0.6 m/s inwards
    radial = (p0 - c.ref)[:2] / np.linalg.norm((p0 - c.ref)[:2])
    assert float(radial @ v0[:2]) == pytest.approx(-g.spiral_slope * g.descent_rate, rel=1e-9)


def test_spiral_feedforward_off_is_the_old_reference() -> None:
    """``spiral_feedforward = false`` keeps the earlier reference (no radial velocity): the ablation."""
    c = _descending(GuidanceParams(spiral_feedforward=False), 2.0)
    p, v, _ = c._with_spiral(1.0, c.ref, c.ref_v)
    radial = (p - c.ref)[:2] / np.linalg.norm((p - c.ref)[:2])
    assert abs(float(radial @ v[:2])) < 1e-12


def test_truth_loop_is_on_the_pad_axis_when_the_final_descent_begins() -> None:
    """Truth-fed ship-ss4 landing (development seed): at the first instant of the final descent (0.9 m) the
    vehicle is within 0.2 m of the pad axis (the reference's cone is 0.075 m there); without the cone's closing
    rate it was 0.26 m or more off on every one of the 40 runs, and 0.39 m on this one."""
    sc = get_scenario("ship-ss4")
    out = {}
    for ff in (True, False):
        s = dataclasses.replace(sc, guidance=dataclasses.replace(sc.guidance, spiral_feedforward=ff))
        r = run_landing(s, "truth", seed=DEV_RUN, run=0)
        assert r.success
        ser = r.series
        i = int(np.flatnonzero(ser["phase"] == 6)[0])  # PHASES.index("final")
        out[ff] = float(np.hypot(*ser["p_rel"][i, :2]))
    assert out[True] < 0.2 < out[False]


def _hover_in_wind(tau: float, wind: np.ndarray, seconds: float = 5.0) -> tuple[float, float]:
    """A vehicle holding a hover point above a static level pad with truth feedback (no excitation circle),
    trimmed for still air when a steady wind sets in: the largest horizontal offset from the point after the
    first 0.5 s, and the integrator's share of the command at the end [m/s^2]."""
    vp = VehicleParams()
    g = GuidanceParams(spiral_radius=0.0, hover_hold=1e9, drag_feedforward_tau=tau)
    c = Controller(g, vp.mass, vp.max_tilt_deg, 0.02)
    hover = np.array([0.0, 0.0, -g.hover_height])
    Q0, thrust0 = trim(vp, np.zeros(3), np.zeros(3), yaw=0.0)
    s = VehicleState(t=0.0, p=hover.copy(), v=np.zeros(3), Q=Q0, omega=np.zeros(3), thrust=thrust0)
    c.phase, c.ref = "hover", hover.copy()
    h, worst = 0.005, 0.0
    a_T = np.array([0.0, 0.0, -GRAVITY])
    for k in range(int(seconds / h)):
        t = k * h
        c.uav_accel(h, specific_force(vp, s, wind))
        if k % 2 == 0:
            c.target_imu(0.01, a_T)
        if k % 4 == 0:
            fb = Feedback(t=t, R=s.Q, xi=s.Q.T @ s.p, v=s.Q.T @ s.v, valid=True, time_since_bearing=0.0)
            c.update(fb, s.Q)
        thrust, rates = c.command(s.Q)
        s = step(vp, s, h, thrust, rates, wind)
        if t > 0.5:
            worst = max(worst, float(np.hypot(*(s.p - hover)[:2])))
    return worst, float(np.linalg.norm(g.k_i * c.integ[:2]))


def test_drag_feedforward_holds_the_hover_point_in_a_wind() -> None:
    """A 4 m/s wind (0.4 m/s^2 of drag on the 1.5 kg vehicle): with the body x, y accelerometer reading fed
    forward the vehicle stays within 0.1 m of its hover point and the integrator carries almost nothing; with
    the integrator alone it is pushed 0.15 m or more off and the integrator ends up carrying the drag."""
    wind = np.array([4.0, -1.0, 0.0])
    drag = VehicleParams().drag / VehicleParams().mass * float(np.hypot(*wind[:2]))
    off_ff, integ_ff = _hover_in_wind(0.3, wind)
    off_i, integ_i = _hover_in_wind(0.0, wind)
    assert off_ff < 0.1 < 0.15 < off_i
    assert integ_ff < 0.25 * drag < 0.5 * drag < integ_i


def test_drag_feedforward_rejects_a_negative_time_constant() -> None:
    with pytest.raises(ValueError, match="drag_feedforward_tau"):
        GuidanceParams(drag_feedforward_tau=-1.0)
    assert math.isfinite(GuidanceParams().drag_feedforward_tau)
