"""The vehicle emulator (``relnav sim-vehicle``) on its own and against ``relnav live`` on loopback UDP.

No timing assertions: the bounds on stamps are correctness bounds (a stamp not mapped through TIMESYNC is off by
the 1000 s clock offset, or by the whole clock), not performance figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("pymavlink")

from relnav.errors import InputError
from relnav.lie import exp_so3
from relnav.live import emulator as em
from relnav.sim import scenarios

OFFSET = 1000.0


def _free_port() -> int:
    from relnav.bench.live import free_udp_port

    return free_udp_port()


# ------------------------------------------------------------------------------------------ pieces


def test_quaternion_round_trip() -> None:
    rng = np.random.default_rng(0)
    for w in rng.normal(scale=2.0, size=(200, 3)):
        R = exp_so3(w)
        q = em.quat_from_rot(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1.0) < 1e-12
        np.testing.assert_allclose(em.rot_from_quat(q), R, atol=1e-12)
    # near a half turn (w ~ 0): Shepperd's other branches
    for axis in np.eye(3):
        R = exp_so3(axis * (np.pi - 1e-9))
        np.testing.assert_allclose(em.rot_from_quat(em.quat_from_rot(R)), R, atol=1e-9)


def test_target_relative_fields_carry_the_measurement() -> None:
    """What the detector sends gives back the bearing (through xi = -(x, y, z)) and the measured normal."""
    rng = np.random.default_rng(1)
    p_BC = np.array([0.05, -0.02, 0.1])
    for _ in range(50):
        xi = rng.normal(size=3) * 4.0
        Rt = exp_so3(rng.normal(size=3))  # R^T: pad frame -> body
        cam = xi + p_BC
        b = cam / np.linalg.norm(cam)
        b_noisy = exp_so3(np.cross(b, rng.normal(size=3)) * 0.01) @ b
        n_noisy = exp_so3(rng.normal(size=3) * 0.02) @ Rt[:, 2]
        f = em.target_relative_fields(xi, b_noisy, n_noisy, Rt, p_BC, 0.005)
        assert f is not None
        xi_back = -np.asarray(f["xyz"])
        cam_back = xi_back + p_BC
        np.testing.assert_allclose(cam_back / np.linalg.norm(cam_back), b_noisy, atol=1e-12)
        assert abs(np.linalg.norm(cam_back) - np.linalg.norm(cam)) < 1e-9  # the true range
        M = em.rot_from_quat(f["q"])
        np.testing.assert_allclose(M[:, 2], n_noisy, atol=1e-9)
        assert np.allclose(f["pos_std"], max(np.linalg.norm(cam) * 0.005, 1e-3))
    nan3 = np.full(3, np.nan)
    assert em.target_relative_fields(xi, nan3, n_noisy, Rt, p_BC, 0.0) is None
    f = em.target_relative_fields(xi, b, nan3, Rt, p_BC, 0.0)
    assert f is not None and f["q"] == (0.0, 0.0, 0.0, 0.0)


def test_clock_view_takes_the_fast_round_trips() -> None:
    """Asymmetric slow replies bias the offset; the estimate keeps the fastest ones."""
    rng = np.random.default_rng(2)
    cv = em.ClockView()
    true_off = 123_456_789_000  # remote - local [ns]
    t = 10**9
    for k in range(200):
        up = 100_000 + (int(rng.integers(0, 5_000_000)) if k % 3 else 0)  # some slow outbound legs
        down = 100_000
        cv.request(t)
        assert cv.reply(t + up + true_off, t, t + up + down)
        t += 10_000_000
    assert not cv.reply(5, 12345, t)  # not a request of ours
    assert cv.offset_ns is not None and abs(cv.offset_ns - true_off) < 10_000
    assert cv.rtt_ns == 200_000


def test_config_rejects_bad_input() -> None:
    sc = scenarios.get("paper-cascade")
    url = "udpout:127.0.0.1:14999"
    with pytest.raises(InputError, match="own system id"):
        em.EmulatorConfig(scenario=sc, url=url, pad_sysid=1)
    with pytest.raises(InputError, match="clock-offset"):
        em.EmulatorConfig(scenario=sc, url=url, clock_offset=-1.0)
    with pytest.raises(InputError, match="autopilot"):
        em.EmulatorConfig(scenario=sc, url=url, autopilot="inav")
    with pytest.raises(InputError, match="cut"):
        em.EmulatorConfig(scenario=sc, url=url, cut=(1.0, 0.0))
    p = argparse.ArgumentParser()
    em.add_arguments(p)
    args = p.parse_args(["--connect", "nonsense", "--scenario", "paper-cascade"])
    with pytest.raises(InputError, match="connection"):
        em.config_from_args(args)
    with pytest.raises(SystemExit):
        p.parse_args(["--connect", url, "--clock-offset", "nan"])


# ------------------------------------------------------------------------------------------ an echo bridge


class _EchoBridge(threading.Thread):
    """A minimal stand-in for relnav live: answers and originates TIMESYNC, and sends each TARGET_RELATIVE back
    as LANDING_TARGET (BODY_FRD) stamped with the latest IMU time mapped into its own (epoch) clock."""

    def __init__(self, port: int, seconds: float) -> None:
        super().__init__(daemon=True)
        from relnav.live.link import monotonic_epoch_us, open_link

        self.clk = monotonic_epoch_us()
        self.link = open_link(f"udpin:127.0.0.1:{port}", source_system=1, source_component=191, clock=self.clk)
        self.seconds = seconds
        self.done = threading.Event()  # set by the test when the emulator has finished
        self.offsets: list[tuple[int, int]] = []
        self.sent = 0

    def run(self) -> None:
        from relnav.live.link import wait_readable

        lk, d = self.link, self.link.mav
        t_end = time.monotonic() + self.seconds
        next_ts = 0.0
        last_imu = None
        while time.monotonic() < t_end and not self.done.is_set():
            if time.monotonic() > next_ts:
                lk.send(d.timesync_encode(0, self.clk() * 1000))
                next_ts = time.monotonic() + 0.1
            for m in lk.recv():
                kind = m.get_type()
                if kind == "TIMESYNC":
                    if m.tc1 == 0:
                        lk.send(d.timesync_encode(self.clk() * 1000, m.ts1))
                    else:
                        rx = self.clk() * 1000
                        self.offsets.append((rx - m.ts1, m.tc1 - (m.ts1 + rx) // 2))
                elif kind == "HIGHRES_IMU" and m.get_srcSystem() == 1:
                    last_imu = m.time_usec
                elif kind == "TARGET_RELATIVE" and self.offsets and last_imu is not None:
                    off = min(self.offsets)[1]  # autopilot - bridge [ns]
                    stamp = int(last_imu - off / 1000)
                    lk.send(d.landing_target_encode(stamp, 0, 12, 0, 0, 1.0, 0, 0, m.x, m.y, m.z, (1, 0, 0, 0), 2, 1))
                    self.sent += 1
            wait_readable([lk], 0.005)
        lk.close()


def test_emulator_scores_an_echo_through_timesync(tmp_path: Path) -> None:
    """The emulator's own TIMESYNC view maps the bridge-clock stamps back: an echo of the detector is scored with
    a position error at float32 round-off and a stamp error far below the 1000 s offset; a 0.5 s cut is seen."""
    port = _free_port()
    bridge = _EchoBridge(port, 6.0)
    bridge.start()
    sc = scenarios.get("paper-coupled")  # a moving deck: a stamp error would show as a position error
    cfg = em.EmulatorConfig(
        scenario=sc,
        url=f"udpout:127.0.0.1:{port}",
        autopilot="px4",
        clock_offset=OFFSET,
        duration=2.5,
        settle=0.2,
        wait=5.0,
        cut=(1.2, 0.5),
    )
    out = tmp_path / "scores.json"
    s = em.run_emulator(cfg, out)
    bridge.done.set()
    bridge.join(timeout=10)
    assert bridge.sent > 0 and s.received.get("LANDING_TARGET", 0) > 0
    assert s.timesync_offset_s is not None and abs(s.timesync_offset_s) > OFFSET  # epoch vs 1000 s boot clock
    assert s.position_error_m is not None and s.position_error_m["max"] < 0.05
    assert s.stamp_error_ms is not None and abs(s.stamp_error_ms["p50"]) < 50.0
    assert s.cut is not None and s.cut["resumed"] and s.cut["outputs_before"] > 0
    assert s.sent["skipped_in_cut"] > 0
    js = json.loads(out.read_text())
    assert js["outputs_scored"] == s.outputs_scored and len(js["samples"]["error_m"]) >= s.outputs_scored


# ------------------------------------------------------------------------------------------ with relnav live


def _run_live(
    tmp_path: Path, cfg_kw: dict[str, Any], bridge_extra: tuple[str, ...] = ()
) -> tuple[em.Scores, dict[str, Any]]:
    from relnav.bench.live import bridge_command

    port = _free_port()
    stats = tmp_path / "stats.json"
    cfg = em.EmulatorConfig(url=f"udpout:127.0.0.1:{port}", wait=120.0, **cfg_kw)
    cmd = bridge_command(port, cfg.autopilot, stats, 200.0, bridge_extra)
    err = tmp_path / "bridge.err"
    with open(err, "w") as fe:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=fe)
        try:
            s = em.run_emulator(cfg, tmp_path / "scores.json")
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=30)
    assert rc == 0, err.read_text()[-2000:]
    return s, json.loads(stats.read_text())


def _scenario(name: str, duration: float) -> Any:
    sc = scenarios.get(name)
    return dataclasses.replace(sc, duration=duration, sensors=dataclasses.replace(sc.sensors, vision_rate=30.0))


@pytest.mark.parametrize(("autopilot", "dur"), [("px4", 6.0), ("ardupilot", 4.0)])
def test_live_bridge_against_emulator(tmp_path: Path, autopilot: str, dur: float) -> None:
    """relnav live fed by the emulator (1000 s clock offset): it answers TIMESYNC, fuses the IMU of both systems
    and the detector's TARGET_RELATIVE, and what it sends converges on the truth once mapped back."""
    s, st = _run_live(
        tmp_path,
        {
            "scenario": _scenario("paper-cascade", dur),
            "autopilot": autopilot,
            "clock_offset": OFFSET,
            "settle": dur / 2,
        },
    )
    genuine = s.sent["HIGHRES_IMU"]
    assert st["counts"]["imu_uav"] > 0.5 * genuine and st["counts"]["imu_uav"] <= genuine
    assert st["counts"]["imu_pad"] > 0 and st["counts"]["vision_fused"] > 0
    assert s.received.get("LANDING_TARGET", 0) > 0 and s.outputs_scored > 0
    # the bridge's clock view: its clock minus the autopilot's, the negative of the emulator's view
    assert abs(st["timesync"]["offset_s"] + s.timesync_offset_s) < 0.05
    if autopilot == "px4":  # stamps through both TIMESYNC views land on the IMU sample they reflect
        assert s.stamp_error_ms is not None and abs(s.stamp_error_ms["p50"]) < 50.0
    pe = s.position_error_m
    assert pe is not None and pe["p95"] < 0.5  # converged: the pad is ~6.4 m away
    js = json.loads((tmp_path / "scores.json").read_text())
    assert js["autopilot"] == autopilot and js["position_error_m"]["rms"] == pe["rms"]


