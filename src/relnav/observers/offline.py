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
from .core import ImuSample, ObserverState, bias_excitation, fuse_vision, initial_state, propagate, target_gyro_bias
from .layout import (
    BIAS_RECORD,
    BIAS_SD,
    BIAS_W_EXC,
    BIAS_W_EXC_STOP,
    G_BEARING_OUTLIER,
    G_NORMAL_FLIPPED,
    G_NORMAL_OUTLIER,
    H_FLIP_N,
    H_FUSED_B,
    H_FUSED_N,
    H_NIS_B,
    H_NIS_N,
    H_OUT_B,
    H_OUT_N,
    H_T_BEARING,
    H_T_NORMAL,
    N_EXT,
    N_HEALTH,
)
from .params import ObserverParams
from .validation import MAX_POSITION, MAX_RATE, MAX_SPECIFIC_FORCE, MAX_SPEED, real_array, unit_rows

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
    x = real_array(x, name)
    if x.shape[:1] != (n,) or x.shape[-1:] != (3,):
        raise InputError(f"expected shape ({n}, ..., 3), got {x.shape}", where=name)
    if n == 0:
        return None
    return unit_rows(x, name)[0]


def validate_streams(
    params: ObserverParams,
    t_imu: Array,
    imu: tuple[Array, ...],
    t_vis: Array | None,
    bearing: Array | None,
    normal: Array | None,
    batch_shape: tuple[int, ...] = (),
) -> tuple[Array, tuple[Array, ...], Array | None, Array | None, Array | None]:
    """The checks of the streaming classes, on whole arrays: shapes, finite IMU values, strictly increasing
    times, IMU gaps at most ``max_imu_gap``, vision times inside the IMU span, directions near unit length.
    The IMU arrays are (N, 3) or, per batch member, (N, *batch_shape, 3)."""
    t = real_array(t_imu, "t")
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
        a = real_array(x, name)
        if a.shape != (len(t), 3) and not (batch_shape and a.shape == (len(t),) + tuple(batch_shape) + (3,)):
            per = f" or ({len(t)}, {', '.join(map(str, batch_shape))}, 3)" if batch_shape else ""
            raise InputError(f"expected shape ({len(t)}, 3){per}, got {a.shape}", where=name)
        if not np.all(np.isfinite(a)):
            raise InputError(f"non-finite value at sample {int(np.nonzero(~np.isfinite(a))[0][0])}", where=name)
        bound = MAX_RATE if name.startswith("omega") else MAX_SPECIFIC_FORCE
        if np.abs(a).max() > bound:
            bad = np.abs(a).reshape(len(t), -1).max(axis=1) > bound
            raise InputError(
                f"value beyond the plausible +-{bound:g} at sample {int(np.nonzero(bad)[0][0])}", where=name
            )
        out.append(a)
    if t_vis is not None and np.size(t_vis) == 0:  # an IMU-only log
        t_vis, bearing, normal = None, None, None
    if t_vis is not None:
        t_vis = real_array(t_vis, "t_vis")
        if t_vis.ndim != 1 or not np.all(np.isfinite(t_vis)):
            raise InputError("vision times must be a finite 1-D array", where="t_vis")
        if np.any(np.diff(t_vis) <= 0):
            raise InputError("vision times must be strictly increasing", where="t_vis")
        if len(t_vis) and (t_vis[0] < t[0] or t_vis[-1] > t[-1]):
            raise InputError("vision times outside the span of the IMU samples", where="t_vis")
        bearing = _check_directions(bearing, "bearing", len(t_vis))
        normal = _check_directions(normal, "normal", len(t_vis))
    return t, tuple(out), t_vis, bearing, normal


