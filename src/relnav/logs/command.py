"""``relnav plot OUT [--truth TRUTH] [-o PNG]``: an estimate file as a figure.

Panels: the relative attitude ``R`` as roll/pitch/yaw (ZYX angles of B in T), ``xi`` and ``v`` per axis,
each against the truth when given, with ``+-3 sqrt(P_ii)`` bands; with the truth also the errors per axis
against their ``+-3 sqrt(P_ii)`` bands; the vision availability (from ``--log`` or from vision columns of OUT),
the excitation margins (``exc_*`` columns of ``relnav estimate --excitation``) against their thresholds and the
health flags with the share of rows each is set and the fusion counts.  The title names the observer and the
input from the output's description (``OUT.json``, written by relnav estimate).  ``P`` is a covariance only when the
estimator is tuned as a Kalman filter (``--covariance``, or ``"P_is_covariance": true`` in ``OUT.json``);
with the paper's gains it is a Riccati matrix and the figure says so (the bands then show its scale only).
Reads CSV, ``.csv.gz``, Parquet and ``.npz`` outputs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError

Array = np.ndarray


def read_output(path: str | Path) -> dict[str, Array]:
    """Columns of an output (or truth) file as floats: CSV (``,`` ``;`` or tab), ``.csv.gz``, Parquet or ``.npz``
    (read by :func:`relnav.io.read_columns`, a core dependency).  Text columns become flags: ``true``/``false``
    as 1/0, any other text (e.g. a rejection reason) 1 where present, 0 where empty."""
    from ..io import read_columns

    p = Path(path)
    if not p.exists():
        raise InputError("no such file", where=str(p))
    out: dict[str, Array] = {}
    for c, x in read_columns(p).items():
        if x.dtype.kind in "US":
            low = np.char.lower(np.char.strip(x.astype(str)))
            x = np.where(low == "false", 0.0, np.where(low == "", 0.0, 1.0))
        out[str(c).strip()] = np.asarray(x, float)
    if "t" not in out:
        raise InputError("missing column 't'", where=str(p))
    return out


def read_description(path: str | Path) -> dict[str, Any]:
    """The output's description (``relnav.pipeline.describe_output``) from ``OUT.json``, else from a Parquet
    file's key-value metadata; ``{}`` when there is none (an older or foreign file)."""
    p = Path(path)
    side = p.with_name(p.name + ".json")
    try:
        if side.is_file() and side.stat().st_size < 10**7:
            d = json.loads(side.read_text(encoding="utf-8"))
            return d if isinstance(d, dict) else {}
        if p.name.lower().endswith(".parquet"):
            import polars as pl

            meta = pl.read_parquet_metadata(p)
            d = json.loads(meta.get("relnav", "{}"))
            return d if isinstance(d, dict) else {}
    except (OSError, ValueError, AttributeError, ImportError):
        return {}
    except Exception:  # noqa: BLE001 - polars' own error types on a damaged footer: the figure goes without it
        return {}
    return {}


