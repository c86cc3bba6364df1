"""Frame conversions of logged IMUs: FLU -> FRD, the target IMU's mounting (``R_TI``, ``p_TI``) and the
synthetic IMU of a pad that has none.

relnav's frames are z-down (docs/conventions.md): B is the UAV IMU's axes converted to FRD, T the pad frame
(z into the pad).  A ROS (REP-103) IMU is FLU: at rest its accelerometer reads ``+9.81`` on z; the FRD
reading of the same sample is ``diag(1, -1, -1)`` times it (a rotation by pi about x, exact in floating point).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

Array = np.ndarray

G = 9.81
#: FLU -> FRD (and back): rotation by pi about the x axis
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])


def to_frd(x: Array, frame: str) -> Array:
    """Vectors ``x`` (N, 3) given in an IMU's ``frame`` ("flu" or "frd") in its FRD axes."""
    x = np.asarray(x, dtype=float)
    if frame == "frd":
        return x
    if frame == "flu":
        return x * np.array([1.0, -1.0, -1.0])  # == x @ FLU_TO_FRD.T, exactly
    raise InputError(f"frame must be 'flu' or 'frd', got {frame!r}", where="frame")


def angular_acceleration(t: Array, omega: Array) -> Array:
    """``omega_dot`` from gyro samples by second-order finite differences (:func:`numpy.gradient` on the
    sample times; one-sided at the ends).  A single sample gives zeros."""
    t = np.asarray(t, dtype=float)
    omega = np.asarray(omega, dtype=float)
    if len(t) < 2:
        return np.zeros_like(omega)
    return np.gradient(omega, t, axis=0, edge_order=2 if len(t) > 2 else 1)


def transport_to_pad(t: Array, omega_T: Array, a_I: Array, p_TI: Array) -> Array:
    """Specific force at the pad centre from an IMU at ``p_TI`` (in T) on the same rigid body.

    For a rigid body the specific force at the point ``r = p_TI`` is ``a_I = a_0 + omega_dot x r +
    omega x (omega x r)`` (all in T), so ``a_0 = a_I - omega_dot x r - omega x (omega x r)``, with
    ``omega_dot`` from the gyro (:func:`angular_acceleration`).  Example: a ship's IMU 20 m from the deck pad,
    rolling +-5 deg at 0.1 Hz, sees ~0.7 m/s^2 of lever-arm acceleration that this removes.
    """
    r = np.asarray(p_TI, dtype=float)
    if not np.any(r):
        return np.asarray(a_I, dtype=float)
    w = np.asarray(omega_T, dtype=float)
    wd = angular_acceleration(t, w)
    return a_I - np.cross(wd, r) - np.cross(w, np.cross(w, r))


def specific_force_at(a_0: Array, omega: Array, omega_dot: Array, r: Array) -> Array:
    """The forward model (for simulators): specific force at the point ``r`` of a rigid body whose origin has
    specific force ``a_0``: ``a_0 + omega_dot x r + omega x (omega x r)`` (all in the body frame)."""
    r = np.asarray(r, dtype=float)
    w = np.asarray(omega, dtype=float)
    return np.asarray(a_0, float) + np.cross(omega_dot, r) + np.cross(w, np.cross(w, r))


def target_in_pad_frame(
    t: Array, omega: Array, acc: Array, frame: str, R_TI: Array, p_TI: Array
) -> tuple[Array, Array]:
    """Target IMU samples (IMU axes, ``frame``) -> ``(omega_T, a_T)`` of the pad frame at the pad centre:
    ``omega_T = R_TI to_frd(omega)``, ``a_T`` = the transported ``R_TI to_frd(acc)``."""
    R = np.asarray(R_TI, dtype=float)
    w = to_frd(omega, frame) @ R.T
    a = to_frd(acc, frame) @ R.T
    return w, transport_to_pad(t, w, a, p_TI)


def synthetic_target(n: int) -> tuple[Array, Array]:
    """The IMU of a pad without one (``static``: fixed and level; ``level``: constant velocity, not rotating):
    ``omega_T = 0`` and ``a_T = -g e3`` (``v_dot = Q_T a_T + g e3 = 0`` with ``Q_T = I``) on every sample.

    What this costs (docs/logs.md): with ``omega_T = 0`` and ``a_T`` constant along the pad axis, the normal
    fixes roll and pitch of ``R`` but nothing excites the yaw about the pad axis (PE eta fails, Assumption 1
    fails because ``a_T x eta`` is zero for a level pad): the relative yaw stays at its initial value, while
    ``xi`` and ``v`` remain observable from bearings when the UAV moves (PE pv).  A pad that does accelerate
    or tilt (a truck braking, a rolling deck) makes the synthetic IMU wrong by that acceleration / rotation.
    """
    return np.zeros((n, 3)), np.tile(np.array([0.0, 0.0, -G]), (n, 1))
