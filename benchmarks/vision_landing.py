"""The built-in landing pad through the whole front end (issue 14): availability and error against range
(with and without motion blur / rolling shutter), against speed, the covariances' NEES, and timing.

    python benchmarks/vision_landing.py range  [--trials 40] [--size 1.0] [--rescue] [--out docs/bench/vision_landing_range.json]
    python benchmarks/vision_landing.py speed  [--trials 30] [--out docs/bench/vision_landing_speed.json]
    python benchmarks/vision_landing.py nees   [--trials 400] [--out docs/bench/vision_nees.json]
    python benchmarks/vision_landing.py timing [--trials 200] [--out docs/bench/vision_timing.json]
    python benchmarks/vision_landing.py bound  [--trials 200] [--out docs/bench/vision_normal_bound.json]

Set-up (the issue's target): 640x480 camera, f = 550 px, camera 10 cm off the body origin, tilted 10 deg;
``Pad.landing(1.0)``; the pad's normal within 20 deg of the line of sight, its centre within 15 deg of the
optical axis, random yaw; a normal prior = the true normal rotated by up to 5 deg (uniform, random axis)
with ``normal_prior_sigma`` = 5 deg; images rendered (supersampled, optical blur 0.7 px, read noise 2
grey levels, shot noise variance 0.1 x level) -> OpenCV detect (subpix) -> measure (default config).
"Motion": relative velocity 1 m/s sideways + 0.3 m/s down, body rate 0.3 rad/s, exposure 4 ms, rolling
shutter 30 us per row (14 ms read-out); the speed sweep: exposure 8 ms, 0-8 m/s sideways. Errors in degrees; "wrong" = kept normals whose other branch (> 1 deg away) is nearer the truth.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import time
from pathlib import Path

import numpy as np

import relnav.vision as V
from relnav.vision._util import angle_between

CAM = None
#: keyword arguments of every V.detect call (``--rescue`` adds ``rescue=True``)
DETECT_KW: dict = {}


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def camera() -> V.Camera:
    return V.Camera.default(R_BC=_rot([1, 0, 0], np.deg2rad(10)), p_BC=np.array([0.1, 0.0, 0.05]))


def random_pose(
    cam: V.Camera, rng: np.random.Generator, range_m: float, max_tilt: float = 20.0, max_off_axis: float = 15.0
) -> tuple[np.ndarray, np.ndarray]:
    """(R, xi): pad centre at range_m within max_off_axis of the optical axis, tilted up to max_tilt."""
    off, az = np.deg2rad(rng.uniform(0, max_off_axis)), rng.uniform(0, 2 * np.pi)
    d = np.array([np.sin(off) * np.cos(az), np.sin(off) * np.sin(az), np.cos(off)])
    x = np.cross([0.0, 1.0, 0.0], d)
    x /= np.linalg.norm(x)
    R_face = np.column_stack([x, np.cross(d, x), d])
    b = rng.uniform(0, 2 * np.pi)
    R_CT = (
        R_face
        @ _rot([np.cos(b), np.sin(b), 0], np.deg2rad(rng.uniform(0, max_tilt)))
        @ _rot([0, 0, 1], rng.uniform(0, 2 * np.pi))
    )
    return (cam.R_BC @ R_CT).T, -cam.R_BC @ (range_m * d) - cam.p_BC


def perturb(n: np.ndarray, rng: np.random.Generator, max_deg: float) -> np.ndarray:
    return _rot(np.cross(n, rng.normal(size=3)), np.deg2rad(rng.uniform(0, max_deg))) @ n


MOTION = dict(
    v=np.array([1.0, 0.0, 0.3]), omega_B=np.array([0.0, 0.3, 0.0]), exposure=0.004, line_time=30e-6, max_subframes=16
)
STATIC_LOOK = dict(shot_noise=0.1)


def frame(
    cam,
    pad,
    rng,
    r,
    motion: dict | None,
    prior_deg: float = 5.0,
    look: dict | None = None,
    correct: bool = False,
    repeats: int = 1,
):
    """One rendered frame through detect + measure; ``correct``: pass the (true) motion to ``measure`` for its
    rolling-shutter correction (the motion as an observer would know it, without its estimation error).
    Times: wall and CPU of detect and measure right after the render (cold caches, as in a camera loop), then with
    ``repeats > 1`` the minimum wall times over the repeats (the intrinsic cost, as ``timeit`` reports it)."""
    R, xi = random_pose(cam, rng, r)
    b, eta = V.true_bearing_normal(cam, R, xi)
    opts = dict(STATIC_LOOK if look is None else look, **(motion or {}))
    img = V.render(cam, pad, R, xi, blur_sigma=0.7, noise_std=2.0, rng=rng, **opts)
    prior = perturb(eta, rng, prior_deg)
    cm = None
    if correct and motion:
        cm = V.CameraMotion(
            v=motion.get("v", (0.0, 0.0, 0.0)),
            omega_B=motion.get("omega_B", (0.0, 0.0, 0.0)),
            omega_T=motion.get("omega_T", (0.0, 0.0, 0.0)),
            line_time=motion.get("line_time", 0.0),
        )
    c0, t0 = time.process_time(), time.perf_counter()
    pts, ids = V.detect(img, pad, **DETECT_KW)
    c1, t1 = time.process_time(), time.perf_counter()
    m = V.measure(cam, pad, pts, ids, prior, normal_prior_sigma=np.deg2rad(5.0), motion=cm)
    c2, t2 = time.process_time(), time.perf_counter()
    times = [t1 - t0, t2 - t1, c1 - c0, c2 - c1]
    best_d, best_m = times[0], times[1]
    for _ in range(repeats - 1):
        t0 = time.perf_counter()
        V.detect(img, pad, **DETECT_KW)
        t1 = time.perf_counter()
        V.measure(cam, pad, pts, ids, prior, normal_prior_sigma=np.deg2rad(5.0), motion=cm)
        t2 = time.perf_counter()
        best_d, best_m = min(best_d, t1 - t0), min(best_m, t2 - t1)
    return m, b, eta, tuple(times + [best_d, best_m])


def _nees(est, true, C):
    e = true - est
    e = e - est * float(est @ e)
    return float(e @ np.linalg.pinv(C, rcond=1e-10, hermitian=True) @ e)


def summarise(rows: list[tuple]) -> dict:
    eb = [angle_between(m.bearing, b) for m, b, _, _ in rows if m.bearing is not None]
    en, wrong, nb, nn = [], 0, [], []
    for m, b, eta, _ in rows:
        if m.bearing is not None and m.bearing_cov is not None:
            nb.append(_nees(m.bearing, b, m.bearing_cov))
        if m.normal is None:
            continue
        en.append(angle_between(m.normal, eta))
        if m.normal_cov is not None:
            nn.append(_nees(m.normal, eta, m.normal_cov))
        alt = [c for c in m.normal_candidates if angle_between(c, m.normal) > np.deg2rad(1.0)]
        if alt and angle_between(alt[0], eta) < angle_between(m.normal, eta):
            wrong += 1  # a distinct other branch (> 1 deg away) was nearer the truth
    deg = np.degrees

    def stats(x):
        return (
            None
            if not x
            else {
                "p50": float(deg(np.median(x))),
                "p95": float(deg(np.percentile(x, 95))),
                "max": float(deg(np.max(x))),
            }
        )

    return {
        "frames": len(rows),
        "bearing_available": len(eb) / len(rows),
        "bearing_err_deg": stats(eb),
        "normal_available": len(en) / len(rows),
        "normal_err_deg": stats(en),
        "wrong_branch": wrong,
        "corners_median": float(np.median([m.quality.n_points for m, *_ in rows])),
        "bearing_nees_mean": float(np.mean(nb)) if nb else None,
        "normal_nees_mean": float(np.mean(nn)) if nn else None,
        "rejected_marker_frames": sum(bool(m.quality.rejected_markers) for m, *_ in rows),
    }


def fmt(s: dict | None) -> str:
    return "-" if s is None else f"{s['p50']:.3f} / {s['p95']:.3f}"


def run_range(trials: int, seed: int, size: float = 1.0) -> dict:
    cam, pad = camera(), V.Pad.landing(size)
    ranges = (0.6, 1.0, 1.5, 2.0, 3.0, 5.0, 7.0, 10.0, 14.0, 20.0)
    out: dict = {
        "trials": trials,
        "seed": seed,
        "pad_size_m": size,
        "ranges": list(ranges),
        "static": [],
        "motion": [],
        "motion_corrected": [],
    }
    for label, motion, correct in (
        ("static", None, False),
        ("motion", MOTION, False),
        ("motion_corrected", MOTION, True),
    ):
        rng = np.random.default_rng(seed)
        print(f"\n{label}: range | corners | bearing ok, p50 / p95 deg | normal ok, p50 / p95 deg, wrong | NEES b, n")
        for r in ranges:
            s = summarise([frame(cam, pad, rng, r, motion, correct=correct) for _ in range(trials)])
            s["range_m"] = r
            out[label].append(s)
            nb = "-" if s["bearing_nees_mean"] is None else f"{s['bearing_nees_mean']:.2f}"
            nn = "-" if s["normal_nees_mean"] is None else f"{s['normal_nees_mean']:.2f}"
            print(
                f"  {r:5.1f} | {s['corners_median']:4.0f} | {100 * s['bearing_available']:5.1f}% "
                f"{fmt(s['bearing_err_deg']):>15} | {100 * s['normal_available']:5.1f}% "
                f"{fmt(s['normal_err_deg']):>15} {s['wrong_branch']:3d} | {nb} {nn}"
            )
    return out


def run_speed(trials: int, seed: int) -> dict:
    cam, pad = camera(), V.Pad.landing()
    out: dict = {"trials": trials, "seed": seed, "exposure_s": 0.008, "rows": []}
    print("\nshutter | range | speed m/s | blur px | bearing ok, p50 / p95 | normal ok, p50 / p95")
    for shutter, lt, correct in (
        ("global", 0.0, False),
        ("rolling", 30e-6, False),
        ("rolling, corrected", 30e-6, True),
    ):
        for r in (3.0, 10.0):
            for speed in (0.0, 1.0, 2.0, 4.0, 8.0):
                rng = np.random.default_rng(seed)
                motion = dict(v=np.array([speed, 0.0, 0.0]), exposure=0.008, line_time=lt, max_subframes=16)
                s = summarise([frame(cam, pad, rng, r, motion, correct=correct) for _ in range(trials)])
                blur_px = 550.0 * speed * 0.008 / r
                s.update(shutter=shutter, line_time_s=lt, range_m=r, speed_mps=speed, blur_px=blur_px)
                out["rows"].append(s)
                print(
                    f"  {shutter:18s} | {r:4.0f} | {speed:4.1f} | {blur_px:5.1f} | {100 * s['bearing_available']:5.1f}% "
                    f"{fmt(s['bearing_err_deg']):>15} | {100 * s['normal_available']:5.1f}% "
                    f"{fmt(s['normal_err_deg']):>15}"
                )
    return out


def run_nees(trials: int, seed: int) -> dict:
    """Projected corners + known Gaussian noise: NEES of bearing and normal (2 dof) against the 99 % band."""
    from scipy.stats import chi2

    dist = np.array([-0.2, 0.05, 0.001, -0.0005, 0.0])
    cam = V.Camera.default(R_BC=_rot([1, 0, 0], 0.2), p_BC=np.array([0.1, 0, 0.05]), distortion=dist)
    out: dict = {"trials": trials, "seed": seed, "rows": []}
    print("\npad | range m | sigma px | frames b/n | mean NEES bearing | normal | 99 % band (bearing)")
    for pad_name, pad, ranges in (
        ("landing", V.Pad.landing(), (1.5, 5.0, 10.0)),
        ("one marker 0.3 m", V.Pad.aruco_grid(1, 1, 0.3, 0.0), (1.0, 3.0)),
    ):
        for r in ranges:
            for sigma in (0.3, 1.0):
                cfg = V.MeasureConfig(pixel_sigma=sigma, pixel_sigma_dof=np.inf)
                rng = np.random.default_rng(seed)
                nb, nn = [], []
                for _ in range(trials):
                    R, xi = random_pose(cam, rng, r, max_tilt=40.0)
                    uv, vis = V.project(cam, pad, R, xi)
                    if vis.sum() < 4:
                        continue
                    m = V.measure(
                        cam, pad, uv[vis] + rng.normal(0, sigma, (int(vis.sum()), 2)), pad.ids[vis], config=cfg
                    )
                    b, eta = V.true_bearing_normal(cam, R, xi)
                    nb.append(_nees(m.bearing, b, m.bearing_cov))
                    if m.normal is not None:
                        nn.append(_nees(m.normal, eta, m.normal_cov))
                band = [float(v) / len(nb) for v in chi2.ppf([0.005, 0.995], 2 * len(nb))]
                band_n = [float(v) / max(len(nn), 1) for v in chi2.ppf([0.005, 0.995], 2 * max(len(nn), 1))]
                row = {
                    "pad": pad_name,
                    "range_m": r,
                    "sigma_px": sigma,
                    "frames_bearing": len(nb),
                    "frames_normal": len(nn),
                    "nees_bearing": float(np.mean(nb)),
                    "nees_normal": float(np.mean(nn)) if nn else None,
                    "band_bearing": band,
                    "band_normal": band_n,
                }
                out["rows"].append(row)
                print(
                    f"  {pad_name} | {r:4.1f} | {sigma:.1f} | {len(nb)}/{len(nn)} | {row['nees_bearing']:.2f} | "
                    f"{row['nees_normal'] if nn else float('nan'):.2f} | {band[0]:.2f}-{band[1]:.2f}"
                )
    return out


def _photo_reference_count(path: Path) -> int:
    return sum(1 for line in path.read_text().splitlines() if re.match(r"\s*\d+,", line))


def run_timing(trials: int, seed: int) -> dict:
    import cv2

    cam, pad = camera(), V.Pad.landing()
    rng = np.random.default_rng(seed)
    out: dict = {"trials": trials, "seed": seed, "cpu_load_1min": None}
    try:
        import os

        out["cpu_load_1min"] = os.getloadavg()[0]
        out["cpus"] = os.cpu_count()
    except OSError:  # pragma: no cover
        pass
    cv2.setNumThreads(1)  # one core: CPU time is then a fair proxy for an idle core's wall time
    out["opencv_threads"] = 1
    for key, look in (("rendered_640x480_landing", {}), ("rendered_640x480_landing_shot_noise", STATIC_LOOK)):
        rng = np.random.default_rng(seed)
        t = np.array(
            [
                frame(cam, pad, rng, float(np.exp(rng.uniform(np.log(1.0), np.log(20.0)))), None, look=look, repeats=5)[
                    3
                ]
                for _ in range(trials)
            ]
        )
        res = out[key] = {
            "best_of_5_detect_ms_median": 1e3 * float(np.median(t[:, 4])),
            "best_of_5_measure_ms_median": 1e3 * float(np.median(t[:, 5])),
            "best_of_5_detect_plus_measure_ms_median": 1e3 * float(np.median(t[:, 4] + t[:, 5])),
            "wall_detect_ms_median": 1e3 * float(np.median(t[:, 0])),
            "wall_measure_ms_median": 1e3 * float(np.median(t[:, 1])),
            "wall_detect_plus_measure_ms_median": 1e3 * float(np.median(t[:, 0] + t[:, 1])),
            "cpu_detect_ms_median": 1e3 * float(np.median(t[:, 2])),
            "cpu_measure_ms_median": 1e3 * float(np.median(t[:, 3])),
            "cpu_detect_plus_measure_ms_median": 1e3 * float(np.median(t[:, 2] + t[:, 3])),
            "cpu_detect_plus_measure_ms_p90": 1e3 * float(np.percentile(t[:, 2] + t[:, 3], 90)),
        }
        print(
            f"\n{key}, Pad.landing at 1-20 m (log-uniform), {trials} frames, load {out['cpu_load_1min']}: "
            f"CPU detect {res['cpu_detect_ms_median']:.2f} + measure {res['cpu_measure_ms_median']:.2f} -> "
            f"{res['cpu_detect_plus_measure_ms_median']:.2f} ms median (p90 "
            f"{res['cpu_detect_plus_measure_ms_p90']:.2f}); wall {res['wall_detect_plus_measure_ms_median']:.2f} ms; "
            f"best of 5 per frame: {res['best_of_5_detect_ms_median']:.2f} + {res['best_of_5_measure_ms_median']:.2f}"
            f" -> {res['best_of_5_detect_plus_measure_ms_median']:.2f} ms median"
        )
    photos = sorted(Path("/work/shared/data/apriltag-photos").glob("*.jpg")) or sorted(
        (Path(__file__).resolve().parents[1] / "tests" / "data" / "apriltag-photos").glob("*.jpg")
    )
    one = V.Pad.from_markers([(0, 0.1, 0.0, 0.0)], "DICT_APRILTAG_36h11")  # every tag in them has id 0
    out["photos"] = []
    cv2.setNumThreads(1)
    for p in photos:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        ph = img
        h, w = img.shape
        pcam = V.Camera.default(f=0.9 * w, size=(w, h))  # no calibration known: a plausible pinhole
        for backend, fast, threads in (
            ("opencv", False, 1),
            ("opencv", True, 1),
            ("apriltag", False, 1),
            ("apriltag", True, 1),
            ("opencv", False, 2),
        ):
            cv2.setNumThreads(threads)  # 2: OpenCV runs the adaptive-threshold windows in parallel
            ts, cs, td, tm, n_tags = [], [], [], [], 0
            for _ in range(max(3, trials // 20)):
                c0, t0 = time.process_time(), time.perf_counter()
                dets = V.detect_markers(ph, "DICT_APRILTAG_36h11", backend=backend, fast=fast)
                t1 = time.perf_counter()
                for d in dets:
                    V.measure(pcam, one, d.corners, np.arange(4))
                ts.append(time.perf_counter() - t0)
                cs.append(time.process_time() - c0)
                td.append(t1 - t0)
                tm.append((time.perf_counter() - t1) / max(len(dets), 1))
                n_tags = len(dets)
            row = {
                "photo": p.name,
                "size": [w, h],
                "backend": backend,
                "fast": fast,
                "opencv_threads": threads,
                "tags": n_tags,
                "reference_tags": _photo_reference_count(p.with_suffix(".txt"))
                if p.with_suffix(".txt").exists()
                else None,
                "wall_detect_ms_median": 1e3 * statistics.median(td),
                "wall_measure_per_tag_ms_median": 1e3 * statistics.median(tm),
                "wall_detect_plus_measure_ms_median": 1e3 * statistics.median(ts),
                "cpu_detect_plus_measure_ms_median": 1e3 * statistics.median(cs),
            }
            out["photos"].append(row)
            print(
                f"  photo {p.name} {w}x{h}, {backend}{' fast' if fast else ''}, {threads} thread(s): {n_tags} tags, "
                f"detect {row['wall_detect_ms_median']:.2f} ms + {row['wall_measure_per_tag_ms_median']:.2f} ms "
                f"per tag; detect + measure every tag: CPU "
                f"{row['cpu_detect_plus_measure_ms_median']:.2f} ms median, wall "
                f"{row['wall_detect_plus_measure_ms_median']:.2f} ms"
            )
    cv2.setNumThreads(1)
    return out


def run_bound(trials: int, seed: int) -> dict:
    """The first-order (Cramer-Rao, Gaussian corner noise) standard deviation of the normal from the centre marker
    of ``Pad.landing`` alone (what OpenCV reads beyond ~7 m with a 1 m pad), as ``measure``'s ``normal_cov`` gives
    it: exact projections plus ``sigma`` px of noise, ``sigma`` known, the set-up of ``range`` otherwise.  The p95
    of a 2-D Gaussian error is 2.45 sigma per axis."""
    cam = camera()
    out: dict = {"trials": trials, "seed": seed, "rows": []}
    cfg_of = {s: V.MeasureConfig(pixel_sigma=s, pixel_sigma_dof=float("inf")) for s in (0.1, 0.3)}
    print("pad m | corner sigma px | range m | normal sigma p50 deg | 2.45 sigma (p95 of the error) deg | frames")
    for size in (1.0, 2.0):
        pad = V.Pad.landing(size)
        ids = np.asarray(pad.ids)
        for sigma, cfg in cfg_of.items():
            for r in (5.0, 7.0, 10.0, 14.0, 20.0):
                rng = np.random.default_rng(seed)
                sd = []
                for _ in range(trials):
                    R, xi = random_pose(cam, rng, r)
                    uv, vis = V.project(cam, pad, R, xi)
                    keep = ((ids // 4) == 0) & vis
                    _, eta = V.true_bearing_normal(cam, R, xi)
                    m = V.measure(
                        cam,
                        pad,
                        uv[keep] + rng.normal(scale=sigma, size=(int(keep.sum()), 2)),
                        ids[keep],
                        eta,
                        normal_prior_sigma=np.deg2rad(5.0),
                        config=cfg,
                    )
                    if m.normal_cov is not None:
                        sd.append(float(np.degrees(np.sqrt(np.trace(m.normal_cov) / 2.0))))
                med = float(np.median(sd)) if sd else float("nan")
                out["rows"].append(
                    {"pad_m": size, "sigma_px": sigma, "range_m": r, "normal_sigma_deg_p50": med, "frames": len(sd)}
                )
                print(f"  {size:g} | {sigma:g} | {r:g} | {med:.2f} | {2.45 * med:.2f} | {len(sd)}/{trials}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("range", "speed", "nees", "timing", "bound"))
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--size", type=float, default=1.0, help="Pad.landing size (m), range only")
    ap.add_argument(
        "--rescue",
        action="store_true",
        help="detect(..., rescue=True): read the far centre marker "
        "from OpenCV's rejected quads (opt-in: see relnav.vision._rescue)",
    )
    a = ap.parse_args()
    if a.rescue:
        DETECT_KW["rescue"] = True
    t0 = time.perf_counter()
    default = {"range": 40, "speed": 30, "nees": 400, "timing": 200, "bound": 200}[a.what]
    fn = {"range": run_range, "speed": run_speed, "nees": run_nees, "timing": run_timing, "bound": run_bound}[a.what]
    res = fn(a.trials or default, a.seed, a.size) if a.what == "range" else fn(a.trials or default, a.seed)
    res["wall_s"] = time.perf_counter() - t0
    res["command"] = (
        f"python benchmarks/vision_landing.py {a.what} --trials {a.trials or default} --seed {a.seed}"
        + (f" --size {a.size:g}" if a.what == "range" and a.size != 1.0 else "")
        + (" --rescue" if a.rescue else "")
    )
    print(f"wall {res['wall_s']:.0f} s")
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(res, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
