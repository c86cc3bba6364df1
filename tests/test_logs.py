"""relnav.logs: frames and lever arm, the synthetic pad IMU, vision kinds, two logs on two clocks, the
"cannot be estimated" helper, MCAP output and `relnav plot`."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import relnav.logs as logs
from relnav.errors import InputError
from relnav.logs.clock import ClockEstimate, estimate_clock, tilt_rate_signals
from relnav.logs.frames import angular_acceleration, synthetic_target, target_in_pad_frame, to_frd, transport_to_pad
from relnav.logs.observability import spans, unobservable, warning_lines
from relnav.logs.vision import from_pad_pose, quat_to_matrix
from relnav.sim.scenarios import get
from relnav.sim.trajectory import BodyMotion, Signal

E3 = np.array([0.0, 0.0, 1.0])


# ---------------------------------------------------------------------------------------- frames


def test_flu_to_frd_is_a_rotation_by_pi_about_x() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 3))
    y = to_frd(x, "flu")
    np.testing.assert_array_equal(y, x @ Rotation.from_euler("x", np.pi).as_matrix().round().T)
    np.testing.assert_array_equal(to_frd(y, "flu"), x)  # its own inverse, exactly
    # REP-103 at rest: +9.81 on z in FLU is relnav's a = -g e3 in FRD
    np.testing.assert_array_equal(to_frd(np.array([[0, 0, 9.81]]), "flu"), [[0, 0, -9.81]])
    w, a = synthetic_target(4)
    assert np.all(w == 0) and np.all(a == [0, 0, -9.81])


def test_lever_arm_transport_recovers_the_pad_centre() -> None:
    """A ship rolling +-5 deg at 0.1 Hz with its IMU 20 m from the pad: the IMU's specific force, computed from
    finite differences of its own inertial position, is transported back to the pad centre's."""
    ship = BodyMotion(
        roll=Signal(amp=(np.deg2rad(5.0),), freq=(2 * np.pi * 0.1,)),
        pitch=Signal(amp=(np.deg2rad(2.0),), freq=(2 * np.pi * 0.07,), phase=(0.3,)),
        v0=(3.0, 0.0, 0.0),
    )
    t = np.arange(0, 20, 0.005)
    k = ship.sample(t)
    r = np.array([-12.0, 16.0, 0.0])  # |r| = 20 m
    R_TI = Rotation.from_euler("z", 30, degrees=True).as_matrix()  # IMU mounted yawed by 30 deg

    h = 1e-3

    def acc_at(tt: np.ndarray) -> np.ndarray:
        p = lambda s: ship.sample(s).p + np.einsum("nij,j->ni", ship.sample(s).Q, r)
        return (p(tt + h) - 2 * p(tt) + p(tt - h)) / h**2

    f_I = np.einsum("nji,nj->ni", k.Q, acc_at(t) - np.array([0, 0, 9.81]))  # specific force at the IMU, in T
    lever = np.linalg.norm(f_I - k.specific_force, axis=1)
    assert 0.5 < lever.max() < 1.0  # ~0.7 m/s^2 of lever-arm acceleration
    imu_w = k.omega @ R_TI  # R_TI^T omega: in the IMU's axes
    imu_a = f_I @ R_TI
    wT, aT = target_in_pad_frame(t, imu_w, imu_a, "frd", R_TI, r)
    np.testing.assert_allclose(wT, k.omega, atol=1e-12)
    err = np.linalg.norm(aT - k.specific_force, axis=1)
    assert err.max() < 2e-3 and err.max() < 0.01 * lever.max()
    # omega_dot from the gyro is second-order accurate
    wd = angular_acceleration(t, k.omega)
    wd_fd = (ship.sample(t + h).omega - ship.sample(t - h).omega) / (2 * h)
    assert np.abs(wd - wd_fd)[1:-1].max() < 1e-4
    # the forward model with the exact omega_dot reproduces the finite-difference specific force
    from relnav.logs.frames import specific_force_at

    f_model = specific_force_at(k.specific_force, k.omega, wd_fd, r)
    assert np.abs(f_model - f_I).max() < 1e-3
    np.testing.assert_array_equal(transport_to_pad(t, k.omega, f_I, np.zeros(3)), f_I)  # no lever arm: unchanged


# ----------------------------------------------------------------------------------------- vision


