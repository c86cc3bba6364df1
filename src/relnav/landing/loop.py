"""One landing with the sensors, the estimator and the controller in the loop.

Time line (``h = 1/imu_rate``): at each tick the vehicle's IMU is sampled (truth + turn-on bias + bias random
walk + white noise, :mod:`relnav.sim.noise` presets), the onboard attitude filter integrates it, block means at
``estimator_rate`` go to the relative estimator; platform IMU blocks arrive ``target_link_delay`` later (already
moved to the pad centre by the platform when its IMU sits away from the pad); camera frames are captured at
``vision_rate`` when the pad is in view (see :class:`LandingSensors`), lost at ``dropout_rate`` and arrive after
a random latency; at ``control_rate`` the controller asks ``estimate(now)`` and the inner attitude loop runs
at every tick.  Touchdown: the first tick at which a landing-gear point reaches the deck plane.

Every random draw comes from the run's :class:`numpy.random.SeedSequence` (deck phase, initial condition and
estimate, both IMUs, vision, wind: independent child streams), so the estimators see the same sensors and the
results do not depend on the number of worker processes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..lie import exp_so3, rot_z
from ..sim.sensors import perturb_direction
from .attitude import AttitudeFilter, AttitudeFilterParams
from .guidance import PHASES, Controller, Feedback
from .scenarios import LandingScenario
from .vehicle import VehicleState, specific_force, step, trim

Array = np.ndarray
E3 = np.array([0.0, 0.0, 1.0])
#: recorded time series are decimated to this rate [Hz]
RECORD_RATE = 10.0
#: success criteria of a touchdown: within this radius of the pad centre [m], vertical speed [m/s], tilt [deg]
SUCCESS_RADIUS = 0.5
SUCCESS_VZ = 1.0
SUCCESS_TILT_DEG = 10.0


@dataclass(frozen=True)
class LandingResult:
    """Outcome of one landing.  Touchdown quantities are NaN when the vehicle did not touch down.

    ``position_error_m``: horizontal distance of the UAV centre from the pad centre in the deck frame;
    ``vertical_speed_mps`` / ``horizontal_speed_mps``: velocity relative to the deck in the deck frame (positive
    vertical = towards the deck); ``attitude_mismatch_deg``: tilt between the UAV's and the deck's z axes.
    ``series``: time series at :data:`RECORD_RATE` (``t``, true relative position in the deck's level heading
    frame ``p_rel`` (N,3), the estimated one ``p_rel_hat``, position error ``|xi - xi_hat|``, attitude error
    ``angle(R_hat R^T)`` [deg], phase index into :data:`PHASES`, deck roll/pitch [deg], camera view flags).
    """

    run: int
    touched_down: bool
    success: bool
    reason: str
    time_to_land_s: float
    position_error_m: float
    vertical_speed_mps: float
    horizontal_speed_mps: float
    attitude_mismatch_deg: float
    touchdown_xy: tuple[float, float]
    wave_offs: int
    series: dict[str, Array] = field(default_factory=dict, repr=False)

    def metrics(self) -> dict[str, Any]:
        return {
            k: getattr(self, k)
            for k in (
                "run",
                "touched_down",
                "success",
                "reason",
                "time_to_land_s",
                "position_error_m",
                "vertical_speed_mps",
                "horizontal_speed_mps",
                "attitude_mismatch_deg",
                "touchdown_xy",
                "wave_offs",
            )
        }


def _imu_noise(
    n: int, rate: float, noise: Any, bias_g: Array, bias_a: Array, rng: np.random.Generator
) -> tuple[Array, Array]:
    """Additive gyro and accelerometer errors (N,3): turn-on bias + random walk + white noise."""
    sq = math.sqrt(rate)
    rw_g = np.cumsum(rng.normal(scale=noise.gyro_bias_rw / sq, size=(n, 3)), axis=0)
    rw_a = np.cumsum(rng.normal(scale=noise.accel_bias_rw / sq, size=(n, 3)), axis=0)
    wg = rng.normal(scale=noise.gyro_density * sq, size=(n, 3))
    wa = rng.normal(scale=noise.accel_density * sq, size=(n, 3))
    return bias_g + rw_g + wg, bias_a + rw_a + wa


def _in_view(d_B: Array, axis_B: Array, cos_fov: float) -> bool:
    """Whether the direction ``d_B`` (camera -> point, body frame) lies in the camera cone."""
    n = math.sqrt(float(d_B @ d_B))
    return n > 0 and float(d_B @ axis_B) >= cos_fov * n


def _image_camera(sn: Any) -> tuple[Any, Any]:
    """The camera and pad of ``images=True``: a 640x480 pinhole whose shorter half-side spans the scenario's
    ``fov_half_deg`` (f = 240 px / tan(fov), 201 px for 50 deg: the synthetic model's cone fits in the image)
    looking along the body z axis tilted forward by ``camera_tilt_deg``, at ``p_BC``; ``Pad.landing(pad_size)``.
    With ``image_long_side_forward`` the image's long side (640 px, 58 deg half-angle) lies along the body x
    axis, the direction of the approach and of the pitch that accelerates into it (a forward lean turns the
    camera backwards, away from a pad ahead); otherwise along the body y axis (the short side, 50 deg, forward)."""
    from ..lie import rot_y
    from ..vision import Camera, Pad

    if getattr(sn, "image_long_side_forward", False):
        mount = np.eye(3)  # camera x = body x (640 px), y = body y, z = body z
    else:
        mount = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # camera x = body y, z = body z
    R_BC = rot_y(math.radians(sn.camera_tilt_deg)) @ mount
    f = 240.0 / math.tan(math.radians(sn.fov_half_deg))
    return Camera.default(f=f, R_BC=R_BC, p_BC=np.asarray(sn.p_BC, float)), Pad.landing(sn.pad_size)


#: the rendered camera's read-out: 5 ms exposure, 30 us between rows (a 480-row sensor read in 14 ms)
IMAGE_EXPOSURE, IMAGE_LINE_TIME = 0.005, 30e-6


def _image_capture(
    cam: Any,
    pad: Any,
    R: Array,
    xi: Array,
    v: Array,
    omega_B: Array,
    omega_T: Array,
    prior: Array | None,
    rng: np.random.Generator,
    range_noise: float,
    onboard: tuple[Array, Array, Array] | None = None,
    max_normal_range: float = math.inf,
    max_normal_sigma: float = math.inf,
) -> tuple[Any, ...] | None:
    """One rendered capture through detect + measure: ``(bearing, normal, range, range_sigma, bearing_cov,
    normal_cov)`` or None when the pad is not found; ``prior`` is the estimate's normal (B), weighed at 5 deg;
    5 ms exposure, rolling shutter, rendered with the true motion ``(v, omega_B, omega_T)``.  ``onboard``: the
    motion as known on board (estimated ``v``, measured gyro rates) for the rolling-shutter correction of
    :func:`relnav.vision.measure` (None: uncorrected).  The frame's covariances go to the observers (gates,
    Riccati update, the normal's gain), so an uncertain frame neither trips the gate nor the ``valid`` status.
    ``max_normal_range`` [m] and ``max_normal_sigma`` [rad]: a frame's normal and pose range are dropped (the
    bearing kept) beyond that measured range or when the normal's own sigma (``sqrt(tr(normal_cov)/2)``)
    exceeds it -- far pads are a few tens of pixels wide and their normals unreliable beyond what the
    first-order covariance says."""
    from ..vision import CameraMotion, vision_from_pose

    motion = (
        None
        if onboard is None
        else CameraMotion(v=onboard[0], omega_B=onboard[1], omega_T=onboard[2], line_time=IMAGE_LINE_TIME)
    )
    m = vision_from_pose(
        cam,
        pad,
        R,
        xi,
        rng=rng,
        image=True,
        normal_prior=prior,
        normal_prior_sigma=math.radians(5.0) if prior is not None else None,
        render_options=dict(
            v=v, omega_B=omega_B, omega_T=omega_T, exposure=IMAGE_EXPOSURE, line_time=IMAGE_LINE_TIME, max_subframes=4
        ),
        motion=motion,
    )
    if m.bearing is None:
        return None
    normal, normal_cov = m.normal, m.normal_cov
    if normal is not None:
        sig = math.sqrt(0.5 * float(np.trace(normal_cov))) if normal_cov is not None else 0.0
        if (m.range is not None and m.range > max_normal_range) or sig > max_normal_sigma:
            normal, normal_cov = None, None
    r_meas = r_sig = None
    if normal is not None and m.range is not None and range_noise > 0:  # the pad pose's range
        # the pose's first-order sigma, doubled: blur and rolling shutter are not in the corner-noise model, so
        # beyond a few metres the first-order sigma is too small (docs/vision.md); at least the scenario's
        # relative figure
        r_meas = m.range
        r_sig = max(range_noise * r_meas, 2.0 * (m.range_sigma or 0.0))
    return m.bearing, normal, r_meas, r_sig, m.bearing_cov, normal_cov


@dataclass(frozen=True)
class _PlatformImu:
    """The platform IMU as the relative estimator receives it: block means of the samples (moved to the pad
    centre by the platform when ``lever_arm_compensation``), each arriving ``target_link_delay`` after its
    block ends."""

    noise: Any  #: the IMU's noise preset (the EKF's sensor model)
    omega: Array  #: (n, 3) gyro samples in T (the rendered images' rolling-shutter correction)
    t_block: Array  #: (nb,) block mid-times
    omega_block: Array  #: (nb, 3) block means of the gyro
    accel_block: Array  #: (nb, 3) block means of the specific force
    arrival: Array  #: (nb,) arrival times on board


def _platform_imu(sc: LandingScenario, deck: Any, t_grid: Array, dec: int, rng: np.random.Generator) -> _PlatformImu:
    """The platform IMU's samples (truth + turn-on bias + random walk + white noise) and their blocks of ``dec``
    samples: measured at the IMU's own position, moved to the pad centre on board, late by the link delay."""
    from ..sim.noise import preset

    sn = sc.sensors
    n = len(t_grid)
    nz_t = preset(sn.target_imu)
    bg_t = rng.normal(scale=sn.gyro_bias_std, size=3)
    ba_t = rng.normal(scale=sn.accel_bias_std, size=3)
    eg_t, ea_t = _imu_noise(n, sn.imu_rate, nz_t, bg_t, ba_t, rng)
    wT_meas = deck.omega + eg_t
    aT_meas = deck.specific_force() + ea_t
    if sc.deck.lever_arm_compensation:
        from .deck import transfer_to_pad

        aT_meas = transfer_to_pad(wT_meas, aT_meas, deck.imu_position, sn.imu_rate, sc.deck.derivative_cutoff)
    nb = n // dec
    return _PlatformImu(
        noise=nz_t,
        omega=wT_meas,
        t_block=t_grid[: nb * dec].reshape(nb, dec).mean(axis=1),
        omega_block=wT_meas[: nb * dec].reshape(nb, dec, 3).mean(axis=1),
        accel_block=aT_meas[: nb * dec].reshape(nb, dec, 3).mean(axis=1),
        arrival=t_grid[dec - 1 : nb * dec : dec] + sn.target_link_delay,
    )


