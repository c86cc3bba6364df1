"""The running ``relnav live`` bridge: autopilot IMU + pad IMU + vision in, the streaming observer, outputs out.

One thread runs the loop (:meth:`Bridge.run`); a camera runs in its own process (:mod:`.camera`), so that
detection never holds the IMU path (a thread would share the interpreter lock).  Per iteration:

1. wait until a link is readable (or the next periodic task is due);
2. read every message available: a TIMESYNC request is answered *at once* (PX4 drops replies with a round trip
   over 10 ms); IMU samples are mapped to the bridge clock (TIMESYNC, :mod:`.timesync`) and given to the
   streaming observer (:mod:`relnav.observers.streaming`) in arrival order; vision is fused at its capture time
   (late samples are replayed exactly by the observer);
3. periodic tasks: the output for the autopilot (``--rate``, only while ``status.valid``), the health as
   ``NAMED_VALUE_FLOAT``, our own TIMESYNC requests, a HEARTBEAT, the console status line.

One clock: the observer runs on the bridge clock (UNIX epoch at start, then monotonic, in us), relative to the
record's time origin ``t0_us`` (:func:`.record.obs_time`).  Every measurement given to the observer goes through
its record message (:mod:`.record`), written to ``--log`` when given, so that ``relnav estimate FILE.tlog``
replays the run.

Stamps of what is sent: the estimate's time on the bridge clock (PX4 converts it into its own clock through the
TIMESYNC the bridge answers; ArduPilot stamps on arrival, so the output is sent right after it is computed).
"""

from __future__ import annotations

import bisect
import dataclasses
import gc
import json
import math
import re
import resource
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from ..errors import InputError
from . import convert, record
from .link import Link, open_link, wait_readable
from .timesync import TimeSync

Array = np.ndarray

#: a stamp of at least this many us is UNIX epoch time (2001-09-09), below it time since boot (MAVLink's
#: ``time_usec`` convention)
EPOCH_MIN_US = 10**15
#: a source that answers no TIMESYNC within this long is mapped by its arrival times [us] (shorter than the
#: observer's max_delay, so that the UAV IMU does not run so far ahead that the pad IMU is held)
SYNC_WAIT_US = 300_000
#: an output due waits at most this long for the pad IMU to pass a queued detection [us]
PAD_WAIT_US = 20_000
#: queued detections remembered for that wait (the observer holds at most its max_vision_buffer)
MAX_PENDING_VISION = 256
#: nothing is sent once the UAV IMU has been silent this long [us]
STALE_US = 250_000
G = 9.81
AUTOPILOT_COMPONENT = 1
BRIDGE_COMPONENT = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
HEALTH_NAMES = (
    "rn_valid",
    "rn_sig_pos",
    "rn_sig_tlt",
    "rn_obs_tlt",
    "rn_obs_rng",
    "rn_obs_yaw",
    "rn_n_brg",
    "rn_n_nrm",
    "rn_rej",
)
#: per-output and per-sample timings kept for --stats (bounded)
MAX_TIMINGS = 200_000


class BridgeClock:
    """The bridge's clock: UNIX epoch at construction, then ``time.monotonic_ns`` (system-wide on Linux, so a
    camera process given ``(base_ns, mono0_ns)`` reads the same clock)."""

    def __init__(self, base_ns: int | None = None, mono0_ns: int | None = None) -> None:
        self.base_ns = time.time_ns() if base_ns is None else int(base_ns)
        self.mono0_ns = time.monotonic_ns() if mono0_ns is None else int(mono0_ns)

    def ns(self) -> int:
        return self.base_ns + time.monotonic_ns() - self.mono0_ns

    def us(self) -> int:
        return self.ns() // 1000


@dataclass(frozen=True)
class LiveMap:
    """What ``relnav live`` takes from ``--map MAP.toml``: a log map (:mod:`relnav.logs.map`: ``[camera]``,
    ``[pad]``, ``[target_imu]`` R_TI/p_TI) plus an optional ``[noise]`` table (gyro_noise, accel_noise,
    bearing_noise, normal_noise, vision_rate: :func:`relnav.tuning.tuned_gains`)."""

    log_map: Any
    noise: dict[str, float] | None = None

    @property
    def p_BC(self) -> Array:
        return np.asarray(self.log_map.camera.p_BC, float)

    @property
    def R_BC(self) -> Array:
        return np.asarray(self.log_map.camera.R_BC, float)

    @property
    def normal_sigma(self) -> float | None:
        return None if self.noise is None else self.noise.get("normal_noise")


NOISE_KEYS = ("gyro_noise", "accel_noise", "bearing_noise", "normal_noise", "vision_rate")


def load_live_map(path: str | Path | None) -> LiveMap:
    """:class:`LiveMap` of ``path`` (None: defaults)."""
    from ..logs.map import LogMap, parse_map

    if path is None:
        return LiveMap(LogMap())
    from ..errors import ConfigError
    from ..filecheck import read_toml, require_shallow

    p = Path(path)
    doc = read_toml(p, "live map")
    require_shallow(doc, p, "live map")
    noise = doc.pop("noise", None)
    if noise is not None:
        if not isinstance(noise, dict):
            raise ConfigError("expected a table", where=f"{p}: noise")
        bad = [k for k in noise if k not in NOISE_KEYS]
        miss = [k for k in NOISE_KEYS if k not in noise]
        if bad or miss:
            raise ConfigError(
                f"[noise] needs exactly {', '.join(NOISE_KEYS)}" + (f"; unknown: {', '.join(bad)}" if bad else "")
                + (f"; missing: {', '.join(miss)}" if miss else ""),
                where=f"{p}: noise",
            )  # fmt: skip
        for k, v in noise.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 or not math.isfinite(v):
                raise ConfigError(f"must be a number > 0, got {v!r}", where=f"{p}: noise.{k}")
        noise = {k: float(v) for k, v in noise.items()}
    try:
        m = parse_map(doc, p.absolute().parent)
    except ConfigError as e:
        raise ConfigError(e.args[0], where=f"{p}: {e.where}" if e.where else str(p)) from None
    return LiveMap(m, noise)