def test_pad_pose_conversion_with_detector_frame_and_lever_arm() -> None:
    rng = np.random.default_rng(4)
    n = 30
    R = Rotation.random(n, random_state=5).as_matrix()  # B -> T
    xi = rng.normal(size=(n, 3)) * 3 + [0, 0, -6]
    R_BC = Rotation.from_euler("zyx", [90, 5, -8], degrees=True).as_matrix()
    p_BC = np.array([0.2, -0.1, 0.05])
    R_DT = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # a detector whose tag z points up
    p_CT = (-xi - p_BC) @ R_BC
    R_CD = R_BC.T @ np.swapaxes(R, 1, 2) @ R_DT.T
    v = from_pad_pose(np.arange(n), p_CT, Rotation.from_matrix(R_CD).as_quat(), R_BC, p_BC, R_DT)
    cam = xi + p_BC
    np.testing.assert_allclose(v.bearing, cam / np.linalg.norm(cam, axis=1, keepdims=True), atol=1e-12)
    np.testing.assert_allclose(v.normal, np.swapaxes(R, 1, 2)[:, :, 2], atol=1e-12)
    np.testing.assert_allclose(v.xi, xi, atol=1e-12)
    np.testing.assert_allclose(v.range, np.linalg.norm(cam, axis=1), atol=1e-12)
    # without the detector-frame rotation the normal is flipped: the key matters
    w = from_pad_pose(np.arange(n), p_CT, Rotation.from_matrix(R_CD).as_quat(), R_BC, p_BC)
    np.testing.assert_allclose(w.normal, -v.normal, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(Rotation.from_matrix(R).as_quat()), R, atol=1e-12)


def test_corners_kind_through_vision_measure(tmp_path: Path) -> None:
    """Corner pixels in a CSV (t, id, u, v) -> relnav.vision.measure -> bearing, normal, xi, range."""
    pytest.importorskip("cv2")
    from relnav.vision import Camera, Pad, project

    pad = Pad.aruco_grid(2, 2, 0.2, 0.05)
    R_BC = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    p_BC = np.array([0.1, 0.0, 0.05])
    cam = Camera.default(R_BC=R_BC, p_BC=p_BC)
    rng = np.random.default_rng(8)
    lines = ["t,id,u,v"]
    truth = []
    for k in range(5):
        R = Rotation.from_euler("xyz", rng.normal(scale=0.15, size=3)).as_matrix()
        xi = np.array([0.2, -0.1, -3.0]) + rng.normal(scale=0.2, size=3)
        uv, visible = project(cam, pad, R, xi)
        assert visible.all()
        truth.append((R, xi))
        for (u, v), i in zip(uv, pad.ids):
            lines.append(f"{0.1 * (k + 1)!r},{int(i)},{float(u)!r},{float(v)!r}")
    (tmp_path / "corners.csv").write_text("\n".join(lines) + "\n")
    imu = ["t,omega_B_x,omega_B_y,omega_B_z,a_B_x,a_B_y,a_B_z"] + [f"{0.01 * j!r},0,0,0,0,0,-9.81" for j in range(61)]
    (tmp_path / "imu.csv").write_text("\n".join(imu) + "\n")
    (tmp_path / "cam.yaml").write_text(
        "image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: ["
        + ", ".join(repr(float(x)) for x in cam.K.ravel())
        + "]\ndistortion_coefficients:\n  data: []\n"
    )
    rows = "[" + ",".join("[" + ",".join(repr(float(x)) for x in r) + "]" for r in R_BC) + "]"
    (tmp_path / "m.toml").write_text(f"""[target_imu]
source = "static"
[vision]
log = "corners.csv"
kind = "corners"
[camera]
R_BC = {rows}
p_BC = [0.1, 0.0, 0.05]
file = "cam.yaml"
[pad]
layout = "aruco_grid"
""")
    data = logs.read_full(tmp_path / "imu.csv", tmp_path / "m.toml")
    vis = data.vision_rows
    assert int(vis.sum()) == 5
    for j, (R, xi) in enumerate(truth):
        c = xi + p_BC
        assert np.linalg.norm(data.log.bearing[vis][j] - c / np.linalg.norm(c)) < 1e-6
        assert np.linalg.norm(data.log.normal[vis][j] - R.T @ E3) < 1e-6
        assert np.linalg.norm(data.xi_meas[vis][j] - xi) < 1e-5
        assert abs(data.range[vis][j] - np.linalg.norm(c)) < 1e-5


# ------------------------------------------------------------------------------------ two clocks


def _r(x: float) -> str:
    return repr(float(x))


