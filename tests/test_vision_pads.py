"""Pads of several markers and sizes, the built-in landing layout and the RANSAC across markers."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cv2")

import relnav.vision as V
from relnav.errors import InputError
from relnav.vision._util import angle_between

from helpers import pose

CAM = V.Camera.default()
DOWN = np.eye(3)  # camera along the body z axis; R = I: looking straight at the pad


def test_from_markers_geometry_and_validation():
    pad = V.Pad.from_markers([(3, 0.4, 0.0, 0.0), (7, 0.1, 0.45, -0.1)], "DICT_4X4_50")
    assert pad.marker_ids == (3, 7) and pad.marker_sizes == (0.4, 0.1) and pad.marker_size is None
    c = pad.marker_corners_T(7)
    assert np.allclose(c[:, :2], [[0.4, -0.15], [0.5, -0.15], [0.5, -0.05], [0.4, -0.05]])  # TL TR BR BL
    assert pad.marker_side(3) == 0.4
    x0, y0, x1, y1 = pad.plate
    assert x0 <= -0.2 and x1 >= 0.5 and y0 <= -0.2 and y1 >= 0.2
    uniform = V.Pad.from_markers([(0, 0.2, -0.15, 0.0), (1, 0.2, 0.15, 0.0)])
    assert uniform.marker_size == 0.2
    nested = V.Pad.from_markers([(0, 0.6, 0.0, 0.0), (1, 0.05, -0.15, -0.15)])  # in marker 0's white cell (1, 1)
    assert nested.marker_sizes == (0.6, 0.05)
    for bad in (
        [(0, 0.4, 0, 0), (1, 0.2, 0.25, 0)],  # overlapping
        [(0, 0.6, 0.0, 0.0), (1, 0.05, 0.0, -0.15)],  # on a black cell of marker 0
        [(0, 0.6, 0.0, 0.0), (1, 0.09, -0.15, -0.15)],  # fills the white cell: no quiet zone
        [(0, 0.2, 0, 0), (0, 0.2, 1, 0)],  # repeated id
        [(60, 0.2, 0, 0)],  # not in DICT_4X4_50
        [(0, -0.2, 0, 0)],
        [(0, 0.2, np.nan, 0)],
        [],
        [("a", 0.2, 0, 0)],
        [(0.5, 0.2, 0, 0)],
        [(True, 0.2, 0, 0)],
        [(0, True, 0, 0)],
    ):  # a boolean is not an id or a size
        with pytest.raises(InputError):
            V.Pad.from_markers(bad)
    for size in (0.0, -1.0, np.inf, "1"):
        with pytest.raises(InputError):
            V.Pad.landing(size)


def test_landing_layout():
    pad = V.Pad.landing(2.0)
    assert len(pad.marker_ids) == 21 and pad.plate == (-1.0, -1.0, 1.0, 1.0)
    assert pad.marker_side(0) == pytest.approx(1.08)
    assert np.allclose(pad.marker_sizes[1:9], 0.09) and np.allclose(pad.marker_sizes[9:], 0.2)
    assert np.allclose(pad.marker_corners_T(0).mean(axis=0), 0.0, atol=1e-12)  # centred on the origin of T
    ring = np.array([pad.marker_corners_T(m).mean(axis=0) for m in range(9, 21)])
    assert np.allclose(ring.mean(axis=0), 0.0, atol=1e-12)
    assert np.all(np.abs(pad.points_T[:, :2]) <= 1.0)


@pytest.mark.parametrize("height, offset", [(20.0, 0.0), (3.0, 0.5), (1.5, 0.0), (0.6, 0.0), (0.6, 0.3), (0.35, 0.0)])
def test_landing_pad_rendered_detected_measured(height, offset):
    """Rendered landing pad from 20 m down to 0.6 m: markers of both sizes are detected as appropriate
    and the bearing is accurate; every corner of every marker enters one fit."""
    pad = V.Pad.landing()
    xi = np.array([offset, 0.0, -height])
    rng = np.random.default_rng(int(10 * height))
    img = V.render(CAM, pad, DOWN, xi, blur_sigma=0.6, noise_std=2.0, rng=rng)
    pts, ids = V.detect(img, pad)
    seen = set((ids // 4).tolist())
    m = V.measure(CAM, pad, pts, ids, normal_prior=[0, 0, 1.0])
    b, eta = V.true_bearing_normal(CAM, DOWN, xi)
    assert m.bearing is not None and angle_between(m.bearing, b) < np.deg2rad(0.5)
    assert m.quality.n_points == len(pts) and m.quality.n_markers == len(seen)
    if height >= 15:
        assert seen == {0}  # only the large marker this far
    elif height <= 1.0:
        assert len(seen & set(range(1, 9))) >= 4  # the nested markers stay in view over the last metre
    else:
        assert len(seen) >= 9
    if height <= 3:
        assert m.normal is not None and angle_between(m.normal, eta) < np.deg2rad(2)


def _view(pad, r=3.0, tilt=25.0, seed=0, sigma=0.3):
    rng = np.random.default_rng(seed)
    R, xi = pose(CAM, r, tilt, rng, off_axis_deg=5.0)
    uv, vis = V.project(CAM, pad, R, xi)
    return R, xi, uv[vis] + rng.normal(0, sigma, size=(int(vis.sum()), 2)), pad.ids[vis].copy()


def test_ransac_rejects_a_misidentified_marker():
    """Two small markers' ids swapped (a misidentification): the RANSAC rejects both, says which, and
    the normal equals the one from the clean markers."""
    pad = V.Pad.landing()
    R, xi, pts, ids = _view(pad)
    _, eta = V.true_bearing_normal(CAM, R, xi)
    clean = V.measure(CAM, pad, pts, ids)
    assert clean.quality.rejected_markers == () and clean.normal is not None
    swapped = ids.copy()
    a, b = 4 * 10 + np.arange(4), 4 * 17 + np.arange(4)
    ia, ib = np.isin(ids, a), np.isin(ids, b)
    assert ia.sum() == 4 and ib.sum() == 4
    swapped[ia], swapped[ib] = ids[ib], ids[ia]
    m = V.measure(CAM, pad, pts, swapped)
    assert set(m.quality.rejected_markers) == {10, 17}
    assert m.normal is not None and angle_between(m.normal, eta) < np.deg2rad(1.0)
    keep = ~(ia | ib)
    ref = V.measure(CAM, pad, pts[keep], ids[keep])
    assert angle_between(m.normal, ref.normal) < 1e-9 and angle_between(m.bearing, ref.bearing) < 1e-9


def test_ransac_rejects_a_misdetected_marker_and_keeps_consistent_ones():
    pad = V.Pad.aruco_grid(3, 3, 0.2, 0.05)
    R, xi, pts, ids = _view(pad, r=2.0, seed=4)
    _, eta = V.true_bearing_normal(CAM, R, xi)
    bad = pts.copy()
    sel = np.isin(ids, 4 * 4 + np.arange(4))  # the centre marker: corners shrunk by 8 px towards its middle
    c = bad[sel].mean(axis=0)
    bad[sel] = c + 0.8 * (bad[sel] - c)
    m = V.measure(CAM, pad, bad, ids)
    assert m.quality.rejected_markers == (4,)
    assert m.normal is not None and angle_between(m.normal, eta) < np.deg2rad(1.0)
    # a single marker: nothing to compare with, the reprojection gate drops the normal instead
    one = V.Pad.aruco_grid(1, 1, 0.3, 0.0)
    R, xi, pts, ids = _view(one, r=1.0, seed=5)
    pts[0] += [15.0, 0.0]
    m = V.measure(CAM, one, pts, ids)
    assert m.quality.rejected_markers == () and m.normal is None


def test_renderer_uses_each_marker_size():
    pad = V.Pad.from_markers([(0, 0.3, -0.2, 0.0), (1, 0.12, 0.2, 0.0)])
    xi = np.array([0.0, 0.0, -1.2])
    img = V.render(CAM, pad, DOWN, xi)
    dets = {d.marker_id: d for d in V.detect_markers(img, pad.dictionary)}
    assert set(dets) == {0, 1}
    uv, _ = V.project(CAM, pad, DOWN, xi)
    for m in (0, 1):
        true = uv[pad.lookup(4 * m + np.arange(4))]
        assert np.max(np.abs(dets[m].corners - true)) < 1.0


def test_fast_detection_finds_the_pad():
    pad = V.Pad.landing()
    xi = np.array([0.1, 0.0, -3.0])
    img = V.render(CAM, pad, DOWN, xi, blur_sigma=0.6)
    uv, _ = V.project(CAM, pad, DOWN, xi)
    err = {}
    for fast in (False, True):
        pts, ids = V.detect(img, pad, fast=fast)
        assert len(ids) >= 40
        err[fast] = np.linalg.norm(pts - uv[pad.lookup(ids)], axis=1)
    # ArUco 3 corners are whole pixels: refined here with cornerSubPix, as accurate as the full search
    assert np.median(err[True]) <= np.median(err[False]) + 0.1 and err[True].max() < 1.0
    with pytest.raises(InputError):
        V.detect(img, pad, fast="yes")
