"""Compiled functions: ``numba.njit`` with a disk cache that survives read-only installs and damaged files.

Every ``@njit(cache=True)`` of relnav goes through :func:`njit` here, which keeps numba's compiler and cache
layout but changes where the cache lives and how its files are read:

* **Where.**  numba's own places first (``NUMBA_CACHE_DIR``, the package's ``__pycache__``, the user-wide cache
  ``$XDG_CACHE_HOME/numba`` or ``~/.cache/numba``), each only if it is writable *and* owned by this user (or
  root) and not world-writable; then a private per-user directory ``<tempdir>/relnav-numba-<uid>`` created
  ``0700`` and checked to be ours; when nothing qualifies, the function is compiled in memory (every process
  compiles it again, nothing fails).  numba's cache files are pickles: whoever can write the cache directory
  can run code in every process that loads it, hence the ownership check.
* **How.**  Every index (``.nbi``) and data (``.nbc``) file is sealed: a magic line, the SHA-256 of the payload,
  the payload.  A data file also names the function and the exact index key it was compiled for.  A flipped,
  truncated, zeroed or foreign file (another function's, another version's) is a cache miss: the function is
  compiled again and the entry rewritten.  The index is keyed by the content of the function's own source file
  *and* of the package modules it imports (numba alone would keep a stale kernel when an inlined helper or an
  imported constant changes in another file).  A cache write that fails (disk full, directory gone read-only) is
  ignored: the compiled function is used anyway.

:func:`ensure_compiled` compiles (or loads) the observer kernel once in the calling process -- before worker
processes start, so that forked workers inherit it and spawned ones load a warm cache -- and says so when a
compile is actually needed.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import logging
import os
import pickle
import stat
import sys
import tempfile
from typing import Any, Callable, Iterable

from numba import njit as _numba_njit
from numba.core import caching as _caching

log = logging.getLogger(__name__)

#: first bytes of every cache file written here (numba's own files, and damaged ones, do not start with it)
_MAGIC = b"relnav-numba-cache 1\n"
_DIGEST = 32  # sha256
#: suffix of the file names, so that relnav's sealed files never collide with plain numba ones in a shared folder
_SUFFIX = ".rn"
#: ``module.qualname`` of the functions compiled in memory because no cache directory qualified
IN_MEMORY: set[str] = set()

_UID = os.getuid() if hasattr(os, "getuid") else None


def _seal(payload: bytes) -> bytes:
    return _MAGIC + hashlib.sha256(payload).digest() + payload


def _unseal(raw: bytes) -> bytes | None:
    """The payload of a sealed file, or None if the file is not one or is damaged."""
    n = len(_MAGIC)
    if len(raw) < n + _DIGEST or not raw.startswith(_MAGIC):
        return None
    digest, payload = raw[n : n + _DIGEST], raw[n + _DIGEST :]
    return payload if hashlib.sha256(payload).digest() == digest else None


def trusted_dir(path: str) -> bool:
    """True if ``path`` is a directory (not a symlink) owned by this user or root and not writable by others.

    Group-writable directories are accepted (a per-user group is common); see docs/reliability.md."""
    try:
        st = os.lstat(path)
    except OSError:
        return False
    if not stat.S_ISDIR(st.st_mode):
        return False
    if _UID is None:  # no POSIX ownership (Windows): numba's own checks only
        return True
    return st.st_uid in (_UID, 0) and not st.st_mode & stat.S_IWOTH


def private_cache_root() -> str | None:
    """``<tempdir>/relnav-numba-<uid>``, created ``0700``; None if it cannot be created or is not ours."""
    who = str(_UID) if _UID is not None else (os.environ.get("USERNAME") or "user")
    path = os.path.join(tempfile.gettempdir(), f"relnav-numba-{who}")
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    except OSError:
        return None
    try:
        st = os.lstat(path)
    except OSError:
        return None
    if not stat.S_ISDIR(st.st_mode):
        return None
    if _UID is not None and (st.st_uid != _UID or st.st_mode & 0o077):
        log.debug("private compile cache %s is not ours or not private; not used", path)
        return None
    return path


def _guarded(cls: type) -> type:
    """numba's locator ``cls``, refused when its directory could be written by another user."""

    class Guarded(cls):  # type: ignore[misc, valid-type]
        @classmethod
        def from_function(klass, py_func: Any, py_file: str) -> Any:
            loc = super().from_function(py_func, py_file)
            if loc is not None and not trusted_dir(loc.get_cache_path()):
                log.debug("compile cache %s is writable by others; not used", loc.get_cache_path())
                return None
            return loc

    Guarded.__name__ = Guarded.__qualname__ = f"Guarded{cls.__name__.lstrip('_')}"
    return Guarded


