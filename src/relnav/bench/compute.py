"""Benchmark 3 -- compute cost: streaming step, offline kernel throughput, ``relnav estimate`` end to end (a
600,000-row log, CSV and Parquet in/out: the whole command's wall time and the read / run / write split),
Monte Carlo throughput.  ``run_estimate`` gives only the end-to-end figures.

The streaming step is also given as a ratio to a **floor** measured in the same run (issue 27, Targets: bar 8x,
goal 3x): a compiled 7x7 covariance propagation ``P <- F P F^T + Q dt`` (the coupled observer's Riccati
dimension, ``F`` built from the sample) on arrays that stay resident between calls, called from Python once
per sample with the sample as Python floats (:func:`floor_step_us`): what any compiled per-sample step costs
from Python at least (one dispatch of a compiled function and a little arithmetic), so the ratio measures the
streaming layer's bookkeeping and validation.

Targets (bar / goal): streaming step 20 / 5 us, offline kernel 1e6 / 3e6 IMU samples/s, ``relnav estimate``
in :data:`ESTIMATE_TARGETS`.  The numpy reference is measured as it is; the 1-hour 1 kHz figure is extrapolated
from a shorter log (cost is linear in the number of samples).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..baselines.ekf import EKF, EKFParams, run_ekf_offline
from ..observers.offline import run_offline
from ..observers.params import ObserverParams
from ..observers.streaming import CascadeObserver, CoupledObserver
from ..sim import scenarios
from .._jit import njit
from .common import Timer, bench_log, machine_info, table, with_, write_json

STREAMING_GOAL_US = 5.0  # bar 20 us, goal 5 us
#: streaming step / floor (issue 27 Targets): bar, goal
FLOOR_RATIO_TARGETS = (8.0, 3.0)
#: state dimension of the floor (the coupled observer's Riccati: xi, v, theta)
FLOOR_N = 7
OFFLINE_GOAL = 3e6  # bar 1e6, goal 3e6 samples/s
#: relnav estimate end to end, rows/s of the whole command (bar, goal)
ESTIMATE_TARGETS = {"csv": (2e5, 5e5), "parquet": (5e5, 1.5e6)}


@njit(cache=True)
def _floor_kernel(
    P: Any,
    W: Any,
    F: Any,
    Q: Any,
    last: Any,
    t: float,
    w0: float,
    w1: float,
    w2: float,
    a0: float,
    a1: float,
    a2: float,
    wt0: float,
    wt1: float,
    wt2: float,
    at0: float,
    at1: float,
    at2: float,
) -> None:  # pragma: no cover - compiled
    """One sample of the floor: ``P <- F P F^T + Q dt`` in place, ``F = I + A dt`` built from the sample.

    ``A`` has the coupled observer's structure (eqs. pv_observer and §4.4): ``-omega_B^x`` on the position and
    velocity blocks, the identity from velocity to position, and ``a_T^x e3`` from the angle to the velocity;
    ``dt`` is the time since the previous sample (kept in ``last``).  ``a_B`` and ``omega_T`` are taken (the
    step receives them too) but only the gyro and ``a_T`` shape ``A``: the floor is the covariance cost, not
    the observer's.  Plain loops: at 7x7 no BLAS call pays off."""
    dt = t - last[0]
    last[0] = t
    last[1] += a0 + a1 + a2 + wt0 + wt1 + wt2  # the values are read, as a step would
    n = P.shape[0]
    for i in range(n):
        for j in range(n):
            F[i, j] = 1.0 if i == j else 0.0
    for b in range(2):
        o = 3 * b
        F[o + 0, o + 1] = w2 * dt
        F[o + 0, o + 2] = -w1 * dt
        F[o + 1, o + 0] = -w2 * dt
        F[o + 1, o + 2] = w0 * dt
        F[o + 2, o + 0] = w1 * dt
        F[o + 2, o + 1] = -w0 * dt
    for k in range(3):
        F[k, 3 + k] = dt
    F[3, 6] = at1 * dt  # a_T x e3 = (a_T,y, -a_T,x, 0)
    F[4, 6] = -at0 * dt
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += F[i, k] * P[k, j]
            W[i, j] = acc
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += W[i, k] * F[j, k]
            P[i, j] = acc + Q[i, j] * dt


