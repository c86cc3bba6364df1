"""Benchmark 2 -- accuracy under realistic noise, against the posterior Cramér-Rao bound.

Seeded runs with independent noise on each paper scenario (:mod:`relnav.bench.common` noise figures), all
estimators started near the truth (initial errors drawn from ``N(0, P0)`` with 2 deg, 0.2 m, 0.1 m/s per axis)
and scored after a burn-in (the after-convergence regime): RMSE of the attitude angle, position and velocity
over runs and time, and the ratio to the root mean trace of the bound (:mod:`relnav.bench.crlb`) of the same
trajectory, noise and ``P0``.  ``cascade-tuned``/``coupled-tuned`` are the observers with
:func:`relnav.tuning.tuned_gains` for the benchmark's noise; for the observers the position NEES (from the diagonal
of ``P``) is reported with the 95 % band of a run average.  The observers run all seeds at once through the compiled
kernel (per-member IMU and vision arrays of ``run_offline``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from ..baselines.ekf import EKFParams
from ..lie import exp_so3
from ..observers.params import ObserverParams
from ..sim import scenarios
from ..tuning import tuned_gains
from .common import (
    ACCEL_DENSITY,
    GYRO_DENSITY,
    NOISE_SOURCES,
    VISION_NOISE,
    Timer,
    errors,
    realistic_sensors,
    run_ekf_batch,
    stack_runs,
    table,
    with_,
    write_json,
)
from .crlb import posterior_crlb

P0_STD = (np.deg2rad(2.0), 0.2, 0.1)
#: the tilt NEES is scored at the end of runs cut at these fractions of the duration (the tilt variance is not
#: recorded over time)
TILT_NEES_TIMES = (1.0 / 3.0, 0.5, 2.0 / 3.0, 5.0 / 6.0, 1.0)


def _run_observers(params: ObserverParams, runs: list[Any], R0: Any, xi0: Any, v0: Any, every: int) -> Any:
    """All runs at once through the compiled kernel: per-member IMU and vision on the shared time line."""
    from ..observers.offline import run_offline

    d = runs[0]
    st = {f: stack_runs(runs, f) for f in ("omega_B", "a_B", "omega_T", "a_T", "bearing", "normal")}
    return run_offline(
        params,
        d.t,
        st["omega_B"],
        st["a_B"],
        st["omega_T"],
        st["a_T"],
        d.t_vis,
        st["bearing"],
        st["normal"],
        R0=R0,
        xi0=xi0,
        v0=v0,
        batch_shape=(len(runs),),
        record_every=every,
    )


def _truncate(d: Any, T: float) -> Any:
    """The simulated run ``d`` up to time ``T`` (IMU and vision rows alike)."""
    k, j = np.asarray(d.t) <= T + 1e-9, np.asarray(d.t_vis) <= T + 1e-9
    return dataclasses.replace(
        d,
        t=d.t[k],
        omega_B=d.omega_B[k],
        a_B=d.a_B[k],
        omega_T=d.omega_T[k],
        a_T=d.a_T[k],
        R=d.R[k],
        xi=d.xi[k],
        v=d.v[k],
        t_vis=d.t_vis[j],
        bearing=d.bearing[j],
        normal=d.normal[j],
    )


def nees_tilt(
    params: ObserverParams,
    runs: list[Any],
    R0: Any,
    xi0: Any,
    v0: Any,
    T: float,
    times: tuple[float, ...] = TILT_NEES_TIMES,
) -> dict[str, Any]:
    """Tilt NEES (2 dof: the tilt angle squared over the per-axis tilt variance ``p_tilt``, the tilt block of the
    observers' ``P_att``, which they do not record over time) at the end of runs cut at ``times`` (fractions of ``T``):
    the mean over runs at each time, the pooled mean, and the two-sided 95 % bands of an M-run average
    (``chi2(2 M) / M``) and of the pooled one (``chi2(2 M K) / (M K)``: the times are many tilt correlation times
    apart)."""
    from scipy.stats import chi2

    means = []
    for f in times:
        cut = [_truncate(d, f * T) for d in runs] if f < 1.0 else runs
        h = _run_observers(params, cut, R0, xi0, v0, 10**9)
        E = np.asarray(h.final.R) @ np.swapaxes(np.stack([d.R[-1] for d in cut]), -1, -2)
        tilt = np.arccos(np.clip(E[..., 2, 2], -1.0, 1.0))
        means.append(float(np.mean(tilt**2 / np.maximum(np.asarray(h.final.p_tilt), 1e-300))))
    M, K = len(runs), len(times)
    lo, hi = chi2.ppf([0.025, 0.975], 2 * M) / M
    plo, phi = chi2.ppf([0.025, 0.975], 2 * M * K) / (M * K)
    return {
        "times_s": [f * T for f in times],
        "mean_at_time": means,
        "band95_lo": float(lo),
        "band95_hi": float(hi),
        "pooled_mean": float(np.mean(means)),
        "pooled_band95_lo": float(plo),
        "pooled_band95_hi": float(phi),
    }


def nees_position(h: Any, ex: Any, after: Any, M: int) -> dict[str, float]:
    """Mean position NEES over runs and scored times (3 dof, from the diagonal of ``P``: the observers record
    only it) with the two-sided 95 % band of the run average at one time, ``chi2(3 M) / M``."""
    from scipy.stats import chi2

    Pd = np.asarray(h.P_diag)[..., 0:3]
    nees = np.sum(ex**2 / np.maximum(Pd, 1e-300), axis=-1)[after]
    lo, hi = chi2.ppf([0.025, 0.975], 3 * M) / M
    return {
        "mean": float(np.mean(nees)),
        "median_time_avg": float(np.median(np.mean(nees, axis=1))),
        "band95_lo": float(lo),
        "band95_hi": float(hi),
    }


def run(
    quick: bool,
    out: Path,
    *,
    runs: int | None = None,
    duration: float | None = None,
    burn_in: float | None = None,
    seed: int = 1000,
    scenario_names: tuple[str, ...] = ("paper-cascade", "paper-coupled"),
    draws: int | None = None,
    workers: int | None = None,
) -> dict[str, Any]:
    """The named scenarios' runs (above); with ``draws``, instead ``draws`` held-out draws of the scenario bank
    (:mod:`relnav.bench.accuracy_bank`, in ``workers`` processes; ``runs`` noise seeds each), written to
    ``out/accuracy-bank.json``."""
    if draws is not None:
        from .accuracy_bank import RUNS_PER_DRAW, run_bank

        res_b = run_bank(int(draws), runs=runs or RUNS_PER_DRAW, workers=workers)
        res_b["benchmark"] = "accuracy-bank"
        print(res_b["table"])
        write_json(out, "accuracy-bank", res_b)
        return res_b
    M = runs or (20 if quick else 100)
    T = duration or (20.0 if quick else 60.0)
    burn = burn_in if burn_in is not None else (5.0 if quick else 10.0)
    res: dict[str, Any] = {
        "benchmark": "accuracy",
        "runs": M,
        "duration_s": T,
        "burn_in_s": burn,
        "seed": seed,
        "noise": NOISE_SOURCES,
        "initial_std_att_rad_xi_m_v_mps": list(P0_STD),
        "scenarios": {},
    }
    rows = []
    for name in scenario_names:
        base = scenarios.get(name)
        sc = with_(base, duration=T, sensors=realistic_sensors(base.sensors))
        data = [sc.simulate(seed + i) for i in range(M)]
        truth = with_(base, duration=T).simulate(0)  # noise-free: true inputs and states (same trajectory)
        every = max(1, int(round(sc.sensors.imu_rate / 10.0)))
        p = EKFParams.from_sensors(sc.sensors, initial=P0_STD)
        rng = np.random.default_rng([seed, 7])
        e0 = rng.normal(size=(M, 9)) * np.asarray([P0_STD[0]] * 3 + [P0_STD[1]] * 3 + [P0_STD[2]] * 3)
        R0 = exp_so3(-e0[:, 0:3]) @ truth.R[0]
        xi0, v0 = truth.xi[0] - e0[:, 3:6], truth.v[0] - e0[:, 6:9]
        idx = np.arange(0, len(truth.t), every)
        t_rec = truth.t[idx]
        after = t_rec >= burn
        with Timer() as tb:
            _, Pb = posterior_crlb(p, truth, p.P0, record_every=every)
            # the attitude bound from the IMUs and the normals alone: the information the cascade's first stage
            # uses (its attitude does not see the bearings), for reading its ratio
            _, Pn = posterior_crlb(
                p, dataclasses.replace(truth, bearing=np.full_like(truth.bearing, np.nan)), p.P0, record_every=every
            )
        bound = {
            "attitude_deg": float(np.rad2deg(np.sqrt(np.mean(np.trace(Pb[after, 0:3, 0:3], axis1=1, axis2=2))))),
            "position_m": float(np.sqrt(np.mean(np.trace(Pb[after, 3:6, 3:6], axis1=1, axis2=2)))),
            "velocity_mps": float(np.sqrt(np.mean(np.trace(Pb[after, 6:9, 6:9], axis1=1, axis2=2)))),
            "attitude_normals_only_deg": float(
                np.rad2deg(np.sqrt(np.mean(np.trace(Pn[after, 0:3, 0:3], axis1=1, axis2=2))))
            ),
        }
        sres: dict[str, Any] = {"crlb_rms": bound, "crlb_wall_s": tb.dt, "estimators": {}, "ekf_params": p.to_dict()}
        tg = dict(
            gyro_noise=GYRO_DENSITY,
            accel_noise=ACCEL_DENSITY,
            bearing_noise=VISION_NOISE,
            normal_noise=VISION_NOISE,
            vision_rate=sc.sensors.vision_rate,
        )
        ests = {
            "cascade": ObserverParams.cascade(p_BC=sc.sensors.p_BC),
            "coupled": ObserverParams.coupled_default(p_BC=sc.sensors.p_BC),
            # these runs do not estimate the IMU biases: the cascade's bearing output is then linearised
            "cascade-tuned": ObserverParams.cascade(
                p_BC=sc.sensors.p_BC, **tuned_gains("cascade", **tg, estimate_bias=False)
            ),
            "coupled-tuned": ObserverParams.coupled_default(p_BC=sc.sensors.p_BC, **tuned_gains("coupled", **tg)),
            "ekf": p,
        }
        for est, prm in ests.items():
            with Timer() as tm:
                if est == "ekf":
                    h = run_ekf_batch(prm, data, R0, xi0, v0, every)
                else:
                    h = _run_observers(prm, data, R0, xi0, v0, every)
            Rt = np.stack([d.R[idx] for d in data], axis=1)
            xit = np.stack([d.xi[idx] for d in data], axis=1)
            vt = np.stack([d.v[idx] for d in data], axis=1)
            ang, ex, ev = errors(h, Rt, xit, vt)
            rmse = {
                "attitude_deg": float(np.rad2deg(np.sqrt(np.mean(ang[after] ** 2)))),
                "position_m": float(np.sqrt(np.mean(np.sum(ex[after] ** 2, axis=-1)))),
                "velocity_mps": float(np.sqrt(np.mean(np.sum(ev[after] ** 2, axis=-1)))),
            }
            ratio = {k: rmse[k] / bound[k] for k in rmse}
            ratio["attitude_to_normals_only"] = rmse["attitude_deg"] / bound["attitude_normals_only_deg"]
            sres["estimators"][est] = {"rmse": rmse, "ratio_to_crlb": ratio, "wall_s": tm.dt}
            if est != "ekf":
                sres["estimators"][est]["nees_position"] = nees_position(h, ex, after, M)
                sres["estimators"][est]["nees_tilt"] = nees_tilt(prm, data, R0, xi0, v0, T)
            rows.append(
                (
                    f"{name}/{est}",
                    rmse["attitude_deg"],
                    ratio["attitude_deg"],
                    rmse["position_m"],
                    ratio["position_m"],
                    rmse["velocity_mps"],
                    ratio["velocity_mps"],
                )
            )
        rows.append((f"{name}/CRLB", bound["attitude_deg"], 1.0, bound["position_m"], 1.0, bound["velocity_mps"], 1.0))
        rows.append(
            (
                f"{name}/CRLB normals only",
                bound["attitude_normals_only_deg"],
                bound["attitude_normals_only_deg"] / bound["attitude_deg"],
                float("nan"),
                float("nan"),
                float("nan"),
                float("nan"),
            )
        )
        res["scenarios"][name] = sres
    txt = table(
        ["scenario/estimator", "att RMSE [deg]", "/CRLB", "pos RMSE [m]", "/CRLB", "vel RMSE [m/s]", "/CRLB"],
        rows,
        title=f"Accuracy: {M} seeded noisy runs, {T:.0f} s, scored after {burn:.0f} s "
        f"(gyro {NOISE_SOURCES['gyro_density_rad_s_sqrtHz']} rad/s/sqrtHz, accel "
        f"{NOISE_SOURCES['accel_density_m_s2_sqrtHz']} m/s^2/sqrtHz, vision "
        f"{NOISE_SOURCES['bearing_noise_rad']} rad)",
    )
    nees_lines = []
    for name, sres in res["scenarios"].items():
        for est, e in sres["estimators"].items():
            if "nees_position" in e:
                npos, nt = e["nees_position"], e["nees_tilt"]
                each = " / ".join(f"{x:.2f}" for x in nt["mean_at_time"])
                nees_lines.append(
                    f"  {name}/{est}: position {npos['mean']:.2f} (95 % band {npos['band95_lo']:.2f}-"
                    f"{npos['band95_hi']:.2f}); tilt {each} (band {nt['band95_lo']:.2f}-"
                    f"{nt['band95_hi']:.2f}), pooled {nt['pooled_mean']:.2f} (band "
                    f"{nt['pooled_band95_lo']:.2f}-{nt['pooled_band95_hi']:.2f})"
                )
    txt += (
        "\nMean NEES (position: 3 dof, diagonal of P, scored times; tilt: 2 dof, p_tilt, at "
        + " / ".join(f"{f * T:.0f}" for f in TILT_NEES_TIMES)
        + " s):\n"
    ) + "\n".join(nees_lines)
    print(txt)
    res["table"] = txt
    write_json(out, "accuracy", res)
    return res