class PrivateCacheLocator(
    _caching.UserWideCacheLocator if hasattr(_caching, "UserWideCacheLocator") else _caching._UserWideCacheLocator
):  # type: ignore[misc, name-defined]
    """The last resort before compiling in memory: :func:`private_cache_root`."""

    def __init__(self, py_func: Any, py_file: str) -> None:
        self._py_file = py_file
        self._lineno = py_func.__code__.co_firstlineno
        root = private_cache_root() or os.devnull  # from_function checks first; devnull fails ensure_cache_path
        self._cache_path = os.path.join(root, self.get_suitable_cache_subpath(py_file))

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> Any:
        if private_cache_root() is None:
            return None
        return super().from_function(py_func, py_file)


class _CacheImpl(_caching.CompileResultCacheImpl):
    _locator_classes = [_guarded(c) for c in _caching.CompileResultCacheImpl._locator_classes] + [PrivateCacheLocator]


# ------------------------------------------------------------------------------------------ source stamp


@functools.lru_cache(maxsize=None)
def _file_digest(path: str, mtime_ns: int, size: int) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _digest(path: str) -> str:
    st = os.stat(path)
    return _file_digest(path, st.st_mtime_ns, st.st_size)


def _spec_file(name: str) -> str | None:
    mod = sys.modules.get(name)
    path = getattr(mod, "__file__", None)
    if path is None:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError, AttributeError):
            return None
        path = spec.origin if spec is not None else None
    return path if path and path.endswith(".py") and os.path.isfile(path) else None


def _top_level_imports(tree: ast.Module) -> Iterable[ast.Import | ast.ImportFrom]:
    todo: list[ast.stmt] = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, (ast.If, ast.Try)):
            todo.extend(
                node.body
                + node.orelse
                + getattr(node, "finalbody", [])
                + [s for h in getattr(node, "handlers", []) for s in h.body]
            )


@functools.lru_cache(maxsize=None)
def _direct_deps(modname: str, path: str, digest: str) -> tuple[str, ...]:
    """Modules of the same top-level package that ``modname`` (file ``path``) imports at module level."""
    top = modname.split(".")[0]
    is_pkg = os.path.basename(path) == "__init__.py"
    package = modname if is_pkg else modname.rpartition(".")[0]
    try:
        with open(path, "rb") as f:
            tree = ast.parse(f.read(), path)
    except (OSError, SyntaxError, ValueError):
        return ()
    out: set[str] = set()
    for node in _top_level_imports(tree):
        if isinstance(node, ast.Import):
            bases = [a.name for a in node.names]
            subs: list[str] = []
        else:
            try:
                base = (
                    importlib.util.resolve_name("." * node.level + (node.module or ""), package)
                    if node.level
                    else (node.module or "")
                )
            except (ImportError, ValueError):
                continue
            bases = [base]
            subs = [f"{base}.{a.name}" for a in node.names]
        for name in bases + subs:
            if (name == top or name.startswith(top + ".")) and name != modname and _spec_file(name):
                out.add(name)
    return tuple(sorted(out))


def dependency_stamp(py_func: Any) -> tuple[tuple[str, str], ...]:
    """``(module, sha256)`` of the module defining ``py_func``, of the modules of its package that it imports at
    module level (an inlined helper, a constant frozen into the code), and so on through the imported modules
    that hold compiled functions themselves (those that import this module)."""
    seen: dict[str, str] = {}
    todo = [py_func.__module__]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = _spec_file(name) if name != "__main__" else getattr(sys.modules.get(name), "__file__", None)
        if path is None:
            continue
        seen[name] = _digest(path)
        deps = _direct_deps(name, path, seen[name])
        if name == py_func.__module__ or __name__ in deps:
            todo.extend(deps)
    seen.pop(__name__, None)  # this module changes no compiled code (its file format is checked by the seal)
    return tuple(sorted(seen.items()))


# ------------------------------------------------------------------------------------------ sealed files


