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


#: confidence level of the success-rate intervals
CONFIDENCE = 0.95
#: how long ``--scheduler`` tries to reach its scheduler
SCHEDULER_TIMEOUT = "20s"


def clopper_pearson(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The exact (Clopper-Pearson) two-sided interval of a binomial proportion, ``k`` successes in ``n`` runs:
    the bounds ``B(a/2; k, n-k+1)`` and ``B(1-a/2; k+1, n-k)`` of the beta quantiles (``a = 1 - confidence``;
    0 and 1 at ``k = 0`` and ``k = n``).  It covers the true rate with at least ``confidence`` for every rate,
    unlike the normal approximation, which fails near 0 and 1 -- where landing success rates are."""
    from scipy.stats import beta

    if not (isinstance(n, (int, np.integer)) and n >= 1 and 0 <= k <= n):
        raise ValueError(f"need 0 <= k <= n and n >= 1, got k={k}, n={n}")
    if not 0 < confidence < 1:
        raise ValueError("confidence must be in (0, 1)")
    a = 1.0 - confidence
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def failure_category(r: LandingResult) -> str:
    """Why a run failed: its end (``missed the deck``, ``flew away``, ``time limit``) or, for a touchdown that
    is not a success, the criteria it broke (``off-pad`` beyond :data:`SUCCESS_RADIUS`, ``hard`` above
    :data:`SUCCESS_VZ`, ``tilted`` beyond :data:`SUCCESS_TILT_DEG`, joined by ``+``); ``success`` otherwise."""
    if r.success:
        return "success"
    if not r.touched_down:
        return r.reason
    broke = [
        name
        for name, bad in (
            ("off-pad", r.position_error_m > SUCCESS_RADIUS),
            ("hard", r.vertical_speed_mps > SUCCESS_VZ),
            ("tilted", r.attitude_mismatch_deg > SUCCESS_TILT_DEG),
        )
        if bad
    ]
    return "+".join(broke) or r.reason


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
        failures: dict[str, int] = {}
        for r in rs:
            if not r.success:
                c = failure_category(r)
                failures[c] = failures.get(c, 0) + 1
        observer = self.scenario.observer if self.estimator == "relnav" else self.estimator
        n_ok = sum(bool(r.success) for r in rs)
        return {
            "runs": len(rs),
            "seed": self.seed,
            "scenario": self.scenario.name,
            "estimator": self.estimator,
            "observer": observer,
            "vision": "rendered images (detect + measure)" if self.extra.get("images") else "synthetic",
            "success_rate": n_ok / len(rs),
            "successes": n_ok,
            "success_ci95": list(clopper_pearson(n_ok, len(rs))),
            "touchdown_rate": len(td) / len(rs),
            "touchdown_ci95": list(clopper_pearson(len(td), len(rs))),
            "touchdown": {k: _pct([getattr(r, k) for r in td]) for k in TOUCHDOWN_KEYS},
            "time_to_land_s": _pct([r.time_to_land_s for r in td]),
            "wave_offs": float(np.mean([r.wave_offs for r in rs])),
            "outcomes": reasons,
            "failure_categories": failures,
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


def _chunk(
    scenario: LandingScenario, estimator: str, seed: int, runs: int, start: int, stop: int, record: bool, images: bool
) -> list[LandingResult]:
    """Runs ``start..stop-1`` of a campaign (one Dask task): each run's child is re-derived from the campaign
    seed, so a task carries a few integers and its results do not depend on how the runs are split."""
    children = np.random.SeedSequence(seed).spawn(runs)
    return [
        run_landing(scenario, estimator, children[i], run=i, record=record, images=images) for i in range(start, stop)
    ]


def _run_dask(
    scheduler: Any,
    scenario: LandingScenario,
    estimator: str,
    seed: int,
    runs: int,
    record: bool,
    images: bool,
    chunk: int,
    done: Callable[[int], None],
) -> tuple[list[LandingResult], int]:
    """The runs on a Dask cluster: ``scheduler`` an address (``tcp://host:port``) or a
    ``dask.distributed.Client``.  As the sweep engine does (:mod:`relnav.sweep.engine`): tasks of ``chunk``
    runs submitted through a bounded window refilled as tasks finish, a failing task stops the campaign,
    futures released as their results arrive, unfinished ones cancelled.  Returns the results in run order and
    the number of worker threads."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("relnav land --scheduler needs dask.distributed: pip install 'relnav[sweep]'") from e
    from ..errors import ConfigError, RelnavError

    own = not isinstance(scheduler, Client)
    if own:
        try:
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT)
        except (OSError, TimeoutError, ValueError) as e:
            raise ConfigError(f"cannot reach the scheduler {scheduler!r}: {e}", where="--scheduler") from None
    else:
        client = scheduler
    bounds = [(a, min(a + chunk, runs)) for a in range(0, runs, chunk)]
    queue = iter(bounds)
    futures: dict[Any, tuple[int, int]] = {}
    out: dict[int, LandingResult] = {}
    tag = f"{scenario.name}-{estimator}-{seed}-{runs}-{int(images)}"

    def submit() -> Any:
        b = next(queue, None)
        if b is None:
            return None
        fut = client.submit(
            _chunk,
            scenario,
            estimator,
            seed,
            runs,
            b[0],
            b[1],
            record,
            images,
            key=f"relnav-land-{tag}-{b[0]}",
            pure=False,
        )
        futures[fut] = b
        return fut

    threads = max(1, sum(client.nthreads().values()))
    window = max(16, 4 * threads)
    try:
        pending = as_completed([f for f in (submit() for _ in range(window)) if f is not None])
        for fut in pending:
            nxt = submit()
            if nxt is not None:
                pending.add(nxt)
            b = futures[fut]
            try:
                rs = fut.result()
            except Exception as e:
                raise RelnavError(f"runs {b[0]}-{b[1] - 1} failed: {type(e).__name__}: {e}") from e
            for r in rs:
                out[r.run] = r
            done(len(out))
            fut.release()
    finally:
        left = [f for f in futures if not f.done()]
        if left:
            try:
                client.cancel(left)
            except Exception:  # noqa: BLE001 - the scheduler may be gone already
                pass
        if own:
            client.close()
    return [out[i] for i in range(runs)], threads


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
    scheduler: Any = None,
    chunk: int = 10,
) -> CampaignResult:
    """Fly ``runs`` landings (default: the scenario's) in ``workers`` processes; ``progress``: True for a tqdm
    bar (if tqdm is installed), or a callback ``(done, total)``; ``images``: rendered images in the loop
    (:func:`.loop.run_landing`).  The compiled code the runs need is compiled (or loaded) once here, before any
    worker starts (:func:`relnav._jit.ensure_compiled`); ``report`` gets a line when that compile is needed
    (default: stderr; None for silence).  ``scheduler``: run on Dask instead of local processes -- an address
    (``tcp://host:port``) or a ``dask.distributed.Client`` -- in tasks of ``chunk`` runs (``workers`` is then
    the cluster's); the results are the same as with local workers."""
    runs = scenario.runs if runs is None else int(runs)
    seed = scenario.seed if seed is None else int(seed)
    if runs < 1:
        raise ValueError("runs must be >= 1")
    if chunk < 1:
        raise ValueError("chunk must be >= 1")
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
        if scheduler is not None:

            def done(k: int) -> None:
                if bar is not None:
                    bar.update(k - bar.n)
                if cb is not None:
                    cb(k, runs)

            results, workers = _run_dask(scheduler, scenario, estimator, seed, runs, record, images, chunk, done)
        elif workers == 1:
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


