"""``relnav land``: closed-loop approach and landing on a moving deck, Monte Carlo over seeded runs.

Registered by :func:`relnav.cli.build_parser` through :func:`register`; importing this module is cheap (numpy,
matplotlib and the simulation are imported when the command runs).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

ESTIMATOR_CHOICES = ("relnav", "cascade", "coupled", "ekf", "lte", "lte-static", "truth")


#: bounds of --runs and --workers (said in --help)
MAX_RUNS = 1_000_000
MAX_WORKERS = 1024
#: version of the summary.json layout: 2 = percentiles as {"p5", "p50", "p95"} objects (1: bare lists)
SUMMARY_FORMAT = 2


def _count(lo: int, hi: int, name: str) -> Any:
    """An argparse type: an integer in [lo, hi]; out of range is a usage error naming the option."""

    def parse(text: str) -> int:
        s = text.strip()
        if not s.lstrip("+-").isdigit() or not s.isascii() or len(s) > 30:
            raise argparse.ArgumentTypeError(f"{name} must be an integer from {lo} to {hi}, got {text[:40]!r}")
        v = int(s)
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{name} must be >= {lo} and <= {hi}, got {v}")
        return v

    parse.__name__ = name
    return parse


def register(sub: Any) -> None:
    """Add the ``land`` subcommand to the subparsers ``sub``."""
    p = sub.add_parser(
        "land",
        help="closed-loop approach and landing on a moving deck (Monte Carlo)",
        description="Fly seeded landings with the estimator in the loop and write DIR/summary.json\n"
        "and figures (the figures need matplotlib: pip install 'relnav[plot]').",
    )
    p.add_argument("--scenario", default="ship-ss4", help="built-in name (see --list) or a TOML file")
    p.add_argument("--list", action="store_true", help="list the built-in landing scenarios and exit")
    p.add_argument(
        "--runs",
        type=_count(1, MAX_RUNS, "runs"),
        default=None,
        help=f"number of runs, 1 to {MAX_RUNS} (default: the scenario's)",
    )
    p.add_argument(
        "--seed",
        type=_count(0, 2**63 - 1, "seed"),
        default=None,
        help="campaign seed, 0 to 2^63-1 (default: the scenario's)",
    )
    p.add_argument(
        "--estimator",
        default="relnav",
        choices=ESTIMATOR_CHOICES,
        help="relnav = the observer the scenario names; lte = PX4-structure landing target estimator "
        "(moving mode; lte-static: its stationary mode); truth = oracle feedback",
    )
    p.add_argument("--out", default="land-out", help="output directory")
    p.add_argument(
        "--workers",
        type=_count(1, MAX_WORKERS, "workers"),
        default=None,
        help=f"worker processes, 1 to {MAX_WORKERS} (default: min(2, CPUs))",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDR",
        help="run on a Dask cluster (tcp://host:port of its scheduler; its workers need relnav) instead of local "
        "processes; the results are the same",
    )
    p.add_argument(
        "--chunk",
        type=_count(1, MAX_RUNS, "chunk"),
        default=10,
        help="runs per Dask task with --scheduler (default 10)",
    )
    p.add_argument("--animate", action="store_true", help="also write DIR/landing.gif of the first run")
    p.add_argument(
        "--images",
        action="store_true",
        help="rendered camera images of the landing pad layout through relnav.vision.detect/measure "
        "instead of the synthetic field-of-view model (needs the vision extra; ~10x slower)",
    )
    p.add_argument("--no-plot", action="store_true", help="skip the figures (then matplotlib is not needed)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_land)


def cmd_land(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from .scenarios import BUILTIN, get_scenario

    if args.list:
        for name, sc in BUILTIN.items():
            print(f"{name:14s} {sc.observer:8s} {sc.description}")
        return 0
    if args.runs is not None and args.runs < 1:
        raise InputError(f"must be >= 1, got {args.runs}", where="--runs")
    if args.workers is not None and args.workers < 1:
        raise InputError(f"must be >= 1, got {args.workers}", where="--workers")
    if args.seed is not None and args.seed < 0:
        raise InputError(f"must be >= 0, got {args.seed}", where="--seed")
    sc = get_scenario(args.scenario)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} exists and is not a directory", where="--out")
    out.mkdir(parents=True, exist_ok=True)

    from .montecarlo import format_summary, run_campaign

    workers = args.workers if args.workers is not None else min(2, os.cpu_count() or 1)
    if args.images:
        import importlib.util

        if importlib.util.find_spec("cv2") is None:
            raise InputError("needs OpenCV: pip install 'relnav[vision]'", where="--images")
    res = run_campaign(
        sc,
        args.estimator,
        runs=args.runs,
        seed=args.seed,
        workers=workers,
        progress=not args.quiet,
        images=args.images,
        scheduler=args.scheduler,
        chunk=args.chunk,
    )
    summary = res.summary()
    (out / "summary.json").write_text(json.dumps(labelled_summary(summary), indent=2))
    print(format_summary(summary))
    print(f"  summary: {out / 'summary.json'}")
    if not args.no_plot or args.animate:
        try:
            from . import plot
        except ImportError as e:  # pragma: no cover - matplotlib is an optional extra
            print(f"  (no figures: {e})")
            return 0
        tag = f"{sc.name} / {args.estimator}"
        if not args.no_plot:
            figs = [
                plot.touchdown_scatter(
                    res.results, out / "touchdown.png", sc.sensors.pad_size, title=f"touchdown, {tag}"
                ),
                plot.trajectories(res.results, out / "trajectories.png", title=f"trajectories, {tag}"),
            ]
            if args.estimator != "truth":  # the oracle has no estimate error
                figs.append(plot.estimate_errors(res.results, out / "errors.png", title=f"estimate error, {tag}"))
            print("  figures: " + ", ".join(str(f) for f in figs))
        if args.animate:
            g = plot.animate(
                res.results[0],
                out / "landing.gif",
                sc.sensors.pad_size,
                sc.sensors.fov_half_deg,
                sc.sensors.camera_tilt_deg,
            )
            print(f"  animation: {g}")
    return 0


def labelled_summary(s: dict[str, Any]) -> dict[str, Any]:
    """A campaign summary (relnav.landing.montecarlo) as written to summary.json: each ``[p5, p50, p95]`` list
    (the touchdown figures, the time to land) as ``{"p5": .., "p50": .., "p95": ..}``; None stays None."""

    def labelled(q: Any) -> Any:
        return None if q is None else dict(zip(("p5", "p50", "p95"), q))

    out = {"summary_format": SUMMARY_FORMAT, **s}
    if isinstance(s.get("touchdown"), dict):
        out["touchdown"] = {k: labelled(v) for k, v in s["touchdown"].items()}
    if "time_to_land_s" in s:
        out["time_to_land_s"] = labelled(s["time_to_land_s"])
    return out


__all__ = ["register", "cmd_land", "labelled_summary"]
