"""``relnav.tuned_gains`` (issue 11 item 4): the tilt gain is the steady-state Kalman-Bucy gain (a Riccati residual
as the oracle), the overrides build valid parameters, bad input is a typed error, and the unknown-yaw prior."""

from __future__ import annotations

import math

import pytest

from relnav.errors import InputError
from relnav.observers.params import ObserverParams
from relnav.tuning import CASCADE_K_R, P0_THETA, tuned_gains

NOISE = dict(gyro_noise=2e-4, accel_noise=2e-3, bearing_noise=0.005, normal_noise=0.005, vision_rate=30.0)


@pytest.mark.parametrize("gyro", [1e-5, 2e-4, 5e-3])
@pytest.mark.parametrize("normal", [0.001, 0.005, 0.03])
def test_coupled_tilt_gain_is_the_kalman_bucy_gain(gyro, normal):
    """Tilt error eps_dot = w (density q = 2 gyro^2, both IMUs), normal y = eps + n (density r = sigma^2 / rate):
    the steady Riccati equation q - P^2 / r = 0 gives P = sqrt(q r) and the gain P / r, which the attitude filter
    realises as 2 k_R (its tilt error decays at 2 k_R)."""
    g = tuned_gains("coupled", **{**NOISE, "gyro_noise": gyro, "normal_noise": normal})
    q, r = 2.0 * gyro ** 2, normal ** 2 / NOISE["vision_rate"]
    K = 2.0 * g["k_R"]
    P = K * r
    assert abs(q - P * P / r) <= 1e-12 * q  # the Riccati residual
    assert g["gyro_noise_density"] == pytest.approx(math.sqrt(q))


def test_cascade_gain_is_clipped_and_overrides_build_parameters():
    for obs, make in (("cascade", ObserverParams.cascade), ("coupled", ObserverParams.coupled_default)):
        g = tuned_gains(obs, **NOISE)
        p = make(**g)
        assert p.bearing_noise == NOISE["bearing_noise"] and p.normal_noise == NOISE["normal_noise"]
        if obs == "cascade":
            assert CASCADE_K_R[0] <= p.k_R <= CASCADE_K_R[1] and p.linearize_deg == 0.0
        else:
            assert "p0_theta" not in g and p.p0_theta == ObserverParams.coupled_default().p0_theta


def test_initial_yaw_unknown_sets_the_uniform_yaw_prior():
    g = tuned_gains("coupled", **NOISE, initial_yaw_unknown=True)
    assert g["p0_theta"] == pytest.approx(math.pi ** 2 / 3) == P0_THETA  # variance of U(-pi, pi)
    assert ObserverParams.coupled_default(**g).P0[6, 6] == pytest.approx(P0_THETA)
    assert "p0_theta" not in tuned_gains("cascade", **NOISE, initial_yaw_unknown=True)  # no yaw state


@pytest.mark.parametrize("bad", [
    dict(observer="ekf"), dict(gyro_noise=0.0), dict(accel_noise=-1.0), dict(bearing_noise=float("nan")),
    dict(normal_noise="0.01"), dict(vision_rate=float("inf")), dict(initial_yaw_unknown=1)])
def test_bad_input_is_a_typed_error(bad):
    kw = {**NOISE, **bad}
    observer = kw.pop("observer", "coupled")
    with pytest.raises(InputError):
        tuned_gains(observer, **kw)