def observer_gains(observer: str, live_map: LiveMap) -> dict[str, Any]:
    """Constructor overrides: :func:`relnav.tuning.tuned_gains` for the declared noise (else the defaults) and
    the camera's lever arm ``p_BC``."""
    gains: dict[str, Any] = {}
    if live_map.noise is not None:
        from ..tuning import tuned_gains

        gains.update(tuned_gains(observer, **live_map.noise))
    if np.any(live_map.p_BC):
        gains["p_BC"] = tuple(float(x) for x in live_map.p_BC)
    return gains


def _plain(x: Any) -> Any:
    """JSON-able copy (arrays and tuples as lists)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_plain(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


@dataclass(frozen=True)
class LiveConfig:
    """The options of ``relnav live`` (see docs/live.md)."""

    connect: tuple[str, ...]
    baud: int | None = None
    pad: str = "static"  #: static | level | sysid:N
    vision: str = "mavlink"  #: mavlink | camera:SRC
    detector: tuple[int, int | None] | None = None
    autopilot: str = "px4"  #: px4 | ardupilot | px4-vte
    rate: float = 30.0
    observer: str = "cascade"
    map: str | None = None
    log: str | None = None
    signing_key: bytes | None = None
    foxglove: int | None = None
    duration: float | None = None
    system: int = 1
    component: int = BRIDGE_COMPONENT
    stats: str | None = None
    quiet: bool = False
    health_rate: float = 2.0
    timesync_rate: float = 2.0
    imu_rate: float = 200.0
    max_delay: float = 0.5
    #: window [s] of the excitation monitor behind the range / yaw observability of the health (None: off; it
    #: costs ~0.1 ms per IMU sample and ~1 ms per health message)
    excitation: float | None = None
    #: also time the compiled floor of ``relnav bench`` (``bench.compute.floor_step_us``'s kernel) beside each
    #: UAV IMU step, on the same live path (stats ``floor_us``): the step's ratio to it under the same conditions
    time_floor: bool = False

    def __post_init__(self) -> None:
        if not self.connect:
            raise InputError("give at least one --connect URL", where="--connect")
        if self.autopilot not in ("px4", "ardupilot", "px4-vte"):
            raise InputError(
                f"--autopilot must be px4, ardupilot or px4-vte, got {self.autopilot!r}", where="--autopilot"
            )
        if self.observer not in ("cascade", "coupled"):
            raise InputError(f"--observer must be cascade or coupled, got {self.observer!r}", where="--observer")
        for name in ("rate", "health_rate", "timesync_rate", "imu_rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= 1000):
                raise InputError(f"must be in (0, 1000] Hz, got {v!r}", where=f"--{name.replace('_', '-')}")
        if not 1.0 <= self.health_rate <= 5.0:
            raise InputError("the health rate is 1 to 5 Hz", where="--health-rate")
        if self.duration is not None and not (math.isfinite(self.duration) and self.duration > 0):
            raise InputError(f"must be > 0 s, got {self.duration!r}", where="--duration")
        self.pad_sysid  # noqa: B018 - validates --pad
        if not (self.vision == "mavlink" or self.vision.startswith("camera:") and len(self.vision) > 7):
            raise InputError(f"--vision must be mavlink or camera:SRC, got {self.vision!r}", where="--vision")

    @property
    def pad_sysid(self) -> int | None:
        if self.pad in ("static", "level"):
            return None
        if self.pad.startswith("sysid:") and self.pad[6:].isdigit() and 1 <= int(self.pad[6:]) <= 255:
            return int(self.pad[6:])
        raise InputError(f"--pad must be static, level or sysid:N (1-255), got {self.pad!r}", where="--pad")


def parse_detector(text: str) -> tuple[int, int | None]:
    """``SYSID[:COMPID]`` of ``--detector``."""
    parts = text.split(":")
    try:
        sys_id = int(parts[0])
        comp = int(parts[1]) if len(parts) == 2 else None
        if len(parts) > 2 or not 1 <= sys_id <= 255 or (comp is not None and not 0 <= comp <= 255):
            raise ValueError
    except ValueError:
        raise InputError(f"expected SYSID[:COMPID] (1-255, 0-255), got {text!r}", where="--detector") from None
    return sys_id, comp


@dataclass
class Counts:
    imu_uav: int = 0
    imu_pad: int = 0
    vision_fused: int = 0
    vision_queued: int = 0
    vision_rejected: int = 0
    vision_unusable: int = 0
    outputs: int = 0
    health: int = 0
    timesync_answered: int = 0
    non_monotonic_dropped: int = 0
    imu_ignored: int = 0  #: HIGHRES_IMU of another instance, or without accelerometer and gyro updated
    waiting_for_clock: int = 0
    camera_frames_dropped: int = 0
    view_images: int = 0
    step_errors: int = 0


@dataclass
class _Source:
    """How one system's stamps map to the bridge clock: its TIMESYNC, else its arrival times."""

    first_heard_us: int
    method: str = ""  # "" (undecided), "timesync", "arrival"
    arrival_offset_us: float = math.inf  # min(arrival - stamp): the arrival clock's offset


