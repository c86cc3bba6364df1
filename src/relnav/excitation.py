"""Observability / excitation monitor: the paper's persistent-excitation conditions over a sliding window.

Three conditions of the paper decide which part of the relative state is observable:

* eq. ``PE eta`` (Lemma ``lemma_attitude_observer``): ``(1/delta) int pi_{eta_I(s)} ds >= mu I3`` with
  ``eta_I = Q_T e3``.  When it holds the full relative attitude ``R`` is observable from the normal; when it
  fails the complementary filter only recovers the normal (``R~ e3 -> e3``) and the rotation about the
  platform axis (yaw) is left to the coupled observer.
* eq. ``PE pv`` (Lemma ``lemma_uniform_obs``): ``(1/delta) int pi_{y_I(s)} ds >= mu I3`` with
  ``y_I = Q_B y_xi``: relative position/velocity are observable from the bearing.
* Assumption ``assump1`` (eq. ``secondPEcondition``, Lemma ``lemma_pv_yaw_uo``): ``b = a_T^I x eta_I``
  splits into a non-zero constant ``b0`` and ``b1(t)`` with
  ``(1/delta) int |pi_{y_I} b1|^2 ds <= (mu/4) |b0|^2``: the coupled observer recovers the yaw from the
  target's specific acceleration.

None of them needs ``Q_B`` or ``Q_T``.  Write ``Gamma_X(s) = Q_X(t0)^T Q_X(s)`` for the rotation of frame X
since the window start ``t0``; it obeys ``dGamma/ds = Gamma omega_X^x`` and is integrated from the gyro
alone.  Then ``eta_I(s) = Q_T(t0) Gamma_T(s) e3``, ``y_I(s) = Q_B(t0) Gamma_B(s) y(s)``,
``b(s) = Q_T(t0) Gamma_T(s) (a_T(s) x e3)`` and ``y_I(s) = Q_T(t0) Gamma_T(s) R(s) y(s)``: every quantity is
the inertial one up to a *constant* rotation, and eigenvalues of the windowed matrices, norms and the
Assumption-1 inequality are invariant under a constant rotation.  In the implementation the rotations are
anchored once at the first sample (``G_X(s) = Q_X(t_first)^T Q_X(s)``); since
``Gamma_X(s) = G_X(t0)^T G_X(s)`` with exactly the same per-step factors, re-anchoring at every window start
would change the results only by rounding.

Discretisation: ``G_{k+1} = G_k exp(dt_k (omega_k + omega_{k+1})/2)`` (exact exponential of the mean rate
over each sample interval, re-orthonormalised every ``_REORTHO_EVERY`` steps).  Window integrals use the
trapezoid rule on the samples with ``t_k >= t_eval - window`` (per-sample weights = the part of each
sample's cell inside the window); samples without a bearing (NaN rows) are skipped and the means of the
bearing terms are normalised by the time weight of the valid samples only.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from relnav.errors import InputError
from relnav.lie import exp_so3, orthonormalize

Array = NDArray[np.float64]

__all__ = [
    "RANGE_AB_RATIO_MIN",
    "RANGE_V_RATIO_MIN",
    "RANGE_AB_WINDOW",
    "YAW_INFO_MIN",
    "ExcitationThresholds",
    "ExcitationStatus",
    "ExcitationMargins",
    "ExcitationMonitor",
    "margins",
]

_E3 = np.array([0.0, 0.0, 1.0])
#: the windowed yaw information (``yaw_info``, ``yaw_info_ab``) above which the coupled observer's yaw counts as
#: excited (the streaming observers' ``yaw_info_min``, ``relnav estimate``'s warnings)
YAW_INFO_MIN = 0.05
#: ``pe_pv_ab / pe_pv`` over ``RANGE_AB_WINDOW`` s below which the range and a constant UAV accelerometer bias count
#: as one unobservable mode (``relnav estimate``'s warning with ``estimate_bias``).  A ratio, not a level: the
#: level depends on how far the bearings turn.  The exact mode (a steady circle, heading along the velocity) gives
#: a ratio at rounding level, while real motion, even with bearings that barely turn, stays several times above the
#: threshold (docs/excitation.md)
RANGE_AB_RATIO_MIN = 1e-3
#: the window [s] of the ``RANGE_AB_RATIO_MIN`` test: over a few seconds a constant bias is nearly a quadratic in
#: time, which position and velocity absorb in any motion, so a short window would flag every run
RANGE_AB_WINDOW = 30.0
#: ``pe_pv_v / pe_pv`` below which the bearings, although they turn (PE pv), do not fix the range: they are (nearly)
#: those of a straight pass at constant velocity (``status.observable.range_scale``, ``relnav estimate``'s warning).
#: Such a pass gives 0 to rounding; the scenarios and real logs stay more than ten times above the threshold
#: (docs/excitation.md)
RANGE_V_RATIO_MIN = 1e-3
_REORTHO_EVERY = 1000
# |b|^2 below this (m^2/s^4, i.e. |b| < 1e-6 m/s^2) counts as b == 0: the normalised Assumption-1 margin is 0.
_B2_ZERO = 1e-12


def _tol(window: float) -> float:
    """Time tolerance used to decide whether a sample lies in the window (same in batch and online)."""
    return 1e-9 * max(1.0, window)


@dataclass(frozen=True)
class ExcitationThresholds:
    """Thresholds turning the margins into booleans.

    Defaults (heuristic, chosen well above the floor produced by realistic sensor errors and well below the
    values of the paper's exciting scenarios):

    * ``pe_eta = 0.05``: smallest eigenvalue of the windowed mean of ``pi_eta`` (eq. PE eta), in [0, 2/3].
      A normal wobbling by an rms angle ``a`` about a fixed direction gives about ``a^2``, so 0.05 is an rms
      tilt variation of ~13 deg over the window.  A 0.5 deg/s gyro bias on a yawing (unexcited) target
      gives ~1e-4, a constant 2-3 deg tilt error 0.  The slowest attitude direction then converges at a rate
      of order ``k_R * mu`` (0.125 /s with the paper's ``k_R = 2.5``), i.e. within a few windows.
    * ``pe_pv = 0.01``: smallest eigenvalue of the windowed mean of ``pi_y`` (eq. PE pv), in [0, 2/3].
      ~6 deg rms swing of the inertial bearing; bearing noise of ``sigma`` rad on a hovering UAV gives a
      floor of ``sigma^2`` (1e-4 for 0.6 deg).
    * ``assumption1 = 1e-3``: the normalised Assumption-1 margin (see :class:`ExcitationStatus`) must be
      positive (the small positive value absorbs rounding in exactly-violated cases), and
    * ``b0_min = 0.3`` m/s^2: ``|b0|`` (the in-plane specific force that is constant in the inertial frame)
      must also be clearly above accelerometer bias levels (0.1 m/s^2 for a consumer MEMS unit), since a
      yaw error ``theta`` is only seen through ``theta |b0|`` in the velocity error.
    * ``min_coverage = 1.0``: booleans are False until a full window of data has been seen.
    """

    pe_eta: float = 0.05
    pe_pv: float = 0.01
    assumption1: float = 1e-3
    b0_min: float = 0.3
    min_coverage: float = 1.0

    def __post_init__(self) -> None:
        for name in ("pe_eta", "pe_pv", "assumption1", "b0_min", "min_coverage"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise InputError(f"threshold {name} must be finite, got {v!r}", where=name)
        if not 0.0 <= self.min_coverage <= 1.0:
            raise InputError("min_coverage must be in [0, 1]", where="min_coverage")


@dataclass(frozen=True)
class ExcitationStatus:
    """Excitation margins of one window ``[t - window, t]`` (positive/large = condition satisfied).

    Attributes:
        t: evaluation time (end of the window).
        pe_eta: smallest eigenvalue of ``(1/delta) int pi_{eta_I} ds`` (eq. PE eta), in [0, 2/3].
        pe_pv: smallest eigenvalue of ``(1/delta) int pi_{y_I} ds`` (eq. PE pv) over the samples with a
            bearing, in [0, 2/3]; NaN without bearings.
        assumption1: normalised Assumption-1 margin
            ``((mu/4) |b0|^2 - mean |pi_{y_I} b1|^2) / mean |b|^2`` (eq. secondPEcondition), with ``b0`` the
            window mean of ``b = a_T^I x eta_I``, ``b1 = b - b0`` and ``mu = mu_a1``.  Positive iff the
            inequality of Assumption 1 holds on this window; at most ``mu/4 <= 1/6``; 0 when ``b == 0``;
            NaN without ``a_T``, bearing or ``R``.
        b0_norm: ``|b0|`` in m/s^2 (Assumption 1 also needs ``b0 != 0``).
        b_rms: ``sqrt(mean |b|^2)`` in m/s^2.
        b1_proj_rms: ``sqrt(mean |pi_{y_I} b1|^2)`` in m/s^2 (left-hand side of eq. secondPEcondition).
        mu_a1: the PE-pv eigenvalue recomputed in the target frame with the bearings mapped through ``R``
            on the samples used for Assumption 1 (equals ``pe_pv`` when ``R`` is exact).
        yaw_info: ``sqrt`` of the Schur complement of the yaw entry of the windowed observability Gramian
            ``W_theta`` of the coupled system (appendix, proof of Lemma lemma_pv_yaw_uo, barred coordinates),
            in metres of projected position signal per radian of yaw error that no relative position or
            velocity error can mimic over the window.  A diagnostic of actual (not sufficient-condition) yaw
            observability; no threshold.
        pe_pv_v: the range's scale: the smallest eigenvalue of the Schur complement of the position block of the
            windowed bearing Gramian of ``(xi, v)`` against the velocity, over the time weight (``pe_pv``'s scale,
            never above it; NaN without bearings).  PE pv (the paper's Lemma 2 condition) does not see the velocity:
            where the bearings are those of a straight pass at constant velocity they turn and PE pv holds, yet an
            error along that pass gives the same bearings, so the window carries no range information; ``pe_pv_v``
            is then 0.  The streaming observers' ``status.observable.range_scale`` and ``relnav
            estimate``'s warning use ``pe_pv_v / pe_pv`` against :data:`RANGE_V_RATIO_MIN`.
        pe_pv_ab: the range's counterpart with the accelerometer bias, a diagnostic: the smallest eigenvalue of the
            Schur complement of the position block of the windowed bearing Gramian against the velocity and a
            constant UAV accelerometer bias ``b_aB`` (in B), over the time weight (so ``pe_pv_ab <= pe_pv``'s scale;
            NaN without bearings).  Zero where the relative specific force is constant in the UAV's frame (a
            steady circle with the heading along the velocity): a range error is then mimicked by a radial bias.
        yaw_info_ab: the same with a constant platform accelerometer bias ``b_aT`` (in T) also a nuisance
            (Schur complement against position, velocity and ``b_aT``): the yaw observability of an observer that
            estimates that bias (``estimate_bias``).  Zero where the platform's specific force is constant in its
            own frame (a platform driving a circle heading along its velocity, as in the paper's coupled
            scenario): a yaw error then acts on the velocity exactly as a bias across that force does.
        pe_eta_axis: unit eigenvector of the smallest ``pe_eta`` eigenvalue, in the target frame at ``t``:
            the relative-attitude rotation axis that the normal does not reveal (e3 for a yawing target).
        pe_pv_axis: unit eigenvector of the smallest ``pe_pv`` eigenvalue, in the UAV frame at ``t``: the
            direction along which relative position is (nearly) unobservable.
        coverage: (time span of data in the window) / window, in [0, 1].
        pe_eta_ok, pe_pv_ok, assumption1_ok: the booleans (False when NaN or the window is not covered).
            ``assumption1_ok`` requires ``assumption1 >= thresholds.assumption1`` and
            ``b0_norm >= thresholds.b0_min``.
    """

    t: float
    pe_eta: float
    pe_pv: float
    assumption1: float
    b0_norm: float
    b_rms: float
    b1_proj_rms: float
    mu_a1: float
    yaw_info: float
    pe_eta_axis: Array
    pe_pv_axis: Array
    coverage: float
    pe_eta_ok: bool
    pe_pv_ok: bool
    assumption1_ok: bool
    yaw_info_ab: float = float("nan")
    pe_pv_ab: float = float("nan")
    pe_pv_v: float = float("nan")

    @property
    def covered(self) -> bool:
        """True once a full window of data lies behind ``t``."""
        return self.coverage >= 1.0 - 1e-9


_SCALAR_FIELDS = (
    "pe_eta",
    "pe_pv",
    "assumption1",
    "b0_norm",
    "b_rms",
    "b1_proj_rms",
    "mu_a1",
    "yaw_info",
    "yaw_info_ab",
    "pe_pv_ab",
    "pe_pv_v",
    "coverage",
)
_BOOL_FIELDS = ("pe_eta_ok", "pe_pv_ok", "assumption1_ok")


@dataclass(frozen=True)
class ExcitationMargins:
    """Margins over a logged run, one entry per evaluation time (see :class:`ExcitationStatus`).

    All arrays have length ``n_eval`` (``(n_eval, 3)`` for the axes); ``index`` are the sample indices of the
    evaluation times in the input arrays.
    """

    t: Array
    index: NDArray[np.int64]
    pe_eta: Array
    pe_pv: Array
    assumption1: Array
    b0_norm: Array
    b_rms: Array
    b1_proj_rms: Array
    mu_a1: Array
    yaw_info: Array
    pe_eta_axis: Array
    pe_pv_axis: Array
    coverage: Array
    pe_eta_ok: NDArray[np.bool_]
    pe_pv_ok: NDArray[np.bool_]
    assumption1_ok: NDArray[np.bool_]
    window: float
    thresholds: ExcitationThresholds = field(default_factory=ExcitationThresholds)
    #: see :class:`ExcitationStatus` (all NaN when not given)
    yaw_info_ab: Array = field(default_factory=lambda: np.zeros(0))
    pe_pv_ab: Array = field(default_factory=lambda: np.zeros(0))
    pe_pv_v: Array = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        for name in ("yaw_info_ab", "pe_pv_ab", "pe_pv_v"):
            if len(getattr(self, name)) == 0:  # not given (built before the field existed): unknown
                object.__setattr__(self, name, np.full(len(self.t), np.nan))

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def at(self, k: int) -> ExcitationStatus:
        """The :class:`ExcitationStatus` of evaluation ``k``."""
        kw: dict[str, Any] = {name: float(getattr(self, name)[k]) for name in _SCALAR_FIELDS}
        kw.update({name: bool(getattr(self, name)[k]) for name in _BOOL_FIELDS})
        return ExcitationStatus(
            t=float(self.t[k]),
            pe_eta_axis=self.pe_eta_axis[k].copy(),
            pe_pv_axis=self.pe_pv_axis[k].copy(),
            **kw,
        )

    def as_columns(self) -> dict[str, Array]:
        """Flat columns (name -> 1-D array) for writing a CSV, e.g. by ``relnav estimate``."""
        cols: dict[str, Array] = {"t": self.t}
        for name in _SCALAR_FIELDS:
            cols[f"exc_{name}"] = getattr(self, name)
        for name in _BOOL_FIELDS:
            cols[f"exc_{name}"] = getattr(self, name).astype(np.int64)
        return cols


# ----------------------------------------------------------------------------------------------- helpers


def _step_rotation(omega_prev: Array, omega_next: Array, dt: float | Array) -> Array:
    """``exp(dt (omega_prev + omega_next)/2)``: exact exponential of the mean rate over one interval."""
    return exp_so3(0.5 * (np.asarray(omega_prev) + np.asarray(omega_next)) * np.asarray(dt)[..., None])


def _integrate_gyro(t: Array, omega: Array) -> Array:
    """``G_k = Q(t_0)^T Q(t_k)`` integrated from body rates ``omega`` (N,3): dG/dt = G omega^x."""
    n = t.shape[0]
    G = np.empty((n, 3, 3))
    G[0] = np.eye(3)
    if n > 1:
        steps = _step_rotation(omega[:-1], omega[1:], np.diff(t))
        g = np.eye(3)
        for k in range(1, n):
            g = g @ steps[k - 1]
            if k % _REORTHO_EVERY == 0:
                g = orthonormalize(g)
            G[k] = g
    return G


def _cell_weights(tw: Array) -> Array:
    """Trapezoid weights of the samples ``tw`` (the part of each sample's cell inside ``[tw[0], tw[-1]]``)."""
    n = tw.shape[0]
    if n == 1:
        return np.ones(1)
    d = np.diff(tw)
    w = np.zeros(n)
    w[:-1] += 0.5 * d
    w[1:] += 0.5 * d
    return w


def _min_eig(M: Array, G_end: Array) -> tuple[float, Array]:
    """Smallest eigenvalue of the symmetric ``M`` (clipped to >= 0) and its eigenvector mapped by ``G_end^T``."""
    vals, vecs = np.linalg.eigh(0.5 * (M + M.T))
    axis = G_end.T @ vecs[:, 0]
    return float(max(vals[0], 0.0)), axis


def _unit_rows(y: Array) -> tuple[Array, NDArray[np.bool_]]:
    """Normalise rows; rows that are NaN/inf/zero become NaN and are flagged invalid."""
    norm = np.linalg.norm(y, axis=-1)
    valid = np.isfinite(norm) & (norm > 0.0)
    out = np.full_like(y, np.nan)
    out[valid] = y[valid] / norm[valid, None]
    return out, valid


def _window_stats(
    tw: Array,
    eta: Array,
    y_b: Array | None,
    b: Array | None,
    y_t: Array | None,
    G_T_end: Array,
    G_B_end: Array,
    coverage: float,
    th: ExcitationThresholds,
    yaw_gramian: bool = True,
    G_T: Array | None = None,
    G_B: Array | None = None,
) -> dict[str, Any]:
    """All margins of one window from anchored samples (``yaw_gramian=False`` skips ``yaw_info``: NaN).

    ``eta`` (n,3): normals ``G_T e3``; ``y_b`` (n,3): bearings ``G_B y`` (NaN rows = no measurement);
    ``b`` (n,3): ``G_T (a_T x e3)``; ``y_t`` (n,3): bearings in the target anchor ``G_T R y``.
    ``G_T_end``/``G_B_end`` map the anchor frames to the current frames (for the axes); ``G_T`` (n,3,3), the
    platform's anchored rotations, gives ``yaw_info_ab``, and ``G_B`` the UAV's ``pe_pv_ab`` (NaN without them).
    """
    w = _cell_weights(tw)
    nan = float("nan")
    nan3 = np.full(3, np.nan)
    out: dict[str, Any] = {"coverage": coverage}

    # eq. (PE eta)
    M_eta = np.eye(3) - np.einsum("k,ki,kj->ij", w, eta, eta) / w.sum()
    out["pe_eta"], out["pe_eta_axis"] = _min_eig(M_eta, G_T_end)

    # eq. (PE pv)
    out["pe_pv"], out["pe_pv_axis"], out["pe_pv_ab"], out["pe_pv_v"] = nan, nan3, nan, nan
    if y_b is not None:
        valid = np.isfinite(y_b).all(axis=1)
        wv = np.where(valid, w, 0.0)
        if valid.sum() == 1:  # a single valid sample carries no duration; give it unit weight
            wv = valid.astype(float)
        if wv.sum() > 0.0:
            yv = np.where(valid[:, None], y_b, 0.0)
            M_pv = np.eye(3) - np.einsum("k,ki,kj->ij", wv, yv, yv) / wv.sum()
            out["pe_pv"], out["pe_pv_axis"] = _min_eig(M_pv, G_B_end)
            if G_B is not None and yaw_gramian:
                out["pe_pv_v"], out["pe_pv_ab"] = _range_info(tw, yv, wv, G_B)
            else:
                out["pe_pv_v"] = _range_info(tw, yv, wv, None)[0]

    # Assumption 1 (eq. secondPEcondition) and the yaw Gramian (proof of Lemma lemma_pv_yaw_uo)
    for name in ("assumption1", "b0_norm", "b_rms", "b1_proj_rms", "mu_a1", "yaw_info", "yaw_info_ab"):
        out[name] = nan
    if b is not None and np.isfinite(b).all():
        wn = w / w.sum()
        b0 = wn @ b
        b2 = float(wn @ np.einsum("ki,ki->k", b, b))
        out["b0_norm"] = float(np.linalg.norm(b0))
        out["b_rms"] = float(np.sqrt(max(b2, 0.0)))
        if y_t is not None:
            valid = np.isfinite(y_t).all(axis=1)
            wv = np.where(valid, w, 0.0)
            if valid.sum() == 1:
                wv = valid.astype(float)
            if wv.sum() > 0.0:
                wv = wv / wv.sum()
                yv = np.where(valid[:, None], y_t, 0.0)
                Pi = np.eye(3) - yv[:, :, None] * yv[:, None, :]
                mu = float(max(np.linalg.eigvalsh(np.einsum("k,kij->ij", wv, Pi))[0], 0.0))
                pb1 = np.einsum("kij,kj->ki", Pi, b - b0)
                lhs = float(wv @ np.einsum("ki,ki->k", pb1, pb1))
                out["mu_a1"] = mu
                out["b1_proj_rms"] = float(np.sqrt(max(lhs, 0.0)))
                rhs = 0.25 * mu * float(b0 @ b0)
                out["assumption1"] = (rhs - lhs) / b2 if b2 > _B2_ZERO else 0.0
                if yaw_gramian:
                    out["yaw_info"], out["yaw_info_ab"] = _yaw_info(tw, b, Pi, wv, G_T)

    ok_cov = coverage >= th.min_coverage - 1e-9
    out["pe_eta_ok"] = bool(ok_cov and out["pe_eta"] >= th.pe_eta)
    out["pe_pv_ok"] = bool(ok_cov and out["pe_pv"] >= th.pe_pv)
    out["assumption1_ok"] = bool(ok_cov and out["assumption1"] >= th.assumption1 and out["b0_norm"] >= th.b0_min)
    return out


def _gramian(M: Array, Pi: Array, wv: Array) -> Array:
    """``sum_k wv_k M_k^T Pi_k M_k`` (symmetrised) for ``M`` (n, 3, m), ``Pi`` (n, 3, 3): one matrix product (the
    four-operand einsum loops over every index, ~10 times slower at a 5 s, 200 Hz window)."""
    n, _, m = M.shape
    PM = np.matmul(Pi, M).reshape(3 * n, m)
    W = (M * wv[:, None, None]).reshape(3 * n, m).T @ PM
    return 0.5 * (W + W.T)


def _double_integral(tau: Array, f: Array) -> Array:
    """``int_{t0}^{s_k} (s_k - tau) f(tau) dtau`` at every sample (trapezoid rule), ``f`` (n, ...)."""
    shape = (-1,) + (1,) * (f.ndim - 1)
    d = np.diff(tau).reshape(shape)
    c1 = np.concatenate([np.zeros((1,) + f.shape[1:]), np.cumsum(0.5 * d * (f[1:] + f[:-1]), axis=0)])
    tf = tau.reshape(shape) * f
    c2 = np.concatenate([np.zeros((1,) + f.shape[1:]), np.cumsum(0.5 * d * (tf[1:] + tf[:-1]), axis=0)])
    return tau.reshape(shape) * c1 - c2


def _schur(W: Array, i: int) -> float:
    """sqrt of the Schur complement of entry ``i`` of the symmetric PSD ``W`` against all the others."""
    rest = [j for j in range(W.shape[0]) if j != i]
    Wxt = W[rest, i]
    schur = W[i, i] - Wxt @ np.linalg.pinv(W[np.ix_(rest, rest)], rcond=1e-10, hermitian=True) @ Wxt
    return float(np.sqrt(max(schur, 0.0)))


def _range_info(tw: Array, y: Array, wv: Array, G_B: Array | None) -> tuple[float, float]:
    """``(pe_pv_v, pe_pv_ab)``: with the anchored position error ``dX(s) = dX0 + tau dV0 - int (s - tau) G_B dtau
    b_aB`` seen through ``pi_y(s)``, the smallest eigenvalue of the Schur complement of the ``dX0`` block of
    ``W = sum wv_k M_k^T pi_k M_k`` (``M_k = [I3, tau_k I3, -C_B,k]``) against ``dV0``, and against ``(dV0, b_aB)``,
    over ``sum wv`` (``pe_pv_ab`` NaN without ``G_B``).  Without nuisances this is ``pe_pv``; the complements are
    invariant to the nuisances' units."""
    tau = tw - tw[0]
    if G_B is None:  # M = [I, tau I]: the Schur complement from three 3x3 moments (the path without the Gramians)
        wt = np.stack([wv, wv * tau, wv * tau * tau])
        yy = np.swapaxes(wt[:, :, None] * y[None], 1, 2) @ y  # sum_k w_k tau_k^m y_k y_k^T, m = 0, 1, 2
        s = wt.sum(axis=1)
        A, B, C = (s[m] * np.eye(3) - yy[m] for m in range(3))
        try:  # C = sum w tau^2 pi_y is positive definite unless every bearing is the same
            S = A - B @ np.linalg.solve(C, B)
        except np.linalg.LinAlgError:
            S = A - B @ np.linalg.pinv(C, rcond=1e-10, hermitian=True) @ B
        return float(max(np.linalg.eigvalsh(0.5 * (S + S.T))[0], 0.0) / s[0]), float("nan")
    else:
        M = np.zeros((tw.shape[0], 3, 9))
        M[:, :, 0:3] = np.eye(3)
        M[:, :, 3:6] = tau[:, None, None] * np.eye(3)
        if tau[-1] > 0.0:
            M[:, :, 6:9] = -_double_integral(tau, G_B)
        Pi = np.eye(3) - y[:, :, None] * y[:, None, :]
        W = _gramian(M, Pi, wv)

    def complement(k: int) -> float:
        S = W[:3, :3] - W[:3, 3:k] @ np.linalg.pinv(W[3:k, 3:k], rcond=1e-10, hermitian=True) @ W[3:k, :3]
        return float(max(np.linalg.eigvalsh(0.5 * (S + S.T))[0], 0.0) / wv.sum())

    return complement(6), (complement(9) if G_B is not None else float("nan"))


def _yaw_info(tw: Array, b: Array, Pi: Array, wv: Array, G_T: Array | None = None) -> tuple[float, float]:
    """sqrt of the Schur complement of the yaw entry of the windowed Gramian ``W_theta`` (appendix), and the same
    with the platform accelerometer's bias as a nuisance too (NaN without ``G_T``).

    ``W = sum_k wv_k M_k^T Pi_k M_k`` with ``M_k = [I3, tau_k I3, beta_k]`` (3x7), ``tau = s - t0`` and
    ``beta(s) = int_{t0}^s (s - tau) b(tau) dtau`` (eq. phi_bar); the Schur complement
    ``W_tt - W_tx W_xx^+ W_xt`` is the part of the yaw signature not reproducible by ``(xi~, v~)``.  A constant
    bias ``b_aT`` (in T) adds ``int (s - tau) G_T(tau) dtau b_aT`` to the anchored position error: three more
    columns of ``M``; where ``a_T x e3`` is constant in T, ``beta`` is those columns times it and the yaw carries
    no information of its own.
    """
    tau = tw - tw[0]
    if tau[-1] <= 0.0:
        return 0.0, (0.0 if G_T is not None else float("nan"))
    n = tw.shape[0]
    M = np.zeros((n, 3, 10 if G_T is not None else 7))
    M[:, :, 0:3] = np.eye(3)
    M[:, :, 3:6] = tau[:, None, None] * np.eye(3)
    M[:, :, 6] = _double_integral(tau, b)
    if G_T is not None:
        M[:, :, 7:10] = _double_integral(tau, G_T)
    W = _gramian(M, Pi, wv)
    return _schur(W[:7, :7], 6), (_schur(W, 6) if G_T is not None else float("nan"))


def _as_array(x: ArrayLike, shape_tail: tuple[int, ...], n: int, name: str) -> Array:
    a = np.asarray(x, dtype=float)
    if a.shape != (n,) + shape_tail:
        raise InputError(f"expected shape {(n,) + shape_tail}, got {a.shape}", where=name)
    return a


# ------------------------------------------------------------------------------------------------- batch


def margins(
    t: ArrayLike,
    omega_B: ArrayLike,
    omega_T: ArrayLike,
    a_T: ArrayLike | None = None,
    bearing: ArrayLike | None = None,
    R: ArrayLike | None = None,
    window: float = 5.0,
    step: float | None = None,
    thresholds: ExcitationThresholds | None = None,
    yaw_gramian: bool = True,
) -> ExcitationMargins:
    """Excitation margins (eqs. PE eta, PE pv, secondPEcondition) over a logged run.

    ``yaw_gramian=False`` skips the windowed Gramians (``yaw_info``, ``yaw_info_ab``, ``pe_pv_ab`` NaN; ``pe_pv_v``
    from 3x3 moments), the larger part of an evaluation's cost.

    Args:
        t: (N,) strictly increasing sample times [s].
        omega_B, omega_T: (N,3) UAV and target gyro rates [rad/s], in B and T.
        a_T: (N,3) target specific acceleration in T [m/s^2] (for Assumption 1).
        bearing: (N,3) bearing ``y_xi`` in B (normalised here); NaN rows = no measurement at that sample.
        R: relative attitude B -> T (``v_T = R v_B``), either (N,3,3) samples (true or the estimate
            ``R_hat``; NaN rows are skipped in Assumption 1) or a single (3,3) matrix = ``R(t[0])``,
            propagated with the two gyros (``Gamma_T(s) R(s) = R(t0) Gamma_B(s)``).  Needed only for
            Assumption 1 (it puts the bearing and ``b`` in one frame).
        window: window length ``delta`` [s].
        step: evaluate every ``step`` seconds (at the first sample at or after ``t[0] + k step``); None =
            at every sample.
        thresholds: see :class:`ExcitationThresholds`.

    Returns:
        :class:`ExcitationMargins`; entries whose inputs are missing are NaN and their booleans False.
        Cost: O(N) for the rotations plus O(samples per window) per evaluation.
    """
    th = thresholds if thresholds is not None else ExcitationThresholds()
    t = _check_times(t, window, step)
    sig = _anchored_signals(t, omega_B, omega_T, a_T, bearing, R)
    idx, starts = _evaluation_windows(t, window, step)
    tol = _tol(window)
    rows = []
    for j, i in zip(idx, starts):
        sl = slice(i, j + 1)
        coverage = min((t[j] - t[0]) / window, 1.0) if t[j] - t[0] < window - tol else 1.0
        rows.append(
            _window_stats(
                t[sl],
                sig.eta[sl],
                None if sig.y_b is None else sig.y_b[sl],
                None if sig.b is None else sig.b[sl],
                None if sig.y_t is None else sig.y_t[sl],
                sig.G_T[j],
                sig.G_B[j],
                coverage,
                th,
                yaw_gramian,
                sig.G_T[sl],
                sig.G_B[sl],
            )
        )
    return ExcitationMargins(
        t=t[idx], index=idx.astype(np.int64), window=float(window), thresholds=th, **_columns(rows)
    )


def _check_times(t: ArrayLike, window: float, step: float | None) -> Array:
    """``t`` as a float array, with the window and step, checked (InputError)."""
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.shape[0] < 1:
        raise InputError("t must be a non-empty 1-D array", where="t")
    if not np.isfinite(t).all() or np.any(np.diff(t) <= 0.0):
        raise InputError("t must be finite and strictly increasing", where="t")
    if not (np.isfinite(window) and window > 0.0):
        raise InputError("window must be positive", where="window")
    if step is not None and not (np.isfinite(step) and step > 0.0):
        raise InputError("step must be positive", where="step")
    return t


@dataclass(frozen=True)
class _Anchored:
    """A log's signals in the frames anchored at its first sample (module docstring): the gyro-integrated
    rotations ``G_T``, ``G_B`` (N,3,3), the normal ``eta = G_T e3``, the bearing ``y_b = G_B y`` and
    ``y_t = G_T R y`` and ``b = G_T (a_T x e3)`` (None when their inputs are not given)."""

    G_T: Array
    G_B: Array
    eta: Array
    y_b: Array | None
    y_t: Array | None
    b: Array | None


def _anchored_signals(
    t: Array,
    omega_B: ArrayLike,
    omega_T: ArrayLike,
    a_T: ArrayLike | None,
    bearing: ArrayLike | None,
    R: ArrayLike | None,
) -> _Anchored:
    """Check the per-sample inputs and express them in the anchored frames."""
    n = t.shape[0]
    wB = _as_array(omega_B, (3,), n, "omega_B")
    wT = _as_array(omega_T, (3,), n, "omega_T")
    if not (np.isfinite(wB).all() and np.isfinite(wT).all()):
        raise InputError("gyro rates must be finite", where="omega")

    G_T = _integrate_gyro(t, wT)
    G_B = _integrate_gyro(t, wB)
    eta = G_T[:, :, 2]
    y_b = y_t = b = None
    if bearing is not None:
        y, _ = _unit_rows(_as_array(bearing, (3,), n, "bearing"))
        y_b = np.einsum("kij,kj->ki", G_B, y)
        if R is not None:
            Ra = np.asarray(R, dtype=float)
            if Ra.shape == (3, 3):
                y_t = y_b @ Ra.T
            else:
                Ra = _as_array(Ra, (3, 3), n, "R")
                y_t = np.einsum("kij,kjl,kl->ki", G_T, Ra, y)  # NaN R rows propagate to NaN
    if a_T is not None:
        aT = _as_array(a_T, (3,), n, "a_T")
        b = np.einsum("kij,kj->ki", G_T, np.cross(aT, _E3))
    return _Anchored(G_T=G_T, G_B=G_B, eta=eta, y_b=y_b, y_t=y_t, b=b)


def _evaluation_windows(t: Array, window: float, step: float | None) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """``(idx, starts)``: the sample index of each evaluation time (every sample, or the first sample at or after
    each ``t[0] + k step``) and of its window's first sample."""
    n = t.shape[0]
    tol = _tol(window)
    if step is None:
        idx = np.arange(n)
    else:
        grid = np.arange(t[0], t[-1] + tol, step)
        idx = np.unique(np.searchsorted(t, grid - tol, side="left"))
        idx = idx[idx < n]
    starts = np.searchsorted(t, t[idx] - window - tol, side="left")
    return idx, starts


def _columns(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The per-window results as the columns of :class:`ExcitationMargins`."""
    cols: dict[str, Any] = {}
    for name in _SCALAR_FIELDS:
        cols[name] = np.array([r[name] for r in rows], dtype=float)
    for name in _BOOL_FIELDS:
        cols[name] = np.array([r[name] for r in rows], dtype=bool)
    for name in ("pe_eta_axis", "pe_pv_axis"):
        cols[name] = np.array([r[name] for r in rows], dtype=float).reshape(-1, 3)
    return cols


# ------------------------------------------------------------------------------------------------ online


class ExcitationMonitor:
    """Online version of :func:`margins`: feed samples with :meth:`update`, read :attr:`margins`.

    Memory: a ring buffer (``deque``) of the samples in the last ``window`` seconds (at most
    ``max_samples``; beyond it the oldest samples are dropped and the coverage reported drops accordingly).
    Per update: O(1) (one 3x3 exponential).  Per evaluation (reading :attr:`margins`, cached until the next
    update): O(samples in the window); read it as often as you need it, e.g. every K samples.
    On the same data the results equal those of :func:`margins` up to rounding.
    """

    def __init__(
        self,
        window: float = 5.0,
        thresholds: ExcitationThresholds | None = None,
        max_samples: int = 1_000_000,
    ) -> None:
        if not (np.isfinite(window) and window > 0.0):
            raise InputError("window must be positive", where="window")
        if max_samples < 2:
            raise InputError("max_samples must be >= 2", where="max_samples")
        self.window = float(window)
        self.thresholds = thresholds if thresholds is not None else ExcitationThresholds()
        self._buf: deque[tuple[float, Array, Array, Array, Array, Array, Array]] = deque(maxlen=max_samples)
        self._t0: float | None = None
        self._t_last: float | None = None
        self._G_B = np.eye(3)
        self._G_T = np.eye(3)
        self._w_B = np.zeros(3)
        self._w_T = np.zeros(3)
        self._k = 0
        self._cache: ExcitationStatus | None = None

    def update(
        self,
        t: float,
        omega_B: ArrayLike,
        omega_T: ArrayLike,
        a_T: ArrayLike | None = None,
        bearing: ArrayLike | None = None,
        R: ArrayLike | None = None,
    ) -> None:
        """Add one sample (gyros required; ``a_T``, ``bearing`` and ``R`` (3,3) optional per sample)."""
        t = float(t)
        wB = np.asarray(omega_B, dtype=float).reshape(3)
        wT = np.asarray(omega_T, dtype=float).reshape(3)
        if not (np.isfinite(t) and np.isfinite(wB).all() and np.isfinite(wT).all()):
            raise InputError("t and gyro rates must be finite", where="update")
        if self._t_last is not None and t <= self._t_last:
            raise InputError(f"time must increase ({t} <= {self._t_last})", where="t")
        if self._t_last is None:
            self._t0 = t
        else:
            dt = t - self._t_last
            self._G_B = self._G_B @ _step_rotation(self._w_B, wB, dt)
            self._G_T = self._G_T @ _step_rotation(self._w_T, wT, dt)
            self._k += 1
            if self._k % _REORTHO_EVERY == 0:
                self._G_B = orthonormalize(self._G_B)
                self._G_T = orthonormalize(self._G_T)
        self._t_last, self._w_B, self._w_T = t, wB, wT

        nan3 = np.full(3, np.nan)
        y_b = y_t = nan3
        if bearing is not None:
            y = np.asarray(bearing, dtype=float).reshape(3)
            ny = float(np.linalg.norm(y))
            if np.isfinite(ny) and ny > 0.0:
                y = y / ny
                y_b = self._G_B @ y
                if R is not None:
                    y_t = self._G_T @ (np.asarray(R, dtype=float).reshape(3, 3) @ y)
        b = nan3 if a_T is None else self._G_T @ np.cross(np.asarray(a_T, dtype=float).reshape(3), _E3)
        self._buf.append((t, self._G_T[:, 2].copy(), y_b, b, y_t, self._G_T.copy(), self._G_B.copy()))
        lo = t - self.window - _tol(self.window)
        while self._buf and self._buf[0][0] < lo:
            self._buf.popleft()
        self._cache = None

    @property
    def t_last(self) -> float | None:
        """Time of the last sample (None before any)."""
        return self._t_last

    @property
    def margins(self) -> ExcitationStatus | None:
        """The :class:`ExcitationStatus` of the window ending at the last sample (None before any sample)."""
        if self._cache is None and self._buf:
            tw = np.array([s[0] for s in self._buf])
            eta, y_b, b, y_t, G_T, G_B = (np.array([s[i] for s in self._buf]) for i in range(1, 7))
            assert self._t0 is not None
            span = tw[-1] - self._t0
            coverage = 1.0 if span >= self.window - _tol(self.window) else span / self.window
            if self._buf.maxlen is not None and len(self._buf) == self._buf.maxlen:
                coverage = min(coverage, (tw[-1] - tw[0]) / self.window)
            st = _window_stats(
                tw,
                eta,
                None if np.isnan(y_b).all() else y_b,
                None if np.isnan(b).any() else b,
                None if np.isnan(y_t).all() else y_t,
                self._G_T,
                self._G_B,
                coverage,
                self.thresholds,
                G_T=G_T,
                G_B=G_B,
            )
            self._cache = ExcitationStatus(t=float(tw[-1]), **st)
        return self._cache

    @property
    def status(self) -> dict[str, Any]:
        """Flat dict of the current margins (for an observer's ``obs.status``); empty before any sample."""
        m = self.margins
        if m is None:
            return {}
        d: dict[str, Any] = {f"exc_{name}": getattr(m, name) for name in _SCALAR_FIELDS}
        d.update({f"exc_{name}": getattr(m, name) for name in _BOOL_FIELDS})
        return d
