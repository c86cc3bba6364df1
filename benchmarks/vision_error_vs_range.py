"""Bearing and normal error of relnav.vision against range.

Two pipelines on the same random poses: projected landmarks + Gaussian pixel noise (default 0.5 px), and
rendered images -> detect -> measure. Prints a table per pipeline and, with --out, writes JSON.

    python benchmarks/vision_error_vs_range.py [--trials 200] [--image-trials 20] [--out FILE.json]

Set-up: 640x480 camera, f = 550 px, camera 10 cm off the body origin and tilted 10 deg; pad (default) =
2x2 grid of 25 cm DICT_4X4_50 markers, 5 cm gaps (55 cm wide, 16 corners; --grid/--marker/--gap); pad tilted up to 30 deg from the line of
sight, seen within 15 deg of the optical axis, random yaw. A normal prior is the true normal rotated by
20 deg about a random axis (the observer's prediction), given in the "prior" columns.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import relnav.vision as V
from relnav.vision._util import angle_between


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def random_pose(
    cam: V.Camera, rng: np.random.Generator, rng_m: float, max_tilt: float = 30.0, max_off_axis: float = 15.0
) -> tuple[np.ndarray, np.ndarray]:
    """(R, xi) with the pad centre at range rng_m, within max_off_axis of the optical axis, tilted up to
    max_tilt deg from facing the camera."""
    off = np.deg2rad(rng.uniform(0, max_off_axis))
    az = rng.uniform(0, 2 * np.pi)
    d_C = np.array([np.sin(off) * np.cos(az), np.sin(off) * np.sin(az), np.cos(off)])  # camera -> pad centre
    t_C = rng_m * d_C
    # pad facing the camera: its +z axis along the line of sight (away from the camera), then tilted
    z = d_C
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R_face = np.column_stack([x, np.cross(z, x), z])
    tilt_axis = np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a), 0.0])
    R_CT = R_face @ _rot(tilt_axis, np.deg2rad(rng.uniform(0, max_tilt))) @ _rot([0, 0, 1], rng.uniform(0, 2 * np.pi))
    R = (cam.R_BC @ R_CT).T
    xi = -cam.R_BC @ t_C - cam.p_BC
    return R, xi


def perturb(n: np.ndarray, rng: np.random.Generator, angle_deg: float) -> np.ndarray:
    a = np.cross(n, rng.normal(size=3))
    return _rot(a, np.deg2rad(angle_deg)) @ n


def run(ranges, trials, image, pixel_noise, seed, img_noise=2.0, blur=0.8, grid=2, marker=0.25, gap=0.05):
    cam = V.Camera.default(R_BC=_rot([1, 0, 0], np.deg2rad(10)), p_BC=np.array([0.1, 0.0, 0.05]))
    pad = V.Pad.aruco_grid(grid, grid, marker, gap)
    rows = []
    for r in ranges:
        rng = np.random.default_rng([seed, int(r * 1000)])
        eb, en, enp, n_ok, n_okp, wrong, wrongp, npts, nbear = [], [], [], 0, 0, 0, 0, [], 0
        for _ in range(trials):
            R, xi = random_pose(cam, rng, r)
            b_true, n_true = V.true_bearing_normal(cam, R, xi)
            prior = perturb(n_true, rng, 20.0)
            if image:
                img = V.render(cam, pad, R, xi, blur_sigma=blur, noise_std=img_noise, rng=rng)
                pts, ids = V.detect(img, pad)
            else:
                uv, vis = V.project(cam, pad, R, xi)
                pts = uv[vis] + rng.normal(0.0, pixel_noise, size=(int(vis.sum()), 2))
                ids = pad.ids[vis]
            for use_prior in (False, True):
                m = V.measure(cam, pad, pts, ids, prior if use_prior else None)
                if not use_prior:
                    npts.append(m.quality.n_points)
                    if m.bearing is not None:
                        nbear += 1
                        eb.append(angle_between(m.bearing, b_true))
                if m.normal is not None:
                    e = angle_between(m.normal, n_true)
                    # a wrong branch: the other candidate is closer to the truth by more than 5 deg
                    alt = [c for c in m.normal_candidates if angle_between(c, m.normal) > 1e-9]
                    bad = bool(alt) and angle_between(alt[0], n_true) < e - np.deg2rad(5)
                    if use_prior:
                        n_okp += 1
                        enp.append(e)
                        wrongp += bad
                    else:
                        n_ok += 1
                        en.append(e)
                        wrong += bad

        def stats(v):
            v = np.rad2deg(np.asarray(v))
            return (float(np.median(v)), float(np.percentile(v, 90))) if len(v) else (None, None)

        rows.append(
            dict(
                range_m=r,
                trials=trials,
                median_points=float(np.median(npts)),
                bearing_rate=nbear / trials,
                bearing_err_deg_median=stats(eb)[0],
                bearing_err_deg_p90=stats(eb)[1],
                normal_rate=n_ok / trials,
                normal_err_deg_median=stats(en)[0],
                normal_err_deg_p90=stats(en)[1],
                wrong_branch=int(wrong),
                normal_rate_prior=n_okp / trials,
                normal_err_deg_median_prior=stats(enp)[0],
                normal_err_deg_p90_prior=stats(enp)[1],
                wrong_branch_prior=int(wrongp),
            )
        )
    return rows


def ambiguity_study(seed: int = 3, noise: float = 0.5, trials: int = 300) -> dict:
    """Wrong-branch decisions without a prior, single 30 cm marker (n = 4), tilts up to 60 deg: a plain
    ratio test e1 >= 2 e0 against the default branch posterior (reprojection likelihood alone >= 0.99,
    sigma_0 = 0.3 px with 4 prior degrees of freedom)."""
    cam = V.Camera.default(R_BC=_rot([1, 0, 0], np.deg2rad(10)), p_BC=np.array([0.1, 0.0, 0.05]))
    pad = V.Pad.aruco_grid(1, 1, 0.3, 0.0)
    rng = np.random.default_rng(seed)
    plain = [0, 0]
    default = [0, 0]
    poses = distinct = 0
    for r in (1, 2, 3, 5, 7, 10, 15):
        for _ in range(trials):
            R, xi = random_pose(cam, rng, r, max_tilt=60.0)
            _, n_true = V.true_bearing_normal(cam, R, xi)
            uv, vis = V.project(cam, pad, R, xi)
            pts = uv[vis] + rng.normal(0.0, noise, size=(int(vis.sum()), 2))
            m = V.measure(cam, pad, pts, pad.ids[vis])
            poses += 1
            q = m.quality
            if q.branch_angle_rad is None or q.branch_angle_rad < np.deg2rad(1):
                continue
            distinct += 1
            c0, c1 = m.normal_candidates  # best reprojection first
            best_is_true = angle_between(c0, n_true) < angle_between(c1, n_true)
            e0, e1 = sorted([q.reprojection_error_px, q.reprojection_error_alt_px])
            if e1 >= 2 * e0:
                plain[0] += 1
                plain[1] += not best_is_true
            if q.decided_by == "reprojection":
                default[0] += 1
                default[1] += not best_is_true
    return dict(
        poses=poses,
        distinct_branches=distinct,
        plain_ratio2_decided=plain[0],
        plain_ratio2_wrong=plain[1],
        default_decided=default[0],
        default_wrong=default[1],
        noise_px=noise,
    )


def show(title, rows):
    print(title)
    print(
        f"{'range':>6} {'pts':>4} {'bear%':>6} {'b_med':>7} {'b_p90':>7} | {'n%':>5} {'n_med':>6} {'n_p90':>6} "
        f"{'wrong':>5} | {'n%pr':>5} {'n_med':>6} {'n_p90':>6} {'wrong':>5}   (errors in deg)"
    )

    def f(x, w=7, p=3):
        return f"{'-':>{w}}" if x is None else f"{x:>{w}.{p}f}"

    for r in rows:
        print(
            f"{r['range_m']:>6.1f} {r['median_points']:>4.0f} {100 * r['bearing_rate']:>6.0f} "
            f"{f(r['bearing_err_deg_median'])} {f(r['bearing_err_deg_p90'])} | {100 * r['normal_rate']:>5.0f} "
            f"{f(r['normal_err_deg_median'], 6, 2)} {f(r['normal_err_deg_p90'], 6, 2)} {r['wrong_branch']:>5} | "
            f"{100 * r['normal_rate_prior']:>5.0f} {f(r['normal_err_deg_median_prior'], 6, 2)} "
            f"{f(r['normal_err_deg_p90_prior'], 6, 2)} {r['wrong_branch_prior']:>5}"
        )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200, help="poses per range, projected points")
    ap.add_argument("--image-trials", type=int, default=20, help="poses per range, rendered images (0: skip)")
    ap.add_argument("--pixel-noise", type=float, default=0.5, help="px, projected points")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--grid", type=int, default=2, help="pad = grid x grid markers")
    ap.add_argument("--marker", type=float, default=0.25, help="marker side (m)")
    ap.add_argument("--gap", type=float, default=0.05, help="gap between markers (m)")
    ap.add_argument(
        "--ambiguity-study",
        action="store_true",
        help="also count wrong-branch decisions of a plain ratio test vs the default (single marker)",
    )
    ap.add_argument("--out", help="write the results as JSON")
    a = ap.parse_args(argv)
    ranges = [1, 2, 3, 5, 7, 10, 15, 20, 30]
    t0 = time.time()
    pad_kw = dict(grid=a.grid, marker=a.marker, gap=a.gap)
    pts = run(ranges, a.trials, False, a.pixel_noise, a.seed, **pad_kw)
    show(f"projected landmarks + {a.pixel_noise} px noise, {a.trials} poses per range", pts)
    img = []
    if a.image_trials > 0:
        t1 = time.time()
        img = run(ranges, a.image_trials, True, 0.0, a.seed, **pad_kw)
        per_frame = (time.time() - t1) / (a.image_trials * len(ranges))
        show(
            f"rendered 640x480 images (blur 0.8 px, noise 2 grey levels) -> detect (OpenCV) -> measure, "
            f"{a.image_trials} poses per range ({1000 * per_frame:.0f} ms per frame incl. render)",
            img,
        )
    study = None
    if a.ambiguity_study:
        study = ambiguity_study()
        print("ambiguity, single marker, 0.5 px, no prior:", study)
    print(f"({time.time() - t0:.1f} s)")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(
                dict(
                    setup=__doc__,
                    pad=pad_kw,
                    pixel_noise_px=a.pixel_noise,
                    seed=a.seed,
                    points=pts,
                    images=img,
                    ambiguity_study=study,
                ),
                fh,
                indent=1,
            )


if __name__ == "__main__":
    main()
