"""The excitation gate of the gyro-bias adaptation (core.bias_excitation, core.excitation_projector), which adapts
a combination of the biases only while the excitation monitor says it is observable: the projector's algebra, the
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
    pc = ObserverParams.coupled_default(estimate_bias=True, yaw_rate_bias_state=False)
    # with the Riccati's relative yaw-rate bias state the force route is that state's (core.yaw_force_excitation)
    pr = ObserverParams.coupled_default(estimate_bias=True)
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
    assert core.bias_excitation(pushed, pr)[0] == 0.0
    assert core.yaw_force_excitation(pushed, pr) > 0.95 and core.yaw_force_excitation(still, pr) == 0.0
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
    kw = dict(
        t=0.0,
        R=R,
        xi=np.array([1.0, 2.0, -5.0]),
        v=np.zeros(3),
        P=np.eye(6),
        normal_err=np.array(0.0),
        t0=0.0,
        b_gB=b0[:3],
        b_gT=b0[3:],
        b_aB=np.zeros(3),
        b_aT=np.zeros(3),
        P_att=1e-4 * np.eye(3),
        gate=np.zeros(5, dtype=np.int64),
        ups=ups,
        P_bg=P,
        w_exc=np.zeros((3, 3)),
    )
    state = core.ObserverState(**kw)
    s_inn = np.array([0.01, -0.02, 0.0])
    D = _directions(R)
    for gate in (True, False):
        p = ObserverParams.cascade(estimate_bias=True, bias_excitation_gate=gate)
        att_IKH = np.diag([0.9**0.5, 0.9**0.5, 1.0])  # a tilt-only attitude correction
        out = core.gyro_bias_update(state, p, s_inn, np.array(1e-5), np.array(True), R, att_IKH)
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
    h = run_offline(
        p,
        d.t,
        d.omega_B,
        d.a_B,
        d.omega_T,
        d.a_T,
        d.t_vis,
        d.bearing,
        d.normal,
        R0=d.R[0],
        xi0=d.xi[0],
        v0=d.v[0],
        record_every=200,
        record_health=True,
        backend=backend,
    )
    cols = np.stack([h.health[f"b_excitation_{k}"] for k in ("yaw", "tilt_null", "yaw_null")], axis=-1)
    assert np.all((cols >= 0) & (cols <= 1))
    assert np.all(cols[1:, 0] < 0.01)
    assert h.t[-1] == h.final.t  # 2001 samples, every 200th recorded: the last row is the final state
    np.testing.assert_allclose(cols[-1], core.biases_from_state(h.final, p).excitation, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_accel_bias_null_space_is_neither_moved_nor_taught(seed):
    """The bearing update's gain on the accelerometer-bias rows, without relative rotation (``w_exc = 0``): the
    directions ``(R^T e_k, e_k) / sqrt 2`` of ``(b_aB, b_aT)`` -- where the biases cancel in ``-b_aB + R^T b_aT`` --
    keep their estimate and their variance in ``P`` exactly, from a state whose ``P`` correlates them with
    everything; without the gate both change."""
    rng = np.random.default_rng(10 + seed)
    R = Rotation.random(random_state=200 + seed).as_matrix()
    kw = dict(bearing_noise=0.005, linearize_deg=10.0, estimate_bias=True)
    base = ObserverParams.coupled_default(**kw)
    n, i = base.n, base.i_bias
    A = rng.normal(size=(n, n))
    P = 1e-2 * (A @ A.T + 0.1 * np.eye(n))
    xi = np.array([0.5, -1.0, -6.0])
    st = core.ObserverState(
        t=0.0,
        R=R,
        xi=xi,
        v=np.zeros(3),
        P=P,
        normal_err=np.array(0.0),
        t0=0.0,
        b_gB=np.zeros(3),
        b_gT=np.zeros(3),
        b_aB=rng.normal(scale=0.05, size=3),
        b_aT=rng.normal(scale=0.05, size=3),
        P_att=1e-4 * np.eye(3),
        gate=np.zeros(5, dtype=np.int64),
        ups=np.zeros((3, 6)),
        P_bg=1e-4 * np.eye(6),
        w_exc=np.zeros((3, 3)),
    )
    y = -(xi + rng.normal(scale=0.05, size=3))
    y /= np.linalg.norm(y)
    D = np.zeros((3, n))
    for k in range(3):
        D[k, i : i + 3], D[k, i + 3 + k] = R[k] / np.sqrt(2.0), 1.0 / np.sqrt(2.0)
    for gate in (True, False):
        p = ObserverParams.coupled_default(**kw, bias_excitation_gate=gate)
        out = core.bearing_update(st, p, y, 1 / 30)
        b0 = np.concatenate([st.b_aB, st.b_aT])
        b1 = np.concatenate([out.b_aB, out.b_aT])
        moved = np.abs(D[:, i : i + 6] @ (b1 - b0))
        taught = np.abs(np.einsum("ki,ij,kj->k", D, out.P, D) - np.einsum("ki,ij,kj->k", D, P, D))
        if gate:
            assert np.all(moved < 1e-15) and np.all(taught < 1e-15), (moved, taught)
        else:
            assert np.max(moved) > 1e-6 and np.max(taught) > 1e-8, (moved, taught)
        assert np.all(np.linalg.eigvalsh(out.P) > 0)


def test_accel_bias_vertical_pair_stays_at_its_prior_on_a_still_pad():
    """level-static (no relative tilt rotation), 300 s, coupled observer with ``tuned_gains``: the vertical pair
    ``(R^T e3, e3)`` of the accelerometer biases is not observable (only ``b_aB,z - b_aT,z`` acts), so its estimate
    must stay at the prior.  Measured seeds 0-3: within 0.0012 m/s^2 with the gate, -0.35 to -0.37 m/s^2 after
    300 s without (the second-order regressors of the gyro case, here in the Riccati part)."""
    from helpers import run_offline_on, scenario_with_sensors

    from relnav.sim.sensors import ImuNoise
    from relnav.tuning import tuned_gains

    g_d, a_d = 0.014 * np.pi / 180, 175e-6 * 9.81
    deg = np.pi / 180

    def imu(gb, ab):
        return ImuNoise(gyro_density=g_d, accel_density=a_d, gyro_bias=gb, accel_bias=ab)

    sc = scenario_with_sensors(
        "level-static",
        duration=300.0,
        uav_imu=imu((0.3 * deg, -0.4 * deg, 0.4 * deg), (0.05, -0.05, 0.05)),
        target_imu=imu((-0.5 * deg, 0.3 * deg, 0.5 * deg), (-0.05, 0.05, 0.05)),
        bearing_noise=0.005,
        normal_noise=0.005,
    )
    d = sc.simulate(0)
    pairs = []
    for gate in (True, False):
        kw = dict(estimate_bias=True, bias_excitation_gate=gate)
        kw.update(
            tuned_gains(
                "coupled",
                gyro_noise=g_d,
                accel_noise=a_d,
                bearing_noise=0.005,
                normal_noise=0.005,
                vision_rate=sc.sensors.vision_rate,
            )
        )
        f = run_offline_on(d, ObserverParams.coupled_default(**kw), d.R[0], d.xi[0], d.v[0], every=20).final
        eta = np.asarray(f.R)[2, :]
        pairs.append(float(eta @ np.asarray(f.b_aB) + np.asarray(f.b_aT)[2]) / np.sqrt(2.0))
    assert abs(pairs[0]) < 0.01, pairs
    assert abs(pairs[1]) > 0.1, pairs  # the drift the gate removes
