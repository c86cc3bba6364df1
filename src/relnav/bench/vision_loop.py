"""Images in the loop: an approach and descent from 20 m to 1 m above a rolling platform, with vision from
rendered marker images (render -> detect -> measure) against ideal vectors with matched noise.

Pad: ``Pad.landing(1.0)``; the normal prior is the true normal rotated by up to 5 deg (the observer's
prediction after convergence); images carry the instant's motion blur (5 ms) and rolling shutter.
Reports bearing and normal error against range, the range at which each becomes available, and the final
errors of the cascade observer fed (a) the image pipeline and (b) ideal vectors with the image pipeline's
measured angular noise and availability.  Needs the ``vision`` extra (OpenCV).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ..lie import angle, exp_so3
from ..observers.offline import run_offline
from ..observers.params import ObserverParams
from ..sim.sensors import SensorConfig, perturb_direction, simulate
from ..sim.trajectory import BodyMotion, Signal
from .common import write_json

#: camera looking down along the body z axis (camera x = body y, camera y = -body x)
R_BC = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
P_BC = (0.05, 0.0, 0.08)


def scenario(duration: float) -> tuple[BodyMotion, BodyMotion]:
    """UAV spiralling down from 20 m to 1 m (radius 6 m -> 0.3 m, 0.4 rad/s), heading along its velocity;
    platform rolling and pitching like a deck."""
    descent = 19.0 / duration
    uav = BodyMotion(
        p0=(0.0, 0.0, -20.0),
        v0=(0.0, 0.0, descent),
        circle_radius=6.0,
        circle_radius_rate=-5.7 / duration,
        circle_rate=0.4,
        yaw_follows_velocity=True,
    )
    target = BodyMotion(roll=Signal(amp=(0.25,), freq=(0.6,)), pitch=Signal(amp=(0.15,), freq=(0.45,), phase=(0.7,)))
    return uav, target


def _vision(
    cam: Any, pad: Any, d: Any, image: bool, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bearing and normal of every vision time (NaN where absent) and their frame covariances (NaN where absent)."""
    from ..vision import CameraMotion, vision_from_pose

    # vision_from_pose expects the relative pose of the body, the camera mounting is in `cam`
    tv = d.t_vis
    idx = np.searchsorted(d.t, tv)
    b = np.full((len(tv), 3), np.nan)
    n = np.full((len(tv), 3), np.nan)
    bc = np.full((len(tv), 3, 3), np.nan)
    nc = np.full((len(tv), 3, 3), np.nan)
    for j, k in enumerate(idx):
        # the observer's normal prediction: within 5 deg of the truth (as after convergence), sigma 5 deg
        eta = d.R[k].T[:, 2]
        axis = np.cross(eta, rng.normal(size=3))
        prior = exp_so3(axis / np.linalg.norm(axis) * np.deg2rad(rng.uniform(0.0, 5.0))) @ eta
        # images with the motion of that instant: 5 ms exposure, 30 us/row rolling shutter
        motion = dict(
            v=d.v[k], omega_B=d.omega_B[k], omega_T=d.omega_T[k], exposure=0.005, line_time=30e-6, max_subframes=8
        )
        # the rolling-shutter correction with the motion as known on board: the measured gyro rates and the
        # relative velocity (here the truth: a converged observer's v is within a few cm/s)
        onboard = CameraMotion(v=d.v[k], omega_B=d.omega_B[k], omega_T=d.omega_T[k], line_time=30e-6)
        m = vision_from_pose(
            cam,
            pad,
            d.R[k],
            d.xi[k],
            rng=rng,
            pixel_noise=0.0 if image else 0.5,
            image=image,
            normal_prior=prior,
            normal_prior_sigma=np.deg2rad(5.0),
            render_options=motion if image else None,
            motion=onboard if image else None,
        )
        if m.bearing is not None:
            b[j] = m.bearing
            if m.bearing_cov is not None:
                bc[j] = m.bearing_cov
        if m.normal is not None:
            n[j] = m.normal
            if m.normal_cov is not None:
                nc[j] = m.normal_cov
    return b, n, bc, nc


