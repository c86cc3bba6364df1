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

ESTIMATOR_CHOICES = ("relnav", "cascade", "coupled", "ekf", "truth")


def register(sub: Any) -> None:
    """Add the ``land`` subcommand to the subparsers ``sub``."""
    p = sub.add_parser("land", help="closed-loop approach and landing on a moving deck (Monte Carlo)",
                       description="Fly seeded landings with the estimator in the loop and write DIR/summary.json "
                                   "and figures.")
    p.add_argument("--scenario", default="ship-ss4", help="built-in name (see --list) or a TOML file")
    p.add_argument("--list", action="store_true", help="list the built-in landing scenarios and exit")
    p.add_argument("--runs", type=int, default=None, help="number of runs (default: the scenario's)")
    p.add_argument("--seed", type=int, default=None, help="campaign seed (default: the scenario's)")
    p.add_argument("--estimator", default="relnav", choices=ESTIMATOR_CHOICES,
                   help="relnav = the observer the scenario names; truth = oracle feedback")
    p.add_argument("--out", default="land-out", help="output directory")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: min(2, CPUs))")
    p.add_argument("--animate", action="store_true", help="also write DIR/landing.gif of the first run")
    p.add_argument("--images", action="store_true",
                   help="rendered camera images of the landing pad layout through relnav.vision.detect/measure "
                        "instead of the synthetic field-of-view model (needs the vision extra; ~10x slower)")
    p.add_argument("--no-plot", action="store_true", help="skip the figures")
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
    res = run_campaign(sc, args.estimator, runs=args.runs, seed=args.seed, workers=workers,
                       progress=not args.quiet, images=args.images)
    summary = res.summary()
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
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
            figs = [plot.touchdown_scatter(res.results, out / "touchdown.png", sc.sensors.pad_size,
                                           title=f"touchdown, {tag}"),
                    plot.trajectories(res.results, out / "trajectories.png", title=f"trajectories, {tag}")]
            if args.estimator != "truth":  # the oracle has no estimate error
                figs.append(plot.estimate_errors(res.results, out / "errors.png", title=f"estimate error, {tag}"))
            print("  figures: " + ", ".join(str(f) for f in figs))
        if args.animate:
            g = plot.animate(res.results[0], out / "landing.gif", sc.sensors.pad_size, sc.sensors.fov_half_deg,
                             sc.sensors.camera_tilt_deg)
            print(f"  animation: {g}")
    return 0


__all__ = ["register", "cmd_land"]
