"""Robustness benchmark: both observers in their one datasheet configuration and the EKF, on held-out random draws.

``relnav bench --only robustness [--draws N] [--workers K | --scheduler ADDR]`` (issue 26, item 2; method and
measured figures in docs/robustness.md).

**Draws.**  Seeds ``TEST_SEED0, TEST_SEED0 + 1, ...`` of :func:`relnav.sim.random_scenario` (the *test* range:
reporting only, never tuning).  Each draw ``S`` is run as drawn (biases on) and as ``S0 = without_biases(S)``.

**Estimators** (all from the same initial estimate, :func:`relnav.montecarlo.draw_initial_runs` of the draw):

* ``cascade`` and ``coupled`` with ``relnav.tuned_gains(observer, gyro_noise, accel_noise, bearing_noise,
  normal_noise, vision_rate, estimate_bias)`` from the draw's datasheet (the two IMUs' densities in quadrature
  mean), ``estimate_bias=True`` on ``S`` and ``False`` on ``S0``;
* the EKF baseline (:meth:`EKFParams.from_sensors`: the same noise, ``P0`` from the draw's initial-error law) on
  ``S0``, in the compiled loop (:func:`relnav.baselines.ekf_nb.run_ekf_offline`, the numpy EKF's twin);
* the posterior Cramér-Rao bound of ``S0`` (no bias states in it), on its noise-free truth
  (:func:`relnav.baselines.ekf_nb.posterior_crlb`).

**Scores** per (draw, estimator, biases): RMSE of the attitude error [deg] and of the position error [m] over the
second half of the run, the RMSE over the second and the last quarter (growth), the final errors, the error time
series at ``RECORD_RATE`` Hz (Parquet list columns).  *Diverged*: second-half attitude RMSE > 5 deg, or position
RMSE > max(1 m, 10 % of the mean range over the second half), or a non-finite estimate.

**Observability** (on the truth, :func:`relnav.excitation.margins`, 10 s windows every 1 s over the whole run;
a test passes when it holds on at least half of the covered windows):

* cascade yaw: PE of the normal, ``pe_eta >= pe_eta_min`` (:func:`pe_eta_min`: the window's normals would fix
  the yaw to 1 deg): the platform's normal must move (``omega_T x eta`` persistently exciting), else the
  cascade's attitude sees only the tilt;
* coupled yaw: the normal's PE as above, *or* the coupled system's yaw information ``yaw_info >= YAW_INFO_MIN``
  (horizontal platform acceleration; ``yaw_info_ab`` when the biases are estimated: a platform specific force
  constant in its own frame trades with the accelerometer bias);
* range: PE of the bearing (``pe_pv_ok``) and ``pe_pv_v / pe_pv >= RANGE_V_RATIO_MIN`` (not a straight pass at
  constant velocity); with biases also ``pe_pv_ab / pe_pv >= RANGE_AB_RATIO_MIN``.

* tilt (the cascade and the coupled observer only): normals available, at least :data:`NORMAL_RATE_MIN` per
  second in the window, on at least half of the windows.  The two observers take their tilt from the normal
  alone (the paper's complementary filter); beyond the draw's ``normal_max_range`` or in long dropouts their
  attitude is not observable to them (the EKF estimates it from the bearings' dynamics as well).

An estimator is *judged* on a draw when its yaw, its tilt and the range pass (the EKF: either yaw test and the
range).  The rest are
reported apart: their divergence count and the growth of the error from the second to the last quarter.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..errors import InputError

#: the first seed of the test range (``relnav.sim.TEST_SEED0`` once the bank exists)
TEST_SEED0_FALLBACK = 1_000_000
#: error time series rate [Hz]
RECORD_RATE = 2.0
DIVERGED_DEG = 5.0
DIVERGED_M = 1.0
DIVERGED_RANGE_FRACTION = 0.10
#: excitation windows [s], evaluation step [s], fraction of covered windows a test must hold on
EXC_WINDOW = 10.0
EXC_STEP = 1.0
EXC_FRACTION = 0.5
#: the tilt test: normals per second a window needs (the observers' only tilt measurement) [Hz]
NORMAL_RATE_MIN = 1.0
#: the cascade's yaw counts as observable on a window when the normals of that window alone would fix the yaw to
#: this standard deviation [rad] (1 deg): ``sigma_n / sqrt(pe_eta * f_v * window) <= YAW_STD_MAX``, i.e. a
#: Fisher information ``pe_eta * f_v * window / sigma_n^2`` of the yaw from the normal's motion (see
#: docs/robustness.md: the monitor's own ``pe_eta = 0.05``, a ~13 deg rms tilt swing, is a convergence-speed
#: threshold that no sea-state-2 deck reaches although the cascade converges there)
YAW_STD_MAX = math.radians(1.0)
#: the configurations run on every draw: (estimator, biases)
CONFIGS = (("cascade", True), ("cascade", False), ("coupled", True), ("coupled", False), ("ekf", False))
GENERATOR = "relnav.sim:random_scenario"
#: per-row columns of the result files (besides the engine's point, run, seed)
COLUMNS = (
    "estimator",
    "biases",
    "platform",
    "path",
    "sensors",
    "initial",
    "uniform_attitude",
    "duration_s",
    "range_m",
    "att_rmse_deg",
    "pos_rmse_m",
    "att_q2_deg",
    "att_q4_deg",
    "pos_q2_m",
    "pos_q4_m",
    "att_final_deg",
    "pos_final_m",
    "diverged",
    "nonfinite",
    "crlb_att_deg",
    "crlb_pos_m",
    "obs_cascade_yaw",
    "obs_coupled_yaw",
    "obs_range",
    "obs_tilt",
    "judged",
    "exc_pe_eta",
    "exc_yaw_info",
    "exc_yaw_info_ab",
    "exc_pe_pv",
    "exc_range_v_ratio",
    "exc_range_ab_ratio",
    "exc_normal_windows",
    "wall_s",
    "t_s",
    "att_err_deg",
    "pos_err_m",
)


# ------------------------------------------------------------------------------------------- draws


def _generator(ref: str) -> Callable[..., Any]:
    from ..sweep.spec import resolve

    refs = [ref] + (["relnav.sim.bank:random_scenario"] if ref == GENERATOR else [])
    err: Exception | None = None
    for r in refs:  # the bank's module while relnav.sim does not export it yet
        try:
            return resolve(r)  # type: ignore[no-any-return]
        except Exception as e:  # noqa: BLE001 - the bank may not be installed yet
            err = err or e
    raise InputError(f"no scenario generator {ref!r} ({err})", where="generator") from None


def without_biases(sc: Any) -> Any:
    """``relnav.sim.without_biases`` when the bank provides it, else: every IMU bias, spread and walk zero."""
    for mod in ("relnav.sim", "relnav.sim.bank"):
        try:
            import importlib

            return importlib.import_module(mod).without_biases(sc)
        except (ImportError, AttributeError):
            continue
    z = (0.0, 0.0, 0.0)

    def clean(imu: Any) -> Any:
        return dataclasses.replace(
            imu, gyro_bias=z, accel_bias=z, gyro_bias_rw=0.0, accel_bias_rw=0.0, gyro_bias_std=0.0, accel_bias_std=0.0
        )

    s = sc.sensors
    return dataclasses.replace(
        sc, sensors=dataclasses.replace(s, uav_imu=clean(s.uav_imu), target_imu=clean(s.target_imu))
    )


def builtin_draw(seed: int, *, platform: str = "any", sensors: str = "any", duration: float | None = None) -> Any:
    """A small stand-in generator for tests and smoke runs (not the bank): a built-in scenario by ``seed % 3``
    (``paper-cascade``, ``paper-coupled``, ``level-static``) with the issue's consumer sensors (gyro 0.003,
    accel 0.03 per sample at 200 Hz; bearing 0.3 deg, normal 0.5 deg, 30 Hz), turn-on biases, and ~15 deg /
    0.8 m initial errors (uniform attitude for ``seed % 4 == 3``)."""
    from ..sim import scenarios
    from ..sim.scenarios import InitialError
    from ..sim.sensors import ImuNoise

    names = ("paper-cascade", "paper-coupled", "level-static")
    name = names[seed % 3]
    base = scenarios.get(name)
    rng = np.random.default_rng([seed, 26])
    imu_rate = 200.0
    gd, ad = 0.003 / math.sqrt(imu_rate), 0.03 / math.sqrt(imu_rate)
    imus = [
        ImuNoise(
            gyro_density=gd,
            accel_density=ad,
            gyro_bias=tuple(rng.normal(0, 0.005, 3)),
            accel_bias=tuple(rng.normal(0, 0.05, 3)),
        )
        for _ in range(2)
    ]
    sens = dataclasses.replace(
        base.sensors,
        imu_rate=imu_rate,
        vision_rate=30.0,
        uav_imu=imus[0],
        target_imu=imus[1],
        bearing_noise=math.radians(0.3),
        normal_noise=math.radians(0.5),
    )
    uniform = seed % 4 == 3
    start = dataclasses.replace(base, duration=0.05, sensors=sens).simulate(0)  # the true xi(0), v(0)
    init = InitialError(
        attitude_mean_deg=0.0,
        attitude_std_deg=15.0 / math.sqrt(3.0),
        xi_mean=tuple(float(x) for x in start.xi[0]),
        xi_std=0.8 / math.sqrt(3.0),
        v_mean=tuple(float(x) for x in start.v[0]),
        v_std=0.2,
        uniform_attitude=uniform,
    )
    sc = dataclasses.replace(
        base, duration=float(duration or 30.0), sensors=sens, initial=init, runs=1, seed=int(seed), name=f"{name}"
    )
    tags = {"platform": name, "path": "circle", "sensors": "consumer", "initial": "uniform" if uniform else "moderate"}
    try:
        return dataclasses.replace(sc, tags=tags)
    except TypeError:  # Scenario without tags (before the bank): carried aside
        object.__setattr__(sc, "_robust_tags", tags)
        return sc


def _tags(sc: Any) -> dict[str, Any]:
    t = getattr(sc, "tags", None) or getattr(sc, "_robust_tags", None) or {}
    return dict(t)


# ----------------------------------------------------------------------------------------- scoring


def _datasheet(sens: Any) -> dict[str, float]:
    """``tuned_gains``' datasheet inputs from a draw's sensors: each IMU density as the rms of the two IMUs',
    the vision noise (floored at 1e-4 rad: the gains need a positive figure) and rate."""
    g = math.sqrt(0.5 * (sens.uav_imu.gyro_density**2 + sens.target_imu.gyro_density**2))
    a = math.sqrt(0.5 * (sens.uav_imu.accel_density**2 + sens.target_imu.accel_density**2))
    return dict(
        gyro_noise=max(g, 1e-6),
        accel_noise=max(a, 1e-5),
        bearing_noise=max(sens.bearing_noise, 1e-4),
        normal_noise=max(sens.normal_noise, 1e-4),
        vision_rate=float(sens.vision_rate),
    )


def observer_params(observer: str, sc: Any, estimate_bias: bool) -> Any:
    """The observer's parameters in the benchmark's configuration: ``tuned_gains`` from the draw's datasheet,
    ``estimate_bias`` as said, the yaw prior unknown when the initial attitude may be far off and else that of the
    initial-error law (``initial_yaw_std``, the EKF's prior)."""
    from ..observers.params import ObserverParams
    from ..tuning import tuned_gains

    init = sc.initial
    unknown = bool(init.uniform_attitude or abs(init.attitude_mean_deg) + 2 * init.attitude_std_deg > 45.0)
    ds = _datasheet(sc.sensors)
    # otherwise the yaw prior of the initial-error law, as the EKF's P0 (EKFParams.from_sensors)
    yaw = (
        {} if unknown else {"initial_yaw_std": math.radians(math.hypot(init.attitude_mean_deg, init.attitude_std_deg))}
    )
    try:
        g = tuned_gains(observer, **ds, estimate_bias=estimate_bias, initial_yaw_unknown=unknown, **yaw)
    except TypeError:  # a tuned_gains without initial_yaw_unknown / initial_yaw_std
        g = tuned_gains(observer, **ds, estimate_bias=estimate_bias)
    g = {**g, "estimate_bias": estimate_bias}
    g.setdefault("p_BC", tuple(sc.sensors.p_BC))
    base = ObserverParams.coupled_default if observer == "coupled" else ObserverParams.cascade
    return base(**g)


def noise_free(sc: Any) -> Any:
    """The draw's noise-free counterpart (true inputs, every vision sample, no outliers), for the bound."""
    from ..sim.sensors import ImuNoise

    s = sc.sensors
    clean = dataclasses.replace(
        s,
        uav_imu=ImuNoise(),
        target_imu=ImuNoise(),
        bearing_noise=0.0,
        normal_noise=0.0,
        outlier_rate=0.0,
        flip_rate=0.0,
        dropout_rate=0.0,
        imu_jitter=0.0,
        vision_latency=(0.0, 0.0),
        target_link_delay=0.0,
        target_imu_rate=0.0,
    )
    return dataclasses.replace(sc, sensors=clean)


def on_uav_clock(d: Any) -> Any:
    """:func:`relnav.sim.sensors.on_uav_clock` (the target IMU at the UAV IMU times), with vision samples after the
    last IMU sample dropped (the simulator no longer makes them; kept for data made before)."""
    from ..sim.sensors import on_uav_clock as resample

    keep = np.asarray(d.t_vis) <= d.t[-1]
    if not keep.all():
        d = dataclasses.replace(
            d,
            t_vis=d.t_vis[keep],
            bearing=d.bearing[keep],
            normal=d.normal[keep],
            t_vis_arrival=None if d.t_vis_arrival is None else d.t_vis_arrival[keep],
        )
    return resample(d)


@dataclasses.dataclass(frozen=True)
class Observability:
    """The excitation tests of one draw's truth (see the module docstring) and the medians they rest on."""

    cascade_yaw: bool
    coupled_yaw: bool
    coupled_yaw_bias: bool
    range: bool
    range_bias: bool
    pe_eta: float
    yaw_info: float
    yaw_info_ab: float
    pe_pv: float
    range_v_ratio: float
    range_ab_ratio: float
    #: normals available (:func:`normal_availability`); set from the draw's vision, not its truth
    tilt: bool = True
    normal_windows: float = 1.0


def normal_availability(t_vis: Any, normal: Any, t0: float, t1: float) -> float:
    """The fraction of :data:`EXC_WINDOW` windows (every :data:`EXC_STEP` s over ``[t0, t1]``) holding at least
    ``NORMAL_RATE_MIN * EXC_WINDOW`` normals."""
    tv = np.asarray(t_vis, float)
    ok = np.isfinite(np.asarray(normal, float)).all(axis=-1) if len(tv) else np.zeros(0, bool)
    tn = np.sort(tv[ok])
    starts = np.arange(float(t0), max(float(t1) - EXC_WINDOW, float(t0)) + 1e-9, EXC_STEP)
    n = np.searchsorted(tn, starts + EXC_WINDOW) - np.searchsorted(tn, starts)
    return float(np.mean(n >= NORMAL_RATE_MIN * EXC_WINDOW)) if len(starts) else 0.0


def pe_eta_min(normal_noise: float, vision_rate: float, window: float = EXC_WINDOW) -> float:
    """The smallest ``pe_eta`` at which a window's normals fix the yaw to :data:`YAW_STD_MAX` (see there)."""
    sn = max(float(normal_noise), 1e-4)
    return (sn / YAW_STD_MAX) ** 2 / (float(vision_rate) * window)


def observability(truth: Any, normal_noise: float = 0.0, vision_rate: float = 30.0) -> Observability:
    """The tests on the truth at 20 Hz (the margins are smooth; this keeps their cost ~0.1 s a draw);
    ``normal_noise`` [rad] and ``vision_rate`` [Hz] set the cascade's yaw threshold (:func:`pe_eta_min`)."""
    from ..excitation import RANGE_AB_RATIO_MIN, RANGE_V_RATIO_MIN, YAW_INFO_MIN, margins

    step = max(1, int(round((len(truth.t) - 1) / max(truth.t[-1] - truth.t[0], 1e-9) / 20.0)))
    s = slice(None, None, step)
    cam = truth.xi[s] + np.asarray(getattr(truth, "p_BC", (0.0, 0.0, 0.0)), float)
    y = cam / np.linalg.norm(cam, axis=1, keepdims=True)
    m = margins(
        truth.t[s],
        truth.omega_B[s],
        truth.omega_T[s],
        truth.a_T[s],
        bearing=y,
        R=truth.R[s],
        window=EXC_WINDOW,
        step=EXC_STEP,
    )
    cov = m.coverage >= 1.0 - 1e-9
    if not np.any(cov):  # a run shorter than a window: judged on what there is
        cov = np.ones(len(m), dtype=bool)

    def frac(x: Any) -> bool:
        return bool(np.mean(np.asarray(x, dtype=bool)[cov]) >= EXC_FRACTION)

    with np.errstate(invalid="ignore", divide="ignore"):
        rv = m.pe_pv_v / m.pe_pv
        ra = m.pe_pv_ab / m.pe_pv
    eta_ok = np.nan_to_num(m.pe_eta) >= pe_eta_min(normal_noise, vision_rate)
    pv_ok = m.pe_pv_ok & (np.nan_to_num(rv) >= RANGE_V_RATIO_MIN)

    def med(x: Any) -> float:
        v = np.asarray(x, float)[cov]
        v = v[np.isfinite(v)]
        return float(np.median(v)) if len(v) else float("nan")

    return Observability(
        cascade_yaw=frac(eta_ok),
        coupled_yaw=frac(eta_ok | (np.nan_to_num(m.yaw_info) >= YAW_INFO_MIN)),
        coupled_yaw_bias=frac(eta_ok | (np.nan_to_num(m.yaw_info_ab) >= YAW_INFO_MIN)),
        range=frac(pv_ok),
        range_bias=frac(pv_ok & (np.nan_to_num(ra) >= RANGE_AB_RATIO_MIN)),
        pe_eta=med(m.pe_eta),
        yaw_info=med(m.yaw_info),
        yaw_info_ab=med(m.yaw_info_ab),
        pe_pv=med(m.pe_pv),
        range_v_ratio=med(rv),
        range_ab_ratio=med(ra),
    )


def judged(estimator: str, biases: bool, ob: Observability) -> bool:
    """Whether ``estimator``'s state is observable on the draw (its yaw and the range pass their tests)."""
    rng = ob.range_bias if biases else ob.range
    if estimator == "cascade":
        return ob.cascade_yaw and ob.tilt and rng
    if estimator == "coupled":
        return (ob.coupled_yaw_bias if biases else ob.coupled_yaw) and ob.tilt and rng
    return (ob.cascade_yaw or ob.coupled_yaw) and rng


def _rms(x: Any) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x * x))) if len(x) else float("nan")


