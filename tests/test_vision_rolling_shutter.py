"""Rolling-shutter correction of :func:`relnav.vision.measure` (``motion=CameraMotion(...)``): corners read out
row by row see the pad at their own times; with the motion known on board, the pose refers to one time again."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cv2")

import relnav.vision as V
from relnav.errors import InputError
from relnav.vision._util import angle_between
from relnav.vision._util import relative_pose_at


def _rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


CAM = V.Camera.default(R_BC=_rot([1, 0, 0], np.deg2rad(10)), p_BC=np.array([0.1, 0.0, 0.05]))
PAD = V.Pad.landing()
LINE = 30e-6


def _pose(rng: np.random.Generator, r: float):
    """A pad ~r m in front of the camera, tilted up to 20 deg, off-axis up to 10 deg."""
    d = _rot(rng.normal(size=3), np.deg2rad(rng.uniform(0, 10))) @ np.array([0.0, 0.0, 1.0])
    R_CT = _rot(rng.normal(size=3) * [1, 1, 0], np.deg2rad(rng.uniform(0, 20))) @ _rot([0, 0, 1], rng.uniform(0, 6.3))
    R = (CAM.R_BC @ R_CT).T
    xi = -CAM.R_BC @ (r * d) - CAM.p_BC
    return R, xi


def _rolling_pixels(R, xi, v, wB, wT):
    """Exact rolling-shutter pixels of every pad landmark: the row ``u_y`` fixes the time
    ``(u_y - (h - 1)/2) LINE`` at which the landmark is seen (a fixed point, iterated to 1e-12 px)."""
    h = CAM.size[1]
    uv, vis = V.project(CAM, PAD, R, xi)
    out = uv.copy()
    for i in np.flatnonzero(vis):
        u = uv[i]
        for _ in range(50):
            tau = (u[1] - (h - 1) / 2.0) * LINE
            Rt, xt = relative_pose_at(R, xi, tau, v, wB, wT)
            u1, _ = V.project(CAM, PAD, Rt, xt)
            if np.max(np.abs(u1[i] - u)) < 1e-12:
                break
            u = u1[i]
        out[i] = u
    return out[vis], np.asarray(PAD.ids)[vis]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_correction_recovers_the_reference_time_pose_on_exact_pixels(seed, monkeypatch):
    """Noise-free rolling-shutter pixels (2 m, 1.5 m/s and 0.8 rad/s, 30 us/row): uncorrected, the normal is off
    by 0.2-0.9 deg.  The image motion is predicted from the previous fit, so each refit contracts the error
    geometrically: measured 3-4e-3 deg after one refit (the default), 2e-5 after two, 1e-7 after three."""
    import importlib

    M = importlib.import_module("relnav.vision.measure")
    rng = np.random.default_rng(seed)
    R, xi = _pose(rng, 2.0)
    v, wB, wT = np.array([1.5, -0.5, 0.4]), np.array([0.3, -0.8, 0.2]), np.array([0.05, 0.1, 0.0])
    b_true, eta_true = V.true_bearing_normal(CAM, R, xi)
    uv, ids = _rolling_pixels(R, xi, v, wB, wT)
    cfg = V.MeasureConfig(pixel_sigma=0.01)
    motion = V.CameraMotion(v=v, omega_B=wB, omega_T=wT, line_time=LINE)
    plain = V.measure(CAM, PAD, uv, ids, eta_true, config=cfg)
    e_plain = np.degrees(angle_between(plain.normal, eta_true))
    assert e_plain > 0.2, e_plain  # the skew this corrects
    assert plain.quality.rolling_shutter_shift_px is None
    errs = []
    for refits in (1, 2, 3):
        monkeypatch.setattr(M, "ROLLING_SHUTTER_ITERATIONS", refits)
        m = V.measure(CAM, PAD, uv, ids, eta_true, config=cfg, motion=motion)
        errs.append(np.degrees(angle_between(m.normal, eta_true)))
        assert m.quality.rolling_shutter_shift_px > 1.0
    assert errs[0] < 0.01 and errs[0] < 0.02 * e_plain, (errs, e_plain)
    assert errs[1] < 0.05 * errs[0] and errs[2] < 0.05 * errs[1] + 1e-9, errs  # a contraction
    assert np.degrees(angle_between(m.bearing, b_true)) < 1e-4


def test_global_shutter_or_still_changes_nothing():
    rng = np.random.default_rng(4)
    R, xi = _pose(rng, 3.0)
    uv, vis = V.project(CAM, PAD, R, xi)
    uv = uv[vis] + rng.normal(scale=0.3, size=(int(vis.sum()), 2))
    ids = np.asarray(PAD.ids)[vis]
    a = V.measure(CAM, PAD, uv, ids)
    for motion in (V.CameraMotion(v=(1.0, 0.0, 0.0), line_time=0.0), V.CameraMotion(line_time=LINE)):
        b = V.measure(CAM, PAD, uv, ids, motion=motion)
        assert np.array_equal(a.normal, b.normal) and np.array_equal(a.bearing, b.bearing)


def test_rendered_frames_normal_error_and_nees():
    """Rendered frames (blur 0.7 px, 4 ms exposure, 30 us/row, 1.5 m, 1 m/s sideways and 0.5 rad/s pitch):
    uncorrected the normal is biased (measured p50 1.2 deg, NEES 41: the covariance knows only the corner noise);
    corrected, p50 0.04 deg and NEES 0.4.  Bounds: the corrected median below 0.3 deg and 0.3 x the uncorrected
    one, its mean NEES below 3 (the 2-dof mean is 2; the residual-estimated corner noise keeps it conservative)."""
    rng = np.random.default_rng(1)
    v, wB = np.array([1.0, 0.0, 0.3]), np.array([0.0, 0.5, 0.0])
    motion = V.CameraMotion(v=v, omega_B=wB, line_time=LINE)
    e0, e1, n1 = [], [], []
    for _ in range(12):
        R, xi = _pose(rng, 1.5)
        _, eta = V.true_bearing_normal(CAM, R, xi)
        img = V.render(
            CAM,
            PAD,
            R,
            xi,
            blur_sigma=0.7,
            noise_std=2.0,
            rng=rng,
            v=v,
            omega_B=wB,
            exposure=0.004,
            line_time=LINE,
            max_subframes=16,
        )
        pts, ids = V.detect(img, PAD)
        m0 = V.measure(CAM, PAD, pts, ids, eta)
        m1 = V.measure(CAM, PAD, pts, ids, eta, motion=motion)
        assert m0.normal is not None and m1.normal is not None
        e0.append(np.degrees(angle_between(m0.normal, eta)))
        e1.append(np.degrees(angle_between(m1.normal, eta)))
        d = eta - m1.normal
        d -= m1.normal * float(m1.normal @ d)
        n1.append(float(d @ np.linalg.pinv(m1.normal_cov, rcond=1e-10, hermitian=True) @ d))
    assert np.median(e1) < 0.3 and np.median(e1) < 0.3 * np.median(e0), (np.median(e0), np.median(e1))
    assert np.mean(n1) < 3.0, np.mean(n1)


def test_camera_motion_validation():
    with pytest.raises(InputError, match="line_time"):
        V.CameraMotion(line_time=-1.0)
    with pytest.raises(InputError, match="v"):
        V.CameraMotion(v=(1.0, np.nan, 0.0))
    with pytest.raises(InputError, match="omega_B"):
        V.CameraMotion(omega_B=(1.0, 2.0))
    with pytest.raises(InputError, match="motion"):
        V.measure(CAM, PAD, np.zeros((4, 2)), np.arange(4), motion=(1.0, 0.0, 0.0))
