"""Issue 11 item 6 -- 10-minute noisy runs with IMU biases, bias estimation on.

Every built-in scenario and ``examples/ship_deck.toml`` (the paper's two with their own observer, the others with
both), and the steady circles again with the UAV holding its heading (``+fixed-heading``: its specific force then
turns in its own frame, which separates the range from its accelerometer bias), consumer IMU presets on both
vehicles (noise densities and bias random walks of ``relnav.sim.noise``) with turn-on biases of 0.3-0.5 deg/s and
0.05 m/s^2 per axis, vision noise 0.005 rad (0.01 rad normal on the ship deck), started at the true attitude with
(1, -1, 0.5) m position error.  Three gain sets: the paper's §5 gains; the same with the bearing noise declared
(``bearing_noise``, ``linearize_deg = 0``: the bias-compensated pseudo-linear update); ``relnav.tuned_gains``.
Printed: RMSE of the tilt, the yaw and the position over minute 2 (60-120 s, after a convergence allowance) and
the last minute, the yaw drift (slope of the yaw error over the second half, deg/min) and the run's relative
yaw-rate bias over the same half (what the yaw drifts by where it is not observable and the bias is left at its
prior), and the fractions of the second half in which the excitation monitor finds the yaw and the range observable
with the biases as nuisances (the range over 5 s and over 30 s windows).

    python benchmarks/long_runs.py [--duration 600] [--seeds 0 1] [--out docs/bench/long_runs.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from relnav.excitation import YAW_INFO_MIN, ExcitationThresholds, margins
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams
from relnav.sim import scenarios
from relnav.sim.noise import preset
from relnav.tuning import tuned_gains

DEG = math.pi / 180.0
ROOT = Path(__file__).resolve().parents[1]
GB, GT = (0.3 * DEG, -0.4 * DEG, 0.4 * DEG), (-0.5 * DEG, 0.3 * DEG, 0.5 * DEG)
AB, AT = (0.05, -0.05, 0.05), (-0.05, 0.05, 0.05)
EVERY = 20


def _tilt_yaw(R_hat: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tilt and yaw (about the platform axis e3) of the error rotation ``R_hat R^T`` [deg] (swing-twist)."""
    E = R_hat @ np.swapaxes(R, -1, -2)
    tilt = np.degrees(np.arccos(np.clip(E[..., 2, 2], -1.0, 1.0)))
    # twist about e3: the angle of the quaternion part along e3
    w = 0.5 * np.sqrt(np.maximum(1.0 + E[..., 0, 0] + E[..., 1, 1] + E[..., 2, 2], 0.0))
    z = (E[..., 1, 0] - E[..., 0, 1]) / np.maximum(4.0 * w, 1e-12)
    yaw = np.degrees(2.0 * np.arctan2(z, w))
    return tilt, (yaw + 180.0) % 360.0 - 180.0


#: a scenario name with this suffix: the same scenario with the UAV holding its heading instead of turning it with
#: its velocity, so that its specific force turns in its own frame (what separates the range from its accelerometer
#: bias; docs/biases.md)
FIXED_HEADING = "+fixed-heading"


def _base(name: str) -> scenarios.Scenario:
    fixed = name.endswith(FIXED_HEADING)
    name = name.removesuffix(FIXED_HEADING)
    base = scenarios.get(str(ROOT / "examples" / "ship_deck.toml") if name == "ship-deck" else name)
    if fixed:
        base = dataclasses.replace(base, uav=dataclasses.replace(base.uav, yaw_follows_velocity=False))
    return base


