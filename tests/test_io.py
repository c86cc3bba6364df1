"""relnav.io: formats by extension, exact round trips, atomic outputs, the cell rules, delimiters, BOM, time units."""

from __future__ import annotations

import gzip
import os
from pathlib import Path

import numpy as np
import pytest

from relnav.errors import InputError
from relnav.io import (
    IMU_COLUMNS,
    Log,
    VISION_COLUMNS,
    atomic_output,
    read_columns,
    read_log,
    read_table,
    streams_log,
    write_log,
    write_table,
)

FORMATS = (".csv", ".csv.gz", ".parquet", ".npz")


def _awkward_doubles(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.standard_normal(n) * 10.0 ** rng.integers(-308, 308, n)
    special = [
        5e-324,
        -5e-324,
        2.2250738585072014e-308,
        1.7976931348623157e308,
        0.1,
        1 / 3,
        -0.0,
        1e16,
        123456789012345678.0,
        0.30000000000000004,
    ]
    return np.concatenate([x, special])


@pytest.mark.parametrize("ext", FORMATS)
def test_round_trip_is_exact(tmp_path: Path, ext: str) -> None:
    x = _awkward_doubles(500, 1)
    y = x.copy()
    y[::7] = np.nan  # NaN = no value: an empty CSV cell, read back as NaN
    p = tmp_path / f"t{ext}"
    write_table(p, {"a": x, "b": y, "flag": (np.arange(len(x)) % 2).astype(bool)})
    back = read_columns(p)
    assert list(back) == ["a", "b", "flag"]
    assert np.array_equal(back["a"].view(np.int64), x.view(np.int64))  # bit for bit, -0.0 included
    assert np.array_equal(back["b"], y, equal_nan=True)
    assert np.array_equal(back["flag"], np.arange(len(x)) % 2)


def test_csv_is_shortest_repr(tmp_path: Path) -> None:
    p = tmp_path / "t.csv"
    write_table(p, {"a": np.array([0.1, 1 / 3, 1e22])})
    lines = p.read_text().splitlines()
    assert [float(v) for v in lines[1:]] == [0.1, 1 / 3, 1e22]
    assert lines[1] == "0.1" and len(lines[2]) == len(repr(1 / 3))


def test_text_columns_round_trip(tmp_path: Path) -> None:
    for ext in FORMATS:
        p = tmp_path / f"s{ext}"
        write_table(p, {"t": np.arange(3.0), "rejected": np.array(["", "bearing_outlier", "late"])})
        back = read_columns(p)
        assert back["rejected"].tolist() == ["", "bearing_outlier", "late"], ext
        header, tab = read_table(p)
        assert header == ["t"] and tab.shape == (3, 1)


@pytest.mark.parametrize("name", ["out.txt", "out", "out.csv.bak", "out.json"])
def test_unknown_output_extension_is_an_error(tmp_path: Path, name: str) -> None:
    with pytest.raises(InputError, match="unknown output format"):
        write_table(tmp_path / name, {"a": np.zeros(2)})
    assert list(tmp_path.iterdir()) == []


def test_atomic_output_keeps_the_previous_file(tmp_path: Path) -> None:
    p = tmp_path / "out.csv"
    p.write_text("previous\n")
    for exc in (OSError("disk full"), KeyboardInterrupt()):
        with pytest.raises(type(exc)):
            with atomic_output(p) as tmp:
                tmp.write_text("half a fil")
                raise exc
        assert p.read_text() == "previous\n"
        assert sorted(x.name for x in tmp_path.iterdir()) == ["out.csv"]  # no temporary left behind
    with atomic_output(p) as tmp:
        tmp.write_text("new\n")
    assert p.read_text() == "new\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out.csv"]


def test_atomic_output_permissions_follow_umask(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        write_table(tmp_path / "a.parquet", {"a": np.zeros(2)})
    finally:
        os.umask(old)
    assert (tmp_path / "a.parquet").stat().st_mode & 0o777 == 0o644


def _log(n: int = 50, seed: int = 0) -> Log:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.005
    b = rng.standard_normal((n, 3))
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    b[1::2] = np.nan
    nrm = np.tile([0.0, 0.0, 1.0], (n, 1))
    nrm[1::2] = np.nan
    return Log(
        t=t,
        omega_B=rng.normal(size=(n, 3)),
        a_B=rng.normal(size=(n, 3)) + [0, 0, -9.81],
        omega_T=rng.normal(size=(n, 3)),
        a_T=rng.normal(size=(n, 3)) + [0, 0, -9.81],
        bearing=b,
        normal=nrm,
    )


def _same(a: Log, b: Log) -> None:
    for f in ("t", "omega_B", "a_B", "omega_T", "a_T"):
        assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True), f
    for f in ("bearing", "normal"):  # directions are normalised on reading (a change in the last bit at most)
        x, y = getattr(a, f), getattr(b, f)
        assert np.array_equal(np.isnan(x), np.isnan(y)) and np.nanmax(np.abs(x - y)) < 1e-15, f


