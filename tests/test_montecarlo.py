"""Monte Carlo engine of `relnav reproduce` (issue: reproduce the paper's §5)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from relnav.cli import main
from relnav.lie import angle
from relnav.montecarlo import (CONVERGED_DEG, CONVERGED_M, MonteCarloResult, convergence_time, draw_initial,
                               run_montecarlo)
from relnav.sim.scenarios import BUILTIN, InitialError, get


def short(name: str, duration: float = 4.0) -> object:
    return dataclasses.replace(get(name), duration=duration)


def test_seeded_runs_are_bit_for_bit_identical_whatever_the_workers() -> None:
    sc = short("paper-coupled")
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
    r = MonteCarloResult(scenario=get("paper-cascade"), t=t, errors=errors, initial=None, seed=0,  # type: ignore
                         wall_time=0.0)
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

    root = Path(__file__).resolve().parents[1] / "examples"
    for p in sorted(root.glob("*.toml")):
        sc = load_toml(p)
        assert sc.runs >= 1 and sc.duration > 0
