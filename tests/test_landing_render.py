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


def test_window_is_none_only_with_distortion() -> None:
    from relnav.vision import Camera, Pad

    cam = Camera.default(f=300.0)
    pad = Pad.landing(1.5)
    assert render_mod._window(cam, pad, [(np.eye(3), np.array([0.0, 0.0, -5.0]))]) is not None
    # the camera 0.5 m above the plate's plane, off to the side: part of the plate is behind it, and the window
    # holds the part in view (it was None, and the whole image was drawn per pixel)
    R = exp_so3(np.array([0.0, 1.4, 0.0]))
    win = render_mod._window(cam, pad, [(R, np.array([0.0, 0.0, -0.3]))])
    assert win is not None
    # beside the pad, looking away from it (the pad behind the camera): nothing in view, a one-pixel window
    R_away = exp_so3(np.array([0.0, np.pi / 2, 0.0]))
    assert render_mod._window(cam, pad, [(R_away, np.array([-5.0, 0.0, 0.0]))]) == ((0, 1), (0, 1))
    dist = Camera.default(f=300.0, distortion=np.array([-0.2, 0.05, 0.0, 0.0, 0.0]))
    assert render_mod._window(dist, pad, [(np.eye(3), np.array([0.0, 0.0, -5.0]))]) is None


