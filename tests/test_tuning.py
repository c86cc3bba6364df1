"""``relnav.tuned_gains``: the tilt gain is the steady-state Kalman-Bucy gain (a Riccati residual
as the oracle), the overrides build valid parameters, bad input is a typed error, and the unknown-yaw prior."""

from __future__ import annotations

import math

import numpy as np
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
    q, r = 2.0 * gyro**2, normal**2 / NOISE["vision_rate"]
    K = 2.0 * g["k_R"]
    P = K * r
    assert abs(q - P * P / r) <= 1e-12 * q  # the Riccati residual
    assert g["gyro_noise_density"] == pytest.approx(math.sqrt(q))


def test_overrides_build_parameters():
    for obs, make in (("cascade", ObserverParams.cascade), ("coupled", ObserverParams.coupled_default)):
        g = tuned_gains(obs, **NOISE)
        p = make(**g)
        assert p.bearing_noise == NOISE["bearing_noise"] and p.normal_noise == NOISE["normal_noise"]
        if obs == "cascade":
            # the gain from P_att; k_R, the fixed gain's best, is the fallback without it
            assert p.kalman_attitude and p.linearize_deg == 0.0 and CASCADE_K_R[0] <= p.k_R <= CASCADE_K_R[1]
        else:
            assert "p0_theta" not in g and p.p0_theta == ObserverParams.coupled_default().p0_theta


def test_cascade_fixed_gain_tuning_is_kept_on_request():
    """``kalman_attitude=False``: the paper's fixed gain tuned for the cascade (its earlier tuning, which the landing
    loop keeps); the default sets the gain from ``P_att``, for the coupled observer too (issue 26), whose k_R, the
    Kalman-Bucy gain, is then the fixed gain's fallback and sets the floor."""
    fixed, kal = tuned_gains("cascade", **NOISE, kalman_attitude=False), tuned_gains("cascade", **NOISE)
    assert fixed["kalman_attitude"] is False and kal["kalman_attitude"] is True
    assert fixed["k_R"] == kal["k_R"] and fixed["s_v"] < kal["s_v"]  # the Kalman tilt loop's yaw error counted more
    c_kal, c_fixed = tuned_gains("coupled", **NOISE), tuned_gains("coupled", **NOISE, kalman_attitude=False)
    assert c_kal["kalman_attitude"] is True and c_fixed["kalman_attitude"] is False
    assert c_kal["k_R"] == c_fixed["k_R"]
    assert ObserverParams.coupled_default(**c_kal).kalman_attitude


def test_the_overrides_are_the_complete_configuration():
    """``estimate_bias`` is returned whenever it is said (and not when it is not: the constructor's default then
    holds); the datasheet's bias figures become the bias models' variances; with biases the coupled observer
    carries the yaw-rate bias state."""
    for obs in ("cascade", "coupled"):
        for e in (True, False):
            assert tuned_gains(obs, **NOISE, estimate_bias=e)["estimate_bias"] is e
        assert "estimate_bias" not in tuned_gains(obs, **NOISE)
        g = tuned_gains(obs, **NOISE, gyro_bias=0.01, accel_bias=0.2, gyro_bias_rw=1e-4, accel_bias_rw=1e-3)
        assert g["p0_bg"] == pytest.approx(1e-4) and g["p0_ba"] == pytest.approx(0.04)
        assert g["s_bg"] == pytest.approx(1e-8) and g["s_ba"] == pytest.approx(1e-6)
        assert not {"p0_bg", "p0_ba", "s_bg", "s_ba"} & set(tuned_gains(obs, **NOISE))
    assert tuned_gains("coupled", **NOISE, estimate_bias=True)["yaw_rate_bias_state"] is True
    assert tuned_gains("coupled", **NOISE, estimate_bias=False)["yaw_rate_bias_state"] is False
    with pytest.raises(InputError, match="gyro_bias"):
        tuned_gains("coupled", **NOISE, gyro_bias=-1.0)


def test_cascade_output_follows_bias_estimation():
    """Without bias estimation the cascade's bearing output is linearised near convergence (the accurate one); with
    it, or not said, the compensated pseudo-linear output that holds the range on long runs; the attitude error's
    share of the velocity noise by its geometry (``attitude_noise_tau``) in the first, a share of ``s_v`` else."""
    lin, pl, unsaid = (tuned_gains("cascade", **NOISE, estimate_bias=e) for e in (False, True, None))
    assert "linearize_deg" not in lin and "D" not in lin
    assert {**unsaid, "estimate_bias": True} == pl and pl["linearize_deg"] == 0.0 and pl["D"] == 100.0
    assert lin["attitude_noise_tau"] > 0 and "attitude_noise_tau" not in pl and lin["s_v"] < pl["s_v"]
    assert "attitude_noise_tau" not in tuned_gains("cascade", **NOISE, kalman_attitude=False)
    assert lin["estimate_bias"] is False and pl["estimate_bias"] is True and "estimate_bias" not in unsaid
    ObserverParams.cascade(**pl)
    with pytest.raises(InputError, match="attitude_noise_tau"):
        ObserverParams.coupled_default(attitude_noise_tau=0.1)


