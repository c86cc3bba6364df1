"""Checks every input file goes through: a regular file, read within stated size caps, and third-party reader
errors mapped to :class:`~relnav.errors.InputError` in this one place.

A file that is not a regular file (a FIFO, a device such as ``/dev/zero``, a socket, or a symlink to one) is refused
before it is opened: reading one can hang or never end.  docs/reliability.md states the caps.
"""

from __future__ import annotations

import contextlib
import os
import stat
from pathlib import Path
from typing import Any, Callable, Iterator

from .errors import ConfigError, InputError

#: a text configuration (log map, pad layout, camera file) larger than this is refused before it is read: a log
#: map is a few hundred bytes, a pad layout of 10,000 markers about 1 MB
MAX_CONFIG_BYTES = 2 * 2**20

#: a reason quoted from a third-party reader is cut to this many characters (messages stay one line)
MAX_REASON = 200


def _not_regular(mode: int) -> str | None:
    """What a non-regular file is ("a FIFO", "a device"...), None for a regular file."""
    if stat.S_ISREG(mode):
        return None
    return (
        "a FIFO"
        if stat.S_ISFIFO(mode)
        else "a directory"
        if stat.S_ISDIR(mode)
        else "a device"
        if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
        else "a socket"
        if stat.S_ISSOCK(mode)
        else "not a regular file"
    )


def require_regular_file(path: str | Path, what: str = "input file") -> Path:
    """``path`` as a :class:`Path` if it names a regular file (symlinks followed), else an :class:`InputError`.

    Raises ``FileNotFoundError`` for a missing file (the CLI prints it as one line)."""
    p = Path(path)
    st = os.stat(p)  # follows symlinks: a link to /dev/zero is a character device here
    kind = _not_regular(st.st_mode)
    if kind is not None:
        raise InputError(f"{p}: {what} is {kind}; only regular files are read")
    return p


class DamagedFileError(InputError):
    """A third-party reader failed on a file: ``path``, the ``reader`` (rosbags, pyulog...), the byte ``offset``
    where it stopped (None when unknown) and its one-line ``reason``.

    An :class:`InputError`, so callers that only say "bad input" need nothing else; a reader that can keep what it
    read before the damage catches this type and turns it into a warning (``str(e)`` names file and offset)."""

    def __init__(self, path: str | Path, reader: str, reason: str, offset: int | None = None) -> None:
        self.path = Path(path)
        self.reader = reader
        self.reason = reason
        self.offset = offset
        at = f" at byte {offset}" if offset is not None else ""
        super().__init__(f"{path}: damaged or unreadable {reader} file{at} ({reason})")


def one_line(e: BaseException) -> str:
    """``Type: message`` of an exception on one line, cut to :data:`MAX_REASON` characters."""
    text = " ".join(str(e).split())
    s = f"{type(e).__name__}: {text}" if text else type(e).__name__
    return s if len(s) <= MAX_REASON else s[: MAX_REASON - 3] + "..."


def damaged(
    path: str | Path, reader: str, e: BaseException, offset: int | Callable[[], int | None] | None = None
) -> DamagedFileError:
    """The :class:`DamagedFileError` for error ``e`` of ``reader`` on ``path`` at ``offset`` (a number, or a
    function asking the reader where in the file it stopped).

    The offset is not parsed from the error's message: rosbags' "Truncated record at offset N" and "Invalid string
    length at offset N" count from the start of a decompressed chunk or of a message, not of the file.  The
    message is kept in the reason."""
    at = None
    if offset is not None:
        try:
            at = offset() if callable(offset) else int(offset)
        except Exception:  # noqa: BLE001 - where a failed reader stopped is best effort
            at = None
    return DamagedFileError(path, reader, one_line(e), at)