@dataclass(frozen=True)
class _UavImuErrors:
    """The UAV IMU's additive errors at every tick (turn-on bias + random walk + white noise)."""

    noise: Any  #: the IMU's noise preset (the EKF's sensor model)
    gyro: Array  #: (n, 3)
    accel: Array  #: (n, 3)


def _uav_imu_errors(sn: Any, n: int, rng: np.random.Generator) -> _UavImuErrors:
    """Draw the UAV IMU's errors for ``n`` ticks from its own stream."""
    from ..sim.noise import preset

    nz_b = preset(sn.uav_imu)
    bg_b = rng.normal(scale=sn.gyro_bias_std, size=3)
    ba_b = rng.normal(scale=sn.accel_bias_std, size=3)
    eg_b, ea_b = _imu_noise(n, sn.imu_rate, nz_b, bg_b, ba_b, rng)
    return _UavImuErrors(noise=nz_b, gyro=eg_b, accel=ea_b)


@dataclass(frozen=True)
class _CaptureSchedule:
    """The camera's captures, drawn up front so that every estimator sees the same frames: the tick of each
    capture, whether it is lost, its latency, and the stream of the frames' own noise."""

    ticks: Array  #: (m,) tick indices, increasing
    lost: Array  #: (m,) bool
    latency: Array  #: (m,) s
    rng: np.random.Generator  #: per-frame noise (directions, range, rendered pixels), drawn as frames are taken


