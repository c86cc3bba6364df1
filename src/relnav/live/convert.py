"""Frame conversions of what ``relnav live`` reads (the detector's messages) and what it sends (per autopilot).

relnav's frames (docs/conventions.md): B = the UAV IMU's axes in FRD, T = the pad frame (z into the pad),
``R`` maps B-vectors to T, ``xi = Q_B^T (p_B - p_T)`` is the pad centre -> UAV in B, the camera centre is
``p_BC`` in B and the bearing is the camera centre's, ``(xi + p_BC)/|xi + p_BC|``; the normal is ``eta = R^T e3``.

Read:

* ``TARGET_RELATIVE`` in ``TARGET_OBS_FRAME_BODY_FRD``: ``(x, y, z)`` is the pad centre from the vehicle's IMU,
  so ``xi = -(x, y, z)``; ``q_target`` rotates pad-frame vectors into FRD (``R^T``), so the normal is its third
  column.  The bearing's and the range's sigmas come from ``pos_std`` (the position covariance
  ``diag(pos_std^2)`` projected on the tangent plane of the bearing and on the bearing); the normal's sigma is
  the map's declared one.  ``TARGET_OBS_FRAME_LOCAL_OFFSET_NED`` is rotated into FRD with the vehicle attitude.
* ``LANDING_TARGET``: ``MAV_FRAME_BODY_FRD`` / ``LOCAL_FRD`` with ``position_valid`` as a body-frame position
  like the above; otherwise the angles in the map's camera frame C (image x right, y down), ``distance`` as the
  range, ``q`` (if non-zero) as the pad's orientation in C (:func:`relnav.logs.vision.from_landing_target`).

Sent (``-xi`` is the pad centre from the vehicle in FRD):

* ``px4``: ``LANDING_TARGET`` in ``MAV_FRAME_LOCAL_NED``, ``position_valid = 1``: ``p_T = p_B - Q_B xi`` with
  ``p_B`` (LOCAL_POSITION_NED) and ``Q_B`` (ATTITUDE_QUATERNION, else ATTITUDE) interpolated to the estimate's
  time; ``q`` = the pad's attitude ``Q_T = Q_B R^T``.
* ``ardupilot``: ``LANDING_TARGET`` in ``MAV_FRAME_BODY_FRD``: ``(x, y, z) = -xi``, ``distance = |xi|`` (> 0),
  the angles of the same ray in a downward camera (``angle_x = atan2(y, z)``, ``angle_y = atan2(-x, z)``).
* ``px4-vte``: ``TARGET_RELATIVE`` in ``TARGET_OBS_FRAME_BODY_FRD``: ``-xi`` with ``pos_std = sqrt(diag P_xi)``,
  ``q_target = R^T``, ``q_sensor = Q_B`` (FRD -> NED, so PX4's yaw of ``q_sensor q_target`` is the pad's), and
  ``yaw_std`` (the coupled observer's ``sqrt(P_theta)``; pi for the cascade, which has no yaw information).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from .record import matrix_to_quat_wxyz, quat_wxyz_to_matrix

Array = np.ndarray

OBS_FRAME_LOCAL_NED, OBS_FRAME_BODY_FRD, OBS_FRAME_LOCAL_OFFSET_NED = 0, 1, 2
MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD, MAV_FRAME_LOCAL_FRD = 1, 12, 20
TYPE_VISION_FIDUCIAL = 2


@dataclass(frozen=True)
class VisionSample:
    """A detection in relnav's terms: camera-centred ``bearing`` (B), ``normal`` (B) or None, ``range`` [m] or
    None, the sigmas (None: not known) and the capture stamp as sent (``stamp_us``; its clock decided by the
    caller)."""

    stamp_us: int
    bearing: Array
    normal: Array | None
    range: float | None
    bearing_sigma: float | None
    range_sigma: float | None


def _from_body_position(
    stamp_us: int, xi: Array, p_BC: Array, pos_std: Any, normal: Array | None
) -> VisionSample | None:
    c = xi + p_BC
    r = float(np.linalg.norm(c))
    if not r > 1e-6 or not math.isfinite(r):
        return None
    b = c / r
    sb = sr = None
    s = np.asarray(pos_std, float) if pos_std is not None else None
    if s is not None and np.all(np.isfinite(s)) and np.any(s > 0):
        S = np.diag(s * s)
        T = np.eye(3) - np.outer(b, b)
        sb = math.sqrt(max(float(np.trace(T @ S @ T)) / 2.0, 0.0)) / r
        sr = math.sqrt(max(float(b @ S @ b), 0.0))
        sb = sb if sb > 0 else None
        sr = sr if sr > 0 else None
    return VisionSample(stamp_us, b, normal, r, sb, sr)


def from_target_relative(msg: Any, p_BC: Array, Q_B: Array | None = None) -> VisionSample | None:
    """A detector's ``TARGET_RELATIVE`` (see the module docstring); None if it cannot be used (frame, zero
    vector, LOCAL_OFFSET_NED without an attitude)."""
    pos = np.array([float(msg.x), float(msg.y), float(msg.z)])
    q = [float(v) for v in msg.q_target]
    M = quat_wxyz_to_matrix(q) if any(q) and all(math.isfinite(v) for v in q) else None
    frame = int(msg.frame)
    if frame == OBS_FRAME_LOCAL_OFFSET_NED:
        if Q_B is None:
            return None
        pos = Q_B.T @ pos  # NED -> FRD
        M = None if M is None else Q_B.T @ M
    elif frame != OBS_FRAME_BODY_FRD:
        return None
    if not np.all(np.isfinite(pos)):
        return None
    normal = None if M is None else M[:, 2].copy()
    return _from_body_position(int(msg.timestamp), -pos, p_BC, list(msg.pos_std), normal)


def from_landing_target(msg: Any, R_BC: Array, p_BC: Array) -> VisionSample | None:
    """A detector's ``LANDING_TARGET`` (see the module docstring); None if it cannot be used."""
    frame = int(msg.frame)
    q = [float(v) for v in msg.q]
    valid = bool(getattr(msg, "position_valid", 0))
    if valid and frame in (MAV_FRAME_BODY_FRD, MAV_FRAME_LOCAL_FRD):
        pos = np.array([float(msg.x), float(msg.y), float(msg.z)])
        if not np.all(np.isfinite(pos)):
            return None
        return _from_body_position(int(msg.time_usec), -pos, p_BC, None, None)
    ax, ay = float(msg.angle_x), float(msg.angle_y)
    if not (math.isfinite(ax) and math.isfinite(ay)) or abs(ax) >= math.pi / 2 or abs(ay) >= math.pi / 2:
        return None
    d = np.array([math.tan(ax), math.tan(ay), 1.0])
    d /= np.linalg.norm(d)
    b = -(np.asarray(R_BC, float) @ d)
    dist = float(msg.distance)
    r = dist if math.isfinite(dist) and dist > 0 else None
    normal = None
    if any(q) and abs(math.sqrt(sum(v * v for v in q)) - 1.0) < 0.1:
        normal = np.asarray(R_BC, float) @ quat_wxyz_to_matrix(q)[:, 2]
    return VisionSample(int(msg.time_usec), b, normal, r, None, None)


