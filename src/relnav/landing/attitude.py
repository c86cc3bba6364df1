"""The UAV's own attitude: a plain complementary (Mahony) filter on its IMU, as an autopilot runs it.

``Q_hat_dot = Q_hat (omega - b_hat + k_P w)^x``, ``b_hat_dot = -k_I w`` with the correction
``w = u x u_hat`` between the measured gravity direction ``u = -a_B/|a_B|`` and its prediction
``u_hat = Q_hat^T e3`` (Mahony, Hamel, Pflimlin 2008, the explicit complementary filter).  The accelerometer
sees gravity only when the vehicle does not accelerate, so the correction is down-weighted when ``|a_B|``
departs from ``g`` (``accel_gate``), and the tilt errs by roughly ``|v_dot| / g`` times the filter's high-pass
response during manoeuvres -- the realistic error the controller lives with.  There is no magnetometer: the
heading drifts with the gyro's z bias, which the landing controller does not need (it works relative to the
deck).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..lie import exp_so3

Array = np.ndarray
GRAVITY = 9.81


@dataclass(frozen=True)
class AttitudeFilterParams:
    """Gains [1/s] of the explicit complementary filter; ``accel_gate``: relative deviation of ``|a_B|`` from
    ``g`` at which the accelerometer correction fades to zero; ``maneuver_gate`` [m/s^2]: the horizontal
    acceleration the vehicle *commands* at which it fades to zero too (inf: not used).

    Why the second gate: a multirotor's accelerometer sees the thrust (and a little rotor drag), not gravity.
    Leaning 20 deg to accelerate at constant height, ``|a_B| = g / cos 20 deg`` is within 6 % of ``g`` -- the
    first gate barely fades -- and within ``1 / k_P`` seconds the filter takes the thrust axis for the vertical.
    The controller then believes itself level while it leans and cannot brake (ship-ss4 image run 0: 13 deg of
    tilt error 3 s into the approach, a 14 m overshoot).  The commanded acceleration is known on board, so the
    correction can be suspended while it is large (the gyro, calibrated at rest, holds the tilt meanwhile:
    ~0.06 deg/s at the turn-on bias).  Opt-in (``VehicleParams.attitude_maneuver_gate``): on the vector-loop
    ship-ss4 runs it did not help (docs/landing.md)."""

    k_P: float = 1.0
    k_I: float = 0.05
    accel_gate: float = 0.15
    maneuver_gate: float = math.inf

    def __post_init__(self) -> None:
        if self.k_P <= 0 or self.k_I < 0 or self.accel_gate <= 0 or not self.maneuver_gate > 0:
            raise ValueError("attitude filter: k_P > 0, k_I >= 0, accel_gate > 0, maneuver_gate > 0")


class AttitudeFilter:
    """Streaming explicit complementary filter.  ``update(dt, omega_B, a_B)`` integrates one IMU interval."""

    def __init__(
        self, Q0: Array, params: AttitudeFilterParams = AttitudeFilterParams(), bias0: Array | None = None
    ) -> None:
        self.params = params
        self.Q = np.array(Q0, dtype=float)
        self.bias = np.zeros(3) if bias0 is None else np.array(bias0, dtype=float)

    @staticmethod
    def level(a_B: Array, yaw: float = 0.0) -> Array:
        """Attitude with the measured gravity direction ``-a_B/|a_B|`` as body-frame ``Q^T e3`` and heading ``yaw``."""
        u = -np.asarray(a_B, dtype=float)
        u = u / np.linalg.norm(u)
        # Q^T e3 = u: the inertial z axis expressed in body coordinates is u, so Q's third row is u
        roll = math.atan2(u[1], u[2])
        pitch = -math.asin(max(-1.0, min(1.0, u[0])))
        cr, sr, cp, sp, cy, sy = (
            math.cos(roll),
            math.sin(roll),
            math.cos(pitch),
            math.sin(pitch),
            math.cos(yaw),
            math.sin(yaw),
        )
        Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
        Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        return Rz @ Ry @ Rx

    def update(self, dt: float, omega_B: Array, a_B: Array, maneuver: float = 0.0) -> None:
        """One IMU interval ``dt``: gyro ``omega_B``, accelerometer ``a_B``; ``maneuver`` [m/s^2] the horizontal
        acceleration the controller commands (fades the accelerometer correction, ``maneuver_gate``)."""
        p = self.params
        n = math.sqrt(float(a_B @ a_B))
        w_corr = np.zeros(3)
        dev = abs(n - GRAVITY) / GRAVITY
        fade = 1.0 - min(1.0, maneuver / p.maneuver_gate) if math.isfinite(p.maneuver_gate) else 1.0
        if n > 1e-6 and dev < p.accel_gate and fade > 0.0:
            weight = (1.0 - dev / p.accel_gate) * fade
            u = -a_B / n
            u_hat = self.Q[2, :]  # Q^T e3
            w_corr = weight * np.cross(u, u_hat)
        self.bias = self.bias - p.k_I * dt * w_corr
        self.Q = self.Q @ exp_so3(dt * (omega_B - self.bias + p.k_P * w_corr))

    def tilt_error_deg(self, Q_true: Array) -> float:
        """Angle between the estimated and true vertical in the body frame [deg]."""
        c = float(np.clip(self.Q[2, :] @ Q_true[2, :], -1.0, 1.0))
        return math.degrees(math.acos(c))


__all__ = ["AttitudeFilter", "AttitudeFilterParams"]