def merge_streams(
    t_uav: Array, omega_B: Array, a_B: Array, t_tgt: Array, omega_T: Array, a_T: Array
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """Two IMU streams on their own clocks -> one synchronous stream on the union of their times, each stream
    a first-order hold between its own samples (what the streaming observers do), over the span where both are
    known.  Returns ``(t, omega_B, a_B, omega_T, a_T, is_uav)``; ``is_uav`` marks the UAV's own sample times."""
    t_uav, t_tgt = np.asarray(t_uav, float), np.asarray(t_tgt, float)
    lo, hi = max(t_uav[0], t_tgt[0]), min(t_uav[-1], t_tgt[-1])
    if hi < lo:
        raise InputError("the UAV and target IMU streams do not overlap in time", where="t")
    t = np.union1d(t_uav, t_tgt)
    t = t[(t >= lo) & (t <= hi)]

    is_uav = np.isin(t, t_uav)
    return (
        t,
        first_order_hold(t_uav, omega_B, t),
        first_order_hold(t_uav, a_B, t),
        first_order_hold(t_tgt, omega_T, t),
        first_order_hold(t_tgt, a_T, t),
        is_uav,
    )


def first_order_hold(ts: Array, x: Array, t: Array) -> Array:
    """Samples ``x`` (N, ...) at the increasing times ``ts`` evaluated at ``t`` (M,): exact at sample times, the
    linear interpolation of the two bounding samples between them, held beyond the ends.  The one vectorised
    first-order hold of the package (the streaming class's ``_Stream.at`` is its per-sample twin)."""
    x = np.asarray(x, float)
    i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 1)
    out = x[i]  # exact at sample times and held beyond the ends
    k = np.nonzero((ts[i] != t) & (i + 1 < len(ts)))[0]  # strictly between two samples: interpolate only these
    if len(k):
        i0, i1 = i[k], i[k] + 1
        u = ((t[k] - ts[i0]) / (ts[i1] - ts[i0])).reshape((-1,) + (1,) * (x.ndim - 1))
        out[k] = x[i0] + u * (x[i1] - x[i0])
    return out


def present_rows(x: Array | None) -> tuple[Array | None, Array | None]:
    """Vision samples as floats and the mask of rows that hold a measurement (finite in every batch member)."""
    if x is None or len(x) == 0:
        return None, None
    x = np.asarray(x, dtype=float)
    return x, np.all(np.isfinite(x.reshape(len(x), -1)), axis=1)


def build_timeline(
    t_imu: Array, omega_B: Array, a_B: Array, omega_T: Array, a_T: Array, t_vis: Array | None
) -> Timeline:
    """The merged time line; the IMU arrays are (N, 3) or (N, *batch, 3) (then broadcast against each other) and
    ``Timeline.imu`` is (K, 4, 3) or (K, 4, *batch, 3)."""
    t_imu = np.asarray(t_imu, dtype=float)
    arrs = [np.asarray(x, float) for x in (omega_B, a_B, omega_T, a_T)]
    nd = max(a.ndim for a in arrs)
    arrs = [a.reshape(a.shape[:1] + (1,) * (nd - a.ndim) + a.shape[1:]) for a in arrs]  # (N, 3) -> (N, 1.., 3)
    imu = np.stack(np.broadcast_arrays(*arrs), axis=1)
    if t_vis is None or len(t_vis) == 0:
        return Timeline(t_imu, imu, np.full(len(t_imu), -1), np.ones(len(t_imu), bool))
    t_vis = np.asarray(t_vis, dtype=float)
    t_all = np.union1d(t_imu, t_vis)
    pos = np.searchsorted(t_imu, t_all)
    on_imu = (pos < len(t_imu)) & (t_imu[np.minimum(pos, len(t_imu) - 1)] == t_all)
    interp = first_order_hold(t_imu, imu, t_all)  # exact at IMU times, interpolated at vision times between
    vis = np.full(len(t_all), -1)
    vis[np.searchsorted(t_all, t_vis)] = np.arange(len(t_vis))
    return Timeline(t_all, interp, vis, on_imu)


@dataclass(frozen=True)
class History:
    """Estimates at the recorded times: ``t`` (K,), ``R`` (K, ..., 3, 3), ``xi``/``v`` (K, ..., 3), ``P`` diag.

    ``health`` (``record_health=True``): per recorded row, ``dt_bearing``/``dt_normal`` (s since the last fused
    one), ``nis_bearing``/``nis_normal`` (NaN on rows without a processed sample since the previous row),
    ``fused_bearing``/``fused_normal`` (count fused since the previous row), ``rejected`` (0 none, 1 bearing
    outlier, 2 normal outlier, 3 flipped normal); with ``estimate_bias`` also ``b_gB_x`` ... ``b_aT_z`` and their
    standard deviations ``sd_b_gB_x`` ... ``sd_b_aT_z`` (from ``P_bg`` and the Riccati ``P``), and the excitation
    weights of the gyro-bias update ``b_excitation_yaw`` / ``_tilt_null`` / ``_yaw_null``
    (:func:`.core.bias_excitation`: 0 = that combination is not being adapted).
    """

    t: Array
    R: Array
    xi: Array
    v: Array
    P_diag: Array
    final: ObserverState
    health: dict[str, Array] | None = None
    rest: object | None = None  # the rest.RestStart used to initialise the biases (run_offline(rest_start=True))


