"""Run an observer over whole recorded (or simulated) streams, optionally over a batch of initial estimates.

This is the procedural driver used by ``relnav estimate`` and the Monte Carlo engine.  It calls the same pure
step functions as the streaming classes, on the same time line (union of IMU and vision times, the IMU
interpolated linearly at vision times), so both give the same numbers (tested).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import InputError
from .core import ImuSample, ObserverState, fuse_vision, initial_state, propagate
from .params import ObserverParams
from .streaming import MAX_RATE, MAX_SPECIFIC_FORCE

Array = np.ndarray


@dataclass(frozen=True)
class Timeline:
    """Merged event times with the IMU at each of them and the index of the vision sample there (-1: none)."""

    t: Array
    imu: Array  # (K, 4, 3): omega_B, a_B, omega_T, a_T
    vis: Array  # (K,) int
    is_imu: Array  # (K,) bool: an IMU sample time (recorded in the output)


def _check_directions(x: Array | None, name: str, n: int) -> Array | None:
    """NaN rows are 'no measurement'; others must be within 10% of unit length (then normalised)."""
    if x is None:
        return None
    x = np.array(x, dtype=float)
    if x.shape[:1] != (n,) or x.shape[-1] != 3:
        raise InputError(f"expected shape ({n}, ..., 3), got {x.shape}", where=name)
    if np.any(np.isinf(x)):
        raise InputError("infinite value", where=name)
    nrm = np.linalg.norm(x, axis=-1, keepdims=True)
    ok = np.isfinite(nrm)
    bad = ok & (np.abs(nrm - 1.0) > 0.1)
    if np.any(bad):
        i = int(np.nonzero(bad.reshape(n, -1).any(axis=1))[0][0])
        raise InputError(f"sample {i} has length {float(nrm.reshape(n, -1)[i].max()):.3g}, not within 10% of 1",
                         where=name)
    return np.where(ok, x / np.where(ok, nrm, 1.0), np.nan)


def validate_streams(params: ObserverParams, t_imu: Array, imu: tuple[Array, ...], t_vis: Array | None,
                     bearing: Array | None, normal: Array | None) -> tuple[Array, tuple[Array, ...], Array | None,
                                                                            Array | None, Array | None]:
    """The checks of the streaming classes, on whole arrays: shapes, finite IMU values, strictly increasing
    times, IMU gaps at most ``max_imu_gap``, vision times inside the IMU span, directions near unit length."""
    t = np.asarray(t_imu, dtype=float)
    if t.ndim != 1 or len(t) < 1:
        raise InputError(f"IMU times must be a 1-D array, got shape {t.shape}", where="t")
    if not np.all(np.isfinite(t)):
        raise InputError("non-finite IMU time", where="t")
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.nonzero(dt <= 0)[0][0]) + 1
        raise InputError(f"IMU time {t[i]!r} at sample {i} is not after the previous one", where="t")
    if np.any(dt > params.max_imu_gap):
        i = int(np.nonzero(dt > params.max_imu_gap)[0][0]) + 1
        raise InputError(f"IMU gap of {dt[i - 1]:.3g} s before sample {i} exceeds max_imu_gap", where="t")
    out = []
    for name, x in zip(("omega_B", "a_B", "omega_T", "a_T"), imu):
        a = np.asarray(x, dtype=float)
        if a.shape != (len(t), 3):
            raise InputError(f"expected shape ({len(t)}, 3), got {a.shape}", where=name)
        if not np.all(np.isfinite(a)):
            raise InputError(f"non-finite value at sample {int(np.nonzero(~np.isfinite(a))[0][0])}", where=name)
        bound = MAX_RATE if name.startswith("omega") else MAX_SPECIFIC_FORCE
        if np.abs(a).max() > bound:
            raise InputError(f"value beyond the plausible +-{bound:g} at sample "
                             f"{int(np.nonzero(np.abs(a).max(axis=1) > bound)[0][0])}", where=name)
        out.append(a)
    if t_vis is not None:
        t_vis = np.asarray(t_vis, dtype=float)
        if t_vis.ndim != 1 or not np.all(np.isfinite(t_vis)):
            raise InputError("vision times must be a finite 1-D array", where="t_vis")
        if np.any(np.diff(t_vis) <= 0):
            raise InputError("vision times must be strictly increasing", where="t_vis")
        if len(t_vis) and (t_vis[0] < t[0] or t_vis[-1] > t[-1]):
            raise InputError("vision times outside the span of the IMU samples", where="t_vis")
        bearing = _check_directions(bearing, "bearing", len(t_vis))
        normal = _check_directions(normal, "normal", len(t_vis))
    return t, tuple(out), t_vis, bearing, normal


def merge_streams(t_uav: Array, omega_B: Array, a_B: Array, t_tgt: Array, omega_T: Array,
                  a_T: Array) -> tuple[Array, Array, Array, Array, Array, Array]:
    """Two IMU streams on their own clocks -> one synchronous stream on the union of their times, each stream
    a first-order hold between its own samples (what the streaming observers do), over the span where both are
    known.  Returns ``(t, omega_B, a_B, omega_T, a_T, is_uav)``; ``is_uav`` marks the UAV's own sample times."""
    t_uav, t_tgt = np.asarray(t_uav, float), np.asarray(t_tgt, float)
    lo, hi = max(t_uav[0], t_tgt[0]), min(t_uav[-1], t_tgt[-1])
    if hi < lo:
        raise InputError("the UAV and target IMU streams do not overlap in time", where="t")
    t = np.union1d(t_uav, t_tgt)
    t = t[(t >= lo) & (t <= hi)]

    def hold(ts: Array, x: Array) -> Array:
        x = np.asarray(x, float)
        i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 1)
        j = np.minimum(i + 1, len(ts) - 1)
        exact = ts[i] == t
        u = np.where(exact | (j == i), 0.0, (t - ts[i]) / np.where(j == i, 1.0, ts[j] - ts[i]))[:, None]
        return np.where(exact[:, None], x[i], x[i] + u * (x[j] - x[i]))

    is_uav = np.isin(t, t_uav)
    return t, hold(t_uav, omega_B), hold(t_uav, a_B), hold(t_tgt, omega_T), hold(t_tgt, a_T), is_uav


