"""Landmark layout of the landing pad, in the target frame T.

Convention (fixed by the project): origin at the pad centre, pad plane ``z_T = 0``, ``e3`` = the pad axis,
pointing INTO the pad (down, like the paper's inertial z). A camera above the pad is at ``z_T < 0``.
Printed markers read correctly from the ``-z`` side with the camera's axes aligned with the pad's: a
camera looking along ``+z_T`` with image ``u`` along ``+x_T`` and ``v`` along ``+y_T`` sees each marker
as :func:`cv2.aruco.generateImageMarker` draws it.

Marker pads (:meth:`Pad.aruco_grid`, :meth:`Pad.from_markers`, :meth:`Pad.landing`) store the four
corners of every marker as landmarks with ids ``4 * marker_id + k``, ``k = 0..3`` in OpenCV corner order
(top-left, top-right, bottom-right, bottom-left of the marker image), i.e. in T: ``(-,-), (+,-), (+,+),
(-,+)`` relative to the marker centre. Markers are axis-aligned squares; each has its own size.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._util import InputError, cv2

__all__ = ["Pad", "corner_id", "dictionary_bits"]


def corner_id(marker_id: int, k: int) -> int:
    """Landmark id of corner ``k`` (0..3, OpenCV order) of marker ``marker_id``: ``4 * marker_id + k``."""
    return 4 * int(marker_id) + int(k)


def _dictionary(name: str) -> Any:
    cv = cv2()
    if not isinstance(name, str) or not name.startswith("DICT_") or not hasattr(cv.aruco, name):
        raise InputError(f"unknown marker dictionary {name!r} (use a cv2.aruco DICT_* name)", where="dictionary")
    return cv.aruco.getPredefinedDictionary(getattr(cv.aruco, name))


def dictionary_bits(name: str) -> tuple[int, int]:
    """``(marker_size_bits, number_of_markers)`` of a cv2.aruco predefined dictionary, e.g. ``(6, 587)``
    for ``DICT_APRILTAG_36h11``."""
    d = _dictionary(name)
    return int(d.markerSize), int(d.bytesList.shape[0])


def _marker_bits(dictionary: str, marker_id: int) -> np.ndarray:
    """(cells, cells) bool, True = white, of a marker with its one-cell black border."""
    d = _dictionary(dictionary)
    cells = int(d.markerSize) + 2
    return cv2().aruco.generateImageMarker(d, int(marker_id), cells, borderBits=1) > 127


def _nested_in_white_cell(
    dictionary: str, big: tuple[int, float, float, float], small: tuple[int, float, float, float]
) -> bool:
    """True when ``small`` (with a quiet zone of a quarter of its side) lies inside white cells of ``big``."""
    mb, sb, xb, yb = big
    _, ss, xs, ys = small
    white = _marker_bits(dictionary, mb)
    cells = white.shape[0]
    cell = sb / cells
    h = ss / 2.0 + ss / 4.0
    # cells touched by the grown footprint, in marker coordinates (row along +y, column along +x)
    c0, c1 = (xs - h - (xb - sb / 2)) / cell, (xs + h - (xb - sb / 2)) / cell
    r0, r1 = (ys - h - (yb - sb / 2)) / cell, (ys + h - (yb - sb / 2)) / cell
    if c0 < 0 or r0 < 0 or c1 > cells or r1 > cells:
        return False
    eps = 1e-9
    rows = range(int(np.floor(r0 + eps)), int(np.ceil(r1 - eps)))
    cols = range(int(np.floor(c0 + eps)), int(np.ceil(c1 - eps)))
    return all(white[r, c] for r in rows for c in cols)


@dataclass(frozen=True, eq=False)
class Pad:
    """Coplanar landmarks of the pad in the target frame.

    Parameters
    ----------
    points_T:
        (N, 3) landmark positions in T with ``z = 0`` (or (N, 2) ``x, y``), metres.
    ids:
        (N,) distinct integer landmark ids; default ``0..N-1``.
    dictionary:
        cv2.aruco dictionary name of the printed markers (marker pads only), e.g. ``"DICT_4X4_50"``.
    marker_ids:
        Marker ids printed on the pad (marker pads only); landmark ``4 * m + k`` is corner ``k`` of marker ``m``.
    marker_size:
        Side of a marker's black square (m) when all markers have the same size (None for a pad of
        several sizes; then see :attr:`marker_sizes`).
    marker_sizes:
        Side of each marker of :attr:`marker_ids` (m); default ``marker_size`` for every marker.
    plate:
        ``(x_min, y_min, x_max, y_max)`` of the white plate in T (m), used by the renderer; default
        the landmarks' bounding box grown by 10 %.
    """

    points_T: np.ndarray
    ids: np.ndarray | None = None
    dictionary: str | None = None
    marker_ids: tuple[int, ...] = ()
    marker_size: float | None = None
    plate: tuple[float, float, float, float] | None = None
    marker_sizes: tuple[float, ...] = ()
    _index: dict[int, int] = field(init=False, repr=False, compare=False, default_factory=dict)
    #: ids sorted, and the row of each: :meth:`lookup` by binary search (per frame, without a Python loop)
    _sorted: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False, compare=False, default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        try:
            P = np.array(self.points_T, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError("points_T must be a numeric (N, 3) or (N, 2) array", where="points_T") from exc
        if P.ndim != 2 or P.shape[1] not in (2, 3) or P.shape[0] < 1:
            raise InputError(f"points_T must have shape (N, 3) or (N, 2), got {P.shape}", where="points_T")
        if not np.all(np.isfinite(P)):
            raise InputError("points_T must be finite", where="points_T")
        if P.shape[1] == 2:
            P = np.column_stack([P, np.zeros(len(P))])
        scale = max(1.0, float(np.max(np.abs(P[:, :2]))))
        if np.max(np.abs(P[:, 2])) > 1e-9 * scale:
            raise InputError("pad landmarks must lie in the pad plane z_T = 0", where="points_T")
        P[:, 2] = 0.0
        P.setflags(write=False)
        object.__setattr__(self, "points_T", P)
        if self.ids is None:
            ids = np.arange(len(P), dtype=np.int64)
        else:
            raw = np.asarray(self.ids)
            if raw.shape != (len(P),) or not (np.issubdtype(raw.dtype, np.integer)):
                raise InputError(f"ids must be {len(P)} integers", where="ids")
            ids = raw.astype(np.int64)
            if len(np.unique(ids)) != len(ids):
                raise InputError("pad landmark ids must be distinct", where="ids")
        ids.setflags(write=False)
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "marker_ids", tuple(int(m) for m in self.marker_ids))
        if self.dictionary is not None:
            _dictionary(self.dictionary)
            sizes = tuple(float(v) for v in self.marker_sizes)
            if not sizes:
                if self.marker_size is None or not self.marker_size > 0:
                    raise InputError("a marker pad needs marker_size > 0 (or marker_sizes)", where="marker_size")
                sizes = (float(self.marker_size),) * len(self.marker_ids)
            if len(sizes) != len(self.marker_ids) or not all(np.isfinite(v) and v > 0 for v in sizes):
                raise InputError("marker_sizes must give one size > 0 per marker id", where="marker_sizes")
            object.__setattr__(self, "marker_sizes", sizes)
            uniform = len(set(sizes)) == 1
            object.__setattr__(self, "marker_size", sizes[0] if uniform and sizes else None)
        if self.plate is None:
            lo, hi = P[:, :2].min(axis=0), P[:, :2].max(axis=0)
            grow = 0.05 * max(float(np.max(hi - lo)), 1e-3)
            object.__setattr__(self, "plate", (lo[0] - grow, lo[1] - grow, hi[0] + grow, hi[1] + grow))
        else:
            pl = tuple(float(v) for v in self.plate)
            if len(pl) != 4 or not (pl[0] < pl[2] and pl[1] < pl[3]):
                raise InputError("plate must be (x_min, y_min, x_max, y_max)", where="plate")
            object.__setattr__(self, "plate", pl)
        object.__setattr__(self, "_index", {int(i): n for n, i in enumerate(ids)})
        order = np.argsort(ids, kind="stable")
        object.__setattr__(self, "_sorted", (ids[order], order.astype(np.int64)))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def aruco_grid(
        cls,
        rows: int,
        cols: int,
        marker_size: float,
        gap: float,
        dictionary: str = "DICT_4X4_50",
        *,
        first_id: int = 0,
        margin: float | None = None,
    ) -> "Pad":
        """A ``rows x cols`` grid of square markers centred on the pad origin.

        Marker ``first_id + r * cols + c`` is in row ``r`` (along ``+y_T``) and column ``c`` (along
        ``+x_T``); markers are ``marker_size`` wide (black square, m) with ``gap`` (m) between them. The
        white plate extends ``margin`` (default ``max(gap, marker_size / 4)``) beyond the outer markers.
        Landmarks are the 4 corners of each marker, ids ``4 * marker_id + k`` (see :func:`corner_id`).
        """
        if int(rows) != rows or int(cols) != cols or rows < 1 or cols < 1:
            raise InputError("rows and cols must be positive integers", where="rows/cols")
        if not (marker_size > 0 and gap >= 0):
            raise InputError("marker_size must be > 0 and gap >= 0", where="marker_size/gap")
        rows, cols = int(rows), int(cols)
        _, n_dict = dictionary_bits(dictionary)
        if first_id < 0 or first_id + rows * cols > n_dict:
            raise InputError(
                f"{dictionary} holds {n_dict} markers, need ids {first_id}..{first_id + rows * cols - 1}",
                where="dictionary",
            )
        pitch = marker_size + gap
        h = marker_size / 2.0
        offs = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
        pts, ids, mids = [], [], []
        for r in range(rows):
            for c in range(cols):
                m = first_id + r * cols + c
                centre = np.array([(c - (cols - 1) / 2.0) * pitch, (r - (rows - 1) / 2.0) * pitch])
                for k in range(4):
                    pts.append(centre + offs[k])
                    ids.append(corner_id(m, k))
                mids.append(m)
        margin = max(gap, marker_size / 4.0) if margin is None else float(margin)
        ex = (cols * pitch - gap) / 2.0 + margin
        ey = (rows * pitch - gap) / 2.0 + margin
        return cls(
            np.array(pts),
            np.array(ids, dtype=np.int64),
            dictionary=dictionary,
            marker_ids=tuple(mids),
            marker_size=float(marker_size),
            plate=(-ex, -ey, ex, ey),
        )

    @classmethod
    def from_markers(
        cls,
        markers: "list[tuple[int, float, float, float]]",
        dictionary: str = "DICT_4X4_50",
        *,
        margin: float | None = None,
    ) -> "Pad":
        """A pad of square markers of any size: ``markers`` lists ``(marker_id, size, x, y)``, a marker of
        side ``size`` (m, its black square) centred at ``(x, y)`` in T, axis-aligned (its top-left corner,
        OpenCV corner 0, at ``(x - size/2, y - size/2)``).

        Markers must not overlap (each keeps a white quiet zone of ``size/12`` or more: about half a
        cell of a 4x4 marker), except that a small marker may sit *inside a white cell* of a larger one
        (the cells it and a quiet zone of a quarter of its side touch must all be white in the larger
        marker's bit pattern; the detector still reads the larger marker from far, the smaller one up
        close). The white plate extends ``margin`` (default a quarter of the largest marker) beyond
        the markers. The pad centre is the origin of T, wherever the markers are.
        """
        try:
            if any(isinstance(v, (bool, np.bool_)) for row in markers for v in row):
                raise TypeError("a boolean is not a number")
            rows = [(int(m), float(sz), float(x), float(y)) for m, sz, x, y in markers]
            raw_ids = [m for m, *_ in markers]
        except (TypeError, ValueError) as exc:
            raise InputError("markers must be a list of (marker_id, size, x, y) numbers", where="markers") from exc
        if not rows:
            raise InputError("markers is empty", where="markers")
        if any(int(m) != m for m in raw_ids):
            raise InputError("marker ids must be integers", where="markers")
        _, n_dict = dictionary_bits(dictionary)
        ids_seen: set[int] = set()
        for m, sz, x, y in rows:
            if not (0 <= m < n_dict):
                raise InputError(f"marker id {m} is not in {dictionary} (0..{n_dict - 1})", where="markers")
            if m in ids_seen:
                raise InputError(f"marker id {m} appears twice", where="markers")
            ids_seen.add(m)
            if not (np.isfinite(sz) and sz > 0 and np.isfinite(x) and np.isfinite(y)):
                raise InputError(f"marker {m}: size must be > 0 and x, y finite", where="markers")
        for i, (m1, s1, x1, y1) in enumerate(rows):
            for m2, s2, x2, y2 in rows[i + 1 :]:
                q = max(s1, s2) / 12.0
                if abs(x1 - x2) < (s1 + s2) / 2 + q and abs(y1 - y2) < (s1 + s2) / 2 + q:
                    big, small = (
                        ((m1, s1, x1, y1), (m2, s2, x2, y2)) if s1 >= s2 else ((m2, s2, x2, y2), (m1, s1, x1, y1))
                    )
                    if not _nested_in_white_cell(dictionary, big, small):
                        raise InputError(
                            f"markers {m1} and {m2} overlap (a marker may only lie inside a white "
                            "cell of a larger one, with a quiet zone of a quarter of its side)",
                            where="markers",
                        )
        offs = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) / 2.0
        pts = [np.array([x, y]) + sz * offs[k] for _, sz, x, y in rows for k in range(4)]
        ids = [corner_id(m, k) for m, *_ in rows for k in range(4)]
        P = np.array(pts)
        mg = max(sz for _, sz, _, _ in rows) / 4.0 if margin is None else float(margin)
        if not (np.isfinite(mg) and mg >= 0):
            raise InputError("margin must be >= 0", where="margin")
        lo, hi = P.min(axis=0) - mg, P.max(axis=0) + mg
        return cls(
            P,
            np.array(ids, dtype=np.int64),
            dictionary=dictionary,
            marker_ids=tuple(m for m, *_ in rows),
            marker_sizes=tuple(sz for _, sz, _, _ in rows),
            plate=(lo[0], lo[1], hi[0], hi[1]),
        )

    @classmethod
    def landing(cls, size: float = 1.0, dictionary: str = "DICT_4X4_50") -> "Pad":
        """The built-in landing layout on a square plate of side ``size`` (m), centred on the origin of T.

        * marker 0, side ``0.54 size``, at the centre: detected from far (about 15 px at 20 m for
          ``size = 1`` with f = 550 px);
        * small markers of side ``0.045 size`` (half a cell of marker 0) *inside* the white cells of
          marker 0 (ids 1, 2, ...; 8 of them with DICT_4X4_50): they stay in view down to 0.3 m above the
          centre, where marker 0 outgrows the image (they also hide marker 0 from the detector at
          1-2.5 m, where they are plenty);
        * a ring of 12 markers of side ``0.1 size`` (the next ids) on the border of a 4x4 grid of pitch
          ``0.26 size`` (``|x|`` or ``|y|`` = ``0.39 size``): a wide baseline for the normal at 1.5-4 m.

        ``DICT_4X4_50`` (the fewest bits, hence the largest cells) by default; the nested markers sit in
        the white cells of the dictionary's marker 0.
        """
        if isinstance(size, bool) or not (
            isinstance(size, (int, float, np.floating, np.integer)) and np.isfinite(size) and size > 0
        ):
            raise InputError("size must be a finite number > 0 (m)", where="size")
        s = float(size)
        big = 0.54 * s
        white = _marker_bits(dictionary, 0)
        cells = white.shape[0]
        cell = big / cells
        markers: list[tuple[int, float, float, float]] = [(0, big, 0.0, 0.0)]
        for r in range(1, cells - 1):
            for c in range(1, cells - 1):
                if white[r, c]:
                    markers.append((len(markers), 0.5 * cell, (c + 0.5) * cell - big / 2, (r + 0.5) * cell - big / 2))
        grid = (-0.39, -0.13, 0.13, 0.39)
        for y in grid:
            for x in grid:
                if max(abs(x), abs(y)) > 0.3:
                    markers.append((len(markers), 0.1 * s, x * s, y * s))
        pad = cls.from_markers(markers, dictionary, margin=0.06 * s)
        object.__setattr__(pad, "plate", (-0.5 * s, -0.5 * s, 0.5 * s, 0.5 * s))
        return pad

    # ------------------------------------------------------------------ queries
    def __len__(self) -> int:
        return len(self.points_T)

    @property
    def is_marker_pad(self) -> bool:
        """True when the pad carries printed markers (a dictionary and marker ids)."""
        return self.dictionary is not None and len(self.marker_ids) > 0

    @property
    def radius(self) -> float:
        """Largest distance of a landmark from the pad centre (m)."""
        return float(np.max(np.linalg.norm(self.points_T, axis=1)))

    def lookup(self, ids: np.ndarray) -> np.ndarray:
        """Row index in :attr:`points_T` of each id (-1 for an id not on the pad)."""
        q = np.asarray(ids).ravel()
        if q.size == 0:
            return np.zeros(0, dtype=np.int64)
        if not np.issubdtype(q.dtype, np.integer):
            return np.array([self._index.get(int(i), -1) for i in q], dtype=np.int64)
        keys, rows = self._sorted
        k = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
        return np.where(keys[k] == q, rows[k], -1)

    def marker_side(self, marker_id: int) -> float:
        """Side (m) of marker ``marker_id``."""
        try:
            return self.marker_sizes[self.marker_ids.index(int(marker_id))]
        except ValueError as exc:
            raise InputError(f"marker {marker_id} is not on this pad", where="marker_id") from exc

    def marker_corners_T(self, marker_id: int) -> np.ndarray:
        """(4, 3) corners of a marker in T, OpenCV order."""
        rows = self.lookup(np.array([corner_id(marker_id, k) for k in range(4)]))
        if np.any(rows < 0):
            raise InputError(f"marker {marker_id} is not on this pad", where="marker_id")
        return self.points_T[rows]
