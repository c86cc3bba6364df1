"""Guidance and control: approach a hover point above the pad, track the deck, descend, touch down; wave off
and retry when the estimate is not valid or the pad leaves the view.

Frames.  The controller works in the *level frame* ``{L}`` of the onboard attitude filter (``Q_hat_B``: tilt
from the accelerometer, heading free) with the relative estimate rotated into it:
``p = Q_hat_B xi_hat`` (UAV relative to the pad centre) and ``w = Q_hat_B v_hat`` (``= v_B - v_T``).  "Above the
pad" is along gravity, not along the rolling deck's normal, so the hover point does not swing with the roll.

Control law.  A PID on the relative position gives the relative acceleration ``a_rel`` (saturated), and the
required specific force in the body frame follows from ``Q_B^T (v_dot_B - v_dot_T) = f_B - R^T a_T``
(eqs. dyn_v: gravity cancels): ``f_B = Q_hat_B^T a_rel + R_hat^T a_T``, so gravity and the deck's heave enter
through the *estimated relative attitude and the platform IMU* -- the relnav estimate -- while the onboard
filter only rotates the small ``a_rel``.  Until the estimate is ``valid`` (before the first normals its relative
attitude can be tens of degrees off) the feed-forward is gravity along the onboard filter's vertical instead.
The drag, which the vehicle cannot see otherwise (no airspeed, no
GNSS), is the specific force its accelerometer reads along the body x, y axes (the thrust is along body z):
low-passed (``drag_feedforward_tau``) it is subtracted from ``f``, so the thrust makes up for it at once and the
integrator is left the slow residuals.  The tilt limit is applied in ``{L}``.  An inner attitude loop at the IMU
rate turns ``-e3`` of the body towards ``f`` (body-rate command ``k_att e3 x d``), heading aligned
with the deck's (from ``Q_hat_B R_hat^T``); the collective thrust is ``m f . (-e3)``.

Phases: ``approach`` -> ``hover`` (estimate valid, error within ``hover_tolerance`` for ``hover_hold`` s) ->
``descend`` (``descent_rate``, circling the pad axis on a closing cone for excitation, the cone's closing rate
fed forward) -> [``align``: optional hold at ``align_height`` until centred within ``align_tolerance`` for
``align_hold`` s] -> ``final`` (``final_rate``,
committed: the pad leaves the camera's near range here) -> touchdown; ``waveoff`` (climb back to the hover
point, then ``hover``) when, while descending or aligning, the estimate is not ``valid``, no bearing came for
``lost_timeout`` s, the lateral error from the reference exceeds ``lateral_gate + lateral_gate_slope * height``
or the alignment times out.  With no bearing for ``lost_timeout`` s while approaching or hovering the vehicle
searches: it holds the horizontal reference and climbs towards ``search_height`` (a larger camera footprint)
instead of flying on a dead-reckoned estimate, and resumes when the pad is seen again.

The final descent uses the observer's range, from bearings and the IMUs (kept observable by the circling
reference) and, where the pad pose measures it, from ``add_vision(..., range=)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Array = np.ndarray
GRAVITY = 9.81
E3 = np.array([0.0, 0.0, 1.0])

PHASES = ("wait", "approach", "hover", "descend", "waveoff", "align", "final")


@dataclass(frozen=True)
class GuidanceParams:
    """Guidance and control parameters (SI units)."""

    hover_height: float = 4.0
    approach_speed: float = 2.0
    descent_rate: float = 0.6
    final_rate: float = 0.4
    #: below this height above the pad centre the descent continues at ``final_rate`` and is committed (no
    #: more wave-offs: the pad leaves the camera's near range); with ``align`` it first holds there until the
    #: estimate is centred within ``align_tolerance`` for ``align_hold`` s (not centred within
    #: ``align_timeout`` s: wave off).  Holding removes the excitation, so the range drifts: off by default
    align_height: float = 0.9
    align: bool = False
    align_tolerance: float = 0.08
    align_hold: float = 0.8
    align_timeout: float = 8.0
    hover_hold: float = 2.0
    hover_tolerance: float = 0.4
    #: excitation: while hovering and descending the reference circles the pad axis at ``spiral_rate``
    #: [rad/s] with radius ``min(spiral_radius, spiral_slope * (height - spiral_end_height))`` [m] (a cone,
    #: ``height`` the estimated one in the final descent), so that the relative acceleration is not along the
    #: line of sight and the range stays observable from bearings alone
    spiral_radius: float = 1.0
    spiral_slope: float = 0.25
    spiral_rate: float = 0.8
    #: the cone closes at this height [m] (the last part of the descent is straight, to centre the vehicle)
    spiral_end_height: float = 0.6
    #: the closing rate of the cone in the reference's velocity and acceleration (``_with_spiral``)
    spiral_feedforward: bool = True
    climb_rate: float = 1.0
    #: with the pad out of view while approaching or hovering the reference climbs to this height above the pad
    #: [m] (a larger camera footprint) and holds its horizontal position until the pad is seen again
    search_height: float = 8.0
    lost_timeout: float = 0.6
    #: approach on the hand-over estimate until the pad is first seen (false: search from the start).  A start
    #: with the pad just outside the view (ship-ss4 development seed 100, run 44: 50.5 deg off the camera axis)
    #: otherwise held and climbed on an estimate dead-reckoning off, never saw the pad and missed the deck
    approach_before_first_bearing: bool = True
    lateral_gate: float = 0.4
    lateral_gate_slope: float = 0.2
    #: PID on the relative position: natural frequency [rad/s], damping, integral gain [1/s^2 per m]
    omega_n: float = 1.3
    zeta: float = 0.9
    k_i: float = 0.4
    max_accel: float = 3.0
    #: largest acceleration the integrator may command (drag, biases) [m/s^2]
    max_integral: float = 2.5
    #: largest horizontal relative acceleration commanded while the estimate is not valid [m/s^2] (a
    #: pitch-limited approach; inf: no limit, the default -- measured in docs/landing.md: 1.5 lands the image runs
    #: it was made for, but less excitation lets bearing-only ranges diverge on vector runs)
    max_accel_unconverged: float = math.inf
    #: conditional integration: the integrator holds while the pad is out of view or the PID saturates
    anti_windup: bool = True
    #: time constant [s] of the low-pass on the body x, y accelerometer reading fed forward as the non-thrust
    #: specific force (drag; 0: off, the PID's integrator alone takes it out).  A multirotor's thrust is along
    #: its body z axis, so the accelerometer's body x, y components measure the rest -- rotor and body drag in
    #: the (gusty) air the vehicle cannot otherwise see (no airspeed, no GNSS); PX4's EKF2 estimates the wind
    #: from the same reading (multirotor drag fusion)
    drag_feedforward_tau: float = 0.3
    k_att: float = 7.0
    k_yaw: float = 1.0
    #: cutoff of the low-pass on the platform IMU's specific force (removes vibration) [Hz]
    target_accel_cutoff: float = 2.0

    def __post_init__(self) -> None:
        for name in (
            "hover_height",
            "approach_speed",
            "descent_rate",
            "final_rate",
            "hover_tolerance",
            "search_height",
            "climb_rate",
            "lost_timeout",
            "omega_n",
            "zeta",
            "max_accel",
            "max_accel_unconverged",
            "k_att",
            "target_accel_cutoff",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"guidance.{name} must be > 0")
        if not self.drag_feedforward_tau >= 0:
            raise ValueError("guidance.drag_feedforward_tau must be >= 0")
        if not 0 < self.align_height < self.hover_height:
            raise ValueError("guidance: need 0 < align_height < hover_height")


@dataclass(frozen=True)
class Feedback:
    """What the vehicle knows at a control instant."""

    t: float
    R: Array | None  # R_hat (B -> T); None: no relative attitude estimate (lte)
    xi: Array  # xi_hat (B)
    v: Array  # v_hat (B)
    valid: bool
    time_since_bearing: float


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _yaw(Q: Array) -> float:
    return math.atan2(Q[1, 0], Q[0, 0])


class Controller:
    """Outer guidance loop (``update``, at the control rate) and inner attitude loop (``command``, at the IMU
    rate).  Counts wave-offs; ``phase`` is one of :data:`PHASES`."""

    def __init__(self, params: GuidanceParams, mass: float, max_tilt_deg: float, control_dt: float) -> None:
        self.p = params
        self.mass = mass
        self.tan_tilt = math.tan(math.radians(max_tilt_deg))
        self.dt = control_dt
        self.phase = "wait"
        self.t_phase = 0.0
        self.wave_offs = 0
        self.ref = np.zeros(3)
        self.ref_v = np.zeros(3)
        self.integ = np.zeros(3)
        self.f_L = np.array([0.0, 0.0, -GRAVITY])  # desired specific force in L
        self.yaw_des: float | None = None
        self.in_tol_since: float | None = None
        self.a_T_f: Array | None = None  # low-passed platform specific force (T)
        self.height = math.inf
        self.a_xy_f: Array | None = None  # low-passed body x, y accelerometer reading (non-thrust specific force)
        self.Q_hat = np.eye(3)

    # ----------------------------------------------------------------------------- platform IMU
    def target_imu(self, dt: float, a_T: Array) -> None:
        """Low-pass the platform specific force as it arrives (first order)."""
        if self.a_T_f is None:
            self.a_T_f = np.array(a_T, dtype=float)
            return
        alpha = 1.0 - math.exp(-2.0 * math.pi * self.p.target_accel_cutoff * dt)
        self.a_T_f = self.a_T_f + alpha * (a_T - self.a_T_f)

    def uav_accel(self, dt: float, a_m: Array) -> None:
        """Low-pass the vehicle's body x, y accelerometer reading (first order, ``drag_feedforward_tau``): the
        specific force that is not thrust (the thrust is along body z), fed forward in ``_specific_force``."""
        tau = self.p.drag_feedforward_tau
        if tau <= 0:
            return
        a = np.array([a_m[0], a_m[1], 0.0])
        if self.a_xy_f is None:
            self.a_xy_f = a
            return
        self.a_xy_f = self.a_xy_f + (1.0 - math.exp(-dt / tau)) * (a - self.a_xy_f)

    def _set(self, phase: str, t: float) -> None:
        self.phase, self.t_phase = phase, t
        self.in_tol_since = None

    # ----------------------------------------------------------------------------- outer loop
    def update(self, fb: Feedback | None, Q_hat: Array) -> None:
        """Guidance and position control at a control instant; ``fb`` is None before the first estimate."""
        if fb is None or (self.a_T_f is None and fb.R is not None):
            self.f_L = np.array([0.0, 0.0, -GRAVITY])
            return
        t = fb.t
        self.Q_hat = Q_hat
        pos = Q_hat @ fb.xi
        vel = Q_hat @ fb.v
        self.height = -pos[2]
        # deck attitude in L; without a relative attitude (lte) the heading is held (no yaw command)
        Q_T = None if fb.R is None else Q_hat @ fb.R.T
        self.yaw_des = None if Q_T is None else _yaw(Q_T)
        self._guide(fb, pos, t)
        self.f_L = self._specific_force(fb, pos, vel, Q_T, t)

    def _guide(self, fb: Feedback, pos: Array, t: float) -> None:
        """One step of the phase machine: the phase and the reference ``ref``, ``ref_v`` (L) at ``t``."""
        p = self.p
        hover = np.array([0.0, 0.0, -p.hover_height])
        if self.phase == "wait":
            self.ref, self.ref_v = pos.copy(), np.zeros(3)
            self._set("approach", t)
        lost = not fb.valid or fb.time_since_bearing > p.lost_timeout
        # before the first bearing the approach flies on the hand-over estimate (searching then would hold a
        # reference from which a pad just outside the view may never come into it); once seen and lost, search
        never_seen = p.approach_before_first_bearing and self.phase == "approach" and math.isinf(fb.time_since_bearing)
        if self.phase in ("approach", "hover") and fb.time_since_bearing > p.lost_timeout and not never_seen:
            self._search()
        elif self.phase == "approach":
            self._to_hover(hover, p.approach_speed, t)
        elif self.phase == "hover" and not np.allclose(self.ref, hover):  # back from a search: return to hover
            self._move_ref(hover, p.climb_rate)
        elif self.phase == "hover":
            self._hover(fb, pos, hover, t)
        elif self.phase in ("descend", "align"):
            self._descend(pos, lost, t)
        elif self.phase == "final":
            self.ref = np.array([0.0, 0.0, min(self.ref[2] + p.final_rate * self.dt, 0.5)])
            self.ref_v = np.array([0.0, 0.0, p.final_rate])
        if self.phase == "waveoff":
            self._to_hover(hover, p.climb_rate, t)

    def _search(self) -> None:
        """Pad out of view while approaching or hovering: hold the horizontal reference and climb towards
        ``search_height``, where the camera's footprint is larger, until the pad is seen again.  A dead-reckoned
        estimate drifts by metres within seconds, so flying on towards it loses the pad for good."""
        p = self.p
        z = max(self.ref[2] - p.climb_rate * self.dt, -p.search_height)
        self.ref_v = np.array([0.0, 0.0, (z - self.ref[2]) / self.dt])
        self.ref = np.array([self.ref[0], self.ref[1], z])
        self.in_tol_since = None

    def _move_ref(self, target: Array, speed: float) -> None:
        """Move the reference towards ``target`` by at most ``speed`` for one control step."""
        d = target - self.ref
        step = min(np.linalg.norm(d), speed * self.dt)
        self.ref_v = d / max(np.linalg.norm(d), 1e-9) * (step / self.dt)
        self.ref = self.ref + self.ref_v * self.dt

    def _to_hover(self, hover: Array, speed: float, t: float) -> None:
        """Fly the reference to the hover point at ``speed`` (approach, wave-off); there, hover."""
        self._move_ref(hover, speed)
        if np.linalg.norm(hover - self.ref) < 1e-6:
            self.ref_v = np.zeros(3)
            self._set("hover", t)

    def _hold_in_tolerance(self, ok: bool, t: float, hold: float) -> bool:
        """Whether the condition ``ok`` has held for ``hold`` s (the timer restarts whenever it fails)."""
        if not ok:
            self.in_tol_since = None
            return False
        self.in_tol_since = t if self.in_tol_since is None else self.in_tol_since
        return t - self.in_tol_since >= hold

    def _hover(self, fb: Feedback, pos: Array, hover: Array, t: float) -> None:
        """Hover on the excitation circle; descend once valid, seeing the pad and within ``hover_tolerance`` for
        ``hover_hold`` s."""
        p = self.p
        self.ref, self.ref_v = hover, np.zeros(3)
        err = pos - self._with_spiral(t, hover)[0]
        # a position-only estimate (lte: no platform IMU, so the deck's heave is not fed forward and the height
        # follows it with the PID's lag) is held to the horizontal tolerance only, as PX4's precision landing
        # accepts the target by a horizontal radius (PLD_HACC_RAD)
        if fb.R is None:
            err = err[:2]
        ok = fb.valid and fb.time_since_bearing < p.lost_timeout and np.linalg.norm(err) < p.hover_tolerance
        if self._hold_in_tolerance(bool(ok), t, p.hover_hold):
            self._set("descend", t)

    def _descend(self, pos: Array, lost: bool, t: float) -> None:
        """Descend at ``descent_rate`` to ``align_height`` (then ``align`` or ``final``), or hold there while
        aligning; wave off when lost, off the lateral gate or (aligning) past ``align_timeout``."""
        p = self.p
        if self.phase == "descend":
            z = min(self.ref[2] + p.descent_rate * self.dt, -p.align_height)
            self.ref_v = np.array([0.0, 0.0, p.descent_rate if z < -p.align_height else 0.0])
            self.ref = np.array([0.0, 0.0, z])
            if z >= -p.align_height:
                self._set("align" if p.align else "final", t)
        else:
            self.ref, self.ref_v = np.array([0.0, 0.0, -p.align_height]), np.zeros(3)
        sp = self._with_spiral(t, self.ref)[0]
        lateral = float(np.hypot(pos[0] - sp[0], pos[1] - sp[1]))
        abort = lost or lateral > p.lateral_gate + p.lateral_gate_slope * self.height
        if self.phase == "align":
            if self._hold_in_tolerance(lateral < p.align_tolerance and not lost, t, p.align_hold):
                self._set("final", t)
            abort = abort or t - self.t_phase > p.align_timeout
        if abort and self.phase != "final":
            self.wave_offs += 1
            self._set("waveoff", t)
            self.ref = pos.copy()
            self.ref[:2] = 0.0

    def _specific_force(self, fb: Feedback, pos: Array, vel: Array, Q_T: Array | None, t: float) -> Array:
        """The desired specific force in L: a PID on the relative position about the reference plus the
        excitation circle, the feed-forward of the platform's specific force, and the tilt limit."""
        p = self.p
        ref, ref_v, ref_a = self.ref, self.ref_v, np.zeros(3)
        if self.phase in ("hover", "descend", "align", "final"):
            ref, ref_v, ref_a = self._with_spiral(t, self.ref, self.ref_v)
        kp, kd = p.omega_n**2, 2.0 * p.zeta * p.omega_n
        e, ev = pos - ref, vel - ref_v
        # conditional integration (anti-windup): the integrator is for the slow forces of a tracked hover (drag,
        # biases); it does not integrate while the pad is out of view (the error is a dead-reckoned estimate's)
        # nor while the PID saturates (a large error is the approach's, not a bias).  Integrating there wound it
        # up to its limit in every axis on ship-ss4 image run 0 and held the vehicle 40 m off the pad
        saturated = np.linalg.norm(ref_a - kp * e - kd * ev - p.k_i * self.integ) > p.max_accel
        if self.phase != "wait" and (not p.anti_windup or (fb.time_since_bearing <= p.lost_timeout and not saturated)):
            lim = p.max_integral / max(p.k_i, 1e-9)
            self.integ = np.clip(self.integ + e * self.dt, -lim, lim)
        a_rel = ref_a - kp * e - kd * ev - p.k_i * self.integ
        n = np.linalg.norm(a_rel)
        if n > p.max_accel:
            a_rel *= p.max_accel / n
        # pitch-limited until the estimate is valid: the horizontal acceleration, i.e. the tilt, stays within
        # atan(max_accel_unconverged / g).  A steep lean tilts the camera away from a pad ahead (the pad leaves
        # the image in the first seconds, when the estimate cannot yet dead-reckon) and, held for seconds, tilts
        # the onboard filter's vertical towards the thrust axis (its accelerometer sees the thrust, not gravity:
        # 13-25 deg of tilt error on ship-ss4 image run 0, and the vehicle could no longer brake)
        h = math.hypot(a_rel[0], a_rel[1])
        if not fb.valid and h > p.max_accel_unconverged:
            a_rel[:2] *= p.max_accel_unconverged / h
        # required specific force (eqs. dyn_v): f_B = Q_hat^T a_rel + R_hat^T a_T, expressed in L
        # until the estimate is valid its relative attitude may be tens of degrees off (no normal yet), and a
        # tilted R_hat^T a_T would push the vehicle sideways at g sin(error): feed forward gravity along the
        # onboard filter's vertical instead (the deck's heave acceleration is then left to the PID)
        # without a relative attitude or the platform IMU (lte): gravity only, as an autopilot's position loop
        if Q_T is None or self.a_T_f is None:
            ff = np.array([0.0, 0.0, -GRAVITY])
        elif fb.valid:
            ff = Q_T @ self.a_T_f
        else:
            ff = np.array([0.0, 0.0, -float(np.linalg.norm(self.a_T_f))])
        f_L = a_rel + ff
        # the non-thrust specific force the accelerometer reads (drag): the thrust makes up for it at once, not
        # after the integrator's slow mode (poles -0.55 +- 0.13j at the defaults: 0.4 m of lag for 0.7 m/s^2)
        if self.a_xy_f is not None:
            f_L = f_L - self.Q_hat @ self.a_xy_f
        # tilt limit in L: the specific force points up (-z); keep its horizontal part within tan(tilt) |f_z|
        fz = min(f_L[2], -0.2 * GRAVITY)
        h = math.hypot(f_L[0], f_L[1])
        hmax = self.tan_tilt * abs(fz)
        if h > hmax:
            f_L[:2] *= hmax / h
        f_L[2] = fz
        return f_L

    def _with_spiral(self, t: float, ref: Array, ref_v: Array | None = None) -> tuple[Array, Array, Array]:
        """Reference plus the excitation circle: position, velocity, acceleration (L).

        The circle's radius ``rho(h)`` closes with the height (the cone), so while descending its velocity and
        acceleration hold the closing rate ``rho_dot = spiral_slope dh/dt`` (``dh/dt = -ref_v_z``), from
        ``d/dt [rho (c, s)] = rho_dot (c, s) + rho w (-s, c)`` and ``d2/dt2 = 2 rho_dot w (-s, c) - rho w^2 (c, s)``
        (``rho_ddot = 0`` at a constant descent rate).  Without them (``spiral_feedforward = false``) the vehicle
        lagged the closing cone by 0.3-0.45 m through the descent, the integrator took that lag in, and the
        offset it left was the truth-fed loop's 0.12 m median touchdown error (ship-ss4, development seed 100)."""
        p = self.p
        h = min(-ref[2], self.height) if self.phase in ("final", "align") else -ref[2]
        cone = p.spiral_slope * max(0.0, h - p.spiral_end_height)
        rho = min(p.spiral_radius, cone)
        rv = np.zeros(3) if ref_v is None else ref_v
        closing = p.spiral_feedforward and 0.0 < cone < p.spiral_radius
        rho_dot = -p.spiral_slope * float(rv[2]) if closing else 0.0
        w = p.spiral_rate
        c, s = math.cos(w * t), math.sin(w * t)
        radial, tangential = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
        off = rho * radial
        v = rho_dot * radial + rho * w * tangential
        a = 2.0 * rho_dot * w * tangential - rho * w * w * radial
        return ref + off, rv + v, a

    # ----------------------------------------------------------------------------- inner loop
    def command(self, Q_hat: Array) -> tuple[float, Array]:
        """Collective thrust [N] and body-rate command [rad/s] from the onboard attitude estimate."""
        f_B = Q_hat.T @ self.f_L
        nf = np.linalg.norm(f_B)
        d = -f_B / nf  # desired direction of the body z axis, in body coordinates
        w = self.p.k_att * np.cross(E3, d)
        if self.yaw_des is not None:
            w[2] += self.p.k_yaw * _wrap(self.yaw_des - _yaw(Q_hat))
        thrust = self.mass * max(0.0, -f_B[2])
        return thrust, w


__all__ = ["Controller", "Feedback", "GuidanceParams", "PHASES"]
