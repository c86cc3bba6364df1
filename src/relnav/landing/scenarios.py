"""Landing scenarios: built-ins (``ship-ss4``, ``ship-ss5``, ``truck``, ``truck-braking``, ``rover-turning``) and
TOML files.

A scenario fixes the deck motion, the vehicle, the wind, the sensors in the loop, the initial condition and
the estimate's initial error distribution, the guidance parameters, the observer that ``--estimator relnav``
means, its gains, the time limit, the number of runs and the seed.  Frequencies of :class:`Signal` are in
rad/s (``amp sin(freq t + phase)``) as in ``relnav.sim``; the built-ins state theirs in Hz below.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import check_table, check_unknown_keys, unknown_keys
from ..errors import ConfigError
from ..filecheck import read_toml, require_shallow
from ..sim.scenarios import build_from_table as _build
from ..sim.trajectory import Signal
from .deck import DeckMotion, Maneuver, Vibration
from .guidance import GuidanceParams
from .vehicle import VehicleParams, Wind

TWO_PI = 2.0 * math.pi
DEG = math.pi / 180.0


@dataclass(frozen=True)
class LandingSensors:
    """Sensors in the loop.

    ``imu_rate``: physics, UAV IMU and onboard attitude filter [Hz]; ``estimator_rate``: IMU samples given to the
    relative estimator (block means of the IMU samples) [Hz]; ``control_rate``: outer guidance loop, which asks
    the estimator for ``estimate_at(now)`` [Hz]; ``vision_rate`` [Hz].  ``uav_imu``/``target_imu`` name
    presets of :mod:`relnav.sim.noise`; turn-on biases are drawn per run with ``gyro_bias_std`` [rad/s] and
    ``accel_bias_std`` [m/s^2] per axis (default 0.06 deg/s: a consumer gyro calibrated at rest before take-off;
    the relative yaw drifts with it, see the docs).  The camera sits at ``p_BC`` (B), its optical axis tilted forward by
    ``camera_tilt_deg`` from the body z axis, a cone of half-angle ``fov_half_deg``: the bearing to the pad centre
    is measured when the centre is in view and the range is within ``[min_range, max_range]``; the normal also
    needs the whole pad (``pad_size`` across) or its centre marker (``inner_marker``) in view and a range below
    ``normal_max_range``.
    ``vision_latency`` (min, max) [s] of arrival after capture, ``dropout_rate`` of lost frames,
    ``target_link_delay`` [s] of the platform IMU's radio link.
    """

    imu_rate: float = 200.0
    estimator_rate: float = 100.0
    control_rate: float = 50.0
    vision_rate: float = 30.0
    uav_imu: str = "consumer"
    target_imu: str = "consumer"
    gyro_bias_std: float = 0.001
    accel_bias_std: float = 0.02
    bearing_noise: float = 0.003
    normal_noise: float = 0.01
    normal_max_range: float = 10.0
    max_range: float = 40.0
    min_range: float = 0.3
    fov_half_deg: float = 50.0
    camera_tilt_deg: float = 10.0
    p_BC: tuple[float, float, float] = (0.1, 0.0, 0.1)
    pad_size: float = 1.5
    #: side of the pad's nested centre marker [m] (0: none); below ``normal_max_range`` the normal is measured
    #: when the whole pad or the whole centre marker is in view (close to the deck the pad overfills the image)
    inner_marker: float = 0.4
    vision_latency: tuple[float, float] = (0.03, 0.06)
    dropout_rate: float = 0.05
    target_link_delay: float = 0.02
    #: relative std of the camera-to-pad range of a pad pose (measured with the normal, i.e. when the pad or its
    #: centre marker is in view); 0: no range (bearing-only); fused with ``add_vision(..., range=, range_sigma=)``
    range_noise: float = 0.02
    #: downward rangefinder (``--estimator lte``): along the body z axis to the deck plane at ``rangefinder_rate``
    #: [Hz], noise ``rangefinder_noise`` [m] + ``rangefinder_rel_noise`` of the range, a fraction
    #: ``rangefinder_dropout`` of readings lost, none beyond ``rangefinder_max`` [m]
    rangefinder_rate: float = 50.0
    rangefinder_noise: float = 0.02
    rangefinder_rel_noise: float = 0.005
    rangefinder_dropout: float = 0.05
    rangefinder_max: float = 30.0
    #: attitude of the vehicle's GNSS-aided navigation filter as ``--estimator lte`` gets it (PX4: EKF2): tilt
    #: and heading errors [deg RMS], Gauss-Markov with time constant ``nav_error_tau`` [s]
    #: ``--images``: a frame's normal (and pose range) is used up to this measured range [m] and normal sigma
    #: [deg] (inf: always, the default).  An ablation (docs/landing.md): with the short image side forward,
    #: 8 m made ship-ss4 image runs 8 and 10 of seed 0 land; the long side forward and the pitch-limited
    #: approach land them without it.  (Run 0 with 8 m "not finishing" was the renderer drawing the pad seen
    #: edge-on, half behind the camera, over the whole image per pixel, now windowed.)
    image_normal_max_range: float = math.inf
    image_normal_max_sigma_deg: float = math.inf
    #: ``--images``: the image's long side (640 px) along the body x axis, the approach's direction (the
    #: rendered camera only; the synthetic model's 50 deg cone fits in the image either way).  False: the
    #: short side forward, as before issue 30's second round (ship-ss4 image runs 0, 8, 10 of seed 0 lost the
    #: pad off the short side while leaning into the approach; docs/landing.md)
    image_long_side_forward: bool = True
    nav_tilt_error_deg: float = 0.3
    nav_heading_error_deg: float = 2.0
    nav_error_tau: float = 20.0

    def __post_init__(self) -> None:
        from ..sim.noise import PRESETS

        object.__setattr__(self, "p_BC", tuple(float(x) for x in self.p_BC))
        object.__setattr__(self, "vision_latency", tuple(float(x) for x in self.vision_latency))
        for name in ("imu_rate", "estimator_rate", "control_rate", "vision_rate", "pad_size", "max_range"):
            if not getattr(self, name) > 0:
                raise ValueError(f"sensors.{name} must be > 0")
        for name in ("imu_rate", "estimator_rate", "control_rate"):
            r = self.imu_rate / getattr(self, name)
            if abs(r - round(r)) > 1e-9:
                raise ValueError(f"sensors.{name} must divide imu_rate")
        if self.vision_rate > self.imu_rate:
            raise ValueError("sensors.vision_rate must not exceed imu_rate")
        for name in ("uav_imu", "target_imu"):
            if getattr(self, name) not in PRESETS:
                raise ValueError(
                    f"sensors.{name}: unknown IMU preset {getattr(self, name)!r} (known: {', '.join(PRESETS)})"
                )
        if (
            len(self.p_BC) != 3
            or len(self.vision_latency) != 2
            or self.vision_latency[0] < 0
            or self.vision_latency[1] < self.vision_latency[0]
        ):
            raise ValueError("sensors.p_BC needs 3 values, vision_latency (min, max) with 0 <= min <= max")
        if not 0 <= self.dropout_rate < 1 or self.target_link_delay < 0:
            raise ValueError("sensors.dropout_rate in [0, 1), target_link_delay >= 0")
        if not 0 < self.fov_half_deg < 90:
            raise ValueError("sensors.fov_half_deg must be in (0, 90)")
        for name in (
            "gyro_bias_std",
            "accel_bias_std",
            "bearing_noise",
            "normal_noise",
            "min_range",
            "range_noise",
            "rangefinder_noise",
            "rangefinder_rel_noise",
            "nav_tilt_error_deg",
            "nav_heading_error_deg",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"sensors.{name} must be >= 0")
        if not (self.rangefinder_rate > 0 and self.rangefinder_max > 0 and 0 <= self.rangefinder_dropout < 1):
            raise ValueError("sensors: rangefinder_rate and rangefinder_max > 0, rangefinder_dropout in [0, 1)")
        if not (self.image_normal_max_range > 0 and self.image_normal_max_sigma_deg > 0):
            raise ValueError("sensors.image_normal_max_range and image_normal_max_sigma_deg must be > 0")
        if not self.nav_error_tau > 0:
            raise ValueError("sensors.nav_error_tau must be > 0")
        if self.rangefinder_rate > self.imu_rate:
            raise ValueError("sensors.rangefinder_rate must not exceed imu_rate")


@dataclass(frozen=True)
class InitialCondition:
    """Where a run starts and how wrong the estimate is then.

    ``position`` of the UAV relative to the pad centre in the deck's level heading frame (x along the deck
    heading, z down) [m], with per-axis spread ``position_std``; relative velocity spread ``velocity_std`` [m/s]
    (the UAV flies along with the deck, trimmed).  The initial estimate (a hand-over from GNSS-grade relative
    navigation) errs by ``attitude_std_deg`` per axis, ``xi_std`` [m] and ``v_std`` [m/s] per axis; the onboard
    attitude filter starts ``filter_tilt_std_deg`` off per tilt axis.
    """

    position: tuple[float, float, float] = (-8.0, 0.0, -7.0)
    position_std: tuple[float, float, float] = (1.0, 1.0, 0.5)
    velocity_std: float = 0.3
    attitude_std_deg: float = 5.0
    xi_std: float = 1.0
    v_std: float = 0.3
    filter_tilt_std_deg: float = 1.0
    #: level the hand-over relative attitude with both IMUs' first specific forces before the first normal
    #: (``R a_B = a_T`` for two unaccelerated bodies: the tilt part of ``R`` is observable at once, the heading
    #: part is not).  The default since issue 30's third round: every ship-ss4 vector failure of the
    #: development campaigns (seed 100, runs 5 and 44: 19 and 10 deg of hand-over error) was the estimate
    #: running off on ``g sin(error)`` before the first normal; false: the earlier results' hand-over
    level_handover: bool = True
    #: the platform's specific force is averaged over this window [s] for the levelling (the deck's motion and
    #: vibration are stationary over it, so it stands for the window before the hand-over): a single 10 ms block
    #: on the truck's 3-12 Hz road vibration is tens of degrees off the vertical (20-122 deg on development
    #: seed 100) and tilted the hand-over instead of levelling it
    level_window: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", tuple(float(x) for x in self.position))
        object.__setattr__(self, "position_std", tuple(float(x) for x in self.position_std))
        if len(self.position) != 3 or len(self.position_std) != 3:
            raise ValueError("initial.position and position_std need 3 values")
        if (
            min(self.position_std) < 0
            or min(self.velocity_std, self.attitude_std_deg, self.xi_std, self.v_std, self.filter_tilt_std_deg) < 0
        ):
            raise ValueError("initial spreads must be >= 0")
        if not self.level_window > 0:
            raise ValueError("initial.level_window must be > 0")


@dataclass(frozen=True)
class LandingScenario:
    """Everything one landing campaign needs."""

    name: str
    description: str = ""
    deck: DeckMotion = field(default_factory=DeckMotion)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    wind: Wind = field(default_factory=Wind)
    sensors: LandingSensors = field(default_factory=LandingSensors)
    initial: InitialCondition = field(default_factory=InitialCondition)
    guidance: GuidanceParams = field(default_factory=GuidanceParams)
    #: the observer ``--estimator relnav`` means
    observer: str = "cascade"
    #: ObserverParams overrides of the relnav observers (p_BC defaults to the camera's)
    gains: dict[str, Any] = field(default_factory=dict)
    #: keyword options of the streaming observer (``valid_position_sigma``, ``valid_timeout``, ``max_delay``...);
    #: with LANDING_GAINS the Riccati P of the position is ~3 m "one sigma" (not a calibrated covariance), so
    #: ``valid`` is relaxed to 10 m and the controller relies on the bearing freshness and its lateral gate
    observer_options: dict[str, Any] = field(default_factory=lambda: {"valid_position_sigma": 10.0})
    #: EKFParams overrides of ``--estimator ekf`` (its noise figures otherwise come from the sensors by its
    #: one tuning rule, which knows white noise only)
    ekf: dict[str, Any] = field(default_factory=dict)
    #: LTEParams overrides of ``--estimator lte`` (PX4-structure landing target estimator, :mod:`.lte`)
    lte: dict[str, Any] = field(default_factory=dict)
    time_limit: float = 60.0
    runs: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        if self.observer not in ("cascade", "coupled"):
            raise ConfigError(f"must be 'cascade' or 'coupled', got {self.observer!r}", where="observer")
        if not self.time_limit > 0:
            raise ConfigError("must be > 0", where="time_limit")
        if self.runs < 1:
            raise ConfigError("must be >= 1", where="runs")
        self.observer_params("cascade")  # validates the gains
        self.lte_params()  # validates the lte table

    def lte_params(self, mode: str | None = None) -> Any:
        """The :class:`.lte.LTEParams` of this scenario (``mode`` overrides the table's)."""
        from .lte import LTEParams

        kw = dict(self.lte)
        if mode is not None:
            kw["mode"] = mode
        try:
            return LTEParams(**kw)
        except (TypeError, ValueError) as e:
            raise ConfigError(str(e), where="lte") from None

    def observer_params(self, which: str) -> Any:
        from ..observers.params import ObserverParams

        base = ObserverParams.coupled_default if which == "coupled" else ObserverParams.cascade
        g = dict(self.gains)
        g.setdefault("p_BC", self.sensors.p_BC)
        try:
            return base(**g)
        except ValueError as e:
            raise ConfigError(str(e), where="gains") from None

    def to_dict(self) -> dict[str, Any]:
        return _plain(self)


def _plain(x: Any) -> Any:
    if dataclasses.is_dataclass(x):
        return {f.name: _plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, (tuple, list)):
        return [_plain(v) for v in x]
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


def _sig(amp_hz: list[tuple[float, float]], offset: float = 0.0, rate: float = 0.0) -> Signal:
    """A Signal from (amplitude, frequency in Hz) pairs."""
    return Signal(offset=offset, rate=rate, amp=tuple(a for a, _ in amp_hz), freq=tuple(TWO_PI * f for _, f in amp_hz))


# ------------------------------------------------------------------------------------------ built-ins

#: relnav observer gains for landing without a measured range (kept for comparison, ``[gains]`` in a TOML file):
#: constant ``S`` with a large velocity process noise; ``D`` and ``k_R`` stay the paper's.  Ship-ss4, 100 runs,
#: bearing-only: 75 % success, position p95 0.75 m (docs/landing.md).
LANDING_GAINS: dict[str, Any] = {"gamma_rule": False, "s_v": 0.5, "s_xi": 0.001}


def tuned_landing_gains(observer: str, sensors: "LandingSensors | None" = None) -> dict[str, Any]:
    """The built-in scenarios' relnav gains: :func:`relnav.tuned_gains` from the sensors' own figures (the IMU
    preset's white-noise densities, the camera's bearing and normal noise, its rate), so that ``P`` is a
    covariance and a measured range is weighed correctly."""
    from ..sim.noise import PRESETS
    from ..tuning import tuned_gains

    sn = sensors if sensors is not None else LandingSensors()
    imu = PRESETS[sn.uav_imu]
    # the cascade keeps the paper's fixed attitude gain here: with the gain from P_att (kalman_attitude) the tilt
    # variance is smaller and the normal's consistency check in status.valid trips more often on the rolling deck
    # with unmodelled biases (ship-ss4, 100 runs, seed 0: 97 % success and 0.44 wave-offs per run, against 99 %
    # and 0.04)
    out = tuned_gains(
        observer,
        gyro_noise=imu.gyro_density,
        accel_noise=imu.accel_density,
        bearing_noise=sn.bearing_noise,
        normal_noise=sn.normal_noise,
        vision_rate=sn.vision_rate,
        **({"kalman_attitude": False} if observer == "cascade" else {}),
    )
    # a landing measures the range (the pad pose), which observes the (range, accelerometer bias) mode that the
    # cascade's compensated pseudo-linear output guards on long runs; here the output linearised near convergence
    # is the more accurate (ship-ss4, 20 runs, seed 0: 100 % success, position p50 0.13 m; 85 % and 0.22 m with
    # the compensated pseudo-linear output)
    out.pop("linearize_deg", None)
    out.pop("D", None)
    out.pop("kalman_attitude", None)
    # the landing figures were measured without the vision gates (tuned_gains' default since 0.4.3): kept so until
    # the loop is re-measured with them
    out["gating"] = False
    return out


#: EKF noise figures inflated (same rule for every scenario) to cover the unmodelled biases, lever-arm
#: residuals and late vision; with the white-noise densities alone it diverges in the loop
EKF_TUNING: dict[str, Any] = {
    "gyro_B": 0.005,
    "gyro_T": 0.005,
    "accel_B": 0.2,
    "accel_T": 0.2,
    "bearing_std": 0.01,
    "normal_std": 0.03,
}

BUILTIN: dict[str, LandingScenario] = {
    "ship-ss4": LandingScenario(
        name="ship-ss4",
        description="Ship in sea state 4 at 5 m/s with slow heading changes (+-5 deg, 90 s period); deck roll "
        "+-5 deg, pitch +-2 deg, heave +-0.8 m as sums of sinusoids in 0.05-0.2 Hz; the ship's IMU "
        "15 m forward of and 2 m above the pad (lever arm transferred on board); a 1.8 m/s wind with "
        "gusts; consumer IMUs; cascade observer.",
        deck=DeckMotion(
            speed=5.0,
            heading=_sig([(5 * DEG, 1 / 90)]),
            roll=_sig([(3.0 * DEG, 0.08), (1.5 * DEG, 0.12), (0.5 * DEG, 0.18)]),
            pitch=_sig([(1.2 * DEG, 0.10), (0.8 * DEG, 0.15)]),
            heave=_sig([(0.5, 0.07), (0.3, 0.13)]),
            sway=_sig([(0.3, 0.06)]),
            imu_position=(15.0, 0.0, -2.0),
            deck_size=(20.0, 14.0),
        ),
        wind=Wind(mean=(1.0, 1.5, 0.0), gust_std=0.8, gust_tau=2.0),
        observer="cascade",
        gains=tuned_landing_gains("cascade"),
        ekf=EKF_TUNING,
    ),
    "ship-ss5": LandingScenario(
        name="ship-ss5",
        description="Ship in sea state 5 at 5 m/s, heading +-5 deg (90 s period); deck roll +-8 deg, pitch "
        "+-3 deg, heave +-1.5 m as sums of sinusoids with 8-20 s periods; the ship's IMU 15 m forward of and 2 m "
        "above the pad; a 3 m/s wind with 1.2 m/s gusts; consumer IMUs; cascade observer.",
        deck=DeckMotion(
            speed=5.0,
            heading=_sig([(5 * DEG, 1 / 90)]),
            roll=_sig([(5.0 * DEG, 1 / 12), (2.2 * DEG, 1 / 9), (0.8 * DEG, 1 / 8)]),
            pitch=_sig([(1.8 * DEG, 1 / 10), (1.2 * DEG, 1 / 14)]),
            heave=_sig([(0.9, 1 / 11), (0.6, 1 / 17)]),
            sway=_sig([(0.5, 1 / 20)]),
            imu_position=(15.0, 0.0, -2.0),
            deck_size=(20.0, 14.0),
        ),
        wind=Wind(mean=(1.8, 2.4, 0.0), gust_std=1.2, gust_tau=2.0),
        observer="cascade",
        gains=tuned_landing_gains("cascade"),
        ekf=EKF_TUNING,
    ),
    "truck": LandingScenario(
        name="truck",
        description="Truck driving straight at 10 m/s; road vibration (heave 2 mm RMS, roll/pitch 0.15 deg RMS "
        "in 3-12 Hz) plus body roll/pitch +-0.5 deg near 0.3-0.5 Hz; IMU under the pad; consumer "
        "IMUs; cascade observer.",
        deck=DeckMotion(
            speed=10.0,
            roll=_sig([(0.5 * DEG, 0.3)]),
            pitch=_sig([(0.5 * DEG, 0.45)]),
            heave=_sig([(0.01, 0.8)]),
            vibration=Vibration(heave_rms=0.002, roll_rms=0.15 * DEG, pitch_rms=0.15 * DEG, band=(3.0, 12.0)),
            imu_position=(0.0, 0.0, 0.3),
            deck_size=(8.0, 2.5),
        ),
        observer="cascade",
        gains=tuned_landing_gains("cascade"),
        ekf=EKF_TUNING,
    ),
    "truck-braking": LandingScenario(
        name="truck-braking",
        description="Truck at 15 m/s braking at up to 3 m/s^2 to 5 m/s, 4 s at 5 m/s and back to 15 m/s "
        "(start drawn in 4-20 s), two 3.5 m lane changes of 4 s (out and back, drawn in 0-40 s) with the deck "
        "yawing along its path; body roll/pitch and road vibration as on `truck`; consumer IMUs; cascade "
        "observer.",
        deck=DeckMotion(
            speed=15.0,
            roll=_sig([(0.5 * DEG, 0.3)]),
            pitch=_sig([(0.5 * DEG, 0.45)]),
            heave=_sig([(0.01, 0.8)]),
            vibration=Vibration(heave_rms=0.002, roll_rms=0.15 * DEG, pitch_rms=0.15 * DEG, band=(3.0, 12.0)),
            imu_position=(0.0, 0.0, 0.3),
            deck_size=(8.0, 2.5),
            maneuver=Maneuver(brake_by=10.0, brake_decel=3.0, brake_hold=4.0, brake_start=(4.0, 20.0), lane_changes=2),
        ),
        observer="cascade",
        gains=tuned_landing_gains("cascade"),
        ekf=EKF_TUNING,
    ),
    "rover-turning": LandingScenario(
        name="rover-turning",
        description="Ground rover at 3 m/s on a 15 m circle (yaw rate 0.2 rad/s, centripetal 0.6 m/s^2); "
        "terrain roll/pitch +-1 deg near 0.4-0.7 Hz, heave +-2 cm; consumer IMUs; coupled observer "
        "(recovers the yaw from the centripetal acceleration).",
        deck=DeckMotion(
            speed=3.0,
            heading=Signal(rate=0.2),
            roll=_sig([(1.0 * DEG, 0.4)]),
            pitch=_sig([(0.8 * DEG, 0.7)]),
            heave=_sig([(0.02, 0.5)]),
            vibration=Vibration(heave_rms=0.001, roll_rms=0.1 * DEG, pitch_rms=0.1 * DEG, band=(4.0, 10.0)),
            deck_size=(2.5, 2.0),
        ),
        initial=InitialCondition(position=(-6.0, 0.0, -6.0)),
        observer="coupled",
        gains=tuned_landing_gains("coupled"),
        ekf=EKF_TUNING,
    ),
}


def get_scenario(name_or_path: str) -> LandingScenario:
    """A built-in landing scenario by name, or one read from a TOML file."""
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path]
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return load_toml(p)
    raise ConfigError(
        f"unknown landing scenario {name_or_path!r}; built-in: {', '.join(BUILTIN)} (or a .toml file)", where="scenario"
    )


