"""Reliability: one regression test per item of the observers' input contract, and a property-based fuzz
suite over the streaming classes and run_offline.

Fuzz invariants: only ``relnav.InputError`` escapes; after an error the state is bit-identical; the state is always
finite, ``R`` orthonormal to 1e-9 with det +1, ``P`` symmetric positive definite.  ``RELNAV_FUZZ_EXAMPLES`` sets the
number of hypothesis examples (default 40, about 20 s here; e.g. 2000 for a long profile).
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from relnav import CascadeObserver, CoupledObserver, FusionStatus, InputError, ObserverParams, run_offline
from relnav.lie import exp_so3
from relnav.sim.sensors import SensorConfig, simulate
from relnav.sim.trajectory import BodyMotion, Signal

G = [0.0, 0.0, -9.81]
FUZZ = settings(
    max_examples=int(os.environ.get("RELNAV_FUZZ_EXAMPLES", "40")),
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def _state_bits(obs):
    s = obs.state
    return {f.name: np.array(getattr(s, f.name), copy=True) for f in dataclasses.fields(s)}


def _assert_bits(a, b):
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def _assert_sound(obs):
    R, xi, v, P = obs.R, obs.xi, obs.v, obs.P
    assert np.all(np.isfinite(R)) and np.all(np.isfinite(xi)) and np.all(np.isfinite(v)) and np.all(np.isfinite(P))
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-9 and np.linalg.det(R) > 0
    np.testing.assert_array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0


# ------------------------------------------------------------------------------- item 1: near-zero steps


@pytest.mark.parametrize("cls", [CascadeObserver, CoupledObserver])
def test_denormal_time_step_keeps_the_state_finite(cls):
    o = cls()
    o.add_imu(0.0, [0, 0, 0.5], G, [0.1, 0, 0], G)
    o.add_imu(5e-324, [0, 0, 0.5], G, [0.1, 0, 0], G)
    assert o.add_vision(5e-324, bearing=[0, 0, 1.0]) == FusionStatus.FUSED
    _assert_sound(o)
    for k in range(1, 50):  # the observer stays alive
        o.add_imu(0.005 * k, [0, 0, 0.5], G, [0.1, 0, 0], G)
        o.add_vision(0.005 * k, bearing=[0, 0.1, 0.995], normal=[0, 0, 1.0])
    _assert_sound(o)
    _ = o.status


def test_run_offline_with_denormal_steps_is_finite():
    t = np.array([0.0, 5e-324, 1e-300, 0.005, 0.01])
    one = np.ones((5, 1))
    h = run_offline(
        ObserverParams.coupled_default(),
        t,
        one * [0, 0, 0.5],
        one * G,
        one * [0.1, 0, 0],
        one * G,
        t[1:4],
        np.tile([0, 0, 1.0], (3, 1)),
        np.tile([0, 0, 1.0], (3, 1)),
    )
    assert np.all(np.isfinite(h.xi)) and np.all(np.isfinite(h.P_diag)) and np.all(np.isfinite(h.R))


# ----------------------------------------------------------------------------- item 2 and 10: types

BAD_NUMBERS = [10**400, -(10**400), "0.5", b"1", 1 + 2j, None, True, float("nan"), [1.0]]


@pytest.mark.parametrize("bad", BAD_NUMBERS, ids=[repr(b)[:12] for b in BAD_NUMBERS])
def test_bad_numbers_at_every_entry_point_are_input_errors(bad):
    o = CoupledObserver()
    for k in range(3):
        o.add_imu(0.01 * k, [0, 0, 0.5], G, [0.1, 0, 0], G)
    o.add_vision(0.02, bearing=[0, 0, 1.0], normal=[0, 0, 1.0])
    bits = _state_bits(o)
    calls = [
        lambda: o.add_imu(bad, [0, 0, 0.5], G, [0.1, 0, 0], G),
        lambda: o.add_imu(0.03, [bad, 0, 0.5], G, [0.1, 0, 0], G),
        lambda: o.add_imu_uav(0.03, [0, 0, 0.5], [0, bad, -9.81]),
        lambda: o.add_imu_target(0.03, [0, 0, bad], G),
        lambda: o.add_vision(bad, bearing=[0, 0, 1.0]),
        lambda: o.add_vision(0.02, bearing=[0, bad, 1.0]),
        lambda: o.estimate_at(bad),
    ]
    for call in calls:
        with pytest.raises(InputError):
            call()
        _assert_bits(bits, _state_bits(o))
    for kw in ({"k_R": bad}, {"p_BC": bad}, {"max_delay": bad}, {"xi0": [0, 0, bad]}):
        with pytest.raises(InputError):
            CascadeObserver(**kw)


def test_numpy_scalars_are_numbers_and_strings_are_not():
    o = CascadeObserver(k_R=np.int64(3), D=np.float32(40.0))
    assert o.params.k_R == 3.0 and type(o.params.k_R) is float
    with pytest.raises(InputError):
        o.add_imu("0.0", ["0", "0", "0.5"], G, [0.1, 0, 0], G)
    with pytest.raises(InputError):
        o.add_imu(0.0, np.array([0, 0, 0.5j]), G, [0.1, 0, 0], G)
    with pytest.raises(InputError):  # complex arrays do not lose their imaginary part silently
        run_offline(
            ObserverParams.cascade(),
            np.array([0.0, 0.01]),
            np.zeros((2, 3)) + 0j,
            np.tile(G, (2, 1)),
            np.zeros((2, 3)),
            np.tile(G, (2, 1)),
        )


# ------------------------------------------------------------------------------- item 3: prediction bounds


def _circling_data(T: float, seed: int):
    """The UAV circling above a rolling pad, 200 Hz IMU, 30 Hz vision."""
    return simulate(
        BodyMotion(p0=(0, 0, -5), circle_radius=4, circle_rate=0.5, yaw_follows_velocity=True),
        BodyMotion(roll=Signal(amp=(0.3,), freq=(0.5,), phase=(0.0,))),
        T,
        SensorConfig(imu_rate=200.0, vision_rate=30.0),
        seed=seed,
    )


def _flying(cls=CascadeObserver, T=2.0, **kw):
    d = _circling_data(T, seed=1)
    o = cls(R0=d.R[0], xi0=d.xi[0], v0=d.v[0], **kw)
    vis = {float(t): j for j, t in enumerate(d.t_vis)}
    for k in range(len(d.t)):
        o.add_imu(d.t[k], d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
    for t, j in vis.items():
        if t >= o.t - o.max_delay:
            o.add_vision(t, d.bearing[j], d.normal[j])
    return o, d


def test_prediction_is_bounded_and_spd_within_the_bound():
    o, _ = _flying()
    h = o.t
    for dt in (1e8, 1e9, o.max_predict + 1e-6):
        with pytest.raises(InputError, match="max_predict"):
            o.estimate_at(h + dt)
    for dt in (0.0, 0.3, o.max_predict):
        e = o.estimate_at(h + dt)
        np.testing.assert_array_equal(e.P, e.P.T)
        assert np.linalg.eigvalsh(e.P).min() > 0
    o2, _ = _flying(max_predict=5.0)
    assert np.linalg.eigvalsh(o2.estimate_at(o2.t + 5.0).P).min() > 0
    with pytest.raises(InputError, match="max_imu_gap"):
        CascadeObserver(max_imu_gap=1e300)


# ----------------------------------------------------------------------- items 4, 5: run_offline inputs


@pytest.mark.parametrize(
    "R0",
    [2 * np.eye(3), np.diag([1.0, 1.0, -1.0]), np.full((3, 3), np.nan), np.eye(2)],
    ids=["2I", "det-1", "nan", "2x2"],
)
def test_run_offline_validates_R0(R0):
    t = np.arange(3) * 0.01
    with pytest.raises(InputError, match="R0"):
        run_offline(
            ObserverParams.cascade(),
            t,
            np.zeros((3, 3)),
            np.tile(G, (3, 1)),
            np.zeros((3, 3)),
            np.tile(G, (3, 1)),
            R0=R0,
        )
    with pytest.raises(InputError, match="xi0"):
        run_offline(
            ObserverParams.cascade(),
            t,
            np.zeros((3, 3)),
            np.tile(G, (3, 1)),
            np.zeros((3, 3)),
            np.tile(G, (3, 1)),
            xi0=[np.nan, 0, 0],
        )


def test_run_offline_imu_only_log_with_empty_vision_arrays():
    t = np.arange(50) * 0.01
    args = (
        ObserverParams.coupled_default(),
        t,
        np.tile([0, 0, 0.5], (50, 1)),
        np.tile(G, (50, 1)),
        np.zeros((50, 3)),
        np.tile(G, (50, 1)),
    )
    a = run_offline(*args, np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), record_health=True)
    b = run_offline(*args)
    np.testing.assert_array_equal(a.R, b.R)
    assert np.all(a.health["fused_bearing"] == 0) and np.all(np.isnan(a.health["nis_bearing"]))


# ------------------------------------------------------------------ item 6: vision between IMU samples


def test_vision_between_imu_samples_waits_and_equals_offline():
    d = simulate(
        BodyMotion(p0=(0, 0, -5), circle_radius=4, circle_rate=0.5, yaw_follows_velocity=True),
        BodyMotion(roll=Signal(amp=(0.5,), freq=(0.5,), phase=(0.0,))),
        3.0,
        SensorConfig(imu_rate=200.0, vision_rate=30.0),
        seed=2,
    )
    assert not np.all(np.isin(d.t_vis, d.t))  # 30 Hz frames between the 200 Hz samples
    o = CoupledObserver(max_delay=0.0)  # no latency allowed at all: a frame is fused only by waiting
    j = 0
    statuses = []
    for k in range(len(d.t)):  # each frame arrives at its capture time, before the next IMU sample
        while j < len(d.t_vis) and d.t_vis[j] < d.t[k]:
            statuses.append(o.add_vision(d.t_vis[j], d.bearing[j], d.normal[j]))
            j += 1
        o.add_imu(d.t[k], d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
        while j < len(d.t_vis) and d.t_vis[j] == d.t[k]:
            statuses.append(o.add_vision(d.t_vis[j], d.bearing[j], d.normal[j]))
            j += 1
    assert not any(s.rejected for s in statuses)
    assert o.status.n_fused_bearing == int(np.sum(d.t_vis <= d.t[-1]))  # none lost
    assert o.status.n_vision_waited > 0.5 * len(d.t_vis)
    h = run_offline(
        ObserverParams.coupled_default(), d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal
    )
    assert np.abs(o.xi - h.xi[-1]).max() < 1e-9 and np.abs(o.R - h.R[-1]).max() < 1e-9


# ----------------------------------------------------------------------- item 7: a lost UAV IMU stream


def test_lost_uav_stream_bounded_buffers_and_recovery():
    o, d = _flying(T=2.0)
    t_end = o.status.t_latest_uav
    for k in range(1, 12001):  # 60 s of target samples only (200 Hz)
        t = t_end + 0.005 * k
        o.add_imu_target(t, [0.0, 0.0, 0.0], G)
        if k % 7 == 0:
            o.add_vision(t, bearing=[0, 0, 1.0])
    st = o.status
    assert st.buffer_imu_target <= o.max_delay * 200 + 3 and st.buffer_vision <= 2 * o.max_delay * 30 + 3
    # the UAV returns: a defined restart instead of "gap exceeds max_imu_gap" forever
    t1 = t_end + 60.0 + 0.005
    assert o.add_imu_uav(t1, [0, 0, 0.1], G) == FusionStatus.ACCEPTED
    o.add_imu_target(t1 + 0.001, [0, 0, 0], G)
    o.add_imu_uav(t1 + 0.005, [0, 0, 0.1], G)
    st = o.status
    assert st.recoveries == 1 and st.t_last_recovery == t1 and st.t_horizon > t1 - 1e-9
    assert not st.valid  # re-opened P, no bearing since the restart
    _assert_sound(o)


def test_synchronous_add_imu_resumes_after_a_target_link_loss():
    o, d = _flying(T=2.0)
    t0 = o.status.t_latest_uav
    for k in range(1, 200):  # 1 s of UAV samples only: the target link is lost, the target IMU held
        o.add_imu_uav(t0 + 0.005 * k, d.omega_B[-1], d.a_B[-1])
    assert o.status.target_imu_held
    t1 = t0 + 1.0
    assert o.add_imu(t1, d.omega_B[-1], d.a_B[-1], d.omega_T[-1], d.a_T[-1]) == FusionStatus.ACCEPTED
    assert not o.status.target_imu_held
    o.add_imu(t1 + 0.005, d.omega_B[-1], d.a_B[-1], d.omega_T[-1], d.a_T[-1])
    assert o.status.t_horizon == pytest.approx(t1 + 0.005)


# ------------------------------------------------------------- item 12: valid reflects the uncertainty


def test_hovering_above_the_pad_is_not_valid():
    """Range is never observed (constant bearing along the line of sight): the estimate drifts and valid is False
    while P says so; observability reports the range as unobservable."""
    o = CascadeObserver(excitation_window=2.0)
    for k in range(6001):  # 30 s, UAV hovering 10 m above a static level pad
        t = 0.005 * k
        o.add_imu(t, [0, 0, 0], G, [0, 0, 0], G)
        if k % 7 == 0:
            o.add_vision(t, bearing=[0, 0, 1.0], normal=[0, 0, 1.0])
    st = o.status
    assert not st.valid and st.sigma_position > o.valid_position_sigma
    assert st.observable.tilt and st.observable.range is False


def test_a_180_degree_attitude_error_is_not_valid():
    """R_hat eta = -e3 is an unstable fixed point of the attitude filter (Lemma 1 excludes it): p_tilt alone
    would shrink, the normal's NIS flags it."""
    o = CascadeObserver(R0=exp_so3([math.pi, 0.0, 0.0]), xi0=[0, 0, 10.0])
    for k in range(2001):
        t = 0.005 * k
        o.add_imu(t, [0, 0, 0], G, [0, 0, 0], G)
        if k % 7 == 0:
            o.add_vision(t, bearing=[0, 0, 1.0], normal=[0, 0, 1.0])
    assert not o.status.valid


