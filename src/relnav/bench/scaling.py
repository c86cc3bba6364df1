"""Benchmark 4 -- Monte Carlo scaling: wall time of :func:`relnav.montecarlo.run_montecarlo` against the number of
runs (shortened duration), on 1 worker and on all cores; cost per run; where it stops scaling.  Sizes whose
predicted time exceeds the budget are extrapolated from the largest measured size (linear in the runs: the
engine cuts the runs into fixed chunks of 25), and marked so."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

from ..montecarlo import CHUNK, run_montecarlo
from ..sim import scenarios
from ._common import machine_info, table, write_json


def run(quick: bool, out: Path, *, sizes: tuple[int, ...] | None = None, duration: float | None = None,
        budget_s: float | None = None) -> dict[str, Any]:
    sizes = sizes or ((10, 100, 1000) if quick else (10, 100, 1000, 10000))
    T = duration or (2.0 if quick else 5.0)
    budget = budget_s or (40.0 if quick else 240.0)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    sc = dataclasses.replace(scenarios.get("paper-cascade"), duration=T)
    res: dict[str, Any] = {"benchmark": "scaling", "scenario": sc.name, "duration_s": T, "chunk": CHUNK,
                           "machine": machine_info(), "points": []}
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
            pt = {"runs": n, "workers": workers, "wall_s": wall, "per_run_ms": 1e3 * wall / n,
                  "run_s_per_wall_s": n * T / wall, "how": how}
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
    txt = table(["runs", "workers", "wall [s]", "per run [ms]", "run-s/wall-s", ""], rows,
                title=f"Monte Carlo scaling, {sc.name} shortened to {T:.0f} s ({cores} cores available; chunks of "
                      f"{CHUNK} runs)")
    if sp:
        txt += "\nspeed-up with all cores: " + ", ".join(f"{n} runs x{s:.2f}" for n, s in sp.items())
    print(txt)
    res["table"] = txt
    write_json(out, "scaling", res)
    return res
