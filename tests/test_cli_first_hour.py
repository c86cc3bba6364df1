"""The command line and the pipeline on hostile values, signals, missing extras, logs without vision, outputs that
describe themselves and messages that help (docs/reliability.md)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import re
import runpy
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from relnav.cli import main
from relnav.errors import InputError

ROOT = Path(__file__).resolve().parent.parent
PX4 = ROOT / "tests" / "data" / "px4" / "sample.ulg"


def run(*argv: str) -> tuple[int, str, str]:
    """``relnav ARGV`` in this process; status, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(argv))
        except SystemExit as e:  # argparse's own exits (usage errors, --help)
            code = int(e.code or 0)
    return code, out.getvalue(), err.getvalue()


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("relnav: error: ") and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 3 s synchronous log (601 rows) and its truth."""
    d = tmp_path_factory.mktemp("small")
    (d / "s.toml").write_text('base = "paper-cascade"\nname = "s"\nduration = 3.0\n')
    assert (
        main(["simulate", "--scenario", str(d / "s.toml"), "-o", str(d / "in.csv"), "--truth", str(d / "truth.csv")])
        == 0
    )
    return d / "in.csv", d / "truth.csv"


@pytest.fixture(scope="module")
def log(small: tuple[Path, Path]):  # type: ignore[no-untyped-def]
    from relnav.io import read_log

    return read_log(small[0])


# ------------------------------------------------------------------------------------------ non-finite results


def test_non_finite_estimate_is_an_error_and_the_old_output_stays(
    small: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An observer run that overflows (k_R = 1e308, xi0 = 1e200 with bias estimation) must not be written as a
    result with exit 0: the check runs on the output whatever produced it."""
    import relnav.observers.offline as off

    src, _ = small
    out = tmp_path / "o.csv"
    out.write_text("previous\n")
    # through the CLI: the values the audit used (the observer may reject them itself; either way exit 2)
    code, _, err = run(
        "estimate", str(src), "-o", str(out), "--observer", "coupled", "--gain", "estimate_bias=true", "--xi0=1e200,0,0"
    )
    assert code == 2 and "xi0" in one_line(err)
    assert out.read_text() == "previous\n" and not (tmp_path / "o.csv.json").exists()
    # the pipeline's own check: a run whose estimate overflows from row 4 on
    real = off.run_offline

    def overflowing(*a, **k):  # type: ignore[no-untyped-def]
        h = real(*a, **k)
        xi = np.array(h.xi)
        xi[3:] = np.inf
        return dataclasses.replace(h, xi=xi)

    monkeypatch.setattr(off, "run_offline", overflowing)
    code, _, err = run("estimate", str(src), "-o", str(out), "--gain", "k_R=3")
    line = one_line(err)
    assert code == 2 and "not finite (xi)" in line and "output row 4" in line and "k_R=3" in line
    assert out.read_text() == "previous\n"
    from relnav.pipeline import estimate_log

    with pytest.raises(InputError, match="nothing was written"):
        estimate_log(src, out)
    assert out.read_text() == "previous\n"


@pytest.mark.parametrize("name", ["R0", "xi0", "v0"])
def test_complex_initial_values_are_rejected(log, name: str) -> None:  # type: ignore[no-untyped-def]
    from relnav.pipeline import estimate_log

    value = np.eye(3) * (1 + 1j) if name == "R0" else np.array([1 + 2j, 0, 0])
    with pytest.raises(InputError, match="real numbers") as e:
        estimate_log(log, **{name: value})
    assert e.value.where == name


@pytest.mark.parametrize(
    "kw,where",
    [
        ({"columns": 5}, "--columns"),
        ({"source": None}, "source"),
        ({"gains": "k_R=1"}, "gains"),
        ({"excitation_window": 1e308}, "--excitation"),
        ({"excitation_window": True}, "--excitation"),
        ({"max_delay": float("nan")}, "--max-delay"),
        ({"min_unobservable": -1.0}, "--min-unobservable"),
        ({"params": 5}, "params"),
        ({"truth": 5}, "truth"),
        ({"output": 5}, "output"),
        ({"time_unit": "h"}, "--time-unit"),
        ({"streaming": "yes"}, "streaming"),
        ({"gains": {"gate_reacquire": 10**30}}, "--gain"),
        ({"observer": 5}, "--observer"),
    ],
)
def test_estimate_log_arguments_are_typed_errors(log, kw: dict, where: str) -> None:  # type: ignore[no-untyped-def]
    from relnav.pipeline import estimate_log

    src = kw.pop("source", log)
    with pytest.raises(InputError) as e:
        estimate_log(src, **kw)
    assert e.value.where == where, str(e.value)


