"""The random scenario bank: one seed, one realistic :class:`~relnav.sim.scenarios.Scenario` (issue 26).

:func:`random_scenario` draws a platform (a ship in sea state 0-5, a truck, a rover, a static or rocking pad), a UAV
path relative to it (hover, straight passes, descents, spirals, figure-eights, circles with the heading held or
along the velocity, aggressive manoeuvres), sensors (consumer or tactical IMUs, vision 5-60 Hz with latency,
dropouts, outliers, a range limit on the normal) and an initial-error distribution (small to uniform on SO(3)).
Distributions, seed ranges and examples: ``docs/scenario-bank.md``.

Seeds: :data:`DEV_SEEDS` (0-99,999) are for development -- choosing gains and thresholds; seeds from
:data:`TEST_SEED0` (1,000,000) are the test range, for reporting only.  Each draw is a pure function of the seed
(independent :class:`numpy.random.SeedSequence` children per part, so forcing ``platform`` or ``sensors`` keeps
the other parts of the draw), and what was drawn is in ``Scenario.tags``.  The bank does not select draws for
observability: the benchmarks judge that.  Any draw can be written with :func:`~relnav.sim.scenarios.scenario_to_toml`
and replayed.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from ..errors import InputError
from .scenarios import InitialError, Scenario
from .sensors import ImuNoise, SensorConfig, relative_truth
from .trajectory import BodyMotion, Path, Segment, Signal

Rng = np.random.Generator
DEG = math.pi / 180.0
G = 9.81

#: development seeds: choose gains and thresholds on these
DEV_SEEDS = range(0, 100_000)
#: first seed of the test range (reporting only; never tune on it)
TEST_SEED0 = 1_000_000
#: version of the bank's distributions, recorded in the tags (a seed means the same scenario within a version)
BANK_VERSION = 1

PLATFORMS = ("ship", "truck", "rover", "static")
UAV_PATHS = ("hover", "straight", "descent", "spiral", "figure8", "circle_hold", "circle_velocity", "aggressive")
SENSOR_CLASSES = ("consumer", "tactical")
INITIAL_LEVELS = ("small", "moderate", "large", "uniform")

#: range limits of the UAV from the pad centre [m] and the least height above the pad [m]
RANGE_LIMITS = (2.0, 40.0)
MIN_HEIGHT = 1.5

#: ship motion per sea state 0-5 (WMO code; significant wave height 0-0.1, ..., 2.5-4 m): amplitude ranges of the
#: deck's roll [deg], pitch [deg], heave [m] and wave-induced yaw [deg], and the wave peak frequency [rad/s]
SEA_STATES: dict[int, dict[str, tuple[float, float]]] = {
    0: {"roll": (0.0, 0.3), "pitch": (0.0, 0.15), "heave": (0.0, 0.03), "yaw": (0.0, 0.2), "peak": (1.2, 2.0)},
    1: {"roll": (0.3, 1.0), "pitch": (0.1, 0.5), "heave": (0.03, 0.1), "yaw": (0.1, 0.5), "peak": (1.0, 1.6)},
    2: {"roll": (1.0, 2.5), "pitch": (0.4, 1.0), "heave": (0.1, 0.3), "yaw": (0.3, 1.0), "peak": (0.8, 1.3)},
    3: {"roll": (2.0, 5.0), "pitch": (0.8, 2.0), "heave": (0.3, 0.7), "yaw": (0.5, 1.5), "peak": (0.65, 1.0)},
    4: {"roll": (3.0, 8.0), "pitch": (1.2, 3.0), "heave": (0.5, 1.2), "yaw": (0.8, 2.0), "peak": (0.55, 0.85)},
    5: {"roll": (5.0, 12.0), "pitch": (2.0, 5.0), "heave": (0.8, 2.0), "yaw": (1.0, 3.0), "peak": (0.45, 0.7)},
}

#: IMU figures per class, log-uniform in each range: white-noise densities (gyro rad/s/sqrt(Hz), accel
#: m/s^2/sqrt(Hz)), turn-on bias std per axis (rad/s, m/s^2) and bias random walks (rad/s^2/sqrt(Hz), m/s^3/sqrt(Hz)).
#: They bracket the presets of :mod:`relnav.sim.noise` (consumer: BMI088 densities 2.4e-4 / 1.7e-3, turn-on up to its
#: uncalibrated 1 deg/s and 20 mg; tactical: ADIS16495 3.5e-5 / 1.3e-4).
IMU_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "consumer": {
        "gyro_density": (1.2e-4, 6e-4),
        "accel_density": (1e-3, 4e-3),
        "gyro_bias": (2e-4, 1.75e-2),
        "accel_bias": (5e-3, 0.2),
        "gyro_bias_rw": (1e-5, 2e-4),
        "accel_bias_rw": (1e-4, 2e-3),
    },
    "tactical": {
        "gyro_density": (1.5e-5, 8e-5),
        "accel_density": (5e-5, 3e-4),
        "gyro_bias": (3e-6, 3.5e-4),
        "accel_bias": (3e-4, 1e-2),
        "gyro_bias_rw": (2e-7, 5e-6),
        "accel_bias_rw": (2e-6, 5e-5),
    },
}

#: initial-error levels: total attitude angle [deg] and position error [m] ranges (uniform: attitude on SO(3))
INITIAL_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "small": {"angle": (1.0, 5.0), "xi": (0.1, 0.5), "v": (0.05, 0.3)},
    "moderate": {"angle": (5.0, 30.0), "xi": (0.5, 2.0), "v": (0.3, 1.0)},
    "large": {"angle": (30.0, 120.0), "xi": (2.0, 6.0), "v": (1.0, 3.0)},
    "uniform": {"angle": (0.0, 180.0), "xi": (1.0, 6.0), "v": (0.5, 3.0)},
}


# ----------------------------------------------------------------------------------------------- helpers


def _f(x: Any) -> float:
    return float(x)


def _loguniform(rng: Rng, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _spectrum_signal(rng: Rng, amp: float, centre: float, k: int = 4, spread: float = 0.18) -> Signal:
    """A sum of ``k`` sinusoids around ``centre`` [rad/s] weighted by a Pierson-Moskowitz shape
    ``S(w) = (wc/w)^5 exp(-1.25 (wc/w)^4)``, random phases, scaled so that ``sqrt(sum a_k^2) = amp``
    (``amp / sqrt(2)`` is the RMS)."""
    if amp <= 0:
        return Signal()
    w = centre * np.exp(rng.normal(0.0, spread, size=k))
    S = (centre / w) ** 5 * np.exp(-1.25 * (centre / w) ** 4)
    a = np.sqrt(S)
    a *= amp / np.sqrt(np.sum(a * a))
    phase = rng.uniform(0.0, 2.0 * np.pi, size=k)
    return Signal(amp=tuple(_f(x) for x in a), freq=tuple(_f(x) for x in w), phase=tuple(_f(x) for x in phase))


def _band_signal(rng: Rng, rms: float, band_hz: tuple[float, float], k: int = 3) -> Signal:
    """Vibration: ``k`` sinusoids uniform in ``band_hz`` with a total RMS ``rms``."""
    if rms <= 0:
        return Signal()
    w = 2.0 * np.pi * rng.uniform(*band_hz, size=k)
    a = rng.uniform(0.5, 1.0, size=k)
    a *= rms * np.sqrt(2.0) / np.sqrt(np.sum(a * a))
    phase = rng.uniform(0.0, 2.0 * np.pi, size=k)
    return Signal(amp=tuple(_f(x) for x in a), freq=tuple(_f(x) for x in w), phase=tuple(_f(x) for x in phase))


def _add(*sigs: Signal, offset: float = 0.0, rate: float = 0.0) -> Signal:
    """The sum of signals (terms concatenated), plus an offset and a rate."""
    amp = tuple(a for s in sigs for a in s.amp)
    freq = tuple(a for s in sigs for a in s.freq)
    phase = tuple(a for s in sigs for a in s.phase)
    off = offset + sum(s.offset for s in sigs)
    rt = rate + sum(s.rate for s in sigs)
    return Signal(offset=_f(off), rate=_f(rt), amp=amp, freq=freq, phase=phase)


# ----------------------------------------------------------------------------------------------- platforms


def _ship(rng: Rng, duration: float) -> tuple[BodyMotion, dict[str, Any]]:
    """A ship's deck: roll, pitch, heave and wave yaw as sea spectra, surge/sway, slow forward speed, course
    and speed changes (path segments)."""
    ss = int(rng.integers(0, 6))
    tab = SEA_STATES[ss]
    peak = rng.uniform(*tab["peak"])
    roll_w = rng.uniform(0.4, 1.0)  # the hull's natural roll frequency (period 6-16 s)
    roll = _spectrum_signal(rng, rng.uniform(*tab["roll"]) * DEG, 0.5 * (roll_w + peak))
    pitch = _spectrum_signal(rng, rng.uniform(*tab["pitch"]) * DEG, peak)
    heave_amp = rng.uniform(*tab["heave"])
    heave = _spectrum_signal(rng, heave_amp, peak)
    yaw = _spectrum_signal(rng, rng.uniform(*tab["yaw"]) * DEG, peak, k=3)
    surge = _spectrum_signal(rng, 0.3 * heave_amp * rng.uniform(0.2, 1.0), peak, k=2)
    sway = _spectrum_signal(rng, 0.5 * heave_amp * rng.uniform(0.2, 1.0), peak, k=2)
    speed = 0.0 if rng.random() < 0.2 else rng.uniform(1.0, 8.0)
    segs: list[Segment] = []
    t, s = 0.0, speed
    while t < duration:
        d = rng.uniform(10.0, 40.0)
        r = 0.0 if rng.random() < 0.5 else rng.choice([-1.0, 1.0]) * rng.uniform(0.01, 0.05)
        if speed > 0 and rng.random() < 0.3:
            s = float(np.clip(s * rng.uniform(0.7, 1.3), 0.5, 9.0))
        segs.append(Segment(duration=_f(d), speed=_f(s), yaw_rate=_f(r), ramp=_f(min(d, rng.uniform(3.0, 10.0)))))
        t += d
    path = Path(heading0=_f(rng.uniform(0, 2 * np.pi)), speed0=_f(speed), segments=tuple(segs))
    tgt = BodyMotion(
        osc_x=surge, osc_y=sway, osc_z=heave, roll=roll, pitch=pitch, yaw=yaw, path=path, yaw_follows_heading=True
    )
    return tgt, {"sea_state": ss, "platform_speed": _f(speed)}


def _truck(rng: Rng, duration: float) -> tuple[BodyMotion, dict[str, Any]]:
    """A truck: speed changes, braking (sometimes to a stop), lane changes, curves, body roll/pitch and road
    vibration in 3-12 Hz (heave 0.1-0.5 mm RMS, roll/pitch 0.02-0.1 deg RMS)."""
    speed = rng.uniform(3.0, 25.0)
    segs: list[Segment] = []
    t, s, events = 0.0, speed, []
    while t < duration:
        ev = rng.choice(["cruise", "speed", "lane", "curve", "brake"], p=[0.25, 0.2, 0.25, 0.15, 0.15])
        events.append(str(ev))
        if ev == "cruise":
            new = [Segment(duration=_f(rng.uniform(4.0, 20.0)), speed=_f(s))]
        elif ev == "speed":
            s = float(rng.uniform(max(2.0, s - 8.0), min(30.0, s + 8.0)))
            ramp = rng.uniform(3.0, 10.0)
            new = [Segment(duration=_f(ramp + rng.uniform(1.0, 8.0)), speed=_f(s), ramp=_f(ramp))]
        elif ev == "lane":  # yaw rate +r then -r then 0: a lateral offset of about a lane
            T = rng.uniform(1.5, 3.0)
            r = rng.choice([-1.0, 1.0]) * 3.5 / max(s, 2.0) / T
            new = [
                Segment(duration=_f(T), speed=_f(s), yaw_rate=_f(r)),
                Segment(duration=_f(2 * T), speed=_f(s), yaw_rate=_f(-r)),
                Segment(duration=_f(T), speed=_f(s), yaw_rate=0.0),
            ]
        elif ev == "curve":
            rho = max(rng.uniform(50.0, 400.0), s * s / 2.5)  # lateral acceleration at most 2.5 m/s^2
            r = rng.choice([-1.0, 1.0]) * s / rho
            ramp = rng.uniform(2.0, 4.0)
            new = [
                Segment(duration=_f(ramp + rng.uniform(3.0, 15.0)), speed=_f(s), yaw_rate=_f(r), ramp=_f(ramp)),
                Segment(duration=_f(ramp), speed=_f(s), yaw_rate=0.0),
            ]
        else:  # braking, to a lower speed or to a stop, then driving off
            stop = rng.random() < 0.3
            s_low = 0.0 if stop else float(rng.uniform(0.3, 0.8) * s)
            ramp = max(2.0, (s - s_low) / rng.uniform(1.0, 3.0))  # mean deceleration 1-3 m/s^2
            s = float(rng.uniform(3.0, 20.0)) if stop else s_low
            new = [Segment(duration=_f(ramp + rng.uniform(1.0, 8.0)), speed=_f(s_low), ramp=_f(ramp))]
            if stop:
                ramp = max(3.0, s / rng.uniform(1.0, 2.5))  # driving off at a mean 1-2.5 m/s^2
                new.append(Segment(duration=_f(ramp + rng.uniform(1.0, 5.0)), speed=_f(s), ramp=_f(ramp)))
        segs += new
        t += sum(x.duration for x in new)
    path = Path(heading0=_f(rng.uniform(0, 2 * np.pi)), speed0=_f(speed), segments=tuple(segs))
    roll = _add(_spectrum_signal(rng, rng.uniform(0.2, 1.0) * DEG, rng.uniform(1.9, 3.2), k=2))
    roll = _add(roll, _band_signal(rng, rng.uniform(0.02, 0.1) * DEG, (3.0, 12.0)))
    pitch = _add(
        _spectrum_signal(rng, rng.uniform(0.2, 0.8) * DEG, rng.uniform(2.0, 3.5), k=2),
        _band_signal(rng, rng.uniform(0.02, 0.1) * DEG, (3.0, 12.0)),
    )
    heave = _add(
        _spectrum_signal(rng, rng.uniform(0.003, 0.02), rng.uniform(3.0, 6.0), k=2),
        _band_signal(rng, rng.uniform(0.0001, 0.0005), (3.0, 12.0)),
    )
    tgt = BodyMotion(osc_z=heave, roll=roll, pitch=pitch, path=path, yaw_follows_heading=True)
    return tgt, {"platform_speed": _f(speed), "events": ",".join(events)}


def _rover(rng: Rng, duration: float) -> tuple[BodyMotion, dict[str, Any]]:
    """A ground rover: curves with speed changes, stops, turning on the spot, terrain roll/pitch/heave."""
    speed = rng.uniform(0.3, 3.0)
    segs: list[Segment] = []
    t, s, events = 0.0, speed, []
    while t < duration:
        ev = rng.choice(["straight", "curve", "stop", "spot_turn", "speed"], p=[0.2, 0.35, 0.15, 0.15, 0.15])
        events.append(str(ev))
        if ev == "straight":
            new = [Segment(duration=_f(rng.uniform(3.0, 12.0)), speed=_f(s), ramp=_f(rng.uniform(0.5, 2.0)))]
        elif ev == "curve":  # curves come with speed changes
            s = float(rng.uniform(0.3, 3.0))
            r = rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 0.5)
            new = [
                Segment(
                    duration=_f(rng.uniform(4.0, 15.0)), speed=_f(s), yaw_rate=_f(r), ramp=_f(rng.uniform(1.0, 3.0))
                )
            ]
        elif ev == "speed":
            s = float(rng.uniform(0.3, 3.0))
            new = [Segment(duration=_f(rng.uniform(3.0, 8.0)), speed=_f(s), ramp=_f(rng.uniform(1.0, 3.0)))]
        else:  # stop (braking over 1-3 s), maybe turn on the spot, drive off
            new = [Segment(duration=_f(rng.uniform(2.0, 6.0)), speed=0.0, ramp=_f(rng.uniform(1.0, 3.0)))]
            if ev == "spot_turn":
                r = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 1.0)
                new += [
                    Segment(duration=_f(rng.uniform(2.0, 6.0)), yaw_rate=_f(r), ramp=_f(rng.uniform(0.5, 1.5))),
                    Segment(duration=_f(rng.uniform(1.0, 2.0)), yaw_rate=0.0),
                ]
            s = float(rng.uniform(0.3, 3.0))
            new.append(Segment(duration=_f(rng.uniform(2.0, 5.0)), speed=_f(s), ramp=_f(rng.uniform(1.0, 2.0))))
        segs += new
        t += sum(x.duration for x in new)
    path = Path(heading0=_f(rng.uniform(0, 2 * np.pi)), speed0=_f(speed), segments=tuple(segs))
    roll = _add(
        _spectrum_signal(rng, rng.uniform(0.5, 3.0) * DEG, rng.uniform(2.0, 9.0), k=3),
        _band_signal(rng, rng.uniform(0.02, 0.15) * DEG, (4.0, 10.0)),
    )
    pitch = _add(
        _spectrum_signal(rng, rng.uniform(0.5, 3.0) * DEG, rng.uniform(2.0, 9.0), k=3),
        _band_signal(rng, rng.uniform(0.02, 0.15) * DEG, (4.0, 10.0)),
    )
    heave = _spectrum_signal(rng, rng.uniform(0.01, 0.03), rng.uniform(2.0, 6.0), k=2)
    tgt = BodyMotion(osc_z=heave, roll=roll, pitch=pitch, path=path, yaw_follows_heading=True)
    return tgt, {"platform_speed": _f(speed), "events": ",".join(events)}


def _static(rng: Rng, duration: float) -> tuple[BodyMotion, dict[str, Any]]:
    """A pad fixed in space: still (maybe tilted) or rocking on a motion simulator (up to the paper's
    ``omega_T = (-1.5 sin t, 0, 0)``), sometimes also turning about its axis."""
    del duration
    if rng.random() < 0.35:
        tilt = rng.random() < 0.5
        roll = Signal(offset=_f(rng.uniform(-10, 10) * DEG)) if tilt else Signal()
        pitch = Signal(offset=_f(rng.uniform(-10, 10) * DEG)) if tilt else Signal()
        return BodyMotion(roll=roll, pitch=pitch, yaw=Signal(offset=_f(rng.uniform(-np.pi, np.pi)))), {
            "static": "tilted" if tilt else "still"
        }
    amp = _loguniform(rng, 0.05, 1.5)
    w = rng.uniform(0.3, 1.5)
    roll = Signal(amp=(_f(amp),), freq=(_f(w),), phase=(_f(rng.uniform(0, 2 * np.pi)),))
    pitch = Signal()
    if rng.random() < 0.5:
        pitch = Signal(
            amp=(_f(amp * rng.uniform(0.1, 1.0)),), freq=(_f(rng.uniform(0.3, 1.5)),), phase=(_f(rng.uniform(0, 6.28)),)
        )
    rate = 0.0 if rng.random() < 0.8 else rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 0.5)
    yaw = Signal(offset=_f(rng.uniform(-np.pi, np.pi)), rate=_f(rate))
    return BodyMotion(roll=roll, pitch=pitch, yaw=yaw), {"static": "rocking", "rock_amp_rad": _f(amp)}


_PLATFORM = {"ship": _ship, "truck": _truck, "rover": _rover, "static": _static}


# ----------------------------------------------------------------------------------------------- UAV paths


def _tilt(ax: Signal, ay: Signal, yaw0: float) -> tuple[Signal, Signal]:
    """Roll and pitch of a multirotor whose horizontal position moves by ``ax, ay`` (sums of sinusoids) with
    its yaw near ``yaw0``: the small-angle thrust model ``pitch = -a_bx / g``, ``roll = a_by / g`` with
    ``a_b = Rz(-yaw0) a`` (the acceleration of ``A sin(wt + phi)`` is ``-A w^2 sin(wt + phi)``)."""
    c, s = math.cos(yaw0), math.sin(yaw0)
    amp_r, amp_p, freq, phase = [], [], [], []
    for sig, (ex, ey) in ((ax, (1.0, 0.0)), (ay, (0.0, 1.0))):
        for a, w, ph in zip(sig.amp, sig.freq, sig.phase):
            acc = -a * w * w  # coefficient of sin(w t + ph) in the acceleration along e
            abx, aby = c * ex * acc + s * ey * acc, -s * ex * acc + c * ey * acc
            amp_p.append(_f(-abx / G))
            amp_r.append(_f(aby / G))
            freq.append(_f(w))
            phase.append(_f(ph))
    return (
        Signal(amp=tuple(amp_r), freq=tuple(freq), phase=tuple(phase)),
        Signal(amp=tuple(amp_p), freq=tuple(freq), phase=tuple(phase)),
    )


def _peak_acc(*sigs: Signal) -> float:
    """An upper bound of the acceleration of a sum of sinusoids: ``sum |a| w^2``."""
    return float(sum(abs(a) * w * w for sig in sigs for a, w in zip(sig.amp, sig.freq)))


def _limit(x: Signal, y: Signal, a_max: float) -> tuple[Signal, Signal]:
    """``x, y`` with their sinusoids scaled so that :func:`_peak_acc` is at most ``a_max``."""
    k = min(1.0, a_max / max(_peak_acc(x, y), 1e-300))
    if k == 1.0:
        return x, y
    return tuple(dataclasses.replace(sig, amp=tuple(_f(a * k) for a in sig.amp)) for sig in (x, y))  # type: ignore[return-value]


def _circle_tilt(r: float, w: float, phase: float, yaw0: float) -> tuple[Signal, Signal]:
    """:func:`_tilt` of the circle ``r (cos(wt + phase), sin(wt + phase))`` (heading held at ``yaw0``)."""
    ax = Signal(amp=(r,), freq=(w,), phase=(phase + np.pi / 2,))
    ay = Signal(amp=(r,), freq=(w,), phase=(phase,))
    return _tilt(ax, ay, yaw0)


def _uav(rng: Rng, kind: str, duration: float, tgt: BodyMotion) -> tuple[BodyMotion, dict[str, Any]]:
    """The UAV's motion: the pad's translation (its path, when it has one) plus a relative pattern of ``kind``."""
    moving = tgt.path.active
    h0 = rng.uniform(3.0, 20.0)
    descend = kind in ("descent", "spiral") or (kind.startswith("circle") and rng.random() < 0.35)
    vz = 0.0
    if descend:
        h0 = rng.uniform(8.0, 25.0)
        vz = (h0 - rng.uniform(2.5, 5.0)) / duration  # z down: > 0 descends
    yaw_mode = "velocity" if kind in ("circle_velocity",) else ("pad" if moving and rng.random() < 0.5 else "held")
    if kind == "spiral" and rng.random() < 0.5:
        yaw_mode = "velocity"
    yaw0 = _f(rng.uniform(-np.pi, np.pi))
    if yaw_mode == "pad":
        yaw0 = _f(rng.uniform(-0.5, 0.5))  # relative to the pad's heading
    kw: dict[str, Any] = {}
    ox = oy = oz = Signal()
    tilt_r = tilt_p = Signal()
    off = rng.uniform(-8.0, 8.0, size=2) if kind in ("hover", "descent", "aggressive") else np.zeros(2)
    if kind in ("hover", "descent"):
        off *= 0.5 if kind == "descent" else 1.0
        ox = _spectrum_signal(rng, rng.uniform(0.05, 0.5), rng.uniform(0.3, 1.5), k=2)
        oy = _spectrum_signal(rng, rng.uniform(0.05, 0.5), rng.uniform(0.3, 1.5), k=2)
        oz = _spectrum_signal(rng, rng.uniform(0.02, 0.3), rng.uniform(0.3, 1.5), k=2)
    elif kind == "straight":  # back-and-forth passes over the pad
        th, A = rng.uniform(0, np.pi), rng.uniform(5.0, 20.0)
        w = rng.uniform(1.0, 6.0) / A
        ph = rng.uniform(0, 2 * np.pi)
        lat = rng.uniform(-3.0, 3.0)
        ox = Signal(offset=_f(-lat * math.sin(th)), amp=(_f(A * math.cos(th)),), freq=(_f(w),), phase=(_f(ph),))
        oy = Signal(offset=_f(lat * math.cos(th)), amp=(_f(A * math.sin(th)),), freq=(_f(w),), phase=(_f(ph),))
        if yaw_mode == "held" and rng.random() < 0.5:
            yaw0 = _f(th)  # facing along the pass
    elif kind == "figure8":
        th, A = rng.uniform(0, np.pi), rng.uniform(3.0, 12.0)
        w = rng.uniform(1.0, 5.0) / A
        ph = rng.uniform(0, 2 * np.pi)
        c, s = math.cos(th), math.sin(th)
        amps = ((A * c, -0.5 * A * s), (A * s, 0.5 * A * c))
        ox = Signal(amp=(_f(amps[0][0]), _f(amps[0][1])), freq=(_f(w), _f(2 * w)), phase=(_f(ph), _f(2 * ph)))
        oy = Signal(amp=(_f(amps[1][0]), _f(amps[1][1])), freq=(_f(w), _f(2 * w)), phase=(_f(ph), _f(2 * ph)))
    elif kind == "aggressive":
        ox = _spectrum_signal(rng, rng.uniform(1.0, 4.0), rng.uniform(0.8, 2.0), k=3, spread=0.35)
        oy = _spectrum_signal(rng, rng.uniform(1.0, 4.0), rng.uniform(0.8, 2.0), k=3, spread=0.35)
        oz = _spectrum_signal(rng, rng.uniform(0.5, 2.0), rng.uniform(0.8, 2.0), k=2, spread=0.35)
        h0 = max(h0, 8.0)
    if kind in ("spiral", "circle_hold", "circle_velocity"):
        if kind == "spiral":
            r0, r1 = rng.uniform(6.0, 15.0), rng.uniform(1.0, 3.0)
            kw["circle_radius_rate"] = _f(-(r0 - r1) / duration)
        else:
            r0 = rng.uniform(2.0, 15.0)
        speed = min(rng.uniform(0.5, 6.0), 6.0)
        w = rng.choice([-1.0, 1.0]) * min(speed / r0, 1.0)
        ph = rng.uniform(0, 2 * np.pi)
        kw.update(circle_radius=_f(r0), circle_rate=_f(w), circle_phase=_f(ph))
        if yaw_mode == "velocity":
            yaw0 = _f(ph + math.copysign(np.pi / 2, w))
            tilt_r = Signal(offset=_f(math.copysign(math.atan(r0 * w * w / G), w)))
        else:
            tilt_r, tilt_p = _circle_tilt(r0, w, ph, yaw0)
    if kind in ("hover", "descent", "straight", "figure8", "aggressive"):
        # at most 0.8 g of horizontal acceleration (aggressive), 0.3 g otherwise, and half that vertically
        a_max = (0.8 if kind == "aggressive" else 0.3) * G
        ox, oy = _limit(ox, oy, a_max)
        oz = _limit(oz, Signal(), 0.5 * a_max)[0]
        tilt_r, tilt_p = _tilt(ox, oy, yaw0)
    # turbulence: a small attitude jitter on top
    jr = _spectrum_signal(rng, rng.uniform(0.2, 2.0) * DEG, rng.uniform(1.0, 5.0), k=2)
    jp = _spectrum_signal(rng, rng.uniform(0.2, 2.0) * DEG, rng.uniform(1.0, 5.0), k=2)
    if kind == "aggressive":
        yaw = _add(_spectrum_signal(rng, rng.uniform(30.0, 90.0) * DEG, rng.uniform(0.3, 1.0), k=2), offset=yaw0)
    elif yaw_mode == "velocity":
        yaw = Signal(offset=yaw0, rate=_f(kw["circle_rate"]))
    else:
        yaw = _add(_spectrum_signal(rng, rng.uniform(0.2, 3.0) * DEG, rng.uniform(0.2, 1.0), k=2), offset=yaw0)
    uav = BodyMotion(
        p0=(_f(off[0]), _f(off[1]), _f(-h0)),
        v0=(0.0, 0.0, _f(vz)),
        osc_x=ox,
        osc_y=oy,
        osc_z=oz,
        roll=_add(tilt_r, jr),
        pitch=_add(tilt_p, jp),
        yaw=yaw,
        path=Path(heading0=tgt.path.heading0, speed0=tgt.path.speed0, segments=tgt.path.segments) if moving else Path(),
        yaw_follows_heading=yaw_mode == "pad" and moving,
        **kw,
    )
    return uav, {"path": kind, "descending": bool(descend), "yaw": yaw_mode}


def _geometry(uav: BodyMotion, tgt: BodyMotion, duration: float) -> tuple[float, float, float]:
    """Least and largest range from the pad centre and least height above the pad over the run (5 Hz)."""
    t = np.linspace(0.0, duration, int(duration * 5) + 1)
    ku, kt = uav.sample(t), tgt.sample(t)
    d = ku.p - kt.p
    rng_ = np.linalg.norm(d, axis=1)
    return float(rng_.min()), float(rng_.max()), float((-d[:, 2]).min())


# ----------------------------------------------------------------------------------------------- sensors


def _imu(rng: Rng, cls: str, biases: bool, walks: bool) -> ImuNoise:
    r = IMU_RANGES[cls]
    kw: dict[str, Any] = {
        "gyro_density": _loguniform(rng, *r["gyro_density"]),
        "accel_density": _loguniform(rng, *r["accel_density"]),
    }
    bg = rng.normal(size=3) * _loguniform(rng, *r["gyro_bias"])
    ba = rng.normal(size=3) * _loguniform(rng, *r["accel_bias"])
    rwg, rwa = _loguniform(rng, *r["gyro_bias_rw"]), _loguniform(rng, *r["accel_bias_rw"])
    if biases:  # drawn in every case (same stream whether on or off), kept only when on
        kw["gyro_bias"] = tuple(_f(x) for x in bg)
        kw["accel_bias"] = tuple(_f(x) for x in ba)
        if walks:
            kw["gyro_bias_rw"], kw["accel_bias_rw"] = _f(rwg), _f(rwa)
    return ImuNoise(**kw)


def _sensors(rng: Rng, cls: str, duration: float) -> tuple[SensorConfig, dict[str, Any]]:
    biases = bool(rng.random() < 0.7)
    walks = bool(rng.random() < 0.8)
    imu_rate = float(rng.choice([100.0, 200.0], p=[0.3, 0.7]))
    uav_imu = _imu(rng, cls, biases, walks)
    tgt_imu = _imu(rng, cls, biases, walks)
    vision_rate = round(_loguniform(rng, 5.0, 60.0), 1)
    kw: dict[str, Any] = {
        "imu_rate": imu_rate,
        "vision_rate": vision_rate,
        "uav_imu": uav_imu,
        "target_imu": tgt_imu,
        "bearing_noise": _loguniform(rng, 0.05, 0.6) * DEG,
        "normal_noise": _loguniform(rng, 0.2, 3.0) * DEG,
    }
    u = rng.random(12)
    if u[0] < 0.7:
        kw["p_BC"] = tuple(_f(x) for x in rng.uniform(-0.15, 0.15, size=3))
    if u[1] < 0.5:
        kw["normal_max_range"] = _f(rng.uniform(6.0, 25.0))
    if u[2] < 0.5:
        lo = rng.uniform(0.0, 0.05)
        kw["vision_latency"] = (_f(lo), _f(lo + rng.uniform(0.0, 0.05)))
    n_drop = min(int(rng.poisson(0.8)), 3)
    if n_drop:
        starts = np.sort(rng.uniform(5.0, max(6.0, duration - 5.0), size=n_drop))
        kw["dropouts"] = tuple((_f(a), _f(a + rng.uniform(0.3, 5.0))) for a in starts)
    if u[3] < 0.5:
        kw["dropout_rate"] = _f(rng.uniform(0.0, 0.15))
    if u[4] < 0.3:
        kw["outlier_rate"] = _f(rng.uniform(0.002, 0.02))
    if u[5] < 0.2:
        kw["flip_rate"] = _f(rng.uniform(0.002, 0.03))
    if u[6] < 0.4:
        kw["target_link_delay"] = _f(rng.uniform(0.0, 0.05))
    if u[7] < 0.2:
        kw["imu_jitter"] = _f(rng.uniform(0.0, 5e-4))
    # a target IMU at its own rate is left out: the Monte Carlo engine takes both IMUs on one time line
    tags = {
        "sensors": cls,
        "biases": biases,
        "bias_rw": biases and walks,
        "imu_rate": imu_rate,
        "vision_rate": vision_rate,
    }
    return SensorConfig(**kw), tags


# ----------------------------------------------------------------------------------------------- initial


def _initial(rng: Rng, uav: BodyMotion, tgt: BodyMotion, sensors: SensorConfig) -> tuple[InitialError, dict[str, Any]]:
    """An initial-error distribution centred on the truth at ``t = 0`` (``xi_mean, v_mean`` are the true
    ``xi(0), v(0)``): ``small`` ... ``large`` per-axis Euler errors of the drawn total angle, or uniform on SO(3)."""
    level = str(rng.choice(INITIAL_LEVELS, p=[0.2, 0.35, 0.25, 0.2]))
    r = INITIAL_RANGES[level]
    angle = rng.uniform(*r["angle"])
    xi_err, v_err = rng.uniform(*r["xi"]), rng.uniform(*r["v"])
    t0 = np.zeros(1)
    _, xi0, v0 = relative_truth(uav.sample(t0), tgt.sample(t0))
    del sensors
    common = {
        "xi_mean": tuple(_f(x) for x in xi0[0]),
        "xi_std": _f(xi_err / math.sqrt(3.0)),
        "v_mean": tuple(_f(x) for x in v0[0]),
        "v_std": _f(v_err / math.sqrt(3.0)),
    }
    if level == "uniform":
        init = InitialError(uniform_attitude=True, **common)
        angle = 180.0
    else:  # three Euler errors N(m, (m/3)^2): a total angle near sqrt(3) m = angle
        m = angle / math.sqrt(3.0)
        init = InitialError(attitude_mean_deg=_f(m), attitude_std_deg=_f(m / 3.0), **common)
    return init, {"initial": level, "attitude_error_deg": _f(angle), "position_error_m": _f(xi_err)}


# ----------------------------------------------------------------------------------------------- public API


def check_seed(seed: Any) -> int:
    """``seed`` as an int, if it is in the development range (:data:`DEV_SEEDS`) or the test range (from
    :data:`TEST_SEED0`); else an :class:`~relnav.errors.InputError` naming the ranges."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise InputError(f"seed must be an integer, got {seed!r}", where="seed")
    s = int(seed)
    if s in DEV_SEEDS or TEST_SEED0 <= s < 2**63:
        return s
    raise InputError(
        f"seed {s} is in neither range: development {DEV_SEEDS.start}..{DEV_SEEDS.stop - 1}, "
        f"test >= {TEST_SEED0:,}".replace(",", "_"),
        where="seed",
    )


