"""Damaged and hostile flight-log inputs: bit-flipped and truncated ROS 1 bags (plain and lz4), ROS 2 MCAP bags, ULog,
DataFlash and MAVLink telemetry logs through ``relnav estimate FILE --map MAP`` and ``estimate_log``; FIFOs and
devices as logs or maps; log maps that are too big, too deep, not UTF-8, or name files by relative, absolute and
``..`` paths; pymavlink reading files as files (not addresses or programs).

A damaged file either gives exit 2 with one line ``relnav: error: ...`` (an InputError from the library), or exit
0 with a finite output (a damage the reader sees is a ``damaged`` warning naming the file and the byte).  The fixtures
are the project's own writers (tests/helpers.py) and the real PX4 sample log.
``RELNAV_FUZZ_EXAMPLES`` sets the number of damaged copies per family (CI: 3).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import socket
import struct
import threading
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("pyulog")
pytest.importorskip("pymavlink")

import relnav.logs as logs
from relnav.cli import main
from relnav.errors import ConfigError, InputError
from relnav.filecheck import MAX_CONFIG_BYTES, DamagedFileError, read_toml, reader_errors
from relnav.pipeline import estimate_log
from relnav.sim.scenarios import get

from helpers import write_bag, write_dataflash, write_map

N_CASES = max(1, int(os.environ.get("RELNAV_FUZZ_EXAMPLES", "40")) // 13)  # 40 (CI) -> 3 per family
ULOG = Path(__file__).parent / "data" / "px4" / "sample.ulg"


# ------------------------------------------------------------------------------------------ fixtures


#: ROS 1 chunk size of the damaged bags: a short bag then has several, so a damaged chunk has messages before it
SMALL_CHUNKS = 48 * 1024


def _imu_csv(path: Path) -> Path:
    t = np.arange(0, 3001, 5.0)  # ms
    rows = ["t,omega_B_x,omega_B_y,omega_B_z,a_B_x,a_B_y,a_B_z"] + [f"{x:g},0,0,0,0,0,-9.81" for x in t]
    path.write_text("\n".join(rows) + "\n")
    return path


def _tlog(path: Path, m: int = 40) -> Path:
    """MAVLink 2 LANDING_TARGET messages in a .tlog (8-byte stamps), as tests/test_logs_formats.py writes them."""
    from pymavlink.dialects.v20 import common as mav

    mv = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    buf = bytearray()
    for k in range(m):
        msg = mav.MAVLink_landing_target_message(
            int((1.0 + 0.05 * k) * 1e6),
            0,
            mav.MAV_FRAME_BODY_FRD,
            0.1,
            -0.1,
            5.0,
            0.1,
            0.1,
            0.0,
            0.0,
            0.0,
            [1, 0, 0, 0],
            0,
            k % 2,
        )
        buf += struct.pack(">Q", int((1.7e9 + k) * 1e6)) + msg.pack(mv)
    path.write_bytes(bytes(buf))
    return path


def _whole_ulog_prefix(dst: Path, nbytes: int = 300_000) -> Path:
    """The sample ULog's definitions and first messages, cut at a message boundary: a whole, short ULog."""
    data = ULOG.read_bytes()
    pos = 16
    while pos + 3 <= len(data):
        size = data[pos] | (data[pos + 1] << 8)
        if pos + 3 + size > nbytes:
            break
        pos += 3 + size
    dst.write_bytes(data[:pos])
    return dst


@dataclasses.dataclass(frozen=True)
class Family:
    """One damaged-file family: ``target`` is the file to damage, ``log``/``log_map`` what relnav is run on."""

    name: str
    target: Path
    log: Path
    log_map: Path
    detectable_cut: bool  # a truncation is always seen (a bag loses its index or summary)


