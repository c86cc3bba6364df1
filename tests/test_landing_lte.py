"""``--estimator lte`` (PX4-structure landing target estimator), the rangefinder, Clopper-Pearson intervals,
``--scheduler`` (Dask), and the harder decks ``ship-ss5`` and ``truck-braking``."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from relnav.errors import ConfigError
from relnav.landing.deck import Maneuver
from relnav.landing.guidance import GuidanceParams
from relnav.landing.loop import run_landing
from relnav.landing.lte import AxisKF, LTEEstimator, LTEParams, deck_range
from relnav.landing.montecarlo import clopper_pearson, format_summary, run_campaign
from relnav.landing.scenarios import BUILTIN, InitialCondition, get_scenario, load_toml
from relnav.lie import exp_so3, rot_x

G = 9.81


def _short(name: str = "ship-ss4") -> object:
    sc = BUILTIN[name]
    g = dataclasses.replace(GuidanceParams(), hover_height=3.0, hover_hold=0.5)
    ic = InitialCondition(
        position=(-2.0, 0.0, -4.0), position_std=(0.3, 0.3, 0.2), xi_std=0.3, v_std=0.1, attitude_std_deg=2.0
    )
    return dataclasses.replace(sc, name="short", guidance=g, initial=ic, time_limit=30.0)


# ------------------------------------------------------------------------------------------ the filter


def test_axis_kf_tracks_a_driven_double_integrator_and_gates_outliers() -> None:
    """Known input acceleration, noisy position measurements: the estimate converges to the truth, the
    covariance stays symmetric positive definite and shrinks, and a 5 m outlier is rejected by the gate."""
    rng = np.random.default_rng(0)
    dt, sig = 0.01, 0.05
    kf = AxisKF.init(1.0, 0.0, 1.0, 1.0)
    r, rd = 0.0, 0.5
    for k in range(3000):
        u = math.sin(0.01 * k)
        r, rd = r + rd * dt + 0.5 * u * dt * dt, rd + u * dt
        kf = kf.predict(dt, u, 0.01)
        if k % 3 == 0:
            kf, ok, _ = kf.update(r + sig * rng.standard_normal(), sig * sig, gate=25.0)
        assert np.allclose(kf.P, kf.P.T) and np.all(np.linalg.eigvalsh(kf.P) > 0)
    assert abs(kf.x[0] - r) < 3 * sig and abs(kf.x[1] - rd) < 0.1
    assert kf.P[0, 0] < 0.01 * 1.0
    same, ok, nis = kf.update(r + 5.0, sig * sig, gate=25.0)
    assert not ok and nis > 25.0 and same is kf


def _hover_lte(mode: str, target_speed: float, seconds: float = 20.0) -> tuple[LTEEstimator, np.ndarray]:
    """A vehicle flying level at 6 m above a target moving north at ``target_speed`` (the vehicle with it),
    the target 1.2 m ahead and 0.7 m to the right; noisy bearings at 30 Hz, rangefinder at 50 Hz."""
    rng = np.random.default_rng(1)
    p_BC = np.array([0.1, 0.0, 0.1])
    offset = np.array([1.2, 0.7, 6.0])  # target relative to the vehicle, NED
    Q = np.eye(3)
    xi0 = -offset + rng.normal(scale=0.5, size=3)
    est = LTEEstimator(LTEParams(mode=mode, acc_unc=1.0, meas_unc=5e-4), p_BC, xi0, np.zeros(3))
    acc_B = Q.T @ np.array([0.0, 0.0, -G])  # level, unaccelerated
    v_vehicle = np.array([target_speed, 0.0, 0.0])
    for k in range(int(seconds * 100)):
        t = 0.01 * k
        est.add_onboard(t, Q, acc_B, v_vehicle + rng.normal(scale=0.05, size=3))
        if k % 2 == 0:
            est.add_range(t, 6.0 + 0.02 * rng.standard_normal(), 0.02)
        if k % 3 == 0:
            cam = -offset + Q.T @ p_BC  # pad -> camera (body = NED here)
            y = cam / np.linalg.norm(cam)
            y = exp_so3(rng.normal(scale=0.003, size=3)) @ y
            est.add_vision(t, y, None)
    return est, offset


def test_lte_moving_mode_converges_on_the_target_and_has_no_relative_attitude() -> None:
    est, offset = _hover_lte("moving", target_speed=5.0)
    e = est.estimate(est.t)
    assert e is not None
    R, xi, v, valid = e
    assert R is None and valid
    assert np.linalg.norm(-xi - offset) < 0.1  # xi = vehicle relative to the pad
    assert np.linalg.norm(v) < 0.1  # flying along with the target
    assert est.accepted > 100


def test_lte_static_mode_is_wrong_on_a_moving_target() -> None:
    """The stationary mode takes the relative velocity as minus the vehicle's own: with the target (and the
    vehicle) at 5 m/s it believes the pad recedes at 5 m/s; on a stationary target it agrees with the moving
    mode."""
    est, offset = _hover_lte("static", target_speed=5.0)
    _, xi, v, _ = est.estimate(est.t)
    assert abs(v[0] - 5.0) < 0.5  # its relative velocity is the vehicle's ground speed
    assert est.rejected > 0 or np.linalg.norm(-xi - offset) > 0.3  # and it cannot track the pad
    est0, offset0 = _hover_lte("static", target_speed=0.0)
    _, xi0, v0, _ = est0.estimate(est0.t)
    assert np.linalg.norm(-xi0 - offset0) < 0.1 and np.linalg.norm(v0) < 0.1


def test_lte_params_are_checked() -> None:
    with pytest.raises(ValueError, match="mode"):
        LTEParams(mode="parked")
    with pytest.raises(ValueError, match="acc_unc"):
        LTEParams(acc_unc=0.0)
    with pytest.raises(ValueError, match="meas_unc"):
        LTEParams(meas_unc=float("nan"))


def test_deck_range_along_the_body_axis() -> None:
    """Level vehicle 5 m above a level deck: 5 m; rolled by 20 deg: 5 / cos 20; a deck rolled by 10 deg under a
    level vehicle 1 m to the side of the pad: the plane's height there."""
    pB, pT = np.array([0.0, 0.0, -5.0]), np.zeros(3)
    assert deck_range(pB, np.eye(3), pT, np.eye(3)) == pytest.approx(5.0)
    assert deck_range(pB, rot_x(math.radians(20)), pT, np.eye(3)) == pytest.approx(5.0 / math.cos(math.radians(20)))
    a = math.radians(10)
    r = deck_range(np.array([0.0, 1.0, -5.0]), np.eye(3), pT, rot_x(a))
    assert r == pytest.approx(5.0 - math.tan(a) * 1.0, abs=1e-9) or r == pytest.approx(5.0 + math.tan(a), abs=1e-9)
    assert deck_range(pB, rot_x(math.radians(120)), pT, np.eye(3)) == math.inf  # beam pointing up


