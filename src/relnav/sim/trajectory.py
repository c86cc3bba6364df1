"""Analytic rigid-body trajectories (position and ZYX-Euler attitude with closed-form derivatives).

Frames as in the paper: inertial z points down (gravity ``+g e3``), ``Q`` maps body to inertial vectors,
``omega`` is the body-frame rate (``Q_dot = Q omega^x``).
"""

from __future__ import annotations

import functools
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


# ------------------------------------------------------------------------------------- piecewise paths

#: Gauss-Legendre nodes and weights on [0, 1] for the horizontal position on a ramp (see :class:`Path`)
_GL_X, _GL_W = np.polynomial.legendre.leggauss(20)
_GL_X, _GL_W = 0.5 * (_GL_X + 1.0), 0.5 * _GL_W
#: a ramp is integrated in pieces short enough (at most ``_PIECE_T`` seconds and ``_PIECE_ANGLE`` radians of
#: heading) that 20-node quadrature of its smooth integrand is exact to round-off
_PIECE_ANGLE = 0.5
_PIECE_T = 1.0


def _smoothstep(x: Array) -> tuple[Array, Array, Array]:
    """The quintic ``h(x) = 10x^3 - 15x^4 + 6x^5`` on [0, 1] (``h' = h'' = 0`` at both ends, so a value ramped
    with it is C2 in time), its derivative ``h'`` and its integral ``H(x) = int_0^x h = 5x^4/2 - 3x^5 + x^6``."""
    x2 = x * x
    h = x2 * x * (10.0 + x * (-15.0 + 6.0 * x))
    dh = 30.0 * x2 * (1.0 - x) ** 2
    H = x2 * x2 * (2.5 + x * (-3.0 + x))
    return h, dh, H


@dataclass(frozen=True)
class Segment:
    """One piece of a :class:`Path`: for ``duration`` [s], the speed, heading rate and vertical velocity move from
    their values at the segment's start to ``speed`` [m/s], ``yaw_rate`` [rad/s] and ``vz`` [m/s] (inertial z,
    down: ``vz > 0`` descends) along the quintic ramp of :func:`_smoothstep` over the first ``ramp`` seconds
    (0: the whole segment), then hold them.

    Primitives: braking to a stop is ``speed = 0`` (peak deceleration ``15/8 |dv| / ramp``); turning on the spot
    is ``speed = 0`` with ``yaw_rate != 0``; a curve of radius ``rho`` is ``yaw_rate = speed / rho``; a lane change
    is two short segments of opposite ``yaw_rate`` and a third back to 0; a descent that stops is ``vz > 0`` then
    ``vz = 0``."""

    duration: float
    speed: float = 0.0
    yaw_rate: float = 0.0
    ramp: float = 0.0
    vz: float = 0.0

    def __post_init__(self) -> None:
        for name in ("duration", "speed", "yaw_rate", "ramp", "vz"):
            v = float(getattr(self, name))
            if not np.isfinite(v):
                raise ValueError(f"segment {name} must be finite, got {v!r}")
            object.__setattr__(self, name, v)
        if self.duration <= 0:
            raise ValueError(f"segment duration must be > 0, got {self.duration!r}")
        if self.ramp < 0:
            raise ValueError(f"segment ramp must be >= 0, got {self.ramp!r}")


#: the per-interval arrays of a compiled :class:`Path` (see :meth:`Path._compile`)
_FIELDS = ("t0", "ramp", "x", "y", "psi", "z", "s", "r", "w", "rt", "rT", "rs0", "rds", "rr0", "rdr")
_FIELDS += ("rw0", "rdw", "rpsi0", "rz0")


