"""The compiled EKF (relnav.baselines.ekf_nb) is the numpy EKF's twin: same numbers to 1e-12 (relative).

Seeded scenarios with what changes the branches: vision dropouts (intervals and random), outliers and flipped
normals (large residuals: the bearing's trust region), IMU biases, the normal only below a range, a vision rate
that puts samples between IMU samples (interpolated IMU), no initial estimate (set from the first normal and
bearing), the iterated update, the reset threshold and the options that switch terms off.  No timing here: the
per-step cost is printed by ``relnav bench --only robustness``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from relnav import lie
from relnav.baselines import ekf as E
from relnav.baselines import ekf_nb as NB
from relnav.errors import InputError
from relnav.lie import exp_so3
from relnav.sim import scenarios
from relnav.sim.sensors import ImuNoise

RTOL = 1e-12


def _hostile(name: str, duration: float, seed: int) -> tuple[scenarios.Scenario, object]:
    sc = scenarios.get(name)
    imu_B = ImuNoise(
        gyro_density=0.003, accel_density=0.03, gyro_bias=(0.01, -0.005, 0.002), accel_bias=(0.05, 0, -0.03)
    )
    imu_T = ImuNoise(gyro_density=0.002, accel_density=0.02, gyro_bias=(-0.004, 0.003, 0.0), accel_bias=(0, 0.04, 0))
    sens = dataclasses.replace(
        sc.sensors,
        uav_imu=imu_B,
        target_imu=imu_T,
        bearing_noise=0.005,
        normal_noise=0.008,
        vision_rate=30.0,  # not a divisor of 200 Hz: vision between IMU samples
        dropouts=((1.0, 1.6),),
        outlier_rate=0.05,
        flip_rate=0.03,
        dropout_rate=0.1,
        normal_max_range=7.0,
    )
    sc = dataclasses.replace(sc, duration=duration, sensors=sens)
    return sc, sc.simulate(seed)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(a)), 1e-300))


def _same(h: E.EKFHistory, g: E.EKFHistory) -> None:
    assert np.array_equal(h.t, g.t)
    for f in ("R", "xi", "v", "P_diag"):
        a, b = getattr(h, f), getattr(g, f)
        assert a.shape == b.shape, f
        assert np.all(np.isfinite(b)), f
        assert _rel(a, b) < RTOL, (f, _rel(a, b))
    assert _rel(h.final.P, g.final.P) < RTOL
    assert h.final.t == g.final.t
    assert (h.final.R_init, h.final.xi_init) == (g.final.R_init, g.final.xi_init)


VARIANTS = {
    "plain": {},
    "iterated": {"iterations": 3},
    "no-lever-no-reset": {"gyro_lever": False, "reset_max_std": 0.0},
    "no-trust-region": {"max_bearing_residual": 0.0, "p_BC": (0.05, -0.02, 0.1)},
}


def _case(name: str, seed: int, variant: str, att: float, pos: float) -> tuple[tuple, dict]:
    sc, d = _hostile(name, 3.0, seed)
    p = E.EKFParams.from_sensors(sc.sensors, initial=(att, pos, 0.3), **VARIANTS[variant])
    rng = np.random.default_rng(seed)
    R0 = exp_so3(rng.normal(size=3) * att / 1.7) @ d.R[0]
    args = (p, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal)
    kw = dict(R0=R0, xi0=d.xi[0] + pos * rng.normal(size=3), v0=d.v[0] + 0.3 * rng.normal(size=3), record_every=3)
    return args, kw


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize(("name", "seed"), [("paper-coupled", 0), ("paper-cascade", 2)])
def test_twin_of_the_numpy_ekf(name: str, seed: int, variant: str) -> None:
    """Initial errors of ~7 deg / 0.3 m: to 1e-12 relative over 3 s of hostile data."""
    args, kw = _case(name, seed, variant, 0.2, 0.3)
    h = E.run_ekf_offline(*args, **kw)
    g = NB.run_ekf_offline(*args, **kw)
    _same(h, g)


@pytest.mark.parametrize("variant", ["plain", "iterated"])
def test_large_errors_differ_only_by_amplified_rounding(variant: str) -> None:
    """From 20 deg / 1 m with outliers the problem itself amplifies rounding (the numpy EKF started from an xi0
    one ulp away departs from itself by up to 1e-5, the iterated update by O(1)): the twin departs from numpy no
    more than that, times 100."""
    args, kw = _case("paper-coupled", 7, variant, 0.6, 1.0)
    h = E.run_ekf_offline(*args, **kw)
    g = NB.run_ekf_offline(*args, **kw)
    h2 = E.run_ekf_offline(*args, **{**kw, "xi0": kw["xi0"] * (1 + 2.0**-52)})
    fields = ("R", "xi", "v", "P_diag")
    own = max(_rel(getattr(h, f), getattr(h2, f)) for f in fields)
    twin = max(_rel(getattr(h, f), getattr(g, f)) for f in fields)
    assert twin <= max(RTOL, 100 * own), (twin, own)
    assert np.all(np.isfinite(g.xi)) and np.all(np.isfinite(g.P_diag))


def test_initialised_from_the_first_measurements() -> None:
    """No R0/xi0: the first normal sets R_hat, the first bearing xi_hat (after a dropout at the start)."""
    sc, d = _hostile("paper-coupled", 2.5, 3)
    sc = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, dropouts=((0.0, 0.4),)))
    d = sc.simulate(3)
    p = E.EKFParams.from_sensors(sc.sensors)
    args = (p, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal)
    h = E.run_ekf_offline(*args)
    g = NB.run_ekf_offline(*args)
    _same(h, g)
    assert g.final.R_init and g.final.xi_init
    assert not np.allclose(g.R[0], g.R[-1])


def test_batches_with_per_member_noise_and_covariances() -> None:
    """Per-member IMU and vision (one noise realisation each), full covariances recorded."""
    sc, _ = _hostile("paper-cascade", 1.5, 0)
    ds = [sc.simulate(s) for s in (1, 2, 5)]
    d = ds[0]

    def st(f: str) -> np.ndarray:
        return np.stack([getattr(x, f) for x in ds], axis=1)

    p = E.EKFParams.from_sensors(sc.sensors, initial=(0.3, 0.5, 0.2))
    R0 = np.stack([exp_so3([0.1 * k, -0.2, 0.05]) @ d.R[0] for k in range(3)])
    xi0 = d.xi[0] + np.array([[0.3, 0, 0], [0, -0.4, 0], [0, 0, 0.5]])
    args = (p, d.t, st("omega_B"), st("a_B"), st("omega_T"), st("a_T"), d.t_vis, st("bearing"), st("normal"))
    kw = dict(R0=R0, xi0=xi0, v0=np.zeros(3), batch_shape=(3,), record_every=5, record_cov=True)
    h = E.run_ekf_offline(*args, **kw)
    g = NB.run_ekf_offline(*args, **kw)
    _same(h, g)
    assert g.P is not None and h.P is not None and _rel(h.P, g.P) < RTOL
    assert g.R.shape == (len(g.t), 3, 3, 3)


def test_shared_imu_per_member_vision_and_vision_free_runs() -> None:
    sc, d = _hostile("paper-coupled", 1.0, 4)
    p = E.EKFParams.from_sensors(sc.sensors)
    # IMU shared by the members, vision per member (shape (M, 2, 3)); initial states per member
    b = np.stack([d.bearing, d.bearing[::-1]], axis=1)
    n = np.stack([d.normal, d.normal], axis=1)
    kw = dict(R0=d.R[0], xi0=np.stack([d.xi[0], d.xi[0] + 1.0]), batch_shape=(2,))
    args = (p, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, b, n)
    _same(E.run_ekf_offline(*args, **kw), NB.run_ekf_offline(*args, **kw))
    # bearing only, then IMU only
    args = (p, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, None)
    _same(E.run_ekf_offline(*args, R0=d.R[0]), NB.run_ekf_offline(*args, R0=d.R[0]))
    args = (p, d.t, d.omega_B, d.a_B, d.omega_T, d.a_T)
    _same(E.run_ekf_offline(*args, R0=d.R[0], xi0=d.xi[0]), NB.run_ekf_offline(*args, R0=d.R[0], xi0=d.xi[0]))


def test_constants_and_helpers_match_the_reference() -> None:
    assert NB.SMALL == lie._SMALL
    rng = np.random.default_rng(0)
    for scale in (1e-6, 5e-5, 2e-4, 0.3, 2.5):  # both sides of the series switch
        phi = rng.normal(size=3)
        phi *= scale / np.linalg.norm(phi)
        out = np.empty((3, 3))
        NB._left_jacobian(phi, out)
        assert np.allclose(out, E.left_jacobian(phi), rtol=0, atol=1e-15)
    for a in (rng.normal(size=3), np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])):
        a = a / np.linalg.norm(a)
        out = np.empty((3, 3))
        NB._rotation_between(a, E.E3, out)
        assert np.allclose(out, lie.rotation_between(a, E.E3), atol=1e-14)
        assert np.allclose(out @ a, E.E3, atol=1e-12)


def test_bad_input_is_refused() -> None:
    p = E.EKFParams()
    t = np.array([0.0, 0.01])
    z = np.zeros((2, 3))
    with pytest.raises(InputError):
        NB.run_ekf_offline(p, t, z, z, z, z, record_every=0)
    with pytest.raises(InputError):
        NB.run_ekf_offline(p, np.zeros((0,)), z[:0], z[:0], z[:0], z[:0])


def test_ensure_compiled_is_idempotent() -> None:
    NB.ensure_compiled(report=None)
    notes: list[str] = []
    assert NB.ensure_compiled(report=notes.append) is False
    assert notes == []
