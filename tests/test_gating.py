"""The chi-square gates' two safeguards (0.4.3): no test before the attitude is in the gates' Gaussian regime, and a
re-acquisition that makes the forced innovation consistent instead of adding ``P0`` to a covariance the drift has
long outgrown."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from relnav.lie import angle
from relnav.observers import core
from relnav.observers.layout import G_BEARING_OUTLIER, G_BEARING_RUN, TILT_VAR0
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams


def _state(params: ObserverParams, p_tilt: float, P_scale: float = 1e-4, range_m: float = 5.0) -> core.ObserverState:
    """An estimate with the pad ``range_m`` below, a small ``P``, the tilt variance ``p_tilt``, the bearing gate one
    rejection short of forcing re-acquisition."""
    s = core.initial_state(params, 0.0, R0=np.eye(3), xi0=np.array([0.0, 0.0, range_m]), v0=np.zeros(3))
    P = s.P * 0.0 + P_scale * np.eye(params.n)
    if params.coupled:
        P[6, 6] = 0.5 * params.p0_theta  # below its prior: the lift raises it to the prior, no more
    Pa = np.diag([p_tilt, p_tilt, 0.01])
    gate = s.gate.copy()
    gate[G_BEARING_RUN] = params.gate_reacquire - 1
    return s.replace(P=P, P_att=Pa, gate=gate)


@pytest.mark.parametrize("coupled", [False, True])
def test_forced_reacquisition_makes_the_innovation_consistent(coupled):
    """An estimate drifted to 500 m with a 1 cm sigma, a bearing 30 deg off it (an innovation of 250 m: P0, a few
    square metres, would not explain it), the run of rejections complete: the sample is fused, the
    position-velocity block is scaled by NIS / gate_chi2 so that the innovation's NIS against the re-opened P is
    within the gate, P stays symmetric positive definite, and every variance is at least its prior, the yaw's
    (coupled) exactly its prior (raised to it, not P0 added on top)."""
    base = ObserverParams.coupled_default if coupled else ObserverParams.cascade
    prm = base(gating=True, bearing_noise=0.003, gate_reacquire=3)
    s = _state(prm, p_tilt=math.radians(1.0) ** 2, range_m=500.0)
    y = np.array([math.sin(math.radians(30.0)), 0.0, math.cos(math.radians(30.0))])
    Pi, z, y_plane, cam, rng2, r_d, _ = core._bearing_output(s, prm, y, 1 / 30)
    _, Rg = core._bearing_covariances(prm, y, rng2, r_d, None)
    nis0 = float(core._bearing_nis(s.P, z, y_plane, Rg))
    assert nis0 > 1e3 * prm.gate_chi2  # far outside the gate: only the forced re-acquisition fuses it
    gate, accept, P = core._bearing_gate(s, prm, y, cam, np.asarray(nis0), z, y_plane)
    assert bool(accept) and gate[G_BEARING_RUN] == 0 and gate[G_BEARING_OUTLIER] == s.gate[G_BEARING_OUTLIER]
    assert np.allclose(P, P.T, rtol=0, atol=0)
    assert np.all(np.linalg.eigvalsh(P) > 0)
    nis1 = float(core._bearing_nis(P, z, y_plane, Rg))
    assert nis1 <= prm.gate_chi2 * (1 + 1e-9)
    P0 = np.diagonal(prm.P0)
    assert np.all(np.diagonal(P) >= P0 * (1 - 1e-12))
    if coupled:
        assert P[6, 6] == pytest.approx(prm.p0_theta, rel=1e-12)
    # repeated re-acquisitions do not grow what the bearing does not see (the coupled yaw): still its prior
    s2 = s.replace(P=P, gate=s.gate)
    _, _, P2 = core._bearing_gate(s2, prm, y, cam, np.asarray(nis0), z, y_plane)
    if coupled:
        assert P2[6, 6] == pytest.approx(prm.p0_theta, rel=1e-12)


@pytest.mark.parametrize("coupled", [False, True])
def test_the_gates_do_not_test_before_the_tilt_is_known(coupled):
    """With the tilt's sigma above gate_tilt_sigma_deg a far sample is fused (not counted as an outlier); below
    it, the same sample is rejected and counted."""
    base = ObserverParams.coupled_default if coupled else ObserverParams.cascade
    prm = base(gating=True, bearing_noise=0.003, gate_reacquire=20)
    y = np.array([math.sin(math.radians(30.0)), 0.0, math.cos(math.radians(30.0))])
    for p_tilt, fused in ((TILT_VAR0, True), (math.radians(2.0) ** 2, False)):
        s = _state(prm, p_tilt=p_tilt)
        s = s.replace(gate=np.zeros_like(s.gate))
        out = core.bearing_update(s, prm, y, 1 / 30)
        assert (out.gate[G_BEARING_OUTLIER] == 0) == fused
        assert (not np.allclose(out.xi, s.xi)) == fused
        # and the normal: 40 deg off, tested only once the tilt is known
        eta = np.array([math.sin(math.radians(40.0)), 0.0, math.cos(math.radians(40.0))])
        out_n = core.normal_update(s, prm, eta, 1 / 30)
        assert (not np.allclose(out_n.R, s.R)) == fused


def _bank_run(seed: int, gating: bool) -> tuple[float, float]:
    """Second-half attitude [deg] and position [m] RMSE of the cascade (tuned gains, no biases) on a development
    draw of the bank, started from its drawn initial error."""
    from relnav.bench.robustness import observer_params, on_uav_clock, without_biases
    from relnav.montecarlo import draw_initial_runs
    from relnav.sim import random_scenario

    S = without_biases(random_scenario(seed))
    d = on_uav_clock(S.simulate())
    init = draw_initial_runs(S.initial, d.R[0], [seed])
    prm = dataclasses.replace(observer_params("cascade", S, False), gating=gating)
    every = 20
    h = run_offline(prm, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal,
                    R0=init.R0[0], xi0=init.xi0[0], v0=init.v0[0], record_every=every)  # fmt: skip
    idx = np.arange(0, len(d.t), every)[: len(h.R)]
    half = d.t[idx] >= 0.5 * d.t[-1]
    att = np.rad2deg(angle(h.R @ np.swapaxes(d.R[idx], -1, -2)))[half]
    pos = np.linalg.norm(h.xi - d.xi[idx], axis=1)[half]
    return float(np.sqrt(np.mean(att**2))), float(np.sqrt(np.mean(pos**2)))


def test_gating_from_an_upside_down_start_holds_the_position():
    """Development draw 1 (a rover, the UAV hovering 17 m above it, initial attitude error 162 deg, tilt 156 deg):
    with the gates testing from the start, the normals and bearings were rejected while the wrong attitude fed the
    position 2 g, and the position ran away by ~100 m/s (6,359 m second-half RMSE); without gating 0.44 m.  With
    the gates waiting for the tilt and the re-acquisition's consistent re-opening, gating keeps the ungated run's
    accuracy (within 2x) here."""
    a0, p0 = _bank_run(1, gating=False)
    a1, p1 = _bank_run(1, gating=True)
    assert p0 < 1.0 and a0 < 5.0
    assert p1 < 2.0 * p0 + 0.1 and a1 < 5.0


@pytest.mark.parametrize("coupled", [False, True])
def test_the_compiled_gates_agree_with_numpy(coupled):
    """The compiled kernel's gates (the tilt condition, the forced re-acquisition with its scaling and lift) are
    the numpy core's to 1e-9: a start 30 m off with a 1 cm prior, so that bearings are rejected and re-acquired by
    force, the tilt condition crossing during the run, outliers and flipped normals in the data."""
    from relnav.sim import scenarios
    from relnav.sim.sensors import SensorConfig

    sc = scenarios.get("paper-coupled" if coupled else "paper-cascade")
    sens = dataclasses.replace(
        sc.sensors, bearing_noise=0.003, normal_noise=0.01, outlier_rate=0.05, flip_rate=0.05, vision_rate=30.0
    )
    assert isinstance(sens, SensorConfig)
    d = dataclasses.replace(sc, duration=3.0, sensors=sens).simulate(5)
    base = ObserverParams.coupled_default if coupled else ObserverParams.cascade
    prm = base(gating=True, bearing_noise=0.003, gate_reacquire=3, p0_xi=1e-4, p0_v=1e-4, gate_tilt_sigma_deg=20.0)
    kw = dict(R0=d.R[0], xi0=d.xi[0] + np.array([30.0, 0.0, 0.0]), v0=d.v[0], record_every=1, record_health=True)
    args = (d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal)
    hn = run_offline(prm, *args, backend="numpy", **kw)
    hk = run_offline(prm, *args, backend="numba", **kw)
    for a, b in ((hn.R, hk.R), (hn.xi, hk.xi), (hn.v, hk.v), (hn.P_diag, hk.P_diag)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
    g = np.asarray(hn.final.gate)
    assert g[G_BEARING_OUTLIER] >= 2  # bearings were rejected, then re-acquired: the 30 m error pulled in (P0,
    # 1e-4 m^2, would not have moved it)
    assert np.linalg.norm(hn.xi[-1] - d.xi[-1]) < 15.0
    p_tilt = 0.5 * (np.asarray(hn.final.P_att)[0, 0] + np.asarray(hn.final.P_att)[1, 1])
    assert p_tilt < math.radians(prm.gate_tilt_sigma_deg) ** 2 < TILT_VAR0  # the condition crossed