def _two_logs(tmp: Path, offset: float, drift_ppm: float, seed: int = 1) -> tuple[Path, Path]:
    sc = get("paper-cascade")
    sc = dataclasses.replace(
        sc,
        duration=40.0,
        sensors=dataclasses.replace(
            sc.sensors, normal_noise=np.deg2rad(0.5), bearing_noise=np.deg2rad(0.2), vision_rate=30.0
        ),
    )
    d = sc.simulate(seed)
    main = [
        "t,omega_B_x,omega_B_y,omega_B_z,a_B_x,a_B_y,a_B_z,bearing_x,bearing_y,bearing_z,normal_x,normal_y,normal_z"
    ]
    kv = {round(x, 9): j for j, x in enumerate(d.t_vis)}
    for i, t in enumerate(d.t):
        j = kv.get(round(t, 9))
        vis = ["", "", "", "", "", ""] if j is None else [*map(_r, d.bearing[j]), *map(_r, d.normal[j])]
        main.append(",".join([_r(t), *map(_r, d.omega_B[i]), *map(_r, d.a_B[i]), *vis]))
    # the pad's own log: its clock s maps to the main clock as t = s + offset + drift (s - s0)
    s = 0.3 + np.arange(0, 40.0, 1 / 250)  # another rate and start
    t_true = s + offset + drift_ppm * 1e-6 * (s - s[0])
    keep = (t_true > 0.5) & (t_true < 39.5)
    s, t_true = s[keep], t_true[keep]
    kin = sc.target.sample(t_true)
    f_T = kin.specific_force
    pad = ["t,omega_T_x,omega_T_y,omega_T_z,a_T_x,a_T_y,a_T_z"]
    for i in range(len(s)):
        pad.append(",".join([_r(s[i]), *map(_r, kin.omega[i]), *map(_r, f_T[i])]))
    (tmp / "uav.csv").write_text("\n".join(main) + "\n")
    (tmp / "pad.csv").write_text("\n".join(pad) + "\n")
    return tmp / "uav.csv", tmp / "pad.csv"


def test_clock_offset_and_drift_recovered(tmp_path: Path) -> None:
    offset, drift = 0.37, 40.0
    uav, _ = _two_logs(tmp_path, offset, drift)
    (tmp_path / "m.toml").write_text('[target_imu]\nsource = "T"\nlog = "pad.csv"\n')
    data = logs.read_full(uav, tmp_path / "m.toml")
    c = data.clock
    assert c is not None and c.source.startswith("the pad's tilt rate")
    print(
        f"clock: offset error {1e3 * (c.offset - offset):+.3f} ms (sigma {1e3 * c.offset_sigma:.3f} ms), "
        f"drift error {c.drift_ppm - drift:+.2f} ppm (sigma {c.drift_sigma_ppm:.2f} ppm)"
    )
    assert abs(c.offset - offset) < 2e-3 and abs(c.offset - offset) < 5 * c.offset_sigma + 2e-4
    assert abs(c.drift_ppm - drift) < 30.0
    assert any("estimated from" in n for n in data.notes)
    # the target samples land on the main clock: omega_T at a row matches the truth there
    log = data.log
    kin = get("paper-cascade").target.sample(log.t[log.has_target])
    assert np.abs(log.omega_T[log.has_target] - kin.omega).max() < 0.01
    # fixed by the map instead: exactly what it says
    (tmp_path / "m2.toml").write_text(
        '[target_imu]\nsource = "T"\nlog = "pad.csv"\nclock_offset = 0.37\nclock_drift_ppm = 40.0\n'
    )
    d2 = logs.read_full(uav, tmp_path / "m2.toml")
    assert d2.clock.source == "map" and d2.clock.offset == 0.37
    k2 = get("paper-cascade").target.sample(d2.log.t[d2.log.has_target])
    assert np.abs(d2.log.omega_T[d2.log.has_target] - k2.omega).max() < 1e-9


def test_estimate_clock_on_synthetic_signals() -> None:
    rng = np.random.default_rng(3)
    dt = 0.01
    f = lambda x: np.abs(np.sin(1.3 * x)) + 0.3 * np.sin(0.37 * x + 1)
    s = np.arange(0, 60, dt)
    off, dr = -0.62, -25e-6
    t_ref = np.arange(1, 59, dt)
    s_of_t = (t_ref - off + dr * s[0]) / (1 + dr)
    est = estimate_clock(t_ref, f(s_of_t) + rng.normal(scale=0.02, size=len(t_ref)), s, f(s), max_offset=1.0)
    assert abs(est.offset - off) < 1e-3 and abs(est.drift_ppm - dr * 1e6) < 15
    assert est.offset_sigma > 0 and abs(est.offset - off) < 5 * est.offset_sigma + 1e-4
    with pytest.raises(InputError, match="no timing information|constant"):
        estimate_clock(t_ref, np.ones(len(t_ref)), s, np.ones(len(s)))
    c = ClockEstimate(0.1, 10.0, 0, 0, 5.0, "map")
    np.testing.assert_allclose(c.to_main(np.array([5.0, 105.0])), [5.1, 105.101])
    assert tilt_rate_signals is not None


