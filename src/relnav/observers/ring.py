"""The streaming observers' buffers in preallocated arrays, and the compiled calls that advance them.

:class:`.streaming.StreamingObserver` keeps, between calls, the two IMU streams and one snapshot per fused time
point (the state before and after the vision fused there), so that a late sample can be fused exactly by a
replay.  Here those buffers are arrays the compiled code owns the layout of, and the per-sample bookkeeping
that used to be Python -- merging the two streams' and the vision's new times in order, the first-order hold
of each stream, the propagate-then-correct step, the snapshot, the pruning of what ``max_delay`` no longer
needs -- is compiled (issue 27, item 8): an IMU sample on the common path is one call, :func:`push_advance`; a
late vision sample is one call, :func:`replay`; :func:`advance` and :func:`prune` serve the general path.
Python keeps the validation, the vision samples (a dict), the rare paths (start, recovery after a gap, a lost
target link) on the same arrays, and the finalisation callbacks.

Layout (one observer):

* snapshots ``[lo, hi)`` of a ring of capacity ``C``: ``RT`` (C,) times, ``RI`` (C, 4, 3) the IMU at each time
  (``omega_B, a_B, omega_T, a_T``), ``RN`` (C, 4) fused (bearing, normal) counts before and after the vision
  there, ``RPRE``/``RPOST`` (C,) state records (:data:`.layout.STATE_DTYPE`) before and after that vision;
* each IMU stream ``[lo, hi)`` of an (M, 7) array: time, ``omega``, ``a``;
* ``IX`` (int64): the six ``lo``/``hi`` indices and the counters below (``IX_*``).

The buffers never move under the compiled call: when a call needs room it returns :data:`NEED_ROOM` without
changing anything, and Python compacts or grows the arrays (:meth:`SnapshotRing.make_room`) and calls again, so
indices Python holds stay valid within one public call.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .._jit import njit
from .kernel import _finite, copy_record, fuse_vision, propagate
from .layout import N_EXT, STATE_DTYPE, X_RANGE

Array = np.ndarray

#: slots of the index array
IX_RLO, IX_RHI, IX_ULO, IX_UHI, IX_TLO, IX_THI = 0, 1, 2, 3, 4, 5
IX_TRIMMED = 6  #: snapshots finalised early because the buffer was full (status.n_trimmed)
IX_NEW = 7  #: out: index of the first snapshot the last advance added
IX_FINAL = 8  #: out: the snapshot ``lo`` before the last pruning (``[IX_FINAL, lo)`` left the buffer)
IX_FAIL = 9  #: out: the slot of the time whose step was not finite (its time is ``RT[IX_FAIL]``)
IX_STEPS = 10  #: steps taken (propagate + fuse), all calls: the cost of a call is its difference
N_IX = 11

#: columns of a pending vision row: time, has bearing, bearing, has normal, normal, extras, dropped (out)
V_T, V_HAS_B, V_Y, V_HAS_N, V_ETA, V_EXT = 0, 1, 2, 5, 6, 9
V_DROPPED = V_EXT + N_EXT
V_WIDTH = V_DROPPED + 1
# (StreamingObserver._vision_rows builds its rows in this order: change both together)

#: return codes of :func:`advance` (success: ``OK`` or more, the number of snapshots the pruning let go)
OK, NEED_ROOM, NOT_FINITE = 0, -2, -1

#: capacities the buffers start with (they grow by doubling when a call needs more)
RING0 = 256
STREAM0 = 256


# ------------------------------------------------------------------------------------------ compiled


@njit(cache=True, error_model="numpy")
def _first_after(S, lo, hi, t):
    """Index of the first sample of ``S[lo:hi]`` later than ``t`` (``hi`` if none): searched from the end, where
    the new samples are."""
    i = hi
    while i > lo and S[i - 1, 0] > t:
        i -= 1
        if hi - i > 8:  # far back (a replay): bisect the rest
            a, b = lo, i
            while a < b:
                m = (a + b) // 2
                if S[m, 0] > t:
                    b = m
                else:
                    a = m + 1
            return a
    return i


@njit(cache=True, error_model="numpy")
def _bisect_right(RT, lo, hi, t):
    """``bisect.bisect_right(RT, t, lo, hi)`` on the sorted times ``RT``."""
    a, b = lo, hi
    while a < b:
        m = (a + b) // 2
        if t < RT[m]:
            b = m
        else:
            a = m + 1
    return a


@njit(cache=True, error_model="numpy")
def _hold(S, lo, hi, t, out, row):
    """First-order hold of the stream at ``t`` into ``out[row:row+2]`` (omega, a): exact at a sample, held beyond
    the last one and before the first (the twin of :meth:`ImuBuffer.at`, to the bit)."""
    last = hi - 1
    if t >= S[last, 0]:
        for j in range(3):
            out[row, j] = S[last, 1 + j]
            out[row + 1, j] = S[last, 4 + j]
        return
    a, b = lo, hi  # bisect_left
    while a < b:
        m = (a + b) // 2
        if S[m, 0] < t:
            a = m + 1
        else:
            b = m
    i = a
    if S[i, 0] == t or i == lo:
        for j in range(3):
            out[row, j] = S[i, 1 + j]
            out[row + 1, j] = S[i, 4 + j]
        return
    t0, t1 = S[i - 1, 0], S[i, 0]
    u = (t - t0) / (t1 - t0)
    for j in range(3):
        p, q = S[i - 1, 1 + j], S[i, 1 + j]
        out[row, j] = p + u * (q - p)
        p, q = S[i - 1, 4 + j], S[i, 4 + j]
        out[row + 1, j] = p + u * (q - p)


@njit(cache=True, error_model="numpy")
def _drop_before(S, IX, ilo, ihi, t):
    """Keep the stream's samples from the last one at or before ``t`` on (the one before, for the hold)."""
    lo, hi = IX[ilo], IX[ihi]
    i = lo
    while i + 1 < hi and S[i + 1, 0] <= t:
        i += 1
    IX[ilo] = i


