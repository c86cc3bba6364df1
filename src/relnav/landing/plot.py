"""Figures of a landing campaign (matplotlib, extra ``[plot]``): touchdown scatter on the pad, trajectories,
estimate error over time, and an animation of one run (GIF through Pillow)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .loop import SUCCESS_RADIUS, LandingResult


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def touchdown_scatter(
    results: Sequence[LandingResult], path: str | Path, pad_size: float = 1.5, title: str = ""
) -> Path:
    """Touchdown points in the deck frame on the pad outline and the success circle."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.2, 4.2))
    h = pad_size / 2
    ax.add_patch(plt.Rectangle((-h, -h), pad_size, pad_size, fill=False, color="0.3", lw=1.5, label="pad"))
    th = np.linspace(0, 2 * np.pi, 200)
    ax.plot(
        SUCCESS_RADIUS * np.cos(th),
        SUCCESS_RADIUS * np.sin(th),
        "--",
        color="tab:green",
        lw=1,
        label=f"{SUCCESS_RADIUS} m",
    )
    ok = [r for r in results if r.touched_down and r.success]
    bad = [r for r in results if r.touched_down and not r.success]
    if ok:
        xy = np.array([r.touchdown_xy for r in ok])
        ax.plot(xy[:, 0], xy[:, 1], "o", ms=3, color="tab:blue", alpha=0.7, label=f"success ({len(ok)})")
    if bad:
        xy = np.array([r.touchdown_xy for r in bad])
        xy = np.clip(xy, -1.5 * pad_size, 1.5 * pad_size)
        ax.plot(xy[:, 0], xy[:, 1], "x", ms=5, color="tab:red", label=f"failed ({len(bad)}, clipped)")
    lim = 1.0 * pad_size
    ax.set(
        xlim=(-lim, lim),
        ylim=(-lim, lim),
        xlabel="x_T [m] (deck forward)",
        ylabel="y_T [m]",
        aspect="equal",
        title=title or "touchdown points",
    )
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    p = Path(path)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def trajectories(results: Sequence[LandingResult], path: str | Path, max_runs: int = 30, title: str = "") -> Path:
    """True relative trajectories in the deck's level heading frame: side view (x, height) and top view."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.8))
    for r in list(results)[:max_runs]:
        s = r.series
        if not s:
            continue
        p = s["p_rel"]
        c = "tab:blue" if r.success else "tab:red"
        a1.plot(p[:, 0], -p[:, 2], color=c, lw=0.6, alpha=0.6)
        a2.plot(p[:, 0], p[:, 1], color=c, lw=0.6, alpha=0.6)
    for a in (a1, a2):
        a.axvline(0, color="0.6", lw=0.5)
    a1.axhline(0, color="0.3", lw=1)
    a1.set(xlabel="x [m] (deck heading)", ylabel="height above pad [m]", title="side view")
    a2.set(xlabel="x [m]", ylabel="y [m]", title="top view", aspect="equal")
    fig.suptitle(title or "relative trajectories (blue: success, red: failed)", fontsize=10)
    fig.tight_layout()
    pth = Path(path)
    fig.savefig(pth, dpi=110)
    plt.close(fig)
    return pth


def estimate_errors(results: Sequence[LandingResult], path: str | Path, title: str = "") -> Path:
    """Median and 5-95 % band over the runs of the position and attitude estimate errors versus time."""
    plt = _plt()
    runs = [r for r in results if r.series]
    n = max(len(r.series["t"]) for r in runs)
    t = None
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.3))
    for ax, key, lab in zip(
        axes, ("pos_err", "vel_err", "att_err"), ("|xi - xi_hat| [m]", "|v - v_hat| [m/s]", "angle(R_hat R^T) [deg]")
    ):
        M = np.full((len(runs), n), np.nan)
        for i, r in enumerate(runs):
            x = r.series[key]
            M[i, : len(x)] = x
            if t is None or len(r.series["t"]) == n:
                t = r.series["t"]
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                lo, med, hi = np.nanpercentile(M, [5, 50, 95], axis=0)
        ax.fill_between(t, lo, hi, color="tab:blue", alpha=0.25, lw=0)
        ax.plot(t, med, color="tab:blue", lw=1.2)
        ax.set(xlabel="t [s]", ylabel=lab, yscale="log")
        ax.grid(alpha=0.3)
    fig.suptitle(title or "estimate error (median, 5-95 %; runs end at touchdown)", fontsize=10)
    fig.tight_layout()
    pth = Path(path)
    fig.savefig(pth, dpi=110)
    plt.close(fig)
    return pth


def animate(
    result: LandingResult,
    path: str | Path,
    pad_size: float = 1.5,
    fov_half_deg: float = 50.0,
    camera_tilt_deg: float = 10.0,
    fps: int = 10,
    max_frames: int = 300,
) -> Path:
    """GIF of one run in the deck's level heading frame (side and top views): deck (rolling/pitching/heaving
    pad), UAV, camera field of view, the estimated pad position (from the UAV's estimate) versus the true one."""
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter

    s = result.series
    n = len(s["t"])
    idx = np.unique(np.linspace(0, n - 1, min(n, max_frames)).astype(int))
    if len(idx) < 50:
        idx = np.unique(np.linspace(0, n - 1, 50).astype(int)) if n >= 50 else np.arange(n)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(8.5, 4.0))
    h = pad_size / 2
    p = s["p_rel"]
    xmin, xmax = min(-3.0, float(np.nanmin(p[:, 0])) - 1), max(3.0, float(np.nanmax(p[:, 0])) + 1)
    zmax = max(2.0, float(np.nanmax(-p[:, 2])) + 1)
    a1.set(xlim=(xmin, xmax), ylim=(-1.5, zmax), xlabel="x [m] (deck heading)", ylabel="height [m]", aspect="equal")
    ymax = max(3.0, float(np.nanmax(np.abs(p[:, 1]))) + 1)
    a2.set(xlim=(xmin, xmax), ylim=(-ymax, ymax), xlabel="x [m]", ylabel="y [m]", aspect="equal")
    (deck_line,) = a1.plot([], [], color="0.2", lw=3)
    (pad_line,) = a1.plot([], [], color="tab:orange", lw=5)
    (uav1,) = a1.plot([], [], "s", color="tab:blue", ms=7)
    (fov1,) = a1.plot([], [], color="tab:blue", lw=0.6, alpha=0.6)
    (est1,) = a1.plot([], [], "x", color="tab:red", ms=8, label="estimated pad")
    (trail1,) = a1.plot([], [], color="tab:blue", lw=0.5, alpha=0.5)
    pad2 = plt.Rectangle((-h, -h), pad_size, pad_size, fill=False, color="tab:orange", lw=2)
    a2.add_patch(pad2)
    (uav2,) = a2.plot([], [], "s", color="tab:blue", ms=7, label="UAV")
    (est2,) = a2.plot([], [], "x", color="tab:red", ms=8, label="estimated pad")
    (trail2,) = a2.plot([], [], color="tab:blue", lw=0.5, alpha=0.5)
    (fov2,) = a2.plot([], [], color="tab:blue", lw=0.6, alpha=0.6)
    txt = a1.text(0.02, 0.97, "", transform=a1.transAxes, va="top", fontsize=8)
    a2.legend(fontsize=7, loc="upper right")
    from .guidance import PHASES as phases

    tilt = math.radians(camera_tilt_deg)
    fov = math.radians(fov_half_deg)

    def frame(j: int) -> Any:
        i = idx[j]
        roll, pitch = math.radians(s["deck_roll"][i]), math.radians(s["deck_pitch"][i])
        xs = np.array([-8.0, 3.0])
        deck_line.set_data(xs, xs * math.tan(pitch))
        pad_line.set_data([-h * math.cos(pitch), h * math.cos(pitch)], [-h * math.sin(pitch), h * math.sin(pitch)])
        x, y, z = p[i]
        uav1.set_data([x], [-z])
        uav2.set_data([x], [y])
        trail1.set_data(p[: i + 1, 0], -p[: i + 1, 2])
        trail2.set_data(p[: i + 1, 0], p[: i + 1, 1])
        ph = s["p_rel_hat"][i]
        if np.all(np.isfinite(ph)):
            # estimated pad position = UAV minus the estimated relative position (both in the heading frame)
            ex, ey, ez = x - ph[0], y - ph[1], z - ph[2]
            est1.set_data([ex], [-ez])
            est2.set_data([ex], [ey])
        hgt = max(-z, 0.1)
        ax_ = tilt
        xl, xr = x + hgt * math.tan(ax_ - fov), x + hgt * math.tan(ax_ + fov)
        fov1.set_data([xl, x, xr], [0, -z, 0])
        r = hgt * math.tan(fov)
        cx = x + hgt * math.tan(ax_)
        th = np.linspace(0, 2 * np.pi, 40)
        fov2.set_data(cx + r * np.cos(th), y + r * np.sin(th))
        seen = "pad in view" if s["bearing_seen"][i] else ""
        txt.set_text(
            f"t = {s['t'][i]:.1f} s  {phases[int(s['phase'][i])]}  {seen}\n"
            f"deck roll {math.degrees(roll):+.1f} deg pitch {math.degrees(pitch):+.1f} deg"
        )
        return deck_line, pad_line, uav1, uav2, est1, est2, fov1, fov2, txt, trail1, trail2

    anim = FuncAnimation(fig, frame, frames=len(idx), blit=False)
    pth = Path(path)
    anim.save(pth, writer=PillowWriter(fps=fps), dpi=70)
    plt.close(fig)
    return pth


__all__ = ["animate", "estimate_errors", "touchdown_scatter", "trajectories"]
