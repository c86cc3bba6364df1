"""ROS 1 bags and ROS 2 bags (sqlite3 or MCAP storage) through ``rosbags`` (extra ``[ros]``).

Header stamps are the sample times; the bag's record (receive) times are the arrival times.  Supported
message types: ``sensor_msgs/Imu``; ``geometry_msgs/PoseStamped``, ``PoseWithCovarianceStamped``,
``TransformStamped`` (pad poses); ``sensor_msgs/Image`` and ``CompressedImage``; ``sensor_msgs/Range``.
A truncated bag (common after a crash) is read up to the damage with a one-line warning: ROS 2 MCAP files by
streaming the records with ``mcap``, ROS 1 bags by walking their records (unindexed, uncompressed or
bz2/lz4 chunks).  A bag whose index opens but whose data is damaged further on (a flipped bit in a chunk, a record
cut short) keeps the messages read before the damage, with a one-line warning naming the file and the byte.
"""

from __future__ import annotations

import bz2
import contextlib
import mmap
import struct
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from ..errors import InputError
from ..filecheck import DamagedFileError, one_line, reader_errors
from ._raw import ImuRaw, Records, require, warn

Array = np.ndarray

IMU = "sensor_msgs/msg/Imu"
POSES = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/TransformStamped",
)
IMAGES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
RANGE = "sensor_msgs/msg/Range"
EXPECTED = {"imu": (IMU,), "pose": POSES, "image": IMAGES, "range": (RANGE,)}
MAX_CHUNK = 2**29  # bytes a damaged bag's chunk may decompress to when walked (ROS chunks are about 1 MB)


def is_bag(path: Path) -> bool:
    """A ROS 1 ``.bag``, a ROS 2 bag directory, or a ROS 2 ``.mcap`` / ``.db3`` storage file."""
    return path.suffix in (".bag", ".mcap", ".db3") or (path.is_dir() and (path / "metadata.yaml").exists())


def _stamp(msg: Any) -> float:
    s = msg.header.stamp
    return float(s.sec) + 1e-9 * float(s.nanosec)


def _norm_type(t: str) -> str:
    return t if "/msg/" in t else t.replace("/", "/msg/", 1)


def topics(path: Path) -> dict[str, str]:
    """Topic -> message type of a bag (empty dict when it cannot be listed)."""
    hl = require("rosbags.highlevel", "ROS bags")
    try:
        with hl.AnyReader([path]) as r:
            return {c.topic: c.msgtype for c in r.connections}
    except FileNotFoundError:
        return {}
    except Exception as e:  # noqa: BLE001 - a damaged bag: list what its records hold (read_topics warns)
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                return _damaged(path, set(), [], e)[0]
            except InputError:
                return {}


def _messages(path: Path, wanted: set[str], notes: list[str]) -> tuple[dict[str, str], Iterator[tuple[str, int, Any]]]:
    """(topic -> type, iterator of (topic, receive time ns, deserialised message)); falls back to a
    record-walking reader on a damaged bag."""
    hl = require("rosbags.highlevel", "ROS bags")
    try:
        reader = hl.AnyReader([path])
        reader.open()
    except FileNotFoundError as e:
        raise InputError(f"cannot open the bag: {e}", where=str(path)) from None
    except Exception as e:  # noqa: BLE001 - rosbags raises several types for damaged files
        return _damaged(path, wanted, notes, e)
    types = {c.topic: c.msgtype for c in reader.connections}
    conns = [c for c in reader.connections if c.topic in wanted]

    def gen() -> Iterator[tuple[str, int, Any]]:
        # messages come in time order: stopping at the first damaged one keeps exactly what lies before it
        last = None
        try:
            it = reader.messages(connections=conns)
            while True:
                with reader_errors(path, "rosbags", offset=lambda: _position(reader)):
                    item = next(it, None)
                    if item is None:
                        return
                    c, ts, raw = item
                    msg = reader.deserialize(raw, c.msgtype)
                last = ts
                yield c.topic, ts, msg
        except DamagedFileError as e:
            at = "" if e.offset is None else f" before byte {e.offset}"
            where = f"at {last * 1e-9:.3f} s (bag time)" if last is not None else "before the first message"
            warn(notes, f"{path}: damaged bag{at} ({e.reason}); read up to the damage, stopping {where}")
        finally:
            with contextlib.suppress(Exception):  # closing a reader that failed is best effort
                reader.close()

    return types, gen()


def _position(reader: Any) -> int | None:
    """Where rosbags' file stands after a failure (the end of the chunk it read last: the damage lies before it),
    None when unknown (several files, a sqlite3 bag)."""
    files = []
    for r in getattr(reader, "readers", ()):  # ROS 1: Reader.bio; ROS 2: Reader.storage(.storages[i]).bio
        st = getattr(r, "storage", None)
        for x in (r, st, *getattr(st, "storages", ())):
            bio = getattr(x, "bio", None)
            if bio is not None and not bio.closed:
                files.append(bio)
    pos = int(files[0].tell()) if len(files) == 1 else 0
    return pos if pos > 0 else None


