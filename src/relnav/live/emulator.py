"""``relnav sim-vehicle``: a vehicle emulator playing a scenario in real time as an autopilot over MAVLink.

It stands in for the aircraft, the pad unit and the detector, so that ``relnav live`` can be exercised end to
end on loopback (tests, the ``live`` benchmark, demos):

* the **autopilot** (system ``sysid``, component 1, MAV_COMP_ID_AUTOPILOT1): ``HEARTBEAT`` at 1 Hz;
  ``HIGHRES_IMU`` at every UAV IMU sample, ``time_usec`` on its boot clock plus ``clock_offset`` (PX4 stamps the
  sample time, ArduPilot the time it sends the message: so does the emulator for each); ``ATTITUDE_QUATERNION``
  (``Q_B``) and ``LOCAL_POSITION_NED`` (``p_B, v_B``: the scenario's inertial frame is NED, z down) at
  ``state_rate``; TIMESYNC answered at once (``tc1`` = its clock in ns, ``ts1`` mirrored) and originated at
  ``timesync_rate`` to know the bridge's clock;
* the **pad unit** (system ``pad_sysid``, component 1): ``HIGHRES_IMU`` of the platform IMU (``omega_T, a_T``)
  on the same link, on its own clock (``pad_clock_offset``; it answers TIMESYNC too when that clock differs);
* the **detector** (system ``sysid``, component 100, MAV_COMP_ID_CAMERA): ``TARGET_RELATIVE`` in ``BODY_FRD``
  for each vision sample: ``x, y, z`` the pad centre seen from the vehicle's IMU in FRD, i.e. ``-xi`` rebuilt
  from the (noisy) bearing and the true range, ``r b - p_BC = xi`` (eq. bearing with the lever arm);
  ``q_target`` the rotation of pad-frame vectors into FRD, ``R^T``, turned so that its third column is the
  measured normal ``eta = R^T e3`` (eq. eta_output; zeros when the normal is not available); ``pos_std`` the
  bearing noise times the range; ``timestamp`` the capture time on the autopilot's clock.

What comes back (``LANDING_TARGET``, ``TARGET_RELATIVE`` from a system or component the emulator does not play)
is scored against the truth, evaluated analytically at the time the message claims
(:class:`relnav.sim.trajectory.BodyMotion` is closed form): a stamp on the UNIX-epoch scale is the bridge's
clock and is mapped to the autopilot's through the emulator's own TIMESYNC estimate (as PX4 does); a since-boot
stamp is the autopilot's clock already; ArduPilot (``autopilot="ardupilot"``) stamps on arrival, so the arrival
time is used.  Scores: the position error (after ``settle`` s), the stamp error (the mapped stamp minus the time
of the UAV IMU sample it reflects: of the samples sent before the output arrived, the nearest -- exact while
the error is below half the IMU period, :meth:`Emulator._reflected`) and the round-trip latency (that sample
sent -> the output received: both loopback hops and both event loops).

Options for the benchmark's rows: ``cut`` (a link cut: nothing sent or read for a while; the transport stays
open, as in a radio dropout), ``spoof_rate``
(unsigned ``HIGHRES_IMU`` claiming to be the autopilot, with absurd values, from a second socket: with a
signing key none may be fused).  Real time: events are sent when the emulator's monotonic clock reaches them;
with ``wait`` the scenario starts ``start_delay`` s after the bridge first answers TIMESYNC (either may be
started first).  SIGINT/SIGTERM end ``relnav sim-vehicle`` early, scored on what was received, status 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from ..errors import InputError

if TYPE_CHECKING:  # numpy is imported where used: `relnav --help` builds this parser and must stay light
    import numpy as np

    Array = np.ndarray

AUTOPILOT_COMPID = 1  #: MAV_COMP_ID_AUTOPILOT1
DETECTOR_COMPID = 100  #: MAV_COMP_ID_CAMERA
#: HIGHRES_IMU.fields_updated: x/y/z acc and x/y/z gyro
IMU_FIELDS = 0x3F
#: largest clock offset [s]: time_boot_ms (uint32) must not wrap within a run
MAX_CLOCK_OFFSET = 4.0e6
#: a stamp at or above this [us] is on the UNIX-epoch scale (MAVLink's time_usec convention)
EPOCH_US = 10**15
#: TIMESYNC replies kept for the offset estimate
TIMESYNC_WINDOW = 64
#: after the scenario ends, keep listening this long [s] for the last outputs
LINGER_S = 0.3
AUTOPILOTS = ("px4", "ardupilot")


# ------------------------------------------------------------------------------------------ configuration


@dataclass(frozen=True)
class EmulatorConfig:
    """One emulator run.  Times in seconds; ``cut`` is ``(start, length)`` in scenario time."""

    scenario: Any  #: a :class:`relnav.sim.scenarios.Scenario`
    url: str
    autopilot: str = "px4"
    sysid: int = 1
    pad_sysid: int = 2
    detector_compid: int = DETECTOR_COMPID
    clock_offset: float = 0.0
    pad_clock_offset: float | None = None  #: None: the autopilot's clock (a shared time base)
    duration: float | None = None  #: None: the scenario's
    seed: int | None = None  #: None: the scenario's
    state_rate: float = 50.0
    timesync_rate: float = 10.0
    start_delay: float = 0.5  #: boot time before the scenario's t = 0 (TIMESYNC settles)
    #: before starting, wait up to this long [s] for a TIMESYNC reply (the bridge is up); 0: start at once
    wait: float = 0.0
    settle: float | None = None  #: scores from this scenario time on (None: min(10, duration / 2))
    signing_key: bytes | None = None
    spoof_rate: float = 0.0
    cut: tuple[float, float] | None = None
    keep_samples: bool = True  #: keep the per-output rows in the scores (JSON ``samples``)

    def __post_init__(self) -> None:
        if self.autopilot not in AUTOPILOTS:
            raise InputError(
                f"autopilot must be one of {', '.join(AUTOPILOTS)}, got {self.autopilot!r}", where="--autopilot"
            )
        for name in ("sysid", "pad_sysid"):
            v = getattr(self, name)
            if not 1 <= v <= 255:
                raise InputError(f"a system id is 1 to 255, got {v}", where=f"--{name.replace('_', '-')}")
        if self.pad_sysid == self.sysid:
            raise InputError("the pad unit needs its own system id (not the vehicle's)", where="--pad-sysid")
        if not 0 <= self.detector_compid <= 255 or self.detector_compid == AUTOPILOT_COMPID:
            raise InputError(
                "the detector's component id is 0-255 and not the autopilot's (1)", where="detector_compid"
            )
        for name in ("clock_offset", "pad_clock_offset"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and 0.0 <= v <= MAX_CLOCK_OFFSET):
                raise InputError(f"must be 0 to {MAX_CLOCK_OFFSET:g} s, got {v!r}", where=f"--{name.replace('_', '-')}")
        if self.duration is not None and not (math.isfinite(self.duration) and self.duration > 0):
            raise InputError(f"must be > 0, got {self.duration!r}", where="--duration")
        for name in ("state_rate", "timesync_rate"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 1000):
                raise InputError(f"must be a rate in (0, 1000] Hz, got {v!r}", where=name)
        if not (math.isfinite(self.spoof_rate) and 0 <= self.spoof_rate <= 1000):
            raise InputError(f"must be 0 to 1000 Hz, got {self.spoof_rate!r}", where="--spoof-rate")
        if not (math.isfinite(self.start_delay) and 0 <= self.start_delay <= 60):
            raise InputError(f"must be 0 to 60 s, got {self.start_delay!r}", where="start_delay")
        if not (math.isfinite(self.wait) and 0 <= self.wait <= 3600):
            raise InputError(f"must be 0 to 3600 s, got {self.wait!r}", where="--wait")
        if self.cut is not None:
            a, b = (float(x) for x in self.cut)
            if not (math.isfinite(a) and math.isfinite(b) and a >= 0 and b > 0):
                raise InputError(
                    f"a cut is START,LENGTH with START >= 0 and LENGTH > 0, got {self.cut!r}", where="--cut"
                )
            object.__setattr__(self, "cut", (a, b))
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise InputError(f"a signing key has 32 bytes, got {len(self.signing_key)}", where="--signing-key")

    @property
    def run_duration(self) -> float:
        d = float(self.scenario.duration)
        return min(d, self.duration) if self.duration is not None else d

    @property
    def settle_time(self) -> float:
        return self.settle if self.settle is not None else min(10.0, self.run_duration / 2.0)


# ------------------------------------------------------------------------------------------ small maths


def quat_from_rot(R: Array) -> tuple[float, float, float, float]:
    """Unit quaternion ``(w, x, y, z)`` of the rotation matrix ``R`` (Shepperd's method, ``w >= 0``)."""
    import numpy as np

    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)
    n = math.sqrt(sum(x * x for x in q))
    sign = 1.0 if q[0] >= 0 else -1.0
    return (sign * q[0] / n, sign * q[1] / n, sign * q[2] / n, sign * q[3] / n)


