"""Round trip: project a known pad at known poses, recover bearing and normal."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cv2")

import relnav.vision as V
from relnav.vision._util import angle_between

from helpers import DIST, pose, rot

EXACT = V.MeasureConfig(pixel_sigma_dof=0.0)  # noise-free data: sigma from the residuals, the reprojection decides
EXACT_H = V.MeasureConfig(pixel_sigma_dof=0.0, bearing_from="homography")


def make_camera(distorted: bool, offset: bool) -> V.Camera:
    kw = {}
    if offset:
        kw = dict(R_BC=rot([0.2, -0.1, 1.0], np.deg2rad(95)), p_BC=np.array([0.12, -0.05, 0.08]))
    return V.Camera.default(distortion=DIST if distorted else None, **kw)


def test_conventions_camera_above_level_pad():
    """Camera at 2 m above the pad, axes aligned: bearing = -z_B (pad centre -> camera goes up), normal = +z_B."""
    cam = V.Camera.default()
    pad = V.Pad.aruco_grid(2, 2, 0.2, 0.05)
    xi = np.array([0.0, 0.0, -2.0])  # body 2 m above the pad (z down)
    uv, vis = V.project(cam, pad, np.eye(3), xi)
    assert vis.all()
    # marker 0 is the top-left one in the image, its corner 0 the top-left corner
    k0 = pad.lookup([V.corner_id(0, 0)])[0]
    assert uv[k0, 0] < 319.5 and uv[k0, 1] < 239.5
    m = V.measure(cam, pad, uv, pad.ids)
    np.testing.assert_allclose(m.bearing, [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(m.normal, [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(m.attitude, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(m.position, xi, atol=1e-9)


@pytest.mark.parametrize("distorted", [False, True])
@pytest.mark.parametrize("offset", [False, True])
def test_round_trip_noise_free(distorted, offset):
    cam = make_camera(distorted, offset)
    pad = V.Pad.aruco_grid(3, 3, 0.25, 0.05)  # 0.85 m wide, 36 corners, centre not a landmark
    rng = np.random.default_rng(11 + 2 * distorted + offset)
    n = 0
    for r in (1.0, 2.0, 5.0, 10.0, 20.0, 30.0):
        for tilt in (0.0, 20.0, 45.0, 60.0):
            R, xi = pose(cam, r, tilt, rng)
            uv, vis = V.project(cam, pad, R, xi)
            assert vis.sum() >= 4
            m = V.measure(cam, pad, uv[vis], pad.ids[vis], config=EXACT)
            b, eta = V.true_bearing_normal(cam, R, xi)
            assert m.quality.bearing_method == "pose"
            assert angle_between(m.bearing, b) < 1e-6, (r, tilt)
            mh = V.measure(cam, pad, uv[vis], pad.ids[vis], config=EXACT_H)
            assert mh.quality.bearing_method == "homography"
            assert angle_between(mh.bearing, b) < 1e-6, (r, tilt)
            if m.quality.spread_px < 5.0:  # 30 m at 60 deg: too small for a normal, by design
                assert m.normal is None and m.quality.normal_dropped == "small_pixel_spread"
                continue
            assert m.normal is not None, (r, tilt, m.quality)
            assert angle_between(m.normal, eta) < 1e-6, (r, tilt, m.quality)
            # the full pose too
            assert np.allclose(m.attitude, R, atol=1e-6) and np.allclose(m.position, xi, atol=1e-6 * r)
            n += 1
    assert n >= 20


def test_bearing_with_centre_landmark_and_generic_pad():
    cam = make_camera(True, True)
    pts = np.array([[0, 0], [0.4, 0.1], [-0.3, 0.35], [-0.2, -0.4], [0.35, -0.3]])
    pad = V.Pad(pts, ids=np.array([7, 3, 9, 1, 4]))
    rng = np.random.default_rng(5)
    for r in (1.5, 8.0, 25.0):
        R, xi = pose(cam, r, 40.0, rng)
        uv, vis = V.project(cam, pad, R, xi)
        b, eta = V.true_bearing_normal(cam, R, xi)
        perm = rng.permutation(len(pad))  # order does not matter, ids map rows
        m = V.measure(cam, pad, uv[perm], pad.ids[perm], config=EXACT)
        assert m.quality.bearing_method == "centre_landmark"
        assert angle_between(m.bearing, b) < 1e-9
        if m.normal is not None:
            assert angle_between(m.normal, eta) < 1e-6
        # without ids: all landmarks in pad order
        m2 = V.measure(cam, pad, uv, config=EXACT)
        assert angle_between(m2.bearing, b) < 1e-9


@pytest.mark.parametrize(
    "n_pts, method, bound_factor", [(1, "single_landmark", 1.0), (2, "similarity", 1.0), (3, "affine3", 1.0)]
)
def test_bearing_only_with_few_points(n_pts, method, bound_factor):
    """1-3 landmarks: bearing only, within the documented approximation errors."""
    cam = V.Camera.default()
    pad = V.Pad.aruco_grid(2, 2, 0.25, 0.05)
    rng = np.random.default_rng(20 + n_pts)
    for r in (2.0, 5.0, 10.0, 30.0):
        for tilt in (0.0, 30.0, 60.0):
            R, xi = pose(cam, r, tilt, rng)
            uv, vis = V.project(cam, pad, R, xi)
            pick = rng.choice(np.flatnonzero(vis), size=n_pts, replace=False)
            if n_pts == 3 and abs(np.linalg.det(np.column_stack([pad.points_T[pick, :2], np.ones(3)]))) < 1e-3:
                continue  # collinear triple: similarity fallback, tested elsewhere
            m = V.measure(cam, pad, uv[pick], pad.ids[pick])
            b, _ = V.true_bearing_normal(cam, R, xi)
            assert m.normal is None and m.quality.normal_dropped == "too_few_points"
            assert m.quality.bearing_method == method
            rho = np.max(np.linalg.norm(pad.points_T[pick], axis=1)) / r  # landmark offset / range
            err = angle_between(m.bearing, b)
            if n_pts == 1:
                bound = 1.01 * rho  # the landmark's own ray
            elif n_pts == 2:
                bound = rho * (1 - np.cos(np.deg2rad(tilt + 12))) + 4 * rho**2 + 1e-9
            else:
                bound = 4 * rho**2 + 1e-9  # weak perspective: second order
            assert err <= bound_factor * bound, (r, tilt, err, bound)
