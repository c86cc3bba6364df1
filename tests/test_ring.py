"""The streaming buffers in arrays and their compiled loop (``relnav.observers.ring``, issue 27 item 8).

The compiled bookkeeping must not change a single bit of what the observers compute: the one-call fast path
against the general path, small buffers that compact and grow against the defaults, the compiled first-order
hold against its Python twin, and a refused replay that must put back exactly what it replaced.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest

from relnav import CascadeObserver, CoupledObserver, FusionStatus, InputError
from relnav.lie import exp_so3
from relnav.observers import ring
from relnav.observers.replay import replay
from relnav.sim import scenarios
from relnav.sim.noise import preset
from relnav.sim.sensors import SensorConfig

R_ERR = exp_so3(np.array([0.3, -0.2, 0.25]))


@functools.lru_cache(maxsize=None)
def _async_data(seed: int = 3):
    """Separate clocks (400 Hz UAV, 100 Hz target with link delay), vision late by U(0, 0.3) s, consumer IMUs."""
    sc = scenarios.get("paper-cascade")
    sensors = SensorConfig(
        imu_rate=400.0,
        target_imu_rate=100.0,
        imu_jitter=5e-4,
        target_link_delay=0.05,
        vision_latency=(0.0, 0.3),
        bearing_noise=0.003,
        normal_noise=0.003,
        uav_imu=preset("consumer"),
        target_imu=preset("consumer"),
    )
    return dataclasses.replace(sc, duration=5.0, sensors=sensors).simulate(seed)


class _GeneralPathOnly(CascadeObserver):
    """Every call on the general (Python-driven) path: the fast path never applies."""

    def _sync(self) -> None:
        super()._sync()
        self._fast = False


class _GeneralPathOnlyCoupled(CoupledObserver):
    def _sync(self) -> None:
        super()._sync()
        self._fast = False


def _tiny(obs):
    """Start the buffers at two slots each, so that every few calls compact or grow them."""
    obs._snaps.__init__(obs._ix, 2)
    obs._uav.S = np.empty((2, 7))
    obs._tgt.S = np.empty((2, 7))
    obs._snaps.on_grow = obs._take_buffers
    obs._take_buffers()
    return obs


def _run(obs, d):
    t_T = d.t if d.t_T is None else d.t_T
    r = replay(
        obs,
        d.t,
        d.omega_B,
        d.a_B,
        t_T,
        d.omega_T,
        d.a_T,
        d.t_vis,
        d.bearing,
        d.normal,
        t_tgt_arrival=d.t_T_arrival,
        t_vis_arrival=d.t_vis_arrival,
    )
    return r


def _assert_same(a, b):
    assert np.array_equal(a.t, b.t)
    for f in ("R", "xi", "v", "P_diag"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.vision_status == b.vision_status


@pytest.mark.parametrize("coupled", [False, True], ids=["cascade", "coupled"])
def test_fast_path_general_path_and_small_buffers_agree_to_the_bit(coupled):
    """The same asynchronous, late, noisy streams through (1) the default observer, (2) one whose every call takes
    the general path, (3) one whose buffers start at two slots (compacted and grown over and over): the final
    estimate at every UAV time and every vision status are identical, bit for bit."""
    d = _async_data()
    cls, general = (CoupledObserver, _GeneralPathOnlyCoupled) if coupled else (CascadeObserver, _GeneralPathOnly)
    kw = dict(R0=R_ERR @ d.R[0], xi0=d.xi[0] + 1.0, v0=d.v[0])
    ref = _run(cls(**kw), d)
    n_late = sum(s is FusionStatus.FUSED for s in ref.vision_status)
    assert n_late > len(d.t_vis) // 2  # really late: replays happened
    _assert_same(ref, _run(general(**kw), d))
    small = _tiny(cls(**kw))
    _assert_same(ref, _run(small, d))
    assert small._snaps.shifted > 0 and len(small._snaps.RT) > 2  # it did compact and grow


def test_hold_twins_agree_to_the_bit():
    """The compiled first-order hold (``ring._hold``) and the Python one (``ImuBuffer.at``) on random streams, at
    sample times, between them, before the first and beyond the last sample."""
    rng = np.random.default_rng(7)
    ix = ring.new_index()
    buf = ring.ImuBuffer(ix, ring.IX_ULO, ring.IX_UHI, cap=4)
    t = np.cumsum(rng.uniform(1e-3, 1e-2, 50))
    for k in range(len(t)):
        buf.append(float(t[k]), tuple(rng.normal(size=6).tolist()))
    buf.drop_before(float(t[5]))  # lo > 0: the hold must honour the window
    out = np.empty((4, 3))
    queries = np.concatenate([t, t[:-1] + np.diff(t) * rng.uniform(size=len(t) - 1), [t[0] - 1.0, t[-1] + 1.0]])
    for q in queries.tolist():
        ring._hold(buf.S, int(ix[ring.IX_ULO]), int(ix[ring.IX_UHI]), q, out, 2)
        assert out[2:].ravel().tolist() == list(buf.at(q)), q


def test_pruning_keeps_max_delay_and_one_sample_before():
    """After every call the snapshots span at least ``max_delay`` (so a sample that late still finds its place)
    and each IMU stream keeps one sample at or before the oldest snapshot (for the hold), no more."""
    d = _async_data()
    obs = CascadeObserver(max_delay=0.2)
    t_T = d.t_T
    j = 0
    for k in range(len(d.t)):
        obs.add_imu_uav(d.t[k], d.omega_B[k], d.a_B[k])
        while j < len(t_T) and t_T[j] <= d.t[k]:
            obs.add_imu_target(t_T[j], d.omega_T[j], d.a_T[j])
            j += 1
        if obs._snaps and obs._snaps.t_last - obs._snaps.t_first > 0.3:
            sn = obs._snaps
            span = sn.t_last - sn.t_first
            # the oldest kept is the last at or before newest - max_delay: span >= max_delay, < max_delay + one step
            assert 0.2 <= span < 0.2 + 0.02, span
            for buf in (obs._uav, obs._tgt):
                ts = buf.times()
                assert ts[0] <= sn.t_first and (len(ts) == 1 or ts[1] > sn.t_first)


@pytest.mark.parametrize("at_snapshot", [False, True], ids=["between", "at-a-snapshot"])
def test_a_refused_replay_puts_back_every_snapshot(at_snapshot, monkeypatch):
    """A late vision sample whose replay is not finite (here: a NaN bearing information ``D``, so every step with a
    bearing fails and the step without it too is refused by a NaN process noise) is refused: the buffers hold
    exactly what they held before (every slot, bit for bit), the sample is not kept, and the observer goes on.
    With small buffers the replay first has to make room, which moves the snapshots."""
    d = _async_data()
    obs = _tiny(CascadeObserver(R0=d.R[0], xi0=d.xi[0], v0=d.v[0]))
    for k in range(300):
        obs.add_imu(d.t[k], d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
    sn = obs._snaps
    before = [a[sn.lo : sn.hi].copy() for a in (sn.RT, sn.RI, sn.RN, sn.RPRE, sn.RPOST)]
    t_late = float(d.t[290]) if at_snapshot else float(0.5 * (d.t[290] + d.t[291]))
    bad = obs._prm.copy()
    bad[0]["s_v"] = math.nan
    monkeypatch.setattr(obs, "_prm", bad)
    with pytest.raises(InputError, match="non-finite"):
        obs.add_vision(t_late, d.bearing[0], d.normal[0])
    after = [a[sn.lo : sn.hi] for a in (sn.RT, sn.RI, sn.RN, sn.RPRE, sn.RPOST)]
    for x, y in zip(before, after):
        if x.dtype.names is None:
            assert x.tobytes() == y.tobytes()
        else:  # field by field, NaN equal to NaN (the records' padding bytes are not copied)
            for f in x.dtype.names:
                np.testing.assert_array_equal(x[f], y[f], err_msg=f)
    assert t_late not in obs._vis
    monkeypatch.undo()
    assert obs.add_vision(t_late, d.bearing[0], d.normal[0]) == FusionStatus.FUSED
    obs.add_imu(d.t[300], d.omega_B[300], d.a_B[300], d.omega_T[300], d.a_T[300])
    assert np.all(np.isfinite(obs.P))


def test_the_step_counter_counts_one_step_per_new_time():
    """``IX_STEPS`` (the compiled steps taken): one per synchronous IMU sample; a late frame replays the steps after
    it plus its own time."""
    d = _async_data()
    obs = CascadeObserver()
    for k in range(200):
        obs.add_imu(d.t[k], d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
    s0 = int(obs._ix[ring.IX_STEPS])
    obs.add_imu(d.t[200], d.omega_B[200], d.a_B[200], d.omega_T[200], d.a_T[200])
    assert int(obs._ix[ring.IX_STEPS]) - s0 == 1
    s0 = int(obs._ix[ring.IX_STEPS])
    t_late = float(0.5 * (d.t[195] + d.t[196]))  # between the samples 195 and 196: replays 196..200 and itself
    assert obs.add_vision(t_late, d.bearing[0]) == FusionStatus.FUSED
    assert int(obs._ix[ring.IX_STEPS]) - s0 == 6


def test_trimmed_buffer_drops_the_vision_before_it():
    """With ``max_snapshots`` trimming the buffer short of ``max_delay``, the vision samples before the oldest
    snapshot kept must go with it (they can no longer be fused): kept, they filled ``max_vision_buffer`` and in-time
    frames were refused as ``buffer_full`` (found by a differential review against the Python bookkeeping)."""
    Z, G = [0.0, 0.0, 0.0], [0.0, 0.0, -9.81]
    obs = CascadeObserver(max_delay=0.5, max_snapshots=16, max_vision_buffer=16)
    statuses = []
    for k in range(400):
        t = k / 1000
        obs.add_imu(t, Z, G, Z, G)
        if k % 10 == 5:
            statuses.append(obs.add_vision(t, [0.0, 0.0, 1.0]))
    st = obs.status
    assert st.rejected["buffer_full"] == 0 and all(s is FusionStatus.FUSED for s in statuses)
    assert st.n_fused_bearing == len(statuses) == 40 and st.buffer_vision <= 2


@pytest.mark.parametrize("call", ["add_imu", "add_imu_uav"])
def test_a_raising_callback_leaves_the_sample_in_and_its_time_taken(call):
    """If ``on_final`` raises inside a call, the sample is already fused: the same time given again is refused as
    not after the previous sample (the fast path's copies of the newest times are set before the callbacks)."""
    Z, G = [0.0, 0.0, 0.0], [0.0, 0.0, -9.81]
    obs = CascadeObserver(max_delay=0.01)
    for k in range(20):
        obs.add_imu(k / 1000, Z, G, Z, G)
    fired = []

    def once(t, rec):
        if not fired:
            fired.append(t)
            raise RuntimeError("a callback failed")

    if call == "add_imu_uav":  # the target first: the UAV sample then moves the horizon (and the pruning)
        obs.add_imu_target(0.020, Z, G)
    obs.on_final = once
    args = (Z, G, Z, G) if call == "add_imu" else (Z, G)
    with pytest.raises(RuntimeError):
        getattr(obs, call)(0.020, *args)
    with pytest.raises(InputError, match="not after the previous sample"):
        getattr(obs, call)(0.020, *args)
    uav = obs._uav.times()
    assert np.all(np.diff(uav) > 0)
