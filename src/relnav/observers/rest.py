"""Start from rest: detect that both vehicles are still at the start of a log and initialise the gyro biases (and
the tilt) from that interval (docs/biases.md "Start from rest").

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
        for name in (
            "window",
            "gyro_std",
            "gyro_mean",
            "accel_std",
            "accel_g_tol",
            "min_duration",
            "gyro_drift",
            "accel_drift",
        ):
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


def _window_stats(t: Array, omega: Array, a: Array, th: RestThresholds) -> tuple[Array, ...]:
    """Per-window statistics of one IMU (windows of ``th.window`` s from ``t[0]``): sample counts, mean rate and
    specific force, and the sums of squared deviations from those means (what :func:`_still_windows` needs)."""
    idx = np.floor((t - t[0]) / th.window).astype(np.int64)
    nw = int(idx[-1]) + 1
    cnt = np.bincount(idx, minlength=nw).astype(float)

    def mean(x: Array) -> Array:
        return (
            np.stack([np.bincount(idx, x[:, i], nw) for i in range(x.shape[1])], axis=1) / np.maximum(cnt, 1)[:, None]
        )

    wm, am = mean(omega), mean(a)
    dw = np.sum((omega - wm[idx]) ** 2, axis=1)
    da = np.sum((a - am[idx]) ** 2, axis=1)
    return cnt, wm, am, np.bincount(idx, dw, nw), np.bincount(idx, da, nw)


def _still_windows(cnt: Array, wm: Array, am: Array, qw: Array, qa: Array, th: RestThresholds) -> Array:
    """Per-window stillness of one IMU from its window statistics (:func:`_window_stats`): one flag per window.
    A window's flag depends on it and the windows before it only."""
    ok = cnt >= 3
    w_rms = np.sqrt(qw / np.maximum(cnt, 1))
    a_rms = np.sqrt(qa / np.maximum(cnt, 1))
    still = (
        ok
        & (w_rms < th.gyro_std)
        & (np.linalg.norm(wm, axis=1) < th.gyro_mean)
        & (a_rms < th.accel_std)
        & (np.abs(np.linalg.norm(am, axis=1) - G0) < th.accel_g_tol)
    )
    # each window against the sample-weighted mean of the windows before it (only the initial run is used, so
    # windows after the first failing one do not matter).  The tolerance is raised, up to twice its value, to 5x
    # the RMS norm of the difference of two window means (~8.7 sigma per axis), the scatter taken from the earlier
    # windows (from this one for the first): a noisy IMU's own scatter must not end a rest, nor a vibrating
    # window widen its own test
    nw = len(cnt)
    n = np.cumsum(cnt)  # samples in the windows up to each one
    for x, q, tol in ((wm, qw, th.gyro_drift), (am, qa, th.accel_drift)):
        tot = np.cumsum(x * cnt[:, None], axis=0)
        sq = np.cumsum(q)
        before = np.empty_like(x)
        before[0] = x[0]
        before[1:] = tot[:-1] / np.maximum(n[:-1], 1.0)[:, None]
        var = np.empty(nw)
        var[0] = sq[0] / max(cnt[0], 1.0)
        var[1:] = sq[:-1] / np.maximum(n[:-1], 1.0)
        noise = 5.0 * np.sqrt(2.0 * var / np.maximum(cnt, 1.0))
        still &= np.linalg.norm(x - before, axis=1) < np.clip(noise, tol, 2.0 * tol)
    return still


def _still(t: Array, omega: Array, a: Array, th: RestThresholds) -> Array:
    """Per-window stillness of one IMU (windows of ``th.window`` s from ``t[0]``): one flag per window."""
    return _still_windows(*_window_stats(t, omega, a, th), th)


def _rest_end(t_first: float, t_last: float, still: Array, th: RestThresholds) -> float | None:
    """End of the rest interval from the joint per-window flags (detect_rest's rule), None if too short."""
    n_still = int(np.argmin(still)) if not still.all() else len(still)
    if still.all():  # the whole log is still: use it all
        t_end = float(t_last)
    else:
        n_still -= 1  # drop the last still window: motion may start within it
        t_end = float(t_first + n_still * th.window)
    return None if t_end - t_first < th.min_duration else t_end


