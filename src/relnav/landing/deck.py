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

from ..sim.trajectory import Signal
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

    def __post_init__(self) -> None:
        object.__setattr__(self, "imu_position", tuple(float(x) for x in self.imu_position))
        object.__setattr__(self, "deck_size", tuple(float(x) for x in self.deck_size))
        if len(self.deck_size) != 2 or min(self.deck_size) <= 0:
            raise ValueError("deck.deck_size needs (length, width) > 0")
        if len(self.imu_position) != 3:
            raise ValueError("deck.imu_position needs 3 values")
        if self.derivative_cutoff <= 0:
            raise ValueError("deck.derivative_cutoff must be > 0")

    def realise(self, rng: np.random.Generator) -> "DeckMotion":
        """This motion with random phases (``random_phase``) and one vibration realisation folded in."""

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
        )

    def sample(self, t: Array) -> "DeckTrajectory":
        """Truth on the (uniform) time grid ``t``."""
        t = np.asarray(t, dtype=float)
        psi, dpsi, ddpsi = self.heading(t)
        phi, dphi, ddphi = self.roll(t)
        th, dth, ddth = self.pitch(t)
        hv, dhv, ddhv = self.heave(t)
        su, dsu, ddsu = self.surge(t)
        sw, dsw, ddsw = self.sway(t)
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


__all__ = ["DeckMotion", "DeckTrajectory", "Vibration", "transfer_to_pad"]