# ------------------------------------------------------------------------------------------ the vehicle


class VehicleTrack:
    """The autopilot's recent ``LOCAL_POSITION_NED`` and attitude on the bridge clock [us], interpolated to a time
    (linear for the position, normalised linear for the quaternion: the samples are close).  Bounded."""

    def __init__(self, keep: int = 64) -> None:
        self._pt: deque[float] = deque(maxlen=keep)
        self._p: deque[Array] = deque(maxlen=keep)
        self._qt: deque[float] = deque(maxlen=keep)
        self._q: deque[Array] = deque(maxlen=keep)

    def add_position(self, t_us: float, p: Any, v: Any) -> None:
        if self._pt and t_us <= self._pt[-1]:
            return
        self._pt.append(t_us)
        self._p.append(np.array([*p, *v], float))

    def add_attitude(self, t_us: float, q_wxyz: Any) -> None:
        q = np.asarray(q_wxyz, float)
        if self._qt and t_us <= self._qt[-1] or not np.all(np.isfinite(q)) or not np.linalg.norm(q) > 0:
            return
        if self._q and float(q @ self._q[-1]) < 0:
            q = -q  # the same rotation, on the same hemisphere as the previous one
        self._qt.append(t_us)
        self._q.append(q / np.linalg.norm(q))

    @property
    def has_attitude(self) -> bool:
        return bool(self._q)

    @property
    def has_position(self) -> bool:
        return bool(self._p)

    @staticmethod
    def _interp(ts: deque[float], xs: deque[Array], t: float) -> Array:
        # bisect_left, searched from the newest end: the asked time is almost always near it (a deque indexes
        # its ends in O(1); a list copy of it at every output cost more than the interpolation)
        n = len(ts)
        k = n
        while k > 0 and ts[k - 1] >= t:
            k -= 1
        if k <= 0:
            return xs[0]
        if k >= n:  # beyond the newest sample: extrapolated by the last two (at most 0.2 s)
            if n < 2:
                return xs[-1]
            t0, t1 = ts[-2], ts[-1]
            s = min(t - t1, 200_000.0) / (t1 - t0)
            return xs[-1] + s * (xs[-1] - xs[-2])
        t0, t1 = ts[k - 1], ts[k]
        s = (t - t0) / (t1 - t0)
        return xs[k - 1] + s * (xs[k] - xs[k - 1])

    def attitude(self, t_us: float) -> Array | None:
        """``Q_B`` (FRD -> NED) at ``t_us``, or None without an attitude."""
        if not self._q:
            return None
        return quat_wxyz_to_matrix(self._interp(self._qt, self._q, t_us))  # it normalises

    def position(self, t_us: float) -> Array | None:
        """``p_B`` in local NED at ``t_us``; beyond the newest sample extrapolated with its velocity."""
        if not self._p:
            return None
        if t_us > self._pt[-1]:
            last = self._p[-1]
            dt = min(t_us - self._pt[-1], 200_000.0) * 1e-6
            return last[:3] + dt * last[3:]
        return self._interp(self._pt, self._p, t_us)[:3]


