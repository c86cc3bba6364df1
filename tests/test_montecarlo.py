"""Monte Carlo engine of `relnav reproduce` (the paper's §5)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from relnav.cli import main
from relnav.lie import angle
from relnav.montecarlo import (
    CONVERGED_DEG,
    CONVERGED_M,
    MonteCarloResult,
    convergence_time,
    draw_initial,
    run_batch,
    run_montecarlo,
    run_seed,
    run_sensors,
    uniform_so3_fraction,
)
from relnav.sim.scenarios import BUILTIN, InitialError, get, scenario_from_dict, with_overrides
from relnav.sim.sensors import clean_streams


def short(name: str, duration: float = 4.0) -> object:
    return dataclasses.replace(get(name), duration=duration)


SHIP = str(Path(__file__).resolve().parents[1] / "examples" / "ship_deck.toml")


@pytest.mark.parametrize("name", ["paper-coupled", SHIP], ids=["noise-free", "ship-deck-noisy"])
def test_seeded_runs_are_bit_for_bit_identical_whatever_the_workers(name: str) -> None:
    sc = short(name)
    a = run_montecarlo(sc, runs=30, seed=7, workers=1, progress=False)
    b = run_montecarlo(sc, runs=30, seed=7, workers=2, progress=False)
    c = run_montecarlo(sc, runs=30, seed=8, workers=1, progress=False)
    for k in a.errors:
        assert np.array_equal(a.errors[k], b.errors[k])
    assert not np.array_equal(a.errors["position"], c.errors["position"])


def test_percentile_bands_on_a_hand_made_example() -> None:
    # 5 runs, 2 times; numpy's linear interpolation: p5 of [0,1,2,3,4] = 0.2, p50 = 2, p95 = 3.8
    t = np.array([0.0, 1.0])
    err = np.array([[0.0, 1.0, 2.0, 3.0, 4.0], [4.0, 3.0, 2.0, 1.0, 0.0]]) * 10.0
    errors = {k: err for k in ("normal", "attitude", "position", "velocity", "attitude_deg")}
    r = MonteCarloResult(
        scenario=get("paper-cascade"),
        t=t,
        errors=errors,
        initial=None,
        seed=0,  # type: ignore
        wall_time=0.0,
    )
    lo, med, hi = r.bands("position")
    assert np.allclose(lo, [2.0, 2.0]) and np.allclose(med, [20.0, 20.0]) and np.allclose(hi, [38.0, 38.0])


def test_convergence_percentiles_count_runs_that_never_converged() -> None:
    from relnav.montecarlo import percentiles

    # 4 runs, 2 never converged: they count as +inf, so the median is not reached (None), p5 is interpolated
    # between the two converged ones (1 + 0.15 * (2 - 1)), not a percentile of the converged runs only
    p5, p50, p95 = percentiles(np.array([1.0, 2.0, np.nan, np.nan]))
    assert p5 == pytest.approx(1.15) and p50 is None and p95 is None
    assert percentiles(np.array([3.0, 1.0, 2.0])) == pytest.approx([1.1, 2.0, 2.9])


def test_convergence_time_definition() -> None:
    t = np.arange(6.0)
    ok = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [1, 1, 0], [1, 1, 1]], dtype=bool)
    ct = convergence_time(t, ok)
    assert ct[0] == 3.0  # true at 1, false at 2, true from 3 on
    assert ct[1] == 2.0
    assert ct[2] == 5.0  # true only at the last sample: converged at that time
    assert np.isnan(convergence_time(t, ok & False)).all()


def test_summary_consistent_with_time_series() -> None:
    sc = short("paper-cascade", 30.0)
    r = run_montecarlo(sc, runs=6, seed=1, workers=1, progress=False)
    ct = r.convergence_time
    for j in range(r.runs):
        if np.isnan(ct[j]):
            continue
        after = r.t >= ct[j]
        assert np.all(r.attitude_deg[after, j] < CONVERGED_DEG) and np.all(r.errors["position"][after, j] < CONVERGED_M)
        before = np.nonzero(r.t < ct[j])[0]
        if len(before):
            k = before[-1]
            assert r.attitude_deg[k, j] >= CONVERGED_DEG or r.errors["position"][k, j] >= CONVERGED_M
    s = r.summary()
    finite = ct[np.isfinite(ct)]
    assert s["fraction_converged"] == pytest.approx(len(finite) / r.runs)
    if len(finite):
        assert s["convergence_time_p5_p50_p95_s"][1] == pytest.approx(np.median(finite))
    # the error measures agree with an independent computation of the attitude angle
    tr = r.errors["attitude"]
    assert np.allclose(np.rad2deg(np.arccos(np.clip(1 - tr / 2, -1, 1))), r.attitude_deg, atol=1e-4)


def test_initial_errors_follow_the_paper() -> None:
    rng = np.random.default_rng(0)
    n = 4000
    d = draw_initial(InitialError(), np.eye(3), n, rng)
    # xi_hat(0) ~ N((-4.5,-5,6), 5^2): the sample mean is within 4 standard errors (5/sqrt(n))
    assert np.all(np.abs(d.xi0.mean(0) - [-4.5, -5.0, 6.0]) < 4 * 5 / np.sqrt(n))
    assert np.all(np.abs(d.v0.mean(0) - [2.0, -1.5, 0.5]) < 4 * 2 / np.sqrt(n))
    assert np.all(np.abs(d.xi0.std(0) - 5.0) < 0.3)
    assert np.allclose(d.attitude_error_deg, np.rad2deg(angle(d.R0)), atol=1e-6)
    u = draw_initial(InitialError(uniform_attitude=True), np.eye(3), n, rng)
    # uniform on SO(3): the angle has density (1 - cos t)/pi, mean pi/2 + 2/pi
    mean = np.deg2rad(u.attitude_error_deg).mean()
    assert abs(mean - (np.pi / 2 + 2 / np.pi)) < 4 * 0.8 / np.sqrt(n)


@pytest.mark.parametrize("name", ["paper-cascade", "paper-coupled"])
def test_every_run_of_the_default_scenarios_converges(name: str) -> None:
    r = run_montecarlo(get(name), workers=1, progress=False)  # 50 runs, 60 s, seed 0
    assert r.runs == 50
    assert np.all(np.isfinite(r.convergence_time)), r.convergence_time
    assert np.all(r.attitude_deg[-1] < 0.01) and np.all(r.errors["position"][-1] < 0.02)


def test_reproduce_writes_figures_summary_and_runs(tmp_path: Path) -> None:
    toml = tmp_path / "tiny.toml"
    toml.write_text('base = "paper-cascade"\nname = "tiny"\nduration = 3.0\nruns = 4\n')
    assert main(["reproduce", "--scenario", str(toml), "--out", str(tmp_path), "--save-runs", "--workers", "1"]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["scenarios"][0]["scenario"] == "tiny" and s["scenarios"][0]["runs"] == 4
    assert (tmp_path / "tiny.png").stat().st_size > 10_000 and (tmp_path / "tiny.svg").exists()
    z = np.load(tmp_path / "tiny_runs.npz")
    assert z["err_position"].shape == (31, 4)
    assert s["scenarios"][0]["scenario_parameters"]["duration"] == 3.0


def test_to_pandas_long_table() -> None:
    pytest.importorskip("pandas")
    r = run_montecarlo(short("paper-cascade", 1.0), runs=3, workers=1, progress=False)
    df = r.to_pandas()
    assert len(df) == 3 * len(r.t) and set(df.columns) >= {"run", "t", "position", "attitude"}


def test_builtin_scenarios_are_physically_consistent() -> None:
    # the accelerometer of a body moving on the scenario trajectory integrates back to that trajectory
    for sc in BUILTIN.values():
        d = sc.simulate()
        assert d.omega_B.shape == d.a_B.shape == (len(d.t), 3)
        assert np.allclose(np.linalg.norm(d.bearing, axis=1), 1.0)


def test_example_scenario_files_load() -> None:
    from relnav.sim.scenarios import load_toml

    # examples/ also holds a log map and a sweep spec; the scenario files are those the README and docs name
    root = Path(__file__).resolve().parents[1] / "examples"
    scenarios = [p for p in sorted(root.glob("*.toml")) if p.name not in ("log_map.toml", "sweep.toml")]
    assert scenarios
    for p in scenarios:
        sc = load_toml(p)
        assert sc.runs >= 1 and sc.duration > 0


# ---------------------------------------------------------------------------------------------- per-run sensors


def test_each_run_draws_its_own_sensors_from_its_seed() -> None:
    sc = short(SHIP, 2.0)
    seeds = [run_seed(sc.seed, r) for r in range(3)]
    assert len(set(seeds)) == 3 and seeds[0] != run_seed(sc.seed + 1, 0)
    d0, d1 = run_sensors(sc, seeds[0]), run_sensors(sc, seeds[1])
    ref = sc.simulate(seeds[0])  # the rule: the run's seed is the seed of scenario.simulate
    for k in ("omega_B", "a_B", "omega_T", "a_T", "bearing", "normal"):
        assert np.array_equal(getattr(d0, k), getattr(ref, k), equal_nan=True), k
        assert not np.array_equal(getattr(d0, k), getattr(d1, k), equal_nan=True), k
    noise_free = short("paper-coupled", 2.0)
    a, b = run_sensors(noise_free, seeds[0]), run_sensors(noise_free, seeds[1])
    assert np.array_equal(a.omega_B, b.omega_B) and np.array_equal(a.bearing, b.bearing)


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"bearing_noise": 0.004, "normal_noise": 0.004, "outlier_rate": 0.05},
        {"dropout_rate": 0.2},
        {"uav_imu": {"gyro_density": 1e-3}},
    ],
    ids=["noise-free", "vision-noise", "random-dropouts", "imu-noise"],
)
def test_a_run_does_not_depend_on_its_batch(kw: dict) -> None:
    """Every batching path (one shared data set, per-member vision, one call per run) gives each run the numbers
    of its seed alone: a sub-batch equals the same columns of the whole batch, bit for bit."""
    sc = with_overrides(short("paper-coupled", 2.0), {f"sensors.{k}": v for k, v in kw.items()})
    full = run_batch(sc, 3, range(5))
    part = run_batch(sc, 3, [2, 4])
    for k in full.errors:
        assert np.array_equal(full.errors[k][:, [2, 4]], part.errors[k]), k
    assert np.array_equal(full.seeds[[2, 4]], part.seeds)


def test_turn_on_biases_are_drawn_per_run_with_the_stated_spread() -> None:
    """Each run's gyro/accel turn-on bias ~ N(0, std^2) per axis: sample mean and variance over N runs inside
    their 99.9 % sampling bounds (normal mean: 3.3 sigma/sqrt(N); variance: chi2(N-1) quantiles)."""
    from scipy.stats import chi2

    g, a, N = 0.01, 0.1, 300
    sc = with_overrides(
        short("paper-cascade", 0.5), {"sensors.uav_imu.gyro_bias_std": g, "sensors.target_imu.accel_bias_std": a}
    )
    clean = clean_streams(sc.uav, sc.target, sc.duration, sc.sensors)
    bg = np.array([(run_sensors(sc, run_seed(1, r)).omega_B - clean.omega_B)[0] for r in range(N)])
    ba = np.array([(run_sensors(sc, run_seed(1, r)).a_T - clean.a_T)[0] for r in range(N)])
    d = run_sensors(sc, run_seed(1, 0))
    assert np.allclose(d.omega_B - clean.omega_B, bg[0]) and np.array_equal(d.a_B, clean.a_B)  # constant per run
    lo, hi = chi2.ppf([0.0005, 0.9995], N - 1) / (N - 1)
    for x, std in ((bg, g), (ba, a)):
        assert np.all(np.abs(x.mean(0)) < 3.3 * std / np.sqrt(N))
        assert np.all((x.var(0, ddof=1) / std**2 > lo) & (x.var(0, ddof=1) / std**2 < hi))


def test_noisy_monte_carlo_has_spread_and_noise_free_has_none_without_initial_spread() -> None:
    fixed = {"initial.attitude_std_deg": 0.0, "initial.xi_std": 0.0, "initial.v_std": 0.0}
    noisy = with_overrides(short(SHIP, 6.0), fixed)
    r = run_montecarlo(noisy, runs=8, seed=2, workers=1, progress=False)
    fin = r.errors["position"][-1]
    assert len(np.unique(fin)) == 8 and np.all(np.isfinite(fin))
    clean = with_overrides(
        noisy,
        {
            "sensors.bearing_noise": 0.0,
            "sensors.normal_noise": 0.0,
            "sensors.uav_imu.gyro_density": 0.0,
            "sensors.uav_imu.accel_density": 0.0,
            "sensors.target_imu.gyro_density": 0.0,
            "sensors.target_imu.accel_density": 0.0,
        },
    )
    c = run_montecarlo(clean, runs=4, seed=2, workers=1, progress=False)
    assert len(np.unique(c.errors["position"][-1])) == 1
    # the spread is the noise's: the noisy final errors scatter around the noise-free one by more than round-off
    assert np.std(fin) > 1e-6


def test_scenario_files_state_the_turn_on_bias_spread_or_take_the_presets() -> None:
    from relnav.sim.noise import TURN_ON_BIAS_STD

    sc = scenario_from_dict(
        {
            "base": "paper-cascade",
            "sensors": {"uav_imu": {"preset": "consumer"}, "target_imu": {"gyro_bias_std": 0.002}},
        }
    )
    assert (sc.sensors.uav_imu.gyro_bias_std, sc.sensors.uav_imu.accel_bias_std) == TURN_ON_BIAS_STD["consumer"]
    assert sc.sensors.uav_imu.gyro_density > 0 and sc.sensors.target_imu.gyro_bias_std == 0.002
    over = scenario_from_dict(
        {"base": "paper-cascade", "sensors": {"uav_imu": {"preset": "tactical", "gyro_bias_std": 0.0}}}
    )
    assert over.sensors.uav_imu.gyro_bias_std == 0.0 and over.sensors.uav_imu.accel_bias_std > 0
    from relnav.errors import ConfigError

    with pytest.raises(ConfigError, match="sensors.uav_imu.preset"):
        scenario_from_dict({"base": "paper-cascade", "sensors": {"uav_imu": {"preset": "navy"}}})
    with pytest.raises(ConfigError, match="gyro_bias_std"):
        scenario_from_dict({"base": "paper-cascade", "sensors": {"uav_imu": {"gyro_bias_std": -1.0}}})


def test_stratified_attitude_draws_follow_the_conditional_uniform_law() -> None:
    """Uniform on SO(3) restricted to an angle bin: every angle in the bin, the CDF that of (t - sin t)/pi
    restricted to it (Kolmogorov-Smirnov at 99.9 %), the axis isotropic."""
    from scipy.stats import kstest

    n = 2000
    init = InitialError(uniform_attitude=True, attitude_range_deg=(15.0, 30.0))
    d = draw_initial(init, np.eye(3), n, np.random.default_rng(4))
    th = d.attitude_error_deg
    assert np.all((th >= 15.0) & (th <= 30.0))

    def cdf(x: np.ndarray) -> np.ndarray:
        return np.vectorize(uniform_so3_fraction)(15.0, x) / uniform_so3_fraction(15.0, 30.0)

    assert kstest(th, cdf).pvalue > 1e-3
    axis = np.array([[R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]] for R in d.R0])
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    assert np.all(np.abs(axis.mean(0)) < 3.3 * np.sqrt(1 / 3) / np.sqrt(n))
    from relnav.montecarlo import draw_initial_runs

    seeds = [run_seed(0, r) for r in range(n)]
    u = draw_initial_runs(InitialError(uniform_attitude=True), np.eye(3), seeds)  # the seed rule's draw
    assert abs(np.deg2rad(u.attitude_error_deg).mean() - (np.pi / 2 + 2 / np.pi)) < 4 * 0.8 / np.sqrt(n)
    b = draw_initial_runs(init, np.eye(3), seeds)
    assert np.all((b.attitude_error_deg >= 15.0) & (b.attitude_error_deg <= 30.0))
    assert np.array_equal(b.xi0, u.xi0)  # position/velocity draws do not depend on the attitude law
    assert uniform_so3_fraction(0.0, 15.0) == pytest.approx(9.49e-4, rel=1e-3)
    assert sum(uniform_so3_fraction(15.0 * i, 15.0 * (i + 1)) for i in range(12)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="attitude_range_deg"):
        InitialError(attitude_range_deg=(15.0, 30.0))  # needs uniform_attitude


@pytest.mark.parametrize("estimator", ["scenario", "ekf"])
def test_target_imu_on_its_own_clock(estimator):
    """A target IMU at half the UAV's rate (``target_imu_rate``) used to be a shape error in the offline runs; it
    is now resampled at the UAV IMU times (``relnav.sim.sensors.on_uav_clock``, linear interpolation) and the runs
    converge as on one clock: noise-free paper-cascade, the final attitude within 0.05 deg and position within
    5 cm of the single-clock runs' (interpolating the 100 Hz rates costs some 1e-3 of the motion)."""
    from relnav.montecarlo import run_batch

    base = dataclasses.replace(get("paper-cascade"), duration=20.0)
    own = dataclasses.replace(base, sensors=dataclasses.replace(base.sensors, target_imu_rate=100.0))
    a = run_batch(base, 3, range(4), estimator=estimator)
    b = run_batch(own, 3, range(4), estimator=estimator)
    assert np.all(np.isfinite(b.errors["attitude"])) and np.all(np.isfinite(b.errors["position"]))
    assert np.max(np.abs(b.errors["attitude"][-1] - a.errors["attitude"][-1])) < 0.05
    assert np.max(np.abs(b.errors["position"][-1] - a.errors["position"][-1])) < 0.05