@pytest.fixture(scope="module")
def families(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Family]:
    base = tmp_path_factory.mktemp("hostile")
    short = dataclasses.replace(get("paper-cascade"), duration=2.5).simulate(3)
    out: dict[str, Family] = {}
    bag = write_bag(base / "plain.bag", "ros1", data=short, delays=False, chunk_bytes=SMALL_CHUNKS)
    lz4 = write_bag(base / "lz4.bag", "ros1", data=short, delays=False, lz4=True, chunk_bytes=SMALL_CHUNKS)
    mcap_dir = write_bag(base / "bag_mcap", "mcap", data=short, delays=False)
    bag_map = write_map(base / "bag_map.toml")
    out["ros1"] = Family("ros1", bag, bag, bag_map, True)
    out["ros1-lz4"] = Family("ros1-lz4", lz4, lz4, bag_map, True)
    out["mcap"] = Family("mcap", next(mcap_dir.glob("*.mcap")), mcap_dir, bag_map, True)
    empty = base / "empty.toml"
    empty.write_text("")
    ulg = _whole_ulog_prefix(base / "short.ulg")
    out["ulog"] = Family("ulog", ulg, ulg, empty, False)
    rng = np.random.default_rng(5)
    t = 12.5 + np.arange(400) * 0.0025
    write_dataflash(
        base / "f.bin",
        t,
        rng.normal(scale=0.2, size=(400, 3)),
        np.array([0.1, -0.2, -9.8]) + rng.normal(scale=0.05, size=(400, 3)),
    )
    out["dataflash"] = Family("dataflash", base / "f.bin", base / "f.bin", empty, False)
    tl = base / "tlog"
    tl.mkdir()
    (tl / "m.toml").write_text('time_unit = "ms"\n[vision]\nlog = "lt.tlog"\nkind = "landing_target"\n')
    out["tlog"] = Family("tlog", _tlog(tl / "lt.tlog"), _imu_csv(tl / "imu.csv"), tl / "m.toml", False)
    return out


def _damage(data: bytes, seed: int) -> tuple[bytes, str]:
    """A seeded damage: one flipped bit, 8 bytes inverted, a truncation, or a zeroed 512-byte block."""
    rng = np.random.default_rng(seed)
    b = bytearray(data)
    mode = ("flip", "flip8", "cut", "zeros")[seed % 4]
    if mode == "flip":
        b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
    elif mode == "flip8":
        for i in rng.integers(0, len(b), 8):
            b[int(i)] ^= 0xFF
    elif mode == "cut":
        b = b[: int(rng.integers(1, len(b)))]
    else:
        i = int(rng.integers(len(b)))
        b[i : i + 512] = bytes(len(b[i : i + 512]))
    return bytes(b), mode


@contextlib.contextmanager
def _damaged_copy(fam: Family, tmp: Path, seed: int) -> Iterator[tuple[Family, str]]:
    """A copy of the family's files with the target damaged."""
    d = tmp / f"{fam.name}-{seed}"
    src = fam.log if fam.log.is_dir() else fam.log.parent
    shutil.copytree(src, d)
    shutil.copy(fam.log_map, d / "map.toml")
    rel = fam.target.relative_to(src)
    data, mode = _damage(fam.target.read_bytes(), seed)
    (d / rel).write_bytes(data)
    log = d if fam.log.is_dir() else d / fam.log.name
    yield dataclasses.replace(fam, target=d / rel, log=log, log_map=d / "map.toml"), mode
    shutil.rmtree(d, ignore_errors=True)


def _check_cli(fam: Family, out: Path, capsys: pytest.CaptureFixture[str], what: str) -> int:
    rc = main(["estimate", str(fam.log), "--map", str(fam.log_map), "-o", str(out)])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc in (0, 2), f"{what}: exit {rc}: {err[-1:]}"
    assert not [ln for ln in err if "internal error" in ln or ln.startswith("Traceback")], f"{what}: {err}"
    if rc == 2:
        errors = [ln for ln in err if ln.startswith("relnav: error: ")]
        assert len(errors) == 1 and err[-1] == errors[0], f"{what}: {err}"
        assert all(ln.startswith(("relnav: error: ", "relnav: warning: ")) for ln in err), f"{what}: {err}"
    else:
        import pandas as pd

        df = pd.read_csv(out)
        cols = [c for c in df.columns if c.startswith(("R_", "xi_", "v_"))]
        assert len(df) and np.isfinite(df[cols].to_numpy(float)).all(), f"{what}: non-finite output"
    return rc


