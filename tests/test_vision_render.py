"""Images in the loop: render -> detect -> measure, detector backends, conventions."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cv2")

import relnav.vision as V
from relnav.errors import InputError
from relnav.vision._util import angle_between

from helpers import DIST, pose, rot


def corner_errors(cam, pad, R, xi, pts, ids):
    uv, _ = V.project(cam, pad, R, xi)
    return np.linalg.norm(pts - uv[pad.lookup(ids)], axis=1)


@pytest.mark.parametrize("dictionary", ["DICT_4X4_50", "DICT_APRILTAG_36h11"])
def test_aligned_camera_reads_markers_in_pad_order(dictionary):
    """Camera axes aligned with the pad's, looking down +z_T: every marker is found with its own id
    and its corners in OpenCV order at the projected positions."""
    cam = V.Camera.default()
    pad = V.Pad.aruco_grid(2, 3, 0.15, 0.04, dictionary=dictionary, first_id=5)
    xi = np.array([0.05, -0.03, -1.6])
    img = V.render(cam, pad, np.eye(3), xi)
    assert img.shape == (480, 640) and img.dtype == np.uint8
    pts, ids = V.detect(img, pad)
    assert sorted(set(ids // 4)) == list(range(5, 11))
    assert np.median(corner_errors(cam, pad, np.eye(3), xi, pts, ids)) < 0.3
    assert corner_errors(cam, pad, np.eye(3), xi, pts, ids).max() < 1.0


def test_render_detect_measure_at_ranges():
    cam = V.Camera.default(R_BC=rot([1, 0, 0], np.deg2rad(10)), p_BC=np.array([0.1, 0.0, 0.05]))
    pad = V.Pad.aruco_grid(2, 2, 0.25, 0.05)
    rng = np.random.default_rng(77)
    for r, max_b, max_n in ((1.5, 0.1, 1.0), (3.0, 0.1, 2.0), (6.0, 0.2, None)):
        for _ in range(3):
            R, xi = pose(cam, r, 30.0, rng)
            img = V.render(cam, pad, R, xi, blur_sigma=0.8, noise_std=2.0, rng=rng)
            pts, ids = V.detect(img, pad)
            assert len(ids) == 16, r
            b, eta = V.true_bearing_normal(cam, R, xi)
            m = V.measure(cam, pad, pts, ids, normal_prior=eta)
            assert np.rad2deg(angle_between(m.bearing, b)) < max_b, (r, m.quality)
            if max_n is not None:
                assert m.normal is not None, (r, m.quality)
                assert np.rad2deg(angle_between(m.normal, eta)) < max_n, (r, m.quality)
            elif m.normal is not None:
                assert np.rad2deg(angle_between(m.normal, eta)) < 15.0


def test_render_with_distortion_and_partial_view():
    """Lens distortion (per-pixel remap path) and a pad partly outside the image."""
    cam = V.Camera.default(distortion=DIST)
    pad = V.Pad.aruco_grid(2, 2, 0.2, 0.05)
    R = rot([1, 0.3, 0], np.deg2rad(25))
    xi = R.T @ np.array([0.05, 0.1, -1.2])
    img = V.render(cam, pad, R, xi)
    pts, ids = V.detect(img, pad)
    assert len(ids) >= 8
    assert np.median(corner_errors(cam, pad, R, xi, pts, ids)) < 0.4
    # shift the pad half out of view: the markers still inside are found and measured
    xi2 = R.T @ np.array([0.55, 0.0, -1.2])
    uv, vis = V.project(cam, pad, R, xi2)
    assert 0 < vis.sum() < 16
    pts2, ids2 = V.detect(V.render(cam, pad, R, xi2), pad)
    assert 4 <= len(ids2) < 16
    m = V.measure(cam, pad, pts2, ids2)
    assert angle_between(m.bearing, V.true_bearing_normal(cam, R, xi2)[0]) < np.deg2rad(0.2)


def test_render_is_reproducible_and_noise_needs_rng():
    cam = V.Camera.default()
    pad = V.Pad.aruco_grid(1, 1, 0.2, 0.0)
    a = V.render(cam, pad, np.eye(3), [0, 0, -1.0], noise_std=3.0, blur_sigma=1.0, rng=np.random.default_rng(1))
    b = V.render(cam, pad, np.eye(3), [0, 0, -1.0], noise_std=3.0, blur_sigma=1.0, rng=np.random.default_rng(1))
    assert np.array_equal(a, b)
    plain = V.render(cam, pad, np.eye(3), [0, 0, -1.0], background=40)
    assert plain[0, 0] == 40 and plain.max() == 255 and plain.min() == 0


def test_generic_dictionary_detection_returns_all_ids():
    cam = V.Camera.default()
    pad = V.Pad.aruco_grid(1, 3, 0.15, 0.05, dictionary="DICT_APRILTAG_36h11", first_id=20)
    img = V.render(cam, pad, np.eye(3), [0, 0, -1.2])
    pts, ids = V.detect(img, "DICT_APRILTAG_36h11")
    assert sorted(set(ids // 4)) == [20, 21, 22] and pts.shape == (12, 2)
    other = V.Pad.aruco_grid(1, 1, 0.15, 0.0, dictionary="DICT_APRILTAG_36h11", first_id=21)
    pts1, ids1 = V.detect(img, other)  # only that pad's marker
    assert list(ids1) == [84, 85, 86, 87]
    dets = V.detect_markers(img, "DICT_APRILTAG_36h11")
    assert [d.marker_id for d in dets] == [20, 21, 22] and dets[0].corners.shape == (4, 2)
    none_pts, none_ids = V.detect(np.full((100, 100), 200, np.uint8), pad)
    assert none_pts.shape == (0, 2) and none_ids.shape == (0,)


def test_apriltag_backend_matches_convention():
    pytest.importorskip("pupil_apriltags")
    cam = V.Camera.default()
    pad = V.Pad.aruco_grid(2, 2, 0.2, 0.06, dictionary="DICT_APRILTAG_36h11")
    R = rot([0.3, 1, 0], np.deg2rad(20))
    xi = R.T @ np.array([0.02, -0.05, -1.5])
    img = V.render(cam, pad, R, xi, blur_sigma=0.7)
    for backend, refine, bound in (("apriltag", "subpix", 0.2), ("opencv", "apriltag", 0.2), ("opencv", "subpix", 0.5)):
        pts, ids = V.detect(img, pad, backend=backend, refine=refine)
        assert len(ids) == 16, backend
        assert np.median(corner_errors(cam, pad, R, xi, pts, ids)) < bound, (backend, refine)
    with pytest.raises(InputError):
        V.detect(img, V.Pad.aruco_grid(1, 1, 0.2, 0.0), backend="apriltag")  # 4x4 is not an AprilTag family


def test_vision_from_pose_both_modes():
    cam = V.Camera.default()
    pad = V.Pad.aruco_grid(2, 2, 0.25, 0.05)
    rng = np.random.default_rng(4)
    R, xi = pose(cam, 2.5, 25.0, rng)
    b, eta = V.true_bearing_normal(cam, R, xi)
    m0 = V.vision_from_pose(cam, pad, R, xi)
    assert angle_between(m0.bearing, b) < 1e-9 and angle_between(m0.normal, eta) < 1e-6
    m1 = V.vision_from_pose(cam, pad, R, xi, rng=rng, pixel_noise=0.5)
    assert angle_between(m1.bearing, b) < np.deg2rad(0.2)
    m2 = V.vision_from_pose(cam, pad, R, xi, rng=rng, image=True, blur_sigma=0.8, image_noise=2.0)
    assert m2.quality.n_points == 16 and angle_between(m2.bearing, b) < np.deg2rad(0.1)
    assert m2.normal is not None and angle_between(m2.normal, eta) < np.deg2rad(2)
