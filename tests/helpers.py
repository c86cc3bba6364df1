"""Shared test fixtures that are plain functions: flight logs written by the project's own writers.

Imported as ``from helpers import ...`` (pytest puts ``tests/`` on ``sys.path``: ``tests/conftest.py`` sits at the
test root).  Third-party writers (rosbags, pymavlink) are imported where used, so this module imports without them;
a test needing one skips on it first (``pytest.importorskip("rosbags")``)."""

from __future__ import annotations

import dataclasses
import struct
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from relnav.sim.scenarios import get

# ---------------------------------------------------------------------------------------- ROS bags

#: the camera of the bag scenario: image top = forward, looking down, and tilted by 10 deg
R_BC = (
    np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    @ Rotation.from_euler("x", 10, degrees=True).as_matrix()
)
P_BC = np.array([0.12, -0.03, 0.08])
#: FRD <-> FLU axis signs (the bags' IMUs are FLU, ROS's convention)
FLU = np.array([1.0, -1.0, -1.0])


@lru_cache(maxsize=1)
def bag_scenario() -> Any:
    """The simulated run the bags carry by default: 8 s of paper-cascade, seed 3."""
    sc = dataclasses.replace(get("paper-cascade"), duration=8.0)
    return sc.simulate(3)


def ros_ns(t: float) -> int:
    """A time [s] as integer nanoseconds (ROS stamps)."""
    return int(round(t * 1e9))


def _pose_arrays(d: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    k = np.searchsorted(d.t, d.t_vis)
    assert np.all(d.t[k] == d.t_vis)
    R, xi = d.R[k], d.xi[k]
    p_CT = (-xi - P_BC) @ R_BC  # R_BC^T (-xi - p_BC)
    R_CT = R_BC.T @ np.swapaxes(R, 1, 2)  # R_BC^T R^T
    return k, p_CT, Rotation.from_matrix(R_CT).as_quat()


def write_bag(
    path: Path,
    kind: str,
    *,
    data: Any = None,
    delays: bool = True,
    skip: tuple[str, ...] = (),
    pose_type: str = "geometry_msgs/msg/PoseStamped",
    lz4: bool = False,
    chunk_bytes: int | None = None,
) -> Path:
    """A ROS bag of ``data`` (default :func:`bag_scenario`): FLU IMUs on ``/uav/imu`` and ``/pad/imu``, the pad's
    pose in the camera on ``/camera/pad_pose`` (arriving 10-40 ms late with ``delays``).  ``kind``: ``"ros1"``,
    ``"sqlite3"`` or ``"mcap"`` (ROS 2); ``skip`` drops topics; ``pose_type`` another message type on the pose
    topic (``PoseWithCovarianceStamped``, or a wrong one); ``lz4`` / ``chunk_bytes``: ROS 1 chunk compression
    and size (small chunks give a short bag several, so a damaged chunk has messages before it)."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    d = bag_scenario() if data is None else data
    store = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.LATEST)
    T = store.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    Imu, Pose, PoseSt = T["sensor_msgs/msg/Imu"], T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/PoseStamped"]
    Pt = T["geometry_msgs/msg/Point"]
    rng = np.random.default_rng(7)

    def header(t: float, frame: str) -> Any:
        sec, nsec = divmod(ros_ns(t), 10**9)
        kw = {"seq": 0} if kind == "ros1" else {}
        return Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame, **kw)

    def imu(t: float, w: np.ndarray, a: np.ndarray, frame: str) -> Any:
        z = np.zeros(9)
        return Imu(
            header=header(t, frame),
            orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=z,
            angular_velocity=V3(x=w[0], y=w[1], z=w[2]),
            angular_velocity_covariance=z,
            linear_acceleration=V3(x=a[0], y=a[1], z=a[2]),
            linear_acceleration_covariance=z,
        )

    msgs: list[tuple[int, str, str, Any]] = []
    for i, t in enumerate(d.t):
        msgs.append((ros_ns(t), "/uav/imu", "sensor_msgs/msg/Imu", imu(t, d.omega_B[i] * FLU, d.a_B[i] * FLU, "uav")))
        msgs.append(
            (ros_ns(t) + 1000, "/pad/imu", "sensor_msgs/msg/Imu", imu(t, d.omega_T[i] * FLU, d.a_T[i] * FLU, "pad"))
        )
    _, p, q = _pose_arrays(d)
    for j, t in enumerate(d.t_vis):
        delay = float(rng.uniform(0.01, 0.04)) if delays else 0.0
        pose = Pose(
            position=Pt(x=p[j, 0], y=p[j, 1], z=p[j, 2]), orientation=Q(x=q[j, 0], y=q[j, 1], z=q[j, 2], w=q[j, 3])
        )
        if pose_type == "geometry_msgs/msg/PoseStamped":
            m = PoseSt(header=header(t, "camera"), pose=pose)
        elif pose_type == "geometry_msgs/msg/PoseWithCovarianceStamped":  # sigma 1 cm + 1 % of the range
            sd = 0.01 + 0.01 * float(np.linalg.norm(p[j]))
            cov = np.diag([sd**2] * 3 + [1e-4] * 3).ravel()
            m = T[pose_type](
                header=header(t, "camera"), pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov)
            )
        else:  # a wrong type on the pose topic
            m = imu(t, np.zeros(3), np.zeros(3), "camera")
        msgs.append((ros_ns(t + delay), "/camera/pad_pose", pose_type, m))
    msgs = [x for x in msgs if x[1] not in skip]
    msgs.sort(key=lambda x: x[0])
    types = {}
    for _, topic, ty, _ in msgs:
        types[topic] = ty
    if kind == "ros1":
        w1 = Writer1(path)
        if chunk_bytes is not None:
            w1.chunk_threshold = chunk_bytes
        if lz4:
            w1.set_compression(Writer1.CompressionFormat.LZ4)
        with w1 as w:
            conns = {tp: w.add_connection(tp, ty, typestore=store) for tp, ty in types.items()}
            for ts, tp, ty, m in msgs:
                w.write(conns[tp], ts, store.serialize_ros1(m, ty))
    else:
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        with Writer2(path, version=9, storage_plugin=plugin) as w:
            conns = {tp: w.add_connection(tp, ty, typestore=store) for tp, ty in types.items()}
            for ts, tp, ty, m in msgs:
                w.write(conns[tp], ts, store.serialize_cdr(m, ty))
    return path


def write_map(path: Path, **extra: str) -> Path:
    """The log map of :func:`write_bag`'s topics (FLU IMUs, the pad pose with ``use_range``, the camera
    :data:`R_BC` / :data:`P_BC`); each ``extra`` item replaces the text of its key by its value."""
    rows = lambda M: "[" + ", ".join("[" + ", ".join(repr(float(x)) for x in r) + "]" for r in M) + "]"
    text = f"""
