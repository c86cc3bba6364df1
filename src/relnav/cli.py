"""Command line: ``relnav reproduce | demo | estimate | simulate | bench | scenarios`` (+ registered commands).

A thin layer over the library (``relnav estimate`` is :func:`relnav.pipeline.estimate_log`).  Errors a user can
cause (bad files, bad options, a missing optional extra) print one line ``relnav: error: ...`` (at most 200
characters, a list of known names excepted) and exit with status 2; an internal error (a bug) prints
``relnav: internal error: ...`` and exits with status 1; SIGTERM exits with 143 and SIGINT with 130, an output
being written left as it was.  No module imports this one.

Only the standard library is imported at module level: :func:`main` installs the signal handlers before numpy,
polars or numba load (their imports take seconds on a cold start).
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from .errors import InputError, RelnavError

EXIT_USAGE = 2
EXIT_INTERNAL = 1

#: bounds of the count and time options (stated in each option's --help)
MAX_RUNS = 1_000_000
MAX_WORKERS = 1024
MAX_SEED = 2**63 - 1
MAX_SECONDS = 1e6
#: norm bound of a rotation vector given as --R0 [rad]
MAX_ROTATION_VECTOR = 1e3


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:  # one line, status 2 (argparse's own convention too)
        self.exit(EXIT_USAGE, f"relnav: error: {_negative_hint(message)}\n")


#: the command line being parsed (for the hint on values starting with '-')
_ARGV: list[str] = []


def _negative_hint(message: str) -> str:
    """argparse reads ``--xi0 -1,2,3`` as an option without its value: say to write ``--xi0=-1,2,3``."""
    m = re.match(r"argument ([^:/ ]+)(?:/\S+)?: expected one argument", message)
    if m is None:
        return message
    opt = m.group(1)
    value = next((b for a, b in zip(_ARGV, _ARGV[1:]) if a == opt and b.startswith("-")), None)
    if value is None:
        return message
    return f"{message}; a value starting with '-' needs '=': {opt}={value}"


def _number(text: str) -> float:
    """A decimal number as in files (docs/io.md): ``1_0``, ``0x10`` or Unicode digits are not numbers."""
    from .io import _NUMBER

    s = text.strip()
    if not _NUMBER.fullmatch(s):
        raise ValueError(text)
    return float(s)


def _bounded_int(lo: int, hi: int, name: str) -> Callable[[str], int]:
    """An argparse type: an integer in [lo, hi] (a 30-digit count is an error, not an overflow later)."""

    def parse(text: str) -> int:
        s = text.strip()
        if not re.fullmatch(r"[+-]?[0-9]{1,30}", s):
            raise argparse.ArgumentTypeError(f"{name} must be an integer from {lo} to {hi}, got {text[:40]!r}")
        v = int(s)
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{name} must be >= {lo} and <= {hi}, got {v}")
        return v

    parse.__name__ = name
    return parse


def _plain(x: float) -> str:
    """``1000000`` rather than ``1e+06`` in messages and help."""
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e16 else f"{x:g}"


def _bounded_float(lo: float, hi: float, name: str, *, open_low: bool = False) -> Callable[[str], float]:
    """An argparse type: a decimal number in [lo, hi] (``(lo, hi]`` with ``open_low``); no nan, inf or 1e308."""
    low = "(" if open_low else "["

    def parse(text: str) -> float:
        try:
            v = _number(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text[:40]!r}") from None
        if not (lo < v if open_low else lo <= v) or not v <= hi:
            raise argparse.ArgumentTypeError(f"{name} must be in {low}{_plain(lo)}, {_plain(hi)}], got {text[:40]}")
        return v

    parse.__name__ = name
    return parse


def _floats(text: str, n: tuple[int, ...], name: str) -> Any:
    import numpy as np

    try:
        vals = np.array([_number(x) for x in text.replace(";", ",").split(",") if x.strip()])
    except ValueError:
        raise InputError(f"expected comma-separated numbers, got {text!r}", where=name) from None
    if len(vals) not in n or not np.all(np.isfinite(vals)):
        raise InputError(f"expected {' or '.join(map(str, n))} finite numbers, got {text!r}", where=name)
    return vals


def _rotation_arg(text: str) -> Any:
    import numpy as np

    from .lie import exp_so3

    if text.strip().lower() in ("identity", "eye", "i"):
        return np.eye(3)
    v = _floats(text, (3, 9), "--R0")
    if len(v) == 3:
        if not np.max(np.abs(v)) <= MAX_ROTATION_VECTOR or not np.linalg.norm(v) <= MAX_ROTATION_VECTOR:
            raise InputError(
                f"a rotation vector's norm must be at most {_plain(MAX_ROTATION_VECTOR)} rad, got {text!r}",
                where="--R0",
            )
        return exp_so3(v)
    R = v.reshape(3, 3)
    with np.errstate(over="ignore", invalid="ignore"):
        bad = not np.abs(R.T @ R - np.eye(3)).max() <= 1e-6 or not np.linalg.det(R) > 0
    if bad:
        raise InputError("not a rotation matrix (give 9 row-major entries or a rotation vector x,y,z)", where="--R0")
    return R


def _gain_args(items: Sequence[str]) -> dict[str, Any]:
    """``NAME=VALUE`` pairs converted to the type of the ObserverParams field by the rule of scenario files
    (:func:`relnav.config.parse_text`: bool, int, float, or x,y,z)."""
    import typing

    from .config import closest, parse_text
    from .observers.params import ObserverParams

    hints = typing.get_type_hints(ObserverParams)
    out: dict[str, Any] = {}
    for it in items:
        if "=" not in it:
            raise InputError(f"expected NAME=VALUE, got {it!r}", where="--gain")
        k, v = (x.strip() for x in it.split("=", 1))
        if k not in hints:
            close = closest(k, list(hints))
            hint = f" (did you mean {close!r}?)" if close else ""
            raise InputError(f"unknown gain {k!r}{hint}; known: {', '.join(sorted(hints))}", where="--gain")
        try:
            out[k] = parse_text(v, hints[k], where=f"--gain {k}")
        except InputError as e:
            raise InputError(f"{k}: {e.args[0] if e.args else e}", where="--gain") from None
        except ValueError:
            default = ObserverParams.__dataclass_fields__[k].default
            raise InputError(f"{k}: expected a value like {default!r}, got {v!r}", where="--gain") from None
    return out


# ------------------------------------------------------------------------------------------ optional extras

#: extra -> the modules it installs that the commands below import
_PLOT = ("matplotlib", "plot")


def _extras_needed(args: argparse.Namespace) -> list[tuple[str, str, str]]:
    """(module, extra, alternative) the command of ``args`` will import: checked before it starts any work."""
    cmd = getattr(args, "command", None)
    if cmd in ("plot", "sweep-plot"):
        need = [(*_PLOT, "")]
        if cmd == "sweep-plot":  # reads the Parquet results through pandas
            need += [("pandas", "pandas", ""), ("pyarrow", "sweep", "")]
        return need
    if cmd == "land" and not getattr(args, "list", False) and (not args.no_plot or args.animate):
        return [(*_PLOT, "" if args.animate else "--no-plot")]
    if cmd == "reproduce" and not args.no_plot:
        return [(*_PLOT, "--no-plot")]
    if cmd == "demo":
        return [(*_PLOT, "relnav reproduce --no-plot")]
    return []


def require_extras(args: argparse.Namespace) -> None:
    """InputError naming the extra to install when a module the command needs does not import."""
    import importlib

    for module, extra, alternative in _extras_needed(args):
        try:
            importlib.import_module(module)
        except ImportError:
            alt = f" (or {alternative})" if alternative else ""
            raise InputError(f"relnav {args.command} needs {module}: pip install 'relnav[{extra}]'{alt}") from None


# ------------------------------------------------------------------------------------------ commands


#: version of the summary.json layout: 2 = percentiles as {"p5", "p50", "p95"} objects (1: bare [p5, p50, p95]
#: lists under the keys final_error_p5_p50_p95 and convergence_time_p5_p50_p95_s)
SUMMARY_FORMAT = 2
PERCENTILE_KEYS = ("p5", "p50", "p95")


def percentile_dict(q: Sequence[float | None] | None) -> dict[str, float | None] | None:
    """``[p5, p50, p95]`` as ``{"p5": .., "p50": .., "p95": ..}`` (None stays None)."""
    return None if q is None else dict(zip(PERCENTILE_KEYS, q))


def labelled_summary(s: dict[str, Any]) -> dict[str, Any]:
    """A Monte Carlo summary (relnav.montecarlo) as written to summary.json: labelled percentiles."""
    out = dict(s)
    if "final_error_p5_p50_p95" in out:
        out["final_error"] = {k: percentile_dict(v) for k, v in out.pop("final_error_p5_p50_p95").items()}
    if "convergence_time_p5_p50_p95_s" in out:
        out["convergence_time_s"] = percentile_dict(out.pop("convergence_time_p5_p50_p95_s"))
    return out


def cmd_reproduce(args: argparse.Namespace) -> int:
    from .montecarlo import format_summary, run_montecarlo
    from .sim.scenarios import get

    names = args.scenario or ["paper-cascade", "paper-coupled"]
    scenarios = [get(n) for n in names]  # validate all before running any
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    summaries = []
    for sc in scenarios:
        res = run_montecarlo(sc, runs=args.runs, seed=args.seed, workers=args.workers, progress=None)
        s = res.summary()
        summaries.append(s)
        print(format_summary(s))
        if not args.no_plot:
            try:
                png = out / f"{sc.name}.png"
                res.plot(png)
                print(f"  figure: {png} (+ .svg)")
            except ImportError as e:
                print(f"  (no figure: {e})")
        if args.save_runs:
            p = res.save_runs(out / f"{sc.name}_runs.npz")
            print(f"  per-run time series: {p}")
        print()
    total = time.perf_counter() - t0
    doc = {
        "summary_format": SUMMARY_FORMAT,
        "wall_time_total_s": total,
        "scenarios": [labelled_summary(x) for x in summaries],
    }
    (out / "summary.json").write_text(json.dumps(doc, indent=2))
    print(f"total wall time {total:.1f} s; summary: {out / 'summary.json'}")
    return 0


def _note_if_cold(*, streaming: bool) -> None:
    """Say so before the kernel's one-time compile (about a minute of silence otherwise); only a cheap look at the
    cache here, so a bad file is still reported at once rather than after the compile."""
    from ._jit import COMPILE_NOTE, is_cached, stderr_note, streaming_entries
    from .observers import kernel

    entries = streaming_entries() if streaming else [kernel.run_timeline]
    if not all(is_cached(d) for d in entries):
        stderr_note(COMPILE_NOTE)


def cmd_estimate(args: argparse.Namespace) -> int:
    import numpy as np

    from .pipeline import estimate_log

    gains = _gain_args(args.gain or [])
    R0 = _rotation_arg(args.R0) if args.R0 else None
    xi0 = _floats(args.xi0, (3,), "--xi0") if args.xi0 else None
    v0 = _floats(args.v0, (3,), "--v0") if args.v0 else None
    _note_if_cold(streaming=bool(args.streaming))
    res = estimate_log(
        args.input,
        args.output,
        observer=args.observer,
        gains=gains,
        R0=R0,
        xi0=xi0,
        v0=v0,
        max_delay=args.max_delay,
        streaming=args.streaming,
        time_unit=args.time_unit,
        log_map=args.map,
        relative_time=args.relative_time,
        columns=args.columns,
        excitation_window=args.excitation,
        truth=args.truth,
        min_unobservable=args.min_unobservable,
    )
    print(res.summary())
    for w in res.warnings:
        print(f"relnav: warning: {w}", file=sys.stderr)
    e = res.truth_errors
    if e is not None:
        print(f"{'t [s]':>8} {'attitude [deg]':>15} {'position [m]':>13} {'velocity [m/s]':>15}")
        for j in np.unique(np.linspace(0, len(e.t) - 1, 9).astype(int)):
            print(f"{e.t[j]:8.2f} {e.attitude_deg[j]:15.3g} {e.position_m[j]:13.3g} {e.velocity_m_s[j]:15.3g}")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from .io import output_format, write_streams, write_truth
    from .sim.scenarios import get

    output_format(args.output)
    if args.truth:
        output_format(args.truth)
    sc = get(args.scenario)
    d = sc.simulate(args.seed)
    # every sample at its own time: vision on an IMU row only when captured exactly at that time, otherwise on a
    # row of its own (nothing is moved to a nearby IMU time); two IMU clocks or latency: each stream its rows
    write_streams(
        args.output, d.t, d.omega_B, d.a_B, d.t_T, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal, d.t_vis_arrival
    )
    layout = "synchronous IMU" if d.t_T is None else "asynchronous"
    msg = f"{sc.name}: {len(d.t)} IMU samples, {len(d.t_vis)} vision samples ({layout} log) -> {args.output}"
    if args.truth:
        write_truth(args.truth, d.t, d.R, d.xi, d.v)
        msg += f", truth -> {args.truth}"
    print(msg)
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from .sim.scenarios import BUILTIN

    print("scenarios of relnav simulate / reproduce / sweep (or a TOML file, see README):")
    for name, sc in BUILTIN.items():
        print(f"  {name:16} {sc.description}")
    try:
        from .landing.scenarios import BUILTIN as LANDING
    except ImportError:  # pragma: no cover - the landing simulation is part of the package
        return 0
    print("landing scenarios of relnav land --scenario NAME (observer, description):")
    for name, ls in LANDING.items():
        print(f"  {name:16} {ls.observer:8} {ls.description}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_all

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sweep = {
        k: v
        for k, v in dict(
            draws=args.draws, ekf_draws=args.ekf_draws, scheduler=args.scheduler, workers=args.workers
        ).items()
        if v is not None
    }
    takes = {
        "roa": ("draws", "ekf_draws", "scheduler", "workers"),
        "robustness": ("draws", "scheduler", "workers"),
        "accuracy": ("draws", "workers"),
    }
    named = [n for n in takes if args.only and n in args.only]
    if sweep and not named:
        raise InputError(
            "--draws, --ekf-draws, --scheduler and --workers are options of the roa and robustness benchmarks"
            " (--draws and --workers also of accuracy)",
            where="--only",
        )
    if "ekf_draws" in sweep and "roa" not in named:
        raise InputError("--ekf-draws is an option of the roa benchmark", where="--only")
    options = {n: {k: v for k, v in sweep.items() if k in takes[n]} for n in named} if sweep else None
    run_all(args.quick, out, only=args.only, options=options)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    print("relnav demo: reproducing the paper's §5 Monte Carlo (Figs. 3 and 4) into", args.out)
    ns = argparse.Namespace(
        scenario=None, runs=None, seed=None, out=args.out, workers=None, no_plot=False, save_runs=False
    )
    return cmd_reproduce(ns)


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("relnav")
    except Exception:  # noqa: BLE001 - not installed as a distribution (e.g. run from a source tree)
        from . import __version__

        return __version__


_NEGATIVE = "values starting with '-' need '=': --xi0=-1,2,3"

#: an example for each subcommand's --help (subcommands registered by other modules get theirs here too)
EXAMPLES: dict[str, tuple[str, ...]] = {
    "reproduce": (
        "relnav reproduce --runs 20 --out out",
        "relnav reproduce --scenario examples/ship_deck.toml --runs 4 --no-plot",
    ),
    "demo": ("relnav demo --out out",),
    "estimate": (
        "relnav simulate -o input.csv --truth truth.csv",
        "relnav estimate input.csv -o est.parquet --columns cov,health --truth truth.csv",
        "relnav estimate input.csv -o est.csv --observer coupled --gain k_R=3 --xi0=-1,2,-5",
        "relnav estimate flight.ulg -o est.csv --map examples/log_map.toml",
    ),
    "simulate": ("relnav simulate --scenario paper-coupled -o input.csv --truth truth.csv",),
    "bench": ("relnav bench --quick --only accuracy --out bench-out",),
    "scenarios": ("relnav scenarios",),
    "land": ("relnav land --list", "relnav land --scenario ship-ss4 --runs 10 --out land-out"),
    "plot": ("relnav plot est.parquet --truth truth.csv -o est.png",),
    "sweep": ("relnav sweep examples/sweep.toml --out sweep-out --workers 2",),
    "sweep-plot": ("relnav sweep-plot sweep-out",),
}


def _add_examples(sub: Any) -> None:
    """Append ``examples:`` to every subcommand's --help epilog (kept as written: one command a line)."""
    for name, parser in sub.choices.items():
        lines = EXAMPLES.get(name, (f"relnav {name} --help",))
        text = "examples:\n" + "\n".join(f"  {x}" for x in lines)
        if "examples:" in (parser.epilog or ""):
            continue
        parser.epilog = f"{parser.epilog}\n\n{text}" if parser.epilog else text
        parser.formatter_class = argparse.RawDescriptionHelpFormatter


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="relnav",
        description="Relative state estimation UAV / moving platform (two IMUs + camera).",
        epilog=f"Errors in files or options: one line 'relnav: error: ...', exit status 2; internal errors "
        f"(bugs): exit status 1. Option {_NEGATIVE}.",
    )
    p.add_argument("--version", action="version", version=f"relnav {_version()}", help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")
    _add_reproduce(sub)
    _add_demo(sub)
    _add_estimate(sub)
    _add_simulate(sub)
    _add_bench(sub)
    _add_scenarios(sub)

    # subcommands that live beside the code they drive (relnav land, relnav sweep, relnav plot, ...): each module
    # has ``register(sub)`` adding its parsers with ``set_defaults(func=...)``; importing it must stay cheap
    import importlib
    import importlib.util

    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name.rsplit(".", 1)[0]) is not None and importlib.util.find_spec(name):
            importlib.import_module(name).register(sub)
    _add_examples(sub)
    return p


