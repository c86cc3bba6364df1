"""Benchmark 4 -- Monte Carlo scaling: wall time of :func:`relnav.montecarlo.run_montecarlo` against the number of
runs (shortened duration), on 1 worker and on all cores; cost per run; where it stops scaling.  Sizes whose
predicted time exceeds the budget are extrapolated from the largest measured size (linear in the runs: the
engine cuts the runs into fixed chunks of 25), and marked so.

Then the sweep engine (full run only): the per-run cost of a sweep of ``sweep_tasks`` tasks of
``sweep_chunk`` runs on a local Dask cluster of 1 worker and of all cores, against the single-process batch kernel
(``run_offline`` on ``sweep_chunk`` runs at once) timed in the same run."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

from ..montecarlo import CHUNK, run_batch, run_montecarlo
from ..sim import scenarios
from .common import Timer, machine_info, table, write_json


def _warm(sc: Any) -> None:
    run_batch(sc, 0, range(2))


def sweep_scaling(
    out: Path, *, tasks: int = 100, chunk: int = 100, duration: float = 20.0, workers: tuple[int, ...] = (1, 2)
) -> dict[str, Any]:
    """Per-run cost of the sweep engine against the batch kernel, and the speed-up of more local workers."""
    import numpy as np

    from ..sweep.engine import read_results, run_sweep
    from ..sweep.spec import parse_spec

    spec = parse_spec(
        {
            "base": "paper-cascade",
            "runs": chunk,
            "seed": 0,
            "duration": duration,
            "chunk": chunk,
            "grid": {"gains.k_R": [float(x) for x in np.round(np.linspace(1.5, 3.5, tasks), 6)]},
        }
    )
    sc = spec.scenario(0)
    run_batch(sc, 0, range(2))  # compile / load the kernel cache outside the timing
    with Timer() as tk:
        for i in range(3):
            run_batch(spec.scenario(i), 0, range(chunk))
    ref_ms = 1e3 * tk.dt / (3 * chunk)
    res: dict[str, Any] = {
        "tasks": tasks,
        "runs_per_task": chunk,
        "duration_s": duration,
        "batch_kernel_ms_per_run": ref_ms,
        "workers": {},
    }
    from ..sweep.engine import connect

    for w in workers:
        d = out / "scaling-sweep" / f"w{w}"
        if d.exists():
            import shutil

            shutil.rmtree(d)
        client, cluster = connect(w)
        try:  # start-up and kernel loading outside the timing: every worker runs a tiny batch first
            client.run(_warm, sc)
            rep = run_sweep(spec, d, scheduler=client, progress=False, log=None)
        finally:
            client.close()
            cluster.close()
        df = read_results(d)
        busy = float(df["wall_time_s"].sum())
        res["workers"][w] = {
            "wall_s": rep.wall_s,
            "wall_ms_per_run": 1e3 * rep.wall_s / rep.runs,
            "task_ms_per_run": 1e3 * busy / rep.runs,
            "task_cost_vs_kernel": 1e3 * busy / rep.runs / ref_ms,
            "wall_x_workers_vs_kernel": 1e3 * rep.wall_s * w / rep.runs / ref_ms,
        }
    if 1 in res["workers"]:
        for w in workers:
            res["workers"][w]["speedup_vs_1"] = res["workers"][1]["wall_s"] / res["workers"][w]["wall_s"]
    return res


def run(
    quick: bool,
    out: Path,
    *,
    sizes: tuple[int, ...] | None = None,
    duration: float | None = None,
    budget_s: float | None = None,
    sweep: bool | None = None,
) -> dict[str, Any]:
    sizes = sizes or ((10, 100, 1000) if quick else (10, 100, 1000, 10000))
    T = duration or (2.0 if quick else 5.0)
    budget = budget_s or (40.0 if quick else 240.0)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    sc = dataclasses.replace(scenarios.get("paper-cascade"), duration=T)
    res: dict[str, Any] = {
        "benchmark": "scaling",
        "scenario": sc.name,
        "duration_s": T,
        "chunk": CHUNK,
        "machine": machine_info(),
        "points": [],
    }
    per_run: dict[int, float] = {}
    rows = []
    for workers in sorted({1, cores}):
        for n in sizes:
            pred = per_run.get(workers, 0.0) * n
            if pred > budget:
                wall, how = pred, "extrapolated"
            else:
                r = run_montecarlo(sc, runs=n, seed=0, workers=workers, progress=False)
                wall, how = r.wall_time, "measured"
                per_run[workers] = wall / n
            pt = {
                "runs": n,
                "workers": workers,
                "wall_s": wall,
                "per_run_ms": 1e3 * wall / n,
                "run_s_per_wall_s": n * T / wall,
                "how": how,
            }
            res["points"].append(pt)
            rows.append((n, workers, wall, pt["per_run_ms"], pt["run_s_per_wall_s"], how))
    # speed-up of all cores over one at each size measured on both
    sp = {}
    for n in sizes:
        a = [p for p in res["points"] if p["runs"] == n and p["how"] == "measured"]
        w = {p["workers"]: p["wall_s"] for p in a}
        if 1 in w and cores in w and cores > 1:
            sp[n] = w[1] / w[cores]
    res["speedup_all_cores"] = sp
    txt = table(
        ["runs", "workers", "wall [s]", "per run [ms]", "run-s/wall-s", ""],
        rows,
        title=f"Monte Carlo scaling, {sc.name} shortened to {T:.0f} s ({cores} cores available; chunks of "
        f"{CHUNK} runs)",
    )
    if sp:
        txt += "\nspeed-up with all cores: " + ", ".join(f"{n} runs x{s:.2f}" for n, s in sp.items())
    if sweep if sweep is not None else not quick:
        sw = sweep_scaling(out, workers=tuple(sorted({1, cores})))
        res["sweep"] = sw
        rows = [
            (
                w,
                v["wall_s"],
                v["wall_ms_per_run"],
                v["task_ms_per_run"],
                v["task_cost_vs_kernel"],
                v.get("speedup_vs_1", float("nan")),
            )
            for w, v in sw["workers"].items()
        ]
        txt += "\n\n" + table(
            ["workers", "wall [s]", "wall/run [ms]", "task time/run [ms]", "task vs kernel", "speed-up"],
            rows,
            title=f"Sweep engine (local Dask cluster): {sw['tasks']} tasks x {sw['runs_per_task']} "
            f"runs of {sw['duration_s']:.0f} s; batch kernel alone "
            f"{sw['batch_kernel_ms_per_run']:.3g} ms/run (1 process, same run)",
        )
    print(txt)
    res["table"] = txt
    write_json(out, "scaling", res)
    return res