#: names of core.bias_excitation's weights in History.health (``b_excitation_<name>``)
EXCITATION_NAMES = ("yaw", "tilt_null", "yaw_null")

#: codes of History.health["rejected"]
REJECTED_CODES = {0: "", 1: "bearing_outlier", 2: "normal_outlier", 3: "normal_flipped"}


def _imu_at(tl: Timeline, k: int) -> ImuSample:
    x = tl.imu[k]
    return ImuSample(x[0], x[1], x[2], x[3])


def _check_initial(
    R0: Array | None, xi0: Array | None, v0: Array | None, batch_shape: tuple[int, ...]
) -> tuple[Array | None, Array | None, Array | None]:
    """Initial values: finite, broadcastable to the batch, ``R0`` orthonormal with det +1 (else InputError)."""
    out = []
    for name, x, tail in (("R0", R0, (3, 3)), ("xi0", xi0, (3,)), ("v0", v0, (3,))):
        if x is None:
            out.append(None)
            continue
        a = real_array(x, name)  # complex, strings, masked values: InputError (never truncated with a warning)
        if a.shape[-len(tail) :] != tail:
            raise InputError(f"expected shape (..., {', '.join(map(str, tail))}), got {a.shape}", where=name)
        try:
            a = np.broadcast_to(a, batch_shape + tail)
        except ValueError:
            raise InputError(f"shape {a.shape} does not fit the batch shape {batch_shape}", where=name) from None
        if not np.all(np.isfinite(a)):
            raise InputError("non-finite value", where=name)
        bound = {"xi0": MAX_POSITION, "v0": MAX_SPEED}.get(name)
        if bound is not None and np.abs(a).max(initial=0.0) > bound:
            raise InputError(f"must be within +-{bound:g} per axis (the step maths overflow far beyond)", where=name)
        if name == "R0":
            err = np.abs(np.swapaxes(a, -1, -2) @ a - np.eye(3)).max()
            if err > 1e-6 or np.any(np.linalg.det(a) <= 0):
                raise InputError("not a rotation matrix (R^T R != I or det <= 0)", where=name)
        out.append(a)
    return out[0], out[1], out[2]


#: largest number of batch members of one run_offline call (each holds ~5 kB of state and its own recorded rows):
#: a Monte Carlo batch of 100,000 runs is far beyond what a sweep sends to one worker
MAX_BATCH = 10**5
#: largest size of the recorded output of one run_offline call [bytes] (checked before anything is allocated:
#: ``record_every`` or smaller batches record less)
MAX_OUTPUT_BYTES = 8 * 2**30


def _check_batch_shape(batch_shape: object) -> tuple[int, ...]:
    """A tuple of positive integers with at most :data:`MAX_BATCH` members in all (else InputError)."""
    if not isinstance(batch_shape, (tuple, list)) or len(batch_shape) > 8:
        raise InputError(
            f"batch_shape must be a tuple of positive integers, got {batch_shape!r}"[:120], where="batch_shape"
        )
    out = []
    for d in batch_shape:
        if isinstance(d, (bool, np.bool_)) or not isinstance(d, (int, np.integer)) or d < 1:
            raise InputError(
                f"batch_shape must be a tuple of positive integers, got {batch_shape!r}"[:120], where="batch_shape"
            )
        out.append(int(d))
    if int(np.prod(out, dtype=object)) > MAX_BATCH:
        raise InputError(f"batch_shape {tuple(out)} has more than {MAX_BATCH:g} members", where="batch_shape")
    return tuple(out)


def _check_finite_output(t: Array, *outs: Array) -> None:
    """InputError at the first recorded time where a run went non-finite (the gains and inputs were accepted,
    so a step overflowed: e.g. extreme gains with extreme states), instead of returning NaN rows."""
    bad = np.zeros(len(t), dtype=bool)
    for a in outs:
        if a.size:
            bad |= ~np.all(np.isfinite(a.reshape(len(a), -1)), axis=1)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise InputError(
            f"the estimate became non-finite at t={t[k]!r} (recorded row {k}); the gains or initial "
            "values are too extreme for these data",
            where="t",
        )