class _SealedCacheFile(_caching.IndexDataCacheFile):
    """numba's index + data files, sealed (checksum) and tagged with the function and key they belong to."""

    def __init__(self, cache_path: str, filename_base: str, source_stamp: Any) -> None:
        super().__init__(cache_path=cache_path, filename_base=filename_base + _SUFFIX, source_stamp=source_stamp)
        self._identity = filename_base

    def _read_sealed(self, path: str) -> Any:
        """The unpickled payload of a sealed file; None when missing, unreadable, damaged or not unpicklable."""
        try:
            with open(path, "rb") as f:
                raw = f.read()
        except OSError:
            return None
        payload = _unseal(raw)
        if payload is None:
            log.debug("damaged compile cache file %s: ignored, rebuilt", path)
            return None
        try:
            return pickle.loads(payload)
        except Exception:  # noqa: BLE001 - a sealed file from another numba/Python build: a miss
            log.debug("unreadable compile cache file %s: ignored, rebuilt", path)
            return None

    def _load_index(self) -> dict[Any, str]:
        got = self._read_sealed(self._index_path)
        if not (isinstance(got, tuple) and len(got) == 3 and isinstance(got[2], dict)):
            return {}
        version, stamp, overloads = got
        if version != self._version or stamp != self._source_stamp:
            return {}
        return overloads

    def _save_index(self, overloads: dict[Any, str]) -> None:
        blob = self._dump((self._version, self._source_stamp, overloads))
        with self._open_for_write(self._index_path) as f:
            f.write(_seal(blob))

    def save(self, key: Any, data: Any) -> None:
        super().save(key, (self._identity, key, data))

    def load(self, key: Any) -> Any:
        got = super().load(key)
        if not (isinstance(got, tuple) and len(got) == 3 and got[0] == self._identity and got[1] == key):
            return None  # missing, damaged, or another function's entry (e.g. files swapped)
        return got[2]

    def _load_data(self, name: str) -> Any:
        return self._read_sealed(self._data_path(name))

    def _save_data(self, name: str, data: Any) -> None:
        blob = self._dump(data)
        with self._open_for_write(self._data_path(name)) as f:
            f.write(_seal(blob))

    def has_entry(self, magic: Any, code_hash: Any) -> bool:
        """An intact data file for this function's code on this machine (any signature)."""
        for key, name in self._load_index().items():
            if isinstance(key, tuple) and len(key) == 3 and key[1] == magic and key[2] == code_hash:
                try:
                    with open(self._data_path(name), "rb") as f:
                        if _unseal(f.read()) is not None:
                            return True
                except OSError:
                    continue
        return False


class FunctionCache(_caching.FunctionCache):
    """numba's per-function cache with :class:`_SealedCacheFile` files and the dependency stamp."""

    _impl_class = _CacheImpl

    def __init__(self, py_func: Any) -> None:
        super().__init__(py_func)
        stamp = (self._impl.locator.get_source_stamp(), dependency_stamp(py_func))
        self._cache_file = _SealedCacheFile(self._cache_path, self._impl.filename_base, stamp)

    def load_overload(self, sig: Any, target_context: Any) -> Any:
        try:
            return super().load_overload(sig, target_context)
        except Exception as e:  # noqa: BLE001 - an entry that passed the seal but does not rebuild: recompile
            log.debug("compile cache entry of %s could not be loaded (%s): recompiled", self._name, e)
            return None

    def save_overload(self, sig: Any, data: Any) -> None:
        try:
            super().save_overload(sig, data)
        except OSError as e:  # disk full, directory removed or made read-only: keep the compiled function
            log.debug("compile cache of %s not written (%s)", self._name, e)

    def has_entry(self, codegen: Any) -> bool:
        _, magic, code_hash = self._index_key(None, codegen)
        return self._cache_file.has_entry(magic, code_hash)


def _qualified(disp: Any) -> str:
    return f"{disp.py_func.__module__}.{disp.py_func.__qualname__}"


def _enable_cache(disp: Any) -> Any:
    try:
        disp._cache = FunctionCache(disp.py_func)
    except Exception as e:  # noqa: BLE001 - no usable directory (numba: "no locator available"): in memory
        IN_MEMORY.add(_qualified(disp))
        log.debug("no usable compile cache for %s (%s): compiled in memory", _qualified(disp), e)
    return disp


def njit(*args: Any, **kwargs: Any) -> Any:
    """``numba.njit`` with the same options; ``cache=True`` uses this module's cache (see the module docstring)."""
    if not kwargs.pop("cache", False):
        return _numba_njit(*args, **kwargs)
    if args and callable(args[0]) and not isinstance(args[0], str):
        return _enable_cache(_numba_njit(**kwargs)(args[0]))
    sigs = args[0] if args else None

    def decorate(fn: Callable[..., Any]) -> Any:
        disp = _enable_cache(_numba_njit(**kwargs)(fn))
        if sigs is not None:  # eager signatures, as numba does: compiled (or loaded) now, no others later
            for sig in sigs if isinstance(sigs, list) else [sigs]:
                disp.compile(sig)
            disp.disable_compile()
        return disp

    return decorate


def is_cached(disp: Any) -> bool:
    """True if ``disp`` is compiled in this process or has an intact disk cache entry for this machine."""
    if disp.overloads:
        return True
    cache = getattr(disp, "_cache", None)
    return isinstance(cache, FunctionCache) and cache.has_entry(disp.targetctx.codegen())