def seed_split(seed: int) -> str:
    """``"dev"`` or ``"test"``: the range a valid seed is in."""
    return "dev" if check_seed(seed) in DEV_SEEDS else "test"


def random_scenario(
    seed: int, *, platform: str = "any", sensors: str = "any", duration: float | None = None
) -> Scenario:
    """A scenario drawn from the bank's distributions (module docstring, ``docs/scenario-bank.md``).

    ``platform``: ``"ship"``, ``"truck"``, ``"rover"``, ``"static"`` or ``"any"`` (uniform over the four);
    ``sensors``: ``"consumer"``, ``"tactical"`` or ``"any"``; ``duration`` [s] (default: drawn in [60, 90]).
    The scenario has ``runs = 1``, ``seed = seed`` (its sensor noise) and the cascade observer with its default
    gains; ``tags`` says what was drawn.  Deterministic: the same arguments give an equal scenario."""
    s = check_seed(seed)
    if platform not in ("any", *PLATFORMS):
        raise InputError(f"platform must be one of any, {', '.join(PLATFORMS)}; got {platform!r}", where="platform")
    if sensors not in ("any", *SENSOR_CLASSES):
        raise InputError(f"sensors must be one of any, {', '.join(SENSOR_CLASSES)}; got {sensors!r}", where="sensors")
    if duration is not None:
        if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not 0 < duration < math.inf:
            raise InputError(f"duration must be a finite number > 0, got {duration!r}", where="duration")
    r_kind, r_plat, r_uav, r_sens, r_init = (
        np.random.default_rng(c) for c in np.random.SeedSequence([s, BANK_VERSION]).spawn(5)
    )
    # every choice is drawn whatever is forced, so forcing one keeps the others
    kind_any, dur_any = str(r_kind.choice(PLATFORMS)), round(float(r_kind.uniform(60.0, 90.0)), 3)
    cls_any, path_kind = str(r_kind.choice(SENSOR_CLASSES)), str(r_kind.choice(UAV_PATHS))
    kind = kind_any if platform == "any" else platform
    dur = dur_any if duration is None else float(duration)
    cls = cls_any if sensors == "any" else sensors
    tgt, ptags = _PLATFORM[kind](r_plat, dur)
    for _ in range(100):  # redraw the UAV pattern until it keeps within range and above the pad
        uav, utags = _uav(r_uav, path_kind, dur, tgt)
        rmin, rmax, hmin = _geometry(uav, tgt, dur)
        if RANGE_LIMITS[0] <= rmin and rmax <= RANGE_LIMITS[1] and hmin >= MIN_HEIGHT:
            break
    else:  # pragma: no cover - the patterns are drawn to fit; a plain hover as the last resort
        path = Path(heading0=tgt.path.heading0, speed0=tgt.path.speed0, segments=tgt.path.segments)
        uav = BodyMotion(p0=(0.0, 0.0, -6.0), path=path if tgt.path.active else Path())
        utags = {"path": "hover", "descending": False, "yaw": "held"}
        rmin, rmax, hmin = _geometry(uav, tgt, dur)
    sens, stags = _sensors(r_sens, cls, dur)
    init, itags = _initial(r_init, uav, tgt, sens)
    tags: dict[str, Any] = {
        "bank_version": BANK_VERSION,
        "seed": s,
        "split": seed_split(s),
        "platform": kind,
        "sea_state": ptags.pop("sea_state", -1),
        **utags,
        **stags,
        **itags,
        "duration": dur,
        "range_min": round(rmin, 3),
        "range_max": round(rmax, 3),
        "height_min": round(hmin, 3),
        **ptags,
    }
    desc = (
        f"bank draw {s}: {kind}"
        + (f" (sea state {tags['sea_state']})" if kind == "ship" else "")
        + f", UAV {utags['path']}{' descending' if utags['descending'] else ''} (yaw {utags['yaw']}), {cls} IMUs"
        + (" with biases" if stags["biases"] else " without biases")
        + f", vision {stags['vision_rate']} Hz, {itags['initial']} initial error"
    )
    return Scenario(
        name=f"bank-{s}",
        description=desc,
        uav=uav,
        target=tgt,
        duration=dur,
        sensors=sens,
        initial=init,
        runs=1,
        seed=s,
        tags=tags,
    )