def run_offline(
    params: ObserverParams,
    t_imu: Array,
    omega_B: Array,
    a_B: Array,
    omega_T: Array,
    a_T: Array,
    t_vis: Array | None = None,
    bearing: Array | None = None,
    normal: Array | None = None,
    *,
    R0: Array | None = None,
    xi0: Array | None = None,
    v0: Array | None = None,
    batch_shape: tuple[int, ...] = (),
    record_every: int = 1,
    callback: Callable[[int, ObserverState], None] | None = None,
    backend: str = "auto",
    record_health: bool = False,
    rest_start: bool = True,
    bearing_cov: Array | None = None,
    normal_cov: Array | None = None,
    range: Array | None = None,
    range_sigma: Array | None = None,
) -> History:
    """Run the observer of ``params`` over the streams; record the estimate at every ``record_every``-th IMU time.

    Per vision row (M rows, NaN where absent): ``bearing_cov``/``normal_cov`` (M, 3, 3) the frames' covariances
    (rank 2, tangent plane, rad^2), ``range``/``range_sigma`` (M,) a measured camera-to-pad distance and its std
    [m] (see :func:`.core.fuse_vision`); shared by the batch members.

    ``omega_B, a_B, omega_T, a_T`` are (N, 3) or, per batch member (e.g. Monte Carlo runs with their own IMU
    noise on a shared time line), (N, *batch_shape, 3).
    ``bearing``/``normal`` are (M, 3) or, per batch member, (M, *batch_shape, 3); a row with a NaN (in any
    batch member) is no measurement; empty vision arrays are an IMU-only run.  Inputs are validated as by the
    streaming classes (InputError).  Initial values may carry the batch shape.

    ``backend``: ``"numba"`` is the compiled kernel of :mod:`.kernel` (the one used by the streaming classes and
    Monte Carlo); ``"numpy"`` the readable reference loop over the step functions of :mod:`.core` (same numbers
    to 1e-12, tested); ``"auto"`` (default) is ``"numba"``, or ``"numpy"`` when a ``callback`` is given (the
    kernel does not call back into Python).  ``backend="numba"`` with a ``callback`` is an InputError.

    ``rest_start`` (with ``params.estimate_bias`` and shared (N, 3) IMU arrays): when both IMUs are still at the
    start (:func:`.rest.detect_rest`), the gyro biases and their covariance start from that interval, and on a
    log without normals before its end also the tilt (:func:`.rest.apply_rest_start`).  The rest interval found
    is ``History.rest`` (None otherwise).
    """
    if not isinstance(params, ObserverParams):
        raise InputError(
            f"params must be an ObserverParams (e.g. ObserverParams.cascade()), got {type(params).__name__}",
            where="params",
        )
    batch_shape = _check_batch_shape(batch_shape)
    if backend not in ("auto", "numpy", "numba"):
        raise InputError(f"backend must be 'auto', 'numpy' or 'numba', got {backend!r}", where="backend")
    if callback is not None and backend == "numba":
        raise InputError("the compiled kernel does not call a callback; use backend='numpy'", where="backend")
    use_kernel = backend == "numba" or (backend == "auto" and callback is None)
    if use_kernel:
        check_compiled(params)
    if isinstance(record_every, bool) or not isinstance(record_every, (int, np.integer)) or record_every < 1:
        raise InputError(f"must be an integer >= 1, got {record_every!r}", where="record_every")
    t_imu, imu, t_vis, bearing, normal = validate_streams(
        params, t_imu, (omega_B, a_B, omega_T, a_T), t_vis, bearing, normal, tuple(batch_shape)
    )
    R0, xi0, v0 = _check_initial(R0, xi0, v0, batch_shape)
    tl = build_timeline(t_imu, *imu, t_vis)
    rec_idx = np.nonzero(tl.is_imu)[0][::record_every]
    members = int(np.prod(batch_shape)) if batch_shape else 1
    row = 8 * (
        9
        + 3
        + 3
        + params.n
        + (N_HEALTH if record_health else 0)
        + (BIAS_RECORD if record_health and params.estimate_bias else 0)
    )
    if len(rec_idx) * members * row > MAX_OUTPUT_BYTES:  # before anything per member is allocated
        raise InputError(
            f"the recorded output would take {len(rec_idx) * members * row / 2**30:.3g} GiB (more "
            f"than {MAX_OUTPUT_BYTES / 2**30:g}): raise record_every or run fewer members",
            where="batch_shape",
        )
    state = initial_state(params, tl.t[0], R0, xi0, v0, batch_shape)
    rest = None
    if rest_start and params.estimate_bias and all(np.ndim(x) == 2 for x in imu):
        from .rest import apply_rest_start, detect_rest

        rest = detect_rest(t_imu, *imu)
        if rest is not None:
            no_normal = (
                normal is None
                or t_vis is None
                or not np.any(
                    (t_vis <= rest.t_end) & np.all(np.isfinite(np.asarray(normal).reshape(len(t_vis), -1)), axis=1)
                )
            )
            state = apply_rest_start(state, params, rest, set_tilt=no_normal)
    extras = _check_extras(t_vis, bearing, normal, bearing_cov, normal_cov, range, range_sigma)
    bearing, ok_b = present_rows(bearing)
    normal, ok_n = present_rows(normal)
    record = np.zeros(len(tl.t), dtype=np.int64) - 1
    record[rec_idx] = np.arange(len(rec_idx))
    run = _run_kernel if use_kernel else _run_numpy
    out_R, out_xi, out_v, out_P, out_h, out_bias, state = run(
        params, tl, state, bearing, ok_b, normal, ok_n, record, len(rec_idx), record_health, callback, extras
    )
    t_rec = tl.t[rec_idx]
    if not batch_shape:  # a batch member that diverges stays NaN (the Monte Carlo counts it as not converged)
        _check_finite_output(t_rec, out_R, out_xi, out_v, out_P)
    health = _health(params, t_rec, out_h, out_bias, batch_shape) if record_health else None
    return History(t=t_rec, R=out_R, xi=out_xi, v=out_v, P_diag=out_P, final=state, health=health, rest=rest)


