"""Readers of PX4 ULog (the real sample log), ArduPilot DataFlash (a fixture written with pymavlink's DFFormat
packing), MAVLink LANDING_TARGET telemetry and CSV/Parquet tables (time units, delimiters)."""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

import relnav.logs as logs
from relnav.errors import ConfigError, InputError
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams

from helpers import write_dataflash

DATA = Path(__file__).parent / "data" / "px4"
ULOG = DATA / "sample.ulg"


def _quiet_read_full(*a: object) -> logs.LogData:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", logs.LogWarning)
        return logs.read_full(*a)


# ------------------------------------------------------------------------------------------- PX4 ULog


def test_ulog_static_pad_against_pyulog() -> None:
    pyulog = pytest.importorskip("pyulog")
    data = _quiet_read_full(ULOG)
    ref = pyulog.ULog(str(ULOG), ["sensor_combined"]).get_dataset("sensor_combined").data
    log = data.log
    assert data.format == "ulog" and data.target == "static"
    assert any("static pad" in n for n in data.notes) and not [n for n in data.notes if "damaged" in n]
    n = len(ref["timestamp"])
    assert n == 17070 and len(log.t) == n and log.synchronous
    np.testing.assert_array_equal(log.t, ref["timestamp"] * 1e-6)  # µs -> s, boot time kept
    span = log.t[-1] - log.t[0]
    assert 68.0 < span < 70.0  # 68.9 s of flight (data/README.md)
    np.testing.assert_array_equal(log.omega_B[:, 1], ref["gyro_rad[1]"].astype(float))  # FRD: as logged
    np.testing.assert_array_equal(log.a_B[:, 2], ref["accelerometer_m_s2[2]"].astype(float))
    # units: the accelerometer's norm is about g (m/s^2, not g), the gyro in rad/s (not deg/s)
    assert 9.0 < np.median(np.linalg.norm(log.a_B, axis=1)) < 10.6
    assert np.percentile(np.abs(log.omega_B), 99) < 5.0
    assert np.all(log.omega_T == 0.0) and np.all(log.a_T == [0.0, 0.0, -9.81])
    # IMU-only propagation with the static pad runs (no vision: this once crashed)
    h = run_offline(
        ObserverParams.cascade(), log.t, log.omega_B, log.a_B, log.omega_T, log.a_T, xi0=np.zeros(3), R0=np.eye(3)
    )
    assert h.R.shape == (n, 3, 3) and np.all(np.isfinite(h.R))