def scores(t: Any, att_deg: Any, pos_m: Any, range_m: float) -> dict[str, Any]:
    """The per-row scores of one error time series (see the module docstring)."""
    t = np.asarray(t, float)
    a = np.asarray(att_deg, float)
    p = np.asarray(pos_m, float)
    T0, T1 = t[0], t[-1]
    half = t >= T0 + 0.5 * (T1 - T0)
    q2 = (t >= T0 + 0.25 * (T1 - T0)) & ~half
    q4 = t >= T0 + 0.75 * (T1 - T0)
    nonfinite = not (np.all(np.isfinite(a)) and np.all(np.isfinite(p)))
    a_rmse, p_rmse = _rms(a[half]), _rms(p[half])
    lim = max(DIVERGED_M, DIVERGED_RANGE_FRACTION * range_m)
    div = nonfinite or not (a_rmse <= DIVERGED_DEG and p_rmse <= lim)
    return {
        "att_rmse_deg": a_rmse,
        "pos_rmse_m": p_rmse,
        "att_q2_deg": _rms(a[q2]),
        "att_q4_deg": _rms(a[q4]),
        "pos_q2_m": _rms(p[q2]),
        "pos_q4_m": _rms(p[q4]),
        "att_final_deg": float(a[-1]),
        "pos_final_m": float(p[-1]),
        "diverged": bool(div),
        "nonfinite": bool(nonfinite),
    }