def _capture_schedule(sc: LandingScenario, n: int, rng: np.random.Generator) -> _CaptureSchedule:
    """Captures at ``vision_rate`` (rounded to IMU ticks) with their dropouts and latencies."""
    sn = sc.sensors
    n_cap = int(math.floor(sc.time_limit * sn.vision_rate)) + 1
    cap_k = np.unique(np.rint(np.arange(n_cap) / sn.vision_rate * sn.imu_rate).astype(int))
    cap_k = cap_k[cap_k < n]
    cap_lost = rng.random(len(cap_k)) < sn.dropout_rate
    lo, hi = sn.vision_latency
    cap_lat = rng.uniform(lo, hi, size=len(cap_k)) if hi > lo else np.full(len(cap_k), lo)
    return _CaptureSchedule(ticks=cap_k, lost=cap_lost, latency=cap_lat, rng=np.random.default_rng(rng.integers(2**63)))


def _rel_truth(deck: Any, k: int, st: VehicleState) -> tuple[Array, Array, Array]:
    """The true relative state ``(R, xi, v)`` at tick ``k`` for the vehicle state ``st``."""
    QT = deck.Q[k]
    return QT.T @ st.Q, st.Q.T @ (st.p - deck.p[k]), st.Q.T @ (st.v - deck.v[k])


@dataclass(frozen=True)
class _Start:
    """The first tick: the vehicle in trimmed flight along with the deck, the estimators' initial estimate and
    the onboard attitude filter's initial attitude (true heading, tilted by the filter's initial error)."""

    state: VehicleState
    R_hat: Array
    xi_hat: Array
    v_hat: Array
    filter_Q: Array


def _start(sc: LandingScenario, deck: Any, wind0: Array, rng: np.random.Generator) -> _Start:
    """Draw the initial condition and the initial errors from the run's initial-condition stream."""
    ic = sc.initial
    psi0 = math.atan2(deck.Q[0, 1, 0], deck.Q[0, 0, 0])
    rel0 = np.asarray(ic.position) + rng.normal(size=3) * np.asarray(ic.position_std)
    p_B = deck.p[0] + rot_z(psi0) @ rel0
    v_B = deck.v[0] + rng.normal(scale=ic.velocity_std, size=3)
    Q_B, thrust = trim(sc.vehicle, v_B, wind0, yaw=psi0)
    s = VehicleState(t=0.0, p=p_B, v=v_B, Q=Q_B, omega=np.zeros(3), thrust=thrust)
    R0, xi_0, v_0 = _rel_truth(deck, 0, s)
    dth = rng.normal(scale=math.radians(ic.attitude_std_deg), size=3)
    R0_hat = exp_so3(dth) @ R0
    xi0_hat = xi_0 + rng.normal(scale=ic.xi_std, size=3)
    v0_hat = v_0 + rng.normal(scale=ic.v_std, size=3)
    tilt_err = rng.normal(scale=math.radians(ic.filter_tilt_std_deg), size=3)
    tilt_err[2] = 0.0
    return _Start(state=s, R_hat=R0_hat, xi_hat=xi0_hat, v_hat=v0_hat, filter_Q=Q_B @ exp_so3(tilt_err))


