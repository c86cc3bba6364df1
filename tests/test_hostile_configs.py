"""TOML files of the three scenario/spec loaders (relnav.sim.scenarios, relnav.landing.scenarios,
relnav.sweep.spec): latin-1, binary, nesting thousands deep, a FIFO -- each one ConfigError naming the file and the
cause -- and every unknown key reported at once."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable

import pytest

from relnav.cli import main
from relnav.errors import ConfigError
from relnav.landing import scenarios as landing
from relnav.sim import scenarios as sim


def _load_spec(p: Path) -> Any:
    from relnav.sweep.spec import load_spec

    return load_spec(p)


LOADERS: dict[str, tuple[Callable[[Path], Any], str]] = {
    "scenario": (sim.load_toml, "the scenario"),
    "landing": (landing.load_toml, "the landing scenario"),
    "spec": (_load_spec, "the sweep spec"),
}

DAMAGE: dict[str, tuple[bytes, str]] = {
    "latin-1": ('name = "caf\xe9"\n'.encode("latin-1"), "is not UTF-8 text (byte 0xe9 at byte 11"),
    "binary": (bytes(range(256)) * 4, "is not UTF-8 text (byte 0x80 at byte 128"),
    "nested arrays": (b"a = " + b"[" * 5000 + b"]" * 5000 + b"\n", "nested too deeply"),
    "nested inline tables": (b"a = " + b"{b = " * 5000 + b"1" + b"}" * 5000 + b"\n", "nested too deeply"),
    "dotted keys": (b".".join([b"a"] * 1000) + b" = 1\n", "nests tables or arrays over 32 deep"),
    "not TOML": (b"name = \n", "is not valid TOML"),
}


@pytest.mark.parametrize("loader", LOADERS)
@pytest.mark.parametrize("damage", DAMAGE)
def test_damaged_toml_is_a_config_error_naming_the_file_and_the_cause(tmp_path: Path, loader: str, damage: str) -> None:
    load, what = LOADERS[loader]
    content, cause = DAMAGE[damage]
    p = tmp_path / "bad.toml"
    p.write_bytes(content)
    with pytest.raises(ConfigError) as e:  # before: UnicodeDecodeError, RecursionError (internal errors)
        load(p)
    assert str(e.value).startswith(f"{p}: {what} ") and cause in str(e.value), str(e.value)


def test_a_fifo_scenario_is_refused_without_blocking(tmp_path: Path) -> None:
    import threading

    fifo = tmp_path / "s.toml"
    os.mkfifo(fifo)
    stop = threading.Event()

    def unblock() -> None:  # a reader that blocks on the FIFO (before: forever) is released after 5 s, and fails
        while not stop.wait(5.0):
            fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK) if _has_reader(fifo) else None
            if fd is not None:
                os.close(fd)

    t = threading.Thread(target=unblock, daemon=True)
    t.start()
    try:
        for load, what in LOADERS.values():
            with pytest.raises(ConfigError, match=f"{what} is a FIFO"):
                load(fifo)
    finally:
        stop.set()


def _has_reader(fifo: Path) -> bool:
    try:
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))  # ENXIO while nobody reads
        return True
    except OSError:
        return False


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "--scenario", "{p}", "-o", "{d}/o.csv"],
        ["land", "--scenario", "{p}", "--runs", "1"],
        ["sweep", "{p}", "--out", "{d}/o", "--scheduler", "synchronous"],
    ],
)
def test_damaged_toml_through_the_cli_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str]
) -> None:
    p = tmp_path / "bad.toml"
    p.write_bytes(b"a = " + b"[" * 5000 + b"]" * 5000 + b"\n")
    capsys.readouterr()
    assert main([a.format(p=p, d=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"relnav: error: {p}: ") and "nested too deeply" in err, err


def test_every_unknown_key_of_a_scenario_is_reported(tmp_path: Path) -> None:
    p = tmp_path / "s.toml"
    p.write_text(
        'base = "paper-cascade"\n[uav]\nrol = 1.0\n[sensors]\nbearing_nois = 0.1\n'
        '[sensors.uav_imu]\npreset = "consumer"\ngyro_densty = 1.0\n[gains]\nk_RR = 1.0\n'
    )
    with pytest.raises(ConfigError) as e:
        sim.load_toml(p)
    assert str(e.value) == (
        f"{p}: 4 unknown keys: uav.rol (did you mean roll?), sensors.bearing_nois (did you mean "
        "bearing_noise?), sensors.uav_imu.gyro_densty (did you mean gyro_density?), gains.k_RR "
        "(did you mean k_R?)"
    )
    p.write_text('base = "paper-cascade"\n[sensors]\nbearing_nois = 0.1\n')  # one: with the keys known there
    with pytest.raises(
        ConfigError,
        match=r"s.toml: unknown key sensors.bearing_nois \(did you mean bearing_noise\?\); "
        r"known: bearing_noise, ",
    ):
        sim.load_toml(p)


def test_every_unknown_key_of_a_landing_scenario_is_reported(tmp_path: Path) -> None:
    p = tmp_path / "l.toml"
    p.write_text('base = "ship-ss4"\n[deck]\nsped = 1.0\n[ekf]\nfoo = 1.0\n[observer_options]\nmax_dely = 0.1\n')
    with pytest.raises(ConfigError) as e:
        landing.load_toml(p)
    assert str(e.value) == (
        f"{p}: 3 unknown keys: deck.sped (did you mean speed?), ekf.foo, "
        "observer_options.max_dely (did you mean max_delay?)"
    )


def test_every_unknown_key_of_a_sweep_spec_is_reported(tmp_path: Path) -> None:
    p = tmp_path / "spec.toml"
    p.write_text('base = "paper-cascade"\nrunz = 3\nsed = 1\n')
    with pytest.raises(
        ConfigError,
        match=r"spec.toml: 2 unknown keys: runz \(did you mean runs\?\), sed \(did you "
        r"mean seed\?\); known: base, runs",
    ):
        _load_spec(p)
    p.write_text(
        'base = "paper-cascade"\n[fixed]\n"sensors.imu_rat" = 100.0\n[grid]\n"gains.k_RR" = [1.0]\n'
        '"sensors.bearing_noise" = [0.0]\n'
    )
    with pytest.raises(ConfigError) as e:
        _load_spec(p)
    assert str(e.value) == f"{p}: 2 unknown keys: fixed.sensors.imu_rat, grid.gains.k_RR"


def test_well_formed_files_still_load(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[1] / "examples"
    assert sim.load_toml(root / "ship_deck.toml").runs >= 1
    assert _load_spec(root / "sweep.toml").points
    p = tmp_path / "l.toml"
    p.write_text(
        'base = "truck"\n[deck]\nspeed = 8.0\n[sensors]\nvision_rate = 20.0\n[gains]\nk_R = 2.0\n'
        "[observer_options]\nmax_delay = 0.1\n"
    )
    sc = landing.load_toml(p)
    assert sc.deck.speed == 8.0 and sc.gains == {"k_R": 2.0}
