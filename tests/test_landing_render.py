"""The image-landing frame path: rendering only the window that holds the plate gives the same images as
rendering the whole frame (and the ArUco bitmap cache changes nothing)."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

from relnav.lie import exp_so3

cv2 = pytest.importorskip("cv2")
render_mod = importlib.import_module("relnav.vision.render")


def _poses(n: int) -> list[tuple[np.ndarray, np.ndarray, dict]]:
    rng = np.random.default_rng(7)
    out = []
    for i in range(n):
        d = rng.uniform(0.8, 14.0)
        R = exp_so3(rng.normal(scale=0.2, size=3))
        spread = 1.4 if i % 4 == 3 else 0.5  # every fourth pad partly or wholly out of the image
        xi = np.array([rng.uniform(-spread, spread) * d, rng.uniform(-spread, spread) * d, -d])
        kw: dict = dict(blur_sigma=0.8, noise_std=2.0)
        if i % 3:
            kw |= dict(
                v=rng.normal(size=3),
                omega_B=rng.normal(scale=0.4, size=3),
                omega_T=rng.normal(scale=0.05, size=3),
                exposure=0.005,
                line_time=30e-6,
                max_subframes=4,
            )
        out.append((R, xi, kw))
    return out


def test_windowed_render_equals_the_full_frame(monkeypatch: pytest.MonkeyPatch) -> None:
    from relnav.landing.loop import _image_camera
    from relnav.landing.scenarios import LandingSensors

    cam, pad = _image_camera(LandingSensors())
    poses = _poses(24)
    windowed = [
        render_mod.render(cam, pad, R, xi, rng=np.random.default_rng(i), **kw) for i, (R, xi, kw) in enumerate(poses)
    ]
    used = sum(render_mod._window(cam, pad, [(R, xi)]) is not None for R, xi, _ in poses)  # the window path really ran
    assert used >= 6
    monkeypatch.setattr(render_mod, "_WINDOW_MAX_FRACTION", -1.0)  # every frame drawn whole
    render_mod._MARKER_CACHE.clear()
    for i, (R, xi, kw) in enumerate(poses):
        assert render_mod._window(cam, pad, [(R, xi)]) is None
        full = render_mod.render(cam, pad, R, xi, rng=np.random.default_rng(i), **kw)
        np.testing.assert_array_equal(windowed[i], full)
    assert any(np.any(img != img.flat[0]) for img in windowed)  # not all blank


def test_window_is_none_with_distortion_or_a_corner_behind_the_camera() -> None:
    from relnav.vision import Camera, Pad

    cam = Camera.default(f=300.0)
    pad = Pad.landing(1.5)
    assert render_mod._window(cam, pad, [(np.eye(3), np.array([0.0, 0.0, -5.0]))]) is not None
    # the camera 0.5 m above the plate's plane, off to the side: part of the plate is behind it
    R = exp_so3(np.array([0.0, 1.4, 0.0]))
    assert render_mod._window(cam, pad, [(R, np.array([0.0, 0.0, -0.3]))]) is None
    dist = Camera.default(f=300.0, distortion=np.array([-0.2, 0.05, 0.0, 0.0, 0.0]))
    assert render_mod._window(dist, pad, [(np.eye(3), np.array([0.0, 0.0, -5.0]))]) is None


def test_image_capture_drops_far_or_uncertain_normals() -> None:
    """``max_normal_range`` / ``max_normal_sigma``: beyond them a frame keeps its bearing but gives no normal and
    no pose range; within them it is unchanged."""
    import math

    from relnav.landing.loop import _image_camera, _image_capture
    from relnav.landing.scenarios import LandingSensors

    cam, pad = _image_camera(LandingSensors())
    z = np.zeros(3)
    near, far = np.array([-1.0, 0.3, -3.0]), np.array([-1.0, 0.3, -8.0])
    for xi in (near, far):
        plain = _image_capture(cam, pad, np.eye(3), xi, z, z, z, None, np.random.default_rng(1), 0.02)
        assert plain is not None and plain[1] is not None and plain[2] is not None
        rng_m = float(plain[2])
        sig = math.sqrt(0.5 * float(np.trace(plain[5])))
        cut = _image_capture(
            cam, pad, np.eye(3), xi, z, z, z, None, np.random.default_rng(1), 0.02, max_normal_range=0.9 * rng_m
        )
        assert cut is not None and cut[1] is None and cut[2] is None and cut[5] is None
        np.testing.assert_array_equal(cut[0], plain[0])  # the same bearing
        kept = _image_capture(
            cam, pad, np.eye(3), xi, z, z, z, None, np.random.default_rng(1), 0.02, max_normal_sigma=1.1 * sig
        )
        assert kept is not None and kept[1] is not None
        np.testing.assert_array_equal(kept[1], plain[1])
        dropped = _image_capture(
            cam, pad, np.eye(3), xi, z, z, z, None, np.random.default_rng(1), 0.02, max_normal_sigma=0.9 * sig
        )
        assert dropped is not None and dropped[1] is None


def _image_run(i: int, max_range: float, seconds: float) -> object:
    import dataclasses

    from relnav.landing.loop import run_landing
    from relnav.landing.scenarios import get_scenario

    sc = get_scenario("ship-ss4")
    sc = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, image_normal_max_range=max_range))
    return run_landing(sc, "relnav", np.random.SeedSequence(0).spawn(20)[i], run=i, images=True, stop_at=seconds)


@pytest.mark.parametrize(("run", "seconds"), [(10, 3.4), (8, 2.6)])
def test_far_pose_ranges_no_longer_pull_the_estimate(run: int, seconds: float) -> None:
    """Regression on the image landings that failed (ship-ss4, campaign seed 0, runs 8 and 10): the first
    frames at 10-11 m fuse pose ranges whose errors (~0.5 m, 60 ms apart) read as metres per second of
    relative velocity; the pad then leaves the image as the vehicle pitches into the approach and the estimate
    dead-reckons away (run 10 hit the deck 3.8 m off the pad at 3.2 s, run 8's estimate was 17 m off after 2 s
    and it missed the deck).  With the normal and pose range used only below 8 m (``image_normal_max_range``,
    opt-in) the drift is smaller and both land (docs/landing.md)."""
    old = _image_run(run, float("inf"), seconds)
    new = _image_run(run, 8.0, seconds)
    err_old = float(np.nanmax(old.series["pos_err"]))
    err_new = float(np.nanmax(new.series["pos_err"]))
    # the estimate still drifts while the pad is out of view, but by half as much or less, and it does not fly
    # the vehicle into the deck (run 10's crash at 3.2 s)
    assert err_old > 5.0 and err_new < 0.5 * err_old, (err_old, err_new)
    assert not new.touched_down and new.reason == "stopped"
