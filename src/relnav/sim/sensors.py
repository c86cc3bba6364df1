"""Synthetic sensors derived from one pair of trajectories: both IMUs, bearing and normal (seeded).

Everything is noise free unless asked: noise densities, constant and per-run turn-on biases, vision angular
noise, outliers and dropouts are options of :class:`SensorConfig`.  :func:`simulate` is :func:`clean_streams`
(the deterministic part) followed by :func:`corrupt` (every random draw, from one seeded generator).
"""

from __future__ import annotations

import dataclasses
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
    #: bias random walks [rad/s^2/sqrt(Hz)], [m/s^3/sqrt(Hz)]
    gyro_bias_rw: float = 0.0
    accel_bias_rw: float = 0.0
    #: turn-on bias spread: each run draws its own bias ``N(0, std^2)`` per axis [rad/s], [m/s^2], added to the
    #: constant ``gyro_bias`` / ``accel_bias`` (:func:`draw_turn_on_biases`; preset figures in :mod:`.noise`)
    gyro_bias_std: float = 0.0
    accel_bias_std: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "gyro_bias", _v3(self.gyro_bias))
        object.__setattr__(self, "accel_bias", _v3(self.accel_bias))
        for name in (
            "gyro_density",
            "accel_density",
            "gyro_bias_rw",
            "accel_bias_rw",
            "gyro_bias_std",
            "accel_bias_std",
        ):
            val = getattr(self, name)
            if not np.isfinite(val) or val < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {val!r}")