def euler_to_matrix(roll: float, pitch: float, yaw: float) -> Array:
    """``Q_B`` (FRD -> NED) of MAVLink's ATTITUDE (ZYX Euler angles)."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    return np.array(
        [
            [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
            [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
            [-sp, sr * cp, cr * cp],
        ]
    )


# ------------------------------------------------------------------------------------------ outputs


def _angles(d: Array) -> tuple[float, float]:
    """Angles of a body-frame ray ``d`` (pad from vehicle) as a downward camera sees it."""
    return math.atan2(float(d[1]), float(d[2])), math.atan2(-float(d[0]), float(d[2]))


def landing_target_local_ned(mav: Any, t_us: int, xi: Array, R: Array, p_B: Array, Q_B: Array) -> Any:
    """PX4: ``LANDING_TARGET`` in ``MAV_FRAME_LOCAL_NED`` (see the module docstring)."""
    d = -np.asarray(xi, float)
    p_T = np.asarray(p_B, float) + Q_B @ d
    ax, ay = _angles(d)
    q = matrix_to_quat_wxyz(Q_B @ np.asarray(R, float).T)
    dist = float(np.linalg.norm(d))
    return mav.landing_target_encode(
        int(t_us), 0, MAV_FRAME_LOCAL_NED, ax, ay, dist, 0.0, 0.0, float(p_T[0]), float(p_T[1]), float(p_T[2]), q,
        TYPE_VISION_FIDUCIAL, 1,
    )  # fmt: skip


def landing_target_body_frd(mav: Any, t_us: int, xi: Array, R: Array) -> Any:
    """ArduPilot: ``LANDING_TARGET`` in ``MAV_FRAME_BODY_FRD``, ``distance = |(x, y, z)|``."""
    d = -np.asarray(xi, float)
    ax, ay = _angles(d)
    x, y, z = (float(np.float32(v)) for v in d)
    dist = math.sqrt(x * x + y * y + z * z)  # of the float32 components the autopilot reads
    q = matrix_to_quat_wxyz(np.asarray(R, float).T)
    return mav.landing_target_encode(
        int(t_us), 0, MAV_FRAME_BODY_FRD, ax, ay, dist, 0.0, 0.0, x, y, z, q, TYPE_VISION_FIDUCIAL, 1
    )


def target_relative_out(mav: Any, t_us: int, xi: Array, R: Array, P: Array, yaw_std: float, Q_B: Array | None) -> Any:
    """PX4's vision target estimator: ``TARGET_RELATIVE`` in ``TARGET_OBS_FRAME_BODY_FRD``."""
    d = -np.asarray(xi, float)
    std = [float(math.sqrt(max(P[i, i], 0.0))) for i in range(3)]
    q_t = matrix_to_quat_wxyz(np.asarray(R, float).T)
    q_s = (0.0, 0.0, 0.0, 0.0) if Q_B is None else matrix_to_quat_wxyz(Q_B)
    return mav.target_relative_encode(
        int(t_us), 0, OBS_FRAME_BODY_FRD, float(d[0]), float(d[1]), float(d[2]), std, float(yaw_std), q_t, q_s,
        TYPE_VISION_FIDUCIAL,
    )  # fmt: skip
