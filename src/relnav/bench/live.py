"""Benchmark ``live`` -- ``relnav live`` against the vehicle emulator (``relnav sim-vehicle``) on loopback UDP.

The bridge runs as its own process (``python -m relnav.cli live ... --stats FILE.json``) and the emulator
(:class:`relnav.live.emulator.Emulator`) in this one, real time, so the two share the machine as a companion
computer and an autopilot would not (both cores are in use: the figures are an upper bound).  Three sessions:

* **main** (PX4, ``LANDING_TARGET`` in ``LOCAL_NED``): paper-cascade with the benchmarks' realistic noise
  (:func:`relnav.bench.common.realistic_sensors`), 200 Hz IMU, 30 Hz vision, the emulator's clock 1000 s ahead.
  Rows: IMU message received -> the output reflecting it sent, p99 (the bridge's own per-output timing,
  ``latency_us``); the streaming step on the live path (the bridge's ``step_us``) over the floor of
  :func:`relnav.bench.compute.floor_step_us` timed beside it in the bridge (``--time-floor``: the same kernel,
  woken from the same event-loop wait; the verdict's ratio) and in a tight loop here before the sessions; the position error of what is
  sent after convergence over the offline run on the same data at the same times -- ``relnav estimate`` of the
  bridge's ``--log`` flight record (the measurements the live observer got, the same estimator: what the
  output path costs), with the scenario's paper-gain :func:`relnav.observers.offline.run_offline` from the
  truth for scale; the stamps of what is sent, mapped back through the emulator's own TIMESYNC view (as PX4
  does), minus the time of the IMU sample each reflects.
* **cut**: the link cut for 2 s (the emulator neither sends nor reads) and restored: the bridge's outputs
  resume (delay after the restore) and its resident memory (``/proc/PID/status`` ``VmRSS``, sampled) stays flat.
* **signing**: both ends with the same ``--signing-key``, and the emulator also sends unsigned ``HIGHRES_IMU``
  with absurd values as the autopilot, from another socket, at 50 Hz: fused spoofed samples must be 0 (the
  bridge's UAV IMU count minus the genuine samples sent), and they are counted as bad signatures.

The camera row of the Targets (pre-rendered video through the bridge's camera process) is not measured here.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RelnavError
from .common import machine_info, realistic_sensors, table, with_, write_json

#: Targets of issue 27 (bar, goal)
TARGETS: dict[str, tuple[float, float]] = {
    "latency_p99_ms": (5.0, 1.0),
    "step_over_floor": (8.0, 3.0),
    "position_error_ratio": (1.05, 1.0),
    "stamp_error_p99_ms": (5.0, 1.0),
}
CLOCK_OFFSET_S = 1000.0
#: how long the emulator waits for the bridge to answer TIMESYNC (a cold start compiles the kernel)
BRIDGE_WAIT_S = 240.0
#: the camera video runs this much longer than the camera session (the bridge starts before the emulator) [s]
BRIDGE_VIDEO_SLACK_S = 20.0
#: growth of the bridge's resident memory across the cut still called bounded [kB]
RSS_SLACK_KB = 10_000


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 free at the time of the call."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def bridge_command(port: int, autopilot: str, stats: Path, duration: float, extra: tuple[str, ...] = ()) -> list[str]:
    """The ``relnav live`` command line of a session (listening on ``udpin:127.0.0.1:PORT``)."""
    return [
        sys.executable,
        "-m",
        "relnav.cli",
        "live",
        "--connect",
        f"udpin:127.0.0.1:{port}",
        "--pad",
        "sysid:2",
        "--vision",
        "mavlink",
        "--autopilot",
        autopilot,
        "--duration",
        f"{duration:g}",
        "--stats",
        str(stats),
        "--quiet",
        *extra,
    ]


def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


class _RssSampler(threading.Thread):
    """Samples the bridge's VmRSS every ``period`` s (Linux; nothing elsewhere) with the emulator's clock, and
    stops the emulator if the bridge exits early (a bridge that failed to start must not leave the emulator
    waiting :data:`BRIDGE_WAIT_S` for its TIMESYNC)."""

    def __init__(self, proc: Any, emu: Any, period: float = 0.25) -> None:
        super().__init__(daemon=True)
        self.proc, self.emu, self.period = proc, emu, period
        self.samples: list[tuple[float, int]] = []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.wait(self.period):
            if self.proc.poll() is not None:
                self.emu.stop()
                return
            kb = _rss_kb(self.proc.pid)
            if kb is not None:
                self.samples.append((self.emu._scenario_s(self.emu.boot_ns()), kb))

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=2.0)


@dataclasses.dataclass(frozen=True)
class Session:
    """One bridge + emulator run: the emulator (with its plan data), its scores, the bridge's ``--stats``."""

    name: str
    emulator: Any
    scores: Any
    stats: dict[str, Any] | None
    bridge_returncode: int | None
    bridge_stderr: str
    rss: list[tuple[float, int]]