#: the shared count options of the subcommands
_RUNS = _bounded_int(1, MAX_RUNS, "runs")
_WORKERS = _bounded_int(1, MAX_WORKERS, "workers")
_SEED = _bounded_int(0, MAX_SEED, "seed")


def _add_reproduce(sub: Any) -> None:
    r = sub.add_parser("reproduce", help="the paper's §5 Monte Carlo: figures, summary.json, tables")
    r.add_argument("--runs", type=_RUNS, help=f"runs per scenario, 1 to {MAX_RUNS} (default: the scenario's, 50)")
    r.add_argument("--seed", type=_SEED, help="seed, 0 to 2^63-1 (default: the scenario's, 0)")
    r.add_argument("--out", default="out", help="output directory (default: out)")
    r.add_argument(
        "--scenario", action="append", help="built-in name or TOML file (repeatable; default: both paper scenarios)"
    )
    r.add_argument("--workers", type=_WORKERS, help=f"processes, 1 to {MAX_WORKERS} (default: all cores)")
    r.add_argument("--save-runs", action="store_true", help="also save per-run time series (.npz)")
    r.add_argument("--no-plot", action="store_true", help="skip the figures (then matplotlib is not needed)")
    r.set_defaults(func=cmd_reproduce)


def _add_demo(sub: Any) -> None:
    d = sub.add_parser("demo", help="what `make demo` runs: reproduce with its defaults")
    d.add_argument("--out", default="out", help="output directory (default: out)")
    d.set_defaults(func=cmd_demo)


