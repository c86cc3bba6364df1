"""Real logs in: ROS 1/2 bags and MCAP, PX4 ULog, ArduPilot DataFlash, CSV/Parquet, with a log map
(``MAP.toml``); vision in practitioners' forms; a pad without an IMU; MCAP output (docs/logs.md).

Entry points: :func:`read` (-> :class:`relnav.io.Log`) and :func:`read_full` (-> :class:`LogData` with ranges,
measured relative positions, the camera mounting and the clock estimate of a second log).  Each format is an
optional extra: ``[ros]`` (rosbags), ``[px4]`` (pyulog), ``[ardupilot]`` (pymavlink), ``[mcap]`` (mcap).
"""

from ._raw import LogWarning
from .clock import ClockEstimate, estimate_clock
from .map import LogMap, load_map, parse_map
from .reader import LogData, detect_format, read, read_full

__all__ = [
    "ClockEstimate",
    "LogData",
    "LogMap",
    "LogWarning",
    "detect_format",
    "estimate_clock",
    "load_map",
    "parse_map",
    "read",
    "read_full",
]
