"""Benchmark 2 on held-out random draws: accuracy after convergence against the posterior Cramér-Rao bound.

``relnav bench --only accuracy --draws N [--workers K]`` (issue 26, item 5).  The accuracy benchmark of
:mod:`relnav.bench.accuracy` measures the after-convergence regime on the paper's two scenarios; this one measures
it on ``N`` draws of the scenario bank's *test* range (seeds ``TEST_SEED0, TEST_SEED0 + 1, ...``; never used to
choose anything), so that "close to the bound" is a statement about unseen platforms, paths and sensors:

* each draw ``S`` without its IMU biases (the bound has no bias states), ``runs`` noise seeds of it (independent
  sensor noise, the same trajectory), every estimator started near the truth: initial errors ``N(0, P0)`` with
  :data:`relnav.bench.accuracy.P0_STD` (2 deg, 0.2 m, 0.1 m/s per axis), the EKF's ``P0`` and the coupled
  observer's yaw prior the same;
* estimators: ``cascade`` and ``coupled`` with :func:`relnav.tuning.tuned_gains` from the draw's datasheet
  (``estimate_bias=False``; :func:`relnav.bench.robustness.observer_params`), and the EKF baseline given the same
  noise (the compiled twin);
* scores over the second half of the run (as the robustness benchmark): the RMSE of the attitude angle, position
  and velocity over runs and times, its ratio to the root mean trace of the bound over the same times
  (:func:`relnav.baselines.ekf_nb.posterior_crlb` on the draw's noise-free truth, its every vision sample: a lower
  bound for the noisy data, which drops and corrupts some), and the observers' mean position NEES (diagonal of ``P``)
  with the 95 % band of a run average, ``chi2(3 M) / M``;
* each estimator is judged only on the draws its state is observable on, by the robustness benchmark's excitation
  tests on the truth (:func:`relnav.bench.robustness.judged`); the others are counted apart.

Outputs: ``accuracy-bank.json`` (per-draw records and the summary), and the table printed.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import numpy as np

from .accuracy import P0_STD
from .robustness import (
    EXC_FRACTION,
    judged,
    noise_free,
    normal_availability,
    observability,
    observer_params,
    on_uav_clock,
    without_biases,
)

ESTIMATORS = ("cascade", "coupled", "ekf")
#: noise seeds per draw (each one a full run through the compiled kernel)
RUNS_PER_DRAW = 8
#: records per second of the error series (the bound is recorded at the same times)
RECORD_RATE = 10.0


def _test_seed0() -> int:
    try:
        from ..sim import TEST_SEED0

        return int(TEST_SEED0)
    except ImportError:  # pragma: no cover - the bank always exports it
        return 1_000_000


def _small_initial() -> Any:
    """The initial-error law of the after-convergence regime (:data:`P0_STD`), as a scenario's ``initial``."""
    from ..sim.scenarios import InitialError

    a, x, v = P0_STD
    return InitialError(
        attitude_mean_deg=0.0,
        attitude_std_deg=math.degrees(a),
        xi_mean=(0.0, 0.0, 0.0),
        xi_std=x,
        v_mean=(0.0, 0.0, 0.0),
        v_std=v,
    )