@pytest.mark.parametrize("ext", FORMATS)
def test_log_round_trip_in_every_format(tmp_path: Path, ext: str) -> None:
    log = _log()
    write_log(tmp_path / f"in{ext}", log)
    back = read_log(tmp_path / f"in{ext}")
    _same(back, log)
    assert back.synchronous


def _csv_text(log: Log, sep: str = ",") -> str:
    cols = ["t", *IMU_COLUMNS, *VISION_COLUMNS]
    data = np.column_stack([log.t, log.omega_B, log.a_B, log.omega_T, log.a_T, log.bearing, log.normal])
    rows = [sep.join("" if np.isnan(x) else repr(float(x)) for x in r) for r in data]
    return sep.join(cols) + "\n" + "\n".join(rows) + "\n"


@pytest.mark.parametrize("sep", [",", ";", "\t"])
@pytest.mark.parametrize("bom", [False, True])
@pytest.mark.parametrize("gz", [False, True])
def test_delimiters_bom_and_gzip(tmp_path: Path, sep: str, bom: bool, gz: bool) -> None:
    log = _log(30, 2)
    data = (("\ufeff" if bom else "") + _csv_text(log, sep)).encode()
    p = tmp_path / ("in.csv.gz" if gz else "in.csv")
    p.write_bytes(gzip.compress(data) if gz else data)
    _same(read_log(p), log)


@pytest.mark.parametrize("unit,scale", [("ms", 1e3), ("us", 1e6), ("ns", 1e9)])
def test_time_units(tmp_path: Path, unit: str, scale: float) -> None:
    log = _log(40, 3)
    # integer counts in a binary file, exact decimals in a CSV: both give the same seconds
    ticks = np.round(log.t * scale).astype(np.int64)
    cols = {
        "t": ticks,
        **{c: v for c, v in zip(IMU_COLUMNS, np.column_stack([log.omega_B, log.a_B, log.omega_T, log.a_T]).T)},
    }
    write_table(tmp_path / "a.npz", cols)
    write_table(tmp_path / "a.csv", {**cols, "t": ticks.astype(float)})
    a = read_log(tmp_path / "a.npz", time_unit=unit)
    b = read_log(tmp_path / "a.csv", time_unit=unit)
    assert np.array_equal(a.t, ticks / scale) and np.array_equal(b.t, ticks / scale)
    with pytest.raises(InputError, match="time unit"):
        read_log(tmp_path / "a.csv", time_unit="min")


def test_seconds_given_as_microseconds_hint(tmp_path: Path) -> None:
    log = _log(20)
    write_log(tmp_path / "us.csv", Log(**{**log.__dict__, "t": log.t * 1e6}))
    with pytest.raises(InputError, match="--time-unit") as e:
        read_log(tmp_path / "us.csv", max_imu_gap=0.5)
    assert e.value.row == 3


def _bad_cell(tmp_path: Path, cell: str, row: int = 5, col: str = "a_B_y") -> Path:
    log = _log(12, 4)
    lines = _csv_text(log).splitlines()
    header = lines[0].split(",")
    cells = lines[row - 1].split(",")
    cells[header.index(col)] = cell
    lines[row - 1] = ",".join(cells)
    p = tmp_path / "bad.csv"
    p.write_text("\n".join(lines) + "\n")
    return p


@pytest.mark.parametrize(
    "cell",
    [
        "1_0",
        "0x10",
        "1,5".replace(",", ";"),
        "NA",
        "null",
        "\u0661\u0662",
        "1.5d0",
        "1e",
        "--1",
        "1.2.3",
        "infinity",
        "-inf",
    ],
)
def test_cells_that_are_not_numbers(tmp_path: Path, cell: str) -> None:
    with pytest.raises(InputError) as e:
        read_log(_bad_cell(tmp_path, cell))
    assert e.value.row == 5 and e.value.where == "a_B_y"
    assert len(str(e.value)) < 120


