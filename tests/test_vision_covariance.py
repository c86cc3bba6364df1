"""Per-frame covariances of the bearing and the normal: rank 2 in the tangent plane,
scaled by the corner noise, and consistent with the true direction errors (Monte Carlo NEES)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cv2")
scipy_stats = pytest.importorskip("scipy.stats")

import relnav.vision as V

from helpers import pose, rot

CAM = V.Camera.default(
    R_BC=rot([1, 0, 0], 0.2), p_BC=np.array([0.1, 0, 0.05]), distortion=np.array([-0.2, 0.05, 0.001, -0.0005, 0.0])
)


def tangent_error(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    """The true direction's offset from the estimate, in the estimate's tangent plane."""
    e = true - est
    return e - est * float(est @ e)


def nees(est: np.ndarray, true: np.ndarray, cov: np.ndarray) -> float:
    e = tangent_error(est, true)
    return float(e @ np.linalg.pinv(cov, rcond=1e-10, hermitian=True) @ e)


def band(n: int, dof: int = 2, level: float = 0.99) -> tuple[float, float]:
    """Two-sided band of the mean of n chi^2(dof) variables (the sum is chi^2(n dof))."""
    lo, hi = scipy_stats.chi2.ppf([(1 - level) / 2, (1 + level) / 2], n * dof)
    return lo / n, hi / n


def test_covariances_are_rank_2_in_the_tangent_plane_and_scale_with_noise():
    pad = V.Pad.landing()
    rng = np.random.default_rng(1)
    R, xi = pose(CAM, 3.0, 25.0, rng)
    uv, vis = V.project(CAM, pad, R, xi)
    pts = uv[vis] + rng.normal(0, 0.3, size=(int(vis.sum()), 2))
    covs = {}
    for s in (0.2, 0.8):
        m = V.measure(CAM, pad, pts, pad.ids[vis], config=V.MeasureConfig(pixel_sigma=s, pixel_sigma_dof=np.inf))
        assert m.normal is not None and m.quality.pixel_sigma_px == s
        for name, u, C in (("bearing", m.bearing, m.bearing_cov), ("normal", m.normal, m.normal_cov)):
            assert C.shape == (3, 3) and np.allclose(C, C.T, atol=0)
            ev = np.linalg.eigvalsh(C)
            assert ev[0] > -1e-12 * ev[-1] and ev[1] > 1e-6 * ev[-1]  # PSD, rank 2
            assert np.linalg.norm(C @ u) < 1e-9 * ev[-1]  # no component along the direction
            covs[(name, s)] = C
    for name in ("bearing", "normal"):  # sigma known: the covariance scales with sigma^2
        assert np.allclose(covs[(name, 0.8)], 16.0 * covs[(name, 0.2)], rtol=1e-6, atol=0)
    # estimated from the residuals: a noisier frame reports a larger sigma
    loud = V.measure(CAM, pad, uv[vis] + rng.normal(0, 2.0, size=pts.shape), pad.ids[vis])
    quiet = V.measure(CAM, pad, pts, pad.ids[vis])
    assert loud.quality.pixel_sigma_px > 3 * quiet.quality.pixel_sigma_px


def test_normal_covariance_grows_with_range():
    pad = V.Pad.landing()
    rng = np.random.default_rng(2)
    tr = []
    for r in (1.5, 3.0, 6.0):
        R, xi = pose(CAM, r, 20.0, np.random.default_rng(3))
        uv, vis = V.project(CAM, pad, R, xi)
        m = V.measure(
            CAM,
            pad,
            uv[vis] + rng.normal(0, 0.3, size=(int(vis.sum()), 2)),
            pad.ids[vis],
            config=V.MeasureConfig(pixel_sigma_dof=np.inf),
        )
        tr.append(np.trace(m.normal_cov))
    assert tr[0] < tr[1] < tr[2]


@pytest.mark.parametrize("pad_name, ranges", [("landing", (1.5, 5.0)), ("one_marker", (0.8, 2.0))])
def test_monte_carlo_nees_within_99_percent_band(pad_name, ranges):
    """Known corner noise (0.5 px), distorted offset camera, random poses (tilt 10-40 deg): the mean
    normalised estimation error squared of each direction (2 dof) lies in its 99 % band."""
    pad = V.Pad.landing() if pad_name == "landing" else V.Pad.aruco_grid(1, 1, 0.3, 0.0)
    cfg = V.MeasureConfig(pixel_sigma=0.5, pixel_sigma_dof=np.inf)
    rng = np.random.default_rng(99)
    nb, nn = [], []
    for _ in range(300):
        R, xi = pose(CAM, rng.uniform(*ranges), rng.uniform(10.0, 40.0), rng)
        uv, vis = V.project(CAM, pad, R, xi)
        if vis.sum() < 4:
            continue
        pts = uv[vis] + rng.normal(0, 0.5, size=(int(vis.sum()), 2))
        m = V.measure(CAM, pad, pts, pad.ids[vis], config=cfg)
        b, eta = V.true_bearing_normal(CAM, R, xi)
        nb.append(nees(m.bearing, b, m.bearing_cov))
        if m.normal is not None:
            nn.append(nees(m.normal, eta, m.normal_cov))
    assert len(nb) >= 250 and len(nn) >= 200
    for vals in (nb, nn):
        lo, hi = band(len(vals))
        assert lo <= np.mean(vals) <= hi, (np.mean(vals), lo, hi, len(vals))


def test_range_sigma_is_consistent():
    """The pose's camera-to-pad range and its first-order sigma (``VisionMeasurement.range``/``range_sigma``):
    with the corner noise known (0.5 px), the mean NEES (1 dof) of the range over random poses lies in its 99 %
    band (in rendered images at 5-11 m it is 3-4: blur and rolling shutter are outside the corner model)."""
    pad = V.Pad.landing()
    cfg = V.MeasureConfig(pixel_sigma=0.5, pixel_sigma_dof=np.inf)
    rng = np.random.default_rng(5)
    vals = []
    for _ in range(300):
        R, xi = pose(CAM, rng.uniform(1.5, 5.0), rng.uniform(10.0, 40.0), rng)
        uv, vis = V.project(CAM, pad, R, xi)
        if vis.sum() < 4:
            continue
        pts = uv[vis] + rng.normal(0, 0.5, size=(int(vis.sum()), 2))
        m = V.measure(CAM, pad, pts, pad.ids[vis], config=cfg)
        if m.normal is None:
            assert m.range is None and m.range_sigma is None
            continue
        true = float(np.linalg.norm(xi + CAM.p_BC))
        assert m.range == pytest.approx(float(np.linalg.norm(m.position + CAM.p_BC)), rel=1e-12)
        vals.append(((m.range - true) / m.range_sigma) ** 2)
    assert len(vals) >= 200
    lo, hi = band(len(vals), dof=1)
    assert lo <= np.mean(vals) <= hi, (np.mean(vals), lo, hi, len(vals))
