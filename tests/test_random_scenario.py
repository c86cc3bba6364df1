"""The random scenario bank (issue 26, item 1): determinism, seed ranges, the drawn ranges, coverage of every
platform / path / sensor class (and of the issue's unseen cases), the TOML round trip, ``without_biases``, the
new path primitives' kinematics, and that the existing motions sample bit-identically."""

from __future__ import annotations

import collections
import dataclasses
from functools import lru_cache
from pathlib import Path as FilePath

import numpy as np
import pytest

import relnav.sim as sim
from relnav.errors import ConfigError, InputError
from relnav.lie import rot_x, rot_y, rot_z
from relnav.sim import bank
from relnav.sim.scenarios import BUILTIN, load_toml, scenario_from_dict
from relnav.sim.trajectory import BodyMotion, Path, Segment, Signal

ROOT = FilePath(__file__).resolve().parents[1]
N_COVER = 240  # draws for the coverage tests (about 20 ms each)


@lru_cache(maxsize=None)
def draw(seed: int, platform: str = "any", sensors: str = "any", duration: float | None = None) -> sim.Scenario:
    return sim.random_scenario(seed, platform=platform, sensors=sensors, duration=duration)


@lru_cache(maxsize=1)
def cover() -> list[sim.Scenario]:
    return [draw(s) for s in range(N_COVER)]


# ------------------------------------------------------------------------------------------ seeds, API


def test_exports_and_constants() -> None:
    assert sim.DEV_SEEDS == range(0, 100_000)
    assert sim.TEST_SEED0 == 1_000_000
    assert sim.random_scenario is bank.random_scenario
    assert callable(sim.scenario_to_toml) and callable(sim.without_biases)


@pytest.mark.parametrize("seed", [-1, 100_000, 999_999, True, 1.5, "3", 2**63])
def test_seed_outside_both_ranges_is_refused(seed: object) -> None:
    with pytest.raises(InputError) as e:
        sim.random_scenario(seed)  # type: ignore[arg-type]
    assert e.value.where == "seed"


def test_seed_ranges_and_split() -> None:
    assert draw(0).tags["split"] == "dev" and draw(99_999).tags["split"] == "dev"
    assert draw(1_000_000).tags["split"] == "test" and draw(10**12).tags["split"] == "test"
    assert bank.seed_split(np.int64(5)) == "dev"


@pytest.mark.parametrize(
    "kw", [{"platform": "boat"}, {"sensors": "navy"}, {"duration": 0.0}, {"duration": float("inf")}, {"duration": True}]
)
def test_bad_options_are_refused(kw: dict) -> None:
    with pytest.raises(InputError):
        sim.random_scenario(1, **kw)


def test_deterministic_per_seed_and_seeds_differ() -> None:
    for s in (0, 7, 1_000_003):
        a = sim.random_scenario(s)
        b = sim.random_scenario(s)
        assert a == b
        assert sim.scenario_to_toml(a) == sim.scenario_to_toml(b)
    tomls = {sim.scenario_to_toml(draw(s)) for s in range(20)}
    assert len(tomls) == 20


def test_forcing_one_part_keeps_the_others() -> None:
    """Each part has its own random stream: forcing the platform keeps the sensors, the duration and the path
    kind; forcing the sensor class keeps the platform motion."""
    for s in range(5):
        ship, truck = draw(s, "ship"), draw(s, "truck")
        assert ship.sensors == truck.sensors
        assert ship.duration == truck.duration and ship.tags["path"] == truck.tags["path"]
        assert ship.tags["platform"] == "ship" and truck.tags["platform"] == "truck"
        c, t = draw(s, "rover", "consumer"), draw(s, "rover", "tactical")
        assert c.target == t.target and c.tags["sensors"] == "consumer" and t.tags["sensors"] == "tactical"


def test_duration_option() -> None:
    sc = draw(3, duration=12.5)
    assert sc.duration == 12.5 == sc.tags["duration"]
    assert sc.runs == 1 and sc.seed == 3


# ------------------------------------------------------------------------------------------ ranges, coverage