def one(name: str, gains: str, seed: int, duration: float, observer: str | None = None) -> dict[str, object]:
    base = _base(name)
    normal_noise = 0.01 if name == "ship-deck" else 0.005
    sens = dataclasses.replace(
        base.sensors,
        uav_imu=preset("consumer", GB, AB),
        target_imu=preset("consumer", GT, AT),
        bearing_noise=0.005,
        normal_noise=normal_noise,
        outlier_rate=0.0,
        flip_rate=0.0,
        dropouts=(),
    )
    sc = dataclasses.replace(base, duration=duration, sensors=sens)
    d = sc.simulate(seed)
    obs = observer or sc.observer
    kw: dict[str, object] = dict(p_BC=sens.p_BC, estimate_bias=True)
    if gains == "declared":  # the paper's gains, the bearing noise declared: the compensated pseudo-linear update
        kw.update(bearing_noise=0.005, linearize_deg=0.0)
    elif gains == "tuned":
        kw.update(
            tuned_gains(
                obs,
                estimate_bias=True,
                gyro_noise=sens.uav_imu.gyro_density,
                accel_noise=sens.uav_imu.accel_density,
                bearing_noise=0.005,
                normal_noise=normal_noise,
                vision_rate=sens.vision_rate,
            )
        )
    p = (ObserverParams.coupled_default if obs == "coupled" else ObserverParams.cascade)(**kw)
    t0 = time.perf_counter()
    h = run_offline(
        p,
        d.t,
        d.omega_B,
        d.a_B,
        d.omega_T,
        d.a_T,
        d.t_vis,
        d.bearing,
        d.normal,
        R0=d.R[0],
        xi0=d.xi[0] + np.array([1.0, -1.0, 0.5]),
        v0=d.v[0],
        record_every=EVERY,
    )
    wall = time.perf_counter() - t0
    R, xi = d.R[::EVERY][: len(h.t)], d.xi[::EVERY][: len(h.t)]
    tilt, yaw = _tilt_yaw(h.R, R)
    pos = np.linalg.norm(h.xi - xi, axis=-1)
    m2, last = (h.t >= 60) & (h.t < 120), h.t >= duration - 60
    rms = lambda x, m: float(np.sqrt(np.mean(x[m] ** 2)))
    half = h.t >= duration / 2
    drift = float(np.polyfit(h.t[half] / 60.0, np.unwrap(np.radians(yaw[half])), 1)[0] / DEG)
    return {
        "scenario": name,
        "observer": obs,
        "gains": gains,
        "seed": seed,
        "tilt_deg": [rms(tilt, m2), rms(tilt, last)],
        "yaw_deg": [rms(yaw, m2), rms(yaw, last)],
        "position_m": [rms(pos, m2), rms(pos, last)],
        "yaw_drift_deg_per_min": drift,
        "true_yaw_rate_bias_deg_per_min": _yaw_rate_bias(sc, d, seed),
        **dict(
            zip(
                ("yaw_observable_fraction", "range_observable_fraction", "range_observable_fraction_30s"),
                _observable(d, obs, duration),
            )
        ),
        "wall_s": wall,
    }


def _observable(d: object, observer: str, duration: float) -> tuple[float, float, float]:
    """Fractions of the second half in which the excitation monitor (5 s windows every 2 s, true attitude and
    noisy IMUs) says the yaw and the range are observable to an observer that estimates the biases: the yaw from
    PE eta, or for the coupled observer the yaw Gramian with the platform accelerometer's bias as a nuisance
    (``yaw_info_ab``); the range from ``pe_pv_ab`` (the UAV accelerometer's bias a nuisance) against PE pv's
    threshold; the same over 30 s windows (a constant bias separates from the range only over such spans)."""
    k = slice(None, None, 4)  # 50 Hz is plenty for windowed integrals of slowly varying directions
    bearing = np.full_like(d.omega_B[k], np.nan)
    tk = d.t[k]
    j = np.clip(np.searchsorted(tk, d.t_vis), 0, len(tk) - 1)
    bearing[j] = d.bearing
    m = margins(tk, d.omega_B[k], d.omega_T[k], d.a_T[k], bearing, d.R[k], window=5.0, step=2.0)
    ok = m.pe_eta_ok | ((m.yaw_info_ab >= YAW_INFO_MIN) if observer == "coupled" else False)
    rng = m.pe_pv_ab >= ExcitationThresholds().pe_pv
    half = m.t >= duration / 2
    m30 = margins(tk, d.omega_B[k], d.omega_T[k], d.a_T[k], bearing, d.R[k], window=30.0, step=10.0)
    rng30 = m30.pe_pv_ab[m30.t >= duration / 2] >= ExcitationThresholds().pe_pv
    return float(np.mean(ok[half])), float(np.mean(rng[half])), float(np.mean(rng30))


