"""The compiled pose refinement behind ``measure`` (relnav.vision._pose_nb): its Jacobian against central
differences, its minimum against OpenCV's solvePnPRefineLM (an independent implementation of the same cost) and
first-order optimality, and the compiled pixel information against the numpy Jacobian path."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

cv2 = pytest.importorskip("cv2")

import relnav.vision as V
from relnav.vision._pose_nb import _cost, _normal_equations, pixel_information, refine_pose


def _problem(rng: np.random.Generator, n: int, range_m: float, noise: float):
    """Planar points (z = 0 in T), a pose in front of the camera, noisy normalised projections."""
    X = np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n), np.zeros(n)])
    R = Rotation.from_rotvec(np.deg2rad(20.0) * rng.normal(size=3) / np.sqrt(3)).as_matrix()
    t = np.array([rng.uniform(-0.2, 0.2) * range_m, rng.uniform(-0.2, 0.2) * range_m, range_m])
    Xc = X @ R.T + t
    xy = Xc[:, :2] / Xc[:, 2:] + rng.normal(0.0, noise, (n, 2))
    return X, xy, R, t


def _residual(X, xy, R, t, d):
    R1 = Rotation.from_rotvec(d[:3]).as_matrix() @ R
    Xc = X @ R1.T + t + d[3:]
    return (Xc[:, :2] / Xc[:, 2:] - xy).ravel()


@pytest.mark.parametrize("seed", range(4))
def test_normal_equations_match_central_differences(seed):
    """J^T J and J^T r of the perturbation R <- exp(delta^) R, t <- t + delta_t. Central differences with h = 1e-6
    are accurate to O(h^2) ~ 1e-12 relative here; 1e-7 leaves room for rounding in the differences (~eps / h)."""
    rng = np.random.default_rng(seed)
    X, xy, R, t = _problem(rng, 12, 3.0, 1e-3)
    A, g = np.empty((6, 6)), np.empty(6)
    _normal_equations(X, xy, R, t, A, g)
    h = 1e-6
    J = np.column_stack([(_residual(X, xy, R, t, h * e) - _residual(X, xy, R, t, -h * e)) / (2 * h) for e in np.eye(6)])
    r = _residual(X, xy, R, t, np.zeros(6))
    assert np.allclose(A, J.T @ J, rtol=1e-7, atol=1e-7 * np.abs(A).max())
    assert np.allclose(g, J.T @ r, rtol=1e-7, atol=1e-7 * np.abs(g).max())


@pytest.mark.parametrize(
    "n, range_m, noise, well_posed",
    [(4, 2.0, 5e-4, True), (24, 5.0, 5e-4, True), (60, 1.5, 1e-3, True), (4, 15.0, 5e-4, False)],
)
def test_refinement_reaches_a_minimum_and_opencvs_where_it_is_unique(n, range_m, noise, well_posed):
    """From OpenCV's IPPE starts the cost descends to a stationary point (the gradient 1e-4 of the start's or less).
    Where the minimum near the start is well defined it is solvePnPRefineLM's (run to 50 iterations / 1e-14): cost
    never above it. A 1 m square of 4 points at 15 m is not: the cost is so flat along the tilt that both LMs
    travel 50-110 deg from some starts and may settle in different basins, so there only descent is required."""
    rng = np.random.default_rng(11)
    for _ in range(20):
        X, xy, _, _ = _problem(rng, n, range_m, noise)
        k, rvecs, tvecs, _ = cv2.solvePnPGeneric(
            X.reshape(-1, 1, 3), xy.reshape(-1, 1, 2), np.eye(3), np.zeros(5), flags=cv2.SOLVEPNP_IPPE
        )
        for rv, tv in zip(rvecs[:k], tvecs[:k]):
            R0, t0 = cv2.Rodrigues(rv)[0], tv.ravel()
            R, t, it = refine_pose(X, xy, R0, t0, 50, 1e-12)
            assert 0 < it <= 50
            assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
            assert _cost(X, xy, R, t) <= _cost(X, xy, R0, t0)
            A, g0, g = np.empty((6, 6)), np.empty(6), np.empty(6)
            _normal_equations(X, xy, R0, t0, A, g0)
            _normal_equations(X, xy, R, t, A, g)
            assert np.linalg.norm(g) <= 1e-4 * np.linalg.norm(g0) + 1e-15
            if well_posed:
                r_cv, t_cv = cv2.solvePnPRefineLM(
                    X.reshape(-1, 1, 3),
                    xy.reshape(-1, 1, 2),
                    np.eye(3),
                    np.zeros(5),
                    rv.copy(),
                    tv.copy(),
                    criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14),
                )
                assert _cost(X, xy, R, t) <= _cost(X, xy, cv2.Rodrigues(r_cv)[0], t_cv.ravel()) * (1 + 1e-9)


def test_points_behind_the_camera_leave_the_start_unchanged():
    rng = np.random.default_rng(2)
    X, xy, R, t = _problem(rng, 8, 2.0, 0.0)
    t_bad = t.copy()
    t_bad[2] = -2.0
    R1, t1, it = refine_pose(X, xy, R, t_bad, 50, 1e-12)
    assert it == 0 and np.array_equal(R1, R) and np.array_equal(t1, t_bad)


def test_pixel_information_matches_the_jacobian_of_the_camera():
    """The compiled J^T J of the pixel residuals equals the one from Camera.project_jacobian (skewed K)."""
    rng = np.random.default_rng(4)
    cam = V.Camera(np.array([[550.0, 0.4, 320.0], [0.0, 548.0, 240.0], [0.0, 0.0, 1.0]]))
    X, _, R, t = _problem(rng, 30, 4.0, 0.0)
    A = pixel_information(X, R, t, 550.0, 0.4, 548.0)
    RX = X @ R.T
    _, front, Jp = cam.project_jacobian(RX + t)
    H = np.zeros((len(X), 3, 3))
    H[:, 0, 1], H[:, 0, 2] = RX[:, 2], -RX[:, 1]
    H[:, 1, 0], H[:, 1, 2] = -RX[:, 2], RX[:, 0]
    H[:, 2, 0], H[:, 2, 1] = RX[:, 1], -RX[:, 0]
    J = np.concatenate([Jp @ H, Jp], axis=2).reshape(-1, 6)
    assert front.all() and np.allclose(A, J.T @ J, rtol=1e-12, atol=1e-12 * np.abs(A).max())
    t_bad = t.copy()
    t_bad[2] = -1.0
    assert np.all(np.isnan(pixel_information(X, R, t_bad, 550.0, 0.4, 548.0)))