def _level_handover(sc: LandingScenario, world: _World, start: _Start) -> _Start:
    """The hand-over relative attitude rotated (least rotation) so that it maps the vehicle's first measured
    specific force onto the platform's: ``R a_B = a_T`` holds for two unaccelerated bodies, so the tilt of
    ``R_hat`` is observable before any normal (an 18 deg hand-over error otherwise puts ``g sin 18 deg`` into the
    velocity model until the first normal, and the estimate runs off by metres); the heading is left as it is.
    The heave and roll accelerations of the deck (a few tenths of m/s^2) leave a few degrees.  The platform's
    specific force is its mean over ``initial.level_window`` (its blocks from the start: the deck's motion is
    stationary there, so they stand for the window before the hand-over) -- one 10 ms block on a vibrating road
    deck is tens of degrees off the vertical; the vehicle's is its first block (trimmed, unaccelerated)."""
    from ..lie import rotation_between

    f_B = specific_force(sc.vehicle, start.state, world.wind[0]) + world.uav.accel[: world.dec].mean(axis=0)
    n_blk = max(1, int(round(sc.initial.level_window * sc.sensors.estimator_rate)))
    a_T = world.platform.accel_block[:n_blk].mean(axis=0)
    R = rotation_between(start.R_hat @ f_B, a_T) @ start.R_hat
    return _Start(state=start.state, R_hat=R, xi_hat=start.xi_hat, v_hat=start.v_hat, filter_Q=start.filter_Q)


def _estimators(
    estimator: str,
    sc: LandingScenario,
    start: _Start,
    uav_noise: Any,
    platform_noise: Any,
    truth_feedback: bool,
    truth: Any,
) -> tuple[Any, Any]:
    """``(flown, recorded)``: the estimator the controller flies on and the one whose estimate is recorded --
    the same object, except with ``truth_feedback`` (the truth is flown, ``estimator`` runs alongside)."""
    from .estimators import EKFEstimator, StreamingEstimator, TruthEstimator, ekf_sensors

    sn, ic = sc.sensors, sc.initial
    which = sc.observer if estimator == "relnav" else estimator
    if which in ("cascade", "coupled"):
        sc.observer_params(which)  # validates the gains
        est: Any = StreamingEstimator(
            which, {"p_BC": sn.p_BC, **sc.gains}, start.R_hat, start.xi_hat, start.v_hat, sc.observer_options
        )
    elif which in ("lte", "lte-static"):
        from .lte import LTEEstimator

        params = sc.lte_params("static" if which == "lte-static" else None)
        est = LTEEstimator(params, np.asarray(sn.p_BC, float), start.xi_hat, start.v_hat)
    elif which == "ekf":
        sens = ekf_sensors(uav_noise, platform_noise, sn.bearing_noise, sn.normal_noise, sn.p_BC)
        est = EKFEstimator(
            sens,
            start.R_hat,
            start.xi_hat,
            start.v_hat,
            (math.radians(ic.attitude_std_deg), ic.xi_std, ic.v_std),
            **sc.ekf,
        )
    else:
        est = TruthEstimator(truth)
    if truth_feedback:
        return TruthEstimator(truth), est
    return est, est


@dataclass(frozen=True)
class _SyntheticView:
    """The synthetic vision model: a cone of half-angle ``fov_half_deg`` about the camera axis (the body z axis
    tilted forward by ``camera_tilt_deg``) at ``p_BC``; ``corner_sets``: the corners (in T) of the pad and of
    its inner marker -- the normal needs every corner of one of them in view."""

    p_BC: Array
    axis: Array
    cos_fov: float
    corner_sets: list[list[Array]]

    @classmethod
    def of(cls, sn: Any) -> _SyntheticView:
        tilt = math.radians(sn.camera_tilt_deg)
        half = 0.5 * sn.pad_size
        return cls(
            p_BC=np.asarray(sn.p_BC),
            axis=np.array([math.sin(tilt), 0.0, math.cos(tilt)]),
            cos_fov=math.cos(math.radians(sn.fov_half_deg)),
            corner_sets=[
                [np.array([x, y, 0.0]) for x in (-a, a) for y in (-a, a)]
                for a in (half, 0.5 * sn.inner_marker)
                if a > 0
            ],
        )


def _synthetic_capture(
    view: _SyntheticView, sn: Any, deck: Any, k: int, s: VehicleState, R: Array, xi: Array, rng: np.random.Generator
) -> tuple[Any, ...] | None:
    """One capture of the synthetic model: ``(bearing, normal, range, range_sigma, None, None)`` or None when the
    pad centre is out of range or out of view.  The bearing and normal are the truth perturbed by the scenario's
    noise; the normal and the range (``range_noise`` relative) only when the whole pad or its inner marker is
    in view within ``normal_max_range``."""
    cam = xi + view.p_BC  # pad centre -> camera, B
    rng_c = math.sqrt(float(cam @ cam))
    if not (sn.min_range <= rng_c <= sn.max_range and _in_view(-cam, view.axis, view.cos_fov)):
        return None
    y = perturb_direction((cam / rng_c)[None], sn.bearing_noise, rng)[0]
    eta = None
    if rng_c <= sn.normal_max_range:
        QT = deck.Q[k]
        ok = any(
            all(_in_view(s.Q.T @ (deck.p[k] + QT @ c - s.p) - view.p_BC, view.axis, view.cos_fov) for c in corners)
            for corners in view.corner_sets
        )
        if ok:
            eta = perturb_direction(R.T[:, 2][None], sn.normal_noise, rng)[0]
    r_meas = r_sig = None
    if eta is not None and sn.range_noise > 0:  # a pad pose also measures the range
        r_sig = sn.range_noise * rng_c
        r_meas = max(rng_c + r_sig * float(rng.standard_normal()), 1e-3)
    return y, eta, r_meas, r_sig, None, None