@njit(cache=True, error_model="numpy")
def prune(RT, US, TS, IX, max_delay, max_snapshots):
    """Drop the snapshots older than the last one at or before ``newest - max_delay`` (and the oldest beyond
    ``max_snapshots``, counted), and the IMU samples before the oldest snapshot kept.  ``[IX_FINAL, lo)`` are the
    snapshots that left (the caller finalises them), and their number is returned."""
    lo, hi = IX[IX_RLO], IX[IX_RHI]
    IX[IX_FINAL] = lo
    if hi == lo:
        return 0
    cut = RT[hi - 1] - max_delay
    i = 0
    if RT[lo] < cut:
        i = _bisect_right(RT, lo, hi, cut) - 1 - lo
    excess = hi - lo - max_snapshots
    if excess > i:
        IX[IX_TRIMMED] += excess - i
        i = excess
    lo += i
    IX[IX_RLO] = lo
    t_base = RT[lo]
    if IX[IX_UHI] > IX[IX_ULO]:
        _drop_before(US, IX, IX_ULO, IX_UHI, t_base)
    if IX[IX_THI] > IX[IX_TLO]:
        _drop_before(TS, IX, IX_TLO, IX_THI, t_base)
    return i


@njit(cache=True, error_model="numpy")
def advance(RT, RI, RN, RPRE, RPOST, US, TS, IX, VP, horizon, held, max_delay, max_snapshots, P, P_held, W):
    """Fuse every new time point up to ``horizon``, then prune.

    The new times are the union, in order, of both streams' samples and the pending vision times (``VP``, rows
    sorted by time, all in ``(newest snapshot, horizon]``) after the newest snapshot, plus ``horizon`` itself
    when the target IMU is ``held`` (link lost).  At each: the IMU of both streams by first-order hold, the
    step ``propagate`` then ``fuse_vision`` from the previous snapshot's post state (with ``P_held``, the
    inflated process noise, beyond the last target sample), a snapshot.  A vision sample whose step is not
    finite is dropped (``VP[j, V_DROPPED] = 1``) if the step without it is finite.

    Returns the number of snapshots the pruning let go (``>= OK``); :data:`NEED_ROOM` (nothing changed) when the ring may not hold the new snapshots;
    :data:`NOT_FINITE` when a step is not finite even without vision (nothing added: ``IX_FAIL`` names its slot).
    """
    rhi = IX[IX_RHI]
    ulo, uhi, tlo, thi = IX[IX_ULO], IX[IX_UHI], IX[IX_TLO], IX[IX_THI]
    t_last = RT[rhi - 1]
    iu = _first_after(US, ulo, uhi, t_last)
    it = _first_after(TS, tlo, thi, t_last)
    nv = VP.shape[0]
    if rhi + (uhi - iu) + (thi - it) + nv + 1 > RT.shape[0]:
        return NEED_ROOM
    t_tgt_last = TS[thi - 1, 0]
    w = W[0]
    k = rhi
    iv = 0
    while True:
        t = math.inf
        if iu < uhi and US[iu, 0] <= horizon:
            t = US[iu, 0]
        if it < thi and TS[it, 0] <= horizon and TS[it, 0] < t:
            t = TS[it, 0]
        if iv < nv and VP[iv, V_T] < t:
            t = VP[iv, V_T]
        if t == math.inf:
            if held and horizon > RT[k - 1]:
                t = horizon
            else:
                break
        if iu < uhi and US[iu, 0] == t:
            iu += 1
        if it < thi and TS[it, 0] == t:
            it += 1
        j = -1
        if iv < nv and VP[iv, V_T] == t:
            j = iv
            iv += 1
        RT[k] = t
        imu = RI[k]
        _hold(US, ulo, uhi, t, imu, 0)
        _hold(TS, tlo, thi, t, imu, 2)
        p = P[0] if t <= t_tgt_last else P_held[0]
        IX[IX_STEPS] += 1
        copy_record(RPRE, k, RPOST, k - 1)
        propagate(RPRE[k], p, t, RI[k - 1], imu, w)
        copy_record(RPOST, k, RPRE, k)
        has_b = has_n = False
        if j >= 0:
            has_b = VP[j, V_HAS_B] != 0.0
            has_n = VP[j, V_HAS_N] != 0.0
            ext = VP[j, V_EXT:V_DROPPED]
            if has_b or has_n or ext[X_RANGE] == ext[X_RANGE]:
                fuse_vision(RPOST[k], p, has_b, VP[j, V_Y : V_Y + 3], has_n, VP[j, V_ETA : V_ETA + 3], w, ext)
        ok = _finite(RPOST[k], p._n)
        if not ok and j >= 0:  # the vision sample may be the cause: without it?
            copy_record(RPOST, k, RPRE, k)
            ok = _finite(RPOST[k], p._n)
            if ok:
                VP[j, V_DROPPED] = 1.0
                has_b = has_n = False
        if not ok:
            IX[IX_FAIL] = k
            return NOT_FINITE
        RN[k, 0] = RN[k - 1, 2]
        RN[k, 1] = RN[k - 1, 3]
        RN[k, 2] = RN[k, 0] + (1 if has_b else 0)
        RN[k, 3] = RN[k, 1] + (1 if has_n else 0)
        k += 1
    IX[IX_NEW] = rhi
    IX[IX_RHI] = k
    return prune(RT, US, TS, IX, max_delay, max_snapshots)


