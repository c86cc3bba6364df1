"""``relnav sweep-plot DIR``: each metric of a sweep against its grid keys, one PNG per metric.

Per point, continuous metrics are summarised over its runs by the median and the 5th-95th percentile band (a
run that never converged counts as +infinity in the convergence time, as in ``relnav reproduce``), and
``converged`` by the converged fraction.  One grid key: a line with its band; two grid keys: a heatmap of the
median (fraction); otherwise (more keys, or a sampled design): one scatter panel per key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import ConfigError
from .engine import MANIFEST, METRICS, read_manifest, read_results

LABELS = {
    "attitude_error_deg": "final attitude error [deg]",
    "position_error_m": "final position error [m]",
    "velocity_error_mps": "final velocity error [m/s]",
    "converged": "converged [fraction of runs]",
    "convergence_time_s": "convergence time [s]",
}
LOG_METRICS = ("attitude_error_deg", "position_error_m", "velocity_error_mps")


def summarise(df: Any, keys: Sequence[str], metric: str) -> Any:
    """One row per point: the keys, ``median``, ``p5``, ``p95`` of ``metric`` over the point's runs (for
    ``converged``: the fraction in all three)."""
    import pandas as pd

    rows = []
    for point, g in df.groupby("point", sort=True):
        x = g[metric].to_numpy(dtype=float)
        if metric == "converged":
            q = [float(x.mean())] * 3
        else:
            x = np.where(np.isnan(x), np.inf, x)
            q = [float(v) for v in np.percentile(x, [50, 5, 95])]
        rows.append(
            {"point": point, **{k: g[k].iloc[0] for k in keys}, "median": q[0], "p5": q[1], "p95": q[2], "runs": len(g)}
        )
    return pd.DataFrame(rows)


def _numeric(col: Any) -> bool:
    return col.dtype.kind in "if"


def plot_sweep(
    out: str | Path, plot_dir: str | Path | None = None, *, metrics: Sequence[str] | None = None
) -> list[Path]:
    """Write ``<plot_dir>/<metric>.png`` (default ``DIR/plots``) for each metric; returns the paths."""
    from ..plot import mpl

    out = Path(out)
    man_path = out / MANIFEST
    if not man_path.exists():
        raise ConfigError(f"{out} is not a sweep directory (no {MANIFEST})", where="DIR")
    man = read_manifest(out)
    keys: list[str] = man["keys"]
    grid_keys = list(man["spec"]["grid"])
    metrics = list(metrics or METRICS)
    for m in metrics:
        if m not in METRICS:
            raise ConfigError(f"unknown metric {m!r}; known: {', '.join(METRICS)}", where="--metric")
    df = read_results(out)
    plt = mpl()
    pdir = Path(plot_dir) if plot_dir is not None else out / "plots"
    pdir.mkdir(parents=True, exist_ok=True)
    paths = []
    for m in metrics:
        s = summarise(df, keys, m)
        if len(keys) == 1 and keys == grid_keys:
            fig = _line(plt, s, keys[0], m)
        elif len(keys) == 2 and keys == grid_keys:
            fig = _heatmap(plt, s, keys[0], keys[1], m)
        else:
            fig = _scatter(plt, s, keys, m)
        runs = int(s["runs"].sum())
        fig.suptitle(f"{LABELS[m]}: {len(s)} points, {runs} runs", fontsize=10)
        p = pdir / f"{m}.png"
        fig.savefig(p, dpi=130)
        plt.close(fig)
        paths.append(p)
    return paths


def _finite(y: Any) -> Any:
    return np.where(np.isfinite(y), y, np.nan)


def _line(plt: Any, s: Any, key: str, m: str) -> Any:
    fig, ax = plt.subplots(figsize=(6.4, 4.0), constrained_layout=True)
    num = _numeric(s[key])
    x = s[key].to_numpy() if num else np.arange(len(s))
    ax.plot(x, _finite(s["median"].to_numpy()), marker="o", label="median" if m != "converged" else "fraction")
    if m != "converged":
        ax.fill_between(
            x, _finite(s["p5"].to_numpy()), _finite(s["p95"].to_numpy()), alpha=0.25, label="5th-95th percentile"
        )
        if m in LOG_METRICS:
            ax.set_yscale("log")
        ax.legend(fontsize=8, frameon=False)
    if not num:
        ax.set_xticks(x, [str(v) for v in s[key]], rotation=30, fontsize=7)
    ax.set_xlabel(key)
    ax.set_ylabel(LABELS[m])
    ax.grid(alpha=0.3)
    return fig


def _heatmap(plt: Any, s: Any, kx: str, ky: str, m: str) -> Any:
    xs = list(dict.fromkeys(s[kx]))
    ys = list(dict.fromkeys(s[ky]))
    Z = np.full((len(ys), len(xs)), np.nan)
    for _, r in s.iterrows():
        Z[ys.index(r[ky]), xs.index(r[kx])] = r["median"]
    fig, ax = plt.subplots(figsize=(1.2 * len(xs) + 3.0, 0.8 * len(ys) + 2.4), constrained_layout=True)
    show = _finite(Z)
    log = m in LOG_METRICS and np.nanmin(show) > 0 if np.isfinite(show).any() else False
    im = ax.imshow(np.log10(show) if log else show, origin="lower", aspect="auto", cmap="viridis")
    cb = fig.colorbar(im, ax=ax)
    cb.set_label(("log10 " if log else "") + ("median " if m != "converged" else "") + LABELS[m], fontsize=8)
    lo, hi = im.get_clim()
    for i in range(len(ys)):
        for j in range(len(xs)):
            val = (np.log10(show[i, j]) if log else show[i, j]) if np.isfinite(show[i, j]) else lo
            bright = hi > lo and (val - lo) / (hi - lo) > 0.6
            ax.text(
                j,
                i,
                "n/a" if not np.isfinite(Z[i, j]) else f"{Z[i, j]:.3g}",
                ha="center",
                va="center",
                fontsize=7,
                color="k" if bright else "w",
            )
    ax.set_xticks(range(len(xs)), [str(v) for v in xs], fontsize=7)
    ax.set_yticks(range(len(ys)), [str(v) for v in ys], fontsize=7)
    ax.set_xlabel(kx)
    ax.set_ylabel(ky)
    return fig


def _scatter(plt: Any, s: Any, keys: Sequence[str], m: str) -> Any:
    keys = list(keys) or ["point"]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.0 * len(keys), 3.6), constrained_layout=True, squeeze=False)
    y = _finite(s["median"].to_numpy())
    for ax, k in zip(axes[0], keys):
        x = s[k].to_numpy() if _numeric(s[k]) else np.unique(s[k].astype(str), return_inverse=True)[1]
        ax.scatter(x, y, s=12, alpha=0.7)
        if m in LOG_METRICS and np.nanmin(y) > 0:
            ax.set_yscale("log")
        ax.set_xlabel(k)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(("median " if m != "converged" else "") + LABELS[m])
    return fig


__all__ = ["LABELS", "plot_sweep", "summarise"]
