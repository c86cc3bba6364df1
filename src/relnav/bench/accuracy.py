"""Benchmark 2 -- accuracy under realistic noise, against the posterior Cramér-Rao bound.

Seeded runs with independent noise on each paper scenario (:mod:`relnav.bench._common` noise figures), all
estimators started near the truth (initial errors drawn from ``N(0, P0)`` with 2 deg, 0.2 m, 0.1 m/s per axis)
and scored after a burn-in (the after-convergence regime): RMSE of the attitude angle, position and velocity
over runs and time, and the ratio to the root mean trace of the bound (:mod:`relnav.bench.crlb`) of the same
trajectory, noise and ``P0``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..baselines.ekf import EKFParams
from ..lie import exp_so3
from ..observers.params import ObserverParams
from ..sim import scenarios
from ._common import (NOISE_SOURCES, Timer, errors, realistic_sensors, run_ekf_batch, run_observer_batch, table,
                      with_, write_json)
from .crlb import posterior_crlb

P0_STD = (np.deg2rad(2.0), 0.2, 0.1)


def run(quick: bool, out: Path, *, runs: int | None = None, duration: float | None = None,
        burn_in: float | None = None, seed: int = 1000,
        scenario_names: tuple[str, ...] = ("paper-cascade", "paper-coupled")) -> dict[str, Any]:
    M = runs or (20 if quick else 100)
    T = duration or (20.0 if quick else 60.0)
    burn = burn_in if burn_in is not None else (5.0 if quick else 10.0)
    res: dict[str, Any] = {"benchmark": "accuracy", "runs": M, "duration_s": T, "burn_in_s": burn, "seed": seed,
                           "noise": NOISE_SOURCES, "initial_std_att_rad_xi_m_v_mps": list(P0_STD), "scenarios": {}}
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
        bound = {
            "attitude_deg": float(np.rad2deg(np.sqrt(np.mean(np.trace(Pb[after, 0:3, 0:3], axis1=1, axis2=2))))),
            "position_m": float(np.sqrt(np.mean(np.trace(Pb[after, 3:6, 3:6], axis1=1, axis2=2)))),
            "velocity_mps": float(np.sqrt(np.mean(np.trace(Pb[after, 6:9, 6:9], axis1=1, axis2=2)))),
        }
        sres: dict[str, Any] = {"crlb_rms": bound, "crlb_wall_s": tb.dt, "estimators": {}, "ekf_params": p.to_dict()}
        ests = {
            "cascade": ObserverParams.cascade(p_BC=sc.sensors.p_BC),
            "coupled": ObserverParams.coupled_default(p_BC=sc.sensors.p_BC),
            "ekf": p,
        }
        for est, prm in ests.items():
            with Timer() as tm:
                if est == "ekf":
                    h = run_ekf_batch(prm, data, R0, xi0, v0, every)
                else:
                    h = run_observer_batch(prm, data, R0, xi0, v0, every)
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
            sres["estimators"][est] = {"rmse": rmse, "ratio_to_crlb": ratio, "wall_s": tm.dt}
            rows.append((f"{name}/{est}", rmse["attitude_deg"], ratio["attitude_deg"], rmse["position_m"],
                         ratio["position_m"], rmse["velocity_mps"], ratio["velocity_mps"]))
        rows.append((f"{name}/CRLB", bound["attitude_deg"], 1.0, bound["position_m"], 1.0, bound["velocity_mps"], 1.0))
        res["scenarios"][name] = sres
    txt = table(["scenario/estimator", "att RMSE [deg]", "/CRLB", "pos RMSE [m]", "/CRLB", "vel RMSE [m/s]",
                 "/CRLB"], rows,
                title=f"Accuracy: {M} seeded noisy runs, {T:.0f} s, scored after {burn:.0f} s "
                      f"(gyro {NOISE_SOURCES['gyro_density_rad_s_sqrtHz']} rad/s/sqrtHz, accel "
                      f"{NOISE_SOURCES['accel_density_m_s2_sqrtHz']} m/s^2/sqrtHz, vision "
                      f"{NOISE_SOURCES['bearing_noise_rad']} rad)")
    print(txt)
    res["table"] = txt
    write_json(out, "accuracy", res)
    return res
