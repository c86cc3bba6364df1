"""Streaming observers: IMU and vision samples in, estimates out, with exact fusion of late samples.

Time model (docs/streaming.md):

* The UAV and target IMU streams have their own clocks and rates.  The *fused horizon* is the latest time at
  which both are known (``min`` of their newest samples); the state is fused in time order up to it.  Between
  samples each stream is a first-order hold (linear interpolation), so the two streams are combined at the union
  of their sample times and at vision times.
* Every fused time point keeps a snapshot (state before and after the vision fused there).  A vision sample
  older than the horizon but within ``max_delay`` restores the snapshot just before it and replays the buffered
  IMU and vision samples: the result is the same, to the bit, as if it had arrived in time order.
* ``estimate_at(t)`` predicts from the horizon with the UAV IMU and the target IMU extrapolated (held at its
  last sample, or linearly, ``target_extrapolation``), without changing the state.
* If the target stream falls more than ``max_delay`` behind the UAV (radio loss), the horizon follows the UAV
  ``max_delay`` behind with the target IMU held, so memory stays bounded; target samples that then arrive
  behind the horizon are rejected as stale.  While held, the unknown target acceleration and rate enter the
  Riccati process noise (``held_accel_density`` [m/s^2/sqrt(Hz)], ``held_rate_density`` [rad/s/sqrt(Hz)] for the
  coupled yaw state), so ``P`` grows and the bearings pull the estimate back when the link resumes.
"""

from __future__ import annotations

import bisect
import dataclasses
import enum
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from ..errors import InputError
from .core import ImuSample, ObserverState, fuse_vision, initial_state, propagate
from .params import ObserverParams

Array = np.ndarray


class FusionStatus(enum.Enum):
    """What happened to a sample given to the observer."""

    FUSED = "fused"  #: fused at its own time (by replay if it was late)
    ACCEPTED = "accepted"  #: IMU sample stored and fused up to the new horizon
    QUEUED = "queued"  #: newer than the fused horizon: fused when both IMU streams have passed it
    EMPTY = "empty"  #: neither bearing nor normal given: nothing to do
    REJECTED_STALE = "stale"  #: older than ``max_delay`` behind the horizon
    REJECTED_FUTURE = "future"  #: newer than every IMU sample received
    REJECTED_OUT_OF_BUFFER = "out_of_buffer"  #: before the oldest buffered state (e.g. before the time origin)

    @property
    def rejected(self) -> bool:
        return self.name.startswith("REJECTED")


@dataclass(frozen=True)
class Estimate:
    """An estimate at time ``t``: ``R`` (B->T), ``xi``, ``v`` (body frame) and the Riccati matrix ``P``."""

    t: float
    R: Array
    xi: Array
    v: Array
    P: Array


@dataclass(frozen=True)
class ObserverStatus:
    """Health of a streaming observer (a snapshot; cheap to build)."""

    t_horizon: float
    t_latest_uav: float
    t_latest_target: float
    time_since_bearing: float
    time_since_normal: float
    n_fused_bearing: int
    n_fused_normal: int
    rejected: Mapping[str, int]
    buffer_snapshots: int
    buffer_imu_uav: int
    buffer_imu_target: int
    buffer_vision: int
    buffer_span: float
    target_imu_held: bool
    valid: bool
    #: excitation margins (``excitation_window`` given, else None) over the window ending ``max_delay`` behind
    #: the horizon, where every sample is final; see relnav.excitation
    excitation: Any = None


def _time(t: Any, name: str = "t") -> float:
    try:
        x = float(t)
    except (TypeError, ValueError):
        raise InputError(f"time must be a number, got {t!r}", where=name) from None
    if not math.isfinite(x):
        raise InputError(f"time must be finite, got {x}", where=name)
    return x


def _vec(x: Any, name: str) -> Array:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"expected 3 numbers, got {x!r}", where=name) from None
    if a.shape != (3,):
        raise InputError(f"expected shape (3,), got {a.shape}", where=name)
    if not np.all(np.isfinite(a)):
        raise InputError(f"non-finite value {a.tolist()}", where=name)
    return a


