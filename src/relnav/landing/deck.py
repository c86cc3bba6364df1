"""Deck (platform) motion and the platform's IMU.

The platform frame ``{T}`` has its origin at the pad centre, ``e3`` into the deck (down for a level deck).
Its attitude is ``Q_T = Rz(psi) Ry(pitch) Rx(roll)`` (ZYX) with the heading ``psi = heading(t)``; the pad
centre moves at ``speed`` along the heading plus heave (inertial z) and surge/sway in the heading frame, so
``v = speed (cos psi, sin psi, 0) + Rz(psi) (surge', sway', 0) + psi' Rz(psi + pi/2) (surge, sway, 0) + heave' e3``
(position by integration on the time grid).  Slow motion is a sum of sinusoids (:class:`relnav.sim.trajectory.Signal`);
road or hull vibration a sum of ``n`` sinusoids at random frequencies in ``band`` with the given RMS.

The platform IMU sits at ``imu_position`` (in T, from the pad centre): it reads
``a_imu = Q_T^T (p_ddot - g e3) + omega_dot x r + omega x (omega x r)`` -- at 15 m from the pad on a pitching
ship the lever-arm terms are tenths of m/s^2, so the platform transfers its reading to the pad centre
(``lever_arm_compensation``) with its low-passed gyro and that one's derivative before sending it, as a real
ship's motion reference unit does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..sim.trajectory import BodyMotion, Signal
from ..lie import rot_x, rot_y, rot_z

Array = np.ndarray
GRAVITY = 9.81


@dataclass(frozen=True)
class Vibration:
    """Random-phase multi-sine vibration: RMS of heave [m] and of roll/pitch [rad] in ``band`` [Hz]."""

    heave_rms: float = 0.0
    roll_rms: float = 0.0
    pitch_rms: float = 0.0
    band: tuple[float, float] = (2.0, 12.0)
    n: int = 12

    def __post_init__(self) -> None:
        object.__setattr__(self, "band", tuple(float(x) for x in self.band))
        if len(self.band) != 2 or not 0 < self.band[0] < self.band[1] or self.n < 1:
            raise ValueError("vibration.band must be (low, high) with 0 < low < high, n >= 1")
        if min(self.heave_rms, self.roll_rms, self.pitch_rms) < 0:
            raise ValueError("vibration RMS values must be >= 0")

    def signals(self, rng: np.random.Generator) -> tuple[Signal, Signal, Signal]:
        """Heave, roll, pitch signals of one realisation (RMS of a sum of n equal sines is amp sqrt(n/2))."""
        out = []
        for rms in (self.heave_rms, self.roll_rms, self.pitch_rms):
            f = rng.uniform(*self.band, size=self.n)
            ph = rng.uniform(0, 2 * np.pi, size=self.n)
            amp = rms / math.sqrt(self.n / 2.0) if rms > 0 else 0.0
            out.append(Signal(amp=(amp,) * self.n, freq=tuple(2 * np.pi * f), phase=tuple(ph)) if amp else Signal())
        return out[0], out[1], out[2]


def _cos_ramp(x: Array) -> tuple[Array, Array, Array, Array, Array]:
    """The cosine ramp ``S(x) = (1 - cos(pi x))/2`` on [0, 1] (0 before, 1 after), its first three derivatives
    and its integral ``I(x) = int_0^x S``: a speed ramped with it over ``T`` has a peak acceleration ``pi/2``
    times the mean (braking), a displacement ``w`` ramped with it a peak acceleration ``pi^2 w / (2 T^2)``
    (a lane change)."""
    xc = np.clip(x, 0.0, 1.0)
    inside = (x > 0) & (x < 1)
    S = 0.5 * (1.0 - np.cos(np.pi * xc))
    dS = np.where(inside, 0.5 * np.pi * np.sin(np.pi * xc), 0.0)
    ddS = np.where(inside, 0.5 * np.pi**2 * np.cos(np.pi * xc), 0.0)
    dddS = np.where(inside, -0.5 * np.pi**3 * np.sin(np.pi * xc), 0.0)
    integral = np.where(x <= 0, 0.0, np.where(x >= 1, x - 0.5, 0.5 * xc - np.sin(np.pi * xc) / (2 * np.pi)))
    return S, dS, ddS, dddS, integral


@dataclass(frozen=True)
class Maneuver:
    """A road vehicle's braking and lane changes (``truck-braking``), on top of :class:`DeckMotion`'s motion.

    Braking: from the deck's ``speed`` down by ``brake_by`` [m/s] with a cosine speed ramp whose peak
    deceleration is ``brake_decel`` [m/s^2], a hold of ``brake_hold`` s, and back the same way; the start is
    drawn per run uniformly in ``brake_start`` [s] (``brake_by = 0``: none).  Lane changes: ``lane_changes``
    changes of ``lane_width`` [m] (alternating sides: out and back) of ``lane_change_time`` s each, started at
    times drawn per run uniformly in ``lane_window`` [s] (at least one change duration apart); the deck yaws
    with the lateral velocity (``yaw = sway_rate / speed``, the heading of its path).  ``start_times``: the
    realised times (braking first, then the lane changes), set by :meth:`DeckMotion.realise`."""

    brake_by: float = 0.0
    brake_decel: float = 3.0
    brake_hold: float = 4.0
    brake_start: tuple[float, float] = (4.0, 20.0)
    lane_changes: int = 0
    lane_width: float = 3.5
    lane_change_time: float = 4.0
    lane_window: tuple[float, float] = (0.0, 40.0)
    start_times: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "brake_start", tuple(float(x) for x in self.brake_start))
        object.__setattr__(self, "lane_window", tuple(float(x) for x in self.lane_window))
        object.__setattr__(self, "start_times", tuple(float(x) for x in self.start_times))
        if self.brake_by < 0 or not self.brake_decel > 0 or self.brake_hold < 0:
            raise ValueError("deck.maneuver: brake_by >= 0, brake_decel > 0, brake_hold >= 0")
        if self.lane_changes < 0 or not self.lane_change_time > 0:
            raise ValueError("deck.maneuver: lane_changes >= 0, lane_change_time > 0")
        for name in ("brake_start", "lane_window"):
            lo_hi = getattr(self, name)
            if len(lo_hi) != 2 or lo_hi[1] < lo_hi[0]:
                raise ValueError(f"deck.maneuver.{name} must be (low, high) with low <= high")

    @property
    def active(self) -> bool:
        return self.brake_by > 0 or self.lane_changes > 0

    @property
    def brake_time(self) -> float:
        """Duration of one speed ramp [s]: ``pi/2 * brake_by / brake_decel`` (peak deceleration ``brake_decel``)."""
        return 0.5 * math.pi * self.brake_by / self.brake_decel

    def draw(self, rng: np.random.Generator) -> Maneuver:
        """This manoeuvre with its start times drawn."""
        times: list[float] = []
        if self.brake_by > 0:
            times.append(float(rng.uniform(*self.brake_start)))
        lane = np.sort(rng.uniform(*self.lane_window, size=self.lane_changes))
        for i in range(1, len(lane)):  # keep the changes apart
            lane[i] = max(lane[i], lane[i - 1] + self.lane_change_time)
        return replace(self, start_times=tuple(times) + tuple(float(x) for x in lane))

    def profiles(self, t: Array, speed: float) -> tuple[tuple[Array, Array, Array], ...]:
        """``(surge, sway, yaw)``, each ``(value, rate, second derivative)`` on ``t`` for the drawn times (the
        surge is the along-track displacement relative to driving on at ``speed``)."""
        z = np.zeros_like(t)
        su, dsu, ddsu = z.copy(), z.copy(), z.copy()
        sw, dsw, ddsw, dddsw = z.copy(), z.copy(), z.copy(), z.copy()
        times = list(self.start_times)
        if self.brake_by > 0 and times:
            t0 = times.pop(0)
            T = self.brake_time
            for start, sign in ((t0, -1.0), (t0 + T + self.brake_hold, 1.0)):
                S, dS, _, _, integral = _cos_ramp((t - start) / T)
                su += sign * self.brake_by * T * integral
                dsu += sign * self.brake_by * S
                ddsu += sign * self.brake_by * dS / T
        for i, start in enumerate(times):
            T = self.lane_change_time
            S, dS, ddS, dddS, _ = _cos_ramp((t - start) / T)
            w = self.lane_width * (1.0 if i % 2 == 0 else -1.0)
            sw += w * S
            dsw += w * dS / T
            ddsw += w * ddS / T**2
            dddsw += w * dddS / T**3
        v = max(speed, 1.0)
        return (su, dsu, ddsu), (sw, dsw, ddsw), (dsw / v, ddsw / v, dddsw / v)


@dataclass(frozen=True)
class DeckMotion:
    """Deck motion model (see the module docstring).  Signal frequencies are in rad/s (as in relnav.sim);
    with ``random_phase`` every sinusoid gets a phase drawn from the run's seed (the deck phase)."""

    speed: float = 0.0
    heading: Signal = field(default_factory=Signal)
    roll: Signal = field(default_factory=Signal)
    pitch: Signal = field(default_factory=Signal)
    heave: Signal = field(default_factory=Signal)
    surge: Signal = field(default_factory=Signal)
    sway: Signal = field(default_factory=Signal)
    vibration: Vibration = field(default_factory=Vibration)
    random_phase: bool = True
    imu_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lever_arm_compensation: bool = True
    #: bandwidth of the platform's gyro-derivative filter used for the lever-arm transfer [Hz]
    derivative_cutoff: float = 1.0
    #: extent of the deck around the pad (length along x_T, width along y_T) [m]: contact outside it is a miss
    deck_size: tuple[float, float] = (20.0, 12.0)
    #: braking and lane changes (road vehicles)
    maneuver: Maneuver = field(default_factory=Maneuver)
    #: a :class:`relnav.sim.trajectory.BodyMotion` (e.g. a platform of :func:`relnav.sim.random_scenario`): when
    #: set (not the default), the deck moves as it does and the signals, vibration and manoeuvre above are not
    #: used; each run starts it at a time drawn uniformly in ``body_time_offset`` [s] (the deck phase)
    body: BodyMotion = field(default_factory=BodyMotion)
    body_time_offset: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "imu_position", tuple(float(x) for x in self.imu_position))
        object.__setattr__(self, "deck_size", tuple(float(x) for x in self.deck_size))
        if len(self.deck_size) != 2 or min(self.deck_size) <= 0:
            raise ValueError("deck.deck_size needs (length, width) > 0")
        if len(self.imu_position) != 3:
            raise ValueError("deck.imu_position needs 3 values")
        if self.derivative_cutoff <= 0:
            raise ValueError("deck.derivative_cutoff must be > 0")
        object.__setattr__(self, "body_time_offset", tuple(float(x) for x in self.body_time_offset))
        lo_hi = self.body_time_offset
        if len(lo_hi) != 2 or not 0 <= lo_hi[0] <= lo_hi[1]:
            raise ValueError("deck.body_time_offset must be (low, high) with 0 <= low <= high")

    @property
    def uses_body(self) -> bool:
        """Whether the deck moves as ``body`` (a motion other than the default)."""
        return self.body != BodyMotion()

    def realise(self, rng: np.random.Generator) -> "DeckMotion":
        """This motion with random phases (``random_phase``) and one vibration realisation folded in (a ``body``
        motion: its start time drawn in ``body_time_offset``)."""
        if self.uses_body:
            off = float(rng.uniform(*self.body_time_offset))
            return replace(self, body_time_offset=(off, off))

        def ph(s: Signal) -> Signal:
            if not s.amp or not self.random_phase:
                return s
            return replace(s, phase=tuple(rng.uniform(0, 2 * np.pi, size=len(s.amp))))

        vh, vr, vp = self.vibration.signals(rng)

        def add(a: Signal, b: Signal) -> Signal:
            return replace(a, amp=a.amp + b.amp, freq=a.freq + b.freq, phase=a.phase + b.phase)

        return replace(
            self,
            heading=ph(self.heading),
            roll=add(ph(self.roll), vr),
            pitch=add(ph(self.pitch), vp),
            heave=add(ph(self.heave), vh),
            surge=ph(self.surge),
            sway=ph(self.sway),
            vibration=Vibration(),
            random_phase=False,
            maneuver=self.maneuver.draw(rng)
            if self.maneuver.active and not self.maneuver.start_times
            else self.maneuver,
        )

    def sample(self, t: Array) -> "DeckTrajectory":
        """Truth on the (uniform) time grid ``t``."""
        t = np.asarray(t, dtype=float)
        if self.uses_body:
            return self._sample_body(t)
        psi, dpsi, ddpsi = self.heading(t)
        phi, dphi, ddphi = self.roll(t)
        th, dth, ddth = self.pitch(t)
        hv, dhv, ddhv = self.heave(t)
        su, dsu, ddsu = self.surge(t)
        sw, dsw, ddsw = self.sway(t)
        yaw_extra = (np.zeros_like(t),) * 3
        if self.maneuver.active:
            (a, b, c_), (d, e, f), yaw_extra = self.maneuver.profiles(t, self.speed)
            su, dsu, ddsu = su + a, dsu + b, ddsu + c_
            sw, dsw, ddsw = sw + d, dsw + e, ddsw + f
        c, s = np.cos(psi), np.sin(psi)
        # horizontal motion: speed along the heading plus surge/sway in the heading frame
        vx = self.speed * c + c * dsu - s * dsw - dpsi * (s * su + c * sw)
        vy = self.speed * s + s * dsu + c * dsw + dpsi * (c * su - s * sw)
        # derivatives of the above
        ax = (
            -self.speed * s * dpsi
            + c * ddsu
            - s * ddsw
            - 2 * dpsi * (s * dsu + c * dsw)
            - ddpsi * (s * su + c * sw)
            - dpsi**2 * (c * su - s * sw)
        )
        ay = (
            self.speed * c * dpsi
            + s * ddsu
            + c * ddsw
            + 2 * dpsi * (c * dsu - s * dsw)
            + ddpsi * (c * su - s * sw)
            - dpsi**2 * (s * su + c * sw)
        )
        v = np.stack([vx, vy, dhv], -1)
        acc = np.stack([ax, ay, ddhv], -1)
        p = np.zeros_like(v)
        if len(t) > 1:
            dt = np.diff(t)[:, None]
            # trapezoid with the acceleration correction (exact for piecewise-cubic position)
            p[1:] = np.cumsum(0.5 * dt * (v[1:] + v[:-1]) - dt * dt / 12.0 * (acc[1:] - acc[:-1]), axis=0)
        p[:, 0] += c[0] * su[0] - s[0] * sw[0]
        p[:, 1] += s[0] * su[0] + c[0] * sw[0]
        p[:, 2] = hv
        # the attitude's heading: the course plus the yaw of a lane change (the deck points along its path)
        psi, dpsi, ddpsi = psi + yaw_extra[0], dpsi + yaw_extra[1], ddpsi + yaw_extra[2]
        Q = rot_z(psi) @ rot_y(th) @ rot_x(phi)
        cphi, sphi, cth, sth = np.cos(phi), np.sin(phi), np.cos(th), np.sin(th)
        omega = np.stack([dphi - dpsi * sth, dth * cphi + dpsi * sphi * cth, -dth * sphi + dpsi * cphi * cth], -1)
        # exact derivative of the Euler-rate map
        domega = np.stack(
            [
                ddphi - ddpsi * sth - dpsi * cth * dth,
                ddth * cphi - dth * sphi * dphi + ddpsi * sphi * cth + dpsi * (cphi * dphi * cth - sphi * sth * dth),
                -ddth * sphi - dth * cphi * dphi + ddpsi * cphi * cth - dpsi * (sphi * dphi * cth + cphi * sth * dth),
            ],
            -1,
        )
        return DeckTrajectory(
            t=t, Q=Q, omega=omega, domega=domega, p=p, v=v, acc=acc, imu_position=np.asarray(self.imu_position)
        )

    def _sample_body(self, t: Array) -> "DeckTrajectory":
        """Truth of a ``body`` deck from ``body_time_offset[0]`` on; the angular acceleration (only the lever-arm
        terms of the platform IMU use it) by differences of the exact rates."""
        kin = self.body.sample(t + self.body_time_offset[0])
        domega = np.gradient(kin.omega, t, axis=0) if len(t) > 2 else np.zeros_like(kin.omega)
        p = kin.p - kin.p[0] * np.array([1.0, 1.0, 0.0])  # start above the origin (heave kept)
        return DeckTrajectory(
            t=t,
            Q=kin.Q,
            omega=kin.omega,
            domega=domega,
            p=p,
            v=kin.v,
            acc=kin.acc,
            imu_position=np.asarray(self.imu_position),
        )


