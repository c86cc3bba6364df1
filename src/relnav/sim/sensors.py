"""Synthetic sensors derived from one pair of trajectories: both IMUs, bearing and normal (seeded).

Everything is noise free unless asked: noise densities, constant biases, vision angular noise and dropouts
are options of :class:`SensorConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..lie import exp_so3
from .trajectory import BodyMotion, Kinematics

Array = np.ndarray


def _v3(x: object) -> tuple[float, float, float]:
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (3,):
        raise ValueError("expected 3 components")
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass(frozen=True)
class ImuNoise:
    """White noise densities and constant biases of one IMU.

    ``gyro_density`` [rad/s/sqrt(Hz)] and ``accel_density`` [m/s^2/sqrt(Hz)]: a sample at rate ``f`` has
    standard deviation ``density * sqrt(f)``.
    """

    gyro_density: float = 0.0
    accel_density: float = 0.0
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "gyro_bias", _v3(self.gyro_bias))
        object.__setattr__(self, "accel_bias", _v3(self.accel_bias))


@dataclass(frozen=True)
class SensorConfig:
    """Rates, noise and availability of the simulated sensors.

    ``vision_rate`` is the camera rate; ``normal_max_range`` makes the normal available only closer than that
    range (the paper's hierarchical measurements: the bearing is robust far away, the normal needs a clearly
    visible pad).  ``dropouts`` are ``(start, end)`` intervals [s] without any vision.
    ``bearing_noise``/``normal_noise`` are angular standard deviations per tangent axis [rad].
    """

    imu_rate: float = 200.0
    vision_rate: float = 50.0
    p_BC: tuple[float, float, float] = (0.0, 0.0, 0.0)
    uav_imu: ImuNoise = field(default_factory=ImuNoise)
    target_imu: ImuNoise = field(default_factory=ImuNoise)
    bearing_noise: float = 0.0
    normal_noise: float = 0.0
    normal_max_range: float = float("inf")
    dropouts: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "p_BC", _v3(self.p_BC))
        object.__setattr__(self, "dropouts", tuple((float(a), float(b)) for a, b in self.dropouts))
        if self.imu_rate <= 0 or self.vision_rate <= 0:
            raise ValueError("rates must be positive")


@dataclass(frozen=True)
class SimData:
    """Sensor streams and ground truth of one simulated run.

    IMU streams at times ``t`` (N,); vision at ``t_vis`` (M,) with NaN rows where a vector is missing.
    Truth at the IMU times: ``R = Q_T^T Q_B`` (N,3,3), ``xi`` and ``v`` in the body frame (N,3).
    """

    t: Array
    omega_B: Array
    a_B: Array
    omega_T: Array
    a_T: Array
    t_vis: Array
    bearing: Array
    normal: Array
    R: Array
    xi: Array
    v: Array
    p_BC: tuple[float, float, float] = (0.0, 0.0, 0.0)


def relative_truth(uav: Kinematics, tgt: Kinematics) -> tuple[Array, Array, Array]:
    """``R = Q_T^T Q_B``, ``xi = Q_B^T (p_B - p_T)``, ``v = Q_B^T (v_B - v_T)`` (eqs. p_xi, dyn_v)."""
    R = np.swapaxes(tgt.Q, -1, -2) @ uav.Q
    xi = np.einsum("nji,nj->ni", uav.Q, uav.p - tgt.p)
    v = np.einsum("nji,nj->ni", uav.Q, uav.v - tgt.v)
    return R, xi, v


def perturb_direction(u: Array, sigma: float, rng: np.random.Generator) -> Array:
    """Unit vectors ``u`` rotated by isotropic tangent-plane noise of ``sigma`` rad per axis."""
    if sigma <= 0:
        return u
    w = rng.normal(scale=sigma, size=u.shape)
    w -= np.sum(w * u, axis=-1, keepdims=True) * u  # tangent only: rotation axis orthogonal to u moves u
    return np.einsum("nij,nj->ni", exp_so3(w), u)


def _imu(kin: Kinematics, noise: ImuNoise, rate: float, rng: np.random.Generator) -> tuple[Array, Array]:
    omega = kin.omega + np.asarray(noise.gyro_bias)
    acc = kin.specific_force + np.asarray(noise.accel_bias)
    sq = np.sqrt(rate)
    if noise.gyro_density > 0:
        omega = omega + rng.normal(scale=noise.gyro_density * sq, size=omega.shape)
    if noise.accel_density > 0:
        acc = acc + rng.normal(scale=noise.accel_density * sq, size=acc.shape)
    return omega, acc


def simulate(uav: BodyMotion, target: BodyMotion, duration: float, sensors: SensorConfig = SensorConfig(),
             seed: int | None = 0) -> SimData:
    """Sample both trajectories and synthesise consistent sensors.

    IMU samples at ``k / imu_rate``; vision at ``k / vision_rate`` (snapped onto the IMU grid when the rates
    divide, so that the events coincide exactly).  Bearing ``(xi + p_BC)/|xi + p_BC|`` (camera centre, eq.
    bearing with the lever arm), normal ``eta = R^T e3`` (eq. eta_output).
    """
    rng = np.random.default_rng(seed)
    n = int(np.floor(duration * sensors.imu_rate + 1e-9)) + 1
    t = np.arange(n) / sensors.imu_rate
    ku, kt = uav.sample(t), target.sample(t)
    R, xi, v = relative_truth(ku, kt)
    omega_B, a_B = _imu(ku, sensors.uav_imu, sensors.imu_rate, rng)
    omega_T, a_T = _imu(kt, sensors.target_imu, sensors.imu_rate, rng)

    m = int(np.floor(duration * sensors.vision_rate + 1e-9)) + 1
    t_vis = np.arange(m) / sensors.vision_rate
    idx = np.rint(t_vis * sensors.imu_rate).astype(int)
    on_grid = np.abs(idx / sensors.imu_rate - t_vis) < 1e-9
    t_vis = np.where(on_grid, t[np.clip(idx, 0, n - 1)], t_vis)
    kuv, ktv = uav.sample(t_vis), target.sample(t_vis)
    Rv, xiv, _ = relative_truth(kuv, ktv)
    cam = xiv + np.asarray(sensors.p_BC)
    rng_v = np.linalg.norm(cam, axis=-1)
    bearing = perturb_direction(cam / rng_v[:, None], sensors.bearing_noise, rng)
    normal = perturb_direction(np.swapaxes(Rv, -1, -2)[:, :, 2], sensors.normal_noise, rng)
    lost = np.zeros(m, dtype=bool)
    for a, b in sensors.dropouts:
        lost |= (t_vis >= a) & (t_vis < b)
    bearing[lost] = np.nan
    normal[lost | (rng_v > sensors.normal_max_range)] = np.nan
    return SimData(t=t, omega_B=omega_B, a_B=a_B, omega_T=omega_T, a_T=a_T, t_vis=t_vis, bearing=bearing,
                   normal=normal, R=R, xi=xi, v=v, p_BC=sensors.p_BC)