def score_draw(seed: int, runs: int = RUNS_PER_DRAW) -> dict[str, Any]:
    """Every estimator of :data:`ESTIMATORS` on ``runs`` noise seeds of the bias-free test draw ``seed``."""
    from ..baselines import ekf_nb
    from ..baselines.ekf import EKFParams
    from ..lie import angle, exp_so3
    from ..observers.offline import run_offline
    from ..sim import random_scenario

    S = dataclasses.replace(without_biases(random_scenario(int(seed))), initial=_small_initial())
    truth = on_uav_clock(noise_free(S).simulate())
    every = max(1, int(round(S.sensors.imu_rate / RECORD_RATE)))
    ep = EKFParams.from_sensors(S.sensors, initial=P0_STD)
    _, Pb = ekf_nb.posterior_crlb(ep, truth, ep.P0, record_every=every)
    t_b = truth.t[::every][: len(Pb)]
    half_b = t_b >= t_b[0] + 0.5 * (t_b[-1] - t_b[0])
    bound = {
        "attitude_deg": float(np.rad2deg(np.sqrt(np.mean(np.trace(Pb[half_b, 0:3, 0:3], axis1=1, axis2=2))))),
        "position_m": float(np.sqrt(np.mean(np.trace(Pb[half_b, 3:6, 3:6], axis1=1, axis2=2)))),
        "velocity_mps": float(np.sqrt(np.mean(np.trace(Pb[half_b, 6:9, 6:9], axis1=1, axis2=2)))),
    }
    ob = observability(truth, S.sensors.normal_noise, S.sensors.vision_rate)
    params = {est: observer_params(est, S, False) for est in ESTIMATORS if est != "ekf"}
    rng = np.random.default_rng([int(seed), 7])
    std9 = np.asarray([P0_STD[0]] * 3 + [P0_STD[1]] * 3 + [P0_STD[2]] * 3)
    sq = {e: np.zeros(3) for e in ESTIMATORS}  # sums of squared errors (att rad^2, pos m^2, vel m^2/s^2)
    cnt = dict.fromkeys(ESTIMATORS, 0)
    nees = {e: [] for e in ESTIMATORS if e != "ekf"}
    finite = dict.fromkeys(ESTIMATORS, True)
    nw = []
    for i in range(runs):
        noise_seed = int(np.random.SeedSequence([int(seed), i]).generate_state(1)[0])
        d = on_uav_clock(S.simulate(noise_seed))
        nw.append(normal_availability(d.t_vis, d.normal, float(d.t[0]), float(d.t[-1])))
        e0 = rng.normal(size=9) * std9
        R0 = exp_so3(-e0[0:3]) @ d.R[0]
        xi0, v0 = d.xi[0] - e0[3:6], d.v[0] - e0[6:9]
        idx = np.arange(0, len(d.t), every)
        t_rec = d.t[idx]
        half = t_rec >= t_rec[0] + 0.5 * (t_rec[-1] - t_rec[0])
        args = (d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal)
        for est in ESTIMATORS:
            if est == "ekf":
                h = ekf_nb.run_ekf_offline(ep, *args, R0=R0, xi0=xi0, v0=v0, record_every=every)
            else:
                h = run_offline(params[est], *args, R0=R0, xi0=xi0, v0=v0, record_every=every)
            k = min(len(h.R), len(idx))
            hk = half[:k]
            with np.errstate(invalid="ignore"):
                att = angle(h.R[:k] @ np.swapaxes(d.R[idx][:k], -1, -2))[hk]
                ex = (h.xi[:k] - d.xi[idx][:k])[hk]
                ev = (h.v[:k] - d.v[idx][:k])[hk]
            if not (np.all(np.isfinite(att)) and np.all(np.isfinite(ex)) and np.all(np.isfinite(ev))):
                finite[est] = False
                continue
            sq[est] += [float(np.sum(att**2)), float(np.sum(ex**2)), float(np.sum(ev**2))]
            cnt[est] += len(att)
            if est != "ekf":
                Pd = np.asarray(h.P_diag)[:k][hk][:, 0:3]
                nees[est].append(float(np.mean(np.sum(ex**2 / np.maximum(Pd, 1e-300), axis=-1))))
    ob = dataclasses.replace(ob, tilt=float(np.median(nw)) >= EXC_FRACTION, normal_windows=float(np.median(nw)))
    tags = dict(getattr(S, "tags", None) or {})
    rec: dict[str, Any] = {
        "seed": int(seed),
        "platform": str(tags.get("platform", S.name)),
        "path": str(tags.get("path", "")),
        "sensors": str(tags.get("sensors", "")),
        "duration_s": float(S.duration),
        "runs": int(runs),
        "crlb": bound,
        "estimators": {},
    }
    for est in ESTIMATORS:
        n = max(cnt[est], 1)
        rmse = {
            "attitude_deg": float(np.rad2deg(np.sqrt(sq[est][0] / n))),
            "position_m": float(np.sqrt(sq[est][1] / n)),
            "velocity_mps": float(np.sqrt(sq[est][2] / n)),
        }
        ok = finite[est] and cnt[est] > 0
        e = {
            "judged": bool(judged(est, False, ob)),
            "finite": bool(ok),
            "rmse": rmse if ok else None,
            "ratio_to_crlb": {k: rmse[k] / bound[k] for k in rmse} if ok else None,
        }
        if est != "ekf":
            e["nees_position"] = float(np.mean(nees[est])) if nees[est] else None
        rec["estimators"][est] = e
    return rec