# ------------------------------------------------------------------------------------------ CLI values


@pytest.mark.parametrize(
    "argv,needle",
    [
        (("--excitation", "1e308"), "--excitation must be in (0, 1000000]"),
        (("--min-unobservable", "nan"), "--min-unobservable must be a number"),
        (("--max-delay", "1e308"), "--max-delay must be in [0, 1000000]"),
        (("--R0=1e308,0,0",), "norm must be at most 1000 rad"),
        (("--R0=1e308,0,0,0,1,0,0,0,1",), "not a rotation matrix"),
        (("--gain", "gate_reacquire=" + "9" * 30), "at most 18 digits"),
    ],
)
def test_out_of_range_estimate_options(
    small: tuple[Path, Path], tmp_path: Path, argv: tuple[str, ...], needle: str
) -> None:
    code, _, err = run("estimate", str(small[0]), "-o", str(tmp_path / "o.csv"), *argv)
    assert code == 2 and needle in one_line(err)
    assert not (tmp_path / "o.csv").exists()


@pytest.mark.parametrize(
    "argv,needle",
    [
        (("land", "--runs", str(10**20)), "runs must be >= 1 and <= 1000000"),
        (("land", "--workers", str(10**20)), "workers must be >= 1 and <= 1024"),
        (("reproduce", "--runs", str(10**20)), "runs must be >= 1 and <= 1000000"),
        (("reproduce", "--runs", "0"), "runs must be >= 1"),
        (("simulate", "-o", "x.csv", "--seed", "-1"), "seed must be >= 0"),
        (("bench", "--only", "roa", "--draws", str(10**20)), "draws must be >= 1"),
    ],
)
def test_out_of_range_counts(argv: tuple[str, ...], needle: str, tmp_path: Path) -> None:
    code, _, err = run(*argv)
    assert code == 2 and needle in one_line(err)


def test_help_states_the_bounds() -> None:
    _, out, _ = run("estimate", "--help")
    text = " ".join(out.split())
    assert "0 < WINDOW <= 1000000" in text and "norm at most 1000" in text and "at most 18 digits" in text
    _, out, _ = run("land", "--help")
    assert "1 to 1000000" in " ".join(out.split())


# ------------------------------------------------------------------------------------------ signals

_FINALIZER = r"""
import sys, time
import relnav.pipeline as P
from relnav.cli import main

real = P.estimate_log


class Slow:
    def __del__(self):
        open(sys.argv[1], "w").close()  # tell the test: inside a finalizer now
        t = time.monotonic()
        while time.monotonic() - t < 20:  # Python bytecode: the signal handler runs here, and its exception
            pass                          # is one Python drops ("Exception ignored in ... __del__")


def estimate_log(*a, **k):
    Slow()  # collected at once: its __del__ runs where an exception cannot propagate
    return real(*a, **k)


P.estimate_log = estimate_log
sys.exit(main(sys.argv[2:]))
"""


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.02)


