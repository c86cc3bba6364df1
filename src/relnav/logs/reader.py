"""``relnav.logs.read``: any supported log + optional log map -> :class:`relnav.io.Log` (and the richer
:class:`LogData` with ranges, clock estimate and notes).

Formats by the input's type: ROS 1 ``.bag``, ROS 2 bag directory / ``.mcap`` / ``.db3`` (``[ros]``), PX4
``.ulg`` (``[px4]``), ArduPilot ``.bin``/``.log`` and MAVLink ``.tlog`` (``[ardupilot]``), CSV
(``.csv``, ``.csv.gz``, ``.tsv``, ``.txt``), ``.parquet``, ``.npz``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..filecheck import read_text, read_toml, require_regular_file, require_shallow
from ..io import Log
from ._raw import ImuRaw, LogWarning, Records, check_imu, warn
from .clock import ClockEstimate, estimate_clock, gyro_norm_signals, tilt_rate_signals
from .frames import synthetic_target, target_in_pad_frame, to_frd
from .map import ImuMap, LogMap, TargetImuMap, VisionMap, load_map, with_defaults
from .vision import (
    VisionSamples,
    from_bearing_normal,
    from_landing_target,
    from_measurements,
    from_pad_pose,
    with_range_from_xi,
)

Array = np.ndarray

TABLE_SUFFIXES = (".csv", ".csv.gz", ".tsv", ".txt", ".parquet", ".npz")


@dataclass(frozen=True, eq=False)
class LogData:
    """What :func:`read_full` returns.

    ``log`` is the :class:`relnav.io.Log` of :func:`read`.  Per row of ``log`` (NaN where the row has no
    such measurement): ``range`` = ``|xi + p_BC|`` (pad centre -> camera centre, m) and its 1-sigma
    ``range_sigma``, and ``xi_meas`` (N, 3), the relative position of the UAV in B measured by a pad pose
    (``xi = -R_BC p_CT - p_BC``).  ``use_range`` is the map's opt-in.  ``R_BC``/``p_BC`` are the camera
    mounting: the observers must run with ``ObserverParams(p_BC=p_BC)`` (the bearings are the camera
    centre's).  ``clock`` is the second log's clock mapping (None with one log); ``target`` is ``"imu"``,
    ``"static"`` or ``"level"``; ``notes`` the one-line warnings given while reading; ``streams`` names the
    stream read for each map key; ``format`` the input format.
    """

    log: Log
    range: Array
    range_sigma: Array
    xi_meas: Array
    use_range: bool = False
    R_BC: Array = field(default_factory=lambda: np.eye(3))
    p_BC: Array = field(default_factory=lambda: np.zeros(3))
    clock: ClockEstimate | None = None
    target: str = "imu"
    notes: tuple[str, ...] = ()
    streams: dict[str, str] = field(default_factory=dict)
    format: str = ""

    @property
    def vision_rows(self) -> Array:
        """Rows holding a bearing or a normal."""
        return np.all(np.isfinite(self.log.bearing), axis=1) | np.all(np.isfinite(self.log.normal), axis=1)


def detect_format(path: Path) -> str:
    """``ros``, ``ulog``, ``dataflash``, ``tlog`` or ``table`` from the file name (or a bag directory).

    A FIFO, a device or a socket (or a symlink to one) is refused here, before any reader opens it."""
    name = path.name.lower()
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            for f in [path / "metadata.yaml", *path.glob("*.mcap"), *path.glob("*.db3")]:  # what rosbags opens
                require_regular_file(f, "ROS 2 bag file")
            return "ros"
        raise InputError("a directory that is not a ROS 2 bag (no metadata.yaml)", where=str(path))
    if not path.exists():
        raise InputError("no such file", where=str(path))
    require_regular_file(path, "log")
    if name.endswith((".bag", ".mcap", ".db3")):
        return "ros"
    if name.endswith(".ulg"):
        return "ulog"
    if name.endswith((".bin", ".log")):
        return "dataflash"
    if name.endswith(".tlog"):
        return "tlog"
    if name.endswith(TABLE_SUFFIXES):
        return "table"
    raise InputError(
        f"unknown log type {path.suffix!r}: expected a ROS bag (.bag, .mcap, .db3 or a bag directory), "
        f".ulg, .bin/.log (DataFlash), .tlog, .csv, .parquet or .npz",
        where=str(path),
    )


# ------------------------------------------------------------------------------------------ defaults


def _defaults(fmt: str, path: Path, m: LogMap, notes: list[str]) -> LogMap:
    uav = tgt = vis = None
    if fmt == "ulog":
        uav, tgt = ImuMap("sensor_combined", "frd"), TargetImuMap(source="static")
    elif fmt == "dataflash":
        uav, tgt = ImuMap("IMU", "frd"), TargetImuMap(source="static")
    elif fmt == "table":
        from .table import table as Table

        cols = Table(path, m.time_unit).cols
        uav = ImuMap("B", "frd")
        tgt = TargetImuMap(source="T", frame="frd") if "omega_T_x" in cols else TargetImuMap(source="static")
        if "bearing_x" in cols or "normal_x" in cols:
            vis = VisionMap(source=str(path), kind="bearing_normal")
        elif "p_CT_x" in cols:
            vis = VisionMap(source=str(path), kind="pad_pose")
    elif fmt == "ros":
        from .ros import IMU, POSES, topics

        tp = topics(path)
        imus = sorted(t for t, ty in tp.items() if ty == IMU)
        if m.uav_imu.source is None:
            if len(imus) == 1:
                uav = ImuMap(imus[0], "flu")
            elif len(imus) > 1 and m.target_imu.source is None:
                raise InputError(
                    f"the bag has {len(imus)} IMU topics ({', '.join(imus)}): say which is which in a "
                    f"log map ([uav_imu] source, [target_imu] source)",
                    where="uav_imu.source",
                )
        uav = uav or ImuMap(None, "flu")
        if m.target_imu.source is None:
            others = [t for t in imus if t != (m.uav_imu.source or uav.source)]
            if len(others) == 1:
                tgt = TargetImuMap(source=others[0], frame="flu")
            elif not others:
                tgt = TargetImuMap(source="static")
        else:
            tgt = TargetImuMap(frame="flu")
        poses = sorted(t for t, ty in tp.items() if ty in POSES)
        if m.vision.source is None and len(poses) == 1:
            vis = VisionMap(source=poses[0], kind="pad_pose")
    out = with_defaults(m, uav, tgt, vis)
    if out.target_imu.source in ("static", "level") and m.target_imu.source is None:
        warn(
            notes,
            f"no target IMU in the log: assuming a {out.target_imu.source} pad (omega_T = 0, a_T = -g e3); "
            f"set [target_imu] source in a log map otherwise",
        )
    if out.uav_imu.source is None:
        raise InputError("no UAV IMU stream found: set [uav_imu] source in a log map", where="uav_imu.source")
    if out.uav_imu.frame is None:
        out = replace(out, uav_imu=replace(out.uav_imu, frame="frd"))
    if out.target_imu.frame is None and not out.target_imu.synthetic:
        out = replace(out, target_imu=replace(out.target_imu, frame="flu" if fmt == "ros" else "frd"))
    return out


# ------------------------------------------------------------------------------------------ streams


def _existing(m: LogMap, name: str, key: str) -> Path:
    p = m.resolve(name)
    if not p.exists():
        raise InputError(f"no such file {str(p)!r}", where=key)
    return p


def _read_imu(
    path: Path, fmt: str, imu: ImuMap, key: str, unit: str, notes: list[str], bag: dict[str, Any] | None = None
) -> ImuRaw:
    if fmt == "ros":
        assert bag is not None
        return bag[imu.source]
    if fmt == "ulog":
        from .ulog import read_imu

        return read_imu(path, imu.source, imu.instance, key, notes)
    if fmt == "dataflash":
        from .dataflash import read_imu as df_imu

        return df_imu(path, imu.source, imu.instance, key, notes)
    if fmt == "table":
        from .table import table as Table

        return Table(path, unit).imu(imu.source, key)
    raise InputError(f"an IMU cannot be read from a {fmt} log", where=key)


def _bag_requests(m: LogMap, log: str | None) -> dict[str, tuple[str, str]]:
    """Topics to read from one bag: the main log (``log=None``) or the map's second log named ``log``."""
    req: dict[str, tuple[str, str]] = {}
    if log is None:
        req[m.uav_imu.source] = ("imu", "uav_imu.source")
    t = m.target_imu
    if not t.synthetic and t.log == log and t.source:
        req[t.source] = ("imu", "target_imu.source")
    v = m.vision
    if v.source and v.kind and v.log == log:
        kind = {"pad_pose": "pose", "image": "image"}.get(v.kind)
        if kind is None:
            raise InputError(
                f"vision kind {v.kind!r} cannot come from a ROS bag (pad_pose or image); give it in a "
                f"CSV with vision.log",
                where="vision.kind",
            )
        req[v.source] = (kind, "vision.source")
    return req


def _camera_and_pad(m: LogMap) -> tuple[Any, Any]:
    from ..vision import Camera, Pad

    if m.camera.file is None:
        raise InputError("vision kinds corners and image need the intrinsics: set [camera] file", where="camera.file")
    K, dist, size = _camera_file(m.resolve(m.camera.file))
    cam = Camera(K=K, distortion=dist, R_BC=m.camera.R_BC, p_BC=m.camera.p_BC, size=size)
    if m.pad.layout is None:
        raise InputError("vision kinds corners and image need the marker layout: set [pad] layout", where="pad.layout")
    return cam, _pad_layout(m, Pad)


def _numbers(x: Any, most: int) -> list[float]:
    """``x`` if it is a flat list of at most ``most`` numbers, else TypeError (a YAML alias tree is not expanded)."""
    if (
        not isinstance(x, list)
        or len(x) > most
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in x)
    ):
        raise TypeError(f"expected a list of at most {most} numbers")
    return x