def _check_extras(
    t_vis: Array | None,
    bearing: Array | None,
    normal: Array | None,
    bearing_cov: Array | None,
    normal_cov: Array | None,
    range_m: Array | None,
    range_sigma: Array | None,
) -> dict[str, Array] | None:
    """Validated per-row extras (None: none given); NaN rows are 'not given'."""
    if all(x is None for x in (bearing_cov, normal_cov, range_m, range_sigma)):
        return None
    if t_vis is None:
        raise InputError("per-frame covariances or ranges need vision times", where="t_vis")
    M = len(t_vis)
    out: dict[str, Array] = {}
    for name, x, tail in (
        ("bearing_cov", bearing_cov, (3, 3)),
        ("normal_cov", normal_cov, (3, 3)),
        ("range", range_m, ()),
        ("range_sigma", range_sigma, ()),
    ):
        if x is None:
            continue
        a = real_array(x, name)
        if a.shape != (M,) + tail:
            raise InputError(f"expected shape {(M,) + tail}, got {a.shape}", where=name)
        if np.any(np.isinf(a)):
            raise InputError("infinite value", where=name)
        out[name] = a
    for name, dirs in (("bearing_cov", bearing), ("normal_cov", normal)):
        if name in out:
            C = out[name]
            given = np.all(np.isfinite(C.reshape(M, 9)), axis=1)
            d = None if dirs is None else np.asarray(dirs, float).reshape(M, -1, 3)[:, 0, :]
            for j in np.nonzero(given)[0]:
                check_tangent_cov(C[j], None if d is None else d[j], f"{name} row {j}")
    for name in ("range", "range_sigma"):
        if name in out:
            a = out[name][np.isfinite(out[name])]
            if np.any((a <= 0) | (a > MAX_RANGE)):
                raise InputError(f"must be in (0, {MAX_RANGE:g}] m", where=name)
    return out


#: bounds of a frame covariance's two tangent variances [rad^2]: a zero one is a perfect measurement (a singular
#: update), and beyond a 90 deg standard deviation a direction carries no information the linearisation can use.
#: The lower bound is a standard deviation of 0.1 microradian (a thousandth of a pixel of a 4000-pixel camera):
#: below it the position-equivalent covariance ``|xi|^2 C`` is under the roundoff of ``P``'s update
TANGENT_VAR_RANGE = (1e-14, (0.5 * np.pi) ** 2)
#: largest ratio of the two tangent variances (a frame 10^4 times more precise in one direction than in the other
#: is no camera's; beyond, the update's innovation covariance loses the digits of its small direction)
TANGENT_COND_MAX = 1e8
#: largest range or range standard deviation accepted [m] (100 km: far beyond any landing camera)
MAX_RANGE = 1e5


