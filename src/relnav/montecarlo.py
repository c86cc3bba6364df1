"""Monte Carlo engine: many runs of one scenario, each with its own sensors and initial estimate.

**Seed rule.**  Run ``r`` of a Monte Carlo seeded ``seed`` has the seed :func:`run_seed` ``(seed, r)`` (63 bits of
``numpy.random.SeedSequence(seed, spawn_key=(r,))``, i.e. the ``r``-th child of ``SeedSequence(seed)``).  That
one integer fixes the run: its sensors are ``scenario.simulate(run_seed)`` (noise, per-run turn-on biases,
outliers, dropouts: :func:`relnav.sim.sensors.corrupt`) and its initial estimate is drawn from
``numpy.random.default_rng([run_seed, 1])`` (attitude) and ``default_rng([run_seed, 2])`` (position, velocity):
:func:`draw_initial_runs`.  ``relnav reproduce`` and ``relnav sweep`` share the rule, so one
grid point of a sweep reproduces ``relnav reproduce`` run for run.

**Batching.**  Runs are cut into chunks whose size depends only on the number of runs, and every run's numbers
depend only on its seed (the compiled kernel treats the batch members independently), so the results are
bit-for-bit the same whatever the number of worker processes.  The noise-free part of the sensors is simulated
once per scenario (:func:`relnav.sim.sensors.clean_streams`, cached per process) and corrupted per run; when
the IMUs are noise free the whole chunk runs as one batch of the vectorised kernel (vision noise per member),
otherwise each run is its own call (``run_offline`` takes one IMU stream for the whole batch).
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
from typing import Any, Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ._jit import ensure_compiled, stderr_note
from .errors import InputError
from .lie import angle
from .observers.offline import run_offline
from .sim.scenarios import InitialError, Scenario
from .sim.sensors import (
    CleanStreams,
    SimData,
    clean_streams,
    corrupt,
    corrupt_vision,
    imu_is_random,
    on_uav_clock,
    vision_is_random,
)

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

    @staticmethod
    def concatenate(parts: Sequence["InitialDraw"]) -> "InitialDraw":
        return InitialDraw(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in ("R0", "xi0", "v0", "attitude_error_deg"))
        )


def _euler_zyx(e: Array) -> Array:
    """``Rz(e2) Ry(e1) Rx(e0)`` for rows of ZYX Euler angles [rad]."""
    return Rotation.from_euler("ZYX", e[:, ::-1]).as_matrix()


def _angle_in_range(lo: float, hi: float, u: Array) -> Array:
    """Inverse CDF of the rotation angle of a rotation uniform on SO(3), ``F(t) = (t - sin t)/pi``, restricted to
    ``[lo, hi]`` [rad]: ``u`` in [0, 1) maps to the angle (bisection to round-off: F is increasing)."""
    g = lambda t: t - np.sin(t)
    target = g(lo) + u * (g(hi) - g(lo))
    a, b = np.full_like(u, lo), np.full_like(u, hi)
    for _ in range(64):
        m = 0.5 * (a + b)
        below = g(m) < target
        a, b = np.where(below, m, a), np.where(below, b, m)
    return 0.5 * (a + b)


def uniform_so3_fraction(lo_deg: float, hi_deg: float) -> float:
    """Probability that a rotation uniform on SO(3) has its angle in ``[lo, hi]`` degrees: ``F(hi) - F(lo)`` with
    ``F(t) = (t - sin t)/pi`` (the angle's density is ``(1 - cos t)/pi``)."""
    lo, hi = math.radians(lo_deg), math.radians(hi_deg)
    return ((hi - math.sin(hi)) - (lo - math.sin(lo))) / math.pi


def draw_initial(init: InitialError, R_true0: Array, runs: int, rng: np.random.Generator) -> InitialDraw:
    """Initial estimates as in §5 (see :class:`~relnav.sim.scenarios.InitialError`): ``runs`` draws from ``rng``.

    With ``uniform_attitude`` and an ``attitude_range_deg`` narrower than [0, 180], the attitude error is uniform
    on SO(3) conditioned on its angle lying in the range: angle by the inverse CDF, axis uniform on the sphere.
    """
    lo, hi = init.attitude_range_deg
    if init.uniform_attitude and (lo, hi) == (0.0, 180.0):
        R_err = Rotation.random(runs, random_state=rng).as_matrix()
    elif init.uniform_attitude:
        th = _angle_in_range(math.radians(lo), math.radians(hi), rng.random(runs))
        axis = rng.normal(size=(runs, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        R_err = Rotation.from_rotvec(axis * th[:, None]).as_matrix()
    else:
        e = np.deg2rad(rng.normal(init.attitude_mean_deg, init.attitude_std_deg, size=(runs, 3)))
        R_err = _euler_zyx(e)
    xi0 = rng.normal(np.asarray(init.xi_mean), init.xi_std, size=(runs, 3))
    v0 = rng.normal(np.asarray(init.v_mean), init.v_std, size=(runs, 3))
    ang = np.rad2deg(np.arccos(np.clip(0.5 * (np.trace(R_err, axis1=1, axis2=2) - 1), -1, 1)))
    return InitialDraw(R0=R_err @ R_true0, xi0=xi0, v0=v0, attitude_error_deg=ang)


def run_seed(seed: int, run: int) -> int:
    """The seed of run ``run`` of a Monte Carlo (or sweep point) seeded ``seed``: the ``run``-th child of
    ``numpy.random.SeedSequence(seed)``, as a 63-bit integer (so it fits a signed 64-bit column)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be an integer >= 0, got {seed!r}", where="seed")
    if run < 0:
        raise InputError(f"run index must be >= 0, got {run}", where="run")
    state = np.random.SeedSequence(int(seed), spawn_key=(int(run),)).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))


def run_seeds(seed: int, runs: Sequence[int]) -> Array:
    """:func:`run_seed` of every run index in ``runs`` (int64)."""
    return np.array([run_seed(seed, r) for r in runs], dtype=np.int64)


def draw_initial_runs(init: InitialError, R_true0: Array, seeds: Sequence[int]) -> InitialDraw:
    """One initial estimate per run seed (the seed rule): the attitude from ``numpy.random.default_rng([seed, 1])``
    (uniform on SO(3): a normal 4-vector, the quaternion ``(x, y, z, w)`` once normalised; restricted to an angle
    range: a uniform number for the angle's CDF, then a normal 3-vector for the axis; otherwise the three ZYX
    Euler angles), ``xi_hat(0)`` then ``v_hat(0)`` from ``default_rng([seed, 2])`` -- so a run keeps its position
    and velocity draws whatever the attitude law (e.g. in every bin of a stratified design).  The numbers are
    drawn run by run and mapped to rotations in one vectorised step."""
    n = len(seeds)
    lo, hi = init.attitude_range_deg
    full = (lo, hi) == (0.0, 180.0)
    k = 4 if init.uniform_attitude else 3
    att = np.empty((n, k))
    xi0 = np.empty((n, 3))
    v0 = np.empty((n, 3))
    xm, vm = np.asarray(init.xi_mean, float), np.asarray(init.v_mean, float)
    for i, sd in enumerate(seeds):
        rng = np.random.default_rng([int(sd), 1])
        if init.uniform_attitude and full:
            att[i] = rng.normal(size=4)
        elif init.uniform_attitude:
            att[i, 0] = rng.random()
            att[i, 1:] = rng.normal(size=3)
        else:
            att[i] = rng.normal(init.attitude_mean_deg, init.attitude_std_deg, size=3)
        rng = np.random.default_rng([int(sd), 2])
        xi0[i] = rng.normal(xm, init.xi_std, size=3)
        v0[i] = rng.normal(vm, init.v_std, size=3)
    if init.uniform_attitude and full:
        R_err = Rotation.from_quat(att).as_matrix()  # normalises: a normal 4-vector gives the uniform measure
    elif init.uniform_attitude:
        th = _angle_in_range(math.radians(lo), math.radians(hi), att[:, 0])
        axis = att[:, 1:] / np.linalg.norm(att[:, 1:], axis=1, keepdims=True)
        R_err = Rotation.from_rotvec(axis * th[:, None]).as_matrix()
    else:
        R_err = _euler_zyx(np.deg2rad(att))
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
    #: each run's seed (:func:`run_seed`): ``scenario.simulate(run_seeds[r])`` are the sensors of run ``r``
    run_seeds: Array | None = None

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
            "seed_rule": "run r: numpy.random.SeedSequence(seed, spawn_key=(r,)), 63 bits (relnav.montecarlo.run_seed)",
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
        extra = {} if self.run_seeds is None else {"run_seeds": self.run_seeds}
        np.savez_compressed(
            path,
            t=self.t,
            **{f"err_{k}": v for k, v in self.errors.items()},
            **extra,
            R0=self.initial.R0,
            xi0=self.initial.xi0,
            v0=self.initial.v0,
            convergence_time=self.convergence_time,
            scenario=json.dumps(self.scenario.to_dict()),
        )
        return path

    def plot(self, path: str | Path | None = None) -> Any:
        from .plot import plot_errors

        return plot_errors(self, path)


#: runs per batch; fixed so that results never depend on the number of workers
CHUNK = 25
#: estimators a batch can run: the scenario's own observer, either observer, or the EKF baselines
ESTIMATORS = ("scenario", "cascade", "coupled", "ekf", "iekf")

_CLEAN_CACHE: dict[str, CleanStreams] = {}


def _clean(scenario: Scenario) -> CleanStreams:
    """The noise-free streams of ``scenario`` (deterministic; cached per process, a few entries)."""
    key = repr((scenario.uav, scenario.target, scenario.duration, scenario.sensors))  # frozen dataclasses
    hit = _CLEAN_CACHE.get(key)
    if hit is None:
        hit = clean_streams(scenario.uav, scenario.target, scenario.duration, scenario.sensors)
        if len(_CLEAN_CACHE) >= 4:
            _CLEAN_CACHE.pop(next(iter(_CLEAN_CACHE)))
        _CLEAN_CACHE[key] = hit
    return hit


def run_sensors(scenario: Scenario, seed: int) -> SimData:
    """The sensors of the run with seed ``seed`` (a :func:`run_seed`): ``scenario.simulate(seed)``, bit for bit,
    from the cached noise-free streams."""
    s = scenario.sensors
    if s.imu_jitter > 0:  # the sample times themselves are random
        return scenario.simulate(seed)
    return corrupt(_clean(scenario), s, np.random.default_rng(seed))


@dataclass(frozen=True)
class RunBatch:
    """Error time series of a batch of runs: ``errors[name]`` (K, n) at times ``t`` (K,), the runs' indices and
    seeds, their initial estimates, and the wall time of the batch [s]."""

    t: Array
    errors: dict[str, Array]
    runs: Array
    seeds: Array
    initial: InitialDraw
    wall_time: float


def _estimator_fn(scenario: Scenario, estimator: str) -> Any:
    """``fn(data, R0, xi0, v0, every, per_run_imu) -> (R, xi, v)`` histories (K, n, ...) for one estimator."""
    if estimator in ("ekf", "iekf"):
        from .baselines.ekf import EKFParams, run_ekf_offline

        p = EKFParams.from_sensors(
            scenario.sensors, initial=scenario.initial, iterations=3 if estimator == "iekf" else 1
        )

        def ekf(d: Any, R0: Array, xi0: Array, v0: Array, every: int) -> tuple[Array, Array, Array]:
            h = run_ekf_offline(
                p,
                d.t,
                d.omega_B,
                d.a_B,
                d.omega_T,
                d.a_T,
                d.t_vis,
                d.bearing,
                d.normal,
                R0=R0,
                xi0=xi0,
                v0=v0,
                batch_shape=(len(R0),),
                record_every=every,
            )
            return h.R, h.xi, h.v

        return ekf
    if estimator in ("cascade", "coupled") and estimator != scenario.observer:
        import dataclasses

        scenario = dataclasses.replace(scenario, observer=estimator)
    op = scenario.params()

    def obs(d: Any, R0: Array, xi0: Array, v0: Array, every: int) -> tuple[Array, Array, Array]:
        h = run_offline(
            op,
            d.t,
            d.omega_B,
            d.a_B,
            d.omega_T,
            d.a_T,
            d.t_vis,
            d.bearing,
            d.normal,
            R0=R0,
            xi0=xi0,
            v0=v0,
            batch_shape=(len(R0),),
            record_every=every,
        )
        return h.R, h.xi, h.v

    return obs


def _stack(runs: Sequence[SimData], name: str) -> Array:
    return np.stack([getattr(r, name) for r in runs], axis=1)


def run_batch(
    scenario: Scenario, seed: int, runs: Sequence[int], *, record_rate: float = 10.0, estimator: str = "scenario"
) -> RunBatch:
    """Runs ``runs`` (indices) of the Monte Carlo of ``scenario`` seeded ``seed`` (the module's seed rule), with
    ``estimator`` (:data:`ESTIMATORS`; default the scenario's observer).  Errors recorded at ``record_rate`` Hz.

    The unit of work of both ``run_montecarlo`` and ``relnav sweep``: its numbers depend only on the scenario,
    the seed and the run indices, never on how runs are grouped into batches.
    """
    if estimator not in ESTIMATORS:
        raise InputError(f"unknown estimator {estimator!r}; known: {', '.join(ESTIMATORS)}", where="estimator")
    t_start = time.perf_counter()
    runs = np.asarray(list(runs), dtype=np.int64)
    seeds = run_seeds(seed, runs)
    s = scenario.sensors
    every = max(1, int(round(s.imu_rate / record_rate)))
    fn = _estimator_fn(scenario, estimator)
    ekf = estimator in ("ekf", "iekf")
    if s.imu_jitter > 0:  # random sample times: everything per run
        datas = [scenario.simulate(int(q)) for q in seeds]
        truth: Any = datas[0]
    else:
        clean = _clean(scenario)
        truth = clean
        datas = None
    draw = draw_initial_runs(scenario.initial, truth.R[0], seeds)
    shared = None  # one data set for the whole batch (vision per member where it is random)
    if datas is None and not imu_is_random(s):
        if not vision_is_random(s):
            shared = corrupt(clean, s, np.random.default_rng(0))  # draws nothing: the same for every seed
        elif s.dropout_rate == 0:  # per-member vision, rows missing in the same places for every run
            vis = [corrupt_vision(clean, s, np.random.default_rng(int(q)))[:2] for q in seeds]
            shared = _replace(
                corrupt(clean, s, np.random.default_rng(int(seeds[0]))),
                bearing=np.stack([b for b, _ in vis], axis=1),
                normal=np.stack([n for _, n in vis], axis=1),
            )
    if shared is None and datas is None:
        datas = [corrupt(clean, s, np.random.default_rng(int(q))) for q in seeds]
    if shared is None and ekf and s.dropout_rate == 0 and s.imu_jitter == 0:
        # the EKF driver takes per-member IMU streams: still one batch
        shared = _replace(
            datas[0], **{k: _stack(datas, k) for k in ("omega_B", "a_B", "omega_T", "a_T", "bearing", "normal")}
        )
    # a target IMU on its own clock (own rate, jitter, link delay) at the UAV IMU times: the offline estimators
    # take both IMUs on one time line (a different rate was a shape error; jittered times were taken as the UAV's)
    if shared is not None:
        R, xi, v = fn(on_uav_clock(shared), draw.R0, draw.xi0, draw.v0, every)
    else:
        parts = [
            fn(on_uav_clock(d), draw.R0[i : i + 1], draw.xi0[i : i + 1], draw.v0[i : i + 1], every)
            for i, d in enumerate(datas)
        ]
        R, xi, v = (np.concatenate([p[j] for p in parts], axis=1) for j in range(3))
    idx = np.arange(0, len(truth.t), every)
    err = error_series(R, xi, v, truth.R[idx], truth.xi[idx], truth.v[idx])
    return RunBatch(
        t=truth.t[idx], errors=err, runs=runs, seeds=seeds, initial=draw, wall_time=time.perf_counter() - t_start
    )


def _replace(d: SimData, **kw: Array) -> SimData:
    import dataclasses

    return dataclasses.replace(d, **kw)


def _run_chunk(args: tuple[Scenario, int, range, float]) -> RunBatch:
    scen, seed, runs, rate = args
    return run_batch(scen, seed, runs, record_rate=rate)


def _progress(total: int, desc: str, enabled: bool | None, unit: str = "run") -> Any:
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc=desc, unit=unit, leave=False)


def run_montecarlo(
    scenario: Scenario,
    runs: int | None = None,
    seed: int | None = None,
    *,
    workers: int | None = None,
    record_rate: float = 10.0,
    progress: bool | None = None,
    report: Callable[[str], None] | None = stderr_note,
) -> MonteCarloResult:
    """Run ``runs`` runs (default ``scenario.runs``) of ``scenario``, seeded by ``seed`` (default the scenario's).

    Each run draws its own sensors (noise, turn-on biases, outliers, dropouts) and initial estimate from its
    :func:`run_seed`; errors are recorded at ``record_rate`` Hz.  The compiled kernel is compiled (or loaded)
    here once, before any worker starts (:func:`relnav._jit.ensure_compiled`); ``report`` gets a line when that
    compile is needed (default: stderr; None for silence).
    """
    runs = scenario.runs if runs is None else int(runs)
    if runs < 1:
        raise InputError(f"runs must be >= 1, got {runs}", where="runs")
    seed = scenario.seed if seed is None else int(seed)
    run_seed(seed, 0)  # validates the seed
    t_start = time.perf_counter()
    ensure_compiled(report)  # once here, not in every worker at the same time (forked workers inherit it)
    chunks = [(scenario, seed, range(i, min(runs, i + CHUNK)), record_rate) for i in range(0, runs, CHUNK)]
    workers = min(len(chunks), workers or os.cpu_count() or 1)
    bar = _progress(runs, scenario.name, progress)
    parts: list[RunBatch] = []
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
    errors = {k: np.concatenate([p.errors[k] for p in parts], axis=1) for k in parts[0].errors}
    return MonteCarloResult(
        scenario=scenario,
        t=parts[0].t,
        errors=errors,
        initial=InitialDraw.concatenate([p.initial for p in parts]),
        seed=seed,
        wall_time=time.perf_counter() - t_start,
        run_seeds=np.concatenate([p.seeds for p in parts]),
    )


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
    out = [
        f"{s['scenario']} ({s['observer']} observer): {s['runs']} runs, seed {s['seed']}, "
        f"{s['duration_s']:.0f} s simulated, wall {s['wall_time_s']:.1f} s",
        f"  {'final value':<30}{'p5':>12}{'median':>12}{'p95':>12}",
    ]
    for name, (a, b, c) in rows:
        out.append(f"  {name:<30}{_fmt(a):>12}{_fmt(b):>12}{_fmt(c):>12}")
    out.append(f"  converged ({s['convergence_criterion']}): {100 * s['fraction_converged']:.0f}% of runs")
    return "\n".join(out)


def _fmt(x: float) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "not conv."
    return f"{x:.3g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.2e}"
