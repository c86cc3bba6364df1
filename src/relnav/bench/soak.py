"""Soak benchmark: long runs under realistic faults, reporting what must not degrade.

* offline: 1 h at 1 kHz (``--quick``: 5 min) of the paper-cascade motion with consumer IMU noise and biases,
  noisy vision with outliers, flips and dropouts, through ``run_offline`` (the compiled kernel), coupled observer
  with gating;
* streaming: 10 min (``--quick``: 1 min) at 200 Hz through :class:`relnav.CoupledObserver` in arrival order, with
  vision latency, a 2 s target-link loss every 2 minutes and a 1.5 s UAV IMU loss once (a gap beyond
  ``max_imu_gap``: a recovery).

Reported per run: wall time, peak resident memory of the process, worst orthonormality error of R_hat,
smallest eigenvalue of P, final and last-minute attitude/position errors, counters.  Not part of the test suite.
"""

from __future__ import annotations

import dataclasses
import time
import resource
from pathlib import Path
from typing import Any

import numpy as np

from ..lie import angle
from ..sim import scenarios
from ..sim.noise import preset
from .common import machine_info, table, write_json


def _scenario(duration: float, imu_rate: float, vision_rate: float) -> Any:
    base = scenarios.get("paper-coupled")
    sens = dataclasses.replace(
        base.sensors,
        imu_rate=imu_rate,
        vision_rate=vision_rate,
        bearing_noise=0.003,
        normal_noise=0.005,
        outlier_rate=0.03,
        flip_rate=0.02,
        dropouts=tuple((a, a + 5.0) for a in np.arange(100.0, duration, 300.0)),
        uav_imu=preset("consumer"),
        target_imu=preset("consumer"),
    )
    return dataclasses.replace(base, duration=duration, sensors=sens)


def _peak_rss() -> float:
    """Peak resident set size of this process so far [bytes] (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0


def _errors(t: np.ndarray, R: np.ndarray, xi: np.ndarray, d: Any) -> tuple[np.ndarray, np.ndarray]:
    k = np.searchsorted(d.t, t)
    att = np.rad2deg(angle(R @ np.swapaxes(d.R[k], -1, -2)))
    return att, np.linalg.norm(xi - d.xi[k], axis=-1)


def _offline(duration: float) -> dict[str, Any]:
    from ..observers.offline import run_offline
    from ..observers.params import ObserverParams

    d = _scenario(duration, 1000.0, 30.0).simulate(0)
    p = ObserverParams.coupled_default(gating=True, bearing_noise=0.0)
    t0 = time.perf_counter()
    h = run_offline(p, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal, record_every=100)
    wall = time.perf_counter() - t0
    peak = _peak_rss()
    att, pos = _errors(h.t, h.R, h.xi, d)
    orth = float(np.abs(np.swapaxes(h.R, -1, -2) @ h.R - np.eye(3)).max())
    last = h.t > h.t[-1] - 60.0
    return {
        "duration_s": duration,
        "samples": len(d.t),
        "wall_s": wall,
        "samples_per_s": len(d.t) / wall,
        "peak_rss_MB": peak / 2**20,
        "orthonormality": orth,
        "min_eig_P_final": float(np.linalg.eigvalsh(h.final.P).min()),
        "min_P_diag": float(h.P_diag.min()),
        "final_att_deg": float(att[-1]),
        "final_pos_m": float(pos[-1]),
        "last_min_att_deg": float(att[last].mean()),
        "last_min_pos_m": float(pos[last].mean()),
        "gate": h.final.gate[:3].tolist(),
        "finite": bool(np.isfinite(h.xi).all()),
    }


def _streaming(duration: float) -> dict[str, Any]:
    from ..observers.streaming import CoupledObserver

    sc = _scenario(duration, 200.0, 30.0)
    sc = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, vision_latency=(0.02, 0.12)))
    d = sc.simulate(1)
    o = CoupledObserver(gating=True, max_delay=0.3)
    link_loss = [(a, a + 2.0) for a in np.arange(60.0, duration, 120.0)]
    uav_loss = (duration / 2, duration / 2 + 1.5)
    arr = d.t_vis if d.t_vis_arrival is None else d.t_vis_arrival
    order = np.argsort(arr, kind="stable")
    j = 0
    worst_orth, min_eig, recs = 0.0, np.inf, []
    t0 = time.perf_counter()
    for k in range(len(d.t)):
        t = d.t[k]
        while j < len(order) and arr[order[j]] <= t:
            i = order[j]
            b, n = d.bearing[i], d.normal[i]
            o.add_vision(d.t_vis[i], b if np.isfinite(b).all() else None, n if np.isfinite(n).all() else None)
            j += 1
        lost_T = any(a <= t < b for a, b in link_loss)
        if not (uav_loss[0] <= t < uav_loss[1]):
            o.add_imu_uav(t, d.omega_B[k], d.a_B[k])
        if not lost_T:
            o.add_imu_target(t, d.omega_T[k], d.a_T[k])
        if k % 200 == 0 and o.status.buffer_snapshots:
            R, P = o.R, o.P
            worst_orth = max(worst_orth, float(np.abs(R.T @ R - np.eye(3)).max()))
            min_eig = min(min_eig, float(np.linalg.eigvalsh(P).min()))
            recs.append((o.t, R, o.xi))
    wall = time.perf_counter() - t0
    peak = _peak_rss()
    tt = np.array([r[0] for r in recs])
    att, pos = _errors(tt, np.array([r[1] for r in recs]), np.array([r[2] for r in recs]), d)
    st = o.status
    last = tt > tt[-1] - 60.0
    return {
        "duration_s": duration,
        "samples": len(d.t),
        "wall_s": wall,
        "us_per_sample": wall / len(d.t) * 1e6,
        "peak_rss_MB": peak / 2**20,
        "orthonormality": worst_orth,
        "min_eig_P": min_eig,
        "final_att_deg": float(att[-1]),
        "final_pos_m": float(pos[-1]),
        "last_min_att_deg": float(att[last].mean()),
        "last_min_pos_m": float(pos[last].mean()),
        "recoveries": st.recoveries,
        "rejected": dict(st.rejected),
        "buffer_snapshots": st.buffer_snapshots,
        "buffer_imu_target": st.buffer_imu_target,
        "valid_at_end": st.valid,
    }


def run(quick: bool, out: Path) -> dict[str, Any]:
    res = {
        "machine": machine_info(),
        "offline": _offline(300.0 if quick else 3600.0),
        "streaming": _streaming(60.0 if quick else 600.0),
    }
    rows = []
    for name in ("offline", "streaming"):
        r = res[name]
        rows.append(
            [
                name,
                f"{r['duration_s']:.0f} s",
                f"{r['wall_s']:.1f} s",
                f"{r['peak_rss_MB']:.0f} MB",
                f"{r['orthonormality']:.1e}",
                f"{r.get('min_eig_P_final', r.get('min_eig_P')):.2e}",
                f"{r['last_min_att_deg']:.3f} deg / {r['last_min_pos_m']:.3f} m",
            ]
        )
    print(table(["run", "data", "wall", "peak mem", "|R^T R - I|", "min eig P", "last minute att / pos"], rows, "soak"))
    write_json(out, "soak", res)
    return res