@njit(cache=True, error_model="numpy")
def _copy_slots(RT, RI, RN, RPRE, RPOST, src, dst, n):
    for j in range(n):
        RT[dst + j] = RT[src + j]
        RN[dst + j] = RN[src + j]
        copy_record(RPRE, dst + j, RPRE, src + j)
        copy_record(RPOST, dst + j, RPOST, src + j)
        for r in range(4):
            for c in range(3):
                RI[dst + j, r, c] = RI[src + j, r, c]


@njit(cache=True, error_model="numpy")
def replay(RT, RI, RN, RPRE, RPOST, US, TS, IX, VP, horizon, held, max_delay, max_snapshots, P, P_held, W):
    """A late vision sample ``VP[0]`` (the later rows: the held vision samples after it, up to ``horizon``): fuse
    again from the last snapshot ``i`` at or before its time.

    When the sample is at snapshot ``i``'s own time, the vision there is fused again from the state before it.
    The snapshots replaced are first copied to the end of the ring and put back if a step is not finite, so that
    a refused call leaves the buffers as they were.  Returns as :func:`advance` (``NOT_FINITE`` also when the
    re-fused vision at ``RT[i]`` is not finite; ``IX_FAIL`` names the slot)."""
    rhi = IX[IX_RHI]
    t = VP[0, V_T]
    i = _bisect_right(RT, IX[IX_RLO], rhi, t) - 1
    refuse = RT[i] == t
    cap = RT.shape[0]
    n_old = rhi - i  # slots i .. rhi-1 are replaced (slot i's post only, with refuse)
    iu = _first_after(US, IX[IX_ULO], IX[IX_UHI], RT[i])
    it = _first_after(TS, IX[IX_TLO], IX[IX_THI], RT[i])
    # room for the new snapshots below the scratch copies, and the copies beyond the live slots (a held target
    # leaves snapshots that are no stream sample: the replaced ones may outnumber the new ones)
    if max(rhi, i + 1 + (IX[IX_UHI] - iu) + (IX[IX_THI] - it) + VP.shape[0] + 1) > cap - n_old:
        return NEED_ROOM
    scratch = cap - n_old
    _copy_slots(RT, RI, RN, RPRE, RPOST, i, scratch, n_old)
    rows = VP
    if refuse:
        p, w = P[0], W[0]
        has_b = VP[0, V_HAS_B] != 0.0
        has_n = VP[0, V_HAS_N] != 0.0
        copy_record(RPOST, i, RPRE, i)
        ext = VP[0, V_EXT:V_DROPPED]
        if has_b or has_n or ext[X_RANGE] == ext[X_RANGE]:
            fuse_vision(RPOST[i], p, has_b, VP[0, V_Y : V_Y + 3], has_n, VP[0, V_ETA : V_ETA + 3], w, ext)
        if not _finite(RPOST[i], p._n):
            _copy_slots(RT, RI, RN, RPRE, RPOST, scratch, i, n_old)
            IX[IX_FAIL] = i
            return NOT_FINITE
        RN[i, 2] = RN[i, 0] + (1 if has_b else 0)
        RN[i, 3] = RN[i, 1] + (1 if has_n else 0)
        rows = VP[1:]
    IX[IX_RHI] = i + 1
    code = advance(RT, RI, RN, RPRE, RPOST, US, TS, IX, rows, horizon, held, max_delay, max_snapshots, P, P_held, W)
    if code < OK:
        _copy_slots(RT, RI, RN, RPRE, RPOST, scratch, i, n_old)
        IX[IX_RHI] = rhi
    return code