# ---------------------------------------------------------------------------------------- TOML loader


def load_toml(path: str | Path) -> LandingScenario:
    """Read a landing scenario.  ``base = "ship-ss4"`` starts from a built-in; tables ``[deck]`` (with
    ``[deck.roll]`` etc. as Signal tables: offset, rate, amp, freq [rad/s], phase; ``[deck.vibration]``),
    ``[vehicle]``, ``[wind]``, ``[sensors]``, ``[initial]``, ``[guidance]``, ``[gains]`` (ObserverParams
    fields).  Unknown keys and wrong types are :class:`ConfigError` naming the key."""
    from ..baselines.ekf import EKFParams
    from ..observers.params import ObserverParams
    from .lte import LTEParams

    p = Path(path)
    raw = read_toml(p, "landing scenario")
    require_shallow(raw, p, "landing scenario")
    check_unknown_keys(
        p,
        unknown_keys(
            LandingScenario,
            {k: v for k, v in raw.items() if k != "base"},
            tables={
                "gains": ObserverParams,
                "ekf": EKFParams,
                "lte": LTEParams,
                "observer_options": OBSERVER_OPTIONS,
            },
        ),
    )
    try:
        return scenario_from_dict(raw, default_name=p.stem)
    except ConfigError as e:
        raise ConfigError(str(e), where=str(p)) from None