@dataclass(frozen=True)
class Path:
    """A piecewise path of :class:`Segment` s (a ground vehicle, a ship, a UAV leg), added to a
    :class:`BodyMotion`: horizontal position ``int s (cos psi, sin psi) dt``, vertical ``int vz dt`` from the
    origin, heading ``psi = heading0 + int yaw_rate dt``.  Speed ``s``, heading rate and vertical velocity start
    at ``speed0``, ``yaw_rate0``, ``vz0`` and change only along the segments' quintic ramps, so they are C2 in
    time: the position is C3 and the IMU (specific force, body rate) continuous with a continuous derivative.
    After the last segment its values hold; before ``t = 0`` the initial ones.

    Exactness: speed, heading, vertical motion and their derivatives are closed-form; so is the horizontal
    position where speed and heading rate are constant (an arc: ``s tau sinc(r tau / 2)`` along the mean
    heading, stable as ``r -> 0``).  On ramps it is 20-node Gauss-Legendre quadrature on pieces of at most 1 s
    and 0.5 rad of heading, exact to round-off for these smooth integrands (checked against finite
    differences in ``tests/test_random_scenario.py``)."""

    heading0: float = 0.0
    speed0: float = 0.0
    yaw_rate0: float = 0.0
    vz0: float = 0.0
    segments: tuple[Segment, ...] = ()

    def __post_init__(self) -> None:
        for name in ("heading0", "speed0", "yaw_rate0", "vz0"):
            v = float(getattr(self, name))
            if not np.isfinite(v):
                raise ValueError(f"path {name} must be finite, got {v!r}")
            object.__setattr__(self, name, v)
        segs = tuple(s if isinstance(s, Segment) else Segment(**s) for s in self.segments)
        object.__setattr__(self, "segments", segs)

    @property
    def active(self) -> bool:
        """False for the default (no motion): then :class:`BodyMotion` skips the path entirely."""
        return bool(self.segments) or any((self.heading0, self.speed0, self.yaw_rate0, self.vz0))

    @property
    def end_time(self) -> float:
        """Time [s] at which the last segment ends."""
        return float(sum(s.duration for s in self.segments))

    def _compile(self) -> dict[str, Array]:
        """Intervals in time order (the first a constant one at 0, which a ramp at 0 follows at once): ramp pieces (``ramp = 1``, with their ramp's start ``rt``, length ``rT``,
        start values and increments, heading and z at the ramp start) and constant stretches (``ramp = 0``);
        the state at each interval's start (``x, y, psi, z`` and ``s, r, w``) is the previous interval evaluated
        at its end.  The last interval holds forever; one more row (index ``n``) is the motion before ``t = 0``."""
        rows: list[dict[str, float]] = [dict(t0=0.0, ramp=0.0)]
        t, s, r, w = 0.0, self.speed0, self.yaw_rate0, self.vz0
        for seg in self.segments:
            T = seg.duration
            Tr = seg.ramp if 0.0 < seg.ramp < T else T
            if (seg.speed, seg.yaw_rate, seg.vz) != (s, r, w):
                turn = max(abs(r), abs(seg.yaw_rate)) * Tr
                n = int(max(np.ceil(Tr / _PIECE_T), np.ceil(turn / _PIECE_ANGLE), 1.0))
                ramp = dict(rt=t, rT=Tr, rs0=s, rds=seg.speed - s, rr0=r, rdr=seg.yaw_rate - r, rw0=w, rdw=seg.vz - w)
                rows += [dict(t0=t + Tr * k / n, ramp=1.0, **ramp) for k in range(n)]
                rows.append(dict(t0=t + Tr, ramp=0.0))  # hold from the ramp's end
                s, r, w = seg.speed, seg.yaw_rate, seg.vz
            t += T
        n = len(rows)
        pc = {k: np.array([row.get(k, 0.0) for row in rows] + [0.0]) for k in _FIELDS}
        pc["rT"][pc["rT"] == 0.0] = 1.0
        for k, v in (("psi", self.heading0), ("s", self.speed0), ("r", self.yaw_rate0), ("w", self.vz0)):
            pc[k][0] = pc[k][n] = v
        for i in range(1, n):  # the state at each start: the previous interval at its end
            p, v, _, psi, r, s = _eval(pc, pc["t0"][i : i + 1], np.array([i - 1]))
            pc["x"][i], pc["y"][i], pc["z"][i] = p[0]
            pc["psi"][i], pc["s"][i], pc["r"][i], pc["w"][i] = psi[0], s[0], r[0], v[0, 2]
            if pc["ramp"][i] == 1.0:  # heading and z where this piece's ramp started
                same = pc["ramp"][i - 1] == 1.0 and pc["rt"][i - 1] == pc["rt"][i]
                pc["rpsi0"][i] = pc["rpsi0"][i - 1] if same else pc["psi"][i]
                pc["rz0"][i] = pc["rz0"][i - 1] if same else pc["z"][i]
        return pc

    @functools.cached_property
    def _pieces(self) -> dict[str, Array]:
        return self._compile()

    def sample(self, t: Array) -> tuple[Array, Array, Array, Array, Array]:
        """Position, velocity, acceleration (N,3) and heading, heading rate (N,) at times ``t``."""
        t = np.asarray(t, dtype=float)
        pc = self._pieces
        n = len(pc["t0"]) - 1
        idx = np.searchsorted(pc["t0"][:n], t, side="right") - 1
        idx = np.where(idx < 0, n, idx)
        p, v, a, psi, r, _ = _eval(pc, t, idx)
        return p, v, a, psi, r


def _values(pc: dict[str, Array], t: Array, idx: Array) -> tuple[Array, ...]:
    """Closed-form speed, its rate, heading rate, heading, vertical velocity, its rate and z at ``t`` (interval
    ``idx``; on a ramp from the ramp's own start, so pieces of one ramp join exactly)."""
    g = {k: pc[k][idx] for k in _FIELDS}
    on = g["ramp"] == 1.0
    T = g["rT"]
    tr = t - g["rt"]
    h, dh, H = _smoothstep(np.clip(tr / T, 0.0, 1.0))
    tau = t - g["t0"]
    s = np.where(on, g["rs0"] + g["rds"] * h, g["s"])
    ds = np.where(on, g["rds"] * dh / T, 0.0)
    r = np.where(on, g["rr0"] + g["rdr"] * h, g["r"])
    psi = np.where(on, g["rpsi0"] + g["rr0"] * tr + g["rdr"] * T * H, g["psi"] + g["r"] * tau)
    w = np.where(on, g["rw0"] + g["rdw"] * h, g["w"])
    dw = np.where(on, g["rdw"] * dh / T, 0.0)
    z = np.where(on, g["rz0"] + g["rw0"] * tr + g["rdw"] * T * H, g["z"] + g["w"] * tau)
    return s, ds, r, psi, w, dw, z