@njit(cache=True, error_model="numpy")
def push_advance(
    RT, RI, RN, RPRE, RPOST, US, TS, IX, VP, which, t, x0, x1, x2, x3, x4, x5, y0, y1, y2, y3, y4, y5,
    horizon, max_delay, max_snapshots, P, W,
):  # fmt: skip
    """The common streaming step in one call: append the sample ``t`` to the UAV stream (``which`` 1: ``x``),
    the target's (2: ``x``) or both (3: ``x`` UAV, ``y`` target), then :func:`advance` to ``horizon`` (the target
    IMU not held), or only :func:`prune` when ``horizon`` is not past the newest snapshot.  On
    :data:`NEED_ROOM` or :data:`NOT_FINITE` the samples are not kept: nothing changed (but ``VP``'s dropped
    marks, to be honoured)."""
    uhi, thi = IX[IX_UHI], IX[IX_THI]
    if ((which & 1) and uhi == US.shape[0]) or ((which & 2) and thi == TS.shape[0]):
        return NEED_ROOM
    if which & 1:
        push_imu(US, IX, IX_UHI, t, x0, x1, x2, x3, x4, x5)
        if which & 2:
            push_imu(TS, IX, IX_THI, t, y0, y1, y2, y3, y4, y5)
    else:
        push_imu(TS, IX, IX_THI, t, x0, x1, x2, x3, x4, x5)
    if horizon <= RT[IX[IX_RHI] - 1]:
        IX[IX_NEW] = IX[IX_RHI]
        return prune(RT, US, TS, IX, max_delay, max_snapshots)
    # (the horizon is not past the target's newest sample: the inflated noise of a held target is never used)
    code = advance(RT, RI, RN, RPRE, RPOST, US, TS, IX, VP, horizon, False, max_delay, max_snapshots, P, P, W)
    if code < OK:
        IX[IX_UHI], IX[IX_THI] = uhi, thi
    return code