def floor_step_us(n: int = 2000, repeats: int = 3, rate_hz: float = 200.0) -> dict[str, Any]:
    """The floor of the streaming step [us per sample]: :func:`_floor_kernel` on resident arrays, called once
    per sample from a Python loop with the sample handed over as Python floats (time, both gyros, both
    accelerometers: what ``add_imu`` receives), on the samples of the paper-cascade scenario at ``rate_hz``;
    median of ``repeats``.  The first call (compile or cache load) is outside the timing."""
    import dataclasses
    import statistics

    base = scenarios.get("paper-cascade")
    sc = with_(base, duration=n / rate_hz + 0.01, sensors=dataclasses.replace(base.sensors, imu_rate=rate_hz))
    d = sc.simulate(0)
    m = min(n, len(d.t))
    rows = [
        (float(d.t[k]), *d.omega_B[k].tolist(), *d.a_B[k].tolist(), *d.omega_T[k].tolist(), *d.a_T[k].tolist())
        for k in range(m)
    ]
    Q = np.diag([0.005] * 3 + [0.01] * 3 + [0.001])
    F, W = np.zeros((FLOOR_N, FLOOR_N)), np.zeros((FLOOR_N, FLOOR_N))
    _floor_kernel(np.eye(FLOOR_N), W, F, Q, np.zeros(2), *rows[0])  # compile / load outside the timing
    kern = _floor_kernel
    pc = time.perf_counter
    walls = []
    for _ in range(repeats):
        P = 2.0 * np.eye(FLOOR_N)
        last = np.array([rows[0][0] - 1.0 / rate_hz, 0.0])
        a = pc()
        for r in rows:
            kern(P, W, F, Q, last, *r)
        walls.append(pc() - a)
        if not np.all(np.isfinite(P)):
            raise RuntimeError("the floor's covariance is not finite")
    return {
        "per_sample_us": statistics.median(walls) / m * 1e6,
        "per_sample_us_runs": [w / m * 1e6 for w in walls],
        "samples": m,
        "state_dim": FLOOR_N,
        "rate_hz": rate_hz,
        "what": "compiled P <- F P F^T + Q dt (7x7, F from the sample, resident arrays), one call per sample "
        "from Python with the sample as 13 Python floats",
    }


def _streaming(n_imu: int, repeats: int = 3) -> dict[str, Any]:
    """Per IMU sample: ``add_imu`` plus its share of 30 Hz ``add_vision`` (200 Hz IMU), median of ``repeats`` runs,
    samples given as Python floats (as a flight computer's driver hands them over; numpy rows cost ~1-2 us more
    in validation).  The numpy reference (core.propagate + fuse_vision on one state, the streaming maths
    without its bookkeeping or the compiled kernel) is timed on the same samples for the ratio."""
    import dataclasses
    import statistics

    from ..observers import core

    base = scenarios.get("paper-cascade")
    sc = with_(
        base, duration=n_imu / 200.0 + 0.01, sensors=dataclasses.replace(base.sensors, imu_rate=200.0, vision_rate=30.0)
    )
    d = sc.simulate(0)
    n = min(n_imu, len(d.t))
    rows = [
        (float(d.t[k]), d.omega_B[k].tolist(), d.a_B[k].tolist(), d.omega_T[k].tolist(), d.a_T[k].tolist())
        for k in range(n)
    ]
    k_of = {float(t): j for j, t in enumerate(d.t_vis)}
    # 30 Hz frames between the 200 Hz samples: each given right after the first IMU sample past its time
    vis_after: dict[int, list[int]] = {}
    for j, tv in enumerate(d.t_vis):
        k = int(np.searchsorted(d.t, tv))
        if k < n:
            vis_after.setdefault(k, []).append(j)
    del k_of
    frames = {
        k: [(float(d.t_vis[j]), d.bearing[j].tolist(), d.normal[j].tolist()) for j in js] for k, js in vis_after.items()
    }
    out: dict[str, Any] = {}
    makers = {
        "CascadeObserver": lambda: CascadeObserver(d.R[0], d.xi[0], d.v[0]),
        "CoupledObserver": lambda: CoupledObserver(d.R[0], d.xi[0], d.v[0]),
        "EKF": lambda: EKF(d.R[0], d.xi[0], d.v[0], sensors=sc.sensors),
    }
    pc = time.perf_counter
    for name, mk in makers.items():
        walls = []
        for _ in range(repeats):
            f = mk()
            a = pc()
            for k, r in enumerate(rows):
                f.add_imu(*r)
                for fr in frames.get(k, ()):
                    f.add_vision(*fr)
            walls.append(pc() - a)
        per = statistics.median(walls) / n * 1e6
        out[name] = {
            "imu_samples": n,
            "vision_samples": sum(len(v) for v in frames.values()),
            "per_imu_sample_us": per,
            "per_imu_sample_us_runs": [w / n * 1e6 for w in walls],
            "imu_rate_hz": 200.0,
            "vision_rate_hz": 30.0,
        }
    for name, coupled in (("CascadeObserver", False), ("CoupledObserver", True)):  # the numpy reference
        prm = ObserverParams.coupled_default() if coupled else ObserverParams.cascade()
        m = min(n, 400)
        walls = []
        for _ in range(repeats):
            st = core.initial_state(prm, rows[0][0], d.R[0], d.xi[0], d.v[0])
            prev = core.ImuSample(*(np.array(x) for x in rows[0][1:]))
            a = pc()
            for k in range(1, m):
                cur = core.ImuSample(*(np.array(x) for x in rows[k][1:]))
                st = core.propagate(st, prm, rows[k][0], prev, cur)
                for fr in frames.get(k, ()):
                    st = core.fuse_vision(st, prm, np.array(fr[1]), np.array(fr[2]))
                prev = cur
            walls.append(pc() - a)
        ref = statistics.median(walls) / (m - 1) * 1e6
        out[name]["numpy_reference_us"] = ref
        out[name]["speedup_vs_numpy"] = ref / out[name]["per_imu_sample_us"]
    return out