def _add_estimate(sub: Any) -> None:
    e = sub.add_parser(
        "estimate",
        help="run an observer over a log (CSV, Parquet, npz, or a flight log)",
        epilog=f"Option {_NEGATIVE}.\nFormats, columns and cell rules: docs/io.md; flight logs and "
        "log maps: docs/logs.md.",
    )
    e.add_argument(
        "input",
        help="the log: .csv, .csv.gz, .parquet, .npz (columns in docs/io.md), or a flight log "
        "(ROS bag, MCAP, ULog, DataFlash; needs the log readers)",
    )
    e.add_argument(
        "-o",
        "--output",
        required=True,
        help="result table; the format follows the extension (.csv, .csv.gz, .parquet, .npz, or .mcap "
        "for Foxglove); written atomically (a failed run leaves a previous file intact), with "
        "OUT.json describing it (units, observer, gains, input)",
    )
    e.add_argument(
        "--observer",
        choices=("cascade", "coupled"),
        default="cascade",
        help="cascade (Theorem 1) or coupled (§4.4) observer (default: cascade)",
    )
    e.add_argument(
        "--R0",
        help="initial R_hat: 9 row-major numbers, a rotation vector x,y,z [rad] of norm at most "
        f"{_plain(MAX_ROTATION_VECTOR)}, or identity (default: from the first normal)",
    )
    e.add_argument(
        "--xi0",
        help="initial xi_hat x,y,z [m] (default: along the first bearing at 5 m); negative first value: --xi0=-1,2,3",
    )
    e.add_argument("--v0", help="initial v_hat x,y,z [m/s] (default: 0); negative first value: --v0=-1,0,0")
    e.add_argument(
        "--gain",
        action="append",
        metavar="NAME=VALUE",
        help="override an ObserverParams field, e.g. k_R=2.5 (repeatable; decimal numbers, integers "
        "of at most 18 digits, true/false, x,y,z)",
    )
    e.add_argument(
        "--columns",
        action="append",
        metavar="GROUP[,GROUP]",
        help="add column groups to the default t, R_*, xi_*, v_*, valid: cov (diagonal of P), health "
        "(dt_*, nis_*, fused_*, rejected, biases), excitation (exc_*), all",
    )
    e.add_argument(
        "--time-unit",
        choices=("s", "ms", "us", "ns"),
        default="s",
        help="unit of t and t_arrival in the input table (default: s)",
    )
    e.add_argument("--map", metavar="MAP.toml", help="log map: where each stream is in a flight log (docs/logs.md)")
    e.add_argument("--relative-time", action="store_true", help="output t starts at 0 (default: the log's own clock)")
    e.add_argument(
        "--truth",
        help="ground-truth table (from `relnav simulate --truth`): print errors; read before anything is written",
    )
    e.add_argument(
        "--max-delay",
        type=_bounded_float(0.0, MAX_SECONDS, "--max-delay"),
        default=0.5,
        help=f"vision arriving later than this after capture is rejected [s], 0 to {_plain(MAX_SECONDS)} "
        "(default: 0.5)",
    )
    e.add_argument(
        "--streaming",
        action="store_true",
        help="run the streaming observer in arrival order (as on the vehicle; exact, much slower than "
        "the default merged offline run)",
    )
    e.add_argument(
        "--excitation",
        type=_bounded_float(0.0, MAX_SECONDS, "--excitation", open_low=True),
        metavar="WINDOW",
        help=f"add the excitation margins (PE eta, PE pv, Assumption 1) over WINDOW s (0 < WINDOW <= "
        f"{_plain(MAX_SECONDS)}) as exc_* columns, the unobservable_yaw/_range flags, and a warning "
        "for spans of --min-unobservable s or more",
    )
    e.add_argument(
        "--min-unobservable",
        type=_bounded_float(0.0, MAX_SECONDS, "--min-unobservable"),
        default=5.0,
        metavar="S",
        help=f"warn when yaw or range is unobservable this long, 0 to {_plain(MAX_SECONDS)} s (default: 5)",
    )
    e.set_defaults(func=cmd_estimate)


