"""Analytic rigid-body trajectories (position and ZYX-Euler attitude with closed-form derivatives).

Frames as in the paper: inertial z points down (gravity ``+g e3``), ``Q`` maps body to inertial vectors,
``omega`` is the body-frame rate (``Q_dot = Q omega^x``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from ..lie import rot_x, rot_y, rot_z

Array = np.ndarray
GRAVITY = 9.81


def _tuple(x: object) -> tuple[float, ...]:
    return tuple(float(v) for v in np.atleast_1d(np.asarray(x, dtype=float)))


@dataclass(frozen=True)
class Signal:
    """A scalar ``offset + rate t + sum_k amp_k sin(freq_k t + phase_k)`` with exact derivatives."""

    offset: float = 0.0
    rate: float = 0.0
    amp: tuple[float, ...] = ()
    freq: tuple[float, ...] = ()
    phase: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("amp", "freq", "phase"):
            object.__setattr__(self, name, _tuple(getattr(self, name)) if getattr(self, name) != () else ())
        if not self.phase and self.amp:
            object.__setattr__(self, "phase", (0.0,) * len(self.amp))
        if not (len(self.amp) == len(self.freq) == len(self.phase)):
            raise ValueError("amp, freq and phase must have the same length")

    def _terms(self, t: Array) -> tuple[Array, Array, Array]:
        if not self.amp:
            z = np.zeros_like(t)
            return z, z, z
        a = np.asarray(self.amp)[:, None]
        f = np.asarray(self.freq)[:, None]
        arg = f * t[None, :] + np.asarray(self.phase)[:, None]
        return (a * np.sin(arg)).sum(0), (a * f * np.cos(arg)).sum(0), (-a * f * f * np.sin(arg)).sum(0)

    def __call__(self, t: Array) -> tuple[Array, Array, Array]:
        """Value, first and second derivative at times ``t``."""
        t = np.asarray(t, dtype=float)
        s, ds, dds = self._terms(t)
        return self.offset + self.rate * t + s, self.rate + ds, dds


@dataclass(frozen=True)
class Kinematics:
    """Sampled motion of one body: ``Q`` (N,3,3), ``omega`` body rate (N,3), ``p, v, acc`` inertial (N,3)."""

    t: Array
    Q: Array
    omega: Array
    p: Array
    v: Array
    acc: Array

    @property
    def specific_force(self) -> Array:
        """Accelerometer reading ``a = Q^T (p_ddot - g e3)`` (paper eq. pose kinematics)."""
        f = self.acc - np.array([0.0, 0.0, GRAVITY])
        return np.einsum("nji,nj->ni", self.Q, f)


@dataclass(frozen=True)
class BodyMotion:
    """Position ``p0 + v0 t + circle + per-axis sinusoids`` and attitude ``Rz(yaw) Ry(pitch) Rx(roll)``.

    The circle lies in the horizontal plane: ``r(t) (cos(rate t + phase), sin(rate t + phase), 0)`` with
    ``r(t) = circle_radius + circle_radius_rate t`` (a spiral when the rate is non-zero).
    With ``yaw_follows_velocity`` the yaw is the heading of the horizontal velocity plus ``yaw.offset``
    (a vehicle flying or driving forwards); otherwise ``yaw`` is the given signal.
    """

    p0: tuple[float, float, float] = (0.0, 0.0, 0.0)
    v0: tuple[float, float, float] = (0.0, 0.0, 0.0)
    circle_radius: float = 0.0
    circle_rate: float = 0.0
    circle_phase: float = 0.0
    #: d(radius)/dt [m/s]: a spiral (e.g. an approach closing in on the pad)
    circle_radius_rate: float = 0.0
    osc_x: Signal = field(default_factory=Signal)
    osc_y: Signal = field(default_factory=Signal)
    osc_z: Signal = field(default_factory=Signal)
    roll: Signal = field(default_factory=Signal)
    pitch: Signal = field(default_factory=Signal)
    yaw: Signal = field(default_factory=Signal)
    yaw_follows_velocity: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "p0", _tuple(self.p0))
        object.__setattr__(self, "v0", _tuple(self.v0))
        if len(self.p0) != 3 or len(self.v0) != 3:
            raise ValueError("p0 and v0 need 3 components")

    def sample(self, t: Array) -> Kinematics:
        t = np.asarray(t, dtype=float)
        p = np.asarray(self.p0)[None, :] + np.asarray(self.v0)[None, :] * t[:, None]
        v = np.broadcast_to(np.asarray(self.v0), p.shape).copy()
        acc = np.zeros_like(p)
        if self.circle_radius or self.circle_radius_rate:
            w, rd = self.circle_rate, self.circle_radius_rate
            r = (self.circle_radius + rd * t)[:, None]
            a = w * t + self.circle_phase
            u = np.stack([np.cos(a), np.sin(a), 0 * a], -1)  # radial
            n = np.stack([-np.sin(a), np.cos(a), 0 * a], -1)  # tangential
            p += r * u
            v += rd * u + r * w * n
            acc += 2.0 * rd * w * n - r * w * w * u
        for k, sig in enumerate((self.osc_x, self.osc_y, self.osc_z)):
            s, ds, dds = sig(t)
            p[:, k] += s
            v[:, k] += ds
            acc[:, k] += dds
        phi, dphi, _ = self.roll(t)
        th, dth, _ = self.pitch(t)
        if self.yaw_follows_velocity:
            vx, vy, ax, ay = v[:, 0], v[:, 1], acc[:, 0], acc[:, 1]
            sp2 = vx * vx + vy * vy
            if np.any(sp2 < 1e-12):
                raise ValueError("yaw_follows_velocity needs a non-zero horizontal velocity")
            psi = np.unwrap(np.arctan2(vy, vx)) + self.yaw.offset
            dpsi = (vx * ay - vy * ax) / sp2
        else:
            psi, dpsi, _ = self.yaw(t)
        Q = rot_z(psi) @ rot_y(th) @ rot_x(phi)
        # body rates of ZYX Euler angles
        omega = np.stack(
            [
                dphi - dpsi * np.sin(th),
                dth * np.cos(phi) + dpsi * np.sin(phi) * np.cos(th),
                -dth * np.sin(phi) + dpsi * np.cos(phi) * np.cos(th),
            ],
            -1,
        )
        return Kinematics(t=t, Q=Q, omega=omega, p=p, v=v, acc=acc)
