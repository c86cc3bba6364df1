"""The sweep engine: tasks, the Dask runner, Parquet results written as tasks finish, resume.

A **task** is one batch of runs of one grid point (``chunk`` runs, the last one shorter), run by
:func:`relnav.montecarlo.run_batch` -- the Monte Carlo engine's unit of work, so a task's numbers depend only
on the point's scenario, the spec seed and its run indices: never on the worker, the number of workers or the
order in which tasks finish.  The client writes each finished task as ``DIR/results/part-<task>.parquet``
(write to a hidden temporary file, then rename: a file is complete or absent), so an interrupted sweep keeps
what finished and a re-run skips it.  ``DIR/sweep.json`` records the canonical spec; a different spec into the
same ``DIR`` is an error naming the first difference.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import ConfigError, RelnavError
from ..montecarlo import CONVERGED_DEG, CONVERGED_M, convergence_time, run_batch
from ..sim.scenarios import Scenario
from .spec import SweepSpec, column_value, difference

Array = np.ndarray

#: the per-run result columns after the point keys (units in the names)
RUN_COLUMNS = ("point", "run", "seed", "initial_attitude_error_deg", "attitude_error_deg", "position_error_m",
               "velocity_error_mps", "converged", "convergence_time_s", "wall_time_s")
METRICS = ("attitude_error_deg", "position_error_m", "velocity_error_mps", "converged", "convergence_time_s")
MANIFEST = "sweep.json"
RESULTS = "results"


@dataclass(frozen=True)
class Task:
    """Runs ``start .. stop-1`` of grid point ``point``; ``id`` names its result file."""

    id: str
    point: int
    start: int
    stop: int


@dataclass(frozen=True)
class SweepReport:
    """What one call of :func:`run_sweep` did: tasks in the sweep, found finished, run now; wall time [s]."""

    out: Path
    total: int
    skipped: int
    ran: int
    wall_s: float
    runs: int


def make_tasks(spec: SweepSpec) -> list[Task]:
    """Every task of the sweep, in point order, each of at most ``spec.chunk`` runs."""
    return [Task(f"p{p:06d}-r{a:07d}", p, a, min(spec.runs, a + spec.chunk))
            for p in range(len(spec.points)) for a in range(0, spec.runs, spec.chunk)]


def run_task(scenario: Scenario, seed: int, start: int, stop: int, estimator: str,
             record_rate: float) -> dict[str, Array]:
    """The per-run metrics of runs ``start .. stop-1`` (the function the workers execute).

    Final attitude error [deg], position error [m], velocity error [m/s] at the last recorded time; converged:
    attitude < 1 deg and position < 0.1 m from some recorded time on until the end (``relnav reproduce``'s
    criterion), convergence time that time [s] (NaN if not converged); wall time: the task's wall time shared
    equally by its runs [s]."""
    b = run_batch(scenario, seed, range(start, stop), record_rate=record_rate, estimator=estimator)
    att = b.errors["attitude_deg"]
    ok = (att < CONVERGED_DEG) & (b.errors["position"] < CONVERGED_M)
    ct = convergence_time(b.t, ok)
    n = stop - start
    return {"run": b.runs, "seed": b.seeds, "initial_attitude_error_deg": b.initial.attitude_error_deg,
            "attitude_error_deg": att[-1], "position_error_m": b.errors["position"][-1],
            "velocity_error_mps": b.errors["velocity"][-1], "converged": np.isfinite(ct),
            "convergence_time_s": ct, "wall_time_s": np.full(n, b.wall_time / n)}


def _table(spec: SweepSpec, task: Task, cols: dict[str, Array]) -> Any:
    import pyarrow as pa

    n = task.stop - task.start
    pt = spec.points[task.point]
    data: dict[str, Any] = {"point": pa.array(np.full(n, task.point, dtype=np.int32))}
    for k in spec.keys:
        data[k] = pa.array([column_value(pt[k])] * n)
    for k in RUN_COLUMNS[1:]:
        data[k] = pa.array(cols[k])
    return pa.table(data)


def _write(results: Path, task: Task, table: Any) -> None:
    import pyarrow.parquet as pq

    tmp = results / f".part-{task.id}.parquet.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, results / f"part-{task.id}.parquet")


def prepare(spec: SweepSpec, out: str | Path) -> tuple[Path, set[str]]:
    """Create or check ``out``: its manifest must hold the same canonical spec.  Returns the results directory
    and the ids of the tasks already finished there."""
    out = Path(out)
    results = out / RESULTS
    man = out / MANIFEST
    canon = spec.canonical()
    if man.exists():
        try:
            old = json.loads(man.read_text())["spec"]
        except (ValueError, KeyError) as e:
            raise ConfigError(f"{man} is not a sweep manifest ({e})", where="--out") from None
        diff = difference(old, canon)
        if diff is not None:
            raise ConfigError(f"{out} holds a different sweep: {diff}; use another --out (or delete {out})",
                              where="--out")
    elif results.exists() and any(results.iterdir()):
        raise ConfigError(f"{results} holds results but no {MANIFEST}: not a sweep directory", where="--out")
    results.mkdir(parents=True, exist_ok=True)
    if not man.exists():
        tmp = out / f".{MANIFEST}.tmp"
        tmp.write_text(json.dumps({"spec": canon, "digest": spec.digest(), "keys": spec.keys,
                                   "points": [{k: column_value(v) for k, v in p.items()} for p in spec.points],
                                   "source": spec.source}, indent=1) + "\n")
        os.replace(tmp, man)
    for stale in results.glob(".part-*.tmp"):  # left by a kill during a write: never a finished task
        stale.unlink()
    done = {p.name[len("part-"):-len(".parquet")] for p in results.glob("part-*.parquet")}
    return results, done


class _Progress:
    """tqdm on a terminal; otherwise a line to stderr at every tenth of the tasks."""

    def __init__(self, total: int, initial: int, enabled: bool | None) -> None:
        self.total, self.n, self.initial, self.t0, self.next = total, initial, initial, time.perf_counter(), 0.1
        self.bar = None
        self.text = False
        if enabled is False:
            return
        if enabled or sys.stderr.isatty():
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, initial=initial, unit="task", desc="sweep", smoothing=0.1)
                return
            except ImportError:  # pragma: no cover
                pass
        self.text = True

    def update(self) -> None:
        self.n += 1
        if self.bar is not None:
            self.bar.update(1)
        elif self.text and (self.n - self.initial) / max(1, self.total - self.initial) >= self.next - 1e-9:
            self.next += 0.1
            el = time.perf_counter() - self.t0
            left = el / max(1, self.n - self.initial) * (self.total - self.n)
            print(f"sweep: {self.n}/{self.total} tasks, {el:.0f} s elapsed, ~{left:.0f} s left", file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def connect(workers: int | None = None, scheduler: str | None = None) -> tuple[Any, Any]:
    """A Dask client: on ``scheduler`` (an address) or on a new local cluster of ``workers`` single-threaded
    processes (default: the usable cores).  Returns ``(client, cluster or None)``; close both when done."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("relnav sweep needs dask.distributed: pip install 'relnav[sweep]'") from e
    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError) as e:
            raise ConfigError(f"cannot reach the scheduler {scheduler!r}: {e}", where="--scheduler") from None
    n = workers or (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()) or 1
    cluster = LocalCluster(n_workers=int(n), threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=logging.ERROR)
    return Client(cluster), cluster