# --------------------------------------------------------------------------- what cannot be estimated


def test_range_scale_spans() -> None:
    """With ``exc_pe_pv_v``: ``unobservable_range_scale`` where PE pv holds but ``pe_pv_v / pe_pv`` is below
    RANGE_V_RATIO_MIN, a ``range_scale`` span and its own reason; without the column, no such flag."""
    from relnav.excitation import RANGE_V_RATIO_MIN

    t = np.arange(0, 30, 0.1)
    ok = (t < 20).astype(int)
    cols = {
        "t": t,
        "exc_coverage": np.ones(len(t)),
        "exc_pe_eta_ok": np.ones(len(t), int),
        "exc_pe_pv_ok": ok,
        "exc_pe_pv": np.full(len(t), 0.2),
        "exc_pe_pv_v": np.where(t >= 10, 0.1 * RANGE_V_RATIO_MIN * 0.2, 0.01),
    }
    cols["exc_pe_pv_v"][(t >= 2) & (t < 4)] = np.nan  # not evaluated: not flagged
    found, flags = unobservable(cols, "cascade", min_duration=5.0)
    assert [(s.what, round(s.t0, 1)) for s in found] == [("range", 20.0), ("range_scale", 10.0)]
    assert flags["unobservable_range_scale"].sum() == np.sum((t >= 10) & (t < 20))
    assert flags["unobservable_range_scale"][(t >= 2) & (t < 4)].max() == 0
    lines = warning_lines(found)
    assert len(lines) == 2 and "as a straight pass at constant velocity would turn them" in lines[1]
    del cols["exc_pe_pv_v"]
    assert "unobservable_range_scale" not in unobservable(cols, "cascade")[1]


def test_range_bias_mode_spans() -> None:
    """``range_bias_mode``: flagged where PE pv holds but ``pe_pv_ab`` is below RANGE_AB_RATIO_MIN of ``pe_pv``; not
    where PE pv fails (the range warning covers it), not before a full window, not where ``pe_pv_ab`` is NaN."""
    from relnav.excitation import RANGE_AB_RATIO_MIN
    from relnav.logs.observability import range_bias_mode

    t = np.arange(0, 100, 1.0)
    pv = np.full(len(t), 0.3)
    ab = np.where((t >= 25) & (t < 70), 0.1 * RANGE_AB_RATIO_MIN * 0.3, 0.05)  # low from 25 s, covered from 30 s
    ab[(t >= 60) & (t < 65)] = np.nan
    ok = np.where((t >= 45) & (t < 50), 0, 1)
    cols = {"t": t, "exc_coverage": np.where(t < 30, 0.5, 1.0), "exc_pe_pv": pv, "exc_pe_pv_ab": ab, "exc_pe_pv_ok": ok}
    found, flag = range_bias_mode(cols, min_duration=5.0)
    assert [(s.what, s.t0, s.t1) for s in found] == [
        ("range_bias", 30.0, 45.0),
        ("range_bias", 50.0, 60.0),
        ("range_bias", 65.0, 70.0),
    ]
    assert flag.sum() == 15 + 10 + 5
    line = warning_lines(found)[0]
    assert line.startswith("warning: range (with the accelerometer biases estimated) cannot be estimated over")


def test_unobservable_spans_and_warning() -> None:
    t = np.arange(0, 30, 0.1)
    cols = {
        "t": t,
        "exc_coverage": np.where(t < 2, 0.5, 1.0),
        "exc_pe_eta_ok": (t > 20).astype(int),
        "exc_pe_pv_ok": ((t < 10) | (t > 13)).astype(int),
        "exc_assumption1_ok": np.zeros(len(t), int),
    }
    found, flags = unobservable(cols, "cascade", min_duration=5.0)
    assert [(s.what, round(s.t0, 1), round(s.t1, 1)) for s in found] == [("yaw", 2.0, 20.1)]
    assert flags["unobservable_yaw"].sum() == np.sum((t >= 2) & (t <= 20))
    assert flags["unobservable_range"].sum() == np.sum((t >= 10) & (t <= 13))  # flagged, but too short to warn
    lines = warning_lines(found)
    assert len(lines) == 1 and lines[0].startswith("warning: yaw cannot be estimated over 2.0-20.1 s")
    found3, _ = unobservable(cols, "cascade", min_duration=3.0)
    assert {s.what for s in found3} == {"yaw", "range"}
    cols["exc_assumption1_ok"] = np.ones(len(t), int)  # coupled: Assumption 1 gives the yaw
    assert not [s for s in unobservable(cols, "coupled")[0] if s.what == "yaw"]
    assert spans(np.arange(3.0), np.array([1, 1, 1]), 1.0) == [(0.0, 2.0)]


