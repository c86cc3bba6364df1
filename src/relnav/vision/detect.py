"""Marker detection: ArUco / AprilTag corners and ids from a grey image.

Backends
--------
* ``"opencv"``: :class:`cv2.aruco.ArucoDetector` (OpenCV >= 4.7) with any predefined dictionary,
  including the AprilTag ones (``DICT_APRILTAG_36h11``...), corners refined to sub-pixel
  (``CORNER_REFINE_SUBPIX`` by default).
* ``"apriltag"``: the AprilTag 3 library through ``pupil_apriltags`` (optional extra ``[apriltag]``),
  AprilTag dictionaries only.

All corners are returned in OpenCV's pixel convention (pixel centre at integer coordinates); the
AprilTag library's corners (centres at ``i + 0.5``) are shifted by -0.5 px.

Both return corners in OpenCV order (top-left, top-right, bottom-right, bottom-left of the marker as
printed), which is the order of :meth:`relnav.vision.Pad.aruco_grid`'s landmarks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ._util import InputError, cv2
from .pad import Pad, corner_id

__all__ = ["BACKENDS", "MarkerDetection", "detect", "detect_markers"]

BACKENDS = ("opencv", "apriltag")

_APRILTAG_FAMILY = {
    "DICT_APRILTAG_16h5": "tag16h5",
    "DICT_APRILTAG_25h9": "tag25h9",
    "DICT_APRILTAG_36h10": "tag36h10",
    "DICT_APRILTAG_36h11": "tag36h11",
}

_REFINE = {
    "none": "CORNER_REFINE_NONE",
    "subpix": "CORNER_REFINE_SUBPIX",
    "contour": "CORNER_REFINE_CONTOUR",
    "apriltag": "CORNER_REFINE_APRILTAG",
}

_DETECTORS: dict[tuple, Any] = {}

#: AprilTag 3 (and OpenCV's CORNER_REFINE_APRILTAG) put pixel centres at integer + 0.5; relnav, like
#: OpenCV's projectPoints and camera matrices, at integers. Subtracted from those corners.
_APRILTAG_PIXEL_OFFSET = 0.5


@dataclass(frozen=True, eq=False)
class MarkerDetection:
    """One detected marker: its dictionary id and its 4 corners (4, 2) in pixels, OpenCV order."""

    marker_id: int
    corners: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        """Mean of the four corners (px)."""
        return self.corners.mean(axis=0)


def _canonical_dict(name: str) -> str:
    cv = cv2()
    if not isinstance(name, str) or not hasattr(cv.aruco, name):
        raise InputError(f"unknown marker dictionary {name!r}", where="dictionary")
    # normalise the case of the AprilTag names (OpenCV has both DICT_APRILTAG_36h11 and _36H11)
    for key in _APRILTAG_FAMILY:
        if key.upper() == name.upper():
            return key
    return name


def _grey(image: Any) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        cv = cv2()
        img = cv.cvtColor(img, cv.COLOR_BGR2GRAY if img.shape[2] == 3 else cv.COLOR_BGRA2GRAY)
    if img.ndim != 2 or img.size == 0:
        raise InputError(f"image must be a (h, w) grey or (h, w, 3) BGR array, got shape {img.shape}", where="image")
    if img.dtype != np.uint8:
        if not np.issubdtype(img.dtype, np.number):
            raise InputError("image must be numeric", where="image")
        img = np.clip(np.nan_to_num(img.astype(np.float64)), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def _opencv_detector(dictionary: str, refine: str, fast: bool = False) -> Any:
    key = ("opencv", dictionary, refine, fast)
    if key not in _DETECTORS:
        cv = cv2()
        params = cv.aruco.DetectorParameters()
        params.cornerRefinementMethod = getattr(cv.aruco, _REFINE[refine])
        params.cornerRefinementWinSize = 5
        params.cornerRefinementMaxIterations = 50
        params.cornerRefinementMinAccuracy = 0.01
        # read the bits of small markers more reliably: 8 px per cell in the rectified marker (default
        # 4) and a wider ignored cell margin (default 0.13): a 15 px marker (Pad.landing at 20 m) is then
        # read in nearly every frame instead of rarely, at the same cost (docs/vision.md)
        params.perspectiveRemovePixelPerCell = 8
        params.perspectiveRemoveIgnoredMarginPerCell = 0.25
        if fast:  # ArUco 3: candidates searched on a decimated image, corners refined at full resolution
            params.useAruco3Detection = True
            params.minSideLengthCanonicalImg = 16
        d = cv.aruco.getPredefinedDictionary(getattr(cv.aruco, dictionary))
        _DETECTORS[key] = cv.aruco.ArucoDetector(d, params)
    return _DETECTORS[key]


def _apriltag_detector(family: str, fast: bool = False) -> Any:
    key = ("apriltag", family, fast)
    if key not in _DETECTORS:
        try:
            from pupil_apriltags import Detector
        except ImportError as exc:
            raise ImportError("backend 'apriltag' needs pupil-apriltags: pip install 'relnav[apriltag]'") from exc
        _DETECTORS[key] = Detector(families=family, nthreads=1, quad_decimate=2.0 if fast else 1.0, refine_edges=True)
    return _DETECTORS[key]


def detect_markers(
    image: np.ndarray, dictionary: str, *, backend: str = "opencv", refine: str = "subpix", fast: bool = False
) -> tuple[MarkerDetection, ...]:
    """All markers of ``dictionary`` in ``image`` (grey uint8, or BGR), sorted by id then position.

    ``refine`` (OpenCV backend only): ``"subpix"`` (default), ``"apriltag"``, ``"contour"`` or ``"none"``.
    ``fast``: OpenCV backend: ArUco 3 detection (candidates on a decimated image; about half the time on
    large cluttered images, misses some markers under ~25 px); apriltag backend: ``quad_decimate = 2``.
    """
    return _detect_markers(image, dictionary, backend, refine, fast)[0]


def _detect_markers(
    image: np.ndarray, dictionary: str, backend: str, refine: str, fast: bool
) -> tuple[tuple[MarkerDetection, ...], Any, np.ndarray]:
    """:func:`detect_markers`, with OpenCV's rejected candidates (``()`` for the apriltag backend) and the grey
    image."""
    if not isinstance(fast, (bool, np.bool_)):
        raise InputError("fast must be True or False", where="fast")
    if backend not in BACKENDS:
        raise InputError(f"backend must be one of {BACKENDS}, got {backend!r}", where="backend")
    if refine not in _REFINE:
        raise InputError(f"refine must be one of {tuple(_REFINE)}", where="refine")
    dictionary = _canonical_dict(dictionary)
    img = _grey(image)
    out: list[MarkerDetection] = []
    rejected: Any = ()
    if backend == "opencv":
        cv = cv2()
        try:
            corners, ids, rejected = _opencv_detector(dictionary, refine, bool(fast)).detectMarkers(img)
        except cv.error:  # pragma: no cover - OpenCV only fails on invalid images, checked above
            return (), (), img
        if ids is not None:
            # OpenCV's CORNER_REFINE_APRILTAG keeps AprilTag's pixel convention (centres at i + 0.5)
            off = _APRILTAG_PIXEL_OFFSET if refine == "apriltag" else 0.0
            crit = (cv.TERM_CRITERIA_COUNT | cv.TERM_CRITERIA_EPS, 50, 0.01)
            for c, i in zip(corners, np.asarray(ids).ravel()):
                c = np.asarray(c, dtype=np.float32).reshape(4, 2)
                if fast and refine == "subpix":  # ArUco 3 leaves whole-pixel corners: refine them here
                    side = float(np.mean(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
                    half = int(np.clip(round(0.3 * side / 6.0), 2, 5))
                    c = cv.cornerSubPix(img, c.reshape(-1, 1, 2).copy(), (half, half), (-1, -1), crit).reshape(4, 2)
                out.append(MarkerDetection(int(i), c.astype(np.float64) - off))
    else:
        family = _APRILTAG_FAMILY.get(dictionary)
        if family is None:
            raise InputError(
                f"backend 'apriltag' handles {tuple(_APRILTAG_FAMILY)}, not {dictionary}", where="dictionary"
            )
        for det in _apriltag_detector(family, bool(fast)).detect(img):
            c = np.asarray(det.corners, dtype=np.float64).reshape(4, 2)
            # AprilTag 3 lists the corners as (TR, TL, BL, BR) of the printed marker (as found on rendered
            # markers and on the reference photos) and puts pixel centres at i + 0.5; OpenCV wants
            # (TL, TR, BR, BL) with pixel centres at i.
            out.append(MarkerDetection(int(det.tag_id), c[[1, 0, 3, 2]] - _APRILTAG_PIXEL_OFFSET))
    out.sort(key=lambda m: (m.marker_id, float(m.centre[1]), float(m.centre[0])))
    return tuple(out), rejected, img


def detect(
    image: np.ndarray,
    pad: Pad | str,
    *,
    backend: str = "opencv",
    refine: str = "subpix",
    fast: bool = False,
    rescue: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Corners of the pad's markers in ``image``: ``(image_points (N, 2), ids (N,))``.

    ``ids`` are landmark ids ``4 * marker_id + k`` (corner ``k`` in OpenCV order), ready for
    :func:`relnav.vision.measure`. ``pad`` is a marker pad (only its own marker ids are kept; a marker
    seen twice is dropped, being ambiguous) or a dictionary name such as ``"DICT_APRILTAG_36h11"`` to
    get every detection of that dictionary (repeated ids are then kept). Finds nothing -> empty arrays.
    ``fast`` as in :func:`detect_markers`.

    ``rescue`` (opt-in; OpenCV backend, marker pads with nested markers such as :meth:`Pad.landing`): when no
    marker of the pad is read, OpenCV's rejected quads are matched against the pad's host markers as printed
    (with the nested markers, whose darkening of the host's white cells is what made OpenCV reject them), by
    normalised cross-correlation in the four corner orders (``relnav.vision._rescue``). It reads the far pad in
    more frames, but it cannot tell the host from a marker of another dictionary whose code differs from it in
    2-3 cells (DICT_4X4_1000 ids 499, 931...: taken for it in up to half the frames at 20-30 m), so use it
    only where no such marker is in view. The rescued corners are always refined by ``cv2.cornerSubPix``; with
    ``fast=True`` the rejected quads are too coarse and it finds nothing. It costs nothing on frames where a
    marker is read.
    """
    if not isinstance(rescue, (bool, np.bool_)):
        raise InputError("rescue must be True or False", where="rescue")
    if isinstance(pad, Pad):
        if not pad.is_marker_pad:
            raise InputError("detect needs a marker pad (Pad.aruco_grid) or a dictionary name", where="pad")
        dictionary, wanted = pad.dictionary, set(pad.marker_ids)
    elif isinstance(pad, str):
        dictionary, wanted = pad, None
    else:
        raise InputError(f"pad must be a Pad or a dictionary name, got {type(pad).__name__}", where="pad")
    dets, rejected, img = _detect_markers(image, dictionary, backend, refine, fast)
    if wanted is not None:
        seen: dict[int, int] = {}
        for d in dets:
            seen[d.marker_id] = seen.get(d.marker_id, 0) + 1
        dets = tuple(d for d in dets if d.marker_id in wanted and seen[d.marker_id] == 1)
        if not dets and rescue and backend == "opencv" and len(rejected):
            from ._rescue import host_markers, rescue_hosts

            hosts = host_markers(pad)
            if hosts:
                # the rejected quads keep the pixel convention of the corner refinement (AprilTag's: +0.5 px)
                off = _APRILTAG_PIXEL_OFFSET if refine == "apriltag" else 0.0
                quads = np.asarray(rejected, dtype=np.float64).reshape(-1, 4, 2) - off
                dets = tuple(MarkerDetection(m, c) for m, c in rescue_hosts(img, pad, quads, hosts))
    if not dets:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    pts = np.concatenate([d.corners for d in dets])
    ids = np.array([corner_id(d.marker_id, k) for d in dets for k in range(4)], dtype=np.int64)
    return pts, ids
