"""MAVLink connections with relnav's generated dialect, signing, system filtering and reconnection.

pymavlink's ``set_dialect`` loads only ``pymavlink.dialects.*`` and its ``auto_mavlink_version`` reloads the
module-level dialect on the first MAVLink 2 byte, so the transport of :func:`pymavlink.mavutil.mavlink_connection`
is kept and its ``mav`` replaced by our own :class:`relnav.live._dialect.MAVLink` (MAVLink 2, with
``TARGET_RELATIVE``), created per connection: signing state is per connection too.

Connection strings: ``udpin:HOST:PORT`` (listen; replies go to the peers heard), ``udpout:HOST:PORT``,
``tcp:HOST:PORT`` (client) or a serial device (``/dev/ttyACM0``, ``COM3``) with ``baud``.
"""

from __future__ import annotations

import os
import re
import select
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from ..errors import InputError

#: how often a dropped TCP or serial link is tried again [s]
RECONNECT_INTERVAL = 0.5
#: longest a TCP (re)connection attempt may block the loop [s]
TCP_CONNECT_TIMEOUT = 0.2
#: signing streams remembered per link (pymavlink keeps one entry per (link id, system, component) seen, even for
#: badly signed messages): beyond this the entries of systems not accepted are forgotten, so memory stays bounded
MAX_SIGNING_STREAMS = 256
#: a UDP server forgets a peer silent this long [s] (pymavlink keeps at least one)
UDP_PEER_TIMEOUT = 5.0

_URL = re.compile(r"^(udpin|udpout|tcp):([^:\s]+):([0-9]{1,5})$")


def dialect() -> Any:
    """The generated dialect module (imports pymavlink's runtime: the ``live`` extra)."""
    os.environ.setdefault("MAVLINK20", "1")  # pymavlink's own modules read it at import
    try:
        from . import _dialect
    except ImportError as e:  # pragma: no cover - the dialect imports only the standard library
        raise InputError(f"relnav live needs pymavlink: pip install 'relnav[live]' ({e})") from None
    return _dialect


def check_url(url: str) -> str:
    """``url`` if it is a connection string relnav live accepts, else InputError naming the forms."""
    m = _URL.match(url)
    if m:
        port = int(m.group(3))
        if not 0 < port < 65536:
            raise InputError(f"port must be 1 to 65535, got {port}", where=url)
        return url
    if re.match(r"^(/dev/|COM[0-9]+$)", url):
        return url
    raise InputError(
        f"unknown connection {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial device "
        "(/dev/ttyACM0, COM3)",
        where="--connect",
    )