#: the keys of a landing scenario's ``[observer_options]``
OBSERVER_OPTIONS = frozenset(
    {
        "valid_position_sigma",
        "valid_tilt_sigma_deg",
        "valid_timeout",
        "max_delay",
        "target_extrapolation",
        "held_accel_density",
        "held_rate_density",
        "yaw_info_min",
    }
)
#: their types (``target_extrapolation`` is checked by the observer: "hold" or "linear")
_OPTION_TYPES = {k: Any if k == "target_extrapolation" else float for k in OBSERVER_OPTIONS}


def scenario_from_dict(raw: dict[str, Any], default_name: str = "custom") -> LandingScenario:
    raw = dict(raw)
    base_name = raw.pop("base", None)
    if base_name is not None:
        if not isinstance(base_name, str) or base_name not in BUILTIN:
            raise ConfigError(f"unknown base scenario {base_name!r} (built-in: {', '.join(BUILTIN)})", where="base")
        merged = _merge(_plain(BUILTIN[base_name]), raw)
    else:
        merged = raw
    merged["name"] = raw.get("name", default_name)  # a file is its own scenario, also with a base
    from ..baselines.ekf import EKFParams
    from ..observers.params import ObserverParams

    merged["gains"] = check_table(merged.get("gains", {}), typing.get_type_hints(ObserverParams), "gains")
    merged["ekf"] = check_table(merged.get("ekf", {}), typing.get_type_hints(EKFParams), "ekf")
    from .lte import LTEParams

    merged["lte"] = check_table(merged.get("lte", {}), typing.get_type_hints(LTEParams), "lte")
    # checked, but kept as written (the streaming observer's own keyword checks follow)
    check_table(merged.get("observer_options", {}), _OPTION_TYPES, "observer_options")
    return _build(LandingScenario, merged, "")


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = (
            _merge(out[k], v)
            if isinstance(v, dict)
            and isinstance(out.get(k), dict)
            and k not in ("gains", "ekf", "lte", "observer_options")
            else v
        )
    return out


