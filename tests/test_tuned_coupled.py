"""``tuned_gains("coupled")`` on the cases issue 26 found it failing: a rolling, heaving ship deck under a descending,
circling UAV, and a level rover turning on a curve with speed changes, consumer-grade noise (gyro 0.003 rad/s and
accelerometer 0.03 m/s^2 per sample at 200 Hz, bearing 0.3 deg, normal 0.5 deg, 30 Hz vision), 90 s, from a
moderate (15 deg / 0.8 m) and a large (80 deg / 4.5 m) initial error.  The fixed Kalman-Bucy attitude gain of the
tilt (``k_R`` ~ 0.1 rad/s) let the attitude error grow (15 -> 42 deg in 5 s on the deck) and, with biases, the yaw
lag a yaw-rate bias the yaw state did not model; the normal's gain from ``P_att`` (``kalman_attitude``, the yaw
variance the Riccati's) and the yaw-rate bias state fix both.  Measured (seeds 0-3, second-half RMSE): see the
bounds' comments.  The earlier configuration is run too, to show the failure these guard against."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from relnav.observers.offline import run_offline
from relnav.observers.params import ObserverParams
from relnav.sim.sensors import ImuNoise, SensorConfig, simulate
from relnav.sim.trajectory import BodyMotion, Signal
from relnav.tuning import tuned_gains

DEG = math.pi / 180.0
RATE, VISION = 200.0, 30.0
GYRO, ACCEL = 0.003 / math.sqrt(RATE), 0.03 / math.sqrt(RATE)  # densities of the per-sample figures
BEARING, NORMAL = 0.3 * DEG, 0.5 * DEG
T = 90.0

CASES = {
    # a rolling, heaving, slowly yawing deck making way; the UAV follows it, circling and descending
    "ship": (
        BodyMotion(
            p0=(0.0, 0.0, -14.0),
            v0=(2.0, 0.3, 0.1),
            circle_radius=6.0,
            circle_rate=0.35,
            circle_radius_rate=-0.03,
            yaw=Signal(amp=(0.3,), freq=(0.2,), phase=(0.0,)),
        ),
        BodyMotion(
            v0=(2.0, 0.3, 0.0),
            roll=Signal(amp=(0.12, 0.04), freq=(0.55, 1.1), phase=(0.3, 1.0)),
            pitch=Signal(amp=(0.05,), freq=(0.4,), phase=(0.7,)),
            osc_z=Signal(amp=(0.6,), freq=(0.5,), phase=(0.2,)),
            yaw=Signal(amp=(0.05,), freq=(0.1,), phase=(0.0,)),
        ),
    ),
    # a level rover on a curve with speed changes; the UAV circles above with its heading held
    "rover": (
        BodyMotion(
            p0=(1.0, -2.0, -6.0), circle_radius=3.0, circle_rate=0.4, yaw=Signal(amp=(0.5,), freq=(0.1,), phase=(0.0,))
        ),
        BodyMotion(
            circle_radius=8.0,
            circle_rate=0.25,
            yaw_follows_velocity=True,
            osc_x=Signal(amp=(1.5,), freq=(0.3,), phase=(0.0,)),
            osc_y=Signal(amp=(1.0,), freq=(0.17,), phase=(1.0,)),
        ),
    ),
}


def _sensors(bias: bool, seed: int) -> SensorConfig:
    rng = np.random.default_rng(seed + 77)

    def imu() -> ImuNoise:
        if not bias:
            return ImuNoise(gyro_density=GYRO, accel_density=ACCEL)
        return ImuNoise(
            gyro_density=GYRO,
            accel_density=ACCEL,
            gyro_bias=tuple(rng.normal(0.0, 0.01, 3)),
            accel_bias=tuple(rng.normal(0.0, 0.1, 3)),
            gyro_bias_rw=1e-4,
            accel_bias_rw=1e-3,
        )

    return SensorConfig(
        imu_rate=RATE, vision_rate=VISION, uav_imu=imu(), target_imu=imu(), bearing_noise=BEARING, normal_noise=NORMAL
    )


@functools.lru_cache(maxsize=None)
def _rmse(case: str, bias: bool, init: str, seed: int, earlier: bool = False) -> tuple[float, float]:
    uav, pad = CASES[case]
    d = simulate(uav, pad, T, _sensors(bias, seed), seed)
    g = tuned_gains(
        "coupled",
        gyro_noise=GYRO,
        accel_noise=ACCEL,
        bearing_noise=BEARING,
        normal_noise=NORMAL,
        vision_rate=VISION,
        estimate_bias=bias,
    )
    if earlier:  # the configuration tuned_gains returned before issue 26
        g.update(kalman_attitude=False, yaw_rate_bias_state=False)
    rng = np.random.default_rng(seed)
    ang, dist = (15.0, 0.8) if init == "moderate" else (80.0, 4.5)
    axis, dirn = rng.normal(size=3), rng.normal(size=3)
    R0 = d.R[0] @ Rotation.from_rotvec(axis / np.linalg.norm(axis) * ang * DEG).as_matrix()
    xi0 = d.xi[0] + dist * dirn / np.linalg.norm(dirn)
    h = run_offline(
        ObserverParams.coupled_default(**g),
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
        v0=d.v[0] + 0.3 * rng.normal(size=3),
        record_every=10,
    )
    k = np.minimum(np.searchsorted(d.t, h.t), len(d.t) - 1)
    E = np.einsum("nji,njk->nik", h.R, d.R[k])
    att = np.degrees(np.arccos(np.clip((np.trace(E, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)))
    pos = np.linalg.norm(h.xi - d.xi[k], axis=-1)
    m = h.t >= T / 2
    assert np.all(np.isfinite(h.R)) and np.all(np.isfinite(h.xi))
    return float(np.sqrt(np.mean(att[m] ** 2))), float(np.sqrt(np.mean(pos[m] ** 2)))


@pytest.mark.parametrize("init", ["moderate", "large"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_converges_without_biases(case, init):
    """No biases: within 2 deg / 0.5 m on every seed (measured seeds 0-5: ship 0.09-0.28 deg / 0.09-0.13 m,
    rover 0.13-1.15 deg / 0.11-0.38 m)."""
    for seed in range(3):
        att, pos = _rmse(case, False, init, seed)
        assert att < 2.0 and pos < 0.5, (case, init, seed, att, pos)


@pytest.mark.parametrize("init", ["moderate", "large"])
def test_ship_deck_holds_with_biases(init):
    """Consumer-grade biases (0.01 rad/s, 0.1 m/s^2 per axis) and random walks, estimated, on the rolling deck:
    within 1.5 deg / 1 m, the robustness benchmark's divergence bound (measured on 0.4.3, seeds 0-2: 0.43-1.26 deg,
    0.23-0.89 m with tuned_gains' vision gates, the default since 0.4.3; 0.43-1.07 deg, 0.23-0.75 m without them;
    the gates cost up to 0.14 m here from the 80 deg start, and halve the coupled observer's divergences on the
    bank's development draws, docs/robustness.md)."""
    for seed in range(3):
        att, pos = _rmse("ship", True, init, seed)
        assert att < 1.5 and pos < 1.0, (init, seed, att, pos)


@pytest.mark.parametrize("init", ["moderate", "large"])
def test_rover_with_biases_mostly_holds(init):
    """The level rover with biases: its yaw comes only from the horizontal acceleration, which trades with the
    accelerometer biases, and from a large yaw error it does not always converge.  Measured seeds 0-5:
    moderate 0.89-1.23 deg on four, 3.2 and 8.0 deg on two; large 1.06-3.76 deg on four, 74 and 86 deg on two
    (seeds 0 and 4: a known shortfall, docs/robustness.md).  Asserted: at least four of six within 4 deg / 1.5 m."""
    ok = sum(a < 4.0 and p < 1.5 for a, p in (_rmse("rover", True, init, seed) for seed in range(6)))
    assert ok >= 4, ok


def test_the_earlier_configuration_failed_there():
    """The guarded failure: the fixed attitude gain without the yaw-rate bias state (measured on seed 3: ship
    15.6 / 54 deg without biases, rover 82 deg without and 22 / 129 deg with)."""
    worst = max(_rmse(case, bias, "moderate", 3, earlier=True)[0] for case in CASES for bias in (False, True))
    assert worst > 10.0
