"""PE pv (the paper's Lemma 2 condition on the bearings) is not sufficient for the range: without relative
acceleration the scaled trajectory gives the same bearings.

The unforced error dynamics of ``(xi, v)`` are those of the true state when the relative acceleration is zero, and
the output ``pi_y xi`` vanishes on the true state, so ``(l xi, l v)`` is unobservable on a straight pass at constant
velocity even though the bearing turns and ``(1/delta) int pi_y >= mu I`` holds.  ``pe_pv_v``, the Schur complement
of the position block of the windowed Gramian of ``(xi, v)`` against the velocity, is 0 there; the streaming
observers report it as ``status.observable.range_scale`` (docs/excitation.md).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from relnav import CascadeObserver
from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams
from relnav.sim import scenarios
from relnav.sim.trajectory import BodyMotion, Signal

PASS = BodyMotion(p0=(-10.0, 3.0, -4.0), v0=(2.0, 0.0, 0.0))  # 2 m/s past the pad, 4 m up, 3 m aside
WEAVE = dataclasses.replace(PASS, osc_y=Signal(amp=(1.5,), freq=(1.0,)))  # the same with a 1.5 m lateral weave


def _data(uav: BodyMotion):
    # the paper's rolling platform (PE eta: the attitude converges), fixed in space; noise-free
    return dataclasses.replace(scenarios.get("paper-cascade"), uav=uav, duration=10.0).simulate(0)


@pytest.mark.parametrize("observer", ["cascade", "coupled"])
def test_range_error_persists_on_a_constant_velocity_pass(observer: str) -> None:
    """Started with the range 30 % long (position and velocity scaled by 1.3, the true attitude), the observer keeps
    exactly that error on the straight pass (measured 0.300 at 10 s, both observers), while with the lateral weave
    it converges (measured 0.048 and -0.051 at 10 s): non-convergence without the excitation the range needs."""
    p = ObserverParams.cascade() if observer == "cascade" else ObserverParams.coupled_default()
    end = {}
    for name, uav in (("pass", PASS), ("weave", WEAVE)):
        d = _data(uav)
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
            xi0=1.3 * d.xi[0],
            v0=1.3 * d.v[0],
            record_every=10,
        )
        xi = d.xi[::10][: len(h.t)]
        end[name] = float(np.linalg.norm(h.xi[-1]) / np.linalg.norm(xi[-1]) - 1.0)
    assert abs(end["pass"] - 0.3) < 0.01, end
    assert abs(end["weave"]) < 0.1, end


def test_status_range_scale_on_the_pass() -> None:
    """The streaming status over the pass: PE pv holds in the middle windows (``observable.range`` True) but
    ``observable.range_scale`` is False; with the weave ``range_scale`` is True wherever PE pv holds (from 6 s)."""
    seen = {}
    for name, uav in (("pass", PASS), ("weave", WEAVE)):
        d = _data(uav)
        o = CascadeObserver(R0=d.R[0], xi0=d.xi[0], v0=d.v[0], excitation_window=5.0)
        iv, flags = 0, []
        for k in range(len(d.t)):
            o.add_imu(d.t[k], d.omega_B[k], d.a_B[k], d.omega_T[k], d.a_T[k])
            while iv < len(d.t_vis) and d.t_vis[iv] <= d.t[k]:
                o.add_vision(d.t_vis[iv], bearing=d.bearing[iv], normal=d.normal[iv])
                iv += 1
            if k % 100 == 0 and d.t[k] >= 5.0:
                ob = o.status.observable
                flags.append((ob.range, ob.range_scale))
        seen[name] = flags
    assert any(r for r, _ in seen["pass"]) and not any(s for _, s in seen["pass"]), seen["pass"]
    assert any(r for r, _ in seen["weave"]) and all(s == r for r, s in seen["weave"]), seen["weave"]
