"""Clock offset and drift between two logs (two vehicles, two clocks), estimated from a signal both see.

Clock model: a time ``s`` of the second (target) log is ``t = s + offset + drift_ppm 1e-6 (s - s0)`` on the
main log's clock, with ``s0`` the second log's first sample time.

Shared signal (:func:`tilt_rate_signals`): the pad's tilt rate.  The normal measured from the UAV obeys
``eta_dot = -omega_B x eta + R^T (omega_T x e3)`` (from ``R_dot = -omega_T^x R + R omega_B^x``), so
``|eta_dot + omega_B x eta| = |omega_T x e3| = sqrt(omega_Tx^2 + omega_Ty^2)``: the same physical quantity,
seen by the UAV's camera + gyro on one clock and by the target gyro on the other.  When the UAV sits on the
pad, both gyros measure the same rotation and :func:`gyro_norm_signals` (``|omega|`` on each side) works
without vision.

Estimator (:func:`estimate_clock`): both signals on a uniform grid, a coarse offset by normalised
cross-correlation over ``[-max_offset, max_offset]``, then Gauss-Newton least squares of
``s_ref(t) ~ c0 + c1 s_other(t - offset - drift (t - s0))`` over the overlap; the reported 1-sigma values are a
delete-one-block jackknife over 8 contiguous blocks of the overlap (robust to the residuals' correlation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

Array = np.ndarray


@dataclass(frozen=True)
class ClockEstimate:
    """``t_main = s + offset + drift_ppm 1e-6 (s - s0)`` for a time ``s`` of the second log; 1-sigma values
    (0 when fixed by the map); ``source`` says how it was obtained; ``correlation`` of the aligned signals."""

    offset: float
    drift_ppm: float
    offset_sigma: float
    drift_sigma_ppm: float
    s0: float
    source: str
    correlation: float = float("nan")

    def to_main(self, s: Array) -> Array:
        """Times of the second log on the main log's clock."""
        s = np.asarray(s, dtype=float)
        return s + self.offset + self.drift_ppm * 1e-6 * (s - self.s0)

    def describe(self) -> str:
        """One line for the user."""
        if self.source == "map":
            return (
                f"clock of the target log fixed by the map: offset {self.offset:+.4f} s, drift "
                f"{self.drift_ppm:+.1f} ppm"
            )
        return (
            f"clock of the target log estimated from {self.source}: offset {self.offset:+.4f} "
            f"+- {self.offset_sigma:.4f} s, drift {self.drift_ppm:+.1f} +- {self.drift_sigma_ppm:.1f} ppm "
            f"(correlation {self.correlation:.2f})"
        )


def _savgol(x: Array, dt: float, window_s: float, deriv: int) -> Array:
    from scipy.signal import savgol_filter

    w = max(5, int(round(window_s / dt)) | 1)
    if len(x) < w:
        raise InputError(f"too few samples ({len(x)}) for the clock estimate", where="clock")
    return savgol_filter(x, w, 2, deriv=deriv, delta=dt, axis=0)


def _grid(t0: float, t1: float, dt: float) -> Array:
    return t0 + dt * np.arange(int(np.floor((t1 - t0) / dt)) + 1)


def tilt_rate_signals(
    t_vis: Array, normal: Array, t_uav: Array, omega_B: Array, t_tgt: Array, omega_T: Array, *, smooth: float = 0.3
) -> tuple[Array, Array, Array, Array]:
    """The pad's tilt rate ``|omega_T x e3|`` from both sides: ``(t_ref, s_ref, t_other, s_other)``.

    Main log: ``|eta_dot + omega_B x eta|`` with ``eta_dot`` from a Savitzky-Golay derivative of the measured
    normals (quadratic, ``smooth`` s window) on a uniform grid at the vision rate (normals interpolated
    linearly; gaps longer than 5 vision periods are left out).  Second log: ``hypot(omega_Tx, omega_Ty)``
    smoothed by the same filter so that both have the same delay."""
    ok = np.all(np.isfinite(normal), axis=1)
    tv, eta = np.asarray(t_vis, float)[ok], np.asarray(normal, float)[ok]
    if len(tv) < 10:
        raise InputError(
            "fewer than 10 normal measurements: cannot estimate the clock offset from vision; "
            "set target_imu.clock_offset in the map",
            where="clock",
        )
    dt = float(np.median(np.diff(tv)))
    g = _grid(tv[0], tv[-1], dt)
    e = np.stack([np.interp(g, tv, eta[:, j]) for j in range(3)], axis=1)
    gap = np.diff(tv).max(initial=0) > 5 * dt
    ed = _savgol(e, dt, smooth, 1)
    e_s = _savgol(e, dt, smooth, 0)
    wB = np.stack([np.interp(g, t_uav, omega_B[:, j]) for j in range(3)], axis=1)
    s_ref = np.linalg.norm(ed + np.cross(wB, e_s / np.linalg.norm(e_s, axis=1, keepdims=True)), axis=1)
    if gap:
        k = np.searchsorted(tv, g)
        far = np.minimum(np.abs(g - tv[np.clip(k, 0, len(tv) - 1)]), np.abs(g - tv[np.clip(k - 1, 0, len(tv) - 1)]))
        s_ref = np.where(far > 2.5 * dt, np.nan, s_ref)
    t_tgt = np.asarray(t_tgt, float)
    go = _grid(t_tgt[0], t_tgt[-1], dt)
    w = np.hypot(np.interp(go, t_tgt, omega_T[:, 0]), np.interp(go, t_tgt, omega_T[:, 1]))
    return g, s_ref, go, _savgol(w, dt, smooth, 0)


