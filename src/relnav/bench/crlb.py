"""Posterior Cramér-Rao lower bound of ``(R, xi, v)`` along a known trajectory (Tichavsky et al., 1998).

Information recursion ``J_{k+1} = D22 - D21 (J_k + D11)^-1 D12`` with, for additive Gaussian process noise
``Q_k`` and measurement noise ``R_k`` and the expectations replaced by the values on the TRUE trajectory,
``D11 = Phi^T Q^-1 Phi``, ``D12 = D21^T = -Phi^T Q^-1``, ``D22 = Q^-1 + H^T R^-1 H``.  By the matrix inversion
lemma this is ``J_{k+1}^-1 = (Phi J_k^-1 Phi^T + Q)`` followed by ``J <- J + H^T R^-1 H``, i.e. the EKF's
covariance recursion evaluated on the truth with the true (noise-free) inputs -- which is how it is computed
here (covariance form: no inverse of ``Q``), with the EKF's own ``Phi``, ``Q_d`` and ``H`` (docs/baseline.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..baselines.ekf import EKFParams, EKFState, bearing_model, normal_model, propagate
from ..observers.core import ImuSample

Array = np.ndarray


def posterior_crlb(params: EKFParams, truth: Any, P0: Array, record_every: int = 1) -> tuple[Array, Array]:
    """Bound covariances ``J_k^-1`` (K, 9, 9) at every ``record_every``-th IMU time of ``truth``.

    ``truth`` is a noise-free :class:`relnav.sim.sensors.SimData` (its IMU streams are the true inputs, its
    ``R, xi, v`` the true states; vision times ``t_vis`` must lie on the IMU grid).  Vision rows that are NaN in
    ``truth.bearing``/``truth.normal`` carry no information.
    """
    t = truth.t
    vis = {float(tv): j for j, tv in enumerate(truth.t_vis)}
    ok_b = np.all(np.isfinite(truth.bearing), axis=1)
    ok_n = np.all(np.isfinite(truth.normal), axis=1)
    P = np.array(P0, dtype=float)
    rec = []
    times = []
    prev = ImuSample(truth.omega_B[0], truth.a_B[0], truth.omega_T[0], truth.a_T[0])
    for k in range(len(t)):
        cur = ImuSample(truth.omega_B[k], truth.a_B[k], truth.omega_T[k], truth.a_T[k])
        if k > 0:  # linearise at the truth at the step start
            s = EKFState(t=float(t[k - 1]), R=truth.R[k - 1], xi=truth.xi[k - 1], v=truth.v[k - 1], P=P, t0=0.0)
            P = propagate(s, params, float(t[k]), prev, cur).P
        j = vis.get(float(t[k]))
        if j is not None and (ok_b[j] or ok_n[j]):
            s = EKFState(t=float(t[k]), R=truth.R[k], xi=truth.xi[k], v=truth.v[k], P=P, t0=0.0)
            info = np.linalg.inv(P)
            if ok_n[j]:
                _, H, Rn = normal_model(s, params, truth.normal[j])
                info = info + H.T @ np.linalg.solve(Rn, H)
            if ok_b[j]:
                _, H, Rn = bearing_model(s, params, truth.bearing[j])
                info = info + H.T @ np.linalg.solve(Rn, H)
            P = np.linalg.inv(info)
            P = 0.5 * (P + P.T)
        prev = cur
        if k % record_every == 0:
            rec.append(P.copy())
            times.append(t[k])
    return np.asarray(times), np.asarray(rec)
