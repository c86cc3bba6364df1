"""Benchmark 1 -- region of attraction, on the sweep engine (:mod:`relnav.sweep`).

Initial attitude errors uniform on SO(3), **stratified by angle**: the same number of draws in every 15-degree
bin of the initial attitude error (uniform on SO(3) conditioned on the bin, ``InitialError.attitude_range_deg``),
plus the §5 position/velocity errors, on the two paper scenarios, noise-free as in the paper's §5 (``noise=True``:
with the realistic noise of :mod:`relnav.bench.common`; then the 10 cm criterion sits at the noise floor of the
position and measures noise rather than convergence).  The EKF is tuned by the one rule
:meth:`EKFParams.from_sensors` (noise figures, floors, and ``P0`` from the uniform initial-error distribution, the
same in every bin); the observers keep the paper's §5 gains.  A run has converged when attitude < 1 deg and
position < 10 cm from some recorded time on until the end.

Per bin: the converged fraction with its Clopper-Pearson (exact) 95 % interval.  Overall: the fraction under
the **uniform measure on SO(3)**, i.e. the bins reweighted by their probability ``F(hi) - F(lo)``,
``F(t) = (t - sin t)/pi`` (the 0-15 degree bin holds 0.095 % of SO(3)); its interval is the weighted sum of the
per-bin Clopper-Pearson bounds at the Bonferroni level ``1 - 0.05/bins`` (simultaneous, hence conservative:
at least 95 % coverage whatever the correlation between bins).

Each case is one sweep written to ``out/roa-runs/<scenario>-<estimator>-<digest>/``, so an interrupted run of
the benchmark resumes where it stopped.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..montecarlo import CONVERGED_DEG, CONVERGED_M, uniform_so3_fraction
from .common import ACCEL_DENSITY, GYRO_DENSITY, NOISE_SOURCES, VISION_NOISE, machine_info, table, write_json

#: "iekf" is the same EKF with a 3-iteration (Gauss-Newton) vision update: a common remedy for bearing-only
#: transients, shown as a variant (it is not NEES-consistent on the noisy test, see docs/baseline.md)
CASES = (
    ("paper-cascade", "cascade"),
    ("paper-cascade", "ekf"),
    ("paper-cascade", "iekf"),
    ("paper-coupled", "coupled"),
    ("paper-coupled", "ekf"),
    ("paper-coupled", "iekf"),
)
BIN_DEG = 15.0
#: runs per task of the sweep engine
CHUNK = 100


def bins(width: float = BIN_DEG) -> list[list[float]]:
    """``[[0, 15], [15, 30], ..., [165, 180]]``: the strata of the initial attitude error [deg]."""
    k = int(round(180.0 / width))
    return [[i * width, (i + 1) * width] for i in range(k)]


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval of a binomial proportion with ``k`` successes in ``n`` trials."""
    from scipy.stats import beta

    a = 1.0 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def uniform_so3_estimate(edges: list[list[float]], k: list[int], n: list[int], level: float = 0.95) -> dict[str, Any]:
    """The converged fraction under the uniform measure on SO(3) from stratified counts, with the conservative
    simultaneous interval described in the module docstring."""
    w = np.array([uniform_so3_fraction(lo, hi) for lo, hi in edges])
    p = np.array([ki / ni for ki, ni in zip(k, n)])
    b = len(edges)
    ci = np.array([clopper_pearson(ki, ni, 1.0 - (1.0 - level) / b) for ki, ni in zip(k, n)])
    return {
        "fraction": float(w @ p),
        "ci95": [float(w @ ci[:, 0]), float(w @ ci[:, 1])],
        "weights": w.tolist(),
        "interval": f"sum of weight x Clopper-Pearson bound at level 1-{1 - level:g}/{b} "
        f"per bin (Bonferroni, conservative)",
    }


def _noise_fixed() -> dict[str, Any]:
    imu = {"gyro_density": GYRO_DENSITY, "accel_density": ACCEL_DENSITY}
    return {
        "sensors.uav_imu": imu,
        "sensors.target_imu": dict(imu),
        "sensors.bearing_noise": VISION_NOISE,
        "sensors.normal_noise": VISION_NOISE,
    }


