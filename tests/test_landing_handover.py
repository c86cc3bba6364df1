"""The start of a vector landing (issue 30, ship-ss4 failures on development seeds).

* A hand-over relative attitude tilted by 10-19 deg puts ``g sin(error)`` into the observer's velocity model
  before the first normal (the start is 12-13 m from the pad, beyond the normals' 10 m): levelling it with both
  IMUs' specific forces (``[initial] level_handover``, now the default) removes the tilt part; the platform's
  specific force is averaged over ``level_window`` (one 10 ms block on the truck's road vibration is tens of
  degrees off the vertical).
* A start with the pad just outside the camera's view searched (held and climbed) on an estimate that
  dead-reckoned off and never found the pad: the approach now flies on the hand-over until the first bearing
  (``[guidance] approach_before_first_bearing``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from relnav.landing.guidance import Controller, Feedback, GuidanceParams
from relnav.landing.loop import run_landing
from relnav.landing.scenarios import InitialCondition, get_scenario

#: ship-ss4, development campaign seed 100 (never the reported test seed 0), run 5: 19 deg of hand-over error
DEV_SEED, DEV_RUNS, RUN = 100, 100, 5


def test_level_handover_is_the_default() -> None:
    assert InitialCondition().level_handover


def test_levelled_handover_keeps_the_early_velocity_estimate() -> None:
    """Run 5 (missed the deck with the earlier guidance): unlevelled, the 19 deg hand-over tilt ran the velocity
    estimate 3.9 m/s off within 8 s (``g sin 19 deg`` = 3.2 m/s^2 until the first normal); levelled, 1.5 m/s."""
    sc = get_scenario("ship-ss4")
    seed = np.random.SeedSequence(DEV_SEED).spawn(DEV_RUNS)[RUN]
    out = {}
    for level in (True, False):
        s = dataclasses.replace(sc, initial=dataclasses.replace(sc.initial, level_handover=level))
        ser = run_landing(s, "relnav", seed=seed, run=RUN, stop_at=8.0).series
        out[level] = (float(np.nanmax(ser["vel_err"])), float(ser["att_err"][np.isfinite(ser["att_err"])][0]))
    assert out[False][1] > 15.0 > 5.0 > out[True][1], out  # the hand-over's relative attitude error [deg]
    assert out[False][0] > 2.0 * out[True][0], out


@pytest.mark.parametrize("scenario", ["truck", "ship-ss4", "ship-ss5"])
def test_levelling_averages_the_platform_specific_force(scenario: str) -> None:
    """The levelling uses the platform's specific force averaged over ``level_window`` (0.5 s): on the truck a
    single 10 ms block is dominated by the 3-12 Hz road vibration, and levelling with it tilted the hand-over by
    20-122 deg on development seed 100 (5 of 20 runs then missed the deck); averaged, the levelled tilt error is
    within 3 deg on every deck here, the hand-over's own being up to 19 deg."""
    from relnav.landing import loop as L

    sc = get_scenario(scenario)
    e3 = np.array([0.0, 0.0, 1.0])
    before, after = [], []
    for ss in np.random.SeedSequence(DEV_SEED).spawn(10):
        world, r_init = L._world(sc, ss)
        start = L._start(sc, world.deck, world.wind[0], r_init)
        R_true = L._rel_truth(world.deck, 0, start.state)[0]
        for R_hat, out in ((start.R_hat, before), (L._level_handover(sc, world, start).R_hat, after)):
            out.append(math.degrees(math.acos(float(np.clip((R_hat.T @ e3) @ (R_true.T @ e3), -1.0, 1.0)))))
    assert max(after) < 3.0 < max(before), (before, after)


def test_level_window_must_be_positive() -> None:
    with pytest.raises(ValueError, match="level_window"):
        InitialCondition(level_window=0.0)


def test_approach_flies_on_the_handover_until_the_pad_is_first_seen() -> None:
    """Before any bearing (``time_since_bearing`` infinite) the approach moves its reference towards the hover
    point on the hand-over estimate; once the pad has been seen and is then lost it searches (holds the
    horizontal reference and climbs) as before."""
    g = GuidanceParams()
    assert g.approach_before_first_bearing
    pos = np.array([-11.0, 0.0, -6.4])
    c = Controller(g, 1.5, 35.0, 0.02)
    c.target_imu(0.01, np.array([0.0, 0.0, -9.81]))  # a level, unaccelerated platform
    for k in range(50):  # 1 s, never seen
        c.update(
            Feedback(t=0.02 * k, R=np.eye(3), xi=pos, v=np.zeros(3), valid=False, time_since_bearing=math.inf),
            np.eye(3),
        )
    assert c.phase == "approach" and c.ref[0] > pos[0] + 1.5  # flew ~2 m towards the pad
    x_seen = c.ref[0]
    for k in range(50, 100):  # seen once, then lost for longer than lost_timeout
        c.update(
            Feedback(t=0.02 * k, R=np.eye(3), xi=pos, v=np.zeros(3), valid=False, time_since_bearing=1.0), np.eye(3)
        )
    assert c.ref[0] == pytest.approx(x_seen) and c.ref[2] < pos[2]  # holds, climbs


def test_start_with_the_pad_out_of_view_finds_it() -> None:
    """ship-ss4 development seed 100, run 44 starts 11.2 m behind and 6.4 m above the pad: 50.5 deg off the
    camera axis, just outside the 50 deg cone.  Searching from the start it held and climbed on an estimate that
    dead-reckoned off (1.3 deg of levelled tilt: 0.2 m/s^2), never saw the pad and missed the deck; approaching
    on the hand-over it sees the pad within 2 s and lands."""
    sc = get_scenario("ship-ss4")
    seed = np.random.SeedSequence(DEV_SEED).spawn(DEV_RUNS)[44]
    out = {}
    for approach in (True, False):
        s = dataclasses.replace(sc, guidance=dataclasses.replace(sc.guidance, approach_before_first_bearing=approach))
        out[approach] = run_landing(s, "relnav", seed=seed, run=44)
    seen = {k: np.flatnonzero(r.series["bearing_seen"]) for k, r in out.items()}
    assert out[True].success and out[True].series["t"][seen[True][0]] < 3.0
    assert not out[False].success and seen[False].size == 0
