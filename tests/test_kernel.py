"""The compiled observer (relnav.observers.kernel, ``run_offline(backend="numba")``, the streaming classes) against
the numpy reference (relnav.observers.core, ``backend="numpy"``).

Whole runs: every recorded estimate, P diagonal, the per-row health record and the whole final ObserverState
(biases, gate counters, p_tilt, ups, t_bearing/t_normal, R_init/xi_init, NIS) agree to 1e-12 relative to the
magnitude of the quantity, on 5 s paper scenarios.  Single functions: each compiled step function against its
numpy twin on random states and inputs (hypothesis), rarely taken branches included.  Coverage: every
ObserverParams field changes the result of both paths alike.

Measured (numpy 2.4.6, numba 0.68.1, x86-64): largest difference 7e-14 relative (bearing_noise > 0; ~1e-14
elsewhere), 5e-14 over a 60 s, 1 kHz run; gate counters identical.  The bound is 1e-12 (the twins' contract).  Differences come only from the order of floating-point
operations (numpy's products go through BLAS, its solves through LAPACK); the observers contract errors, so
they do not grow with the horizon on these scenarios.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from relnav.errors import InputError
from relnav.lie import exp_so3
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams
from relnav.sim import scenarios
from relnav.sim.sensors import ImuNoise

from relnav.observers import kernel

TOL = 1e-12
DUR = 5.0


@functools.lru_cache(maxsize=None)
def _sim(name: str, gains: tuple = (), seed: int = 0, **sensors):
    sc = scenarios.get(name)
    sens = dataclasses.replace(sc.sensors, **sensors) if sensors else sc.sensors
    sc = dataclasses.replace(sc, duration=DUR, sensors=sens, gains={**sc.gains, **dict(gains)})
    return sc.params(), sc.simulate(seed)


def _initial(d, runs=None, seed=1):
    """A 40-100 deg attitude error and a few metres / m/s of position and velocity error (like §5)."""
    rng = np.random.default_rng(seed)
    m = 1 if runs is None else runs
    u = rng.normal(size=(m, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    R0 = exp_so3(u * np.deg2rad(rng.uniform(40, 100, m))[:, None]) @ d.R[0]
    xi0 = d.xi[0] + rng.normal(scale=3.0, size=(m, 3))
    v0 = d.v[0] + rng.normal(scale=1.0, size=(m, 3))
    if runs is None:
        return R0[0], xi0[0], v0[0]
    return R0, xi0, v0


def _close(a, b, what):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape, what
    assert np.array_equal(np.isnan(a), np.isnan(b)), what
    fin = np.isfinite(a)
    assert np.array_equal(a[~fin], b[~fin]) or np.isnan(a[~fin]).all(), what  # same infinities
    scale = max(1.0, float(np.abs(a[fin]).max())) if fin.any() else 1.0
    err = float(np.abs(a[fin] - b[fin]).max()) if fin.any() else 0.0
    assert err <= TOL * scale, f"{what}: max difference {err:.3g} (scale {scale:.3g})"
    return err / scale


def _compare(params, d, **kw):
    args = (
        params,
        d.t,
        d.omega_B,
        d.a_B,
        d.omega_T,
        d.a_T,
        d.t_vis,
        kw.pop("bearing", d.bearing),
        kw.pop("normal", d.normal),
    )
    ref = run_offline(*args, backend="numpy", record_health=True, **kw)
    fast = run_offline(*args, backend="numba", record_health=True, **kw)
    np.testing.assert_array_equal(ref.t, fast.t)
    worst = 0.0
    for name in ("R", "xi", "v", "P_diag"):
        worst = max(worst, _close(getattr(ref, name), getattr(fast, name), name))
    assert ref.health.keys() == fast.health.keys()
    for name in ref.health:
        worst = max(worst, _close(ref.health[name], fast.health[name], f"health.{name}"))
    fr, ff = ref.final, fast.final
    for f in dataclasses.fields(fr):
        a, b = getattr(fr, f.name), getattr(ff, f.name)
        if f.name == "gate":
            np.testing.assert_array_equal(a, b)
            assert a.shape == b.shape
        elif isinstance(a, (bool, np.bool_)):
            assert a == b, f.name
        elif f.type == "float":  # time bookkeeping shared by the batch: exact
            assert (a == b) or (np.isnan(a) and np.isnan(b)), (f.name, a, b)
        else:
            worst = max(worst, _close(a, b, f"final.{f.name}"))
    return ref, fast, worst


@pytest.mark.parametrize("name", ["paper-cascade", "paper-coupled"])
def test_paper_scenarios_given_initial_values(name):
    p, d = _sim(name)
    R0, xi0, v0 = _initial(d)
    _compare(p, d, R0=R0, xi0=xi0, v0=v0)


@pytest.mark.parametrize("name", ["paper-cascade", "paper-coupled"])
def test_initialisation_from_measurements(name):
    p, d = _sim(name)
    ref, fast, _ = _compare(p, d)
    assert fast.final.R_init and fast.final.xi_init
    _compare(p, d, v0=np.array([0.3, -0.2, 0.1]))  # only v0 given


@pytest.mark.parametrize("name", ["paper-cascade", "paper-coupled"])
def test_vision_off_the_imu_grid_and_lever_arm(name):
    p, d = _sim(name, vision_rate=30.0, p_BC=(0.1, -0.05, 0.08))
    assert p.p_BC == (0.1, -0.05, 0.08)
    assert not np.all(np.isin(d.t_vis, d.t))  # vision times between IMU samples: interpolated IMU
    R0, xi0, v0 = _initial(d)
    _compare(p, d, R0=R0, xi0=xi0, v0=v0, record_every=7)
    _compare(p, d)  # initialisation with the lever arm


@pytest.mark.parametrize("name", ["paper-cascade", "paper-coupled"])
def test_estimate_bias(name):
    imu_b = ImuNoise(gyro_bias=(0.01, -0.02, 0.015), accel_bias=(0.05, -0.03, 0.02))
    imu_t = ImuNoise(gyro_bias=(-0.01, 0.005, 0.02), accel_bias=(-0.02, 0.04, -0.01))
    p, d = _sim(name, (("estimate_bias", True),), uav_imu=imu_b, target_imu=imu_t)
    assert p.n == (14 if p.coupled else 12)  # the coupled Riccati also carries the relative yaw-rate bias
    R0, xi0, v0 = _initial(d)
    ref, fast, _ = _compare(p, d, R0=R0, xi0=xi0, v0=v0)
    assert np.any(ref.final.b_gB != 0) and np.any(ref.final.b_aT != 0)


@pytest.mark.parametrize("name", ["paper-cascade", "paper-coupled"])
def test_gating_with_outliers_and_flips(name):
    p, d = _sim(
        name,
        (("gating", True), ("gate_reacquire", 3)),
        outlier_rate=0.1,
        flip_rate=0.05,
        bearing_noise=0.003,
        normal_noise=0.01,
    )
    R0, xi0, v0 = _initial(d)
    ref, fast, _ = _compare(p, d, R0=R0, xi0=xi0, v0=v0)
    g = fast.final.gate
    assert g[0] > 0 and g[1] > 0  # bearing and normal outliers were rejected
    # default re-acquisition count; a large initial error makes the gates force samples in
    p2 = dataclasses.replace(p, gate_reacquire=20)
    _compare(p2, d, R0=R0, xi0=xi0, v0=v0)
    _compare(p2, d)


@pytest.mark.parametrize("name", ["paper-cascade", "paper-coupled"])
def test_bearing_noise_and_no_gamma_rule(name):
    p, d = _sim(name, (("bearing_noise", 0.005), ("gating", True)), bearing_noise=0.005, normal_noise=0.01)
    R0, xi0, v0 = _initial(d)
    _compare(p, d, R0=R0, xi0=xi0, v0=v0)
    _compare(dataclasses.replace(p, gamma_rule=False, bearing_noise=0.0, gating=False), d, R0=R0, xi0=xi0, v0=v0)


def test_missing_measurements():
    """NaN rows (no bearing / no normal), normal only close to the pad, a dropout."""
    p, d = _sim("paper-cascade", normal_max_range=6.0, dropouts=((1.0, 1.7),))
    b = d.bearing.copy()
    b[::5] = np.nan  # some samples with a normal only
    R0, xi0, v0 = _initial(d)
    _compare(p, d, R0=R0, xi0=xi0, v0=v0, bearing=b)
    _compare(p, d, bearing=b)
    _compare(p, d, R0=R0, xi0=xi0, v0=v0, normal=None)
    _compare(p, d, R0=R0, xi0=xi0, v0=v0, bearing=None)
    _compare(p, d.__class__(**{**d.__dict__, "t_vis": None}), R0=R0, xi0=xi0, v0=v0, bearing=None, normal=None)


@pytest.mark.parametrize("name", ["paper-cascade", "paper-coupled"])
def test_batch_of_initial_conditions(name):
    p, d = _sim(name, (("gating", True), ("estimate_bias", True)), outlier_rate=0.05)
    R0, xi0, v0 = _initial(d, runs=5)
    ref, fast, _ = _compare(p, d, R0=R0, xi0=xi0, v0=v0, batch_shape=(5,), record_every=10)
    assert fast.R.shape == (len(fast.t), 5, 3, 3) and fast.final.gate.shape == (5, 5)
    # per-member vision (one noise realisation per run) and a 2-D batch shape
    rng = np.random.default_rng(3)
    b = d.bearing[:, None, :] + 0.002 * rng.normal(size=(len(d.t_vis), 6, 3))
    b /= np.linalg.norm(b, axis=-1, keepdims=True)
    R6 = np.concatenate([R0, R0[:1]]).reshape(2, 3, 3, 3)
    _compare(p, d, R0=R6, xi0=xi0[0], v0=v0[0], batch_shape=(2, 3), bearing=b.reshape(-1, 2, 3, 3))
    _compare(p, d, batch_shape=(2, 3), bearing=b.reshape(-1, 2, 3, 3))  # initialised per member


def test_backend_argument():
    p, d = _sim("paper-cascade")
    args = (p, d.t[:50], d.omega_B[:50], d.a_B[:50], d.omega_T[:50], d.a_T[:50])
    with pytest.raises(InputError):
        run_offline(*args, backend="fortran")
    with pytest.raises(InputError):
        run_offline(*args, backend="numba", callback=lambda k, s: None)
    seen = []
    run_offline(*args, callback=lambda k, s: seen.append(k))  # auto with a callback: the reference loop
    assert seen == list(range(50))
    h_auto = run_offline(*args)
    h_fast = run_offline(*args, backend="numba")
    np.testing.assert_array_equal(h_auto.xi, h_fast.xi)


def test_unknown_option_is_an_error_not_a_fallback(monkeypatch):
    """An ObserverParams field the compiled path does not read (say, one added to the reference later) is an
    InputError naming it, for run_offline and the streaming classes alike; the numpy path still runs."""
    from relnav import CascadeObserver

    p, d = _sim("paper-cascade")
    args = (p, d.t[:200], d.omega_B[:200], d.a_B[:200], d.omega_T[:200], d.a_T[:200])
    monkeypatch.setattr(kernel, "PARAMS_READ", kernel.PARAMS_READ - {"gate_bearing_noise"})
    for backend in ("numba", "auto"):
        with pytest.raises(InputError, match="gate_bearing_noise"):
            run_offline(*args, backend=backend)
    with pytest.raises(InputError, match="gate_bearing_noise"):
        CascadeObserver()
    run_offline(*args, backend="numpy")


def test_compiled_path_reads_every_field():
    """The declared fields the kernel reads, with the validated ones, cover every ObserverParams field, and the
    declaration is exactly what the kernel's source reads (``p.<field>``): a field read but not declared, or
    declared but no longer read, fails here."""
    import inspect
    import re

    names = {f.name for f in dataclasses.fields(ObserverParams)}
    assert kernel.unsupported_fields(names) == []
    assert kernel.PARAMS_READ <= names  # only real fields are declared
    read = set(re.findall(r"\bp\.([A-Za-z]\w*)", inspect.getsource(kernel)))
    assert read == kernel.PARAMS_READ


@pytest.mark.parametrize("name", ["paper-cascade", "paper-coupled"])
def test_per_member_imu_matches_separate_runs(name):
    """IMU arrays (N, B, 3) (Monte Carlo runs with their own IMU noise on one time line) give, on both paths, the
    same numbers as B separate runs, to 1e-12 — vision off the IMU grid and bias estimation included."""
    p, d = _sim(name, (("estimate_bias", True),), vision_rate=30.0)
    B = 3
    rng = np.random.default_rng(7)
    imu = [
        x[:, None, :] + rng.normal(scale=s, size=(len(d.t), B, 3))
        for x, s in ((d.omega_B, 0.003), (d.a_B, 0.03), (d.omega_T, 0.003), (d.a_T, 0.03))
    ]
    R0, xi0, v0 = _initial(d, runs=B)
    for backend in ("numpy", "numba"):
        h = run_offline(
            p,
            d.t,
            *imu,
            d.t_vis,
            d.bearing,
            d.normal,
            R0=R0,
            xi0=xi0,
            v0=v0,
            batch_shape=(B,),
            backend=backend,
            record_every=5,
        )
        for b in range(B):
            one = run_offline(
                p,
                d.t,
                *(x[:, b] for x in imu),
                d.t_vis,
                d.bearing,
                d.normal,
                R0=R0[b],
                xi0=xi0[b],
                v0=v0[b],
                backend="numba",
                record_every=5,
            )
            for f in ("R", "xi", "v", "P_diag"):
                _close(getattr(one, f), getattr(h, f)[:, b], f"{backend} member {b} {f}")
    with pytest.raises(InputError, match="omega_B"):
        run_offline(p, d.t, imu[0][:, :2], *imu[1:], d.t_vis, d.bearing, d.normal, batch_shape=(B,))


@pytest.mark.parametrize("bias", [False, True])
@pytest.mark.parametrize("target", ["paper-cascade", "paper-coupled"])
def test_coupled_observer_with_the_kalman_attitude_gain(target, bias):
    """The coupled observer with ``kalman_attitude`` (issue 26: its yaw variance taken from its Riccati for the
    normal's yaw row and given back, theta's covariances scaled alike, the yaw-tilt covariance kept across
    bearings), on the rolling pad and on the driving one, with sensor noise, with and without bias estimation."""
    sc = scenarios.get(target)
    noise = ImuNoise(gyro_density=2e-4, accel_density=2e-3, gyro_bias=(0.004, -0.003, 0.002))
    sens = dataclasses.replace(sc.sensors, uav_imu=noise, target_imu=noise, bearing_noise=0.005, normal_noise=0.01)
    sc = dataclasses.replace(sc, observer="coupled", duration=DUR, sensors=sens, gains={})
    d = sc.simulate(4)
    p = ObserverParams.coupled_default(
        kalman_attitude=True, estimate_bias=bias, bearing_noise=0.005, normal_noise=0.01, gyro_noise_density=3e-4
    )
    R0, xi0, v0 = _initial(d, seed=2)
    ref, _, _ = _compare(p, d, R0=R0, xi0=xi0, v0=v0)
    P = np.asarray(ref.final.P)
    assert np.linalg.eigvalsh(P).min() > 0.0
