"""relnav estimate with per-frame extras: the log map's camera lever arm and opt-in range reach the observer,
and the CSV columns ``bearing_cov_11..33``, ``normal_cov_11..33``, ``range``, ``range_sigma`` are read and fused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from relnav.io import Log
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams
from relnav.pipeline import estimate_log

from helpers import bag_scenario, write_bag, write_map


def test_bag_map_p_BC_and_range_reach_the_observer(tmp_path: Path) -> None:
    pytest.importorskip("rosbags")
    from relnav import logs

    bag = write_bag(tmp_path / "b.bag", "ros1")
    mp = write_map(tmp_path / "m.toml")  # [camera] p_BC and use_range = true
    data = logs.read_full(bag, mp)
    res = estimate_log(bag, log_map=mp)
    log, vis = data.log, data.vision_rows
    params = ObserverParams.cascade(p_BC=tuple(data.p_BC))
    ref = run_offline(
        params,
        log.t,
        log.omega_B,
        log.a_B,
        log.omega_T,
        log.a_T,
        log.t[vis],
        log.bearing[vis],
        log.normal[vis],
        range=data.range[vis],
        range_sigma=data.range_sigma[vis],
    )
    xi = np.column_stack([res.columns[f"xi_{a}"] for a in "xyz"])
    assert np.abs(xi - ref.xi).max() < 1e-9
    # the range made a difference: without it the run differs (the bearing-only estimate converges slower)
    bearing_only = run_offline(
        params, log.t, log.omega_B, log.a_B, log.omega_T, log.a_T, log.t[vis], log.bearing[vis], log.normal[vis]
    )
    d = bag_scenario()
    err_r = np.linalg.norm(ref.xi[-1] - d.xi[-1])
    err_b = np.linalg.norm(bearing_only.xi[-1] - d.xi[-1])
    assert err_r < err_b


def test_csv_extras_columns_are_fused(tmp_path: Path) -> None:
    from relnav.io import write_log
    from relnav.sim.scenarios import get

    d = get("paper-cascade").simulate(0)
    k = np.searchsorted(d.t, d.t_vis)
    on_grid = d.t[np.minimum(k, len(d.t) - 1)] == d.t_vis
    n = len(d.t)
    bearing, normal = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    rows = k[on_grid]
    bearing[rows], normal[rows] = d.bearing[on_grid], d.normal[on_grid]
    Pb = np.eye(3) - bearing[rows][:, :, None] * bearing[rows][:, None, :]
    Pn = np.eye(3) - normal[rows][:, :, None] * normal[rows][:, None, :]
    bc, nc = np.full((n, 3, 3), np.nan), np.full((n, 3, 3), np.nan)
    bc[rows], nc[rows] = 0.002**2 * Pb, 0.01**2 * Pn
    rng = np.full(n, np.nan)
    rng[rows] = np.linalg.norm(d.xi[rows], axis=1)
    log = Log(t=d.t, omega_B=d.omega_B, a_B=d.a_B, omega_T=d.omega_T, a_T=d.a_T, bearing=bearing, normal=normal)
    path = tmp_path / "in.csv"
    write_log(path, log)
    import polars as pl

    df = pl.read_csv(path)
    extra = {f"bearing_cov_{i}{j}": bc[:, i - 1, j - 1] for i in (1, 2, 3) for j in (1, 2, 3)}
    extra.update({f"normal_cov_{i}{j}": nc[:, i - 1, j - 1] for i in (1, 2, 3) for j in (1, 2, 3)})
    extra.update(range=rng, range_sigma=np.where(np.isfinite(rng), 0.05, np.nan))
    df = df.with_columns([pl.Series(c, v) for c, v in extra.items()])
    df.write_csv(path)
    res = estimate_log(path)
    ref = run_offline(
        ObserverParams.cascade(),
        d.t,
        d.omega_B,
        d.a_B,
        d.omega_T,
        d.a_T,
        d.t[rows],
        bearing[rows],
        normal[rows],
        bearing_cov=bc[rows],
        normal_cov=nc[rows],
        range=rng[rows],
        range_sigma=np.full(len(rows), 0.05),
    )
    xi = np.column_stack([res.columns[f"xi_{a}"] for a in "xyz"])
    assert np.abs(xi - ref.xi).max() < 1e-9
    plain = run_offline(
        ObserverParams.cascade(), d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t[rows], bearing[rows], normal[rows]
    )
    assert np.abs(plain.xi - ref.xi).max() > 1e-3  # the extras were used


def test_bad_covariance_is_a_located_input_error(tmp_path: Path) -> None:
    from relnav.errors import InputError

    t = np.arange(5) * 0.01
    one = np.ones((5, 1))
    g = [0, 0, -9.81]
    y = np.tile([0, 0, 1.0], (5, 1))
    C = np.tile(np.eye(3) * 1e-4, (5, 1, 1))  # not in the tangent plane of y
    with pytest.raises(InputError, match="tangent"):
        run_offline(
            ObserverParams.cascade(), t, one * [0, 0, 0], one * g, one * [0, 0, 0], one * g, t, y, y, bearing_cov=C
        )


def test_estimate_says_what_cannot_be_estimated(tmp_path: Path) -> None:
    """On a level, still pad the yaw about the pad axis is unobservable; relnav estimate says so in
    one warning line with the time span, without being asked for the excitation columns."""
    from relnav.sim.scenarios import get

    d = get("level-static").simulate(0)
    log = Log(
        t=d.t,
        omega_B=d.omega_B,
        a_B=d.a_B,
        omega_T=d.omega_T,
        a_T=d.a_T,
        bearing=_on_rows(d, d.bearing),
        normal=_on_rows(d, d.normal),
    )
    res = estimate_log(log)
    yaw = [w for w in res.warnings if w.startswith("yaw cannot be estimated")]
    assert len(yaw) == 1 and "s (" in yaw[0]
    assert not any(c.startswith("exc_") for c in res.columns)  # warnings only, no columns
    res2 = estimate_log(get_log_moving())
    assert not any(w.startswith("yaw cannot") for w in res2.warnings)  # the paper's rolling pad excites yaw


def _on_rows(d, x: np.ndarray) -> np.ndarray:
    out = np.full((len(d.t), 3), np.nan)
    k = np.searchsorted(d.t, d.t_vis)
    ok = (k < len(d.t)) & (d.t[np.minimum(k, len(d.t) - 1)] == d.t_vis)
    out[k[ok]] = x[ok]
    return out


def get_log_moving() -> Log:
    from relnav.sim.scenarios import get

    d = get("paper-cascade").simulate(0)
    return Log(
        t=d.t,
        omega_B=d.omega_B,
        a_B=d.a_B,
        omega_T=d.omega_T,
        a_T=d.a_T,
        bearing=_on_rows(d, d.bearing),
        normal=_on_rows(d, d.normal),
    )