def tuned_fixed(observer: str, vision_rate: float, yaw_prior: str = "unknown") -> dict[str, Any]:
    """``gains.*`` keys of :func:`relnav.tuning.tuned_gains` for the accuracy benchmark's noise figures (the
    noise-free region of attraction with the gains tuned for that noise).  ``yaw_prior``: ``"unknown"``
    (default: the draws' initial attitude is uniform on SO(3), so the observer is told its yaw is unknown,
    ``initial_yaw_unknown=True``) or ``"paper"`` (the paper's ``p0_theta``)."""
    from ..tuning import tuned_gains

    if yaw_prior not in ("unknown", "paper"):
        raise ValueError(f"yaw_prior must be 'unknown' or 'paper', got {yaw_prior!r}")
    # the accuracy benchmark's gains (its runs do not estimate the IMU biases: estimate_bias=False)
    g = tuned_gains(
        observer,
        gyro_noise=GYRO_DENSITY,
        accel_noise=ACCEL_DENSITY,
        bearing_noise=VISION_NOISE,
        normal_noise=VISION_NOISE,
        vision_rate=vision_rate,
        initial_yaw_unknown=yaw_prior == "unknown",
        estimate_bias=False,
    )
    return {f"gains.{k}": v for k, v in g.items()}


def case_spec(
    scenario: str,
    estimator: str,
    draws: int,
    duration: float,
    seed: int,
    noise: bool = False,
    tuned: bool = False,
    yaw_prior: str = "unknown",
) -> Any:
    """The sweep spec of one case: ``ceil(draws / bins)`` runs in each 15-degree bin (``tuned``: the observer with
    :func:`tuned_fixed` gains; the EKF is unchanged)."""
    from ..sweep.spec import parse_spec

    edges = bins()
    per_bin = max(1, math.ceil(draws / len(edges)))
    fixed: dict[str, Any] = {"initial.uniform_attitude": True}
    if noise:
        fixed.update(_noise_fixed())
    if tuned and estimator in ("cascade", "coupled"):
        from ..sim import scenarios

        fixed.update(tuned_fixed(estimator, scenarios.get(scenario).sensors.vision_rate, yaw_prior))
    return parse_spec(
        {
            "base": scenario,
            "runs": per_bin,
            "seed": seed,
            "duration": duration,
            "estimator": estimator,
            "chunk": CHUNK,
            "fixed": fixed,
            "grid": {"initial.attitude_range_deg": edges},
        }
    )


