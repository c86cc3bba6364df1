"""The command line: end to end, and every bad-input case exits 2 with one readable line."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from relnav.cli import main
from relnav.io import read_table


def run(*argv: str) -> tuple[int, str, str]:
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
    assert main(["estimate", str(src), "-o", str(out)]) == 0
    header, est = read_table(out)
    _, tru = read_table(truth)
    assert header[:10] == ["t"] + [f"R_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]
    assert {"xi_x", "v_z", "P_xi_x"} <= set(header)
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
    assert np.array_equal(read_table(tmp_path / "a.csv")[1], read_table(tmp_path / "b.csv")[1])


def _corrupt(src: Path, tmp_path: Path, column: str, row: int, value: str) -> Path:
    header, rows = _rows(src)
    rows = [list(r) for r in rows[:200]]
    rows[row - 2][header.index(column)] = value
    return _write(tmp_path / "bad.csv", header, rows)


@pytest.mark.parametrize("column,value,expect", [
    ("omega_B_x", "nan", "row 7, column omega_B_x"),
    ("a_T_z", "inf", "row 7, column a_T_z"),
    ("a_B_y", "abc", "row 7, column a_B_y: not a number"),
    ("t", "0.0", "row 7, column t"),
    ("bearing_x", "5.0", "row 7, column bearing_x"),
])
def test_bad_cells_exit_2_with_row_and_column(simulated: tuple[Path, Path], tmp_path: Path, column: str,
                                              value: str, expect: str) -> None:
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


@pytest.mark.parametrize("content,expect", [
    ("", "empty file"),
    ("t,omega_B_x\n0,1\n", "missing column"),
    ("t,omega_B_x,omega_B_y,omega_B_z,a_B_x,a_B_y,a_B_z,omega_T_x,omega_T_y,omega_T_z,a_T_x,a_T_y,a_T_z\n",
     "no data rows"),
])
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
    for body, key in (('base = "paper-cascade"\n[uav]\nradius = 3\n', "uav.radius"),
                      ('base = "paper-cascade"\nduration = "long"\n', "duration"),
                      ('base = "paper-cascade"\n[gains]\nk_R = "x"\n', "gains.k_R"),
                      ('base = "paper-cascade"\n[sensors]\nimu_rate = true\n', "sensors.imu_rate")):
        p = tmp_path / "bad.toml"
        p.write_text(body)
        code, _, err = run("reproduce", "--scenario", str(p), "--out", str(tmp_path), "--runs", "1")
        assert code == 2 and key in err, (body, err)


def test_asynchronous_log(tmp_path: Path) -> None:
    toml = tmp_path / "async.toml"
    toml.write_text('base = "paper-cascade"\nname = "async"\nduration = 6.0\n[sensors]\nimu_rate = 400.0\n'
                    'target_imu_rate = 100.0\nvision_rate = 30.0\nvision_latency = [0.03, 0.15]\n')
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
    assert main(["estimate", str(src), "-o", str(tmp_path / "s.csv"), "--R0", R0, "--xi0", xi0, "--v0", v0,
                 "--streaming"]) == 0
    _, est_s = read_table(tmp_path / "s.csv")
    assert est_s.shape == est.shape and np.array_equal(est_s[:, 0], est[:, 0])
    assert np.abs(est_s[:, 1:16] - est[:, 1:16]).max() < 1e-9


def test_typed_gains_and_truth_mismatch(simulated: tuple[Path, Path], tmp_path: Path) -> None:
    src, truth = simulated
    header, rows = _rows(src)
    small = _write(tmp_path / "small.csv", header, rows[:200])
    out = tmp_path / "o.csv"
    assert main(["estimate", str(small), "-o", str(out), "--gain", "gate_reacquire=5", "--gain", "gating=true",
                 "--gain", "p_BC=0.1,0,0.05", "--gain", "k_R=3"]) == 0
    th, tt = read_table(truth)
    shifted = tmp_path / "shifted.csv"
    np.savetxt(shifted, np.column_stack([tt[:, 0] + 1e-7, tt[:, 1:]]), delimiter=",", header=",".join(th),
               comments="")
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