def check_range(x: float, name: str) -> None:
    """A measured range or its standard deviation: a number in (0, MAX_RANGE] metres."""
    if not 0.0 < x <= MAX_RANGE:
        raise InputError(f"must be in (0, {MAX_RANGE:g}] m, got {x:g}", where=name)


def check_tangent_cov(C: Array, direction: Array | None, name: str) -> None:
    """A frame covariance: symmetric, positive semi-definite, in the tangent plane of ``direction``, with its two
    tangent variances within :data:`TANGENT_VAR_RANGE`."""
    if not np.all(np.isfinite(C)) or np.abs(C).max() > 1e6:
        raise InputError("covariance entries must be finite and below 1e6 rad^2", where=name)
    scale = max(float(np.trace(C)), 1e-300)
    if np.abs(C - C.T).max() > 1e-9 * scale + 1e-18:
        raise InputError("covariance not symmetric", where=name)
    ev = np.linalg.eigvalsh(0.5 * (C + C.T))
    if ev.min() < -1e-9 * scale:
        raise InputError("covariance not positive semi-definite", where=name)
    lo, hi = TANGENT_VAR_RANGE
    if ev[1] < lo or ev[2] > hi:  # the two largest are the tangent ones (the third is ~0 along the direction)
        raise InputError(
            f"the covariance's two tangent variances must be in [{lo:g}, {hi:.3g}] rad^2, got "
            f"{ev[1]:.3g} and {ev[2]:.3g}",
            where=name,
        )
    if ev[2] > TANGENT_COND_MAX * ev[1]:
        raise InputError(
            f"the covariance is too ill-conditioned: its tangent variances {ev[1]:.3g} and {ev[2]:.3g} "
            f"differ by more than a factor {TANGENT_COND_MAX:g}",
            where=name,
        )
    if direction is not None and np.all(np.isfinite(direction)):
        u = direction / np.linalg.norm(direction)
        if float(u @ C @ u) > 1e-6 * scale:
            raise InputError("covariance not in the tangent plane of its direction", where=name)


def _extras_row(extras: dict[str, Array] | None, j: int) -> dict[str, object]:
    """core.fuse_vision keyword arguments of vision row ``j``."""
    if extras is None:
        return {}
    kw: dict[str, object] = {}
    for name in ("bearing_cov", "normal_cov"):
        if name in extras and np.all(np.isfinite(extras[name][j])):
            kw[name] = extras[name][j]
    if "range" in extras and np.isfinite(extras["range"][j]):
        kw["range"] = float(extras["range"][j])
        if "range_sigma" in extras and np.isfinite(extras["range_sigma"][j]):
            kw["range_sigma"] = float(extras["range_sigma"][j])
    return kw


def _extras_array(extras: dict[str, Array] | None, M: int) -> Array:
    """The kernel's (M or 1, N_EXT) extras array (kernel.pack_extras per row)."""
    from .kernel import pack_extras

    if extras is None:
        return np.full((1, N_EXT), np.nan)
    out = np.empty((max(M, 1), N_EXT))
    for j in range(M):
        kw = _extras_row(extras, j)
        out[j] = pack_extras(kw.get("range"), kw.get("range_sigma"), kw.get("normal_cov"), kw.get("bearing_cov"))
    return out


def check_compiled(params: ObserverParams) -> None:
    """InputError naming any ObserverParams option the compiled kernel does not implement (no silent fallback)."""
    import dataclasses

    from .kernel import unsupported_fields

    missing = unsupported_fields({f.name for f in dataclasses.fields(params)})
    if missing:
        raise InputError(
            f"the compiled observer does not implement the option(s) {', '.join(missing)}; use backend='numpy'",
            where=missing[0],
        )


def _directions(x: Array | None, ok: Array | None, M: int, batch_shape: tuple[int, ...]) -> tuple[Array, Array]:
    """(M, 1 or B, 3) contiguous directions and the (M,) row mask for the kernel."""
    if x is None:
        return np.zeros((max(M, 1), 1, 3)), np.zeros(max(M, 1), dtype=np.bool_)
    x = np.asarray(x, dtype=float)
    d = x[:, None, :] if x.ndim == 2 else np.broadcast_to(x, (len(x),) + batch_shape + (3,)).reshape(len(x), -1, 3)
    return np.ascontiguousarray(d, dtype=np.float64), np.ascontiguousarray(ok, dtype=np.bool_)