# ------------------------------------------------------------------------------------------ in the loop


def test_short_landing_with_lte_in_the_loop() -> None:
    """The lte flies the vehicle onto the ship deck (seed 1): it estimates no relative attitude (NaN in the
    record), its position error at touchdown is small, and the other estimators' world is unchanged by the
    rangefinder's stream (the truth run is the same as before the rangefinder existed: deterministic)."""
    sc = _short()
    r = run_landing(sc, "lte", seed=1)
    assert r.touched_down and r.success, r.metrics()
    s = r.series
    err = s["pos_err"][np.isfinite(s["pos_err"])]
    assert err.size > 10 and err[-1] < 0.3
    assert np.all(np.isnan(s["att_err"]))


def test_lte_static_mode_fails_on_the_moving_ship() -> None:
    sc = _short()
    r = run_landing(sc, "lte-static", seed=1, record=False)
    assert not r.success


def test_lte_on_the_onboard_attitude_does_not_land() -> None:
    """With the complementary filter's attitude (no GNSS: the attitude relnav's vehicle has) the NED acceleration
    is wrong by g times the filter's tilt error in accelerated flight, the dead-reckoned relative velocity runs
    away, and the lte does not land; relnav on the same sensors does (test_short_landing_relnav_in_the_loop)."""
    sc = dataclasses.replace(_short(), lte={"attitude": "onboard"})
    r = run_landing(sc, "lte", seed=1)
    assert not r.success
    assert np.nanmax(r.series["vel_err"]) > 1.0
    with pytest.raises(ValueError, match="attitude"):
        LTEParams(attitude="gps")


