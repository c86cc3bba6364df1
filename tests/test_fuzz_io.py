"""Fuzz suite, file and image side: the CSV reader and the CLI on damaged or hostile files, the flight
log readers on garbage and truncated files, ``vision.measure`` on arbitrary pixels.

Invariants: the CLI exits 0 or 2 (2 with one line of at most 200 characters on stderr, never a traceback, never
the internal-error exit 1); the library raises only ``relnav.InputError``; ``measure`` returns finite unit
vectors or none.  ``RELNAV_FUZZ_EXAMPLES`` sets the number of examples (default 40).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from relnav.cli import main
from relnav.errors import InputError

N = int(os.environ.get("RELNAV_FUZZ_EXAMPLES", "40"))
FUZZ = settings(
    max_examples=N,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

HEADER = (
    "t,omega_B_x,omega_B_y,omega_B_z,a_B_x,a_B_y,a_B_z,omega_T_x,omega_T_y,omega_T_z,a_T_x,a_T_y,a_T_z,"
    "bearing_x,bearing_y,bearing_z,normal_x,normal_y,normal_z"
)
GOOD_ROW = "{t},0,0,0.1,0,0,-9.81,0.1,0,0,0,0,-9.81,0,0,1,0,0,1"

_cell = st.one_of(
    st.sampled_from(["", "nan", "1e400", "-0", "1_0", "0x10", "inf", '"', "a,b", "\u00e9", "9" * 300]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**30), 10**30).map(str),
    st.text(max_size=8),
)


def _run(tmp: Path, name: str, data: bytes, *extra: str) -> tuple[int, str]:
    import contextlib
    import io

    src = tmp / name
    src.write_bytes(data)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["estimate", str(src), "-o", str(tmp / "out.csv"), *extra])
    return code, err.getvalue()


def _check(code: int, err: str) -> None:
    assert code in (0, 2), err
    lines = [ln for ln in err.splitlines() if not ln.startswith("relnav: warning:")]
    if code == 2:
        assert len(lines) == 1 and lines[0].startswith("relnav: error: ") and len(lines[0]) <= 200, err


@FUZZ
@given(
    rows=st.lists(st.lists(_cell, min_size=0, max_size=22), min_size=0, max_size=6),
    good_before=st.integers(0, 30),
    sep=st.sampled_from([",", ";", "\t"]),
    bom=st.booleans(),
)
def test_fuzz_csv_through_the_cli(tmp_path_factory, rows, good_before, sep, bom):
    tmp = tmp_path_factory.mktemp("csv")
    lines = [HEADER] + [GOOD_ROW.format(t=0.005 * k) for k in range(good_before)] + [",".join(r) for r in rows]
    text = "\n".join(ln.replace(",", sep) for ln in lines) + "\n"
    code, err = _run(tmp, "in.csv", (b"\xef\xbb\xbf" if bom else b"") + text.encode("utf-8", "surrogatepass"))
    _check(code, err)


@FUZZ
@given(
    data=st.binary(max_size=400),
    ext=st.sampled_from([".csv", ".csv.gz", ".parquet", ".npz", ".ulg", ".bin", ".bag", ".mcap", ".db3"]),
)
def test_fuzz_binary_garbage_through_the_cli(tmp_path_factory, data, ext):
    tmp = tmp_path_factory.mktemp("bin")
    code, err = _run(tmp, "in" + ext, data)
    _check(code, err)
    assert code == 2 or ext in (".csv",)  # garbage is never a valid binary log


@FUZZ
@given(cut=st.floats(0.05, 0.95))
def test_fuzz_truncated_real_ulog(tmp_path_factory, cut):
    """A real PX4 log cut anywhere: read up to the damage (exit 0 with a warning) or a one-line error."""
    src = Path(__file__).parent / "data" / "px4" / "sample.ulg"
    data = src.read_bytes()
    tmp = tmp_path_factory.mktemp("ulg")
    code, err = _run(tmp, "cut.ulg", data[: int(cut * len(data))])
    _check(code, err)


cv2 = pytest.importorskip("cv2")


@FUZZ
@given(
    pts=st.lists(
        st.tuples(st.floats(allow_nan=True, allow_infinity=True), st.floats(allow_nan=True, allow_infinity=True)),
        min_size=0,
        max_size=20,
    ),
    scale=st.sampled_from([1.0, 1e6, 1e12, 1e300]),
    with_ids=st.booleans(),
    motion=st.one_of(st.none(), st.tuples(st.floats(-50, 50), st.floats(-20, 20), st.floats(0, 1e-3))),
)
def test_fuzz_measure(pts, scale, with_ids, motion):
    """Arbitrary pixels (and, for the rolling-shutter correction, an arbitrary motion): an InputError or a
    measurement with finite unit vectors."""
    import relnav.vision as V

    cam, pad = V.Camera.default(), V.Pad.aruco_grid(2, 2, 0.25, 0.05)
    uv = np.array(pts, dtype=float).reshape(-1, 2) * scale
    ids = pad.ids[: len(uv)] if with_ids and len(uv) <= len(pad.ids) else None
    cm = (
        None
        if motion is None
        else V.CameraMotion(v=(motion[0], 0.0, 0.5 * motion[0]), omega_B=(0.0, motion[1], 0.0), line_time=motion[2])
    )
    try:
        m = V.measure(cam, pad, uv, ids, motion=cm)
    except InputError:
        return
    for d in (m.bearing, m.normal):
        if d is not None:
            assert np.all(np.isfinite(d)) and abs(np.linalg.norm(d) - 1.0) < 1e-9


@FUZZ
@given(
    r=st.floats(0.3, 30.0),
    tilt=st.floats(0.0, 1.4),
    noise=st.floats(0.0, 5.0),
    v=st.floats(-100.0, 100.0),
    w=st.floats(-30.0, 30.0),
    line=st.floats(0.0, 1e-3),
    seed=st.integers(0, 2**16),
)
def test_fuzz_measure_rolling_shutter(r, tilt, noise, v, w, line, seed):
    """The rolling-shutter correction on projected pad corners with any noise and any (even absurd) motion: the
    result has finite unit vectors, and its reported shift is finite."""
    import relnav.vision as V

    cam, pad = V.Camera.default(), V.Pad.landing()
    rng = np.random.default_rng(seed)
    c, s = np.cos(tilt), np.sin(tilt)
    R = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # B -> T: pad tilted about x
    xi = np.array([0.0, 0.0, -r])
    uv, vis = V.project(cam, pad, R, xi)
    uv = uv[vis] + rng.normal(scale=noise, size=(int(vis.sum()), 2))
    m = V.measure(
        cam,
        pad,
        uv,
        np.asarray(pad.ids)[vis],
        motion=V.CameraMotion(v=(v, 0.3 * v, 0.0), omega_B=(w, 0.0, 0.5 * w), line_time=line),
    )
    for d in (m.bearing, m.normal):
        if d is not None:
            assert np.all(np.isfinite(d)) and abs(np.linalg.norm(d) - 1.0) < 1e-9
    if m.quality.rolling_shutter_shift_px is not None:
        assert np.isfinite(m.quality.rolling_shutter_shift_px)
