"""``relnav live`` on loopback UDP against a tiny in-test fake autopilot (pymavlink).

Covered: TIMESYNC answered and originated (the offset estimated with a 1000 s clock offset), the outputs of each
``--autopilot`` well-formed (frames, ``distance = |xyz|``), signing (unsigned spoofed IMU: none fused, counted),
other systems ignored and counted, a link drop of 2 s and the resume, the flight record's replay equal to the
live estimates to 1e-9, SIGTERM exit 0.  No timing assertions: loopback under load only delays things.
"""

from __future__ import annotations

import importlib.util
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("pymavlink")

from relnav.live import record
from relnav.live.bridge import Bridge, LiveConfig
from relnav.live.link import open_link
from relnav.live.timesync import TimeSync, fit_offset

OFFSET_S = 1000.0  # the fake autopilot's boot clock starts 1000 s "after" its real start


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def sim() -> Any:
    from relnav.sim.scenarios import get

    return get("paper-cascade").simulate(0)


@dataclass
class Fake:
    """A fake vehicle: autopilot (1, 1), detector (1, 100), pad unit (2, 1) on one UDP socket; plays ``sim`` in
    real time on a boot clock offset by OFFSET_S, answers and originates TIMESYNC, collects what it receives."""

    port: int
    sim: Any
    key: bytes | None = None
    spoof_every: int = 0  # send an unsigned spoofed UAV IMU sample every N samples (with a key)
    other_system: bool = False  # also send IMU from system 42
    pause: tuple[float, float] | None = None  # (start, length) of a link cut [s]
    vision_rate: float = 25.0
    received: list[tuple[int, Any]] = field(default_factory=list)
    timesync_replies: list[tuple[int, int, int]] = field(default_factory=list)  # (ts1, tc1, t_recv) ns
    n_imu: int = 0
    n_spoofed: int = 0
    n_other: int = 0

    def __post_init__(self) -> None:
        self.link = open_link(
            f"udpout:127.0.0.1:{self.port}", source_system=1, source_component=1, signing_key=self.key
        )
        self.m0 = time.monotonic_ns()
        if self.key is not None:
            from relnav.live.link import dialect

            self.plain = dialect().MAVLink(None, srcSystem=1, srcComponent=1)  # unsigned: the spoofer

    def boot_ns(self) -> int:
        return time.monotonic_ns() - self.m0 + int(OFFSET_S * 1e9)

    def send_as(self, sysid: int, comp: int, msg: Any) -> None:
        mav = self.link.mav
        old = (mav.srcSystem, mav.srcComponent)
        mav.srcSystem, mav.srcComponent = sysid, comp
        try:
            self.link.send(msg)
        finally:
            mav.srcSystem, mav.srcComponent = old

    def poll(self) -> None:
        for m in self.link.recv():
            t = self.boot_ns()
            typ = m.get_type()
            if typ == "TIMESYNC":
                if m.tc1 == 0:
                    self.link.send(self.link.mav.timesync_encode(t, m.ts1))
                else:
                    self.timesync_replies.append((int(m.ts1), int(m.tc1), t))
            else:
                self.received.append((t, m))

    def run(self, duration: float) -> None:
        d = self.sim
        mav = self.link.mav
        n = min(len(d.t), int(duration * 200))
        jv = 0
        vis_every = 1.0 / self.vision_rate
        next_vis = 0.0
        next_ts = 0.0
        start_ns = self.boot_ns()
        for k in range(n):
            t_k = float(d.t[k] - d.t[0])
            if self.pause and self.pause[0] <= t_k < self.pause[0] + self.pause[1]:
                self._sleep_until(start_ns + int(t_k * 1e9))
                self.poll()
                continue
            self._sleep_until(start_ns + int(t_k * 1e9))
            self.poll()
            stamp_us = (start_ns + int(t_k * 1e9)) // 1000
            w, a = d.omega_B[k], d.a_B[k]
            self.link.send(mav.highres_imu_encode(stamp_us, *a, *w, 0, 0, 0, 0, 0, 0, 0, 0x3F, 0))
            self.n_imu += 1
            self.send_as(2, 1, mav.highres_imu_encode(stamp_us, *d.a_T[k], *d.omega_T[k], 0, 0, 0, 0, 0, 0, 0, 0x3F, 0))
            if k % 4 == 0:
                self.link.send(mav.attitude_quaternion_encode(stamp_us // 1000, 1, 0, 0, 0, 0, 0, 0))
                self.link.send(mav.local_position_ned_encode(stamp_us // 1000, 0, 0, -5, 0, 0, 0))
            if self.spoof_every and k % self.spoof_every == 0:
                buf = self.plain.highres_imu_encode(
                    stamp_us + 1, 0, 0, -30, 3, 3, 3, 0, 0, 0, 0, 0, 0, 0, 0x3F, 0
                ).pack(self.plain)
                self.link.conn.write(buf)
                self.n_spoofed += 1
            if self.other_system and k % 10 == 0:
                self.send_as(42, 1, mav.highres_imu_encode(stamp_us, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F, 0))
                self.n_other += 1
            if t_k >= next_vis:
                next_vis += vis_every
                while jv < len(d.t_vis) and d.t_vis[jv] < d.t[k]:
                    jv += 1
                xi, R = d.xi[k], d.R[k]
                q = record.matrix_to_quat_wxyz(R.T)
                self.send_as(
                    1, 100,
                    mav.target_relative_encode(stamp_us, 0, 1, *(-xi), (0.02, 0.02, 0.02), 0.05, q, (1, 0, 0, 0), 2),
                )  # fmt: skip
            if t_k >= next_ts:
                next_ts += 0.5
                self.link.send(mav.timesync_encode(0, self.boot_ns()))
        self.poll()

    def _sleep_until(self, t_ns: int) -> None:
        while True:
            dt = (t_ns - self.boot_ns()) / 1e9
            if dt <= 0:
                return
            time.sleep(min(dt, 0.002))
            self.poll()

    def of_type(self, typ: str) -> list[Any]:
        return [m for _, m in self.received if m.get_type() == typ]


def run_pair(cfg: LiveConfig, fake_kw: dict[str, Any], sim: Any, duration: float, *, keep_finals: bool = False):
    bridge = Bridge(cfg, keep_finals=keep_finals)
    bridge.open()
    errors: list[BaseException] = []

    def loop() -> None:
        try:
            bridge._loop()
        except BaseException as e:  # noqa: BLE001 - re-raised in the test below
            errors.append(e)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    fake = Fake(port=int(cfg.connect[0].rsplit(":", 1)[1]), sim=sim, **fake_kw)
    try:
        fake.run(duration)
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            fake.poll()
            time.sleep(0.01)
    finally:
        bridge.stop()
        th.join(timeout=10)
        bridge.close()
    if errors:
        raise errors[0]
    return bridge, fake


def cfg_for(port: int, **kw: Any) -> LiveConfig:
    base: dict[str, Any] = {"connect": (f"udpin:127.0.0.1:{port}",), "pad": "sysid:2", "quiet": True}
    base.update(kw)
    return LiveConfig(**base)


# ------------------------------------------------------------------------------------------ unit: timesync


def test_timesync_fit_robust_to_outliers() -> None:
    rng = np.random.default_rng(1)
    off, skew = 1000e9, 40e-6
    samples = []
    for k in range(100):
        t = k * 0.5e9
        rtt = 0.3e6 + rng.uniform(0, 0.2e6)
        bias = 0.0
        if k % 7 == 0:  # a delayed reply: one leg 20 ms late
            rtt += 20e6
            bias = 10e6
        samples.append((t, off + skew * t + bias + rng.normal(0, 20e3), rtt))
    f = fit_offset(samples)
    assert f is not None
    assert abs(f.offset_at(30e9) - (off + skew * 30e9)) < 0.2e6  # 0.2 ms, despite 10 ms outliers
    assert abs(f.skew - skew) < 5e-6
    s = 1234.5e9 + f.offset_at(1234.5e9)
    assert abs(f.to_bridge_ns(s) - 1234.5e9) < 1.0


def test_timesync_answers_requests_and_rejects_foreign_replies() -> None:
    now = [5_000_000_000]
    ts = TimeSync(lambda: now[0])

    class M:
        def __init__(self, tc1: int, ts1: int) -> None:
            self.tc1, self.ts1 = tc1, ts1

    assert ts.handle(M(0, 77)) == (now[0], 77)  # a request: answered with our time, ts1 echoed
    assert ts.handle(M(123, 999)) is None and ts.fit is None  # a reply to no request of ours
    _, ts1 = ts.request()
    now[0] += 2_000_000
    ts.handle(M(ts1 + 1_000_000 + 10**12, ts1))
    assert ts.fit is not None and abs(ts.fit.offset_ns - 10**12) < 1


# ------------------------------------------------------------------------------------------ loopback


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot", "px4-vte"])
def test_outputs_per_autopilot(sim: Any, autopilot: str) -> None:
    port = free_port()
    # (px4: the benchmark's --time-floor too, which must not change what is sent)
    bridge, fake = run_pair(cfg_for(port, autopilot=autopilot, time_floor=autopilot == "px4"), {}, sim, 5.0)
    st = bridge.stats()
    if autopilot == "px4":  # the floor timed beside every UAV IMU step
        assert len(st["floor_us"]) == len(st["step_us"]) > 0 and min(st["floor_us"]) > 0
    else:
        assert st["floor_us"] == []
    # TIMESYNC: the bridge answered ours, originated its own, and found the 1000 s offset
    assert fake.timesync_replies, "the bridge answered no TIMESYNC request"
    assert st["counts"]["timesync_answered"] >= len(fake.timesync_replies)
    fit = bridge._timesync[1].fit
    assert fit is not None
    # autopilot - bridge = (mono - m0 + OFFSET) - (base + mono - mono0): both clocks are known in this process
    true_offset = int(OFFSET_S * 1e9) - fake.m0 - bridge.clock.base_ns + bridge.clock.mono0_ns
    assert abs(fit.offset_at(bridge.clock.ns()) - true_offset) < 5e6  # within 5 ms (loopback)
    for ts1, tc1, t3 in fake.timesync_replies:  # the bridge's time in its replies is its own clock
        mid_bridge = (ts1 + t3) / 2 - true_offset
        assert abs(tc1 - mid_bridge) < 0.5 * (t3 - ts1) + 5e6
    assert bridge.counts.imu_uav > 0.8 * fake.n_imu and bridge.counts.vision_fused > 10
    if autopilot == "px4-vte":
        outs = fake.of_type("TARGET_RELATIVE")
    else:
        outs = fake.of_type("LANDING_TARGET")
    assert outs, f"no output sent; reason: {bridge._reason}"
    assert not [m for m in fake.of_type("LANDING_TARGET" if autopilot == "px4-vte" else "TARGET_RELATIVE")]
    xi_true = sim.xi[: len(sim.t)]
    for m in outs:
        # the stamp is the bridge clock (UNIX epoch us) of an IMU sample: mapped back into the fake's clock it
        # falls within the run
        stamp = m.time_usec if autopilot != "px4-vte" else m.timestamp
        assert stamp > 10**15
        boot = (stamp * 1000 + fit.offset_at(stamp * 1000)) / 1e9
        assert OFFSET_S - 1 < boot < OFFSET_S + 10
        if autopilot == "ardupilot":
            assert m.frame == 12 and m.position_valid == 1  # MAV_FRAME_BODY_FRD
            assert m.distance > 0
            assert abs(m.distance - math.sqrt(m.x**2 + m.y**2 + m.z**2)) < 1e-5 * m.distance
            pos = np.array([m.x, m.y, m.z])
        elif autopilot == "px4":
            assert m.frame == 1 and m.position_valid == 1  # MAV_FRAME_LOCAL_NED
            pos = np.array([m.x, m.y, m.z]) - np.array([0, 0, -5])  # p_T - p_B with Q_B = I
        else:
            assert m.frame == 1 and m.type == 2  # TARGET_OBS_FRAME_BODY_FRD, VISION_FIDUCIAL
            assert all(s > 0 and math.isfinite(s) for s in m.pos_std)
            assert abs(np.linalg.norm(m.q_target) - 1) < 1e-5 and abs(np.linalg.norm(m.q_sensor) - 1) < 1e-5
            pos = np.array([m.x, m.y, m.z])
        # what is sent is near the truth (the pad from the vehicle, -xi), after the observer is valid
        err = np.min(np.linalg.norm(xi_true + pos, axis=1))
        assert err < 1.0
    health = {m.name for m in fake.of_type("NAMED_VALUE_FLOAT")}
    assert {"rn_valid", "rn_sig_pos", "rn_n_brg"} <= health


def test_signing_spoofed_imu_not_fused_and_other_systems_ignored(sim: Any, tmp_path: Path) -> None:
    key = bytes(range(32))
    port = free_port()
    log = tmp_path / "signed.tlog"
    bridge, fake = run_pair(
        cfg_for(port, autopilot="ardupilot", signing_key=key, log=str(log)),
        {"key": key, "spoof_every": 5, "other_system": True},
        sim,
        3.0,
    )
    st = bridge.stats()
    assert fake.n_spoofed > 50
    assert st["link"]["bad_signature"].get("1", 0) == fake.n_spoofed  # every spoofed one counted
    # none fused: every UAV IMU sample given to the observer is in the record, and none carries the spoofed
    # values (gyro 3 rad/s on each axis)
    from relnav.live.link import dialect

    mav = dialect().MAVLink(None)
    given = []
    for _, buf in record.entries(log):
        if record.packet_source(buf)[1] == record.RECORD_COMPONENT:
            m = mav.decode(bytearray(buf))
            if m.get_type() == "HIGHRES_IMU" and m.id == record.IMU_UAV:
                given.append((m.xgyro, m.ygyro, m.zgyro))
    assert len(given) == bridge.counts.imu_uav > 100
    # the spoofed packets are in the record as they came (unsigned, from the autopilot's ids), not as inputs
    spoofs = 0
    for _, buf in record.entries(log):
        if record.packet_source(buf) == (1, 1) and buf[0] == 0xFD and not buf[2] & 1:
            spoofs += mav.decode(bytearray(buf)).get_type() == "HIGHRES_IMU"
    assert spoofs == fake.n_spoofed
    assert not any(g == (3.0, 3.0, 3.0) for g in given)
    assert bridge.counts.imu_uav <= fake.n_imu
    assert st["link"]["other_system"] >= fake.n_other > 0
    assert fake.of_type("LANDING_TARGET"), bridge._reason  # the genuine, signed stream still works


def test_link_drop_and_resume(sim: Any) -> None:
    port = free_port()
    # 10 s after the link comes back: the recovered observer needs its normal inside the gate again before it is
    # valid (several seconds after a restart, more on a loaded machine), so the margin is wide (no timing bound)
    bridge, fake = run_pair(cfg_for(port, autopilot="ardupilot"), {"pause": (4.0, 2.0)}, sim, 16.0)
    outs = [(t, m) for t, m in fake.received if m.get_type() == "LANDING_TARGET"]
    assert outs
    t_start = min(t for t, _ in fake.received)
    after = [t for t, _ in outs if (t - t_start) / 1e9 > 6.3]
    assert after, f"no output after the link resumed ({bridge._reason})"
    st = bridge._obs.status
    assert st.recoveries >= 1  # the observer restarted after the gap instead of integrating across it
    assert st.buffer_snapshots <= bridge._obs.max_snapshots


def test_record_replay_equals_live(sim: Any, tmp_path: Path) -> None:
    from relnav.pipeline import estimate_log

    log = tmp_path / "flight.tlog"
    port = free_port()
    bridge, fake = run_pair(cfg_for(port, autopilot="px4-vte", log=str(log)), {}, sim, 4.0, keep_finals=True)
    assert log.stat().st_size > 0 and bridge.finals
    res = estimate_log(log, streaming=True)
    res_m = estimate_log(log)  # the default merged offline run of the same record
    live_t = np.array([t for t, *_ in bridge.finals]) / 1e6
    live_xi = np.array([x for _, _, x, _ in bridge.finals])
    live_R = np.array([R for _, R, _, _ in bridge.finals])
    for r in (res, res_m):
        c = r.columns
        t = np.asarray(c["t"])
        assert len(t) == len(live_t)
        assert np.allclose(t, live_t, atol=1e-5, rtol=0)
        xi = np.stack([c["xi_x"], c["xi_y"], c["xi_z"]], axis=1)
        R = np.stack([c[f"R_{i}{j}"] for i in (1, 2, 3) for j in (1, 2, 3)], axis=1).reshape(-1, 3, 3)
        assert np.abs(xi - live_xi).max() < 1e-9
        assert np.abs(R - live_R).max() < 1e-9
    # what was sent is the final estimate at its stamp (to float32; to a held pad IMU sample where the output went
    # before the pad's sample of that instant), except at the capture times of detections that arrived after the
    # output was sent (the fake sends a detection after the IMU samples of its instant): the final estimate there
    # has it, the output could not
    from relnav.live.link import dialect

    mav = dialect().MAVLink(None)
    captured = set()
    for _, buf in record.entries(log):
        if record.packet_source(buf)[1] == record.RECORD_COMPONENT:
            m = mav.decode(bytearray(buf))
            if m.get_type() == "TARGET_RELATIVE":
                captured.add(int(m.timestamp))
    finals = {t: x for t, _, x, _ in bridge.finals}
    outs = fake.of_type("TARGET_RELATIVE")
    assert outs and captured
    diffs = [np.linalg.norm(np.array([m.x, m.y, m.z]) + finals[m.timestamp]) for m in outs if m.timestamp in finals]
    assert len(diffs) == len(outs)
    clean = [d for d, m in zip(diffs, outs) if m.timestamp not in captured]
    assert len(clean) > len(outs) / 2
    assert max(clean) < 2e-3, max(clean)


def test_sigterm_exits_zero(tmp_path: Path) -> None:
    port = free_port()
    log = tmp_path / "x.tlog"
    stats = tmp_path / "s.json"
    p = subprocess.Popen(
        [sys.executable, "-m", "relnav.cli", "live", "--connect", f"udpin:127.0.0.1:{port}", "--duration", "60",
         "--log", str(log), "--stats", str(stats), "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while not log.exists() and time.monotonic() < deadline:  # started: the record is opened first
            time.sleep(0.1)
        time.sleep(0.5)
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err.decode()
    assert stats.exists() and log.stat().st_size > 0
    # and --duration ends it by itself
    r = subprocess.run(
        [sys.executable, "-m", "relnav.cli", "live", "--connect", f"udpin:127.0.0.1:{port}", "--duration", "1",
         "--quiet"],
        capture_output=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr.decode()


def test_camera_process_feeds_vision(tmp_path: Path) -> None:
    """``--vision camera:VIDEO``: frames of a rendered pad detected in the child process, fused and recorded."""
    cv2 = pytest.importorskip("cv2")
    from types import SimpleNamespace

    from relnav.vision import Camera, Pad, render

    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    cam = Camera(K=K, size=(640, 480))
    pad = Pad.aruco_grid(2, 2, 0.2, 0.05)
    xi = np.array([0.05, -0.03, -2.0])  # 2 m above the pad, level
    img = render(cam, pad, np.eye(3), xi)
    video = tmp_path / "pad.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (640, 480))
    frame = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    for _ in range(90):
        w.write(frame)
    w.release()
    (tmp_path / "cam.toml").write_text("K = [500.0, 0, 320, 0, 500, 240, 0, 0, 1]\nsize = [640, 480]\n")
    (tmp_path / "map.toml").write_text('[camera]\nfile = "cam.toml"\n[pad]\nlayout = "aruco_grid"\n')
    n = 2000
    t = np.arange(n) * 0.005
    z3 = np.zeros((n, 3))
    g = np.tile([0.0, 0.0, -9.81], (n, 1))
    still = SimpleNamespace(
        t=t, omega_B=z3, a_B=g, omega_T=z3, a_T=g, xi=np.tile(xi, (n, 1)), R=np.tile(np.eye(3), (n, 1, 1)), t_vis=t
    )
    log = tmp_path / "cam.tlog"
    port = free_port()
    view = free_port() if importlib.util.find_spec("foxglove") else None
    cfg = cfg_for(
        port, pad="static", vision=f"camera:{video}", map=str(tmp_path / "map.toml"), log=str(log), foxglove=view
    )
    bridge, _ = run_pair(cfg, {}, still, 4.0)
    c = bridge.counts
    assert c.vision_fused + c.vision_queued > 20, dataclasses_repr(c)
    if view is not None:  # the live view got the camera's frames with their detections
        assert c.view_images >= 5
    # the detections measured the pose: the observer's position is the rendered one
    assert np.linalg.norm(bridge._obs.xi - xi) < 0.1


def dataclasses_repr(x: Any) -> str:
    import dataclasses

    return repr(dataclasses.asdict(x))


def test_foxglove_view_serves_and_publishes() -> None:
    pytest.importorskip("foxglove")
    from types import SimpleNamespace

    from relnav.errors import InputError
    from relnav.live.view import LiveView

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    view = LiveView(port)
    try:
        est = SimpleNamespace(R=np.eye(3), xi=np.array([0.0, 1.0, -5.0]), v=np.zeros(3), P=np.eye(6) * 0.01)
        st = SimpleNamespace(
            sigma_position=0.1, sigma_tilt_deg=0.5, valid=True, observable=None, n_fused_bearing=3,
            n_fused_normal=3, rejected={"stale": 0},
        )  # fmt: skip
        view.publish(1_700_000_000_000_000, est, st)
        with socket.create_connection(("127.0.0.1", port), timeout=5):  # the WebSocket server listens
            pass
        with pytest.raises(InputError):  # the same port again: a clear error, not a traceback
            LiveView(port)
    finally:
        view.close()


def test_tcp_link_reconnects_after_drop() -> None:
    """A TCP link whose peer goes away is reopened (every RECONNECT_INTERVAL) and reads again."""
    from relnav.live.link import dialect, open_link

    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen(2)
    port = srv.getsockname()[1]
    lk = open_link(f"tcp:127.0.0.1:{port}", source_system=1, source_component=191)
    mav = dialect().MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        c1, _ = srv.accept()
        c1.sendall(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav))
        got: list[Any] = []
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            got = lk.recv()
            time.sleep(0.01)
        assert [m.get_type() for m in got] == ["HEARTBEAT"]
        c1.close()  # the peer drops
        deadline = time.monotonic() + 5
        while not lk.stats.disconnected and time.monotonic() < deadline:
            lk.recv()
            time.sleep(0.01)
        assert lk.stats.disconnected
        srv.settimeout(5)
        got = []
        deadline = time.monotonic() + 5
        c2 = None
        while not got and time.monotonic() < deadline:
            got = lk.recv()  # reconnects when the interval has passed
            if c2 is None and lk.stats.reconnects:
                c2, _ = srv.accept()
                c2.sendall(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav))
            time.sleep(0.01)
        assert lk.stats.reconnects == 1 and not lk.stats.disconnected
        assert [m.get_type() for m in got] == ["HEARTBEAT"]
        if c2 is not None:
            c2.close()
    finally:
        lk.close()
        srv.close()


def test_map_noise_gives_tuned_gains_and_bad_tables_are_named(tmp_path: Path) -> None:
    from relnav.errors import ConfigError
    from relnav.live.bridge import load_live_map, observer_gains
    from relnav.tuning import tuned_gains

    noise = {"gyro_noise": 0.003, "accel_noise": 0.03, "bearing_noise": 0.004, "normal_noise": 0.02, "vision_rate": 30}
    body = "\n".join(f"{k} = {v}" for k, v in noise.items())
    p = tmp_path / "m.toml"
    p.write_text(f"[camera]\np_BC = [0.1, 0.0, 0.05]\n[noise]\n{body}\n")
    lm = load_live_map(p)
    g = observer_gains("coupled", lm)
    want = tuned_gains("coupled", **{k: float(v) for k, v in noise.items()})
    assert all(g[k] == v for k, v in want.items())
    assert g["p_BC"] == (0.1, 0.0, 0.05) and lm.normal_sigma == 0.02
    assert observer_gains("cascade", load_live_map(None)) == {}  # no map: the defaults
    p.write_text("[noise]\ngyro_noise = 0.003\n")
    with pytest.raises(ConfigError, match="missing"):
        load_live_map(p)
    p.write_text("[camera]\np_BC = [0.1, 0.0, 0.05]\n[vison]\nkind = 1\n")
    with pytest.raises(ConfigError, match="vison"):
        load_live_map(p)
