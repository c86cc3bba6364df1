"""Renderer realism: motion blur along the image motion, rolling shutter, shot noise,
lighting gradient and vignetting."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cv2")

import relnav.vision as V
from relnav.errors import InputError

CAM = V.Camera.default()
PAD = V.Pad.aruco_grid(1, 1, 0.4, 0.0)
XI = np.array([0.0, 0.0, -2.0])


def edge_width(img: np.ndarray, axis: int) -> float:
    """Mean number of intermediate grey levels (20..235) across the pad's edges along ``axis``."""
    prof = img.astype(float).mean(axis=1 - axis)
    return float(np.sum((prof > 20) & (prof < 235)))


def test_static_options_change_nothing():
    a = V.render(CAM, PAD, np.eye(3), XI)
    b = V.render(CAM, PAD, np.eye(3), XI, v=np.zeros(3), exposure=0.02, line_time=3e-5)
    assert np.array_equal(a, b)  # no motion: no blur, no skew


def test_motion_blur_follows_the_image_motion():
    """Moving along body x (image u for R_BC = I): blur widens the edges along u only, and a longer
    exposure blurs more; the blurred pad is centred where the mid-exposure pose puts it."""
    still = V.render(CAM, PAD, np.eye(3), XI)
    v = np.array([2.0, 0.0, 0.0])
    short = V.render(CAM, PAD, np.eye(3), XI, v=v, exposure=0.005)
    long = V.render(CAM, PAD, np.eye(3), XI, v=v, exposure=0.02)  # 4 cm = 11 px of motion
    gx_still, gx_short, gx_long = (np.abs(np.diff(i.astype(float), axis=1)).max() for i in (still, short, long))
    assert gx_long < gx_short < gx_still  # edges across u soften
    gy = [np.abs(np.diff(i.astype(float), axis=0)).max() for i in (still, long)]
    assert gy[1] > 0.8 * gy[0]  # edges along u stay sharp
    cu = [np.average(np.arange(640), weights=255.0 - i.astype(float).mean(axis=0)) for i in (still, long)]
    assert abs(cu[0] - cu[1]) < 0.5  # symmetric about the mid-exposure pose


def test_rolling_shutter_skews_a_moving_pad():
    """Rows are read top to bottom: with lateral motion a square's vertical edges lean."""
    v = np.array([5.0, 0.0, 0.0])
    img = V.render(CAM, PAD, np.eye(3), XI, v=v, line_time=4e-5)  # 19 ms readout, 10 cm of motion
    uv, _ = V.project(CAM, PAD, np.eye(3), XI)
    top, bottom = int(uv[:, 1].min()) + 5, int(uv[:, 1].max()) - 5

    def left_edge(row: int) -> float:
        r = img[row].astype(float)
        return float(np.argmax(r < 128))

    # the pad moves +x = the image content moves -u over time (camera moves +x): later rows further left
    shift = left_edge(bottom) - left_edge(top)
    expected = -550.0 * 5.0 * 4e-5 * (bottom - top) / 2.0
    assert shift == pytest.approx(expected, rel=0.25, abs=1.5)
    static = V.render(CAM, PAD, np.eye(3), XI)
    assert abs(float(np.argmax(static[bottom] < 128)) - float(np.argmax(static[top] < 128))) <= 1


def test_lighting_and_shot_noise():
    rng = np.random.default_rng(0)
    base = V.render(CAM, V.Pad(np.zeros((1, 2)), plate=(-5, -5, 5, 5)), np.eye(3), XI)  # all white
    assert base.min() == 255
    lit = V.render(
        CAM, V.Pad(np.zeros((1, 2)), plate=(-5, -5, 5, 5)), np.eye(3), XI, gradient=(-0.4, 0.0), vignetting=0.3
    )
    assert lit[240, 10] > lit[240, 630]  # brighter on the left (gx < 0)
    assert lit[240, 320] > lit[5, 320]  # vignetting darkens the corners
    grey = V.render(CAM, PAD, np.eye(3), XI, background=100, shot_noise=4.0, rng=rng)
    patch = grey[:60, :60].astype(float)  # background: variance = 4 x 100
    assert patch.var() == pytest.approx(400.0, rel=0.2)
    with pytest.raises(InputError):
        V.render(CAM, PAD, np.eye(3), XI, shot_noise=1.0)  # needs rng
    for kw in (
        dict(exposure=-1.0),
        dict(line_time=np.nan),
        dict(vignetting=1.0),
        dict(gradient=(1.0,)),
        dict(v=[1.0, 2.0]),
        dict(max_subframes=0),
    ):
        with pytest.raises(InputError):
            V.render(CAM, PAD, np.eye(3), XI, **kw)


def test_blur_degrades_but_does_not_bias_the_bearing():
    """Through detect -> measure: the bearing under moderate blur is still that of the mid-exposure pose."""
    pad = V.Pad.landing()
    xi = np.array([0.3, 0.1, -3.0])
    m = V.vision_from_pose(
        CAM,
        pad,
        np.eye(3),
        xi,
        rng=np.random.default_rng(1),
        image=True,
        render_options=dict(v=np.array([1.5, 0.0, 0.0]), exposure=0.008),
    )
    b, _ = V.true_bearing_normal(CAM, np.eye(3), xi)
    assert m.bearing is not None and np.degrees(np.arccos(np.clip(m.bearing @ b, -1, 1))) < 0.3