def run_session(
    name: str,
    cfg_kwargs: dict[str, Any],
    *,
    autopilot: str = "px4",
    bridge_extra: tuple[str, ...] = (),
    tmp: Path,
) -> Session:
    """Start ``relnav live`` on a free port, play the emulator against it (in this process, real time), stop the
    bridge (SIGTERM; it writes its ``--stats`` then) and collect both sides."""
    from ..live.emulator import Emulator, EmulatorConfig

    port = free_udp_port()
    stats_path = tmp / f"{name}-stats.json"
    cfg = EmulatorConfig(url=f"udpout:127.0.0.1:{port}", autopilot=autopilot, wait=BRIDGE_WAIT_S, **cfg_kwargs)
    emu = Emulator(cfg)
    cmd = bridge_command(port, autopilot, stats_path, BRIDGE_WAIT_S + cfg.run_duration + 30.0, bridge_extra)
    err_path = tmp / f"{name}-stderr.txt"
    with open(err_path, "w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        sampler = _RssSampler(proc, emu)
        sampler.start()
        try:
            scores = emu.run()
        finally:
            sampler.stop()
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=30.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    stats = None
    if stats_path.exists():
        try:
            stats = json.loads(stats_path.read_text())
        except (OSError, ValueError):
            stats = None
    stderr = err_path.read_text(errors="replace")[-2000:]
    return Session(name, emu, scores, stats, proc.returncode, stderr, sampler.samples)


# ------------------------------------------------------------------------------------------ the rows


def _pct(x: list[float] | Any, q: float) -> float | None:
    a = np.asarray(x, dtype=float)
    return float(np.percentile(a, q)) if a.size else None


def offline_errors(emu: Any, t_query: Any) -> np.ndarray:
    """Position error ``|xi_hat - xi|`` of the offline run on the emulator's own samples, at the IMU sample
    nearest each of ``t_query`` (scenario seconds).  It starts at the truth: the bridge starts from the
    detector's full pose and the offline run from its defaults would still be converging when the live one has,
    so the reference is the steady state the same data give offline."""
    from ..observers.offline import run_offline

    d = emu.plan.data
    sc = emu.cfg.scenario
    h = run_offline(
        sc.params(),
        d.t,
        d.omega_B,
        d.a_B,
        d.omega_T,
        d.a_T,
        d.t_vis,
        d.bearing,
        d.normal,
        R0=d.R[0],
        xi0=d.xi[0],
        v0=d.v[0],
    )
    tq = np.asarray(t_query, dtype=float)
    k = np.clip(np.searchsorted(h.t, tq), 1, len(h.t) - 1)
    k = np.where(np.abs(h.t[k - 1] - tq) < np.abs(h.t[k] - tq), k - 1, k)
    return np.linalg.norm(h.xi[k] - d.xi[k], axis=-1)


def replay_errors(emu: Any, tlog: Path, t_query: Any, tmp: Path) -> np.ndarray:
    """Position error ``|xi_hat - xi|`` of ``relnav estimate`` replaying the bridge's flight record (the very
    measurements the live observer was given, the same estimator: the offline run of the live path), at the
    replayed IMU time nearest each of ``t_query`` (scenario seconds).  The replay's times are the bridge's clock
    (UNIX epoch seconds); they are mapped to the scenario's through the emulator's TIMESYNC view."""
    from ..pipeline import estimate_log

    est = tmp / (tlog.stem + "-replay.csv")
    estimate_log(tlog, est)
    a = np.genfromtxt(est, delimiter=",", names=True)
    off_ns = emu.clock.offset_ns
    if off_ns is None or a.size == 0:
        return np.full(len(np.atleast_1d(t_query)), np.nan)
    t_scn = a["t"] - off_ns * 1e-9 - emu.cfg.clock_offset - emu._start_s
    xi_hat = np.stack([a["xi_x"], a["xi_y"], a["xi_z"]], axis=-1)
    tq = np.asarray(t_query, dtype=float)
    k = np.clip(np.searchsorted(t_scn, tq), 1, len(t_scn) - 1)
    k = np.where(np.abs(t_scn[k - 1] - tq) < np.abs(t_scn[k] - tq), k - 1, k)
    xi_true = emu._truth(t_scn[k])[0]
    return np.linalg.norm(xi_hat[k] - xi_true, axis=-1)


def position_row(s: Session, tlog: Path | None = None, tmp: Path | None = None) -> dict[str, Any]:
    """Live position error (what is sent, after the emulator's settle time) against the offline runs' at the
    same times: RMS of each and their ratios.  The reference of the Targets row is the bridge's own offline
    replay (``replay``, with ``tlog``); ``offline_paper`` is :func:`offline_errors` (the scenario's gains from
    the truth) for scale."""
    smp = s.scores.samples or {}
    t = np.asarray(smp.get("t_mapped_s", []), dtype=float)
    e = np.asarray(smp.get("error_m", []), dtype=float)
    keep = (t >= s.scores.settle_s) & (t <= s.scores.duration_s) & np.isfinite(e)
    res: dict[str, Any] = {"live_rms_m": None, "outputs": int(keep.sum()), "from_s": s.scores.settle_s}
    res.update(replay_rms_m=None, ratio=None, offline_paper_rms_m=None, ratio_offline_paper=None)
    if not np.any(keep):
        return res
    live = float(np.sqrt(np.mean(e[keep] ** 2)))
    res["live_rms_m"] = live
    off = float(np.sqrt(np.mean(offline_errors(s.emulator, t[keep]) ** 2)))
    res["offline_paper_rms_m"] = off
    res["ratio_offline_paper"] = live / off if off > 0 else None
    if tlog is not None and tmp is not None and tlog.exists():
        try:
            rep = float(np.sqrt(np.nanmean(replay_errors(s.emulator, tlog, t[keep], tmp) ** 2)))
        except (RelnavError, OSError, ValueError) as e:  # the replay is the bridge's: report it, keep the rest
            res["replay_error"] = f"{type(e).__name__}: {e}"
        else:
            res["replay_rms_m"] = rep
            res["ratio"] = live / rep if rep > 0 else None
    return res


def _stamp_row(s: Session) -> dict[str, Any]:
    se = s.scores.stamp_error_ms
    return {
        "p50_ms": None if se is None else se["p50"],
        "p99_abs_ms": None if se is None else se["p99_abs"],
        "max_abs_ms": None if se is None else max(abs(se["max"]), abs(se["min"])),
        "timesync_offset_s": s.scores.timesync_offset_s,
        "clock_offset_s": s.scores.clock_offset_s,
        "unmapped": s.scores.outputs_unmapped,
    }


def _latency_row(s: Session) -> dict[str, Any]:
    lat = (s.stats or {}).get("latency_us") or []
    rt = s.scores.latency_ms
    return {
        "bridge_p50_ms": None if not lat else _pct(lat, 50) / 1e3,  # type: ignore[operator]
        "bridge_p99_ms": None if not lat else _pct(lat, 99) / 1e3,  # type: ignore[operator]
        "bridge_max_ms": None if not lat else float(np.max(lat)) / 1e3,
        "outputs": len(lat),
        "round_trip_p50_ms": None if rt is None else rt["p50"],
        "round_trip_p99_ms": None if rt is None else rt["p99"],
        "note": "bridge: its arrival of the latest UAV IMU message -> the output sent (its clock); round trip: the "
        "emulator sent that sample -> received the output (two loopback hops and both event loops)",
    }


def _step_row(s: Session, floor_us: float, compute_step_us: float) -> dict[str, Any]:
    steps = (s.stats or {}).get("step_us") or []
    floors = (s.stats or {}).get("floor_us") or []  # the floor timed beside each step in the bridge (--time-floor)
    live = statistics.median(steps) if steps else None
    live_floor = statistics.median(floors) if floors else None
    return {
        "floor_us": floor_us,
        "live_step_median_us": live,
        "live_step_p99_us": _pct(steps, 99) if steps else None,
        "live_ratio": None if live is None else live / floor_us,
        "live_floor_median_us": live_floor,
        "live_ratio_same_path": None if live is None or not live_floor else live / live_floor,
        "in_process_step_us": compute_step_us,
        "in_process_ratio": compute_step_us / floor_us,
    }


def _cut_row(s: Session) -> dict[str, Any]:
    c = dict(s.scores.cut or {})
    rss = s.rss
    a, b = c.get("start_s", 0.0), c.get("end_s", 0.0)
    before = [kb for t, kb in rss if t < a]
    after = [kb for t, kb in rss if t >= b]
    c["rss_before_kb"] = before[-1] if before else None
    c["rss_end_kb"] = after[-1] if after else None
    c["rss_max_kb"] = max((kb for _, kb in rss), default=None)
    c["bounded"] = (
        None if not before or not after else bool(after[-1] - before[-1] <= RSS_SLACK_KB)
    )  # flat within the slack
    link = (s.stats or {}).get("link") or {}
    c["bridge_reconnects"] = link.get("reconnects")
    return c


def _signing_row(s: Session) -> dict[str, Any]:
    st = s.stats or {}
    counts = st.get("counts") or {}
    link = st.get("link") or {}
    genuine = s.scores.sent.get("HIGHRES_IMU", 0)
    spoofed = s.scores.sent.get("SPOOFED_HIGHRES_IMU", 0)
    fused = counts.get("imu_uav")
    bad = link.get("bad_signature") or {}
    pe = s.scores.position_error_m
    return {
        "spoofed_sent": spoofed,
        "genuine_sent": genuine,
        "bridge_imu_uav_fused": fused,
        "spoofed_fused": None if fused is None else max(0, int(fused) - int(genuine)),
        "bridge_bad_signature": int(sum(int(v) for v in bad.values())) if bad else 0,
        "bridge_reports_spoofed_fused": st.get("spoofed_fused"),
        "position_error_rms_m": None if pe is None else pe["rms"],
    }


def _fmt(x: Any, f: str = ".3g") -> str:
    return "-" if x is None else format(x, f)


def _verdict(value: Any, key: str) -> str:
    if value is None:
        return "not measured"
    bar, goal = TARGETS[key]
    return "goal" if value <= goal else ("bar" if value <= bar else "MISSED")


#: the camera row's video: a rendered 2x2 ArUco pad seen from 2 m, 640x480 at 30 fps (camera = body frame)
CAMERA_K = ((500.0, 0.0, 320.0), (0.0, 500.0, 240.0), (0.0, 0.0, 1.0))
CAMERA_XI = (0.05, -0.03, -2.0)


def camera_video(tmp: Path, seconds: float) -> tuple[Path, Path, int]:
    """A pre-rendered 640x480, 30 fps video of the pad as the hovering UAV's camera sees it (the frames are the
    scenario's truth: the pad still and level, the UAV 2 m above it), and the log map that names that camera and
    pad; ``(video, map, frames)``.  Rendered once, before the session, so the bridge's camera process only decodes
    and detects (the cost the row measures)."""
    import cv2

    from ..vision import Camera, Pad, render

    cam = Camera(K=np.asarray(CAMERA_K), size=(640, 480))
    pad = Pad.aruco_grid(2, 2, 0.2, 0.05)
    frame = cv2.cvtColor(render(cam, pad, np.eye(3), np.asarray(CAMERA_XI)), cv2.COLOR_GRAY2BGR)
    video = tmp / "pad.avi"
    n = int(round(seconds * 30.0))
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (640, 480))
    for _ in range(n):
        w.write(frame)
    w.release()
    (tmp / "cam.toml").write_text("K = [500.0, 0, 320, 0, 500, 240, 0, 0, 1]\nsize = [640, 480]\n")
    (tmp / "map.toml").write_text('[camera]\nfile = "cam.toml"\n[pad]\nlayout = "aruco_grid"\n')
    return video, tmp / "map.toml", n