def _pct(x: Sequence[float], q: float) -> float | None:
    v = np.asarray([z for z in x if z is not None and math.isfinite(z)], float)
    return float(np.percentile(v, q)) if len(v) else None


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Per estimator: the draws judged, the non-finite ones, and over the judged draws the median / p95 of each
    ratio to the bound and the share of draws whose mean position NEES lies in the run average's 95 % band."""
    from scipy.stats import chi2

    out: dict[str, Any] = {}
    for est in ESTIMATORS:
        js = [r for r in records if r["estimators"][est]["judged"]]
        ok = [r["estimators"][est] for r in js if r["estimators"][est]["finite"]]
        s: dict[str, Any] = {"draws": len(records), "judged": len(js), "nonfinite": len(js) - len(ok)}
        for k in ("attitude_deg", "position_m", "velocity_mps"):
            vals = [e["ratio_to_crlb"][k] for e in ok]
            s[k] = {"p50": _pct(vals, 50), "p95": _pct(vals, 95), "within_1_3": int(sum(v <= 1.3 for v in vals))}
        if est != "ekf":
            inband = 0
            for r in js:
                e = r["estimators"][est]
                if e["finite"] and e["nees_position"] is not None:
                    lo, hi = chi2.ppf([0.025, 0.975], 3 * r["runs"]) / r["runs"]
                    inband += int(lo <= e["nees_position"] <= hi)
            s["nees_position_in_band"] = inband
            s["nees_position_p50"] = _pct([e["nees_position"] for e in ok], 50)
        out[est] = s
    return out


def _fmt(x: float | None) -> str:
    return "—" if x is None else f"{x:.2f}" if x < 100 else f"{x:.3g}"


def report_table(summary: dict[str, Any], draws: int, runs: int) -> str:
    lines = [
        f"Accuracy on {draws} held-out bank draws (no biases, {runs} noise seeds each, from 2 deg / 0.2 m / 0.1 m/s), "
        "second half; ratio of the RMSE to the posterior CRLB, p50 / p95 over judged draws",
        f"{'estimator':10s} {'judged':>7s} {'nonfin':>6s} {'att/CRLB':>14s} {'pos/CRLB':>14s} {'vel/CRLB':>14s} "
        f"{'<=1.3 (a/p)':>12s} {'NEES in band':>13s} {'NEES p50':>9s}",
    ]
    for est, s in summary.items():
        a, p, v = s["attitude_deg"], s["position_m"], s["velocity_mps"]
        nb = f"{s['nees_position_in_band']}/{s['judged']}" if "nees_position_in_band" in s else "—"
        lines.append(
            f"{est:10s} {s['judged']:>3d}/{s['draws']:<3d} {s['nonfinite']:>6d} "
            f"{_fmt(a['p50']):>6s} / {_fmt(a['p95']):<5s} {_fmt(p['p50']):>6s} / {_fmt(p['p95']):<5s} "
            f"{_fmt(v['p50']):>6s} / {_fmt(v['p95']):<5s} {a['within_1_3']:>5d}/{p['within_1_3']:<5d} "
            f"{nb:>13s} {_fmt(s.get('nees_position_p50')):>9s}"
        )
    return "\n".join(lines)


def _score_one(args: tuple[int, int]) -> dict[str, Any]:
    return score_draw(*args)


def run_bank(draws: int, *, runs: int = RUNS_PER_DRAW, workers: int | None = None, seed0: int | None = None) -> dict:
    """Score ``draws`` test draws (in ``workers`` processes; default 1) and summarise them."""
    from .robustness import warm

    s0 = _test_seed0() if seed0 is None else int(seed0)
    seeds = [s0 + i for i in range(int(draws))]
    warm()
    if workers and workers > 1:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(int(workers)) as pool:
            records = pool.map(_score_one, [(s, runs) for s in seeds], chunksize=1)
    else:
        records = [score_draw(s, runs) for s in seeds]
    summary = summarise(records)
    return {
        "draws": int(draws),
        "seed0": s0,
        "runs_per_draw": int(runs),
        "initial_std_att_rad_xi_m_v_mps": list(P0_STD),
        "summary": summary,
        "records": records,
        "table": report_table(summary, int(draws), int(runs)),
    }