def test_drawn_values_keep_to_their_ranges() -> None:
    for sc in cover()[:80] + [draw(s) for s in range(1_000_000, 1_000_020)]:
        tags, sn = sc.tags, sc.sensors
        assert 60.0 <= sc.duration <= 90.0
        assert 5.0 <= sn.vision_rate <= 60.0
        assert sn.imu_rate in (100.0, 200.0)
        ranges = bank.IMU_RANGES[tags["sensors"]]
        for imu in (sn.uav_imu, sn.target_imu):
            for name in ("gyro_density", "accel_density"):
                lo, hi = ranges[name]
                assert lo <= getattr(imu, name) <= hi
            has_bias = any(imu.gyro_bias) or any(imu.accel_bias)
            assert has_bias == tags["biases"]
            assert (imu.gyro_bias_rw > 0) == tags["bias_rw"]
        assert 0.05 * bank.DEG <= sn.bearing_noise <= 0.6 * bank.DEG
        assert 0.2 * bank.DEG <= sn.normal_noise <= 3.0 * bank.DEG
        lo, hi = sn.vision_latency
        assert 0.0 <= lo <= hi <= 0.1
        # the geometry, sampled 10x finer than the bank's own check
        t = np.linspace(0.0, sc.duration, int(sc.duration * 50) + 1)
        d = sc.uav.sample(t).p - sc.target.sample(t).p
        r = np.linalg.norm(d, axis=1)
        assert r.min() >= 0.95 * bank.RANGE_LIMITS[0] and r.max() <= 1.02 * bank.RANGE_LIMITS[1]
        assert (-d[:, 2]).min() >= 0.9 * bank.MIN_HEIGHT
        # the initial-error distribution is centred on the truth at t = 0
        from relnav.sim.sensors import relative_truth

        _, xi0, v0 = relative_truth(sc.uav.sample(np.zeros(1)), sc.target.sample(np.zeros(1)))
        np.testing.assert_allclose(sc.initial.xi_mean, xi0[0], atol=1e-12)
        np.testing.assert_allclose(sc.initial.v_mean, v0[0], atol=1e-12)
        assert sc.initial.uniform_attitude == (tags["initial"] == "uniform")


def test_every_kind_is_drawn() -> None:
    tags = [sc.tags for sc in cover()]
    assert {t["platform"] for t in tags} == set(bank.PLATFORMS)
    assert {t["path"] for t in tags} == set(bank.UAV_PATHS)
    assert {t["sensors"] for t in tags} == set(bank.SENSOR_CLASSES)
    assert {t["initial"] for t in tags} == set(bank.INITIAL_LEVELS)
    assert {t["biases"] for t in tags} == {True, False}
    assert {t["yaw"] for t in tags} == {"held", "velocity", "pad"}
    ships = [draw(s, "ship").tags["sea_state"] for s in range(60)]
    assert set(ships) == set(range(6))
    counts = collections.Counter(t["platform"] for t in tags)
    assert min(counts.values()) >= N_COVER // 8  # about a quarter each


def test_the_issues_unseen_cases_are_inside_the_distribution() -> None:
    """A rolling, heaving ship deck under a descending, circling UAV; a rover turning on a curve with speed
    changes; the paper's rolling pad (roll about 1.5 rad)."""
    ships = [draw(s, "ship") for s in range(100)]
    assert any(
        sc.tags["sea_state"] >= 3
        and sc.tags["descending"]
        and sc.tags["path"] in ("spiral", "circle_hold", "circle_velocity")
        for sc in ships
    )
    rovers = [draw(s, "rover") for s in range(40)]
    turning = [sc for sc in rovers if "curve" in sc.tags["events"]]
    assert turning
    segs = turning[0].target.path.segments
    assert len({s.speed for s in segs}) > 2 and any(s.yaw_rate != 0 and s.speed > 0 for s in segs)
    assert any("spot_turn" in sc.tags["events"] for sc in rovers)
    assert any("stop" in sc.tags["events"] or "spot_turn" in sc.tags["events"] for sc in rovers)
    statics = [draw(s, "static") for s in range(150)]
    assert any(sc.tags.get("rock_amp_rad", 0.0) >= 1.2 for sc in statics)
    assert any(sc.tags.get("static") == "still" for sc in statics)