@pytest.mark.parametrize("cls", [CascadeObserver, CoupledObserver])
def test_the_cheap_valid_agrees_with_the_status(cls):
    """``valid`` and ``t_latest_uav`` (what ``relnav live`` asks at every output without building the status) are
    ``status.valid`` and ``status.t_latest_uav`` at every sample: before anything is fused, while converging from
    a 10 m / 30 deg error, converged, while only one stream arrives, and across a recovery's restart state."""
    d = _circling_data(12.0, seed=2)
    o = cls(R0=exp_so3([0.5, 0.0, 0.0]) @ d.R[0], xi0=d.xi[0] + [6.0, -6.0, 5.0], v0=d.v[0])
    assert not o.valid and math.isnan(o.t_latest_uav)
    seen, iv = set(), 0
    for k in range(len(d.t)):
        o.add_imu(d.t[k], d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
        while iv < len(d.t_vis) and d.t_vis[iv] <= d.t[k]:
            o.add_vision(d.t_vis[iv], d.bearing[iv], d.normal[iv])
            iv += 1
        st = o.status
        assert o.valid == st.valid and o.t_latest_uav == st.t_latest_uav
        seen.add(st.valid)
    assert seen == {False, True}  # both branches were exercised
    t1 = d.t[-1] + 1.0  # the UAV stream alone after a gap beyond max_imu_gap: a recovery's restart state
    o.add_imu_uav(t1, d.omega_B[-1], d.a_B[-1])
    st = o.status
    assert st.restart_pending and o.valid == st.valid is False and o.t_latest_uav == st.t_latest_uav


def test_status_is_cheap_with_an_excitation_window():
    """status reads cached margins (refreshed every excitation_refresh s of data), so repeated calls do not
    recompute them: the same object is returned until the next refresh."""
    o, _ = _flying(excitation_window=1.0)
    a, b = o.status.excitation, o.status.excitation
    assert a is b and a is not None


# ------------------------------------------------------------------------------------------- fuzz suite

_num = st.one_of(
    st.floats(-50, 50),
    st.floats(allow_nan=True, allow_infinity=True),
    st.just(10**400),
    st.just("1.0"),
    st.integers(-3, 3),
)
_vec = st.one_of(
    st.lists(st.floats(-20, 20), min_size=3, max_size=3),
    st.lists(_num, min_size=0, max_size=4),
    st.just("abc"),
    st.none(),
)
_op = st.tuples(
    st.sampled_from(["imu", "uav", "tgt", "vis", "pred", "status"]), st.floats(-0.02, 0.05), _vec, _vec, st.booleans()
)


@FUZZ
@given(ops=st.lists(_op, min_size=5, max_size=60), coupled=st.booleans(), gating=st.booleans())
def test_fuzz_streaming(ops, coupled, gating):
    o = (CoupledObserver if coupled else CascadeObserver)(gating=gating, max_imu_gap=0.05)
    t = 0.0
    o.add_imu(t, [0, 0, 0.3], G, [0.1, 0, 0], G)
    for kind, dt, v1, v2, good in ops:
        t_new = t + dt
        bits = _state_bits(o) if o.status.buffer_snapshots else None
        w = v1 if not good else [0.0, 0.1, 0.3]
        try:
            if kind == "imu":
                o.add_imu(t_new, w, G if good else v2, [0.1, 0, 0], G)
            elif kind == "uav":
                o.add_imu_uav(t_new, w, G)
            elif kind == "tgt":
                o.add_imu_target(t_new, [0.1, 0, 0], G if good else v2)
            elif kind == "vis":
                y = [0.1, 0.2, 0.97] if good else v1
                o.add_vision(t_new, bearing=y, normal=v2 if not good else [0, 0.05, 0.998])
            elif kind == "pred":
                o.estimate_at(t_new if not good else o.t + 0.01)
            else:
                _ = o.status
            t = max(t, t_new) if kind in ("imu", "uav", "tgt") else t
        except InputError:
            if bits is not None:
                _assert_bits(bits, _state_bits(o))
        if o.status.buffer_snapshots:
            _assert_sound(o)


@FUZZ
@given(
    n=st.integers(1, 40),
    dts=st.lists(st.floats(1e-300, 0.02), min_size=40, max_size=40),
    vis_every=st.integers(1, 7),
    noise=st.floats(0, 2),
    seed=st.integers(0, 2**31),
    coupled=st.booleans(),
)
def test_fuzz_run_offline(n, dts, vis_every, noise, seed, coupled):
    rng = np.random.default_rng(seed)
    t = np.concatenate([[0.0], np.cumsum(dts[: n - 1])]) if n > 1 else np.zeros(1)
    imu = [rng.normal(scale=s, size=(n, 3)) + off for s, off in ((1, 0), (3, G), (1, 0), (3, G))]
    tv = t[::vis_every]
    y = rng.normal(size=(len(tv), 3))
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    eta = y + noise * rng.normal(size=y.shape)
    eta /= np.linalg.norm(eta, axis=1, keepdims=True)
    p = (ObserverParams.coupled_default if coupled else ObserverParams.cascade)(gating=bool(seed % 2))
    try:
        h = run_offline(p, t, *imu, tv, y, eta)
    except InputError:
        return
    assert np.all(np.isfinite(h.R)) and np.all(np.isfinite(h.xi)) and np.all(np.isfinite(h.P_diag))
    R = h.final.R
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-9
    assert np.linalg.eigvalsh(h.final.P).min() > 0
