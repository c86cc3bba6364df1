"""Vision in the forms practitioners log, converted to relnav's body-frame measurements.

Every kind yields, per sample, the bearing ``y = (xi + p_BC)/|xi + p_BC|`` (pad centre -> camera centre, in
B) and the normal ``eta = R^T e3`` (pad axis in B) of docs/conventions.md, plus where the source measures it
the range ``|xi + p_BC|`` (pad centre -> camera centre) and the relative position ``xi`` itself.  With the
camera mounting ``R_BC`` (optical frame C -> B) and ``p_BC`` (camera centre in B), a pose ``(R_CT, p_CT)`` of
the pad frame T in C (p_CT: pad centre in C) gives exactly

* ``bearing = -R_BC p_CT / |p_CT|``,
* ``normal = R_BC R_CT e3``,
* ``range = |p_CT|`` and ``xi = -R_BC p_CT - p_BC``.

Kinds: ``pad_pose`` (pose of T in C, as marker detectors publish; with ``pad_frame_rotation`` ``R_DT`` when
the detector's tag frame D differs from T: ``R_CT = R_CD R_DT``), ``landing_target`` (MAVLink
``LANDING_TARGET``: ``angle_x``/``angle_y`` are the target's angular offsets in the camera image, i.e. the
ray ``(tan angle_x, tan angle_y, 1)`` in C; ``distance`` the range; when ``position_valid`` the quaternion
``q`` is read as ``R_CD``), ``corners`` and ``image`` (through :func:`relnav.vision.measure`) and
``bearing_normal`` (body-frame vectors, passed through).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

Array = np.ndarray

E3 = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class VisionSamples:
    """Converted vision: times ``t`` (M,) on the log's clock, arrival times (NaN: unknown), body-frame
    ``bearing``/``normal`` (M, 3; NaN rows: not measured), ``range`` (M,) and ``xi`` (M, 3) (NaN: not
    measured); ``range_sigma`` (M,) the range's 1-sigma where the source gives it (e.g. a pose covariance),
    else None."""

    t: Array
    t_arrival: Array
    bearing: Array
    normal: Array
    range: Array
    xi: Array
    range_sigma: Array | None = None

    def __len__(self) -> int:
        return int(len(self.t))

    def select(self, keep: Array) -> "VisionSamples":
        """The samples where ``keep`` (bool or index array)."""
        return VisionSamples(
            self.t[keep],
            self.t_arrival[keep],
            self.bearing[keep],
            self.normal[keep],
            self.range[keep],
            self.xi[keep],
            None if self.range_sigma is None else self.range_sigma[keep],
        )


def quat_to_matrix(q_xyzw: Array) -> Array:
    """Rotation matrices (N, 3, 3) of unit quaternions ``(x, y, z, w)`` (ROS order), normalised first.
    Zero or non-finite quaternions give NaN matrices."""
    q = np.asarray(q_xyzw, dtype=float).reshape(-1, 4)
    n = np.linalg.norm(q, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / n
    x, y, z, w = q.T
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def from_pad_pose(
    t: Array,
    p_CT: Array,
    q_CD: Array,
    R_BC: Array,
    p_BC: Array,
    R_DT: Array | None = None,
    t_arrival: Array | None = None,
    cov_p: Array | None = None,
) -> VisionSamples:
    """``pad_pose``: position ``p_CT`` (M, 3) of the pad centre and orientation ``q_CD`` (M, 4, x y z w) of the
    detector's tag frame D in the camera optical frame; ``R_DT`` maps T to D (default identity: D = T).
    ``cov_p`` (M, 3, 3), the position covariance in C (``PoseWithCovarianceStamped``), gives the range's
    1-sigma ``sqrt(u^T cov_p u)``, ``u = p_CT/|p_CT|`` (all-zero covariances, "unknown" in ROS, give NaN)."""
    p = np.asarray(p_CT, dtype=float).reshape(-1, 3)
    R_CT = quat_to_matrix(q_CD) @ (np.eye(3) if R_DT is None else np.asarray(R_DT, float))
    R_BC = np.asarray(R_BC, float)
    rng = np.linalg.norm(p, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        bearing = -(p @ R_BC.T) / rng[:, None]
    normal = R_BC @ R_CT @ E3
    xi = -(p @ R_BC.T) - np.asarray(p_BC, float)
    bad = ~(rng > 0) | ~np.isfinite(rng)
    bearing[bad], xi[bad], rng = np.nan, np.nan, np.where(bad, np.nan, rng)
    normal[~np.all(np.isfinite(normal), axis=1)] = np.nan
    sig = None
    if cov_p is not None:
        C = np.asarray(cov_p, float).reshape(-1, 3, 3)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = p / rng[:, None]
            var = np.einsum("ni,nij,nj->n", u, C, u)
        sig = np.where((var > 0) & np.isfinite(var), np.sqrt(np.abs(var)), np.nan)
    return VisionSamples(np.asarray(t, float), _arrival(t, t_arrival), bearing, normal, rng, xi, sig)


def from_landing_target(
    t: Array,
    angle_x: Array,
    angle_y: Array,
    distance: Array,
    R_BC: Array,
    p_BC: Array,
    q: Array | None = None,
    position_valid: Array | None = None,
    R_DT: Array | None = None,
    t_arrival: Array | None = None,
) -> VisionSamples:
    """``landing_target`` (MAVLink ``LANDING_TARGET`` from a camera-based sensor).

    The ray to the target in C is ``d = (tan angle_x, tan angle_y, 1)/|.|`` (angles in rad, positive x right
    and y down in the image), so ``bearing = -R_BC d``; ``distance > 0`` is the range (pad centre -> camera,
    ``xi = -R_BC d distance - p_BC``); ``q`` (w, x, y, z as MAVLink sends it) gives the normal
    ``R_BC R(q) R_DT e3`` on samples with ``position_valid``.
    """
    ax, ay = np.asarray(angle_x, float), np.asarray(angle_y, float)
    d = np.stack([np.tan(ax), np.tan(ay), np.ones_like(ax)], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    R_BC = np.asarray(R_BC, float)
    bearing = -(d @ R_BC.T)
    dist = np.asarray(distance, float)
    rng = np.where(np.isfinite(dist) & (dist > 0), dist, np.nan)
    xi = -(d @ R_BC.T) * rng[:, None] - np.asarray(p_BC, float)
    normal = np.full_like(bearing, np.nan)
    if q is not None:
        qw = np.asarray(q, float).reshape(-1, 4)
        valid = np.ones(len(qw), bool) if position_valid is None else np.asarray(position_valid).astype(bool)
        valid &= np.abs(np.linalg.norm(qw, axis=1) - 1.0) < 0.1
        if valid.any():
            R = quat_to_matrix(qw[valid][:, [1, 2, 3, 0]]) @ (np.eye(3) if R_DT is None else np.asarray(R_DT))
            normal[valid] = R_BC @ R @ E3
    return VisionSamples(np.asarray(t, float), _arrival(t, t_arrival), bearing, normal, rng, xi)


def from_bearing_normal(t: Array, bearing: Array, normal: Array, t_arrival: Array | None = None) -> VisionSamples:
    """``bearing_normal``: relnav's own body-frame vectors (bearing of the camera centre; NaN: not measured)."""
    b = np.asarray(bearing, float).reshape(-1, 3)
    n = np.asarray(normal, float).reshape(-1, 3)
    nan = np.full(len(b), np.nan)
    return VisionSamples(np.asarray(t, float), _arrival(t, t_arrival), b, n, nan, np.full((len(b), 3), np.nan))