def _ci(s: dict[str, Any], key: str) -> str:
    ci = s.get(key)
    return "n/a" if ci is None else f"{100 * ci[0]:.1f}-{100 * ci[1]:.1f} % at 95 %"


def format_summary(s: dict[str, Any]) -> str:
    """A few readable lines of a summary."""

    def f(p: list[float] | None, unit: str, fmt: str = ".3f") -> str:
        return "n/a" if p is None else " / ".join(format(x, fmt) for x in p) + f" {unit}"

    td = s["touchdown"]
    return "\n".join(
        [
            f"{s['scenario']} / {s['estimator']} ({s['observer']}): {s['runs']} runs, seed {s['seed']}, "
            f"{s['wall_time_s']:.1f} s wall",
            f"  success {100 * s['success_rate']:.1f} % [{_ci(s, 'success_ci95')}] (touched down "
            f"{100 * s['touchdown_rate']:.1f} %), "
            f"wave-offs {s['wave_offs']:.2f} per run, outcomes {s['outcomes']}",
            f"  touchdown p5/p50/p95: position {f(td['position_error_m'], 'm')}, vertical speed "
            f"{f(td['vertical_speed_mps'], 'm/s', '.2f')}, horizontal speed {f(td['horizontal_speed_mps'], 'm/s', '.2f')}, "
            f"tilt mismatch {f(td['attitude_mismatch_deg'], 'deg', '.1f')}",
            f"  time to land p5/p50/p95: {f(s['time_to_land_s'], 's', '.1f')}",
        ]
    )


__all__ = [
    "CONFIDENCE",
    "CampaignResult",
    "TOUCHDOWN_KEYS",
    "clopper_pearson",
    "failure_category",
    "format_summary",
    "run_campaign",
]