#: a test hook: estimator name -> function replacing the estimate (``(R, xi, v) -> (R, xi, v)``), e.g. a
#: deliberately broken one; only ever set by tests (the scoring must count it diverged)
_SABOTAGE: dict[str, Callable[[Any, Any, Any], tuple[Any, Any, Any]]] = {}


def score_draw(seed: int, options: dict[str, Any]) -> list[dict[str, Any]]:
    """Every configuration of :data:`CONFIGS` on the draw ``seed`` (one dict of :data:`COLUMNS` each)."""
    from ..baselines import ekf_nb
    from ..baselines.ekf import EKFParams
    from ..lie import angle
    from ..montecarlo import draw_initial_runs
    from ..observers.offline import run_offline

    gen = _generator(options.get("generator", GENERATOR))
    kw = {k: options[k] for k in ("platform", "sensors", "duration") if options.get(k) is not None}
    S = gen(int(seed), **kw)
    S0 = without_biases(S)
    tags = _tags(S)
    d = on_uav_clock(S.simulate())
    d0 = on_uav_clock(S0.simulate())
    truth = on_uav_clock(noise_free(S0).simulate())
    every = max(1, int(round(S.sensors.imu_rate / float(options.get("record_rate", RECORD_RATE)))))
    init = draw_initial_runs(S.initial, d0.R[0], [int(seed)])
    R0, xi0, v0 = init.R0[0], init.xi0[0], init.v0[0]
    ob = observability(truth, S.sensors.normal_noise, S.sensors.vision_rate)
    nw = normal_availability(d0.t_vis, d0.normal, float(d0.t[0]), float(d0.t[-1]))
    ob = dataclasses.replace(ob, tilt=nw >= EXC_FRACTION, normal_windows=nw)
    idx = np.arange(0, len(d0.t), every)
    t_rec = d0.t[idx]
    T = t_rec[-1] - t_rec[0]
    rng_m = float(np.mean(np.linalg.norm(d0.xi[idx][t_rec >= t_rec[0] + 0.5 * T], axis=1)))
    # the bound (no bias states): S0's noise, P0 of the initial-error law, on the noise-free truth
    ep = EKFParams.from_sensors(S0.sensors, initial=S.initial)
    _, Pb = ekf_nb.posterior_crlb(ep, truth, ep.P0, record_every=every)
    half = t_rec >= t_rec[0] + 0.5 * T
    n = min(len(Pb), len(half))
    tr_a = np.trace(Pb[:n, 0:3, 0:3], axis1=1, axis2=2)[half[:n]]
    tr_p = np.trace(Pb[:n, 3:6, 3:6], axis1=1, axis2=2)[half[:n]]
    crlb_att = float(np.rad2deg(np.sqrt(np.mean(tr_a))))
    crlb_pos = float(np.sqrt(np.mean(tr_p)))
    common = {
        "platform": str(tags.get("platform", S.name)),
        "path": str(tags.get("path", "")),
        "sensors": str(tags.get("sensors", "")),
        "initial": str(tags.get("initial", "uniform" if S.initial.uniform_attitude else "")),
        "uniform_attitude": bool(S.initial.uniform_attitude),
        "duration_s": float(S.duration),
        "range_m": rng_m,
        "obs_cascade_yaw": ob.cascade_yaw,
        "obs_coupled_yaw": ob.coupled_yaw,
        "obs_range": ob.range,
        "obs_tilt": ob.tilt,
        "exc_normal_windows": ob.normal_windows,
        "exc_pe_eta": ob.pe_eta,
        "exc_yaw_info": ob.yaw_info,
        "exc_yaw_info_ab": ob.yaw_info_ab,
        "exc_pe_pv": ob.pe_pv,
        "exc_range_v_ratio": ob.range_v_ratio,
        "exc_range_ab_ratio": ob.range_ab_ratio,
    }
    rows = []
    for est, biases in CONFIGS:
        data = d if biases else d0
        t0 = time.perf_counter()
        args = (data.t, data.omega_B, data.a_B, data.omega_T, data.a_T, data.t_vis, data.bearing, data.normal)
        if est == "ekf":
            h = ekf_nb.run_ekf_offline(ep, *args, R0=R0, xi0=xi0, v0=v0, record_every=every)
        else:
            h = run_offline(observer_params(est, S, biases), *args, R0=R0, xi0=xi0, v0=v0, record_every=every)
        Rh, xih, vh = h.R, h.xi, h.v
        if est in _SABOTAGE:
            Rh, xih, vh = _SABOTAGE[est](Rh, xih, vh)
        wall = time.perf_counter() - t0
        k = min(len(Rh), len(idx))
        with np.errstate(invalid="ignore"):
            att = np.rad2deg(angle(Rh[:k] @ np.swapaxes(data.R[idx][:k], -1, -2)))
            pos = np.linalg.norm(xih[:k] - data.xi[idx][:k], axis=1)
        att = np.where(np.isfinite(att), att, np.nan)
        row = {
            "seed": int(seed),
            "estimator": est,
            "biases": bool(biases),
            **common,
            **scores(t_rec[:k], att, pos, rng_m),
            "crlb_att_deg": float("nan") if biases else crlb_att,
            "crlb_pos_m": float("nan") if biases else crlb_pos,
            "judged": judged(est, biases, ob),
            "wall_s": wall,
            "t_s": np.asarray(t_rec[:k], float),
            "att_err_deg": att,
            "pos_err_m": pos,
        }
        rows.append(row)
    return rows


