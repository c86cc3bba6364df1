"""The relative-state estimators compared in the loop, behind one small interface.

``relnav``/``cascade``/``coupled``: the streaming observers (``add_imu_uav``, ``add_imu_target``, late
``add_vision``, ``estimate_at(now)``, ``status.valid``) exactly as on a vehicle; ``ekf``: the multiplicative
EKF baseline (:class:`relnav.baselines.EKF`: one ``add_imu`` with both IMUs, so the platform sample is the
latest one received, held; late vision fused at the latest time, as that class does); ``truth``: oracle
feedback of the true relative state at the control time.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np

Array = np.ndarray
ESTIMATORS = ("relnav", "cascade", "coupled", "ekf", "lte", "lte-static", "truth")


class Estimator:
    """Interface: samples in (at their arrival), ``estimate(t)`` -> ``(R, xi, v, valid)`` or None."""

    name = "base"

    def add_uav(self, t: float, omega: Array, acc: Array) -> None: ...

    def add_target(self, t: float, omega: Array, acc: Array) -> None: ...

    def add_onboard(self, t: float, Q_hat: Array, acc_B: Array, v_ned: Array | None = None) -> None:
        """The onboard attitude filter's attitude with the body specific force (the vehicle's NED acceleration)
        and its NED velocity: used by estimators built on the vehicle's own navigation (``lte``)."""

    def add_range(self, t: float, range_m: float, sigma: float) -> None:
        """A downward rangefinder reading (along the body z axis) [m] with its sigma."""

    def onboard_attitude(self, Q_hat: Array) -> None:
        """The onboard attitude at the control instant."""

    def add_vision(
        self,
        t: float,
        bearing: Array | None,
        normal: Array | None,
        range_m: float | None = None,
        range_sigma: float | None = None,
        bearing_cov: Array | None = None,
        normal_cov: Array | None = None,
    ) -> None: ...

    def estimate(self, t: float) -> tuple[Array | None, Array, Array, bool] | None:  # pragma: no cover
        """``(R, xi, v, valid)`` at ``t``; ``R`` is None for an estimator without a relative attitude."""
        raise NotImplementedError


class StreamingEstimator(Estimator):
    """A :class:`relnav.CascadeObserver` or :class:`relnav.CoupledObserver`."""

    def __init__(
        self, which: str, gains: dict[str, Any], R0: Array, xi0: Array, v0: Array, options: dict[str, Any] | None = None
    ) -> None:
        from .. import CascadeObserver, CoupledObserver

        cls = CoupledObserver if which == "coupled" else CascadeObserver
        opts = {"max_delay": 0.4, **(options or {})}
        self.obs = cls(R0=R0, xi0=xi0, v0=v0, **opts, **gains)
        self.name = which

    def add_uav(self, t: float, omega: Array, acc: Array) -> None:
        self.obs.add_imu_uav(t, omega, acc)

    def add_target(self, t: float, omega: Array, acc: Array) -> None:
        self.obs.add_imu_target(t, omega, acc)

    def add_vision(
        self,
        t: float,
        bearing: Array | None,
        normal: Array | None,
        range_m: float | None = None,
        range_sigma: float | None = None,
        bearing_cov: Array | None = None,
        normal_cov: Array | None = None,
    ) -> None:
        self.obs.add_vision(
            t,
            bearing,
            normal,
            range=range_m,
            range_sigma=range_sigma,
            bearing_cov=None if bearing is None else bearing_cov,
            normal_cov=None if normal is None else normal_cov,
        )

    def estimate(self, t: float) -> tuple[Array, Array, Array, bool] | None:
        st = self.obs.status
        if math.isnan(st.t_horizon):
            return None
        e = self.obs.estimate_at(max(t, st.t_horizon))
        return e.R, e.xi, e.v, st.valid


class EKFEstimator(Estimator):
    """The EKF baseline; ``valid`` = a bearing fused within ``valid_timeout`` s (as the observers' status)."""

    name = "ekf"

    def __init__(
        self,
        sensors: Any,
        R0: Array,
        xi0: Array,
        v0: Array,
        initial_std: tuple[float, float, float],
        valid_timeout: float = 2.0,
        **overrides: Any,
    ) -> None:
        from ..baselines import EKF

        self.ekf = EKF(R0=R0, xi0=xi0, v0=v0, sensors=sensors, initial=initial_std, **overrides)
        self._tgt: tuple[Array, Array] | None = None
        self._pending: list[tuple[float, Array, Array]] = []
        self._t_bearing = -math.inf
        self._t_uav = -math.inf
        self.valid_timeout = valid_timeout

    def add_uav(self, t: float, omega: Array, acc: Array) -> None:
        if self._tgt is None:
            self._pending.append((t, omega, acc))
            return
        self.ekf.add_imu(t, omega, acc, *self._tgt)
        self._t_uav = t

    def add_target(self, t: float, omega: Array, acc: Array) -> None:
        first = self._tgt is None
        self._tgt = (omega, acc)
        if first:
            for s in self._pending:
                if s[0] >= t:
                    self.add_uav(*s)
            self._pending.clear()

    def add_vision(
        self,
        t: float,
        bearing: Array | None,
        normal: Array | None,
        range_m: float | None = None,
        range_sigma: float | None = None,
        bearing_cov: Array | None = None,
        normal_cov: Array | None = None,
    ) -> None:
        # the baseline EKF has no range measurement model and fixed vision noise: a range and the frame's
        # covariances are ignored (bearing and normal only)
        if self._tgt is None or t > self._t_uav:
            return
        self.ekf.add_vision(t, bearing, normal)
        if bearing is not None:
            self._t_bearing = self._t_uav

    def estimate(self, t: float) -> tuple[Array, Array, Array, bool] | None:
        if self._t_uav == -math.inf:
            return None
        s = self.ekf.state
        return s.R, s.xi, s.v, (t - self._t_bearing) <= self.valid_timeout


class TruthEstimator(Estimator):
    """Oracle feedback: the true relative state at the control time."""

    name = "truth"

    def __init__(self, truth: Callable[[], tuple[Array, Array, Array]]) -> None:
        self._truth = truth

    def estimate(self, t: float) -> tuple[Array, Array, Array, bool] | None:
        R, xi, v = self._truth()
        return R, xi, v, True


def ekf_sensors(
    uav_noise: Any, target_noise: Any, bearing_noise: float, normal_noise: float, p_BC: tuple[float, float, float]
) -> Any:
    """The noise figures the EKF's tuning rule reads (``EKFParams.from_sensors``)."""
    return SimpleNamespace(
        uav_imu=uav_noise, target_imu=target_noise, bearing_noise=bearing_noise, normal_noise=normal_noise, p_BC=p_BC
    )


__all__ = ["ESTIMATORS", "EKFEstimator", "Estimator", "StreamingEstimator", "TruthEstimator", "ekf_sensors"]