def rot_from_quat(q: Any) -> Array:
    """Rotation matrix of the quaternion ``(w, x, y, z)`` (normalised here)."""
    import numpy as np

    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def target_relative_fields(
    xi_true: Array, bearing: Array, normal: Array, Rt_true: Array, p_BC: Array, bearing_noise: float
) -> dict[str, Any] | None:
    """The detector's ``TARGET_RELATIVE`` content for one vision sample (None when the bearing is missing).

    ``(x, y, z) = -(r b - p_BC)``: the pad centre from the IMU in FRD, from the measured bearing ``b`` of the
    camera centre and the true range ``r = |xi + p_BC|`` (eq. bearing).  ``q_target`` is ``R^T`` (pad frame ->
    FRD) turned by the smallest rotation taking its third column, the true ``eta``, onto the measured normal,
    so that the bridge reads back exactly the measured normal (eq. eta_output)."""
    import numpy as np

    from ..lie import rotation_between

    if not np.all(np.isfinite(bearing)):
        return None
    r = float(np.linalg.norm(xi_true + p_BC))
    xi_meas = r * bearing - p_BC
    if np.all(np.isfinite(normal)):
        M = rotation_between(Rt_true[:, 2], normal) @ Rt_true
        q = quat_from_rot(M)
    else:
        q = (0.0, 0.0, 0.0, 0.0)
    s = max(r * bearing_noise, 1e-3)
    return {"xyz": (-xi_meas).tolist(), "q": q, "pos_std": (s, s, s)}


# ------------------------------------------------------------------------------------------ TIMESYNC


