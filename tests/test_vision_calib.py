"""Calibration files -> Camera: ROS camera_info, OpenCV FileStorage, Kalibr camchain;
pinhole-radtan and equidistant fisheye."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cv2")
pytest.importorskip("yaml")

import relnav.vision as V
from relnav.errors import ConfigError

DATA = Path(__file__).parent / "data" / "calib"


def test_ros_camera_info():
    c = V.Camera.from_file(DATA / "ros_camera_info.yaml")
    assert c.model == "pinhole" and c.size == (640, 480)
    assert np.allclose(c.K, [[552.1, 0, 318.7], [0, 551.4, 241.2], [0, 0, 1]])
    assert np.allclose(c.distortion, [-0.281, 0.0712, 0.00061, -0.00032, 0])
    assert np.allclose(c.R_BC, np.eye(3)) and np.allclose(c.p_BC, 0)
    echo = V.Camera.from_file(str(DATA / "ros_camera_info_echo.yaml"))  # `rostopic echo` form, fisheye
    assert echo.model == "fisheye" and echo.size == (848, 800) and echo.K[0, 0] == 286.2
    assert np.allclose(echo.distortion, [-0.0123, 0.0491, -0.0461, 0.0089])


@pytest.mark.parametrize("name", ["opencv_calibration.yaml", "opencv_calibration.xml"])
def test_opencv_filestorage(name):
    c = V.Camera.from_file(DATA / name)
    assert c.model == "pinhole" and c.size == (640, 480)
    assert np.allclose(c.K, [[612.3, 0, 321.9], [0, 611.8, 238.4], [0, 0, 1]])
    assert np.allclose(c.distortion, [0.112, -0.251, 0.0011, -0.0007, 0.095])
    f = V.Camera.from_file(DATA / "opencv_fisheye.yaml")
    assert (
        f.model == "fisheye" and f.size == (1280, 800) and np.allclose(f.distortion, [0.021, -0.008, 0.0012, -0.0003])
    )


def test_kalibr_camchain_with_mounting():
    c0 = V.Camera.from_file(DATA / "kalibr_camchain.yaml")
    assert c0.model == "pinhole" and c0.size == (752, 480)
    assert np.allclose(c0.K, [[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]])
    T = np.array(
        [
            [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
            [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
            [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
        ]
    )
    # T_cam_imu maps IMU (body) points to the camera: p_C = R p_B + t, so the camera centre in B is -R^T t
    assert np.allclose(c0.R_BC, T[:, :3].T, atol=1e-8)
    assert np.allclose(c0.p_BC, -T[:, :3].T @ T[:, 3], atol=1e-8)
    p_B = np.array([0.3, -0.2, 1.5])
    p_C = T[:, :3] @ p_B + T[:, 3]
    assert np.allclose(c0.R_BC @ p_C + c0.p_BC, p_B, atol=1e-8)  # v_B = R_BC v_C, origin p_BC
    c1 = V.Camera.from_file(DATA / "kalibr_camchain.yaml", camera=1)
    assert c1.model == "fisheye" and c1.size == (512, 512)
    assert V.Camera.from_file(DATA / "kalibr_camchain.yaml", camera="cam1").K[0, 0] == c1.K[0, 0]
    over = V.Camera.from_file(DATA / "kalibr_camchain.yaml", p_BC=np.zeros(3))
    assert np.allclose(over.p_BC, 0)


def test_fisheye_projection_round_trip_and_jacobian():
    c = V.Camera.from_file(DATA / "kalibr_camchain.yaml", camera="cam1")
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.uniform(-2, 2, 50), rng.uniform(-2, 2, 50), rng.uniform(0.5, 3, 50)])
    uv, front, J = c.project_jacobian(X)
    assert front.all()
    xy = c.normalize(uv)
    assert np.allclose(xy, X[:, :2] / X[:, 2:], atol=1e-9)
    # the Jacobian against central differences
    h = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        num = (c.project_camera_points(X + d)[0] - c.project_camera_points(X - d)[0]) / (2 * h)
        assert np.allclose(J[:, :, k], num, rtol=1e-5, atol=1e-4)


def test_measure_through_a_fisheye_camera():
    c = V.Camera.from_file(DATA / "kalibr_camchain.yaml", camera="cam1")
    pad = V.Pad.landing()
    xi = -c.R_BC @ np.array([0.2, -0.1, 2.5]) - c.p_BC  # pad centre 2.5 m along the optical axis
    R = c.R_BC.T  # R_CT = R_BC^T R^T = I: the pad facing the camera
    uv, vis = V.project(c, pad, R, xi)
    m = V.measure(c, pad, uv[vis], pad.ids[vis], config=V.MeasureConfig(pixel_sigma_dof=0.0))
    b, eta = V.true_bearing_normal(c, R, xi)
    assert np.arccos(np.clip(m.bearing @ b, -1, 1)) < 1e-6 and np.arccos(np.clip(m.normal @ eta, -1, 1)) < 1e-6


def test_bad_calibration_files(tmp_path):
    cases = {
        "missing.yaml": None,
        "garbage.yaml": "a: [1, 2\n",
        "list.yaml": "- 1\n- 2\n",
        "unknown.yaml": "foo: 1\n",
        "short_k.yaml": "image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [1, 2, 3]}\n",
        "bad_model.yaml": (
            "image_width: 640\nimage_height: 480\ndistortion_model: weird\n"
            "camera_matrix: {data: [500, 0, 320, 0, 500, 240, 0, 0, 1]}\n"
        ),
        "omni.yaml": "cam0: {camera_model: omni, intrinsics: [1, 500, 500, 320, 240], resolution: [640, 480]}\n",
        "bad_T.yaml": (
            "cam0: {camera_model: pinhole, intrinsics: [500, 500, 320, 240], resolution: [640, 480],\n"
            "  distortion_model: radtan, distortion_coeffs: [0, 0, 0, 0],\n"
            "  T_cam_imu: [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}\n"
        ),
        "fish5.yaml": (
            "cam0: {camera_model: pinhole, intrinsics: [500, 500, 320, 240], resolution: [640, 480],\n"
            "  distortion_model: equidistant, distortion_coeffs: [0, 0, 0, 0, 0]}\n"
        ),
        "binary.yaml": b"\xff\xfe\x00bad",
    }
    for name, text in cases.items():
        p = tmp_path / name
        if isinstance(text, bytes):
            p.write_bytes(text)
        elif text is not None:
            p.write_text(text)
        with pytest.raises(ConfigError, match=name.split(".")[0] if text is not None else "no such"):
            V.Camera.from_file(p)
    with pytest.raises(ConfigError):
        V.Camera.from_file(DATA / "kalibr_camchain.yaml", camera="cam7")
    with pytest.raises(ConfigError):
        V.Camera.from_file(12)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "text, match",
    [
        (
            '<?xml version="1.0"?>\n<opencv_storage>\n<camera_matrix type_id="opencv-matrix"><rows>3</rows><cols>3</cols>'
            "<dt>d</dt><data>550 0 320 0 550 240 0 0</data></camera_matrix>\n",
            "malformed",
        ),
        (
            '<?xml version="1.0"?>\n<opencv_storage>\n<camera_matrix type_id="opencv-matrix"><rows>3</rows><cols>3</cols>'
            "<dt>d</dt><data>550 0 320 0 550 240 0 0 1</data></camera_matrix><image_width>640</image_width>"
            '<image_height>480</image_height><distortion_coefficients type_id="opencv-matrix"><rows>1</rows><cols>5</cols>'
            "<dt>d</dt><data>0 0 0 0 nan</data></distortion_coefficients></opencv_storage>\n",
            "cannot read a value",
        ),
    ],
    ids=["truncated-matrix", "nan-in-matrix"],
)
def test_malformed_opencv_xml_is_a_config_error(tmp_path, text, match):
    """OpenCV's reader raises cv2.error or a bare SystemError on these; both become one readable ConfigError."""
    p = tmp_path / "cam.xml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        V.Camera.from_file(p)


