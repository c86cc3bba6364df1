"""The observers under hostile use: estimates readable after a gap recovery, the start-from-rest buffer under
replays, hostile numeric types, bounded buffers, ``P`` positive definite, and run_offline's up-front checks.

A hypothesis fuzz suite at the end drives both streaming classes (with and without ``estimate_bias``) with hostile
values and checks after *every* call that the estimate, once it existed, is readable, finite, with ``P`` symmetric
positive definite, and that every buffer is within its bound.  ``RELNAV_FUZZ_EXAMPLES`` sets the number of
examples (default 40; e.g. 2000 for the long profile).
"""

from __future__ import annotations

import dataclasses
import os
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from relnav import CascadeObserver, CoupledObserver, FusionStatus, InputError, ObserverParams, run_offline
from relnav.observers import core, kernel, offline, rest
from relnav.observers.layout import STATE_DTYPE, pack_states

G = [0.0, 0.0, -9.81]
Z = [0.0, 0.0, 0.0]
FUZZ = settings(
    max_examples=int(os.environ.get("RELNAV_FUZZ_EXAMPLES", "40")),
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
OBSERVERS = [CascadeObserver, CoupledObserver]


def _bits(obs):
    s = obs.state
    return {f.name: np.array(getattr(s, f.name), copy=True) for f in dataclasses.fields(s)}


def _pd(P):
    """Symmetric and positive definite: Cholesky succeeds and the eigenvalues of ``D^-1/2 P D^-1/2`` are positive
    (scaled by the diagonal: ``P`` mixes metres, m/s, rad and biases, and eigvalsh's absolute error, ~1e-16 of the
    largest entry, can report -1e-19 for a definite matrix whose entries lie 13 orders apart)."""
    np.testing.assert_array_equal(P, P.T)
    np.linalg.cholesky(P)
    d = np.sqrt(np.diag(P))
    assert np.linalg.eigvalsh(P / np.outer(d, d)).min() > 0


def _read_all(o):
    """Every estimate read; all must work once an estimate existed."""
    R, xi, v, P, t = o.R, o.xi, o.v, o.P, o.t
    _ = o.state, o.biases
    st_ = o.status
    e = o.estimate_at(t)
    for a in (R, xi, v, P, e.R, e.xi, e.v, e.P):
        assert np.all(np.isfinite(a))
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-9
    _pd(P)
    _pd(e.P)
    return st_


# ------------------------------------------------------------------------ a gap recovery keeps the estimate


@pytest.mark.parametrize("cls", OBSERVERS)
def test_estimate_readable_after_a_gap_recovery(cls):
    o = cls()
    o.add_imu(0.0, [0, 0, 0.3], G, [0, 0, -0.2], G)
    P_before = o.P
    R_before = o.R
    o.add_imu_uav(1.0, Z, Z)  # a UAV gap of 1 s > max_imu_gap: the fused state waits for the target to pass 1.0
    st_ = _read_all(o)
    assert st_.recoveries == 1 and st_.restart_pending and not st_.valid and st_.t_last_recovery == 1.0
    assert o.t == 1.0 and st_.t_horizon == 1.0
    np.testing.assert_array_equal(o.R, R_before)
    np.testing.assert_allclose(o.P, P_before + o.params.P0, rtol=0, atol=1e-15)  # P re-opened
    assert o.estimate_at(1.0).t == 1.0
    o.add_imu_target(1.02, [0, 0, -0.2], G)  # the target resumes (itself after a gap): the state restarts
    o.add_imu_uav(1.03, Z, G)
    st_ = _read_all(o)
    assert not st_.restart_pending and st_.t_horizon >= 1.0 and st_.recoveries == 1


def test_restart_with_the_target_lost_does_not_buffer_the_uav_without_bound():
    o = CascadeObserver()
    for k in range(20):
        o.add_imu(0.01 * k, Z, G, Z, G)
    t0 = 2.0  # the UAV returns after a gap, the target does not
    for k in range(2000):
        o.add_imu_uav(t0 + 0.005 * k, Z, G)
        _read_all(o)
    st_ = o.status
    assert not st_.restart_pending and st_.target_imu_held  # restarted with the target IMU held
    assert st_.buffer_imu_uav <= 2 * o.max_delay / 0.005 + 3  # the snapshot span and the held lead


# ------------------------------------------------------------------------ the start-from-rest buffer


def test_estimate_bias_replay_before_the_first_buffered_time():
    """A replayed late frame re-fused times already kept for the rest detection and put them out of order:
    np.bincount then failed (negative window index) every 0.5 s."""
    o = CoupledObserver(estimate_bias=True)
    o.add_imu(0, Z, G, Z, G)
    o.add_imu(0.2, Z, G, Z, G)
    assert o.add_vision(0.1, bearing=[0, 0, 1]) == FusionStatus.FUSED
    for k in range(1, 700):
        o.add_imu(0.2 + 0.005 * k, Z, G, Z, G)
    # still all along: the samples are kept (until the motion starts or _REST_MAX), each fused time once and in
    # order: 0.1, then 0.2 to 3.695 every 5 ms (the time origin is not one)
    assert o.status.buffer_rest == 701 and o.rest is None
    assert np.all(np.diff(o._rest_acc._t[:701]) > 0)


def _still_start(n=900, seed=3):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.005
    imu = rng.normal(scale=0.002, size=(n, 4, 3)) + np.array([[0, 0, 0], G, [0, 0, 0], G])
    imu[600:, 0] += 0.4  # the UAV starts turning at 3 s
    return t, imu


@pytest.mark.parametrize("cls", OBSERVERS)
def test_late_frames_keep_the_rest_samples_once_and_ordered(cls):
    t, imu = _still_start()
    rests = []
    for late in (0.0, 0.3):
        o = cls(estimate_bias=True)
        pending = []
        for k in range(len(t)):
            o.add_imu(t[k], *imu[k])
            if k % 7 == 3:
                pending.append(t[k] - 0.0025)  # a frame between two IMU samples: a new fused time point
            while pending and pending[0] <= t[k] - late:
                o.add_vision(pending.pop(0), bearing=[0.1, 0.2, 0.97])
            assert o.status.buffer_rest <= rest.REST_MAX_SAMPLES
        rests.append(o.rest)
    a, b = rests
    assert a is not None and b is not None
    # the late run holds each fused time once: the same samples, the same rest estimate, to the bit
    assert a.n_samples == b.n_samples and a.t_end == b.t_end
    np.testing.assert_array_equal(a.b_gB, b.b_gB)
    np.testing.assert_array_equal(a.sd_gT, b.sd_gT)


def test_rest_accumulator_is_detect_rest_to_the_bit():
    rng = np.random.default_rng(0)
    for trial in range(12):
        N = int(rng.integers(10, 1500))
        dt = float(rng.choice([0.001, 0.005, 0.0333]))
        t = np.cumsum(rng.uniform(0.3, 1.7, N) * dt)
        x = rng.normal(scale=float(rng.choice([0.001, 0.01])), size=(N, 4, 3))
        x[:, 1] += G
        x[:, 3] += G
        if trial % 3 == 0:
            x[N // 2 :, 0] += 0.3
        order = np.arange(N)
        for j in range(0, N - 6, 7):  # late time points (inserted) and replays (duplicates)
            if trial % 2 and rng.random() < 0.3:
                order[j : j + 5] = order[j : j + 5][::-1]
        acc = rest.RestAccumulator()
        for j in order:
            acc.add(float(t[j]), x[j])
            if rng.random() < 0.05:
                acc.add(float(t[j]), x[j])
        assert acc.n == N
        ref = rest.detect_rest(t, x[:, 0], x[:, 1], x[:, 2], x[:, 3])
        assert acc.t_end() == (None if ref is None else ref.t_end)
        got = acc.result()
        assert (got is None) == (ref is None)
        if ref is not None:
            np.testing.assert_array_equal(got.b_gB, ref.b_gB)
            np.testing.assert_array_equal(got.sd_gB, ref.sd_gB)


def test_rest_buffer_is_bounded_by_a_sample_count(monkeypatch):
    monkeypatch.setattr(rest, "REST_MAX_SAMPLES", 256)
    o = CascadeObserver(estimate_bias=True)
    for k in range(1000):  # still for 5 s at 200 Hz: the buffer would hold 1000 samples
        o.add_imu(0.005 * k, Z, G, Z, G)
        assert o.status.buffer_rest <= 256
    assert o.rest is None and o.status.buffer_rest == 0  # decided when full (256 samples: 1.3 s, too short)


# ------------------------------------------------------------------------------ hostile numeric types

HOSTILE_VECTORS = [
    {0: 0.0, 1: 0.0, 2: 0.5},
    {0.0, 1.0, 2.0},
    np.ma.masked_array([0.0, 0.0, 0.5], mask=[0, 1, 0]),
    np.array([1, 2, 3], dtype="timedelta64[s]"),
    np.array([1, 2, 3], dtype="datetime64[s]"),
    np.array([0.0, 0.0, 0.5], dtype=object),
    np.array([0.0, 0.0, 0.5j]),
    np.full(3, np.finfo(np.longdouble).max),
]
HOSTILE_TIMES = [np.timedelta64(3, "s"), np.datetime64(1, "s"), {1: 2}, {1.0}, np.longdouble("1e400"), 1j]


def _started(cls, **kw):
    o = cls(**kw)
    for k in range(3):
        o.add_imu(0.01 * k, [0, 0, 0.3], G, [0.1, 0, 0], G)
    o.add_vision(0.02, bearing=[0.1, 0.2, 0.97], normal=[0, 0.05, 0.998])
    return o


@pytest.mark.parametrize("bad", HOSTILE_VECTORS, ids=lambda b: type(b).__name__ + str(getattr(b, "dtype", "")))
def test_hostile_vectors_are_input_errors_and_leave_the_observer_working(bad):
    o = _started(CoupledObserver)
    bits = _bits(o)
    calls = [
        lambda: o.add_imu(0.03, bad, G, Z, G),
        lambda: o.add_imu_uav(0.03, Z, bad),
        lambda: o.add_imu_target(0.03, bad, G),
        lambda: o.add_vision(0.02, bearing=bad),
        lambda: o.add_vision(0.02, normal=bad),
    ]
    for call in calls:
        with pytest.raises(InputError):
            call()
        for k, v in _bits(o).items():
            np.testing.assert_array_equal(v, bits[k], err_msg=k)
    for kw in ({"p_BC": bad}, {"xi0": bad}, {"v0": bad}):
        with pytest.raises(InputError):
            CascadeObserver(**kw)
    o.add_imu(0.03, [0, 0, 0.3], G, [0.1, 0, 0], G)  # later calls are not affected
    _read_all(o)


@pytest.mark.parametrize("bad", HOSTILE_TIMES, ids=lambda b: type(b).__name__)
def test_hostile_times_and_gains_are_input_errors(bad):
    o = _started(CascadeObserver)
    for call in (
        lambda: o.add_imu(bad, Z, G, Z, G),
        lambda: o.add_vision(bad, bearing=[0, 0, 1.0]),
        lambda: o.estimate_at(bad),
    ):
        with pytest.raises(InputError):
            call()
    for kw in ({"k_R": bad}, {"max_delay": bad}, {"gate_reacquire": bad}):
        with pytest.raises(InputError):
            CascadeObserver(**kw)
    _read_all(o)


@pytest.mark.parametrize("dtype", [np.longdouble, np.float16, np.float32])
def test_other_float_widths_are_float64_and_never_reach_the_kernel_as_such(dtype):
    """A longdouble vector was accepted by add_imu_uav and stored as longdouble: the next step failed in numba
    (TypingError) and so did every later one."""
    o, ref = _started(CoupledObserver), _started(CoupledObserver)
    w = np.array([0.0, 0.125, 0.5], dtype=dtype)
    o.add_imu_uav(0.03, w, np.array(G, dtype=dtype))
    ref.add_imu_uav(0.03, [0.0, 0.125, 0.5], [float(np.array(x, dtype=dtype)) for x in G])
    for obs in (o, ref):
        obs.add_imu_target(0.03, [0.1, 0, 0], G)
        obs.add_vision(0.03, bearing=np.array([0.1, 0.2, 0.97], dtype=dtype))
        obs.add_imu(0.04, [0, 0, 0.3], G, [0.1, 0, 0], G)
    np.testing.assert_array_equal(o.xi, ref.xi)
    np.testing.assert_array_equal(o.P, ref.P)
    _read_all(o)


def test_masked_arrays_without_a_mask_are_their_data():
    o, ref = _started(CascadeObserver), _started(CascadeObserver)
    o.add_imu(0.03, np.ma.masked_array([0.0, 0.0, 0.3]), G, [0.1, 0, 0], G)
    ref.add_imu(0.03, [0.0, 0.0, 0.3], G, [0.1, 0, 0], G)
    np.testing.assert_array_equal(o.R, ref.R)


def test_run_offline_hostile_arrays():
    t = np.arange(20) * 0.01
    one = np.ones((20, 1))
    good = [one * [0, 0, 0.5], one * G, one * [0.1, 0, 0], one * G]
    p = ObserverParams.cascade()
    masked = np.ma.masked_array(one * G, mask=np.zeros((20, 3), bool))
    ref = run_offline(p, t, *good)
    np.testing.assert_array_equal(run_offline(p, t, good[0], masked, *good[2:]).R, ref.R)
    np.testing.assert_array_equal(run_offline(p, t, good[0], np.array(one * G, np.longdouble), *good[2:]).R, ref.R)
    masked.mask = np.ones((20, 3), bool)
    for bad in (masked, np.array(one * G, dtype=object), (one * G).astype("timedelta64[s]"), {0: 1}, {1, 2}):
        with pytest.raises(InputError, match="a_B"):
            run_offline(p, t, good[0], bad, *good[2:])
    with pytest.raises(InputError, match="t"):
        run_offline(p, t.astype("datetime64[s]"), *good)


# ------------------------------------------------------------------------------------ bounded buffers


def test_distinct_vision_times_are_bounded():
    o = CascadeObserver(max_vision_buffer=64)
    o.add_imu(0.0, Z, G, Z, G)
    bits = _bits(o)
    statuses = [o.add_vision(1e-6 * (k + 1), bearing=[0, 0, 1.0]) for k in range(2000)]
    st_ = o.status
    assert st_.buffer_vision == 64 and st_.rejected["buffer_full"] == 2000 - 64
    assert statuses[-1] == FusionStatus.REJECTED_BUFFER_FULL and statuses[-1].rejected
    for k, v in _bits(o).items():  # a rejected sample leaves the state as it was
        np.testing.assert_array_equal(v, bits[k], err_msg=k)
    assert CascadeObserver().max_vision_buffer == 256


def test_late_frames_with_the_imu_stalled_are_bounded_per_call():
    """Each late frame at a new time inserted a snapshot and replayed everything after it: 3,010 snapshots after
    3,000 calls and quadratic CPU.  Now the snapshots are bounded and so are the compiled steps of one call (the
    buffers' step counter, ``ring.IX_STEPS``)."""
    from relnav.observers import ring

    o = CascadeObserver(max_snapshots=64, max_vision_buffer=64)
    for k in range(40):
        o.add_imu(0.005 * k, Z, G, Z, G)
    worst = 0
    for k in range(500):
        before = int(o._ix[ring.IX_STEPS])
        o.add_vision(0.195 - 0.19 * (k + 1) / 501, bearing=[0, 0, 1.0])
        worst = max(worst, int(o._ix[ring.IX_STEPS]) - before)
        st_ = o.status
        assert st_.buffer_snapshots <= 64 and st_.buffer_vision <= 64
    assert 0 < worst <= 64 and o.status.n_trimmed > 0
    _read_all(o)


def test_buffer_bounds_are_validated():
    for kw in (
        {"max_snapshots": 0},
        {"max_snapshots": 2.5},
        {"max_vision_buffer": True},
        {"max_vision_buffer": 10**12},
    ):
        with pytest.raises(InputError):
            CascadeObserver(**kw)


# ------------------------------------------------------------------------------- P positive definite


@pytest.mark.parametrize("cls", OBSERVERS)
@pytest.mark.parametrize("bias", [False, True])
def test_p_stays_positive_definite_with_a_very_precise_bearing(cls, bias):
    """bearing_noise = 1e-9 rad (accepted) made the Joseph update lose P's definiteness (eigenvalues -1e-15)."""
    o = cls(xi0=[0.5, 1.0, 4.85], bearing_noise=1e-9, estimate_bias=bias)
    for k in range(300):
        t = 0.005 * k
        o.add_imu(t, [0, 0, 0.3], G, [0.1, 0, 0], G)
        if k % 7 == 0:
            o.add_vision(t, bearing=[0.1, 0.2, 0.97], normal=[0, 0.05, 0.998])
        _pd(o.P)  # before: Cholesky failed on 14-22 of the 300 states


def test_keep_pd_twins_and_leaves_sound_matrices_alone():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(7, 7))
    good = A @ A.T / 7 + 0.05 * np.eye(7)
    assert core.keep_pd(good) is good
    u = rng.normal(size=7)
    bad = good - (u @ np.linalg.solve(good, u)) ** -1 * np.outer(u, u) * (1 + 1e-13)  # one eigenvalue just below 0
    bad = 0.5 * (bad + bad.T)
    assert np.linalg.eigvalsh(bad).min() < 0
    fixed = core.keep_pd(bad)
    assert np.all(core.pd_margin_ok(fixed))
    _pd(fixed)
    np.testing.assert_allclose(np.diag(fixed), np.diag(bad), rtol=1e-9)  # a floor, not a reset
    P = np.zeros((core.NMAX, core.NMAX))
    P[:7, :7] = bad
    w = kernel.new_work()
    kernel._keep_pd(P, 7, w[0])
    np.testing.assert_array_equal(P[:7, :7], fixed)  # the compiled twin decides and floors alike


@pytest.mark.parametrize("var", [(1.2e-17, 2.4), (1e-10, 2.0)], ids=["below-floor", "condition-2e10"])
def test_ill_conditioned_bearing_covariances_are_rejected(var):
    y = np.array([0.0, 0.0, 1.0])
    C = np.diag([var[0], var[1], 0.0])
    o = _started(CascadeObserver)
    with pytest.raises(InputError, match="tangent variances|ill-conditioned"):
        o.add_vision(0.02, bearing=y, bearing_cov=C)
    t = np.arange(5) * 0.01
    one = np.ones((5, 1))
    with pytest.raises(InputError, match="bearing_cov"):
        run_offline(
            ObserverParams.cascade(), t, one * Z, one * G, one * Z, one * G, t[1:2], y[None], None, bearing_cov=C[None]
        )


# ------------------------------------------------------------------------------- run_offline up front


def _args(n=40):
    t = np.arange(n) * 0.005
    one = np.ones((n, 1))
    tv = t[::7]
    y = np.tile(np.array([0.1, 0.2, 0.97]) / np.linalg.norm([0.1, 0.2, 0.97]), (len(tv), 1))
    return (t, one * [0, 0, 0.5], one * G, one * [0.1, 0, 0], one * G, tv, y, y)


@pytest.mark.parametrize(
    "kw",
    [
        dict(k_R=1e308),
        dict(p_BC=(1e308, 0, 0)),
        dict(ups_leak=1e308),
        dict(max_vision_dt=1e308),
        dict(D=5e-324),
        dict(gate_reacquire=10**30),
        dict(p0_xi=1e-300),
    ],
    ids=lambda k: next(iter(k)),
)
def test_extreme_gains_are_rejected_naming_the_field(kw):
    with pytest.raises(InputError, match=next(iter(kw))):
        ObserverParams.coupled_default(estimate_bias=True, **kw)


def test_run_offline_rejects_what_would_go_non_finite():
    p = ObserverParams.coupled_default(estimate_bias=True)
    args = _args()
    huge = np.full_like(args[6], 1e308)
    with pytest.raises(InputError, match="bearing"):  # a row of huge values was taken as 'no measurement'
        run_offline(p, *args[:6], huge, None)
    for name, val in (("xi0", [1e200, 0, 0]), ("v0", [0, 1e200, 0])):
        with pytest.raises(InputError, match=name):
            run_offline(p, *args, **{name: val})
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a complex value was truncated with a ComplexWarning
        for name, val in (("R0", np.eye(3) + 0j), ("xi0", [1 + 1j, 0, 0])):
            with pytest.raises(InputError, match=name):
                run_offline(p, *args, **{name: val})


def test_run_offline_raises_rather_than_return_non_finite_rows(monkeypatch):
    real_run = offline._run_kernel

    def poisoned(*a):
        out = list(real_run(*a))
        out[1] = out[1].copy()
        out[1][5:] = np.nan
        return tuple(out)

    monkeypatch.setattr(offline, "_run_kernel", poisoned)
    with pytest.raises(InputError, match="non-finite"):
        run_offline(ObserverParams.cascade(), *_args())


@pytest.mark.parametrize("shape", [(0,), (-1,), "ab", None, (2.5,), (10**9,), (True,), (10**5, 10)], ids=repr)
def test_run_offline_batch_shape_and_params(shape):
    with pytest.raises(InputError, match="batch_shape"):
        run_offline(ObserverParams.cascade(), *_args(), batch_shape=shape)


def test_run_offline_output_size_is_refused_before_allocating():
    with pytest.raises(InputError, match="GiB"):
        run_offline(ObserverParams.cascade(), *_args(4000), batch_shape=(99_000,))
    with pytest.raises(InputError, match="params"):
        run_offline(None, *_args())


# ------------------------------------------------------------------------------------------ fuzz suite

_hostile_num = st.sampled_from(
    [
        float("nan"),
        float("inf"),
        10**400,
        "1.0",
        np.longdouble(0.5),
        np.float16(0.25),
        np.timedelta64(3, "s"),
        np.datetime64(1, "s"),
        1 + 2j,
        1e308,
        5e-324,
        None,
        True,
    ]
)
_good = st.lists(st.floats(-2, 2), min_size=3, max_size=3)
_hostile_vec = st.one_of(
    _good,
    st.lists(st.one_of(st.floats(-50, 50), _hostile_num), min_size=0, max_size=4),
    _good.map(lambda v: np.array(v, dtype=np.longdouble)),
    _good.map(lambda v: np.array(v, dtype=np.float16)),
    _good.map(lambda v: np.ma.masked_array(v, mask=[0, 1, 0])),
    _good.map(lambda v: np.ma.masked_array(v)),
    _good.map(lambda v: np.array(v, dtype=np.float32)),
    _good.map(lambda v: np.array(v, dtype=object)),
    _good.map(lambda v: dict(enumerate(v))),
    _good.map(set),
    st.just(np.array([1, 2, 3], dtype="timedelta64[s]")),
    _good.map(lambda v: np.array(v) + 1e308),
    st.just("abc"),
    st.none(),
)
_op = st.tuples(
    st.sampled_from(["imu", "uav", "tgt", "vis", "late", "pred", "status"]),
    st.one_of(st.floats(-0.02, 0.05), st.floats(0, 1e-3), st.just(5e-324), st.floats(0, 2)),
    _hostile_vec,
    _hostile_vec,
    st.booleans(),
    st.sampled_from([None, "cov", "cov_bad", "range"]),
)


def _cov(kind):
    y = np.array([0.1, 0.2, 0.97]) / np.linalg.norm([0.1, 0.2, 0.97])
    e1 = np.cross(y, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(y, e1)
    a, b = (1e-6, 4e-6) if kind == "cov" else (1.2e-17, 2.4)
    return y, a * np.outer(e1, e1) + b * np.outer(e2, e2)


@FUZZ
@given(ops=st.lists(_op, min_size=5, max_size=60), coupled=st.booleans(), bias=st.booleans(), gating=st.booleans())
def test_fuzz_hostile_reads_after_every_call(ops, coupled, bias, gating):
    o = (CoupledObserver if coupled else CascadeObserver)(
        gating=gating, estimate_bias=bias, max_imu_gap=0.05, max_snapshots=64, max_vision_buffer=32
    )
    t = 0.0
    o.add_imu(t, [0, 0, 0.3], G, [0.1, 0, 0], G)
    had = False
    for kind, dt, v1, v2, good, extra in ops:
        t_new = t + dt
        bits = _bits(o) if had else None
        w = [0.0, 0.1, 0.3] if good else v1
        kw = {}
        y = [0.1, 0.2, 0.97] if good else v1
        if extra in ("cov", "cov_bad"):
            y, kw["bearing_cov"] = _cov(extra)
        elif extra == "range":
            kw["range"] = 5.0
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if kind == "imu":
                    o.add_imu(t_new, w, G if good else v2, [0.1, 0, 0], G)
                elif kind == "uav":
                    o.add_imu_uav(t_new, w, G)
                elif kind == "tgt":
                    o.add_imu_target(t_new, [0.1, 0, 0], G if good else v2)
                elif kind in ("vis", "late"):
                    tv = t_new if kind == "vis" else t - abs(dt) * 10
                    o.add_vision(tv, bearing=y, normal=[0, 0.05, 0.998] if good else v2, **kw)
                elif kind == "pred":
                    o.estimate_at(o.t + 0.01 if good else v1)
                else:
                    _ = o.status
            t = max(t, t_new) if kind in ("imu", "uav", "tgt") else t
        except InputError:
            if bits is not None:
                for k, v in _bits(o).items():
                    np.testing.assert_array_equal(v, bits[k], err_msg=k)
        if o.status.t_horizon == o.status.t_horizon:  # an estimate exists (NaN before the first)
            had = True
        if had:
            st_ = _read_all(o)
            assert st_.buffer_snapshots <= 64 and st_.buffer_vision <= 32
            assert st_.buffer_rest <= rest.REST_MAX_SAMPLES
            assert st_.buffer_imu_uav <= 64 + 2 + 0.5 / 1e-3 and st_.buffer_imu_target <= 64 + 2 + 0.5 / 1e-3


@FUZZ
@given(
    n=st.integers(1, 40),
    dts=st.lists(st.floats(1e-300, 0.02), min_size=40, max_size=40),
    seed=st.integers(0, 2**31),
    coupled=st.booleans(),
    bias=st.booleans(),
    hostile=st.sampled_from(
        [None, "longdouble", "float16", "masked", "object", "bearing_huge", "xi0_huge", "complex", "batch"]
    ),
)
def test_fuzz_run_offline_hostile(n, dts, seed, coupled, bias, hostile):
    rng = np.random.default_rng(seed)
    t = np.concatenate([[0.0], np.cumsum(dts[: n - 1])]) if n > 1 else np.zeros(1)
    imu = [rng.normal(scale=s, size=(n, 3)) + off for s, off in ((1, 0), (3, G), (1, 0), (3, G))]
    tv = t[::3]
    y = rng.normal(size=(len(tv), 3))
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    kw: dict = {}
    if hostile == "longdouble":
        imu[0] = imu[0].astype(np.longdouble)
    elif hostile == "float16":
        imu[1] = imu[1].astype(np.float16)
    elif hostile == "masked":
        imu[2] = np.ma.masked_array(imu[2], mask=rng.random(imu[2].shape) < 0.1)
    elif hostile == "object":
        imu[3] = imu[3].astype(object)
    elif hostile == "bearing_huge":
        y = y * 1e308
    elif hostile == "xi0_huge":
        kw["xi0"] = [1e200, 0, 0]
    elif hostile == "complex":
        kw["R0"] = np.eye(3) + 0j
    elif hostile == "batch":
        kw["batch_shape"] = [(0,), (2.5,), (10**9,), "ab"][seed % 4]
    p = (ObserverParams.coupled_default if coupled else ObserverParams.cascade)(
        estimate_bias=bias, gating=bool(seed % 2)
    )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", np.exceptions.ComplexWarning)
            h = run_offline(p, t, *imu, tv, y, y, **kw)
    except InputError:
        return
    assert np.all(np.isfinite(h.R)) and np.all(np.isfinite(h.xi)) and np.all(np.isfinite(h.P_diag))
    _pd(h.final.P)


def test_pack_states_of_a_restart_record_round_trips():
    """The restart state read during a pending recovery is a state record like the others."""
    p = ObserverParams.cascade()
    rec = pack_states(core.initial_state(p, 0.0), p.n)
    assert rec.dtype == STATE_DTYPE and rec.shape == (1,)


def test_default_buffer_bounds_grow_with_max_delay_so_well_formed_frames_are_fused() -> None:
    """A 100 Hz camera with max_delay = 5 s holds ~500 frames while their snapshots are buffered: the default bound
    (derived from max_delay) must not turn well-formed frames into REJECTED_BUFFER_FULL, nor trim snapshots a
    4.5 s late frame needs."""

    g = [0.0, 0.0, -9.81]
    o = CoupledObserver(max_delay=5.0)
    statuses = []
    for k in range(700):
        o.add_imu(k * 0.01, [0.0, 0.0, 0.1], g, [0.0, 0.0, 0.0], g)
        statuses.append(o.add_vision(k * 0.01 - 0.001, bearing=[0.0, 0.01, 1.0]) if k else None)
    assert FusionStatus.REJECTED_BUFFER_FULL not in statuses
    assert o.status.n_trimmed == 0
    assert o.max_snapshots >= 4000 * 5.0 and o.max_vision_buffer >= 400 * 5.1
    late = o.add_vision(o.t - 4.5, bearing=[0.0, 0.01, 1.0])
    assert late != FusionStatus.REJECTED_OUT_OF_BUFFER