def test_lte_table_in_toml(tmp_path: Path) -> None:
    f = tmp_path / "l.toml"
    f.write_text('base = "ship-ss4"\n[lte]\nacc_unc = 2.5\nmode = "static"\n')
    sc = load_toml(f)
    assert sc.lte == {"acc_unc": 2.5, "mode": "static"} and sc.lte_params().acc_unc == 2.5
    f.write_text('base = "ship-ss4"\n[lte]\nacc_uncertainty = 2.5\n')
    with pytest.raises(ConfigError, match="lte.acc_uncertainty"):
        load_toml(f)
    f.write_text('base = "ship-ss4"\n[lte]\nacc_unc = -1.0\n')
    with pytest.raises(ConfigError, match="acc_unc"):
        load_toml(f)


# ------------------------------------------------------------------------------------------ statistics


@pytest.mark.parametrize(("k", "n"), [(0, 10), (3, 10), (10, 10), (197, 200), (985, 1000)])
def test_clopper_pearson_matches_scipy_exact(k: int, n: int) -> None:
    from scipy.stats import binomtest

    lo, hi = clopper_pearson(k, n)
    ref = binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    assert lo == pytest.approx(ref.low, abs=1e-9) and hi == pytest.approx(ref.high, abs=1e-9)
    assert lo <= k / n <= hi


def test_clopper_pearson_covers_at_least_the_level() -> None:
    """Exact coverage (sum of the binomial pmf over the k whose interval holds p) is >= 95 % for rates near 1,
    where the normal approximation does not cover."""
    from scipy.stats import binom

    n = 60
    ints = [clopper_pearson(k, n) for k in range(n + 1)]
    for p in (0.9, 0.97, 0.99, 0.999):
        cov = sum(binom.pmf(k, n, p) for k, (lo, hi) in enumerate(ints) if lo <= p <= hi)
        assert cov >= 0.95, (p, cov)
    with pytest.raises(ValueError):
        clopper_pearson(5, 4)


def test_summary_has_intervals() -> None:
    sc = _short()
    res = run_campaign(sc, "truth", runs=2, seed=4, workers=1, record=False, report=None)
    s = res.summary()
    lo, hi = s["success_ci95"]
    assert s["successes"] == round(s["success_rate"] * 2) and lo <= s["success_rate"] <= hi
    assert s["touchdown_ci95"][0] <= s["touchdown_rate"] <= s["touchdown_ci95"][1]
    assert "at 95 %" in format_summary(s)
    json.dumps(s)


def test_campaign_on_dask_equals_local() -> None:
    """``scheduler=`` a Dask client (a local cluster of one in-process worker): the same runs, in run order,
    as the local loop, whatever the task size."""
    distributed = pytest.importorskip("dask.distributed")
    sc = dataclasses.replace(_short(), time_limit=8.0)
    local = run_campaign(sc, "truth", runs=3, seed=9, workers=1, record=False, report=None)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as lc:
        with distributed.Client(lc) as client:
            remote = run_campaign(sc, "truth", runs=3, seed=9, record=False, report=None, scheduler=client, chunk=2)
    assert [r.metrics() for r in remote.results] == [r.metrics() for r in local.results]
    assert [r.run for r in remote.results] == [0, 1, 2]