def read_signing_key(path: str | Path) -> bytes:
    """The 32-byte MAVLink 2 secret key in ``path``: 32 raw bytes, or 64 hex digits (whitespace around allowed)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read the key: {e.strerror or e}", where=f"--signing-key {path}") from None
    if len(data) == 32:
        return data
    text = data.strip()
    if re.fullmatch(rb"[0-9a-fA-F]{64}", text):
        return bytes.fromhex(text.decode())
    raise InputError(
        f"a signing key is 32 raw bytes or 64 hex digits, got {len(data)} bytes", where=f"--signing-key {path}"
    )


@dataclass
class LinkStats:
    """Counters of one link (cheap to read at any time)."""

    received: int = 0  #: messages decoded and accepted (signature and system)
    sent: int = 0
    other_system: int = 0  #: messages from systems not accepted: ignored
    #: unsigned or badly signed messages (with a key), per source system: ignored
    bad_signature: dict[int, int] = field(default_factory=dict)
    bad_data: int = 0  #: bytes that did not decode (CRC, framing)
    reconnects: int = 0
    disconnected: bool = False


class Link:
    """One MAVLink connection.  Not thread-safe: use it from one thread.

    ``accept_systems``: source systems whose messages count (None: all); the others are ignored and counted.
    ``on_receive(t_us, msg)`` is called for every decoded message (accepted or not) and ``on_send(t_us, msg)``
    for every message sent, with :attr:`clock`'s time: the flight record's hook.
    """

    def __init__(
        self,
        url: str,
        conn: Any,
        mav: Any,
        *,
        baud: int | None,
        source_system: int,
        source_component: int,
        signing_key: bytes | None,
        clock: Callable[[], int],
    ) -> None:
        self.url = url
        self.conn = conn
        self.mav = mav
        self.baud = baud
        self.source_system = source_system
        self.source_component = source_component
        self.signing_key = signing_key
        self.clock = clock
        self.stats = LinkStats()
        self.accept_systems: set[int] | None = None
        self.on_receive: Callable[[int, Any], None] | None = None
        self.on_send: Callable[[int, Any], None] | None = None
        #: called with (t_us, packet bytes) for each unsigned or badly signed packet (ignored otherwise)
        self.on_bad_signature: Callable[[int, bytes], None] | None = None
        self._next_reconnect = 0.0

    # ------------------------------------------------------------------------------------------ receive
    def fileno(self) -> int:
        try:
            return int(self.conn.port.fileno()) if hasattr(self.conn, "port") else int(self.conn.fd)
        except (AttributeError, OSError, ValueError):
            return -1

    def recv(self, max_messages: int = 1000) -> list[Any]:
        """Messages available now (does not block): decoded, correctly signed (with a key), from an accepted
        system.  A dropped TCP/serial link is reopened here every :data:`RECONNECT_INTERVAL` s."""
        out: list[Any] = []
        if self.stats.disconnected and not self._reconnect():
            return out
        for _ in range(max_messages):
            try:
                data = self._read()  # UDP: one datagram; TCP and serial: what is there
            except (OSError, AttributeError, EOFError) as e:  # AttributeError: pymavlink's socket set to None
                self._dropped(e)
                break
            if not data:
                break
            msgs = self.mav.parse_buffer(data) or []
            t_us = self.clock()
            for m in msgs:
                self._accept(m, t_us, out)
            # a datagram or a read may leave whole messages in the buffer
            while True:
                m = self.mav.parse_char(b"")
                if m is None:
                    break
                self._accept(m, t_us, out)
        return out

    def _accept(self, m: Any, t_us: int, out: list[Any]) -> None:
        if m.get_type() == "BAD_DATA":
            reason = str(getattr(m, "reason", ""))
            if "signature" in reason:
                buf = bytes(m.data)
                sysid = buf[5] if len(buf) > 6 and buf[0] == 0xFD else -1
                self.stats.bad_signature[sysid] = self.stats.bad_signature.get(sysid, 0) + 1
                if self.on_bad_signature is not None:
                    self.on_bad_signature(t_us, buf)
                self._bound_signing()
            else:
                self.stats.bad_data += 1
            return
        if self.on_receive is not None:
            self.on_receive(t_us, m)
        src = m.get_srcSystem()
        if self.accept_systems is not None and src not in self.accept_systems:
            self.stats.other_system += 1
            return
        self.stats.received += 1
        out.append(m)

    def _bound_signing(self) -> None:
        streams = self.mav.signing.stream_timestamps
        if len(streams) > MAX_SIGNING_STREAMS:
            keep = self.accept_systems or set()
            for k in [k for k in streams if k[1] not in keep]:
                del streams[k]
            if len(streams) > MAX_SIGNING_STREAMS:
                streams.clear()

    def _read(self) -> bytes:
        """What is there now (``b""``: nothing).  On TCP the socket is read here: pymavlink's ``mavtcp.recv``
        returns ``b""`` both when no data is waiting and at the end of the stream, and only the latter is a drop
        (EOFError)."""
        conn = self.conn
        if type(conn).__name__ != "mavtcp":
            return bytes(conn.recv(4096) or b"")
        sock = conn.port
        if sock is None:
            raise EOFError("closed")
        try:
            data = sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return b""
        if not data:
            raise EOFError("end of stream")
        return data

    # ------------------------------------------------------------------------------------------ send
    def send(self, msg: Any) -> None:
        """Pack (signed with a key) and send; a dropped link counts it as not sent (nothing raised)."""
        if self.stats.disconnected and not self._reconnect():
            return
        try:
            self.mav.send(msg)
        except (OSError, AttributeError) as e:
            self._dropped(e)
            return
        self.stats.sent += 1
        if self.on_send is not None:
            self.on_send(self.clock(), msg)

    # ------------------------------------------------------------------------------------------ reconnection
    def _dropped(self, e: BaseException) -> None:
        if not self.stats.disconnected:
            self.stats.disconnected = True
            self._next_reconnect = time.monotonic() + RECONNECT_INTERVAL
            try:
                self.conn.close()
            except (OSError, AttributeError):  # already closed
                pass

    def _reconnect(self) -> bool:
        now = time.monotonic()
        if now < self._next_reconnect:
            return False
        self._next_reconnect = now + RECONNECT_INTERVAL
        try:
            conn = _transport(self.url, self.baud, self.source_system, self.source_component, retries=0)
        except (OSError, ValueError):
            return False
        conn.mav = self.mav  # the parser, its signing state and sequence numbers carry over
        self.mav.file = conn
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = 8  # a v1 header + CRC: the parser's initial state
        _pin_v2(conn)
        self.conn = conn
        self.stats.disconnected = False
        self.stats.reconnects += 1
        return True

    def close(self) -> None:
        try:
            self.conn.close()
        except (OSError, AttributeError):  # already closed or never opened
            pass


def _pin_v2(conn: Any) -> None:
    """Stop pymavlink's ``auto_mavlink_version`` from replacing our parser."""
    conn.first_byte = False
    conn.WIRE_PROTOCOL_VERSION = "2.0"


