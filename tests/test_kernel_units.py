"""Each compiled step function against its numpy twin, on random states and inputs, and every ObserverParams field
honoured by both paths alike.

Tolerance 1e-12 relative to the quantity's magnitude: the two paths evaluate the same formulas in a different
order (numpy's products go through BLAS, its solves through LAPACK), so they differ by rounding only; one step of
the observer is well conditioned for the states drawn here (P's condition number below ~1e3).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit

from relnav.errors import InputError
from relnav.lie import exp_so3
from relnav.observers import core, kernel
from relnav.observers.layout import pack_params, pack_states, unpack_states
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams
from relnav.sim import scenarios

TOL = 1e-12
HYP = settings(max_examples=60, deadline=None, derandomize=True)  # derandomized: the same draws every run


@njit
def _k_propagate(S, P, t1, i0, i1, W):
    kernel.propagate(S[0], P[0], t1, i0, i1, W[0])


@njit
def _k_normal(S, P, eta, dt, W):
    kernel.normal_update(S[0], P[0], eta, dt, W[0])


@njit
def _k_bearing(S, P, y, dt, W, bc):
    kernel.bearing_update(S[0], P[0], y, dt, W[0], bc)


@njit
def _k_fuse(S, P, has_b, y, has_n, eta, W, ext):
    kernel.fuse_vision(S[0], P[0], has_b, y, has_n, eta, W[0], ext)


NO_BC = np.full((3, 3), np.nan)
NO_EXT = np.full(kernel.N_EXT, np.nan)


def _params(coupled: bool, bias: bool, gating: bool, bnoise: float, reacq: int = 20) -> ObserverParams:
    base = ObserverParams.coupled_default if coupled else ObserverParams.cascade
    return base(estimate_bias=bias, gating=gating, bearing_noise=bnoise, gate_reacquire=reacq, p_BC=(0.1, -0.05, 0.08))


def _unit(rng: np.random.Generator) -> np.ndarray:
    u = rng.normal(size=3)
    return u / np.linalg.norm(u)


def _spd3(rng: np.random.Generator, scale: float) -> np.ndarray:
    """A random symmetric positive definite attitude-error covariance of about ``scale`` per axis."""
    A = rng.normal(size=(3, 3))
    return scale * (A @ A.T / 3.0 + 0.2 * np.eye(3))


def _state(
    p: ObserverParams, rng: np.random.Generator, R_init: bool = True, xi_init: bool = True
) -> core.ObserverState:
    n = p.n
    A = rng.normal(size=(n, n))
    P = A @ A.T / n + 0.05 * np.eye(n)  # SPD, condition number ~1e2
    s = core.initial_state(
        p, rng.uniform(0, 10), exp_so3(rng.normal(size=3)), rng.normal(scale=5, size=3), rng.normal(size=3)
    )
    t_b = s.t - rng.uniform(0.0, 0.3) if rng.uniform() < 0.8 else float("nan")
    t_n = s.t - rng.uniform(0.0, 0.3) if rng.uniform() < 0.8 else float("nan")
    # the relative force's means (core.range_bias_excitation) as a run leaves them: normalised means mB, mT of
    # ~1 m/s^2 and a mean square above both (a variance of 0-0.05 (m/s^2)^2: the range gate mostly closed),
    # stored times the weights w1, w2 they have had
    w1, w2 = rng.uniform(0.5, 1.0), rng.uniform(0.2, 1.0)
    mB, mT = rng.normal(scale=0.7, size=3), rng.normal(scale=0.7, size=3)
    s2 = max(mB @ mB, mT @ mT) + rng.uniform(0.0, 0.05)
    a_exc = np.concatenate([w1 * rng.normal(size=3), w2 * mB, w2 * mT, [w2 * s2, w1, w2]])
    return s.replace(
        a_exc=a_exc,
        P=P,
        normal_err=np.array(rng.uniform(0, 2)),
        b_gB=rng.normal(scale=0.01, size=3),
        b_gT=rng.normal(scale=0.01, size=3),
        b_aB=rng.normal(scale=0.05, size=3),
        b_aT=rng.normal(scale=0.05, size=3),
        P_att=_spd3(rng, rng.uniform(1e-4, 0.3)),
        gate=rng.integers(0, 25, size=5),
        ups=rng.normal(scale=0.3, size=(3, 6)),
        t_bearing=t_b,
        t_normal=t_n,
        t0=s.t - 1.0,
        R_init=R_init,
        xi_init=xi_init,
    )


def _imu(rng: np.random.Generator) -> core.ImuSample:
    return core.ImuSample(
        rng.normal(scale=1.0, size=3),
        rng.normal(scale=3.0, size=3) - [0, 0, 9.81],
        rng.normal(scale=1.0, size=3),
        rng.normal(scale=3.0, size=3) - [0, 0, 9.81],
    )


def _as_array(s: core.ImuSample) -> np.ndarray:
    return np.array([s.omega_B, s.a_B, s.omega_T, s.a_T])


def _assert_same(ref: core.ObserverState, rec: np.ndarray, n: int) -> None:
    got = unpack_states(rec, n, ())
    for f in dataclasses.fields(ref):
        a, b = np.asarray(getattr(ref, f.name), float), np.asarray(getattr(got, f.name), float)
        if f.name == "gate" or f.type in ("bool",):
            np.testing.assert_array_equal(a, b, err_msg=f.name)
            continue
        assert np.array_equal(np.isnan(a), np.isnan(b)), f.name
        fin = np.isfinite(a)
        scale = max(1.0, float(np.abs(a[fin]).max()) if fin.any() else 1.0)
        err = float(np.abs(a[fin] - b[fin]).max()) if fin.any() else 0.0
        assert err <= TOL * scale, f"{f.name}: {err:.3g} (scale {scale:.3g})"


flags = dict(
    seed=st.integers(0, 2**32 - 1),
    coupled=st.booleans(),
    bias=st.booleans(),
    gating=st.booleans(),
    bnoise=st.sampled_from([0.0, 0.004]),
)


@HYP
@given(**flags, held=st.booleans())
def test_propagate_matches_numpy(seed, coupled, bias, gating, bnoise, held):
    rng = np.random.default_rng(seed)
    p = _params(coupled, bias, gating, bnoise)
    if held:  # the streaming classes' target-link-loss variant: inflated noise, no gamma rule
        p = dataclasses.replace(p, gamma_rule=False, s_v=p.s_v + 4.0, s_xi=p.s_xi + 0.01, s_theta=p.s_theta + 0.25)
    s = _state(p, rng)
    i0, i1 = _imu(rng), _imu(rng)
    t1 = s.t + rng.uniform(1e-4, 0.05)
    ref = core.propagate(s, p, t1, i0, i1)
    S = pack_states(s, p.n)
    _k_propagate(S, pack_params(p), t1, _as_array(i0), _as_array(i1), kernel.new_work())
    _assert_same(ref, S, p.n)


@HYP
@given(**flags, outlier=st.booleans(), at_reacquire=st.booleans())
def test_normal_update_matches_numpy(seed, coupled, bias, gating, bnoise, outlier, at_reacquire):
    rng = np.random.default_rng(seed)
    p = _params(coupled, bias, gating, bnoise)
    s = _state(p, rng)
    if at_reacquire:  # the next rejection forces the sample in (gate re-acquisition)
        g = s.gate.copy()
        g[4] = p.gate_reacquire - 1
        s = s.replace(gate=g)
    eta = s.R.T @ core.E3  # consistent with the estimate ...
    eta = exp_so3(rng.normal(scale=1.5 if outlier else 0.05, size=3)) @ eta  # ... or far off it
    if outlier and rng.uniform() < 0.5:
        eta = -eta  # a flipped normal
    dt = rng.uniform(0.0, 0.2)
    ref = core.normal_update(s, p, eta, dt)
    S = pack_states(s, p.n)
    _k_normal(S, pack_params(p), eta, dt, kernel.new_work())
    _assert_same(ref, S, p.n)


@HYP
@given(**flags, outlier=st.booleans(), at_reacquire=st.booleans(), dt=st.sampled_from([0.0, 1e-10, 0.01, 0.2]))
def test_bearing_update_matches_numpy(seed, coupled, bias, gating, bnoise, outlier, at_reacquire, dt):
    rng = np.random.default_rng(seed)
    p = _params(coupled, bias, gating, bnoise)
    s = _state(p, rng)
    if at_reacquire:
        g = s.gate.copy()
        g[3] = p.gate_reacquire - 1
        s = s.replace(gate=g)
    cam = s.xi + np.asarray(p.p_BC)
    y = exp_so3(rng.normal(scale=1.0 if outlier else 0.02, size=3)) @ (cam / np.linalg.norm(cam))
    ref = core.bearing_update(s, p, y, dt)
    S = pack_states(s, p.n)
    _k_bearing(S, pack_params(p), y, dt, kernel.new_work(), NO_BC)
    _assert_same(ref, S, p.n)


@HYP
@given(
    **flags,
    R_init=st.booleans(),
    xi_init=st.booleans(),
    antipodal=st.booleans(),
    has_b=st.booleans(),
    has_n=st.booleans(),
)
def test_fuse_vision_and_initialisation_match_numpy(
    seed, coupled, bias, gating, bnoise, R_init, xi_init, antipodal, has_b, has_n
):
    rng = np.random.default_rng(seed)
    p = _params(coupled, bias, gating, bnoise)
    s = _state(p, rng, R_init=R_init, xi_init=xi_init)
    eta = _unit(rng)
    if antipodal:  # the normal exactly opposite e3 (any axis orthogonal to it), or nearly so
        eta = np.array([0.0, 0.0, -1.0]) if rng.uniform() < 0.5 else np.array([1e-13, -2e-13, -1.0])
        eta /= np.linalg.norm(eta)
    y = _unit(rng)
    ref = core.fuse_vision(s, p, y if has_b else None, eta if has_n else None)
    S = pack_states(s, p.n)
    _k_fuse(S, pack_params(p), has_b, y, has_n, eta, kernel.new_work(), NO_EXT)
    _assert_same(ref, S, p.n)


@HYP
@given(
    **flags,
    has_b=st.booleans(),
    has_n=st.booleans(),
    with_range=st.booleans(),
    with_bc=st.booleans(),
    with_nc=st.booleans(),
    with_sigma=st.booleans(),
)
def test_fuse_vision_with_frame_covariances_and_range_matches_numpy(
    seed, coupled, bias, gating, bnoise, has_b, has_n, with_range, with_bc, with_nc, with_sigma
):
    """The per-frame extras (bearing/normal covariances, a measured range) through both twins."""
    rng = np.random.default_rng(seed)
    p = _params(coupled, bias, gating, bnoise)
    s = _state(p, rng)
    cam = s.xi + np.asarray(p.p_BC)
    y = exp_so3(rng.normal(scale=0.05, size=3)) @ (cam / np.linalg.norm(cam))
    eta = exp_so3(rng.normal(scale=0.05, size=3)) @ (s.R.T @ core.E3)

    def tangent_cov(d, sig):
        B = core.tangent_basis(d)
        A = rng.normal(size=(2, 2)) * sig
        return B.T @ (A @ A.T + (sig * 0.1) ** 2 * np.eye(2)) @ B

    kw = {}
    if with_bc and has_b:
        kw["bearing_cov"] = tangent_cov(y, 0.004)
    if with_nc and has_n:
        kw["normal_cov"] = tangent_cov(eta, rng.uniform(0.002, 0.05))
    if with_range:
        kw["range"] = float(np.linalg.norm(cam) * rng.uniform(0.8, 1.2))
        if with_sigma:
            kw["range_sigma"] = float(rng.uniform(0.01, 0.5))
    ref = core.fuse_vision(s, p, y if has_b else None, eta if has_n else None, **kw)
    ext = kernel.pack_extras(kw.get("range"), kw.get("range_sigma"), kw.get("normal_cov"), kw.get("bearing_cov"))
    S = pack_states(s, p.n)
    _k_fuse(S, pack_params(p), has_b, y, has_n, eta, kernel.new_work(), ext)
    _assert_same(ref, S, p.n)


def test_range_fusion_recovers_the_range_where_bearings_cannot():
    """Hovering above the pad centre (constant bearing, as in the last metres of a vertical descent): the range is
    unobservable from bearings (PE pv fails) and only a measured range corrects a wrong initial range."""
    from relnav import CascadeObserver

    g = [0.0, 0.0, -9.81]
    runs = {}
    for fuse in (False, True):
        o = CascadeObserver(xi0=[0.0, 0.0, 8.0])  # truth: 5 m
        for k in range(1201):
            t = 0.005 * k
            o.add_imu(t, [0, 0, 0], g, [0, 0, 0], g)
            if k % 7 == 0:
                extra = dict(range=5.0, range_sigma=0.05) if fuse else {}
                o.add_vision(t, bearing=[0, 0, 1.0], normal=[0, 0, 1.0], **extra)
        runs[fuse] = abs(o.xi[2] - 5.0)
    assert runs[False] > 1.0 and runs[True] < 0.05


# ---------------------------------------------------------------------------- every field is honoured


@functools.lru_cache(maxsize=None)
def _data():
    sc = scenarios.get("paper-coupled")
    sens = dataclasses.replace(
        sc.sensors,
        vision_rate=30.0,
        bearing_noise=0.003,
        normal_noise=0.01,
        outlier_rate=0.1,
        flip_rate=0.05,
        dropouts=((0.6, 0.95),),
        p_BC=(0.1, -0.05, 0.08),
    )
    sc = dataclasses.replace(sc, duration=1.5, sensors=sens)
    return sc.simulate(4)


#: the perturbed value of each field (the defaults are the bases below)
PERTURB = {
    "coupled": False,
    "k_R": 1.7,
    "D": 80.0,
    "p0_xi": 3.0,
    "p0_v": 1.1,
    "p0_theta": 0.3,
    "s_xi": 0.05,
    "s_v": 0.08,
    "s_theta": 0.02,
    "gamma_rule": False,
    "gamma_floor": 0.3,
    "init_range": 9.0,
    "max_vision_dt": 0.05,
    "max_imu_gap": 1e-4,
    "p_BC": (0.0, 0.0, 0.3),
    "estimate_bias": False,
    "p0_bg": 1e-3,
    "s_bg": 1e-4,
    "ups_leak": 2.0,
    "p0_ba": 0.3,
    "s_ba": 0.01,
    "bearing_noise": 0.01,
    "linearize_deg": 0.5,
    "bearing_bias_compensation": False,
    "ups_transport_shrink": False,
    "bias_excitation_gate": False,
    "bias_excitation_tau": 0.05,
    "range_excitation_tau": 2.0,
    "s_theta_adapt": 3e-3,
    "nis_tau": 0.3,
    "gating": False,
    "gate_chi2": 3.0,
    "gate_reacquire": 2,
    "gate_bearing_noise": 0.001,
    "gate_tilt_sigma_deg": 60.0,
    "normal_noise": 0.002,
    "gyro_noise_density": 0.2,
    "range_sigma": 0.5,
    "range_gate_chi2": 0.5,
    "kalman_attitude": True,
    "attitude_noise_tau": 0.3,
    "yaw_rate_bias_state": False,
}


def _bases() -> list[ObserverParams]:
    common = dict(estimate_bias=True, gating=True, p_BC=(0.1, -0.05, 0.08), gate_reacquire=5)
    return [
        ObserverParams.coupled_default(bearing_noise=0.003, **common),  # declared bearing noise
        ObserverParams.coupled_default(bearing_noise=0.0, **common),  # the paper's D
        # tuned_gains("cascade"): declared noise with the compensated pseudo-linear output everywhere
        ObserverParams.cascade(bearing_noise=0.003, linearize_deg=0.0, D=100.0, **common),
        # the same with the normal's gain from P_att (tuned_gains("cascade") now)
        ObserverParams.cascade(
            bearing_noise=0.003, linearize_deg=0.0, D=100.0, kalman_attitude=True, attitude_noise_tau=0.1, **common
        ),
        # tuned_gains("coupled") without bias estimation: the NIS-adaptive yaw noise (core.yaw_noise) acts
        ObserverParams.coupled_default(
            bearing_noise=0.003, s_theta=1e-6, s_theta_adapt=2e-3, **{**common, "estimate_bias": False}
        ),
    ]


def _outputs(p: ObserverParams, backend: str) -> list[np.ndarray]:
    d = _data()
    k = np.minimum(np.searchsorted(d.t, d.t_vis), len(d.t) - 1)
    rng = np.linalg.norm(d.xi[k] + np.asarray(d.p_BC), axis=1) * (1.0 + 0.02 * np.sin(7.0 * d.t_vis))
    rng[1::2] = np.nan  # a measured range on every other frame, with the default range_sigma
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
        backend=backend,
        record_health=True,
        range=rng,
    )
    out = [h.R, h.xi, h.v, h.P_diag] + [h.health[k] for k in sorted(h.health)]
    return out + [np.asarray(getattr(h.final, f.name), float) for f in dataclasses.fields(h.final)]


def _differs(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    if len(a) != len(b):
        return True
    return any(x.shape != y.shape or not np.allclose(x, y, rtol=0, atol=1e-9, equal_nan=True) for x, y in zip(a, b))


def test_perturbation_table_covers_every_field():
    assert set(PERTURB) == {f.name for f in dataclasses.fields(ObserverParams)}


@pytest.mark.parametrize("name", sorted(PERTURB))
def test_every_field_is_honoured_by_both_paths(name):
    """Changing the field changes the result (on at least one base configuration) and both paths agree."""
    changed = False
    for base in _bases():
        if name == "attitude_noise_tau" and base.coupled:  # cascade only (an InputError)
            with pytest.raises(InputError, match=name):
                dataclasses.replace(base, **{name: PERTURB[name]})
            continue
        p = dataclasses.replace(base, **{name: PERTURB[name]})
        if name == "max_imu_gap":  # a validation rule: the same InputError on both paths
            for backend in ("numpy", "numba"):
                with pytest.raises(InputError, match="max_imu_gap"):
                    _outputs(p, backend)
            return
        ref, fast = _outputs(p, "numpy"), _outputs(p, "numba")
        assert len(ref) == len(fast)
        for a, b in zip(ref, fast):
            assert a.shape == b.shape
            fin = np.isfinite(a)
            np.testing.assert_array_equal(fin, np.isfinite(b))
            scale = max(1.0, float(np.abs(a[fin]).max()) if fin.any() else 1.0)
            assert np.abs(a[fin] - b[fin]).max(initial=0.0) <= 1e-10 * scale  # whole 1.5 s runs: rounding grows
        changed |= _differs(fast, _outputs(base, "numba"))
    assert changed, f"{name} has no effect on either base configuration"