def gyro_norm_signals(
    t_uav: Array, omega_B: Array, t_tgt: Array, omega_T: Array, *, dt: float = 0.01
) -> tuple[Array, Array, Array, Array]:
    """``|omega_B|`` and ``|omega_T|`` on uniform grids (the UAV sitting on the pad: the same rotation)."""
    gu = _grid(t_uav[0], t_uav[-1], dt)
    go = _grid(t_tgt[0], t_tgt[-1], dt)
    su = np.linalg.norm(np.stack([np.interp(gu, t_uav, omega_B[:, j]) for j in range(3)], 1), axis=1)
    so = np.linalg.norm(np.stack([np.interp(go, t_tgt, omega_T[:, j]) for j in range(3)], 1), axis=1)
    return gu, su, go, so


def estimate_clock(
    t_ref: Array,
    s_ref: Array,
    t_other: Array,
    s_other: Array,
    *,
    max_offset: float = 1.0,
    estimate_drift: bool = True,
    source: str = "signals",
    s0: float | None = None,
    iterations: int = 20,
) -> ClockEstimate:
    """Offset and drift mapping the second log's clock onto the main one (model in the module docstring).

    ``t_ref``/``t_other`` must be uniform grids of the same step (as made by :func:`tilt_rate_signals`);
    NaN values of ``s_ref`` are left out.  Raises InputError when the overlap is too short or the signal
    carries no information (constant)."""
    t_ref, s_ref = np.asarray(t_ref, float), np.asarray(s_ref, float)
    t_other, s_other = np.asarray(t_other, float), np.asarray(s_other, float)
    s0 = float(t_other[0]) if s0 is None else float(s0)
    dt = float(t_ref[1] - t_ref[0])
    # coarse: normalised cross-correlation over integer lags of the grid
    lags = np.arange(-int(np.ceil(max_offset / dt)), int(np.ceil(max_offset / dt)) + 1)
    best, best_c = 0.0, -np.inf
    fin = np.isfinite(s_ref)
    for L in lags:
        tau = L * dt
        m = fin & (t_ref - tau >= t_other[0]) & (t_ref - tau <= t_other[-1])
        if m.sum() < 20:
            continue
        a = s_ref[m]
        b = np.interp(t_ref[m] - tau, t_other, s_other)
        sa, sb = a.std(), b.std()
        if sa == 0 or sb == 0:
            continue
        c = float(np.mean((a - a.mean()) * (b - b.mean())) / (sa * sb))
        if c > best_c:
            best, best_c = tau, c
    if not np.isfinite(best_c):
        raise InputError(
            "the two logs do not overlap in time (within max_clock_offset) or their shared signal "
            "is constant: cannot estimate the clock; set target_imu.clock_offset",
            where="clock",
        )
    # fine: Gauss-Newton on (offset, drift, c0, c1)
    ds = np.gradient(s_other, dt)

    def fit(x: Array, use: Array, n_iter: int) -> tuple[Array, Array, Array]:
        m = use
        so = a0 = np.zeros(0)
        for _ in range(n_iter):
            off, dr = x[0], x[1]
            # the time s on the other clock that maps onto t (dr a fraction)
            s = (t_ref - off + dr * s0) / (1.0 + dr)
            m = use & (s >= t_other[0]) & (s <= t_other[-1])
            if m.sum() < 20:
                raise InputError("too little overlap between the logs to estimate the clock", where="clock")
            so = np.interp(s[m], t_other, s_other)
            dso = np.interp(s[m], t_other, ds)
            a0 = s_ref[m] - (x[2] + x[3] * so)
            J = np.column_stack([-x[3] * dso / (1.0 + dr), x[3] * dso * (s0 - s[m]) / (1.0 + dr), np.ones(m.sum()), so])
            if not estimate_drift:
                J[:, 1] = 0.0
            JTJ = J.T @ J + np.diag([0.0, 0.0 if estimate_drift else 1.0, 0.0, 0.0])
            try:
                step = np.linalg.solve(JTJ, J.T @ a0)
            except np.linalg.LinAlgError:
                raise InputError("the shared signal carries no timing information (constant?)", where="clock") from None
            x = x + step
            if abs(step[0]) < 1e-9 and abs(step[1]) < 1e-12:
                break
        return x, m, so

    x, m, so = fit(np.array([best, 0.0, 0.0, 1.0]), fin, iterations)
    # uncertainty: delete-one-block jackknife over 8 contiguous blocks of the overlap (the residuals are
    # correlated and partly systematic, so the Gauss-Newton covariance would be wrong either way)
    idx = np.nonzero(m)[0]
    blocks = np.array_split(idx, 8)
    reps = []
    for blk in blocks:
        use = m.copy()
        use[blk] = False
        try:
            reps.append(fit(x.copy(), use, 4)[0][:2])
        except InputError:
            continue
    reps_a = np.array(reps)
    g = len(reps_a)
    var = (g - 1) / g * np.sum((reps_a - reps_a.mean(axis=0)) ** 2, axis=0) if g > 1 else np.full(2, np.nan)
    a = s_ref[m]
    corr = float(np.corrcoef(a, so)[0, 1]) if a.std() > 0 and so.std() > 0 else float("nan")
    return ClockEstimate(
        offset=float(x[0]),
        drift_ppm=float(x[1] * 1e6) if estimate_drift else 0.0,
        offset_sigma=float(np.sqrt(var[0])),
        drift_sigma_ppm=float(np.sqrt(var[1]) * 1e6) if estimate_drift else 0.0,
        s0=s0,
        source=source,
        correlation=corr,
    )
