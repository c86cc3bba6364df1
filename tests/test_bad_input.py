"""Bad input to the library: every error is an InputError raised before any state is touched, every rejection
is counted, and in both cases the observer's estimate, time and bookkeeping are exactly unchanged."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from relnav import CascadeObserver, CoupledObserver, FusionStatus, InputError, ObserverParams
from relnav.lie import exp_so3
from relnav.sim.sensors import SensorConfig, simulate
from relnav.sim.trajectory import BodyMotion, Signal

UAV = BodyMotion(p0=(0, 0, -5), circle_radius=4, circle_rate=0.5, yaw_follows_velocity=True)
TARGET = BodyMotion(roll=Signal(amp=(1.5,), freq=(1.0,), phase=(np.pi / 2,)))
N_FED = 100  # IMU samples fed before the bad input (0.5 s at 200 Hz)


@functools.lru_cache(maxsize=None)
def data():
    return simulate(UAV, TARGET, 2.0, SensorConfig(imu_rate=200.0, vision_rate=50.0), seed=0)


def fed_observer(cls=CascadeObserver, n=N_FED, **kw):
    d = data()
    obs = cls(R0=exp_so3([0.3, -0.2, 0.4]) @ d.R[0], xi0=(-4.5, -5.0, 6.0), v0=(2.0, -1.5, 0.5), **kw)
    for k in range(n):
        obs.add_imu(d.t[k], d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
        j = np.nonzero(d.t_vis == d.t[k])[0]
        if len(j):
            assert obs.add_vision(d.t_vis[j[0]], d.bearing[j[0]], d.normal[j[0]]) == FusionStatus.FUSED
    return obs


def snapshot(obs):
    st = dataclasses.asdict(obs.status)
    rejected = st.pop("rejected")
    return dict(R=obs.R, xi=obs.xi, v=obs.v, P=obs.P, t=obs.t, status=st, rejected=dict(rejected), state=obs.state)


def assert_unchanged(before, obs, rejected_delta=None):
    after = snapshot(obs)
    for key in ("R", "xi", "v", "P"):
        np.testing.assert_array_equal(after[key], before[key], err_msg=key)
    assert after["t"] == before["t"]
    assert after["status"] == before["status"]
    for f in dataclasses.fields(after["state"]):  # every field of the resident state, bit for bit (NaN == NaN)
        np.testing.assert_array_equal(getattr(after["state"], f.name), getattr(before["state"], f.name), err_msg=f.name)
    expected = dict(before["rejected"])
    if rejected_delta is not None:
        expected[rejected_delta] += 1
    assert after["rejected"] == expected


@pytest.fixture(params=[CascadeObserver, CoupledObserver], ids=["cascade", "coupled"])
def obs(request):
    return fed_observer(request.param)


def next_imu(k=N_FED):
    d = data()
    return d.t[k], d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k]


NAN3 = np.array([0.0, np.nan, 0.0])
INF3 = np.array([np.inf, 0.0, 0.0])
BAD_VECTORS = {
    "nan": NAN3,
    "inf": INF3,
    "-inf": -INF3,
    "short": np.array([1.0, 2.0]),
    "long": np.array([1.0, 2.0, 3.0, 4.0]),
    "column": np.ones((3, 1)),
    "matrix": np.eye(3),
    "scalar": 1.0,
    "string": "abc",
    "none_in_list": [1.0, None, 2.0],
}


# ---------------------------------------------------------------------------------------------- IMU


@pytest.mark.parametrize("field", [1, 2, 3, 4])
@pytest.mark.parametrize("bad", list(BAD_VECTORS), ids=list(BAD_VECTORS))
def test_add_imu_bad_vector(obs, field, bad):
    before = snapshot(obs)
    args = list(next_imu())
    args[field] = BAD_VECTORS[bad]
    with pytest.raises(InputError):
        obs.add_imu(*args)
    assert_unchanged(before, obs)
    # the observer still works afterwards with the good sample
    assert obs.add_imu(*next_imu()) == FusionStatus.ACCEPTED
    assert obs.t == next_imu()[0]


@pytest.mark.parametrize("t", [np.nan, np.inf, -np.inf, "later", None, [1.0]])
def test_add_imu_bad_time(obs, t):
    before = snapshot(obs)
    _, *rest = next_imu()
    with pytest.raises(InputError):
        obs.add_imu(t, *rest)
    assert_unchanged(before, obs)


@pytest.mark.parametrize("dt", [0.0, -0.005, -1.0])
def test_add_imu_non_increasing_time(obs, dt):
    last = obs.status.t_latest_uav
    before = snapshot(obs)
    _, *rest = next_imu()
    with pytest.raises(InputError):
        obs.add_imu(last + dt, *rest)
    assert_unchanged(before, obs)


def test_add_imu_gap_beyond_max_imu_gap(obs):
    """With gap_policy="error" a gap is bad input (the default "recover" restarts: tests/test_reliability.py)."""
    obs = fed_observer(type(obs), gap_policy="error")
    last = obs.status.t_latest_uav
    gap = obs.params.max_imu_gap
    _, *rest = next_imu()
    before = snapshot(obs)
    with pytest.raises(InputError):
        obs.add_imu(last + gap + 1e-6, *rest)
    assert_unchanged(before, obs)
    # a gap just within the limit is integrated
    assert obs.add_imu(last + gap, *rest) == FusionStatus.ACCEPTED
    assert obs.t == last + gap


def test_max_imu_gap_is_configurable():
    o = fed_observer(max_imu_gap=0.01, gap_policy="error")
    last = o.status.t_latest_uav
    _, *rest = next_imu()
    before = snapshot(o)
    with pytest.raises(InputError):
        o.add_imu(last + 0.02, *rest)
    assert_unchanged(before, o)


def test_separate_streams_bad_input(obs):
    d = data()
    t, wB, aB, wT, aT = next_imu()
    before = snapshot(obs)
    with pytest.raises(InputError):
        obs.add_imu_uav(t, NAN3, aB)
    with pytest.raises(InputError):
        obs.add_imu_uav(obs.status.t_latest_uav, wB, aB)
    with pytest.raises(InputError):
        obs.add_imu_target(t, wT, np.ones(2))
    with pytest.raises(InputError):
        obs.add_imu_target(obs.status.t_latest_target - 0.001, wT, aT)
    with pytest.raises(InputError):
        obs.add_imu_target(np.nan, wT, aT)
    assert_unchanged(before, obs)
    assert d.t[N_FED] == t


def test_target_imu_mixed_bad_uav_part_does_not_append_target(obs):
    # add_imu validates both IMUs before storing either: a bad target sample must not leave the UAV one stored
    t, wB, aB, wT, _ = next_imu()
    before = snapshot(obs)
    with pytest.raises(InputError):
        obs.add_imu(t, wB, aB, wT, INF3)
    assert_unchanged(before, obs)
    assert obs.status.t_latest_uav == before["status"]["t_latest_uav"]
    assert obs.status.buffer_imu_uav == before["status"]["buffer_imu_uav"]


# ---------------------------------------------------------------------------------------------- vision


def _vision_at_horizon(obs):
    d = data()
    j = int(np.searchsorted(d.t_vis, obs.t))
    return d.t_vis[j - 1], d.bearing[j - 1], d.normal[j - 1]


@pytest.mark.parametrize("which", ["bearing", "normal"])
@pytest.mark.parametrize("bad", list(BAD_VECTORS) + ["zero"], ids=list(BAD_VECTORS) + ["zero"])
def test_add_vision_bad_vector(obs, which, bad):
    t, y, eta = _vision_at_horizon(obs)
    vec = np.zeros(3) if bad == "zero" else BAD_VECTORS[bad]
    kw = dict(bearing=y, normal=eta)
    kw[which] = vec
    before = snapshot(obs)
    with pytest.raises(InputError):
        obs.add_vision(t, **kw)
    assert_unchanged(before, obs)


@pytest.mark.parametrize("t", [np.nan, np.inf, -np.inf, "now", None])
def test_add_vision_bad_time(obs, t):
    _, y, eta = _vision_at_horizon(obs)
    before = snapshot(obs)
    with pytest.raises(InputError):
        obs.add_vision(t, bearing=y, normal=eta)
    assert_unchanged(before, obs)


@pytest.mark.parametrize("scale", [0.85, 0.899, 1.101, 1.2, 10.0, 1e-3])
def test_add_vision_non_unit_beyond_ten_percent_rejected(obs, scale):
    t, y, eta = _vision_at_horizon(obs)
    for kw in (dict(bearing=scale * y), dict(normal=scale * eta)):
        before = snapshot(obs)
        with pytest.raises(InputError):
            obs.add_vision(t, **kw)
        assert_unchanged(before, obs)


@pytest.mark.parametrize("scale", [0.91, 0.97, 1.03, 1.09])
@pytest.mark.parametrize("kind", [CascadeObserver, CoupledObserver], ids=["cascade", "coupled"])
def test_add_vision_non_unit_within_ten_percent_normalised(kind, scale):
    """A direction of length within 10% of 1 is normalised and fused like the unit vector (a late sample, so
    the replay path is exercised too)."""
    a, b = fed_observer(kind), fed_observer(kind)
    d = data()
    j = int(np.searchsorted(d.t_vis, a.t)) - 3
    t, y, eta = d.t_vis[j], d.bearing[j], d.normal[j]
    # the sample at t was fused already: this re-fuses it (merged, the newer value wins) from the snapshot
    sa = a.add_vision(t, bearing=scale * y, normal=scale * eta)
    sb = b.add_vision(t, bearing=y, normal=eta)
    assert sa == sb == FusionStatus.FUSED
    for x, z in [(a.R, b.R), (a.xi, b.xi), (a.v, b.v), (a.P, b.P)]:
        np.testing.assert_allclose(x, z, atol=1e-13, rtol=0)


def test_vision_just_after_the_latest_imu_waits(obs):
    """A camera frame between two IMU samples is held, state untouched, then fused at its own
    time once both IMU streams pass it."""
    t_latest = max(obs.status.t_latest_uav, obs.status.t_latest_target)
    _, y, eta = _vision_at_horizon(obs)
    before = snapshot(obs)
    assert obs.add_vision(t_latest + 0.001, bearing=y, normal=eta) == FusionStatus.QUEUED
    after = snapshot(obs)
    np.testing.assert_array_equal(after["xi"], before["xi"])
    assert after["status"]["n_vision_waited"] == before["status"]["n_vision_waited"] + 1
    assert after["status"]["buffer_vision"] == before["status"]["buffer_vision"] + 1
    n_b = obs.status.n_fused_bearing
    d = data()
    obs.add_imu(d.t[N_FED], d.omega_B[N_FED], d.a_B[N_FED], d.omega_T[N_FED], d.a_T[N_FED])
    assert obs.status.n_fused_bearing == n_b + 1 and obs.status.t_horizon == d.t[N_FED]


def test_vision_from_the_future_rejected(obs):
    t_latest = max(obs.status.t_latest_uav, obs.status.t_latest_target)
    _, y, eta = _vision_at_horizon(obs)
    for dt in (obs.max_vision_wait + 1e-6, 1.0, 1e6):
        before = snapshot(obs)
        status = obs.add_vision(t_latest + dt, bearing=y, normal=eta)
        assert status == FusionStatus.REJECTED_FUTURE and status.rejected
        assert_unchanged(before, obs, rejected_delta=FusionStatus.REJECTED_FUTURE.value)


def test_stale_vision_rejected(obs):
    _, y, eta = _vision_at_horizon(obs)
    horizon = obs.t
    before = snapshot(obs)
    status = obs.add_vision(horizon - obs.max_delay - 1e-6, bearing=y, normal=eta)
    assert status == FusionStatus.REJECTED_STALE and status.rejected
    assert_unchanged(before, obs, rejected_delta=FusionStatus.REJECTED_STALE.value)


def test_stale_vision_rejected_with_small_max_delay():
    obs = fed_observer(CascadeObserver, max_delay=0.05)
    _, y, eta = _vision_at_horizon(obs)
    before = snapshot(obs)
    assert obs.add_vision(obs.t - 0.06, bearing=y) == FusionStatus.REJECTED_STALE
    assert_unchanged(before, obs, rejected_delta=FusionStatus.REJECTED_STALE.value)
    # within the delay: fused by replay
    d = data()
    j = int(np.searchsorted(d.t_vis, obs.t - 0.04))
    assert obs.add_vision(d.t_vis[j], bearing=d.bearing[j]) == FusionStatus.FUSED


def test_vision_before_time_origin_rejected():
    obs = fed_observer(CascadeObserver, n=20)  # 0.1 s fed, buffer starts at t = 0
    _, y, eta = _vision_at_horizon(obs)
    before = snapshot(obs)
    status = obs.add_vision(-0.05, bearing=y, normal=eta)
    assert status.rejected
    assert status in (FusionStatus.REJECTED_OUT_OF_BUFFER, FusionStatus.REJECTED_STALE)
    assert_unchanged(before, obs, rejected_delta=status.value)


def test_empty_vision_is_a_no_op(obs):
    before = snapshot(obs)
    assert obs.add_vision(obs.t) == FusionStatus.EMPTY
    assert_unchanged(before, obs)


def test_rejections_accumulate_in_status(obs):
    _, y, _ = _vision_at_horizon(obs)
    t_latest = obs.status.t_latest_uav
    for _ in range(3):
        obs.add_vision(t_latest + 1.0, bearing=y)
    obs.add_vision(obs.t - 10.0, bearing=y)
    rej = obs.status.rejected
    assert rej[FusionStatus.REJECTED_FUTURE.value] == 3
    assert rej[FusionStatus.REJECTED_STALE.value] == 1


def test_vision_before_any_imu_is_rejected_not_crashing():
    o = CascadeObserver()
    d = data()
    assert o.add_vision(0.0, bearing=d.bearing[0]) == FusionStatus.REJECTED_FUTURE
    with pytest.raises(InputError):
        _ = o.R  # no estimate yet
    with pytest.raises(InputError):
        o.estimate_at(0.0)


# ---------------------------------------------------------------------------------------------- queries


def test_estimate_at_before_horizon_and_bad_time(obs):
    before = snapshot(obs)
    with pytest.raises(InputError):
        obs.estimate_at(obs.t - 0.01)
    with pytest.raises(InputError):
        obs.estimate_at(np.nan)
    est = obs.estimate_at(obs.t + 0.05)  # a prediction does not change the state
    assert est.t == obs.t + 0.05
    assert_unchanged(before, obs)


# ---------------------------------------------------------------------------------------------- parameters


@pytest.mark.parametrize("factory", [ObserverParams.cascade, ObserverParams.coupled_default])
def test_unknown_gain_keyword(factory):
    with pytest.raises(InputError) as ei:
        factory(k_r=2.5)  # wrong case
    assert ei.value.where == "k_r"
    with pytest.raises(InputError):
        factory(gain=1.0)


@pytest.mark.parametrize("cls", [CascadeObserver, CoupledObserver])
def test_unknown_gain_keyword_in_observer(cls):
    with pytest.raises(InputError):
        cls(kR=2.5)


@pytest.mark.parametrize(
    "kw",
    [
        dict(k_R=0.0),
        dict(k_R=-1.0),
        dict(D=np.nan),
        dict(D=np.inf),
        dict(s_xi=-1e-3),
        dict(p0_xi=0.0),
        dict(max_imu_gap=0.0),
        dict(k_R="2.5"),
        dict(k_R=True),
        dict(p_BC=(0.1, 0.0)),
        dict(p_BC=(np.nan, 0, 0)),
        dict(max_vision_dt=-0.1),
    ],
)
def test_invalid_gain_values(kw):
    with pytest.raises(InputError):
        ObserverParams.cascade(**kw)
    with pytest.raises(InputError):
        CascadeObserver(**kw)


@pytest.mark.parametrize(
    "R0", [np.eye(3) * 1.1, np.diag([1.0, 1.0, -1.0]), np.ones((3, 3)), np.eye(2), np.full((3, 3), np.nan), "I"]
)
def test_invalid_initial_rotation(R0):
    with pytest.raises(InputError):
        CascadeObserver(R0=R0)


@pytest.mark.parametrize(
    "kw",
    [
        dict(xi0=NAN3),
        dict(v0=(1.0, 2.0)),
        dict(max_delay=-1.0),
        dict(valid_timeout=0.0),
        dict(target_extrapolation="cubic"),
        dict(max_delay=np.nan),
    ],
)
def test_invalid_constructor_arguments(kw):
    with pytest.raises(InputError):
        CoupledObserver(**kw)


def test_input_error_is_value_error():
    with pytest.raises(ValueError):
        ObserverParams.cascade(nope=1)


# ---------------------------------------------------------------------------------------------- run_offline
#
# errors.py promises: "Every error a user can trigger with bad data is an InputError ... raised before any
# state is touched".  run_offline (the driver of `relnav estimate` and the Monte Carlo engine) must apply the
# streaming classes' checks to whole arrays.  (At the start of this work it validated nothing: NaN IMU values,
# swapped time stamps, a 5 s IMU hole and 3x-long bearings all ran to completion with NaN or garbage output;
# fixed in offline.validate_streams while these tests were written.)


def _offline(**over):
    from relnav.observers.offline import run_offline

    d = data()
    kw = dict(
        t_imu=d.t,
        omega_B=d.omega_B,
        a_B=d.a_B,
        omega_T=d.omega_T,
        a_T=d.a_T,
        t_vis=d.t_vis,
        bearing=d.bearing,
        normal=d.normal,
    )
    kw.update(over)
    return run_offline(
        ObserverParams.cascade(),
        kw.pop("t_imu"),
        kw.pop("omega_B"),
        kw.pop("a_B"),
        kw.pop("omega_T"),
        kw.pop("a_T"),
        kw.pop("t_vis"),
        kw.pop("bearing"),
        kw.pop("normal"),
        R0=d.R[0],
        xi0=d.xi[0],
        v0=d.v[0],
    )


def test_offline_good_input_runs():
    h = _offline()
    assert np.all(np.isfinite(h.final.xi))


def test_offline_nan_imu_is_input_error():
    w = data().omega_B.copy()
    w[50, 1] = np.nan
    with pytest.raises(InputError):
        _offline(omega_B=w)


def test_offline_non_increasing_imu_time_is_input_error():
    t = data().t.copy()
    t[[50, 51]] = t[[51, 50]]
    with pytest.raises(InputError):
        _offline(t_imu=t)


def test_offline_imu_gap_beyond_max_imu_gap_is_input_error():
    d = data()
    t = np.r_[d.t[:100], d.t[100:] + 5.0]  # a 5 s hole
    with pytest.raises(InputError):
        _offline(t_imu=t, t_vis=None, bearing=None, normal=None)


def test_offline_non_unit_bearing_beyond_ten_percent_is_input_error():
    # proj(3 y) = I - 9 y y^T is not a projector: must be refused, not used
    with pytest.raises(InputError):
        _offline(bearing=3.0 * data().bearing)


def test_offline_non_unit_within_ten_percent_is_normalised():
    d = data()
    h1 = _offline(bearing=1.05 * d.bearing, normal=0.96 * d.normal)
    h0 = _offline()
    np.testing.assert_allclose(h1.final.xi, h0.final.xi, atol=1e-12)
    np.testing.assert_allclose(h1.final.R, h0.final.R, atol=1e-12)


@pytest.mark.parametrize(
    "case",
    [
        "inf_a_T",
        "short_a_B",
        "t_2d",
        "t_vis_after_imu",
        "t_vis_before_imu",
        "t_vis_not_increasing",
        "bearing_rows",
        "normal_inf",
        "zero_bearing",
    ],
)
def test_offline_other_bad_input(case):
    d = data()
    over = {}
    if case == "inf_a_T":
        a = d.a_T.copy()
        a[3, 2] = np.inf
        over = dict(a_T=a)
    elif case == "short_a_B":
        over = dict(a_B=d.a_B[:-1])
    elif case == "t_2d":
        over = dict(t_imu=d.t[:, None])
    elif case == "t_vis_after_imu":
        over = dict(t_vis=d.t_vis + 0.5)
    elif case == "t_vis_before_imu":
        over = dict(t_vis=d.t_vis - 0.5)
    elif case == "t_vis_not_increasing":
        tv = d.t_vis.copy()
        tv[[3, 4]] = tv[[4, 3]]
        over = dict(t_vis=tv)
    elif case == "bearing_rows":
        over = dict(bearing=d.bearing[:-1])
    elif case == "normal_inf":
        n = d.normal.copy()
        n[2, 0] = np.inf
        over = dict(normal=n)
    elif case == "zero_bearing":
        b = d.bearing.copy()
        b[5] = 0.0
        over = dict(bearing=b)
    with pytest.raises(InputError):
        _offline(**over)


def test_offline_nan_vision_rows_are_no_measurement():
    # NaN rows stay 'no measurement' (documented): accepted, finite result, and they really were left out
    d = data()
    b = d.bearing.copy()
    b[10:20] = np.nan
    h1 = _offline(bearing=b)
    h0 = _offline()
    assert np.all(np.isfinite(h1.final.xi)) and np.all(np.isfinite(h1.final.P))
    assert not np.allclose(h1.final.P, h0.final.P, atol=0, rtol=1e-12)
    np.testing.assert_array_equal(h1.final.R, h0.final.R)  # the cascade attitude uses the normal only


# ------------------------------------------------------------- frames that would make the state non-finite


def _tangent(y, var):
    y = np.asarray(y, float) / np.linalg.norm(y)
    return var * (np.eye(3) - np.outer(y, y))


@pytest.mark.parametrize(
    "extra",
    [
        dict(bearing_cov=0.0),
        dict(bearing_cov=1e308),
        dict(bearing_cov=10.0),
        dict(normal_cov=0.0),
        dict(normal_cov=1e308),
        dict(range=1e300),
        dict(range=2e5),
        dict(range=5.0, range_sigma=1e300),
        dict(range_sigma=0.1),
        dict(range_sigma=-1.0),
    ],
    ids=str,
)
def test_degenerate_frame_extras_are_rejected_before_any_state_is_touched(obs, extra):
    """A zero or huge frame covariance, an absurd range or range_sigma, or a range_sigma without a range: a typed
    error when added (they used to be queued and then make every later step non-finite)."""
    d = data()
    k = N_FED
    y, eta = d.bearing[0], d.normal[0]
    kw = {}
    for key, val in extra.items():
        kw[key] = _tangent(y if key == "bearing_cov" else eta, val) if key.endswith("_cov") else val
    before = snapshot(obs)
    with pytest.raises(InputError):
        obs.add_vision(d.t[k], y, eta, **kw)  # newer than the horizon: would be queued
    assert_unchanged(before, obs)
    t, *imu = next_imu()
    assert obs.add_imu(t, *imu) == FusionStatus.ACCEPTED and np.all(np.isfinite(obs.xi))


def test_degenerate_offline_extras_are_rejected():
    from relnav.observers.offline import run_offline

    d = data()
    M = len(d.t_vis)
    for kw in (
        dict(bearing_cov=np.zeros((M, 3, 3))),
        dict(range=np.full(M, 1e300)),
        dict(range=np.full(M, 5.0), range_sigma=np.full(M, 1e300)),
    ):
        with pytest.raises(InputError):
            run_offline(
                ObserverParams.cascade(), d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal, **kw
            )


def _corrupted(obs, field):
    """The observer's packed parameters with ``field`` NaN: every step that reads it is non-finite in the compiled
    code itself (the checks under test are compiled, so they cannot be simulated by patching a Python function)."""
    prm = obs._prm.copy()
    prm[0][field] = np.nan
    return prm


def test_a_frame_that_makes_the_step_non_finite_is_dropped_not_kept(obs, monkeypatch):
    """Whatever passes validation and still makes a step non-finite (here a NaN bearing information ``D``: every
    step with a bearing is non-finite, every other one finite): the frame is dropped and counted (``non_finite``),
    the step is taken without it, and the observer goes on -- it used to keep the frame and refuse every later IMU
    sample."""
    d = data()
    monkeypatch.setattr(obs, "_prm", _corrupted(obs, "D"))
    k = N_FED
    assert obs.add_vision(d.t[k], d.bearing[0]) == FusionStatus.QUEUED
    for j in range(k, k + 5):
        assert obs.add_imu(d.t[j], d.omega_B[j], d.a_B[j], d.omega_T[j], d.a_T[j]) == FusionStatus.ACCEPTED
    assert obs.t == d.t[k + 4] and np.all(np.isfinite(obs.P))
    assert obs.status.rejected["non_finite"] == 1 and d.t[k] not in obs._vis


def test_a_refused_imu_sample_is_not_stored(obs, monkeypatch):
    """An IMU sample whose step is non-finite (here: a NaN velocity process noise) is an InputError and leaves the
    observer as it was: the same sample can be given again (it used to be stored anyway, and then refused as "not
    after the previous sample")."""
    before = snapshot(obs)
    t, *imu = next_imu()
    monkeypatch.setattr(obs, "_prm", _corrupted(obs, "s_v"))
    with pytest.raises(InputError, match="non-finite"):
        obs.add_imu(t, *imu)
    assert_unchanged(before, obs)
    monkeypatch.undo()
    assert obs.add_imu(t, *imu) == FusionStatus.ACCEPTED and obs.t == t


@pytest.mark.parametrize("split", [False, True])
def test_a_refused_imu_sample_is_not_stored_on_either_clock(split, monkeypatch):
    """The same on the separate-clock calls (``add_imu_uav`` then ``add_imu_target``, the live bridge's path): the
    refused target sample is not kept, the UAV one is, and the target sample given again is fused."""
    obs = fed_observer()
    t, wB, aB, wT, aT = next_imu()
    assert obs.add_imu_uav(t, wB, aB) == FusionStatus.ACCEPTED
    before = snapshot(obs)
    monkeypatch.setattr(obs, "_prm", _corrupted(obs, "s_v"))
    with pytest.raises(InputError, match="non-finite"):
        obs.add_imu_target(t, wT, aT)
    assert_unchanged(before, obs)
    monkeypatch.undo()
    if split:  # the next UAV sample first: the target sample then fuses up to t
        t2, wB2, aB2, *_ = next_imu(N_FED + 1)
        obs.add_imu_uav(t2, wB2, aB2)
    assert obs.add_imu_target(t, wT, aT) == FusionStatus.ACCEPTED and obs.t == t


def test_a_new_bearing_replaces_its_old_covariance(obs):
    """Two parts of the same frame: a second bearing replaces the first *with* its covariance (the old covariance is
    not in the new bearing's tangent plane); a normal given later keeps the bearing's covariance."""
    d = data()
    k = N_FED
    y1, y2 = d.bearing[0], d.bearing[0] + np.array([0.3, 0.0, 0.0])
    y2 = y2 / np.linalg.norm(y2)
    obs.add_vision(d.t[k], y1, bearing_cov=_tangent(y1, 1e-6))
    obs.add_vision(d.t[k], y2)
    ev = obs._vis[d.t[k]]
    assert ev[2] is None or np.all(np.isnan(ev[2][3:12]))
    obs.add_vision(d.t[k], y1, bearing_cov=_tangent(y1, 1e-6))
    obs.add_vision(d.t[k], normal=d.normal[0])
    np.testing.assert_allclose(obs._vis[d.t[k]][2][3:12], _tangent(y1, 1e-6).ravel())


@pytest.mark.parametrize("name", ["p0_xi", "p0_v", "p0_theta", "p0_bg", "p0_ba"])
def test_prior_variances_are_bounded(name):
    """A prior some 1e30 times the noise made the Joseph update lose positive definiteness (p0_v = 1e40: a
    negative diagonal and a false sigma_position); such priors are an InputError."""
    from relnav.observers.params import MAX_P0

    ObserverParams.coupled_default(**{name: MAX_P0})
    with pytest.raises(InputError, match=name):
        ObserverParams.coupled_default(**{name: 1e40})


def test_an_imu_caused_failure_keeps_the_vision_sample(obs, monkeypatch):
    """When the step fails with and without the vision sample at its time, the IMU is the cause: the call is
    refused and the queued vision sample is kept, not counted as ``non_finite``."""
    d = data()
    k = N_FED
    assert obs.add_vision(d.t[k], d.bearing[0]) == FusionStatus.QUEUED
    before = snapshot(obs)
    monkeypatch.setattr(obs, "_prm", _corrupted(obs, "s_v"))
    with pytest.raises(InputError, match="non-finite"):
        obs.add_imu(d.t[k], d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
    assert_unchanged(before, obs)
    assert d.t[k] in obs._vis and obs.status.rejected["non_finite"] == 0


def test_the_finite_check_covers_the_attitude_covariance():
    """``kernel._finite`` (the streaming step's acceptance test) also looks at ``P_att``, ``ups`` and ``P_bg``: a
    NaN ``P_att`` drives the normal's gain with ``kalman_attitude`` and would make every later normal look bad."""
    from relnav.observers import kernel
    from relnav.observers.core import initial_state
    from relnav.observers.layout import pack_states

    p = ObserverParams.cascade(kalman_attitude=True)
    rec = pack_states(initial_state(p, 0.0), p.n)
    assert kernel._finite(rec[0], p.n)
    for field in ("P_att", "ups", "P_bg"):
        bad = rec.copy()
        bad[0][field][0, 0] = np.nan
        assert not kernel._finite(bad[0], p.n), field


@pytest.mark.parametrize(
    "name",
    [
        "normal_noise",
        "bearing_noise",
        "gate_bearing_noise",
        "gyro_noise_density",
        "s_xi",
        "s_v",
        "s_theta",
        "s_theta_adapt",
        "s_bg",
        "s_ba",
        "range_sigma",
        "attitude_noise_tau",
        "D",
        "gamma_floor",
        "init_range",
    ],
)
def test_absurd_noise_figures_are_rejected(name):
    """A noise figure of 1e300 used to be accepted and then made every step non-finite (every sample refused)."""
    with pytest.raises(InputError, match=name):
        ObserverParams.cascade(**{name: 1e300})
    if name == "bearing_noise":  # and one so small that (|xi| sigma)^2 underflows
        with pytest.raises(InputError, match=name):
            ObserverParams.cascade(bearing_noise=1e-300)