def present_rows(x: Array | None) -> tuple[Array | None, Array | None]:
    """Vision samples as floats and the mask of rows that hold a measurement (finite in every batch member)."""
    if x is None:
        return None, None
    x = np.asarray(x, dtype=float)
    return x, np.all(np.isfinite(x.reshape(len(x), -1)), axis=1)


def build_timeline(t_imu: Array, omega_B: Array, a_B: Array, omega_T: Array, a_T: Array,
                   t_vis: Array | None) -> Timeline:
    t_imu = np.asarray(t_imu, dtype=float)
    imu = np.stack([omega_B, a_B, omega_T, a_T], axis=1)  # (N, 4, 3)
    if t_vis is None or len(t_vis) == 0:
        return Timeline(t_imu, imu, np.full(len(t_imu), -1), np.ones(len(t_imu), bool))
    t_vis = np.asarray(t_vis, dtype=float)
    t_all = np.union1d(t_imu, t_vis)
    pos = np.searchsorted(t_imu, t_all)
    on_imu = (pos < len(t_imu)) & (t_imu[np.minimum(pos, len(t_imu) - 1)] == t_all)
    interp = np.empty((len(t_all),) + imu.shape[1:])
    interp[on_imu] = imu[pos[on_imu]]  # exact samples where they exist
    off = np.nonzero(~on_imu)[0]  # vision times between IMU samples: first-order hold
    if len(off):
        i1 = pos[off]
        i0 = i1 - 1
        u = ((t_all[off] - t_imu[i0]) / (t_imu[i1] - t_imu[i0]))[:, None, None]
        interp[off] = imu[i0] + u * (imu[i1] - imu[i0])
    vis = np.full(len(t_all), -1)
    vis[np.searchsorted(t_all, t_vis)] = np.arange(len(t_vis))
    return Timeline(t_all, interp, vis, on_imu)


