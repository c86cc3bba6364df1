"""Benchmark 3 -- compute cost: streaming step, offline throughput of ``relnav estimate``, Monte Carlo throughput.

Goals of the issue: streaming step <= 10 us, offline >= 1e6 IMU samples/s.  The numpy reference is measured as
it is; the 1-hour 1 kHz figure is extrapolated from a shorter log (cost is linear in the number of samples).
"""

from __future__ import annotations

import contextlib
import io as _io
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..baselines.ekf import EKF, EKFParams, run_ekf_offline
from ..observers.offline import run_offline
from ..observers.streaming import CascadeObserver, CoupledObserver
from ..sim import scenarios
from ._common import Timer, machine_info, table, with_, write_json

STREAMING_GOAL_US = 10.0
OFFLINE_GOAL = 1e6


def _streaming(n_imu: int) -> dict[str, Any]:
    sc = with_(scenarios.get("paper-cascade"), duration=n_imu / 200.0 + 0.01)
    d = sc.simulate(0)
    vis = {float(t): j for j, t in enumerate(d.t_vis)}
    out: dict[str, Any] = {}
    makers = {
        "CascadeObserver": lambda: CascadeObserver(d.R[0], d.xi[0], d.v[0]),
        "CoupledObserver": lambda: CoupledObserver(d.R[0], d.xi[0], d.v[0]),
        "EKF": lambda: EKF(d.R[0], d.xi[0], d.v[0], sensors=sc.sensors),
    }
    for name, mk in makers.items():
        f = mk()
        t_imu = t_vis = 0.0
        n_vis = 0
        pc = time.perf_counter
        for k in range(min(n_imu, len(d.t))):
            t = float(d.t[k])
            a = pc()
            f.add_imu(t, d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
            b = pc()
            t_imu += b - a
            j = vis.get(t)
            if j is not None:
                a = pc()
                f.add_vision(t, d.bearing[j], d.normal[j])
                t_vis += pc() - a
                n_vis += 1
        n = min(n_imu, len(d.t))
        out[name] = {"imu_samples": n, "vision_samples": n_vis, "add_imu_us": 1e6 * t_imu / n,
                     "add_vision_us": 1e6 * t_vis / max(n_vis, 1),
                     "per_imu_sample_us": 1e6 * (t_imu + t_vis) / n, "imu_rate_hz": 200.0, "vision_rate_hz": 50.0}
    return out


def _offline(duration: float) -> dict[str, Any]:
    from ..cli import main as cli_main
    from ..io import Log, write_log

    base = scenarios.get("paper-cascade")
    import dataclasses

    sc = with_(base, duration=duration, sensors=dataclasses.replace(base.sensors, imu_rate=1000.0, vision_rate=50.0))
    d = sc.simulate(0)
    n = len(d.t)
    res: dict[str, Any] = {"log_duration_s": duration, "imu_rate_hz": 1000.0, "vision_rate_hz": 50.0,
                           "imu_samples": n}
    args = (d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal)
    # warm-up: load (or compile) the numba kernels outside the timed runs; the one-off cost is reported apart
    short = (d.t[:101], d.omega_B[:101], d.a_B[:101], d.omega_T[:101], d.a_T[:101], d.t_vis[:2], d.bearing[:2],
             d.normal[:2])
    with Timer() as tw:
        run_offline(sc.params(), *short, R0=d.R[0], xi0=d.xi[0])
        run_offline(ObserverParams_coupled(), *short, R0=d.R[0], xi0=d.xi[0])
    res["kernel_load_or_compile_s"] = tw.dt
    with Timer() as tc:
        run_offline(sc.params(), *args, R0=d.R[0], xi0=d.xi[0])
    with Timer() as tk:
        run_offline(ObserverParams_coupled(), *args, R0=d.R[0], xi0=d.xi[0])
    with Timer() as te:
        run_ekf_offline(EKFParams.from_sensors(sc.sensors), *args, R0=d.R[0], xi0=d.xi[0])
    res["run_offline_samples_per_s"] = {"cascade": n / tc.dt, "coupled": n / tk.dt, "ekf": n / te.dt}
    with tempfile.TemporaryDirectory() as tmp:
        rows = np.clip(np.rint(d.t_vis * 1000.0).astype(int), 0, n - 1)
        bearing = np.full((n, 3), np.nan)
        normal = np.full((n, 3), np.nan)
        bearing[rows], normal[rows] = d.bearing, d.normal
        src = Path(tmp) / "log.csv"
        write_log(src, Log(t=d.t, omega_B=d.omega_B, a_B=d.a_B, omega_T=d.omega_T, a_T=d.a_T, bearing=bearing,
                           normal=normal))
        buf = _io.StringIO()
        with Timer() as tcli, contextlib.redirect_stdout(buf):
            cli_main(["estimate", str(src), "-o", str(Path(tmp) / "est.csv")])
        res["cli_estimate_output"] = buf.getvalue().strip()
    res["cli_estimate_wall_s"] = tcli.dt
    res["cli_estimate_samples_per_s"] = n / tcli.dt
    res["extrapolated_1h_1kHz_s"] = {"cli_estimate": 3.6e6 / res["cli_estimate_samples_per_s"],
                                     **{k: 3.6e6 / v for k, v in res["run_offline_samples_per_s"].items()}}
    res["note"] = "1-hour figures extrapolated linearly from the shorter log"
    return res


def ObserverParams_coupled() -> Any:  # noqa: N802 - small helper
    from ..observers.params import ObserverParams

    return ObserverParams.coupled_default()


def _montecarlo(runs: int, duration: float) -> dict[str, Any]:
    from ..montecarlo import draw_initial, run_montecarlo

    sc = with_(scenarios.get("paper-cascade"), duration=duration)
    r = run_montecarlo(sc, runs=runs, seed=0, progress=False)
    out = {"runs": runs, "duration_s": duration, "observer_wall_s": r.wall_time,
           "observer_run_s_per_wall_s": runs * duration / r.wall_time, "workers": "all cores (run_montecarlo default)"}
    d = sc.simulate(0)
    draw = draw_initial(sc.initial, d.R[0], runs, np.random.default_rng([0, 1]))
    p = EKFParams.from_sensors(sc.sensors, initial=sc.initial)
    with Timer() as te:
        for i in range(0, runs, 100):
            sl = slice(i, min(runs, i + 100))
            run_ekf_offline(p, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal,
                            R0=draw.R0[sl], xi0=draw.xi0[sl], v0=draw.v0[sl], batch_shape=(sl.stop - sl.start,),
                            record_every=20)
    out["ekf_wall_s"] = te.dt
    out["ekf_run_s_per_wall_s"] = runs * duration / te.dt
    out["ekf_workers"] = "1 process, batches of 100"
    return out


def run(quick: bool, out: Path, *, n_stream: int | None = None, offline_s: float | None = None,
        mc_runs: int | None = None, mc_duration: float | None = None) -> dict[str, Any]:
    res: dict[str, Any] = {"benchmark": "compute", "machine": machine_info(),
                           "goals": {"streaming_us": STREAMING_GOAL_US, "offline_samples_per_s": OFFLINE_GOAL}}
    res["streaming"] = _streaming(n_stream or (400 if quick else 2000))
    res["offline"] = _offline(offline_s or (10.0 if quick else 60.0))
    res["montecarlo"] = _montecarlo(mc_runs or (50 if quick else 200), mc_duration or (5.0 if quick else 10.0))
    m = res["machine"]
    rows = [(k, v["add_imu_us"], v["add_vision_us"], v["per_imu_sample_us"], STREAMING_GOAL_US)
            for k, v in res["streaming"].items()]
    txt = [f"Machine: {m['cpu']}, {m['cores']} cores ({m['cores_available']} available), {m['platform']}, "
           f"numpy {m['numpy']}, load {m['load_average']}",
           table(["streaming", "add_imu [us]", "add_vision [us]", "per IMU sample [us]", "goal [us]"], rows,
                 title="Streaming (200 Hz IMU, 50 Hz vision; per IMU sample = add_imu + its share of add_vision)")]
    o = res["offline"]
    rows = [("relnav estimate (CLI, read+estimate+write)", o["cli_estimate_samples_per_s"],
             o["extrapolated_1h_1kHz_s"]["cli_estimate"])]
    rows += [(f"run_offline {k}" if k != "ekf" else "run_ekf_offline", v, o["extrapolated_1h_1kHz_s"][k])
             for k, v in o["run_offline_samples_per_s"].items()]
    txt.append(table(["offline", "samples/s", "1 h @ 1 kHz [s] (extrapolated)"], rows,
                     title=f"Offline on a {o['log_duration_s']:.0f} s, 1 kHz log ({o['imu_samples']} samples; goal "
                           f"{OFFLINE_GOAL:.0e} samples/s)"))
    mc = res["montecarlo"]
    txt.append(table(["Monte Carlo", "wall [s]", "run-s per wall-s"],
                     [("cascade (run_montecarlo)", mc["observer_wall_s"], mc["observer_run_s_per_wall_s"]),
                      ("EKF (batched, 1 process)", mc["ekf_wall_s"], mc["ekf_run_s_per_wall_s"])],
                     title=f"Monte Carlo throughput: {mc['runs']} runs x {mc['duration_s']:.0f} s, paper-cascade"))
    txt_s = "\n\n".join(txt)
    print(txt_s)
    res["table"] = txt_s
    write_json(out, "compute", res)
    return res
