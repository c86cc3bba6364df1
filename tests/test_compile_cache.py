"""The compile cache (relnav._jit): read-only installs, damaged cache files, the one compile before the workers.

The subprocess tests never touch this checkout's own ``__pycache__``: they use a NUMBA_CACHE_DIR or a copy of the
package under tmp_path.  They compile only two small helpers (the damage test); the read-only test loads a warm
copy of this checkout's kernel cache (the kernel itself is compiled at most once, by the in-process clean run).
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path
from typing import Any

import numba
import numpy as np
import pytest

import relnav
from relnav import _jit

SRC = Path(relnav.__file__).resolve().parent.parent  # the directory holding the relnav package


def _env(**kw: str | None) -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "NUMBA_CACHE_LOCATOR_CLASSES")
    }
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    for k, v in kw.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    return env


def _python(code: str, env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], env=env, cwd=cwd, capture_output=True, text=True, timeout=600
    )


# ------------------------------------------------------------------------------------------ damaged files

# two small cached helpers of the kernel, 4 and 3 arguments (a swapped file must not load the other's code)
_CALLS = """
import json, sys
import numpy as np
from relnav.observers import algebra_nb as A

def results(dt_since, mv3):
    out = np.empty(3)
    mv3(np.array([[0.0, -0.3, 0.2], [0.3, 0.0, -0.1], [-0.2, 0.1, 0.0]]), np.array([1.0, 2.0, 3.0]), out)
    return [dt_since(2.5, 1.0, 0.0, 10.0), out.tolist()]
"""

_WARM = (
    _CALLS
    + """
print(json.dumps(results(A.dt_since, A.mv3)))
"""
)

# per damaged copy: fresh dispatchers of the same functions, cached there; the numbers, whether each function was
# loaded from the cache, then (fresh again) whether the rewritten cache now loads
_CHECK = (
    _CALLS
    + """
import numba
dirs = json.loads(sys.argv[1])

def fresh():
    out = []
    for d in (A.dt_since, A.mv3):
        f = type(d)(d.py_func, d.locals, d.targetoptions)
        f._cache = type(d._cache)(d.py_func)
        out.append(f)
    return out

report = {}
for kind, path in dirs.items():
    numba.config.CACHE_DIR = path
    try:
        fs = fresh()
        r = results(*fs)
        first = [sum(f.stats.cache_hits.values()) for f in fs]
        gs = fresh()
        results(*gs)
        report[kind] = {"r": r, "hits_first": first, "hits_again": [sum(g.stats.cache_hits.values()) for g in gs]}
    except Exception as e:
        report[kind] = {"error": f"{type(e).__name__}: {e}"}
