"""Benchmark 1 -- region of attraction.

Initial attitude errors uniform on SO(3) plus the §5 position/velocity errors, on the two paper scenarios,
noise-free as in the paper's §5 (``noise=True``: with the realistic noise of :mod:`relnav.bench._common`; then
the 10 cm criterion sits at the noise floor of the position and measures noise rather than convergence).  The
same data for every estimator; the EKF is tuned by the one rule :meth:`EKFParams.from_sensors` (noise figures,
floors, and ``P0`` from the initial-error distribution), the observers keep the paper's §5 gains.  A run has converged when attitude < 1 deg and position < 10 cm from
some time on until the end.  Batched runs (one simulated data set per scenario, ``n`` initial estimates).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from ..baselines.ekf import EKFParams, run_ekf_offline
from ..montecarlo import CONVERGED_DEG, CONVERGED_M, convergence_time, draw_initial, error_series
from ..observers.offline import run_offline
from ..sim import scenarios
from ._common import NOISE_SOURCES, Timer, realistic_sensors, table, with_, write_json

#: "iekf" is the same EKF with a 3-iteration (Gauss-Newton) vision update: a common remedy for bearing-only
#: transients, shown as a variant (it is not NEES-consistent on the noisy test, see docs/baseline.md)
CASES = (("paper-cascade", "cascade"), ("paper-cascade", "ekf"), ("paper-cascade", "iekf"),
         ("paper-coupled", "coupled"), ("paper-coupled", "ekf"), ("paper-coupled", "iekf"))


def _batched(fn: Any, n: int, chunk: int, **kw: Any) -> Any:
    """Run ``fn`` over chunks of the batch (memory bound); concatenate R, xi, v along the batch axis."""
    parts = []
    for i in range(0, n, chunk):
        sl = slice(i, min(n, i + chunk))
        parts.append(fn(R0=kw["R0"][sl], xi0=kw["xi0"][sl], v0=kw["v0"][sl], batch_shape=(sl.stop - sl.start,)))
    return (np.concatenate([p.R for p in parts], axis=1), np.concatenate([p.xi for p in parts], axis=1),
            np.concatenate([p.v for p in parts], axis=1))


def run(quick: bool, out: Path, *, n: int | None = None, duration: float | None = None,
        seed: int = 0, plot: bool = True, noise: bool = False) -> dict[str, Any]:
    n = n or (100 if quick else 1000)
    T = duration or (30.0 if quick else 60.0)
    res: dict[str, Any] = {"benchmark": "region_of_attraction", "runs": n, "duration_s": T, "seed": seed,
                           "criterion": f"attitude < {CONVERGED_DEG} deg and position < {CONVERGED_M} m until "
                                        f"the end", "noise": NOISE_SOURCES if noise else "none (the paper's noise-free §5 data)",
                           "cases": {}}
    curves: dict[str, Any] = {}
    data_cache: dict[str, Any] = {}
    for scen_name, est in CASES:
        base = scenarios.get(scen_name)
        sc = with_(base, duration=T, sensors=realistic_sensors(base.sensors) if noise else None)
        if scen_name not in data_cache:
            data = sc.simulate(seed)
            init = dataclasses.replace(sc.initial, uniform_attitude=True)
            draw = draw_initial(init, data.R[0], n, np.random.default_rng([seed, 2]))
            data_cache[scen_name] = (data, init, draw)
        data, init, draw = data_cache[scen_name]
        every = max(1, int(round(sc.sensors.imu_rate / 10.0)))
        args = (data.t, data.omega_B, data.a_B, data.omega_T, data.a_T, data.t_vis, data.bearing, data.normal)
        with Timer() as tm:
            if est in ("ekf", "iekf"):
                p = EKFParams.from_sensors(sc.sensors, initial=init, iterations=3 if est == "iekf" else 1)

                def fn(**kw: Any) -> Any:
                    return run_ekf_offline(p, *args, record_every=every, **kw)
            else:
                op = sc.params()

                def fn(**kw: Any) -> Any:
                    return run_offline(op, *args, record_every=every, **kw)
            R, xi, v = _batched(fn, n, 250, R0=draw.R0, xi0=draw.xi0, v0=draw.v0)
        idx = np.arange(0, len(data.t), every)
        err = error_series(R, xi, v, data.R[idx], data.xi[idx], data.v[idx])
        ok = (err["attitude_deg"] < CONVERGED_DEG) & (err["position"] < CONVERGED_M)
        ct = convergence_time(data.t[idx], ok)
        conv = np.isfinite(ct)
        q = np.nanpercentile(ct, [5, 50, 95]) if conv.any() else [np.nan] * 3
        key = f"{scen_name}/{est}"
        res["cases"][key] = {
            "scenario": scen_name, "estimator": est, "fraction_converged": float(conv.mean()),
            "convergence_time_p5_p50_p95_s": list(q), "wall_s": tm.dt,
            "final_attitude_deg_p50_p95": list(np.percentile(err["attitude_deg"][-1], [50, 95])),
            "final_position_m_p50_p95": list(np.percentile(err["position"][-1], [50, 95])),
            "diverged_nonfinite": int(np.sum(~np.isfinite(err["position"][-1]))),
        }
        edges = np.arange(0.0, 180.0 + 1e-9, 30.0 if n < 300 else 15.0)
        b = np.clip(np.digitize(draw.attitude_error_deg, edges) - 1, 0, len(edges) - 2)
        frac = [float(conv[b == i].mean()) if np.any(b == i) else None for i in range(len(edges) - 1)]
        cnt = [int(np.sum(b == i)) for i in range(len(edges) - 1)]
        curves[key] = {"bin_edges_deg": edges.tolist(), "fraction": frac, "count": cnt}
        res["cases"][key]["by_initial_angle"] = curves[key]
        if est in ("ekf", "iekf"):
            res["cases"][key]["ekf_params"] = p.to_dict()
    rows = [(k, c["fraction_converged"], *c["convergence_time_p5_p50_p95_s"], c["wall_s"])
            for k, c in res["cases"].items()]
    txt = table(["scenario/estimator", "converged", "t_conv p5 [s]", "p50 [s]", "p95 [s]", "wall [s]"], rows,
                title=f"Region of attraction: {n} initial attitudes uniform on SO(3) + §5 position/velocity errors, "
                      f"{T:.0f} s, " + ("realistic noise" if noise else "noise-free"))
    print(txt)
    res["table"] = txt
    if plot:
        res["png"] = str(_plot(curves, out / "roa.png"))
    write_json(out, "roa", res)
    return res


def _plot(curves: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4))
    for key, c in curves.items():
        e = np.asarray(c["bin_edges_deg"])
        mid = 0.5 * (e[1:] + e[:-1])
        f = np.array([np.nan if x is None else x for x in c["fraction"]])
        ax.plot(mid, 100 * f, marker="o", ls="--" if key.endswith("ekf") else "-", label=key)
    first = next(iter(curves.values()), None)
    if first is not None and "count" in first:  # draws per bin (uniform on SO(3): few small angles)
        e = np.asarray(first["bin_edges_deg"])
        for m, n in zip(0.5 * (e[1:] + e[:-1]), first["count"]):
            ax.text(m, 108, f"n={n}", ha="center", va="bottom", fontsize=7, color="0.35")
    ax.set_xlabel("initial attitude error [deg]")
    ax.set_ylabel("converged [%]")
    ax.set_ylim(-5, 116)
    ax.set_xlim(0, 180)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("Converged fraction vs initial attitude error (1 deg / 10 cm)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