def test_booleans_are_not_numbers_in_calibration_files(tmp_path):
    p = tmp_path / "cam.yaml"
    p.write_text(
        "image_width: true\nimage_height: 480\ncamera_name: cam\n"
        "camera_matrix: {rows: 3, cols: 3, data: [550, 0, 320, 0, 550, 240, 0, 0, 1]}\n"
        "distortion_model: plumb_bob\ndistortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n"
    )
    with pytest.raises(ConfigError, match="true/false"):
        V.Camera.from_file(p)


def test_vins_mono_camera_file_with_its_mounting():
    """camodocal PINHOLE (VINS-Mono): intrinsics and distortion by name, extrinsicRotation/Translation = R_BC, p_BC."""
    c = V.Camera.from_file(DATA / "vins_mono_pinhole.yaml")
    assert c.model == "pinhole" and c.size == (752, 480)
    assert np.allclose(c.K, [[461.6, 0, 363.0], [0, 460.3, 248.1], [0, 0, 1]])
    assert np.allclose(c.distortion, [-2.917e-01, 8.228e-02, 5.333e-05, -1.578e-04])
    R_ic = np.array(
        [
            [0.0148655429818, -0.999880929698, 0.00414029679422],
            [0.999557249008, 0.0149672133247, 0.025715529948],
            [-0.0257744366974, 0.00375618835797, 0.999660727178],
        ]
    )
    assert np.allclose(c.R_BC, R_ic, atol=1e-8)  # "rotation from camera frame to imu frame": v_B = R v_C
    assert np.allclose(c.p_BC, [-0.0216401454975, -0.064676986768, 0.00981073058949])


