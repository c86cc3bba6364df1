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
* Memory and the cost of a call are bounded: at most ``max_snapshots`` snapshots (the oldest are finalised early,
  counted in ``status.n_trimmed``), so a replay is at most that many steps; at most ``max_vision_buffer`` held
  vision samples (a new time beyond is ``REJECTED_BUFFER_FULL``); the start-from-rest samples at most
  ``rest.REST_MAX_SAMPLES``.
* After a gap longer than ``max_imu_gap`` (``gap_policy="recover"``) the estimate stays readable: until the other
  stream passes the restart time, reads give the last estimate at the restart time with ``P`` re-opened
  (``status.restart_pending``, ``valid`` False).
"""

from __future__ import annotations

import bisect
import dataclasses
import enum
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, NamedTuple

import numpy as np

from ..errors import InputError
from ..excitation import YAW_INFO_MIN
from . import kernel
from .core import ObserverState, bias_excitation, initial_state, tilt_variance
from .layout import (
    G_BEARING_OUTLIER,
    G_NORMAL_FLIPPED,
    G_NORMAL_OUTLIER,
    N_EXT,
    N_GATE,
    STATE_DTYPE,
    X_BEARING_COV,
    X_BEARING_COV_STOP,
    X_NORMAL_VAR,
    X_RANGE_SIGMA,
    pack_params,
    pack_states,
    unpack_states,
)
from .params import ObserverParams
from .validation import (
    MAX_POSITION,
    MAX_RATE,
    MAX_SPECIFIC_FORCE,
    MAX_SPEED,
    imu_vec,
    real,
    real_array,
    unit_vector,
    vec3,
)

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
    #: a new vision time while ``max_vision_buffer`` samples are already held (state untouched)
    REJECTED_BUFFER_FULL = "buffer_full"
    #: fusing it made the state non-finite: dropped when the IMU samples reached it (the state is as without it)
    REJECTED_NON_FINITE = "non_finite"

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
    #: vision samples that arrived before both IMU streams had reached their time (held, then fused)
    n_vision_waited: int = 0
    #: which parts of the state the recent data make observable (see :class:`Observability`)
    observable: "Observability | None" = None
    #: one-sigma uncertainties behind ``valid``: position (largest axis of P_xi) [m] and tilt [deg]; with the
    #: paper's gains P is a Riccati matrix, not a calibrated covariance (docs/reliability.md)
    sigma_position: float = math.nan
    sigma_tilt_deg: float = math.nan
    #: restarts after an IMU gap longer than max_imu_gap (gap_policy="recover"), and the time of the last one
    recoveries: int = 0
    t_last_recovery: float = math.nan
    #: a recovery waits for the other IMU stream to pass the restart time: the estimate read meanwhile is the
    #: last one with P re-opened (``valid`` is False)
    restart_pending: bool = False
    #: samples held for the start-from-rest detection (``estimate_bias``; 0 once it is decided), at most
    #: ``observers.rest.REST_MAX_SAMPLES``
    buffer_rest: int = 0
    #: snapshots finalised before ``max_delay`` had passed because the buffer held ``max_snapshots`` (a late
    #: sample older than the buffer is then REJECTED_OUT_OF_BUFFER)
    n_trimmed: int = 0


@dataclass(frozen=True)
class Observability:
    """Observability of the parts of the state over the recent data (``None``: not known, e.g. without an
    excitation monitor).  ``tilt``: normals fused within ``valid_timeout``; ``range``: the bearing's direction
    moved enough (eq. PE pv over ``excitation_window``); ``yaw``: the coupled observer's yaw about the platform
    normal is excited (Assumption 1, or the windowed yaw Gramian above ``yaw_info_min``; with ``estimate_bias``
    the Gramian with the platform accelerometer's bias as a nuisance, ``ExcitationStatus.yaw_info_ab``).  A part can be
    unobservable while its estimate is still good (a vertical final descent keeps its range estimate for a
    while): ``valid`` is about the uncertainty, this is about the information coming in.  ``gyro_bias``
    (``estimate_bias`` only): the excitation weights ``(c_yaw, c_tilt_null, c_yaw_null)`` in [0, 1] with which the
    gyro-bias combinations that only motion reveals are being adapted (:func:`.core.bias_excitation`;
    docs/biases.md): 0 = not observable now, left at its estimate.  ``range_scale``: PE pv holds *and* the bearings
    are not those of a straight pass at constant velocity (``pe_pv_v / pe_pv >= RANGE_V_RATIO_MIN``,
    :class:`ExcitationStatus`): PE pv alone also holds on such a pass, where an error along it gives the same
    bearings and the window carries no range information (docs/excitation.md)."""

    tilt: bool
    range: bool | None
    yaw: bool | None
    gyro_bias: tuple[float, float, float] | None = None
    range_scale: bool | None = None


def _time(t: Any, name: str = "t") -> float:
    return real(t, name)


def _vec(x: Any, name: str) -> Array:
    return np.array(vec3(x, name))


def _bounded(x: Any, name: str, bound: float) -> Array:
    """An initial value: three finite numbers within +-bound (far beyond them the step maths overflow)."""
    v = _vec(x, name)
    if np.abs(v).max() > bound:
        raise InputError(f"must be within +-{bound:g} per axis, got {v.tolist()}", where=name)
    return v


def _count(x: Any, name: str) -> int:
    """A buffer bound: an integer >= 16 (a smaller buffer could not hold one replay)."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)) or not 16 <= x <= 2**31:
        raise InputError(f"must be an integer in [16, 2**31], got {x!r}"[:120], where=name)
    return int(x)


#: floors of the default bounds of the replay buffer (snapshots: two state records each, ~5 kB) and of the held
#: vision samples.  The defaults grow with ``max_delay`` so that no well-formed stream reaches them: the snapshots
#: of SNAPSHOT_RATE fused time points per second of ``max_delay`` (1 kHz on each of two IMU clocks, twice over),
#: the frames of a VISION_RATE camera over ``max_delay + max_vision_wait`` (twice over).  With the default
#: max_delay = 0.5 s: 4,096 snapshots (21 MB, a replay of tens of ms) and 256 frames.
MAX_SNAPSHOTS = 4096
MAX_VISION_BUFFER = 256
SNAPSHOT_RATE = 4000.0
VISION_RATE = 200.0
#: ceilings of the derived defaults, whatever max_delay says (about 330 MB of snapshots)
MAX_SNAPSHOTS_DERIVED = 65536
MAX_VISION_BUFFER_DERIVED = 16384


@dataclass
class _Stream:
    """Samples of one IMU, time ordered: times and (omega, a) as six plain floats (cheap to append and hold)."""

    t: list[float] = field(default_factory=list)
    x: list[tuple[float, ...]] = field(default_factory=list)

    def at(self, t: float) -> tuple[float, ...]:
        """First-order hold; exact at sample times; held beyond the last sample (extrapolation)."""
        ts = self.t
        if t >= ts[-1]:
            return self.x[-1]
        i = bisect.bisect_left(ts, t)
        if ts[i] == t:
            return self.x[i]
        if i == 0:
            return self.x[0]
        t0, t1 = ts[i - 1], ts[i]
        u = (t - t0) / (t1 - t0)
        a, b = self.x[i - 1], self.x[i]
        return tuple(p + u * (q - p) for p, q in zip(a, b))

    def extrapolate_linear(self, t: float) -> tuple[float, ...]:
        if len(self.t) < 2 or t <= self.t[-1]:
            return self.at(t)
        t0, t1 = self.t[-2], self.t[-1]
        u = (t - t1) / (t1 - t0)
        a, b = self.x[-2], self.x[-1]
        return tuple(q + u * (q - p) for p, q in zip(a, b))

    def drop_before(self, t: float) -> None:
        """Drop samples older than the last one at or before ``t`` (kept for interpolation)."""
        i = bisect.bisect_right(self.t, t) - 1
        if i > 0:
            del self.t[:i], self.x[:i]


class _Snapshot(NamedTuple):
    t: float
    pre: Array  # (1,) state record propagated to t, before the vision at t
    post: Array  # (1,) state record after the vision at t
    imu: Array  # (4, 3): omega_B, a_B, omega_T, a_T at t
    n_pre: tuple[int, int]  # fused (bearing, normal) counts before the vision at t
    n_post: tuple[int, int]


def _snap_time(s: _Snapshot) -> float:
    return s.t


_NO_DIR = np.zeros(3)
_NO_EXT = np.full(N_EXT, np.nan)


#: defaults of the ``valid`` rule (also used for the ``valid`` column of relnav estimate): a bearing within this
#: many seconds, and the position sigma (sqrt of the largest diagonal entry of P_xi) under this many metres
VALID_TIMEOUT = 2.0
VALID_POSITION_SIGMA = 1.0


class StreamingObserver:
    """Common streaming layer of :class:`CascadeObserver` and :class:`CoupledObserver`.

    The state lives in numpy records (:data:`.layout.STATE_DTYPE`) that the compiled kernel (:mod:`.kernel`)
    updates in place: per call, Python only validates the sample and does the time bookkeeping.
    """

    _coupled = False

    def __init__(
        self,
        R0: Any = None,
        xi0: Any = None,
        v0: Any = None,
        *,
        max_delay: float = 0.5,
        valid_timeout: float = VALID_TIMEOUT,
        target_extrapolation: str = "hold",
        excitation_window: float | None = None,
        held_accel_density: float = 2.0,
        held_rate_density: float = 0.5,
        max_predict: float = 1.0,
        gap_policy: str = "recover",
        valid_position_sigma: float = VALID_POSITION_SIGMA,
        valid_tilt_sigma_deg: float = 10.0,
        yaw_info_min: float = YAW_INFO_MIN,
        excitation_refresh: float = 0.25,
        max_vision_wait: float = 0.1,
        rest_start: bool = True,
        max_snapshots: int | None = None,
        max_vision_buffer: int | None = None,
        **gain_overrides: Any,
    ) -> None:
        base = ObserverParams.coupled_default if self._coupled else ObserverParams.cascade
        self.params: ObserverParams = base(**gain_overrides)
        from .offline import check_compiled

        check_compiled(self.params)
        held_a = real(held_accel_density, "held_accel_density")
        held_r = real(held_rate_density, "held_rate_density")
        if held_a < 0 or held_r < 0:
            raise InputError("must be >= 0", where="held_accel_density")
        # while the target IMU is held (link lost) its unknown acceleration and rate enter as process noise
        self._params_held = dataclasses.replace(
            self.params,
            gamma_rule=False,
            s_v=self.params.s_v + held_a**2,
            s_xi=self.params.s_xi + 0.01,
            s_theta=self.params.s_theta + held_r**2,
        )
        self._prm = pack_params(self.params)
        self._prm_held = pack_params(self._params_held)
        self._work = kernel.new_work()
        self._R0 = None if R0 is None else self._rotation(R0)
        self._xi0 = None if xi0 is None else _bounded(xi0, "xi0", MAX_POSITION)
        self._v0 = None if v0 is None else _bounded(v0, "v0", MAX_SPEED)
        self._n_trimmed = 0
        self.max_delay = _time(max_delay, "max_delay")
        self.valid_timeout = _time(valid_timeout, "valid_timeout")
        self.max_predict = _time(max_predict, "max_predict")
        if self.max_delay < 0 or self.valid_timeout <= 0 or self.max_predict < 0:
            raise InputError("max_delay and max_predict must be >= 0, valid_timeout > 0", where="max_delay")
        if gap_policy not in ("recover", "error"):
            raise InputError("gap_policy must be 'recover' or 'error'", where="gap_policy")
        self.gap_policy = gap_policy
        self.valid_position_sigma = _time(valid_position_sigma, "valid_position_sigma")
        self.valid_tilt_sigma = math.radians(_time(valid_tilt_sigma_deg, "valid_tilt_sigma_deg"))
        self.yaw_info_min = _time(yaw_info_min, "yaw_info_min")
        self._recoveries = 0
        self._t_recovery = math.nan
        self._restart: Array | None = None  # state record to restart from after a gap (recovery)
        self._head_cache: _Snapshot | None = None  # the restart state as a snapshot, for reads (_head)
        self._restart_n: tuple[int, int] = (0, 0)  # fused (bearing, normal) counts at the restart
        if target_extrapolation not in ("hold", "linear"):
            raise InputError("target_extrapolation must be 'hold' or 'linear'", where="target_extrapolation")
        self.target_extrapolation = target_extrapolation
        self._uav = _Stream()
        self._tgt = _Stream()
        self._snaps: list[_Snapshot] = []
        self._pool: list[Array] = []  # state records of pruned snapshots, reused (allocation is the hot cost)
        self._t_base = math.nan  # time of the oldest snapshot at the last pruning
        self._vis_t: list[float] = []
        self._vis: dict[float, list[tuple[float, float, float] | None]] = {}
        self._rejected: dict[str, int] = {s.value: 0 for s in FusionStatus if s.rejected}
        self._n_waited = 0  # vision samples that arrived before both IMU streams had passed them
        self._target_held = False
        #: called with (t, state record) for each snapshot leaving the buffer (its estimate can no longer change)
        self.on_final: Callable[[float, Array], None] | None = None
        self._monitor = None
        if excitation_window is not None:
            from ..excitation import ExcitationMonitor

            self._monitor = ExcitationMonitor(window=_time(excitation_window, "excitation_window"))
        self._monitor_t = -math.inf
        self.excitation_refresh = _time(excitation_refresh, "excitation_refresh")
        self.max_vision_wait = _time(max_vision_wait, "max_vision_wait")
        # start from rest (estimate_bias): the fused IMU samples are kept until the initial still interval ends
        from .rest import RestAccumulator

        self._rest_acc: RestAccumulator | None = RestAccumulator() if rest_start and self.params.estimate_bias else None
        self._rest_next = -math.inf
        self.rest: Any = None  #: the observers.rest.RestStart applied (None: none yet / not applicable)
        if self.max_vision_wait < 0:
            raise InputError("must be >= 0", where="max_vision_wait")
        # None: derived from max_delay (see MAX_SNAPSHOTS); an explicit bound is taken as given
        self.max_snapshots = (
            min(MAX_SNAPSHOTS_DERIVED, max(MAX_SNAPSHOTS, math.ceil(SNAPSHOT_RATE * self.max_delay)))
            if max_snapshots is None
            else _count(max_snapshots, "max_snapshots")
        )
        self.max_vision_buffer = (
            min(
                MAX_VISION_BUFFER_DERIVED,
                max(MAX_VISION_BUFFER, math.ceil(2 * VISION_RATE * (self.max_delay + self.max_vision_wait))),
            )
            if max_vision_buffer is None
            else _count(max_vision_buffer, "max_vision_buffer")
        )
        self._exc_cache: Any = None
        self._exc_cache_t = -math.inf

    # ------------------------------------------------------------------------------------ validation
    @staticmethod
    def _rotation(R: Any) -> Array:
        try:
            M = real_array(R, "R0")
        except InputError as e:
            raise InputError(f"expected a 3x3 rotation matrix of real numbers ({e})"[:160], where="R0") from None
        if M.shape != (3, 3) or not np.all(np.isfinite(M)):
            raise InputError("expected a finite 3x3 rotation matrix", where="R0")
        if np.abs(M.T @ M - np.eye(3)).max() > 1e-6 or np.linalg.det(M) <= 0:
            raise InputError("R0 is not a rotation matrix (R^T R != I or det <= 0)", where="R0")
        return M

    def _check_imu(
        self, stream: _Stream, t: float, names: tuple[str, str], omega: Any, a: Any, label: str
    ) -> tuple[tuple[float, ...], bool]:
        """Validated sample values and whether it comes after a gap to recover from (nothing is changed here)."""
        w = imu_vec(omega, names[0], MAX_RATE)
        f = imu_vec(a, names[1], MAX_SPECIFIC_FORCE)
        gap = False
        if stream.t:
            last = stream.t[-1]
            if t <= last:
                raise InputError(f"{label} IMU time {t!r} is not after the previous sample {last!r}", where="t")
            if t - last > self.params.max_imu_gap:
                if self.gap_policy == "error" or (not self._snaps and self._restart is None):
                    raise InputError(
                        f"{label} IMU gap of {t - last:.3g} s exceeds max_imu_gap={self.params.max_imu_gap:g} s",
                        where="t",
                    )
                gap = True
        return w + f, gap

    def _recover(self, stream: _Stream, t: float) -> None:
        """An IMU stream resumes after a gap too long to integrate: restart the fused state from the last estimate
        with ``P`` re-opened by ``P0`` (and the tilt variance by 0.25 rad^2), the stream from ``t`` on; buffered
        snapshots and vision before the restart are finalised or dropped.  Counted in :attr:`status`.

        Until the other stream passes ``t`` (the fused state restarts there) the estimate read is that restart
        state, at time ``t``: the last estimate held across the gap (nothing can be integrated over it) with the
        re-opened ``P`` (:meth:`_head`)."""
        if not self._snaps:  # already restarting (the other stream recovered first): restart this one too
            stream.t.clear()
            stream.x.clear()
            if self._restart is not None and t > self._restart[0]["t"]:
                self._restart[0]["t"] = t
            self._head_cache = None
            return
        last = self._snaps[-1].post.copy()
        n = self.params.n
        last[0]["P"][:n, :n] += self.params.P0
        last[0]["P_att"] = last[0]["P_att"] + 0.25 * np.eye(3)
        last[0]["nis_lp"] = math.inf  # the yaw noise's adaptation starts again (core.yaw_noise)
        last[0]["t_bearing"] = last[0]["t_normal"] = math.nan
        last[0]["t"] = t  # read at the restart time until the fused state restarts (at or after it)
        self._head_cache = None
        self._restart_n = self._snaps[-1].n_post  # the fused counts go on across the restart
        self.flush()
        self._pool.clear()
        self._snaps.clear()
        self._restart = last
        stream.t.clear()
        stream.x.clear()
        other = self._tgt if stream is self._uav else self._uav
        other.drop_before(t)  # keep the other stream's sample at or before t (for interpolation) and newer ones
        k = bisect.bisect_left(self._vis_t, t)
        for tv in self._vis_t[:k]:
            del self._vis[tv]
        del self._vis_t[:k]
        self._target_held = False
        self._recoveries += 1
        self._t_recovery = t

    # ---------------------------------------------------------------------------------- public input
    def add_imu(self, t: float, omega_B: Any, a_B: Any, omega_T: Any, a_T: Any) -> FusionStatus:
        """Both IMUs sampled at ``t`` (strictly increasing).  The first call only sets the time origin.

        After a target-link loss (the target IMU held) the target part resumes as :meth:`add_imu_target` does."""
        t = _time(t)
        xB, gap_B = self._check_imu(self._uav, t, ("omega_B", "a_B"), omega_B, a_B, "UAV")
        if self._target_held and self._snaps and not gap_B:
            xT = imu_vec(omega_T, "omega_T", MAX_RATE) + imu_vec(a_T, "a_T", MAX_SPECIFIC_FORCE)
            self._uav.t.append(t)
            self._uav.x.append(xB)
            return self._resume_target(t, xT)
        if self._target_held and gap_B:
            xT, gap_T = imu_vec(omega_T, "omega_T", MAX_RATE) + imu_vec(a_T, "a_T", MAX_SPECIFIC_FORCE), True
        else:
            xT, gap_T = self._check_imu(self._tgt, t, ("omega_T", "a_T"), omega_T, a_T, "target")
        if gap_B:
            self._recover(self._uav, t)
        if gap_T:
            self._recover(self._tgt, t)
        self._uav.t.append(t)
        self._uav.x.append(xB)
        self._tgt.t.append(t)
        self._tgt.x.append(xT)
        self._advance_or_undo(self._uav, self._tgt)
        return FusionStatus.ACCEPTED

    def _advance_or_undo(self, *streams: _Stream) -> None:
        """:meth:`_advance` after new IMU samples were appended to ``streams``; if it raises (the samples make the
        state non-finite), the samples are removed again, so a rejected call leaves the observer as it was."""
        try:
            self._advance()
        except InputError:
            for st in streams:
                st.t.pop()
                st.x.pop()
            raise

    def add_imu_uav(self, t: float, omega_B: Any, a_B: Any) -> FusionStatus:
        """A UAV IMU sample on its own clock (strictly increasing times)."""
        t = _time(t)
        x, gap = self._check_imu(self._uav, t, ("omega_B", "a_B"), omega_B, a_B, "UAV")
        if gap:
            self._recover(self._uav, t)
        self._uav.t.append(t)
        self._uav.x.append(x)
        self._advance_or_undo(self._uav)
        return FusionStatus.ACCEPTED

    def add_imu_target(self, t: float, omega_T: Any, a_T: Any) -> FusionStatus:
        """A target IMU sample (strictly increasing times), possibly late by up to ``max_delay``."""
        t = _time(t)
        if self._target_held and self._snaps:
            x = imu_vec(omega_T, "omega_T", MAX_RATE) + imu_vec(a_T, "a_T", MAX_SPECIFIC_FORCE)
            return self._resume_target(t, x)
        x, gap = self._check_imu(self._tgt, t, ("omega_T", "a_T"), omega_T, a_T, "target")
        if gap:
            self._recover(self._tgt, t)
        self._tgt.t.append(t)
        self._tgt.x.append(x)
        self._advance_or_undo(self._tgt)
        return FusionStatus.ACCEPTED

    def _resume_target(self, t: float, x: tuple[float, ...]) -> FusionStatus:
        # the link was lost and the horizon went on with the target IMU held: samples behind it are stale;
        # a newer one resumes the stream from a held sample at the horizon (no gap check across the loss)
        horizon = self._snaps[-1].t
        if t <= horizon:
            self._advance()
            return self._reject(FusionStatus.REJECTED_STALE)
        if horizon > self._tgt.t[-1]:
            self._tgt.t.append(horizon)
            self._tgt.x.append(self._tgt.at(horizon))
        self._tgt.t.append(t)
        self._tgt.x.append(x)
        self._target_held = False
        self._advance()
        return FusionStatus.ACCEPTED

    def add_vision(
        self,
        t: float,
        bearing: Any = None,
        normal: Any = None,
        *,
        bearing_cov: Any = None,
        normal_cov: Any = None,
        range: Any = None,
        range_sigma: Any = None,
    ) -> FusionStatus:
        """A vision sample captured at ``t``: bearing ``y = xi/|xi|`` and/or normal ``eta = R^T e3`` (body frame).

        Optional per frame: ``bearing_cov``/``normal_cov`` (3x3, rank 2, in the tangent plane of the direction,
        rad^2; e.g. ``relnav.vision.measure``'s) replace the fixed noise in the gates, the Riccati update and the
        attitude gain; ``range`` [m] (camera to pad centre, e.g. a pad pose's translation) with ``range_sigma`` [m]
        (default ``params.range_sigma``) is fused too (:func:`.core.range_update`; opt-in: bearing-only otherwise).

        Fused at its own time when it is within ``max_delay`` of the fused horizon (replaying later samples),
        queued if newer than the horizon (also when newer than the latest IMU sample, by at most
        ``max_vision_wait``: it waits until both IMU streams have passed it), rejected (state untouched, counted in :attr:`status`)
        when stale, further in the future, or before the buffer.
        """
        t = _time(t)
        y = None if bearing is None else unit_vector(bearing, "bearing")
        eta = None if normal is None else unit_vector(normal, "normal")
        ext = None
        if bearing_cov is not None or normal_cov is not None or range is not None or range_sigma is not None:
            ext = self._extras(y, eta, bearing_cov, normal_cov, range, range_sigma)
        if y is None and eta is None and range is None:
            return FusionStatus.EMPTY
        latest = max(self._uav.t[-1] if self._uav.t else -math.inf, self._tgt.t[-1] if self._tgt.t else -math.inf)
        if t > latest + self.max_vision_wait or latest == -math.inf:
            return self._reject(FusionStatus.REJECTED_FUTURE)
        if self._snaps:
            horizon = self._snaps[-1].t
            if t < horizon - self.max_delay:
                return self._reject(FusionStatus.REJECTED_STALE)
            if t < self._snaps[0].t:
                return self._reject(FusionStatus.REJECTED_OUT_OF_BUFFER)
        ev = self._vis.get(t)
        if ev is None:
            if len(self._vis_t) >= self.max_vision_buffer:  # a flood of distinct times: keep what is held
                return self._reject(FusionStatus.REJECTED_BUFFER_FULL)
            bisect.insort(self._vis_t, t)
            self._vis[t] = [y, eta, ext]
        else:  # a second part of the same sample: merge (the newer value wins, a direction with its covariance)
            old = np.full(N_EXT, np.nan) if ev[2] is None else ev[2].copy()
            if range is not None:
                old[X_RANGE_SIGMA] = np.nan  # a new range comes with its own sigma (or the default)
            if y is not None:
                ev[0] = y
                old[X_BEARING_COV:X_BEARING_COV_STOP] = np.nan  # the bearing's covariance belongs to the old bearing
            if eta is not None:
                ev[1] = eta
                old[X_NORMAL_VAR] = np.nan  # and the normal's variance to the old normal
            ev[2] = old if ext is None else np.where(np.isnan(ext), old, ext)
            if np.all(np.isnan(ev[2])):
                ev[2] = None
        if not self._snaps or t > self._snaps[-1].t:
            if t > latest:  # waits for IMU samples past it: nothing can be fused now
                self._n_waited += 1
                return FusionStatus.QUEUED
            self._advance()
            return FusionStatus.FUSED if self._snaps and t <= self._snaps[-1].t else FusionStatus.QUEUED
        # late: restart from the last snapshot before t (or from the state before the vision at t)
        i = bisect.bisect_right(self._snaps, t, key=_snap_time) - 1
        snap = self._snaps[i]
        keep = self._snaps[i:]
        if snap.t == t:  # re-fuse everything at t from the state before it
            del self._snaps[i:]
            if not self._process(t, snap.pre, snap.imu, snap.n_pre):
                self._snaps.extend(keep)
                del self._vis[t]
                self._vis_t.remove(t)
                raise InputError(f"the vision sample at t={t} makes the state non-finite; not fused", where="t")
        else:
            del self._snaps[i + 1 :]
        try:
            self._advance()
        except InputError:
            self._snaps[i:] = keep
            del self._vis[t]
            self._vis_t.remove(t)
            raise
        if self.on_final is None:  # the replaced snapshots' records are free again (the restart point's pre is not)
            for old in keep[1:]:
                self._release(old.pre, old.post)
            if snap.t == t:
                self._release(snap.post)
        return FusionStatus.FUSED

    # -------------------------------------------------------------------------------- fusion engine
    def _reject(self, status: FusionStatus) -> FusionStatus:
        self._rejected[status.value] += 1
        return status

    def _imu_at(self, t: float) -> Array:
        return np.array(self._uav.at(t) + self._tgt.at(t)).reshape(4, 3)

    @staticmethod
    def _extras(y: Any, eta: Any, bearing_cov: Any, normal_cov: Any, range_m: Any, range_sigma: Any) -> Array:
        """Validated extras of one frame as the kernel's vector (kernel.pack_extras)."""
        from .offline import check_range, check_tangent_cov
        from .validation import real_array

        covs = []
        for name, C, d in (("bearing_cov", bearing_cov, y), ("normal_cov", normal_cov, eta)):
            if C is None:
                covs.append(None)
                continue
            if d is None:
                raise InputError(f"{name} given without its direction", where=name)
            a = real_array(C, name)
            if a.shape != (3, 3) or not np.all(np.isfinite(a)):
                raise InputError("expected a finite 3x3 matrix", where=name)
            check_tangent_cov(a, np.array(d), name)
            covs.append(a)
        r = sr = None
        if range_sigma is not None and range_m is None:
            raise InputError("range_sigma given without a range", where="range_sigma")
        if range_m is not None:
            r = real(range_m, "range")
            sr = None if range_sigma is None else real(range_sigma, "range_sigma")
            check_range(r, "range")
            if sr is not None:
                check_range(sr, "range_sigma")
        return kernel.pack_extras(r, sr, covs[1], covs[0])

    def _vision_args(self, t: float) -> tuple[bool, Array, bool, Array, Array]:
        ev = self._vis.get(t)
        if ev is None:
            return False, _NO_DIR, False, _NO_DIR, _NO_EXT
        y, eta, ext = ev
        return (
            y is not None,
            _NO_DIR if y is None else np.array(y),
            eta is not None,
            _NO_DIR if eta is None else np.array(eta),
            _NO_EXT if ext is None else ext,
        )

    def _counts(self, t: float, n_pre: tuple[int, int]) -> tuple[int, int]:
        ev = self._vis.get(t)
        if ev is None:
            return n_pre
        return n_pre[0] + (ev[0] is not None), n_pre[1] + (ev[1] is not None)

    def _record(self) -> Array:
        return self._pool.pop() if self._pool else np.empty(1, STATE_DTYPE)

    def _release(self, *records: Array) -> None:
        if len(self._pool) < 4096:
            self._pool.extend(records)

    @staticmethod
    def _new_times(ts: list[float], lo: float, hi: float) -> list[float]:
        """Times of ``ts`` in ``(lo, hi]`` (usually none or the last one: checked without bisecting)."""
        if not ts or ts[-1] <= lo:
            return []
        if len(ts) < 2 or ts[-2] <= lo:
            return [ts[-1]] if ts[-1] <= hi else []
        return ts[bisect.bisect_right(ts, lo) : bisect.bisect_right(ts, hi)]

    def _process(self, t: float, pre: Array, imu: Array, n_pre: tuple[int, int]) -> bool:
        """Snapshot at ``t`` from the propagated record ``pre``: fuse the vision there; False if not finite."""
        post = self._record()
        has_b, y, has_n, eta, ext = self._vision_args(t)
        if not kernel.stream_fuse(pre, post, self._prm, has_b, y, has_n, eta, ext, self._work):
            return False
        self._snaps.append(_Snapshot(t, pre, post, imu, n_pre, self._counts(t, n_pre)))
        return True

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
                newest = max(
                    self._uav.t[-1] if self._uav.t else -math.inf, self._tgt.t[-1] if self._tgt.t else -math.inf
                )
                k = bisect.bisect_left(self._vis_t, newest - self.max_delay)
                for t in self._vis_t[:k]:
                    del self._vis[t]
                del self._vis_t[:k]
            return
        if not self._snaps:
            t0 = max(self._uav.t[0], self._tgt.t[0])
            if t0 > min(self._uav.t[-1], self._tgt.t[-1]) and t0 > self._uav.t[-1] - self.max_delay:
                self._bound_waiting()
                return
            # (with the target more than max_delay behind the UAV's first sample, start with the target IMU held,
            # as the horizon does when the link is lost, rather than wait and buffer the UAV stream without bound)
            n0 = (0, 0)
            if self._restart is not None:  # after a recovery: the last estimate, moved to the new time origin
                state = self._restart.copy()
                state[0]["t"] = state[0]["t0"] = t0
                n0 = self._restart_n
            else:
                state = pack_states(initial_state(self.params, t0, self._R0, self._xi0, self._v0), self.params.n)
            if not self._process(t0, state, self._imu_at(t0), n0):
                raise InputError(f"the vision sample at t={t0} makes the state non-finite", where="t")
            self._restart = None
            self._head_cache = None
        horizon = self._horizon()
        last = self._snaps[-1]
        if horizon <= last.t:
            self._prune()
            self._bound_lost_uav()
            return
        uav_t, tgt_t = self._uav.t, self._tgt.t
        lo = last.t
        a, b = self._new_times(uav_t, lo, horizon), self._new_times(tgt_t, lo, horizon)
        v = self._new_times(self._vis_t, lo, horizon)
        if a == b and not v and not self._target_held:
            times = a  # the common case: both IMUs sampled at the same new time
        else:
            ts = set(a)
            ts.update(b)
            ts.update(v)
            if self._target_held:
                ts.add(horizon)
            times = sorted(ts)
        n_new = 0
        t_tgt_last = tgt_t[-1]
        for t in times:
            prev = self._snaps[-1]
            imu = self._imu_at(t)
            pre, post = self._record(), self._record()
            has_b, y, has_n, eta, ext = self._vision_args(t)
            # beyond the last target sample (link lost, target IMU held) the target's motion is unknown:
            # propagate with the inflated process noise of params_held so that P says so
            prm = self._prm if t <= t_tgt_last else self._prm_held
            ok = kernel.stream_step(prev.post, pre, post, prm, t, prev.imu, imu, has_b, y, has_n, eta, ext, self._work)
            if not ok and t in self._vis:
                # the vision sample at t may be what made the state non-finite: step without it, and if that is
                # finite drop it (counted), so that it cannot block every later step; if not, the IMU is the cause
                # and the sample stays (the call is refused below)
                ok = kernel.stream_step(
                    prev.post, pre, post, prm, t, prev.imu, imu, False, _NO_DIR, False, _NO_DIR, _NO_EXT, self._work
                )
                if ok:
                    del self._vis[t]
                    self._vis_t.remove(t)
                    self._reject(FusionStatus.REJECTED_NON_FINITE)
            if not ok:  # keep the state as it was before this call: drop what this call added
                if n_new:
                    del self._snaps[-n_new:]
                raise InputError(f"the samples up to t={t} make the state non-finite; not fused", where="t")
            self._snaps.append(_Snapshot(t, pre, post, imu, prev.n_post, self._counts(t, prev.n_post)))
            n_new += 1
        if self._rest_acc is not None:
            self._rest_feed(times)
        self._prune()

    def _prune(self) -> None:
        cut = self._snaps[-1].t - self.max_delay
        i = 0
        if self._snaps[0].t < cut:
            i = bisect.bisect_right(self._snaps, cut, key=_snap_time) - 1
        excess = len(self._snaps) - self.max_snapshots
        if excess > i:  # more time points within max_delay than the buffer holds: finalise the oldest early
            self._n_trimmed += excess - i
            i = excess
        if i > 0:
            for snap in self._snaps[:i]:
                self._finalise(snap)
                if self.on_final is None:  # nobody holds the records: reuse them
                    self._release(snap.pre, snap.post)
            del self._snaps[:i]
        t_base = self._snaps[0].t
        if t_base == self._t_base and len(self._uav.t) < 4096 and len(self._tgt.t) < 4096:
            return  # the buffer's base did not move: nothing older to drop (the cap bounds a stalled horizon)
        self._t_base = t_base
        self._uav.drop_before(t_base)
        self._tgt.drop_before(t_base)
        if self._vis_t and self._vis_t[0] < t_base:
            k = bisect.bisect_left(self._vis_t, t_base)
            for t in self._vis_t[:k]:
                del self._vis[t]
            del self._vis_t[:k]

    #: rest detection: re-examine the buffered samples every this many seconds; give up after this long
    _REST_EVERY = 0.5
    _REST_MAX = 120.0

    def _rest_feed(self, times: list[float]) -> None:
        """Causal start from rest: keep the fused IMU samples (:class:`.rest.RestAccumulator`: time ordered, a
        replayed time once, at most ``REST_MAX_SAMPLES``); when the initial still interval has ended (or after
        ``_REST_MAX`` s of stillness, or with the accumulator full) set the gyro biases and their covariance of
        every buffered state from it (:func:`.rest.detect_rest`), so a late sample replayed from any buffered
        snapshot keeps them.  A check every ``_REST_EVERY`` s of data costs O(windows), the decision O(samples)
        once."""
        from .rest import apply_rest_start_record

        acc = self._rest_acc
        assert acc is not None
        last = acc.t_last if acc.n else -math.inf
        for snap in self._snaps[-len(times) :] if times else ():
            if snap.t > last or snap.t in self._vis:  # a replay re-fuses held times: only a vision time is new
                acc.add(snap.t, snap.imu)
        if not acc.n or (acc.t_last < self._rest_next and not acc.full):
            return
        self._rest_next = acc.t_last + self._REST_EVERY
        t_end = acc.t_end()
        span = acc.t_last - acc.t_first
        moving = t_end is not None and t_end < acc.t_last - 2 * self._REST_EVERY
        if t_end is None and span > acc.th.min_duration + 2 * self._REST_EVERY:
            self._rest_acc = None  # not still long enough at the start: nothing to learn from
            return
        if moving or span >= self._REST_MAX or acc.full:
            rest = acc.result() if t_end is not None else None
            if rest is not None:
                no_normal = not any(s.n_post[1] for s in self._snaps)
                for snap in self._snaps:
                    apply_rest_start_record(snap.pre, self.params, rest, set_tilt=no_normal)
                    apply_rest_start_record(snap.post, self.params, rest, set_tilt=no_normal)
                self.rest = rest
            self._rest_acc = None

    @property
    def biases(self) -> Any:
        """IMU bias estimates with their standard deviations and per-axis observability (a frozen
        :class:`.core.Biases`; zeros without ``estimate_bias``)."""
        from .core import biases_from_state

        return biases_from_state(self._rec(), self.params)

    def _bound_waiting(self) -> None:
        """Both streams have samples but the fused state cannot (re)start yet (one stream has not reached the
        other's first sample): keep only what the start can use, each stream from the start time on (with one
        sample before it, for interpolation), a leading target stream's last ``max_delay`` (the UAV is the
        model: it starts the state), and vision from the start time on."""
        t0 = max(self._uav.t[0], self._tgt.t[0])
        self._uav.drop_before(t0)
        self._tgt.drop_before(t0)
        if self._tgt.t[-1] - self._uav.t[-1] > self.max_delay:
            self._tgt.drop_before(self._tgt.t[-1] - self.max_delay)
            t0 = max(self._uav.t[0], self._tgt.t[0])
        k = bisect.bisect_left(self._vis_t, t0)
        for tv in self._vis_t[:k]:
            del self._vis[tv]
        del self._vis_t[:k]

    def _bound_lost_uav(self) -> None:
        """The UAV stream stopped while the target's goes on: the horizon cannot move (the UAV IMU is the model),
        so keep only what a resumption could use: the last max_delay of the target stream and of vision (a
        resumption after more than max_imu_gap restarts anyway)."""
        tu, tt = self._uav.t[-1], self._tgt.t[-1]
        if tt - tu > self.max_delay:
            self._tgt.drop_before(max(tt - self.max_delay, tu))
            k = bisect.bisect_left(self._vis_t, max(tt - self.max_delay, self._snaps[-1].t))
            if k:
                keep_t = self._snaps[-1].t  # never drop a sample at the horizon's own time
                for tv in self._vis_t[:k]:
                    if tv > keep_t:
                        del self._vis[tv]
                self._vis_t[:k] = [tv for tv in self._vis_t[:k] if tv <= keep_t]

    def _finalise(self, snap: _Snapshot) -> None:
        """A snapshot leaves the buffer: its estimate is final (no late sample can reach it any more)."""
        if self.on_final is not None:
            self.on_final(snap.t, snap.post)
        if self._monitor is not None and snap.t > self._monitor_t:
            ev = self._vis.get(snap.t)
            y = None if ev is None or ev[0] is None else np.array(ev[0])
            self._monitor.update(snap.t, snap.imu[0], snap.imu[2], snap.imu[3], y, snap.post[0]["R"])
            self._monitor_t = snap.t

    def flush(self) -> None:
        """Finalise every buffered snapshot (end of a log: nothing later can arrive)."""
        for snap in self._snaps:
            self._finalise(snap)

    # ---------------------------------------------------------------------------------- estimates
    def _head(self) -> _Snapshot | None:
        """The newest estimate: the last snapshot, or while a recovery waits for the other IMU stream the restart
        state (:meth:`_recover`), so that an estimate once read stays readable; None before the first one."""
        if self._snaps:
            return self._snaps[-1]
        rec = self._restart
        if rec is None:
            return None
        if self._head_cache is None or self._head_cache.post is not rec:
            t = float(rec[0]["t"])
            imu = self._imu_at(t) if self._uav.t and self._tgt.t else np.zeros((4, 3))
            self._head_cache = _Snapshot(t, rec, rec, imu, self._restart_n, self._restart_n)
        return self._head_cache

    def _rec(self) -> Any:
        head = self._head()
        if head is None:
            raise InputError("no estimate yet: add IMU samples of both vehicles first", where="t")
        return head.post[0]

    @property
    def state(self) -> ObserverState:
        """Frozen state at the fused horizon (a copy)."""
        self._rec()
        head = self._head()
        assert head is not None
        return unpack_states(head.post, self.params.n, ())

    @property
    def t(self) -> float:
        return float(self._rec()["t"])

    @property
    def R(self) -> Array:
        """Relative attitude estimate ``R_hat`` (body -> target), 3x3."""
        return np.array(self._rec()["R"])

    @property
    def xi(self) -> Array:
        """Relative position estimate (target centre -> UAV), body frame [m]."""
        return np.array(self._rec()["xi"])

    @property
    def v(self) -> Array:
        """Relative velocity estimate, body frame [m/s]."""
        return np.array(self._rec()["v"])

    @property
    def P(self) -> Array:
        """Riccati matrix (6x6, or 7x7 for the coupled observer; +6 with accelerometer biases; +1, the relative yaw-rate
        bias, for the coupled observer with them: ``params.n``)."""
        n = self.params.n
        return np.array(self._rec()["P"][:n, :n])

    def estimate_at(self, t: float) -> Estimate:
        """Predict the estimate to ``horizon <= t <= horizon + max_predict`` with the UAV IMU and the extrapolated
        target IMU, without changing the state."""
        t = _time(t)
        snap = self._head()
        if snap is None:
            raise InputError("no estimate yet", where="t")
        if t < snap.t:
            raise InputError(f"t={t} is before the fused horizon {snap.t}", where="t")
        if t - snap.t > self.max_predict:
            raise InputError(
                f"t={t} is {t - snap.t:.3g} s beyond the fused horizon, more than max_predict={self.max_predict:g} s",
                where="t",
            )
        if not (self._uav.t and self._tgt.t):  # a restart with a stream not resumed yet: nothing to integrate
            r, n = snap.post[0], self.params.n
            return Estimate(
                t=t, R=np.array(r["R"]), xi=np.array(r["xi"]), v=np.array(r["v"]), P=np.array(r["P"][:n, :n])
            )
        i = bisect.bisect_right(self._uav.t, snap.t)
        knots = [x for x in self._uav.t[i:] if x < t] + [t]
        t_tgt = self._tgt.t[-1]
        ext = self._tgt.extrapolate_linear if self.target_extrapolation == "linear" else self._tgt.at
        imus = np.array([self._uav.at(tk) + ext(tk) for tk in knots]).reshape(len(knots), 4, 3)
        kn = np.array(knots)
        split = int(np.searchsorted(kn, t_tgt, side="right"))  # knots beyond the last target sample: held noise
        src, imu0 = snap.post, snap.imu  # the fused state is never written: predict into fresh records
        for lo, hi, prm in ((0, split, self._prm), (split, len(kn), self._prm_held)):
            if hi > lo:
                tmp = np.empty(1, STATE_DTYPE)
                if not kernel.predict(src, tmp, prm, t, kn[lo:hi], imus[lo:hi], imu0, self._work):
                    raise InputError(f"the prediction to t={t} is not finite", where="t")
                src, imu0 = tmp, imus[hi - 1]
        r = src[0]
        n = self.params.n
        return Estimate(t=t, R=np.array(r["R"]), xi=np.array(r["xi"]), v=np.array(r["v"]), P=np.array(r["P"][:n, :n]))

    def _margins(self) -> Any:
        """The excitation monitor's margins, recomputed at most every ``excitation_refresh`` s of data (an
        evaluation costs O(window); a status call stays O(1) between refreshes)."""
        if self._monitor is None or self._monitor.t_last is None:
            return None
        t_last = self._monitor.t_last
        if self._exc_cache is None or t_last - self._exc_cache_t >= self.excitation_refresh:
            self._exc_cache, self._exc_cache_t = self._monitor.margins, t_last
        return self._exc_cache

    @staticmethod
    def _gate_counts(g: Array) -> dict[str, int]:
        return {
            "bearing_outlier": int(g[G_BEARING_OUTLIER]),
            "normal_outlier": int(g[G_NORMAL_OUTLIER]),
            "normal_flipped": int(g[G_NORMAL_FLIPPED]),
        }

    @property
    def status(self) -> ObserverStatus:
        snap = self._head()
        r = snap.post[0] if snap is not None else None
        g = r["gate"] if r is not None else np.zeros(N_GATE, dtype=np.int64)
        now = max(self._uav.t[-1] if self._uav.t else -math.inf, self._tgt.t[-1] if self._tgt.t else -math.inf)
        tb = float(r["t_bearing"]) if r is not None else math.nan
        tn = float(r["t_normal"]) if r is not None else math.nan
        since_b = now - tb if r is not None and not math.isnan(tb) else math.inf
        since_n = now - tn if r is not None and not math.isnan(tn) else math.inf
        sig_p = sig_t = math.inf
        valid = False
        if r is not None:
            Pxx = r["P"][:3, :3]
            sig_p = math.sqrt(max(Pxx[0, 0], Pxx[1, 1], Pxx[2, 2]))
            sig_t = math.sqrt(float(tilt_variance(r["P_att"])))
            nis_n = float(r["nis_normal"])
            # initialised, a recent bearing, uncertainties under their bounds, and the last normal consistent
            # with the estimate (a 180-deg attitude error is a fixed point of the filter with a small p_tilt)
            valid = bool(
                r["R_init"]
                and r["xi_init"]
                and since_b <= self.valid_timeout
                and sig_p <= self.valid_position_sigma
                and sig_t <= self.valid_tilt_sigma
                and not (nis_n > self.params.gate_chi2)
            )
        exc = self._margins()
        gb = None
        if r is not None and self.params.estimate_bias:
            gb = tuple(float(c) for c in bias_excitation(np.asarray(r["w_exc"]), self.params))
        rng_ok = yaw_ok = scale_ok = None
        if exc is not None:
            from ..excitation import RANGE_V_RATIO_MIN

            rng_ok = bool(exc.pe_pv_ok)
            # not evaluated (NaN) counts as not failed, as in relnav.logs.observability
            scale_ok = bool(rng_ok and not (exc.pe_pv_v < RANGE_V_RATIO_MIN * exc.pe_pv))
            if self.params.coupled and self.params.estimate_bias:
                # a platform accelerometer bias can mimic the yaw (a force constant in the platform's frame):
                # Assumption 1 does not account for it, the Gramian with that bias as a nuisance does
                yaw_ok = bool(exc.coverage >= 1.0 and exc.yaw_info_ab >= self.yaw_info_min)
            elif self.params.coupled:
                yaw_ok = bool(exc.assumption1_ok or (exc.coverage >= 1.0 and exc.yaw_info >= self.yaw_info_min))
        elif not self.params.coupled:
            yaw_ok = None
        return ObserverStatus(
            t_horizon=snap.t if snap else math.nan,
            t_latest_uav=self._uav.t[-1] if self._uav.t else math.nan,
            t_latest_target=self._tgt.t[-1] if self._tgt.t else math.nan,
            time_since_bearing=since_b,
            time_since_normal=since_n,
            # samples consumed minus those the outlier gate rejected
            n_fused_bearing=int(snap.n_post[0] - g[G_BEARING_OUTLIER]) if snap else 0,
            n_fused_normal=int(snap.n_post[1] - g[G_NORMAL_OUTLIER] - g[G_NORMAL_FLIPPED]) if snap else 0,
            rejected={**self._rejected, **self._gate_counts(g)},
            buffer_snapshots=len(self._snaps),
            buffer_imu_uav=len(self._uav.t),
            buffer_imu_target=len(self._tgt.t),
            buffer_vision=len(self._vis_t),
            buffer_span=(snap.t - self._snaps[0].t) if self._snaps else 0.0,
            target_imu_held=self._target_held,
            valid=valid,
            excitation=exc,
            n_vision_waited=self._n_waited,
            observable=Observability(
                tilt=bool(since_n <= self.valid_timeout), range=rng_ok, yaw=yaw_ok, gyro_bias=gb, range_scale=scale_ok
            ),
            sigma_position=sig_p,
            sigma_tilt_deg=math.degrees(sig_t),
            recoveries=self._recoveries,
            t_last_recovery=self._t_recovery,
            restart_pending=not self._snaps and self._restart is not None,
            buffer_rest=0 if self._rest_acc is None else self._rest_acc.n,
            n_trimmed=self._n_trimmed,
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