def euler_zyx(R: Array) -> Array:
    """Roll, pitch, yaw (ZYX convention, rad, in (-pi, pi]) of rotations (N, 3, 3)."""
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    pitch = -np.arcsin(np.clip(R[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    return np.stack([roll, pitch, yaw], axis=1)


def _broken(x: Array, period: float = 360.0) -> Array:
    """A wrapped angle with NaN where it wraps, so that lines are not drawn across the jump."""
    x = np.array(x, float)
    jump = np.abs(np.diff(x)) > 0.5 * period
    x[1:][jump] = np.nan
    return x


def _rot(cols: dict[str, Array], where: str) -> Array:
    names = [f"R_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]
    miss = [n for n in names if n not in cols]
    if miss:
        raise InputError(f"missing column {miss[0]!r}", where=where)
    return np.stack([cols[n] for n in names], axis=1).reshape(-1, 3, 3)


def _p_is_covariance(path: Path, flag: bool | None, desc: dict[str, Any] | None = None) -> bool:
    if flag is not None:
        return flag
    d = read_description(path) if desc is None else desc
    return bool(d.get("P_is_covariance", False))


#: readable axis labels: (row of R angles, xi, v) x axis
_LABELS = (
    ("roll of R [deg]", "pitch of R [deg]", "yaw of R [deg]"),
    ("position ξ_x [m]", "position ξ_y [m]", "position ξ_z [m]"),
    ("velocity v_x [m/s]", "velocity v_y [m/s]", "velocity v_z [m/s]"),
)


def _nearest(tt: Array, t: Array) -> Array:
    k = np.clip(np.searchsorted(tt, t), 0, len(tt) - 1)
    return np.where((k > 0) & (np.abs(tt[np.maximum(k - 1, 0)] - t) < np.abs(tt[k] - t)), k - 1, k)


def _title(out: Path, desc: dict[str, Any], title: str | None) -> str:
    if title:
        return title
    parts = [f"relnav estimate: {out.name}"]
    if desc.get("observer"):
        parts.append(f"{desc['observer']} observer")
    if desc.get("input"):
        parts.append(f"input {Path(str(desc['input'])).name}")
    if desc.get("relnav_version"):
        parts.append(f"relnav {desc['relnav_version']}")
    vis = desc.get("vision") or {}
    if vis.get("dead_reckoning"):
        parts.append("NO VISION: dead reckoning")
    return ", ".join(parts)


def plot_output(
    out: str | Path,
    png: str | Path,
    truth: str | Path | None = None,
    log: str | Path | None = None,
    covariance: bool | None = None,
    title: str | None = None,
    log_map: str | Path | None = None,
) -> Path:
    """Write the figure of an estimate file (see the module docstring); returns the PNG path."""
    from ..plot import mpl

    plt = mpl()
    out = Path(out)
    cols = read_output(out)
    desc = read_description(out)
    t = cols["t"]
    R = _rot(cols, str(out))
    ang = np.rad2deg(euler_zyx(R))
    for g in ("xi", "v"):
        for a in "xyz":
            if f"{g}_{a}" not in cols:
                raise InputError(f"missing column {g}_{a!r}", where=str(out))
    est = {g: np.stack([cols[f"{g}_{a}"] for a in "xyz"], axis=1) for g in ("xi", "v")}
    tru = None
    if truth is not None:
        tc = read_output(truth)
        k = _nearest(tc["t"], t)
        Rt = _rot(tc, str(truth))[k]
        tru = {"ang": np.rad2deg(euler_zyx(Rt)), "R": Rt}
        for g in ("xi", "v"):
            if all(f"{g}_{a}" in tc for a in "xyz"):
                tru[g] = np.stack([tc[f"{g}_{a}"] for a in "xyz"], axis=1)[k]
    is_cov = _p_is_covariance(out, covariance, desc)
    band_label = "±3σ" if is_cov else "±3√P"
    rows = 5 if tru is not None else 4
    fig, axes = plt.subplots(rows, 3, figsize=(15, 3.0 * rows + 0.6), sharex=True)
    for j in range(3):
        ax = axes[0, j]
        ax.plot(t, _broken(ang[:, j]), label="estimate")
        if tru is not None:
            ax.plot(t, _broken(tru["ang"][:, j]), "k--", lw=1, label="truth")
        if j == 2 and "P_theta" in cols:
            sd = 3 * np.rad2deg(np.sqrt(np.clip(cols["P_theta"], 0, None)))
            ax.fill_between(t, ang[:, 2] - sd, ang[:, 2] + sd, alpha=0.25, label=band_label)
        ax.set_ylabel(_LABELS[0][j])
        for r, g in ((1, "xi"), (2, "v")):
            ax = axes[r, j]
            x = est[g][:, j]
            ax.plot(t, x, label="estimate")
            if tru is not None and g in tru:
                ax.plot(t, tru[g][:, j], "k--", lw=1, label="truth")
            pc = f"P_{g}_{'xyz'[j]}"
            if pc in cols:
                sd = 3 * np.sqrt(np.clip(cols[pc], 0, None))
                ax.fill_between(t, x - sd, x + sd, alpha=0.25, label=band_label)
            ax.set_ylabel(_LABELS[r][j])
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[1, 0].legend(loc="best", fontsize=8)
    if tru is not None:
        _error_panels(axes[3], t, cols, R, est, tru, band_label)
    _vision_panel(axes[-1, 0], t, cols, log, log_map)
    _excitation_panel(axes[-1, 1], t, cols)
    _health_panel(axes[-1, 2], t, cols)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    if not any(c.startswith("P_") for c in cols):
        note = "no P columns in OUT (relnav estimate --columns cov): no bands"
    elif is_cov:
        note = "P is a covariance: bands are ±3σ"
    else:
        note = "P is not a covariance (the paper's gains: a Riccati matrix); the ±3√P bands show its scale only"
    fig.suptitle(
        _title(out, desc, title) + "\nR = Q_T^T Q_B (B -> T); ξ, v in the UAV body frame B.  " + note, fontsize=11
    )
    fig.tight_layout()
    png = Path(png)
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return png


def _error_panels(
    axes: Any, t: Array, cols: dict[str, Array], R: Array, est: dict[str, Array], tru: dict[str, Any], band_label: str
) -> None:
    """Estimate minus truth: the attitude error angle (and the yaw error against P_theta), the position and
    velocity errors per axis against their bands; symmetric-log axes, linear within the bands' late size."""
    from ..lie import angle

    ax = axes[0]
    err = np.rad2deg(angle(R @ np.swapaxes(tru["R"], -1, -2)))
    ax.plot(t, err, color="k", lw=1.2, label="angle of R_hat R^T")
    scale = [np.nanmedian(err[len(err) // 2 :])]
    if "P_theta" in cols:
        yaw = _broken(np.rad2deg(np.angle(np.exp(1j * np.deg2rad(np.rad2deg(euler_zyx(R))[:, 2] - tru["ang"][:, 2])))))
        sd = 3 * np.rad2deg(np.sqrt(np.clip(cols["P_theta"], 0, None)))
        ax.plot(t, yaw, color="C0", lw=1, label="yaw error")
        ax.fill_between(t, -sd, sd, color="C0", alpha=0.15, lw=0, label=band_label)
        scale.append(np.nanmedian(sd[len(sd) // 2 :]))
    _symlog(ax, scale)
    ax.set_ylabel("attitude error [deg]")
    ax.set_title("attitude error (estimate vs truth)", fontsize=9)
    ax.legend(loc="best", fontsize=7)
    for ax, g, unit in ((axes[1], "xi", "m"), (axes[2], "v", "m/s")):
        if g not in tru:
            ax.text(0.5, 0.5, f"no {g}_* in the truth", ha="center", va="center", transform=ax.transAxes)
            continue
        e = est[g] - tru[g]
        scale = []
        for j, a in enumerate("xyz"):
            ax.plot(t, e[:, j], color=f"C{j}", lw=1.2, label=f"{a}")
            pc = f"P_{g}_{a}"
            if pc in cols:
                sd = 3 * np.sqrt(np.clip(cols[pc], 0, None))
                ax.plot(t, sd, color=f"C{j}", ls="--", lw=0.8, label=f"{band_label} {a}")
                ax.plot(t, -sd, color=f"C{j}", ls="--", lw=0.8)
                scale.append(np.nanmedian(sd[len(sd) // 2 :]))
            scale.append(np.nanmedian(np.abs(e[len(e) // 2 :, j])))
        _symlog(ax, scale)
        name = "position" if g == "xi" else "velocity"
        ax.set_ylabel(f"{name} error [{unit}]")
        ax.set_title(f"{name} error per axis (estimate - truth)", fontsize=9)
        ax.legend(loc="best", fontsize=7, ncol=3)


def _symlog(ax: Any, scales: list[float]) -> None:
    """A symmetric-log y axis, linear up to the late size of the errors and bands (so both read)."""
    finite = [float(s) for s in scales if np.isfinite(s) and s > 0]
    ax.set_yscale("symlog", linthresh=max(min(finite) if finite else 1e-3, 1e-9))
    ax.axhline(0.0, color="0.6", lw=0.6)


def event_rate(t: Array, t_events: Array, window: float = 1.0) -> Array:
    """Events per second over the trailing ``window`` s at each time ``t``."""
    te = np.sort(np.asarray(t_events, float))
    return (np.searchsorted(te, t, side="right") - np.searchsorted(te, t - window, side="right")) / window


def _vision_panel(
    ax: Any, t: Array, cols: dict[str, Array], log: str | Path | None, log_map: str | Path | None = None
) -> None:
    ax.set_title("vision availability (samples/s over 1 s)", fontsize=9)
    shown = False
    if log is not None:
        from .reader import read

        import warnings

        with warnings.catch_warnings():  # the reader's notes were shown by relnav estimate already
            warnings.simplefilter("ignore")
            lg = read(log, log_map)
        for name, x in (("bearing (log)", lg.bearing), ("normal (log)", lg.normal)):
            ok = np.all(np.isfinite(x), axis=1)
            ax.plot(t, event_rate(t, lg.t[ok]), label=name)
        shown = True
    for c in cols:
        if c.startswith(("has_bearing", "has_normal", "fused_")):
            x = np.nan_to_num(cols[c], nan=0.0) > 0
            ax.plot(t, event_rate(t, t[x]), "--", label=c)
            shown = True
    if not shown:
        ax.text(
            0.5,
            0.5,
            "no vision columns in OUT\n(give the input with --log)",
            ha="center",
            va="center",
            transform=ax.transAxes,
        )
        return
    ax.set_ylabel("Hz")
    ax.legend(loc="best", fontsize=7)


def _excitation_panel(ax: Any, t: Array, cols: dict[str, Array]) -> None:
    from ..excitation import ExcitationThresholds

    ax.set_title("excitation margins", fontsize=9)
    th = ExcitationThresholds()
    shown = False
    for name, thr in (("pe_eta", th.pe_eta), ("pe_pv", th.pe_pv), ("assumption1", th.assumption1)):
        c = f"exc_{name}"
        if c in cols:
            (line,) = ax.plot(t, cols[c], label=name)
            ax.axhline(thr, color=line.get_color(), ls=":", lw=1)
            shown = True
    if not shown:
        ax.text(
            0.5,
            0.5,
            "no exc_* columns in OUT\n(relnav estimate --excitation WINDOW)",
            ha="center",
            va="center",
            transform=ax.transAxes,
        )
        return
    ax.set_yscale("symlog", linthresh=1e-3)
    ax.legend(loc="best", fontsize=7)


_HEALTH = (
    "valid",
    "exc_pe_eta_ok",
    "exc_pe_pv_ok",
    "exc_assumption1_ok",
    "unobservable_yaw",
    "unobservable_range",
    "rejected",
)


def _health_panel(ax: Any, t: Array, cols: dict[str, Array]) -> None:
    """Each 0/1 health flag as a step trace labelled with the share of rows it is set, and the fusion counts."""
    ax.set_title("health (share of rows set)", fontsize=9)
    extra = [c for c in cols if c.startswith(("health", "gate", "status", "unobservable_")) and c not in _HEALTH]
    names = [c for c in [*_HEALTH, *extra] if c in cols and np.isfinite(cols[c]).any()]
    if not names:
        ax.text(0.5, 0.5, "no health columns in OUT", ha="center", va="center", transform=ax.transAxes)
        return
    labels = []
    for k, c in enumerate(names):
        x = np.asarray(cols[c], float)
        on = np.nan_to_num(x, nan=0.0) > 0
        ax.step(t, 1.1 * k + 0.9 * on, where="post", color=f"C{k % 10}")
        labels.append(f"{c}: {100.0 * on.mean():.0f} %")
    ax.set_yticks([1.1 * k + 0.45 for k in range(len(names))], labels, fontsize=8)
    ax.set_ylim(-0.2, 1.1 * len(names))
    counts = []
    fused = [f"{int(np.nansum(cols[f'fused_{c}']))} {c}s" for c in ("bearing", "normal") if f"fused_{c}" in cols]
    if fused:
        counts.append("fused: " + ", ".join(fused))
    nis = [
        f"{c} {np.nanmedian(cols[f'nis_{c}']):.2g}"
        for c in ("bearing", "normal")
        if f"nis_{c}" in cols and np.isfinite(cols[f"nis_{c}"]).any()
    ]
    if nis:
        counts.append("median NIS: " + ", ".join(nis))
    if counts:
        ax.set_title("health (share of rows set)\n" + "; ".join(counts), fontsize=9)


def cmd_plot(args: argparse.Namespace) -> int:
    """``relnav plot``: see :func:`plot_output`."""
    png = args.output or str(Path(args.out).with_suffix("")) + ".png"
    if args.out.endswith(".gz"):
        png = args.output or args.out[:-3].rsplit(".", 1)[0] + ".png"
    p = plot_output(args.out, png, truth=args.truth, log=args.log, covariance=args.covariance, log_map=args.map)
    print(f"figure: {p}")
    return 0


def register(sub: Any) -> None:
    """Add ``relnav plot`` to the ``relnav`` subcommands."""
    p = sub.add_parser(
        "plot",
        help="plot an estimate file (PNG): per axis against the truth, errors with bands, "
        "vision, excitation margins, health (needs matplotlib: relnav[plot])",
    )
    p.add_argument("out", metavar="OUT", help="output of relnav estimate (.csv, .csv.gz, .parquet, .npz)")
    p.add_argument("--truth", metavar="TRUTH", help="ground truth in the output layout (relnav simulate --truth)")
    p.add_argument("--log", metavar="LOG", help="the input log (any format relnav reads), for vision availability")
    p.add_argument("--map", metavar="MAP.toml", help="log map for --log (as for relnav estimate)")
    p.add_argument("-o", "--output", metavar="PNG", help="figure file (default: OUT with .png)")
    cov = p.add_mutually_exclusive_group()
    cov.add_argument(
        "--covariance",
        dest="covariance",
        action="store_true",
        default=None,
        help="P is a covariance (a Kalman-tuned run): bands are +-3 sigma",
    )
    cov.add_argument(
        "--no-covariance",
        dest="covariance",
        action="store_false",
        help="P is a Riccati matrix (the paper's gains; the default unless OUT.json says otherwise)",
    )
    p.set_defaults(func=cmd_plot)
