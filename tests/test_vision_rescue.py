"""Host markers read from OpenCV's rejected quads by their printed appearance (relnav.vision._rescue, opt-in
``detect(..., rescue=True)``): what it recovers on far frames of Pad.landing, and what it must not take for the pad
(another dictionary's landing layout, textured photos, frames where the pad is read anyway)."""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

import relnav.vision as V
from relnav.errors import InputError

from helpers import pose

rescue_mod = importlib.import_module("relnav.vision._rescue")
CAM = V.Camera.default()
PAD = V.Pad.landing()


def _frames(pad: V.Pad, ranges: tuple[float, float], n: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        r = float(np.exp(rng.uniform(np.log(ranges[0]), np.log(ranges[1]))))
        R, xi = pose(CAM, r, float(rng.uniform(0, 20)), rng)  # normal within 20 deg of the line of sight
        yield R, xi, V.render(CAM, pad, R, xi, blur_sigma=0.7, noise_std=2.0, rng=rng, shot_noise=0.1)


def test_hosts_are_the_markers_with_nested_ones():
    assert rescue_mod.host_markers(PAD) == (0,)
    assert inspect.signature(V.detect).parameters["rescue"].default is False  # opt-in: see _rescue's docstring
    assert rescue_mod.host_markers(V.Pad.aruco_grid(2, 2, 0.2, 0.05)) == ()
    with pytest.raises(InputError):
        V.detect(np.zeros((48, 64), np.uint8), PAD, rescue=1)  # type: ignore[arg-type]


@pytest.mark.parametrize("refine", ["subpix", "apriltag"])
def test_far_landing_frames_are_read_and_their_corners_are_right(refine):
    """At 18-25 m OpenCV finds marker 0's quad but misreads its bits in part of the frames (the nested markers darken
    its white cells); the rescue reads it, in the printed corner order, within a pixel of the true corners (worst
    measured 0.86 px; 1.68 px without the sub-pixel refinement). With AprilTag's corner refinement OpenCV's rejected
    quads are in its +0.5 px pixel convention, which the rescue must undo."""
    missed = rescued = 0
    for R, xi, img in _frames(PAD, (18.0, 25.0), 40, seed=3):
        pts0, ids0 = V.detect(img, PAD, refine=refine)
        pts, ids = V.detect(img, PAD, refine=refine, rescue=True)
        if len(ids0):
            assert np.array_equal(ids, ids0) and np.array_equal(pts, pts0)  # read: the rescue does not run
            continue
        missed += 1
        if len(ids):
            rescued += 1
            assert list(ids) == [V.corner_id(0, k) for k in range(4)]
            uv, _ = V.project(CAM, PAD, R, xi)
            assert np.max(np.abs(pts - uv[PAD.lookup(ids)])) < 1.0
    assert missed >= 4  # the case exists in this sample (measured with subpix: 11 of 40, all 11 rescued)
    assert rescued >= 0.9 * missed


def test_another_dictionarys_landing_pad_is_not_taken_for_this_one():
    """The same layout printed in DICT_5X5_50: its quads reach NCC 0.78 against marker 0 but lead the other corner
    orders by <= 0.37 (measured over 2040 quads), under MIN_MARGIN. Whatever OpenCV's own reader does, the rescue
    adds nothing (40 frames here; 300 measured)."""
    other = V.Pad.landing(dictionary="DICT_5X5_50")
    for _, _, img in _frames(other, (2.0, 25.0), 40, seed=4):
        a, b = V.detect(img, PAD), V.detect(img, PAD, rescue=True)
        assert np.array_equal(a[1], b[1]) and np.array_equal(a[0], b[0])


def test_textured_photos_give_no_landing_pad():
    photos = sorted((Path(__file__).parent / "data" / "apriltag-photos").glob("*.jpg"))
    assert photos
    for p in photos:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        pts, ids = V.detect(img, PAD, rescue=True)
        assert len(ids) == 0


def test_a_counter_clockwise_quad_is_read_in_the_printed_order():
    """OpenCV lists its rejected quads clockwise; a quad given the other way round (as another detector may) is
    reversed first, so it is read as the same marker with the same corners."""
    for R, xi, img in _frames(PAD, (18.0, 25.0), 40, seed=3):
        if len(V.detect(img, PAD)[1]):
            continue
        found = V.detect(img, PAD, rescue=True)
        assert len(found[1])
        uv, _ = V.project(CAM, PAD, R, xi)
        true = uv[PAD.lookup(np.array([V.corner_id(0, k) for k in range(4)]))]
        for quad in (true, true[::-1]):  # clockwise on the image (the printed order), and reversed
            out = rescue_mod.rescue_hosts(img, PAD, quad[None], (0,))
            assert [m for m, _ in out] == [0]
            assert np.max(np.abs(out[0][1] - true)) < 1.0
        return
    pytest.fail("no frame where OpenCV misread marker 0")


def test_the_documented_hazard_a_nearby_code_of_another_dictionary_is_taken_for_the_host():
    """Why the rescue is opt-in (docs/vision.md, *Detector*): DICT_4X4_1000 id 499 differs from DICT_4X4_50's marker 0
    in 2 cells of one orientation, and far away it is taken for it (measured 13-19 of 40 frames at 20-30 m; 9 of these 20). If this
    test fails, the rescue has learnt to tell them apart and its default and docs should be revisited."""
    other = V.Pad.from_markers([(499, 0.54, 0.0, 0.0)], "DICT_4X4_1000")
    taken = sum(len(V.detect(img, PAD, rescue=True)[1]) > 0 for _, _, img in _frames(other, (20.0, 30.0), 20, seed=1))
    assert taken >= 2
    assert not any(len(V.detect(img, PAD)[1]) for _, _, img in _frames(other, (20.0, 30.0), 20, seed=1))
