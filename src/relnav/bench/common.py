"""Shared pieces of the benchmarks: the realistic noise model, batched drivers, tables, JSON, machine info.

Public so that studies and tests can run on the benchmarks' noise figures (:func:`realistic_sensors`) and logs
(:func:`bench_log`) without copying them."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..baselines.ekf import EKFParams, drive, run_ekf_offline
from ..lie import log_so3
from ..observers import core
from ..observers.params import ObserverParams
from ..sim.scenarios import Scenario
from ..sim.sensors import ImuNoise, SensorConfig, SimData

Array = np.ndarray

#: "Consumer MEMS in flight" noise used by the accuracy benchmark (and the RoA one), the same for both IMUs.
#: Datasheet white-noise densities (typical): Bosch BMI088 gyro 0.014 deg/s/sqrt(Hz) = 2.4e-4 rad/s/sqrt(Hz),
#: accel 175 ug/sqrt(Hz) = 1.7e-3 m/s^2/sqrt(Hz); TDK ICM-42688-P gyro 0.0028 deg/s/sqrt(Hz) = 4.9e-5,
#: accel 70 ug/sqrt(Hz) = 6.9e-4.  A vehicle's vibration raises the effective in-band noise well above the
#: datasheet figure, so the benchmark takes ~20x (gyro) and ~12x (accel) the BMI088 values.
GYRO_DENSITY = 5e-3  # rad/s/sqrt(Hz)
ACCEL_DENSITY = 2e-2  # m/s^2/sqrt(Hz)
#: vision: 0.005 rad per tangent axis (about 3.5 px at a 700 px focal length)
VISION_NOISE = 5e-3
NOISE_SOURCES = {
    "gyro_density_rad_s_sqrtHz": GYRO_DENSITY,
    "accel_density_m_s2_sqrtHz": ACCEL_DENSITY,
    "bearing_noise_rad": VISION_NOISE,
    "normal_noise_rad": VISION_NOISE,
    "datasheets": {
        "BMI088": {"gyro_deg_s_sqrtHz": 0.014, "accel_ug_sqrtHz": 175},
        "ICM-42688-P": {"gyro_deg_s_sqrtHz": 0.0028, "accel_ug_sqrtHz": 70},
    },
    "note": "about 20x (gyro) and 12x (accel) the BMI088 datasheet densities, for in-flight vibration",
}


def realistic_sensors(base: SensorConfig) -> SensorConfig:
    """``base`` with both IMUs at :data:`GYRO_DENSITY` / :data:`ACCEL_DENSITY` white noise and the bearing and
    normal at :data:`VISION_NOISE` (the benchmarks' "consumer MEMS in flight" figures)."""
    imu = ImuNoise(gyro_density=GYRO_DENSITY, accel_density=ACCEL_DENSITY)
    return dataclasses.replace(base, uav_imu=imu, target_imu=imu, bearing_noise=VISION_NOISE, normal_noise=VISION_NOISE)


def with_(sc: Scenario, duration: float | None = None, sensors: SensorConfig | None = None) -> Scenario:
    """A copy of ``sc`` with its ``duration`` and/or ``sensors`` replaced (None: kept)."""
    kw: dict[str, Any] = {}
    if duration is not None:
        kw["duration"] = float(duration)
    if sensors is not None:
        kw["sensors"] = sensors
    return dataclasses.replace(sc, **kw)


def stack_runs(runs: Sequence[SimData], field: str) -> Array:
    """(N, runs, 3) from per-run arrays (N, 3)."""
    return np.stack([getattr(r, field) for r in runs], axis=1)


def run_observer_batch(
    params: ObserverParams, runs: Sequence[SimData], R0: Array, xi0: Array, v0: Array, record_every: int
) -> Any:
    """The observers' pure step functions over runs with *different* noise (the IMU is per batch member,
    which :func:`relnav.observers.offline.run_offline` does not take), on the same time line and ordering."""
    d = runs[0]
    n = len(runs)
    init = core.initial_state(params, float(d.t[0]), R0, xi0, v0, (n,))
    return drive(
        init,
        lambda s, t1, i0, i1: core.propagate(s, params, t1, i0, i1),
        lambda s, b, nn: core.fuse_vision(s, params, b, nn),
        d.t,
        stack_runs(runs, "omega_B"),
        stack_runs(runs, "a_B"),
        stack_runs(runs, "omega_T"),
        stack_runs(runs, "a_T"),
        d.t_vis,
        stack_runs(runs, "bearing"),
        stack_runs(runs, "normal"),
        n_cov=params.n,
        batch_shape=(n,),
        record_every=record_every,
    )


def run_ekf_batch(
    params: EKFParams,
    runs: Sequence[SimData],
    R0: Array,
    xi0: Array,
    v0: Array,
    record_every: int,
    P0: Array | None = None,
) -> Any:
    """The EKF baseline over runs with different noise, as :func:`run_observer_batch`."""
    d = runs[0]
    return run_ekf_offline(
        params,
        d.t,
        stack_runs(runs, "omega_B"),
        stack_runs(runs, "a_B"),
        stack_runs(runs, "omega_T"),
        stack_runs(runs, "a_T"),
        d.t_vis,
        stack_runs(runs, "bearing"),
        stack_runs(runs, "normal"),
        R0=R0,
        xi0=xi0,
        v0=v0,
        P0=P0,
        batch_shape=(len(runs),),
        record_every=record_every,
    )


def errors(h: Any, R: Array, xi: Array, v: Array) -> tuple[Array, Array, Array]:
    """Attitude error angle [rad], position and velocity error vectors of a history against truth.

    Truth arrays are (K, 3, 3)/(K, 3) (one trajectory) or (K, n, ...) per run."""
    if R.ndim == h.R.ndim - 1:
        R, xi, v = R[:, None], xi[:, None], v[:, None]
    ang = np.linalg.norm(log_so3(R @ np.swapaxes(h.R, -1, -2)), axis=-1)
    return ang, xi - h.xi, v - h.v


def machine_info() -> dict[str, Any]:
    """Platform, Python, CPU model, core counts, numpy version and load average, for a benchmark's JSON."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        avail = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        avail = os.cpu_count()
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "cores_available": avail,
        "numpy": np.__version__,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]], title: str = "") -> str:
    """A plain-text table: the first column left-aligned, the others right-aligned, floats to 3 digits."""

    def f(x: Any) -> str:
        if isinstance(x, float):
            if not np.isfinite(x):
                return "n/a"
            return f"{x:.3g}" if (abs(x) >= 1e-3 or x == 0) else f"{x:.2e}"
        return str(x)

    cells = [[f(x) for x in r] for r in rows]
    w = [max(len(h), *(len(c[i]) for c in cells)) if cells else len(h) for i, h in enumerate(headers)]
    lines = [title] if title else []
    lines.append("  ".join(h.ljust(w[i]) if i == 0 else h.rjust(w[i]) for i, h in enumerate(headers)))
    for c in cells:
        lines.append("  ".join(x.ljust(w[i]) if i == 0 else x.rjust(w[i]) for i, x in enumerate(c)))
    return "\n".join(lines)


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def write_json(out: Path, name: str, obj: dict[str, Any]) -> Path:
    """Write ``obj`` to ``out/<name>.json`` (numpy values as plain JSON, non-finite floats as null)."""
    out.mkdir(parents=True, exist_ok=True)
    p = out / f"{name}.json"
    p.write_text(json.dumps(_plain(obj), indent=2) + "\n")
    return p


class Timer:
    """``with Timer() as t: ...`` leaves the wall time in ``t.dt`` [s]."""

    def __enter__(self) -> "Timer":
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *a: Any) -> None:
        self.dt = time.perf_counter() - self.t0


def bench_log(duration: float, imu_rate: float = 1000.0, vision_rate: float = 50.0, seed: int = 0) -> Any:
    """A ``relnav estimate`` input log of the paper-cascade scenario: ``duration`` s at ``imu_rate`` (both IMUs on
    every row), vision at ``vision_rate`` on its own times (on IMU rows when the rates divide), as a
    :class:`relnav.io.Log`."""
    from ..io import streams_log
    from ..sim import scenarios

    base = scenarios.get("paper-cascade")
    sc = with_(
        base, duration=duration, sensors=dataclasses.replace(base.sensors, imu_rate=imu_rate, vision_rate=vision_rate)
    )
    d = sc.simulate(seed)
    return streams_log(d.t, d.omega_B, d.a_B, None, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal)


__all__ = [
    "ACCEL_DENSITY",
    "GYRO_DENSITY",
    "NOISE_SOURCES",
    "VISION_NOISE",
    "Timer",
    "bench_log",
    "errors",
    "machine_info",
    "realistic_sensors",
    "run_ekf_batch",
    "run_observer_batch",
    "stack_runs",
    "table",
    "with_",
    "write_json",
]
