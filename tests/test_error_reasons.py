"""InputError.reason: a code callers check instead of the message text; the writers' home in relnav.io; the
pipeline and table-reading functions split into named steps (none over 100 lines)."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

import relnav.io as rio
import relnav.pipeline as pipeline
from relnav.errors import REASONS, InputError
from relnav.filecheck import DamagedFileError
from relnav.io import IMU_COLUMNS, check_output, output_format, read_log, write_result, write_table

SRC = Path(rio.__file__).parent


def _log_columns(n: int = 5) -> dict[str, np.ndarray]:
    cols = {"t": np.arange(n) * 0.01}
    cols.update({c: np.zeros(n) for c in IMU_COLUMNS})
    return cols


def test_reason_is_keyword_only_and_defaults_to_none() -> None:
    e = InputError("bad", where="x", row=3)
    assert e.reason is None and str(e) == "row 3, column x: bad"
    e = InputError("bad", reason="non_finite")
    assert e.reason == "non_finite" and str(e) == "bad"  # the code is not part of the message
    with pytest.raises(TypeError):
        InputError("bad", "x")  # type: ignore[misc]


def test_damaged_file_error_keeps_its_reader_text(tmp_path: Path) -> None:
    e = DamagedFileError(tmp_path / "a.bag", "rosbags", "Truncated record", offset=12)
    assert e.reason == "Truncated record" and e.offset == 12
    assert isinstance(e, InputError) and "at byte 12" in str(e)


def test_unknown_output_format_has_its_reason(tmp_path: Path) -> None:
    for f in (output_format, check_output):
        with pytest.raises(InputError) as info:
            f(tmp_path / "out.txt")
        assert info.value.reason == "unknown_output_format"
    with pytest.raises(InputError, match=r"\.mcap"):
        check_output(tmp_path / "out.txt")  # the pipeline's message also names the non-table outputs


def test_check_output_recognises_the_reason_not_the_text(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    def reworded(path: object) -> str:
        raise InputError("no writer for this name", where=str(path), reason="unknown_output_format")

    monkeypatch.setattr(rio, "output_format", reworded)
    with pytest.raises(InputError, match=r"unknown output format 'x\.weird'.*\.mcap") as info:
        check_output(tmp_path / "x.weird")
    assert info.value.reason == "unknown_output_format"


@pytest.mark.parametrize("ext", [".csv", ".parquet", ".npz"])
def test_read_errors_carry_reasons(tmp_path: Path, ext: str) -> None:
    cols = _log_columns()
    missing = tmp_path / f"missing{ext}"
    write_table(missing, {k: v for k, v in cols.items() if k != "a_T_z"})
    with pytest.raises(InputError) as info:
        read_log(missing)
    assert info.value.reason == "missing_columns"
    bad = dict(cols)
    bad["a_B_x"] = np.array([0.0, 0.0, np.inf, 0.0, 0.0])
    inf = tmp_path / f"inf{ext}"
    write_table(inf, bad)
    with pytest.raises(InputError) as info:
        read_log(inf)
    assert info.value.reason == "non_finite" and info.value.where == "a_B_x" and info.value.row is not None


@pytest.mark.parametrize("ext", [".parquet", ".npz"])
def test_damaged_table_has_reason(tmp_path: Path, ext: str) -> None:
    p = tmp_path / f"log{ext}"
    write_table(p, _log_columns(200))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError) as info:
        read_log(p)
    assert info.value.reason == "damaged_file"


def test_every_reason_set_is_documented() -> None:
    used = set()
    for f in ("io.py", "pipeline.py", "errors.py"):
        for node in ast.walk(ast.parse((SRC / f).read_text())):
            if isinstance(node, ast.keyword) and node.arg == "reason" and isinstance(node.value, ast.Constant):
                used.add(node.value.value)
    assert used and used <= set(REASONS)


def test_writers_live_in_io_and_stay_importable_from_pipeline(tmp_path: Path) -> None:
    for name in ("write_result", "check_output", "sidecar", "METADATA_KEY", "LOG_OUTPUTS"):
        assert getattr(pipeline, name) is getattr(rio, name)
    out = tmp_path / "r.csv"
    write_result(out, {"t": np.arange(3.0), "x": np.ones(3)}, {"what": "test"})
    assert rio.read_columns(out)["t"].tolist() == [0.0, 1.0, 2.0]
    assert rio.sidecar(out).read_text(encoding="utf-8").strip() == '{\n "what": "test"\n}'


@pytest.mark.parametrize("module", ["pipeline.py", "io.py", "errors.py", "logs/mcap_out.py"])
def test_no_function_over_100_lines(module: str) -> None:
    tree = ast.parse((SRC / module).read_text())
    long = {
        n.name: n.end_lineno - n.lineno + 1
        for n in ast.walk(tree)
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > 100
    }
    assert not long