def _add_simulate(sub: Any) -> None:
    s = sub.add_parser("simulate", help="write the input log (and truth) of a scenario")
    s.add_argument(
        "--scenario",
        default="paper-cascade",
        help="built-in name (see `relnav scenarios`) or TOML file (default: paper-cascade)",
    )
    s.add_argument("--seed", type=_SEED, help="noise seed, 0 to 2^63-1 (default: the scenario's)")
    s.add_argument(
        "-o",
        "--output",
        required=True,
        help="log to write (.csv, .csv.gz, .parquet, .npz); every sample at its own time",
    )
    s.add_argument("--truth", help="also write the ground truth (same formats)")
    s.set_defaults(func=cmd_simulate)


def _add_bench(sub: Any) -> None:
    from .bench import NAMES as BENCH_NAMES

    draws = _bounded_int(1, 10**8, "draws")
    b = sub.add_parser("bench", help="benchmarks: region of attraction, accuracy vs CRLB, compute, scaling, ...")
    b.add_argument("--quick", action="store_true", help="small sizes (minutes instead of tens of minutes)")
    b.add_argument("--out", default="bench-out", help="output directory for the JSON files (default: bench-out)")
    b.add_argument(
        "--only",
        action="append",
        choices=BENCH_NAMES,
        metavar="NAME",
        help=f"run only this benchmark (repeatable): {', '.join(BENCH_NAMES)}",
    )
    b.add_argument(
        "--draws",
        type=draws,
        metavar="N",
        help="region of attraction: draws per observer case, equal in each 15-degree bin; robustness: test "
        "draws (default 200); accuracy: held-out bank draws instead of the paper's scenarios (1 to 10^8)",
    )
    b.add_argument(
        "--ekf-draws",
        type=draws,
        metavar="N",
        help="region of attraction: draws per EKF case (default N/10 above 1200; 1 to 10^8)",
    )
    b.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="region of attraction / robustness on a Dask scheduler (tcp://host:port or 'synchronous')",
    )
    b.add_argument(
        "--workers",
        type=_WORKERS,
        metavar="N",
        help=f"region of attraction / robustness: local Dask workers, 1 to {MAX_WORKERS} (default: the cores); "
        "accuracy (--draws): processes (default 1)",
    )
    b.set_defaults(func=cmd_bench)