@dataclass(frozen=True)
class SensorConfig:
    """Rates, noise and availability of the simulated sensors.

    ``vision_rate`` is the camera rate; ``normal_max_range`` makes the normal available only closer than that
    range (the paper's hierarchical measurements: the bearing is robust far away, the normal needs a clearly
    visible pad).  ``dropouts`` are ``(start, end)`` intervals [s] without any vision.
    ``bearing_noise``/``normal_noise`` are angular standard deviations per tangent axis [rad].
    ``outlier_rate``: fraction of vision samples whose bearing and normal are replaced by random directions;
    ``flip_rate``: fraction whose normal is replaced by its mirror image about the line of sight (the planar
    pose ambiguity).  Timing: ``target_imu_rate`` (default: ``imu_rate``),
    ``imu_jitter`` (std of time-stamp jitter of both IMUs [s]), ``target_link_delay`` (arrival delay of the
    target IMU [s]), ``vision_latency`` (min, max) arrival delay of vision [s], ``dropout_rate`` (fraction of
    vision samples lost at random).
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
    outlier_rate: float = 0.0
    flip_rate: float = 0.0
    target_imu_rate: float = 0.0
    imu_jitter: float = 0.0
    target_link_delay: float = 0.0
    vision_latency: tuple[float, float] = (0.0, 0.0)
    dropout_rate: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "p_BC", _v3(self.p_BC))
        object.__setattr__(self, "dropouts", tuple((float(a), float(b)) for a, b in self.dropouts))
        object.__setattr__(self, "vision_latency", tuple(float(x) for x in self.vision_latency))
        for name in ("outlier_rate", "flip_rate", "dropout_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1]")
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
    #: when the target IMU has its own clock: its sample times (then omega_T, a_T are sampled there)
    t_T: Array | None = None
    #: arrival times of the target IMU samples and of the vision samples (for streaming replays)
    t_T_arrival: Array | None = None
    t_vis_arrival: Array | None = None
    #: index of vision samples replaced by outliers / flipped normals
    outliers: Array | None = None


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


def _random_walk(n: int, density: float, rate: float, rng: np.random.Generator) -> Array:
    if density <= 0:
        return np.zeros((n, 3))
    return np.cumsum(rng.normal(scale=density / np.sqrt(rate), size=(n, 3)), axis=0)


def _imu(omega: Array, acc: Array, noise: ImuNoise, rate: float, rng: np.random.Generator) -> tuple[Array, Array]:
    """Clean (gyro, accel) streams + constant bias + bias random walk + white noise of one IMU."""
    n = len(omega)
    omega = omega + np.asarray(noise.gyro_bias) + _random_walk(n, noise.gyro_bias_rw, rate, rng)
    acc = acc + np.asarray(noise.accel_bias) + _random_walk(n, noise.accel_bias_rw, rate, rng)
    sq = np.sqrt(rate)
    if noise.gyro_density > 0:
        omega = omega + rng.normal(scale=noise.gyro_density * sq, size=omega.shape)
    if noise.accel_density > 0:
        acc = acc + rng.normal(scale=noise.accel_density * sq, size=acc.shape)
    return omega, acc


@dataclass(frozen=True)
class CleanStreams:
    """The deterministic part of :func:`simulate`: noise-free IMU and vision and the truth, for one pair of
    trajectories.  :func:`corrupt` turns it into the :class:`SimData` of one run; simulating it once and
    corrupting it per run is how the Monte Carlo engine draws per-run sensors cheaply.

    ``cam`` (M, 3) is the camera-centre vector ``xi + p_BC`` at the vision times, ``eta`` (M, 3) the true
    normal ``R^T e3`` there; ``t_T`` the target IMU's own sample times (None: on ``t``) at ``rate_T`` Hz.
    """

    t: Array
    omega_B: Array
    a_B: Array
    omega_T: Array
    a_T: Array
    t_vis: Array
    cam: Array
    eta: Array
    R: Array
    xi: Array
    v: Array
    p_BC: tuple[float, float, float]
    t_T: Array | None = None
    rate_T: float = 0.0


def imu_is_random(sensors: SensorConfig) -> bool:
    """True if the IMU streams of two runs with different seeds differ (noise, bias draws, jitter)."""
    return sensors.imu_jitter > 0 or any(
        getattr(imu, f) > 0
        for imu in (sensors.uav_imu, sensors.target_imu)
        for f in ("gyro_density", "accel_density", "gyro_bias_rw", "accel_bias_rw", "gyro_bias_std", "accel_bias_std")
    )


def vision_is_random(sensors: SensorConfig) -> bool:
    """True if the bearing/normal values of two runs with different seeds differ (noise, outliers, flips,
    random dropouts).  Random arrival latency does not count: it changes no value."""
    return (
        sensors.bearing_noise > 0
        or sensors.normal_noise > 0
        or sensors.outlier_rate > 0
        or sensors.flip_rate > 0
        or sensors.dropout_rate > 0
    )


def clean_streams(
    uav: BodyMotion,
    target: BodyMotion,
    duration: float,
    sensors: SensorConfig = SensorConfig(),
    rng: np.random.Generator | None = None,
) -> CleanStreams:
    """Sample both trajectories and the noise-free sensors (see :func:`simulate`).  ``rng`` is only needed
    for time-stamp jitter (``imu_jitter > 0``), which moves the sample times themselves."""
    if sensors.imu_jitter > 0 and rng is None:
        raise ValueError("imu_jitter > 0 needs a random generator: the sample times are random")
    n = int(np.floor(duration * sensors.imu_rate + 1e-9)) + 1
    t = np.arange(n) / sensors.imu_rate
    if sensors.imu_jitter > 0:
        t = _jitter(t, sensors.imu_jitter, 1.0 / sensors.imu_rate, rng)  # type: ignore[arg-type]
    ku, kt = uav.sample(t), target.sample(t)
    R, xi, v = relative_truth(ku, kt)
    t_T = None
    rate_T = sensors.imu_rate
    own_clock = (
        (sensors.target_imu_rate and sensors.target_imu_rate != sensors.imu_rate)
        or sensors.imu_jitter > 0
        or sensors.target_link_delay > 0
    )
    if own_clock:
        rate_T = sensors.target_imu_rate or sensors.imu_rate
        t_T = np.arange(int(np.floor(duration * rate_T + 1e-9)) + 1) / rate_T
        if sensors.imu_jitter > 0:
            t_T = _jitter(t_T, sensors.imu_jitter, 1.0 / rate_T, rng)  # type: ignore[arg-type]
        kT = target.sample(t_T)
        omega_T, a_T = kT.omega, kT.specific_force
    else:
        omega_T, a_T = kt.omega, kt.specific_force
    m = int(np.floor(duration * sensors.vision_rate + 1e-9)) + 1
    t_vis = np.arange(m) / sensors.vision_rate
    idx = np.rint(t_vis * sensors.imu_rate).astype(int)
    on_grid = np.abs(idx / sensors.imu_rate - t_vis) < 1e-9
    t_vis = np.where(on_grid, t[np.clip(idx, 0, n - 1)], t_vis)
    # a duration off the IMU grid can leave the last frame after the last IMU sample, which no observer can fuse
    # (run_offline refuses it): the frame is not taken
    t_vis = t_vis[t_vis <= t[-1]]
    kuv, ktv = uav.sample(t_vis), target.sample(t_vis)
    Rv, xiv, _ = relative_truth(kuv, ktv)
    return CleanStreams(
        t=t,
        omega_B=ku.omega,
        a_B=ku.specific_force,
        omega_T=omega_T,
        a_T=a_T,
        t_vis=t_vis,
        cam=xiv + np.asarray(sensors.p_BC),
        eta=np.swapaxes(Rv, -1, -2)[:, :, 2],
        R=R,
        xi=xi,
        v=v,
        p_BC=sensors.p_BC,
        t_T=t_T,
        rate_T=rate_T,
    )


def corrupt_vision(clean: CleanStreams, sensors: SensorConfig, rng: np.random.Generator) -> tuple[Array, Array, Array]:
    """Bearing and normal of one run (noise, outliers, flips, dropouts, range limit; NaN rows where missing)
    and the indices of the replaced samples.  Draws exactly what :func:`corrupt` draws for vision (after the
    IMU draws, of which there are none when the IMUs are noise free)."""
    m = len(clean.t_vis)
    rng_v = np.linalg.norm(clean.cam, axis=-1)
    bearing = perturb_direction(clean.cam / rng_v[:, None], sensors.bearing_noise, rng)
    normal = perturb_direction(clean.eta, sensors.normal_noise, rng)
    if normal is clean.eta:
        normal = np.array(normal)  # written below: never alias the shared clean streams
    bad = np.zeros(m, dtype=bool)
    if sensors.outlier_rate > 0:
        bad = rng.random(m) < sensors.outlier_rate
        k = int(bad.sum())
        rnd = rng.normal(size=(2, k, 3))
        bearing[bad] = rnd[0] / np.linalg.norm(rnd[0], axis=-1, keepdims=True)
        normal[bad] = rnd[1] / np.linalg.norm(rnd[1], axis=-1, keepdims=True)
    if sensors.flip_rate > 0:
        flip = (rng.random(m) < sensors.flip_rate) & ~bad
        y = clean.cam[flip] / rng_v[flip, None]
        eta = normal[flip]
        normal[flip] = 2.0 * np.sum(y * eta, axis=-1, keepdims=True) * y - eta
        bad |= flip
    lost = np.zeros(m, dtype=bool)
    for a, b in sensors.dropouts:
        lost |= (clean.t_vis >= a) & (clean.t_vis < b)
    if sensors.dropout_rate > 0:
        lost |= rng.random(m) < sensors.dropout_rate
    bearing[lost] = np.nan
    normal[lost | (rng_v > sensors.normal_max_range)] = np.nan
    return bearing, normal, np.nonzero(bad)[0]


def draw_turn_on_biases(sensors: SensorConfig, rng: np.random.Generator) -> tuple[Array, Array, Array, Array]:
    """Per-run turn-on biases ``(b_gB, b_aB, b_gT, b_aT)``, ``N(0, std^2)`` per axis (the ``*_bias_std`` of each
    IMU); zeros (and no draw) where the standard deviation is 0.  They add to the constant biases."""
    out = []
    for imu in (sensors.uav_imu, sensors.target_imu):
        for std in (imu.gyro_bias_std, imu.accel_bias_std):
            out.append(rng.normal(scale=std, size=3) if std > 0 else np.zeros(3))
    return out[0], out[1], out[2], out[3]


def corrupt(clean: CleanStreams, sensors: SensorConfig, rng: np.random.Generator) -> SimData:
    """One run's sensors from the noise-free streams: IMU noise, bias random walks, constant and per-run
    turn-on biases, vision noise, outliers, flips, dropouts and arrival latency, all drawn from ``rng``.

    Draw order (fixed, so that a seed means the same data in every version): UAV IMU, target IMU, vision
    (:func:`corrupt_vision`), latency, turn-on biases (only when a ``*_bias_std`` is set)."""
    omega_B, a_B = _imu(clean.omega_B, clean.a_B, sensors.uav_imu, sensors.imu_rate, rng)
    omega_T, a_T = _imu(clean.omega_T, clean.a_T, sensors.target_imu, clean.rate_T, rng)
    bearing, normal, bad = corrupt_vision(clean, sensors, rng)
    m = len(clean.t_vis)
    lo, hi = sensors.vision_latency
    t_vis_arr = clean.t_vis + (rng.uniform(lo, hi, size=m) if hi > lo else lo) if (lo or hi) else None
    bgB, baB, bgT, baT = draw_turn_on_biases(sensors, rng)
    t_T_arr = None if clean.t_T is None else clean.t_T + sensors.target_link_delay
    return SimData(
        t=clean.t,
        omega_B=omega_B + bgB,
        a_B=a_B + baB,
        omega_T=omega_T + bgT,
        a_T=a_T + baT,
        t_vis=clean.t_vis,
        bearing=bearing,
        normal=normal,
        R=clean.R,
        xi=clean.xi,
        v=clean.v,
        p_BC=clean.p_BC,
        t_T=clean.t_T,
        t_T_arrival=t_T_arr,
        t_vis_arrival=t_vis_arr,
        outliers=bad,
    )


def simulate(
    uav: BodyMotion, target: BodyMotion, duration: float, sensors: SensorConfig = SensorConfig(), seed: int | None = 0
) -> SimData:
    """Sample both trajectories and synthesise consistent sensors: :func:`clean_streams`, then :func:`corrupt`
    with ``numpy.random.default_rng(seed)``.

    IMU samples at ``k / imu_rate``; vision at ``k / vision_rate`` (snapped onto the IMU grid when the rates
    divide, so that the events coincide exactly).  Bearing ``(xi + p_BC)/|xi + p_BC|`` (camera centre, eq.
    bearing with the lever arm), normal ``eta = R^T e3`` (eq. eta_output).
    """
    rng = np.random.default_rng(seed)
    return corrupt(clean_streams(uav, target, duration, sensors, rng), sensors, rng)


def _jitter(t: Array, std: float, period: float, rng: np.random.Generator) -> Array:
    """Time stamps with Gaussian jitter, clipped so they stay strictly increasing."""
    tj = t + np.clip(rng.normal(scale=std, size=t.shape), -0.45 * period, 0.45 * period)
    tj[0] = t[0]
    return tj


def on_uav_clock(d: SimData) -> SimData:
    """``d`` with a target IMU on its own clock (``t_T``: its own rate, jitter or link delay) resampled at the UAV
    IMU times by linear interpolation (held at the ends): the offline estimators take both IMUs on one time line,
    as ``relnav estimate`` does (the streaming classes take each stream on its own clock).  ``d`` itself when the
    target IMU already shares the UAV's times."""
    if d.t_T is None:
        return d
    tT = np.asarray(d.t_T, float)

    def at(x: Array) -> Array:  # (len(t_T), ...) -> (len(t), ...): per batch member too
        x = np.asarray(x, float)
        cols = x.reshape(len(tT), -1)
        out = np.stack([np.interp(d.t, tT, cols[:, i]) for i in range(cols.shape[1])], axis=1)
        return out.reshape((len(d.t),) + x.shape[1:])

    return dataclasses.replace(d, omega_T=at(d.omega_T), a_T=at(d.a_T), t_T=None, t_T_arrival=None)