# ------------------------------------------------------------------------------------------ warm-up

COMPILE_NOTE = "compiling the observer kernel once (~1 min) ..."


def _warm_offline() -> None:
    import numpy as np

    from .observers.offline import run_offline
    from .observers.params import ObserverParams

    t = np.array([0.0, 0.01, 0.02])
    z = np.zeros((3, 3))
    g = np.tile([0.0, 0.0, 9.81], (3, 1))
    run_offline(
        ObserverParams(), t, z, g, z, g, np.array([0.01]), np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 1.0]])
    )


def _warm_streaming() -> None:
    import numpy as np

    from .observers.streaming import CascadeObserver

    obs = CascadeObserver(max_delay=0.4)
    z, g = np.zeros(3), np.array([0.0, 0.0, 9.81])
    for t in (0.0, 0.01, 0.02):  # the start, then the one-call path of each clock (observers.ring.push_advance)
        obs.add_imu_uav(t, z, g)
        obs.add_imu_target(t, z, g)
    obs.add_vision(0.01, [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], range=5.0, range_sigma=0.1)  # late: ring.replay
    obs.add_vision(0.025, [0.0, 0.0, 1.0])  # queued, then fused by the general path's advance
    obs.add_imu(0.03, z, g, z, g)
    obs.add_imu_uav(0.04, z, g)
    obs.estimate_at(obs.status.t_horizon + 0.005)


def _warm_vision() -> None:
    import numpy as np

    from .vision._pose_nb import pixel_information, refine_pose

    # the argument types of relnav.vision.measure's calls: contiguous float64, an int and a float
    X = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
    t = np.array([0.0, 0.0, 5.0])
    xy = X[:, :2] / 5.0
    refine_pose(X, xy, np.eye(3), t, 5, 1e-12)
    pixel_information(X, np.eye(3), t, 500.0, 0.0, 500.0)


def _vision_entries() -> list[Any]:
    try:
        from .vision import _pose_nb
    except ImportError:  # the vision extra is missing: the command that needs it says so itself
        return []
    return [_pose_nb.refine_pose, _pose_nb.pixel_information]


def stderr_note(message: str) -> None:
    """The default ``report`` of the commands: one line on stderr, flushed (it precedes a long silence)."""
    print(message, file=sys.stderr, flush=True)


def streaming_entries() -> list[Any]:
    """The compiled functions the streaming classes call (their cache state says whether a compile is due)."""
    from .observers import kernel, ring

    return [kernel.stream_fuse, kernel.predict, ring.push_advance, ring.advance, ring.replay, ring.prune]


def ensure_compiled(
    report: Callable[[str], None] | None = stderr_note,
    *,
    offline: bool = True,
    streaming: bool = False,
    vision: bool = False,
) -> bool:
    """Compile, or load from the disk cache, the observer kernel in this process; True if it was compiled.

    ``offline``: :func:`relnav.run_offline`'s kernel (Monte Carlo, ``relnav estimate``, sweeps); ``streaming``:
    the streaming classes' (``relnav land``); ``vision``: the pose refinement of :func:`relnav.vision.measure`
    (skipped without the vision extra).  Call it before starting worker processes: forked workers inherit the
    compiled code (even when no cache directory is usable) and spawned ones load the cache this call wrote.
    ``report`` gets :data:`COMPILE_NOTE` (plus a hint when nothing can be cached) before a compile, never when
    every function is already compiled or cached.  The results of later calls are unchanged: the warm-up runs
    a three-sample log through the same compiled code and keeps nothing."""
    from .observers import kernel

    entries = ([kernel.run_timeline] if offline else []) + (streaming_entries() if streaming else [])
    vis = _vision_entries() if vision else []
    cold = not all(is_cached(d) for d in entries + vis)
    if cold and report is not None:
        note = COMPILE_NOTE
        if any(_qualified(d) in IN_MEMORY for d in entries + vis):
            note += (
                " (no usable cache directory: every process compiles it again; set NUMBA_CACHE_DIR to a"
                " directory only you can write)"
            )
        report(note)
    if offline:
        _warm_offline()
    if streaming:
        _warm_streaming()
    if vis:
        _warm_vision()
    return cold


__all__ = [
    "COMPILE_NOTE",
    "FunctionCache",
    "IN_MEMORY",
    "PrivateCacheLocator",
    "dependency_stamp",
    "ensure_compiled",
    "is_cached",
    "njit",
    "private_cache_root",
    "stderr_note",
    "streaming_entries",
    "trusted_dir",
]