@dataclass
class ClockView:
    """The emulator's view of the remote (bridge) clock from the TIMESYNC round trips it originates.

    Each reply gives ``offset = tc1 - (ts1 + t_rx) / 2`` (remote minus local, ns; exact when the two legs take
    equally long) and its round trip ``t_rx - ts1``.  The estimate is the median offset of the replies whose
    round trip is within 1.5x (+ 50 us) of the fastest one in the last :data:`TIMESYNC_WINDOW`: slow round
    trips are the asymmetric ones."""

    samples: list[tuple[int, int]] = field(default_factory=list)  # (rtt_ns, offset_ns)
    pending: dict[int, None] = field(default_factory=dict)

    def request(self, t_ns: int) -> None:
        self.pending[t_ns] = None
        while len(self.pending) > 256:
            self.pending.pop(next(iter(self.pending)))

    def reply(self, tc1: int, ts1: int, t_rx_ns: int) -> bool:
        if ts1 not in self.pending:
            return False
        del self.pending[ts1]
        rtt = t_rx_ns - ts1
        if rtt < 0:
            return False
        self.samples.append((rtt, tc1 - (ts1 + t_rx_ns) // 2))
        del self.samples[:-TIMESYNC_WINDOW]
        return True

    @property
    def offset_ns(self) -> int | None:
        if not self.samples:
            return None
        best = min(r for r, _ in self.samples)
        good = sorted(o for r, o in self.samples if r <= 1.5 * best + 50_000)
        return good[len(good) // 2]

    @property
    def rtt_ns(self) -> int | None:
        return min(r for r, _ in self.samples) if self.samples else None


# ------------------------------------------------------------------------------------------ scores


@dataclass(frozen=True)
class Scores:
    """What the emulator measured.  Errors in metres, times in milliseconds; ``None`` where nothing was received."""

    autopilot: str
    scenario: str
    duration_s: float
    settle_s: float
    clock_offset_s: float
    sent: dict[str, int]
    received: dict[str, int]
    outputs_scored: int
    outputs_unmapped: int  #: outputs whose stamp could not be mapped (no TIMESYNC yet) or fell outside the run
    position_error_m: dict[str, float] | None
    stamp_error_ms: dict[str, float] | None
    latency_ms: dict[str, float] | None
    attitude_error_deg: dict[str, float] | None
    timesync_offset_s: float | None  #: bridge clock minus autopilot clock, as the emulator estimated it
    timesync_rtt_ms: float | None
    first_output_s: float | None  #: scenario time of the first output received
    cut: dict[str, Any] | None
    health: dict[str, float]
    samples: dict[str, list[float]] | None = None
    interrupted: bool = False  #: stopped early (Ctrl-C, SIGTERM, :meth:`Emulator.stop`)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def summary(self) -> str:
        def f(d: dict[str, float] | None, k: str, fmt: str = ".4g") -> str:
            return "-" if not d or d.get(k) is None else format(d[k], fmt)

        pe, se, la = self.position_error_m, self.stamp_error_ms, self.latency_ms
        lines = [
            f"sim-vehicle {self.scenario} ({self.autopilot}): {self.duration_s:g} s, clock offset "
            f"{self.clock_offset_s:g} s; sent {self.sent}; received {self.received}",
            f"  outputs scored {self.outputs_scored} (unmapped {self.outputs_unmapped}) after t = {self.settle_s:g} s",
            f"  position error [m]: rms {f(pe, 'rms')}  p50 {f(pe, 'p50')}  p95 {f(pe, 'p95')}  max {f(pe, 'max')}",
            f"  stamp error [ms]: p50 {f(se, 'p50')}  p99 |.| {f(se, 'p99_abs')}   "
            f"latency (round trip) [ms]: p50 {f(la, 'p50')}  p99 {f(la, 'p99')}",
            f"  TIMESYNC: bridge - autopilot = "
            f"{'-' if self.timesync_offset_s is None else format(self.timesync_offset_s, '.6f')} s, "
            f"best rtt {'-' if self.timesync_rtt_ms is None else format(self.timesync_rtt_ms, '.3f')} ms",
        ]
        if self.cut is not None:
            lines.append(f"  link cut: {self.cut}")
        return "\n".join(lines)


def _stats(x: Array) -> dict[str, float] | None:
    import numpy as np

    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return None
    a = np.abs(x)
    return {
        "n": float(x.size),
        "mean": float(np.mean(x)),
        "rms": float(np.sqrt(np.mean(x * x))),
        "p50": float(np.percentile(x, 50)),
        "p95": float(np.percentile(x, 95)),
        "p99": float(np.percentile(x, 99)),
        "p99_abs": float(np.percentile(a, 99)),
        "max": float(np.max(x)),
        "min": float(np.min(x)),
    }


# ------------------------------------------------------------------------------------------ the emulator


@dataclass(frozen=True)
class _Plan:
    """Every message the run sends, precomputed: events sorted by their emission time (scenario seconds)."""

    t_emit: Array  # (E,)
    kind: Array  # (E,) 0 UAV IMU, 1 pad IMU, 2 vehicle state, 3 vision
    index: Array  # (E,) row in the stream of that kind
    data: Any  # SimData
    Q_B: Array
    p_B: Array
    v_B: Array
    t_T: Array
    vision: list[dict[str, Any] | None]


def _plan(cfg: EmulatorConfig) -> _Plan:
    import numpy as np

    sc = cfg.scenario
    dur = cfg.run_duration
    if dur < sc.duration:
        sc = dataclasses.replace(sc, duration=dur)
    d = sc.simulate(cfg.seed)
    ku = sc.uav.sample(d.t)
    n = len(d.t)
    t_T = d.t if d.t_T is None else d.t_T
    t_T_emit = t_T if d.t_T_arrival is None else d.t_T_arrival
    m = len(d.t_vis)
    t_vis_emit = d.t_vis if d.t_vis_arrival is None else d.t_vis_arrival
    # vision truth at the capture times
    kv, kt = sc.uav.sample(d.t_vis), sc.target.sample(d.t_vis)
    from ..sim.sensors import relative_truth

    Rv, xiv, _ = relative_truth(kv, kt)
    p_BC = np.asarray(d.p_BC, dtype=float)
    sigma_b = float(sc.sensors.bearing_noise)
    vision = [target_relative_fields(xiv[j], d.bearing[j], d.normal[j], Rv[j].T, p_BC, sigma_b) for j in range(m)]
    state_every = max(1, int(round(sc.sensors.imu_rate / cfg.state_rate)))
    st_idx = np.arange(0, n, state_every)
    t_emit = np.concatenate([d.t, t_T_emit, d.t[st_idx], t_vis_emit])
    kind = np.concatenate([np.zeros(n), np.ones(len(t_T)), np.full(len(st_idx), 2), np.full(m, 3)]).astype(np.int8)
    index = np.concatenate([np.arange(n), np.arange(len(t_T)), st_idx, np.arange(m)])
    order = np.lexsort((kind, t_emit))  # by time, then UAV IMU < pad IMU < state < vision
    return _Plan(
        t_emit=t_emit[order],
        kind=kind[order],
        index=index[order],
        data=d,
        Q_B=ku.Q,
        p_B=ku.p,
        v_B=ku.v,
        t_T=t_T,
        vision=vision,
    )


@dataclass
class _Output:
    arrival_s: float  # scenario time of arrival (emulator clock)
    stamp_us: int
    frame: int
    xyz: tuple[float, float, float]
    q: tuple[float, float, float, float] | None
    last_sent: int  # index of the latest UAV IMU sample sent before the arrival (-1: none)
    kind: str


class Emulator:
    """The running emulator (one thread).  ``run()`` plays the whole scenario and returns the :class:`Scores`."""

    def __init__(self, cfg: EmulatorConfig, *, log: Callable[[str], None] | None = None) -> None:
        import numpy as np

        from .link import dialect, open_link

        self.cfg = cfg
        self.log = log or (lambda s: None)
        self.d = dialect()
        self.plan = _plan(cfg)
        self.link = open_link(
            cfg.url, source_system=cfg.sysid, source_component=AUTOPILOT_COMPID, signing_key=cfg.signing_key
        )
        self.spoof_link = (
            open_link(cfg.url, source_system=cfg.sysid, source_component=AUTOPILOT_COMPID)
            if cfg.spoof_rate > 0
            else None
        )
        self.clock = ClockView()
        self.sent: dict[str, int] = {}
        self.received: dict[str, int] = {}
        self.outputs: list[_Output] = []
        self.health: dict[str, float] = {}
        self._m0 = time.monotonic_ns()
        self._last_imu = -1  # index of the latest UAV IMU sample sent
        #: when each UAV IMU sample was sent (scenario seconds; NaN: not sent, e.g. in a cut)
        self._imu_sent_at = np.full(len(self.plan.data.t), np.nan)
        self._own = {(cfg.sysid, AUTOPILOT_COMPID), (cfg.sysid, cfg.detector_compid), (cfg.pad_sysid, AUTOPILOT_COMPID)}
        self._cut_received = 0
        self.interrupted = False
        #: boot time of the scenario's t = 0 [s]: start_delay after the bridge answered (see :meth:`wait_bridge`)
        self._start_s = cfg.start_delay
        self.bridge_seen = False
        self._stop_asked = False

    def stop(self) -> None:
        """Ask :meth:`run` to end at its next turn (signal- and thread-safe: it only sets a flag)."""
        self._stop_asked = True

    # -------------------------------------------------------------------------------- clocks
    def boot_ns(self) -> int:
        """Nanoseconds since the emulator started (its boot clock)."""
        return time.monotonic_ns() - self._m0

    def _ap_ns(self, boot_ns: int) -> int:
        return boot_ns + int(round(self.cfg.clock_offset * 1e9))

    def _pad_offset(self) -> float:
        return self.cfg.clock_offset if self.cfg.pad_clock_offset is None else self.cfg.pad_clock_offset

    def _scenario_s(self, boot_ns: int) -> float:
        return boot_ns * 1e-9 - self._start_s

    def _ap_us_of(self, t_scn: float, offset: float | None = None) -> int:
        off = self.cfg.clock_offset if offset is None else offset
        return int(round((t_scn + self._start_s + off) * 1e6))

    # -------------------------------------------------------------------------------- sending
    def _send(self, name: str, msg: Any, sysid: int | None = None, compid: int = AUTOPILOT_COMPID) -> None:
        mav = self.link.mav
        s0, c0 = mav.srcSystem, mav.srcComponent
        mav.srcSystem, mav.srcComponent = sysid or self.cfg.sysid, compid
        try:
            self.link.send(msg)
        finally:
            mav.srcSystem, mav.srcComponent = s0, c0
        self.sent[name] = self.sent.get(name, 0) + 1

    def _emit(self, kind: int, i: int, now_s: float) -> None:
        d, m = self.plan.data, self.d
        if kind == 0:
            w, a = d.omega_B[i], d.a_B[i]
            # PX4 stamps the sample time; ArduPilot the time it sends the message
            stamp = self._ap_us_of(float(d.t[i]) if self.cfg.autopilot == "px4" else now_s)
            msg = m.MAVLink_highres_imu_message(stamp, *a, *w, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, IMU_FIELDS, 0)
            self._send("HIGHRES_IMU", msg)
            self._last_imu = i
            self._imu_sent_at[i] = now_s
        elif kind == 1:
            w, a = d.omega_T[i], d.a_T[i]
            msg = m.MAVLink_highres_imu_message(
                self._ap_us_of(float(self.plan.t_T[i]), self._pad_offset()),
                *a,
                *w,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                IMU_FIELDS,
                0,
            )
            self._send("PAD_HIGHRES_IMU", msg, sysid=self.cfg.pad_sysid)
        elif kind == 2:
            t_ms = self._ap_us_of(float(d.t[i])) // 1000
            q = quat_from_rot(self.plan.Q_B[i])
            w = d.omega_B[i]
            self._send("ATTITUDE_QUATERNION", m.MAVLink_attitude_quaternion_message(t_ms, *q, *w, (0, 0, 0, 0)))
            p, v = self.plan.p_B[i], self.plan.v_B[i]
            self._send("LOCAL_POSITION_NED", m.MAVLink_local_position_ned_message(t_ms, *p, *v))
        else:
            f = self.plan.vision[i]
            if f is None:
                return
            msg = m.MAVLink_target_relative_message(
                self._ap_us_of(float(d.t_vis[i])),
                0,
                m.TARGET_OBS_FRAME_BODY_FRD,
                *f["xyz"],
                f["pos_std"],
                max(float(self.cfg.scenario.sensors.normal_noise), 0.01),
                f["q"],
                (0.0, 0.0, 0.0, 0.0),
                m.LANDING_TARGET_TYPE_VISION_FIDUCIAL,
            )
            self._send("TARGET_RELATIVE", msg, compid=self.cfg.detector_compid)

    def _heartbeat(self) -> None:
        m = self.d
        ap = m.MAV_AUTOPILOT_PX4 if self.cfg.autopilot == "px4" else m.MAV_AUTOPILOT_ARDUPILOTMEGA
        self._send("HEARTBEAT", m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, ap, 0, 0, m.MAV_STATE_ACTIVE, 3))
        self._send(
            "HEARTBEAT",
            m.MAVLink_heartbeat_message(m.MAV_TYPE_GENERIC, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3),
            sysid=self.cfg.pad_sysid,
        )

    def _spoof(self, t_scn: float) -> None:
        """An unsigned HIGHRES_IMU claiming to come from the autopilot, with absurd values (30 m/s^2, 3 rad/s):
        fused, it would wreck the estimate."""
        assert self.spoof_link is not None
        msg = self.d.MAVLink_highres_imu_message(
            self._ap_us_of(t_scn), 30.0, -30.0, 0.0, 3.0, -3.0, 3.0, 0, 0, 0, 0, 0, 0, 0, IMU_FIELDS, 0
        )
        self.spoof_link.send(msg)
        self.sent["SPOOFED_HIGHRES_IMU"] = self.sent.get("SPOOFED_HIGHRES_IMU", 0) + 1

    # -------------------------------------------------------------------------------- receiving
    def _handle(self, msg: Any, boot_ns: int) -> None:
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        if key in self._own:
            return
        name = msg.get_type()
        self.received[name] = self.received.get(name, 0) + 1
        if name == "TIMESYNC":
            if msg.tc1 == 0:  # a request: answer at once, for every clock the emulator plays
                self._send("TIMESYNC", self.d.MAVLink_timesync_message(self._ap_ns(self.boot_ns()), msg.ts1))
                if self.cfg.pad_clock_offset is not None and self.cfg.pad_clock_offset != self.cfg.clock_offset:
                    pad_ns = self.boot_ns() + int(round(self.cfg.pad_clock_offset * 1e9))
                    self._send("TIMESYNC", self.d.MAVLink_timesync_message(pad_ns, msg.ts1), sysid=self.cfg.pad_sysid)
            else:
                self.clock.reply(int(msg.tc1), int(msg.ts1), self._ap_ns(boot_ns))
            return
        if name == "NAMED_VALUE_FLOAT":
            nm = msg.name.decode() if isinstance(msg.name, bytes) else str(msg.name)
            self.health[nm.rstrip("\x00")] = float(msg.value)
            return
        if name not in ("LANDING_TARGET", "TARGET_RELATIVE"):
            return
        if name == "LANDING_TARGET":
            if not msg.position_valid:
                return
            stamp = int(msg.time_usec)
            q = tuple(float(v) for v in msg.q)
            frame = int(msg.frame)
        else:
            stamp = int(msg.timestamp)
            q = tuple(float(v) for v in msg.q_target)
            frame = int(msg.frame)
        self.outputs.append(
            _Output(
                arrival_s=self._scenario_s(boot_ns),
                stamp_us=stamp,
                frame=frame,
                xyz=(float(msg.x), float(msg.y), float(msg.z)),
                q=q if any(q) else None,  # type: ignore[arg-type]
                last_sent=self._last_imu,
                kind=name,
            )
        )

    # -------------------------------------------------------------------------------- the loop
    def wait_bridge(self, timeout: float) -> bool:
        """Send TIMESYNC requests (10 Hz) and heartbeats until the bridge answers one or ``timeout`` s pass;
        answer its own requests meanwhile.  The scenario then starts ``start_delay`` s later (the boot clock
        keeps running: the TIMESYNC samples stay valid).  True if the bridge answered."""
        from .link import wait_readable

        t_end = self.boot_ns() * 1e-9 + timeout
        next_ts = next_hb = 0.0
        while self.clock.offset_ns is None and not self._stop_asked:
            now = self.boot_ns() * 1e-9
            if now >= t_end:
                break
            if now >= next_ts:
                t_ns = self._ap_ns(self.boot_ns())
                self.clock.request(t_ns)
                self._send("TIMESYNC", self.d.MAVLink_timesync_message(0, t_ns))
                next_ts = now + 0.1
            if now >= next_hb:
                self._heartbeat()
                next_hb = now + 1.0
            msgs = self.link.recv()
            rb = self.boot_ns()
            for msg in msgs:
                self._handle(msg, rb)
            wait_readable([self.link], 0.02)
        self.bridge_seen = self.clock.offset_ns is not None
        self._start_s = self.boot_ns() * 1e-9 + self.cfg.start_delay
        return self.bridge_seen

    def run(self) -> Scores:
        from .link import wait_readable

        cfg, plan = self.cfg, self.plan
        if cfg.wait > 0 and not self.wait_bridge(cfg.wait):
            self.log(f"sim-vehicle: no TIMESYNC answer in {cfg.wait:g} s: starting anyway")
        dur = cfg.run_duration
        end_s = float(plan.t_emit[-1]) + LINGER_S if len(plan.t_emit) else dur + LINGER_S
        cut_a, cut_b = (cfg.cut[0], cfg.cut[0] + cfg.cut[1]) if cfg.cut else (math.inf, math.inf)
        ts_period = 1.0 / cfg.timesync_rate
        spoof_period = 1.0 / cfg.spoof_rate if cfg.spoof_rate > 0 else math.inf
        next_ts, next_hb = -cfg.start_delay, -cfg.start_delay
        next_spoof = 0.0 if self.spoof_link is not None else math.inf
        i, n_ev = 0, len(plan.t_emit)
        t_emit, kinds, index = plan.t_emit, plan.kind, plan.index
        skipped = 0
        self.interrupted = False
        try:
            while True:
                b = self.boot_ns()
                now = self._scenario_s(b)
                if now >= end_s or self._stop_asked:
                    self.interrupted = self._stop_asked
                    break
                in_cut = cut_a <= now < cut_b
                while i < n_ev and t_emit[i] <= now:
                    if in_cut or cut_a <= t_emit[i] < cut_b:
                        skipped += 1
                    else:
                        self._emit(int(kinds[i]), int(index[i]), now)
                    i += 1
                if not in_cut:
                    if now >= next_ts:
                        t_ns = self._ap_ns(self.boot_ns())
                        self.clock.request(t_ns)
                        self._send("TIMESYNC", self.d.MAVLink_timesync_message(0, t_ns))
                        next_ts = now + ts_period
                    if now >= next_hb:
                        self._heartbeat()
                        next_hb = now + 1.0
                    if now >= next_spoof and now <= dur:
                        self._spoof(now)
                        next_spoof = now + spoof_period
                msgs = self.link.recv()
                if in_cut:  # the link is down: what arrives is lost
                    self._cut_received += len(msgs)
                else:
                    rb = self.boot_ns()
                    for msg in msgs:
                        self._handle(msg, rb)
                if self.spoof_link is not None:
                    self.spoof_link.recv()  # drained and ignored
                nxt = min(
                    float(t_emit[i]) if i < n_ev else end_s,
                    next_ts if not in_cut else cut_b,
                    end_s,
                )
                wait = nxt - self._scenario_s(self.boot_ns())
                if wait > 0:
                    links = [self.link] + ([self.spoof_link] if self.spoof_link else [])
                    wait_readable(links, min(wait, 0.05))
        finally:
            self.link.close()
            if self.spoof_link is not None:
                self.spoof_link.close()
        self.sent["skipped_in_cut"] = skipped
        return self.scores()

    # -------------------------------------------------------------------------------- scoring
    def _truth(self, t: Array) -> tuple[Array, Array, Array, Array, Array]:
        """``xi``, ``p_T``, ``p_B``, ``Q_B`` and ``R^T`` at scenario times ``t`` (closed form)."""
        import numpy as np

        from ..sim.sensors import relative_truth

        sc = self.cfg.scenario
        ku, kt = sc.uav.sample(t), sc.target.sample(t)
        R, xi, _ = relative_truth(ku, kt)
        return xi, kt.p, ku.p, ku.Q, np.swapaxes(R, -1, -2)

    def _reflected(self, t: float, last_sent: int) -> int:
        """The UAV IMU sample an output stamped ``t`` (scenario s) reflects: among the samples sent before it
        arrived (causality), the one nearest ``t``; the latest of them when ``t`` is later still (a stamp in
        the future of everything sent).  Exact while the stamp error is below half the IMU period; a larger
        error is read modulo the period, except ahead of the latest sample sent.  -1 if nothing was sent."""
        import numpy as np

        if last_sent < 0:
            return -1
        ts = self.plan.data.t
        if t >= ts[last_sent]:
            return last_sent
        k = int(np.searchsorted(ts, t, side="left", sorter=None))
        k = min(max(k, 1), last_sent)
        if abs(ts[k - 1] - t) <= abs(ts[k] - t):
            k -= 1
        while k > 0 and not np.isfinite(self._imu_sent_at[k]):  # not sent (a cut): an earlier one
            k -= 1
        return k

    def _truth_of(self, o: _Output, xi: Array, p_T: Array, p_B: Array) -> Array:
        """The true value of what output ``o`` reports, by its message and frame."""
        d = self.d
        if o.kind == "LANDING_TARGET" and o.frame == d.MAV_FRAME_LOCAL_NED:
            return p_T  # the target's position in the vehicle's local NED frame (PX4's landing_target_pose)
        if o.kind == "TARGET_RELATIVE" and o.frame == d.TARGET_OBS_FRAME_LOCAL_NED:
            return p_T
        if o.kind == "TARGET_RELATIVE" and o.frame == d.TARGET_OBS_FRAME_LOCAL_OFFSET_NED:
            return p_T - p_B
        return -xi  # BODY_FRD (LANDING_TARGET MAV_FRAME_BODY_FRD, TARGET_OBS_FRAME_BODY_FRD): pad from the vehicle

    def map_stamp(self, stamp_us: int, arrival_s: float) -> float | None:
        """Scenario time an output claims: arrival for ArduPilot; else its stamp on the autopilot's clock (an
        epoch stamp is the bridge's clock, mapped through the emulator's TIMESYNC view)."""
        if self.cfg.autopilot == "ardupilot":
            return arrival_s
        if stamp_us >= EPOCH_US:
            off = self.clock.offset_ns
            if off is None:
                return None
            ap_us = stamp_us - off / 1000.0
        else:
            ap_us = float(stamp_us)
        return ap_us * 1e-6 - self.cfg.clock_offset - self._start_s

    def scores(self) -> Scores:
        import numpy as np

        cfg = self.cfg
        dur = cfg.run_duration
        rows: list[tuple[float, float, float, float, _Output]] = []
        unmapped = 0
        for o in self.outputs:
            t = self.map_stamp(o.stamp_us, o.arrival_s)
            if t is None or not (0.0 <= t <= dur + LINGER_S):
                unmapped += 1
                continue
            k = self._reflected(t, o.last_sent)
            ref = float(self.plan.data.t[k]) if k >= 0 else math.nan
            rows.append((t, o.arrival_s, ref, float(self._imu_sent_at[k]) if k >= 0 else math.nan, o))
        first = min((r[1] for r in rows), default=None)
        err = np.full(len(rows), np.nan)
        att = np.full(len(rows), np.nan)
        inside = [k for k, r in enumerate(rows) if r[0] <= dur]
        if inside:
            from ..lie import angle

            ts = np.array([rows[k][0] for k in inside])
            xi, p_T, p_B, _, Rt = self._truth(ts)
            for j, k in enumerate(inside):
                o = rows[k][4]
                err[k] = float(np.linalg.norm(np.asarray(o.xyz) - self._truth_of(o, xi[j], p_T[j], p_B[j])))
                if o.q is not None and o.kind == "TARGET_RELATIVE" and o.frame == self.d.TARGET_OBS_FRAME_BODY_FRD:
                    att[k] = float(np.degrees(angle(rot_from_quat(o.q).T @ Rt[j])))
        t_all = np.array([r[0] for r in rows])
        settled = (t_all >= cfg.settle_time) & (t_all <= dur) if rows else np.zeros(0, dtype=bool)
        scored = [rows[k] for k in np.nonzero(settled)[0]]
        pos_err = err[settled] if rows else err
        att_err = att[settled & np.isfinite(att)] if rows else att
        # stamps and latency while the scenario plays (after it, no IMU arrives for the bridge to reflect)
        good = [r for r in rows if np.isfinite(r[2]) and np.isfinite(r[3]) and r[1] <= dur]
        stamp_err = [] if cfg.autopilot == "ardupilot" else [(r[0] - r[2]) * 1e3 for r in good]
        latency = [(r[1] - r[3]) * 1e3 for r in good]
        off = self.clock.offset_ns
        rtt = self.clock.rtt_ns
        cut = None
        if cfg.cut is not None:
            a, b = cfg.cut[0], cfg.cut[0] + cfg.cut[1]
            after = [r[1] for r in rows if r[1] >= b]
            before = [r[1] for r in rows if r[1] < a]
            cut = {
                "start_s": a,
                "end_s": b,
                "outputs_before": len(before),
                "outputs_after": len(after),
                "resumed": bool(after),
                "resume_delay_s": (min(after) - b) if after else None,
                "lost_while_cut": self._cut_received,
            }
        samples = None
        if cfg.keep_samples:
            samples = {
                "t_mapped_s": [r[0] for r in rows],
                "t_arrival_s": [r[1] for r in rows],
                "t_ref_s": [r[2] for r in rows],
                "x": [r[4].xyz[0] for r in rows],
                "y": [r[4].xyz[1] for r in rows],
                "z": [r[4].xyz[2] for r in rows],
                "frame": [float(r[4].frame) for r in rows],
                "error_m": err.tolist(),
            }
        return Scores(
            autopilot=cfg.autopilot,
            scenario=str(cfg.scenario.name),
            duration_s=dur,
            settle_s=cfg.settle_time,
            clock_offset_s=cfg.clock_offset,
            sent=dict(self.sent),
            received=dict(self.received),
            outputs_scored=len(scored),
            outputs_unmapped=unmapped,
            position_error_m=_stats(pos_err),
            stamp_error_ms=_stats(np.array(stamp_err)),
            latency_ms=_stats(np.array(latency)),
            attitude_error_deg=_stats(att_err),
            timesync_offset_s=None if off is None else off * 1e-9,
            timesync_rtt_ms=None if rtt is None else rtt * 1e-6,
            first_output_s=first,
            cut=cut,
            health=dict(self.health),
            samples=samples,
            interrupted=self.interrupted,
        )


# ------------------------------------------------------------------------------------------ command line


def _float(name: str, lo: float, hi: float) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text[:40]!r}") from None
        if not (math.isfinite(v) and lo <= v <= hi):
            raise argparse.ArgumentTypeError(f"{name} must be {lo:g} to {hi:g}, got {text[:40]!r}")
        return v

    parse.__name__ = name
    return parse


def _int(name: str, lo: int, hi: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        s = text.strip()
        if not s.isascii() or not s.isdigit() or len(s) > 20 or not lo <= int(s) <= hi:
            raise argparse.ArgumentTypeError(f"{name} must be an integer from {lo} to {hi}, got {text[:40]!r}")
        return int(s)

    parse.__name__ = name
    return parse


def _cut(text: str) -> tuple[float, float]:
    parts = text.split(",")
    try:
        a, b = (float(x) for x in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--cut is START,LENGTH in seconds, got {text[:40]!r}") from None
    if not (math.isfinite(a) and math.isfinite(b) and a >= 0 and b > 0):
        raise argparse.ArgumentTypeError(f"--cut is START,LENGTH with START >= 0 and LENGTH > 0, got {text[:40]!r}")
    return a, b


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``relnav sim-vehicle`` (the parser is created by :mod:`relnav.live.command`)."""
    parser.add_argument(
        "--scenario",
        metavar="NAME|FILE",
        default="paper-cascade",
        help="built-in scenario (relnav scenarios) or a TOML file",
    )
    parser.add_argument(
        "--connect", metavar="URL", required=True, help="udpout:HOST:PORT (to a relnav live on udpin), udpin:, tcp:"
    )
    parser.add_argument("--autopilot", choices=AUTOPILOTS, default="px4", help="which autopilot to play (default px4)")
    parser.add_argument(
        "--sysid", metavar="N", type=_int("--sysid", 1, 255), default=1, help="the vehicle's system id (default 1)"
    )
    parser.add_argument(
        "--pad-sysid",
        metavar="N",
        type=_int("--pad-sysid", 1, 255),
        default=2,
        help="the pad unit's system id (default 2)",
    )
    parser.add_argument(
        "--clock-offset",
        metavar="S",
        type=_float("--clock-offset", 0.0, MAX_CLOCK_OFFSET),
        default=0.0,
        help="seconds added to the autopilot's boot clock (e.g. 1000: it booted long ago)",
    )
    parser.add_argument(
        "--pad-clock-offset",
        metavar="S",
        type=_float("--pad-clock-offset", 0.0, MAX_CLOCK_OFFSET),
        default=None,
        help="the pad unit's own clock offset (default: the autopilot's clock)",
    )
    parser.add_argument(
        "--duration",
        metavar="S",
        type=_float("--duration", 1e-3, 1e6),
        default=None,
        help="seconds of the scenario to play",
    )
    parser.add_argument(
        "--seed", metavar="N", type=_int("--seed", 0, 2**63 - 1), default=None, help="sensor noise seed"
    )
    parser.add_argument(
        "--imu-rate", metavar="HZ", type=_float("--imu-rate", 1.0, 2000.0), default=None, help="IMU rate [Hz]"
    )
    parser.add_argument(
        "--vision-rate", metavar="HZ", type=_float("--vision-rate", 0.1, 500.0), default=None, help="detector rate [Hz]"
    )
    parser.add_argument(
        "--state-rate",
        metavar="HZ",
        type=_float("--state-rate", 1.0, 1000.0),
        default=50.0,
        help="ATTITUDE_QUATERNION and LOCAL_POSITION_NED rate [Hz] (default 50)",
    )
    parser.add_argument(
        "--settle",
        metavar="S",
        type=_float("--settle", 0.0, 1e6),
        default=None,
        help="score from this scenario time on [s]",
    )
    parser.add_argument(
        "--signing-key", metavar="FILE", default=None, help="sign with this 32-byte key (raw or 64 hex digits)"
    )
    parser.add_argument(
        "--spoof-rate",
        metavar="HZ",
        type=_float("--spoof-rate", 0.0, 1000.0),
        default=0.0,
        help="also send unsigned, absurd HIGHRES_IMU as the autopilot at this rate [Hz] (signing tests)",
    )
    parser.add_argument("--cut", type=_cut, default=None, metavar="START,LENGTH", help="cut the link for a while [s]")
    parser.add_argument(
        "--wait",
        metavar="S",
        type=_float("--wait", 0.0, 3600.0),
        default=60.0,
        help="wait up to S s for the bridge to answer TIMESYNC before starting (default 60; 0: start at once)",
    )
    parser.add_argument("--scores", default=None, metavar="FILE.json", help="write the scores here")
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")


def config_from_args(args: argparse.Namespace) -> EmulatorConfig:
    """The :class:`EmulatorConfig` of parsed ``sim-vehicle`` options (InputError on bad values)."""
    from ..sim import scenarios
    from .link import check_url, read_signing_key

    check_url(args.connect)
    sc = scenarios.get(args.scenario)
    if args.imu_rate is not None or args.vision_rate is not None:
        try:
            sensors = dataclasses.replace(
                sc.sensors,
                imu_rate=args.imu_rate if args.imu_rate is not None else sc.sensors.imu_rate,
                vision_rate=args.vision_rate if args.vision_rate is not None else sc.sensors.vision_rate,
            )
        except ValueError as e:
            raise InputError(str(e), where="--imu-rate/--vision-rate") from None
        sc = dataclasses.replace(sc, sensors=sensors)
    key = read_signing_key(args.signing_key) if args.signing_key else None
    return EmulatorConfig(
        scenario=sc,
        url=args.connect,
        autopilot=args.autopilot,
        sysid=args.sysid,
        pad_sysid=args.pad_sysid,
        clock_offset=args.clock_offset,
        pad_clock_offset=args.pad_clock_offset,
        duration=args.duration,
        seed=args.seed,
        state_rate=args.state_rate,
        settle=args.settle,
        signing_key=key,
        spoof_rate=args.spoof_rate,
        cut=args.cut,
        wait=args.wait,
        keep_samples=args.scores is not None,
    )


class _Signals:
    """SIGINT and SIGTERM ask the emulator to stop (it is then scored on what it received, and the command exits
    0, as ``relnav live`` does) instead of unwinding through it; installed before the emulator is built, so a
    signal during the set-up stops it at once.  The previous handlers come back on exit.  Outside the main
    thread (where Python cannot set handlers) it does nothing."""

    def __init__(self) -> None:
        self.asked = False
        self.emulator: Emulator | None = None
        self._old: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        self.asked = True
        if self.emulator is not None:
            self.emulator.stop()

    def attach(self, emu: Emulator) -> Emulator:
        self.emulator = emu
        if self.asked:
            emu.stop()
        return emu

    def __enter__(self) -> _Signals:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        for sig, h in self._old.items():
            signal.signal(sig, h)


def run_emulator(
    cfg: EmulatorConfig, scores_path: str | Path | None = None, quiet: bool = True, *, signals: _Signals | None = None
) -> Scores:
    """Play ``cfg`` in real time (blocking) and return its scores (also written to ``scores_path`` as JSON)."""
    emu = Emulator(cfg, log=None if quiet else (lambda s: print(s, file=sys.stderr)))
    if signals is not None:
        signals.attach(emu)
    sc = emu.run()
    if scores_path is not None:
        p = Path(scores_path)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(sc.to_dict(), indent=1, allow_nan=True))
        tmp.replace(p)
    if not quiet:
        print(sc.summary())
    return sc


def run(args: argparse.Namespace) -> int:
    """``relnav sim-vehicle``: play the scenario until it ends (or Ctrl-C / SIGTERM: then the scores of what was
    received, exit 0), print and write the scores."""
    with _Signals() as sig:
        cfg = config_from_args(args)
        if not args.quiet:
            print(
                f"sim-vehicle: {cfg.scenario.name} as {cfg.autopilot} (system {cfg.sysid}, pad {cfg.pad_sysid}) on "
                f"{cfg.url} for {cfg.run_duration:g} s, clock offset {cfg.clock_offset:g} s",
                file=sys.stderr,
                flush=True,
            )
        run_emulator(cfg, args.scores, quiet=args.quiet, signals=sig)
    return 0


__all__ = [
    "ClockView",
    "Emulator",
    "EmulatorConfig",
    "Scores",
    "add_arguments",
    "config_from_args",
    "quat_from_rot",
    "rot_from_quat",
    "run",
    "run_emulator",
    "target_relative_fields",
]
