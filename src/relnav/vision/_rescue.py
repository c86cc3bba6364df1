"""Reading a pad's *host* markers (markers with smaller markers nested in their white cells) from the
detector's rejected candidates, by their printed appearance (private to :mod:`.detect`).

Why: the nested markers darken the host's white cells, so OpenCV's bit reader, which thresholds each cell,
misreads the host where it is small (a few pixels per cell) and, up close, where the nested markers are large.

How: each rejected quad is warped to the host's canonical square and compared, by normalised cross-correlation,
with the host as printed (its bits and the nested markers drawn on it, area-averaged to the quad's resolution), in
the four corner orders. A host is accepted when the best order correlates at least :data:`MIN_NCC` and leads the
other three by :data:`MIN_MARGIN`: a border alone, the same in every order, cannot pass the margin. The margin sits
in a narrow gap between the true hosts' lead and that of the same layout printed in another dictionary
(docs/vision.md has the figures).

What it cannot do: tell the host from a marker of another dictionary whose code differs from the host's in 2-3
cells. DICT_4X4_1000 holds such codes for DICT_4X4_50's marker 0 (ids 499, 931, 745, 540, 856, 702; AprilTag
16h5 id 27): alone in view at 20-30 m, such a marker is often taken for the host. Testing against every other
marker of the predefined dictionaries does not separate them either: at 2.5 px per cell the true host correlates
with some other code about as well as with its own print, too thin a margin to rely on. Hence
``detect(..., rescue=False)`` by default: the caller decides whether such markers can be in view.
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np

from ._util import cv2
from .pad import Pad, _marker_bits

#: acceptance: the best corner order's correlation, and its lead over the other three orders
MIN_NCC, MIN_MARGIN = 0.7, 0.4
#: rejected quads examined per frame (largest first) and their side range in pixels: below 8 px the cells are
#: under 1.5 px; above 64 px the detector's own reader is reliable
MAX_CANDIDATES, MIN_SIDE_PX, MAX_SIDE_PX = 32, 8.0, 64.0
#: pixels per cell of the printed template (before it is area-averaged to a quad's size)
_TEMPLATE_PPC = 16

_TEMPLATES: "weakref.WeakKeyDictionary[Pad, dict[Any, np.ndarray]]" = weakref.WeakKeyDictionary()
_HOSTS: "weakref.WeakKeyDictionary[Pad, tuple[int, ...]]" = weakref.WeakKeyDictionary()


def host_markers(pad: Pad) -> tuple[int, ...]:
    """Ids of the pad's markers that have another marker inside their square (cached per pad)."""
    if pad not in _HOSTS:
        _HOSTS[pad] = _host_markers(pad)
    return _HOSTS[pad]


def _host_markers(pad: Pad) -> tuple[int, ...]:
    if not pad.is_marker_pad:
        return ()
    sq = {m: pad.marker_corners_T(m)[:, :2] for m in pad.marker_ids}
    hosts = []
    for m, c in sq.items():
        lo, hi = c.min(axis=0), c.max(axis=0)
        if any(np.all(d.min(axis=0) >= lo) and np.all(d.max(axis=0) <= hi) for k, d in sq.items() if k != m):
            hosts.append(m)
    return tuple(hosts)


def _template(pad: Pad, host: int) -> np.ndarray:
    """The host as printed, float32 in [0, 255], rows along +y_T and columns along +x_T from its corner 0."""
    per_pad = _TEMPLATES.setdefault(pad, {})
    if host in per_pad:
        return per_pad[host]
    cv = cv2()
    bits = _marker_bits(pad.dictionary, host)
    cells = bits.shape[0]
    L = cells * _TEMPLATE_PPC
    img = np.kron(bits.astype(np.float32) * 255.0, np.ones((_TEMPLATE_PPC, _TEMPLATE_PPC), np.float32))
    c = pad.marker_corners_T(host)[:, :2]
    origin, side = c[0], pad.marker_side(host)
    px = L / side
    for m in pad.marker_ids:
        if m == host:
            continue
        d = pad.marker_corners_T(m)[:, :2]
        lo, hi = c.min(axis=0), c.max(axis=0)
        if not (np.all(d.min(axis=0) >= lo) and np.all(d.max(axis=0) <= hi)):
            continue
        n = max(int(round(pad.marker_side(m) * px)), bits.shape[0])
        small = cv.resize(
            _marker_bits(pad.dictionary, m).astype(np.uint8) * 255, (n, n), interpolation=cv.INTER_NEAREST
        ).astype(np.float32)
        a0, b0 = (int(round(v)) for v in (d[0] - origin) * px)
        a1, b1 = min(a0 + n, L), min(b0 + n, L)
        img[b0:b1, a0:a1] = small[: b1 - b0, : a1 - a0]
    per_pad[host] = img
    return img


