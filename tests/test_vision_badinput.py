"""Bad data give a clear result (reason in quality); bad arguments raise InputError."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cv2")

import relnav.vision as V
from relnav.errors import InputError
from relnav.vision._util import angle_between

CAM = V.Camera.default()
PAD = V.Pad.aruco_grid(2, 2, 0.25, 0.05)
XI = np.array([0.1, -0.05, -3.0])


def view():
    uv, vis = V.project(CAM, PAD, np.eye(3), XI)
    assert vis.all()
    return uv, PAD.ids.copy()


def test_no_points():
    m = V.measure(CAM, PAD, np.zeros((0, 2)), np.zeros(0, dtype=int))
    assert m.bearing is None and m.normal is None
    assert m.quality.bearing_dropped == "no_valid_points" and m.quality.n_points == 0


@pytest.mark.parametrize("n", [1, 2, 3])
def test_fewer_than_four_points_bearing_only(n):
    uv, ids = view()
    m = V.measure(CAM, PAD, uv[:n], ids[:n])
    assert m.bearing is not None and m.normal is None
    assert m.quality.normal_dropped == "too_few_points" and m.quality.n_points == n


def test_nan_pixels_are_dropped():
    uv, ids = view()
    uv[[0, 5, 9]] = np.nan
    uv[3, 1] = np.inf
    m = V.measure(CAM, PAD, uv, ids)
    assert m.quality.n_nonfinite == 4 and m.quality.n_points == 12
    b, eta = V.true_bearing_normal(CAM, np.eye(3), XI)
    assert angle_between(m.bearing, b) < 1e-9 and m.normal is not None
    all_nan = V.measure(CAM, PAD, np.full((16, 2), np.nan), ids)
    assert all_nan.bearing is None and all_nan.quality.bearing_dropped == "no_valid_points"


def test_collinear_points():
    pad = V.Pad(np.array([[x, 0.0] for x in (-0.3, -0.1, 0.05, 0.2, 0.4)]))
    uv, _ = V.project(CAM, pad, np.eye(3), XI)
    m = V.measure(CAM, pad, uv)
    assert m.normal is None and m.quality.normal_dropped == "collinear_points"
    assert m.bearing is not None and m.quality.bearing_method == "similarity"
    # fronto-parallel view: the similarity model is exact
    assert angle_between(m.bearing, V.true_bearing_normal(CAM, np.eye(3), XI)[0]) < 1e-9


def test_points_behind_the_camera():
    """A pad seen edge-on at close range, with part of it behind the camera: project() gives NaN there;
    measure uses the rest. All behind: nothing."""
    pad = V.Pad.aruco_grid(3, 3, 0.3, 0.1)
    R = np.eye(3)
    c = np.cos(np.deg2rad(80))
    s = np.sin(np.deg2rad(80))
    R_tilt = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    xi = np.array([0.0, 0.3, -0.1])
    uv, vis = V.project(CAM, pad, R_tilt, xi)
    assert np.isnan(uv).any() and not vis.all()
    near = np.isfinite(uv).all(axis=1) & (np.abs(uv - [320, 240]) < [900, 700]).all(axis=1)
    sel = near | np.isnan(uv).any(axis=1)  # the caller passes NaN (behind) and pixels near the image
    m = V.measure(CAM, pad, uv[sel], pad.ids[sel])
    assert m.quality.n_nonfinite > 0
    assert m.quality.n_points == int(near.sum())
    uv2, vis2 = V.project(CAM, pad, R, np.array([0.0, 0.0, 3.0]))  # body below the pad, looking down
    assert not vis2.any() and np.isnan(uv2).all()
    m2 = V.measure(CAM, pad, uv2, pad.ids)
    assert m2.bearing is None and m2.normal is None


def test_mismatched_ids():
    uv, ids = view()
    bad = ids.copy()
    bad[:4] = [1000, 1001, 1002, 1003]  # not on the pad
    m = V.measure(CAM, PAD, uv, bad)
    assert m.quality.n_unknown_id == 4 and m.quality.n_points == 12 and m.normal is not None
    dup = ids.copy()
    dup[1] = dup[0]  # the same landmark twice: both dropped
    m = V.measure(CAM, PAD, uv, dup)
    assert m.quality.n_duplicate_id == 2 and m.quality.n_points == 14
    # ids permuted within each marker (wrong corner order: a mirrored pad): no valid pose, bearing kept
    mirrored = ids.reshape(4, 4)[:, [1, 0, 3, 2]].ravel()
    m = V.measure(CAM, PAD, uv, mirrored)
    assert m.normal is None and m.bearing is not None
    assert m.quality.normal_dropped in ("no_branch_with_pad_in_front_and_facing_camera", "large_reprojection_error")


def test_gross_outlier_drops_normal():
    """A single marker with a corner 47 px off: no pose explains it, the normal is dropped."""
    pad = V.Pad.aruco_grid(1, 1, 0.5, 0.0)
    uv, _ = V.project(CAM, pad, np.eye(3), XI)
    uv[2] += [40.0, -25.0]
    m = V.measure(CAM, pad, uv, pad.ids)
    assert m.normal is None and m.quality.normal_dropped == "large_reprojection_error"
    assert m.quality.reprojection_error_px > 3.0 and m.bearing is not None
    assert m.quality.rejected_markers == ()


@pytest.mark.parametrize("pixel_far", [1e12, 1e300, -5e4])
def test_pixels_far_outside_the_image_are_bad_input(pixel_far):
    """A finite pixel far outside the image is an InputError, not data: unchecked, a pixel at 1e300 gave a zero
    bearing and one at 1e12 a bearing 90 deg off, both unflagged."""
    uv, ids = view()
    uv[3, 0] = pixel_far
    with pytest.raises(InputError, match="row 3.*far outside"):
        V.measure(CAM, PAD, uv, ids)
    uv[3, 0] = 640 + 600  # outside, but within one image size: data, not an argument error
    m = V.measure(CAM, PAD, uv, ids)  # ... and an outlier: its marker is rejected by the RANSAC
    assert m.quality.rejected_markers == (0,) and m.quality.n_points == 12 and m.normal is not None


def test_tiny_pad_is_bearing_only():
    pad = V.Pad.aruco_grid(1, 1, 0.1, 0.0)
    xi = np.array([0.0, 0.0, -40.0])
    uv, vis = V.project(CAM, pad, np.eye(3), xi)
    m = V.measure(CAM, pad, uv, pad.ids)
    assert m.normal is None and m.quality.normal_dropped == "small_pixel_spread"
    assert angle_between(m.bearing, V.true_bearing_normal(CAM, np.eye(3), xi)[0]) < 1e-9


@pytest.mark.parametrize(
    "points, ids",
    [
        (np.zeros((16, 3)), None),  # wrong shape
        (np.zeros(32), None),
        ("abc", None),
        (np.zeros((15, 2)), None),  # without ids, must be all landmarks
        (np.zeros((16, 2)), np.arange(15)),  # one id per point
        (np.zeros((16, 2)), np.linspace(0, 1, 16)),  # ids must be integers
    ],
)
def test_wrong_argument_shapes_raise_input_error(points, ids):
    with pytest.raises(InputError):
        V.measure(CAM, PAD, points, ids)


def test_wrong_argument_types_raise_input_error():
    uv, ids = view()
    with pytest.raises(InputError):
        V.measure("camera", PAD, uv, ids)
    with pytest.raises(InputError):
        V.measure(CAM, uv, uv, ids)
    with pytest.raises(InputError):
        V.measure(CAM, PAD, uv, ids, normal_prior=[0, 0])
    with pytest.raises(InputError):
        V.measure(CAM, PAD, uv, ids, normal_prior=[0, 0, 0])
    assert issubclass(InputError, ValueError)


def test_constructor_validation():
    with pytest.raises(InputError):
        V.Camera(np.eye(2))
    with pytest.raises(InputError):
        V.Camera(np.diag([500.0, 500.0, 2.0]))
    with pytest.raises(InputError):
        V.Camera.default(distortion=[0.1, 0.2, 0.3])
    with pytest.raises(InputError):
        V.Camera.default(R_BC=2 * np.eye(3))
    with pytest.raises(InputError):
        V.Pad(np.array([[0, 0, 0.1], [1, 0, 0]]))  # not in the pad plane
    with pytest.raises(InputError):
        V.Pad(np.zeros((3, 2)), ids=[1, 1, 2])
    with pytest.raises(InputError):
        V.Pad.aruco_grid(8, 8, 0.1, 0.01, dictionary="DICT_4X4_50")  # 64 > 50 markers
    with pytest.raises(InputError):
        V.Pad.aruco_grid(2, 2, 0.1, 0.01, dictionary="DICT_NOPE")
    with pytest.raises(InputError):
        V.MeasureConfig(min_branch_probability=0.3)
    with pytest.raises(InputError):
        V.MeasureConfig(pixel_sigma=0.0)
    with pytest.raises(InputError):
        V.MeasureConfig(pixel_sigma_dof=-1.0)
    with pytest.raises(InputError):
        V.measure(CAM, PAD, *view(), normal_prior=[0, 0, 1.0], normal_prior_sigma=-0.1)
    with pytest.raises(InputError):  # its density underflows: the covariances came out NaN
        V.measure(CAM, PAD, *view(), normal_prior=[0, 0, 1.0], normal_prior_sigma=1e-200)
    m = V.measure(CAM, PAD, *view(), normal_prior=[0, 0, 1.0], normal_prior_sigma=1e-9)
    assert m.bearing_cov is None or np.all(np.isfinite(m.bearing_cov))
    with pytest.raises(InputError):
        V.measure(CAM, PAD, view()[0] + 0j, view()[1])  # complex pixels
    with pytest.raises(InputError):
        V.render(CAM, PAD, np.eye(3), XI, noise_std=1.0)  # noise needs a seeded rng
    with pytest.raises(InputError):
        V.detect(np.zeros((10, 10, 2)), PAD)
    with pytest.raises(InputError):
        V.detect(np.zeros((10, 10), np.uint8), V.Pad(np.zeros((1, 2))))  # not a marker pad
    # frozen dataclasses
    with pytest.raises(AttributeError):
        CAM.K = np.eye(3)  # type: ignore[misc]
    m = V.measure(CAM, PAD, *view())
    with pytest.raises(AttributeError):
        m.quality.n_points = 3  # type: ignore[misc]
    with pytest.raises(ValueError):
        m.bearing[0] = 1.0  # read-only arrays