def _camera_file(path: Path) -> tuple[Array, Array | None, tuple[int, int]]:
    """ROS ``camera_info`` YAML (``camera_matrix``, ``distortion_coefficients``, ``image_width/height``) or a TOML
    file with ``K``, ``distortion``, ``size``."""
    if path.suffix == ".toml":
        d = read_toml(path, "camera file ([camera] file)", error=InputError)
        require_shallow(d, path, "camera file ([camera] file)", error=InputError)
        try:
            dist = d.get("distortion")
            return (
                np.array(_numbers(d["K"], 9), float).reshape(3, 3),
                None if dist is None else _numbers(dist, 16),
                tuple(d.get("size", (640, 480))),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(
                f"not a camera TOML file with K = 3x3 numbers (bad or missing {e})", where=f"{path}: camera.file"
            ) from None
    import yaml

    text = read_text(path, "camera file ([camera] file)", error=InputError)
    try:
        d = yaml.safe_load(text)
    except (yaml.YAMLError, RecursionError) as e:
        reason = " ".join(str(e).split()) if isinstance(e, yaml.YAMLError) else "nested too deeply"
        raise InputError(f"not valid YAML ({reason[:200]})", where=f"{path}: camera.file") from None
    try:
        K = np.array(_numbers(d["camera_matrix"]["data"], 9), float).reshape(3, 3)
        dist = d.get("distortion_coefficients", {}).get("data")
        dist = None if dist is None else _numbers(dist, 16)
        size = (int(d.get("image_width", 640)), int(d.get("image_height", 480)))
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise InputError(f"not a camera_info file (bad or missing {e})", where=f"{path}: camera.file") from None
    return K, (np.array(dist, float) if dist else None), size


def _pad_layout(m: LogMap, Pad: Any) -> Any:
    name = m.pad.layout
    if name == "aruco_grid":
        return Pad.aruco_grid(2, 2, 0.2, 0.05)
    p = m.resolve(name)
    if p.suffix != ".toml":
        raise InputError(f"unknown pad layout {name!r}: 'aruco_grid' or a TOML file", where="pad.layout")
    d = read_toml(p, "pad layout ([pad] layout)", error=InputError)
    require_shallow(d, p, "pad layout ([pad] layout)", error=InputError)
    try:
        if "aruco_grid" in d:
            g = d["aruco_grid"]
            return Pad.aruco_grid(
                int(g["rows"]),
                int(g["cols"]),
                float(g["marker_size"]),
                float(g["gap"]),
                g.get("dictionary", "DICT_4X4_50"),
                first_id=int(g.get("first_id", 0)),
            )
        return Pad(points_T=np.array(d["points_T"], float), ids=np.array(d["ids"]) if "ids" in d else None)
    except (KeyError, TypeError, ValueError) as e:  # a key missing or a value of the wrong type
        raise InputError(
            f"not a pad layout ([aruco_grid] rows, cols, marker_size, gap; or points_T): bad or missing {e}",
            where=f"{p}: pad.layout",
        ) from None


def _vision(rec: Records, m: LogMap, kind: str) -> VisionSamples:
    R_BC, p_BC = m.camera.R_BC, m.camera.p_BC
    f = rec.fields
    if kind == "pad_pose":
        return from_pad_pose(
            rec.t, f["p"], f["q"], R_BC, p_BC, m.vision.pad_frame_rotation, rec.t_arrival, f.get("cov")
        )
    if kind == "landing_target":
        return from_landing_target(
            rec.t,
            f["angle_x"],
            f["angle_y"],
            f["distance"],
            R_BC,
            p_BC,
            f.get("q"),
            f.get("position_valid"),
            m.vision.pad_frame_rotation,
            rec.t_arrival,
        )
    if kind == "bearing_normal":
        return from_bearing_normal(rec.t, f["bearing"], f["normal"], rec.t_arrival)
    from ..vision import measure

    cam, pad = _camera_and_pad(m)
    meas, times, arr = [], [], []
    prior = None
    if kind == "corners":
        t = rec.t
        starts = np.concatenate([[0], np.nonzero(np.diff(t) != 0)[0] + 1, [len(t)]])
        for a, b in zip(starts[:-1], starts[1:]):
            vm = measure(cam, pad, f["uv"][a:b], f["id"][a:b], prior)
            prior = vm.normal if vm.normal is not None else prior
            meas.append(vm)
            times.append(t[a])
            arr.append(rec.t_arrival[a])
    else:  # image: measured while the bag was read (see _image_fn), or here
        fn = _image_fn(m) if "meas" not in f else None
        for k, x in enumerate(f["meas"] if fn is None else f["image"]):
            meas.append(x if fn is None else fn(x))
            times.append(rec.t[k])
            arr.append(rec.t_arrival[k])
    return with_range_from_xi(from_measurements(np.array(times), meas, np.array(arr)), p_BC)


def _image_fn(m: LogMap) -> Any:
    """image -> :class:`relnav.vision.VisionMeasurement` (detect, then measure with the previous normal as the
    ambiguity prior), for the kind ``image``; None for other kinds."""
    if m.vision.kind != "image":
        return None
    from ..vision import detect, measure

    cam, pad = _camera_and_pad(m)
    prior: list[Any] = [None]

    def fn(img: Array) -> Any:
        pts, ids = detect(img, pad)
        vm = measure(cam, pad, pts, ids, prior[0])
        if vm.normal is not None:
            prior[0] = vm.normal
        return vm

    return fn


def _read_vision(path: Path, fmt: str, m: LogMap, notes: list[str], bag: dict[str, Any] | None) -> VisionSamples:
    v = m.vision
    if v.log is not None:
        path = _existing(m, v.log, "vision.log")
        fmt = detect_format(path)
        if fmt == "ros":
            from .ros import read_topics

            bag = read_topics(path, _bag_requests(m, v.log), notes, _image_fn(m))
    if fmt == "ros":
        assert bag is not None
        rec = bag[v.source]
    elif fmt == "table":
        from .table import table as Table

        unit = v.time_unit if v.log is not None else m.time_unit
        rec = Table(path if v.log is not None or v.source in (None, str(path)) else m.resolve(v.source), unit).records(
            v.kind, "vision.source"
        )
    elif fmt in ("tlog", "dataflash") and v.kind == "landing_target":
        from .dataflash import read_landing_target

        rec = read_landing_target(path, "vision.source", notes)
    else:
        raise InputError(
            f"vision kind {v.kind!r} cannot come from a {fmt} log; give it in a CSV with vision.log",
            where="vision.kind",
        )
    if len(rec.t) == 0:
        raise InputError("no vision samples", where="vision.source")
    return _vision(rec, m, v.kind)


# ------------------------------------------------------------------------------------------ assembly


def _target(
    path: Path,
    fmt: str,
    m: LogMap,
    uav: ImuRaw,
    vis: VisionSamples | None,
    notes: list[str],
    bag: dict[str, Any] | None,
) -> tuple[Array, Array, Array, ClockEstimate | None]:
    t = m.target_imu
    if t.synthetic:
        w, a = synthetic_target(len(uav.t))
        return uav.t, w, a, None
    clock = None
    if t.log is not None:
        tp = _existing(m, t.log, "target_imu.log")
        tfmt = detect_format(tp)
        tbag = None
        if tfmt == "ros":
            from .ros import read_topics

            tbag = read_topics(tp, _bag_requests(m, t.log), notes, _image_fn(m) if m.vision.log == t.log else None)
        raw = check_imu(_read_imu(tp, tfmt, t, "target_imu.source", m.time_unit, notes, tbag), notes)
    else:
        raw = check_imu(_read_imu(path, fmt, t, "target_imu.source", m.time_unit, notes, bag), notes)
    wT, aT = target_in_pad_frame(raw.t, raw.omega, raw.acc, t.frame or "frd", t.R_TI, t.p_TI)
    ts = raw.t
    if t.log is not None:
        if t.clock_offset is not None or t.clock_drift_ppm is not None:
            clock = ClockEstimate(t.clock_offset or 0.0, t.clock_drift_ppm or 0.0, 0.0, 0.0, float(ts[0]), "map")
        else:
            wB = to_frd(uav.omega, m.uav_imu.frame or "frd")
            if vis is not None and np.sum(np.all(np.isfinite(vis.normal), axis=1)) >= 10:
                sig = tilt_rate_signals(vis.t, vis.normal, uav.t, wB, ts, wT)
                clock = estimate_clock(
                    *sig,
                    max_offset=t.max_clock_offset,
                    source="the pad's tilt rate (normal + UAV gyro vs target gyro)",
                    s0=float(ts[0]),
                )
            else:
                sig = gyro_norm_signals(uav.t, wB, ts, wT)
                clock = estimate_clock(
                    *sig,
                    max_offset=t.max_clock_offset,
                    source="the gyro norms (assumes the UAV sits on the pad for part of the log)",
                    s0=float(ts[0]),
                )
            if not clock.correlation > 0.5:
                warn(
                    notes,
                    f"clock estimate doubtful (correlation {clock.correlation:.2f}): consider fixing "
                    f"target_imu.clock_offset in the map",
                )
        ts = clock.to_main(ts)
        warn(notes, clock.describe())  # reported with its uncertainty (also when only read() is called)
    return ts, wT, aT, clock


def _assemble(
    uav_t: Array, wB: Array, aB: Array, tgt_t: Array, wT: Array, aT: Array, vis: VisionSamples | None, notes: list[str]
) -> tuple[Log, Array, Array, Array]:
    """Rows on the union of all sample times; a row carries every stream sampled at exactly its time."""
    if vis is not None and len(vis):
        keep = np.all(np.isfinite(vis.bearing), axis=1) | np.all(np.isfinite(vis.normal), axis=1)
        if not keep.all():
            warn(notes, f"vision: {int((~keep).sum())} samples without a usable bearing or normal dropped")
        vis = vis.select(keep)
        order = np.argsort(vis.t, kind="stable")
        vis = vis.select(order)
        uniq = np.concatenate([[True], np.diff(vis.t) > 0]) if len(vis) else np.zeros(0, bool)
        if not uniq.all():
            warn(notes, f"vision: {int((~uniq).sum())} samples repeating a time stamp dropped")
        inside = (vis.t >= uav_t[0]) & (vis.t <= uav_t[-1])
        if not inside.all():
            warn(notes, f"vision: {int((~inside & uniq).sum())} samples outside the UAV IMU's time span dropped")
        vis = vis.select(uniq & inside)
        early = np.isfinite(vis.t_arrival) & (vis.t_arrival < vis.t)
        if early.any():
            warn(
                notes,
                f"vision: {int(early.sum())} arrival times before their header stamps (clocks of two "
                f"machines?) ignored",
            )
            vis = dataclasses.replace(vis, t_arrival=np.where(early, np.nan, vis.t_arrival))
        if len(vis) == 0:
            warn(notes, "vision: no usable sample left; IMU-only run")
    tv = vis.t if vis is not None else np.zeros(0)
    t = np.unique(np.concatenate([uav_t, tgt_t, tv]))
    n = len(t)

    def put(ts: Array, x: Array, width: int = 3) -> Array:
        out = np.full((n, width), np.nan) if width else np.full(n, np.nan)
        out[np.searchsorted(t, ts)] = x
        return out

    has_uav = np.zeros(n, bool)
    has_uav[np.searchsorted(t, uav_t)] = True
    has_tgt = np.zeros(n, bool)
    has_tgt[np.searchsorted(t, tgt_t)] = True
    if vis is not None and len(vis):
        bearing, normal = put(tv, vis.bearing), put(tv, vis.normal)
        t_arr = put(tv, vis.t_arrival, 0)
        rng, xi = put(tv, vis.range, 0), put(tv, vis.xi)
        sig = put(tv, vis.range_sigma, 0) if vis.range_sigma is not None else np.full(n, np.nan)
    else:
        bearing, normal, xi = (np.full((n, 3), np.nan) for _ in range(3))
        t_arr, rng, sig = None, np.full(n, np.nan), np.full(n, np.nan)
    if t_arr is not None and np.isnan(t_arr).all():
        t_arr = None
    log = Log(
        t=t,
        omega_B=put(uav_t, wB),
        a_B=put(uav_t, aB),
        omega_T=put(tgt_t, wT),
        a_T=put(tgt_t, aT),
        bearing=bearing,
        normal=normal,
        has_uav=has_uav,
        has_target=has_tgt,
        t_arrival=t_arr,
    )
    return log, rng, xi, sig


def read_full(path: str | Path, log_map: LogMap | str | Path | None = None) -> LogData:
    """Read a log (see the module docstring for the formats) with an optional log map -> :class:`LogData`.

    Frames: B is the UAV IMU's axes converted to FRD, T the pad frame (z into the pad), times in seconds on
    the log's own clock (ROS time for bags, boot time for ULog / DataFlash).  Raises InputError (ConfigError
    for the map) naming the stream on any problem; a truncated file is read up to the damage with a
    one-line :class:`~relnav.logs.LogWarning` (also in ``notes``).
    """
    path = Path(path)
    if log_map is None:
        m = LogMap(base=path.parent if path.is_file() else path.parent)
    elif isinstance(log_map, LogMap):
        m = log_map
    else:
        m = load_map(log_map)
    notes: list[str] = []
    fmt = detect_format(path)
    if fmt == "tlog":
        from .tlog import is_record, read_record

        if is_record(path):  # a relnav live flight record: the measurements the live observer was given
            return read_record(path)
        raise InputError(
            "a .tlog holds no IMU stream relnav can use; give it as vision.log next to the flight log", where=str(path)
        )
    m = _defaults(fmt, path, m, notes)
    bag = None
    if fmt == "ros":
        from .ros import read_topics

        bag = read_topics(path, _bag_requests(m, None), notes, _image_fn(m) if m.vision.log is None else None)
    uav = check_imu(_read_imu(path, fmt, m.uav_imu, "uav_imu.source", m.time_unit, notes, bag), notes)
    wB, aB = to_frd(uav.omega, m.uav_imu.frame), to_frd(uav.acc, m.uav_imu.frame)
    has_src = bool(m.vision.source or m.vision.log)
    if has_src and not m.vision.kind:
        raise InputError(
            "set vision.kind (pad_pose, landing_target, corners, image, bearing_normal)", where="vision.kind"
        )
    if m.vision.kind and not has_src:
        raise InputError(
            f"vision.kind {m.vision.kind!r} given without vision.source or vision.log", where="vision.source"
        )
    vis = _read_vision(path, fmt, m, notes, bag) if has_src else None
    if (
        vis is not None
        and m.vision.kind != "bearing_normal"
        and np.array_equal(m.camera.R_BC, np.eye(3))
        and not np.any(m.camera.p_BC)
    ):
        warn(
            notes,
            "vision: camera mounting not given, using R_BC = I (optical axis along body z, image x along "
            "body x), p_BC = 0; set [camera] R_BC, p_BC in a log map",
        )
    tgt_t, wT, aT, clock = _target(path, fmt, m, uav, vis, notes, bag)
    log, rng, xi, src_sigma = _assemble(uav.t, wB, aB, tgt_t, wT, aT, vis, notes)
    # range 1-sigma: the map's value, else the source's (a pose covariance), else 2 % of the range
    sigma = (
        np.where(np.isfinite(src_sigma), src_sigma, 0.02 * rng)
        if m.vision.range_sigma is None
        else np.full(len(rng), m.vision.range_sigma)
    )
    sigma = np.where(np.isfinite(rng), sigma, np.nan)
    streams = {
        "uav_imu": f"{m.uav_imu.source} ({m.uav_imu.frame})",
        "target_imu": m.target_imu.source
        if m.target_imu.synthetic
        else f"{m.target_imu.source} ({m.target_imu.frame})" + (f" in {m.target_imu.log}" if m.target_imu.log else ""),
    }
    if vis is not None:
        streams["vision"] = f"{m.vision.source or m.vision.log} ({m.vision.kind})"
    return LogData(
        log=log,
        range=rng,
        range_sigma=sigma,
        xi_meas=xi,
        use_range=m.vision.use_range,
        R_BC=m.camera.R_BC,
        p_BC=m.camera.p_BC,
        clock=clock,
        target=m.target_imu.source if m.target_imu.synthetic else "imu",
        notes=tuple(notes),
        streams=streams,
        format=fmt,
    )


def read(path: str | Path, log_map: LogMap | str | Path | None = None) -> Log:
    """Read any supported log into a :class:`relnav.io.Log` (see :func:`read_full`)."""
    return read_full(path, log_map).log


__all__ = ["LogData", "LogWarning", "detect_format", "read", "read_full"]