@contextlib.contextmanager
def _mapped(path: Path) -> Iterator[Any]:
    """The file's bytes, memory-mapped (a multi-GB bag is not copied into memory); b"" for an empty file."""
    with open(path, "rb") as f:
        if f.seek(0, 2) == 0:
            yield b""
            return
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
            yield m


def _damaged(path: Path, wanted: set[str], notes: list[str], err: Exception) -> tuple[dict[str, str], Iterator]:
    why = one_line(err)
    if path.suffix == ".bag":
        return _ros1_walk(path, wanted, notes, why)
    mcap_file = (
        path if path.suffix == ".mcap" else next(iter(sorted(path.glob("*.mcap"))), None) if path.is_dir() else None
    )
    if mcap_file is not None:
        return _mcap_walk(mcap_file, wanted, notes, why)
    hint = (
        "; a damaged sqlite3 bag cannot be read past the damage (MCAP storage can)"
        if "malformed" in why or "database" in why.lower()
        else ""
    )
    raise InputError(f"cannot read the bag ({why}){hint}", where=str(path))


def _mcap_records(data: bytes, pos: int, reached: list[int] | None = None) -> Iterator[tuple[int, bytes]]:
    """(opcode, body) of consecutive MCAP records from ``pos``; stops at the first incomplete one.  An
    incomplete uncompressed chunk is opened and its whole records are returned.  ``reached[0]`` follows the end
    of the last top-level record read whole (given for the file, not for a chunk's records)."""
    n = len(data)
    while pos + 9 <= n:
        if reached is not None:
            reached[0] = pos
        op = data[pos]
        (ln,) = struct.unpack_from("<Q", data, pos + 1)
        body = data[pos + 9 : pos + 9 + ln]
        if len(body) < ln and op != 0x06:
            return
        if op == 0x06:  # chunk: start, end, uncompressed size, crc, compression, records
            if len(body) < 32:
                return
            (cl,) = struct.unpack_from("<I", body, 28)
            comp = body[32 : 32 + cl].decode()
            (rl,) = struct.unpack_from("<Q", body, 32 + cl)
            recs = body[40 + cl : 40 + cl + rl]
            size = struct.unpack_from("<Q", body, 16)[0]
            if comp and size > MAX_CHUNK:  # a damaged size field: do not allocate it
                return
            if comp == "zstd" and len(recs) == rl:
                recs = (
                    require("zstandard", "zstd-compressed MCAP")
                    .ZstdDecompressor()
                    .decompress(recs, max_output_size=size)
                )
            elif comp == "lz4" and len(recs) == rl:
                recs = require("lz4.frame", "lz4-compressed MCAP").decompress(recs)
            elif comp:
                return
            yield from _mcap_records(recs, 0)
            if len(body) < ln:
                return
        else:
            yield op, body
        pos += 9 + ln
    if reached is not None:
        reached[0] = pos


def _mcap_walk(path: Path, wanted: set[str], notes: list[str], why: str) -> tuple[dict[str, str], Iterator]:
    ts_mod = require("rosbags.typesys", "ROS bags")
    store = ts_mod.get_typestore(ts_mod.Stores.LATEST)
    with _mapped(path) as data:
        return _mcap_walk_bytes(path, data, store, wanted, notes, why)


def _mcap_walk_bytes(
    path: Path, data: Any, store: Any, wanted: set[str], notes: list[str], why: str
) -> tuple[dict[str, str], Iterator]:
    if data[:8] != b"\x89MCAP0\r\n":
        raise InputError(f"not an MCAP file ({why})", where=str(path))
    schemas: dict[int, str] = {}
    chans: dict[int, tuple[str, str]] = {}
    msgs: list[tuple[str, int, Any]] = []
    last = None

    def string(b: bytes, i: int) -> tuple[str, int]:
        (k,) = struct.unpack_from("<I", b, i)
        return b[i + 4 : i + 4 + k].decode(), i + 4 + k

    reached = [8]
    try:
        for op, body in _mcap_records(data, 8, reached):
            if op == 0x03:
                (sid,) = struct.unpack_from("<H", body, 0)
                schemas[sid] = string(body, 2)[0]
            elif op == 0x04:
                cid, sid = struct.unpack_from("<HH", body, 0)
                topic, _ = string(body, 4)
                chans[cid] = (topic, _norm_type(schemas.get(sid, "")))
            elif op == 0x05:
                cid, _seq, log_time, _pub = struct.unpack_from("<HIQQ", body, 0)
                if cid in chans:
                    topic, typ = chans[cid]
                    if topic in wanted:
                        msgs.append((topic, log_time, store.deserialize_cdr(body[22:], typ)))
                    last = log_time
    except Exception:  # noqa: BLE001 - walking damaged bytes: a record cut or garbled by the damage ends it
        pass
    _walk_note(path, notes, why, last, reached[0], len(data))
    return {t: ty for t, ty in chans.values()}, iter(msgs)


