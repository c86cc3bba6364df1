"""The command line: end to end, and every bad-input case exits 2 with one readable line."""

from __future__ import annotations

import contextlib
import csv
import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from relnav.cli import main
from relnav.io import read_table


def run(*argv: str) -> tuple[int, str, str]:
    """``relnav ARGV`` in this process (fast); status, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(argv))
        except SystemExit as e:  # argparse's own exits (usage errors, --help, --version)
            code = int(e.code or 0)
    return code, out.getvalue(), err.getvalue()


def run_process(*argv: str) -> tuple[int, str, str]:
    """``python -m relnav.cli ARGV`` in a new process: the real entry point."""
    p = subprocess.run([sys.executable, "-m", "relnav.cli", *argv], capture_output=True, text=True, timeout=300)
    return p.returncode, p.stdout, p.stderr


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("sim")
    toml = d / "short.toml"
    toml.write_text('base = "paper-cascade"\nname = "short"\nduration = 40.0\n')
    assert main(["simulate", "--scenario", str(toml), "-o", str(d / "in.csv"), "--truth", str(d / "truth.csv")]) == 0
    return d / "in.csv", d / "truth.csv"


def _rows(path: Path) -> tuple[list[str], list[list[str]]]:
    with path.open() as f:
        r = list(csv.reader(f))
    return r[0], r[1:]


def _write(path: Path, header: list[str], rows: list[list[str]]) -> Path:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    return path


def test_estimate_end_to_end_converges(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    src, truth = simulated
    out = tmp_path / "out.csv"
    assert main(["estimate", str(src), "-o", str(out), "--columns", "cov"]) == 0
    header, est = read_table(out)
    _, tru = read_table(truth)
    assert header[:10] == ["t"] + [f"R_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]
    assert {"xi_x", "v_z", "valid", "P_xi_x", "P_v_z"} <= set(header)
    assert est.shape[0] == tru.shape[0]
    # initialised from the measurements (zero yaw, 5 m), the estimate converges within 40 s
    col = {c: i for i, c in enumerate(header)}
    xi = est[-1, [col["xi_x"], col["xi_y"], col["xi_z"]]]
    assert np.linalg.norm(xi - tru[-1, 10:13]) < 0.05
    R = est[-1, 1:10].reshape(3, 3)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_columns_in_any_order(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    src, _ = simulated
    header, rows = _rows(src)
    perm = list(reversed(range(len(header))))
    shuffled = _write(tmp_path / "shuf.csv", [header[i] for i in perm], [[r[i] for i in perm] for r in rows[:400]])
    straight = _write(tmp_path / "straight.csv", header, rows[:400])
    assert main(["estimate", str(shuffled), "-o", str(tmp_path / "a.csv")]) == 0
    assert main(["estimate", str(straight), "-o", str(tmp_path / "b.csv")]) == 0
    assert np.array_equal(read_table(tmp_path / "a.csv")[1], read_table(tmp_path / "b.csv")[1], equal_nan=True)


def _corrupt(src: Path, tmp_path: Path, column: str, row: int, value: str) -> Path:
    header, rows = _rows(src)
    rows = [list(r) for r in rows[:200]]
    rows[row - 2][header.index(column)] = value
    return _write(tmp_path / "bad.csv", header, rows)


@pytest.mark.parametrize(
    "column,value,expect",
    [
        ("omega_B_x", "nan", "row 7, column omega_B_x"),
        ("a_T_z", "inf", "row 7, column a_T_z"),
        ("a_B_y", "abc", "row 7, column a_B_y: not a number"),
        ("t", "0.0", "row 7, column t"),
        ("bearing_x", "5.0", "row 7, column bearing_x"),
    ],
)
def test_bad_cells_exit_2_with_row_and_column(
    simulated: tuple[Path, Path], tmp_path: Path, column: str, value: str, expect: str
) -> None:
    src, _ = simulated
    header, rows = _rows(src)
    if column == "bearing_x":  # a vision row: index 2 + 4k holds a vision sample (50 Hz of 200 Hz)
        row = next(i + 2 for i, r in enumerate(rows) if r[header.index("bearing_x")] and i + 2 >= 7)
        expect = f"row {row}, column bearing_x"
    else:
        row = 7
    bad = _corrupt(src, tmp_path, column, row, value)
    code, out, err = run("estimate", str(bad), "-o", str(tmp_path / "o.csv"))
    assert code == 2
    assert expect in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_zero_length_normal_is_rejected(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    src, _ = simulated
    header, rows = _rows(src)
    rows = [list(r) for r in rows[:100]]
    i = next(k for k, r in enumerate(rows) if r[header.index("normal_x")])
    for a in "xyz":
        rows[i][header.index(f"normal_{a}")] = "0"
    code, _, err = run("estimate", str(_write(tmp_path / "z.csv", header, rows)), "-o", str(tmp_path / "o.csv"))
    assert code == 2 and f"row {i + 2}, column normal_x" in err and "length 0" in err


def test_gap_beyond_limit(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    src, _ = simulated
    header, rows = _rows(src)
    rows = [list(r) for r in rows[:100]]
    for r in rows[50:]:
        r[0] = repr(float(r[0]) + 2.0)
    code, _, err = run("estimate", str(_write(tmp_path / "g.csv", header, rows)), "-o", str(tmp_path / "o.csv"))
    assert code == 2 and "row 52, column t" in err and "gap" in err


@pytest.mark.parametrize(
    "content,expect",
    [
        ("", "empty file"),
        ("t,omega_B_x\n0,1\n", "missing column"),
        (
            "t,omega_B_x,omega_B_y,omega_B_z,a_B_x,a_B_y,a_B_z,omega_T_x,omega_T_y,omega_T_z,a_T_x,a_T_y,a_T_z\n",
            "no data rows",
        ),
    ],
)
def test_malformed_files(tmp_path: Path, content: str, expect: str) -> None:
    p = tmp_path / "m.csv"
    p.write_text(content)
    code, _, err = run("estimate", str(p), "-o", str(tmp_path / "o.csv"))
    assert code == 2 and expect in err and len(err.strip().splitlines()) == 1


def test_missing_file_and_bad_options(tmp_path: Path, simulated: tuple[Path, Path]) -> None:
    code, _, err = run("estimate", str(tmp_path / "nope.csv"), "-o", str(tmp_path / "o.csv"))
    assert code == 2 and "cannot open" in err
    src, _ = simulated
    for opt in (["--xi0", "1,2"], ["--R0", "1,2,3,4,5,6,7,8,9"], ["--gain", "k_R=abc"], ["--gain", "nope=1"]):
        code, _, err = run("estimate", str(src), "-o", str(tmp_path / "o.csv"), *opt)
        assert code == 2 and err.startswith("relnav: error:") and len(err.strip().splitlines()) == 1, (opt, err)
    code, _, err = run("reproduce", "--scenario", "no-such-scenario", "--out", str(tmp_path))
    assert code == 2 and "unknown scenario" in err


def test_toml_errors_name_the_key(tmp_path: Path) -> None:
    for body, key in (
        ('base = "paper-cascade"\n[uav]\nradius = 3\n', "uav.radius"),
        ('base = "paper-cascade"\nduration = "long"\n', "duration"),
        ('base = "paper-cascade"\n[gains]\nk_R = "x"\n', "gains.k_R"),
        ('base = "paper-cascade"\n[sensors]\nimu_rate = true\n', "sensors.imu_rate"),
    ):
        p = tmp_path / "bad.toml"
        p.write_text(body)
        code, _, err = run("reproduce", "--scenario", str(p), "--out", str(tmp_path), "--runs", "1")
        assert code == 2 and key in err, (body, err)


def test_asynchronous_log(tmp_path: Path) -> None:
    toml = tmp_path / "async.toml"
    toml.write_text(
        'base = "paper-cascade"\nname = "async"\nduration = 6.0\n[sensors]\nimu_rate = 400.0\n'
        "target_imu_rate = 100.0\nvision_rate = 30.0\nvision_latency = [0.03, 0.15]\n"
    )
    src, truth = tmp_path / "a.csv", tmp_path / "t.csv"
    assert main(["simulate", "--scenario", str(toml), "-o", str(src), "--truth", str(truth)]) == 0
    header, rows = _rows(src)
    assert "t_arrival" in header
    assert any(not r[header.index("omega_T_x")] for r in rows)  # rows of other streams leave it empty
    xi0 = ",".join(repr(float(x)) for x in read_table(truth)[1][0, 10:13])
    R0 = ",".join(repr(float(x)) for x in read_table(truth)[1][0, 1:10])
    v0 = ",".join(repr(float(x)) for x in read_table(truth)[1][0, 13:16])
    assert main(["estimate", str(src), "-o", str(tmp_path / "o.csv"), "--R0", R0, "--xi0", xi0, "--v0", v0]) == 0
    _, est = read_table(tmp_path / "o.csv")
    _, tru = read_table(truth)
    k = np.searchsorted(tru[:, 0], est[:, 0])
    assert np.array_equal(tru[k, 0], est[:, 0])
    # started at the truth, the estimate stays there (first-order hold of a 100 Hz target IMU: a few mm)
    assert np.max(np.linalg.norm(est[:, 10:13] - tru[k, 10:13], axis=1)) < 0.02
    # the default merged offline run equals the streaming observer fed in arrival order (late vision replayed)
    assert (
        main(["estimate", str(src), "-o", str(tmp_path / "s.csv"), "--R0", R0, "--xi0", xi0, "--v0", v0, "--streaming"])
        == 0
    )
    _, est_s = read_table(tmp_path / "s.csv")
    assert est_s.shape == est.shape and np.array_equal(est_s[:, 0], est[:, 0])
    assert np.abs(est_s[:, 1:16] - est[:, 1:16]).max() < 1e-9


def test_typed_gains_and_truth_mismatch(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    src, truth = simulated
    header, rows = _rows(src)
    small = _write(tmp_path / "small.csv", header, rows[:200])
    out = tmp_path / "o.csv"
    assert (
        main(
            [
                "estimate",
                str(small),
                "-o",
                str(out),
                "--gain",
                "gate_reacquire=5",
                "--gain",
                "gating=true",
                "--gain",
                "p_BC=0.1,0,0.05",
                "--gain",
                "k_R=3",
            ]
        )
        == 0
    )
    th, tt = read_table(truth)
    shifted = tmp_path / "shifted.csv"
    np.savetxt(shifted, np.column_stack([tt[:, 0] + 1e-7, tt[:, 1:]]), delimiter=",", header=",".join(th), comments="")
    code, _, err = run("estimate", str(small), "-o", str(out), "--truth", str(shifted))
    assert code == 2 and "no output time matches" in err and "Traceback" not in err
    code, _, err = run("reproduce", "--runs", "0", "--no-plot", "--out", str(tmp_path))
    assert code == 2 and "runs must be >= 1" in err


def test_missing_value_tokens_do_not_depend_on_pandas(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    src, _ = simulated
    header, rows = _rows(src)
    rows = [list(r) for r in rows[:50]]
    i = next(k for k, r in enumerate(rows) if r[header.index("bearing_x")])
    rows[i][header.index("bearing_x")] = "NA"  # not a missing-value token of relnav's format
    code, _, err = run("estimate", str(_write(tmp_path / "na.csv", header, rows)), "-o", str(tmp_path / "o.csv"))
    assert code == 2 and f"row {i + 2}, column bearing_x" in err


# ------------------------------------------------------------- bad files, runtime warnings, atomic outputs, formats


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and len(lines[0]) <= 200 and "Traceback" not in err, err[:500]
    return lines[0]


def _lines(src: Path, n: int = 60) -> list[str]:
    return src.read_text().splitlines()[:n]


def _set(lines: list[str], row: int, col: str, value: str) -> list[str]:
    header = lines[0].split(",")
    cells = lines[row - 1].split(",")
    cells[header.index(col)] = value
    return lines[: row - 1] + [",".join(cells)] + lines[row:]


def _put(path: Path, lines: list[str], gz: bool = False, prefix: bytes = b"") -> Path:
    import gzip

    data = prefix + ("\n".join(lines) + "\n").encode()
    path.write_bytes(gzip.compress(data) if gz else data)
    return path


@pytest.mark.parametrize(
    "case", ["huge", "bom", "gz", "utf8", "quote", "dup", "overflow", "imu_bound", "ragged", "underscore"]
)
def test_bad_files_give_one_line_naming_row_and_column(simulated: tuple[Path, Path], tmp_path: Path, case: str) -> None:
    src, _ = simulated
    base = _lines(src)
    f = tmp_path / "bad.csv"
    if case == "huge":  # over the csv module's 131,072-character field limit
        _put(f, _set(base, 7, "a_B_x", "1" * 200_000))
        expect = "row 7, column a_B_x: not a number"
    elif case == "bom":
        _put(f, _set(base, 7, "a_B_x", "abc"), prefix=b"\xef\xbb\xbf")
        expect = "row 7, column a_B_x: not a number: 'abc'"
    elif case == "gz":
        f = _put(tmp_path / "bad.csv.gz", _set(base, 9, "a_T_y", "abc"), gz=True)
        expect = "row 9, column a_T_y"
    elif case == "utf8":
        f.write_bytes(("\n".join(_set(base, 11, "a_T_x", "QQ")) + "\n").encode().replace(b"QQ", b"1\xff"))
        expect = "row 11, column a_T_x: not UTF-8 text (byte 0xff)"
    elif case == "quote":
        _put(f, _set(base, 12, "a_B_x", '"1.0'))
        expect = "row 12: unterminated quote"
    elif case == "dup":
        _put(f, [base[0] + ",a_B_x"] + [r + ",1" for r in base[1:]])
        expect = "duplicate column 'a_B_x'"
    elif case == "overflow":  # a norm that overflows: no RuntimeWarning, one line
        lines = base
        for a in "xyz":
            lines = _set(lines, 2, f"bearing_{a}", "1e300")
        _put(f, lines)
        expect = "row 2, column bearing_x"
    elif case == "imu_bound":  # a CSV row, not a sample number
        _put(f, _set(base, 6, "omega_T_y", "5e3"))
        expect = "row 6, column omega_T_y"
    elif case == "ragged":
        _put(f, base[:5] + [base[5] + ",1,2"] + base[6:])
        expect = "row 6:"
    else:  # `1_0` is not the number 10 (docs/io.md, cells)
        _put(f, _set(base, 8, "a_B_z", "1_0"))
        expect = "row 8, column a_B_z: not a number: '1_0'"
    code, _, err = run("estimate", str(f), "-o", str(tmp_path / "o.csv"))
    assert code == 2
    line = _one_line(err)
    assert line.startswith("relnav: error: ") and expect in line, line
    assert not (tmp_path / "o.csv").exists()


def test_no_runtime_warning_escapes(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    src, _ = simulated
    lines = _lines(src)
    for a in "xyz":
        lines = _set(lines, 2, f"normal_{a}", "1e300")
    code, _, err = run_process("estimate", str(_put(tmp_path / "w.csv", lines)), "-o", str(tmp_path / "o.csv"))
    assert code == 2 and "Warning" not in err
    _one_line(err)


def test_internal_errors_are_not_usage_errors(
    simulated: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import relnav.pipeline

    def boom(*a: object, **k: object) -> None:
        raise KeyError("a bug")

    monkeypatch.setattr(relnav.pipeline, "estimate_log", boom)
    code, _, err = run("estimate", str(simulated[0]), "-o", str(tmp_path / "o.csv"))
    assert code == 1
    line = _one_line(err)
    assert line.startswith("relnav: internal error: KeyError: 'a bug'") and "please report" in line

    def long_bug(*a: object, **k: object) -> None:
        raise ValueError("x" * 5000)  # a bare ValueError is a bug too, not a usage error

    monkeypatch.setattr(relnav.pipeline, "estimate_log", long_bug)
    code, _, err = run("estimate", str(simulated[0]), "-o", str(tmp_path / "o.csv"))
    assert code == 1 and _one_line(err).endswith("(please report; RELNAV_DEBUG=1 shows the traceback)")


def test_outputs_are_atomic(simulated: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    src, truth = simulated
    small = _put(tmp_path / "small.csv", _lines(src, 300))
    for ext in (".csv", ".parquet", ".npz"):
        out = tmp_path / f"out{ext}"
        out.write_bytes(b"previous result")
        # a bad --truth file fails before anything is written
        bad_truth = _put(tmp_path / "bad_truth.csv", ["t,R_11", "0,1"])
        code, _, err = run("estimate", str(small), "-o", str(out), "--truth", str(bad_truth))
        assert code == 2 and "missing column" in _one_line(err)
        assert out.read_bytes() == b"previous result"
    # an interrupt while writing leaves the previous file and no temporary
    import relnav.io

    def interrupted(f: object, **cols: object) -> None:
        f.write(b"partial")  # type: ignore[attr-defined]
        raise KeyboardInterrupt

    monkeypatch.setattr(relnav.io.np, "savez", interrupted)
    out = tmp_path / "out.npz"
    code, _, err = run("estimate", str(small), "-o", str(out))
    assert code == 130 and out.read_bytes() == b"previous result"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_full_disk_leaves_previous_output(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    import resource
    import signal

    src, _ = simulated
    out = tmp_path / "out.csv"
    out.write_text("previous result\n")

    def limit() -> None:  # a file-size limit: writes past 200 kB fail with EFBIG, as on a full disk
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))

    p = subprocess.run(
        [sys.executable, "-m", "relnav.cli", "estimate", str(src), "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=limit,
    )
    assert p.returncode == 2, p.stderr
    line = _one_line(p.stderr)
    assert "cannot write" in line and "too large" in line.lower()
    assert out.read_text() == "previous result\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out.csv"]


def test_unknown_output_extension(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    for name in ("out.txt", "out.parquett", "out"):
        code, _, err = run("estimate", str(simulated[0]), "-o", str(tmp_path / name))
        assert code == 2 and "unknown output format" in _one_line(err)
        code, _, err = run("simulate", "-o", str(tmp_path / name))
        assert code == 2 and "unknown output format" in _one_line(err)
    assert list(tmp_path.iterdir()) == []


def test_parquet_and_npz_give_the_csv_numbers(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    src, _ = simulated
    small = _put(tmp_path / "small.csv", _lines(src, 400))
    assert main(["estimate", str(small), "-o", str(tmp_path / "a.csv"), "--columns", "cov"]) == 0
    ref = read_table(tmp_path / "a.csv")
    from relnav.io import read_log, write_log

    log = read_log(small)
    for ext in (".parquet", ".npz", ".csv.gz"):
        write_log(tmp_path / f"in{ext}", log)
        assert main(["estimate", str(tmp_path / f"in{ext}"), "-o", str(tmp_path / f"o{ext}"), "--columns", "cov"]) == 0
        got = read_table(tmp_path / f"o{ext}")
        assert got[0] == ref[0] and np.array_equal(got[1], ref[1], equal_nan=True), ext


def test_time_unit_and_relative_time(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    src, _ = simulated
    lines = _lines(src, 200)
    ms = [lines[0]] + [",".join([repr(float(r.split(",")[0]) * 1000 + 5e6)] + r.split(",")[1:]) for r in lines[1:]]
    f = _put(tmp_path / "ms.csv", ms)
    code, _, err = run("estimate", str(f), "-o", str(tmp_path / "o.csv"))
    assert code == 2 and "--time-unit" in _one_line(err)  # milliseconds read as seconds: a hint
    assert main(["estimate", str(f), "-o", str(tmp_path / "ms_out.csv"), "--time-unit", "ms"]) == 0
    assert main(["estimate", str(f), "-o", str(tmp_path / "rel.csv"), "--time-unit", "ms", "--relative-time"]) == 0
    assert main(["estimate", str(_put(tmp_path / "s.csv", lines)), "-o", str(tmp_path / "s_out.csv")]) == 0
    t_ms = read_table(tmp_path / "ms_out.csv")[1][:, 0]
    t_rel = read_table(tmp_path / "rel.csv")[1][:, 0]
    t_s = read_table(tmp_path / "s_out.csv")[1][:, 0]
    assert t_ms[0] == pytest.approx(5000.0) and t_rel[0] == 0.0
    assert np.allclose(t_rel, t_s, atol=1e-9) and np.allclose(t_ms - 5000.0, t_s, atol=1e-9)
    assert np.allclose(
        read_table(tmp_path / "ms_out.csv")[1][:, 1:16], read_table(tmp_path / "s_out.csv")[1][:, 1:16], atol=1e-6
    )


def test_column_groups(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    from relnav.io import read_columns

    src, _ = simulated
    small = _put(tmp_path / "small.csv", _lines(src, 400))
    out = tmp_path / "o.parquet"
    assert main(["estimate", str(small), "-o", str(out)]) == 0
    lean = read_columns(out)
    assert list(lean) == [
        "t",
        *(f"R_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)),
        "xi_x",
        "xi_y",
        "xi_z",
        "v_x",
        "v_y",
        "v_z",
        "valid",
    ]
    assert main(["estimate", str(small), "-o", str(out), "--columns", "cov,health", "--columns", "excitation"]) == 0
    full = read_columns(out)
    assert {"P_xi_x", "P_v_z", "dt_bearing", "nis_normal", "fused_bearing", "rejected", "exc_pe_eta"} <= set(full)
    # every fused sample is counted once: bearings in the log = bearings fused + rejected ones
    n_b = int(
        np.sum(
            read_table(small)[1][:, read_table(small)[0].index("bearing_x")]
            == read_table(small)[1][:, read_table(small)[0].index("bearing_x")]
        )
    )
    rejected_b = int(np.sum(np.char.startswith(full["rejected"], "bearing")))
    assert int(full["fused_bearing"].sum()) + rejected_b == n_b
    assert np.isnan(full["nis_bearing"][full["fused_bearing"] == 0]).all()
    code, _, err = run("estimate", str(small), "-o", str(out), "--columns", "nope")
    assert code == 2 and "unknown column group 'nope'" in _one_line(err)


def test_health_needs_an_observer_that_records_it(
    simulated: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import dataclasses

    import relnav.observers.offline as offline

    real = offline.run_offline

    def without_health(*a: object, **k: object) -> object:
        k.pop("record_health", None)
        return dataclasses.replace(real(*a, **k), health=None)

    monkeypatch.setattr(offline, "run_offline", without_health)
    src, _ = simulated
    small = _put(tmp_path / "small.csv", _lines(src, 100))
    code, _, err = run("estimate", str(small), "-o", str(tmp_path / "o.csv"), "--columns", "health")
    assert code == 2 and "did not record health" in _one_line(err)
    assert main(["estimate", str(small), "-o", str(tmp_path / "o.csv")]) == 0  # `valid` alone: written, unknown


def test_simulate_writes_vision_at_its_own_times(tmp_path: Path) -> None:
    from relnav.observers.offline import run_offline
    from relnav.sim.scenarios import get

    toml = tmp_path / "offgrid.toml"
    toml.write_text(
        'base = "paper-cascade"\nname = "offgrid"\nduration = 4.0\n[sensors]\nimu_rate = 1000.0\nvision_rate = 30.0\n'
    )
    src = tmp_path / "in.csv"
    assert main(["simulate", "--scenario", str(toml), "-o", str(src)]) == 0
    d = get(str(toml)).simulate(None)
    assert not np.isin(d.t_vis, d.t).all()  # the scenario really has vision between IMU samples
    header, rows = _rows(src)
    t_vis = np.array([float(r[0]) for r in rows if r[header.index("bearing_x")]])
    assert np.array_equal(t_vis, d.t_vis)  # at their own times, not on the nearest IMU row
    assert main(["estimate", str(src), "-o", str(tmp_path / "o.csv")]) == 0
    _, est = read_table(tmp_path / "o.csv")
    h = run_offline(get(str(toml)).params(), d.t, d.omega_B, d.a_B, d.omega_T, d.a_T, d.t_vis, d.bearing, d.normal)
    assert np.array_equal(est[:, 0], h.t)
    assert np.abs(est[:, 1:10] - h.R.reshape(-1, 9)).max() < 1e-9
    assert np.abs(est[:, 10:13] - h.xi).max() < 1e-9 and np.abs(est[:, 13:16] - h.v).max() < 1e-9


def test_flight_logs_without_the_readers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "flight.ulg"
    f.write_bytes(b"ULog\x01\x12\x35")
    monkeypatch.setitem(sys.modules, "relnav.logs", None)  # as if the readers were not installed
    monkeypatch.setitem(sys.modules, "relnav.logs.command", None)
    code, _, err = run("estimate", str(f), "-o", str(tmp_path / "o.csv"))
    assert code == 2 and "PX4 ULog" in _one_line(err) and "relnav.logs" in err


def test_version_help_and_choices() -> None:
    from relnav import __version__
    from relnav.bench import NAMES
    from relnav.cli import build_parser

    code, out, _ = run_process("--version")
    assert code == 0 and out.strip().startswith("relnav ") and __version__ in out
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name in ("reproduce", "demo", "estimate", "simulate", "bench", "scenarios"):
        for a in sub.choices[name]._actions:
            assert a.help, (name, a.dest)  # every option and argument says what it is
    code, out, _ = run("bench", "--help")
    assert code == 0 and all(n in out for n in NAMES)
    code, _, err = run("bench", "--only", "nope")
    assert code == 2 and "invalid choice" in _one_line(err)
    code, out, _ = run("estimate", "--help")
    assert "--xi0=-1,2,3" in " ".join(out.split())


def test_negative_values_with_equals(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    small = _put(tmp_path / "small.csv", _lines(simulated[0], 100))
    assert main(["estimate", str(small), "-o", str(tmp_path / "o.csv"), "--xi0=-1,2,3", "--v0=-0.5,0,0"]) == 0
    code, _, err = run("estimate", str(small), "-o", str(tmp_path / "o.csv"), "--xi0=1_0,2,3")
    assert code == 2 and "--xi0" in _one_line(err)


def test_unobservable_warning_and_mcap_output(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text('base = "level-static"\nname = "s"\nduration = 12.0\n')
    assert main(["simulate", "--scenario", str(tmp_path / "s.toml"), "-o", str(tmp_path / "in.csv")]) == 0
    code, _, err = run(
        "estimate",
        str(tmp_path / "in.csv"),
        "-o",
        str(tmp_path / "o.parquet"),
        "--excitation",
        "2",
        "--min-unobservable",
        "3",
    )
    assert code == 0
    assert err.startswith("relnav: warning: yaw cannot be estimated over") and len(err.strip().splitlines()) == 1
    from relnav.io import read_columns

    cols = read_columns(tmp_path / "o.parquet")
    assert cols["unobservable_yaw"].max() == 1 and "exc_pe_eta" in cols
    pytest.importorskip("mcap")
    from mcap.reader import make_reader

    assert main(["estimate", str(tmp_path / "in.csv"), "-o", str(tmp_path / "o.mcap")]) == 0
    with (tmp_path / "o.mcap").open("rb") as f:
        n = sum(1 for _ in make_reader(f).iter_messages(topics=["/relnav/pose"]))
    assert n == len(cols["t"])


def test_range_scale_warning_on_a_constant_velocity_pass(tmp_path: Path) -> None:
    """``relnav estimate`` says the range cannot be estimated on a straight pass at constant velocity although PE pv
    holds (tests/test_range_scale.py), with the column ``unobservable_range_scale``."""
    (tmp_path / "s.toml").write_text(
        'base = "paper-cascade"\nname = "pass"\nduration = 16.0\n[uav]\n'
        "p0 = [-14.0, 3.0, -4.0]\nv0 = [2.0, 0.0, 0.0]\ncircle_radius = 0.0\n"
        "circle_rate = 0.0\nyaw_follows_velocity = false\n"
    )
    assert main(["simulate", "--scenario", str(tmp_path / "s.toml"), "-o", str(tmp_path / "in.csv")]) == 0
    out = tmp_path / "o.parquet"
    code, _, err = run(
        "estimate", str(tmp_path / "in.csv"), "-o", str(out), "--excitation", "5", "--min-unobservable", "3"
    )
    assert code == 0
    assert "range cannot be estimated" in err and "a straight pass at constant velocity" in err, err
    from relnav.io import read_columns

    cols = read_columns(out)
    assert cols["unobservable_range_scale"].max() == 1 and "exc_pe_pv_v" in cols


@pytest.mark.parametrize("heading", ["along_velocity", "held"])
def test_range_bias_mode_warning(tmp_path: Path, heading: str) -> None:
    """With bias estimation, ``relnav estimate`` warns where the range and the UAV accelerometer's bias are one mode
    (a steady circle with the heading along the velocity: ``pe_pv_ab / pe_pv`` ~1e-12 over 30 s) and not where the
    heading is held (0.066); without bias estimation there is nothing to warn about."""
    held = "\n[uav]\nyaw_follows_velocity = false\n" if heading == "held" else "\n"
    (tmp_path / "s.toml").write_text('base = "level-static"\nname = "s"\nduration = 70.0' + held)
    assert main(["simulate", "--scenario", str(tmp_path / "s.toml"), "-o", str(tmp_path / "in.csv")]) == 0
    out = tmp_path / "o.parquet"
    code, _, err = run(
        "estimate",
        str(tmp_path / "in.csv"),
        "-o",
        str(out),
        "--observer",
        "coupled",
        "--gain",
        "estimate_bias=true",
        "--excitation",
        "5",
    )
    assert code == 0
    from relnav.io import read_columns

    flag = read_columns(out)["unobservable_range_bias"]
    warned = "range (with the accelerometer biases estimated) cannot be estimated" in err
    if heading == "held":
        assert not warned and flag.max() == 0, err
    else:
        assert warned and flag[-1] == 1, err
    code, _, err = run("estimate", str(tmp_path / "in.csv"), "-o", str(out), "--observer", "coupled")
    assert code == 0 and "accelerometer biases" not in err


def test_estimate_log_library_call(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    from relnav.errors import InputError
    from relnav.io import read_log
    from relnav.pipeline import _with_row, estimate_log

    src, truth = simulated
    small = _put(tmp_path / "small.csv", _lines(src, 300))
    res = estimate_log(small, columns="cov", truth=truth)  # no output: nothing written
    assert list(tmp_path.iterdir()) == [small]
    log = read_log(small)
    same = estimate_log(log, tmp_path / "o.npz", columns=["cov"])
    assert res.names == same.names and all(np.array_equal(res[c], same[c], equal_nan=True) for c in res.names)
    assert res.n_imu == 299 and res.truth_errors is not None and len(res.truth_errors.t) == 299
    assert "299 UAV IMU samples" in res.summary()
    # an observer error naming a sample index is re-pointed at the file row of that sample
    e = InputError("IMU time step 1e-300 s at sample 5 is too small", where="t")
    r = _with_row(e, log, {"imu": log.t, "t": log.t})
    assert r.row == int(log.row[5]) == 7 and "sample" not in str(r) and str(r).startswith("row 7, column t: ")
    with pytest.raises(InputError, match="unknown output format"):
        estimate_log(log, tmp_path / "o.xlsx")


def test_health_on_asynchronous_logs_counts_every_vision_sample(tmp_path: Path) -> None:
    from relnav.pipeline import estimate_log

    toml = tmp_path / "async.toml"
    toml.write_text(
        'base = "paper-cascade"\nname = "async"\nduration = 4.0\n[sensors]\nimu_rate = 400.0\n'
        "target_imu_rate = 100.0\nvision_rate = 30.0\nvision_latency = [0.03, 0.15]\n"
    )
    assert main(["simulate", "--scenario", str(toml), "-o", str(tmp_path / "a.csv")]) == 0
    for max_delay in (0.5, 0.1):
        r = estimate_log(tmp_path / "a.csv", columns="health", max_delay=max_delay)
        late = int(np.sum(r["rejected"] == "late"))
        # samples fused on target-only rows of the merged time line are reported on the next UAV row
        assert int(r["fused_bearing"].sum()) + late == r.n_bearing
        assert late == r.n_late_rejected and (late > 0) == (max_delay == 0.1)


def test_messages_name_the_users_path_and_plain_numbers(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    """An output folder that does not exist is named as the user wrote it (not the temporary file), and numbers
    in messages are plain (no ``np.float64(...)``)."""
    src, _ = simulated
    small = _put(tmp_path / "small.csv", _lines(src, 100))
    bad = tmp_path / "no-such-folder" / "o.csv"
    code, _, err = run("estimate", str(small), "-o", str(bad))
    line = _one_line(err)
    assert code == 2 and str(bad) in line and ".part" not in line
    lines = _lines(src, 100)
    lines[5], lines[6] = lines[6], lines[5]  # two rows out of order
    code, _, err = run("estimate", str(_put(tmp_path / "u.csv", lines)), "-o", str(tmp_path / "o.csv"))
    line = _one_line(err)
    assert code == 2 and "not after the previous row" in line and "np.float64" not in line
