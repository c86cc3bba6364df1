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
from dataclasses import dataclass
from typing import Any, Callable, Mapping, NamedTuple

import numpy as np

from ..errors import InputError
from ..excitation import YAW_INFO_MIN
from . import kernel, ring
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
    imu_sample,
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


class _Snapshot(NamedTuple):
    """The newest estimate as read (:meth:`StreamingObserver._head`): views of a ring slot or of the restart state."""

    t: float
    pre: Array  # (1,) state record propagated to t, before the vision at t
    post: Array  # (1,) state record after the vision at t
    imu: Array  # (4, 3): omega_B, a_B, omega_T, a_T at t
    n_pre: tuple[int, int]  # fused (bearing, normal) counts before the vision at t
    n_post: tuple[int, int]


_NO_DIR = np.zeros(3)
_ZERO6 = (0.0,) * 6
_NAMES_B = ("omega_B", "a_B")
_NAMES_T = ("omega_T", "a_T")
_NO_EXT = np.full(N_EXT, np.nan)
_NO_EXT_T = (math.nan,) * N_EXT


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
        # the buffers (observers.ring): both IMU streams and the snapshots, in arrays the compiled step advances
        self._ix = ring.new_index()
        self._uav = ring.ImuBuffer(self._ix, ring.IX_ULO, ring.IX_UHI)
        self._tgt = ring.ImuBuffer(self._ix, ring.IX_TLO, ring.IX_THI)
        self._snaps = ring.SnapshotRing(self._ix)
        self._bufs: tuple[Array, ...] = ()
        self._uav.on_grow = self._tgt.on_grow = self._snaps.on_grow = self._take_buffers
        self._tu = self._tt = -math.inf  # newest sample times, newest snapshot time: copies for the fast path
        self._t_snap = math.nan
        self._fast = False
        self._advanced = False  # add_vision advanced the buffers: take the copies again (_sync)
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
        self._take_buffers()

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
        self, stream: ring.ImuBuffer, t: float, names: tuple[str, str], omega: Any, a: Any, label: str
    ) -> tuple[tuple[float, ...], bool]:
        """Validated sample values and whether it comes after a gap to recover from (nothing is changed here)."""
        w = imu_vec(omega, names[0], MAX_RATE)
        f = imu_vec(a, names[1], MAX_SPECIFIC_FORCE)
        gap = False
        if stream:
            last = stream.last_t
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

    def _recover(self, stream: ring.ImuBuffer, t: float) -> None:
        """An IMU stream resumes after a gap too long to integrate: restart the fused state from the last estimate
        with ``P`` re-opened by ``P0`` (and the tilt variance by 0.25 rad^2), the stream from ``t`` on; buffered
        snapshots and vision before the restart are finalised or dropped.  Counted in :attr:`status`.

        Until the other stream passes ``t`` (the fused state restarts there) the estimate read is that restart
        state, at time ``t``: the last estimate held across the gap (nothing can be integrated over it) with the
        re-opened ``P`` (:meth:`_head`)."""
        if not self._snaps:  # already restarting (the other stream recovered first): restart this one too
            stream.clear()
            if self._restart is not None and t > self._restart[0]["t"]:
                self._restart[0]["t"] = t
            self._head_cache = None
            return
        snaps = self._snaps
        last = snaps.post(snaps.hi - 1).copy()
        n = self.params.n
        last[0]["P"][:n, :n] += self.params.P0
        last[0]["P_att"] = last[0]["P_att"] + 0.25 * np.eye(3)
        last[0]["nis_lp"] = math.inf  # the yaw noise's adaptation starts again (core.yaw_noise)
        last[0]["t_bearing"] = last[0]["t_normal"] = math.nan
        last[0]["t"] = t  # read at the restart time until the fused state restarts (at or after it)
        self._head_cache = None
        self._restart_n = snaps.n_post(snaps.hi - 1)  # the fused counts go on across the restart
        self.flush()
        snaps.clear()
        self._restart = last
        stream.clear()
        other = self._tgt if stream is self._uav else self._uav
        other.drop_before(t)  # keep the other stream's sample at or before t (for interpolation) and newer ones
        self._drop_vision_before(t)
        self._target_held = False
        self._recoveries += 1
        self._t_recovery = t

    def _drop_vision_before(self, t: float) -> None:
        k = bisect.bisect_left(self._vis_t, t)
        for tv in self._vis_t[:k]:
            del self._vis[tv]
        del self._vis_t[:k]

    # ---------------------------------------------------------------------------------- public input
    def add_imu(self, t: float, omega_B: Any, a_B: Any, omega_T: Any, a_T: Any) -> FusionStatus:
        """Both IMUs sampled at ``t`` (strictly increasing).  The first call only sets the time origin.

        After a target-link loss (the target IMU held) the target part resumes as :meth:`add_imu_target` does."""
        if self._fast:  # the common case in one compiled call (observers.ring.push_advance); else the general path
            tf = t if type(t) is float and t - t == 0.0 else _time(t)
            tu, tt, gap = self._tu, self._tt, self.params.max_imu_gap
            if tf > tu and tf > tt and tf - tu <= gap and tf - tt <= gap:
                xB = imu_sample(omega_B, a_B, _NAMES_B)
                xT = imu_sample(omega_T, a_T, _NAMES_T)
                self._fast_step(3, tf, xB, xT, tf)
                return FusionStatus.ACCEPTED
        try:
            return self._add_imu_slow(t, omega_B, a_B, omega_T, a_T)
        finally:
            self._sync()

    def add_imu_uav(self, t: float, omega_B: Any, a_B: Any) -> FusionStatus:
        """A UAV IMU sample on its own clock (strictly increasing times)."""
        if self._fast and self._fast_one(1, t, omega_B, a_B):
            return FusionStatus.ACCEPTED
        try:
            return self._add_imu_uav_slow(t, omega_B, a_B)
        finally:
            self._sync()

    def add_imu_target(self, t: float, omega_T: Any, a_T: Any) -> FusionStatus:
        """A target IMU sample (strictly increasing times), possibly late by up to ``max_delay``."""
        if self._fast and self._fast_one(2, t, omega_T, a_T):
            return FusionStatus.ACCEPTED
        try:
            return self._add_imu_target_slow(t, omega_T, a_T)
        finally:
            self._sync()

    def _fast_one(self, which: int, t: Any, omega: Any, a: Any) -> bool:
        """One stream's sample (``which`` 1: the UAV's, 2: the target's) on the one-call path, if it applies: no
        gap, and the other stream neither more than ``max_delay`` behind (a held target, or a stalled UAV) nor
        ahead; False (nothing done) otherwise."""
        tf = _time(t)
        mine, other = (self._tu, self._tt) if which == 1 else (self._tt, self._tu)
        md = self.max_delay
        if not (tf > mine and tf - mine <= self.params.max_imu_gap and tf - md <= other <= tf + md):
            return False
        x = imu_sample(omega, a, _NAMES_B if which == 1 else _NAMES_T)
        self._fast_step(which, tf, x, _ZERO6, min(tf, other))
        return True

    def _fast_step(self, which: int, t: float, x: tuple[float, ...], y: tuple[float, ...], horizon: float) -> None:
        """Append the sample(s) and advance to ``horizon`` in one compiled call (what :meth:`_advance` does on
        this path: the target IMU not held, the buffers started, no gap)."""
        snaps, t_snap = self._snaps, self._t_snap
        vt = self._vis_t
        v = self._new_times(vt, t_snap, horizon) if vt and vt[-1] > t_snap else []
        VP = self._vision_rows(v) if v else ring.NO_VISION
        room = len(v) + 8  # new snapshots: the sample's time, the vision times (doubled while it is not enough)
        while True:
            code = ring.push_advance(
                *self._bufs,
                VP,
                which,
                t,
                *x,
                *y,
                horizon,
                self.max_delay,
                self.max_snapshots,
                self._prm,
                self._work,
            )
            if code != ring.NEED_ROOM:
                break
            self._uav.room()
            self._tgt.room()
            snaps.make_room(room)
            room *= 2
        if v:
            self._drop_marked(v, VP)
        if code == ring.NOT_FINITE:  # nothing was kept: the state is as it was before this call
            t_bad = float(snaps.RT[self._ix[ring.IX_FAIL]])
            raise InputError(f"the samples up to t={t_bad} make the state non-finite; not fused", where="t")
        # the copies first: the sample is in, whatever a callback below raises
        if which & 1:
            self._tu = t
        if which & 2:
            self._tt = t
        if horizon > t_snap:
            self._t_snap = horizon
        if self._rest_acc is not None:
            self._rest_feed(int(self._ix[ring.IX_NEW]))
        if code:  # snapshots left the buffer: finalise them, drop the vision before the oldest kept
            if self.on_final is not None or self._monitor is not None:
                for k in range(int(self._ix[ring.IX_FINAL]), int(self._ix[ring.IX_RLO])):
                    self._finalise(k)
            if vt and vt[0] < snaps.t_first:  # (also when max_snapshots trimmed the buffer short of max_delay)
                self._drop_vision_before(snaps.t_first)

    def _take_buffers(self) -> None:
        """The buffer arrays the compiled calls take first, in their order (taken again whenever one is replaced
        by a larger one: ``on_grow`` of the buffers)."""
        sn = self._snaps
        self._bufs = (sn.RT, sn.RI, sn.RN, sn.RPRE, sn.RPOST, self._uav.S, self._tgt.S, self._ix)

    def _sync(self) -> None:
        """The Python copies the fast path reads (newest sample times, newest snapshot time, whether the fast
        path applies), taken again from the buffers after a call on the general path."""
        rlo, rhi, ulo, uhi, tlo, thi = self._ix[: ring.IX_THI + 1].tolist()
        self._tu = self._uav.S[uhi - 1, 0].item() if uhi > ulo else -math.inf
        self._tt = self._tgt.S[thi - 1, 0].item() if thi > tlo else -math.inf
        self._t_snap = self._snaps.RT[rhi - 1].item() if rhi > rlo else math.nan
        self._fast = rhi > rlo and not self._target_held and self._restart is None

    def _add_imu_slow(self, t: float, omega_B: Any, a_B: Any, omega_T: Any, a_T: Any) -> FusionStatus:
        """Both IMUs sampled at ``t`` (strictly increasing).  The first call only sets the time origin.

        After a target-link loss (the target IMU held) the target part resumes as :meth:`add_imu_target` does."""
        t = _time(t)
        xB, gap_B = self._check_imu(self._uav, t, ("omega_B", "a_B"), omega_B, a_B, "UAV")
        if self._target_held and self._snaps and not gap_B:
            xT = imu_vec(omega_T, "omega_T", MAX_RATE) + imu_vec(a_T, "a_T", MAX_SPECIFIC_FORCE)
            self._uav.append(t, xB)
            return self._resume_target(t, xT)
        if self._target_held and gap_B:
            xT, gap_T = imu_vec(omega_T, "omega_T", MAX_RATE) + imu_vec(a_T, "a_T", MAX_SPECIFIC_FORCE), True
        else:
            xT, gap_T = self._check_imu(self._tgt, t, ("omega_T", "a_T"), omega_T, a_T, "target")
        if gap_B:
            self._recover(self._uav, t)
        if gap_T:
            self._recover(self._tgt, t)
        self._uav.append(t, xB)
        self._tgt.append(t, xT)
        self._advance_or_undo(self._uav, self._tgt)
        return FusionStatus.ACCEPTED

    def _advance_or_undo(self, *streams: ring.ImuBuffer) -> None:
        """:meth:`_advance` after new IMU samples were appended to ``streams``; if it raises (the samples make the
        state non-finite), the samples are removed again, so a rejected call leaves the observer as it was."""
        try:
            self._advance()
        except InputError:
            for st in streams:
                st.pop()
            raise

    def _add_imu_uav_slow(self, t: float, omega_B: Any, a_B: Any) -> FusionStatus:
        """A UAV IMU sample on its own clock (strictly increasing times)."""
        t = _time(t)
        x, gap = self._check_imu(self._uav, t, ("omega_B", "a_B"), omega_B, a_B, "UAV")
        if gap:
            self._recover(self._uav, t)
        self._uav.append(t, x)
        self._advance_or_undo(self._uav)
        return FusionStatus.ACCEPTED

    def _add_imu_target_slow(self, t: float, omega_T: Any, a_T: Any) -> FusionStatus:
        """A target IMU sample (strictly increasing times), possibly late by up to ``max_delay``."""
        t = _time(t)
        if self._target_held and self._snaps:
            x = imu_vec(omega_T, "omega_T", MAX_RATE) + imu_vec(a_T, "a_T", MAX_SPECIFIC_FORCE)
            return self._resume_target(t, x)
        x, gap = self._check_imu(self._tgt, t, ("omega_T", "a_T"), omega_T, a_T, "target")
        if gap:
            self._recover(self._tgt, t)
        self._tgt.append(t, x)
        self._advance_or_undo(self._tgt)
        return FusionStatus.ACCEPTED

    def _resume_target(self, t: float, x: tuple[float, ...]) -> FusionStatus:
        # the link was lost and the horizon went on with the target IMU held: samples behind it are stale;
        # a newer one resumes the stream from a held sample at the horizon (no gap check across the loss)
        horizon = self._snaps.t_last
        if t <= horizon:
            self._advance()
            return self._reject(FusionStatus.REJECTED_STALE)
        if horizon > self._tgt.last_t:
            self._tgt.append(horizon, self._tgt.at(horizon))
        self._tgt.append(t, x)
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
        ``max_vision_wait``: it waits until both IMU streams have passed it), rejected (state untouched, counted in
        :attr:`status`) when stale, further in the future, or before the buffer.
        """
        try:
            return self._add_vision_slow(
                t,
                bearing,
                normal,
                bearing_cov=bearing_cov,
                normal_cov=normal_cov,
                range=range,
                range_sigma=range_sigma,
            )
        finally:  # the copies the fast path reads: only an advance (not a rejection, queueing or replay) moves them
            if self._advanced:
                self._sync()
                self._advanced = False
            self._fast = self._t_snap == self._t_snap and not self._target_held and self._restart is None

    def _add_vision_slow(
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
        """The body of :meth:`add_vision` (documented there); the wrapper refreshes the fast path's copies after it."""
        t = _time(t)
        y = None if bearing is None else unit_vector(bearing, "bearing")
        eta = None if normal is None else unit_vector(normal, "normal")
        ext = None
        if bearing_cov is not None or normal_cov is not None or range is not None or range_sigma is not None:
            ext = self._extras(y, eta, bearing_cov, normal_cov, range, range_sigma)
        if y is None and eta is None and range is None:
            return FusionStatus.EMPTY
        # (the newest times as the last call left them: self._sync and the fast path keep these copies)
        tu, tt, t_snap = self._tu, self._tt, self._t_snap
        latest = max(tu, tt)
        if t > latest + self.max_vision_wait or latest == -math.inf:
            return self._reject(FusionStatus.REJECTED_FUTURE)
        snaps = self._snaps
        started = t_snap == t_snap  # NaN: no snapshot (not started, or restarting after a gap)
        if started:
            if t < t_snap - self.max_delay:
                return self._reject(FusionStatus.REJECTED_STALE)
            if t < snaps.t_first:
                return self._reject(FusionStatus.REJECTED_OUT_OF_BUFFER)
        ev = self._vis.get(t)
        if ev is None:
            if len(self._vis_t) >= self.max_vision_buffer:  # a flood of distinct times: keep what is held
                return self._reject(FusionStatus.REJECTED_BUFFER_FULL)
            bisect.insort(self._vis_t, t)
            self._vis[t] = [y, eta, ext, None]  # the last: the compiled loop's row of it (_vision_rows)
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
            ev[3] = None
        if not started or t > t_snap:
            if t > latest:  # waits for IMU samples past it: nothing can be fused now
                self._n_waited += 1
                return FusionStatus.QUEUED
            self._advanced = True
            self._advance()
            return FusionStatus.FUSED if self._snaps and t <= self._snaps.t_last else FusionStatus.QUEUED
        # late: replay from the last snapshot before t (or from the state before the vision at t) in one compiled
        # call (observers.ring.replay), which puts the replaced snapshots back if the replay is refused
        if tt < tu - self.max_delay:  # as _horizon: the target link lost, its IMU held
            self._target_held = True
            horizon = tu - self.max_delay
        else:
            horizon = min(tu, tt)
        vt = self._vis_t
        v = vt[bisect.bisect_left(vt, t) : bisect.bisect_right(vt, horizon)]  # this sample, then the later ones
        VP = self._vision_rows(v)
        room = 2 * len(VP) + 16  # the replaced snapshots' copies and the new ones (doubled while not enough)
        while True:
            code = ring.replay(
                snaps.RT,
                snaps.RI,
                snaps.RN,
                snaps.RPRE,
                snaps.RPOST,
                self._uav.S,
                self._tgt.S,
                self._ix,
                VP,
                horizon,
                self._target_held,
                self.max_delay,
                self.max_snapshots,
                self._prm,
                self._prm_held,
                self._work,
            )
            if code != ring.NEED_ROOM:
                break
            snaps.make_room(room)
            room *= 2
        self._drop_marked(v, VP)
        if code == ring.NOT_FINITE:
            del self._vis[t]
            self._vis_t.remove(t)
            t_bad = float(snaps.RT[self._ix[ring.IX_FAIL]])
            what = f"the vision sample at t={t}" if t_bad == t else f"the samples up to t={t_bad}"
            raise InputError(f"{what} makes the state non-finite; not fused", where="t")
        if self._rest_acc is not None:
            self._rest_feed(int(self._ix[ring.IX_NEW]))
        if code:
            self._pruned()
        if horizon <= t:  # nothing new to fuse (as _advance: the UAV stream may have stopped)
            self._bound_lost_uav()
        self._t_snap = max(t_snap, horizon)  # the replay fused up to the horizon (the streams kept their ends)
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
        y, eta, ext = ev[0], ev[1], ev[2]
        return (
            y is not None,
            _NO_DIR if y is None else np.array(y),
            eta is not None,
            _NO_DIR if eta is None else np.array(eta),
            _NO_EXT if ext is None else ext,
        )

    def _vision_rows(self, times: list[float]) -> Array:
        """The held vision samples at ``times`` as the compiled loop's rows (:data:`.ring.V_WIDTH` columns)."""
        rows = []
        for tv in times:
            ev = self._vis[tv]
            if ev[3] is None:  # built once per sample (a merge of a second part resets it)
                y, eta, ext = ev[0], ev[1], ev[2]
                ev[3] = np.array(
                    (tv,)
                    + ((0.0,) * 4 if y is None else (1.0, *y))
                    + ((0.0,) * 4 if eta is None else (1.0, *eta))
                    + (_NO_EXT_T if ext is None else tuple(ext.tolist()))
                    + (0.0,)  # V_DROPPED
                )
            rows.append(ev[3])
        # one row: a view of it (a dropped mark written there goes with the sample, which is then deleted)
        return rows[0][None, :] if len(rows) == 1 else np.stack(rows)

    @staticmethod
    def _new_times(ts: list[float], lo: float, hi: float) -> list[float]:
        """Times of ``ts`` in ``(lo, hi]`` (usually none or the last one: checked without bisecting)."""
        if not ts or ts[-1] <= lo:
            return []
        if len(ts) < 2 or ts[-2] <= lo:
            return [ts[-1]] if ts[-1] <= hi else []
        return ts[bisect.bisect_right(ts, lo) : bisect.bisect_right(ts, hi)]

    def _start(self, t0: float, state: Array, n0: tuple[int, int]) -> bool:
        """The first snapshot, at ``t0``, from the state record ``state``: fuse the vision there; False if not
        finite (nothing added)."""
        snaps = self._snaps
        snaps.make_room(1)
        k = snaps.hi
        has_b, y, has_n, eta, ext = self._vision_args(t0)
        snaps.RPRE[k] = state[0]
        if not kernel.stream_fuse(snaps.pre(k), snaps.post(k), self._prm, has_b, y, has_n, eta, ext, self._work):
            return False
        snaps.RT[k] = t0
        snaps.RI[k] = self._imu_at(t0)
        snaps.RN[k] = (n0[0], n0[1], n0[0] + has_b, n0[1] + has_n)
        self._ix[ring.IX_RHI] = k + 1
        return True

    def _horizon(self) -> float:
        tu, tt = self._uav.last_t, self._tgt.last_t
        if tt < tu - self.max_delay:  # target link lost: follow the UAV, target IMU held
            self._target_held = True
            return tu - self.max_delay
        return min(tu, tt)

    def _advance(self) -> None:
        uav, tgt, snaps = self._uav, self._tgt, self._snaps
        if not uav or not tgt:
            # one stream has not started yet: keep only the last max_delay of the other one and of vision
            for st in (uav, tgt):
                if st:
                    st.drop_before(st.last_t - self.max_delay)
            if self._vis_t:
                newest = max(uav.last_t if uav else -math.inf, tgt.last_t if tgt else -math.inf)
                self._drop_vision_before(newest - self.max_delay)
            return
        if not snaps:
            t0 = max(uav.first_t, tgt.first_t)
            if t0 > min(uav.last_t, tgt.last_t) and t0 > uav.last_t - self.max_delay:
                self._bound_waiting()
                return
            # (with the target more than max_delay behind the UAV's first sample, start with the target IMU held,
            # as the horizon does when the link is lost, rather than wait and buffer the UAV stream without bound)
            n0 = (0, 0)
            if self._restart is not None:  # after a recovery: the last estimate, moved to the new time origin
                state = self._restart.copy()
                state[0]["t"] = state[0]["t0"] = t0
                state[0]["a_exc"] = 0.0  # the relative force's means restart (core.range_bias_excitation)
                n0 = self._restart_n
            else:
                state = pack_states(initial_state(self.params, t0, self._R0, self._xi0, self._v0), self.params.n)
            if not self._start(t0, state, n0):
                raise InputError(f"the vision sample at t={t0} makes the state non-finite", where="t")
            self._restart = None
            self._head_cache = None
        horizon = self._horizon()
        if horizon <= snaps.t_last:
            self._prune()
            self._bound_lost_uav()
            return
        # the compiled loop (observers.ring.advance): every new time point up to the horizon, then the pruning
        v = self._new_times(self._vis_t, snaps.t_last, horizon)
        VP = self._vision_rows(v) if v else ring.NO_VISION
        while True:
            code = ring.advance(
                snaps.RT,
                snaps.RI,
                snaps.RN,
                snaps.RPRE,
                snaps.RPOST,
                uav.S,
                tgt.S,
                self._ix,
                VP,
                horizon,
                self._target_held,
                self.max_delay,
                self.max_snapshots,
                self._prm,
                self._prm_held,
                self._work,
            )
            if code != ring.NEED_ROOM:
                break
            snaps.make_room(len(uav) + len(tgt) + len(v) + 1)
        if v:
            self._drop_marked(v, VP)
        if code == ring.NOT_FINITE:  # nothing was added: the state is as it was before this call
            t_bad = float(snaps.RT[self._ix[ring.IX_FAIL]])
            raise InputError(f"the samples up to t={t_bad} make the state non-finite; not fused", where="t")
        if self._rest_acc is not None:
            self._rest_feed(int(self._ix[ring.IX_NEW]))
        self._pruned()

    def _drop_marked(self, times: list[float], VP: Array) -> None:
        """A vision sample whose step was not finite, and the step without it finite, was not fused: drop it, so
        that it cannot block every later step (if the IMU is the cause the sample stays and the call is refused)."""
        for j, tv in enumerate(times):
            if VP[j, ring.V_DROPPED]:
                del self._vis[tv]
                self._vis_t.remove(tv)
                self._reject(FusionStatus.REJECTED_NON_FINITE)

    def _prune(self) -> None:
        snaps = self._snaps
        ring.prune(snaps.RT, self._uav.S, self._tgt.S, self._ix, self.max_delay, self.max_snapshots)
        self._pruned()

    def _pruned(self) -> None:
        """After a pruning (:func:`.ring.prune`): finalise the snapshots that left, drop the vision before the
        oldest one kept."""
        a, b = int(self._ix[ring.IX_FINAL]), int(self._ix[ring.IX_RLO])
        if b > a and (self.on_final is not None or self._monitor is not None):
            for k in range(a, b):
                self._finalise(k)
        if self._vis_t and self._vis_t[0] < self._snaps.t_first:
            self._drop_vision_before(self._snaps.t_first)

    #: rest detection: re-examine the buffered samples every this many seconds; give up after this long
    _REST_EVERY = 0.5
    _REST_MAX = 120.0

    def _rest_feed(self, first_new: int) -> None:
        """Causal start from rest: keep the fused IMU samples (:class:`.rest.RestAccumulator`: time ordered, a
        replayed time once, at most ``REST_MAX_SAMPLES``); when the initial still interval has ended (or after
        ``_REST_MAX`` s of stillness, or with the accumulator full) set the gyro biases and their covariance of
        every buffered state from it (:func:`.rest.detect_rest`), so a late sample replayed from any buffered
        snapshot keeps them.  A check every ``_REST_EVERY`` s of data costs O(windows), the decision O(samples)
        once."""
        from .rest import apply_rest_start_record

        acc = self._rest_acc
        assert acc is not None
        snaps = self._snaps
        last = acc.t_last if acc.n else -math.inf
        for k in range(first_new, snaps.hi):
            t = float(snaps.RT[k])
            if t > last or t in self._vis:  # a replay re-fuses held times: only a vision time is new
                acc.add(t, snaps.RI[k].copy())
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
                # every snapshot still held (also those the pruning just let go, finalised after this)
                first = int(self._ix[ring.IX_FINAL])
                no_normal = not snaps.RN[first : snaps.hi, 3].any()
                for k in range(first, snaps.hi):
                    apply_rest_start_record(snaps.pre(k), self.params, rest, set_tilt=no_normal)
                    apply_rest_start_record(snaps.post(k), self.params, rest, set_tilt=no_normal)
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
        uav, tgt = self._uav, self._tgt
        t0 = max(uav.first_t, tgt.first_t)
        uav.drop_before(t0)
        tgt.drop_before(t0)
        if tgt.last_t - uav.last_t > self.max_delay:
            tgt.drop_before(tgt.last_t - self.max_delay)
            t0 = max(uav.first_t, tgt.first_t)
        self._drop_vision_before(t0)

    def _bound_lost_uav(self) -> None:
        """The UAV stream stopped while the target's goes on: the horizon cannot move (the UAV IMU is the model),
        so keep only what a resumption could use: the last max_delay of the target stream and of vision (a
        resumption after more than max_imu_gap restarts anyway)."""
        tu, tt = self._uav.last_t, self._tgt.last_t
        if tt - tu > self.max_delay:
            self._tgt.drop_before(max(tt - self.max_delay, tu))
            keep_t = self._snaps.t_last  # never drop a sample at the horizon's own time
            k = bisect.bisect_left(self._vis_t, max(tt - self.max_delay, keep_t))
            if k:
                for tv in self._vis_t[:k]:
                    if tv > keep_t:
                        del self._vis[tv]
                self._vis_t[:k] = [tv for tv in self._vis_t[:k] if tv <= keep_t]

    def _finalise(self, k: int) -> None:
        """Snapshot ``k`` leaves the buffer: its estimate is final (no late sample can reach it any more).
        ``on_final`` gets a view of its record, valid during the call (copy what you keep)."""
        snaps = self._snaps
        t = float(snaps.RT[k])
        if self.on_final is not None:
            self.on_final(t, snaps.post(k))
        if self._monitor is not None and t > self._monitor_t:
            ev = self._vis.get(t)
            y = None if ev is None or ev[0] is None else np.array(ev[0])
            imu = snaps.RI[k].copy()  # the monitor keeps the last rates: not a view of a slot reused later
            self._monitor.update(t, imu[0], imu[2], imu[3], y, snaps.RPOST[k]["R"].copy())
            self._monitor_t = t

    def flush(self) -> None:
        """Finalise every buffered snapshot (end of a log: nothing later can arrive)."""
        for k in range(self._snaps.lo, self._snaps.hi):
            self._finalise(k)

    # ---------------------------------------------------------------------------------- estimates
    def _head(self) -> _Snapshot | None:
        """The newest estimate: the last snapshot, or while a recovery waits for the other IMU stream the restart
        state (:meth:`_recover`), so that an estimate once read stays readable; None before the first one."""
        snaps = self._snaps
        if snaps:
            k = snaps.hi - 1
            return _Snapshot(
                float(snaps.RT[k]), snaps.pre(k), snaps.post(k), snaps.RI[k], snaps.n_pre(k), snaps.n_post(k)
            )
        rec = self._restart
        if rec is None:
            return None
        if self._head_cache is None or self._head_cache.post is not rec:
            t = float(rec[0]["t"])
            imu = self._imu_at(t) if self._uav and self._tgt else np.zeros((4, 3))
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
        if not (self._uav and self._tgt):  # a restart with a stream not resumed yet: nothing to integrate
            r, n = snap.post[0], self.params.n
            return Estimate(
                t=t, R=np.array(r["R"]), xi=np.array(r["xi"]), v=np.array(r["v"]), P=np.array(r["P"][:n, :n])
            )
        ut = self._uav.times()
        later = ut[int(np.searchsorted(ut, snap.t, side="right")) :]
        knots = later[later < t].tolist() + [t]
        t_tgt = self._tgt.last_t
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

    def _validity(self, r: Any, since_b: float) -> tuple[bool, float, float]:
        """``(valid, sigma_position [m], sigma_tilt [rad])`` of the post-update record ``r`` (None: none yet):
        initialised, a bearing within ``valid_timeout``, the uncertainties under their bounds, and the last
        normal consistent with the estimate (a 180-deg attitude error is a fixed point of the filter with a small
        p_tilt)."""
        if r is None:
            return False, math.inf, math.inf
        Pxx = r["P"][:3, :3]
        sig_p = math.sqrt(max(Pxx[0, 0], Pxx[1, 1], Pxx[2, 2]))
        sig_t = math.sqrt(float(tilt_variance(r["P_att"])))
        valid = bool(
            r["R_init"]
            and r["xi_init"]
            and since_b <= self.valid_timeout
            and sig_p <= self.valid_position_sigma
            and sig_t <= self.valid_tilt_sigma
            and not (float(r["nis_normal"]) > self.params.gate_chi2)
        )
        return valid, sig_p, sig_t

    @property
    def t_latest_uav(self) -> float:
        """``status.t_latest_uav``: the newest UAV IMU sample's time (NaN before the first), without the status."""
        return self._uav.last_t if self._uav else math.nan

    @property
    def valid(self) -> bool:
        """``status.valid`` without building the whole status (no excitation margins, no counters): for a loop
        that asks it at every output, as ``relnav live`` does."""
        snaps = self._snaps
        if not snaps:
            return self.status.valid  # a recovery's restart state or nothing yet: the rare path
        k = snaps.hi - 1
        r = snaps.post(k)[0]
        now = max(self._uav.last_t if self._uav else -math.inf, self._tgt.last_t if self._tgt else -math.inf)
        tb = float(r["t_bearing"])
        return self._validity(r, math.inf if math.isnan(tb) else now - tb)[0]

    @property
    def status(self) -> ObserverStatus:
        snap = self._head()
        r = snap.post[0] if snap is not None else None
        g = r["gate"] if r is not None else np.zeros(N_GATE, dtype=np.int64)
        now = max(self._uav.last_t if self._uav else -math.inf, self._tgt.last_t if self._tgt else -math.inf)
        tb = float(r["t_bearing"]) if r is not None else math.nan
        tn = float(r["t_normal"]) if r is not None else math.nan
        since_b = now - tb if r is not None and not math.isnan(tb) else math.inf
        since_n = now - tn if r is not None and not math.isnan(tn) else math.inf
        valid, sig_p, sig_t = self._validity(r, since_b)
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
            t_latest_uav=self._uav.last_t if self._uav else math.nan,
            t_latest_target=self._tgt.last_t if self._tgt else math.nan,
            time_since_bearing=since_b,
            time_since_normal=since_n,
            # samples consumed minus those the outlier gate rejected
            n_fused_bearing=int(snap.n_post[0] - g[G_BEARING_OUTLIER]) if snap else 0,
            n_fused_normal=int(snap.n_post[1] - g[G_NORMAL_OUTLIER] - g[G_NORMAL_FLIPPED]) if snap else 0,
            rejected={**self._rejected, **self._gate_counts(g)},
            buffer_snapshots=len(self._snaps),
            buffer_imu_uav=len(self._uav),
            buffer_imu_target=len(self._tgt),
            buffer_vision=len(self._vis_t),
            buffer_span=(snap.t - self._snaps.t_first) if self._snaps else 0.0,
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
            n_trimmed=int(self._ix[ring.IX_TRIMMED]),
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