#: IMU readings beyond these are not physical for a UAV or a platform (a sensor fault or a unit error)
MAX_RATE = 1e3  # rad/s
MAX_SPECIFIC_FORCE = 1e4  # m/s^2


def imu_vec(x: Any, name: str, bound: float) -> Array:
    """An IMU reading: finite, shape (3,), each component within +-bound (else InputError)."""
    a = _vec(x, name)
    if np.abs(a).max() > bound:
        raise InputError(f"value {a.tolist()} beyond the plausible +-{bound:g}", where=name)
    return a


def unit_vector(x: Any, name: str) -> Array:
    """Validate a direction: finite, shape (3,), length within 10% of 1 (then normalised), else InputError."""
    a = _vec(x, name)
    n = float(np.linalg.norm(a))
    if n == 0.0:
        raise InputError("zero-length direction", where=name)
    if abs(n - 1.0) > 0.1:
        raise InputError(f"direction has length {n:.3g}, not within 10% of 1", where=name)
    return a / n


@dataclass
class _Stream:
    """Samples of one IMU, time ordered."""

    t: list[float] = field(default_factory=list)
    omega: list[Array] = field(default_factory=list)
    acc: list[Array] = field(default_factory=list)

    def at(self, t: float) -> tuple[Array, Array]:
        """First-order hold; exact at sample times; held beyond the last sample (extrapolation)."""
        i = bisect.bisect_left(self.t, t)
        if i < len(self.t) and self.t[i] == t:
            return self.omega[i], self.acc[i]
        if i == 0:
            return self.omega[0], self.acc[0]
        if i == len(self.t):
            return self.omega[-1], self.acc[-1]
        t0, t1 = self.t[i - 1], self.t[i]
        u = (t - t0) / (t1 - t0)
        return (self.omega[i - 1] + u * (self.omega[i] - self.omega[i - 1]),
                self.acc[i - 1] + u * (self.acc[i] - self.acc[i - 1]))

    def extrapolate_linear(self, t: float) -> tuple[Array, Array]:
        if len(self.t) < 2 or t <= self.t[-1]:
            return self.at(t)
        t0, t1 = self.t[-2], self.t[-1]
        u = (t - t1) / (t1 - t0)
        return (self.omega[-1] + u * (self.omega[-1] - self.omega[-2]),
                self.acc[-1] + u * (self.acc[-1] - self.acc[-2]))

    def drop_before(self, t: float) -> None:
        """Drop samples older than the last one at or before ``t`` (kept for interpolation)."""
        i = bisect.bisect_right(self.t, t) - 1
        if i > 0:
            del self.t[:i], self.omega[:i], self.acc[:i]


@dataclass(frozen=True)
class _Snapshot:
    t: float
    pre: ObserverState  # propagated to t, before the vision at t
    post: ObserverState  # after the vision at t
    imu: ImuSample
    n_pre: tuple[int, int]  # fused (bearing, normal) counts before the vision at t
    n_post: tuple[int, int]


def _snap_time(s: _Snapshot) -> float:
    return s.t


