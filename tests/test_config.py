"""One rule for configuration values: scenario files, landing scenarios, sweep specs and ``--gain`` convert and
check values with :mod:`relnav.config`, and report unknown keys the same way."""

from __future__ import annotations

import ast
import typing
from pathlib import Path

import pytest

from relnav import config
from relnav.errors import ConfigError
from relnav.landing import scenarios as landing
from relnav.observers.params import ObserverParams
from relnav.sim import scenarios as sim
from relnav.sweep.spec import load_spec

SRC = Path(__file__).resolve().parents[1] / "src" / "relnav"


@pytest.mark.parametrize(
    "value,typ,expected",
    [
        (2, float, 2.0),
        (2.5, float, 2.5),
        ("inf", float, float("inf")),
        (3, int, 3),
        (True, bool, True),
        ("hold", str, "hold"),
        ([1, 2, 3], tuple[float, float, float], (1.0, 2.0, 3.0)),
        ([1, 2.5], tuple[float, ...], (1.0, 2.5)),
    ],
)
def test_convert_accepts_well_formed_values(value: object, typ: object, expected: object) -> None:
    out = config.convert(value, typ, where="k")
    assert out == expected and type(out) is type(expected)


@pytest.mark.parametrize(
    "value,typ,kw,needle",
    [
        (True, float, {}, "expected a number"),
        ("1.0", float, {}, "expected a number"),
        (float("inf"), float, {"finite": True}, "finite"),
        (True, int, {}, "expected an integer"),
        (1.5, int, {}, "expected an integer"),
        (2**63, int, {}, "<= 9223372036854775807"),
        (0, int, {"low": 1}, ">= 1"),
        (1, bool, {}, "true/false"),
        ("x", str, {"choices": ("a", "b")}, "one of a, b"),
        ([1, 2], tuple[float, float, float], {}, "expected 3 values"),
        ([1, True, 3], tuple[float, float, float], {}, "k[1]: expected a number"),
    ],
)
def test_convert_rejects_with_one_line_naming_the_key(value: object, typ: object, kw: dict, needle: str) -> None:
    with pytest.raises(ConfigError, match=r"^k(\[\d\])?: ") as e:
        config.convert(value, typ, where="k", **kw)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_integer_beyond_64_bits_in_a_scenario_file_is_rejected(tmp_path: Path) -> None:
    # TOML integers are 64-bit; tomllib reads more digits, which the scenario then carried as a Python int
    p = tmp_path / "s.toml"
    p.write_text("runs = 99999999999999999999\n")
    with pytest.raises(ConfigError, match=r"s.toml: runs: expected an integer <= 9223372036854775807"):
        sim.load_toml(p)


def test_gain_text_and_file_value_give_the_same_objects(tmp_path: Path) -> None:
    """``--gain NAME=TEXT`` is the file's value after parsing the text (:func:`relnav.config.parse_text`, which
    ``relnav estimate --gain`` calls): same types, same values."""
    text = {"k_R": "2.5", "D": "40", "gamma_rule": "false", "p_BC": "0.1,0,-0.2", "gate_reacquire": "3"}
    toml = {"k_R": "2.5", "D": "40", "gamma_rule": "false", "p_BC": "[0.1, 0, -0.2]", "gate_reacquire": "3"}
    hints = typing.get_type_hints(ObserverParams)
    assert all(k in hints for k in text)
    p = tmp_path / "g.toml"
    p.write_text("[gains]\n" + "".join(f"{k} = {v}\n" for k, v in toml.items()))
    import tomllib

    from_file = config.check_table(tomllib.loads(p.read_text())["gains"], hints, "gains")  # what the loaders do
    from_text = {k: config.parse_text(v, hints[k], where=f"--gain {k}") for k, v in text.items()}
    assert from_text == from_file
    assert ObserverParams.cascade(**from_text) == sim.load_toml(p).params()
    assert {k: type(v) for k, v in from_text.items()} == {k: type(v) for k, v in from_file.items()}
    assert all(type(x) is float for x in from_text["p_BC"])


@pytest.mark.parametrize(
    "text,needle",
    [
        ("k_R=1_0", "expected a value like"),
        ("k_R=inf", "expected a value like"),
        ("gamma_rule=yes", "expected a value like"),
        ("gate_reacquire=" + "9" * 19, "at most 18 digits"),
        ("p_BC=1,2", "expected 3 finite numbers"),
    ],
)
def test_bad_gain_text_is_one_error_line(
    text: str, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from relnav.cli import main

    code = main(["estimate", str(tmp_path / "absent.csv"), "-o", str(tmp_path / "o.csv"), "--gain", text])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("relnav: error: --gain: ") and err.count("\n") == 1, err
    assert needle in err and not (tmp_path / "o.csv").exists()


def test_unknown_keys_are_reported_alike_in_the_three_files(tmp_path: Path) -> None:
    """A misspelt top-level key: ``FILE: unknown key K (did you mean X?); known: ...`` in all three loaders (a
    sweep spec used to put the key before the message, without it in the text)."""
    cases = [
        (sim.load_toml, "dration = 1.0\n", "dration", "duration"),
        (landing.load_toml, "time_limt = 1.0\n", "time_limt", "time_limit"),
        (load_spec, 'base = "paper-cascade"\nrunz = 3\n', "runz", "runs"),
    ]
    for load, text, bad, good in cases:
        p = tmp_path / "f.toml"
        p.write_text(text)
        with pytest.raises(ConfigError) as e:
            load(p)
        assert str(e.value).startswith(f"{p}: unknown key {bad} (did you mean {good}?); known: "), str(e.value)


def test_an_unknown_override_key_suggests_the_field(tmp_path: Path) -> None:
    """A scenario table built in code (a sweep point, ``with_overrides``) names the closest field too."""
    with pytest.raises(ConfigError, match=r"sensors\.bearing_nois: unknown key \(did you mean bearing_noise\?\)"):
        sim.build_from_table(sim.SensorConfig, {"bearing_nois": 0.1}, "sensors")


def test_the_config_modules_keep_one_converter() -> None:
    """The loaders call relnav.config; none defines its own float/int/bool checks again."""
    for rel in ("sim/scenarios.py", "landing/scenarios.py", "sweep/spec.py", "cli.py"):
        text = (SRC / rel).read_text()
        assert "get_close_matches" not in text, rel
        assert "isinstance(v, bool) or not isinstance(v, int)" not in text, rel


def test_no_function_in_cli_is_over_100_lines() -> None:
    tree = ast.parse((SRC / "cli.py").read_text())
    long = [
        (n.name, n.end_lineno - n.lineno + 1)
        for n in ast.walk(tree)
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > 100
    ]
    assert long == []