def test_sigterm_inside_a_finalizer_is_not_swallowed(small: tuple[Path, Path], tmp_path: Path) -> None:
    """SIGTERM arriving while Python runs a finalizer (as happens during seconds of imports on a cold start) was
    dropped: the run finished, exited 0 and replaced the output.  Now the signal is delivered again."""
    out = tmp_path / "o.csv"
    out.write_text("previous\n")
    marker = tmp_path / "in-finalizer"
    p = subprocess.Popen(
        [sys.executable, "-c", _FINALIZER, str(marker), "estimate", str(small[0]), "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_for(marker, p)
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=120)
    finally:
        p.kill()
    assert p.returncode == 143, err
    assert "Exception ignored" not in err and "terminated by signal 15" in err
    assert out.read_text() == "previous\n" and not (tmp_path / "o.csv.json").exists()


def test_sigterm_during_start_up(small: tuple[Path, Path], tmp_path: Path) -> None:
    """SIGTERM at seeded times during the imports and the run of ``relnav estimate`` (the real entry point):
    terminated every time (143; -15 if it lands before main() has installed its handler, in the interpreter's own
    start-up), the previous output untouched, no "Exception ignored".  The delays end well before the write (the
    imports and the compiled code's load alone take longer)."""
    entry = r"""
import sys
import relnav.cli
sys.argv = ["relnav", *sys.argv[1:]]
sys.exit(relnav.cli.main())
"""
    delays = np.sort(np.random.default_rng(29).uniform(0.05, 1.2, size=4))
    out = tmp_path / "o.csv"
    for d in delays:
        out.write_text("previous\n")
        p = subprocess.Popen(
            [sys.executable, "-c", entry, "estimate", str(small[0]), "-o", str(out), "--excitation", "2"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            time.sleep(float(d))
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            _, err = p.communicate(timeout=120)
        finally:
            p.kill()
        if p.returncode == 0:  # finished before the signal (a fast machine): then the output is the new one
            assert out.read_text().startswith("t,"), err
            continue
        assert p.returncode in (143, -signal.SIGTERM), (d, p.returncode, err)
        assert "Exception ignored" not in err, err
        assert out.read_text() == "previous\n", d


# ------------------------------------------------------------------------------------------ missing extras


@pytest.mark.parametrize(
    "argv",
    [
        ("plot", "nope.csv"),
        ("sweep-plot", "no-such-dir"),
        ("land", "--runs", "1"),
        ("reproduce", "--runs", "1"),
        ("demo",),
    ],
)
def test_plotting_commands_without_matplotlib_stop_before_any_work(
    argv: tuple[str, ...], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import relnav.landing.montecarlo as lm
    import relnav.montecarlo as mc

    def no_work(*a: object, **k: object) -> None:
        raise AssertionError("work started")

    monkeypatch.setattr(lm, "run_campaign", no_work)
    monkeypatch.setattr(mc, "run_montecarlo", no_work)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    monkeypatch.chdir(tmp_path)
    code, _, err = run(*argv)
    line = one_line(err)
    assert code == 2 and f"relnav {argv[0]} needs matplotlib: pip install 'relnav[plot]'" in line
    assert list(tmp_path.iterdir()) == []  # no output folder made
    if argv[0] in ("land", "reproduce"):
        code, _, err = run(*argv, "--no-plot", "--out", str(tmp_path / "o"), "--scenario", "nope")
        assert code == 2 and "needs matplotlib" not in err  # --no-plot: no figures, no need


def test_land_without_matplotlib_through_the_entry_point(tmp_path: Path) -> None:
    code = "import sys; sys.modules['matplotlib'] = None; from relnav.cli import main; sys.exit(main())"
    p = subprocess.run(
        [sys.executable, "-c", code, "land", "--runs", "2", "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2 and "relnav land needs matplotlib" in one_line(p.stderr) and "--no-plot" in p.stderr
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------------------ logs without vision


def test_a_log_without_vision_says_so(log, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from relnav.io import write_log
    from relnav.pipeline import estimate_log

    blind = dataclasses.replace(log, bearing=np.full_like(log.bearing, np.nan), normal=np.full_like(log.normal, np.nan))
    path = tmp_path / "blind.csv"
    write_log(path, blind)
    code, out, err = run("estimate", str(path), "-o", str(tmp_path / "o.parquet"))
    assert code == 0  # an IMU-only replay is legitimate: said plainly, not refused
    first = err.splitlines()[0]
    assert first.startswith("relnav: warning: no vision in blind.csv: 0 bearings and 0 normals")
    assert "dead reckoning" in first and "docs/io.md" in first
    meta = json.loads((tmp_path / "o.parquet.json").read_text())
    assert meta["vision"] == {"bearings": 0, "normals": 0, "dead_reckoning": True}
    res = estimate_log(blind)
    assert res.dead_reckoning and "no vision in the Log" in res.warnings[0]
    assert not estimate_log(log).dead_reckoning


def test_the_px4_sample_without_vision_points_at_the_map(tmp_path: Path) -> None:
    pytest.importorskip("pyulog")
    code, out, err = run("estimate", str(PX4), "-o", str(tmp_path / "o.csv"))
    assert code == 0 and "0 bearings, 0 normals" in out
    line = next(x for x in err.splitlines() if "no vision" in x)
    assert "no vision in sample.ulg" in line and "dead reckoning" in line and "--map" in line
    assert "docs/logs.md" in line


# ------------------------------------------------------------------------------------------ outputs describe themselves


def test_parquet_and_sidecar_describe_the_output(small: tuple[Path, Path], tmp_path: Path) -> None:
    pq = pytest.importorskip("pyarrow.parquet")
    src, _ = small
    out = tmp_path / "o.parquet"
    assert (
        main(
            [
                "estimate",
                str(src),
                "-o",
                str(out),
                "--observer",
                "coupled",
                "--gain",
                "k_R=3",
                "--columns",
                "cov,health",
            ]
        )
        == 0
    )
    meta = json.loads(pq.read_schema(out).metadata[b"relnav"])
    from relnav import __version__
    from relnav.io import read_columns

    cols = read_columns(out)
    assert set(meta["units"]) == set(cols) and "?" not in meta["units"].values()
    assert meta["units"]["xi_x"].startswith("m") and meta["units"]["t"] == "s"
    assert meta["observer"] == "coupled" and meta["params"]["k_R"] == 3.0 and meta["relnav_version"] == __version__
    assert meta["input"] == str(src) and meta["rows"] == len(cols["t"])
    assert json.loads((tmp_path / "o.parquet.json").read_text()) == meta
    # the same run gives the same file (no time stamp in the description)
    first = out.read_bytes()
    assert (
        main(
            [
                "estimate",
                str(src),
                "-o",
                str(out),
                "--observer",
                "coupled",
                "--gain",
                "k_R=3",
                "--columns",
                "cov,health",
            ]
        )
        == 0
    )
    assert out.read_bytes() == first


def test_mcap_has_metadata_and_every_status_field(small: tuple[Path, Path], tmp_path: Path) -> None:
    pytest.importorskip("mcap")
    from mcap.reader import make_reader

    out = tmp_path / "o.mcap"
    assert main(["estimate", str(small[0]), "-o", str(out)]) == 0
    with out.open("rb") as f:
        r = make_reader(f)
        meta = {m.name: m.metadata for m in r.iter_metadata()}
    with out.open("rb") as f:
        health = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/relnav/health"])]
    d = json.loads(meta["relnav"]["relnav"])
    assert d["observer"] == "cascade" and "units" in d and d["input"] == str(small[0])
    need = {
        "valid",
        "sigma_position",
        "dt_bearing",
        "dt_normal",
        "nis_bearing",
        "nis_normal",
        "fused_bearing",
        "fused_normal",
        "n_fused_bearing",
        "n_fused_normal",
        "rejected",
        "P_xi_x",
        "P_v_z",
        "v_x",
    }
    assert need <= set(health[-1]), set(health[-1])
    assert health[-1]["n_fused_bearing"] == sum(h["fused_bearing"] for h in health) > 0


def test_reproduce_summary_has_labelled_percentiles(tmp_path: Path) -> None:
    toml = tmp_path / "tiny.toml"
    toml.write_text('base = "paper-cascade"\nname = "tiny"\nduration = 2.0\nruns = 2\n')
    assert main(["reproduce", "--scenario", str(toml), "--out", str(tmp_path), "--workers", "1", "--no-plot"]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["summary_format"] == 2
    sc = s["scenarios"][0]
    assert set(sc["final_error"]["position"]) == {"p5", "p50", "p95"} and "final_error_p5_p50_p95" not in sc
    fe = sc["final_error"]["position"]
    assert fe["p5"] <= fe["p50"] <= fe["p95"]
    assert sc["convergence_time_s"] is None or set(sc["convergence_time_s"]) == {"p5", "p50", "p95"}


def test_land_summary_labels() -> None:
    from relnav.landing.command import labelled_summary

    s = {
        "runs": 2,
        "touchdown": {"position_error_m": [0.1, 0.2, 0.3], "vertical_speed_mps": None},
        "time_to_land_s": [10.0, 12.0, 15.0],
    }
    out = labelled_summary(s)
    assert out["touchdown"] == {"position_error_m": {"p5": 0.1, "p50": 0.2, "p95": 0.3}, "vertical_speed_mps": None}
    assert out["time_to_land_s"] == {"p5": 10.0, "p50": 12.0, "p95": 15.0} and out["summary_format"] == 2
    assert s["time_to_land_s"] == [10.0, 12.0, 15.0]  # the in-memory summary is left as it was


def test_plot_has_title_error_panels_and_health_values(
    small: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    plt = pytest.importorskip("matplotlib.pyplot")
    src, truth = small
    out = tmp_path / "o.parquet"
    assert main(["estimate", str(src), "-o", str(out), "--columns", "cov,health"]) == 0
    figs = []
    monkeypatch.setattr(plt, "close", lambda fig=None: figs.append(fig))
    code, _, err = run("plot", str(out), "--truth", str(truth), "-o", str(tmp_path / "f.png"))
    assert code == 0, err
    fig = figs[-1]
    title = fig._suptitle.get_text()
    assert "cascade observer" in title and "input in.csv" in title and "relnav " in title
    titles = [ax.get_title() for ax in fig.axes]
    assert any("position error per axis" in x for x in titles) and any("attitude error" in x for x in titles)
    pos = next(ax for ax in fig.axes if "position error per axis" in ax.get_title())
    assert any(str(h.get_label()).startswith("±3√P x") for h in pos.get_lines())
    health = next(ax for ax in fig.axes if ax.get_title().startswith("health"))
    labels = [t.get_text() for t in health.get_yticklabels()]
    assert any(re.fullmatch(r"valid: \d+ %", x) for x in labels) and "fused:" in health.get_title()
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"
    plt.close("all")


def test_error_figure_floor_shows_a_converged_normal_error() -> None:
    """paper-coupled's normal error reaches round-off within 8 s (1e-32, then 1e-260): its panel must show the
    curve on every second of the run, at the round-off floor, not below the axis."""
    pytest.importorskip("matplotlib")
    from types import SimpleNamespace

    from relnav.plot import plot_errors

    t = np.linspace(0.0, 60.0, 601)
    decay = {
        "normal": 10.0 ** (-t * 4.4),
        "attitude": 10.0 ** (-t / 3),
        "position": 10.0 ** (-t / 6),
        "velocity": 10.0 ** (-t / 6),
    }
    res = SimpleNamespace(
        t=t,
        runs=3,
        scenario=SimpleNamespace(name="x", observer="coupled"),
        bands=lambda name, q=(5, 50, 95): np.stack([decay[name] / 2, decay[name], decay[name] * 2]),
    )
    fig = plot_errors(res)
    ax = fig.axes[0]
    lo, hi = ax.get_ylim()
    median = ax.get_lines()[0].get_ydata()
    assert np.all((median >= lo) & (median <= hi))  # visible on all 60 s
    assert lo < 1e-31


# ------------------------------------------------------------------------------------------ messages


def test_unknown_gain_suggests_and_lists_every_name(small: tuple[Path, Path], tmp_path: Path, log) -> None:  # type: ignore[no-untyped-def]
    import dataclasses as dc

    from relnav.observers.params import ObserverParams
    from relnav.pipeline import estimate_log

    names = [f.name for f in dc.fields(ObserverParams)]
    code, _, err = run("estimate", str(small[0]), "-o", str(tmp_path / "o.csv"), "--gain", "k_r=2")
    line = one_line(err)
    assert code == 2 and "did you mean 'k_R'?" in line
    assert all(re.search(rf"\b{n}\b", line.split("known: ", 1)[1]) for n in names)  # the whole list, uncut
    with pytest.raises(InputError, match=r"did you mean 'gate_chi2'\?"):
        estimate_log(log, gains={"gate_chi": 3.0})


def test_negative_value_without_equals_says_how(small: tuple[Path, Path], tmp_path: Path) -> None:
    code, _, err = run("estimate", str(small[0]), "-o", str(tmp_path / "o.csv"), "--xi0", "-1,2,3")
    assert code == 2 and "a value starting with '-' needs '=': --xi0=-1,2,3" in one_line(err)
    code, _, err = run("estimate", str(small[0]), "-o", str(tmp_path / "o.csv"), "--v0", "-0.5,0,0")
    assert "--v0=-0.5,0,0" in one_line(err)


def test_scenarios_lists_the_landing_scenarios_too() -> None:
    from relnav.landing.scenarios import BUILTIN as LANDING
    from relnav.sim.scenarios import BUILTIN

    code, out, _ = run("scenarios")
    assert code == 0 and all(n in out for n in [*BUILTIN, *LANDING]) and "relnav land" in out


def test_every_subcommand_help_has_an_example() -> None:
    from relnav.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, __import__("argparse")._SubParsersAction))
    for name in sub.choices:
        code, out, _ = run(name, "--help")
        assert code == 0 and "examples:" in out, name
        example = out.split("examples:", 1)[1]
        assert f"relnav {name}" in example, name


def test_examples_folder_holds_what_the_readme_names(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from relnav.logs.map import load_map
    from relnav.sweep.spec import load_spec

    m = load_map(ROOT / "examples" / "log_map.toml")
    assert m.vision.kind == "pad_pose" and m.uav_imu.source
    spec = load_spec(ROOT / "examples" / "sweep.toml")
    assert spec is not None
    monkeypatch.chdir(tmp_path)
    runpy.run_path(str(ROOT / "examples" / "streaming.py"), run_name="__main__")
    assert "position error" in capsys.readouterr().out


def _readme_library_snippet() -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Library", 1)[1]
    m = re.search(r"```python\n(.*?)```", section, re.S)
    assert m is not None
    return m.group(1)


def test_readme_library_snippet_runs_as_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    code = _readme_library_snippet()
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {"__name__": "__readme__"})
    assert capsys.readouterr().out.strip()