def _check_library(fam: Family, what: str) -> str:
    try:
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            res = estimate_log(fam.log, None, log_map=fam.log_map)
    except InputError as e:
        assert "\n" not in str(e), what
        return "error"
    for name in ("t", *(f"R_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)), "xi_x", "v_z"):
        assert np.isfinite(res[name]).all(), f"{what}: non-finite {name}"
    return "damaged" if [x for x in w if "damaged" in str(x.message)] else "clean"


# ------------------------------------------------------------------------------ damaged-file families


@pytest.mark.parametrize("name", ["ros1", "ros1-lz4", "mcap", "ulog", "dataflash", "tlog"])
def test_damaged_logs_one_line_or_read_up_to_the_damage(
    families: dict[str, Family], name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for seed in range(N_CASES):
        with _damaged_copy(families[name], tmp_path, seed) as (fam, mode):
            what = f"{name} seed {seed} ({mode})"
            rc = _check_cli(fam, tmp_path / "out.csv", capsys, what)
            lib = _check_library(fam, what)
            assert (rc == 2) == (lib == "error"), what  # the CLI is the library plus one line
            if mode == "cut" and fam.detectable_cut:
                assert lib in ("damaged", "error"), f"{what}: a truncated bag read without a warning"


# seeds (of _damage on the fixtures above) that gave "internal error" before damaged bags were read up to the damage:
# rosbags' AssertionError, AnyReaderError (ros1 5, 17), lz4's RuntimeError, rosbags' ReaderError (ros1-lz4 3, 4),
# ReaderError "Truncated record", OverflowError (mcap 5, 29)
REGRESSION = [("ros1", 5), ("ros1", 17), ("ros1-lz4", 3), ("ros1-lz4", 4), ("mcap", 5), ("mcap", 29)]


@pytest.mark.parametrize("name,seed", REGRESSION)
def test_damaged_bags_that_were_internal_errors(
    families: dict[str, Family], name: str, seed: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with _damaged_copy(families[name], tmp_path, seed) as (fam, mode):
        what = f"{name} seed {seed} ({mode})"
        rc = _check_cli(fam, tmp_path / "out.csv", capsys, what)
        lib = _check_library(fam, what)
        assert lib in ("damaged", "error") and (rc == 2) == (lib == "error"), what


def test_damaged_bag_keeps_the_messages_before_the_damage(families: dict[str, Family], tmp_path: Path) -> None:
    """A bag whose index opens but whose third chunk is garbled: the messages of the chunks before are read (the
    same values as the whole bag's), with one warning naming the file and the byte."""
    fam = families["ros1"]
    whole = _quiet(lambda: logs.read_full(fam.log, fam.log_map))
    raw = bytearray(fam.log.read_bytes())
    chunks = [i for i in _chunk_offsets(bytes(raw))]
    assert len(chunks) >= 4
    raw[chunks[2] + 40 : chunks[2] + 48] = b"\xff" * 8  # inside the third chunk's first record header
    bad = tmp_path / "bad.bag"
    bad.write_bytes(bytes(raw))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        data = logs.read_full(bad, fam.log_map)
    msg = [str(x.message) for x in w if "damaged" in str(x.message)]
    assert len(msg) == 1 and str(bad) in msg[0] and "byte" in msg[0] and "stopping at" in msg[0], msg
    k = int(data.log.has_uav.sum())
    assert 0 < k < int(whole.log.has_uav.sum())
    np.testing.assert_array_equal(data.log.omega_B[data.log.has_uav], whole.log.omega_B[whole.log.has_uav][:k])


def _chunk_offsets(data: bytes) -> list[int]:
    """File offsets of a ROS 1 bag's chunk records (op 0x05)."""
    from relnav.logs.ros import _ros1_records

    out, pos = [], 13
    for hdr, _body, end in _ros1_records(data, 13):
        if hdr.get("op") == b"\x05":
            out.append(pos)
        pos = end
    return out


def _quiet(fn: Callable[[], Any]) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn()


def test_dataflash_damage_is_one_warning_with_its_offset(
    families: dict[str, Family], tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """A garbled record header: pymavlink skips the record.  Its Cython indexer printed every skipped byte to the
    process's stderr (36 lines here), past Python's redirection; now one warning says where."""
    raw = bytearray(families["dataflash"].log.read_bytes())
    at = 2 * 89 + 100 * (3 + struct.calcsize("<QBffffff"))  # two FMT records, then IMU records
    assert raw[at : at + 3] == b"\xa3\x95\x81"
    raw[at] = 0
    f = tmp_path / "f.bin"
    f.write_bytes(bytes(raw))
    rc = main(["estimate", str(f), "--map", str(families["dataflash"].log_map), "-o", str(tmp_path / "o.csv")])
    out, err = capfd.readouterr()
    assert rc == 0 and "bad header" not in out + err
    dmg = [ln for ln in err.splitlines() if "damaged" in ln]
    assert len(dmg) == 1 and f"at byte {at};" in dmg[0] and str(f) in dmg[0], err


def test_ulog_corruption_message_not_on_stdout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """pyulog prints "File corruption detected" on stdout; relnav says it once, as a warning naming the byte."""
    raw = bytearray(_whole_ulog_prefix(tmp_path / "s.ulg").read_bytes())
    pos = 16
    while pos < 200_000:  # to a message boundary: 16-byte header, then uint16 size, uint8 type, payload
        pos += 3 + (raw[pos] | (raw[pos + 1] << 8))
    raw[pos + 2] = 0  # message type 0: pyulog calls it corruption and resynchronises
    f = tmp_path / "bad.ulg"
    f.write_bytes(bytes(raw))
    (tmp_path / "m.toml").write_text("")
    rc = main(["estimate", str(f), "--map", str(tmp_path / "m.toml"), "-o", str(tmp_path / "o.csv")])
    cap = capsys.readouterr()
    assert rc == 0 and "file corruption detected" not in cap.out.lower()
    dmg = [ln for ln in cap.err.splitlines() if "damaged ULog" in ln]
    assert len(dmg) == 1 and f"at byte {pos};" in dmg[0] and "pyulog skipped" in dmg[0], cap.err


# ------------------------------------------------------------------------ the one place of the mapping


def test_reader_errors_maps_third_party_errors_with_offsets(tmp_path: Path) -> None:
    class ReaderError(Exception):
        pass

    # rosbags' "at offset" counts from a decompressed chunk's start: the file position comes from the reader
    with pytest.raises(DamagedFileError) as e:
        with reader_errors(tmp_path / "x.mcap", "rosbags", offset=lambda: 1048619):
            raise ReaderError("Truncated record at offset 435936: expected 16711786 bytes,\n got 612883.")
    assert e.value.offset == 1048619 and isinstance(e.value, InputError) and e.value.__cause__ is not None
    assert str(e.value) == (
        f"{tmp_path / 'x.mcap'}: damaged or unreadable rosbags file at byte 1048619 (ReaderError: "
        f"Truncated record at offset 435936: expected 16711786 bytes, got 612883.)"
    )
    with pytest.raises(DamagedFileError) as e:  # the reader cannot say where: no offset
        with reader_errors("f.bag", "rosbags", offset=lambda: 1 // 0):
            raise AssertionError
    assert e.value.offset is None and e.value.reason == "AssertionError"
    with pytest.raises(DamagedFileError) as e:
        with reader_errors("f.bag", "rosbags"):
            raise ValueError("x" * 1000)
    assert len(e.value.reason) == 200 and e.value.reason.endswith("...")
    with pytest.raises(DamagedFileError, match="RecursionError"):
        with reader_errors("f.ulg", "pyulog"):
            raise RecursionError("maximum recursion depth exceeded")
    for own in (InputError("bad"), FileNotFoundError(2, "No such file"), KeyboardInterrupt()):
        with pytest.raises(type(own)):
            with reader_errors("f", "x"):
                raise own


# ------------------------------------------------------------------------- FIFOs, devices, sockets


@contextlib.contextmanager
def _unblocking(fifo: Path) -> Iterator[None]:
    """If relnav opens the FIFO for reading, writers appear after 20 s and close it (end of file) as often as it is
    opened again: the test then fails instead of hanging."""
    done = threading.Event()

    def release() -> None:
        if done.wait(20):
            return
        while not done.wait(0.2):
            with contextlib.suppress(OSError):
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))

    th = threading.Thread(target=release, daemon=True)
    th.start()
    try:
        yield
    finally:
        done.set()
        th.join()


@pytest.mark.parametrize("kind", ["fifo", "zero"])
@pytest.mark.parametrize("name", ["x.bag", "x.mcap", "x.ulg", "x.bin", "x.tlog", "x.csv"])
def test_fifo_and_device_logs_refused_before_opening(
    tmp_path: Path, name: str, kind: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """A FIFO (which hung) and a symlink to /dev/zero (which grew without bound) as a log."""
    fifo = tmp_path / name
    os.mkfifo(fifo)
    zero = tmp_path / f"zero-{name}"
    zero.symlink_to("/dev/zero")
    (tmp_path / "m.toml").write_text("")
    for f in (fifo,) if kind == "fifo" else (zero,):
        with _unblocking(fifo):
            with pytest.raises(InputError, match="FIFO|device") as e:
                logs.read_full(f, tmp_path / "m.toml")
            assert str(f) in str(e.value)
            rc = main(["estimate", str(f), "--map", str(tmp_path / "m.toml"), "-o", str(tmp_path / "o.csv")])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and err[-1].startswith("relnav: error: ") and "only regular files" in err[-1]


def test_fifo_device_and_socket_in_a_map_refused(tmp_path: Path) -> None:
    """The map itself, and the files it names (a second log, the vision log, the camera file), as a FIFO, a
    /dev/zero symlink or a socket."""
    fifo = tmp_path / "p.toml"
    os.mkfifo(fifo)
    (tmp_path / "z.toml").symlink_to("/dev/zero")
    _imu_csv(tmp_path / "imu.csv")
    with _unblocking(fifo):
        for m in (fifo, tmp_path / "z.toml"):
            with pytest.raises(ConfigError, match=r"log map is (a FIFO|a device); only regular files"):
                logs.load_map(m)
        os.mkfifo(tmp_path / "lt.tlog")
        (tmp_path / "m.toml").write_text('time_unit = "ms"\n[vision]\nlog = "lt.tlog"\nkind = "landing_target"\n')
        with pytest.raises(InputError, match="lt.tlog: log is a FIFO"):
            logs.read_full(tmp_path / "imu.csv", tmp_path / "m.toml")
    with contextlib.closing(socket.socket(socket.AF_UNIX)) as s:
        s.bind(str(tmp_path / "cam.yaml"))
        (tmp_path / "c.toml").write_text('[camera]\nfile = "cam.yaml"\n')
        from relnav.logs.reader import _camera_file

        with pytest.raises(InputError, match="camera file .* is a socket"):
            _camera_file(logs.load_map(tmp_path / "c.toml").resolve("cam.yaml"))
    bag = tmp_path / "bagdir"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    os.mkfifo(bag / "bagdir_0.mcap")
    with _unblocking(bag / "bagdir_0.mcap"), pytest.raises(InputError, match="ROS 2 bag file is a FIFO"):
        logs.read_full(bag)


# ------------------------------------------------------------------------------------------ log maps


@pytest.mark.parametrize(
    "content,match",
    [
        (b"[uav_imu]\nsource = 'IMU'\n# " + b"x" * (MAX_CONFIG_BYTES + 10) + b"\n", "over the cap"),
        (b"a = " + b"[" * 5000 + b"]" * 5000 + b"\n", "nested too deeply"),
        (b"[target_imu]\nclock_offset" + b".a" * 1000 + b" = 1\n", "nests tables or arrays over"),  # no deep parse
        ("[uav_imu]\nsource = 'Gyro'  # caf\u00e9\n".encode("latin-1"), r"not UTF-8 text \(byte 0xe9 at byte 32"),
        (bytes(range(256)) * 4, "not UTF-8|not valid TOML"),
        (b"[uav_imu\nsource = 1\n", r"not valid TOML.*line 1"),
    ],
)
def test_hostile_maps_are_one_line_config_errors(
    tmp_path: Path, content: bytes, match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    m = tmp_path / "MAP.toml"
    m.write_bytes(content)
    with pytest.raises(ConfigError, match=match) as e:
        logs.load_map(m)
    assert str(e.value).startswith(f"{m}: ") and "\n" not in str(e.value)
    rc = main(["estimate", str(_imu_csv(tmp_path / "imu.csv")), "--map", str(m), "-o", str(tmp_path / "o.csv")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith(f"relnav: error: {m}: ")


def test_map_reports_every_unknown_key_and_names_the_file(tmp_path: Path) -> None:
    m = tmp_path / "MAP.toml"
    m.write_text(
        'tim_unit = "ms"\n[uav_imu]\nsorce = "IMU"\n[vision]\nkind = "pad_pose"\nuse_rnage = true\n[imu]\nx = 1\n'
    )
    with pytest.raises(ConfigError) as e:
        logs.load_map(m)
    s = str(e.value)
    assert s.startswith(f"{m}: tim_unit, uav_imu.sorce, vision.use_rnage, imu: ")
    for hint in (
        "'tim_unit' (did you mean 'time_unit'?)",
        "'sorce' (did you mean 'source'?) in [uav_imu]",
        "'use_rnage' (did you mean 'use_range'?) in [vision]",
        "unknown table or key 'imu'",
    ):
        assert hint in s, s
    assert "\n" not in s
    m.write_text('[vision]\nkind = "pad_pse"\n')  # a wrong value names the file too
    with pytest.raises(ConfigError, match=rf"^{m}: vision.kind: must be one of"):
        logs.load_map(m)


def test_map_paths_are_taken_from_the_map_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Relative paths from the map's folder whatever the working directory; absolute paths and '..' are allowed
    (a map is trusted input, docs/logs.md); an error names the resolved path."""
    logs_dir, maps = tmp_path / "data" / "flight1", tmp_path / "maps"
    logs_dir.mkdir(parents=True)
    maps.mkdir()
    _tlog(logs_dir / "lt.tlog")
    _imu_csv(logs_dir / "imu.csv")
    ref = None
    for name in ("../data/flight1/lt.tlog", str(logs_dir / "lt.tlog")):
        (maps / "m.toml").write_text(f'time_unit = "ms"\n[vision]\nlog = "{name}"\nkind = "landing_target"\n')
        monkeypatch.chdir(logs_dir)  # not the map's folder
        data = _quiet(lambda: logs.read_full("imu.csv", Path("../../maps/m.toml")))
        n = int(data.vision_rows.sum())
        assert n == 40 and (ref is None or n == ref)
        ref = n
    (maps / "m.toml").write_text('time_unit = "ms"\n[vision]\nlog = "lt.tlog"\nkind = "landing_target"\n')
    with pytest.raises(InputError, match=rf"vision.log: no such file '{maps / 'lt.tlog'}'"):
        _quiet(lambda: logs.read_full("imu.csv", maps / "m.toml"))


# ---------------------------------------------------------------- pymavlink: files, not addresses


def test_log_names_are_files_not_addresses_or_programs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """mavutil.mavlink_connection read a map's ``uds:``/``tcp:``/``udp:`` name as an address (a relative path from a
    map in the working directory keeps the prefix), and ran a file under a ``bin/`` folder as a program."""
    monkeypatch.chdir(tmp_path)
    _imu_csv(tmp_path / "imu.csv")
    for name in ("uds:lt.tlog", "udp:127.0.0.1:9.tlog", "tcp:127.0.0.1:9.tlog"):
        _tlog(tmp_path / name)
        Path("m.toml").write_text(f'time_unit = "ms"\n[vision]\nlog = "{name}"\nkind = "landing_target"\n')
        data = _quiet(lambda: logs.read_full(Path("imu.csv"), Path("m.toml")))
        assert int(data.vision_rows.sum()) == 40
    # a "telemetry log" under bin/ that is an executable script: read (and refused) as a log, never run
    (tmp_path / "bin").mkdir()
    script = tmp_path / "bin" / "x.tlog"
    script.write_text(f"#!/bin/sh\ntouch {tmp_path / 'ran'}\n")
    script.chmod(0o755)
    Path("m.toml").write_text('time_unit = "ms"\n[vision]\nlog = "bin/x.tlog"\nkind = "landing_target"\n')
    with pytest.raises(InputError, match="no LANDING_TARGET"):
        _quiet(lambda: logs.read_full(Path("imu.csv"), Path("m.toml")))
    assert not (tmp_path / "ran").exists()


def test_dataflash_bin_under_bin_folder_and_prefix_names(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(2)
    t = 1.0 + np.arange(200) * 0.005
    gyro = rng.normal(scale=0.1, size=(200, 3)).astype(np.float32).astype(float)
    acc = np.tile([0.0, 0.0, -9.8], (200, 1))
    (tmp_path / "bin").mkdir()
    for name in ("bin/flight.bin", "tcp:127.0.0.1:9.bin"):
        write_dataflash(tmp_path / name, t, gyro, acc)
        data = _quiet(lambda name=name: logs.read_full(Path(name)))
        np.testing.assert_array_equal(data.log.omega_B, gyro)


def test_read_toml_is_the_shared_checked_reader(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text("[a]\nb = 1\n")
    assert read_toml(f, "scenario") == {"a": {"b": 1}}
    with pytest.raises(InputError, match="scenario is not valid TOML") as e:
        f.write_text("[a\n")
        read_toml(f, "scenario", error=InputError)
    assert type(e.value) is InputError
    with pytest.raises(ConfigError, match="cannot read the scenario: No such file"):
        read_toml(tmp_path / "missing.toml", "scenario")


def test_camera_and_pad_files_checked(tmp_path: Path) -> None:
    from relnav.logs.map import LogMap
    from relnav.logs.reader import _camera_file, _pad_layout
    from relnav.vision import Pad

    (tmp_path / "cam.toml").write_text("size = [640, 480]\n")
    with pytest.raises(InputError, match=r"cam.toml: camera.file: not a camera TOML file .*'K'"):
        _camera_file(tmp_path / "cam.toml")
    (tmp_path / "cam.yaml").write_text("camera_matrix: [unclosed\n")
    with pytest.raises(InputError, match=r"cam.yaml: camera.file: not valid YAML"):
        _camera_file(tmp_path / "cam.yaml")
    levels = ["l0: &l0 [1, 1, 1, 1, 1, 1, 1, 1, 1]"] + [
        f"l{k}: &l{k} [" + ", ".join([f"*l{k - 1}"] * 9) + "]" for k in range(1, 10)
    ]
    (tmp_path / "bomb.yaml").write_text("\n".join(levels) + "\ncamera_matrix: {data: *l9}\n")  # 9**10 numbers
    with pytest.raises(InputError, match=r"bomb.yaml: camera.file: not a camera_info file .*at most 9 numbers"):
        _camera_file(tmp_path / "bomb.yaml")
    (tmp_path / "pad.toml").write_text("[aruco_grid]\nrows = 2\n")
    with pytest.raises(InputError, match=r"pad.toml: pad.layout: not a pad layout .*'cols'"):
        _pad_layout(
            dataclasses.replace(LogMap(base=tmp_path), pad=dataclasses.replace(LogMap().pad, layout="pad.toml")), Pad
        )


# ------------------------------------------------------------------- tables read through a log map


def test_table_bombs_through_a_map_refused_as_they_are_read(tmp_path: Path) -> None:
    """A .csv.gz holding one endless line (200 MB of zeros in 200 kB) and an .npz whose member expands to 80 MB:
    refused at relnav.io's cap (100x the file, at least 64 MiB) instead of held by pandas/numpy."""
    import gzip

    (tmp_path / "m.toml").write_text("")
    gz = tmp_path / "bomb.csv.gz"
    with gzip.open(gz, "wb", compresslevel=1) as f:
        f.write(b"t,omega_B_x,omega_B_y,omega_B_z,a_B_x,a_B_y,a_B_z\n0,")
        for _ in range(50):
            f.write(bytes(4 * 2**20))
    with pytest.raises(InputError, match=r"bomb.csv.gz: the gzip stream expands to more than \d+ bytes, the cap"):
        logs.read_full(gz, tmp_path / "m.toml")
    npz = tmp_path / "bomb.npz"
    np.savez_compressed(npz, t=np.zeros(10 * 2**20), omega_B_x=np.zeros(3))
    with pytest.raises(
        InputError,
        match=r"bomb.npz: member 't.npy' expands to 8388\d{4} bytes, over the cap of "
        r"67108864 bytes",
    ):
        logs.read_full(npz, tmp_path / "m.toml")