def test_kannala_brandt_file_projects_as_camodocal_does():
    """camodocal's equidistant model, written out independently: theta_d = theta + k2 theta^3 + ... + k5 theta^9,
    u = mu theta_d cos(phi) + u0."""
    c = V.Camera.from_file(DATA / "vins_fusion_cam0_kb.yaml")
    assert c.model == "fisheye" and c.size == (640, 512)
    k2, k3, k4, k5, mu, mv, u0, v0 = 1.2e-02, -3.1e-03, 4.5e-04, -2.0e-05, 285.1, 284.9, 319.5, 255.3
    rng = np.random.default_rng(5)
    X = np.column_stack([rng.uniform(-2, 2, 40), rng.uniform(-2, 2, 40), rng.uniform(0.3, 3, 40)])
    th = np.arctan2(np.hypot(X[:, 0], X[:, 1]), X[:, 2])
    phi = np.arctan2(X[:, 1], X[:, 0])
    td = th + k2 * th**3 + k3 * th**5 + k4 * th**7 + k5 * th**9
    ref = np.column_stack([mu * td * np.cos(phi) + u0, mv * td * np.sin(phi) + v0])
    uv, front = c.project_camera_points(X)
    assert front.all() and np.allclose(uv, ref, atol=1e-9)


def test_vins_fusion_config_follows_its_camera_file():
    """A VINS-Fusion configuration names the camera file (cam0_calib) and holds body_T_cam0 (camera -> IMU)."""
    c = V.Camera.from_file(DATA / "vins_fusion.yaml")
    alone = V.Camera.from_file(DATA / "vins_fusion_cam0_kb.yaml")
    assert c.model == "fisheye" and np.array_equal(c.K, alone.K) and np.array_equal(c.distortion, alone.distortion)
    assert np.allclose(c.R_BC, [[0, -1, 0], [1, 0, 0], [0, 0, 1]]) and np.allclose(c.p_BC, [0.05, -0.02, 0.01])
    assert np.allclose(alone.R_BC, np.eye(3)) and np.allclose(alone.p_BC, 0)  # the camera file alone has none


def test_opencv_interactive_calibration_and_undistorted_models(tmp_path):
    """OpenCV's interactive-calibration output (cameraMatrix, dist_coeffs, cameraResolution); Kalibr's 'none'."""
    p = tmp_path / "interactive.xml"
    p.write_text(
        '<?xml version="1.0"?>\n<opencv_storage>\n<cameraResolution>\n  800 600</cameraResolution>\n'
        '<cameraMatrix type_id="opencv-matrix"><rows>3</rows><cols>3</cols><dt>d</dt>'
        "<data>600. 0. 399.5 0. 601. 299.5 0. 0. 1.</data></cameraMatrix>\n"
        '<dist_coeffs type_id="opencv-matrix"><rows>1</rows><cols>5</cols><dt>d</dt>'
        "<data>-0.1 0.01 0. 0. 0.</data></dist_coeffs>\n</opencv_storage>\n"
    )
    c = V.Camera.from_file(p)
    assert c.size == (800, 600) and c.K[1, 1] == 601.0 and np.allclose(c.distortion, [-0.1, 0.01, 0, 0, 0])
    kal = tmp_path / "camchain.yaml"
    kal.write_text(
        "cam0: {camera_model: pinhole, intrinsics: [458.6, 457.3, 367.2, 248.4], resolution: [752, 480],\n"
        "  distortion_model: none, distortion_coeffs: []}\n"
    )
    k = V.Camera.from_file(kal)
    assert k.model == "pinhole" and k.distortion is None and k.size == (752, 480)
    kal.write_text(
        "cam0: {camera_model: pinhole, intrinsics: [458.6, 457.3, 367.2, 248.4], resolution: [752, 480],\n"
        "  distortion_model: none, distortion_coeffs: [0.1, 0, 0, 0]}\n"
    )
    with pytest.raises(ConfigError, match="declares no distortion"):
        V.Camera.from_file(kal)