def from_measurements(t: Array, meas: list, t_arrival: Array | None = None) -> VisionSamples:
    """``corners`` / ``image``: :class:`relnav.vision.VisionMeasurement` per frame -> samples.  The range and
    ``xi`` come from the planar pose when :func:`relnav.vision.measure` gives one (``position``)."""
    m = len(meas)
    b, n, xi = (np.full((m, 3), np.nan) for _ in range(3))
    rng = np.full(m, np.nan)
    for k, vm in enumerate(meas):
        if vm.bearing is not None:
            b[k] = vm.bearing
        if vm.normal is not None:
            n[k] = vm.normal
        if vm.position is not None:
            xi[k] = vm.position
    return VisionSamples(np.asarray(t, float), _arrival(t, t_arrival), b, n, rng, xi)


def with_range_from_xi(v: VisionSamples, p_BC: Array) -> VisionSamples:
    """Fill the range ``|xi + p_BC|`` where ``xi`` is measured but the range is not."""
    r = np.linalg.norm(v.xi + np.asarray(p_BC, float), axis=1)
    rng = np.where(np.isnan(v.range), r, v.range)
    return VisionSamples(v.t, v.t_arrival, v.bearing, v.normal, rng, v.xi, v.range_sigma)


def _arrival(t: Array, t_arrival: Array | None) -> Array:
    t = np.asarray(t, float)
    if t_arrival is None:
        return np.full(len(t), np.nan)
    a = np.asarray(t_arrival, float)
    if a.shape != t.shape:
        raise InputError(f"arrival times have shape {a.shape}, expected {t.shape}", where="t_arrival")
    return a
