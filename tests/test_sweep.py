"""relnav sweep: spec parser, Dask runner, determinism across workers, Parquet results, resume."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("pyarrow", reason="relnav sweep needs the 'sweep' extra")
pytest.importorskip("dask.distributed", reason="relnav sweep needs the 'sweep' extra")

from relnav.cli import main
from relnav.errors import ConfigError
from relnav.montecarlo import run_montecarlo, run_seed
from relnav.sweep import engine
from relnav.sweep.engine import make_tasks, read_results, run_sweep
from relnav.sweep.spec import load_spec, parse_spec

SPEC = {
    "base": "paper-coupled",
    "runs": 3,
    "seed": 31,
    "duration": 2.0,
    "chunk": 2,
    "grid": {"gains.k_R": [1.5, 3.0], "sensors.bearing_noise": [0.0, 0.004]},
}
SAME = [
    "point",
    "gains.k_R",
    "sensors.bearing_noise",
    "run",
    "seed",
    "initial_attitude_error_deg",
    "attitude_error_deg",
    "position_error_m",
    "velocity_error_mps",
    "converged",
    "convergence_time_s",
]


def _write(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# ------------------------------------------------------------------------------------------------ parser


def test_spec_expands_the_grid_in_order_and_validates_every_point() -> None:
    s = parse_spec(SPEC)
    assert s.keys == ["gains.k_R", "sensors.bearing_noise"]
    assert s.points == tuple({"gains.k_R": k, "sensors.bearing_noise": b} for k in (1.5, 3.0) for b in (0.0, 0.004))
    assert s.base.duration == 2.0 and s.base.seed == 31
    sc = s.scenario(3)
    assert sc.params().k_R == 3.0 and sc.sensors.bearing_noise == 0.004
    tasks = make_tasks(s)  # 3 runs in chunks of 2: two tasks per point
    assert [(t.point, t.start, t.stop) for t in tasks[:2]] == [(0, 0, 2), (0, 2, 3)] and len(tasks) == 8
    assert len({t.id for t in tasks}) == 8
    assert parse_spec({**SPEC, "grid": {"gains.k_R": [1, 2.5]}}).grid["gains.k_R"] == [1.0, 2.5]  # one type


@pytest.mark.parametrize(
    "text, key",
    [
        ('base = "paper-coupled"\nrunz = 3\n', "runz"),
        ('base = "paper-coupled"\n[grid]\n"gains.k_RR" = [1.0]\n', "gains.k_RR"),
        ('base = "paper-coupled"\n[grid]\n"sensors.bearing_nois" = [0.0]\n', "sensors.bearing_nois"),
        ('base = "paper-coupled"\n[grid]\n"sensors.bearing_noise" = ["a"]\n', "sensors.bearing_noise"),
        ('base = "paper-coupled"\n[grid]\n"gains.k_R" = []\n', "grid.gains.k_R"),
        ('base = "paper-coupled"\n[random]\nn = 4\n"gains.D" = [5.0, 1.0]\n', "random.gains.D"),
        ('base = "paper-coupled"\n[random]\nn = 4\nmethod = "halton"\n"gains.D" = [1.0, 5.0]\n', "random.method"),
        ('base = "paper-coupled"\nestimator = "ukf"\n', "estimator"),
        ("runs = 3\n", "base"),
    ],
)
def test_bad_keys_are_one_line_errors_naming_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, key: str
) -> None:
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_spec(p)
    assert key in str(e.value)
    assert main(["sweep", str(p), "--out", str(tmp_path / "o"), "--scheduler", "synchronous"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("relnav: error:") and err.count("\n") == 1 and key in err
    assert not (tmp_path / "o").exists()  # nothing written for a bad spec


def test_workers_and_scheduler_are_exclusive(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = _write(tmp_path, 'base = "paper-coupled"\n')
    with pytest.raises(SystemExit) as e:
        main(["sweep", str(p), "--out", str(tmp_path / "o"), "--workers", "2", "--scheduler", "tcp://x:1"])
    assert e.value.code == 2 and "not allowed" in capsys.readouterr().err


def test_random_design_is_seeded_inside_its_ranges_and_a_product_with_the_grid() -> None:
    raw = {
        **SPEC,
        "grid": {"gains.k_R": [1.5, 3.0]},
        "random": {"n": 8, "method": "lhs", "gains.D": [10.0, 80.0], "sensors.normal_noise": [1e-4, 1e-2, "log"]},
    }
    a, b = parse_spec(raw), parse_spec(raw)
    assert a.points == b.points and len(a.points) == 16
    assert a.points != parse_spec({**raw, "seed": 32}).points
    D = np.array([p["gains.D"] for p in a.points[:8]])
    nn = np.array([p["sensors.normal_noise"] for p in a.points[:8]])
    assert np.all((D >= 10) & (D <= 80)) and np.all((nn >= 1e-4) & (nn <= 1e-2))
    # Latin hypercube: exactly one point in each of the n equal strata of every axis
    assert sorted(np.floor((D - 10) / 70 * 8).astype(int)) == list(range(8))
    assert sorted(np.floor(np.log(nn / 1e-4) / np.log(100) * 8).astype(int)) == list(range(8))
    assert [p["gains.D"] for p in a.points[8:]] == list(D)  # the same design under each grid value
    s = parse_spec({**SPEC, "grid": {}, "random": {"n": 16, "gains.D": [10.0, 80.0]}})  # scrambled Sobol
    assert len({p["gains.D"] for p in s.points}) == 16


# ------------------------------------------------------------------------------------------------ runner


def test_one_point_sweep_reproduces_relnav_reproduce_run_for_run(tmp_path: Path) -> None:
    ship = str(Path(__file__).resolve().parents[1] / "examples" / "ship_deck.toml")  # noisy: per-run sensors
    spec = parse_spec({"base": ship, "runs": 4, "seed": 5, "duration": 2.0, "chunk": 3})
    run_sweep(spec, tmp_path / "s", scheduler="synchronous", log=None)
    df = read_results(tmp_path / "s")
    mc = run_montecarlo(spec.base, runs=4, seed=5, workers=1, progress=False)
    assert np.array_equal(df["attitude_error_deg"], mc.attitude_deg[-1])
    assert np.array_equal(df["position_error_m"], mc.errors["position"][-1])
    assert np.array_equal(df["convergence_time_s"], mc.convergence_time, equal_nan=True)
    assert list(df["seed"]) == [run_seed(5, r) for r in range(4)] == list(mc.run_seeds)
    assert df["attitude_error_deg"].nunique() == 4


def test_results_identical_on_one_and_two_workers_of_a_real_dask_cluster(tmp_path: Path) -> None:
    distributed = pytest.importorskip("dask.distributed")
    spec = parse_spec(SPEC)
    run_sweep(spec, tmp_path / "serial", scheduler="synchronous", log=None)
    ref = read_results(tmp_path / "serial")
    assert len(ref) == 12 and ref.groupby("point").size().tolist() == [3, 3, 3, 3]
    assert ref["seed"].nunique() == 3  # the seed depends on the run index only (common random numbers)
    for n in (1, 2):
        with distributed.LocalCluster(
            n_workers=n, threads_per_worker=1, processes=False, dashboard_address=":0"
        ) as cluster:
            rep = run_sweep(spec, tmp_path / f"w{n}", scheduler=cluster.scheduler_address, log=None)
        assert rep.ran == 8 and rep.skipped == 0
        got = read_results(tmp_path / f"w{n}")
        pd.testing.assert_frame_equal(got[SAME], ref[SAME], check_exact=True)
    # readable as a plain Parquet dataset, one row per run
    raw = pd.read_parquet(str(tmp_path / "w2" / "results"))
    assert len(raw) == 12 and not raw.duplicated(["point", "run"]).any()
    # noise gives per-run spread where there is noise, none where the IMUs and vision are exact... except the
    # initial estimate, which differs by run in both: compare the same run across the two noise levels instead
    a = ref[ref["sensors.bearing_noise"] == 0.0]["position_error_m"].to_numpy()
    b = ref[ref["sensors.bearing_noise"] == 0.004]["position_error_m"].to_numpy()
    assert not np.array_equal(a, b)


def test_resume_skips_finished_tasks_and_writes_no_duplicates(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    spec = parse_spec(SPEC)
    out = tmp_path / "s"
    calls = []
    real = engine.run_task

    def interrupted(*a: object) -> object:  # Ctrl-C during the fourth task
        calls.append(a)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(*a)

    monkeypatch.setattr(engine, "run_task", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, out, scheduler="synchronous", log=None)
    files = sorted((out / "results").glob("*"))
    assert len(files) == 3 and all(f.name.startswith("part-") for f in files)  # finished ones kept, no temp file
    monkeypatch.setattr(engine, "run_task", real)
    rep = run_sweep(spec, out, scheduler="synchronous", log=None)
    assert (rep.skipped, rep.ran) == (3, 5)
    df = read_results(out)
    assert len(df) == 12 and not df.duplicated(["point", "run"]).any()
    ref = tmp_path / "ref"
    run_sweep(spec, ref, scheduler="synchronous", log=None)
    pd.testing.assert_frame_equal(df[SAME], read_results(ref)[SAME], check_exact=True)
    rep = run_sweep(spec, out, scheduler="synchronous", log=None)  # all done: nothing to run
    assert (rep.skipped, rep.ran) == (8, 0) and len(read_results(out)) == 12


def test_a_different_spec_into_the_same_dir_is_an_error_naming_the_difference(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = parse_spec({**SPEC, "grid": {"gains.k_R": [1.5]}, "runs": 1})
    run_sweep(spec, tmp_path / "s", scheduler="synchronous", log=None)
    with pytest.raises(ConfigError, match=r"runs: 1 before, 2 now"):
        run_sweep(
            parse_spec({**SPEC, "grid": {"gains.k_R": [1.5]}, "runs": 2}),
            tmp_path / "s",
            scheduler="synchronous",
            log=None,
        )
    with pytest.raises(ConfigError, match=r"grid.gains.k_R: \[1.5\] before, \[1.5, 3.0\] now"):
        run_sweep(
            parse_spec({**SPEC, "grid": {"gains.k_R": [1.5, 3.0]}, "runs": 1}),
            tmp_path / "s",
            scheduler="synchronous",
            log=None,
        )
    p = _write(tmp_path, 'base = "paper-coupled"\nruns = 1\nduration = 3.0\n[grid]\n"gains.k_R" = [1.5]\n')
    capsys.readouterr()
    assert main(["sweep", str(p), "--out", str(tmp_path / "s"), "--scheduler", "synchronous"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "base.duration: 2.0 before, 3.0 now" in err
    assert len(read_results(tmp_path / "s")) == 1  # untouched


def test_cli_sweep_then_sweep_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    p = _write(
        tmp_path,
        'base = "paper-cascade"\nruns = 2\nseed = 1\nduration = 1.0\n'
        '[grid]\n"gains.k_R" = [1.0, 2.5]\n"sensors.normal_noise" = [0.0, 0.01]\n',
    )
    assert main(["sweep", str(p), "--out", str(tmp_path / "o"), "--scheduler", "synchronous", "--no-progress"]) == 0
    man = json.loads((tmp_path / "o" / "sweep.json").read_text())
    assert man["keys"] == ["gains.k_R", "sensors.normal_noise"] and len(man["points"]) == 4
    assert main(["sweep-plot", str(tmp_path / "o")]) == 0
    pngs = sorted((tmp_path / "o" / "plots").glob("*.png"))
    assert {q.stem for q in pngs} == set(engine.METRICS) and all(q.stat().st_size > 5000 for q in pngs)
    assert main(["sweep-plot", str(tmp_path / "nothing")]) == 2


# ------------------------------------------------------------------------------------------------ damaged directories

SMALL = {"base": "paper-cascade", "runs": 2, "seed": 3, "duration": 1.0, "chunk": 1, "grid": {"gains.k_R": [1.0, 2.5]}}
SMALL_SAME = [c for c in SAME if c != "sensors.bearing_noise"]  # every column but the wall time


def _flip(path: Path, seed: int) -> None:
    """Flip one seeded bit in the values of a column (the last bytes of its chunk: its data page's payload)."""
    import pyarrow.parquet as pq
    import random

    c = pq.ParquetFile(path).metadata.row_group(0).column(5)  # attitude_error_deg
    end = (c.dictionary_page_offset or c.data_page_offset) + c.total_compressed_size
    raw = bytearray(path.read_bytes())
    r = random.Random(seed)
    raw[end - 1 - r.randrange(4)] ^= 1 << r.randrange(8)
    path.write_bytes(bytes(raw))


def test_resume_moves_damaged_part_files_aside_and_reruns_their_tasks(tmp_path: Path) -> None:
    spec = parse_spec(SMALL)
    out = tmp_path / "s"
    run_sweep(spec, out, scheduler="synchronous", log=None)
    ref = read_results(out)
    parts = sorted((out / "results").glob("part-*.parquet"))
    assert len(parts) == 4
    with open(parts[0], "r+b") as f:  # a kill during a copy: the footer is gone
        f.truncate(300)
    _flip(parts[2], 11)  # a page that fails its checksum
    with pytest.raises(ConfigError, match=r"part-p000000-r0000000.parquet: damaged result file"):
        read_results(out)
    with pytest.warns(UserWarning, match=r"2 damaged result files moved to .*damaged and their tasks run again"):
        rep = run_sweep(spec, out, scheduler="synchronous", log=None)
    assert (rep.skipped, rep.ran) == (2, 2)  # before: "4 already done", the damaged ones never rerun
    assert sorted(p.name for p in (out / "damaged").iterdir()) == [parts[0].name, parts[2].name]
    pd.testing.assert_frame_equal(read_results(out)[SMALL_SAME], ref[SMALL_SAME], check_exact=True)


@pytest.mark.parametrize("damage", ["truncated part", "flipped part", "not JSON", "JSON list", "no keys", "latin-1"])
def test_sweep_plot_on_a_damaged_directory_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], damage: str
) -> None:
    pytest.importorskip("matplotlib")
    out = tmp_path / "s"
    run_sweep(parse_spec(SMALL), out, scheduler="synchronous", log=None)
    man = out / "sweep.json"
    part = sorted((out / "results").glob("part-*.parquet"))[1]
    if damage == "truncated part":
        part.write_bytes(part.read_bytes()[:-20])
    elif damage == "flipped part":
        _flip(part, 5)
    else:
        man.write_bytes(
            {
                "not JSON": b'{"spec": 3',
                "JSON list": b"[1, 2]",
                "no keys": b'{"spec": {"grid": {}}}',
                "latin-1": '{"spec": "caf\xe9"}'.encode("latin-1"),
            }[damage]
        )
    capsys.readouterr()
    assert main(["sweep-plot", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("relnav: error: "), err
    assert (part.name if "part" in damage else "sweep.json") in err
    assert not (out / "plots").exists() or not any((out / "plots").iterdir())


def test_dashboard_is_opt_in_and_local_only(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import importlib.util

    p = _write(tmp_path, 'base = "paper-cascade"\nruns = 1\nduration = 1.0\n')
    for extra, says in (
        (["--scheduler", "tcp://127.0.0.1:1"], "applies to the local cluster only"),
        (["--scheduler", "synchronous"], "applies to the local cluster only"),
    ) + (((["--workers", "1"], "needs bokeh"),) if importlib.util.find_spec("bokeh") is None else ()):
        capsys.readouterr()
        assert main(["sweep", str(p), "--out", str(tmp_path / "o"), "--dashboard", *extra]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--dashboard" in err and says in err, err
        assert not (tmp_path / "o").exists()  # refused before anything is written


_SLOW = 'base = "paper-cascade"\nruns = 400\nseed = 1\nduration = 10.0\nchunk = 2\n[grid]\n"gains.k_R" = [1.0, 2.5]\n'


def _stderr_lines(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if not ln.startswith("compiling the observer kernel")]


def _listening(pids: set[int]) -> set[str]:
    import psutil

    return {c.laddr.ip for c in psutil.net_connections("inet") if c.status == "LISTEN" and c.pid in pids}


def test_sigint_during_a_local_sweep_is_one_line_keeps_finished_tasks_and_listens_on_loopback(tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    import psutil
    import pyarrow.parquet as pq

    spec = _write(tmp_path, _SLOW)
    env = {**os.environ, "PYTHONPATH": str(Path(engine.__file__).parents[2])}
    cmd = [
        sys.executable,
        "-c",
        "import sys; from relnav.cli import main; sys.exit(main(sys.argv[1:]))",
        "sweep",
        str(spec),
        "--workers",
        "1",
        "--no-progress",
        "--out",
    ]
    # 1) Ctrl-C early (imports, cluster start-up): one line, status 130 (before: 28 lines of Dask tracebacks)
    p = subprocess.Popen(
        [*cmd, str(tmp_path / "early")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    )
    time.sleep(2.0)
    os.killpg(p.pid, signal.SIGINT)  # to the whole group, as a terminal does
    out, err = p.communicate(timeout=90)
    assert p.returncode == 130 and _stderr_lines(err) == ["relnav: interrupted"], err
    # 2) Ctrl-C once tasks are finishing: the same line, the finished tasks kept, nothing listening beyond 127.0.0.1
    results = tmp_path / "mid" / "results"
    p = subprocess.Popen(
        [*cmd, str(tmp_path / "mid")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    )
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and not (results.exists() and any(results.glob("part-*.parquet"))):
        time.sleep(0.1)
    me = psutil.Process(p.pid)
    ips = _listening({me.pid, *(c.pid for c in me.children(recursive=True))})
    os.killpg(p.pid, signal.SIGINT)
    out, err = p.communicate(timeout=90)
    assert p.returncode == 130 and _stderr_lines(err) == ["relnav: interrupted"], err
    assert ips and ips <= {"127.0.0.1"}, ips  # before: the dashboard on 0.0.0.0
    kept = sorted(results.glob("part-*.parquet"))
    assert kept and f"{len(kept)} of 400 tasks are finished and kept" in out
    assert all(pq.read_table(f, page_checksum_verification=True).num_rows == 2 for f in kept)
    assert not list(results.glob(".part-*"))