def _eval(pc: dict[str, Array], t: Array, idx: Array) -> tuple[Array, Array, Array, Array, Array, Array]:
    """``p, v, a`` (N,3), heading, heading rate and speed at ``t`` in interval ``idx``."""
    s, ds, r, psi, w, dw, z = _values(pc, t, idx)
    c, sn = np.cos(psi), np.sin(psi)
    tau = t - pc["t0"][idx]
    # constant stretch: the arc s tau sinc(r tau / 2) along the mean heading psi0 + r tau / 2 (exact, stable)
    r0 = pc["r"][idx]
    mid = pc["psi"][idx] + 0.5 * r0 * tau
    chord = pc["s"][idx] * tau * np.sinc(r0 * tau / (2.0 * np.pi))
    x = pc["x"][idx] + chord * np.cos(mid)
    y = pc["y"][idx] + chord * np.sin(mid)
    on = np.nonzero(pc["ramp"][idx] == 1.0)[0]
    if len(on):  # ramp piece: Gauss-Legendre from the piece's start
        ti, ii = t[on], idx[on]
        a0 = pc["t0"][ii]
        u = a0[:, None] + (ti - a0)[:, None] * _GL_X[None, :]
        su, _, _, pu, _, _, _ = _values(pc, u.reshape(-1), np.repeat(ii, len(_GL_X)))
        su, pu = su.reshape(u.shape), pu.reshape(u.shape)
        x[on] = pc["x"][ii] + (ti - a0) * ((su * np.cos(pu)) @ _GL_W)
        y[on] = pc["y"][ii] + (ti - a0) * ((su * np.sin(pu)) @ _GL_W)
    p = np.stack([x, y, z], -1)
    v = np.stack([s * c, s * sn, w], -1)
    a = np.stack([ds * c - s * r * sn, ds * sn + s * r * c, dw], -1)
    return p, v, a, psi, r, s


@dataclass(frozen=True)
class BodyMotion:
    """Position ``p0 + v0 t + circle + per-axis sinusoids`` and attitude ``Rz(yaw) Ry(pitch) Rx(roll)``.

    The circle lies in the horizontal plane: ``r(t) (cos(rate t + phase), sin(rate t + phase), 0)`` with
    ``r(t) = circle_radius + circle_radius_rate t`` (a spiral when the rate is non-zero).
    With ``yaw_follows_velocity`` the yaw is the heading of the horizontal velocity plus ``yaw.offset``
    (a vehicle flying or driving forwards); otherwise ``yaw`` is the given signal.

    ``path`` (a :class:`Path` of segments: speed changes, stops, curves, turning on the spot, descents) adds its
    displacement to the position; with ``yaw_follows_heading`` the yaw is the path's heading plus the ``yaw``
    signal (a vehicle pointing where it drives, also when it stops or turns on the spot, plus a yaw motion).
    The default path is no motion and changes nothing: existing motions sample bit-identically.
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
    path: Path = field(default_factory=Path)
    yaw_follows_heading: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "p0", _tuple(self.p0))
        object.__setattr__(self, "v0", _tuple(self.v0))
        if len(self.p0) != 3 or len(self.v0) != 3:
            raise ValueError("p0 and v0 need 3 components")
        if self.yaw_follows_heading and self.yaw_follows_velocity:
            raise ValueError("yaw_follows_heading and yaw_follows_velocity exclude each other")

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
        path = self.path.active
        if path:
            pp, pv, pa, ppsi, pdpsi = self.path.sample(t)
            p += pp
            v += pv
            acc += pa
        phi, dphi, _ = self.roll(t)
        th, dth, _ = self.pitch(t)
        if self.yaw_follows_velocity:
            vx, vy, ax, ay = v[:, 0], v[:, 1], acc[:, 0], acc[:, 1]
            sp2 = vx * vx + vy * vy
            if np.any(sp2 < 1e-12):
                raise ValueError("yaw_follows_velocity needs a non-zero horizontal velocity")
            psi = np.unwrap(np.arctan2(vy, vx)) + self.yaw.offset
            dpsi = (vx * ay - vy * ax) / sp2
        elif self.yaw_follows_heading:
            psi, dpsi, _ = self.yaw(t)
            if path:
                psi, dpsi = psi + ppsi, dpsi + pdpsi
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