def _feedback(t: float, e: tuple[Any, ...] | None, t_last_bearing: float) -> Feedback | None:
    """The controller's view of an estimate ``(R, xi, v, valid)`` (None before the first one)."""
    return (
        None
        if e is None
        else Feedback(t=t, R=e[0], xi=e[1], v=e[2], valid=bool(e[3]), time_since_bearing=t - t_last_bearing)
    )


@dataclass(frozen=True)
class _Touchdown:
    """The touchdown quantities of :class:`LandingResult` (deck frame)."""

    t: float
    pos: float
    vz: float
    vh: float
    tilt: float
    xy: tuple[float, float]


class _Recorder:
    """The time series of :class:`LandingResult` ``series``, one row per recorded tick."""

    KEYS = (
        "t",
        "p_rel",
        "p_rel_hat",
        "pos_err",
        "vel_err",
        "att_err",
        "phase",
        "deck_roll",
        "deck_pitch",
        "bearing_seen",
        "normal_seen",
        "deck_heave",
        "filter_tilt_err",
    )

    def __init__(self) -> None:
        self.rec: dict[str, list[Any]] = {k: [] for k in self.KEYS}

    def add(
        self,
        t: float,
        deck: Any,
        k: int,
        s: VehicleState,
        R: Array,
        xi: Array,
        v: Array,
        fb: Feedback | None,
        phase: str,
        seen: tuple[bool, bool],
        filter_tilt: float = math.nan,
    ) -> None:
        """Append tick ``k``: truth and estimate in the deck's level heading frame, their errors, the phase, the
        deck's attitude and heave, what the camera saw, and the onboard attitude filter's tilt error [deg]."""
        rec = self.rec
        psi = math.atan2(deck.Q[k, 1, 0], deck.Q[k, 0, 0])
        Rz = rot_z(psi)
        rec["t"].append(t)
        rec["p_rel"].append(Rz.T @ (s.p - deck.p[k]))
        if fb is not None:
            rec["p_rel_hat"].append(Rz.T @ (s.Q @ fb.xi))
            rec["pos_err"].append(float(np.linalg.norm(fb.xi - xi)))
            rec["vel_err"].append(float(np.linalg.norm(fb.v - v)))
            if fb.R is None:  # an estimator without a relative attitude (lte)
                rec["att_err"].append(math.nan)
            else:
                dR = fb.R @ R.T
                rec["att_err"].append(math.degrees(math.acos(min(1.0, max(-1.0, (np.trace(dR) - 1) / 2)))))
        else:
            rec["p_rel_hat"].append(np.full(3, np.nan))
            rec["pos_err"].append(math.nan)
            rec["vel_err"].append(math.nan)
            rec["att_err"].append(math.nan)
        rec["phase"].append(PHASES.index(phase))
        QT = deck.Q[k]
        rec["deck_roll"].append(math.degrees(math.atan2(QT[2, 1], QT[2, 2])))
        rec["deck_pitch"].append(math.degrees(-math.asin(max(-1.0, min(1.0, QT[2, 0])))))
        rec["deck_heave"].append(float(deck.p[k, 2]))
        rec["bearing_seen"].append(seen[0])
        rec["normal_seen"].append(seen[1])
        rec["filter_tilt_err"].append(filter_tilt)

    def series(self) -> dict[str, Array]:
        return {k: np.asarray(v) for k, v in self.rec.items()}


@dataclass(frozen=True)
class _World:
    """What the run's random draws fix before the first tick: the time grid (step ``h``, ``n`` ticks), the deck
    motion, the wind, both IMUs' errors and the camera's captures; ``dec`` IMU samples make an estimator block."""

    h: float
    n: int
    deck: Any
    wind: Array
    dec: int
    platform: _PlatformImu
    uav: _UavImuErrors
    captures: _CaptureSchedule
    rangefinder: _Rangefinder


@dataclass(frozen=True)
class _Rangefinder:
    """The downward rangefinder's readings (ticks, noise, dropouts) and the vehicle's navigation-velocity
    errors (the static mode of ``lte``), drawn up front from their own stream (a seventh child of the run's
    seed sequence: the other six streams, and so every other estimator's world, are unchanged)."""

    every: int  #: a reading every ``every`` ticks
    unit_noise: Array  #: (n,) standard normal draws
    lost: Array  #: (n,) bool
    nav_velocity: Array  #: (n, 3) standard normal draws (scaled by the lte's nav_velocity_noise)
    #: (n, 3) rotation vector (inertial) of the navigation filter's attitude error: first-order Gauss-Markov
    #: processes of RMS ``nav_tilt_error_deg`` (x, y) and ``nav_heading_error_deg`` (z), time constant
    #: ``nav_error_tau``
    nav_attitude_error: Array


def _gauss_markov(n: int, h: float, tau: float, rms: Array, rng: np.random.Generator) -> Array:
    """(n, m) first-order Gauss-Markov processes of stationary RMS ``rms`` (m,), started in steady state."""
    from scipy.signal import lfilter

    a = math.exp(-h / tau)
    w = rng.standard_normal((n, len(rms))) * rms * math.sqrt(1.0 - a * a)
    w[0] = rng.standard_normal(len(rms)) * rms
    return lfilter([1.0], [1.0, -a], w, axis=0)


def _rangefinder(sn: Any, n: int, rng: np.random.Generator) -> _Rangefinder:
    h = 1.0 / sn.imu_rate
    rms = np.radians([sn.nav_tilt_error_deg, sn.nav_tilt_error_deg, sn.nav_heading_error_deg])
    return _Rangefinder(
        every=max(1, int(round(sn.imu_rate / sn.rangefinder_rate))),
        unit_noise=rng.standard_normal(n),
        lost=rng.random(n) < sn.rangefinder_dropout,
        nav_velocity=rng.standard_normal((n, 3)),
        nav_attitude_error=_gauss_markov(n, h, sn.nav_error_tau, rms, rng),
    )