@dataclass(frozen=True)
class DeckTrajectory:
    """Sampled deck truth: ``Q`` (N,3,3) T -> I, body rate ``omega`` and its derivative (N,3), pad-centre
    ``p, v, acc`` inertial (N,3)."""

    t: Array
    Q: Array
    omega: Array
    domega: Array
    p: Array
    v: Array
    acc: Array
    imu_position: Array

    def specific_force(self, at: Array | None = None) -> Array:
        """Specific force in T of the point ``at`` (default: the IMU position) of the deck (N,3)."""
        r = self.imu_position if at is None else np.asarray(at, dtype=float)
        f = np.einsum("nji,nj->ni", self.Q, self.acc - np.array([0.0, 0.0, GRAVITY]))
        if np.any(r != 0):
            f = f + np.cross(self.domega, r) + np.cross(self.omega, np.cross(self.omega, r))
        return f

    def pad_point(self, xy: Array) -> Array:
        """Inertial positions (N,3) of a deck point ``(x, y, 0)`` in T."""
        r = np.array([xy[0], xy[1], 0.0])
        return self.p + np.einsum("nij,j->ni", self.Q, r)


def transfer_to_pad(omega_meas: Array, a_meas: Array, r: Array, rate: float, cutoff: float) -> Array:
    """What the platform sends: its measured specific force moved from the IMU at ``r`` to the pad centre,
    ``a_pad = a_meas - domega_hat x r - omega_hat x (omega_hat x r)`` with ``omega_hat`` the gyro through a
    causal second-order Butterworth low-pass of ``cutoff`` Hz and ``domega_hat`` its derivative.  (A first-order
    filter would not do: the derivative of white gyro noise has a rising spectrum, and only a second-order
    roll-off makes its variance finite -- at 15 m and 1 Hz about 0.02 m/s^2 RMS for the consumer preset; the
    filter's lag, ~12 deg at 0.15 Hz, is part of the realism.)"""
    from scipy.signal import butter, lfilter, lfilter_zi

    r = np.asarray(r, dtype=float)
    if not np.any(r):
        return a_meas
    b, a = butter(2, cutoff, fs=rate)
    zi = lfilter_zi(b, a)[:, None] * omega_meas[:1]
    w_f, _ = lfilter(b, a, omega_meas, axis=0, zi=zi)
    dw = np.zeros_like(w_f)
    dw[1:] = np.diff(w_f, axis=0) * rate
    return a_meas - np.cross(dw, r) - np.cross(w_f, np.cross(w_f, r))


__all__ = ["DeckMotion", "DeckTrajectory", "Maneuver", "Vibration", "transfer_to_pad"]