def test_ulog_truncated_and_bad_topic(tmp_path: Path) -> None:
    pytest.importorskip("pyulog")
    cut = tmp_path / "cut.ulg"
    raw = ULOG.read_bytes()
    cut.write_bytes(raw[: len(raw) // 2])
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        data = logs.read_full(cut)
    dmg = [str(x.message) for x in w if "damaged" in str(x.message)]
    assert len(dmg) == 1 and "stops at" in dmg[0] and "\n" not in dmg[0]
    full = _quiet_read_full(ULOG).log
    k = len(data.log.t)
    assert 0.2 * len(full.t) < k < 0.8 * len(full.t)
    np.testing.assert_array_equal(data.log.omega_B, full.omega_B[:k])  # read exactly up to the damage
    (tmp_path / "m.toml").write_text('[uav_imu]\nsource = "vehicle_attitude"\n')
    with pytest.raises(InputError, match=r"uav_imu.source.*vehicle_attitude.*no gyro_rad"):
        logs.read(ULOG, tmp_path / "m.toml")
    (tmp_path / "m2.toml").write_text('[uav_imu]\nsource = "sensor_gyro_fft"\n')
    with pytest.raises(InputError, match=r"uav_imu.source.*not in the ULog"):
        logs.read(ULOG, tmp_path / "m2.toml")


# ------------------------------------------------------------------------------------ ArduPilot DataFlash


def test_dataflash_imu(tmp_path: Path) -> None:
    pytest.importorskip("pymavlink")
    rng = np.random.default_rng(5)
    t = 12.5 + np.arange(400) * 0.0025
    gyro = rng.normal(scale=0.2, size=(400, 3)).astype(np.float32).astype(float)
    acc = (np.array([0.1, -0.2, -9.8]) + rng.normal(scale=0.05, size=(400, 3))).astype(np.float32).astype(float)
    f = tmp_path / "flight.bin"
    write_dataflash(f, t, gyro, acc)
    data = _quiet_read_full(f)
    assert data.format == "dataflash" and data.target == "static"
    assert not [n for n in data.notes if "damaged" in n]  # a whole file: no false alarm
    np.testing.assert_allclose(data.log.t, t, atol=1e-9)
    np.testing.assert_array_equal(data.log.omega_B, gyro)  # instance 0, FRD as logged
    np.testing.assert_array_equal(data.log.a_B, acc)
    (tmp_path / "m.toml").write_text("[uav_imu]\ninstance = 1\n")
    d1 = _quiet_read_full(f, tmp_path / "m.toml")
    np.testing.assert_allclose(d1.log.omega_B, gyro + 0.5, atol=1e-6)
    (tmp_path / "m2.toml").write_text('[uav_imu]\nsource = "IMU2"\n')
    with pytest.raises(InputError, match=r"uav_imu.source: no 'IMU2' messages"):
        logs.read(f, tmp_path / "m2.toml")
    # truncated in the middle of a record: read up to it, one warning
    raw = f.read_bytes()
    cut = tmp_path / "cut.bin"
    cut.write_bytes(raw[: len(raw) // 2 + 7])
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        dc = logs.read_full(cut)
    msgs = [str(x.message) for x in w if "damaged" in str(x.message)]
    assert len(msgs) == 1 and "stops at" in msgs[0]
    k = len(dc.log.t)
    assert 150 < k < 250
    np.testing.assert_array_equal(dc.log.omega_B, gyro[:k])


def test_landing_target_tlog(tmp_path: Path) -> None:
    """LANDING_TARGET messages (MAVLink 2, written with pymavlink's encoder into a .tlog) as vision of a CSV
    IMU log: bearing from the angles, range from the distance, normal from q when position_valid."""
    pytest.importorskip("pymavlink")
    from pymavlink.dialects.v20 import common as mav

    from relnav.logs.vision import quat_to_matrix

    rng = np.random.default_rng(11)
    m = 20
    t_v = 1.0 + 0.05 * np.arange(m)
    ax, ay = rng.uniform(-0.4, 0.4, m), rng.uniform(-0.3, 0.3, m)
    dist = rng.uniform(2.0, 8.0, m)
    q_xyzw = rng.normal(size=(m, 4))
    q_xyzw /= np.linalg.norm(q_xyzw, axis=1, keepdims=True)
    mv = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    buf = bytearray()
    for k in range(m):
        q = [q_xyzw[k, 3], *q_xyzw[k, :3]]  # MAVLink order w, x, y, z
        msg = mav.MAVLink_landing_target_message(
            int(round(t_v[k] * 1e6)),
            0,
            mav.MAV_FRAME_BODY_FRD,
            ax[k],
            ay[k],
            dist[k],
            0.1,
            0.1,
            0.0,
            0.0,
            0.0,
            q,
            0,
            k % 2,
        )
        buf += struct.pack(">Q", int((1.7e9 + t_v[k]) * 1e6)) + msg.pack(mv)
    (tmp_path / "lt.tlog").write_bytes(bytes(buf))
    # IMU log in a ;-separated CSV with times in ms
    t = np.arange(0, 3001, 5.0)
    lines = ["t;omega_B_x;omega_B_y;omega_B_z;a_B_x;a_B_y;a_B_z"]
    lines += [f"{x:g};0;0;0;0;0;-9.81" for x in t]
    (tmp_path / "imu.csv").write_text("\n".join(lines) + "\n")
    R_BC = quat_to_matrix(np.array([0.1, -0.2, 0.3, 0.9]))[0]
    p_BC = np.array([0.05, 0.02, 0.1])
    rows = "[" + ",".join("[" + ",".join(repr(float(x)) for x in r) + "]" for r in R_BC) + "]"
    (tmp_path / "m.toml").write_text(f"""time_unit = "ms"
[vision]
log = "lt.tlog"
kind = "landing_target"
[camera]
R_BC = {rows}
p_BC = [{", ".join(repr(float(x)) for x in p_BC)}]
""")
    data = _quiet_read_full(tmp_path / "imu.csv", tmp_path / "m.toml")
    log = data.log
    assert log.t[-1] == pytest.approx(3.0) and data.target == "static"
    vis = data.vision_rows
    np.testing.assert_allclose(log.t[vis], t_v, atol=1e-9)
    d_C = np.stack([np.tan(ax), np.tan(ay), np.ones(m)], 1)
    d_C /= np.linalg.norm(d_C, axis=1, keepdims=True)
    np.testing.assert_allclose(log.bearing[vis], -(d_C @ R_BC.T), atol=1e-6)  # float32 angles on the wire
    np.testing.assert_allclose(data.range[vis], dist, rtol=1e-6)
    np.testing.assert_allclose(data.xi_meas[vis], -(d_C @ R_BC.T) * dist[:, None] - p_BC, atol=1e-5)
    valid = np.arange(m) % 2 == 1
    eta = R_BC @ quat_to_matrix(q_xyzw) @ np.array([0, 0, 1.0])
    np.testing.assert_allclose(log.normal[vis][valid], eta[valid], atol=1e-6)
    assert np.all(np.isnan(log.normal[vis][~valid]))


# ------------------------------------------------------------------------------------------ tables


@pytest.mark.parametrize("sep,unit,scale", [(",", "s", 1.0), (";", "us", 1e6), ("\t", "ns", 1e9), (" ", "ms", 1e3)])
def test_table_time_units_and_delimiters(tmp_path: Path, sep: str, unit: str, scale: float) -> None:
    rng = np.random.default_rng(2)
    t = 100.0 + 0.01 * np.arange(50)
    w, a = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    head = [
        "t",
        *(f"omega_B_{c}" for c in "xyz"),
        *(f"a_B_{c}" for c in "xyz"),
        *(f"omega_T_{c}" for c in "xyz"),
        *(f"a_T_{c}" for c in "xyz"),
    ]
    rows = [sep.join(head)]
    for k in range(50):
        tk = round(t[k] * scale) if scale > 1 else t[k]
        rows.append(sep.join(repr(float(x)) for x in [tk, *w[k], *a[k], *a[k], *w[k]]))
    f = tmp_path / "log.csv"
    f.write_text("\n".join(rows) + "\n")
    (tmp_path / "m.toml").write_text(f'time_unit = "{unit}"\n')
    log = logs.read(f, tmp_path / "m.toml")
    np.testing.assert_allclose(log.t, t, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(log.omega_B, w)
    np.testing.assert_array_equal(log.omega_T, a)
    if sep == ",":
        pytest.importorskip("pyarrow")
        import pandas as pd

        df = pd.read_csv(f)
        df.to_parquet(tmp_path / "log.parquet")
        lp = logs.read(tmp_path / "log.parquet", tmp_path / "m.toml")
        np.testing.assert_array_equal(lp.a_T, w)


def test_table_without_target_and_bad_values(tmp_path: Path) -> None:
    f = tmp_path / "imu.csv"
    f.write_text("t,omega_B_x,omega_B_y,omega_B_z,a_B_x,a_B_y,a_B_z\n0,0,0,0,0,0,-9.81\n0.01,0,0,x,0,0,-9.81\n")
    with pytest.raises(InputError, match=r"row 3, column omega_B_z: not a number"):
        logs.read(f)
    f.write_text("time,omega_B_x,omega_B_y,omega_B_z,a_B_x,a_B_y,a_B_z\n0,0,0,0,0,0,-9.81\n0.01,0,0,0,0,0,-9.81\n")
    (tmp_path / "m.toml").write_text('[target_imu]\nsource = "level"\n')
    data = logs.read_full(f, tmp_path / "m.toml")
    assert data.target == "level" and not data.notes
    (tmp_path / "m2.toml").write_text('[target_imu]\nsource = "level"\nframe = "flu"\n')
    with pytest.raises(ConfigError, match="target_imu.frame"):
        logs.read(f, tmp_path / "m2.toml")
    with pytest.raises(InputError, match="unknown log type"):
        logs.read(tmp_path / "m.toml")


def test_missing_extra_names_pip_install(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "pyulog", None)  # import pyulog -> ImportError
    with pytest.raises(InputError, match=r"pip install 'relnav\[px4\]'"):
        logs.read(ULOG)
    monkeypatch.setitem(sys.modules, "mcap.writer", None)
    from relnav.logs.mcap_out import write_mcap

    with pytest.raises(InputError, match=r"pip install 'relnav\[mcap\]'"):
        write_mcap("x.mcap", np.zeros(1), np.eye(3)[None], np.zeros((1, 3)))


def test_ulog_frames_against_px4_attitude() -> None:
    """The frames are right: gyro-only propagation of R (static pad: R = Q_B) from PX4's own attitude estimate
    stays within 2 deg of it over every 5 s window of the real flight; the FLU reading of the same gyro
    (the wrong convention for PX4) is off by tens of degrees in the manoeuvring window."""
    pyulog = pytest.importorskip("pyulog")
    from relnav.lie import angle
    from relnav.logs.vision import quat_to_matrix

    log = _quiet_read_full(ULOG).log
    att = pyulog.ULog(str(ULOG), ["vehicle_attitude"]).get_dataset("vehicle_attitude").data
    ta = att["timestamp"] * 1e-6
    Ra = quat_to_matrix(np.stack([att["q[1]"], att["q[2]"], att["q[3]"], att["q[0]"]], 1))  # FRD -> NED
    worst = {}
    for name, w in (("frd", log.omega_B), ("flu", log.omega_B * [1, -1, -1])):
        errs = []
        for t0 in np.arange(log.t[0] + 1, log.t[-1] - 5, 5.0):
            m = (log.t >= t0) & (log.t <= t0 + 5)
            h = run_offline(
                ObserverParams.cascade(),
                log.t[m],
                w[m],
                log.a_B[m],
                log.omega_T[m],
                log.a_T[m],
                R0=Ra[np.searchsorted(ta, log.t[m][0])],
                xi0=np.zeros(3),
            )
            idx = np.clip(np.searchsorted(ta, h.t), 0, len(ta) - 1)
            errs.append(np.rad2deg(angle(h.R @ np.swapaxes(Ra[idx], 1, 2))).max())
        worst[name] = max(errs)
    assert worst["frd"] < 2.0 and worst["flu"] > 10.0, worst


def test_table_pad_pose_columns_and_kind_without_source(tmp_path: Path) -> None:
    """pad_pose from CSV columns p_CT_*, q_CT_* (picked by default from the columns), converted with the map's
    camera; arrival times in the same unit as t."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(9)
    n = 40
    t = np.arange(n) * 10.0  # ms
    R_BC = Rotation.from_euler("xyz", [5, -3, 90], degrees=True).as_matrix()
    p_BC = np.array([0.05, 0.1, 0.02])
    p = rng.normal(size=(n, 3)) + [0, 0, 4]
    q = Rotation.random(n, random_state=3).as_quat()
    head = (
        "t,omega_B_x,omega_B_y,omega_B_z,a_B_x,a_B_y,a_B_z,p_CT_x,p_CT_y,p_CT_z,q_CT_x,q_CT_y,q_CT_z,q_CT_w,t_arrival"
    )
    lines = [head]
    for k in range(n):
        vis = [*p[k], *q[k], t[k] + 25.0] if k % 4 == 0 else [""] * 8
        lines.append(",".join(str(x) for x in [t[k], 0, 0, 0, 0, 0, -9.81, *vis]))
    (tmp_path / "log.csv").write_text("\n".join(lines) + "\n")
    rows = "[" + ",".join("[" + ",".join(repr(float(x)) for x in r) + "]" for r in R_BC) + "]"
    (tmp_path / "m.toml").write_text(
        f'time_unit = "ms"\n[target_imu]\nsource = "static"\n[camera]\nR_BC = {rows}\n'
        f"p_BC = [{', '.join(map(str, p_BC))}]\n"
    )
    data = logs.read_full(tmp_path / "log.csv", tmp_path / "m.toml")
    vis = data.vision_rows
    k = np.arange(0, n, 4)
    np.testing.assert_allclose(data.log.t[vis], t[k] * 1e-3)
    np.testing.assert_allclose(data.log.t_arrival[vis] - data.log.t[vis], 0.025, atol=1e-12)
    pk = p[k]
    np.testing.assert_allclose(data.log.bearing[vis], -(pk @ R_BC.T) / np.linalg.norm(pk, axis=1)[:, None], atol=1e-12)
    np.testing.assert_allclose(data.xi_meas[vis], -(pk @ R_BC.T) - p_BC, atol=1e-12)
    eta = R_BC @ Rotation.from_quat(q[k]).as_matrix() @ np.array([0, 0, 1.0])
    np.testing.assert_allclose(data.log.normal[vis], eta, atol=1e-12)
    (tmp_path / "m2.toml").write_text('[target_imu]\nsource = "static"\n[vision]\nkind = "image"\nlog = "x.csv"\n')
    with pytest.raises(InputError, match=r"vision.log: no such file"):
        logs.read(tmp_path / "log.csv", tmp_path / "m2.toml")
    (tmp_path / "m3.toml").write_text('[target_imu]\nsource = "static"\n[vision]\nkind = "landing_target"\n')
    with pytest.raises(InputError, match=r"vision.source: missing column 'angle_x'"):
        logs.read(tmp_path / "log.csv", tmp_path / "m3.toml")