def run(
    quick: bool, out: Path, *, runs: int | None = None, duration: float | None = None, seed: int = 11
) -> dict[str, Any]:
    from ..vision import Camera, Pad

    M = runs or (2 if quick else 8)
    T = duration or (20.0 if quick else 40.0)
    vision_rate = 10.0
    cam = Camera.default(R_BC=R_BC, p_BC=np.array(P_BC))
    pad = Pad.landing(1.0)
    uav, target = scenario(T)
    sens = SensorConfig(imu_rate=200.0, vision_rate=vision_rate, p_BC=P_BC)
    params = ObserverParams.cascade(p_BC=P_BC)
    rows: list[dict[str, Any]] = []
    errs_b: list[np.ndarray] = []
    errs_n: list[np.ndarray] = []
    ranges: list[np.ndarray] = []
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    for r in range(M):
        d = simulate(uav, target, T, sens, seed=seed + r)
        k = np.searchsorted(d.t, d.t_vis)
        b_true, n_true = d.bearing, d.normal
        b_img, n_img, bc_img, nc_img = _vision(cam, pad, d, True, rng)
        rng_v = np.linalg.norm(d.xi[k] + np.asarray(P_BC), axis=1)
        eb = np.degrees(np.arccos(np.clip(np.sum(b_img * b_true, axis=1), -1, 1)))
        en = np.degrees(np.arccos(np.clip(np.sum(n_img * n_true, axis=1), -1, 1)))
        errs_b.append(eb)
        errs_n.append(en)
        ranges.append(rng_v)
        # ideal vectors with the image pipeline's availability and its measured noise
        sb = np.deg2rad(np.nanmedian(eb)) / np.sqrt(np.log(4.0))  # Rayleigh median -> per-axis sigma
        sn = np.deg2rad(np.nanmedian(en)) / np.sqrt(np.log(4.0)) if np.isfinite(en).any() else 0.0
        b_id = perturb_direction(b_true, sb, rng)
        n_id = perturb_direction(n_true, sn, rng)
        b_id[np.isnan(b_img[:, 0])] = np.nan
        n_id[np.isnan(n_img[:, 0])] = np.nan
        # the approach starts from an estimate that has converged during the earlier flight (3 deg, 0.5 m):
        # with this deck's weak roll/pitch (eq. PE eta barely holds) a large yaw error would decay slowly
        R0 = exp_so3(rng.normal(scale=np.deg2rad(3.0), size=3)) @ d.R[0]
        xi0 = d.xi[0] + rng.normal(scale=0.5, size=3)
        for label, bb, nn, cov in (
            ("images", b_img, n_img, None),
            ("images+cov", b_img, n_img, (bc_img, nc_img)),
            ("ideal+noise", b_id, n_id, None),
        ):
            # images+cov: the frames' covariances fused too (gates, Riccati update, the normal's gain)
            kw = {} if cov is None else dict(bearing_cov=cov[0], normal_cov=cov[1])
            h = run_offline(
                params,
                d.t,
                d.omega_B,
                d.a_B,
                d.omega_T,
                d.a_T,
                d.t_vis,
                bb,
                nn,
                R0=R0,
                xi0=xi0,
                v0=np.zeros(3),
                record_every=20,
                **kw,
            )
            ik = np.arange(0, len(d.t), 20)
            att = np.degrees(angle(h.R[-1] @ d.R[ik[-1]].T))
            pos = float(np.linalg.norm(h.xi[-1] - d.xi[ik[-1]]))
            rows.append({"run": r, "vision": label, "final_attitude_deg": float(att), "final_position_m": pos})
    wall = time.perf_counter() - t0
    R_all, B, N = np.concatenate(ranges), np.concatenate(errs_b), np.concatenate(errs_n)
    bins = np.array([0.0, 1.5, 3.0, 5.0, 7.0, 10.0, 14.0, 21.0])
    table = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        m = (R_all >= lo) & (R_all < hi)
        if not m.any():
            continue
        table.append(
            {
                "range_m": [float(lo), float(hi)],
                "frames": int(m.sum()),
                "bearing_available": float(np.mean(np.isfinite(B[m]))),
                "bearing_err_median_deg": float(np.nanmedian(B[m])) if np.isfinite(B[m]).any() else None,
                "normal_available": float(np.mean(np.isfinite(N[m]))),
                "normal_err_median_deg": float(np.nanmedian(N[m])) if np.isfinite(N[m]).any() else None,
                "normal_err_p95_deg": float(np.nanpercentile(N[m], 95)) if np.isfinite(N[m]).any() else None,
            }
        )
    print(
        f"images in the loop: {M} runs x {T:.0f} s descent 20 m -> 1 m, vision {vision_rate:.0f} Hz, wall {wall:.0f} s"
    )
    print(
        f"  {'range [m]':>10} {'frames':>7} {'bearing ok':>10} {'bearing err':>12} {'normal ok':>10} {'normal err':>11}"
    )
    for row in table:
        lo, hi = row["range_m"]
        fb = "-" if row["bearing_err_median_deg"] is None else f"{row['bearing_err_median_deg']:.3f} deg"
        fn = "-" if row["normal_err_median_deg"] is None else f"{row['normal_err_median_deg']:.3f} deg"
        p95 = "-" if row["normal_err_p95_deg"] is None else f"{row['normal_err_p95_deg']:.2f} deg"
        print(
            f"  {lo:4.1f}-{hi:<5.1f} {row['frames']:7d} {100 * row['bearing_available']:9.0f}% {fb:>12} "
            f"{100 * row['normal_available']:9.0f}% {fn:>11} (p95 {p95})"
        )
    for label in ("images", "images+cov", "ideal+noise"):
        a = [x["final_attitude_deg"] for x in rows if x["vision"] == label]
        p = [x["final_position_m"] for x in rows if x["vision"] == label]
        print(
            f"  final errors with {label:<12}: attitude median {np.median(a):.3f} deg (max {np.max(a):.3f}), "
            f"position median {np.median(p):.3f} m (max {np.max(p):.3f})"
        )
    res = {
        "benchmark": "vision_loop",
        "runs": M,
        "duration_s": T,
        "vision_rate_hz": vision_rate,
        "pad": "Pad.landing(1.0): DICT_4X4_50, 0.54 m centre marker, 8 nested 4.5 cm, ring of 12 x 0.1 m",
        "prior": "true normal rotated up to 5 deg, normal_prior_sigma 5 deg",
        "images": "blur 0.8 px, noise 2, motion blur 5 ms exposure, rolling shutter 30 us/row",
        "camera": "640x480, f=550 px, looking down",
        "rolling_shutter_correction": "measure(..., motion=CameraMotion(v, omega_B, omega_T, 30e-6)): the measured "
        "gyro rates, the true relative velocity",
        "by_range": table,
        "runs_detail": rows,
        "wall_s": wall,
    }
    write_json(out, "vision_loop", res)
    return res


__all__ = ["run", "scenario"]