print(json.dumps(report))
"""
)


def _flip(p: Path) -> None:
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0x5A
    p.write_bytes(bytes(b))


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _zero(p: Path) -> None:
    p.write_bytes(bytes(p.stat().st_size))


def _swap(a: Path, b: Path) -> None:
    tmp = a.with_name(a.name + ".swap")
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)


def _one(root: Path, pattern: str) -> Path:
    found = sorted(root.rglob(pattern))
    assert len(found) == 1, (pattern, found)
    return found[0]


def test_damaged_cache_files_are_rebuilt_with_the_same_numbers(tmp_path: Path) -> None:
    """Each of 8 damages (flip, truncate, zero the .nbi or the .nbc; swap two functions' .nbi or .nbc) is a
    cache miss: the function is compiled again, gives the clean numbers, and the rewritten entry loads."""
    warm = tmp_path / "warm"
    p = _python(_WARM, _env(NUMBA_CACHE_DIR=str(warm)), tmp_path)
    assert p.returncode == 0, p.stderr
    clean = json.loads(p.stdout)

    def dt_file(root: Path, ext: str) -> Path:
        return _one(root, f"algebra_nb.dt_since-*{ext}")

    def mv_file(root: Path, ext: str) -> Path:
        return _one(root, f"algebra_nb.mv3-*{ext}")

    damages = {
        "intact": lambda r: None,
        "flip_nbc": lambda r: _flip(dt_file(r, ".nbc")),
        "flip_nbi": lambda r: _flip(dt_file(r, ".nbi")),
        "truncate_nbc": lambda r: _truncate(dt_file(r, ".nbc")),
        "truncate_nbi": lambda r: _truncate(dt_file(r, ".nbi")),
        "zero_nbc": lambda r: _zero(dt_file(r, ".nbc")),
        "zero_nbi": lambda r: _zero(dt_file(r, ".nbi")),
        "swap_nbc": lambda r: _swap(dt_file(r, ".nbc"), mv_file(r, ".nbc")),
        "swap_nbi": lambda r: _swap(dt_file(r, ".nbi"), mv_file(r, ".nbi")),
    }
    dirs = {}
    for kind, damage in damages.items():
        d = tmp_path / kind
        shutil.copytree(warm, d)
        damage(d)
        dirs[kind] = str(d)
    p = subprocess.run(
        [sys.executable, "-c", _CHECK, json.dumps(dirs)],
        env=_env(),
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    report = json.loads(p.stdout)
    assert report["intact"] == {"r": clean, "hits_first": [1, 1], "hits_again": [1, 1]}  # the copies are used
    bad = {k: v for k, v in report.items() if v.get("r") != clean or v.get("hits_again") != [1, 1]}
    assert not bad, bad
    for kind in damages:
        if kind != "intact":
            assert report[kind]["hits_first"][0] == 0, kind  # dt_since's damaged entry was not loaded


# ------------------------------------------------------------------------------------------ read-only install


def _block_pycache(pkg: Path) -> None:
    """A regular file named ``__pycache__`` in every package directory: nothing can be written there."""
    for d in [pkg, *(p for p in pkg.rglob("*") if p.is_dir())]:
        (d / "__pycache__").write_bytes(b"")


def test_read_only_install_estimates_the_same(tmp_path: Path) -> None:
    """No writable ``__pycache__``, HOME or NUMBA_CACHE_DIR (numba: "no locator available", exit 1): the estimate
    runs from a private 0700 cache in the temp dir and writes the same file as a normal install."""
    from relnav.bench.common import bench_log
    from relnav.cli import main
    from relnav.io import write_log
    from relnav.observers import kernel

    log = tmp_path / "in.csv"
    write_log(log, bench_log(1.0))
    assert main(["estimate", str(log), "-o", str(tmp_path / "clean.csv")]) == 0

    pkg = tmp_path / "site" / "relnav"
    shutil.copytree(SRC / "relnav", pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    _block_pycache(pkg)
    home = tmp_path / "home"
    home.write_bytes(b"")  # HOME is a file: ~/.cache cannot exist
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    # warm the private cache with this checkout's kernel entries (same sources, same keys): no 1-min compile here
    here = kernel.run_timeline._cache.cache_path if isinstance(kernel.run_timeline._cache, _jit.FunctionCache) else None
    if here is not None:
        root = tmpdir / f"relnav-numba-{os.getuid()}"
        root.mkdir(mode=0o700)
        sub = root / _jit.PrivateCacheLocator.get_suitable_cache_subpath(str(pkg / "observers" / "kernel.py"))
        sub.mkdir()
        for f in Path(here).glob(f"*{_jit._SUFFIX}*.nb[ic]"):
            shutil.copy(f, sub)
    code = f"""
        import sys
        import relnav
        assert relnav.__file__.startswith({str(pkg)!r}), relnav.__file__
        from relnav.cli import main
        sys.exit(main(["estimate", {str(log)!r}, "-o", {str(tmp_path / "ro.csv")!r}]))
    """
    env = _env(
        PYTHONPATH=str(pkg.parent), HOME=str(home), TMPDIR=str(tmpdir), NUMBA_CACHE_DIR=str(home / "numba")
    )  # NUMBA_CACHE_DIR unusable too
    p = _python(code, env, tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    assert (tmp_path / "ro.csv").read_bytes() == (tmp_path / "clean.csv").read_bytes()
    private = tmpdir / f"relnav-numba-{os.getuid()}"
    assert stat.S_IMODE(private.stat().st_mode) == 0o700
    assert list(private.rglob(f"kernel.run_timeline-*{_jit._SUFFIX}.nbi"))


# ------------------------------------------------------------------------------------------ where the cache goes


_TINY = """
from relnav._jit import njit


@njit(cache=True)
def tiny_{n}(x):
    return 2.0 * x + 1.0
"""


def _tiny_module(d: Path, n: str) -> Any:
    d.mkdir(parents=True, exist_ok=True)
    f = d / f"tiny_{n}.py"
    f.write_text(_TINY.format(n=n))
    spec = importlib.util.spec_from_file_location(f"tiny_{n}", f)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return getattr(mod, f"tiny_{n}")


@pytest.fixture
def nowhere(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """No NUMBA_CACHE_DIR, no writable HOME cache, a private temp dir: only the private fallback is left."""
    monkeypatch.setattr(numba.config, "CACHE_DIR", "")
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.delenv("NUMBA_CACHE_LOCATOR_CLASSES", raising=False)
    monkeypatch.setattr(numba.config, "CACHE_LOCATOR_CLASSES", "", raising=False)
    (tmp_path / "homefile").write_bytes(b"")
    monkeypatch.setenv("HOME", str(tmp_path / "homefile"))
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    return tmp_path


def test_unwritable_package_uses_a_private_0700_cache(nowhere: Path) -> None:
    src = nowhere / "src"
    src.mkdir()
    (src / "__pycache__").write_bytes(b"")  # the in-tree cache cannot be created
    f = _tiny_module(src, "a")
    assert f(3.0) == 7.0
    path = Path(f.stats.cache_path)
    private = nowhere / "tmp" / f"relnav-numba-{os.getuid()}"
    assert path.parent == private
    assert stat.S_IMODE(private.stat().st_mode) == 0o700
    assert list(path.glob("tiny_a.tiny_a-*.nbc"))


def test_nothing_usable_compiles_in_memory(nowhere: Path) -> None:
    src = nowhere / "src"
    src.mkdir()
    (src / "__pycache__").write_bytes(b"")
    (nowhere / "tmp" / f"relnav-numba-{os.getuid()}").write_bytes(b"")  # the private directory is taken
    f = _tiny_module(src, "b")
    assert f(1.0) == 3.0
    assert f.stats.cache_path is None
    assert "tiny_b.tiny_b" in _jit.IN_MEMORY


def test_cache_directory_writable_by_others_is_not_used(nowhere: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """numba's cache files are pickles: a directory another user can write is not loaded from."""
    src = nowhere / "src"
    (src / "__pycache__").mkdir(parents=True)
    os.chmod(src / "__pycache__", 0o777)
    f = _tiny_module(src, "c")
    assert f(0.0) == 1.0
    assert Path(f.stats.cache_path) != src / "__pycache__"
    assert not list((src / "__pycache__").iterdir())
    assert not _jit.trusted_dir(str(src / "__pycache__"))
    assert _jit.trusted_dir(str(nowhere / "tmp"))


def test_damage_is_detected_by_the_seal() -> None:
    blob = b"payload" * 10
    sealed = _jit._seal(blob)
    assert _jit._unseal(sealed) == blob
    for bad in (sealed[:-1], bytes(len(sealed)), sealed[:20], sealed[:-3] + b"xyz", blob):
        assert _jit._unseal(bad) is None


# ------------------------------------------------------------------------------------------ one compile, said


def test_ensure_compiled_reports_only_a_real_compile(monkeypatch: pytest.MonkeyPatch) -> None:
    msgs: list[str] = []
    _jit.ensure_compiled(report=msgs.append)  # compiles or loads here (shared with the other kernel tests)
    msgs.clear()
    assert _jit.ensure_compiled(report=msgs.append) is False
    assert msgs == []  # warm: silent
    monkeypatch.setattr(_jit, "is_cached", lambda d: False)  # as on a fresh install
    assert _jit.ensure_compiled(report=msgs.append) is True
    assert msgs == [_jit.COMPILE_NOTE]


def test_is_cached_reads_the_disk_cache_without_compiling() -> None:
    from relnav.observers import kernel

    _jit.ensure_compiled(report=None)
    d = kernel.run_timeline
    if not isinstance(d._cache, _jit.FunctionCache):
        pytest.skip("this environment compiles in memory")
    fresh = type(d)(d.py_func, d.locals, d.targetoptions)
    assert _jit.is_cached(fresh) is False  # no cache attached: nothing known
    fresh._cache = _jit.FunctionCache(d.py_func)
    assert _jit.is_cached(fresh) is True
    assert not fresh.overloads  # nothing was compiled or loaded to answer


def test_monte_carlo_and_landing_compile_before_their_workers(monkeypatch: pytest.MonkeyPatch) -> None:
    """The warm-up runs in the parent, before the pool (forked workers inherit the compiled kernel)."""
    import relnav.landing.montecarlo as lmc
    import relnav.montecarlo as mc
    from relnav.landing.scenarios import BUILTIN
    from relnav.sim.scenarios import get

    calls: list[Any] = []

    class NoPool:
        def __init__(self, *a: Any, **k: Any) -> None:
            raise AssertionError(f"pool started before the compile: {calls}")

    def record(report: Any = None, **kw: Any) -> bool:
        calls.append((report, kw))
        raise StopIteration  # stop the run here: only the order matters

    monkeypatch.setattr(mc, "ensure_compiled", record)
    monkeypatch.setattr(mc, "ProcessPoolExecutor", NoPool)
    with pytest.raises(StopIteration):
        mc.run_montecarlo(get("paper-cascade"), runs=50, workers=2)
    assert calls == [(_jit.stderr_note, {})]
    calls.clear()
    monkeypatch.setattr(lmc, "ensure_compiled", record)
    sc = next(iter(BUILTIN.values()))
    with pytest.raises(StopIteration):
        lmc.run_campaign(sc, "relnav", runs=2, workers=2, report=None)
    assert calls == [(None, {"offline": False, "streaming": True, "vision": False})]


def test_warm_up_leaves_results_unchanged() -> None:
    """The warm-up shares no state with the runs: a batch gives the same numbers before and after it."""
    import dataclasses

    from relnav.montecarlo import run_batch
    from relnav.sim.scenarios import get

    sc = dataclasses.replace(get("paper-coupled"), duration=2.0)
    a = run_batch(sc, 3, range(2))
    _jit.ensure_compiled(report=None, streaming=True)
    b = run_batch(sc, 3, range(2))
    for k in a.errors:
        np.testing.assert_array_equal(a.errors[k], b.errors[k])