def _world(sc: LandingScenario, ss: np.random.SeedSequence) -> tuple[_World, np.random.Generator]:
    """The world of one run from its seed sequence (independent child streams for the deck phase, the initial
    condition, both IMUs, vision and wind); also returns the initial-condition stream."""
    sn = sc.sensors
    # the children ss.spawn(7) gives on a fresh sequence, derived without spawning: spawn() advances the
    # sequence's counter, so flying the same SeedSequence object twice drew a different world the second time
    kids = [
        np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, ss.n_children_spawned + j), pool_size=ss.pool_size)
        for j in range(7)
    ]
    r_deck, r_init, r_imu_b, r_imu_t, r_vis, r_wind, r_range = (np.random.default_rng(s) for s in kids)
    h = 1.0 / sn.imu_rate
    n = int(math.ceil(sc.time_limit * sn.imu_rate)) + 1
    t_grid = np.arange(n) * h
    deck = sc.deck.realise(r_deck).sample(t_grid)
    wind = sc.wind.sample(n, h, r_wind)
    dec = int(round(sn.imu_rate / sn.estimator_rate))
    platform = _platform_imu(sc, deck, t_grid, dec, r_imu_t)
    uav = _uav_imu_errors(sn, n, r_imu_b)
    captures = _capture_schedule(sc, n, r_vis)
    rangefinder = _rangefinder(sn, n, r_range)
    world = _World(
        h=h, n=n, deck=deck, wind=wind, dec=dec, platform=platform, uav=uav, captures=captures, rangefinder=rangefinder
    )
    return world, r_init