def without_biases(scenario: Scenario) -> Scenario:
    """The same scenario with every IMU bias zero: constant and turn-on biases, their per-run spreads and their
    random walks (white noise, vision and motion unchanged); ``tags["biases"]`` becomes False."""

    def clean(imu: ImuNoise) -> ImuNoise:
        return dataclasses.replace(
            imu,
            gyro_bias=(0.0, 0.0, 0.0),
            accel_bias=(0.0, 0.0, 0.0),
            gyro_bias_rw=0.0,
            accel_bias_rw=0.0,
            gyro_bias_std=0.0,
            accel_bias_std=0.0,
        )

    sens = dataclasses.replace(
        scenario.sensors, uav_imu=clean(scenario.sensors.uav_imu), target_imu=clean(scenario.sensors.target_imu)
    )
    tags = dict(scenario.tags)
    if tags:
        tags["biases"] = False
        tags["bias_rw"] = False
    return dataclasses.replace(scenario, sensors=sens, tags=tags)


__all__ = [
    "BANK_VERSION",
    "DEV_SEEDS",
    "INITIAL_LEVELS",
    "PLATFORMS",
    "SENSOR_CLASSES",
    "TEST_SEED0",
    "UAV_PATHS",
    "check_seed",
    "random_scenario",
    "seed_split",
    "without_biases",
]
