"""``relnav sweep SPEC.toml --out DIR [--workers N | --scheduler ADDRESS]`` and ``relnav sweep-plot DIR``.

Registered by :func:`relnav.cli.build_parser`; importing this module imports nothing heavy.
"""

from __future__ import annotations

import argparse
from typing import Any


def cmd_sweep(args: argparse.Namespace) -> int:
    from .engine import run_sweep
    from .spec import load_spec

    spec = load_spec(args.spec)
    # Ctrl-C: run_sweep says on stdout what is kept; the CLI prints "relnav: interrupted" and exits with 130
    run_sweep(
        spec,
        args.out,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=False if args.no_progress else None,
        dashboard=args.dashboard,
    )
    return 0


def cmd_sweep_plot(args: argparse.Namespace) -> int:
    from .plotting import plot_sweep

    for p in plot_sweep(args.dir, args.out, metrics=args.metric):
        print(p)
    return 0


def register(sub: Any) -> None:
    """Add the ``sweep`` and ``sweep-plot`` subcommands to ``sub`` (an argparse subparsers object)."""
    s = sub.add_parser(
        "sweep",
        help="parameter sweep on Dask: Monte Carlo runs over a grid / sampled design, Parquet results, resumable",
    )
    s.add_argument("spec", help="sweep spec TOML (base, runs, seed, duration, [grid], [random]; docs/sweeps.md)")
    s.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="output directory (results/ Parquet dataset, sweep.json); re-running into it resumes",
    )
    g = s.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, metavar="N", help="local Dask cluster of N processes (default: the cores)")
    g.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="an existing Dask scheduler, e.g. tcp://host:8786 ('synchronous': in this process)",
    )
    s.add_argument("--no-progress", action="store_true", help="no progress bar / progress lines")
    s.add_argument(
        "--dashboard",
        type=int,
        nargs="?",
        const=8787,
        default=None,
        metavar="PORT",
        help="serve Dask's dashboard on 127.0.0.1:PORT (default port 8787; local cluster only). Off by "
        "default: the cluster listens on 127.0.0.1 only and serves no HTTP pages",
    )
    s.set_defaults(func=cmd_sweep)

    p = sub.add_parser("sweep-plot", help="draw each metric of a sweep against its grid keys (PNG)")
    p.add_argument("dir", help="a sweep output directory")
    p.add_argument("--out", metavar="PLOTDIR", help="where to write the PNGs (default: DIR/plots)")
    p.add_argument("--metric", action="append", help="only this metric (repeatable)")
    p.set_defaults(func=cmd_sweep_plot)