def _run_kernel(
    params: ObserverParams,
    tl: Timeline,
    state: ObserverState,
    bearing: Array | None,
    ok_b: Array | None,
    normal: Array | None,
    ok_n: Array | None,
    record: Array,
    K: int,
    record_health: bool,
    callback: object,
    extras: dict[str, Array] | None = None,
) -> tuple[Array, ...]:
    from . import kernel
    from .layout import pack_params, pack_states, unpack_states

    batch_shape = state.batch_shape
    B = int(np.prod(batch_shape)) if batch_shape else 1
    n = params.n
    S = pack_states(state, n)
    M = int(tl.vis.max()) + 1 if len(tl.vis) and tl.vis.max() >= 0 else 0  # vision rows
    bear, hb = _directions(bearing, ok_b, M, batch_shape)
    nrm, hn = _directions(normal, ok_n, M, batch_shape)
    out_R, out_xi, out_v = np.empty((K, B, 3, 3)), np.empty((K, B, 3)), np.empty((K, B, 3))
    out_P = np.empty((K, B, n))
    out_h = np.empty((K if record_health else 0, B, N_HEALTH))
    out_bias = np.empty((K if record_health and params.estimate_bias else 0, B, BIAS_RECORD))
    imu = tl.imu if tl.imu.ndim == 3 else np.moveaxis(tl.imu.reshape(tl.imu.shape[:2] + (B, 3)), 1, 2)
    imu = np.ascontiguousarray(imu.reshape(len(tl.t), -1, 4, 3), np.float64)  # (K, 1 or B, 4, 3)
    kernel.run_timeline(
        S,
        pack_params(params),
        np.ascontiguousarray(tl.t, np.float64),
        imu,
        np.ascontiguousarray(tl.vis, np.int64),
        bear,
        hb,
        nrm,
        hn,
        _extras_array(extras, M),
        record,
        out_R,
        out_xi,
        out_v,
        out_P,
        out_h,
        out_bias,
        kernel.new_work(),
    )
    final = unpack_states(S, n, batch_shape)

    def shaped(a: Array) -> Array:
        return a.reshape((a.shape[0],) + batch_shape + a.shape[2:])

    return (shaped(out_R), shaped(out_xi), shaped(out_v), shaped(out_P), shaped(out_h), shaped(out_bias), final)