@njit(cache=True, error_model="numpy")
def push_imu(S, IX, ihi, t, w0, w1, w2, a0, a1, a2):
    """Append one sample to a stream (the caller made room: ``IX[ihi] < len(S)``)."""
    h = IX[ihi]
    S[h, 0] = t
    S[h, 1] = w0
    S[h, 2] = w1
    S[h, 3] = w2
    S[h, 4] = a0
    S[h, 5] = a1
    S[h, 6] = a2
    IX[ihi] = h + 1


# ------------------------------------------------------------------------------------------ Python views


def _grown(a: Array, n_keep: int, lo: int, cap: int) -> Array:
    out = np.empty((cap,) + a.shape[1:], a.dtype)
    out[:n_keep] = a[lo : lo + n_keep]
    return out


class ImuBuffer:
    """One IMU stream, samples ``S[lo:hi]`` (time, omega, a), with the list-like reads the slow paths use."""

    __slots__ = ("S", "ix", "ilo", "ihi", "on_grow")

    def __init__(self, ix: Array, ilo: int, ihi: int, cap: int = STREAM0) -> None:
        self.S = np.empty((cap, 7))
        self.ix, self.ilo, self.ihi = ix, ilo, ihi
        self.on_grow: Any = None  #: called when ``S`` is replaced by a larger array (who holds it must take it again)

    def __len__(self) -> int:
        return int(self.ix[self.ihi] - self.ix[self.ilo])

    def __bool__(self) -> bool:
        return bool(self.ix[self.ihi] > self.ix[self.ilo])

    @property
    def last_t(self) -> float:
        return float(self.S[self.ix[self.ihi] - 1, 0])

    @property
    def first_t(self) -> float:
        return float(self.S[self.ix[self.ilo], 0])

    def times(self) -> Array:
        """The buffered sample times (a view: valid until the next append)."""
        return self.S[self.ix[self.ilo] : self.ix[self.ihi], 0]

    def room(self) -> None:
        """At least one free slot at the end: compact (samples to the front) or double the capacity."""
        lo, hi = int(self.ix[self.ilo]), int(self.ix[self.ihi])
        if hi < len(self.S):
            return
        n = hi - lo
        cap = len(self.S) if n < len(self.S) // 2 else 2 * len(self.S)
        if cap == len(self.S):
            self.S[:n] = self.S[lo:hi]
        else:
            self.S = _grown(self.S, n, lo, cap)
            if self.on_grow is not None:
                self.on_grow()
        self.ix[self.ilo], self.ix[self.ihi] = 0, n

    def append(self, t: float, x: tuple[float, ...]) -> None:
        self.room()
        push_imu(self.S, self.ix, self.ihi, t, *x)

    def pop(self) -> None:
        self.ix[self.ihi] -= 1

    def clear(self) -> None:
        self.ix[self.ilo] = self.ix[self.ihi] = 0

    def at(self, t: float) -> tuple[float, ...]:
        """First-order hold; exact at sample times; held beyond the last sample (extrapolation)."""
        lo, hi = int(self.ix[self.ilo]), int(self.ix[self.ihi])
        S = self.S
        if t >= S[hi - 1, 0]:
            return tuple(S[hi - 1, 1:].tolist())
        i = lo + int(np.searchsorted(S[lo:hi, 0], t, side="left"))
        if S[i, 0] == t or i == lo:
            return tuple(S[i, 1:].tolist())
        t0, t1 = float(S[i - 1, 0]), float(S[i, 0])
        u = (t - t0) / (t1 - t0)
        return tuple(p + u * (q - p) for p, q in zip(S[i - 1, 1:].tolist(), S[i, 1:].tolist()))

    def extrapolate_linear(self, t: float) -> tuple[float, ...]:
        if len(self) < 2 or t <= self.last_t:
            return self.at(t)
        hi = int(self.ix[self.ihi])
        t0, t1 = float(self.S[hi - 2, 0]), float(self.S[hi - 1, 0])
        u = (t - t1) / (t1 - t0)
        return tuple(q + u * (q - p) for p, q in zip(self.S[hi - 2, 1:].tolist(), self.S[hi - 1, 1:].tolist()))

    def drop_before(self, t: float) -> None:
        """Drop samples older than the last one at or before ``t`` (kept for interpolation)."""
        lo, hi = int(self.ix[self.ilo]), int(self.ix[self.ihi])
        i = int(np.searchsorted(self.S[lo:hi, 0], t, side="right")) - 1
        if i > 0:
            self.ix[self.ilo] = lo + i