class StreamingObserver:
    """Common streaming layer of :class:`CascadeObserver` and :class:`CoupledObserver`."""

    _coupled = False

    def __init__(self, R0: Any = None, xi0: Any = None, v0: Any = None, *, max_delay: float = 0.5,
                 valid_timeout: float = 2.0, target_extrapolation: str = "hold",
                 excitation_window: float | None = None, held_accel_density: float = 2.0,
                 held_rate_density: float = 0.5, **gain_overrides: Any) -> None:
        base = ObserverParams.coupled_default if self._coupled else ObserverParams.cascade
        self.params: ObserverParams = base(**gain_overrides)
        # while the target IMU is held (link lost) its unknown acceleration and rate enter as process noise
        self._params_held = dataclasses.replace(
            self.params, gamma_rule=False, s_v=self.params.s_v + held_accel_density ** 2,
            s_xi=self.params.s_xi + 0.01, s_theta=self.params.s_theta + held_rate_density ** 2)
        self._R0 = None if R0 is None else self._rotation(R0)
        self._xi0 = None if xi0 is None else _vec(xi0, "xi0")
        self._v0 = None if v0 is None else _vec(v0, "v0")
        self.max_delay = _time(max_delay, "max_delay")
        self.valid_timeout = _time(valid_timeout, "valid_timeout")
        if self.max_delay < 0 or self.valid_timeout <= 0:
            raise InputError("max_delay must be >= 0 and valid_timeout > 0", where="max_delay")
        if target_extrapolation not in ("hold", "linear"):
            raise InputError("target_extrapolation must be 'hold' or 'linear'", where="target_extrapolation")
        self.target_extrapolation = target_extrapolation
        self._uav = _Stream()
        self._tgt = _Stream()
        self._snaps: list[_Snapshot] = []
        self._vis_t: list[float] = []
        self._vis: dict[float, list[Array | None]] = {}
        self._rejected: dict[str, int] = {s.value: 0 for s in FusionStatus if s.rejected}
        self._target_held = False
        #: called with each snapshot leaving the buffer (its estimate can no longer change); used by replay()
        self.on_final: Callable[[float, ObserverState], None] | None = None
        self._monitor = None
        if excitation_window is not None:
            from ..excitation import ExcitationMonitor

            self._monitor = ExcitationMonitor(window=_time(excitation_window, "excitation_window"))
        self._monitor_t = -math.inf

    # ------------------------------------------------------------------------------------ validation
    @staticmethod
    def _rotation(R: Any) -> Array:
        try:
            M = np.asarray(R, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"expected a 3x3 rotation matrix, got {R!r}", where="R0") from None
        if M.shape != (3, 3) or not np.all(np.isfinite(M)):
            raise InputError("expected a finite 3x3 rotation matrix", where="R0")
        if np.abs(M.T @ M - np.eye(3)).max() > 1e-6 or np.linalg.det(M) <= 0:
            raise InputError("R0 is not a rotation matrix (R^T R != I or det <= 0)", where="R0")
        return M

    def _check_imu(self, stream: _Stream, t: float, names: tuple[str, str], omega: Any, a: Any,
                   label: str) -> tuple[Array, Array]:
        w = imu_vec(omega, names[0], MAX_RATE)
        f = imu_vec(a, names[1], MAX_SPECIFIC_FORCE)
        if stream.t:
            last = stream.t[-1]
            if t <= last:
                raise InputError(f"{label} IMU time {t!r} is not after the previous sample {last!r}", where="t")
            if t - last > self.params.max_imu_gap:
                raise InputError(f"{label} IMU gap of {t - last:.3g} s exceeds max_imu_gap="
                                 f"{self.params.max_imu_gap:g} s", where="t")
        return w, f

    # ---------------------------------------------------------------------------------- public input
    def add_imu(self, t: float, omega_B: Any, a_B: Any, omega_T: Any, a_T: Any) -> FusionStatus:
        """Both IMUs sampled at ``t`` (strictly increasing).  The first call only sets the time origin."""
        t = _time(t)
        wB, fB = self._check_imu(self._uav, t, ("omega_B", "a_B"), omega_B, a_B, "UAV")
        wT, fT = self._check_imu(self._tgt, t, ("omega_T", "a_T"), omega_T, a_T, "target")
        self._append(self._uav, t, wB, fB)
        self._append(self._tgt, t, wT, fT)
        self._advance()
        return FusionStatus.ACCEPTED

    def add_imu_uav(self, t: float, omega_B: Any, a_B: Any) -> FusionStatus:
        """A UAV IMU sample on its own clock (strictly increasing times)."""
        t = _time(t)
        w, f = self._check_imu(self._uav, t, ("omega_B", "a_B"), omega_B, a_B, "UAV")
        self._append(self._uav, t, w, f)
        self._advance()
        return FusionStatus.ACCEPTED

    def add_imu_target(self, t: float, omega_T: Any, a_T: Any) -> FusionStatus:
        """A target IMU sample (strictly increasing times), possibly late by up to ``max_delay``."""
        t = _time(t)
        if self._target_held and self._snaps:
            # the link was lost and the horizon went on with the target IMU held: samples behind it are stale;
            # a newer one resumes the stream from a held sample at the horizon (no gap check across the loss)
            w, f = imu_vec(omega_T, "omega_T", MAX_RATE), imu_vec(a_T, "a_T", MAX_SPECIFIC_FORCE)
            horizon = self._snaps[-1].t
            if t <= horizon:
                return self._reject(FusionStatus.REJECTED_STALE)
            if horizon > self._tgt.t[-1]:
                held_w, held_f = self._tgt.at(horizon)
                self._append(self._tgt, horizon, held_w, held_f)
        else:
            w, f = self._check_imu(self._tgt, t, ("omega_T", "a_T"), omega_T, a_T, "target")
        self._append(self._tgt, t, w, f)
        self._target_held = False
        self._advance()
        return FusionStatus.ACCEPTED

    def add_vision(self, t: float, bearing: Any = None, normal: Any = None) -> FusionStatus:
        """A vision sample captured at ``t``: bearing ``y = xi/|xi|`` and/or normal ``eta = R^T e3`` (body frame).

        Fused at its own time when it is within ``max_delay`` of the fused horizon (replaying later samples),
        queued if newer than the horizon, rejected (state untouched, counted in :attr:`status`) when stale,
        from the future, or before the buffer.
        """
        t = _time(t)
        y = None if bearing is None else unit_vector(bearing, "bearing")
        eta = None if normal is None else unit_vector(normal, "normal")
        if y is None and eta is None:
            return FusionStatus.EMPTY
        latest = max(self._uav.t[-1] if self._uav.t else -math.inf, self._tgt.t[-1] if self._tgt.t else -math.inf)
        if t > latest:
            return self._reject(FusionStatus.REJECTED_FUTURE)
        if self._snaps:
            horizon = self._snaps[-1].t
            if t < horizon - self.max_delay:
                return self._reject(FusionStatus.REJECTED_STALE)
            if t < self._snaps[0].t:
                return self._reject(FusionStatus.REJECTED_OUT_OF_BUFFER)
        ev = self._vis.get(t)
        if ev is None:
            bisect.insort(self._vis_t, t)
            self._vis[t] = [y, eta]
        else:  # a second part of the same sample: merge (the newer value wins)
            ev[0] = y if y is not None else ev[0]
            ev[1] = eta if eta is not None else ev[1]
        if not self._snaps or t > self._snaps[-1].t:
            self._advance()
            return FusionStatus.FUSED if self._snaps and t <= self._snaps[-1].t else FusionStatus.QUEUED
        # late: restart from the last snapshot before t (or from the state before the vision at t)
        i = bisect.bisect_right(self._snaps, t, key=_snap_time) - 1
        snap = self._snaps[i]
        if snap.t == t:  # re-fuse everything at t from the state before it
            del self._snaps[i:]
            self._process(t, snap.pre, snap.imu, snap.n_pre)
        else:
            del self._snaps[i + 1:]
        self._advance()
        return FusionStatus.FUSED

    # -------------------------------------------------------------------------------- fusion engine
    @staticmethod
    def _append(stream: _Stream, t: float, w: Array, f: Array) -> None:
        stream.t.append(t)
        stream.omega.append(w)
        stream.acc.append(f)

    def _reject(self, status: FusionStatus) -> FusionStatus:
        self._rejected[status.value] += 1
        return status

    def _imu_at(self, t: float) -> ImuSample:
        wB, fB = self._uav.at(t)
        wT, fT = self._tgt.at(t)
        return ImuSample(wB, fB, wT, fT)

    def _process(self, t: float, pre: ObserverState, imu: ImuSample, n_pre: tuple[int, int]) -> None:
        post, n_post = pre, n_pre
        ev = self._vis.get(t)
        if ev is not None:
            post = fuse_vision(pre, self.params, ev[0], ev[1])
            n_post = (n_pre[0] + (ev[0] is not None), n_pre[1] + (ev[1] is not None))
        self._snaps.append(_Snapshot(t, pre, post, imu, n_pre, n_post))

    def _horizon(self) -> float:
        tu, tt = self._uav.t[-1], self._tgt.t[-1]
        if tt < tu - self.max_delay:  # target link lost: follow the UAV, target IMU held
            self._target_held = True
            return tu - self.max_delay
        return min(tu, tt)

    def _advance(self) -> None:
        if not self._uav.t or not self._tgt.t:
            # one stream has not started yet: keep only the last max_delay of the other one and of vision
            for st in (self._uav, self._tgt):
                if st.t:
                    st.drop_before(st.t[-1] - self.max_delay)
            if self._vis_t:
                newest = max(self._uav.t[-1] if self._uav.t else -math.inf,
                             self._tgt.t[-1] if self._tgt.t else -math.inf)
                k = bisect.bisect_left(self._vis_t, newest - self.max_delay)
                for t in self._vis_t[:k]:
                    del self._vis[t]
                del self._vis_t[:k]
            return
        if not self._snaps:
            t0 = max(self._uav.t[0], self._tgt.t[0])
            if t0 > min(self._uav.t[-1], self._tgt.t[-1]):
                return
            state = initial_state(self.params, t0, self._R0, self._xi0, self._v0)
            self._process(t0, state, self._imu_at(t0), (0, 0))
        horizon = self._horizon()
        last = self._snaps[-1]
        if horizon <= last.t:
            return
        times: set[float] = set()
        for stream in (self._uav, self._tgt):
            i = bisect.bisect_right(stream.t, last.t)
            j = bisect.bisect_right(stream.t, horizon)
            times.update(stream.t[i:j])
        i = bisect.bisect_right(self._vis_t, last.t)
        j = bisect.bisect_right(self._vis_t, horizon)
        times.update(self._vis_t[i:j])
        if self._target_held:
            times.add(horizon)
        for t in sorted(times):
            prev = self._snaps[-1]
            imu = self._imu_at(t)
            # beyond the last target sample (link lost, target IMU held) the target's motion is unknown:
            # propagate with the inflated process noise of params_held so that P says so
            prm = self.params if t <= self._tgt.t[-1] else self._params_held
            pre = propagate(prev.post, prm, t, prev.imu, imu)
            self._process(t, pre, imu, prev.n_post)
        self._check_finite()
        self._prune()

    def _check_finite(self) -> None:
        s = self._snaps[-1].post
        # one sum per array: NaN or inf anywhere makes it non-finite (cheaper than isfinite().all() on the hot path)
        if not math.isfinite(float(s.R.sum()) + float(s.xi.sum()) + float(s.v.sum()) + float(s.P.sum())):
            raise FloatingPointError(f"observer state became non-finite at t={s.t}")

    def _prune(self) -> None:
        cut = self._snaps[-1].t - self.max_delay
        i = bisect.bisect_right(self._snaps, cut, key=_snap_time) - 1
        if i > 0:
            for snap in self._snaps[:i]:
                self._finalise(snap)
            del self._snaps[:i]
        t_base = self._snaps[0].t
        self._uav.drop_before(t_base)
        self._tgt.drop_before(t_base)
        k = bisect.bisect_left(self._vis_t, t_base)
        if k > 0:
            for t in self._vis_t[:k]:
                del self._vis[t]
            del self._vis_t[:k]

    def _finalise(self, snap: _Snapshot) -> None:
        """A snapshot leaves the buffer: its estimate is final (no late sample can reach it any more)."""
        if self.on_final is not None:
            self.on_final(snap.t, snap.post)
        if self._monitor is not None and snap.t > self._monitor_t:
            ev = self._vis.get(snap.t)
            self._monitor.update(snap.t, snap.imu.omega_B, snap.imu.omega_T, snap.imu.a_T,
                                 None if ev is None else ev[0], snap.post.R)
            self._monitor_t = snap.t

    def flush(self) -> None:
        """Finalise every buffered snapshot (end of a log: nothing later can arrive)."""
        for snap in self._snaps:
            self._finalise(snap)

    # ---------------------------------------------------------------------------------- estimates
    def _state(self) -> ObserverState:
        if not self._snaps:
            raise InputError("no estimate yet: add IMU samples of both vehicles first", where="t")
        return self._snaps[-1].post

    @property
    def state(self) -> ObserverState:
        """Frozen state at the fused horizon."""
        return self._state()

    @property
    def t(self) -> float:
        return self._state().t

    @property
    def R(self) -> Array:
        """Relative attitude estimate ``R_hat`` (body -> target), 3x3."""
        return self._state().R.copy()

    @property
    def xi(self) -> Array:
        """Relative position estimate (target centre -> UAV), body frame [m]."""
        return self._state().xi.copy()

    @property
    def v(self) -> Array:
        """Relative velocity estimate, body frame [m/s]."""
        return self._state().v.copy()

    @property
    def P(self) -> Array:
        """Riccati matrix (6x6, or 7x7 for the coupled observer)."""
        return self._state().P.copy()

    def estimate_at(self, t: float) -> Estimate:
        """Predict the estimate to ``t >= horizon`` with the UAV IMU and the extrapolated target IMU."""
        t = _time(t)
        snap = self._snaps[-1] if self._snaps else None
        if snap is None:
            raise InputError("no estimate yet", where="t")
        if t < snap.t:
            raise InputError(f"t={t} is before the fused horizon {snap.t}", where="t")
        state, imu_prev = snap.post, snap.imu
        knots = [x for x in self._uav.t if snap.t < x < t] + [t]
        for tk in knots:
            wB, fB = self._uav.at(tk)
            if self.target_extrapolation == "linear":
                wT, fT = self._tgt.extrapolate_linear(tk)
            else:
                wT, fT = self._tgt.at(tk)
            imu = ImuSample(wB, fB, wT, fT)
            prm = self.params if tk <= self._tgt.t[-1] else self._params_held
            state = propagate(state, prm, tk, imu_prev, imu)
            imu_prev = imu
        return Estimate(t=t, R=state.R, xi=state.xi, v=state.v, P=state.P)

    @staticmethod
    def _gate_counts(snap: _Snapshot | None) -> dict[str, int]:
        g = snap.post.gate if snap is not None else np.zeros(5, dtype=np.int64)
        return {"bearing_outlier": int(g[0]), "normal_outlier": int(g[1]), "normal_flipped": int(g[2])}

    @property
    def status(self) -> ObserverStatus:
        snap = self._snaps[-1] if self._snaps else None
        now = max(self._uav.t[-1] if self._uav.t else -math.inf, self._tgt.t[-1] if self._tgt.t else -math.inf)
        tb = snap.post.t_bearing if snap else math.nan
        tn = snap.post.t_normal if snap else math.nan
        since_b = now - tb if snap and not math.isnan(tb) else math.inf
        since_n = now - tn if snap and not math.isnan(tn) else math.inf
        return ObserverStatus(
            t_horizon=snap.t if snap else math.nan,
            t_latest_uav=self._uav.t[-1] if self._uav.t else math.nan,
            t_latest_target=self._tgt.t[-1] if self._tgt.t else math.nan,
            time_since_bearing=since_b,
            time_since_normal=since_n,
            # samples consumed minus those the outlier gate rejected
            n_fused_bearing=int(snap.n_post[0] - snap.post.gate[0]) if snap else 0,
            n_fused_normal=int(snap.n_post[1] - snap.post.gate[1] - snap.post.gate[2]) if snap else 0,
            rejected={**self._rejected, **self._gate_counts(snap)},
            buffer_snapshots=len(self._snaps),
            buffer_imu_uav=len(self._uav.t),
            buffer_imu_target=len(self._tgt.t),
            buffer_vision=len(self._vis_t),
            buffer_span=(snap.t - self._snaps[0].t) if snap else 0.0,
            target_imu_held=self._target_held,
            valid=bool(snap is not None and snap.post.R_init and snap.post.xi_init and since_b <= self.valid_timeout),
            excitation=None if self._monitor is None else self._monitor.margins,
        )


class CascadeObserver(StreamingObserver):
    """The cascade observer of §4 (Theorem 1): complementary filter on SO(3) driven by the normal, cascaded into
    a Riccati observer of ``(xi, v)`` driven by the bearing.  Gains default to §5; override by keyword
    (see :class:`~relnav.observers.params.ObserverParams`)."""

    _coupled = False


class CoupledObserver(StreamingObserver):
    """The coupled observer of §4.4: the 7-state Riccati observer on ``(xi, v, theta)`` that recovers the yaw
    about the platform normal from the target's acceleration (Assumption 1, Lemma 3).  Gains default to §5."""

    _coupled = True