class _Flight:
    """One landing tick by tick: the vehicle, the onboard filter, the sensors' queues, the estimators and the
    controller.  :meth:`fly` runs the ticks; each step of a tick is a method."""

    def __init__(
        self,
        sc: LandingScenario,
        world: _World,
        start: _Start,
        estimator: str,
        record: bool,
        truth_feedback: bool,
        images: bool,
    ) -> None:
        sn = sc.sensors
        self.sc, self.sn, self.veh, self.w = sc, sn, sc.vehicle, world
        self.k, self.s = 0, start.state
        self.att = AttitudeFilter(start.filter_Q, AttitudeFilterParams(maneuver_gate=self.veh.attitude_maneuver_gate))
        self.est, self.shadow = _estimators(
            estimator, sc, start, world.uav.noise, world.platform.noise, truth_feedback, self.truth
        )
        self.ctrl = Controller(sc.guidance, self.veh.mass, self.veh.max_tilt_deg, 1.0 / sn.control_rate)
        self.ctrl_dec = int(round(sn.imu_rate / sn.control_rate))
        self.view = _SyntheticView.of(sn)
        self.image_models = _image_camera(sn) if images else None
        self.gear = [np.asarray(g) for g in self.veh.gear]
        self.half_len, self.half_wid = 0.5 * sc.deck.deck_size[0], 0.5 * sc.deck.deck_size[1]
        self.vis_queue: list[tuple[Any, ...]] = []  # frames in flight: (arrival, capture time, payload...)
        self.t_last_bearing = -math.inf  # capture time of the last pad detection that reached the computer
        self.i_target = 0  # next platform IMU block to arrive
        self.cap_next = 0  # next capture of the schedule
        self.acc_w, self.acc_a = np.zeros(3), np.zeros(3)
        self.rec_every = max(1, int(round(sn.imu_rate / RECORD_RATE)))
        self.recorder = _Recorder() if record else None
        self.last_fb: Feedback | None = None
        self.shadow_fb: Feedback | None = None
        self.touchdown: _Touchdown | None = None
        #: the flown estimator uses the platform IMU (the controller's feed-forward); not the lte
        self.platform_feed = getattr(self.est, "uses_platform", True)
        #: an lte configured with the onboard attitude (``[lte] attitude = "onboard"``) has no navigation filter
        lte = self.shadow if self.shadow.name == "lte" else self.est
        self.nav_onboard = getattr(getattr(lte, "p", None), "attitude", "navigation") == "onboard"

    def truth(self) -> tuple[Array, Array, Array]:
        """The true relative state now (the truth estimator's oracle)."""
        return _rel_truth(self.w.deck, self.k, self.s)

    def fly(self, stop_at: float = math.inf) -> str:
        """Tick until touchdown, a miss, a fly-away or the time limit (or ``stop_at`` s: "stopped"); the reason."""
        w = self.w
        for k in range(w.n):
            t = k * w.h
            if t > stop_at:
                return "stopped"
            self.k = k
            R, xi, v = self.truth()
            end = self._end(t, R, xi, v)
            if end is not None:
                return end
            w_m = self._uav_imu(k, t)
            if k % w.rangefinder.every == 0:
                self._rangefinder(k, t)
            self._platform_arrivals(t)
            seen = self._capture(k, t, R, xi, v, w_m)
            self._vision_arrivals(t)
            if k % self.ctrl_dec == 0:
                self._outer_loop(t)
            thrust_cmd, rate_cmd = self.ctrl.command(self._control_attitude())
            if self.recorder is not None and k % self.rec_every == 0:
                fb = self.last_fb if self.shadow is self.est else self.shadow_fb
                self.recorder.add(
                    t, w.deck, k, self.s, R, xi, v, fb, self.ctrl.phase, seen, self.att.tilt_error_deg(self.s.Q)
                )
            if k == w.n - 1:
                break
            self.s = step(self.veh, self.s, w.h, thrust_cmd, rate_cmd, w.wind[k])
        return "time limit"

    def _end(self, t: float, R: Array, xi: Array, v: Array) -> str | None:
        """Why the flight ends at this tick, or None: a landing-gear point reaches the deck plane (on the deck: a
        touchdown, recorded in ``touchdown``; beyond its edges: a miss), or the vehicle flew away."""
        p_T = R @ xi  # UAV centre in T
        below = max(float(R[2] @ g) for g in self.gear) + p_T[2] >= 0.0
        if below and (abs(p_T[0]) > self.half_len or abs(p_T[1]) > self.half_wid):
            return "missed the deck"
        if below:
            v_T = R @ v
            self.touchdown = _Touchdown(
                t=t,
                pos=float(math.hypot(p_T[0], p_T[1])),
                vz=float(v_T[2]),
                vh=float(math.hypot(v_T[0], v_T[1])),
                tilt=float(math.degrees(math.acos(min(1.0, max(-1.0, R[2, 2]))))),
                xy=(p_T[0], p_T[1]),
            )
            return "touchdown"
        if p_T[2] < -60.0 or abs(p_T[0]) > 200.0 or abs(p_T[1]) > 200.0 or not np.all(np.isfinite(self.s.p)):
            return "flew away"
        return None

    def _uav_imu(self, k: int, t: float) -> Array:
        """Sample the UAV IMU, update the onboard filter, and hand a finished block mean to the recorded
        estimator; returns the gyro sample."""
        w, h, dec = self.w, self.w.h, self.w.dec
        f_B = specific_force(self.veh, self.s, w.wind[k])
        w_m = self.s.omega + w.uav.gyro[k]
        a_m = f_B + w.uav.accel[k]
        if k > 0:
            # the horizontal acceleration the controller commands (its specific force in the level frame): the
            # filter's accelerometer correction fades with it (AttitudeFilterParams.maneuver_gate)
            self.att.update(h, w_m, a_m, maneuver=math.hypot(self.ctrl.f_L[0], self.ctrl.f_L[1]))
        self.ctrl.uav_accel(h, a_m)
        self.acc_w += w_m
        self.acc_a += a_m
        if k % dec == dec - 1:
            tb = float(t - 0.5 * (dec - 1) * h)
            self.shadow.add_uav(tb, self.acc_w / dec, self.acc_a / dec)
            v_nav = None
            if self.shadow.name == "lte":
                v_nav = self.s.v + self.shadow.p.nav_velocity_noise * w.rangefinder.nav_velocity[k]
            self.shadow.add_onboard(tb, self._nav_attitude(k), self.acc_a / dec, v_nav)
            self.acc_w, self.acc_a = np.zeros(3), np.zeros(3)
        return w_m

    def _control_attitude(self) -> Array:
        """The attitude the controller flies on: the onboard complementary filter's, or for an estimator built
        on the vehicle's GNSS-aided navigation (``lte``: a PX4 vehicle runs everything on EKF2) the navigation
        filter's."""
        return self.att.Q if self.platform_feed else self._nav_attitude(self.k)

    def _nav_attitude(self, k: int) -> Array:
        """The attitude of the vehicle's GNSS-aided navigation filter (what PX4's EKF2 gives its landing target
        estimator): the true attitude with the slowly varying tilt and heading errors of :class:`_Rangefinder`.
        (Not the onboard complementary filter's: without GNSS that one tilts by ``|v_dot|/g`` in accelerated
        flight, and the NED acceleration it gives is wrong by ``g`` times that.)"""
        if self.nav_onboard:
            return self.att.Q
        return exp_so3(self.w.rangefinder.nav_attitude_error[k]) @ self.s.Q

    def _rangefinder(self, k: int, t: float) -> None:
        """A downward rangefinder reading (body z axis to the deck plane) to the recorded estimator, unless lost
        or out of range."""
        rf, sn = self.w.rangefinder, self.sn
        if rf.lost[k]:
            return
        from .lte import deck_range

        r = deck_range(self.s.p, self.s.Q, self.w.deck.p[k], self.w.deck.Q[k])
        if not r <= sn.rangefinder_max:
            return
        sigma = sn.rangefinder_noise + sn.rangefinder_rel_noise * r
        self.shadow.add_range(t, max(0.0, r + sigma * float(rf.unit_noise[k])), sigma)

    def _platform_arrivals(self, t: float) -> None:
        """Hand the platform IMU blocks that have arrived by ``t`` to the estimator and the controller."""
        pf = self.w.platform
        nb = len(pf.arrival)
        while self.i_target < nb and pf.arrival[self.i_target] <= t + 1e-12:
            i = self.i_target
            self.shadow.add_target(float(pf.t_block[i]), pf.omega_block[i], pf.accel_block[i])
            if self.platform_feed:
                self.ctrl.target_imu(1.0 / self.sn.estimator_rate, pf.accel_block[i])
            self.i_target += 1

    def _capture(self, k: int, t: float, R: Array, xi: Array, v: Array, w_m: Array) -> tuple[bool, bool]:
        """Take the camera frame scheduled at this tick, if any and not lost, and queue it for its arrival;
        ``(bearing seen, normal seen)``."""
        cs = self.w.captures
        if not (self.cap_next < len(cs.ticks) and cs.ticks[self.cap_next] == k):
            return False, False
        j = self.cap_next
        self.cap_next += 1
        if cs.lost[j]:
            return False, False
        if self.image_models is not None:
            fb = self.shadow_fb if self.shadow is not self.est else self.last_fb
            payload = _image_capture(
                *self.image_models,
                R,
                xi,
                v,
                self.s.omega,
                self.w.deck.omega[k],
                None if fb is None or fb.R is None else fb.R.T[:, 2],
                cs.rng,
                self.sn.range_noise,
                None if fb is None or not fb.valid else (fb.v, w_m, self.w.platform.omega[k]),
                max_normal_range=self.sn.image_normal_max_range,
                max_normal_sigma=math.radians(self.sn.image_normal_max_sigma_deg),
            )
        else:
            payload = _synthetic_capture(self.view, self.sn, self.w.deck, k, self.s, R, xi, cs.rng)
        if payload is None:
            return False, False
        self.vis_queue.append((t + float(cs.latency[j]), t) + payload)
        return True, payload[1] is not None

    def _vision_arrivals(self, t: float) -> None:
        """Hand the frames that have arrived by ``t`` to the recorded estimator, in arrival order."""
        q = self.vis_queue
        if q:
            q.sort(key=lambda e: e[0])
            while q and q[0][0] <= t + 1e-12:
                _, tc, y, eta, r_meas, r_sig, bcov, ncov = q.pop(0)
                self.shadow.add_vision(tc, y, eta, r_meas, r_sig, bcov, ncov)
                self.t_last_bearing = max(self.t_last_bearing, tc)

    def _outer_loop(self, t: float) -> None:
        """A control instant: read the estimates and run the guidance."""
        # the estimate is expressed in the body frame with the attitude the estimator works in (lte: the
        # navigation filter's); the controller rotates it into its own level frame
        self.est.onboard_attitude(self._nav_attitude(self.k))
        e = self.est.estimate(t)
        if self.shadow is not self.est:
            self.shadow.onboard_attitude(self._nav_attitude(self.k))
            self.shadow_fb = _feedback(t, self.shadow.estimate(t), self.t_last_bearing)
        self.last_fb = _feedback(t, e, self.t_last_bearing)
        self.ctrl.update(self.last_fb, self._control_attitude())