def test_sim_vehicle_command_line(tmp_path: Path) -> None:
    """`relnav sim-vehicle` as a process: with nobody listening it plays the scenario, scores nothing, writes the
    scores and exits 0; SIGTERM ends it early, still scored; bad input is one error line and status 2."""
    port = _free_port()
    out = tmp_path / "s.json"
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "relnav.cli",
            "sim-vehicle",
            "--scenario",
            "level-static",
            "--connect",
            f"udpout:127.0.0.1:{port}",
            "--duration",
            "0.5",
            "--wait",
            "0",
            "--clock-offset",
            "5",
            "--scores",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr
    js = json.loads(out.read_text())
    assert js["sent"]["HIGHRES_IMU"] == 101 and js["outputs_scored"] == 0 and js["position_error_m"] is None
    assert "sim-vehicle level-static (px4)" in p.stdout
    # SIGTERM (or Ctrl-C) mid-run: scored on what was received, scores written, exit 0 (as relnav live)
    out2 = tmp_path / "t.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "relnav.cli", "sim-vehicle", "--connect", f"udpout:127.0.0.1:{port}"]
        + ["--duration", "60", "--wait", "0", "--scores", str(out2)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    assert proc.stderr.readline().startswith("sim-vehicle: ")  # the handlers are in place from here on
    proc.send_signal(signal.SIGTERM)
    stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0
    js2 = json.loads(out2.read_text())
    assert js2["interrupted"] is True and js2["sent"].get("HIGHRES_IMU", 0) < 12001 and "sim-vehicle" in stdout
    bad = subprocess.run(
        [sys.executable, "-m", "relnav.cli", "sim-vehicle", "--connect", "udp:x", "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "connection" in bad.stderr


def test_bench_live_rows(tmp_path: Path) -> None:
    """`relnav bench --only live` in miniature: every measured row of the Targets is filled from real sessions
    (no thresholds on the timings); the cut resumes and no spoofed IMU sample is fused."""
    from relnav.bench import live

    r = live.run(True, tmp_path, duration=4.0, cut_duration=4.5, signing_duration=3.0, n_floor=200)
    assert r["latency"]["outputs"] > 0 and r["latency"]["bridge_p99_ms"] > 0
    assert r["step"]["floor_us"] > 0 and r["step"]["live_step_median_us"] > 0 and r["step"]["live_ratio"] > 0
    pos = r["position"]
    assert pos["outputs"] > 0 and pos["live_rms_m"] < 1.0 and pos["ratio"] is not None
    assert pos["replay_rms_m"] < 1.0  # the bridge's record replays (relnav estimate FILE.tlog)
    assert r["stamps"]["unmapped"] == 0 and abs(r["stamps"]["p50_ms"]) < 50.0
    assert r["cut"]["resumed"] and r["cut"]["outputs_before"] > 0 and r["cut"]["lost_while_cut"] >= 0
    sig = r["signing"]
    assert sig["spoofed_sent"] > 0 and sig["spoofed_fused"] == 0
    assert sig["bridge_bad_signature"] >= sig["spoofed_sent"] // 2  # counted, not silently dropped
    cam = r["camera"]  # the camera session: a pre-rendered video through the bridge's camera process
    if importlib.util.find_spec("cv2") is not None:
        assert cam["frames"] > 0 and cam["dropped"] is not None and cam["late"] is not None
        assert cam["vision_fused"] > 0  # its detections reached the observer
    js = json.loads((tmp_path / "live.json").read_text())
    assert "IMU received -> output sent" in js["table"] and js["signing"]["spoofed_fused"] == 0