@dataclass
class Bridge:
    """The bridge.  ``run()`` until ``duration``, :meth:`stop` or a signal; ``keep_finals`` keeps every final
    estimate at the UAV IMU times (``finals``: ``(t_us, R, xi, v)``, what ``relnav estimate FILE.tlog``
    reproduces; unbounded, for tests)."""

    cfg: LiveConfig
    keep_finals: bool = False
    out: IO[str] | None = None
    clock: BridgeClock = field(default_factory=BridgeClock)

    def __post_init__(self) -> None:
        from .link import dialect

        self.out = self.out if self.out is not None else sys.stderr
        self.d = dialect()
        self.live_map = load_live_map(self.cfg.map)
        self.gains = observer_gains(self.cfg.observer, self.live_map)
        self.counts = Counts()
        self.finals: list[tuple[int, Array, Array, Array]] = []
        #: outputs due but not sent, by reason
        self.not_sent: dict[str, int] = {}
        self._uav_times: set[float] = set()  # UAV sample times not yet final (keep_finals only)
        self.latency_us: deque[int] = deque(maxlen=MAX_TIMINGS)
        self.step_us: deque[float] = deque(maxlen=MAX_TIMINGS)
        self.floor_us: deque[float] = deque(maxlen=MAX_TIMINGS)
        self._floor: Any = None  # (kernel, P, W, F, Q, last) of the floor, with cfg.time_floor
        self._stop = threading.Event()
        self.t0_us = self.clock.us()
        self._pad = self.cfg.pad_sysid
        self._accept = {self.cfg.system} | ({self._pad} if self._pad else set())
        if self.cfg.detector is not None:
            self._accept.add(self.cfg.detector[0])
        self._timesync: dict[int, TimeSync] = {}
        self._sources: dict[int, _Source] = {}
        self._track = convert.VehicleTrack()
        self._last_uav_us = -(2**62)
        self._last_pad_us = -(2**62)
        self._last_pad_omega: tuple[float, Array] | None = None
        self._last_imu_arrival_us = 0
        self._next_out_us = 0.0
        self._due_since_us: int | None = None
        self._last_uav_obs = -math.inf
        self._pending_vision: list[float] = []  # capture times of vision queued in the observer
        self._reason = "starting"
        self._ap_link: Link | None = None
        self._rec: record.FlightRecord | None = None
        self._enc = self.d.MAVLink(None, srcSystem=self.cfg.system, srcComponent=record.RECORD_COMPONENT)
        self._obs = self._new_observer()
        self.links: list[Link] = []
        self._camera: Any = None
        self._fox: Any = None
        self._rate_counts = {"imu": 0, "pad": 0, "vis": 0, "out": 0}
        self._rates = dict(self._rate_counts)
        self._started = False

    # ------------------------------------------------------------------------------------------ set-up
    def _new_observer(self) -> Any:
        from ..observers.streaming import CascadeObserver, CoupledObserver

        cls = CoupledObserver if self.cfg.observer == "coupled" else CascadeObserver
        obs = cls(max_delay=self.cfg.max_delay, excitation_window=self.cfg.excitation, **self.gains)
        obs.on_final = self._on_final
        return obs

    def _on_final(self, t: float, rec: Array) -> None:
        if self.keep_finals and t in self._uav_times:
            self._uav_times.discard(t)
            r = rec[0]
            self.finals.append((self.t0_us + round(t * 1e6), np.array(r["R"]), np.array(r["xi"]), np.array(r["v"])))

    def open(self) -> None:
        """Open the links, the record, the camera and the live view (also done by :meth:`run`)."""
        if self._started:
            return
        self._started = True
        warm_up(self.cfg.observer, self.gains)
        if self.cfg.time_floor:
            from ..bench.compute import FLOOR_N, _floor_kernel

            n = FLOOR_N
            fl = (_floor_kernel, 2.0 * np.eye(n), np.zeros((n, n)), np.zeros((n, n)), 0.005 * np.eye(n), np.zeros(2))
            fl[0](*fl[1:], 0.0, *(0.0,) * 12)  # compile or load the cache outside the timing
            fl[5][:] = 0.0
            self._floor = fl
        if self.cfg.log is not None:
            self._rec = record.FlightRecord(self.cfg.log, self.d, self.cfg.system)
            self._rec.write_config(
                self.clock.us(),
                {
                    "t0_us": self.t0_us,
                    "p_BC": [float(x) for x in self.live_map.p_BC],
                    "observer": self.cfg.observer,
                    "gains": _plain(self.gains),
                    "max_delay": self.cfg.max_delay,
                    "autopilot": self.cfg.autopilot,
                    "pad": self.cfg.pad,
                    "vision": self.cfg.vision,
                },
            )
        for url in self.cfg.connect:
            lk = open_link(
                url,
                baud=self.cfg.baud,
                source_system=self.cfg.system,
                source_component=self.cfg.component,
                signing_key=self.cfg.signing_key,
                clock=self.clock.us,
            )
            lk.accept_systems = self._accept
            lk.on_receive = self._log_received
            lk.on_send = self._log_sent
            lk.on_bad_signature = self._log_bad
            self.links.append(lk)
        if self.cfg.vision.startswith("camera:"):
            from .camera import CameraProcess

            self._camera = CameraProcess(
                self.cfg.vision[7:], self.live_map, self.clock, images=self.cfg.foxglove is not None
            )
            self._camera.start()
        if self.cfg.foxglove is not None:
            from .view import LiveView

            self._fox = LiveView(self.cfg.foxglove)
        # what exists now (modules, the observer's buffers, pymavlink's tables) lives as long as the bridge: out
        # of the collector's way, so that its full collections on the live path stay short
        gc.collect()
        gc.freeze()

    def _log_received(self, t_us: int, msg: Any) -> None:
        msg._relnav_arrival_us = t_us  # when it was read (a batch is handled after it is all parsed)
        if self._rec is not None:
            if (msg.get_srcSystem(), msg.get_srcComponent()) == (self.cfg.system, record.RECORD_COMPONENT):
                return  # a foreign message posing as a record entry: not written (it would replay as input)
            self._rec.write_msg(t_us, msg)

    def _log_bad(self, t_us: int, buf: bytes) -> None:
        """An unsigned or badly signed packet: kept in the record as it came (never given to the observer)."""
        if self._rec is not None and buf[:1] in (b"\xfd", b"\xfe"):
            self._rec.write(t_us, buf)

    def _log_sent(self, t_us: int, msg: Any) -> None:
        if self._rec is not None:
            self._rec.write_msg(t_us, msg)

    def stop(self) -> None:
        """Ask the loop to end (thread- and signal-safe)."""
        self._stop.set()

    # ------------------------------------------------------------------------------------------ the loop
    def run(self) -> int:
        """Run until ``duration``, :meth:`stop`, or a signal; flush the record, write the stats; 0."""
        try:
            self.open()
            self._loop()
        finally:
            self.close()
        return 0

    def _loop(self) -> None:
        c = self.cfg
        now = self.clock.us()
        end = math.inf if c.duration is None else now + c.duration * 1e6
        periods = {
            "health": 1e6 / c.health_rate,
            "timesync": 1e6 / c.timesync_rate,
            "heartbeat": 1e6,
            "stale": 250e3,
            "status": 1e6,
            "interval": 5e6,
        }
        due = {k: now for k in periods}
        due["status"] = now + 1e6
        while not self._stop.is_set():
            now = self.clock.us()
            if now >= end:
                break
            wait = min(min(due.values()), end) - now
            if wait > 0:
                wait_readable(self.links, min(wait, 50_000) / 1e6)
            for lk in self.links:
                for m in lk.recv():
                    self._handle(lk, m)
            if self._camera is not None:
                for s in self._camera.poll():
                    self._vision_sample(s, self.clock.us(), from_camera=True)
                self.counts.camera_frames_dropped = self._camera.dropped
                if self._camera.error:
                    self._reason = f"camera: {self._camera.error}"
                if self._fox is not None:
                    for t_img, jpg, pts in self._camera.images():
                        self._fox.publish_image(t_img, jpg, pts)
                        self.counts.view_images += 1
            now = self.clock.us()
            for k, per in periods.items():
                if now >= due[k]:
                    due[k] = max(due[k] + per, now - per)  # no burst after a stall
                    getattr(self, f"_tick_{k}")(now)

    def close(self) -> None:
        if self._camera is not None:
            self._camera.stop()
            self._camera = None
        if self._rec is not None:
            self._rec.close()
        for lk in self.links:
            lk.close()
        if self._fox is not None:
            self._fox.close()
            self._fox = None
        self._obs.flush()  # the final estimates of what is still buffered
        if self.cfg.stats is not None:
            self.write_stats(self.cfg.stats)
        if not self.cfg.quiet and self.out is not None:
            self._status_line(self.clock.us(), final=True)

    # ------------------------------------------------------------------------------------------ receive
    def _handle(self, lk: Link, m: Any) -> None:
        typ = m.get_type()
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        if (src, comp) in ((self.cfg.system, self.cfg.component), (self.cfg.system, record.RECORD_COMPONENT)):
            return  # our own messages echoed back by a router
        t_arr = int(getattr(m, "_relnav_arrival_us", 0)) or self.clock.us()
        if typ == "TIMESYNC":
            ts = self._ts(src)
            reply = ts.handle(m, t_arr * 1000)
            if reply is not None:
                lk.send(self.d.MAVLink_timesync_message(*reply))
                self.counts.timesync_answered += 1
            return
        if src == self.cfg.system and comp == AUTOPILOT_COMPONENT:
            self._ap_link = lk
            if typ == "HIGHRES_IMU":
                self._uav_imu(m, t_arr)
            elif typ == "ATTITUDE_QUATERNION":
                t = self._map(src, int(m.time_boot_ms) * 1000, t_arr)
                if t is not None:
                    self._track.add_attitude(t, (m.q1, m.q2, m.q3, m.q4))
            elif typ == "ATTITUDE":
                t = self._map(src, int(m.time_boot_ms) * 1000, t_arr)
                if t is not None:
                    q = record.matrix_to_quat_wxyz(convert.euler_to_matrix(m.roll, m.pitch, m.yaw))
                    self._track.add_attitude(t, q)
            elif typ == "LOCAL_POSITION_NED":
                t = self._map(src, int(m.time_boot_ms) * 1000, t_arr)
                if t is not None:
                    self._track.add_position(t, (m.x, m.y, m.z), (m.vx, m.vy, m.vz))
            return
        if self._pad is not None and src == self._pad and typ == "HIGHRES_IMU":
            self._pad_imu(m, t_arr)
            return
        if typ in ("TARGET_RELATIVE", "LANDING_TARGET") and self._is_detector(src, comp):
            if typ == "TARGET_RELATIVE":
                q_b = self._track.attitude(t_arr) if int(m.frame) == convert.OBS_FRAME_LOCAL_OFFSET_NED else None
                s = convert.from_target_relative(m, self.live_map.p_BC, q_b)
            else:
                s = convert.from_landing_target(m, self.live_map.R_BC, self.live_map.p_BC)
            if s is None:
                self.counts.vision_unusable += 1
                return
            self._vision_sample(s, t_arr)

    def _is_detector(self, src: int, comp: int) -> bool:
        if self.cfg.vision != "mavlink":
            return False
        if self.cfg.detector is not None:
            s, c = self.cfg.detector
            return src == s and (c is None or comp == c)
        return src == self.cfg.system and comp not in (AUTOPILOT_COMPONENT, self.cfg.component)

    def _ts(self, src: int) -> TimeSync:
        ts = self._timesync.get(src)
        if ts is None:
            ts = self._timesync[src] = TimeSync(self.clock.ns)
        return ts

    def _map(self, src: int, stamp_us: int, t_arr: int) -> float | None:
        """A source's stamp [us] on the bridge clock [us]; None while its clock is not known yet."""
        if stamp_us >= EPOCH_MIN_US:
            return float(stamp_us)  # UNIX epoch: the companion's clock, the bridge's own
        s = self._sources.get(src)
        if s is None:
            s = self._sources[src] = _Source(t_arr)
        if not s.method:
            ts = self._timesync.get(src)
            if ts is not None and ts.synced:
                s.method = "timesync"
            elif t_arr - s.first_heard_us >= SYNC_WAIT_US:
                s.method = "arrival"
            else:
                self.counts.waiting_for_clock += 1
                return None
        if s.method == "timesync":
            return self._timesync[src].to_bridge_us(stamp_us)
        off = t_arr - stamp_us
        if off < s.arrival_offset_us:
            s.arrival_offset_us = off
        return stamp_us + s.arrival_offset_us

    def _record(self, t_arr: int, msg: Any) -> Any:
        """The record message as decoded from its bytes (written to the record when there is one)."""
        if self._rec is not None:
            return self._rec.record(t_arr, msg)
        return self._enc.decode(bytearray(msg.pack(self._enc)))

    def _usable_imu(self, m: Any) -> bool:
        """The first IMU (``id`` 0) with its accelerometer and gyro updated (``fields_updated`` bits 0-5; 0: not
        said); another instance would interleave its samples with the first one's."""
        fu = int(getattr(m, "fields_updated", 0))
        if int(getattr(m, "id", 0)) != 0 or (fu and (fu & 0x3F) != 0x3F):
            self.counts.imu_ignored += 1
            return False
        return True

    def _uav_imu(self, m: Any, t_arr: int) -> None:
        if not self._usable_imu(m):
            return
        t = self._map(self.cfg.system, int(m.time_usec), t_arr)
        if t is None:
            return
        t_us = int(round(t))
        if t_us <= self._last_uav_us:
            self.counts.non_monotonic_dropped += 1
            return
        self._last_uav_us = t_us
        rec = self._record(t_arr, record.imu_record(self._enc, t_us, record.IMU_UAV,
                                                     (m.xgyro, m.ygyro, m.zgyro), (m.xacc, m.yacc, m.zacc)))  # fmt: skip
        inp = record.imu_input(rec)
        t_obs = record.obs_time(inp.t_us, self.t0_us)
        fl = self._floor
        if fl is not None and self.counts.imu_uav % 2:  # the floor first on odd samples, after the step on even
            self._time_floor(t_obs, inp.omega, inp.acc)
        c0 = time.perf_counter()
        try:
            self._obs.add_imu_uav(t_obs, inp.omega, inp.acc)
        except InputError as e:
            self.counts.step_errors += 1
            self._reason = f"UAV IMU sample refused: {e}"
            return
        self.step_us.append((time.perf_counter() - c0) * 1e6)
        if fl is not None and not self.counts.imu_uav % 2:
            self._time_floor(t_obs, inp.omega, inp.acc)
        if self.keep_finals:
            self._uav_times.add(t_obs)
        self.counts.imu_uav += 1
        self._rate_counts["imu"] += 1
        self._last_imu_arrival_us = t_arr
        if self._pad is None:  # a static or level pad: its IMU is known, at the UAV's times
            rec = self._record(
                t_arr, record.imu_record(self._enc, t_us, record.IMU_PAD, (0.0, 0.0, 0.0), (0.0, 0.0, -G))
            )
            inp = record.imu_input(rec)
            self._add_target(inp, t_obs)
        self._last_uav_obs = t_obs
        if t_arr >= self._next_out_us:
            per = 1e6 / self.cfg.rate
            self._next_out_us = max(self._next_out_us + per, t_arr - per)
            if self._due_since_us is None:
                self._due_since_us = t_arr
        self._try_output(t_arr)

    def _time_floor(self, t: float, omega: tuple[float, ...], acc: tuple[float, ...]) -> None:
        kern, P, W, F, Q, last = self._floor
        c0 = time.perf_counter()
        kern(P, W, F, Q, last, t, *omega, *acc, 0.0, 0.0, 0.0, 0.0, 0.0, -G)
        self.floor_us.append((time.perf_counter() - c0) * 1e6)
        if not np.isfinite(P[0, 0]) or P[0, 0] > 1e12:  # the floor's P only grows: start it again
            P[...] = 2.0 * np.eye(len(P))

    def _try_output(self, now: int) -> None:
        """Send the output that is due, once every vision sample captured before the latest UAV IMU sample is
        fused: a detection captured between two IMU samples waits (queued in the observer) until the pad IMU
        passes it too.  The pad IMU is waited for at most :data:`PAD_WAIT_US`; then the output goes with the
        estimate predicted from the fused horizon."""
        if self._due_since_us is None:
            return
        pend = self._pending_vision
        if pend:
            try:
                h = self._obs.t
            except InputError:  # nothing fused yet (the pad IMU has not started)
                h = -math.inf
            del pend[: bisect.bisect_right(pend, h)]
        if pend and pend[0] <= self._last_uav_obs and now - self._due_since_us < PAD_WAIT_US:
            return
        self._due_since_us = None
        self._output()

    def _pad_imu(self, m: Any, t_arr: int) -> None:
        if not self._usable_imu(m):
            return
        t = self._map(self._pad or 0, int(m.time_usec), t_arr)
        if t is None:
            return
        t_us = int(round(t))
        if t_us <= self._last_pad_us:
            self.counts.non_monotonic_dropped += 1
            return
        tm = self.live_map.log_map.target_imu
        R = np.asarray(tm.R_TI, float)
        w = R @ np.array([m.xgyro, m.ygyro, m.zgyro], float)
        a = R @ np.array([m.xacc, m.yacc, m.zacc], float)
        r = np.asarray(tm.p_TI, float)
        if np.any(r):  # transported to the pad centre (relnav.logs.frames.transport_to_pad), omega_dot backward
            wd = np.zeros(3)
            if self._last_pad_omega is not None and t_us > self._last_pad_omega[0]:
                wd = (w - self._last_pad_omega[1]) / ((t_us - self._last_pad_omega[0]) * 1e-6)
            a = a - np.cross(wd, r) - np.cross(w, np.cross(w, r))
        self._last_pad_omega = (t_us, w)
        self._last_pad_us = t_us
        rec = self._record(t_arr, record.imu_record(self._enc, t_us, record.IMU_PAD, w, a))
        inp = record.imu_input(rec)
        self._add_target(inp, record.obs_time(inp.t_us, self.t0_us))

    def _add_target(self, inp: record.ImuInput, t_obs: float) -> None:
        try:
            self._obs.add_imu_target(t_obs, inp.omega, inp.acc)
        except InputError as e:
            self.counts.step_errors += 1
            self._reason = f"pad IMU sample refused: {e}"
            return
        self.counts.imu_pad += 1
        self._rate_counts["pad"] += 1
        if self._pad is not None:
            self._try_output(self.clock.us())

    def _vision_sample(self, s: convert.VisionSample, t_arr: int, *, from_camera: bool = False) -> None:
        t = float(s.stamp_us) if from_camera else self._map(self.cfg.system, s.stamp_us, t_arr)
        if t is None:
            return
        t_us = int(round(t))
        rs = s.range_sigma
        if s.range is not None and rs is None:
            rs = 0.02 * s.range  # the log readers' default: 2 % of the range
        msg = record.vision_record(
            self._enc,
            t_us,
            s.bearing,
            s.normal,
            range=s.range,
            bearing_sigma=s.bearing_sigma,
            range_sigma=rs,
            normal_sigma=self.live_map.normal_sigma,
        )
        inp = record.vision_input(self._record(t_arr, msg))
        if inp.bearing is None:
            self.counts.vision_unusable += 1
            return
        from ..observers.streaming import FusionStatus

        try:
            st = self._obs.add_vision(record.obs_time(inp.t_us, self.t0_us), inp.bearing, inp.normal, **inp.kwargs)
        except InputError as e:
            self.counts.vision_rejected += 1
            self._reason = f"vision refused: {e}"
            return
        if st.rejected:
            self.counts.vision_rejected += 1
        elif st == FusionStatus.QUEUED:
            self.counts.vision_queued += 1
            t_v = record.obs_time(inp.t_us, self.t0_us)
            if len(self._pending_vision) < MAX_PENDING_VISION:
                bisect.insort(self._pending_vision, t_v)
        else:
            self.counts.vision_fused += 1
        self._rate_counts["vis"] += 1

    # ------------------------------------------------------------------------------------------ periodic
    def _send(self, msg: Any) -> None:
        lk = self._ap_link or (self.links[0] if self.links else None)
        if lk is not None:
            lk.send(msg)

    def _tick_timesync(self, now: int) -> None:
        known = set(self._timesync) | {self.cfg.system} | ({self._pad} if self._pad else set())
        ts = self._ts(self.cfg.system)
        tc1, ts1 = ts.request()
        for s in known - {self.cfg.system}:
            self._ts(s).expect(ts1)
        for lk in self.links:
            lk.send(self.d.MAVLink_timesync_message(tc1, ts1))

    def _tick_heartbeat(self, now: int) -> None:
        for lk in self.links:
            lk.send(self.d.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))  # ONBOARD_CONTROLLER, INVALID, ACTIVE

    def _tick_interval(self, now: int) -> None:
        """Ask for the IMU (and, for PX4, the position and attitude) at the rates the bridge needs (the onboard
        mode's default for HIGHRES_IMU is 50 Hz), until the autopilot's IMU arrives."""
        if self.counts.imu_uav > 0 and now - self._last_imu_arrival_us < 1_000_000:
            return
        wants = [(105, self.cfg.imu_rate)]
        if self.cfg.autopilot in ("px4", "px4-vte"):
            wants += [(31, 50.0), (32, 50.0)]
        for msg_id, hz in wants:
            self._send(
                self.d.MAVLink_command_long_message(
                    self.cfg.system, AUTOPILOT_COMPONENT, 511, 0, float(msg_id), 1e6 / hz, 0, 0, 0, 0, 0
                )
            )  # MAV_CMD_SET_MESSAGE_INTERVAL

    def _estimate(self) -> tuple[Any, Any] | None:
        """``(status or None, the estimate at the latest UAV IMU sample)``, or None (and ``_reason``) when nothing
        may be sent.  The full status (tens of microseconds) is built only when it is needed: for the reason, or
        for the viewer; the output path asks the observer's cheap ``valid``."""
        if self.counts.imu_uav == 0:
            self._reason = "no UAV IMU yet (HIGHRES_IMU from the autopilot)"
            return None
        if self._obs.valid:
            st = self._obs.status if self._fox is not None else None
            return st, self._obs.estimate_at(self._obs.t_latest_uav)
        st = self._obs.status
        if not st.valid:
            if st.restart_pending:
                self._reason = "restarting after an IMU gap"
            elif st.n_fused_bearing == 0:
                self._reason = "no vision fused yet"
            elif st.time_since_bearing > self._obs.valid_timeout:
                self._reason = f"no bearing for {st.time_since_bearing:.1f} s"
            elif (
                st.sigma_position <= self._obs.valid_position_sigma
                and math.radians(st.sigma_tilt_deg) <= self._obs.valid_tilt_sigma
            ):
                self._reason = "the last normal disagrees with the estimate (outside its gate)"
            else:
                self._reason = (
                    f"not converged (sigma position {st.sigma_position:.2f} m, tilt {st.sigma_tilt_deg:.1f} deg)"
                )
            return None
        return st, self._obs.estimate_at(st.t_latest_uav)

    def _tick_stale(self, now: int) -> None:
        """Say why nothing is sent while the UAV IMU is silent (outputs follow IMU samples)."""
        if self.counts.imu_uav and now - self._last_imu_arrival_us > STALE_US:
            self._reason = f"UAV IMU silent for {(now - self._last_imu_arrival_us) / 1e6:.1f} s"

    def _count_not_sent(self) -> None:
        key = re.sub(r"[0-9][0-9.]*", "N", self._reason.split(" (")[0].split(":")[0])  # a few stable keys
        self.not_sent[key] = self.not_sent.get(key, 0) + 1

    def _output(self) -> None:
        """Send the output for the autopilot, right after the UAV IMU sample that made it due was fused (so
        what is sent reflects that sample, and ArduPilot's arrival stamp is close to its time)."""
        got = self._estimate()
        if got is None:
            return self._count_not_sent()
        st, est = got
        t_us = self.t0_us + round(est.t * 1e6)
        ap = self.cfg.autopilot
        if ap == "ardupilot":
            msg = convert.landing_target_body_frd(self._enc, t_us, est.xi, est.R)
        else:
            Q_B = self._track.attitude(t_us)
            if Q_B is None:
                self._reason = "no attitude from the autopilot (ATTITUDE_QUATERNION / ATTITUDE)"
                return self._count_not_sent()
            if ap == "px4":
                p_B = self._track.position(t_us)
                if p_B is None:
                    self._reason = "no LOCAL_POSITION_NED from the autopilot"
                    return self._count_not_sent()
                msg = convert.landing_target_local_ned(self._enc, t_us, est.xi, est.R, p_B, Q_B)
            else:
                P = np.asarray(est.P)
                yaw_std = math.sqrt(max(float(P[6, 6]), 0.0)) if P.shape[0] > 6 else math.pi
                msg = convert.target_relative_out(self._enc, t_us, est.xi, est.R, P, yaw_std, Q_B)
        self._send(msg)
        self.latency_us.append(self.clock.us() - self._last_imu_arrival_us)
        self.counts.outputs += 1
        self._rate_counts["out"] += 1
        self._reason = ""
        if self._fox is not None:
            self._fox.publish(t_us, est, st)

    def _tick_health(self, now: int) -> None:
        if not self._started:
            return
        st = self._obs.status
        obs = st.observable
        vals = (
            1.0 if st.valid else 0.0,
            st.sigma_position,
            st.sigma_tilt_deg,
            math.nan if obs is None else float(obs.tilt),
            math.nan if obs is None or obs.range is None else float(obs.range),
            math.nan if obs is None or obs.yaw is None else float(obs.yaw),
            float(st.n_fused_bearing),
            float(st.n_fused_normal),
            float(sum(st.rejected.values())),
        )
        ms = int((now - self.t0_us) / 1000) & 0xFFFFFFFF
        for name, v in zip(HEALTH_NAMES, vals):
            self._send(self.d.MAVLink_named_value_float_message(ms, name.encode(), float(v)))
        self.counts.health += 1

    def _tick_status(self, now: int) -> None:
        self._rates = dict(self._rate_counts)
        self._rate_counts = {k: 0 for k in self._rate_counts}
        if not self.cfg.quiet:
            self._status_line(now)

    def status_text(self, now: int) -> str:
        st = self._obs.status
        ts = self._timesync.get(self.cfg.system)
        off = (
            "clock ?"
            if ts is None or ts.fit is None
            else f"clock offset {ts.fit.offset_at(now * 1000.0) * 1e-9:+.6f} s"
        )
        r = self._rates
        rates = f"imu {r['imu']}/s pad {r['pad']}/s vision {r['vis']}/s sent {r['out']}/s"
        if st.valid and not self._reason:
            xi = self._obs.xi
            head = f"VALID |xi| {float(np.linalg.norm(xi)):.2f} m, sigma {st.sigma_position:.3f} m, tilt {st.sigma_tilt_deg:.2f} deg"
        else:
            head = f"not sending: {self._reason or 'not valid'}"
        bad = sum(sum(lk.stats.bad_signature.values()) for lk in self.links)
        other = sum(lk.stats.other_system for lk in self.links)
        extra = (f", bad signature {bad}" if bad else "") + (f", other systems {other}" if other else "")
        return f"relnav live {(now - self.t0_us) / 1e6:7.1f} s  {head}  |  {rates}  |  {off}{extra}"

    def _status_line(self, now: int, final: bool = False) -> None:
        out = self.out
        if out is None:
            return
        try:
            tty = out.isatty()
            line = self.status_text(now)
            out.write(("\r" + line + "\x1b[K" + ("\n" if final else "")) if tty else line + "\n")
            out.flush()
        except (OSError, ValueError):  # the console went away
            pass

    # ------------------------------------------------------------------------------------------ stats
    def stats(self) -> dict[str, Any]:
        """Counters, link statistics, the clock estimate and the timings (``--stats``)."""
        links = [dataclasses.asdict(lk.stats) for lk in self.links]
        agg = {
            "received": sum(x["received"] for x in links),
            "sent": sum(x["sent"] for x in links),
            "other_system": sum(x["other_system"] for x in links),
            "bad_data": sum(x["bad_data"] for x in links),
            "reconnects": sum(x["reconnects"] for x in links),
            "bad_signature": {},
        }
        for x in links:
            for k, v in x["bad_signature"].items():
                agg["bad_signature"][str(k)] = agg["bad_signature"].get(str(k), 0) + v
        ts = self._timesync.get(self.cfg.system)
        st = self._obs.status
        return {
            "t0_us": self.t0_us,
            "counts": dataclasses.asdict(self.counts),
            "link": agg,
            "timesync": ts.summary() if ts is not None else {},
            "clock_methods": {str(k): s.method for k, s in self._sources.items()},
            "observer": {
                "valid": bool(st.valid),
                "n_fused_bearing": st.n_fused_bearing,
                "n_fused_normal": st.n_fused_normal,
                "rejected": dict(st.rejected),
                "recoveries": st.recoveries,
                "buffer_snapshots": st.buffer_snapshots,
            },
            "not_sent": dict(self.not_sent),
            "latency_us": list(self.latency_us),
            "step_us": [round(x, 2) for x in self.step_us],
            "floor_us": [round(x, 2) for x in self.floor_us],
            "max_rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
            "record": None if self._rec is None else str(self._rec.path),
            "gains": _plain(self.gains),
        }

    def write_stats(self, path: str | Path) -> None:
        p = Path(path)
        tmp = p.with_name(p.name + ".tmp")
        try:
            tmp.write_text(json.dumps(self.stats(), allow_nan=True), encoding="utf-8")
            tmp.replace(p)
        except OSError as e:
            raise InputError(f"cannot write the stats: {e.strerror or e}", where=f"--stats {path}") from None