def _camera_row(s: Session | None, frames: int, imu_period_ms: float) -> dict[str, Any]:
    """Frames dropped by the camera process (of those in the video) and outputs sent later than one IMU period
    after the UAV IMU sample they reflect (the IMU path held up)."""
    if s is None or not s.stats:
        return {
            "frames": 0,
            "video_frames": frames,
            "dropped": None,
            "dropped_fraction": None,
            "late": None,
            "late_fraction": None,
        }
    counts = s.stats.get("counts", {})
    dropped = counts.get("camera_frames_dropped")
    # the frames the camera process decoded while the bridge ran: its detections (fused, rejected, queued,
    # unusable) and its drops (the video is longer than the session; frames never read are not drops)
    seen = sum(int(counts.get(k, 0)) for k in ("vision_fused", "vision_rejected", "vision_queued", "vision_unusable"))
    offered = seen + int(dropped or 0)
    lat = np.asarray(s.stats.get("latency_us", []), dtype=float) / 1e3
    late = int(np.sum(lat > imu_period_ms)) if lat.size else None
    return {
        "frames": offered,
        "video_frames": frames,
        "dropped": dropped,
        "dropped_fraction": None if dropped is None else dropped / max(offered, 1),
        "vision_fused": counts.get("vision_fused"),
        "outputs": int(lat.size),
        "late": late,
        "late_fraction": None if late is None else late / max(int(lat.size), 1),
        "imu_period_ms": imu_period_ms,
        "latency_p99_ms": _pct(lat, 99),
    }


