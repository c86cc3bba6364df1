"""ROS 1, ROS 2 sqlite3 and ROS 2 MCAP bags written with rosbags' writers from a simulated scenario (FLU IMUs,
a pad pose from a tilted, offset camera, arrival delays): relnav.logs.read gives what run_offline needs to
reproduce the run on the original arrays to 1e-9; bad and damaged bags."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

import relnav.logs as logs
from relnav.errors import InputError
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams

from helpers import P_BC, R_BC, bag_scenario, ros_ns, write_bag, write_map


def _bag_path(tmp: Path, kind: str) -> Path:
    return tmp / ("b.bag" if kind == "ros1" else f"bag_{kind}")


def _original_run(params: ObserverParams) -> Any:
    d = bag_scenario()
    k = np.searchsorted(d.t, d.t_vis)
    cam = d.xi[k] + P_BC
    bearing = cam / np.linalg.norm(cam, axis=1, keepdims=True)
    normal = np.swapaxes(d.R[k], 1, 2)[:, :, 2]
    return run_offline(params, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, bearing, normal)


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
def test_bag_matches_original_arrays(tmp_path: Path, kind: str) -> None:
    bag = write_bag(_bag_path(tmp_path, kind), kind)
    data = logs.read_full(bag, write_map(tmp_path / "map.toml"))
    log, d = data.log, bag_scenario()
    assert data.format == "ros" and data.target == "imu"
    assert len(log.t) == len(d.t) and bool(log.has_uav.all()) and bool(log.has_target.all())
    np.testing.assert_allclose(log.t, d.t, atol=1e-12, rtol=0)
    np.testing.assert_allclose(log.omega_B, d.omega_B, atol=1e-12)  # FLU -> FRD undone exactly
    np.testing.assert_allclose(log.a_T, d.a_T, atol=1e-12)
    vis = data.vision_rows
    assert int(vis.sum()) == len(d.t_vis)
    # arrival delays recorded, 10-40 ms after the stamps
    delay = log.t_arrival[vis] - log.t[vis]
    assert np.all((delay > 0.0099) & (delay < 0.0401))
    # measured range and position: |xi + p_BC| and xi, exactly
    k = np.searchsorted(d.t, d.t_vis)
    np.testing.assert_allclose(data.xi_meas[vis], d.xi[k], atol=1e-12)
    np.testing.assert_allclose(data.range[vis], np.linalg.norm(d.xi[k] + P_BC, axis=1), atol=1e-12)
    assert data.use_range and np.all(data.range_sigma[vis] > 0)
    np.testing.assert_allclose(data.p_BC, P_BC)
    params = ObserverParams.cascade(p_BC=tuple(data.p_BC))
    h = run_offline(
        params, log.t, log.omega_B, log.a_B, log.omega_T, log.a_T, log.t[vis], log.bearing[vis], log.normal[vis]
    )
    ref = _original_run(params)
    assert np.abs(h.R - ref.R).max() < 1e-9
    assert np.abs(h.xi - ref.xi).max() < 1e-9
    assert np.abs(h.v - ref.v).max() < 1e-9
    # and the run converges (a meaningful comparison, not two copies of a blow-up)
    from relnav.lie import angle

    att = np.rad2deg(angle(h.R @ np.swapaxes(d.R, 1, 2)))
    assert att[-1] < 0.3 * att[0]  # 90 deg initial yaw error -> 19 deg after 8 s


def test_bag_defaults_without_map(tmp_path: Path) -> None:
    """Two IMU topics and no map: ambiguous -> error naming the topics; one IMU topic -> static pad + note."""
    bag = write_bag(tmp_path / "b.bag", "ros1")
    with pytest.raises(InputError, match="IMU topics"):
        logs.read(bag)
    bag2 = write_bag(tmp_path / "c.bag", "ros1", skip=("/pad/imu",))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        data = logs.read_full(bag2)
    assert data.target == "static" and any("static pad" in n for n in data.notes)
    assert any(issubclass(x.category, logs.LogWarning) for x in w)
    assert np.all(data.log.omega_T[data.log.has_target] == 0.0)
    assert data.streams["vision"].startswith("/camera/pad_pose")  # the only pose topic, picked by default


def test_bad_bags_name_the_stream(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "b.bag", "ros1", skip=("/pad/imu",))
    with pytest.raises(InputError) as e:
        logs.read(bag, write_map(tmp_path / "m.toml"))
    assert "target_imu.source" in str(e.value) and "/pad/imu" in str(e.value) and "\n" not in str(e.value)
    bad = write_bag(tmp_path / "w.bag", "ros1", pose_type="sensor_msgs/msg/Imu")
    with pytest.raises(InputError, match=r"vision.source.*'/camera/pad_pose' is sensor_msgs/msg/Imu"):
        logs.read(bad, write_map(tmp_path / "m.toml"))
    empty = tmp_path / "empty.bag"
    store = get_typestore(Stores.ROS1_NOETIC)
    with Writer1(empty) as w:
        for tp, ty in (
            ("/uav/imu", "sensor_msgs/msg/Imu"),
            ("/pad/imu", "sensor_msgs/msg/Imu"),
            ("/camera/pad_pose", "geometry_msgs/msg/PoseStamped"),
        ):
            w.add_connection(tp, ty, typestore=store)
    with pytest.raises(InputError, match=r"uav_imu.source: no messages on topic '/uav/imu'"):
        logs.read(empty, write_map(tmp_path / "m.toml"))
    nothing = tmp_path / "nothing.bag"
    with Writer1(nothing):
        pass
    with pytest.raises(InputError, match="empty bag"):
        logs.read(nothing, write_map(tmp_path / "m.toml"))


@pytest.mark.parametrize("kind,lz4", [("ros1", False), ("ros1", True), ("mcap", False)])
def test_truncated_bag_read_up_to_damage(tmp_path: Path, kind: str, lz4: bool) -> None:
    bag = write_bag(_bag_path(tmp_path, kind), kind, delays=False, lz4=lz4)
    f = bag if kind == "ros1" else next(bag.glob("*.mcap"))
    raw = f.read_bytes()
    f.write_bytes(raw[: int(len(raw) * 0.6)])
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        data = logs.read_full(bag, write_map(tmp_path / "map.toml"))
    msg = [str(x.message) for x in w if issubclass(x.category, logs.LogWarning)]
    assert len(msg) == 1 and "damaged bag" in msg[0] and "stopping at" in msg[0] and "\n" not in msg[0]
    d = bag_scenario()
    t = data.log.t[data.log.has_uav]
    assert 0.3 * d.t[-1] < t[-1] < (0.9 if lz4 else 0.8) * d.t[-1]  # about 60 % of the file (of the bytes, lz4)
    k = np.searchsorted(d.t, t)
    np.testing.assert_allclose(data.log.omega_B[data.log.has_uav], d.omega_B[k], atol=1e-12)


def test_map_is_strict(tmp_path: Path) -> None:
    from relnav.errors import ConfigError

    m = write_map(tmp_path / "m.toml", **{'kind = "pad_pose"': 'kind = "pad_pose"\nuse_rnage = true'})
    with pytest.raises(ConfigError, match=r"vision.use_rnage.*unknown key"):
        logs.load_map(m)
    m = write_map(tmp_path / "m2.toml", **{'frame = "flu"\n[vision]': 'frame = "enu"\n[vision]'})
    with pytest.raises(ConfigError, match=r"target_imu.frame.*flu, frd"):
        logs.load_map(m)
    (tmp_path / "m3.toml").write_text("[camera]\nR_BC = [[1, 0, 0], [0, 1, 0], [0, 0, 2]]\n")
    with pytest.raises(ConfigError, match="camera.R_BC: not a rotation"):
        logs.load_map(tmp_path / "m3.toml")
    (tmp_path / "m4.toml").write_text("[imu]\nsource = 'x'\n")
    with pytest.raises(ConfigError, match="unknown table or key 'imu'"):
        logs.load_map(tmp_path / "m4.toml")


def test_image_kind_from_mcap_bag(tmp_path: Path) -> None:
    """sensor_msgs/Image (mono8) and CompressedImage (png) frames of a rendered marker pad, through
    relnav.vision.detect and measure: bearings and normals against the rendering's truth."""
    pytest.importorskip("cv2")
    import cv2

    from relnav.vision import Camera, Pad, project, render

    pad = Pad.aruco_grid(2, 2, 0.2, 0.05)
    cam = Camera.default(R_BC=R_BC, p_BC=P_BC)
    store = get_typestore(Stores.LATEST)
    T = store.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    rng = np.random.default_rng(12)
    truth = []
    for compressed in (False, True):
        bag = tmp_path / f"img_{int(compressed)}"
        ty = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        imu_msgs = []
        with Writer2(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            ci = w.add_connection("/cam/image", ty, typestore=store)
            cu = w.add_connection("/uav/imu", "sensor_msgs/msg/Imu", typestore=store)
            for k in range(3):
                t = 0.5 + 0.25 * k
                while True:  # a pose with the whole pad in the image
                    R = Rotation.from_euler("xyz", rng.normal(scale=0.1, size=3)).as_matrix()
                    xi = np.array([0.0, 0.0, -1.6]) + rng.normal(scale=0.1, size=3)
                    uv, visible = project(cam, pad, R, xi)
                    if visible.all() and np.all((uv > 40) & (uv < [600, 440])):
                        break
                if not compressed:
                    truth.append((t, R, xi))
                else:
                    t, R, xi = truth[k]
                img = render(cam, pad, R, xi)
                h = Header(stamp=Time(sec=0, nanosec=int(round(t * 1e9))), frame_id="cam")
                if compressed:
                    ok, png = cv2.imencode(".png", img)
                    msg = T[ty](header=h, format="png", data=np.frombuffer(png.tobytes(), np.uint8))
                else:
                    msg = T[ty](
                        header=h,
                        height=img.shape[0],
                        width=img.shape[1],
                        encoding="mono8",
                        is_bigendian=0,
                        step=img.shape[1],
                        data=np.ascontiguousarray(img).ravel(),
                    )
                w.write(ci, ros_ns(t) + 5_000_000, store.serialize_cdr(msg, ty))
            for j in range(201):
                t = 0.01 * j
                Imu, V3, Q = T["sensor_msgs/msg/Imu"], T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
                z = np.zeros(9)
                m = Imu(
                    header=Header(stamp=Time(sec=int(t), nanosec=int(round((t % 1) * 1e9))), frame_id="u"),
                    orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0),
                    orientation_covariance=z,
                    angular_velocity=V3(x=0.0, y=0.0, z=0.0),
                    angular_velocity_covariance=z,
                    linear_acceleration=V3(x=0.0, y=0.0, z=9.81),
                    linear_acceleration_covariance=z,
                )
                w.write(cu, ros_ns(t), store.serialize_cdr(m, "sensor_msgs/msg/Imu"))
                imu_msgs.append(t)
        (tmp_path / "cam.yaml").write_text(
            "image_width: 640\nimage_height: 480\ncamera_matrix:\n  data: ["
            + ", ".join(repr(float(x)) for x in cam.K.ravel())
            + "]\n"
        )
        mp = write_map(
            tmp_path / "m.toml",
            **{
                'source = "/camera/pad_pose"\nkind = "pad_pose"': 'source = "/cam/image"\nkind = "image"',
                'source = "/pad/imu"\nframe = "flu"': 'source = "static"',
            },
        )
        with mp.open("a") as f:
            f.write('file = "cam.yaml"\n[pad]\nlayout = "aruco_grid"\n')
        data = logs.read_full(bag, mp)
        vis = data.vision_rows
        assert int(vis.sum()) == 3
        np.testing.assert_allclose(data.log.t_arrival[vis] - data.log.t[vis], 0.005, atol=1e-9)
        for j, (_t, R, xi) in enumerate(truth):
            c = xi + P_BC
            b_err = np.rad2deg(np.arccos(min(1.0, float(data.log.bearing[vis][j] @ (c / np.linalg.norm(c))))))
            n_err = np.rad2deg(np.arccos(min(1.0, float(data.log.normal[vis][j] @ R[2]))))
            assert b_err < 0.3 and n_err < 2.0, (b_err, n_err)