def _transport(url: str, baud: int | None, source_system: int, source_component: int, *, retries: int = 0) -> Any:
    from pymavlink import mavutil

    kw: dict[str, Any] = {"source_system": source_system, "source_component": source_component}
    if url.startswith("udpin:"):
        kw["udp_timeout"] = UDP_PEER_TIMEOUT
    if url.startswith("tcp:"):
        kw.update(retries=retries, reconnect_delay=0.0)
        # pymavlink connects with a blocking socket: bound how long a peer that is down can stall the loop
        old = socket.getdefaulttimeout()
        socket.setdefaulttimeout(TCP_CONNECT_TIMEOUT)
        try:
            return mavutil.mavlink_connection(url, baud=baud or 57600, **kw)
        finally:
            socket.setdefaulttimeout(old)
    return mavutil.mavlink_connection(url, baud=baud or 57600, **kw)


def monotonic_epoch_us() -> Callable[[], int]:
    """A clock in integer microseconds: UNIX epoch at the call, then monotonic (immune to clock steps)."""
    base = time.time_ns() // 1000
    m0 = time.monotonic_ns()

    def now() -> int:
        return base + (time.monotonic_ns() - m0) // 1000

    return now


def open_link(
    url: str,
    *,
    baud: int | None = None,
    source_system: int,
    source_component: int,
    signing_key: bytes | None = None,
    clock: Callable[[], int] | None = None,
) -> Link:
    """Open ``url`` (see :func:`check_url`) with the generated dialect, MAVLink 2; sign with ``signing_key``
    (32 bytes) and then accept only correctly signed messages.  ``clock`` (integer µs) stamps the hooks' calls
    (default :func:`monotonic_epoch_us`).  OSError or InputError if it cannot be opened."""
    check_url(url)
    if not (1 <= source_system <= 255 and 0 <= source_component <= 255):
        raise InputError("source system must be 1-255 and component 0-255", where="source_system")
    if signing_key is not None and len(signing_key) != 32:
        raise InputError(f"a signing key has 32 bytes, got {len(signing_key)}", where="--signing-key")
    d = dialect()
    try:
        conn = _transport(url, baud, source_system, source_component, retries=2)
    except ValueError as e:
        raise InputError(str(e), where=url) from None
    except OSError as e:
        raise InputError(f"cannot open: {e.strerror or e}", where=url) from None
    mav = d.MAVLink(conn, srcSystem=source_system, srcComponent=source_component)
    mav.robust_parsing = True
    conn.mav = mav
    _pin_v2(conn)
    if signing_key is not None:
        # no allow_unsigned_callback: an unsigned or badly signed message is a decoding error (counted)
        conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None)
    return Link(
        url,
        conn,
        mav,
        baud=baud,
        source_system=source_system,
        source_component=source_component,
        signing_key=signing_key,
        clock=clock or monotonic_epoch_us(),
    )


def wait_readable(links: Iterable[Link], timeout: float) -> None:
    """Block until one of ``links`` has data or ``timeout`` s passed (serial devices without a file number are
    polled)."""
    fds = [f for f in (lk.fileno() for lk in links) if f >= 0]
    if not fds:
        time.sleep(min(timeout, 0.001))
        return
    try:
        select.select(fds, [], [], max(0.0, timeout))
    except (OSError, ValueError):  # a descriptor closed under us: the next recv reconnects
        time.sleep(min(timeout, 0.001))


def field_values(msg: Any, names: Sequence[str]) -> list[float]:
    """``getattr`` of several fields (a small helper for conversions and tests)."""
    return [float(getattr(msg, n)) for n in names]