def run_sweep(spec: SweepSpec, out: str | Path, *, workers: int | None = None, scheduler: str | Any | None = None,
              progress: bool | None = None, log: Callable[[str], None] | None = print) -> SweepReport:
    """Run every unfinished task of ``spec`` into ``out`` (see the module docstring).

    ``scheduler``: None -- a local cluster of ``workers`` processes (default: the usable cores);
    ``"tcp://host:port"`` -- an existing Dask scheduler (its workers need relnav installed; the client writes
    the results, so ``out`` is local to the caller); ``"synchronous"`` -- in this process, no Dask; or a
    ``dask.distributed.Client`` to use as it is.  Ctrl-C keeps every finished task; a re-run resumes.
    """
    if workers is not None and workers < 1:
        raise ConfigError(f"must be >= 1, got {workers}", where="--workers")
    t0 = time.perf_counter()
    results, done = prepare(spec, out)
    all_tasks = make_tasks(spec)
    known = {t.id for t in all_tasks}
    todo = [t for t in all_tasks if t.id not in done]
    skipped = len(done & known)
    bar = _Progress(len(all_tasks), skipped, progress)
    scen = {p: spec.scenario(p) for p in sorted({t.point for t in todo})}

    def finish(task: Task, cols: dict[str, Array]) -> None:
        _write(results, task, _table(spec, task, cols))
        bar.update()

    def args(t: Task) -> tuple[Any, ...]:
        return scen[t.point], spec.seed, t.start, t.stop, spec.estimator, spec.record_rate

    try:
        if not todo:
            pass
        elif scheduler == "synchronous":
            for t in todo:
                finish(t, run_task(*args(t)))
        else:
            _run_dask(todo, args, finish, workers, scheduler, spec.digest())
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    rep = SweepReport(out=Path(out), total=len(all_tasks), skipped=skipped, ran=len(todo), wall_s=wall,
                      runs=sum(t.stop - t.start for t in todo))
    if log is not None:
        log(f"sweep: {len(spec.points)} points x {spec.runs} runs = {len(all_tasks)} tasks; {skipped} already done, "
            f"{len(todo)} run now ({rep.runs} runs) in {wall:.1f} s -> {results}")
    return rep


