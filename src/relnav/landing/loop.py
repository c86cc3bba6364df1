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
from .attitude import AttitudeFilter
from .guidance import PHASES, Controller, Feedback
from .scenarios import LandingScenario
from .vehicle import VehicleState, specific_force, step, trim

Array = np.ndarray
E3 = np.array([0.0, 0.0, 1.0])
#: recorded time series are decimated to this rate [Hz]
RECORD_RATE = 10.0
#: success criteria (issue 16)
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
        return {k: getattr(self, k) for k in ("run", "touched_down", "success", "reason", "time_to_land_s",
                                              "position_error_m", "vertical_speed_mps", "horizontal_speed_mps",
                                              "attitude_mismatch_deg", "touchdown_xy", "wave_offs")}


def _imu_noise(n: int, rate: float, noise: Any, bias_g: Array, bias_a: Array,
               rng: np.random.Generator) -> tuple[Array, Array]:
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
    looking along the body z axis tilted forward by ``camera_tilt_deg``, at ``p_BC``; ``Pad.landing(pad_size)``."""
    from ..lie import rot_y
    from ..vision import Camera, Pad

    down = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # camera x = body y, z = body z
    R_BC = rot_y(math.radians(sn.camera_tilt_deg)) @ down
    f = 240.0 / math.tan(math.radians(sn.fov_half_deg))
    return Camera.default(f=f, R_BC=R_BC, p_BC=np.asarray(sn.p_BC, float)), Pad.landing(sn.pad_size)


#: the rendered camera's read-out: 5 ms exposure, 30 us between rows (a 480-row sensor read in 14 ms)
IMAGE_EXPOSURE, IMAGE_LINE_TIME = 0.005, 30e-6


def _image_capture(cam: Any, pad: Any, R: Array, xi: Array, v: Array, omega_B: Array, omega_T: Array,
                   prior: Array | None, rng: np.random.Generator, range_noise: float,
                   onboard: tuple[Array, Array, Array] | None = None) -> tuple[Any, ...] | None:
    """One rendered capture through detect + measure: ``(bearing, normal, range, range_sigma, bearing_cov,
    normal_cov)`` or None when the pad is not found; ``prior`` is the estimate's normal (B), weighed at 5 deg;
    5 ms exposure, rolling shutter, rendered with the true motion ``(v, omega_B, omega_T)``.  ``onboard``: the
    motion as known on board (estimated ``v``, measured gyro rates) for the rolling-shutter correction of
    :func:`relnav.vision.measure` (None: uncorrected).  The frame's covariances go to the observers (gates,
    Riccati update, the normal's gain), so an uncertain frame neither trips the gate nor the ``valid`` status."""
    from ..vision import CameraMotion, vision_from_pose

    motion = None if onboard is None else CameraMotion(v=onboard[0], omega_B=onboard[1], omega_T=onboard[2],
                                                      line_time=IMAGE_LINE_TIME)
    m = vision_from_pose(cam, pad, R, xi, rng=rng, image=True, normal_prior=prior,
                         normal_prior_sigma=math.radians(5.0) if prior is not None else None,
                         render_options=dict(v=v, omega_B=omega_B, omega_T=omega_T, exposure=IMAGE_EXPOSURE,
                                             line_time=IMAGE_LINE_TIME, max_subframes=4), motion=motion)
    if m.bearing is None:
        return None
    r_meas = r_sig = None
    if m.normal is not None and m.range is not None and range_noise > 0:  # the pad pose's range
        # the pose's first-order sigma, doubled: measured on these renders (Pad.landing(1.5), f = 201 px) its
        # NEES is 1.1 at 2 m but 3.1-4.4 at 5-11 m (blur and rolling shutter are not in the corner-noise
        # model); at least the scenario's relative figure
        r_meas = m.range
        r_sig = max(range_noise * r_meas, 2.0 * (m.range_sigma or 0.0))
    return m.bearing, m.normal, r_meas, r_sig, m.bearing_cov, m.normal_cov