class SnapshotRing:
    """The snapshots ``[lo, hi)``: times, IMU, fused counts and the state records before and after the vision at
    each time.  Records read through :meth:`pre`/:meth:`post` are views, valid until the buffer next changes."""

    __slots__ = ("RT", "RI", "RN", "RPRE", "RPOST", "ix", "shifted", "on_grow")

    def __init__(self, ix: Array, cap: int = RING0) -> None:
        self.ix = ix
        self.on_grow: Any = None  #: called when the arrays are replaced by larger ones
        self.shifted = 0  #: slots the snapshots moved down by in all compactions (an index held across calls adds it)
        self.RT = np.empty(cap)
        self.RI = np.empty((cap, 4, 3))
        self.RN = np.zeros((cap, 4), np.int64)
        self.RPRE = np.empty(cap, STATE_DTYPE)
        self.RPOST = np.empty(cap, STATE_DTYPE)

    @property
    def lo(self) -> int:
        return int(self.ix[IX_RLO])

    @property
    def hi(self) -> int:
        return int(self.ix[IX_RHI])

    def __len__(self) -> int:
        return int(self.ix[IX_RHI] - self.ix[IX_RLO])

    def __bool__(self) -> bool:
        return bool(self.ix[IX_RHI] > self.ix[IX_RLO])

    @property
    def t_first(self) -> float:
        return float(self.RT[self.ix[IX_RLO]])

    @property
    def t_last(self) -> float:
        return float(self.RT[self.ix[IX_RHI] - 1])

    def pre(self, k: int) -> Array:
        return self.RPRE[k : k + 1]

    def post(self, k: int) -> Array:
        return self.RPOST[k : k + 1]

    def n_pre(self, k: int) -> tuple[int, int]:
        return int(self.RN[k, 0]), int(self.RN[k, 1])

    def n_post(self, k: int) -> tuple[int, int]:
        return int(self.RN[k, 2]), int(self.RN[k, 3])

    def make_room(self, n: int) -> None:
        """At least ``n`` free slots at the end: compact (snapshots to the front) or grow to twice what is needed."""
        lo, hi = self.lo, self.hi
        cap = len(self.RT)
        if hi + n <= cap:
            return
        m = hi - lo
        if m + n <= cap // 2:  # compacting leaves half the ring free: move, else grow (a small ring stays in cache)
            for a in (self.RT, self.RI, self.RN, self.RPRE, self.RPOST):
                a[:m] = a[lo:hi]
        else:
            new = 2 * max(cap, m + n)
            self.RT = _grown(self.RT, m, lo, new)
            self.RI = _grown(self.RI, m, lo, new)
            self.RN = _grown(self.RN, m, lo, new)
            self.RPRE = _grown(self.RPRE, m, lo, new)
            self.RPOST = _grown(self.RPOST, m, lo, new)
            if self.on_grow is not None:
                self.on_grow()
        self.ix[IX_RLO], self.ix[IX_RHI] = 0, m
        self.shifted += lo

    def clear(self) -> None:
        self.ix[IX_RLO] = self.ix[IX_RHI] = 0


def new_index() -> Array:
    return np.zeros(N_IX, np.int64)


#: no pending vision
NO_VISION = np.zeros((0, V_WIDTH))


__all__ = [
    "IX_FAIL",
    "IX_FINAL",
    "IX_NEW",
    "IX_STEPS",
    "IX_TRIMMED",
    "ImuBuffer",
    "NEED_ROOM",
    "NOT_FINITE",
    "NO_VISION",
    "OK",
    "SnapshotRing",
    "V_WIDTH",
    "advance",
    "new_index",
    "prune",
    "push_advance",
    "replay",
]