# ------------------------------------------------------------------------------------- bank decks

#: the built-in scenario each platform kind of the scenario bank starts from (deck size, IMU, observer)
BANK_BASE = {"ship": "ship-ss4", "truck": "truck", "rover": "rover-turning", "static": "ship-ss4"}


def bank_deck(
    seed: int, platform: str = "ship", base: str | None = None, time_limit: float = 60.0, offset: float = 20.0
) -> LandingScenario:
    """A landing scenario whose deck is the platform of :func:`relnav.sim.random_scenario` draw ``seed``
    (``platform`` forced; docs/scenario-bank.md): the built-in ``base`` (default :data:`BANK_BASE`) with
    ``deck.body`` = the draw's target motion, the platform IMU at the pad, and each run starting the motion at a
    time drawn in ``[0, offset]`` s.  Development seeds (``DEV_SEEDS``) for tuning, test seeds (>= 1,000,000)
    for reporting, as in the bank."""
    from ..sim import random_scenario

    sim_sc = random_scenario(seed, platform=platform, duration=time_limit + offset + 1.0)
    b = base if base is not None else BANK_BASE[platform]
    if b not in BUILTIN:
        raise ConfigError(f"unknown base scenario {b!r} (built-in: {', '.join(BUILTIN)})", where="base")
    sc = BUILTIN[b]
    deck = dataclasses.replace(
        sc.deck, body=sim_sc.target, body_time_offset=(0.0, float(offset)), imu_position=(0.0, 0.0, 0.0)
    )
    return dataclasses.replace(
        sc,
        name=f"bank-{platform}-{seed}",
        description=f"deck of {sim_sc.description.split(',')[0]} (relnav.sim.random_scenario({seed}, "
        f"platform={platform!r})) on the {b} scenario",
        deck=deck,
        time_limit=float(time_limit),
    )


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _diff_plain(x: Any, default: Any) -> Any:
    """Plain data of the dataclass ``x`` without the fields equal to ``default``'s."""
    if dataclasses.is_dataclass(x) and type(default) is type(x):
        out = {}
        for f in dataclasses.fields(x):
            a, b = getattr(x, f.name), getattr(default, f.name)
            if a != b:
                out[f.name] = _diff_plain(a, b)
        return out
    return _plain(x)