def run(
    quick: bool,
    out: Path,
    draws: int | None = None,
    scheduler: str | None = None,
    *,
    workers: int | None = None,
    n: int | None = None,
    ekf_draws: int | None = None,
    duration: float | None = None,
    seed: int = 0,
    plot: bool = True,
    noise: bool = False,
    cases: tuple[tuple[str, str], ...] = CASES,
    progress: bool | None = None,
    tuned: bool = False,
    yaw_prior: str = "unknown",
) -> dict[str, Any]:
    """Run the benchmark; ``draws`` per observer case (default 100 quick / 1200 full; ``n`` is an alias), the
    EKF cases ``ekf_draws`` (default: ``draws / 10`` when ``draws`` > 1200, else ``draws``: the numpy EKF costs
    ~10x an observer run).  ``scheduler``/``workers`` as for ``relnav sweep`` (default: a local cluster of
    every core; ``"synchronous"``: in this process -- chosen automatically below 400 runs in all)."""
    from ..sweep.engine import connect, read_results, run_sweep

    out = Path(out)
    N = int(draws or n or (100 if quick else 1200))
    N_ekf = int(ekf_draws or (N // 10 if N > 1200 else N))
    T = float(duration or (30.0 if quick else 60.0))
    specs = {
        f"{s}/{e}": case_spec(s, e, N_ekf if e in ("ekf", "iekf") else N, T, seed, noise, tuned, yaw_prior)
        for s, e in cases
    }
    total_runs = sum(sp.runs * len(sp.points) for sp in specs.values())
    sched: Any = scheduler
    client = cluster = None
    if sched is None and total_runs < 400:
        sched = "synchronous"
    elif sched != "synchronous":
        client, cluster = connect(workers, sched)
        sched = client
    n_workers = 1 if sched == "synchronous" else len(client.scheduler_info()["workers"])
    res: dict[str, Any] = {
        "benchmark": "region_of_attraction",
        "draws": N,
        "ekf_draws": N_ekf,
        "duration_s": T,
        "seed": seed,
        "bin_deg": BIN_DEG,
        "workers": n_workers,
        "machine": machine_info(),
        "gains": (f"tuned_gains for the accuracy benchmark's noise, yaw prior {yaw_prior}" if tuned else "paper §5"),
        "criterion": f"attitude < {CONVERGED_DEG} deg and position < {CONVERGED_M} m until the end",
        "noise": NOISE_SOURCES if noise else "none (the paper's noise-free §5 data)",
        "stratification": "equal draws per 15-degree bin of the initial attitude error, uniform "
        "on SO(3) within the bin",
        "cases": {},
    }
    try:
        for key, sp in specs.items():
            d = out / "roa-runs" / f"{key.replace('/', '-')}-{sp.digest()}"
            rep = run_sweep(sp, d, scheduler=sched, progress=progress, log=None)
            df = read_results(d)
            res["cases"][key] = _summarise(key, sp, df, rep.wall_s, rep.runs)
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    rows = []
    for key, c in res["cases"].items():
        lo, hi = c["uniform_so3"]["ci95"]
        rows.append(
            (
                key,
                c["draws"],
                c["uniform_so3"]["fraction"],
                f"[{lo:.4f}, {hi:.4f}]",
                c["by_initial_angle"]["fraction"][1],
                c["convergence_time_p5_p50_p95_s"][1],
                c["cpu_ms_per_run"],
                c["projected_wall_64_workers_s"],
            )
        )
    txt = table(
        [
            "scenario/estimator",
            "draws",
            "converged (SO(3))",
            "95% CI",
            "15-30 deg",
            "t_conv p50 [s]",
            "ms/run",
            "64 workers [s]",
        ],
        rows,
        title=f"Region of attraction: initial attitudes stratified by 15-degree bins (uniform on SO(3) within "
        f"each) + §5 position/velocity errors, {T:.0f} s, "
        + ("realistic noise" if noise else "noise-free")
        + f", {n_workers} worker(s)",
    )
    print(txt)
    res["table"] = txt
    if plot:
        res["png"] = str(_plot(res["cases"], out / "roa.png"))
    write_json(out, "roa", res)
    return res


def _summarise(key: str, spec: Any, df: Any, wall: float, ran: int) -> dict[str, Any]:
    edges = bins()
    k = [int(df.loc[df["point"] == i, "converged"].sum()) for i in range(len(edges))]
    n = [int((df["point"] == i).sum()) for i in range(len(edges))]
    ci = [clopper_pearson(a, b) for a, b in zip(k, n)]
    ct = df["convergence_time_s"].to_numpy()
    conv = np.isfinite(ct)
    cpu = float(df["wall_time_s"].sum())  # worker busy time: the measured per-run cost, whatever the load split
    scen, est = key.split("/")
    return {
        "scenario": scen,
        "estimator": est,
        "draws": int(len(df)),
        "runs_per_bin": spec.runs,
        "uniform_so3": uniform_so3_estimate(edges, k, n),
        # converged under the uniform measure on SO(3) (the bins reweighted); unweighted over the draws below
        "fraction_converged": uniform_so3_estimate(edges, k, n)["fraction"],
        "fraction_converged_draws": float(conv.mean()),
        "convergence_time_p5_p50_p95_s": list(np.nanpercentile(ct, [5, 50, 95])) if conv.any() else [None] * 3,
        "final_attitude_deg_p50_p95": list(np.percentile(df["attitude_error_deg"], [50, 95])),
        "final_position_m_p50_p95": list(np.percentile(df["position_error_m"], [50, 95])),
        "diverged_nonfinite": int(np.sum(~np.isfinite(df["position_error_m"].to_numpy()))),
        "wall_s_this_call": wall,
        "runs_this_call": ran,
        "cpu_s_total": cpu,
        "cpu_ms_per_run": 1e3 * cpu / max(1, len(df)),
        "projected_wall_64_workers_s": cpu / 64.0,
        "by_initial_angle": {
            "bin_edges_deg": [e[0] for e in edges] + [edges[-1][1]],
            "count": n,
            "converged": k,
            "fraction": [a / b if b else None for a, b in zip(k, n)],
            "ci95_lo": [c[0] for c in ci],
            "ci95_hi": [c[1] for c in ci],
            "weight_uniform_so3": [uniform_so3_fraction(lo, hi) for lo, hi in edges],
        },
    }


def _plot(cases: dict[str, Any], path: Path) -> Path:
    from ..plot import mpl

    plt = mpl()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7.5, 4.4))
    for j, (key, c) in enumerate(cases.items()):
        b = c["by_initial_angle"]
        e = np.asarray(b["bin_edges_deg"])
        mid = 0.5 * (e[1:] + e[:-1]) + (j - len(cases) / 2) * 0.8  # dodge the error bars
        f = 100 * np.array([np.nan if x is None else x for x in b["fraction"]])
        lo = 100 * np.asarray(b["ci95_lo"])
        hi = 100 * np.asarray(b["ci95_hi"])
        ax.errorbar(
            mid,
            f,
            yerr=[f - lo, hi - f],
            marker="o",
            ms=3,
            capsize=2,
            ls="--" if "ekf" in key else "-",
            label=f"{key} ({100 * c['uniform_so3']['fraction']:.2f} %)",
        )
    first = next(iter(cases.values()), None)
    if first is not None:
        b = first["by_initial_angle"]
        ax.text(
            0.01,
            0.02,
            f"{b['count'][0]} draws per bin (first case); Clopper-Pearson 95 % intervals; legend: "
            f"converged under the uniform measure on SO(3)",
            transform=ax.transAxes,
            fontsize=7,
            color="0.3",
        )
    ax.set_xlabel("initial attitude error [deg]")
    ax.set_ylabel("converged [%]")
    ax.set_xlim(0, 180)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left", bbox_to_anchor=(0.0, 0.06))
    ax.set_title("Converged fraction vs initial attitude error (1 deg / 10 cm)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    """``python -m relnav.bench.roa [--quick] [--draws N] [--ekf-draws N] [--scheduler ADDR] [--workers N] [--out DIR]``
    (the entry point until ``relnav bench`` grows these options)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m relnav.bench.roa")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--draws", type=int)
    ap.add_argument("--ekf-draws", type=int)
    ap.add_argument("--scheduler")
    ap.add_argument("--workers", type=int)
    ap.add_argument("--out", default="bench-out")
    ap.add_argument("--case", action="append", help="scenario/estimator (repeatable; default: all)")
    ap.add_argument(
        "--tuned",
        action="store_true",
        help="the observers with tuned_gains for the accuracy benchmark's noise (still noise-free data)",
    )
    ap.add_argument(
        "--yaw-prior",
        choices=("unknown", "paper"),
        default="unknown",
        help="with --tuned: the coupled observer told its initial yaw is unknown (p0_theta = pi^2/3, "
        "default: the draws are uniform on SO(3)) or the paper's p0_theta",
    )
    a = ap.parse_args(argv)
    cases = tuple(tuple(c.split("/")) for c in a.case) if a.case else CASES  # type: ignore[misc]
    run(
        a.quick,
        Path(a.out),
        draws=a.draws,
        ekf_draws=a.ekf_draws,
        scheduler=a.scheduler,
        workers=a.workers,
        cases=cases,
        tuned=a.tuned,
        yaw_prior=a.yaw_prior,
    )  # type: ignore[arg-type]
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