def score_draws(seeds: Sequence[int], options: dict[str, Any]) -> dict[str, list[Any]]:
    """The sweep engine's task (``GeneratedSpec.task``): :func:`score_draw` of every seed, as columns."""
    rows = [r for s in seeds for r in score_draw(int(s), options)]
    return {k: [r[k] for r in rows] for k in ("seed", *COLUMNS)}


def warm() -> None:
    """Compile (or load) the observer kernel and the compiled EKF once, before workers start."""
    from .. import _jit
    from ..baselines import ekf_nb

    _jit.ensure_compiled()
    ekf_nb.ensure_compiled()


def spec(draws: int, options: dict[str, Any], seed0: int | None = None, chunk: int = 1) -> Any:
    """The :class:`relnav.sweep.spec.GeneratedSpec` of ``draws`` test draws."""
    from ..sweep.spec import GeneratedSpec

    if seed0 is None:
        import importlib

        seed0 = TEST_SEED0_FALLBACK
        for mod in ("relnav.sim", "relnav.sim.bank"):
            try:
                seed0 = int(importlib.import_module(mod).TEST_SEED0)
                break
            except (ImportError, AttributeError):
                continue
    return GeneratedSpec(
        task="relnav.bench.robustness:score_draws",
        seeds=tuple(range(int(seed0), int(seed0) + int(draws))),
        columns=COLUMNS,
        options=options,
        chunk=chunk,
        warm="relnav.bench.robustness:warm",
        name="robustness",
    )


