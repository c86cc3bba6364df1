"""IMU noise presets.

White-noise densities are datasheet figures (typical values, as printed in the datasheets named below);
bias random walks are not specified in these datasheets and are assumed values of the usual order for the
grade.  Turn-on biases are left to the scenario (``ImuNoise.gyro_bias`` / ``accel_bias``).

| preset | part (datasheet) | gyro noise density | accel noise density |
|---|---|---|---|
| ``consumer`` | Bosch BMI088 | 0.014 deg/s/sqrt(Hz) = 2.44e-4 rad/s/sqrt(Hz) | 175 ug/sqrt(Hz) = 1.72e-3 m/s^2/sqrt(Hz) |
| ``tactical`` | Analog Devices ADIS16495 (ARW 0.12 deg/sqrt(h), VRW 0.008 m/s/sqrt(h)) | 3.5e-5 rad/s/sqrt(Hz) | 1.3e-4 m/s^2/sqrt(Hz) |
"""

from __future__ import annotations

import math

from .sensors import ImuNoise

DEG = math.pi / 180.0
UG = 9.81e-6

PRESETS: dict[str, ImuNoise] = {
    "consumer": ImuNoise(gyro_density=0.014 * DEG, accel_density=175 * UG,
                         gyro_bias_rw=1e-4, accel_bias_rw=1e-3),
    "tactical": ImuNoise(gyro_density=0.12 * DEG / 60.0, accel_density=0.008 / 60.0,
                         gyro_bias_rw=2e-6, accel_bias_rw=2e-5),
}


def preset(name: str, gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0),
           accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> ImuNoise:
    """A preset with the given turn-on biases."""
    import dataclasses

    try:
        base = PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown IMU preset {name!r}; known: {', '.join(PRESETS)}") from None
    return dataclasses.replace(base, gyro_bias=gyro_bias, accel_bias=accel_bias)
