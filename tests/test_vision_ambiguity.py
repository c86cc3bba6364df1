"""Planar two-fold ambiguity decided by the branch posterior: reprojection likelihood x prior density."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cv2")

import relnav.vision as V
from relnav.vision._util import angle_between

from helpers import pose, rot


def perturb(n, rng, max_deg):
    """Unit vector at a random angle up to max_deg from n, in a random direction."""
    axis = np.cross(n, rng.normal(size=3))
    return rot(axis, np.deg2rad(rng.uniform(0, max_deg))) @ n


def toward(a, b, angle):
    """``a`` rotated by ``angle`` (rad) towards ``b``."""
    return rot(np.cross(a, b), angle) @ a


def noisy_measure(cam, pad, R, xi, rng, sigma, prior=None, config=None, **kw):
    uv, vis = V.project(cam, pad, R, xi)
    pts = uv[vis] + rng.normal(0, sigma, size=(int(vis.sum()), 2))
    return V.measure(cam, pad, pts, pad.ids[vis], prior, config=config, **kw), pts, pad.ids[vis]


def test_noise_free_far_grid_with_a_misleading_prior():
    """The case that motivated the posterior: noise-free 16 corners far away, the branches ~10 deg apart, a prior 7 deg off
    the truth and nearer the wrong branch. The threshold test said "ambiguous" and the prior then
    picked the wrong branch; the posterior combines both and keeps the true one."""
    cam = V.Camera.default()
    pad = V.Pad.aruco_grid(2, 2, 0.4, 0.08)  # 0.88 m, 16 corners: the other branch reprojects ~0.14 px off
    rng = np.random.default_rng(4)
    checked = 0
    for _ in range(20):
        R, xi = pose(cam, 12.8, 9.5, rng, off_axis_deg=5.0)
        _, eta = V.true_bearing_normal(cam, R, xi)
        m0, pts, ids = noisy_measure(cam, pad, R, xi, rng, 0.0)
        if len(m0.normal_candidates) < 2:
            continue
        c = m0.normal_candidates
        wrong = c[int(angle_between(c[0], eta) < angle_between(c[1], eta))]
        sep = angle_between(wrong, eta)
        if not np.deg2rad(8) < sep < np.deg2rad(20):
            continue
        assert m0.quality.reprojection_error_alt_px < 0.2  # below the old 0.3 px noise floor
        prior = toward(eta, wrong, 0.65 * sep)  # 5-13 deg off, nearer the wrong branch
        assert angle_between(prior, wrong) < angle_between(prior, eta)
        m = V.measure(cam, pad, pts, ids, prior, normal_prior_sigma=np.deg2rad(5.0))
        assert m.normal is not None, m.quality
        assert angle_between(m.normal, eta) < np.deg2rad(0.01)
        assert m.quality.branch_probability >= 0.99
        assert m.quality.decided_by in ("reprojection", "posterior")
        checked += 1
    assert checked >= 5


def test_branch_probability_is_calibrated():
    """Single marker far away, 0.5 px noise, sigma known: the chosen branch's posterior probability
    matches how often it is right, and kept normals are the wrong branch at most ~1 % of the time."""
    cam = V.Camera.default()
    pad = V.Pad.aruco_grid(1, 1, 0.3, 0.0)
    cfg = V.MeasureConfig(pixel_sigma=0.5, pixel_sigma_dof=np.inf, branch_merge_angle=0.0)
    rng = np.random.default_rng(2024)
    p, right, kept_wrong, kept = [], [], 0, 0
    for _ in range(600):
        R, xi = pose(cam, rng.uniform(3.0, 10.0), rng.uniform(10.0, 50.0), rng, off_axis_deg=10.0)
        _, eta = V.true_bearing_normal(cam, R, xi)
        m, *_ = noisy_measure(cam, pad, R, xi, rng, 0.5, config=cfg)
        q = m.quality
        if q.branch_probability is None or len(m.normal_candidates) < 2:
            continue
        c = m.normal_candidates
        true_idx = int(angle_between(c[1], eta) < angle_between(c[0], eta))
        p.append(q.branch_probability)
        right.append(q.branch == true_idx)
        if m.normal is not None:
            kept += 1
            kept_wrong += angle_between(m.normal, eta) > 0.5 * angle_between(c[0], c[1])
    p, right = np.array(p), np.array(right, dtype=float)
    assert len(p) > 300 and kept > 50
    # calibration: mean probability vs. success rate, within 4 binomial standard errors
    se = np.sqrt(np.mean(p * (1 - p)) / len(p))
    assert abs(np.mean(p) - np.mean(right)) < 4 * se + 0.01
    assert kept_wrong <= max(2, 0.015 * kept)


def test_prior_decides_when_reprojection_cannot():
    """Branches > 60 deg apart (pad tilted 40-60 deg), a prior within 15 deg and sigma 10 deg: the true
    branch, decided by the posterior when the reprojection alone is not enough."""
    cam = V.Camera.default(R_BC=rot([1, 0, 0], 0.2), p_BC=np.array([0.1, 0, 0.05]))
    pad = V.Pad.aruco_grid(1, 1, 0.3, 0.0)
    rng = np.random.default_rng(7)
    undecided = decided = 0
    for _ in range(150):
        R, xi = pose(cam, rng.uniform(4.0, 12.0), rng.uniform(40.0, 60.0), rng, off_axis_deg=10.0)
        _, eta = V.true_bearing_normal(cam, R, xi)
        m, pts, ids = noisy_measure(cam, pad, R, xi, rng, 0.5)
        q = m.quality
        if q.normal_dropped != "ambiguous_without_prior":
            continue
        undecided += 1
        assert m.normal is None and m.bearing is not None and len(m.normal_candidates) == 2
        assert q.branch_probability < 0.99
        c0, c1 = m.normal_candidates
        true_idx = int(angle_between(c1, eta) < angle_between(c0, eta))
        assert angle_between(c0, c1) > np.deg2rad(60)
        for _ in range(3):
            prior = perturb(eta, rng, 15.0)
            mp = V.measure(cam, pad, pts, ids, prior, normal_prior_sigma=np.deg2rad(10.0))
            if mp.normal is None:  # the pixels favour the wrong branch too strongly for this prior
                assert mp.quality.normal_dropped == "ambiguous_with_prior"
                continue
            decided += 1
            assert mp.quality.decided_by in ("posterior", "reprojection")
            assert angle_between(mp.normal, m.normal_candidates[true_idx]) < 1e-12
            assert mp.quality.prior_angle_rad == pytest.approx(angle_between(mp.normal, prior))
            assert mp.quality.branch_probability >= 0.99
    assert undecided >= 30  # the test exercised the prior path
    assert decided >= 0.8 * 3 * undecided


def test_equidistant_prior_leaves_it_ambiguous():
    cam = V.Camera.default()
    pad = V.Pad.aruco_grid(1, 1, 0.3, 0.0)
    rng = np.random.default_rng(12)
    seen = 0
    for _ in range(100):
        R, xi = pose(cam, 10.0, 45.0, rng)
        m, pts, ids = noisy_measure(cam, pad, R, xi, rng, 0.5)
        if m.quality.normal_dropped != "ambiguous_without_prior":
            continue
        c0, c1 = m.normal_candidates
        mid = c0 + c1
        mid /= np.linalg.norm(mid)  # as far from either branch
        mp = V.measure(cam, pad, pts, ids, mid)
        assert mp.normal is None and mp.quality.normal_dropped == "ambiguous_with_prior"
        assert mp.quality.branch_probability == pytest.approx(m.quality.branch_probability, abs=1e-9)
        seen += 1
    assert seen >= 10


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


def test_threshold_is_configurable():
    cam = V.Camera.default()
    pad = V.Pad.aruco_grid(1, 1, 0.3, 0.0)
    rng = np.random.default_rng(8)
    for _ in range(50):
        R, xi = pose(cam, 8.0, 50.0, rng)
        m, pts, ids = noisy_measure(cam, pad, R, xi, rng, 0.5)
        q = m.quality
        if q.normal_dropped == "ambiguous_without_prior" and 0.5 < q.branch_probability < 0.99:
            lax = V.measure(cam, pad, pts, ids, config=V.MeasureConfig(min_branch_probability=0.5))
            assert lax.normal is not None and lax.quality.branch_probability == pytest.approx(q.branch_probability)
            return
    pytest.fail("no undecided frame found")
