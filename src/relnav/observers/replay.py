"""Feed recorded or simulated streams to a streaming observer in their *arrival* order.

This is how ``relnav estimate`` runs asynchronous logs and how the tests check that late samples are fused
exactly: every sample is given to the observer when it arrives, the observer fuses it at its capture time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .core import ObserverState  # noqa: F401  (re-exported name used in annotations)
from .streaming import FusionStatus, StreamingObserver

Array = np.ndarray

# at equal arrival times: IMU samples first (vision at t may need the IMU at t), UAV before target
_UAV, _TGT, _VIS = 0, 1, 2


@dataclass(frozen=True)
class ReplayResult:
    """Final estimates (after every late sample was fused) at the UAV IMU times, and the vision statuses."""

    t: Array
    R: Array
    xi: Array
    v: Array
    P_diag: Array
    vision_status: list[FusionStatus]


def replay(
    obs: StreamingObserver,
    t_uav: Array,
    omega_B: Array,
    a_B: Array,
    t_tgt: Array,
    omega_T: Array,
    a_T: Array,
    t_vis: Array | None = None,
    bearing: Array | None = None,
    normal: Array | None = None,
    *,
    t_tgt_arrival: Array | None = None,
    t_vis_arrival: Array | None = None,
    record: bool = True,
    extras: dict[str, Array] | None = None,
) -> ReplayResult:
    """Give every sample to ``obs`` at its arrival time (default: its capture time) and record the final
    estimate at each UAV IMU time (when it leaves the buffer, or at the end).  Rows of ``bearing``/``normal``
    with NaN are absent; ``extras`` holds optional per-frame ``bearing_cov``, ``normal_cov``, ``range``,
    ``range_sigma`` arrays (one entry per vision sample, NaN: absent)."""
    t_uav = np.asarray(t_uav, float)
    t_tgt = np.asarray(t_tgt, float)
    arr_tgt = t_tgt if t_tgt_arrival is None else np.asarray(t_tgt_arrival, float)
    ev_t = [t_uav, arr_tgt]
    ev_k = [np.full(len(t_uav), _UAV), np.full(len(t_tgt), _TGT)]
    ev_i = [np.arange(len(t_uav)), np.arange(len(t_tgt))]
    if t_vis is not None and len(t_vis):
        t_vis = np.asarray(t_vis, float)
        arr_vis = t_vis if t_vis_arrival is None else np.asarray(t_vis_arrival, float)
        ev_t.append(arr_vis)
        ev_k.append(np.full(len(t_vis), _VIS))
        ev_i.append(np.arange(len(t_vis)))
    T, Kd, I = (np.concatenate(x) for x in (ev_t, ev_k, ev_i))
    order = np.lexsort((I, Kd, T))
    recorded: dict[float, tuple[Array, Array, Array, Array]] = {}
    statuses: list[FusionStatus] = []
    uav_times = set(t_uav.tolist())

    n_state = obs.params.n

    def final(t: float, rec: Array) -> None:
        if t in uav_times:
            r = rec[0]
            recorded[t] = (np.array(r["R"]), np.array(r["xi"]), np.array(r["v"]), np.diagonal(r["P"])[:n_state].copy())

    if record:
        obs.on_final = final
    for e in order:
        k, i = int(Kd[e]), int(I[e])
        if k == _UAV:
            obs.add_imu_uav(t_uav[i], omega_B[i], a_B[i])
        elif k == _TGT:
            obs.add_imu_target(t_tgt[i], omega_T[i], a_T[i])
        else:
            b = None if bearing is None or not np.all(np.isfinite(bearing[i])) else bearing[i]
            n = None if normal is None or not np.all(np.isfinite(normal[i])) else normal[i]
            kw = {}
            if extras is not None:  # per-frame covariances / range (NaN: not given)
                for name, d in (("bearing_cov", b), ("normal_cov", n)):
                    if name in extras and d is not None and np.all(np.isfinite(extras[name][i])):
                        kw[name] = extras[name][i]
                if "range" in extras and np.isfinite(extras["range"][i]):
                    kw["range"] = float(extras["range"][i])
                    if "range_sigma" in extras and np.isfinite(extras["range_sigma"][i]):
                        kw["range_sigma"] = float(extras["range_sigma"][i])
            statuses.append(obs.add_vision(t_vis[i], b, n, **kw))
    if record:
        obs.flush()
        obs.on_final = None
    if not recorded:
        z = np.zeros((0, 3))
        return ReplayResult(np.zeros(0), np.zeros((0, 3, 3)), z, z, np.zeros((0, obs.params.n)), statuses)
    ts = sorted(recorded)
    R, xi, v, P = (np.array(x) for x in zip(*(recorded[t] for t in ts)))
    t = np.array(ts)
    return ReplayResult(t=t, R=R, xi=xi, v=v, P_diag=P, vision_status=statuses)