def _offline(duration: float) -> dict[str, Any]:
    base = scenarios.get("paper-cascade")
    import dataclasses

    sc = with_(base, duration=duration, sensors=dataclasses.replace(base.sensors, imu_rate=1000.0, vision_rate=50.0))
    d = sc.simulate(0)
    n = len(d.t)
    res: dict[str, Any] = {"log_duration_s": duration, "imu_rate_hz": 1000.0, "vision_rate_hz": 50.0, "imu_samples": n}
    args = (d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal)
    # warm-up: load (or compile) the numba kernels outside the timed runs; the one-off cost is reported apart
    short = (
        d.t[:101],
        d.omega_B[:101],
        d.a_B[:101],
        d.omega_T[:101],
        d.a_T[:101],
        d.t_vis[:2],
        d.bearing[:2],
        d.normal[:2],
    )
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
    res["extrapolated_1h_1kHz_s"] = {k: 3.6e6 / v for k, v in res["run_offline_samples_per_s"].items()}
    res["note"] = "1-hour figures extrapolated linearly from the shorter log"
    return res


def _estimate_end_to_end(duration: float) -> dict[str, Any]:
    """``relnav estimate`` on a ``duration`` s, 1 kHz log (600 s = 600,000 rows), CSV in/out (default columns)
    and Parquet in/out: the whole command's wall time in a new process (start-up, imports, kernel load from the
    on-disk cache included) and, in this process, the read / run / write split of :func:`relnav.pipeline.estimate_log`."""
    import subprocess
    import sys

    from ..io import write_log
    from ..pipeline import estimate_log

    with Timer() as tl:
        log = bench_log(duration)
    n = len(log.t)
    res: dict[str, Any] = {
        "log_duration_s": duration,
        "rows": n,
        "imu_rate_hz": 1000.0,
        "vision_rate_hz": 50.0,
        "make_log_s": tl.dt,
        "targets_rows_per_s": ESTIMATE_TARGETS,
        "formats": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        tmpd = Path(tmp)
        # warm-up: a short log through the same command, so that the numba cache exists (compile time apart)
        write_log(tmpd / "warm.csv", bench_log(1.0))
        with Timer() as tw:
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "relnav.cli",
                    "estimate",
                    str(tmpd / "warm.csv"),
                    "-o",
                    str(tmpd / "warm_out.csv"),
                ],
                check=True,
                capture_output=True,
            )
        res["warm_up_command_s"] = tw.dt
        for fmt, ext in (("csv", ".csv"), ("parquet", ".parquet")):
            src, dst = tmpd / f"log{ext}", tmpd / f"est{ext}"
            with Timer() as tin:
                write_log(src, log)
            with Timer() as tcmd:
                p = subprocess.run(
                    [sys.executable, "-m", "relnav.cli", "estimate", str(src), "-o", str(dst)],
                    capture_output=True,
                    text=True,
                )
            if p.returncode != 0:
                raise RuntimeError(f"relnav estimate failed: {p.stderr.strip()}")
            cpu0 = time.process_time()
            r = estimate_log(src, dst)
            cpu = time.process_time() - cpu0  # all threads of this process (polars reads/writes in parallel)
            tm = r.timings
            res["formats"][fmt] = {
                "command_wall_s": tcmd.dt,
                "command_rows_per_s": n / tcmd.dt,
                "command_output": p.stdout.strip(),
                "in_process": {
                    "read_s": tm.read,
                    "run_s": tm.run,
                    "write_s": tm.write,
                    "total_s": tm.total,
                    "rows_per_s": n / tm.total,
                    "run_samples_per_s": n / tm.run,
                    "process_cpu_s": cpu,
                    "load_average": list(os.getloadavg()),
                },
                "input_bytes": src.stat().st_size,
                "output_bytes": dst.stat().st_size,
                "write_input_s": tin.dt,
                "output_columns": r.names,
            }
    res["command"] = "python -m relnav.cli estimate LOG -o OUT   (LOG, OUT: .csv or .parquet)"
    return res