def _run_numpy(
    params: ObserverParams,
    tl: Timeline,
    state: ObserverState,
    bearing: Array | None,
    ok_b: Array | None,
    normal: Array | None,
    ok_n: Array | None,
    record: Array,
    K: int,
    record_health: bool,
    callback: Callable[[int, ObserverState], None] | None,
    extras: dict[str, Array] | None = None,
) -> tuple[Array, ...]:
    """The reference loop over :mod:`.core`'s step functions (records what :func:`.kernel.run_timeline` does)."""
    batch_shape = state.batch_shape
    out_R = np.empty((K,) + batch_shape + (3, 3))
    out_xi = np.empty((K,) + batch_shape + (3,))
    out_v = np.empty_like(out_xi)
    out_P = np.empty((K,) + batch_shape + (params.n,))
    out_h = np.empty(((K if record_health else 0),) + batch_shape + (N_HEALTH,))
    out_bias = np.empty(((K if record_health and params.estimate_bias else 0),) + batch_shape + (BIAS_RECORD,))
    nan = np.full(batch_shape, np.nan)

    def since_row() -> dict[int, object]:  # the health columns accumulated since the previous recorded row
        return {H_NIS_B: nan, H_NIS_N: nan, H_FUSED_B: 0, H_FUSED_N: 0, H_OUT_B: 0, H_OUT_N: 0, H_FLIP_N: 0}

    acc = since_row()
    imu_prev = _imu_at(tl, 0)
    for k in range(len(tl.t)):
        imu_k = _imu_at(tl, k)
        if k > 0:
            state = propagate(state, params, tl.t[k], imu_prev, imu_k)
        j = tl.vis[k]
        if j >= 0:
            b = bearing[j] if ok_b is not None and ok_b[j] else None
            n = normal[j] if ok_n is not None and ok_n[j] else None
            kw = _extras_row(extras, j)
            if b is not None or n is not None or "range" in kw:
                g = state.gate
                state = fuse_vision(state, params, b, n, **kw)
                dg = state.gate - g
                out_b, out_n, flip_n = dg[..., G_BEARING_OUTLIER], dg[..., G_NORMAL_OUTLIER], dg[..., G_NORMAL_FLIPPED]
                if b is not None:
                    acc[H_NIS_B] = state.nis_bearing
                    acc[H_FUSED_B] = acc[H_FUSED_B] + 1 - out_b
                    acc[H_OUT_B] = acc[H_OUT_B] + out_b
                if n is not None:
                    acc[H_NIS_N] = state.nis_normal
                    acc[H_FUSED_N] = acc[H_FUSED_N] + 1 - out_n - flip_n
                    acc[H_OUT_N] = acc[H_OUT_N] + out_n
                    acc[H_FLIP_N] = acc[H_FLIP_N] + flip_n
        imu_prev = imu_k
        r = record[k]
        if r >= 0:
            out_R[r], out_xi[r], out_v[r] = state.R, state.xi, state.v
            out_P[r] = np.diagonal(state.P, axis1=-2, axis2=-1)
            if record_health:
                out_h[r][..., H_T_BEARING] = state.t_bearing
                out_h[r][..., H_T_NORMAL] = state.t_normal
                for col, val in acc.items():
                    out_h[r][..., col] = val
                if params.estimate_bias:
                    i = params.i_bias
                    sd_a = np.sqrt(np.maximum(np.diagonal(state.P, axis1=-2, axis2=-1)[..., i : i + 6], 0.0))
                    b_gT, var_gT = target_gyro_bias(state.b_gT, state.b_psi, state.P_bg, state.P, params)
                    sd_g = np.sqrt(
                        np.maximum(
                            np.concatenate([np.diagonal(state.P_bg, axis1=-2, axis2=-1)[..., 0:3], var_gT], axis=-1),
                            0.0,
                        )
                    )
                    # in the column order of layout.BIAS_*: estimates, standard deviations, w_exc
                    out_bias[r] = np.concatenate(
                        [state.b_gB, b_gT, state.b_aB, state.b_aT, sd_g, sd_a, state.w_exc.reshape(batch_shape + (9,))],
                        axis=-1,
                    )
            acc = since_row()
        if callback is not None:
            callback(k, state)
    return out_R, out_xi, out_v, out_P, out_h, out_bias, state


def _health(params: ObserverParams, t: Array, h: Array, bias: Array, batch_shape: tuple[int, ...]) -> dict[str, Array]:
    """History.health from the per-row health record (columns ``layout.H_*``) and bias record (``layout.BIAS_*``)."""
    tt = t.reshape((-1,) + (1,) * len(batch_shape))
    fused_b, fused_n = h[..., H_FUSED_B], h[..., H_FUSED_N]
    rejected = np.where(h[..., H_OUT_B] > 0, 1, np.where(h[..., H_OUT_N] > 0, 2, np.where(h[..., H_FLIP_N] > 0, 3, 0)))

    def since_fused(t_last: Array, fused: Array) -> Array:
        # time of the last *fused* sample: the processed time on rows that fused one, carried forward otherwise
        tf = np.where(fused > 0, t_last, np.nan)
        idx = np.where(np.isfinite(tf), np.arange(len(t)).reshape((-1,) + (1,) * len(batch_shape)), 0)
        idx = np.maximum.accumulate(idx, axis=0)
        carried = np.take_along_axis(tf, idx, axis=0)
        return tt - carried

    out = {
        "dt_bearing": since_fused(h[..., H_T_BEARING], fused_b),
        "dt_normal": since_fused(h[..., H_T_NORMAL], fused_n),
        "nis_bearing": h[..., H_NIS_B],
        "nis_normal": h[..., H_NIS_N],
        "fused_bearing": fused_b.astype(np.int64),
        "fused_normal": fused_n.astype(np.int64),
        "rejected": rejected.astype(np.int64),
    }
    if params.estimate_bias:
        names = [f"b_{g}_{a}" for g in ("gB", "gT", "aB", "aT") for a in "xyz"]  # BIAS_GB ... BIAS_AT
        out.update({nm: bias[..., i] for i, nm in enumerate(names)})
        out.update({f"sd_{nm}": bias[..., BIAS_SD + i] for i, nm in enumerate(names)})
        c = bias_excitation(bias[..., BIAS_W_EXC:BIAS_W_EXC_STOP].reshape(bias.shape[:-1] + (3, 3)), params)
        out.update({f"b_excitation_{nm}": c[..., j] for j, nm in enumerate(EXCITATION_NAMES)})
    return out