@contextlib.contextmanager
def reader_errors(
    path: str | Path, reader: str, offset: int | Callable[[], int | None] | None = None
) -> Iterator[None]:
    """Map an exception of a third-party reader (``reader``: rosbags, mcap, pyulog, pymavlink, polars, ...) raised
    inside the block to a :class:`DamagedFileError` (an :class:`InputError`) naming the file, the byte ``offset``
    when the caller knows it (a number, or a function asking the reader where it stopped: see :func:`damaged`)
    and the reader's own message.

    relnav's own errors and ``OSError`` pass through unchanged; ``KeyboardInterrupt``/``SystemExit`` and
    ``MemoryError`` too.  Keep the block to the third-party calls: a bug of relnav's inside it would be reported as
    a damaged file."""
    try:
        yield
    except (InputError, OSError, KeyboardInterrupt, SystemExit, MemoryError):
        raise
    except Exception as e:  # a third-party reader's own error type on a damaged file
        raise damaged(path, reader, e, offset) from e


def read_text(
    path: str | Path, what: str, *, max_bytes: int = MAX_CONFIG_BYTES, error: type[InputError] = ConfigError
) -> str:
    """The UTF-8 text of a small configuration file, or ``error`` (a ConfigError by default) naming the file:
    missing or unreadable, not a regular file, over ``max_bytes``, or not UTF-8 (latin-1, binary).

    The file is opened without blocking and checked on the open descriptor, so a FIFO swapped in after a check
    cannot hang the read."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as e:
        with contextlib.suppress(OSError):  # a socket cannot be opened: say what it is
            kind = _not_regular(os.stat(p).st_mode)
            if kind is not None:
                raise error(f"the {what} is {kind}; only regular files are read", where=str(p)) from None
        raise error(f"cannot read the {what}: {e.strerror or e}", where=str(p)) from None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(fd)
        kind = _not_regular(st.st_mode)
        if kind is not None:
            raise error(f"the {what} is {kind}; only regular files are read", where=str(p))
        if st.st_size > max_bytes:
            raise error(f"the {what} has {st.st_size} bytes, over the cap of {max_bytes} bytes", where=str(p))
        data = f.read(max_bytes + 1)  # the file may have grown since the fstat
    if len(data) > max_bytes:
        raise error(f"the {what} has over {max_bytes} bytes (the cap)", where=str(p))
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(
            f"the {what} is not UTF-8 text (byte 0x{data[e.start]:02x} at byte {e.start}; a binary "
            f"file, or latin-1: save it as UTF-8)",
            where=str(p),
        ) from None


def read_toml(
    path: str | Path, what: str, *, max_bytes: int = MAX_CONFIG_BYTES, error: type[InputError] = ConfigError
) -> dict[str, Any]:
    """A TOML file parsed (see :func:`read_text` for the checks), or ``error`` naming the file and the line."""
    import tomllib

    text = read_text(path, what, max_bytes=max_bytes, error=error)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise error(f"the {what} is not valid TOML: {e}", where=str(path)) from None
    except RecursionError:  # tomllib recurses per nesting level: thousands of nested arrays or tables
        raise error(f"the {what} is nested too deeply to be a TOML configuration", where=str(path)) from None


#: deepest nesting of tables and arrays accepted in a configuration (relnav's deepest is 4: a Signal's list of
#: amplitudes in [sensors.uav_imu]-like tables); deeper data would make the recursive checks that follow overflow
MAX_CONFIG_DEPTH = 32


def require_shallow(
    data: Any, path: str | Path, what: str, *, max_depth: int = MAX_CONFIG_DEPTH, error: type[InputError] = ConfigError
) -> None:
    """``error`` naming the file if parsed configuration ``data`` nests tables/arrays deeper than ``max_depth``.

    TOML dotted keys (``a.a.a.a... = 1``) build deep tables without deep parsing, so :func:`read_toml` cannot
    catch them; checked without recursion."""
    stack: list[tuple[Any, int]] = [(data, 0)]
    while stack:
        node, depth = stack.pop()
        if depth > max_depth:
            raise error(f"the {what} nests tables or arrays over {max_depth} deep", where=str(path))
        if isinstance(node, dict):
            stack.extend((v, depth + 1) for v in node.values())
        elif isinstance(node, list):
            stack.extend((v, depth + 1) for v in node)