def run_landing(scenario: LandingScenario, estimator: str = "relnav", seed: Any = 0, run: int = 0,
                record: bool = True, truth_feedback: bool = False, images: bool = False) -> LandingResult:
    """Fly one landing.  ``seed``: an int or a :class:`numpy.random.SeedSequence` (the run's own).

    ``truth_feedback``: fly on the truth while ``estimator`` runs alongside and is recorded (open-loop
    evaluation of the estimator on the closed-loop trajectory).  ``images``: each capture is a rendered image
    of ``Pad.landing(pad_size)`` (motion blur of a 5 ms exposure, rolling shutter) through
    :func:`relnav.vision.detect` and :func:`relnav.vision.measure` (normal prior: the estimate's normal, 5 deg;
    the range from the pad pose with ``range_noise``) instead of the synthetic field-of-view model (needs the
    ``vision`` extra)."""
    from ..sim.noise import preset
    from .estimators import ESTIMATORS, EKFEstimator, StreamingEstimator, TruthEstimator, ekf_sensors

    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; known: {', '.join(ESTIMATORS)}")
    sc, sn, veh, gp = scenario, scenario.sensors, scenario.vehicle, scenario.guidance
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(int(seed))
    r_deck, r_init, r_imu_b, r_imu_t, r_vis, r_wind = (np.random.default_rng(s) for s in ss.spawn(6))

    h = 1.0 / sn.imu_rate
    n = int(math.ceil(sc.time_limit * sn.imu_rate)) + 1
    t_grid = np.arange(n) * h
    deck = sc.deck.realise(r_deck).sample(t_grid)
    wind = sc.wind.sample(n, h, r_wind)

    # ---- platform IMU: measured at its own position, moved to the pad centre on board, block means, late
    nz_t = preset(sn.target_imu)
    bg_t = r_imu_t.normal(scale=sn.gyro_bias_std, size=3)
    ba_t = r_imu_t.normal(scale=sn.accel_bias_std, size=3)
    eg_t, ea_t = _imu_noise(n, sn.imu_rate, nz_t, bg_t, ba_t, r_imu_t)
    wT_meas = deck.omega + eg_t
    aT_meas = deck.specific_force() + ea_t
    if sc.deck.lever_arm_compensation:
        from .deck import transfer_to_pad

        aT_meas = transfer_to_pad(wT_meas, aT_meas, deck.imu_position, sn.imu_rate, sc.deck.derivative_cutoff)
    dec = int(round(sn.imu_rate / sn.estimator_rate))
    nb = n // dec
    tT = t_grid[: nb * dec].reshape(nb, dec).mean(axis=1)
    wT_b = wT_meas[: nb * dec].reshape(nb, dec, 3).mean(axis=1)
    aT_b = aT_meas[: nb * dec].reshape(nb, dec, 3).mean(axis=1)
    tT_arrival = t_grid[dec - 1: nb * dec: dec] + sn.target_link_delay

    # ---- UAV IMU errors
    nz_b = preset(sn.uav_imu)
    bg_b = r_imu_b.normal(scale=sn.gyro_bias_std, size=3)
    ba_b = r_imu_b.normal(scale=sn.accel_bias_std, size=3)
    eg_b, ea_b = _imu_noise(n, sn.imu_rate, nz_b, bg_b, ba_b, r_imu_b)

    # ---- vision draws (per capture: noise rotations, dropout, latency)
    n_cap = int(math.floor(sc.time_limit * sn.vision_rate)) + 1
    cap_k = np.unique(np.rint(np.arange(n_cap) / sn.vision_rate * sn.imu_rate).astype(int))
    cap_k = cap_k[cap_k < n]
    cap_lost = r_vis.random(len(cap_k)) < sn.dropout_rate
    lo, hi = sn.vision_latency
    cap_lat = r_vis.uniform(lo, hi, size=len(cap_k)) if hi > lo else np.full(len(cap_k), lo)
    cap_rng = np.random.default_rng(r_vis.integers(2 ** 63))
    cap_next = 0

    # ---- initial condition: trimmed flight along with the deck
    ic = sc.initial
    psi0 = math.atan2(deck.Q[0, 1, 0], deck.Q[0, 0, 0])
    rel0 = np.asarray(ic.position) + r_init.normal(size=3) * np.asarray(ic.position_std)
    p_B = deck.p[0] + rot_z(psi0) @ rel0
    v_B = deck.v[0] + r_init.normal(scale=ic.velocity_std, size=3)
    Q_B, thrust = trim(veh, v_B, wind[0], yaw=psi0)
    s = VehicleState(t=0.0, p=p_B, v=v_B, Q=Q_B, omega=np.zeros(3), thrust=thrust)

    def rel_truth(k: int, st: VehicleState) -> tuple[Array, Array, Array]:
        QT = deck.Q[k]
        return QT.T @ st.Q, st.Q.T @ (st.p - deck.p[k]), st.Q.T @ (st.v - deck.v[k])

    R0, xi_0, v_0 = rel_truth(0, s)
    dth = r_init.normal(scale=math.radians(ic.attitude_std_deg), size=3)
    R0_hat = exp_so3(dth) @ R0
    xi0_hat = xi_0 + r_init.normal(scale=ic.xi_std, size=3)
    v0_hat = v_0 + r_init.normal(scale=ic.v_std, size=3)
    tilt_err = r_init.normal(scale=math.radians(ic.filter_tilt_std_deg), size=3)
    tilt_err[2] = 0.0
    att = AttitudeFilter(Q_B @ exp_so3(tilt_err))

    current: dict[str, Any] = {"k": 0, "s": s}
    which = sc.observer if estimator == "relnav" else estimator
    if which in ("cascade", "coupled"):
        sc.observer_params(which)  # validates the gains
        est: Any = StreamingEstimator(which, {"p_BC": sn.p_BC, **sc.gains}, R0_hat, xi0_hat, v0_hat,
                                      sc.observer_options)
    elif which == "ekf":
        sens = ekf_sensors(nz_b, nz_t, sn.bearing_noise, sn.normal_noise, sn.p_BC)
        est = EKFEstimator(sens, R0_hat, xi0_hat, v0_hat,
                           (math.radians(ic.attitude_std_deg), ic.xi_std, ic.v_std), **sc.ekf)
    else:
        est = TruthEstimator(lambda: rel_truth(current["k"], current["s"]))

    shadow = est
    if truth_feedback:
        est = TruthEstimator(lambda: rel_truth(current["k"], current["s"]))
    ctrl = Controller(gp, veh.mass, veh.max_tilt_deg, 1.0 / sn.control_rate)
    ctrl_dec = int(round(sn.imu_rate / sn.control_rate))
    p_BC = np.asarray(sn.p_BC)
    tilt = math.radians(sn.camera_tilt_deg)
    cam_axis = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    cos_fov = math.cos(math.radians(sn.fov_half_deg))
    half = 0.5 * sn.pad_size
    corner_sets = [[np.array([x, y, 0.0]) for x in (-a, a) for y in (-a, a)]
                   for a in (half, 0.5 * sn.inner_marker) if a > 0]
    if images:
        cam_model, pad_model = _image_camera(sn)
    gear = [np.asarray(g) for g in veh.gear]
    half_len, half_wid = 0.5 * sc.deck.deck_size[0], 0.5 * sc.deck.deck_size[1]

    # queues of samples in flight: (arrival, kind, payload)
    vis_queue: list[tuple[Any, ...]] = []
    t_last_bearing = -math.inf  # capture time of the last pad detection that reached the computer
    iT = 0
    acc_w, acc_a = np.zeros(3), np.zeros(3)
    rec_every = max(1, int(round(sn.imu_rate / RECORD_RATE)))
    rec: dict[str, list[Any]] = {k: [] for k in ("t", "p_rel", "p_rel_hat", "pos_err", "vel_err", "att_err", "phase",
                                                 "deck_roll", "deck_pitch", "bearing_seen", "normal_seen",
                                                 "deck_heave")}
    last_fb: Feedback | None = None
    shadow_fb: Feedback | None = None
    reason = "time limit"
    touched = False
    td: dict[str, Any] = {}

    for k in range(n):
        t = k * h
        current["k"], current["s"] = k, s
        # --- touchdown?
        R, xi, v = rel_truth(k, s)
        p_T = R @ xi  # UAV centre in T
        below = max(float(R[2] @ g) for g in gear) + p_T[2] >= 0.0
        if below and (abs(p_T[0]) > half_len or abs(p_T[1]) > half_wid):
            reason = "missed the deck"
            break
        if below:
            touched = True
            v_T = R @ v
            td = dict(t=t, pos=float(math.hypot(p_T[0], p_T[1])), vz=float(v_T[2]),
                      vh=float(math.hypot(v_T[0], v_T[1])),
                      tilt=float(math.degrees(math.acos(min(1.0, max(-1.0, R[2, 2]))))), xy=(p_T[0], p_T[1]))
            reason = "touchdown"
            break
        if p_T[2] < -60.0 or abs(p_T[0]) > 200.0 or abs(p_T[1]) > 200.0 or not np.all(np.isfinite(s.p)):
            reason = "flew away"
            break
        # --- UAV IMU sample, onboard filter, estimator blocks
        f_B = specific_force(veh, s, wind[k])
        w_m = s.omega + eg_b[k]
        a_m = f_B + ea_b[k]
        if k > 0:
            att.update(h, w_m, a_m)
        acc_w += w_m
        acc_a += a_m
        if k % dec == dec - 1:
            shadow.add_uav(float(t - 0.5 * (dec - 1) * h), acc_w / dec, acc_a / dec)
            acc_w, acc_a = np.zeros(3), np.zeros(3)
        # --- platform IMU arrivals
        while iT < nb and tT_arrival[iT] <= t + 1e-12:
            shadow.add_target(float(tT[iT]), wT_b[iT], aT_b[iT])
            ctrl.target_imu(1.0 / sn.estimator_rate, aT_b[iT])
            iT += 1
        # --- camera capture
        bseen = nseen = False
        if cap_next < len(cap_k) and cap_k[cap_next] == k:
            j = cap_next
            cap_next += 1
            cam = xi + p_BC  # pad centre -> camera, B
            rng_c = math.sqrt(float(cam @ cam))
            if images:
                fb_now = shadow_fb if shadow is not est else last_fb
                got = None if cap_lost[j] else _image_capture(
                    cam_model, pad_model, R, xi, v, s.omega, deck.omega[k],
                    None if fb_now is None else fb_now.R.T[:, 2], cap_rng, sn.range_noise,
                    None if fb_now is None or not fb_now.valid else (fb_now.v, w_m, wT_meas[k]))
                if got is not None:
                    bseen, nseen = True, got[1] is not None
                    vis_queue.append((t + float(cap_lat[j]), t) + got)
            elif not cap_lost[j] and sn.min_range <= rng_c <= sn.max_range and _in_view(-cam, cam_axis, cos_fov):
                y = perturb_direction((cam / rng_c)[None], sn.bearing_noise, cap_rng)[0]
                eta = None
                if rng_c <= sn.normal_max_range:
                    QT = deck.Q[k]
                    ok = any(all(_in_view(s.Q.T @ (deck.p[k] + QT @ c - s.p) - p_BC, cam_axis, cos_fov)
                                 for c in corners) for corners in corner_sets)
                    if ok:
                        eta = perturb_direction(R.T[:, 2][None], sn.normal_noise, cap_rng)[0]
                        nseen = True
                r_meas = r_sig = None
                if eta is not None and sn.range_noise > 0:  # a pad pose also measures the range
                    r_sig = sn.range_noise * rng_c
                    r_meas = max(rng_c + r_sig * float(cap_rng.standard_normal()), 1e-3)
                bseen = True
                vis_queue.append((t + float(cap_lat[j]), t, y, eta, r_meas, r_sig, None, None))
        # --- vision arrivals (in arrival order)
        if vis_queue:
            vis_queue.sort(key=lambda e: e[0])
            while vis_queue and vis_queue[0][0] <= t + 1e-12:
                _, tc, y, eta, r_meas, r_sig, bcov, ncov = vis_queue.pop(0)
                shadow.add_vision(tc, y, eta, r_meas, r_sig, bcov, ncov)
                t_last_bearing = max(t_last_bearing, tc)
        # --- outer loop
        if k % ctrl_dec == 0:
            e = est.estimate(t)
            if shadow is not est:
                e2 = shadow.estimate(t)
                shadow_fb = None if e2 is None else Feedback(t=t, R=e2[0], xi=e2[1], v=e2[2], valid=bool(e2[3]),
                                                             time_since_bearing=t - t_last_bearing)
            last_fb = None if e is None else Feedback(t=t, R=e[0], xi=e[1], v=e[2], valid=bool(e[3]),
                                                      time_since_bearing=t - t_last_bearing)
            ctrl.update(last_fb, att.Q)
        thrust_cmd, rate_cmd = ctrl.command(att.Q)
        if record and k % rec_every == 0:
            psi = math.atan2(deck.Q[k, 1, 0], deck.Q[k, 0, 0])
            Rz = rot_z(psi)
            rec["t"].append(t)
            rec["p_rel"].append(Rz.T @ (s.p - deck.p[k]))
            fb = last_fb if shadow is est else shadow_fb
            if fb is not None:
                rec["p_rel_hat"].append(Rz.T @ (s.Q @ fb.xi))
                rec["pos_err"].append(float(np.linalg.norm(fb.xi - xi)))
                rec["vel_err"].append(float(np.linalg.norm(fb.v - v)))
                dR = fb.R @ R.T
                rec["att_err"].append(math.degrees(math.acos(min(1.0, max(-1.0, (np.trace(dR) - 1) / 2)))))
            else:
                rec["p_rel_hat"].append(np.full(3, np.nan))
                rec["pos_err"].append(math.nan)
                rec["vel_err"].append(math.nan)
                rec["att_err"].append(math.nan)
            rec["phase"].append(PHASES.index(ctrl.phase))
            QT = deck.Q[k]
            rec["deck_roll"].append(math.degrees(math.atan2(QT[2, 1], QT[2, 2])))
            rec["deck_pitch"].append(math.degrees(-math.asin(max(-1.0, min(1.0, QT[2, 0])))))
            rec["deck_heave"].append(float(deck.p[k, 2]))
            rec["bearing_seen"].append(bseen)
            rec["normal_seen"].append(nseen)
        if k == n - 1:
            break
        s = step(veh, s, h, thrust_cmd, rate_cmd, wind[k])

    series = {k2: np.asarray(v2) for k2, v2 in rec.items()} if record else {}
    if touched:
        ok = td["pos"] <= SUCCESS_RADIUS and td["vz"] <= SUCCESS_VZ and td["tilt"] <= SUCCESS_TILT_DEG
        if not ok:
            reason = "hard or off-pad touchdown"
        return LandingResult(run=run, touched_down=True, success=bool(ok), reason=reason, time_to_land_s=td["t"],
                             position_error_m=td["pos"], vertical_speed_mps=td["vz"],
                             horizontal_speed_mps=td["vh"], attitude_mismatch_deg=td["tilt"],
                             touchdown_xy=(float(td["xy"][0]), float(td["xy"][1])), wave_offs=ctrl.wave_offs,
                             series=series)
    nan = math.nan
    return LandingResult(run=run, touched_down=False, success=False, reason=reason, time_to_land_s=nan,
                         position_error_m=nan, vertical_speed_mps=nan, horizontal_speed_mps=nan,
                         attitude_mismatch_deg=nan, touchdown_xy=(nan, nan), wave_offs=ctrl.wave_offs,
                         series=series)


__all__ = ["LandingResult", "run_landing", "SUCCESS_RADIUS", "SUCCESS_TILT_DEG", "SUCCESS_VZ"]
