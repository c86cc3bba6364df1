"""TIMESYNC (MAVLink message 111): answered at once, originated, and the autopilot's clock offset and skew.

The protocol (``tc1``, ``ts1`` in ns, no target fields): a *request* has ``tc1 = 0`` and ``ts1`` = the sender's
time; the *reply* carries ``tc1`` = the responder's time and echoes ``ts1``.  PX4 drops replies whose round trip
exceeds 10 ms, so :meth:`TimeSync.handle` builds the answer to a request immediately, before anything else is
done with the message (the bridge sends it in the same loop iteration).

Our own requests relate the autopilot's stamps (``HIGHRES_IMU.time_usec``, ``time_boot_ms``) to the bridge's
clock.  A reply received at bridge time ``t3`` for a request sent at ``t0 = ts1`` gives, assuming a symmetric
path, one sample of the offset ``o = tc1 - (t0 + t3)/2`` (autopilot minus bridge) at the bridge time
``(t0 + t3)/2``, uncertain by at most half the round trip ``t3 - t0``.  The estimate is a straight line
``o(t) = a + b (t - t_ref)`` (offset ``a`` and skew ``b``) fitted over a window of recent samples, robust to the
outliers a loaded link produces:

* only samples whose round trip is within ``RTT_SLACK`` of the smallest round trip in the window are used (a
  delayed reply is delayed on one leg, biasing its offset by up to half its extra delay);
* then a least-squares line, and samples whose residual exceeds ``max(3 * 1.4826 * MAD, 50 us)`` are dropped and
  the line refitted once;
* the skew is fitted only over a span of at least ``MIN_SKEW_SPAN`` s (else it is 0 and the offset the median).

Mapping an autopilot time ``s`` to the bridge clock solves ``s = t + a + b (t - t_ref)`` for ``t``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

#: samples kept (the fit's window); at 2 Hz, 64 s
WINDOW = 128
#: replies with a round trip beyond this are ignored entirely [ns] (PX4's own bound is 10 ms; a companion link
#: over a loaded UART may be slower, so a larger bound, with the round-trip selection below doing the rest)
MAX_RTT_NS = 50_000_000
#: samples within this of the window's smallest round trip are used [ns]
RTT_SLACK_NS = 2_000_000
#: shortest span of samples over which a skew is fitted [s]
MIN_SKEW_SPAN = 5.0
#: largest plausible skew (two crystal clocks): a fit beyond it is clipped [dimensionless]
MAX_SKEW = 500e-6
#: outstanding requests remembered (their ``ts1``), so that foreign or repeated replies are not used
MAX_PENDING = 32


@dataclass(frozen=True)
class ClockFit:
    """The autopilot-minus-bridge clock offset ``offset_ns + skew * (t - t_ref_ns)`` at bridge time ``t`` [ns]."""

    offset_ns: float
    skew: float
    t_ref_ns: float
    samples: int
    rtt_min_ns: float

    def offset_at(self, t_ns: float) -> float:
        return self.offset_ns + self.skew * (t_ns - self.t_ref_ns)

    def to_bridge_ns(self, s_ns: float) -> float:
        """The bridge time of autopilot time ``s_ns`` (inverse of ``t + offset_at(t)``)."""
        return (s_ns - self.offset_ns + self.skew * self.t_ref_ns) / (1.0 + self.skew)

    def to_autopilot_ns(self, t_ns: float) -> float:
        return t_ns + self.offset_at(t_ns)


class TimeSync:
    """TIMESYNC for one peer (the autopilot).  ``clock_ns`` is the bridge clock in integer ns.

    :meth:`handle` returns the reply to send for a request (``None`` otherwise) and takes replies to our own
    requests as samples; :meth:`request` returns ``(tc1, ts1)`` of a new request.  :attr:`fit` is None until the
    first good sample."""

    def __init__(self, clock_ns: Callable[[], int], *, window: int = WINDOW) -> None:
        self.clock_ns = clock_ns
        self._samples: deque[tuple[float, float, float]] = deque(maxlen=window)  # (t_mid, offset, rtt) ns
        self._pending: deque[int] = deque(maxlen=MAX_PENDING)
        self.fit: ClockFit | None = None
        self.answered = 0
        self.requests = 0
        self.replies = 0
        self.rejected = 0

    def request(self) -> tuple[int, int]:
        """``(tc1, ts1)`` of a new request: ``tc1 = 0``, ``ts1`` = now."""
        ts1 = int(self.clock_ns())
        self._pending.append(ts1)
        self.requests += 1
        return 0, ts1

    def expect(self, ts1: int) -> None:
        """A request sent to every system (TIMESYNC has no target): a reply from this one with ``ts1`` counts."""
        self._pending.append(int(ts1))

    def handle(self, msg: Any, t_ns: int | None = None) -> tuple[int, int] | None:
        """A received TIMESYNC.  A request (``tc1 == 0``) gives the reply ``(tc1, ts1)`` to send now; a reply to
        one of our requests becomes an offset sample (``t_ns``: its arrival time, default now)."""
        tc1, ts1 = int(msg.tc1), int(msg.ts1)
        if tc1 == 0:
            self.answered += 1
            return int(self.clock_ns()), ts1
        self.add_reply(tc1, ts1, int(self.clock_ns()) if t_ns is None else int(t_ns))
        return None

    def add_reply(self, tc1: int, ts1: int, t3: int) -> bool:
        """A reply (remote time ``tc1``) to our request sent at ``ts1``, received at ``t3`` [ns]; False if unused."""
        if ts1 not in self._pending:
            self.rejected += 1
            return False
        self._pending.remove(ts1)
        rtt = t3 - ts1
        if not 0 <= rtt <= MAX_RTT_NS:
            self.rejected += 1
            return False
        self.replies += 1
        mid = 0.5 * (ts1 + t3)
        self._samples.append((mid, tc1 - mid, float(rtt)))
        self.fit = fit_offset(list(self._samples))
        return True

    @property
    def synced(self) -> bool:
        return self.fit is not None

    def to_bridge_us(self, s_us: float) -> float:
        """Autopilot time [us] -> bridge time [us]; NaN before the first sample."""
        if self.fit is None:
            return math.nan
        return self.fit.to_bridge_ns(s_us * 1000.0) / 1000.0

    def summary(self) -> dict[str, float | int]:
        f = self.fit
        return {
            "offset_s": math.nan if f is None else f.offset_at(float(self.clock_ns())) * 1e-9,
            "skew_ppm": math.nan if f is None else f.skew * 1e6,
            "samples": 0 if f is None else f.samples,
            "rtt_ms_min": math.nan if f is None else f.rtt_min_ns * 1e-6,
            "answered": self.answered,
            "requests": self.requests,
            "replies": self.replies,
            "rejected": self.rejected,
        }


def fit_offset(samples: list[tuple[float, float, float]]) -> ClockFit | None:
    """The robust line through ``(t_mid, offset, rtt)`` samples [ns] (see the module docstring)."""
    if not samples:
        return None
    a = np.array(samples, float)
    rtt_min = float(a[:, 2].min())
    a = a[a[:, 2] <= rtt_min + RTT_SLACK_NS]
    t_ref = float(a[-1, 0])
    for _ in range(2):
        x, y = a[:, 0] - t_ref, a[:, 1]
        span = float(x.max() - x.min()) * 1e-9
        if len(a) >= 4 and span >= MIN_SKEW_SPAN:
            b, c = np.polyfit(x, y, 1)
            b = float(np.clip(b, -MAX_SKEW, MAX_SKEW))
            c = float(np.median(y - b * x))
        else:
            b, c = 0.0, float(np.median(y))
        r = y - (c + b * x)
        mad = float(np.median(np.abs(r - np.median(r))))
        keep = np.abs(r) <= max(3.0 * 1.4826 * mad, 50_000.0)
        if keep.all() or keep.sum() < 2:
            break
        a = a[keep]
    return ClockFit(offset_ns=c, skew=b, t_ref_ns=t_ref, samples=len(a), rtt_min_ns=rtt_min)