def warm_up(observer: str, gains: dict[str, Any]) -> None:
    """Compile (or load from the cache) every kernel path the live loop takes, before the links open: IMU steps,
    vision with covariances and a range, a late sample (replay), so that no sample waits for a compile."""
    from .._jit import ensure_compiled
    from ..observers.streaming import CascadeObserver, CoupledObserver

    ensure_compiled(None, offline=False, streaming=True)
    cls = CoupledObserver if observer == "coupled" else CascadeObserver
    obs = cls(**gains)
    b = np.array([0.0, 0.6, 0.8])
    n = np.array([0.0, 0.0, 1.0])
    cov = 1e-4 * (np.eye(3) - np.outer(b, b))
    ncov = 1e-4 * (np.eye(3) - np.outer(n, n))
    for k in range(40):
        t = k * 0.005
        obs.add_imu_uav(t, (0.0, 0.0, 0.01), (0.0, 0.0, -G))
        obs.add_imu_target(t, (0.0, 0.0, 0.0), (0.0, 0.0, -G))
        if k % 5 == 4:
            obs.add_vision(t - 0.0125, b, n, bearing_cov=cov, normal_cov=ncov, range=5.0, range_sigma=0.1)
    obs.estimate_at(0.2)
    _ = obs.status
    obs.flush()


def run_bridge(cfg: LiveConfig, *, install_signals: bool = True, out: IO[str] | None = None) -> int:
    """Run a bridge in this (main) thread; SIGINT and SIGTERM end it cleanly (record flushed, exit 0)."""
    import signal

    b = Bridge(cfg, out=out)
    old: dict[int, Any] = {}
    if install_signals:

        def handler(signum: int, frame: Any) -> None:
            b.stop()

        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, handler)
    try:
        return b.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)


__all__ = ["Bridge", "BridgeClock", "LiveConfig", "LiveMap", "load_live_map", "observer_gains", "run_bridge"]
