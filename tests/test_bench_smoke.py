"""Smoke test of every benchmark with minimal sizes (the figures themselves come from `relnav bench`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from relnav.bench import NAMES, accuracy, compute, roa, run_all, scaling


def test_roa(tmp_path: Path) -> None:
    r = roa.run(True, tmp_path, n=4, duration=1.0, plot=True)
    assert set(r["cases"]) == {f"{s}/{e}" for s, e in roa.CASES}
    assert (tmp_path / "roa.json").exists() and (tmp_path / "roa.png").exists()
    assert all(0.0 <= c["fraction_converged"] <= 1.0 for c in r["cases"].values())


def test_accuracy(tmp_path: Path) -> None:
    r = accuracy.run(True, tmp_path, runs=2, duration=1.0, burn_in=0.5, scenario_names=("paper-cascade",))
    s = r["scenarios"]["paper-cascade"]
    assert {"cascade", "coupled", "ekf"} <= set(s["estimators"])  # plus the noise-tuned rows
    assert any(k.endswith("-tuned") for k in s["estimators"])
    assert all(v > 0 for v in s["crlb_rms"].values())
    assert json.loads((tmp_path / "accuracy.json").read_text())["runs"] == 2


def test_compute(tmp_path: Path) -> None:
    r = compute.run(True, tmp_path, n_stream=20, offline_s=0.2, mc_runs=2, mc_duration=0.2)
    assert set(r["streaming"]) == {"CascadeObserver", "CoupledObserver", "EKF"}
    assert r["offline"]["cli_estimate_samples_per_s"] > 0 and r["machine"]["numpy"]


def test_scaling_and_run_all(tmp_path: Path) -> None:
    r = scaling.run(True, tmp_path, sizes=(2, 4), duration=0.2)
    assert len(r["points"]) >= 2 and all(p["wall_s"] > 0 for p in r["points"])
    assert set(NAMES) == {"roa", "accuracy", "compute", "scaling", "vision_loop", "robustness", "soak", "live"}
    out = run_all(True, tmp_path / "all", only=[])
    assert (tmp_path / "all" / "bench.json").exists() and out["quick"] is True


def test_vision_loop(tmp_path: Path) -> None:
    pytest.importorskip("cv2")
    from relnav.bench import vision_loop

    r = vision_loop.run(True, tmp_path, runs=1, duration=4.0)
    assert r["by_range"] and (tmp_path / "vision_loop.json").exists()
    # the descent covers 20 m -> ~18 m in 4 s: the bearing is seen there, the normal hardly ever
    assert all(0.0 <= row["bearing_available"] <= 1.0 for row in r["by_range"])
