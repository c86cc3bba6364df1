"""Landmark layout of the landing pad, in the target frame T.

Convention (fixed by the project): origin at the pad centre, pad plane ``z_T = 0``, ``e3`` = the pad axis,
pointing INTO the pad (down, like the paper's inertial z). A camera above the pad is at ``z_T < 0``.
Printed markers read correctly from the ``-z`` side with the camera's axes aligned with the pad's: a
camera looking along ``+z_T`` with image ``u`` along ``+x_T`` and ``v`` along ``+y_T`` sees each marker
as :func:`cv2.aruco.generateImageMarker` draws it.

Marker pads (:meth:`Pad.aruco_grid`) store the four corners of every marker as landmarks with ids
``4 * marker_id + k``, ``k = 0..3`` in OpenCV corner order (top-left, top-right, bottom-right,
bottom-left of the marker image), i.e. in T: ``(-,-), (+,-), (+,+), (-,+)`` relative to the marker centre.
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
        Side of a marker's black square (m), marker pads only.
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
    _index: dict[int, int] = field(init=False, repr=False, compare=False, default_factory=dict)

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
        if self.dictionary is not None:
            _dictionary(self.dictionary)
            if self.marker_size is None or not self.marker_size > 0:
                raise InputError("a marker pad needs marker_size > 0", where="marker_size")
        object.__setattr__(self, "marker_ids", tuple(int(m) for m in self.marker_ids))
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
            raise InputError(f"{dictionary} holds {n_dict} markers, need ids {first_id}..{first_id + rows * cols - 1}",
                             where="dictionary")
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
        return cls(np.array(pts), np.array(ids, dtype=np.int64), dictionary=dictionary, marker_ids=tuple(mids),
                   marker_size=float(marker_size), plate=(-ex, -ey, ex, ey))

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
        return np.array([self._index.get(int(i), -1) for i in np.asarray(ids).ravel()], dtype=np.int64)

    def marker_corners_T(self, marker_id: int) -> np.ndarray:
        """(4, 3) corners of a marker in T, OpenCV order."""
        rows = self.lookup(np.array([corner_id(marker_id, k) for k in range(4)]))
        if np.any(rows < 0):
            raise InputError(f"marker {marker_id} is not on this pad", where="marker_id")
        return self.points_T[rows]