def _result(run: int, reason: str, td: _Touchdown | None, wave_offs: int, series: dict[str, Array]) -> LandingResult:
    """The :class:`LandingResult` of a flight that ended for ``reason`` (touchdown quantities ``td``)."""
    if td is not None:
        ok = td.pos <= SUCCESS_RADIUS and td.vz <= SUCCESS_VZ and td.tilt <= SUCCESS_TILT_DEG
        if not ok:
            reason = "hard or off-pad touchdown"
        return LandingResult(
            run=run,
            touched_down=True,
            success=bool(ok),
            reason=reason,
            time_to_land_s=td.t,
            position_error_m=td.pos,
            vertical_speed_mps=td.vz,
            horizontal_speed_mps=td.vh,
            attitude_mismatch_deg=td.tilt,
            touchdown_xy=(float(td.xy[0]), float(td.xy[1])),
            wave_offs=wave_offs,
            series=series,
        )
    nan = math.nan
    return LandingResult(
        run=run,
        touched_down=False,
        success=False,
        reason=reason,
        time_to_land_s=nan,
        position_error_m=nan,
        vertical_speed_mps=nan,
        horizontal_speed_mps=nan,
        attitude_mismatch_deg=nan,
        touchdown_xy=(nan, nan),
        wave_offs=wave_offs,
        series=series,
    )


def run_landing(
    scenario: LandingScenario,
    estimator: str = "relnav",
    seed: Any = 0,
    run: int = 0,
    record: bool = True,
    truth_feedback: bool = False,
    images: bool = False,
    stop_at: float = math.inf,
) -> LandingResult:
    """Fly one landing.  ``seed``: an int or a :class:`numpy.random.SeedSequence` (the run's own).

    ``truth_feedback``: fly on the truth while ``estimator`` runs alongside and is recorded (open-loop
    evaluation of the estimator on the closed-loop trajectory).  ``images``: each capture is a rendered image
    of ``Pad.landing(pad_size)`` (motion blur of a 5 ms exposure, rolling shutter) through
    :func:`relnav.vision.detect` and :func:`relnav.vision.measure` (normal prior: the estimate's normal, 5 deg;
    the range from the pad pose with ``range_noise``) instead of the synthetic field-of-view model (needs the
    ``vision`` extra).  ``stop_at``: end the flight after that many seconds (reason ``"stopped"``; the world
    is drawn for the whole time limit, so the first seconds are those of the full landing)."""
    from .estimators import ESTIMATORS

    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; known: {', '.join(ESTIMATORS)}")
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(int(seed))
    world, r_init = _world(scenario, ss)
    start = _start(scenario, world.deck, world.wind[0], r_init)
    if scenario.initial.level_handover:
        start = _level_handover(scenario, world, start)
    flight = _Flight(scenario, world, start, estimator, record, truth_feedback, images)
    reason = flight.fly(stop_at)
    series = flight.recorder.series() if flight.recorder is not None else {}
    return _result(run, reason, flight.touchdown, flight.ctrl.wave_offs, series)


__all__ = ["LandingResult", "run_landing", "SUCCESS_RADIUS", "SUCCESS_TILT_DEG", "SUCCESS_VZ"]