def _estimate_table(e: dict[str, Any]) -> str:
    rows = []
    for fmt, f in e["formats"].items():
        ip = f["in_process"]
        bar, goal = e["targets_rows_per_s"][fmt]
        rows.append(
            (
                f"{fmt} in/out",
                f["command_wall_s"],
                f["command_rows_per_s"],
                ip["read_s"],
                ip["run_s"],
                ip["write_s"],
                ip["rows_per_s"],
                f"{bar:.0e} / {goal:.0e}",
            )
        )
    return table(
        [
            "relnav estimate",
            "command wall [s]",
            "rows/s",
            "read [s]",
            "run [s]",
            "write [s]",
            "in-process rows/s",
            "bar / goal",
        ],
        rows,
        title=f"relnav estimate end to end, {e['rows']} rows ({e['log_duration_s']:.0f} s at 1 kHz, "
        f"vision 50 Hz), default columns; command = new process, split = estimate_log in process",
    )


def run_estimate(quick: bool, out: Path, *, duration: float | None = None) -> dict[str, Any]:
    """Only the end-to-end ``relnav estimate`` figures (600 s log; 60 s with ``quick``)."""
    res: dict[str, Any] = {"benchmark": "estimate", "machine": machine_info()}
    res["estimate"] = _estimate_end_to_end(duration or (60.0 if quick else 600.0))
    txt = _estimate_table(res["estimate"])
    print(txt)
    res["table"] = txt
    write_json(out, "estimate", res)
    return res


def ObserverParams_coupled() -> Any:  # small helper
    from ..observers.params import ObserverParams

    return ObserverParams.coupled_default()


def _montecarlo(runs: int, duration: float) -> dict[str, Any]:
    from ..montecarlo import draw_initial, run_montecarlo

    sc = with_(scenarios.get("paper-cascade"), duration=duration)
    r = run_montecarlo(sc, runs=runs, seed=0, progress=False)
    out = {
        "runs": runs,
        "duration_s": duration,
        "observer_wall_s": r.wall_time,
        "observer_run_s_per_wall_s": runs * duration / r.wall_time,
        "workers": "all cores (run_montecarlo default)",
    }
    d = sc.simulate(0)
    draw = draw_initial(sc.initial, d.R[0], runs, np.random.default_rng([0, 1]))
    p = EKFParams.from_sensors(sc.sensors, initial=sc.initial)
    with Timer() as te:
        for i in range(0, runs, 100):
            sl = slice(i, min(runs, i + 100))
            run_ekf_offline(
                p,
                d.t,
                d.omega_B,
                d.a_B,
                d.omega_T,
                d.a_T,
                d.t_vis,
                d.bearing,
                d.normal,
                R0=draw.R0[sl],
                xi0=draw.xi0[sl],
                v0=draw.v0[sl],
                batch_shape=(sl.stop - sl.start,),
                record_every=20,
            )
    out["ekf_wall_s"] = te.dt
    out["ekf_run_s_per_wall_s"] = runs * duration / te.dt
    out["ekf_workers"] = "1 process, batches of 100"
    return out