def _template_at(pad: Pad, host: int, n: int) -> np.ndarray:
    """(4, n * n): the template area-averaged to ``n x n`` pixels, turned clockwise by k quarter turns (row k),
    each with zero mean and unit norm (cached)."""
    per_pad = _TEMPLATES.setdefault(pad, {})
    key = (host, n)
    if key not in per_pad:
        t = cv2().resize(_template(pad, host), (n, n), interpolation=cv2().INTER_AREA).astype(np.float64)
        T = np.stack([np.rot90(t, -k).ravel() for k in range(4)])
        T -= T.mean(axis=1, keepdims=True)
        T /= np.linalg.norm(T, axis=1, keepdims=True)
        per_pad[key] = T
    return per_pad[key]


def rescue_hosts(image: np.ndarray, pad: Pad, rejected: Any, hosts: tuple[int, ...]) -> list[tuple[int, np.ndarray]]:
    """``[(host id, (4, 2) corners in OpenCV order, sub-pixel refined)]`` read from the ``rejected`` quads of
    OpenCV's detector (each host at most once: the best-scoring quad)."""
    cv = cv2()
    if len(rejected) == 0:
        return []
    Q = np.asarray(rejected, dtype=np.float64).reshape(-1, 4, 2)  # all at once: textured images give thousands
    sides = np.mean(np.linalg.norm(Q - np.roll(Q, 1, axis=1), axis=2), axis=1)
    area = 0.5 * np.sum(Q[..., 0] * np.roll(Q[..., 1], -1, axis=1) - np.roll(Q[..., 0], -1, axis=1) * Q[..., 1], axis=1)
    ok = np.flatnonzero((sides >= MIN_SIDE_PX) & (sides <= MAX_SIDE_PX))
    ok = ok[np.argsort(-np.abs(area[ok]), kind="stable")][:MAX_CANDIDATES]
    # counter-clockwise on the image (negative area, y down) -> reversed: the printed TL, TR, BR, BL seen from the
    # front run clockwise
    quads = [(float(sides[i]), Q[i] if area[i] > 0 else Q[i][::-1].copy()) for i in ok]
    best: dict[int, tuple[float, np.ndarray, float]] = {}
    for side, q in quads:
        n = int(np.clip(round(side), 8, 64))
        dst = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], np.float32)
        H = cv.getPerspectiveTransform(q.astype(np.float32), dst)
        w = cv.warpPerspective(image, H, (n, n), flags=cv.INTER_LINEAR, borderMode=cv.BORDER_REPLICATE)
        w = w.astype(np.float64).ravel()
        w -= w.mean()
        norm = float(np.linalg.norm(w))
        if not norm > 0:
            continue
        for host in hosts:
            # normalised cross-correlations with the print turned by k quarter turns: with the printed corner 0 at
            # q[k] the print appears with its corner 0 at the canvas corner k
            scores = _template_at(pad, host, n) @ w / norm
            k = int(np.argmax(scores))
            s = np.sort(scores)
            if s[-1] >= MIN_NCC and s[-1] - s[-2] >= MIN_MARGIN and s[-1] > best.get(host, (-1.0,))[0]:
                best[host] = (s[-1], np.roll(q, -k, axis=0), side)
    out = []
    crit = (cv.TERM_CRITERIA_COUNT | cv.TERM_CRITERIA_EPS, 50, 0.01)
    for host, (_, c, side) in best.items():
        half = int(np.clip(round(0.3 * side / 6.0), 2, 5))  # as for ArUco 3's whole-pixel corners
        c = cv.cornerSubPix(image, c.astype(np.float32).reshape(-1, 1, 2), (half, half), (-1, -1), crit)
        out.append((host, c.reshape(4, 2).astype(np.float64)))
    return out