# ----------------------------------------------------------------------------------------- summary


def _pct(x: Any, q: float) -> float | None:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if len(x) else None


def summarise(df: Any) -> dict[str, Any]:
    """The report of the per-row results (see the module docstring): per configuration, divergence among the
    judged draws and apart, ratios to the EKF (where the EKF converged and the estimator is judged) and to the
    bound, convergence from uniform attitude, the unjudged draws' error growth, and which draws are judged."""
    ekf = df[df["estimator"] == "ekf"].set_index("seed")
    out: dict[str, Any] = {"draws": int(df["seed"].nunique()), "configs": {}}
    for (est, biases), g in df.groupby(["estimator", "biases"], sort=False):
        g = g.set_index("seed")
        key = f"{est}/{'biases' if biases else 'no-biases'}"
        J = g[g["judged"]]
        U = g[~g["judged"]]
        c: dict[str, Any] = {
            "estimator": est,
            "biases": bool(biases),
            "draws": int(len(g)),
            "judged": int(len(J)),
            "diverged_judged": int(J["diverged"].sum()),
            "fraction_diverged_judged": float(J["diverged"].mean()) if len(J) else None,
            "diverged_seeds": [int(s) for s in J.index[J["diverged"]]],
            "unjudged": int(len(U)),
            "diverged_unjudged": int(U["diverged"].sum()),
            "unjudged_growth_att_deg_median_max": [
                _pct(U["att_q4_deg"] - U["att_q2_deg"], 50),
                _pct(U["att_q4_deg"] - U["att_q2_deg"], 100),
            ],
            "unjudged_growth_pos_m_median_max": [
                _pct(U["pos_q4_m"] - U["pos_q2_m"], 50),
                _pct(U["pos_q4_m"] - U["pos_q2_m"], 100),
            ],
            "att_rmse_deg_p50_p95": [_pct(J["att_rmse_deg"], 50), _pct(J["att_rmse_deg"], 95)],
            "pos_rmse_m_p50_p95": [_pct(J["pos_rmse_m"], 50), _pct(J["pos_rmse_m"], 95)],
        }
        uni = J[J["uniform_attitude"]]
        c["uniform_attitude_draws"] = int(len(uni))
        c["fraction_converged_uniform"] = float(1.0 - uni["diverged"].mean()) if len(uni) else None
        if est != "ekf":
            ok = [s for s in J.index if s in ekf.index and not bool(ekf.loc[s, "diverged"])]
            ra = g.loc[ok, "att_rmse_deg"] / ekf.loc[ok, "att_rmse_deg"]
            rp = g.loc[ok, "pos_rmse_m"] / ekf.loc[ok, "pos_rmse_m"]
            c["ekf_converged_judged"] = len(ok)
            c["ratio_to_ekf_att_p50_p95"] = [_pct(ra, 50), _pct(ra, 95)]
            c["ratio_to_ekf_pos_p50_p95"] = [_pct(rp, 50), _pct(rp, 95)]
            if biases:
                c["note"] = "ratio to the EKF on the same draws without biases"
        if not biases:
            ra = J["att_rmse_deg"] / J["crlb_att_deg"]
            rp = J["pos_rmse_m"] / J["crlb_pos_m"]
            c["ratio_to_crlb_att_p50_p95"] = [_pct(ra, 50), _pct(ra, 95)]
            c["ratio_to_crlb_pos_p50_p95"] = [_pct(rp, 50), _pct(rp, 95)]
        c["by_platform"] = {
            str(p): {
                "draws": int(len(gp)),
                "judged": int(gp["judged"].sum()),
                "diverged_judged": int((gp["judged"] & gp["diverged"]).sum()),
            }
            for p, gp in g.groupby("platform")
        }
        out["configs"][key] = c
    first = df.drop_duplicates("seed").set_index("seed")
    out["observability"] = {
        "tests": {
            "cascade_yaw": "pe_eta >= (sigma_n / 1 deg)^2 / (f_vision * 10 s) on >= half of the 10 s windows "
            "(the platform normal moves enough for the normals to fix the yaw to 1 deg)",
            "coupled_yaw": "cascade_yaw, or yaw_info (yaw_info_ab with biases) >= YAW_INFO_MIN on >= half of "
            "the windows (horizontal platform acceleration)",
            "range": "pe_pv_ok and pe_pv_v/pe_pv >= RANGE_V_RATIO_MIN (with biases also pe_pv_ab/pe_pv >= "
            "RANGE_AB_RATIO_MIN) on >= half of the windows (the bearing moves, not a straight pass)",
            "tilt": f"cascade and coupled: >= {NORMAL_RATE_MIN:g} normal per second on >= half of the windows of the "
            "draw's vision (their only tilt measurement)",
        },
        "not_cascade_yaw": [int(s) for s in first.index[~first["obs_cascade_yaw"].astype(bool)]],
        "not_coupled_yaw": [int(s) for s in first.index[~first["obs_coupled_yaw"].astype(bool)]],
        "not_range": [int(s) for s in first.index[~first["obs_range"].astype(bool)]],
        "not_tilt": [int(s) for s in first.index[~first["obs_tilt"].astype(bool)]] if "obs_tilt" in first else [],
    }
    return out