[uav_imu]
source = "/uav/imu"
frame = "flu"
[target_imu]
source = "/pad/imu"
frame = "flu"
[vision]
source = "/camera/pad_pose"
kind = "pad_pose"
use_range = true
[camera]
R_BC = {rows(R_BC)}
p_BC = [{", ".join(repr(float(x)) for x in P_BC)}]
"""
    for k, v in extra.items():
        text = text.replace(k, v)
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------------ ArduPilot DataFlash


def write_dataflash(path: Path, t: np.ndarray, gyro: np.ndarray, acc: np.ndarray, *, second: bool = True) -> None:
    """A minimal DataFlash .bin: FMT records then IMU records (instances 0 and 1), packed with the structs
    pymavlink's own DFFormat derives from the format strings."""
    from pymavlink.DFReader import DFFormat

    fmt_fmt = DFFormat(0x80, "FMT", 89, "BBnNZ", "Type,Length,Name,Format,Columns")
    imu_fmt = DFFormat(0x81, "IMU", 0, "QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ")
    imu_len = 3 + struct.calcsize(imu_fmt.msg_struct)
    head = bytes([0xA3, 0x95])
    out = bytearray()
    for typ, name, ln, f, cols in (
        (0x80, b"FMT", 89, b"BBnNZ", b"Type,Length,Name,Format,Columns"),
        (0x81, b"IMU", imu_len, b"QBffffff", b"TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    ):
        out += head + bytes([0x80]) + struct.pack(fmt_fmt.msg_struct, typ, ln, name, f, cols)
    for k in range(len(t)):
        for inst in (0, 1) if second else (0,):
            g = gyro[k] + (0.5 if inst else 0.0)
            out += head + bytes([0x81]) + struct.pack(imu_fmt.msg_struct, int(round(t[k] * 1e6)), inst, *g, *acc[k])
    path.write_bytes(bytes(out))


# ------------------------------------------------------------------------------------ vision poses


#: strong barrel distortion (k1, k2, p1, p2, k3) for the vision tests
DIST = np.array([-0.28, 0.09, 0.0012, -0.0008, -0.012])


def rot(axis: Any, angle: float) -> np.ndarray:
    """The rotation by ``angle`` [rad] about ``axis`` (Rodrigues' formula)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def pose(
    cam: Any, range_m: float, tilt_deg: float, rng: np.random.Generator, off_axis_deg: float = 12.0
) -> tuple[np.ndarray, np.ndarray]:
    """(R, xi) for a :class:`relnav.vision.Camera`: pad centre at range_m within off_axis_deg of the optical
    axis, its normal tilt_deg from the line of sight, random yaw; converted to the body-frame convention
    through the mounting."""
    off, az = np.deg2rad(rng.uniform(0, off_axis_deg)), rng.uniform(0, 2 * np.pi)
    d = np.array([np.sin(off) * np.cos(az), np.sin(off) * np.sin(az), np.cos(off)])
    x = np.cross([0.0, 1.0, 0.0], d)
    x /= np.linalg.norm(x)
    R_face = np.column_stack([x, np.cross(d, x), d])  # pad +z along the line of sight
    b = rng.uniform(0, 2 * np.pi)
    R_CT = R_face @ rot([np.cos(b), np.sin(b), 0], np.deg2rad(tilt_deg)) @ rot([0, 0, 1], rng.uniform(0, 2 * np.pi))
    t_C = range_m * d
    return (cam.R_BC @ R_CT).T, -cam.R_BC @ t_C - cam.p_BC


# ------------------------------------------------------------------------------------ simulated runs


def scenario_with_sensors(name: str = "paper-cascade", duration: float = 60.0, **sensors: Any) -> Any:
    """A built-in simulation scenario shortened to ``duration`` s, with the sensors ``SensorConfig(**sensors)``."""
    from relnav.sim.sensors import SensorConfig

    return dataclasses.replace(get(name), duration=duration, sensors=SensorConfig(**sensors))


def run_offline_on(d: Any, params: Any, R0: Any, xi0: Any, v0: Any, every: int = 10) -> Any:
    """The offline observer ``params`` on the simulated data ``d``, recording every ``every``-th sample."""
    from relnav.observers.offline import run_offline

    return run_offline(
        params,
        d.t,
        d.omega_B,
        d.a_B,
        d.omega_T,
        d.a_T,
        d.t_vis,
        d.bearing,
        d.normal,
        R0=R0,
        xi0=xi0,
        v0=v0,
        record_every=every,
    )
