"""Property tests of relnav.lie (SO(3) maths).

Hypothesis runs derandomized (fixed example sequence) with a bounded number of examples, so the suite is
deterministic and fast.  Tolerances are a few hundred ulps of the quantities involved unless stated.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from relnav.lie import angle, exp_so3, hat, log_so3, orthonormalize, proj, rotation_between, vee

SETTINGS = settings(derandomize=True, max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

finite = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)


@st.composite
def unit_vectors(draw):
    v = draw(vec3)
    n = np.linalg.norm(v)
    if n < 1e-3:
        v = np.array([0.3, -0.4, 0.866])
        n = np.linalg.norm(v)
    return v / n


@st.composite
def rotvecs(draw, min_angle=0.0, max_angle=np.pi):
    """Rotation vectors with angle in [min_angle, max_angle]."""
    u = draw(unit_vectors())
    th = draw(st.floats(min_value=min_angle, max_value=max_angle, allow_nan=False))
    return th * u


@st.composite
def rotations(draw):
    return exp_so3(draw(rotvecs()))


def assert_rotation(R, tol=1e-12):
    R = np.asarray(R)
    I = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, I, atol=tol, rtol=0)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=tol, rtol=0)


# ------------------------------------------------------------------------------------------ hat / vee


@SETTINGS
@given(vec3, vec3)
def test_hat_is_cross_product(w, v):
    np.testing.assert_allclose(hat(w) @ v, np.cross(w, v), atol=1e-12, rtol=0)


@SETTINGS
@given(vec3)
def test_hat_vee_inverse_and_skew(w):
    W = hat(w)
    np.testing.assert_array_equal(W, -W.T)
    np.testing.assert_array_equal(vee(W), w)


@SETTINGS
@given(st.lists(finite, min_size=9, max_size=9))
def test_vee_takes_skew_part(m):
    M = np.array(m).reshape(3, 3)
    np.testing.assert_allclose(hat(vee(M)), 0.5 * (M - M.T), atol=1e-14, rtol=0)


# ------------------------------------------------------------------------------------------ exp / log


@SETTINGS
@given(rotvecs(max_angle=np.pi - 1e-3))
def test_log_of_exp_is_identity(w):
    np.testing.assert_allclose(log_so3(exp_so3(w)), w, atol=1e-12, rtol=0)


@SETTINGS
@given(rotations())
def test_exp_of_log_is_identity(R):
    w = log_so3(R)
    assert np.linalg.norm(w) <= np.pi + 1e-12
    np.testing.assert_allclose(exp_so3(w), R, atol=1e-12, rtol=0)


@SETTINGS
@given(vec3)
def test_exp_is_rotation_for_any_vector(w):
    assert_rotation(exp_so3(w))


@SETTINGS
@given(rotations(), rotations())
def test_group_closure(R1, R2):
    assert_rotation(R1 @ R2)
    assert_rotation(exp_so3(log_so3(R1 @ R2)))


@SETTINGS
@given(vec3)
def test_exp_agrees_with_scipy(w):
    np.testing.assert_allclose(exp_so3(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-12, rtol=0)


@SETTINGS
@given(rotvecs(max_angle=np.pi - 1e-3))
def test_log_agrees_with_scipy(w):
    R = Rotation.from_rotvec(w).as_matrix()
    np.testing.assert_allclose(log_so3(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-12, rtol=0)


@SETTINGS
@given(unit_vectors(), st.floats(min_value=1e-12, max_value=1e-5))
def test_log_small_angle(u, th):
    w = th * u
    R = exp_so3(w)
    # no cancellation: the off-diagonal entries carry w at full relative precision
    np.testing.assert_allclose(log_so3(R), w, rtol=1e-9, atol=1e-20)
    np.testing.assert_allclose(angle(R), th, rtol=1e-9)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-15, rtol=0)


def test_log_of_identity_is_zero():
    np.testing.assert_array_equal(log_so3(np.eye(3)), np.zeros(3))
    assert angle(np.eye(3)) == 0.0


@SETTINGS
@given(unit_vectors(), st.floats(min_value=0.0, max_value=1e-10))
def test_log_near_pi(u, d):
    th = np.pi - d
    R = exp_so3(th * u)
    w = log_so3(R)
    # the angle is well conditioned (atan2) and the axis comes from the symmetric part
    assert abs(np.linalg.norm(w) - th) < 1e-12
    np.testing.assert_allclose(exp_so3(w), R, atol=1e-12, rtol=0)
    if d > 1e-13:
        # sin(t) ~ d >> rounding of R entries: the sign of the axis is determined
        np.testing.assert_allclose(w, th * u, atol=1e-8, rtol=0)
    else:
        assert min(np.linalg.norm(w - th * u), np.linalg.norm(w + th * u)) < 1e-8


@pytest.mark.parametrize(
    "axis",
    [
        np.array([1.0, 0, 0]),
        np.array([0, 1.0, 0]),
        np.array([0, 0, 1.0]),
        np.array([1.0, 1.0, 1.0]) / np.sqrt(3),
        np.array([1.0, -2.0, 0.5]) / np.sqrt(5.25),
    ],
)
def test_log_at_exactly_pi(axis):
    R = 2.0 * np.outer(axis, axis) - np.eye(3)  # rotation by pi, skew part exactly 0
    w = log_so3(R)
    assert abs(np.linalg.norm(w) - np.pi) < 1e-12
    np.testing.assert_allclose(exp_so3(w), R, atol=1e-12, rtol=0)
    assert abs(abs(w @ axis) - np.pi) < 1e-12


# ------------------------------------------------------------------------------------------ batches


def test_batch_shapes_agree_with_single():
    rng = np.random.default_rng(3)
    w = rng.normal(size=(4, 5, 3))
    w[0, 0] = 0.0
    w[0, 1] *= 1e-9
    w[1, 0] = np.pi * w[1, 0] / np.linalg.norm(w[1, 0]) * (1 - 1e-11)
    R = exp_so3(w)
    assert R.shape == (4, 5, 3, 3)
    assert hat(w).shape == (4, 5, 3, 3) and vee(hat(w)).shape == (4, 5, 3)
    L = log_so3(R)
    A = angle(R)
    assert L.shape == (4, 5, 3) and A.shape == (4, 5)
    Pj = proj(w / np.linalg.norm(w, axis=-1, keepdims=True).clip(1e-300))
    assert Pj.shape == (4, 5, 3, 3)
    u = rng.normal(size=(4, 5, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    v = rng.normal(size=(4, 5, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    v[2, 2] = -u[2, 2]  # one antipodal pair inside the batch
    Q = rotation_between(u, v)
    O = orthonormalize(R + 1e-3 * rng.normal(size=R.shape))
    assert Q.shape == (4, 5, 3, 3) and O.shape == (4, 5, 3, 3)
    for i in range(4):
        for j in range(5):
            np.testing.assert_allclose(R[i, j], exp_so3(w[i, j]), atol=1e-15, rtol=0)
            np.testing.assert_allclose(L[i, j], log_so3(R[i, j]), atol=1e-15, rtol=0)
            np.testing.assert_allclose(A[i, j], angle(R[i, j]), atol=1e-15, rtol=0)
            np.testing.assert_allclose(Q[i, j], rotation_between(u[i, j], v[i, j]), atol=1e-15, rtol=0)
            np.testing.assert_allclose(Q[i, j] @ u[i, j], v[i, j], atol=1e-12, rtol=0)
    assert_rotation(O, 1e-12)


# ------------------------------------------------------------------------------------------ proj


@SETTINGS
@given(unit_vectors(), vec3)
def test_proj_properties(u, x):
    P = proj(u)
    np.testing.assert_allclose(P @ P, P, atol=1e-14, rtol=0)  # idempotent
    np.testing.assert_array_equal(P, P.T)  # symmetric
    np.testing.assert_allclose(P @ u, 0.0, atol=1e-15)  # kills u
    np.testing.assert_allclose(u @ (P @ x), 0.0, atol=1e-12)  # range orthogonal to u
    np.testing.assert_allclose(P @ x + u * (u @ x), x, atol=1e-12)  # decomposition
    np.testing.assert_allclose(np.trace(P), 2.0, atol=1e-14)  # rank 2


# ------------------------------------------------------------------------------------------ orthonormalize


@SETTINGS
@given(rotations(), st.lists(st.floats(-1.0, 1.0), min_size=9, max_size=9), st.floats(1e-9, 1e-2))
def test_orthonormalize_perturbed_rotation(R, e, eps):
    M = R + eps * np.array(e).reshape(3, 3)
    O = orthonormalize(M)
    assert_rotation(O, 1e-12)
    # closest rotation: at least as close as R itself, and close to R (within ~ the perturbation)
    assert np.linalg.norm(O - M) <= np.linalg.norm(R - M) + 1e-14
    assert np.linalg.norm(O - R) <= 2.0 * np.linalg.norm(M - R) + 1e-14


@SETTINGS
@given(rotations())
def test_orthonormalize_fixes_rotations(R):
    np.testing.assert_allclose(orthonormalize(R), R, atol=1e-14, rtol=0)


def test_orthonormalize_reflection_gives_det_plus_one():
    M = np.diag([1.0, 1.0, -1.0]) + 1e-3
    assert_rotation(orthonormalize(M))


# ------------------------------------------------------------------------------------------ rotation_between


@SETTINGS
@given(unit_vectors(), unit_vectors())
def test_rotation_between_maps_a_to_b_smallest(a, b):
    Q = rotation_between(a, b)
    assert_rotation(Q)
    np.testing.assert_allclose(Q @ a, b, atol=1e-12, rtol=0)
    # smallest rotation: its angle is the angle between a and b
    ang = np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)
    assert abs(angle(Q) - ang) < 1e-9


@SETTINGS
@given(unit_vectors())
def test_rotation_between_antipodal_and_equal(a):
    Q = rotation_between(a, -a)
    assert_rotation(Q)
    np.testing.assert_allclose(Q @ a, -a, atol=1e-12, rtol=0)
    assert abs(angle(Q) - np.pi) < 1e-9
    np.testing.assert_allclose(rotation_between(a, a), np.eye(3), atol=1e-15, rtol=0)


@pytest.mark.parametrize(
    "a",
    [
        np.array([1.0, 0, 0]),
        np.array([0, 1.0, 0]),
        np.array([0, 0, 1.0]),
        np.array([0, 0, -1.0]),
        np.array([0.95, 0.3122499, 0.0]),
    ],
)
def test_rotation_between_antipodal_axes(a):
    a = a / np.linalg.norm(a)
    Q = rotation_between(a, -a)
    np.testing.assert_allclose(Q @ a, -a, atol=1e-12, rtol=0)
    assert_rotation(Q)


def test_log_at_exactly_pi_emits_no_warning():
    # was a bug: sin(t) = 0 divided before the result was overwritten (RuntimeWarnings); fixed in lie.py
    import warnings

    R = np.diag([1.0, -1.0, -1.0])  # rotation by pi about x
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        log_so3(R)