def _is_tables(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(e, dict) for e in v)


def _emit(d: dict[str, Any], path: list[str], lines: list[str]) -> None:
    """Key/value lines of ``d``, then its tables and arrays of tables (TOML's order)."""
    is_tables = _is_tables
    for k, v in d.items():
        if not isinstance(v, dict) and not is_tables(v):
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in d.items():
        sub = [*path, k]
        if isinstance(v, dict):
            lines += ["", f"[{'.'.join(sub)}]"]
            _emit(v, sub, lines)
        elif is_tables(v):
            for item in v:
                lines += ["", f"[[{'.'.join(sub)}]]"]
                _emit(item, sub, lines)


def bank_deck_toml(
    seed: int, platform: str = "ship", path: str | Path | None = None, base: str | None = None, **kw: Any
) -> str:
    """:func:`bank_deck` as a landing-scenario TOML file (``base = ...`` plus the ``[deck]`` that differs from
    it, the body motion as ``[deck.body]``); written to ``path`` when given.  ``relnav land --scenario FILE``
    reads it back to the same scenario."""
    sc = bank_deck(seed, platform, base=base, **kw)
    b = base if base is not None else BANK_BASE[platform]
    ref = BUILTIN[b]
    top = {"base": b, "name": sc.name, "description": sc.description, "time_limit": sc.time_limit}
    top["deck"] = _diff_plain(sc.deck, ref.deck)
    lines = [f"# relnav landing scenario {sc.name!r} (relnav.landing.scenarios.bank_deck_toml)", ""]
    _emit(top, [], lines)
    text = "\n".join(lines).rstrip() + "\n"
    if path is not None:
        Path(path).write_text(text)
    return text


__all__ = [
    "BANK_BASE",
    "BUILTIN",
    "bank_deck",
    "bank_deck_toml",
    "InitialCondition",
    "LandingScenario",
    "LandingSensors",
    "get_scenario",
    "load_toml",
    "scenario_from_dict",
]