def detect_rest(
    t: Array, omega_B: Array, a_B: Array, omega_T: Array, a_T: Array, thresholds: RestThresholds = RestThresholds()
) -> RestStart | None:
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
    t_end = _rest_end(t[0], t[-1], still, thresholds)
    if t_end is None:
        return None
    m = t <= t_end
    k = int(m.sum())
    wB, aB, wT, aT = (x[m] for x in arrs)
    sd_floor = EARTH_RATE

    def sd(w: Array) -> Array:
        # the mean of k samples; their scatter also holds vibration, so no correlation-time credit is taken
        return np.sqrt(w.var(axis=0) / k + sd_floor**2)

    gB = -aB.mean(axis=0)
    gT = -aT.mean(axis=0)
    R0 = rotation_between(gB / np.linalg.norm(gB), gT / np.linalg.norm(gT))
    return RestStart(float(t[0]), t_end, k, wB.mean(axis=0), wT.mean(axis=0), sd(wB), sd(wT), R0)


def apply_rest_start(
    state: ObserverState, params: ObserverParams, rest: RestStart, set_tilt: bool = False
) -> ObserverState:
    """``state`` with the gyro biases (and their covariance ``P_bg``) initialised from ``rest``; with
    ``set_tilt`` (and no initial attitude given) also ``R_hat = rest.R0_tilt``.  Batched states get the same
    values in every member.  Only meaningful with ``params.estimate_bias`` (otherwise the biases are not used)."""
    batch = state.batch_shape
    P_bg = np.diag(np.concatenate([rest.sd_gB, rest.sd_gT]) ** 2)
    kw: dict[str, object] = dict(
        b_gB=np.broadcast_to(rest.b_gB, batch + (3,)).copy(),
        b_gT=np.broadcast_to(rest.b_gT, batch + (3,)).copy(),
        P_bg=np.broadcast_to(P_bg, batch + (6, 6)).copy(),
    )
    if params.has_yaw_rate_bias:  # the relative yaw-rate bias starts from the same rest estimate
        j = params.n - 1
        P = np.array(state.P, dtype=float)
        P[..., j, :] = 0.0
        P[..., :, j] = 0.0
        P[..., j, j] = _yaw_rate_bias_var(rest)
        kw.update(P=P, b_psi=np.zeros(batch))
    if set_tilt and not state.R_init:  # and the relative force's means restart with the attitude
        kw.update(R=np.broadcast_to(rest.R0_tilt, batch + (3, 3)).copy(), R_init=True, a_exc=np.zeros_like(state.a_exc))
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
        r["a_exc"] = 0.0  # the relative force's means restart with the attitude (core.range_bias_excitation)


#: most samples a :class:`RestAccumulator` holds (13 float64 each: 27 MB): 120 s of two 1 kHz IMU clocks and a
#: camera's time points fit; a faster stream ends the rest detection when it is full, as ``_REST_MAX`` does
REST_MAX_SAMPLES = 2**18