def _walk_note(path: Path, notes: list[str], why: str, last: int | None, reached: int, size: int) -> None:
    """The one warning of a bag read by walking its records: where the walk stopped, in bytes and bag time."""
    where = f"at {last * 1e-9:.3f} s (bag time)" if last is not None else "before the first message"
    at = f" from byte {reached}" if reached < size else ""
    warn(notes, f"{path}: damaged bag{at} ({why}); read up to the damage, stopping {where}")


def _ros1_fields(buf: bytes) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    i = 0
    while i + 4 <= len(buf):
        (n,) = struct.unpack_from("<I", buf, i)
        kv = buf[i + 4 : i + 4 + n]
        k, _, v = kv.partition(b"=")
        out[k.decode()] = v
        i += 4 + n
    return out


def _ros1_records(data: bytes, pos: int = 0) -> Iterator[tuple[dict[str, bytes], bytes, int]]:
    """(header fields, data, end offset) of consecutive records; stops at the first incomplete one (an incomplete
    chunk is given with its start as the end offset)."""
    n = len(data)
    while pos + 4 <= n:
        (hl,) = struct.unpack_from("<I", data, pos)
        if pos + 8 + hl > n:
            return
        hdr = _ros1_fields(data[pos + 4 : pos + 4 + hl])
        (dl,) = struct.unpack_from("<I", data, pos + 4 + hl)
        start = pos + 8 + hl
        if start + dl > n:
            # an incomplete chunk still holds whole records (compressed: as far as its blocks decode)
            if hdr.get("op") == b"\x05":
                yield hdr, data[start:], pos  # not read whole: the damage starts in this record
            return
        yield hdr, data[start : start + dl], start + dl
        pos = start + dl


def _ros1_walk(path: Path, wanted: set[str], notes: list[str], why: str) -> tuple[dict[str, str], Iterator]:
    ts_mod = require("rosbags.typesys", "ROS bags")
    store = ts_mod.get_typestore(ts_mod.Stores.ROS1_NOETIC)
    with _mapped(path) as data:
        return _ros1_walk_bytes(path, data, store, wanted, notes, why)


def _ros1_walk_bytes(
    path: Path, data: Any, store: Any, wanted: set[str], notes: list[str], why: str
) -> tuple[dict[str, str], Iterator]:
    magic = b"#ROSBAG V2.0\n"
    if data[: len(magic)] != magic:
        raise InputError(f"not a ROS 1 bag ({why})", where=str(path))
    conns: dict[int, tuple[str, str]] = {}
    msgs: list[tuple[str, int, Any]] = []
    last = None

    def handle(hdr: dict[str, bytes], body: bytes) -> None:
        nonlocal last
        op = hdr.get("op")
        if op == b"\x07":
            cid = struct.unpack("<I", hdr["conn"])[0]
            ch = _ros1_fields(body)
            conns[cid] = (hdr["topic"].decode(), _norm_type(ch.get("type", b"").decode()))
        elif op == b"\x02":
            cid = struct.unpack("<I", hdr["conn"])[0]
            sec, nsec = struct.unpack("<II", hdr["time"])
            ts = sec * 10**9 + nsec
            if cid in conns and conns[cid][0] in wanted:
                msgs.append((conns[cid][0], ts, store.deserialize_ros1(body, conns[cid][1])))
            last = ts

    # walking damaged bytes: the first record cut or garbled by the damage ends the walk (a bad chunk is
    # kept up to its first bad record); streaming decompressors give what a cut chunk's complete blocks hold
    reached = len(magic)
    try:
        for hdr, body, end in _ros1_records(data, len(magic)):
            if hdr.get("op") == b"\x05":
                comp = hdr.get("compression", b"none")
                if comp == b"bz2":
                    body = bz2.BZ2Decompressor().decompress(body, MAX_CHUNK)
                elif comp == b"lz4":
                    body = (
                        require("lz4.frame", "lz4-compressed ROS 1 bags")
                        .LZ4FrameDecompressor()
                        .decompress(body, MAX_CHUNK)
                    )
                for h2, b2, _ in _ros1_records(body):
                    handle(h2, b2)
            else:
                handle(hdr, body)
            reached = end
    except Exception:  # noqa: BLE001 - any decoder error ends the walk at the damage; _walk_note says where
        pass
    _walk_note(path, notes, why, last, reached, len(data))
    return {t: ty for t, ty in conns.values()}, iter(msgs)