def _add_scenarios(sub: Any) -> None:
    c = sub.add_parser("scenarios", help="list the built-in scenarios (simulation and landing)")
    c.set_defaults(func=cmd_scenarios)


COMMAND_MODULES = ("relnav.landing.command", "relnav.sweep.command", "relnav.logs.command", "relnav.live.command")

#: longest error line (the issue's bound); longer messages are cut, except a trailing list of known names
MAX_LINE = 200
_KNOWN = "; known: "


def _line(prefix: str, msg: str) -> str:
    """One line: whitespace folded, cut to MAX_LINE, but a trailing ``; known: a, b, ...`` list is kept whole
    (a cut list hides the name the user needs)."""
    text = f"{prefix}{' '.join(str(msg).split())}"
    head, sep, names = text.partition(_KNOWN)
    if sep and len(names) <= 20 * MAX_LINE:
        return (head if len(head) <= MAX_LINE else head[: MAX_LINE - 3] + "...") + sep + names
    return text if len(text) <= MAX_LINE else text[: MAX_LINE - 3] + "..."


def _os_error(e: OSError) -> str:
    if e.filename is not None and e.strerror:
        return f"{e.filename}: {e.strerror}"
    return str(e)


# ------------------------------------------------------------------------------------------ signals


class Terminated(KeyboardInterrupt):
    """SIGTERM (or SIGHUP) received: unwinds like Ctrl-C, so that an output being written is discarded and the
    previous file stays; the exit status is ``128 + signum``."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"signal {signum}")
        self.signum = signum


#: signals received during this main() (kept even when the exception raised for one was dropped)
_RECEIVED: list[int] = []


class _Redelivery:
    """Delivers a signal again from a helper thread when Python dropped the exception its handler raised.

    The new delivery must come from outside the main thread: a signal raised in the main thread runs its handler
    at once, i.e. still inside the hook on dropped exceptions, where the exception is dropped again."""

    def __init__(self) -> None:
        self.wake = threading.Event()
        self.stop = False
        self.in_hook = False
        self.thread: threading.Thread | None = None

    def request(self) -> None:
        if self.thread is None:
            self.thread = threading.Thread(target=self._run, name="relnav-signal", daemon=True)
            self.thread.start()
        self.wake.set()

    def _run(self) -> None:
        import os

        while True:
            self.wake.wait()
            if self.stop:
                return
            self.wake.clear()
            time.sleep(0.005)  # let the finalizers running now finish: the handler then runs in ordinary code
            if not self.stop and _RECEIVED:
                os.kill(os.getpid(), _RECEIVED[-1])

    def close(self) -> None:
        self.stop = True
        self.wake.set()
        if self.thread is not None:
            self.thread.join(timeout=1.0)


_REDELIVERY = _Redelivery()


def _on_signal(signum: int, frame: Any) -> None:
    _RECEIVED.append(signum)
    if _REDELIVERY.in_hook:  # an exception raised here would be dropped as well: ask for one more delivery
        _REDELIVERY.request()
        return
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Terminated(signum)


def _install_signal_handlers() -> Callable[[], None]:
    """SIGTERM and SIGINT raise :class:`Terminated` / ``KeyboardInterrupt`` in the main thread; returns the undo.

    Python drops an exception raised where it cannot propagate -- inside ``__del__``, a weakref callback or a gc
    callback, which run at any moment, often during the seconds of imports on a cold start -- and prints only
    "Exception ignored ...".  The hook on those dropped exceptions has the signal delivered again (see
    :class:`_Redelivery`), so that it lands in ordinary code; :func:`main` also checks :data:`_RECEIVED` before
    reporting success."""
    global _REDELIVERY
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    _RECEIVED.clear()
    _REDELIVERY = _Redelivery()
    redelivery = _REDELIVERY
    old: dict[int, Any] = {}
    for sig in (signal.SIGTERM, signal.SIGINT):
        if signal.getsignal(sig) is signal.SIG_IGN:  # ignored by the parent (nohup, a background job): keep it so
            continue
        old[sig] = signal.signal(sig, _on_signal)
    prev_hook = sys.unraisablehook

    def hook(u: Any) -> None:
        # the whole body counts as "in the hook": a signal arriving while the previous hook prints another dropped
        # exception would otherwise raise here, be dropped in turn ("Exception ignored in sys.unraisablehook") and
        # leave the run going on to its end
        redelivery.in_hook = True
        try:
            if isinstance(u.exc_value, KeyboardInterrupt) and _RECEIVED:
                redelivery.request()
                return
            prev_hook(u)
        finally:
            redelivery.in_hook = False

    sys.unraisablehook = hook

    def undo() -> None:
        # held while the handlers are swapped back: a signal raising out of the join below would leave ours
        # installed; one that arrives meanwhile is delivered to the restored handler when unblocked
        signal.pthread_sigmask(signal.SIG_BLOCK, set(old))
        try:
            redelivery.close()  # before the old handlers are back: a late delivery must not meet SIG_DFL
            for sig, handler in old.items():
                signal.signal(sig, handler)
            sys.unraisablehook = prev_hook
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, set(old))

    return undo


def _signal_status(signum: int) -> int:
    print(
        "relnav: interrupted" if signum == signal.SIGINT else f"relnav: terminated by signal {signum}", file=sys.stderr
    )
    return 128 + signum


def main(argv: Sequence[str] | None = None) -> int:
    """Run a command; bad input -> one line ``relnav: error: ...`` and status 2, an internal error (a bug) ->
    ``relnav: internal error: <type>: <msg> (please report)`` and status 1, SIGINT/SIGTERM -> 130/143 with any
    output being written left as it was before."""
    undo = _install_signal_handlers()  # first: the imports below can take seconds
    try:
        return _main(argv)
    except KeyboardInterrupt as e:  # a second signal while the first (or an error) was being reported
        return 128 + (e.signum if isinstance(e, Terminated) else int(signal.SIGINT))
    finally:
        undo()


def _main(argv: Sequence[str] | None) -> int:
    import os
    import warnings

    _ARGV[:] = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt as e:
        return _signal_status(e.signum if isinstance(e, Terminated) else signal.SIGINT)
    old_show = warnings.showwarning

    def _show(message: Any, category: Any, filename: str, lineno: int, file: Any = None, line: Any = None) -> None:
        print(_line("relnav: warning: ", str(message)), file=sys.stderr)

    warnings.showwarning = _show
    try:
        require_extras(args)  # a missing optional extra is said before any work starts
        code = int(args.func(args) or 0)
        if _RECEIVED:  # a signal whose exception some code dropped: still not a success
            return _signal_status(_RECEIVED[-1])
        return code
    except RelnavError as e:
        print(_line("relnav: error: ", str(e)), file=sys.stderr)
        return EXIT_USAGE
    except OSError as e:
        print(_line("relnav: error: ", _os_error(e)), file=sys.stderr)
        return EXIT_USAGE
    except Terminated as e:
        return _signal_status(e.signum)
    except KeyboardInterrupt:
        return _signal_status(signal.SIGINT)
    except Exception as e:  # a bug, not bad input: say so, distinctly
        if os.environ.get("RELNAV_DEBUG"):
            raise
        suffix = " (please report; RELNAV_DEBUG=1 shows the traceback)"
        head = _line("relnav: internal error: ", f"{type(e).__name__}: {e}")
        if len(head) > MAX_LINE - len(suffix):
            head = head[: MAX_LINE - len(suffix) - 3] + "..."
        print(head + suffix, file=sys.stderr)
        return EXIT_INTERNAL
    finally:
        warnings.showwarning = old_show


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