def test_unreachable_scheduler_is_a_config_error(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("dask.distributed")
    import relnav.landing.montecarlo as mc

    monkeypatch.setattr(mc, "SCHEDULER_TIMEOUT", "1s")
    with pytest.raises(ConfigError, match="--scheduler"):
        run_campaign(_short(), "truth", runs=1, seed=0, record=False, report=None, scheduler="tcp://127.0.0.1:9")


# ------------------------------------------------------------------------------------------ decks


def test_ship_ss5_amplitudes_and_periods() -> None:
    deck = BUILTIN["ship-ss5"].deck
    t = np.arange(0.0, 600.0, 0.05)
    worst = np.zeros(3)
    for seed in range(4):
        tr = deck.realise(np.random.default_rng(seed)).sample(t)
        roll = np.degrees(np.arctan2(tr.Q[:, 2, 1], tr.Q[:, 2, 2]))
        pitch = np.degrees(-np.arcsin(tr.Q[:, 2, 0]))
        worst = np.maximum(worst, [np.abs(roll).max(), np.abs(pitch).max(), np.abs(tr.p[:, 2]).max()])
        for x in (roll, pitch, tr.p[:, 2]):
            spec = np.abs(np.fft.rfft(x - x.mean()))
            f = np.fft.rfftfreq(len(x), 0.05)
            assert 1 / 20 - 0.005 <= f[np.argmax(spec)] <= 1 / 8 + 0.005
    assert 6.5 < worst[0] <= 8.0 + 1e-6 and 2.3 < worst[1] <= 3.0 + 1e-6 and 1.2 < worst[2] <= 1.5 + 1e-6


def test_truck_braking_speed_profile_and_lane_changes() -> None:
    deck = BUILTIN["truck-braking"].deck
    t = np.arange(0.0, 60.0, 0.005)
    for seed in range(3):
        d = deck.realise(np.random.default_rng(seed))
        tr = d.sample(t)
        speed = np.linalg.norm(tr.v[:, :2], axis=1)
        along = np.einsum("ni,ni->n", tr.acc[:, :2], tr.v[:, :2]) / speed
        assert speed.max() == pytest.approx(15.0, abs=0.1) and speed.min() == pytest.approx(5.0, abs=0.1)
        assert along.min() == pytest.approx(-3.0, abs=0.05) and along.max() == pytest.approx(3.0, abs=0.05)
        lateral = tr.p[:, 1] - tr.p[0, 1]
        assert lateral.max() == pytest.approx(3.5, abs=0.05) and abs(lateral[-1]) < 0.05  # out and back
        dp = np.gradient(tr.p, t, axis=0)
        assert np.abs(dp - tr.v)[5:-5].max() < 1e-2
        yaw = np.arctan2(tr.Q[:, 1, 0], tr.Q[:, 0, 0])
        assert math.degrees(np.abs(yaw).max()) > 3.0  # the deck turns with its path
        assert len(d.maneuver.start_times) == 3
    with pytest.raises(ValueError):
        Maneuver(brake_decel=0.0)


def test_harder_decks_are_listed_and_fly() -> None:
    for name in ("ship-ss5", "truck-braking"):
        sc = get_scenario(name)
        r = run_landing(dataclasses.replace(_short(name), time_limit=25.0), "truth", seed=2, record=False)
        assert sc.name == name and r.touched_down, (name, r.metrics())


def test_bank_deck_toml_round_trip_and_landing(tmp_path: Path) -> None:
    """A deck drawn from the scenario bank's platforms, written as a landing TOML: it reads back to the same
    deck, moves as the bank's target (from a drawn start time), and truth feedback lands on it."""
    from relnav.landing.scenarios import bank_deck, bank_deck_toml
    from relnav.sim import random_scenario

    f = tmp_path / "bank.toml"
    text = bank_deck_toml(17, "ship", f)
    assert "[deck.body]" in text and 'base = "ship-ss4"' in text
    sc = load_toml(f)
    assert sc.deck == bank_deck(17, "ship").deck and sc.deck.uses_body
    t = np.arange(0.0, 5.0, 0.01)
    d = sc.deck.realise(np.random.default_rng(3))
    off = d.body_time_offset[0]
    assert 0.0 <= off <= 20.0
    kin = random_scenario(17, platform="ship", duration=81.0).target.sample(t + off)
    tr = d.sample(t)
    np.testing.assert_allclose(tr.Q, kin.Q, atol=1e-12)
    np.testing.assert_allclose(tr.v, kin.v, atol=1e-12)
    short = dataclasses.replace(_short(), deck=sc.deck)
    r = run_landing(short, "truth", seed=0, record=False)
    assert r.touched_down and r.success, r.metrics()
    with pytest.raises(ConfigError):
        bank_deck(17, "ship", base="no-such-base")


def test_controller_without_a_relative_attitude() -> None:
    """A position-only estimate (R = None, no platform IMU): the controller runs without the platform's
    specific force, feeds gravity forward, holds the heading, and accepts the hover point by the horizontal
    error only (PX4's horizontal acceptance radius) -- with a relative attitude the same 0.6 m height error
    keeps it hovering."""
    from relnav.landing.guidance import Controller, Feedback

    g = GuidanceParams(spiral_radius=1e-9)
    phases = {}
    for with_R in (False, True):
        c = Controller(g, mass=1.5, max_tilt_deg=35.0, control_dt=0.02)
        if with_R:
            c.target_imu(0.01, np.array([0.0, 0.0, -G]))
        c.phase, c.ref, c.ref_v = "hover", np.array([0.0, 0.0, -g.hover_height]), np.zeros(3)
        xi = np.array([0.05, -0.05, -g.hover_height + 0.6])
        for k in range(int((g.hover_hold + 1.0) / 0.02)):
            fb = Feedback(
                t=0.02 * k, R=np.eye(3) if with_R else None, xi=xi, v=np.zeros(3), valid=True, time_since_bearing=0.0
            )
            c.update(fb, np.eye(3))
            if not with_R:
                assert c.yaw_des is None and abs(c.f_L[0]) < 1.0 and c.f_L[2] < -0.5 * G
        phases[with_R] = c.phase
    assert phases == {False: "descend", True: "hover"}


def test_failure_categories() -> None:
    from relnav.landing.loop import LandingResult
    from relnav.landing.montecarlo import failure_category

    def res(**kw: object) -> LandingResult:
        base = dict(
            run=0,
            touched_down=True,
            success=False,
            reason="hard or off-pad touchdown",
            time_to_land_s=10.0,
            position_error_m=0.1,
            vertical_speed_mps=0.3,
            horizontal_speed_mps=0.1,
            attitude_mismatch_deg=3.0,
            touchdown_xy=(0.0, 0.0),
            wave_offs=0,
        )
        base.update(kw)
        return LandingResult(**base)  # type: ignore[arg-type]

    assert failure_category(res(position_error_m=0.7)) == "off-pad"
    assert failure_category(res(vertical_speed_mps=1.4, attitude_mismatch_deg=12.0)) == "hard+tilted"
    assert failure_category(res(touched_down=False, reason="flew away")) == "flew away"
    assert failure_category(res(success=True, reason="touchdown")) == "success"


def test_level_handover_removes_the_tilt_of_the_initial_relative_attitude() -> None:
    """``initial.level_handover``: the hand-over R_hat is rotated so that R_hat a_B = a_T with the first
    specific forces; a 15 deg-per-axis hand-over error keeps its heading part but loses its tilt (to the deck's
    own accelerations, a few degrees on the ship)."""
    from relnav.landing import loop as L

    sc = _short()
    ic = dataclasses.replace(sc.initial, attitude_std_deg=15.0)
    sc = dataclasses.replace(sc, initial=ic)
    before, after = [], []
    for seed in range(6):
        world, r_init = L._world(sc, np.random.SeedSequence(seed))
        start = L._start(sc, world.deck, world.wind[0], r_init)
        R_true = L._rel_truth(world.deck, 0, start.state)[0]
        lev = L._level_handover(sc, world, start)
        for R_hat, out in ((start.R_hat, before), (lev.R_hat, after)):
            # tilt error: angle between the estimated and the true deck normal seen from the body (R^T e3)
            c = float(np.clip((R_hat.T @ np.array([0.0, 0.0, 1.0])) @ (R_true.T @ np.array([0.0, 0.0, 1.0])), -1, 1))
            out.append(math.degrees(math.acos(c)))
    assert max(after) < 4.0 and np.median(before) > 8.0, (before, after)