def read_topics(
    path: Path, requests: dict[str, tuple[str, str]], notes: list[str], image_fn: Callable[[Array], Any] | None = None
) -> dict[str, Any]:
    """Read the requested topics: ``{topic: (kind, map key)}`` with kind in imu/pose/image/range.

    ``image_fn`` (when given) is applied to each decoded image as it is read, and its results are kept
    (field ``meas``) instead of the images, so that long image streams are not held in memory.

    Returns ``{topic: ImuRaw | Records}``.  A missing topic, a wrong message type or no message is an
    InputError naming the map key and the topic."""
    types, it = _messages(path, set(requests), notes)
    if not types:
        raise InputError("empty bag (no topics)", where=str(path))
    for topic, (kind, key) in requests.items():
        if topic not in types:
            near = ", ".join(f"{t} ({ty.split('/')[-1]})" for t, ty in sorted(types.items())[:8])
            raise InputError(f"topic {topic!r} not in the bag; it has: {near}", where=key)
        if types[topic] not in EXPECTED[kind]:
            raise InputError(f"topic {topic!r} is {types[topic]}, expected {' or '.join(EXPECTED[kind])}", where=key)
    acc: dict[str, dict[str, list]] = {t: {"t": [], "arr": [], "a": [], "b": [], "c": []} for t in requests}
    for topic, ts, msg in it:
        d = acc[topic]
        kind = requests[topic][0]
        d["arr"].append(ts * 1e-9)
        if kind == "imu":
            d["t"].append(_stamp(msg))
            w, a = msg.angular_velocity, msg.linear_acceleration
            d["a"].append((w.x, w.y, w.z))
            d["b"].append((a.x, a.y, a.z))
        elif kind == "pose":
            d["t"].append(_stamp(msg))
            cov = np.full((3, 3), np.nan)
            if hasattr(msg, "transform"):
                p, q = msg.transform.translation, msg.transform.rotation
            else:
                pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
                p, q = pose.position, pose.orientation
                if hasattr(msg.pose, "covariance"):
                    cov = np.asarray(msg.pose.covariance, float).reshape(6, 6)[:3, :3]
            d["a"].append((p.x, p.y, p.z))
            d["b"].append((q.x, q.y, q.z, q.w))
            d["c"].append(cov)
        elif kind == "range":
            d["t"].append(_stamp(msg))
            d["a"].append(float(msg.range))
        else:
            d["t"].append(_stamp(msg))
            img = _image(msg)
            d["a"].append(img if image_fn is None else image_fn(img))
    out: dict[str, Any] = {}
    for topic, (kind, key) in requests.items():
        d = acc[topic]
        if not d["t"]:
            raise InputError(f"no messages on topic {topic!r}", where=key)
        t, arr = np.array(d["t"]), np.array(d["arr"])
        if kind == "imu":
            out[topic] = ImuRaw(t, np.array(d["a"], float), np.array(d["b"], float), f"{key} {topic!r}")
        elif kind == "pose":
            out[topic] = Records(
                t,
                arr,
                {"p": np.array(d["a"], float), "q": np.array(d["b"], float), "cov": np.array(d["c"], float)},
                topic,
                types[topic],
            )
        elif kind == "range":
            out[topic] = Records(t, arr, {"range": np.array(d["a"], float)}, topic, types[topic])
        else:
            out[topic] = Records(t, arr, {"image" if image_fn is None else "meas": d["a"]}, topic, types[topic])
    return out


def _image(msg: Any) -> Array:
    """An image message as a numpy array (grey or BGR)."""
    if hasattr(msg, "format"):  # CompressedImage
        from ..vision._util import cv2

        img = cv2().imdecode(np.frombuffer(bytes(msg.data), np.uint8), 0)
        if img is None:
            raise InputError(f"cannot decode a compressed image ({msg.format})", where="vision.source")
        return img
    enc = msg.encoding.lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    buf = np.frombuffer(bytes(msg.data), np.uint8).reshape(h, step)
    if enc in ("mono8", "8uc1"):
        return buf[:, :w].copy()
    if enc in ("bgr8", "rgb8", "8uc3"):
        img = buf[:, : 3 * w].reshape(h, w, 3)
        return img[:, :, ::-1].copy() if enc == "rgb8" else img.copy()
    if enc in ("bgra8", "rgba8"):
        img = buf[:, : 4 * w].reshape(h, w, 4)[:, :, :3]
        return img[:, :, ::-1].copy() if enc == "rgba8" else img.copy()
    raise InputError(
        f"image encoding {msg.encoding!r} not supported (mono8, bgr8, rgb8, bgra8, rgba8)", where="vision.source"
    )
