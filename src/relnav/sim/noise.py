"""IMU noise presets.

White-noise densities are datasheet figures (typical values, as printed in the datasheets named below);
bias random walks are not specified in these datasheets and are assumed values of the usual order for the
grade.  Turn-on biases: a fixed value is the scenario's (``ImuNoise.gyro_bias`` / ``accel_bias``); a per-run
spread ``gyro_bias_std`` / ``accel_bias_std`` (each Monte Carlo run draws its own bias, ``N(0, std^2)`` per
axis) defaults, for a scenario that names a preset, to the figures below.

| preset | part (datasheet) | gyro noise density | accel noise density | turn-on bias std (gyro / accel) |
|---|---|---|---|---|
| ``consumer`` | Bosch BMI088 | 0.014 deg/s/sqrt(Hz) = 2.44e-4 rad/s/sqrt(Hz) | 175 ug/sqrt(Hz) = 1.72e-3 m/s^2/sqrt(Hz) | zero-rate offset 1 deg/s = 1.75e-2 rad/s / zero-g offset 20 mg = 0.196 m/s^2 (datasheet typical, taken as 1 sigma) |
| ``tactical`` | Analog Devices ADIS16495 (ARW 0.12 deg/sqrt(h), VRW 0.008 m/s/sqrt(h)) | 3.5e-5 rad/s/sqrt(Hz) | 1.3e-4 m/s^2/sqrt(Hz) | 0.02 deg/s = 3.5e-4 rad/s / 1 mg = 9.8e-3 m/s^2 (assumed, of the grade's order; factory-calibrated part) |
"""

from __future__ import annotations

import dataclasses
import math

from .sensors import ImuNoise

DEG = math.pi / 180.0
UG = 9.81e-6

PRESETS: dict[str, ImuNoise] = {
    "consumer": ImuNoise(gyro_density=0.014 * DEG, accel_density=175 * UG, gyro_bias_rw=1e-4, accel_bias_rw=1e-3),
    "tactical": ImuNoise(
        gyro_density=0.12 * DEG / 60.0, accel_density=0.008 / 60.0, gyro_bias_rw=2e-6, accel_bias_rw=2e-5
    ),
}

#: per-run turn-on bias standard deviations per axis (gyro [rad/s], accel [m/s^2]) of each preset
TURN_ON_BIAS_STD: dict[str, tuple[float, float]] = {
    "consumer": (1.0 * DEG, 20e3 * UG),
    "tactical": (0.02 * DEG, 1e3 * UG),
}


def preset(
    name: str,
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0),
    accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0),
    *,
    turn_on: bool = False,
) -> ImuNoise:
    """A preset with the given constant turn-on biases; ``turn_on=True`` also sets the preset's per-run
    turn-on bias spread (:data:`TURN_ON_BIAS_STD`), which scenario files naming a preset get by default."""
    try:
        base = PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown IMU preset {name!r}; known: {', '.join(PRESETS)}") from None
    out = dataclasses.replace(base, gyro_bias=gyro_bias, accel_bias=accel_bias)
    if turn_on:
        g, a = TURN_ON_BIAS_STD[name]
        out = dataclasses.replace(out, gyro_bias_std=g, accel_bias_std=a)
    return out
