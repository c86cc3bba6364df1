"""Monte Carlo of landings: seeded runs over worker processes and the ``summary.json`` of ``relnav land``.

Run ``i`` of a campaign with seed ``S`` uses ``numpy.random.SeedSequence(S).spawn(runs)[i]`` -- the same child
whatever the number of workers and whichever estimator flies, so estimators are compared on the same deck
phases, initial conditions and sensor noise.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from .._jit import ensure_compiled, stderr_note
from .loop import SUCCESS_RADIUS, SUCCESS_TILT_DEG, SUCCESS_VZ, LandingResult, run_landing
from .scenarios import LandingScenario

TOUCHDOWN_KEYS = ("position_error_m", "vertical_speed_mps", "horizontal_speed_mps", "attitude_mismatch_deg")


def _pct(x: list[float]) -> list[float] | None:
    a = np.asarray([v for v in x if math.isfinite(v)], dtype=float)
    if a.size == 0:
        return None
    return [float(v) for v in np.percentile(a, [5, 50, 95])]


@dataclass(frozen=True)
class CampaignResult:
    """All runs of one scenario with one estimator."""

    scenario: LandingScenario
    estimator: str
    seed: int
    results: tuple[LandingResult, ...]
    wall_time_s: float
    workers: int = 1
    extra: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """The ``summary.json`` content: success rate, touchdown percentiles ``[p5, p50, p95]`` over
        the runs that touched down, time to land, mean wave-offs per run, plus counts and the scenario."""
        rs = self.results
        td = [r for r in rs if r.touched_down]
        reasons: dict[str, int] = {}
        for r in rs:
            reasons[r.reason] = reasons.get(r.reason, 0) + 1
        observer = self.scenario.observer if self.estimator == "relnav" else self.estimator
        return {
            "runs": len(rs),
            "seed": self.seed,
            "scenario": self.scenario.name,
            "estimator": self.estimator,
            "observer": observer,
            "vision": "rendered images (detect + measure)" if self.extra.get("images") else "synthetic",
            "success_rate": sum(r.success for r in rs) / len(rs),
            "touchdown_rate": len(td) / len(rs),
            "touchdown": {k: _pct([getattr(r, k) for r in td]) for k in TOUCHDOWN_KEYS},
            "time_to_land_s": _pct([r.time_to_land_s for r in td]),
            "wave_offs": float(np.mean([r.wave_offs for r in rs])),
            "outcomes": reasons,
            "success_criteria": {
                "position_error_m": SUCCESS_RADIUS,
                "vertical_speed_mps": SUCCESS_VZ,
                "attitude_mismatch_deg": SUCCESS_TILT_DEG,
                "time_limit_s": self.scenario.time_limit,
            },
            "wall_time_s": self.wall_time_s,
            "workers": self.workers,
            "per_run": [_jsonable(r.metrics()) for r in rs],
            "scenario_parameters": self.scenario.to_dict(),
        }


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
        elif isinstance(v, tuple):
            out[k] = [None if isinstance(x, float) and not math.isfinite(x) else float(x) for x in v]
        elif isinstance(v, (np.floating, np.integer, np.bool_)):
            out[k] = v.item()
        else:
            out[k] = v
    return out


def _one(args: tuple[LandingScenario, str, np.random.SeedSequence, int, bool, bool]) -> LandingResult:
    sc, est, ss, i, record, images = args
    return run_landing(sc, est, ss, run=i, record=record, images=images)


def run_campaign(
    scenario: LandingScenario,
    estimator: str = "relnav",
    runs: int | None = None,
    seed: int | None = None,
    workers: int = 1,
    record: bool = True,
    progress: Callable[[int, int], None] | bool | None = None,
    images: bool = False,
    report: Callable[[str], None] | None = stderr_note,
) -> CampaignResult:
    """Fly ``runs`` landings (default: the scenario's) in ``workers`` processes; ``progress``: True for a tqdm
    bar (if tqdm is installed), or a callback ``(done, total)``; ``images``: rendered images in the loop
    (:func:`.loop.run_landing`).  The compiled code the runs need is compiled (or loaded) once here, before any
    worker starts (:func:`relnav._jit.ensure_compiled`); ``report`` gets a line when that compile is needed
    (default: stderr; None for silence)."""
    runs = scenario.runs if runs is None else int(runs)
    seed = scenario.seed if seed is None else int(seed)
    if runs < 1:
        raise ValueError("runs must be >= 1")
    # before the workers: each would otherwise compile the same code at the same time (forked ones inherit it)
    ensure_compiled(report, offline=False, streaming=estimator in ("relnav", "cascade", "coupled"), vision=images)
    children = np.random.SeedSequence(seed).spawn(runs)
    jobs = [(scenario, estimator, children[i], i, record, images) for i in range(runs)]
    bar = None
    cb: Callable[[int, int], None] | None = progress if callable(progress) else None
    if progress is True:
        try:
            from tqdm import tqdm

            bar = tqdm(total=runs, desc=f"{scenario.name}/{estimator}", unit="run", leave=False)
        except ImportError:  # pragma: no cover - optional extra
            bar = None
    t0 = time.perf_counter()
    results: list[LandingResult] = []
    workers = max(1, min(int(workers), runs))
    try:
        if workers == 1:
            for j in jobs:
                results.append(_one(j))
                if bar is not None:
                    bar.update(1)
                if cb is not None:
                    cb(len(results), runs)
        else:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(max_workers=workers) as ex:
                for r in ex.map(_one, jobs, chunksize=1):
                    results.append(r)
                    if bar is not None:
                        bar.update(1)
                    if cb is not None:
                        cb(len(results), runs)
    finally:
        if bar is not None:
            bar.close()
    return CampaignResult(
        scenario=scenario,
        estimator=estimator,
        seed=seed,
        results=tuple(results),
        wall_time_s=time.perf_counter() - t0,
        workers=workers,
        extra={"images": images},
    )


def format_summary(s: dict[str, Any]) -> str:
    """A few readable lines of a summary."""

    def f(p: list[float] | None, unit: str, fmt: str = ".3f") -> str:
        return "n/a" if p is None else " / ".join(format(x, fmt) for x in p) + f" {unit}"

    td = s["touchdown"]
    return "\n".join(
        [
            f"{s['scenario']} / {s['estimator']} ({s['observer']}): {s['runs']} runs, seed {s['seed']}, "
            f"{s['wall_time_s']:.1f} s wall",
            f"  success {100 * s['success_rate']:.1f} %  (touched down {100 * s['touchdown_rate']:.1f} %), "
            f"wave-offs {s['wave_offs']:.2f} per run, outcomes {s['outcomes']}",
            f"  touchdown p5/p50/p95: position {f(td['position_error_m'], 'm')}, vertical speed "
            f"{f(td['vertical_speed_mps'], 'm/s', '.2f')}, horizontal speed {f(td['horizontal_speed_mps'], 'm/s', '.2f')}, "
            f"tilt mismatch {f(td['attitude_mismatch_deg'], 'deg', '.1f')}",
            f"  time to land p5/p50/p95: {f(s['time_to_land_s'], 's', '.1f')}",
        ]
    )


__all__ = ["CampaignResult", "TOUCHDOWN_KEYS", "format_summary", "run_campaign"]
