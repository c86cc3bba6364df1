"""The robustness benchmark's scoring and report (relnav.bench.robustness) on a few short draws.

The draws come from the bench's small stand-in generator (built-in scenarios, consumer sensors, biases), so the
test does not depend on the random bank's distributions; the logic checked: every configuration is scored on
the same draws, the divergence criterion, a deliberately broken estimator counted diverged, the excitation
tests (the paper's coupled scenario: the cascade's yaw is not observable, the coupled one's is), the report's
fields, the generated sweep's files and resume."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from relnav.bench import robustness as RB
from relnav.sweep.engine import read_results, run_sweep

GEN = "relnav.bench.robustness:builtin_draw"
OPTS = {"generator": GEN, "duration": 12.0, "record_rate": 2.0}


def test_scores_and_divergence_criterion() -> None:
    t = np.linspace(0.0, 10.0, 21)
    ok = RB.scores(t, np.full(21, 1.0), np.full(21, 0.2), range_m=5.0)
    assert not ok["diverged"] and ok["att_rmse_deg"] == pytest.approx(1.0)
    # position limit: max(1 m, 10 % of the range)
    assert RB.scores(t, np.ones(21), np.full(21, 1.5), range_m=5.0)["diverged"]
    assert not RB.scores(t, np.ones(21), np.full(21, 1.5), range_m=20.0)["diverged"]
    # large early errors do not count; late ones do; a non-finite estimate is diverged
    early = np.where(t < 4.0, 90.0, 0.5)
    assert not RB.scores(t, early, np.zeros(21), 5.0)["diverged"]
    assert RB.scores(t, early[::-1], np.zeros(21), 5.0)["diverged"]
    bad = np.ones(21)
    bad[3] = np.nan
    r = RB.scores(t, bad, np.zeros(21), 5.0)
    assert r["diverged"] and r["nonfinite"]


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three draws (paper-cascade, paper-coupled, level-static stand-ins) through the generated sweep, with
    the coupled observer deliberately broken (its position estimate pushed 5 m off)."""
    RB._SABOTAGE["coupled"] = lambda R, xi, v: (R, xi + 5.0, v)
    try:
        sp = RB.spec(3, OPTS, seed0=0)
        d = tmp_path_factory.mktemp("rb") / "runs"
        rep = run_sweep(sp, d, scheduler="synchronous", progress=False, log=None)
        assert rep.total == 3 and rep.ran == 3
    finally:
        RB._SABOTAGE.clear()
    return d


def test_every_configuration_on_the_same_draws(sweep_dir: Path) -> None:
    df = read_results(sweep_dir)
    assert len(df) == 3 * len(RB.CONFIGS)
    assert set(df["seed"]) == {0, 1, 2}
    for _s, g in df.groupby("seed"):
        assert sorted(zip(g["estimator"], g["biases"])) == sorted(RB.CONFIGS)
        assert g["platform"].nunique() == 1 and g["range_m"].nunique() == 1
    # time series stored per row, the scalars consistent with them
    row = df.iloc[0]
    t, a = np.asarray(row["t_s"]), np.asarray(row["att_err_deg"])
    assert len(t) == len(a) > 10 and t[-1] == pytest.approx(12.0)
    half = t >= 6.0
    assert row["att_rmse_deg"] == pytest.approx(np.sqrt(np.mean(a[half] ** 2)))
    # the bound only where biases are off; where the EKF converged it is of the EKF's order (one realisation
    # may fall below the bound, which is a mean-square figure)
    off = df[~df["biases"]]
    assert np.all(off["crlb_att_deg"] > 0) and np.all(np.isnan(df[df["biases"]]["crlb_att_deg"]))
    ekf = df[(df["estimator"] == "ekf") & ~df["diverged"]]
    assert len(ekf) and np.all((ekf["pos_rmse_m"] / ekf["crlb_pos_m"]).between(0.3, 3.0))


def test_broken_estimator_is_counted_diverged(sweep_dir: Path) -> None:
    df = read_results(sweep_dir)
    co = df[df["estimator"] == "coupled"]
    assert co["diverged"].all()
    assert (co["pos_rmse_m"] > 4.0).all()
    s = RB.summarise(df)
    c = s["configs"]["coupled/no-biases"]
    assert c["diverged_judged"] + c["diverged_unjudged"] == c["draws"] == 3
    assert c["diverged_judged"] == c["judged"]
    # the others are not all diverged: the sabotage is what the count sees
    assert not df[df["estimator"] == "ekf"]["diverged"].all()