@pytest.mark.parametrize(
    "text, match",
    [
        ("%YAML:1.0\nmodel_type: MEI\nimage_width: 640\nimage_height: 480\n", "model_type 'MEI' is not supported"),
        (
            "%YAML:1.0\nmodel_type: PINHOLE\nimage_width: 640\nimage_height: 480\n"
            "projection_parameters:\n   fx: 500\n   fy: 500\n   cx: 320\n",
            "projection_parameters.cy",
        ),
        ('%YAML:1.0\ncam0_calib: "missing.yaml"\n', "not a file next to it"),
    ],
    ids=["mei", "missing-cy", "missing-camera-file"],
)
def test_bad_camodocal_files(tmp_path, text, match):
    p = tmp_path / "cam.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        V.Camera.from_file(p)


def test_vins_mounting_variants(tmp_path):
    """Rounded rotations are accepted (re-orthonormalised); a rotation without its translation, a non-rotation and
    estimate_extrinsic: 2 (VINS calibrates from no prior: the numbers are no calibration) are handled explicitly."""
    base = (DATA / "vins_mono_pinhole.yaml").read_text()
    rounded = base.replace("0.0148655429818, -0.999880929698, 0.00414029679422", "0.0149, -0.9999, 0.0041")
    assert rounded != base
    p = tmp_path / "rounded.yaml"
    p.write_text(rounded)
    c = V.Camera.from_file(p)
    assert np.allclose(c.R_BC.T @ c.R_BC, np.eye(3), atol=1e-12)
    assert np.allclose(c.R_BC, V.Camera.from_file(DATA / "vins_mono_pinhole.yaml").R_BC, atol=2e-4)
    cut = base[: base.index("#Translation from camera frame")]
    p.write_text(cut)
    with pytest.raises(ConfigError, match="go together"):
        V.Camera.from_file(p)
    p.write_text(base.replace("data: [0.0148655429818, -0.999880929698", "data: [0.5, -0.999880929698"))
    with pytest.raises(ConfigError, match="not a rotation matrix"):
        V.Camera.from_file(p)
    p.write_text(base.replace("estimate_extrinsic: 0", "estimate_extrinsic: 2"))
    c2 = V.Camera.from_file(p)
    assert np.allclose(c2.R_BC, np.eye(3)) and np.allclose(c2.p_BC, 0)


def test_a_camera_name_on_a_single_camera_file_is_ignored():
    """``camera=`` picks among cameras; on a single-camera OpenCV file a name is not an error (as before)."""
    a = V.Camera.from_file(DATA / "opencv_calibration.yaml", camera="left")
    assert np.array_equal(a.K, V.Camera.from_file(DATA / "opencv_calibration.yaml").K)


def test_vins_plain_lists_camera_choice_and_declared_models(tmp_path):
    """Plain-list matrices are read, and a non-number in them is an error (OpenCV would read it as 1.8e308); a
    VINS-Fusion configuration names its cameras (an index it lacks is an error, a name is ignored with one camera);
    a FileStorage file declaring 'none' must not carry coefficients."""
    base = (DATA / "vins_mono_pinhole.yaml").read_text()
    i = base.index("extrinsicTranslation: !!opencv-matrix")
    listed = base[:i] + "extrinsicTranslation: [-0.0216401454975, -0.064676986768, 0.00981073058949]\n"
    p = tmp_path / "vins.yaml"
    p.write_text(listed)
    assert np.allclose(V.Camera.from_file(p).p_BC, V.Camera.from_file(DATA / "vins_mono_pinhole.yaml").p_BC)
    p.write_text(base[:i] + "extrinsicTranslation: [a, -0.06, 0.01]\n")
    with pytest.raises(ConfigError, match="entry 0 must be a number"):
        V.Camera.from_file(p)
    cfg = tmp_path / "vins_fusion.yaml"
    cfg.write_text((DATA / "vins_fusion.yaml").read_text())
    (tmp_path / "vins_fusion_cam0_kb.yaml").write_text((DATA / "vins_fusion_cam0_kb.yaml").read_text())
    assert V.Camera.from_file(cfg, camera="left").K[0, 0] == V.Camera.from_file(cfg).K[0, 0]
    for cam in (1, "cam2"):
        with pytest.raises(ConfigError, match="no cam"):
            V.Camera.from_file(cfg, camera=cam)
    ocv = tmp_path / "none.yaml"
    ocv.write_text(
        "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ndistortion_model: none\n"
        "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
        "   data: [500., 0., 320., 0., 500., 240., 0., 0., 1.]\n"
        "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n"
        "   data: [0.1, 0., 0., 0., 0.]\n"
    )
    with pytest.raises(ConfigError, match="declares no distortion"):
        V.Camera.from_file(ocv)
