"""Start from rest: detect that both vehicles are still at the start of a log and initialise the gyro biases (and
the tilt) from that interval (issue 11, docs/biases.md "Start from rest").

While a rigid body is still its gyro measures its bias (plus the Earth rate, 7.3e-5 rad/s, below any MEMS bias)
and its accelerometer measures ``-g Q^T e3`` (plus its bias).  Real logs start this way (BROAD: 24-30 s), and
the normal alone cannot see the relative yaw-rate bias during that time, so the interval is the best moment to
learn the biases.  The detector is deliberately simple and conservative (all thresholds in
:class:`RestThresholds`): the IMU samples are cut into windows of ``window`` seconds; a window is still for one
IMU when the RMS deviation of its rates from their window mean is below ``gyro_std``, the mean rate below
``gyro_mean`` (larger than any plausible bias), the RMS deviation of the specific-force vector below
``accel_std`` and its mean norm within ``accel_g_tol`` of ``g``, and its mean rate and specific force within
``gyro_drift`` and ``accel_drift`` of the means of the windows before it, tolerances raised (up to twice) for a
noisy IMU.  A bias is constant, so what changes slowly across windows is motion that the window's own scatter
cannot show: e.g. a vehicle circling at a fixed heading, whose gyros read only their bias while its specific force
turns.  The rest interval is the run of windows still for *both* IMUs from the first sample, minus the last window
(motion may start inside it); it counts only if it lasts ``min_duration``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..lie import rotation_between
from .core import ObserverState
from .params import ObserverParams

Array = np.ndarray

#: standard gravity [m/s^2]
G0 = 9.80665
#: floor of the gyro-bias standard deviation after a rest interval [rad/s]: the Earth rate is not modelled
EARTH_RATE = 7.292e-5


@dataclass(frozen=True)
class RestThresholds:
    """Thresholds of the rest detector (defaults suit consumer to tactical MEMS IMUs at 100-1000 Hz)."""

    #: window length [s]
    window: float = 0.5
    #: largest RMS deviation of the rate vector from its window mean [rad/s] (consumer noise: ~0.003 per sample)
    gyro_std: float = 0.02
    #: largest norm of the window-mean rate [rad/s] (2.9 deg/s: above any gyro bias of a working MEMS IMU)
    gyro_mean: float = 0.05
    #: largest RMS deviation of the specific-force vector from its window mean [m/s^2]
    accel_std: float = 0.3
    #: largest deviation of the window-mean specific-force norm from g [m/s^2]
    accel_g_tol: float = 0.5
    #: shortest rest interval used [s]
    min_duration: float = 2.0
    #: largest deviation of a window's mean rate from the mean of the windows before it [rad/s] (BROAD at rest:
    #: at most 6e-4; a rotation starting slowly ends the interval)
    gyro_drift: float = 0.005
    #: largest deviation of a window's mean specific force from the mean of the windows before it [m/s^2]
    #: (BROAD at rest: at most 0.03; a 1 m/s^2 centripetal force turning at 0.5 rad/s exceeds it within 0.5 s)
    accel_drift: float = 0.2

    def __post_init__(self) -> None:
        for name in ("window", "gyro_std", "gyro_mean", "accel_std", "accel_g_tol", "min_duration", "gyro_drift",
                     "accel_drift"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise InputError(f"must be a finite number > 0, got {val!r}", where=name)


@dataclass(frozen=True)
class RestStart:
    """What a rest interval ``[t_start, t_end]`` gives: the gyro biases (rad/s, own frames) with their standard
    deviations, and the relative attitude ``R0_tilt`` taking the UAV's measured down direction onto the target's
    (``R g_B = g_T``, zero relative yaw: the smallest such rotation), with the rest samples used."""

    t_start: float
    t_end: float
    n_samples: int
    b_gB: Array
    b_gT: Array
    sd_gB: Array
    sd_gT: Array
    R0_tilt: Array


def _still(t: Array, omega: Array, a: Array, th: RestThresholds) -> Array:
    """Per-window stillness of one IMU (windows of ``th.window`` s from ``t[0]``): one flag per window."""
    idx = np.floor((t - t[0]) / th.window).astype(np.int64)
    nw = int(idx[-1]) + 1
    cnt = np.bincount(idx, minlength=nw).astype(float)
    ok = cnt >= 3

    def mean(x: Array) -> Array:
        return np.stack([np.bincount(idx, x[:, i], nw) for i in range(x.shape[1])], axis=1) / np.maximum(cnt, 1)[:, None]

    wm, am = mean(omega), mean(a)
    dw = np.sum((omega - wm[idx]) ** 2, axis=1)
    da = np.sum((a - am[idx]) ** 2, axis=1)
    w_rms = np.sqrt(np.bincount(idx, dw, nw) / np.maximum(cnt, 1))
    a_rms = np.sqrt(np.bincount(idx, da, nw) / np.maximum(cnt, 1))
    still = (ok & (w_rms < th.gyro_std) & (np.linalg.norm(wm, axis=1) < th.gyro_mean) & (a_rms < th.accel_std)
             & (np.abs(np.linalg.norm(am, axis=1) - G0) < th.accel_g_tol))
    # each window against the sample-weighted mean of the windows before it (only the initial run is used, so
    # windows after the first failing one do not matter).  The tolerance is raised, up to twice its value, to 5x
    # the RMS norm of the difference of two window means (~8.7 sigma per axis), the scatter taken from the earlier
    # windows (from this one for the first): a noisy IMU's own scatter must not end a rest, nor a vibrating
    # window widen its own test
    n = np.cumsum(cnt)  # samples in the windows up to each one
    for x, d2, tol in ((wm, dw, th.gyro_drift), (am, da, th.accel_drift)):
        tot = np.cumsum(x * cnt[:, None], axis=0)
        sq = np.cumsum(np.bincount(idx, d2, nw))
        before = np.empty_like(x)
        before[0] = x[0]
        before[1:] = tot[:-1] / np.maximum(n[:-1], 1.0)[:, None]
        var = np.empty(nw)
        var[0] = sq[0] / max(cnt[0], 1.0)
        var[1:] = sq[:-1] / np.maximum(n[:-1], 1.0)
        noise = 5.0 * np.sqrt(2.0 * var / np.maximum(cnt, 1.0))
        still &= np.linalg.norm(x - before, axis=1) < np.clip(noise, tol, 2.0 * tol)
    return still


def detect_rest(t: Array, omega_B: Array, a_B: Array, omega_T: Array, a_T: Array,
                thresholds: RestThresholds = RestThresholds()) -> RestStart | None:
    """The initial interval where both IMUs are still (module docstring), or None.

    Arrays are (N,) times and (N, 3) samples on one time line (as ``run_offline`` takes them, or a streaming
    observer's buffered first samples).  Per-member (batched) IMU arrays are not supported here.
    """
    t = np.asarray(t, dtype=float)
    arrs = [np.asarray(x, dtype=float) for x in (omega_B, a_B, omega_T, a_T)]
    if t.ndim != 1 or any(x.shape != (len(t), 3) for x in arrs):
        raise InputError("detect_rest needs (N,) times and (N, 3) IMU arrays", where="t")
    if len(t) < 3 or t[-1] - t[0] < thresholds.min_duration:
        return None
    still = _still(t, arrs[0], arrs[1], thresholds) & _still(t, arrs[2], arrs[3], thresholds)
    n_still = int(np.argmin(still)) if not still.all() else len(still)
    if still.all():  # the whole log is still: use it all
        t_end = float(t[-1])
    else:
        n_still -= 1  # drop the last still window: motion may start within it
        t_end = float(t[0] + n_still * thresholds.window)
    if t_end - t[0] < thresholds.min_duration:
        return None
    m = t <= t_end
    k = int(m.sum())
    wB, aB, wT, aT = (x[m] for x in arrs)
    sd_floor = EARTH_RATE

    def sd(w: Array) -> Array:
        # the mean of k samples; their scatter also holds vibration, so no correlation-time credit is taken
        return np.sqrt(w.var(axis=0) / k + sd_floor ** 2)

    gB = -aB.mean(axis=0)
    gT = -aT.mean(axis=0)
    R0 = rotation_between(gB / np.linalg.norm(gB), gT / np.linalg.norm(gT))
    return RestStart(float(t[0]), t_end, k, wB.mean(axis=0), wT.mean(axis=0), sd(wB), sd(wT), R0)


def apply_rest_start(state: ObserverState, params: ObserverParams, rest: RestStart,
                     set_tilt: bool = False) -> ObserverState:
    """``state`` with the gyro biases (and their covariance ``P_bg``) initialised from ``rest``; with
    ``set_tilt`` (and no initial attitude given) also ``R_hat = rest.R0_tilt``.  Batched states get the same
    values in every member.  Only meaningful with ``params.estimate_bias`` (otherwise the biases are not used)."""
    batch = state.batch_shape
    P_bg = np.diag(np.concatenate([rest.sd_gB, rest.sd_gT]) ** 2)
    kw: dict[str, object] = dict(b_gB=np.broadcast_to(rest.b_gB, batch + (3,)).copy(),
                                 b_gT=np.broadcast_to(rest.b_gT, batch + (3,)).copy(),
                                 P_bg=np.broadcast_to(P_bg, batch + (6, 6)).copy())
    if params.has_yaw_rate_bias:  # the relative yaw-rate bias starts from the same rest estimate
        j = params.n - 1
        P = np.array(state.P, dtype=float)
        P[..., j, :] = 0.0
        P[..., :, j] = 0.0
        P[..., j, j] = _yaw_rate_bias_var(rest)
        kw.update(P=P, b_psi=np.zeros(batch))
    if set_tilt and not state.R_init:
        kw.update(R=np.broadcast_to(rest.R0_tilt, batch + (3, 3)).copy(), R_init=True)
    return state.replace(**kw)


def _yaw_rate_bias_var(rest: RestStart) -> float:
    """Prior variance of the relative yaw-rate bias ``eta_B^T b_gB - e3^T b_gT`` after a rest start: the largest
    body-axis variance (``eta_B`` not known yet) plus the platform's z-axis one."""
    return float(np.max(rest.sd_gB) ** 2 + rest.sd_gT[2] ** 2)


def apply_rest_start_record(rec: Array, params: ObserverParams, rest: RestStart, set_tilt: bool = False) -> None:
    """In place on a state record of the compiled layout (``observers.layout.STATE_DTYPE``, a 1-element record
    array, as the streaming classes keep): what :func:`apply_rest_start` does to an :class:`ObserverState`."""
    r = rec[0] if rec.shape else rec
    r["b_gB"] = rest.b_gB
    r["b_gT"] = rest.b_gT
    r["P_bg"] = np.diag(np.concatenate([rest.sd_gB, rest.sd_gT]) ** 2)
    if params.has_yaw_rate_bias:
        j = params.n - 1
        r["P"][j, :] = 0.0
        r["P"][:, j] = 0.0
        r["P"][j, j] = _yaw_rate_bias_var(rest)
        r["b_psi"] = 0.0
    if set_tilt and not bool(r["R_init"]):
        r["R"] = rest.R0_tilt
        r["R_init"] = True


__all__ = ["RestStart", "RestThresholds", "apply_rest_start", "apply_rest_start_record", "detect_rest"]