def run(
    quick: bool,
    out: Path,
    *,
    n_stream: int | None = None,
    offline_s: float | None = None,
    mc_runs: int | None = None,
    mc_duration: float | None = None,
    estimate_s: float | None = None,
) -> dict[str, Any]:
    res: dict[str, Any] = {
        "benchmark": "compute",
        "machine": machine_info(),
        "goals": {"streaming_us": STREAMING_GOAL_US, "offline_samples_per_s": OFFLINE_GOAL},
    }
    res["streaming"] = _streaming(n_stream or (400 if quick else 2000))
    res["floor"] = floor_step_us(n_stream or (400 if quick else 2000))
    res["floor"]["ratio_targets"] = {"bar": FLOOR_RATIO_TARGETS[0], "goal": FLOOR_RATIO_TARGETS[1]}
    for v in res["streaming"].values():
        v["floor_ratio"] = v["per_imu_sample_us"] / res["floor"]["per_sample_us"]
    res["offline"] = _offline(offline_s or (10.0 if quick else 60.0))
    # the end-to-end log: 600 s (60 s quick), or as short as the offline log when only that is given (smoke tests)
    res["estimate"] = _estimate_end_to_end(
        estimate_s or (offline_s if offline_s is not None and offline_s < 10 else (60.0 if quick else 600.0))
    )
    csv_cmd = res["estimate"]["formats"]["csv"]
    res["offline"]["cli_estimate_wall_s"] = csv_cmd["command_wall_s"]  # the CSV in/out command, as before
    res["offline"]["cli_estimate_samples_per_s"] = csv_cmd["command_rows_per_s"]
    res["montecarlo"] = _montecarlo(mc_runs or (50 if quick else 200), mc_duration or (5.0 if quick else 10.0))
    m = res["machine"]
    rows = [
        (
            k,
            v["per_imu_sample_us"],
            v.get("numpy_reference_us", float("nan")),
            v.get("speedup_vs_numpy", float("nan")),
            v["floor_ratio"],
            STREAMING_GOAL_US,
        )
        for k, v in res["streaming"].items()
    ]
    fl = res["floor"]
    rows.append(("floor (7x7 F P F^T + Q dt)", fl["per_sample_us"], float("nan"), float("nan"), 1.0, float("nan")))
    txt = [
        f"Machine: {m['cpu']}, {m['cores']} cores ({m['cores_available']} available), {m['platform']}, "
        f"numpy {m['numpy']}, load {m['load_average']}",
        table(
            ["streaming", "per IMU sample [us] (median)", "numpy reference [us]", "ratio", "/ floor", "goal [us]"],
            rows,
            title="Streaming (200 Hz IMU, 30 Hz vision between the IMU samples; per IMU sample = add_imu + "
            "its share of add_vision); / floor: the step over the compiled 7x7 F P F^T + Q dt called once per "
            f"sample from Python (bar {FLOOR_RATIO_TARGETS[0]:g}x, goal {FLOOR_RATIO_TARGETS[1]:g}x)",
        ),
    ]
    o = res["offline"]
    txt.append(_estimate_table(res["estimate"]))
    rows = [
        (f"run_offline {k}" if k != "ekf" else "run_ekf_offline", v, o["extrapolated_1h_1kHz_s"][k])
        for k, v in o["run_offline_samples_per_s"].items()
    ]
    txt.append(
        table(
            ["offline", "samples/s", "1 h @ 1 kHz [s] (extrapolated)"],
            rows,
            title=f"Offline on a {o['log_duration_s']:.0f} s, 1 kHz log ({o['imu_samples']} samples; goal "
            f"{OFFLINE_GOAL:.0e} samples/s)",
        )
    )
    mc = res["montecarlo"]
    txt.append(
        table(
            ["Monte Carlo", "wall [s]", "run-s per wall-s"],
            [
                ("cascade (run_montecarlo)", mc["observer_wall_s"], mc["observer_run_s_per_wall_s"]),
                ("EKF (batched, 1 process)", mc["ekf_wall_s"], mc["ekf_run_s_per_wall_s"]),
            ],
            title=f"Monte Carlo throughput: {mc['runs']} runs x {mc['duration_s']:.0f} s, paper-cascade",
        )
    )
    txt_s = "\n\n".join(txt)
    print(txt_s)
    res["table"] = txt_s
    write_json(out, "compute", res)
    return res