def _fmt_pair(x: list[Any] | None) -> str:
    if not x or x[0] is None:
        return "n/a"
    return f"{x[0]:.3g} / {x[1]:.3g}" if x[1] is not None else f"{x[0]:.3g}"


def report_table(summary: dict[str, Any]) -> str:
    from .common import table

    rows = []
    for key, c in summary["configs"].items():
        rows.append(
            (
                key,
                f"{c['judged']}/{c['draws']}",
                f"{c['diverged_judged']}",
                f"{c['diverged_unjudged']}/{c['unjudged']}",
                _fmt_pair(c.get("ratio_to_ekf_att_p50_p95")),
                _fmt_pair(c.get("ratio_to_ekf_pos_p50_p95")),
                _fmt_pair(c.get("ratio_to_crlb_att_p50_p95")),
                _fmt_pair(c.get("ratio_to_crlb_pos_p50_p95")),
                "n/a"
                if c["fraction_converged_uniform"] is None
                else f"{c['fraction_converged_uniform']:.3f} ({c['uniform_attitude_draws']})",
            )
        )
    return table(
        [
            "estimator/biases",
            "judged",
            "diverged",
            "diverged apart",
            "att/EKF p50/p95",
            "pos/EKF p50/p95",
            "att/CRLB p50/p95",
            "pos/CRLB p50/p95",
            "conv. uniform",
        ],
        rows,
        title=f"Robustness on {summary['draws']} test draws (second-half RMSE; diverged: > 5 deg or > max(1 m, "
        "10% range); ratios over judged draws where the EKF converged; with biases: ratio to the EKF without)",
    )