def test_initial_yaw_unknown_sets_the_uniform_yaw_prior():
    g = tuned_gains("coupled", **NOISE, initial_yaw_unknown=True)
    assert g["p0_theta"] == pytest.approx(math.pi**2 / 3) == P0_THETA  # variance of U(-pi, pi)
    assert ObserverParams.coupled_default(**g).P0[6, 6] == pytest.approx(P0_THETA)
    assert "p0_theta" not in tuned_gains("cascade", **NOISE, initial_yaw_unknown=True)  # no yaw state


def test_initial_yaw_std_sets_a_known_yaw_prior():
    """A known initial yaw uncertainty (3 deg) is the yaw state's prior; refused beside initial_yaw_unknown."""
    sd = math.radians(3.0)
    g = tuned_gains("coupled", **NOISE, initial_yaw_std=sd)
    assert g["p0_theta"] == pytest.approx(sd**2)
    assert ObserverParams.coupled_default(**g).P0[6, 6] == pytest.approx(sd**2)
    assert "p0_theta" not in tuned_gains("cascade", **NOISE, initial_yaw_std=sd)  # no yaw state
    with pytest.raises(InputError, match="not both"):
        tuned_gains("coupled", **NOISE, initial_yaw_std=sd, initial_yaw_unknown=True)


@pytest.mark.parametrize(
    "bad",
    [
        dict(observer="ekf"),
        dict(gyro_noise=0.0),
        dict(accel_noise=-1.0),
        dict(bearing_noise=float("nan")),
        dict(normal_noise="0.01"),
        dict(vision_rate=float("inf")),
        dict(initial_yaw_unknown=1),
        dict(kalman_attitude="yes"),
        dict(estimate_bias=1),
        dict(initial_yaw_std=0.0),
        dict(initial_yaw_std=4.0),
        dict(initial_yaw_std=float("nan")),
    ],
)
def test_bad_input_is_a_typed_error(bad):
    kw = {**NOISE, **bad}
    observer = kw.pop("observer", "coupled")
    with pytest.raises(InputError):
        tuned_gains(observer, **kw)


def test_yaw_noise_is_covariance_matching():
    """``core.yaw_noise``: ``s_theta + s_theta_adapt * max(0, 1 - 2 / nis_lp)`` -- the model's density at a consistent
    NIS (2 dof), the full floor before any bearing (``nis_lp`` = inf) or with bias estimation but no yaw-rate bias
    state (the yaw's drift unmodelled), half of it when the innovations carry twice the predicted variance."""
    from relnav.observers import core

    p = ObserverParams.coupled_default(s_theta=1e-6, s_theta_adapt=1e-4)
    s = core.initial_state(p, 0.0)
    assert core.yaw_noise(s, p) == pytest.approx(1.01e-4)
    for lp, want in ((2.0, 1e-6), (1.0, 1e-6), (4.0, 1e-6 + 0.5e-4), (20.0, 1e-6 + 0.9e-4)):
        assert core.yaw_noise(s.replace(nis_lp=np.float64(lp)), p) == pytest.approx(want)
    pb = ObserverParams.coupled_default(s_theta=1e-6, s_theta_adapt=1e-4, estimate_bias=True, yaw_rate_bias_state=False)
    assert core.yaw_noise(s.replace(nis_lp=np.float64(2.0)), pb) == pytest.approx(1.01e-4)
    # with the state the drift is modelled: the covariance-matching rule again
    pr = ObserverParams.coupled_default(s_theta=1e-6, s_theta_adapt=1e-4, estimate_bias=True)
    assert core.yaw_noise(s.replace(nis_lp=np.float64(2.0)), pr) == pytest.approx(1e-6)
    assert core.yaw_noise(s.replace(nis_lp=np.float64(4.0)), pr) == pytest.approx(1e-6 + 0.5e-4)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tuned_coupled_innovations_are_consistent(seed):
    """With ``tuned_gains`` for the accuracy benchmark's noise the low-passed bearing NIS settles at its expected 2
    (measured 1.6-2.1 at 20 s over seeds 0-5), so the adaptive share of the yaw noise switches off and the yaw
    random walk is the gyros' (accuracy benchmark: position NEES 2.60 in its band, 2.51 with the fixed floor)."""
    import dataclasses

    from relnav.bench.common import ACCEL_DENSITY, GYRO_DENSITY, VISION_NOISE, realistic_sensors
    from relnav.observers import core
    from relnav.observers.offline import run_offline
    from relnav.sim import scenarios

    base = scenarios.get("paper-coupled")
    sc = dataclasses.replace(base, duration=20.0, sensors=realistic_sensors(base.sensors))
    g = tuned_gains(
        "coupled",
        gyro_noise=GYRO_DENSITY,
        accel_noise=ACCEL_DENSITY,
        bearing_noise=VISION_NOISE,
        normal_noise=VISION_NOISE,
        vision_rate=sc.sensors.vision_rate,
    )
    p = ObserverParams.coupled_default(p_BC=sc.sensors.p_BC, **g)
    d = sc.simulate(seed)
    h = run_offline(
        p,
        d.t,
        d.omega_B,
        d.a_B,
        d.omega_T,
        d.a_T,
        d.t_vis,
        d.bearing,
        d.normal,
        R0=d.R[0],
        xi0=d.xi[0],
        v0=d.v[0],
        record_every=2000,
    )
    assert 1.0 < float(h.final.nis_lp) < 3.5
    assert float(core.yaw_noise(h.final, p)) < g["s_theta"] + 0.5 * g["s_theta_adapt"]