def test_excitation_tests_on_the_truth(sweep_dir: Path) -> None:
    df = read_results(sweep_dir).drop_duplicates("seed").set_index("seed")
    # seed 1 is paper-coupled: a platform yawing on a circle, level -- its normal never moves
    assert df.loc[1, "platform"] == "paper-coupled"
    assert not df.loc[1, "obs_cascade_yaw"] and df.loc[1, "obs_coupled_yaw"]
    # seed 0 is paper-cascade: a rolling platform, everything excited
    assert df.loc[0, "obs_cascade_yaw"] and df.loc[0, "obs_range"]
    full = read_results(sweep_dir)
    casc = full[(full["estimator"] == "cascade") & (full["seed"] == 1)]
    assert not casc["judged"].any()


def test_report_fields(sweep_dir: Path) -> None:
    s = RB.summarise(read_results(sweep_dir))
    assert s["draws"] == 3
    assert set(s["configs"]) == {f"{e}/{'biases' if b else 'no-biases'}" for e, b in RB.CONFIGS}
    for key, c in s["configs"].items():
        assert c["judged"] + c["unjudged"] == c["draws"] == 3
        for f in ("fraction_diverged_judged", "fraction_converged_uniform", "by_platform", "diverged_seeds"):
            assert f in c
        if not key.startswith("ekf"):
            assert "ratio_to_ekf_att_p50_p95" in c and "ratio_to_ekf_pos_p50_p95" in c
        if key.endswith("no-biases"):
            assert "ratio_to_crlb_att_p50_p95" in c
    ob = s["observability"]
    assert 1 in ob["not_cascade_yaw"] and set(ob["tests"]) == {"cascade_yaw", "coupled_yaw", "range", "tilt"}
    assert ob["not_tilt"] == []  # the stand-in draws have normals throughout
    txt = RB.report_table(s)
    assert "cascade/biases" in txt and "ekf/no-biases" in txt


def test_resume_and_spec_digest(sweep_dir: Path) -> None:
    sp = RB.spec(3, OPTS, seed0=0)
    rep = run_sweep(sp, sweep_dir, scheduler="synchronous", progress=False, log=None)
    assert rep.ran == 0 and rep.skipped == 3
    man = json.loads((sweep_dir / "sweep.json").read_text())
    assert man["columns"][:3] == ["point", "run", "seed"]
    assert RB.spec(3, {**OPTS, "duration": 13.0}, seed0=0).digest() != sp.digest()
    # a damaged result file is moved aside and its task run again
    f = sorted((sweep_dir / "results").glob("part-*.parquet"))[0]
    f.write_bytes(f.read_bytes()[:100])
    with pytest.warns(UserWarning, match="damaged"):
        rep = run_sweep(sp, sweep_dir, scheduler="synchronous", progress=False, log=None)
    assert rep.ran == 1 and len(read_results(sweep_dir)) == 3 * len(RB.CONFIGS)


def test_the_tilt_needs_normals() -> None:
    """The cascade and the coupled observer take their tilt from the normal only: a draw whose normals are missing
    (beyond ``normal_max_range``, long dropouts) on more than half of the windows is not judged for them; the EKF
    still is.  ``normal_availability`` counts windows with at least ``NORMAL_RATE_MIN`` normals per second."""
    t = np.arange(0.0, 60.0, 1.0 / 30.0)
    n = np.tile([0.0, 0.0, 1.0], (len(t), 1))
    assert RB.normal_availability(t, n, 0.0, 60.0) == 1.0
    gone = n.copy()
    gone[t >= 20.0] = np.nan  # no normal after 20 s: a window from s holds (20 - s) 30 normals, >= 10 up to s = 19
    frac = RB.normal_availability(t, gone, 0.0, 60.0)
    assert frac == 20.0 / 51.0, frac  # of the 51 windows starting at 0, 1, ..., 50 s
    sparse = n.copy()
    sparse[np.arange(len(t)) % 60 != 0] = np.nan  # one every 2 s: below 1 Hz everywhere
    assert RB.normal_availability(t, sparse, 0.0, 60.0) == 0.0
    ob = RB.Observability(True, True, True, True, True, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, tilt=False, normal_windows=0.2)
    assert not RB.judged("cascade", False, ob) and not RB.judged("coupled", True, ob)
    assert RB.judged("ekf", False, ob)
