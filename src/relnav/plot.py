"""Figures (needs the ``plot`` extra: matplotlib).  The core never imports this module."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np


class _ScenarioLike(Protocol):
    name: str
    observer: str


class ErrorBands(Protocol):
    """What :func:`plot_errors` needs of a Monte Carlo result (:class:`relnav.montecarlo.MonteCarloResult` is
    one): the recorded times, the scenario's name and observer, the number of runs and the percentile bands.
    A protocol, so that this module never imports the Monte Carlo engine."""

    @property
    def t(self) -> np.ndarray: ...

    @property
    def scenario(self) -> _ScenarioLike: ...

    @property
    def runs(self) -> int: ...

    def bands(self, name: str, q: tuple[float, float, float] = (5, 50, 95)) -> np.ndarray: ...


#: values below this are drawn at it on the log axes (errors that converged to round-off level)
LOG_FLOOR = 1e-24
#: floor of each panel: the round-off level of the error measure, below which its value means nothing.  The angles
#: behind the normal and attitude errors resolve to ~eps = 2.2e-16 rad, and both measures go as angle^2 (2 sin^2
#: (phi/2), 4 sin^2(theta/2)): ~eps^2 / 2 = 2.5e-32.  A noise-free coupled run drives the normal error there within
#: 8 s (and on to 1e-260 in 60 s, all round-off): with a 1e-20 floor its panel was empty for 55 of 60 s.  Position
#: and velocity resolve to ~eps times their size (~1e-15 m, m/s).
ROUND_OFF = {"normal": 2.5e-32, "attitude": 5e-32, "position": 1e-15, "velocity": 1e-15}

_PANELS = (
    ("normal", r"normal error  $1 - e_3^\top \hat R \eta$", "[-]"),
    ("position", r"position error  $\|\xi - \hat\xi\|$", "[m]"),
    ("attitude", r"attitude error  $\mathrm{tr}(I_3 - \hat R R^\top)$", "[-]"),
    ("velocity", r"velocity error  $\|v - \hat v\|$", "[m/s]"),
)


def mpl() -> Any:
    """matplotlib's pyplot on the non-interactive Agg backend (ImportError naming the ``plot`` extra)."""
    return _mpl()


def _mpl() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("plots need matplotlib: pip install 'relnav[plot]'") from e
    return plt


def plot_errors(result: ErrorBands, path: str | Path | None = None, *, title: str | None = None) -> Any:
    """The analogue of the paper's Figs. 3-4: median (solid) and 5th-95th percentile band over runs of the
    normal, attitude, position and velocity errors, on log axes.  Saves ``path`` (PNG) and the same name with
    ``.svg`` when given; returns the figure."""
    plt = _mpl()
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.2), sharex=True, constrained_layout=True)
    t = result.t
    colour = "#1f5fa8" if result.scenario.observer == "cascade" else "#b3461f"
    for ax, (name, label, unit) in zip(axes.T.reshape(-1), _PANELS):
        floor = ROUND_OFF.get(name, LOG_FLOOR)
        lo, med, hi = np.maximum(result.bands(name), floor)
        ax.fill_between(t, lo, hi, color=colour, alpha=0.25, linewidth=0, label="5th-95th percentile")
        ax.plot(t, med, color=colour, linewidth=1.6, label="median")
        ax.set_yscale("log")
        ax.set_ylabel(f"{label} {unit}")
        ax.grid(True, which="major", alpha=0.35)
        ax.grid(True, which="minor", alpha=0.12)
        ax.set_xlim(t[0], t[-1])
        top = max(float(np.max(hi)), 1e-12)
        bottom = max(floor / 3.0, float(np.min(lo)) / 3.0)
        ax.set_ylim(bottom, top * 3.0)
        if float(np.min(lo)) <= floor:  # the curves reach the round-off level: say what the flat part is
            ax.axhline(floor, color="0.4", lw=0.8, ls=":")
            ax.text(t[-1], floor * 4, "round-off level", ha="right", va="bottom", fontsize=7, color="0.3")
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(loc="upper right", fontsize=8, frameon=False)
    n = result.runs
    fig.suptitle(
        title or f"{result.scenario.name}: {result.scenario.observer} observer, {n} Monte Carlo runs", fontsize=11
    )
    if path is not None:
        path = Path(path)
        fig.savefig(path, dpi=200)
        fig.savefig(path.with_suffix(".svg"))
        plt.close(fig)
    return fig


def plot_history(t: np.ndarray, errors: dict[str, np.ndarray], path: str | Path, title: str = "") -> None:
    """Single-run error curves (used by ``relnav simulate --plot``)."""
    plt = _mpl()
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.2), sharex=True, constrained_layout=True)
    for ax, (name, label, unit) in zip(axes.T.reshape(-1), _PANELS):
        ax.plot(t, np.maximum(errors[name], ROUND_OFF.get(name, LOG_FLOOR)))
        ax.set_yscale("log")
        ax.set_ylabel(f"{label} {unit}")
        ax.grid(True, alpha=0.35)
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(title)
    fig.savefig(path, dpi=150)
    plt.close(fig)
