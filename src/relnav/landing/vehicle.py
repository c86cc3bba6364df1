"""Multirotor rigid body driven as an autopilot's inner loop is: collective thrust and body-rate commands.

Frames (docs/conventions.md): inertial ``{I}`` z down, gravity ``+g e3``; body ``{B}`` x forward, z down; the
rotors push along ``-e3`` of the body.  ``Q`` maps body vectors to inertial ones, ``Q_dot = Q omega^x``.

Model (per axis, held commands over a step):

* thrust ``T_dot = (T_cmd - T) / tau_thrust`` with ``T_cmd`` clipped to ``[T_min, T_max]`` (``T_max = twr m g``);
* body rates ``omega_dot = (omega_cmd - omega) / tau_rate`` -- the rate loop of the autopilot cancels the
  gyroscopic term ``omega x J omega`` and its torque ``J omega_dot`` is limited to ``max_torque`` per axis, so the
  inertia matters when the command jumps;
* translation ``v_dot = g e3 - (T/m) Q e3 - (c_drag/m) (v - v_wind)`` (linear drag);
* the IMU at the body origin reads ``omega`` and the specific force ``a_B = Q^T (v_dot - g e3)``
  ``= -(T/m) e3 - (c_drag/m) Q^T (v - v_wind)`` (eq. pose kinematics).

The first-order responses are integrated exactly over a step (exponential), the attitude with the exact
rotation of the mean rate, the translation with Heun's rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..lie import exp_so3

Array = np.ndarray
GRAVITY = 9.81


@dataclass(frozen=True)
class VehicleParams:
    """A ~1.5 kg quadrotor.  ``twr``: thrust-to-weight ratio; time constants in s; ``max_tilt_deg`` is the
    autopilot's tilt limit (applied by the controller); ``gear`` are the landing-gear contact points in B [m];
    ``attitude_maneuver_gate`` [m/s^2]: the commanded horizontal acceleration at which the onboard attitude
    filter's accelerometer correction fades out (:class:`relnav.landing.attitude.AttitudeFilterParams`; inf,
    the default: never; 1.5 is measured in docs/landing.md)."""

    mass: float = 1.5
    inertia: tuple[float, float, float] = (0.029, 0.029, 0.055)
    twr: float = 2.0
    min_thrust_ratio: float = 0.05
    tau_thrust: float = 0.06
    tau_rate: float = 0.07
    max_rate: float = 4.0
    max_torque: tuple[float, float, float] = (1.2, 1.2, 0.4)
    drag: float = 0.15
    max_tilt_deg: float = 35.0
    gear: tuple[tuple[float, float, float], ...] = (
        (0.18, 0.18, 0.15),
        (0.18, -0.18, 0.15),
        (-0.18, 0.18, 0.15),
        (-0.18, -0.18, 0.15),
    )
    attitude_maneuver_gate: float = math.inf

    def __post_init__(self) -> None:
        for name in ("mass", "twr", "tau_thrust", "tau_rate", "max_rate", "max_tilt_deg", "attitude_maneuver_gate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"vehicle.{name} must be > 0")
        if not 1.0 < self.twr:
            raise ValueError("vehicle.twr must exceed 1 (it could not hover)")
        if not 0.0 <= self.min_thrust_ratio < 1.0 / self.twr:
            raise ValueError("vehicle.min_thrust_ratio must be in [0, 1/twr)")
        if self.drag < 0:
            raise ValueError("vehicle.drag must be >= 0")
        object.__setattr__(self, "inertia", tuple(float(x) for x in self.inertia))
        object.__setattr__(self, "max_torque", tuple(float(x) for x in self.max_torque))
        object.__setattr__(self, "gear", tuple(tuple(float(c) for c in g) for g in self.gear))
        if len(self.inertia) != 3 or len(self.max_torque) != 3 or not self.gear or any(len(g) != 3 for g in self.gear):
            raise ValueError("vehicle.inertia/max_torque need 3 values and gear points 3 coordinates")

    @property
    def hover_thrust(self) -> float:
        """Thrust that balances gravity [N] (hover trim in still air)."""
        return self.mass * GRAVITY

    @property
    def max_thrust(self) -> float:
        return self.twr * self.mass * GRAVITY

    @property
    def min_thrust(self) -> float:
        return self.min_thrust_ratio * self.mass * GRAVITY

    @property
    def max_angular_accel(self) -> Array:
        """Per-axis angular acceleration the torque limit allows [rad/s^2]."""
        return np.asarray(self.max_torque) / np.asarray(self.inertia)


@dataclass(frozen=True)
class VehicleState:
    """Truth of the vehicle: inertial position/velocity, attitude ``Q`` (B -> I), body rate, thrust."""

    t: float
    p: Array
    v: Array
    Q: Array
    omega: Array
    thrust: float

    def replace(self, **kw: object) -> "VehicleState":
        return replace(self, **kw)


def trim(params: VehicleParams, v: Array, wind: Array, yaw: float = 0.0) -> tuple[Array, float]:
    """Attitude and thrust for unaccelerated flight at inertial velocity ``v`` in ``wind``: the body axis ``-e3``
    along ``g e3 - (c/m)(v - wind)`` reversed, heading ``yaw``."""
    f = np.array([0.0, 0.0, GRAVITY]) - params.drag / params.mass * (np.asarray(v) - np.asarray(wind))
    # v_dot = 0 => (T/m) Q e3 = f  => body z axis along f
    b3 = f / np.linalg.norm(f)
    b1c = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    b2 = np.cross(b3, b1c)
    b2 /= np.linalg.norm(b2)
    b1 = np.cross(b2, b3)
    return np.column_stack([b1, b2, b3]), float(params.mass * np.linalg.norm(f))


def specific_force(params: VehicleParams, s: VehicleState, wind: Array) -> Array:
    """What the accelerometer at the body origin reads: ``-(T/m) e3 - (c/m) Q^T (v - wind)`` [m/s^2]."""
    d = params.drag / params.mass * (s.Q.T @ (s.v - wind))
    return np.array([0.0, 0.0, -s.thrust / params.mass]) - d


def _accel(params: VehicleParams, Q: Array, v: Array, thrust: float, wind: Array) -> Array:
    return np.array([0.0, 0.0, GRAVITY]) - (thrust / params.mass) * Q[:, 2] - params.drag / params.mass * (v - wind)


def step(
    params: VehicleParams, s: VehicleState, h: float, thrust_cmd: float, rate_cmd: Array, wind: Array
) -> VehicleState:
    """Advance the vehicle by ``h`` seconds with the commands held (see the module docstring)."""
    Tc = min(max(float(thrust_cmd), params.min_thrust), params.max_thrust)
    wc = np.clip(np.asarray(rate_cmd, dtype=float), -params.max_rate, params.max_rate)
    aT = math.exp(-h / params.tau_thrust)
    T1 = Tc + (s.thrust - Tc) * aT
    dw = (1.0 - math.exp(-h / params.tau_rate)) * (wc - s.omega)
    lim = params.max_angular_accel * h
    w1 = s.omega + np.clip(dw, -lim, lim)
    Q1 = s.Q @ exp_so3(0.5 * h * (s.omega + w1))
    a0 = _accel(params, s.Q, s.v, s.thrust, wind)
    v_pred = s.v + h * a0
    a1 = _accel(params, Q1, v_pred, T1, wind)
    v1 = s.v + 0.5 * h * (a0 + a1)
    p1 = s.p + h * s.v + h * h / 6.0 * (2.0 * a0 + a1)
    return VehicleState(t=s.t + h, p=p1, v=v1, Q=Q1, omega=w1, thrust=T1)


@dataclass(frozen=True)
class Wind:
    """Mean wind plus Ornstein-Uhlenbeck gusts (std ``gust_std`` per axis, correlation time ``gust_tau``)."""

    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std: float = 0.0
    gust_tau: float = 2.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean", tuple(float(x) for x in self.mean))
        if len(self.mean) != 3 or self.gust_std < 0 or self.gust_tau <= 0:
            raise ValueError("wind.mean needs 3 values, gust_std >= 0, gust_tau > 0")

    def sample(self, n: int, h: float, rng: np.random.Generator) -> Array:
        """``n`` wind vectors at spacing ``h`` (exact OU discretisation)."""
        out = np.empty((n, 3))
        a = math.exp(-h / self.gust_tau)
        q = self.gust_std * math.sqrt(1.0 - a * a)
        g = rng.normal(scale=self.gust_std, size=3)
        e = rng.normal(size=(n, 3)) * q
        for k in range(n):
            out[k] = g
            g = a * g + e[k]
        return out + np.asarray(self.mean)


__all__ = ["GRAVITY", "VehicleParams", "VehicleState", "Wind", "specific_force", "step", "trim"]