def test_cli_estimate_on_bags(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`relnav estimate BAG --map MAP`: one output row per UAV IMU sample; bad bags exit 2 with one line naming
    the stream."""
    from relnav.cli import main
    from relnav.io import read_table

    bag = write_bag(tmp_path / "b.bag", "ros1")
    mp = write_map(tmp_path / "m.toml")
    assert main(["estimate", str(bag), "--map", str(mp), "-o", str(tmp_path / "o.csv")]) == 0
    header, tab = read_table(tmp_path / "o.csv")
    np.testing.assert_allclose(tab[:, header.index("t")], bag_scenario().t, atol=1e-9)  # ROS time, one row per sample
    capsys.readouterr()
    for b, what in (
        (write_bag(tmp_path / "nopad.bag", "ros1", skip=("/pad/imu",)), "target_imu.source"),
        (write_bag(tmp_path / "wrong.bag", "ros1", pose_type="sensor_msgs/msg/Imu"), "vision.source"),
    ):
        assert main(["estimate", str(b), "--map", str(mp), "-o", str(tmp_path / "x.csv")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("relnav: error: ") and what in err[0]


def test_pose_covariance_gives_range_sigma(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "cov_bag", "sqlite3", pose_type="geometry_msgs/msg/PoseWithCovarianceStamped")
    data = logs.read_full(bag, write_map(tmp_path / "m.toml"))
    vis = data.vision_rows
    r = data.range[vis]
    np.testing.assert_allclose(data.range_sigma[vis], 0.01 + 0.01 * r, rtol=1e-9)  # isotropic: u^T C u = sd^2
    np.testing.assert_allclose(
        data.xi_meas[vis], bag_scenario().xi[np.searchsorted(bag_scenario().t, bag_scenario().t_vis)], atol=1e-12
    )
    fixed = logs.read_full(bag, write_map(tmp_path / "m2.toml", **{"use_range = true": "range_sigma = 0.3"}))
    assert np.all(fixed.range_sigma[vis] == 0.3) and not fixed.use_range


def test_target_imu_in_a_second_bag(tmp_path: Path) -> None:
    """The pad's IMU in its own ROS 2 bag: read with the map's fixed clock (offset 0 here and 0.25 s)."""
    main_bag = write_bag(tmp_path / "uav_bag", "mcap", skip=("/pad/imu",))
    write_bag(tmp_path / "pad_bag", "sqlite3", skip=("/uav/imu", "/camera/pad_pose"))
    d = bag_scenario()
    for off in (0.0, 0.25):
        mp = write_map(
            tmp_path / "m.toml",
            **{
                'source = "/pad/imu"\nframe = "flu"': f'source = "/pad/imu"\nframe = "flu"\nlog = "pad_bag"\n'
                f"clock_offset = {off}"
            },
        )
        data = logs.read_full(main_bag, mp)
        log = data.log
        assert data.clock is not None and data.clock.source == "map"
        np.testing.assert_allclose(log.t[log.has_target], d.t + off, atol=1e-9)
        np.testing.assert_allclose(log.omega_T[log.has_target], d.omega_T, atol=1e-12)
        assert int(log.has_uav.sum()) == len(d.t) and int(data.vision_rows.sum()) == len(d.t_vis)