@dataclass(frozen=True)
class History:
    """Estimates at the recorded times: ``t`` (K,), ``R`` (K, ..., 3, 3), ``xi``/``v`` (K, ..., 3), ``P`` diag."""

    t: Array
    R: Array
    xi: Array
    v: Array
    P_diag: Array
    final: ObserverState


def _imu_at(tl: Timeline, k: int) -> ImuSample:
    x = tl.imu[k]
    return ImuSample(x[0], x[1], x[2], x[3])


def run_offline(params: ObserverParams, t_imu: Array, omega_B: Array, a_B: Array, omega_T: Array, a_T: Array,
                t_vis: Array | None = None, bearing: Array | None = None, normal: Array | None = None, *,
                R0: Array | None = None, xi0: Array | None = None, v0: Array | None = None,
                batch_shape: tuple[int, ...] = (), record_every: int = 1,
                callback: Callable[[int, ObserverState], None] | None = None, backend: str = "auto") -> History:
    """Run the observer of ``params`` over the streams; record the estimate at every ``record_every``-th IMU time.

    ``bearing``/``normal`` are (M, 3) or, per batch member, (M, *batch_shape, 3); a row with a NaN (in any
    batch member) is no measurement.  Inputs are validated as by the streaming classes (InputError).  Initial values may carry the batch shape.

    ``backend``: ``"numpy"`` is the reference loop over the step functions of :mod:`.core`; ``"numba"`` the
    compiled kernel of :mod:`._fast` (same numbers to 1e-12, tested; ImportError without numba; no
    ``callback``); ``"auto"`` (default) the kernel when numba is importable and no ``callback`` is given.
    """
    if backend not in ("auto", "numpy", "numba"):
        raise InputError(f"backend must be 'auto', 'numpy' or 'numba', got {backend!r}", where="backend")
    use_fast = False
    if backend != "numpy":
        from . import _fast

        why = _fast.unsupported(params, callback)
        if backend == "numba":
            _fast.require()
            if why is not None:
                raise InputError(f"backend 'numba': {why}; use backend='numpy'", where="backend")
            use_fast = True
        else:
            use_fast = _fast.available() and why is None
    t_imu, imu, t_vis, bearing, normal = validate_streams(params, t_imu, (omega_B, a_B, omega_T, a_T), t_vis,
                                                          bearing, normal)
    tl = build_timeline(t_imu, *imu, t_vis)
    state = initial_state(params, tl.t[0], R0, xi0, v0, batch_shape)
    bearing, ok_b = present_rows(bearing)
    normal, ok_n = present_rows(normal)
    rec_idx = np.nonzero(tl.is_imu)[0][::record_every]
    K = len(rec_idx)
    record = np.zeros(len(tl.t), dtype=int) - 1
    record[rec_idx] = np.arange(K)
    if use_fast:
        out_R, out_xi, out_v, out_P, state = _fast.run_timeline(params, tl.t, tl.imu, tl.vis, state, bearing, ok_b,
                                                                normal, ok_n, record, K)
        return History(t=tl.t[rec_idx], R=out_R, xi=out_xi, v=out_v, P_diag=out_P, final=state)
    out_R = np.empty((K,) + batch_shape + (3, 3))
    out_xi = np.empty((K,) + batch_shape + (3,))
    out_v = np.empty_like(out_xi)
    out_P = np.empty((K,) + batch_shape + (params.n,))
    imu_prev = _imu_at(tl, 0)
    for k in range(len(tl.t)):
        imu_k = _imu_at(tl, k)
        if k > 0:
            state = propagate(state, params, tl.t[k], imu_prev, imu_k)
        j = tl.vis[k]
        if j >= 0:
            b = bearing[j] if ok_b is not None and ok_b[j] else None
            n = normal[j] if ok_n is not None and ok_n[j] else None
            if b is not None or n is not None:
                state = fuse_vision(state, params, b, n)
        imu_prev = imu_k
        r = record[k]
        if r >= 0:
            out_R[r], out_xi[r], out_v[r] = state.R, state.xi, state.v
            out_P[r] = np.diagonal(state.P, axis1=-2, axis2=-1)
        if callback is not None:
            callback(k, state)
    return History(t=tl.t[rec_idx], R=out_R, xi=out_xi, v=out_v, P_diag=out_P, final=state)