# ------------------------------------------------------------------------------------------ TOML, biases


@pytest.mark.parametrize("platform", bank.PLATFORMS)
def test_toml_round_trip_gives_the_same_scenario_and_simulation(platform: str, tmp_path: FilePath) -> None:
    sc = draw(11, platform, duration=4.0)
    path = sim.save_toml(sc, tmp_path / "draw.toml")
    back = load_toml(path)
    assert back == sc
    a, b = sc.simulate(), back.simulate()
    for f in ("omega_B", "a_B", "omega_T", "a_T", "bearing", "normal", "R", "xi", "v"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def test_toml_round_trip_of_many_draws_and_builtins(tmp_path: FilePath) -> None:
    for sc in [*cover()[:40], *BUILTIN.values(), load_toml(ROOT / "examples" / "ship_deck.toml")]:
        p = tmp_path / "x.toml"
        p.write_text(sim.scenario_to_toml(sc))
        assert load_toml(p) == sc, sc.name


def test_toml_writes_strings_and_non_finite_values(tmp_path: FilePath) -> None:
    sc = dataclasses.replace(
        BUILTIN["paper-cascade"],
        name='odd "name" \\ é \x7f',
        description="line 1\nline 2\ttab",
        tags={"note": "x=1", "two words": 2, "nested": {"a": [1.5, float("inf")]}},
        sensors=dataclasses.replace(BUILTIN["paper-cascade"].sensors, normal_max_range=7.0),
    )
    p = tmp_path / "odd.toml"
    p.write_text(sim.scenario_to_toml(sc), encoding="utf-8")
    assert load_toml(p) == sc


def test_without_biases_keeps_the_draw() -> None:
    sc = next(s for s in cover() if s.tags["biases"] and s.tags["bias_rw"])
    nb = sim.without_biases(sc)
    assert nb.tags["biases"] is False and sc.tags["biases"] is True
    for imu, orig in ((nb.sensors.uav_imu, sc.sensors.uav_imu), (nb.sensors.target_imu, sc.sensors.target_imu)):
        assert imu.gyro_bias == imu.accel_bias == (0.0, 0.0, 0.0)
        assert imu.gyro_bias_rw == imu.accel_bias_rw == imu.gyro_bias_std == imu.accel_bias_std == 0.0
        assert (imu.gyro_density, imu.accel_density) == (orig.gyro_density, orig.accel_density)
    assert (nb.uav, nb.target, nb.initial, nb.duration, nb.seed) == (
        sc.uav,
        sc.target,
        sc.initial,
        sc.duration,
        sc.seed,
    )
    assert dataclasses.replace(nb.sensors, uav_imu=sc.sensors.uav_imu, target_imu=sc.sensors.target_imu) == sc.sensors
    # same truth and sample times; the IMU streams differ (and, with random walks on, so does the rest of the
    # noise realisation: the walks take draws from the run's generator before the vision noise)
    short = dataclasses.replace(sc, duration=3.0)
    a, b = short.simulate(), sim.without_biases(short).simulate()
    for f in ("t", "t_vis", "R", "xi", "v"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert not np.array_equal(a.omega_B, b.omega_B)
    nobias = next(s for s in cover() if s.tags["biases"] and not s.tags["bias_rw"])
    short = dataclasses.replace(nobias, duration=3.0)
    a, b = short.simulate(), sim.without_biases(short).simulate()
    np.testing.assert_array_equal(a.bearing, b.bearing)  # no walks: the same vision noise
    bias = np.broadcast_to(nobias.sensors.uav_imu.gyro_bias, a.omega_B.shape)
    np.testing.assert_allclose(a.omega_B - b.omega_B, bias, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------ primitives


def _fd_check(motion: BodyMotion | Path, t: np.ndarray, h: float = 1e-4) -> None:
    """Central differences of ``p, v`` (and ``Q`` for a body motion) against ``v, acc`` (and ``Q omega^x``):
    the truncation error is ``h^2/6`` times the third derivative, below 1e-6 for these motions."""
    if isinstance(motion, Path):
        _, v, a, _, r = motion.sample(t)
        pp, vp, _, sp, _ = motion.sample(t + h)
        pm, vm, _, sm, _ = motion.sample(t - h)
        np.testing.assert_allclose((sp - sm) / (2 * h), r, atol=1e-6)
    else:
        k, kp, km = motion.sample(t), motion.sample(t + h), motion.sample(t - h)
        v, a, pp, vp, pm, vm = k.v, k.acc, kp.p, kp.v, km.p, km.v
        dQ = np.swapaxes(k.Q, 1, 2) @ (kp.Q - km.Q) / (2 * h)
        w = np.stack([dQ[:, 2, 1], dQ[:, 0, 2], dQ[:, 1, 0]], -1)
        np.testing.assert_allclose(w, k.omega, atol=1e-6)
        np.testing.assert_allclose(dQ + np.swapaxes(dQ, 1, 2), 0.0, atol=1e-6)
    np.testing.assert_allclose((pp - pm) / (2 * h), v, atol=1e-6)
    np.testing.assert_allclose((vp - vm) / (2 * h), a, atol=1e-6)


PRIMITIVES = Path(
    heading0=0.4,
    speed0=3.0,
    segments=(
        Segment(duration=6.0, speed=5.0, yaw_rate=0.3, ramp=2.0),  # speed change into a curve
        Segment(duration=4.0, speed=0.0, ramp=3.0),  # braking to a stop
        Segment(duration=5.0, yaw_rate=0.9, ramp=1.0),  # turning on the spot
        Segment(duration=2.0, yaw_rate=0.0, ramp=1.0),
        Segment(duration=8.0, speed=2.0, yaw_rate=-0.2, ramp=2.0, vz=0.5),  # descending curve
        Segment(duration=30.0, speed=2.0, yaw_rate=1.5, ramp=20.0, vz=0.0),  # a long ramp: many pieces
    ),
)


def test_path_primitives_kinematics_are_consistent() -> None:
    t = np.linspace(-2.0, 70.0, 7001)
    _fd_check(PRIMITIVES, t)
    p, v, a, psi, r = PRIMITIVES.sample(t)
    ends = np.cumsum([s.duration for s in PRIMITIVES.segments])
    stopped = (t > ends[1] - 1.0 + 0.0) & (t < ends[3])  # from the stop's ramp end to the turn's end
    np.testing.assert_allclose(v[stopped], 0.0, atol=1e-12)
    turning = (t > ends[2] - 5.0 + 1.0) & (t < ends[2])
    assert np.all(np.abs(r[turning] - 0.9) < 1e-12)  # yaw rate held while standing still
    assert np.ptp(p[stopped], axis=0).max() < 1e-9
    # before t = 0 and after the end: the initial and the last values hold
    assert np.allclose(np.linalg.norm(v[t < 0, :2], axis=1), 3.0)
    np.testing.assert_allclose(r[t > ends[-1]], 1.5, atol=1e-12)


def test_path_is_c2_across_interval_boundaries() -> None:
    """Position, velocity and acceleration are continuous at every ramp and segment boundary (the quintic
    ramps), so the IMU has no jumps: one-sided values 1e-9 s apart agree to 1e-7."""
    bounds = np.concatenate([[0.0], np.cumsum([s.duration for s in PRIMITIVES.segments])])
    ramps = [b + s.ramp for b, s in zip(bounds, PRIMITIVES.segments)]
    for b in np.concatenate([bounds, ramps]):
        lo, hi = PRIMITIVES.sample(np.array([b - 1e-9])), PRIMITIVES.sample(np.array([b + 1e-9]))
        for x, y in zip(lo, hi):
            np.testing.assert_allclose(x, y, atol=1e-7)


def test_path_position_is_the_integral_of_its_velocity() -> None:
    """The quadrature against a fine trapezoid rule (its own error about 1e-9 here)."""
    t = np.linspace(0.0, 60.0, 600_001)
    p, v, *_ = PRIMITIVES.sample(t)
    steps = 0.5 * (v[1:] + v[:-1]) * np.diff(t)[:, None]
    ref = np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    np.testing.assert_allclose(p, ref, atol=1e-7)


def test_body_motion_with_a_path_and_heading_yaw() -> None:
    bm = BodyMotion(
        p0=(1.0, 2.0, -3.0),
        path=PRIMITIVES,
        yaw_follows_heading=True,
        yaw=Signal(offset=0.2, amp=(0.05,), freq=(1.3,)),
        roll=Signal(amp=(0.1,), freq=(0.7,)),
        pitch=Signal(amp=(0.05,), freq=(1.1,), phase=(0.3,)),
    )
    t = np.linspace(0.0, 60.0, 3001)
    _fd_check(bm, t)
    k = bm.sample(t)
    _, _, _, psi, _ = PRIMITIVES.sample(t)
    yaw = np.arctan2(k.Q[:, 1, 0], k.Q[:, 0, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - psi - 0.2 - 0.05 * np.sin(1.3 * t)))), 0.0, atol=1e-9)
    with pytest.raises(ValueError):
        BodyMotion(path=PRIMITIVES, yaw_follows_heading=True, yaw_follows_velocity=True)


@pytest.mark.parametrize("platform", bank.PLATFORMS)
def test_bank_motions_are_kinematically_consistent(platform: str) -> None:
    """Finite differences with ``h = 2e-5`` s (the road vibration up to 12 Hz has a large third derivative):
    truncation ~1e-8, round-off ``1e-16 |p| / h`` < 1e-8 for the kilometres a truck drives."""
    sc = draw(21, platform)
    t = np.linspace(0.0, sc.duration, 2001)
    _fd_check(sc.target, t, h=2e-5)
    _fd_check(sc.uav, t, h=2e-5)


def test_segments_in_toml(tmp_path: FilePath) -> None:
    text = """
name = "rover-stop-turn"
duration = 20.0
[target]
yaw_follows_heading = true
[target.path]
speed0 = 2.0
[[target.path.segments]]
duration = 5.0
speed = 0.0
ramp = 2.0
[[target.path.segments]]
duration = 5.0
yaw_rate = 0.8
ramp = 1.0
[uav]
p0 = [0.0, 0.0, -6.0]
"""
    p = tmp_path / "r.toml"
    p.write_text(text)
    sc = load_toml(p)
    assert sc.target.path.segments == (Segment(5.0, 0.0, 0.0, 2.0), Segment(5.0, 0.0, 0.8, 1.0))
    assert sc.simulate().omega_T[-1, 2] == pytest.approx(0.8)
    p.write_text(text.replace("yaw_rate = 0.8", "yaw_rat = 0.8"))
    with pytest.raises(ConfigError, match="yaw_rat"):
        load_toml(p)
    with pytest.raises(ConfigError):
        scenario_from_dict({"target": {"path": {"segments": [{"duration": -1.0}]}}})
    with pytest.raises(ConfigError):
        scenario_from_dict({"target": {"path": {"segments": 3}}})


def test_the_docs_example_file_loads_and_keeps_the_uav_over_the_rover(tmp_path: FilePath) -> None:
    text = (ROOT / "docs" / "scenario-bank.md").read_text(encoding="utf-8")
    block = text.split("```toml\n", 1)[1].split("```", 1)[0]
    p = tmp_path / "doc.toml"
    p.write_text(block)
    sc = load_toml(p)
    t = np.linspace(0.0, sc.duration, 401)
    ku, kt = sc.uav.sample(t), sc.target.sample(t)
    np.testing.assert_allclose(np.linalg.norm(ku.p - kt.p, axis=1), np.hypot(3.0, 6.0), atol=1e-9)
    _, v, _, _, r = sc.target.path.sample(np.array([16.0, 18.0]))
    assert np.allclose(v, 0.0) and np.allclose(r, 0.8)  # standing, turning on the spot
    assert np.all(np.isfinite(sc.simulate().a_T))


# ------------------------------------------------------------------------------------------ bit identity


def _sample_030(m: BodyMotion, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """``BodyMotion.sample`` as released in 0.3.0 (before paths), operation for operation."""
    p = np.asarray(m.p0)[None, :] + np.asarray(m.v0)[None, :] * t[:, None]
    v = np.broadcast_to(np.asarray(m.v0), p.shape).copy()
    acc = np.zeros_like(p)
    if m.circle_radius or m.circle_radius_rate:
        w, rd = m.circle_rate, m.circle_radius_rate
        r = (m.circle_radius + rd * t)[:, None]
        a = w * t + m.circle_phase
        u = np.stack([np.cos(a), np.sin(a), 0 * a], -1)
        n = np.stack([-np.sin(a), np.cos(a), 0 * a], -1)
        p += r * u
        v += rd * u + r * w * n
        acc += 2.0 * rd * w * n - r * w * w * u
    for k, sig in enumerate((m.osc_x, m.osc_y, m.osc_z)):
        s, ds, dds = sig(t)
        p[:, k] += s
        v[:, k] += ds
        acc[:, k] += dds
    phi, dphi, _ = m.roll(t)
    th, dth, _ = m.pitch(t)
    if m.yaw_follows_velocity:
        vx, vy, ax, ay = v[:, 0], v[:, 1], acc[:, 0], acc[:, 1]
        sp2 = vx * vx + vy * vy
        psi = np.unwrap(np.arctan2(vy, vx)) + m.yaw.offset
        dpsi = (vx * ay - vy * ax) / sp2
    else:
        psi, dpsi, _ = m.yaw(t)
    Q = rot_z(psi) @ rot_y(th) @ rot_x(phi)
    omega = np.stack(
        [
            dphi - dpsi * np.sin(th),
            dth * np.cos(phi) + dpsi * np.sin(phi) * np.cos(th),
            -dth * np.sin(phi) + dpsi * np.cos(phi) * np.cos(th),
        ],
        -1,
    )
    return Q, omega, p, v, acc


def test_existing_motions_sample_bit_identically() -> None:
    t = np.arange(0.0, 60.0 + 1e-9, 0.005)
    scs = [*BUILTIN.values(), load_toml(ROOT / "examples" / "ship_deck.toml")]
    for sc in scs:
        for m in (sc.uav, sc.target):
            assert not m.path.active
            k = m.sample(t)
            for name, ref in zip(("Q", "omega", "p", "v", "acc"), _sample_030(m, t)):
                assert np.array_equal(getattr(k, name), ref), (sc.name, name)


def test_to_dict_of_existing_scenarios_is_unchanged() -> None:
    """The recorded parameters (and sweep hashes) of the named scenarios keep their 0.3.0 keys."""
    for sc in BUILTIN.values():
        d = sc.to_dict()
        assert "tags" not in d and "path" not in d["uav"] and "yaw_follows_heading" not in d["target"]
    d = draw(2, "truck").to_dict()
    assert d["tags"]["platform"] == "truck" and d["target"]["path"]["segments"]


def test_no_frame_after_the_last_imu_sample():
    """A duration off the IMU grid (the bank draws them) used to leave the last frame after the last IMU sample,
    which ``run_offline`` refuses; the simulator no longer takes it.  Checked on a direct case (13 Hz vision,
    68.539 s at 200 Hz: the frame at 68.538 s is past the IMU's 68.535 s) and on the bank's draws that had it."""
    from relnav.observers.offline import run_offline
    from relnav.observers.params import ObserverParams
    from relnav.sim.sensors import SensorConfig, simulate
    from relnav.sim.trajectory import BodyMotion

    uav = BodyMotion(p0=(0.0, 0.0, -5.0), circle_radius=2.0, circle_rate=0.5)
    d = simulate(uav, BodyMotion(), 68.539, SensorConfig(imu_rate=200.0, vision_rate=13.0))
    assert d.t_vis[-1] <= d.t[-1] and len(d.t_vis) == 891  # 892 frames before, the last at 68.538 s
    h = run_offline(ObserverParams.cascade(), d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal)
    assert np.all(np.isfinite(h.xi))
    for seed in (2, 10):
        e = sim.random_scenario(seed).simulate()
        assert e.t_vis[-1] <= e.t[-1]