def _straddling_poses(cam: object, pad: object, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Poses with the plate partly behind the camera (a corner at depth <= 0, one beyond 5 cm) and partly in
    the image: the per-pixel path of the renderer (ship-ss4 image run 0 flew beside the pad like this)."""
    rng = np.random.default_rng(3)
    x0, y0, x1, y1 = pad.plate
    plate = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    out: list[tuple[np.ndarray, np.ndarray]] = []
    while len(out) < n:
        R, xi = exp_so3(rng.normal(scale=1.0, size=3)), rng.normal(scale=3.0, size=3)
        R_CT, t = cam.pad_pose(R, xi)
        pc = plate @ R_CT.T + t
        if np.any(pc[:, 2] <= 0) and np.any(pc[:, 2] > 0.05) and len(render_mod._clip_to_view(cam, pc, 0.0)):
            out.append((R, xi))
    return out


def test_plate_partly_behind_the_camera_renders_the_same_in_its_window(monkeypatch: pytest.MonkeyPatch) -> None:
    """The frustum-clipped window (:func:`relnav.vision.render._clip_to_view`) holds every pixel the plate
    covers when part of it is behind the camera: the same images as the whole frame, moving or not."""
    from relnav.landing.loop import _image_camera
    from relnav.landing.scenarios import LandingSensors

    cam, pad = _image_camera(LandingSensors())
    poses = _straddling_poses(cam, pad, 10)
    kws: list[dict] = [
        dict(blur_sigma=0.8, noise_std=2.0)
        if i % 2
        else dict(v=np.array([2.0, 0.5, -1.0]), omega_B=np.array([0.3, -0.2, 0.1]), exposure=0.005, line_time=30e-6)
        for i in range(len(poses))
    ]
    wins = [render_mod._window(cam, pad, [p]) for p in poses]
    assert sum(w is not None and w != ((0, 1), (0, 1)) for w in wins) >= 8  # real, partial windows
    windowed = [
        render_mod.render(cam, pad, R, xi, rng=np.random.default_rng(i), **kws[i]) for i, (R, xi) in enumerate(poses)
    ]
    monkeypatch.setattr(render_mod, "_WINDOW_MAX_FRACTION", -1.0)
    for i, (R, xi) in enumerate(poses):
        full = render_mod.render(cam, pad, R, xi, rng=np.random.default_rng(i), **kws[i])
        np.testing.assert_array_equal(windowed[i], full)
    assert sum(int(np.ptp(img.astype(int))) > 50 for img in windowed) >= 8  # the plate is really in them


def test_clip_to_view_keeps_only_what_the_image_sees() -> None:
    from relnav.vision import Camera

    cam = Camera.default(f=300.0)
    w, h = cam.size
    inside = np.array([[-0.1, -0.1, 2.0], [0.1, -0.1, 2.0], [0.1, 0.1, 2.0], [-0.1, 0.1, 2.0]])
    np.testing.assert_allclose(render_mod._clip_to_view(cam, inside, 0.0), inside)  # unchanged
    assert len(render_mod._clip_to_view(cam, -inside, 0.0)) == 0  # behind the camera
    big = np.array([[-50.0, -50.0, 3.0], [50.0, -50.0, 3.0], [50.0, 50.0, -1.0], [-50.0, 50.0, -1.0]])  # z = 1 - y / 25
    c = render_mod._clip_to_view(cam, big, 2.0)
    assert len(c) >= 3 and np.all(c[:, 2] > 0)
    uv = (c @ cam.K.T)[:, :2] / c[:, 2:3]
    assert np.all(uv >= -2.5 - 1e-6) and np.all(uv[:, 0] <= w + 1.5 + 1e-6) and np.all(uv[:, 1] <= h + 1.5 + 1e-6)


def test_image_capture_drops_far_or_uncertain_normals() -> None:
    """``max_normal_range`` / ``max_normal_sigma``: beyond them a frame keeps its bearing but gives no normal and
    no pose range; within them it is unchanged."""
    import math

    from relnav.landing.loop import _image_camera, _image_capture
    from relnav.landing.scenarios import LandingSensors

    cam, pad = _image_camera(LandingSensors(image_long_side_forward=False))  # the poses below are in its view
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


def _image_run(i: int, seconds: float, old: bool) -> object:
    import dataclasses

    from relnav.landing.loop import run_landing
    from relnav.landing.scenarios import get_scenario

    sc = get_scenario("ship-ss4")
    # issue 30's second-round defaults, where these runs were measured (the third round's feed-forwards,
    # levelled hand-over and approach before the first bearing change the flights the regression describes)
    sc = dataclasses.replace(
        sc,
        guidance=dataclasses.replace(
            sc.guidance, spiral_feedforward=False, drag_feedforward_tau=0.0, approach_before_first_bearing=False
        ),
        initial=dataclasses.replace(sc.initial, level_handover=False),
    )
    if old:  # as the runs failed: short image side forward, integrator always on
        g = dataclasses.replace(sc.guidance, anti_windup=False)
        sn = dataclasses.replace(sc.sensors, image_long_side_forward=False)
        sc = dataclasses.replace(sc, sensors=sn, guidance=g)
    return run_landing(sc, "relnav", np.random.SeedSequence(0).spawn(20)[i], run=i, images=True, stop_at=seconds)


@pytest.mark.parametrize(("run", "seconds"), [(10, 3.4), (8, 2.6)])
def test_far_frames_no_longer_pull_the_estimate(run: int, seconds: float) -> None:
    """Regression on the image landings that failed (ship-ss4, campaign seed 0, runs 8 and 10): the first
    frames at 10-11 m fuse pose ranges whose errors (~0.5 m, 60 ms apart) read as metres per second of
    relative velocity; the pad then leaves the image's short side as the vehicle leans into the approach and the
    estimate dead-reckons away (run 10 hit the deck 3.8 m off the pad at 3.2 s, run 8's estimate was 17 m off
    after 2 s and it missed the deck).  With the long image side forward the pad stays in view, the drift is a
    fraction of it and both land (docs/landing.md); dropping the normals beyond 8 m (``image_normal_max_range``)
    was the earlier, opt-in remedy."""
    old = _image_run(run, seconds, True)
    new = _image_run(run, seconds, False)
    err_old = float(np.nanmax(old.series["pos_err"]))
    err_new = float(np.nanmax(new.series["pos_err"]))
    assert err_old > 5.0 and err_new < 0.5 * err_old, (err_old, err_new)
    assert not new.touched_down and new.reason == "stopped"