def test_the_unsafe_yaw_noise_combination_is_refused():
    """The coupled observer with the yaw-rate bias state, the compensated pseudo-linear output and too little yaw
    noise diverged on paper-cascade's 10-minute runs (docs/real-sensors.md, "Tried later"): refused, naming the
    field; the paper's yaw noise, or the NIS-driven share, makes it safe, and tuned_gains never returns it."""
    unsafe = dict(estimate_bias=True, linearize_deg=0.0, bearing_noise=0.005, s_theta=1e-7, s_theta_adapt=0.0)
    with pytest.raises(InputError, match="s_theta") as e:
        ObserverParams.coupled_default(**unsafe)
    assert e.value.where == "s_theta_adapt"
    ObserverParams.coupled_default(**{**unsafe, "s_theta": 1e-3})
    ObserverParams.coupled_default(**{**unsafe, "s_theta_adapt": 1e-4})
    ObserverParams.coupled_default(**{**unsafe, "yaw_rate_bias_state": False})
    ObserverParams.coupled_default(**{**unsafe, "linearize_deg": 10.0})
    for e_b in (True, False, None):
        for kal in (True, False):
            g = tuned_gains("coupled", **NOISE, estimate_bias=e_b, kalman_attitude=kal)
            ObserverParams.coupled_default(**{**g, "linearize_deg": 0.0})


def test_tilt_noise_horizon_caps_the_white_equivalent():
    """The tilt error's white velocity noise uses its correlation time ``1 / (2 k_R)`` up to TILT_NOISE_HORIZON:
    with a tactical gyro and a noisy normal (k_R ~ 0.002 /s, 270 s) the capped value, ``2 g^2 p_t T_H`` on top of
    the accelerometers'; with consumer figures (k_R ~ 0.19 /s, 2.6 s) the uncapped one."""
    from relnav.tuning import GAMMA_FLOOR, TILT_NOISE_HORIZON

    g = 9.81
    for gyro, normal, rate, capped in ((3.3e-5, 0.029, 5.3, True), (2.4e-4, 0.005, 30.0, False)):
        kw = dict(gyro_noise=gyro, accel_noise=1e-3, bearing_noise=0.005, normal_noise=normal, vision_rate=rate)
        out = tuned_gains("coupled", **kw)
        q, r = 2.0 * gyro**2, normal**2 / rate
        k_R = 0.5 * math.sqrt(q / r)
        p_t = math.sqrt(q * r)
        tau = 0.5 / k_R
        assert (tau > TILT_NOISE_HORIZON) == capped
        expect = 2.0 * 1e-3**2 + 2.0 * g**2 * p_t * min(tau, TILT_NOISE_HORIZON)
        assert out["s_v"] * g**2 * GAMMA_FLOOR == pytest.approx(expect, rel=1e-12)


@pytest.mark.parametrize("observer", ["cascade", "coupled"])
def test_the_vision_gates_are_part_of_the_configuration(observer):
    """``tuned_gains`` returns the vision gates (0.4.3) with its re-acquisition count, and ``gating=False`` turns
    them off (the count then left at the constructor's default); anything but a bool is refused."""
    from relnav.tuning import GATE_REACQUIRE

    kw = dict(gyro_noise=0.003, accel_noise=0.03, bearing_noise=0.005, normal_noise=0.01, vision_rate=30.0)
    g = tuned_gains(observer, **kw)
    assert g["gating"] is True and g["gate_reacquire"] == GATE_REACQUIRE
    p = ObserverParams.cascade(**g) if observer == "cascade" else ObserverParams.coupled_default(**g)
    assert p.gating and p.gate_reacquire == GATE_REACQUIRE < ObserverParams().gate_reacquire
    off = tuned_gains(observer, **kw, gating=False)
    assert off["gating"] is False and "gate_reacquire" not in off
    with pytest.raises(InputError, match="gating"):
        tuned_gains(observer, **kw, gating=1)