def _yaw_rate_bias(sc: scenarios.Scenario, d: object, seed: int) -> float:
    """The run's relative yaw-rate bias ``e3^T (R b_gB - b_gT)`` (the combination the normal cannot see on a still
    level platform), mean over the second half [deg/min]: what an estimator that leaves it at its prior drifts by.
    The biases (turn-on plus random walk) are the measured rates minus those of the same run without IMU errors,
    averaged over 300 s, so the white noise is below 0.01 deg/min."""
    clean_imu = dataclasses.replace(
        sc.sensors.uav_imu,
        gyro_density=0.0,
        accel_density=0.0,
        gyro_bias=(0.0, 0.0, 0.0),
        accel_bias=(0.0, 0.0, 0.0),
        gyro_bias_rw=0.0,
        accel_bias_rw=0.0,
    )
    clean = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, uav_imu=clean_imu, target_imu=clean_imu))
    d0 = clean.simulate(seed)
    half = d.t >= d.t[-1] / 2
    eta_B = d.R[half][:, 2, :]  # R^T e3 = third row of R
    b_B, b_T = d.omega_B[half] - d0.omega_B[half], d.omega_T[half] - d0.omega_T[half]
    return float(np.mean(np.einsum("ki,ki->k", eta_B, b_B) - b_T[:, 2]) * 60.0 / DEG)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python benchmarks/long_runs.py")
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    # each scenario with its own observer; the two without one of the paper's (level-static, the ship deck) with both
    cases = [
        ("paper-cascade", "cascade"),
        ("paper-coupled", "coupled"),
        ("level-static", "cascade"),
        ("level-static", "coupled"),
        ("ship-deck", "cascade"),
        ("ship-deck", "coupled"),
    ]
    cases += [(n, scenarios.get(n).observer) for n in scenarios.BUILTIN if n not in {c[0] for c in cases}]
    # the steady circles with the UAV's heading held: its specific force then turns in its own frame
    cases += [
        ("paper-cascade" + FIXED_HEADING, "cascade"),
        ("level-static" + FIXED_HEADING, "cascade"),
        ("level-static" + FIXED_HEADING, "coupled"),
    ]
    rows = [one(n, g, s, a.duration, o) for n, o in cases for g in ("paper", "declared", "tuned") for s in a.seeds]
    print(
        f"{'scenario':<29}{'observer':<9}{'gains':<9}{'seed':>5}  {'tilt [deg]':>14}{'yaw [deg]':>16}"
        f"{'position [m]':>16}{'yaw drift':>11}{'bias':>11}{'yaw obs.':>9}{'range obs.':>11}{'30 s':>6}"
    )
    for r in rows:
        f = lambda k, r=r: f"{r[k][0]:.2f} -> {r[k][1]:.2f}"
        print(
            f"{r['scenario']:<29}{r['observer']:<9}{r['gains']:<9}{r['seed']:>5}  {f('tilt_deg'):>14}"
            f"{f('yaw_deg'):>16}{f('position_m'):>16}{r['yaw_drift_deg_per_min']:>8.2f}/min"
            f"{r['true_yaw_rate_bias_deg_per_min']:>7.2f}/min{r['yaw_observable_fraction']:>8.0%}"
            f"{r['range_observable_fraction']:>10.0%}{r['range_observable_fraction_30s']:>6.0%}"
        )
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"benchmark": "long_runs", "duration_s": a.duration, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