def test_level_static_yaw_warning_from_excitation() -> None:
    """The level-static scenario: the excitation margins say the yaw is unobservable throughout."""
    from relnav.excitation import margins

    d = dataclasses.replace(get("level-static"), duration=20.0).simulate(0)
    k = np.searchsorted(d.t, d.t_vis)
    bearing = np.full((len(d.t), 3), np.nan)
    bearing[k] = d.bearing
    m = margins(d.t, d.omega_B, d.omega_T, d.a_T, bearing, d.R, window=5.0, step=0.1)
    found, _ = unobservable(m.as_columns(), "cascade")
    yaw = [s for s in found if s.what == "yaw"]
    assert len(yaw) == 1 and yaw[0].t0 <= 5.1 and yaw[0].t1 >= 19.8


# ------------------------------------------------------------------------------------------- outputs


def test_mcap_output_round_trip(tmp_path: Path) -> None:
    pytest.importorskip("mcap")
    from mcap.reader import make_reader

    from relnav.logs.mcap_out import write_mcap

    n = 25
    R = Rotation.random(n, random_state=2).as_matrix()
    xi = np.random.default_rng(1).normal(size=(n, 3))
    t = 100.0 + 0.02 * np.arange(n)
    health = {"exc_pe_eta": np.linspace(0, 1, n), "unobservable_yaw": (np.arange(n) > 10).astype(float)}
    health["exc_pe_eta"][3] = np.nan
    write_mcap(tmp_path / "est.mcap", t, R, xi, health)
    with (tmp_path / "est.mcap").open("rb") as f:
        r = make_reader(f)
        summ = r.get_summary()
        assert {s.name for s in summ.schemas.values()} == {"foxglove.PoseInFrame", "relnav.Health"}
        poses, hs = [], []
        for _schema, ch, msg in r.iter_messages():
            (poses if ch.topic == "/relnav/pose" else hs).append((msg.log_time, json.loads(msg.data)))
    assert len(poses) == n and len(hs) == n
    for k, (lt, p) in enumerate(poses):
        assert lt == round(t[k] * 1e9) and p["frame_id"] == "pad"
        assert p["timestamp"]["sec"] * 10**9 + p["timestamp"]["nsec"] == lt
        q = [p["pose"]["orientation"][c] for c in "xyzw"]
        np.testing.assert_allclose(quat_to_matrix(np.array(q))[0], R[k], atol=1e-12)  # attitude of B in T
        np.testing.assert_allclose([p["pose"]["position"][c] for c in "xyz"], R[k] @ xi[k], atol=1e-12)
    assert hs[3][1]["exc_pe_eta"] is None and hs[20][1]["unobservable_yaw"] == 1.0


def test_plot_command(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from relnav.cli import main

    (tmp_path / "short.toml").write_text('base = "level-static"\nname = "short"\nduration = 8.0\n')
    assert (
        main(
            [
                "simulate",
                "--scenario",
                str(tmp_path / "short.toml"),
                "-o",
                str(tmp_path / "in.csv"),
                "--truth",
                str(tmp_path / "truth.csv"),
            ]
        )
        == 0
    )
    assert main(["estimate", str(tmp_path / "in.csv"), "-o", str(tmp_path / "out.csv"), "--excitation", "2"]) == 0
    assert (
        main(
            [
                "plot",
                str(tmp_path / "out.csv"),
                "--truth",
                str(tmp_path / "truth.csv"),
                "--log",
                str(tmp_path / "in.csv"),
                "-o",
                str(tmp_path / "fig.png"),
            ]
        )
        == 0
    )
    png = (tmp_path / "fig.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 30_000
    pd = pytest.importorskip("pandas")
    pytest.importorskip("pyarrow")
    pd.read_csv(tmp_path / "out.csv").to_parquet(tmp_path / "out.parquet")
    assert main(["plot", str(tmp_path / "out.parquet"), "--covariance"]) == 0  # P as a covariance: +-3 sigma
    assert (tmp_path / "out.png").exists()
    assert main(["plot", str(tmp_path / "missing.csv")]) == 2
    (tmp_path / "bad.csv").write_text("t,x\n0,1\n")
    assert main(["plot", str(tmp_path / "bad.csv")]) == 2
