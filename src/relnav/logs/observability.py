"""Say what cannot be estimated: spans where the excitation monitor reports yaw (or range) unobservable.

From the excitation margins (:func:`relnav.excitation.margins`, columns ``exc_*`` of ``relnav estimate
--excitation``): the relative **yaw** about the pad axis is observable from the normal when PE eta holds
(``pe_eta_ok``) and, for the coupled observer, also when Assumption 1 holds (``assumption1_ok``) -- with bias
estimation when the yaw Gramian with the platform accelerometer's bias as a nuisance is excited
(``exc_yaw_info_ab >= relnav.excitation.YAW_INFO_MIN``), since such a bias can mimic the yaw; the
**range** is observable from the bearings when PE pv holds (``pe_pv_ok``) and the bearings are not those of a
constant-velocity pass (``exc_pe_pv_v / exc_pe_pv >= relnav.excitation.RANGE_V_RATIO_MIN``) -- with bias
estimation not where the UAV's specific force is constant in its own frame, which :func:`range_bias_mode` finds
over 30-s windows.  A span where a flag is false for at least ``min_duration`` s (default 5 s) is reported;
evaluations before a full window has been seen (``coverage < 1``) do not count either way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Array = np.ndarray

DEFAULT_MIN_DURATION = 5.0


@dataclass(frozen=True)
class UnobservableSpan:
    """``what`` ("yaw", "range", "range_scale": PE pv holds but not the range's scale, or "range_bias": the range
    against the UAV accelerometer's bias) was unobservable over ``[t0, t1]`` (s, the log's clock)."""

    what: str
    t0: float
    t1: float

    @property
    def duration(self) -> float:
        return self.t1 - self.t0


def spans(t: Array, bad: Array, min_duration: float = DEFAULT_MIN_DURATION) -> list[tuple[float, float]]:
    """Maximal runs of ``bad`` (bool per time ``t``) lasting at least ``min_duration`` s, as ``(t0, t1)``."""
    t = np.asarray(t, float)
    b = np.asarray(bad, bool)
    out: list[tuple[float, float]] = []
    if len(t) == 0:
        return out
    edges = np.diff(np.concatenate([[0], b.astype(np.int8), [0]]))
    for a, e in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]):
        t0, t1 = float(t[a]), float(t[min(e, len(t) - 1)] if e < len(t) else t[-1])
        if t1 - t0 >= min_duration:
            out.append((t0, t1))
    return out


def _pe_pv_but_ratio_fails(columns: dict[str, Array], name: str, ratio: float) -> Array:
    """Per row: covered, PE pv holds, and ``exc_<name>`` is below ``ratio`` times ``exc_pe_pv`` (a complement of
    the bearing Gramian that PE pv does not see; NaN = not evaluated, not flagged)."""
    t = np.asarray(columns["t"], float)
    cov = np.asarray(columns.get("exc_coverage", np.ones(len(t))), float) >= 1.0 - 1e-9
    ok = np.asarray(columns["exc_pe_pv_ok"]).astype(bool)
    pv = np.asarray(columns["exc_pe_pv"], float)
    x = np.nan_to_num(np.asarray(columns[f"exc_{name}"], float), nan=np.inf)
    with np.errstate(invalid="ignore"):
        return cov & ok & (x < ratio * pv)


def unobservable(
    columns: dict[str, Array],
    observer: str = "cascade",
    min_duration: float = DEFAULT_MIN_DURATION,
    estimate_bias: bool = False,
) -> tuple[list[UnobservableSpan], dict[str, Array]]:
    """Spans and per-row flags (``unobservable_yaw``, ``unobservable_range``: 1 where unobservable, for the
    output) from excitation columns (``t`` or the output rows' times under ``t``, ``exc_*``).  ``estimate_bias``
    (coupled observer): the yaw needs ``exc_yaw_info_ab`` (when present) instead of Assumption 1."""
    t = np.asarray(columns["t"], float)
    cov = np.asarray(columns.get("exc_coverage", np.ones(len(t))), float) >= 1.0 - 1e-9
    pe_eta = np.asarray(columns["exc_pe_eta_ok"]).astype(bool)
    a1 = np.asarray(columns.get("exc_assumption1_ok", np.zeros(len(t)))).astype(bool)
    pe_pv = np.asarray(columns["exc_pe_pv_ok"]).astype(bool)
    if observer == "coupled" and estimate_bias and "exc_yaw_info_ab" in columns:
        from ..excitation import YAW_INFO_MIN

        a1 = np.nan_to_num(np.asarray(columns["exc_yaw_info_ab"], float)) >= YAW_INFO_MIN
    yaw_ok = pe_eta | (a1 if observer == "coupled" else False)
    flags = {
        "unobservable_yaw": (cov & ~yaw_ok).astype(np.int64),
        "unobservable_range": (cov & ~pe_pv).astype(np.int64),
    }
    if "exc_pe_pv_v" in columns:  # PE pv holds, but the bearings are those of a constant-velocity pass
        from ..excitation import RANGE_V_RATIO_MIN

        bad = _pe_pv_but_ratio_fails(columns, "pe_pv_v", RANGE_V_RATIO_MIN)
        flags["unobservable_range_scale"] = bad.astype(np.int64)
    out = [UnobservableSpan("yaw", a, b) for a, b in spans(t, flags["unobservable_yaw"], min_duration)]
    out += [UnobservableSpan("range", a, b) for a, b in spans(t, flags["unobservable_range"], min_duration)]
    if "unobservable_range_scale" in flags:
        out += [
            UnobservableSpan("range_scale", a, b) for a, b in spans(t, flags["unobservable_range_scale"], min_duration)
        ]
    return out, flags


def range_bias_mode(
    columns: dict[str, Array], min_duration: float = DEFAULT_MIN_DURATION
) -> tuple[list[UnobservableSpan], Array]:
    """Spans (``what="range_bias"``) and the per-row flag where the range and a constant UAV accelerometer bias form
    one unobservable mode, for an observer that estimates the biases: PE pv holds but ``pe_pv_ab / pe_pv`` is below
    :data:`relnav.excitation.RANGE_AB_RATIO_MIN`, from margins over :data:`relnav.excitation.RANGE_AB_WINDOW` s
    (``t``, ``exc_pe_pv``, ``exc_pe_pv_ab``, ``exc_pe_pv_ok``, ``exc_coverage``)."""
    from ..excitation import RANGE_AB_RATIO_MIN

    flag = _pe_pv_but_ratio_fails(columns, "pe_pv_ab", RANGE_AB_RATIO_MIN).astype(np.int64)
    return [UnobservableSpan("range_bias", a, b) for a, b in spans(columns["t"], flag, min_duration)], flag


def warning_lines(found: list[UnobservableSpan], bias_mimics_yaw: bool = False) -> list[str]:
    """One line per quantity, e.g. ``warning: yaw cannot be estimated over 2.0-60.0 s (58.0 s) ...``.
    ``bias_mimics_yaw``: the reason given for the yaw is that of :func:`unobservable` with ``estimate_bias``."""
    why = {
        "yaw": "the pad's normal does not excite the rotation about the pad axis (PE eta fails"
        "; a level, non-rotating pad: use the coupled observer with an accelerating pad, or a pad pose)"
        if not bias_mimics_yaw
        else "the pad's normal does not excite the rotation about the pad axis (PE eta fails) and the platform's "
        "specific force does not change in its own frame, so its accelerometer bias (estimate_bias) mimics "
        "the yaw; a platform that changes its acceleration or turns its heading against it reveals it",
        "range": "the bearings do not excite the range (PE pv fails: the UAV moves along the line of sight "
        "or hovers; opt in to use_range with a ranging source)",
        "range_scale": "the bearings turn (PE pv holds) but as a straight pass at constant velocity would turn "
        "them (e.g. flying straight past the pad at constant speed), so an error along that pass "
        "gives the same bearings; accelerate across the line of sight (turn, weave), or opt in to "
        "use_range with a ranging source",
        "range_bias": "the UAV's specific force does not change in its own frame (e.g. a steady circle with the "
        "heading along the velocity), so a constant UAV accelerometer bias (estimate_bias) trades "
        "against the range and the data do not hold it; change that force in the UAV frame (e.g. hold "
        "the heading while circling) or opt in to use_range with a ranging source",
    }
    lines = []
    for what in ("yaw", "range", "range_scale", "range_bias"):
        sp = [s for s in found if s.what == what]
        if not sp:
            continue
        total = sum(s.duration for s in sp)
        ranges = ", ".join(f"{s.t0:.1f}-{s.t1:.1f} s" for s in sp[:3]) + (", ..." if len(sp) > 3 else "")
        subject = {"range_bias": "range (with the accelerometer biases estimated)", "range_scale": "range"}.get(
            what, what
        )
        lines.append(f"warning: {subject} cannot be estimated over {ranges} ({total:.1f} s in all): {why[what]}")
    return lines