def run(
    quick: bool,
    out: Path,
    *,
    duration: float | None = None,
    cut_duration: float | None = None,
    signing_duration: float | None = None,
    n_floor: int = 2000,
) -> dict[str, Any]:
    """Run the four sessions (``duration``: the main one's, default 60 s, 20 s ``quick``; ``cut_duration``
    14 / 10 s; ``signing_duration`` 10 / 6 s), print the Targets table and write ``out/live.json``.
    ``n_floor``: samples of the floor and of the in-process streaming step."""
    from ..sim import scenarios
    from .compute import _streaming, floor_step_us

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    main_s = duration or (20.0 if quick else 60.0)
    cut_s = cut_duration or (10.0 if quick else 14.0)
    sig_s = signing_duration or (6.0 if quick else 10.0)
    base = scenarios.get("paper-cascade")
    sensors = dataclasses.replace(realistic_sensors(base.sensors), imu_rate=200.0, vision_rate=30.0)
    sc = with_(base, duration=max(main_s, cut_s, sig_s), sensors=sensors)
    res: dict[str, Any] = {"benchmark": "live", "machine": machine_info(), "targets": TARGETS, "quick": quick}
    # the floor and the in-process step first, on a quiet machine (no bridge running yet)
    floor = floor_step_us(n_floor)
    step = _streaming(n_floor)["CascadeObserver"]["per_imu_sample_us"]
    res["floor"] = floor
    common = {"scenario": sc, "clock_offset": CLOCK_OFFSET_S, "seed": 0}
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        tlog = tmp / "main.tlog"
        sessions = {
            "main": run_session(
                "main",
                {**common, "duration": main_s, "settle": main_s / 2.0},
                bridge_extra=("--log", str(tlog), "--time-floor"),
                tmp=tmp,
            ),
            "cut": run_session(
                "cut",
                {**common, "duration": cut_s, "settle": cut_s / 2.0, "cut": (max(cut_s / 2.0 - 1.0, 1.0), 2.0)},
                tmp=tmp,
            ),
        }
        key = os.urandom(32)
        (tmp / "key").write_bytes(key)
        sessions["signing"] = run_session(
            "signing",
            {**common, "duration": sig_s, "settle": sig_s / 2.0, "signing_key": key, "spoof_rate": 50.0},
            bridge_extra=("--signing-key", str(tmp / "key")),
            tmp=tmp,
        )
        m = sessions["main"]
        res["position"] = position_row(m, tlog, tmp)
        cam_s = cut_s
        frames = 0
        if importlib.util.find_spec("cv2") is not None:
            video, live_map, frames = camera_video(tmp, cam_s + BRIDGE_VIDEO_SLACK_S)
            from ..sim.trajectory import BodyMotion

            # the UAV hovering 2 m above the still, level pad: the video's own view
            hover = dataclasses.replace(
                with_(base, duration=cam_s, sensors=sensors), uav=BodyMotion(p0=CAMERA_XI), target=BodyMotion()
            )
            sessions["camera"] = run_session(
                "camera",
                {"scenario": hover, "clock_offset": CLOCK_OFFSET_S, "seed": 0, "duration": cam_s, "settle": cam_s / 2},
                bridge_extra=("--vision", f"camera:{video}", "--map", str(live_map)),
                tmp=tmp,
            )
    res["camera"] = _camera_row(sessions.get("camera"), frames, 1e3 / sensors.imu_rate)
    res["latency"] = _latency_row(m)
    res["step"] = _step_row(m, floor["per_sample_us"], step)
    res["stamps"] = _stamp_row(m)
    res["cut"] = _cut_row(sessions["cut"])
    res["signing"] = _signing_row(sessions["signing"])
    res["sessions"] = {
        k: {
            "scores": {kk: vv for kk, vv in s.scores.to_dict().items() if kk != "samples"},
            "bridge_stats": {kk: vv for kk, vv in (s.stats or {}).items() if kk not in ("latency_us", "step_us")},
            "bridge_returncode": s.bridge_returncode,
            "bridge_stderr_tail": s.bridge_stderr[-500:],
        }
        for k, s in sessions.items()
    }
    lat, stp, pos, stm, cut, sig = (res[k] for k in ("latency", "step", "position", "stamps", "cut", "signing"))
    # the verdict on the step over the floor timed beside it on the same live path (both woken from the event
    # loop's wait, caches cold); the step over the floor timed in a tight loop is shown too
    step_ratio = next(
        r for r in (stp["live_ratio_same_path"], stp["live_ratio"], stp["in_process_ratio"]) if r is not None
    )
    rows = [
        (
            "IMU received -> output sent, p99 [ms]",
            _fmt(lat["bridge_p99_ms"]),
            f"round trip p99 {_fmt(lat['round_trip_p99_ms'])} ms",
            "<= 5 / <= 1",
            _verdict(lat["bridge_p99_ms"], "latency_p99_ms"),
        ),
        (
            "streaming step / floor",
            _fmt(step_ratio),
            f"step {_fmt(stp['live_step_median_us'])} us live / floor beside it {_fmt(stp['live_floor_median_us'])} "
            f"us; in process {_fmt(stp['in_process_step_us'])} / {_fmt(stp['floor_us'])} us "
            f"= {_fmt(stp['in_process_ratio'])}",
            "<= 8 / <= 3",
            _verdict(step_ratio, "step_over_floor"),
        ),
        (
            "position error after convergence / offline",
            _fmt(pos["ratio"]),
            f"live rms {_fmt(pos['live_rms_m'])} m, its replay {_fmt(pos['replay_rms_m'])} m "
            f"(paper gains offline {_fmt(pos['offline_paper_rms_m'])} m)",
            "<= 1.05 / 1",
            _verdict(pos["ratio"], "position_error_ratio"),
        ),
        (
            f"stamps through TIMESYNC (offset {CLOCK_OFFSET_S:g} s), p99 |err| [ms]",
            _fmt(stm["p99_abs_ms"]),
            f"p50 {_fmt(stm['p50_ms'])} ms, unmapped {stm['unmapped']}",
            "<= 5 / <= 1",
            _verdict(stm["p99_abs_ms"], "stamp_error_p99_ms"),
        ),
        (
            "link cut 2 s and restored",
            "resumed" if cut.get("resumed") else "NOT resumed",
            f"after {_fmt(cut.get('resume_delay_s'))} s; RSS {_fmt(cut.get('rss_before_kb'), 'd')} -> "
            f"{_fmt(cut.get('rss_end_kb'), 'd')} kB",
            "resumes, bounded",
            "ok" if cut.get("resumed") and cut.get("bounded") else "MISSED or not measured",
        ),
        (
            "unsigned spoofed IMU with --signing-key: fused",
            _fmt(sig["spoofed_fused"], "d") if sig["spoofed_fused"] is not None else "-",
            f"{sig['spoofed_sent']} sent, {sig['bridge_bad_signature']} counted as bad signatures",
            "0 / 0",
            "ok" if sig["spoofed_fused"] == 0 else "MISSED or not measured",
        ),
        _camera_table_row(res["camera"]),
    ]
    txt = table(
        ["Targets (relnav bench --only live)", "value", "detail", "bar / goal", "verdict"],
        rows,
        title=f"relnav live vs relnav sim-vehicle on loopback UDP, paper-cascade with realistic noise, 200 Hz IMU, "
        f"30 Hz vision, main session {main_s:g} s (both in use: {res['machine'].get('cores')} cores)",
    )
    failed = {k: s for k, s in sessions.items() if s.bridge_returncode != 0}
    res["bridge_failures"] = {
        k: {"returncode": s.bridge_returncode, "stderr": s.bridge_stderr} for k, s in failed.items()
    }
    for k, s in failed.items():  # a bridge that died explains the empty rows: say so under the table
        last = s.bridge_stderr.strip().splitlines()[-1:] or [""]
        txt += f"\n! session {k}: relnav live exited {s.bridge_returncode}: {last[0][:300]}"
    print(txt)
    res["table"] = txt
    write_json(out, "live", res)
    return res


def _camera_table_row(c: dict[str, Any]) -> tuple[str, str, str, str, str]:
    if c.get("dropped_fraction") is None or c.get("late") is None:
        return (
            "camera 640x480 30 fps: dropped / late",
            "-",
            "not measured (no OpenCV or no bridge stats)",
            "<= 10 % / 0",
            "-",
        )
    ok_bar = c["dropped_fraction"] <= 0.10 and c["late"] == 0
    ok_goal = c["dropped"] == 0 and c["late"] == 0
    return (
        "camera 640x480 30 fps: frames dropped / outputs late",
        f"{100 * c['dropped_fraction']:.1f} % / {c['late']}",
        f"{c['dropped']} of {c['frames']} frames read dropped, {c['vision_fused']} fused; {c['late']} of {c['outputs']} "
        f"outputs more than one IMU period ({c['imu_period_ms']:g} ms) after their IMU sample",
        "<= 10 % / 0",
        "goal" if ok_goal else ("bar" if ok_bar else "MISSED"),
    )


__all__ = [
    "TARGETS",
    "Session",
    "bridge_command",
    "free_udp_port",
    "offline_errors",
    "position_row",
    "run",
    "run_session",
]