@pytest.mark.parametrize(
    "cell,value", [(" 1.5 ", 1.5), ("+1.5", 1.5), (".5", 0.5), ("5.", 5.0), ("1E3", 1e3), ("-2.5e-3", -2.5e-3)]
)
def test_cells_that_are_numbers(tmp_path: Path, cell: str, value: float) -> None:
    log = read_log(_bad_cell(tmp_path, cell))
    assert log.a_B[3, 1] == value


@pytest.mark.parametrize("cell", ["", "nan", "NaN", "-nan", "NAN"])
def test_missing_tokens_mean_no_vision(tmp_path: Path, cell: str) -> None:
    log = _log(12, 4)
    lines = _csv_text(log).splitlines()
    header = lines[0].split(",")
    cells = lines[1].split(",")  # row 2 holds a vision sample
    for c in ("bearing_x", "bearing_y", "bearing_z"):
        cells[header.index(c)] = cell
    lines[1] = ",".join(cells)
    p = tmp_path / "m.csv"
    p.write_text("\n".join(lines) + "\n")
    assert np.isnan(read_log(p).bearing[0]).all()


def test_row_numbers_are_file_lines_despite_blank_lines(tmp_path: Path) -> None:
    lines = _csv_text(_log(12, 4)).splitlines()
    cells = lines[8].split(",")
    cells[1] = "inf"
    lines[8] = ",".join(cells)
    lines.insert(3, "")
    lines.insert(5, "")
    p = tmp_path / "blank.csv"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as e:
        read_log(p)
    assert e.value.row == 11 and e.value.where == "omega_B_x"


def test_complex_and_text_columns_in_binary_files(tmp_path: Path) -> None:
    log = _log(10)
    write_log(tmp_path / "a.npz", log)
    z = dict(np.load(tmp_path / "a.npz"))
    z["a_B_x"] = z["a_B_x"] + 1j
    np.savez(tmp_path / "c.npz", **z)
    with pytest.raises(InputError, match="complex"):
        read_log(tmp_path / "c.npz")
    z["a_B_x"] = np.array(["1.0"] * 10)
    np.savez(tmp_path / "s.npz", **z)
    with pytest.raises(InputError, match="not real numbers"):
        read_log(tmp_path / "s.npz")


def test_damaged_binary_files(tmp_path: Path) -> None:
    write_log(tmp_path / "a.parquet", _log(10))
    raw = (tmp_path / "a.parquet").read_bytes()
    (tmp_path / "b.parquet").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "c.npz").write_bytes(b"not a zip")
    for name in ("b.parquet", "c.npz"):
        with pytest.raises(InputError) as e:
            read_log(tmp_path / name)
        assert name in str(e.value) and len(str(e.value)) < 200


def test_streams_log_keeps_every_sample_at_its_time() -> None:
    t = np.arange(10) * 0.01
    imu = np.ones((10, 3))
    t_vis = np.array([0.0, 0.0151, 0.05, 0.0899])
    b = np.tile([0.0, 0.0, 1.0], (4, 1))
    log = streams_log(t, imu, imu, None, imu, imu, t_vis, b, b)
    vis_t = log.t[np.isfinite(log.bearing[:, 0])]
    assert np.array_equal(vis_t, t_vis)  # nothing moved to a nearby IMU time
    assert len(log.t) == 12  # two vision samples between IMU rows got rows of their own
    assert int(log.has_uav.sum()) == 10 and np.array_equal(log.t[log.has_uav], t)


def test_p_columns_name_every_riccati_state_of_every_observer():
    """One name per diagonal entry, in the state order of ``ObserverParams.n`` (the yaw at index 6 for the coupled
    observer, the accelerometer biases at ``i_bias``, the relative yaw-rate bias last)."""
    from relnav.io import p_columns
    from relnav.observers.params import ObserverParams

    for p in (
        ObserverParams.cascade(),
        ObserverParams.coupled_default(),
        ObserverParams.cascade(estimate_bias=True),
        ObserverParams.coupled_default(estimate_bias=True, yaw_rate_bias_state=False),
        ObserverParams.coupled_default(estimate_bias=True),
    ):
        names = p_columns(p.n)
        assert len(names) == len(set(names)) == p.n
        assert all(not n[2:].isdigit() for n in names)  # no placeholder names
        if p.coupled:
            assert names[6] == "P_theta"
        if p.estimate_bias:
            assert names[p.i_bias] == "P_baB_x" and names[p.i_bias + 5] == "P_baT_z"
        assert (names[-1] == "P_psi") == p.has_yaw_rate_bias