class RestAccumulator:
    """The streaming twin of :func:`detect_rest`: the fused samples of the start, time ordered, without duplicates
    (a replayed time is not added twice; a late time point is inserted in order), with the per-window statistics
    of the closed windows kept, so that checking for the end of the rest costs O(windows), not O(samples).

    The raw samples are kept (at most :data:`REST_MAX_SAMPLES`) because the final estimate is
    :func:`detect_rest` on them, to the bit; the window statistics are computed with the same operations in the
    same order as :func:`_window_stats`, so :meth:`t_end` is that of :func:`detect_rest` to the bit.
    """

    def __init__(self, thresholds: RestThresholds = RestThresholds()) -> None:
        self.th = thresholds
        self._t = np.empty(256)
        self._x = np.empty((256, 4, 3))
        self.n = 0
        self._k0 = 0  # index of the first sample of the open (last) window
        self._stats: list[tuple[Array, ...]] = []  # per closed window: (cnt, wm, am, qw, qa) of UAV and target

    @property
    def full(self) -> bool:
        return self.n >= REST_MAX_SAMPLES

    @property
    def t_first(self) -> float:
        return float(self._t[0])

    @property
    def t_last(self) -> float:
        return float(self._t[self.n - 1])

    def add(self, t: float, imu: Array) -> None:
        """Sample ``imu`` (4, 3) at ``t``; a time already held is ignored (a replay re-fuses the same samples)."""
        n = self.n
        if n >= REST_MAX_SAMPLES:  # full: the caller decides the rest now (streaming: as at _REST_MAX)
            return
        if n and t <= self._t[n - 1]:
            i = int(np.searchsorted(self._t[:n], t))
            if self._t[i] == t:
                return
        else:
            i = n
        if n == len(self._t):  # amortised O(1) growth
            cap = min(2 * n, REST_MAX_SAMPLES)
            self._t = np.resize(self._t, cap)
            self._x = np.resize(self._x, (cap, 4, 3))
        if i < n:  # a late time point (a replayed vision time): shift the newer samples, at most a replay's span
            self._t[i + 1 : n + 1] = self._t[i:n]
            self._x[i + 1 : n + 1] = self._x[i:n]
        self._t[i] = t
        self._x[i] = imu
        self.n = n + 1
        if i == 0 and n:  # a new first sample moves every window: recompute them all
            self._stats.clear()
            self._k0 = 0
        elif self._window(t) < len(self._stats):  # inside a closed window: recompute that one
            w = self._window(t)
            lo, hi = self._bounds(w)
            self._stats[w] = self._stats_of(lo, hi)
            self._k0 += 1
        self._close_windows()

    def _window(self, t: float) -> int:
        return int(math.floor((t - self._t[0]) / self.th.window))

    def _bounds(self, w: int) -> tuple[int, int]:
        """Index range of the samples of window ``w`` (bisection by time, then the exact window rule at the
        edges, which rounding can move by a sample)."""
        n, ts, win = self.n, self._t, self.th.window

        def first(k: int) -> int:  # first index whose window is >= k
            i = int(np.searchsorted(ts[:n], ts[0] + k * win))
            while i > 0 and self._window(ts[i - 1]) >= k:
                i -= 1
            while i < n and self._window(ts[i]) < k:
                i += 1
            return i

        return first(w), first(w + 1)

    def _close_windows(self) -> None:
        """Summarise every window before the newest sample's."""
        last = self._window(self._t[self.n - 1])
        while len(self._stats) < last:
            w = len(self._stats)
            k = self._k0
            while k < self.n and self._window(self._t[k]) == w:
                k += 1
            self._stats.append(self._stats_of(self._k0, k))
            self._k0 = k

    def _stats_of(self, lo: int, hi: int) -> tuple[Array, ...]:
        """(cnt, wm, am, qw, qa) of the UAV then of the target over samples ``lo:hi`` (one window, possibly
        empty), by the operations of :func:`_window_stats` (sequential sums, as ``np.bincount``)."""
        out: list[Array] = []
        z = np.zeros(hi - lo, dtype=np.int64)
        cnt = np.bincount(z, minlength=1).astype(float)
        for r in (0, 2):
            om, a = self._x[lo:hi, r], self._x[lo:hi, r + 1]
            wm = np.stack([np.bincount(z, om[:, i], 1) for i in range(3)], axis=1) / np.maximum(cnt, 1)[:, None]
            am = np.stack([np.bincount(z, a[:, i], 1) for i in range(3)], axis=1) / np.maximum(cnt, 1)[:, None]
            dw = np.sum((om - wm[z]) ** 2, axis=1)
            da = np.sum((a - am[z]) ** 2, axis=1)
            out += [cnt, wm, am, np.bincount(z, dw, 1), np.bincount(z, da, 1)]
        return tuple(out)

    def t_end(self) -> float | None:
        """End of the rest interval :func:`detect_rest` would find on the samples held (None: none)."""
        n, th = self.n, self.th
        if n < 3 or self._t[n - 1] - self._t[0] < th.min_duration:
            return None
        rows = self._stats + [self._stats_of(self._k0, n)]
        cols = [np.concatenate([r[j] for r in rows]) for j in range(10)]
        still = _still_windows(*cols[0:5], th) & _still_windows(*cols[5:10], th)
        return _rest_end(self._t[0], self._t[n - 1], still, th)

    def result(self) -> RestStart | None:
        """:func:`detect_rest` on the samples held (O(samples): called once, when the rest is decided)."""
        x = self._x[: self.n]
        return detect_rest(self._t[: self.n], x[:, 0], x[:, 1], x[:, 2], x[:, 3], self.th)


__all__ = [
    "REST_MAX_SAMPLES",
    "RestAccumulator",
    "RestStart",
    "RestThresholds",
    "apply_rest_start",
    "apply_rest_start_record",
    "detect_rest",
]
