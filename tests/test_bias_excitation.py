"""The excitation gate of the gyro-bias adaptation (core.bias_excitation, core.excitation_projector; issue 11 item 1:
"adapting a combination only while the excitation monitor says it is observable"): the projector's algebra, the
weights' limits, and the property the gate exists for -- an unexcited direction is neither moved nor taught,
whatever correlations ``P_bg`` carries (the Schmidt-Kalman "consider" update in the basis of those directions)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from relnav.observers import core
from relnav.sim import scenarios
from relnav.observers.params import ObserverParams


def _directions(R: np.ndarray) -> np.ndarray:
    """The four gated directions (rows, 6-vectors): (eta_B, -e3), (eta_B, e3), (R^T e1, e1), (R^T e2, e2), / sqrt 2."""
    e = np.eye(3)
    rows = [(R[2], -e[2]), (R[2], e[2]), (R[0], e[0]), (R[1], e[1])]
    return np.array([np.concatenate(r) for r in rows]) / np.sqrt(2.0)


@pytest.mark.parametrize("seed", range(5))
def test_projector_is_the_weighted_projection_onto_the_gated_directions(seed):
    """``M = I - sum (1 - c_k) d_k d_k^T``: the d_k are orthonormal (so M's eigenvalues are the weights c_k on
    them and 1 on their complement); checked against an independent construction from scipy's Rotation."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    w_exc = rng.normal(scale=0.02, size=(3, 3))
    p = ObserverParams.coupled_default(estimate_bias=True)
    c = core.bias_excitation(w_exc, p)
    M = core.excitation_projector(w_exc, R, p)
    D = _directions(R)
    np.testing.assert_allclose(D @ D.T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(M, M.T, atol=1e-15)
    weights = np.array([c[0], c[1], c[2], c[2]])
    np.testing.assert_allclose(D @ M @ D.T, np.diag(weights), atol=1e-12)
    # the complement (2-dimensional) is left alone
    _, _, Vt = np.linalg.svd(D)
    comp = Vt[4:]
    np.testing.assert_allclose(comp @ M @ comp.T, np.eye(2), atol=1e-12)


def test_weights_limits():
    """Still platform, still relative attitude: all weights 0; rates far above the bias prior: all near 1; the
    coupled observer's yaw weight also rises with the platform's horizontal specific force (Assumption 1)."""
    p = ObserverParams.cascade(estimate_bias=True)
    pc = ObserverParams.coupled_default(estimate_bias=True)
    still = np.zeros((3, 3))
    still[2] = [0.0, 0.0, 9.81]  # gravity only: no horizontal force
    np.testing.assert_allclose(core.bias_excitation(still, p), 0.0, atol=1e-15)
    np.testing.assert_allclose(core.bias_excitation(still, pc), 0.0, atol=1e-15)
    fast = np.array([[0.3, -0.2, 0.1], [0.2, 0.3, -0.4], [0.0, 0.0, 9.81]])
    assert np.all(core.bias_excitation(fast, p) > 0.99)
    pushed = still.copy()
    pushed[2, :2] = [2.0, -1.0]
    assert core.bias_excitation(pushed, p)[0] == 0.0  # the cascade does not estimate the yaw from acceleration
    c = core.bias_excitation(pushed, pc)
    assert c[0] > 0.95 and c[1] == 0.0 and c[2] == 0.0
    # batched like the state
    cb = core.bias_excitation(np.stack([still, fast, pushed]), pc)
    np.testing.assert_allclose(cb[1], core.bias_excitation(fast, pc))


@pytest.mark.parametrize("seed", range(4))
def test_unexcited_directions_are_neither_moved_nor_taught(seed):
    """With no excitation (``w_exc = 0``) one gyro-bias update from an arbitrary state -- random sensitivity
    ``Upsilon``, random ``P_bg`` with cross-covariances, random innovation -- leaves the estimate's component along
    every gated direction and ``P_bg``'s variance along it exactly as they were (the Joseph form with the gain
    ``M K``: ``d^T M = 0``), while the ungated update changes both."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=100 + seed).as_matrix()
    A = rng.normal(size=(6, 6))
    P = 1e-4 * (A @ A.T + 0.1 * np.eye(6))
    ups = rng.normal(scale=0.5, size=(3, 6))
    b0 = rng.normal(scale=0.01, size=6)
    kw = dict(t=0.0, R=R, xi=np.array([1.0, 2.0, -5.0]), v=np.zeros(3), P=np.eye(6), normal_err=np.array(0.0),
              t0=0.0, b_gB=b0[:3], b_gT=b0[3:], b_aB=np.zeros(3), b_aT=np.zeros(3), P_att=1e-4 * np.eye(3),
              gate=np.zeros(5, dtype=np.int64), ups=ups, P_bg=P, w_exc=np.zeros((3, 3)))
    state = core.ObserverState(**kw)
    s_inn = np.array([0.01, -0.02, 0.0])
    D = _directions(R)
    for gate in (True, False):
        p = ObserverParams.cascade(estimate_bias=True, bias_excitation_gate=gate)
        out = core.gyro_bias_update(state, p, s_inn, np.array(1e-5), np.array(True), R, 0.9)
        b1 = np.concatenate([out["b_gB"], out["b_gT"]])
        moved = np.abs(D @ (b1 - b0))
        taught = np.abs(np.einsum("ki,ij,kj->k", D, out["P_bg"], D) - np.einsum("ki,ij,kj->k", D, P, D))
        if gate:
            assert np.all(moved < 1e-15) and np.all(taught < 1e-18), (moved, taught)
        else:
            assert np.max(moved) > 1e-6 and np.max(taught) > 1e-10, (moved, taught)
        # the covariance of the estimate with that gain: the Kalman form without the gate and, with it, the
        # Schmidt-Kalman (consider) form P - K S K^T + (I - E) K S K^T (I - E), E = the projector off the gated
        # directions (an independent formula; the code uses the Joseph form of the projected gain)
        H = -(np.diag([1.0, 1.0, 0.0]) @ ups)
        S = H @ P @ H.T + 1e-5 * np.eye(3)
        K = P @ H.T @ np.linalg.inv(S)
        E = np.eye(6) - D.T @ D if gate else np.eye(6)
        ref = P - K @ S @ K.T + (np.eye(6) - E) @ K @ S @ K.T @ (np.eye(6) - E)
        np.testing.assert_allclose(out["P_bg"], ref, rtol=1e-9, atol=1e-16)
        np.testing.assert_allclose(out["P_bg"], out["P_bg"].T, atol=1e-18)
        assert np.all(np.linalg.eigvalsh(out["P_bg"]) > 0)


def _stream(name: str, seconds: float) -> object:
    from relnav import CascadeObserver

    sc = scenarios.get(name)
    d = dataclasses.replace(sc, duration=seconds).simulate(0)
    obs = CascadeObserver(estimate_bias=True, R0=d.R[0], xi0=d.xi[0], v0=d.v[0])
    k_vis = 0
    for k in range(len(d.t)):
        obs.add_imu(d.t[k], d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
        while k_vis < len(d.t_vis) and d.t_vis[k_vis] <= d.t[k]:
            obs.add_vision(d.t_vis[k_vis], d.bearing[k_vis], d.normal[k_vis])
            k_vis += 1
    return obs


def test_streaming_status_reports_the_excitation():
    """The weights reach the user: ``status.observable.gyro_bias`` and ``biases.excitation`` agree; a level pad
    at rest gives no yaw-rate excitation and no relative tilt rotation; the paper's rotating platform (eq. PE eta)
    excites the yaw-rate bias."""
    still = _stream("level-static", 8.0)
    g = still.status.observable.gyro_bias
    assert g is not None and len(g) == 3
    np.testing.assert_allclose(g, still.biases.excitation, rtol=0, atol=1e-12)
    assert g[0] < 0.05 and g[1] < 0.05, g
    rolling = _stream("paper-cascade", 8.0)
    assert rolling.status.observable.gyro_bias[0] > 0.5, rolling.status.observable.gyro_bias


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_recorded_excitation_columns(backend):
    """``History.health`` carries the weights per row (the ``relnav estimate`` health columns), the same in both
    backends and equal to ``biases_from_state`` on the final state: zero yaw-rate excitation on the level pad."""
    from relnav.observers.offline import run_offline

    d = dataclasses.replace(scenarios.get("level-static"), duration=10.0).simulate(0)
    p = ObserverParams.cascade(estimate_bias=True)
    h = run_offline(p, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal, R0=d.R[0],
                    xi0=d.xi[0], v0=d.v[0], record_every=200, record_health=True, backend=backend)
    cols = np.stack([h.health[f"b_excitation_{k}"] for k in ("yaw", "tilt_null", "yaw_null")], axis=-1)
    assert np.all((cols >= 0) & (cols <= 1))
    assert np.all(cols[1:, 0] < 0.01)
    assert h.t[-1] == h.final.t  # 2001 samples, every 200th recorded: the last row is the final state
    np.testing.assert_allclose(cols[-1], core.biases_from_state(h.final, p).excitation, atol=1e-12)
