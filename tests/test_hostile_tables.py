"""Hostile and damaged table files (relnav.io): CR-only line ends, endless lines and headers, subnormal time steps,
decompression bombs (.csv.gz, .npz), FIFOs, bit flips in Parquet pages, SIGINT while writing a .csv.gz; and the
messages of a bad header.  Memory caps are checked in a child process that reports its own peak RSS, on files of
about 1 MB that would expand to 1 GiB (built from repeated compressed blocks, never from 1 GiB of data)."""

from __future__ import annotations

import gzip
import os
import random
import signal
import struct
import subprocess
import sys
import textwrap
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from relnav import io as rio
from relnav.cli import main
from relnav.errors import InputError
from relnav.io import IMU_COLUMNS, read_columns, read_log, write_log, write_table

HEADER = ",".join(("t",) + IMU_COLUMNS)
ROW = "0,0,0,0,0,-9.81,0,0,0,0,0,-9.81"


def _log_lines(n: int = 20, t0: float = 0.0, dt: float = 0.01) -> list[str]:
    return [HEADER] + [f"{t0 + k * dt!r},{ROW}" for k in range(n)]


def _cli_error(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    capsys.readouterr()
    assert main(list(argv)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("relnav: error: "), err
    return err


# ------------------------------------------------------------------------------------------ CSV text


def test_cr_only_line_ends_are_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "mac.csv"
    p.write_bytes("\r".join(_log_lines()).encode() + b"\r")
    err = _cli_error(capsys, "estimate", str(p), "-o", str(tmp_path / "o.csv"))
    assert "lone CR" in err
    gz = tmp_path / "mac.csv.gz"
    gz.write_bytes(gzip.compress(p.read_bytes()))
    with pytest.raises(InputError, match="lone CR"):
        read_log(gz)


def test_a_header_field_over_the_csv_modules_limit_is_read(tmp_path: Path) -> None:
    lines = _log_lines()
    p = tmp_path / "wide.csv"  # one extra column whose name has 140,000 characters (csv's default limit: 131,072)
    p.write_text("\n".join([lines[0] + "," + "x" * 140_000] + [ln + ",1" for ln in lines[1:]]) + "\n")
    log = read_log(p)
    assert len(log.t) == 20 and log.t[-1] == 0.19


def test_a_line_over_the_cap_is_refused(tmp_path: Path) -> None:
    lines = _log_lines()
    p = tmp_path / "long.csv"
    p.write_text("\n".join(lines[:3] + [lines[3] + "," + "9" * (rio.MAX_LINE_BYTES + 10)] + lines[4:]) + "\n")
    with pytest.raises(InputError, match=r"line 4 is longer than 1048576 bytes"):
        read_log(p)


def test_subnormal_time_steps_are_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "tiny.csv"
    p.write_text("\n".join([HEADER] + [f"{k * 5e-324!r},{ROW}" for k in range(1, 21)]) + "\n")
    err = _cli_error(capsys, "estimate", str(p), "-o", str(tmp_path / "o.csv"))
    assert "row 3, column t: UAV IMU time step 4.94e-324 s is shorter than 1e-09 s" in err


def test_a_bad_header_names_every_missing_column_and_the_docs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "few.csv"
    p.write_text("t,omega_B_x,a_B_y,omega_T_x,omega_T_y,omega_T_z\n0,0,0,0,0,0\n")
    err = _cli_error(capsys, "estimate", str(p), "-o", str(tmp_path / "o.csv"))
    assert "missing columns omega_B_y/_z, a_B_x/_z, a_T_x/_y/_z (7); docs/io.md lists the columns" in err
    p.write_text(HEADER.replace(",a_T_z", "") + "\n")
    with pytest.raises(InputError, match=r"missing column 'a_T_z'; docs/io.md"):
        read_log(p)


# ------------------------------------------------------------------------------------------ bombs and FIFOs


def _gzip_of_repeats(block: bytes, times: int, head: bytes = b"") -> bytes:
    """A multi-member gzip stream holding ``head + block * times``, built from one compressed block."""
    member = gzip.compress(block, compresslevel=9)
    return (gzip.compress(head) if head else b"") + member * times


def _npz_with_huge_member(path: Path, name: str, n_bytes: int) -> None:
    """An .npz whose member ``name`` is a float64 array of ``n_bytes`` of zeros, deflated: ~1 KB per MiB, written
    by hand from one compressed block repeated (a full flush makes every block's code identical)."""
    hdr = {"descr": "<f8", "fortran_order": False, "shape": (n_bytes // 8,)}
    head = np.lib.format.magic(1, 0)
    text = repr(hdr).encode("latin1")
    text += b" " * ((64 - (len(head) + 2 + len(text) + 1) % 64) % 64) + b"\n"
    head += struct.pack("<H", len(text)) + text
    co = zlib.compressobj(9, zlib.DEFLATED, -15)
    mib = 2**20
    first = co.compress(head) + co.flush(zlib.Z_FULL_FLUSH)
    block = co.compress(b"\0" * mib) + co.flush(zlib.Z_FULL_FLUSH)
    data = first + block * (n_bytes // mib) + co.flush(zlib.Z_FINISH)
    usize, csize = len(head) + n_bytes, len(data)
    fname = f"{name}.npy".encode()
    crc = 0  # never reached: the sizes are refused first (and a bomb's CRC would be checked only at its end)
    local = struct.pack("<4s5H3I2H", b"PK\x03\x04", 20, 0, 8, 0, 0, crc, csize, usize, len(fname), 0) + fname
    central = (
        struct.pack("<4s6H3I5H2I", b"PK\x01\x02", 20, 20, 0, 8, 0, 0, crc, csize, usize, len(fname), 0, 0, 0, 0, 0, 0)
        + fname
    )
    end = struct.pack("<4s4H2IH", b"PK\x05\x06", 0, 0, 1, 1, len(central), len(local) + csize, 0)
    path.write_bytes(local + data + central + end)


_PEAK = textwrap.dedent("""
    import sys
    from relnav.errors import InputError
    from relnav.io import read_columns, read_log
    for p in sys.argv[1:]:
        try:
            (read_columns if p.endswith(".npz") else read_log)(p)
            print("read", p)
        except InputError as e:
            print("refused", p, e)
    # this process's own peak (ru_maxrss would keep the forking parent's through the exec)
    hwm = next(ln for ln in open("/proc/self/status") if ln.startswith("VmHWM:"))
    print("peak_mb", int(hwm.split()[1]) // 1024)
""")


def _run_child(code: str, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(Path(rio.__file__).parents[1])}
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="measures the peak RSS through /proc")
def test_decompression_bombs_are_refused_as_they_stream(tmp_path: Path) -> None:
    mib, gib = 2**20, 2**30
    line = tmp_path / "line.csv.gz"  # the header, then one line of 1 GiB
    line.write_bytes(_gzip_of_repeats(b"0" * (8 * mib), gib // (8 * mib), head=(HEADER + "\n" + "0,").encode()))
    rows = tmp_path / "rows.csv.gz"  # the header, then 436 MB of short rows (16 million: 1.7 GB as numbers)
    rows.write_bytes(
        _gzip_of_repeats((ROW.replace("-9.81", "1") + ",0\n").encode() * (mib // 4), 64, head=(HEADER + "\n").encode())
    )
    npz = tmp_path / "big.npz"  # a member of 1 GiB of zeros
    _npz_with_huge_member(npz, "t", gib)
    assert max(f.stat().st_size for f in (line, rows, npz)) < 2 * mib
    r = _run_child(_PEAK, str(line), str(rows), str(npz))
    out = r.stdout
    assert r.returncode == 0, r.stderr
    assert f"refused {line} {line}: line 2 is longer than 1048576 bytes" in out
    assert (
        f"refused {rows} {rows}: the gzip stream expands to more, over the cap of {rio.expansion_cap(rows)} "
        "bytes" in out
    )
    assert f"refused {npz} {npz}: member 't' expands to {gib + 128} bytes, over the cap" in out
    assert int(out.split("peak_mb")[1]) < 400  # the reads stop at the caps (before: several GB)


def test_the_npy_header_must_fit_its_member(tmp_path: Path) -> None:
    import io
    import zipfile

    buf = io.BytesIO()
    np.save(buf, np.arange(4.0))
    member = buf.getvalue().replace(b"'shape': (4,)", b"'shape': (9,)")  # a header promising more than is there
    p = tmp_path / "lie.npz"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("t.npy", member)
    with pytest.raises(InputError, match=r"t of lie.npz: the header declares 72 bytes of data, the member holds 32"):
        read_columns(p)


def test_a_fifo_is_refused_before_it_is_opened(tmp_path: Path) -> None:
    fifo = tmp_path / "log.csv"
    os.mkfifo(fifo)
    code = "import sys\nfrom relnav.cli import main\nsys.exit(main(['estimate', sys.argv[1], '-o', sys.argv[2]]))"
    r = _run_child(code, str(fifo), str(tmp_path / "o.csv"), timeout=60)  # a hang (before: forever) fails here
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "is a FIFO; only regular files are read" in r.stderr
    for reader in (read_log, read_columns):
        with pytest.raises(InputError, match="a FIFO"):
            reader(fifo)


# ------------------------------------------------------------------------------------------ Parquet page checksums


def _column_chunks(path: Path) -> list[tuple[int, int]]:
    import pyarrow.parquet as pq

    meta = pq.ParquetFile(path).metadata
    spans = []
    for i in range(meta.num_row_groups):
        for j in range(meta.num_columns):
            c = meta.row_group(i).column(j)
            start = c.dictionary_page_offset or c.data_page_offset
            spans.append((start, start + c.total_compressed_size))
    return spans


def test_bit_flips_in_parquet_pages_are_errors_never_other_numbers(tmp_path: Path) -> None:
    pytest.importorskip("pyarrow")
    rng = np.random.default_rng(7)
    n = 4000
    t = np.arange(n) * 0.005
    imu = [rng.standard_normal((n, 3)) for _ in range(4)]
    good = tmp_path / "log.parquet"
    write_log(
        good,
        rio.Log(
            t=t,
            omega_B=imu[0],
            a_B=imu[1],
            omega_T=imu[2],
            a_T=imu[3],
            bearing=np.full((n, 3), np.nan),
            normal=np.full((n, 3), np.nan),
        ),
    )
    ref = read_log(good)
    data = good.read_bytes()
    spans = [s for s in _column_chunks(good) if s[1] - s[0] > 200]  # the columns with values (not all-NaN)
    pick = random.Random(7)
    errors = 0
    for k in range(20):
        lo, hi = spans[k % len(spans)]
        flipped = bytearray(data)
        flipped[pick.randrange(lo, hi)] ^= 1 << pick.randrange(8)
        bad = tmp_path / f"flip{k}.parquet"
        bad.write_bytes(bytes(flipped))
        try:
            got = read_log(bad)
        except InputError as e:
            assert "damaged Parquet file" in str(e) or "not a readable Parquet file" in str(e)
            errors += 1
            continue
        for g in ("t", "omega_B", "a_B", "omega_T", "a_T"):  # a flip in a page header's statistics changes nothing
            assert np.array_equal(getattr(got, g), getattr(ref, g)), (k, g)
    assert errors >= 18  # before: 8 of 20 gave other numbers and no error


# ------------------------------------------------------------------------------------------ SIGINT during a write


_WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from relnav.io import write_table
    cols = {"a": np.random.default_rng(1).standard_normal(300_000), "b": np.arange(3e5)}
    print("ready", flush=True)
    try:
        while True:
            write_table(sys.argv[1], cols)
    except KeyboardInterrupt:
        print("interrupted", flush=True)
        sys.exit(130)
""")


def test_no_python_code_runs_inside_the_csv_gz_writer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A Ctrl-C is raised in Python code: polars writing into a Python gzip stream turned one into an OSError
    (and, raised in its writer threads, aborted the interpreter).  The writer is native from end to end now."""

    def interrupted(self: object, data: object) -> int:
        raise KeyboardInterrupt

    monkeypatch.setattr(gzip.GzipFile, "write", interrupted)
    target = tmp_path / "out.csv.gz"
    x = np.random.default_rng(3).standard_normal(200_000)
    write_table(target, {"a": x})
    monkeypatch.undo()
    assert np.array_equal(read_columns(target)["a"], x)


def test_sigint_while_writing_csv_gz_is_a_clean_keyboard_interrupt(tmp_path: Path) -> None:
    target = tmp_path / "out.csv.gz"
    write_table(target, {"a": np.array([1.0, 2.0])})  # the previous output
    env = {**os.environ, "PYTHONPATH": str(Path(rio.__file__).parents[1])}
    for delay in (0.6,):  # the writes loop: the signal lands in one (before: now and then SIGABRT, exit -6)
        p = subprocess.Popen(
            [sys.executable, "-X", "faulthandler", "-c", _WRITER, str(target)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
        assert p.returncode == 130 and "interrupted" in out, (p.returncode, err[-2000:])
        assert "Fatal Python error" not in err
        back = read_columns(target)  # the previous file, or a complete new one: never a damaged one
        assert list(back) in (["a"], ["a", "b"]) and len(back["a"]) in (2, 300_000)
        assert not [q for q in tmp_path.iterdir() if q.name.endswith(".part")]
