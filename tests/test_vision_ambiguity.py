"""Planar two-fold ambiguity: reprojection ratio first, then the normal prior (issue 7)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cv2")
pytest.importorskip("scipy")

import relnav.vision as V  # noqa: E402
from relnav.vision._util import angle_between  # noqa: E402

from test_vision_roundtrip import pose, rot  # noqa: E402


def perturb(n, rng, max_deg):
    """Unit vector at a random angle up to max_deg from n, in a random direction."""
    axis = np.cross(n, rng.normal(size=3))
    return rot(axis, np.deg2rad(rng.uniform(0, max_deg))) @ n


def noisy_measure(cam, pad, R, xi, rng, sigma, prior=None, config=None):
    uv, vis = V.project(cam, pad, R, xi)
    pts = uv[vis] + rng.normal(0, sigma, size=(int(vis.sum()), 2))
    return V.measure(cam, pad, pts, pad.ids[vis], prior, config=config), pts, pad.ids[vis]


def test_prior_within_30_deg_picks_true_branch():
    """A single marker far away with 0.5 px noise: the errors often do not decide; then a prior within
    30 deg of the truth picks the true branch (the two branches are about 2 x tilt apart, > 60 deg here)."""
    cam = V.Camera.default(R_BC=rot([1, 0, 0], 0.2), p_BC=np.array([0.1, 0, 0.05]))
    pad = V.Pad.aruco_grid(1, 1, 0.3, 0.0)
    rng = np.random.default_rng(2024)
    undecided = 0
    for _ in range(150):
        R, xi = pose(cam, rng.uniform(4.0, 12.0), rng.uniform(40.0, 60.0), rng, off_axis_deg=10.0)
        _, eta = V.true_bearing_normal(cam, R, xi)
        m, pts, ids = noisy_measure(cam, pad, R, xi, rng, 0.5)
        q = m.quality
        if q.normal_dropped != "ambiguous_without_prior":
            continue
        undecided += 1
        assert m.normal is None and m.bearing is not None and len(m.normal_candidates) == 2
        assert q.ratio < q.ratio_threshold
        c0, c1 = m.normal_candidates
        true_idx = int(angle_between(c1, eta) < angle_between(c0, eta))
        assert angle_between(c0, c1) > np.deg2rad(60)
        for _ in range(3):
            prior = perturb(eta, rng, 30.0)
            mp = V.measure(cam, pad, pts, ids, prior)
            assert mp.quality.decided_by == "prior"
            assert angle_between(mp.normal, m.normal_candidates[true_idx]) < 1e-12
            assert mp.quality.prior_angle_rad == pytest.approx(angle_between(mp.normal, prior))
    assert undecided >= 30  # the test exercised the prior path


def test_clear_geometry_ignores_a_misleading_prior():
    """Close range: the reprojection errors decide; a prior pointing at the wrong branch does not matter."""
    cam = V.Camera.default()
    pad = V.Pad.aruco_grid(2, 2, 0.25, 0.05)
    rng = np.random.default_rng(3)
    for _ in range(10):
        R, xi = pose(cam, 1.5, 50.0, rng)
        _, eta = V.true_bearing_normal(cam, R, xi)
        m, pts, ids = noisy_measure(cam, pad, R, xi, rng, 0.3)
        assert m.quality.decided_by in ("reprojection", "branches_agree")
        assert angle_between(m.normal, eta) < np.deg2rad(2)
        alt = [c for c in m.normal_candidates if angle_between(c, m.normal) > 1e-9]
        if alt:
            mp = V.measure(cam, pad, pts, ids, alt[0])
            assert angle_between(mp.normal, m.normal) < 1e-12


def test_ratio_threshold_from_f_quantile_and_override():
    cam = V.Camera.default()
    pad = V.Pad.aruco_grid(1, 1, 0.3, 0.0)
    rng = np.random.default_rng(8)
    R, xi = pose(cam, 8.0, 50.0, rng)
    m, pts, ids = noisy_measure(cam, pad, R, xi, rng, 0.5)
    assert m.quality.ratio_threshold == pytest.approx(np.sqrt(99.0), rel=1e-6)  # F(0.99; 2, 2) = 99
    forced = V.measure(cam, pad, pts, ids, config=V.MeasureConfig(ambiguity_ratio=1.0, noise_floor_px=0.0))
    assert forced.normal is not None and forced.quality.decided_by in ("reprojection", "branches_agree")
    assert forced.quality.branch == 0
