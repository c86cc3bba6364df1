"""Monte Carlo engine: many initial estimates on one scenario, vectorised over runs and spread over cores.

Runs are batched (the observers' step functions carry a batch axis), cut into chunks whose size depends only on
the number of runs, so the results are bit-for-bit the same whatever the number of worker processes.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InputError
from .lie import angle
from .observers.offline import run_offline
from .sim.scenarios import InitialError, Scenario
from .sim.sensors import SimData
from .sim.trajectory import _rx, _ry, _rz

Array = np.ndarray

#: convergence: attitude error below this angle and position error below this distance, until the end
CONVERGED_DEG = 1.0
CONVERGED_M = 0.10
ERROR_NAMES = ("normal", "attitude", "position", "velocity")
ERROR_LABELS = {
    "normal": r"$1 - e_3^\top \hat R \eta$",
    "attitude": r"$\mathrm{tr}(I_3 - \hat R R^\top)$",
    "position": r"$\|\xi - \hat\xi\|$ [m]",
    "velocity": r"$\|v - \hat v\|$ [m/s]",
}


@dataclass(frozen=True)
class InitialDraw:
    R0: Array  # (runs, 3, 3)
    xi0: Array  # (runs, 3)
    v0: Array
    attitude_error_deg: Array  # (runs,) angle of R_hat(0) R(0)^T


def draw_initial(init: InitialError, R_true0: Array, runs: int, rng: np.random.Generator) -> InitialDraw:
    """Initial estimates as in §5 (see :class:`~relnav.sim.scenarios.InitialError`)."""
    if init.uniform_attitude:
        R_err = Rotation.random(runs, random_state=rng).as_matrix()
    else:
        e = np.deg2rad(rng.normal(init.attitude_mean_deg, init.attitude_std_deg, size=(runs, 3)))
        R_err = _rz(e[:, 2]) @ _ry(e[:, 1]) @ _rx(e[:, 0])
    xi0 = rng.normal(np.asarray(init.xi_mean), init.xi_std, size=(runs, 3))
    v0 = rng.normal(np.asarray(init.v_mean), init.v_std, size=(runs, 3))
    ang = np.rad2deg(np.arccos(np.clip(0.5 * (np.trace(R_err, axis1=1, axis2=2) - 1), -1, 1)))
    return InitialDraw(R0=R_err @ R_true0, xi0=xi0, v0=v0, attitude_error_deg=ang)


def error_series(R_hat: Array, xi_hat: Array, v_hat: Array, R: Array, xi: Array, v: Array) -> dict[str, Array]:
    """The four error measures of §5 (Figs. 3-4); estimates (K, runs, ...) against truth (K, ...).

    ``1 - e3^T R_hat eta = 2 sin^2(phi/2)`` and ``tr(I - R_hat R^T) = 4 sin^2(theta/2)`` are evaluated from the
    angles ``phi`` (between ``R_hat eta`` and ``e3``) and ``theta`` (of ``R_hat R^T``), themselves from
    ``atan2``: the direct formulas lose everything below ~1e-16 to cancellation.
    """
    Rtil = R_hat @ np.swapaxes(R, -1, -2)[:, None]  # R_tilde = R_hat R^T
    theta = angle(Rtil)
    eta = R[:, 2, :]  # eta = R^T e3, i.e. the third row of R
    r = np.einsum("knij,kj->kni", R_hat, eta)  # R_hat eta
    phi = np.arctan2(np.linalg.norm(r[..., :2], axis=-1), r[..., 2])
    return {
        "normal": 2.0 * np.sin(0.5 * phi) ** 2,
        "attitude": 4.0 * np.sin(0.5 * theta) ** 2,
        "position": np.linalg.norm(xi_hat - xi[:, None], axis=-1),
        "velocity": np.linalg.norm(v_hat - v[:, None], axis=-1),
        "attitude_deg": np.rad2deg(theta),
    }


def attitude_angle_deg(tr_err: Array) -> Array:
    """Rotation angle from ``tr(I - R_tilde) = 2 (1 - cos angle)``."""
    return np.rad2deg(np.arccos(np.clip(1.0 - 0.5 * tr_err, -1.0, 1.0)))


def convergence_time(t: Array, ok: Array) -> Array:
    """First time after which ``ok`` (K, runs) stays true to the end; NaN where it is false at the end."""
    K = len(t)
    bad = ~ok
    last_bad = np.where(bad.any(axis=0), K - 1 - np.argmax(bad[::-1], axis=0), -1)
    out = np.full(ok.shape[1], np.nan)
    conv = last_bad < K - 1
    out[conv] = t[last_bad[conv] + 1]
    return out


def percentiles(x: Array, q: tuple[float, ...] = (5, 50, 95)) -> list[float | None]:
    """Percentiles over all runs by linear interpolation (numpy's default).  NaN (a run that never converged)
    counts as +infinity, so a percentile above the converged fraction is ``None`` (not reached), never a
    percentile of the converged runs only."""
    x = np.where(np.isnan(x), np.inf, np.asarray(x, dtype=float))
    with np.errstate(invalid="ignore"):
        p = np.percentile(x, q)
    return [float(v) if np.isfinite(v) else None for v in p]


@dataclass(frozen=True)
class MonteCarloResult:
    """Per-run error time series of one scenario and their summary.

    ``errors[name]`` is (K, runs) for ``name`` in normal, attitude, position, velocity (see ERROR_LABELS).
    """

    scenario: Scenario
    t: Array
    errors: dict[str, Array]
    initial: InitialDraw
    seed: int
    wall_time: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def runs(self) -> int:
        return self.errors["position"].shape[1]

    @property
    def attitude_deg(self) -> Array:
        return self.errors["attitude_deg"]

    @property
    def converged_mask(self) -> Array:
        return (self.attitude_deg < CONVERGED_DEG) & (self.errors["position"] < CONVERGED_M)

    @property
    def convergence_time(self) -> Array:
        return convergence_time(self.t, self.converged_mask)

    def bands(self, name: str, q: tuple[float, float, float] = (5, 50, 95)) -> Array:
        """(3, K) percentiles over runs at every recorded time."""
        return np.percentile(self.errors[name], q, axis=1)

    def summary(self) -> dict[str, Any]:
        ct = self.convergence_time
        fin = {k: percentiles(v[-1]) for k, v in self.errors.items()}
        return {
            "scenario": self.scenario.name,
            "observer": self.scenario.observer,
            "runs": self.runs,
            "seed": self.seed,
            "duration_s": float(self.t[-1]),
            "final_error_p5_p50_p95": fin,
            "convergence_time_p5_p50_p95_s": percentiles(ct),
            "fraction_converged": float(np.mean(np.isfinite(ct))),
            "convergence_criterion": f"attitude < {CONVERGED_DEG} deg and position < {CONVERGED_M} m until the end",
            "wall_time_s": self.wall_time,
            "scenario_parameters": self.scenario.to_dict(),
        }

    def to_pandas(self) -> Any:
        """Long table: one row per (run, time) with the four errors.  Needs the ``pandas`` extra."""
        try:
            import pandas as pd
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("to_pandas() needs pandas: pip install 'relnav[pandas]'") from e
        K, n = self.errors["position"].shape
        data = {"run": np.tile(np.arange(n), K), "t": np.repeat(self.t, n)}
        for k, v in self.errors.items():
            data[k] = v.reshape(-1)
        return pd.DataFrame(data)

    def save_runs(self, path: str | Path) -> Path:
        """Per-run time series as a compressed ``.npz`` (t, errors, initial estimates)."""
        path = Path(path)
        np.savez_compressed(path, t=self.t, **{f"err_{k}": v for k, v in self.errors.items()},
                            R0=self.initial.R0, xi0=self.initial.xi0, v0=self.initial.v0,
                            convergence_time=self.convergence_time,
                            scenario=json.dumps(self.scenario.to_dict()))
        return path

    def plot(self, path: str | Path | None = None) -> Any:
        from .plot import plot_errors

        return plot_errors(self, path)


#: runs per batch; fixed so that results never depend on the number of workers
CHUNK = 25


def _run_chunk(args: tuple[Scenario, SimData, Array, Array, Array, int]) -> dict[str, Array]:
    scen, data, R0, xi0, v0, every = args
    h = run_offline(scen.params(), data.t, data.omega_B, data.a_B, data.omega_T, data.a_T, data.t_vis,
                    data.bearing, data.normal, R0=R0, xi0=xi0, v0=v0, batch_shape=(len(R0),), record_every=every)
    idx = np.arange(0, len(data.t), every)
    return error_series(h.R, h.xi, h.v, data.R[idx], data.xi[idx], data.v[idx])


def _progress(total: int, desc: str, enabled: bool | None) -> Any:
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc=desc, unit="run", leave=False)


def run_montecarlo(scenario: Scenario, runs: int | None = None, seed: int | None = None, *,
                   workers: int | None = None, record_rate: float = 10.0,
                   progress: bool | None = None) -> MonteCarloResult:
    """Run ``runs`` initial estimates (default ``scenario.runs``) on ``scenario``, seeded by ``seed``.

    The trajectory and sensors are simulated once (seeded with ``seed``), the initial estimates drawn from
    ``scenario.initial`` with the same seed; errors are recorded at ``record_rate`` Hz.
    """
    runs = scenario.runs if runs is None else int(runs)
    if runs < 1:
        raise InputError(f"runs must be >= 1, got {runs}", where="runs")
    seed = scenario.seed if seed is None else int(seed)
    t_start = time.perf_counter()
    data = scenario.simulate(seed)
    rng = np.random.default_rng([seed, 1])
    draw = draw_initial(scenario.initial, data.R[0], runs, rng)
    every = max(1, int(round(scenario.sensors.imu_rate / record_rate)))
    chunks = [(scenario, data, draw.R0[i:i + CHUNK], draw.xi0[i:i + CHUNK], draw.v0[i:i + CHUNK], every)
              for i in range(0, runs, CHUNK)]
    workers = min(len(chunks), workers or os.cpu_count() or 1)
    bar = _progress(runs, scenario.name, progress)
    parts: list[dict[str, Array]] = []
    if workers <= 1:
        for c in chunks:
            parts.append(_run_chunk(c))
            if bar is not None:
                bar.update(len(c[2]))
    else:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            for c, part in zip(chunks, ex.map(_run_chunk, chunks)):
                parts.append(part)
                if bar is not None:
                    bar.update(len(c[2]))
    if bar is not None:
        bar.close()
    errors = {k: np.concatenate([p[k] for p in parts], axis=1) for k in parts[0]}
    t = data.t[::every]
    return MonteCarloResult(scenario=scenario, t=t, errors=errors, initial=draw, seed=seed,
                            wall_time=time.perf_counter() - t_start)


def format_summary(s: dict[str, Any]) -> str:
    """A printed table of one scenario's summary."""
    f = s["final_error_p5_p50_p95"]
    ct = s["convergence_time_p5_p50_p95_s"]
    rows = [
        ("attitude error [deg]", f["attitude_deg"]),
        ("normal error 1-e3'R_hat eta", f["normal"]),
        ("position error [m]", f["position"]),
        ("velocity error [m/s]", f["velocity"]),
        ("convergence time [s]", ct),
    ]
    out = [f"{s['scenario']} ({s['observer']} observer): {s['runs']} runs, seed {s['seed']}, "
           f"{s['duration_s']:.0f} s simulated, wall {s['wall_time_s']:.1f} s",
           f"  {'final value':<30}{'p5':>12}{'median':>12}{'p95':>12}"]
    for name, (a, b, c) in rows:
        out.append(f"  {name:<30}{_fmt(a):>12}{_fmt(b):>12}{_fmt(c):>12}")
    out.append(f"  converged ({s['convergence_criterion']}): {100 * s['fraction_converged']:.0f}% of runs")
    return "\n".join(out)


def _fmt(x: float) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "not conv."
    return f"{x:.3g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.2e}"