def _plot(df: Any, path: Path) -> Path:
    """CDFs of the RMSE ratio to the EKF (all configurations) and to the bound (biases off), by platform."""
    from ..plot import mpl

    plt = mpl()
    plats = sorted(df["platform"].unique())
    ekf = df[df["estimator"] == "ekf"].set_index("seed")
    metrics = (
        ("att_rmse_deg", "ekf", "attitude RMSE / EKF"),
        ("pos_rmse_m", "ekf", "position RMSE / EKF"),
        ("att_rmse_deg", "crlb_att_deg", "attitude RMSE / CRLB"),
        ("pos_rmse_m", "crlb_pos_m", "position RMSE / CRLB"),
    )
    fig, axes = plt.subplots(len(metrics), len(plats), figsize=(3.2 * len(plats) + 0.5, 9.5), squeeze=False)
    for j, p in enumerate(plats):
        for i, (col, ref, label) in enumerate(metrics):
            ax = axes[i, j]
            for (est, biases), g in df[(df["platform"] == p) & df["judged"]].groupby(["estimator", "biases"]):
                if ref == "ekf":
                    if est == "ekf":
                        continue
                    ok = [s for s in g["seed"] if s in ekf.index and not bool(ekf.loc[s, "diverged"])]
                    gg = g.set_index("seed").loc[ok]
                    r = gg[col].to_numpy() / ekf.loc[ok, col].to_numpy()
                else:
                    if biases:
                        continue
                    r = (g[col] / g[ref]).to_numpy()
                r = np.sort(r[np.isfinite(r)])
                if len(r) == 0:
                    continue
                ax.step(r, np.arange(1, len(r) + 1) / len(r), where="post", label=f"{est}{' +bias' if biases else ''}")
            ax.set_xscale("log")
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(str(p), fontsize=9)
            if j == 0:
                ax.set_ylabel(label, fontsize=8)
            if i == 0 and j == 0:
                ax.legend(fontsize=6)
    fig.suptitle("CDF over judged draws of the second-half RMSE ratio", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def ekf_step_cost(seed: int, options: dict[str, Any], seconds: float = 5.0) -> dict[str, float]:
    """Per-step cost [us] of the numpy EKF and of its compiled twin on the first ``seconds`` of one draw."""
    from ..baselines import ekf_nb
    from ..baselines.ekf import EKFParams, run_ekf_offline

    gen = _generator(options.get("generator", GENERATOR))
    kw = {k: options[k] for k in ("platform", "sensors") if options.get(k) is not None}
    S = without_biases(gen(int(seed), duration=seconds, **kw))
    d = on_uav_clock(S.simulate())
    p = EKFParams.from_sensors(S.sensors, initial=S.initial)
    args = (p, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal)
    kw2 = dict(R0=d.R[0], xi0=d.xi[0], v0=d.v[0], record_every=10)
    t0 = time.perf_counter()
    run_ekf_offline(*args, **kw2)
    t1 = time.perf_counter()
    ekf_nb.run_ekf_offline(*args, **kw2)
    t2 = time.perf_counter()
    n = len(d.t) + len(d.t_vis)
    return {"steps": n, "numpy_us_per_step": 1e6 * (t1 - t0) / n, "compiled_us_per_step": 1e6 * (t2 - t1) / n}


# --------------------------------------------------------------------------------------------- run


def run(
    quick: bool,
    out: Path,
    draws: int | None = None,
    scheduler: str | None = None,
    *,
    workers: int | None = None,
    platform: str = "any",
    sensors: str = "any",
    duration: float | None = None,
    generator: str = GENERATOR,
    seed0: int | None = None,
    plot: bool = True,
    progress: bool | None = None,
) -> dict[str, Any]:
    """Run the benchmark on ``draws`` test draws (default 6 quick / 200); results in ``out/robustness-runs/``
    (a sweep directory: an interrupted run resumes), ``out/robustness.json``, ``out/robustness-draws.json`` and
    ``out/robustness.png``.  ``scheduler``/``workers`` as for ``relnav sweep`` (default: in this process below
    8 draws, else a local cluster of every core)."""
    from ..sweep.engine import read_results, run_sweep
    from .common import machine_info, write_json

    out = Path(out)
    N = int(draws or (6 if quick else 200))
    options: dict[str, Any] = {
        "generator": generator,
        "platform": platform,
        "sensors": sensors,
        "record_rate": RECORD_RATE,
    }
    if duration is not None:
        options["duration"] = float(duration)
    elif quick:
        options["duration"] = 30.0
    sp = spec(N, options, seed0=seed0)
    d = out / "robustness-runs" / sp.digest()
    sched = scheduler if scheduler is not None else ("synchronous" if N < 8 and workers is None else None)
    t0 = time.perf_counter()
    rep = run_sweep(sp, d, scheduler=sched, workers=workers, progress=progress, log=None)
    wall = time.perf_counter() - t0
    df = read_results(d)
    summary = summarise(df)
    cost = ekf_step_cost(sp.seeds[0], options)
    txt = report_table(summary)
    print(txt)
    print(
        f"EKF per step: numpy {cost['numpy_us_per_step']:.0f} us, compiled {cost['compiled_us_per_step']:.1f} us "
        f"({cost['numpy_us_per_step'] / max(cost['compiled_us_per_step'], 1e-9):.0f}x)"
    )
    ob = summary["observability"]
    print(
        f"not judged (state unobservable on the truth): cascade yaw {len(ob['not_cascade_yaw'])}, coupled yaw "
        f"{len(ob['not_coupled_yaw'])}, range {len(ob['not_range'])}, tilt (no normals) {len(ob.get('not_tilt', []))}"
        f" of {summary['draws']} draws "
        "(seeds in robustness.json)"
    )
    res: dict[str, Any] = {
        "benchmark": "robustness",
        "draws": N,
        "seeds": [sp.seeds[0], sp.seeds[-1]],
        "generator": generator,
        "options": options,
        "criteria": {
            "diverged": f"second-half attitude RMSE > {DIVERGED_DEG} deg or position RMSE > max({DIVERGED_M} m, "
            f"{DIVERGED_RANGE_FRACTION:.0%} of the mean range), or non-finite",
            "excitation": f"{EXC_WINDOW} s windows every {EXC_STEP} s on the truth, >= {EXC_FRACTION:.0%} of them",
        },
        "wall_s": wall,
        "tasks_run": rep.ran,
        "machine": machine_info(),
        "ekf_step_cost": cost,
        "summary": summary,
        "results_dir": str(d),
        "table": txt,
    }
    scalar = [c for c in df.columns if c not in ("t_s", "att_err_deg", "pos_err_m")]
    (out / "robustness-draws.json").write_text(df[scalar].to_json(orient="records", indent=1) + "\n")
    if plot:
        res["png"] = str(_plot(df, out / "robustness.png"))
    write_json(out, "robustness", res)
    return res


__all__ = [
    "COLUMNS",
    "CONFIGS",
    "Observability",
    "builtin_draw",
    "ekf_step_cost",
    "judged",
    "observability",
    "observer_params",
    "run",
    "score_draw",
    "score_draws",
    "scores",
    "spec",
    "summarise",
    "without_biases",
]
