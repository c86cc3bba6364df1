"""``relnav live`` (the MAVLink bridge) and ``relnav sim-vehicle`` (the vehicle emulator, :mod:`.emulator`).

Registered by :func:`relnav.cli.build_parser`; importing this module imports nothing heavy (pymavlink and the
observer are imported when a command runs).  See docs/live.md.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from ..errors import InputError


def _positive(name: str) -> Any:
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a number, got {text!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{name}: must be > 0, got {text!r}")
        return v

    return conv


def _port(text: str) -> int:
    if not text.isdigit() or not 0 < int(text) < 65536:
        raise argparse.ArgumentTypeError(f"expected a port 1-65535, got {text!r}")
    return int(text)


def config_from_args(args: argparse.Namespace) -> Any:
    """:class:`.bridge.LiveConfig` of the parsed ``relnav live`` arguments (InputError on a bad one)."""
    from .bridge import LiveConfig, parse_detector
    from .link import check_url, read_signing_key

    for url in args.connect:
        check_url(url)
    key = None if args.signing_key is None else read_signing_key(args.signing_key)
    return LiveConfig(
        connect=tuple(args.connect),
        baud=args.baud,
        pad=args.pad,
        vision=args.vision,
        detector=None if args.detector is None else parse_detector(args.detector),
        autopilot=args.autopilot,
        rate=args.rate,
        observer=args.observer,
        map=args.map,
        log=args.log,
        signing_key=key,
        foxglove=args.foxglove,
        duration=args.duration,
        system=args.system,
        stats=args.stats,
        quiet=args.quiet,
        health_rate=args.health_rate,
        imu_rate=args.imu_rate,
        max_delay=args.max_delay,
        excitation=args.excitation,
        time_floor=args.time_floor,
    )


def cmd_live(args: argparse.Namespace) -> int:
    from .bridge import run_bridge

    return run_bridge(config_from_args(args))


def cmd_sim_vehicle(args: argparse.Namespace) -> int:
    try:
        from . import emulator
    except ModuleNotFoundError as e:
        if e.name != "relnav.live.emulator":
            raise
        raise InputError("the vehicle emulator (relnav.live.emulator) is not installed", where="sim-vehicle") from None
    return int(emulator.run(args))


def add_live_arguments(s: argparse.ArgumentParser) -> None:
    s.add_argument(
        "--connect",
        action="append",
        required=True,
        metavar="URL",
        help="udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial device; repeat for a second link "
        "(e.g. the pad unit's radio)",
    )
    s.add_argument("--baud", type=int, metavar="N", help="serial baud rate (default 57600)")
    s.add_argument(
        "--pad",
        default="static",
        metavar="static|level|sysid:N",
        help="the pad's IMU: none (a static or level pad: omega_T = 0, a_T = -g e3) or HIGHRES_IMU from "
        "MAVLink system N (default static)",
    )
    s.add_argument(
        "--vision",
        default="mavlink",
        metavar="mavlink|camera:SRC",
        help="TARGET_RELATIVE / LANDING_TARGET from a detector on the link, or a camera (device index, video "
        "file, RTSP/GStreamer URL) run through relnav.vision in its own process with the map's camera and pad",
    )
    s.add_argument(
        "--detector",
        metavar="SYSID[:COMPID]",
        help="the detector's system (and component); default: any component of the vehicle's system other than "
        "the autopilot",
    )
    s.add_argument("--autopilot", default="px4", choices=("px4", "ardupilot", "px4-vte"), help="what to send")
    s.add_argument("--rate", type=_positive("--rate"), default=30.0, metavar="HZ", help="output rate (default 30)")
    s.add_argument(
        "--observer", default="cascade", choices=("cascade", "coupled"), help="the observer (default cascade)"
    )
    s.add_argument(
        "--map",
        metavar="MAP.toml",
        help="log map with [camera] (R_BC, p_BC, file), [pad] (layout), [target_imu] (R_TI, p_TI) and an optional "
        "[noise] table (gyro_noise, accel_noise, bearing_noise, normal_noise, vision_rate) for tuned gains",
    )
    s.add_argument(
        "--log",
        metavar="FILE.tlog",
        help="flight record: every message received and sent with its time, and every measurement given to the "
        "observer; `relnav estimate FILE.tlog` replays it",
    )
    s.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 secret key (32 raw bytes or 64 hex digits)")
    s.add_argument("--foxglove", type=_port, metavar="PORT", help="serve the live view (foxglove-sdk WebSocket)")
    s.add_argument("--duration", type=_positive("--duration"), metavar="S", help="exit after S seconds")
    s.add_argument("--system", type=int, default=1, metavar="N", help="the vehicle's MAVLink system id (default 1)")
    s.add_argument("--stats", metavar="FILE.json", help="write counters, clock estimate and timings at exit")
    s.add_argument("--quiet", action="store_true", help="no console status line")
    s.add_argument("--health-rate", type=_positive("--health-rate"), default=2.0, metavar="HZ", help="1-5 Hz")
    s.add_argument(
        "--imu-rate", type=_positive("--imu-rate"), default=200.0, metavar="HZ", help="HIGHRES_IMU rate asked for"
    )
    s.add_argument(
        "--max-delay", type=_positive("--max-delay"), default=0.5, metavar="S", help="latest vision fused [s]"
    )
    s.add_argument(
        "--excitation",
        type=_positive("--excitation"),
        metavar="S",
        help="excitation monitor window [s]: the health then says whether range and yaw are observable (costs "
        "~0.1 ms per IMU sample)",
    )
    s.add_argument(
        "--time-floor",
        action="store_true",
        help="benchmark aid: also time the compiled floor of `relnav bench` beside each UAV IMU step, on the same "
        "live path (--stats: floor_us beside step_us)",
    )


def register(sub: Any) -> None:
    """Add ``live`` and ``sim-vehicle`` to ``sub`` (an argparse subparsers object)."""
    s = sub.add_parser(
        "live",
        help="MAVLink bridge: autopilot and pad IMU + vision in, the estimate out to PX4 / ArduPilot precision "
        "landing (docs/live.md)",
    )
    add_live_arguments(s)
    s.set_defaults(func=cmd_live)

    v = sub.add_parser(
        "sim-vehicle", help="vehicle emulator: plays a scenario as an autopilot over MAVLink, scores relnav live"
    )
    try:
        from . import emulator
    except ModuleNotFoundError as e:
        if e.name not in ("relnav.live.emulator", "pymavlink"):
            raise
        v.add_argument("rest", nargs=argparse.REMAINDER, help="(the emulator is not installed)")
    else:
        emulator.add_arguments(v)
    v.set_defaults(func=cmd_sim_vehicle)