def _run_dask(todo: list[Task], args: Callable[[Task], tuple[Any, ...]], finish: Callable[[Task, Any], None],
              workers: int | None, scheduler: Any, digest: str) -> None:
    from dask.distributed import Client, as_completed

    own = not isinstance(scheduler, Client)
    client, cluster = connect(workers, scheduler) if own else (scheduler, None)
    futures: dict[Any, Task] = {}
    queue = iter(todo)

    def submit() -> Any:
        t = next(queue, None)
        if t is None:
            return None
        fut = client.submit(run_task, *args(t), key=f"relnav-sweep-{digest}-{t.id}", pure=False)
        futures[fut] = t
        return fut

    # a bounded window of tasks in flight, refilled as tasks finish: a sweep of 10^5 tasks neither holds 10^5
    # futures on the scheduler nor their arguments in memory; wide enough for workers that join later
    window = max(16, 4 * sum(client.nthreads().values()))
    try:
        pending = as_completed([f for f in (submit() for _ in range(window)) if f is not None])
        for fut in pending:
            nxt = submit()
            if nxt is not None:
                pending.add(nxt)
            task = futures[fut]
            try:
                cols = fut.result()
            except Exception as e:  # a failing task stops the sweep; finished tasks stay on disk
                raise RelnavError(f"task {task.id} (point {task.point}, runs {task.start}-{task.stop - 1}) "
                                  f"failed: {type(e).__name__}: {e}") from e
            finish(task, cols)
            fut.release()
    finally:
        for f in futures:
            if not f.done():
                f.cancel()
        if own:
            client.close()
            if cluster is not None:
                cluster.close()


def read_results(out: str | Path) -> Any:
    """The results of a sweep directory as a pandas DataFrame sorted by point and run (all finished tasks)."""
    import pandas as pd

    results = Path(out) / RESULTS
    files = sorted(results.glob("part-*.parquet"))
    if not files:
        raise ConfigError(f"no results in {results}", where="DIR")
    df = pd.read_parquet(results)
    return df.sort_values(["point", "run"], kind="stable").reset_index(drop=True)


__all__ = ["METRICS", "RUN_COLUMNS", "SweepReport", "Task", "connect", "make_tasks", "prepare", "read_results",
           "run_sweep", "run_task"]
