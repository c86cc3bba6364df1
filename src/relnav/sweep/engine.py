"""The sweep engine: tasks, the Dask runner, Parquet results written as tasks finish, resume.

A **task** is one batch of runs of one grid point (``chunk`` runs, the last one shorter), run by
:func:`relnav.montecarlo.run_batch` -- the Monte Carlo engine's unit of work, so a task's numbers depend only
on the point's scenario, the spec seed and its run indices: never on the worker, the number of workers or the
order in which tasks finish.  The client writes each finished task as ``DIR/results/part-<task>.parquet``
(write to a hidden temporary file, then rename: a file is complete or absent; Parquet page checksums), so an
interrupted sweep keeps what finished and a re-run skips it.  A re-run reads every finished file first: one that
is damaged (truncated, a page that fails its checksum, rows that are not its task's) is moved to ``DIR/damaged/``
with a warning and its task runs again.  ``DIR/sweep.json`` records the canonical spec; a different spec into the
same ``DIR`` is an error naming the first difference.

The local cluster listens on 127.0.0.1 only and serves no dashboard unless asked (``dashboard=PORT``).  Its
worker processes never see a Ctrl-C (it is blocked in them): this process stops them and keeps what finished.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import sys
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import ConfigError, RelnavError
from ..filecheck import read_text
from ..montecarlo import CONVERGED_DEG, CONVERGED_M, convergence_time, run_batch
from ..sim.scenarios import Scenario
from .spec import GeneratedSpec, SweepSpec, column_value, difference, resolve

Array = np.ndarray

#: the per-run result columns after the point keys (units in the names)
RUN_COLUMNS = (
    "point",
    "run",
    "seed",
    "initial_attitude_error_deg",
    "attitude_error_deg",
    "position_error_m",
    "velocity_error_mps",
    "converged",
    "convergence_time_s",
    "wall_time_s",
)
METRICS = ("attitude_error_deg", "position_error_m", "velocity_error_mps", "converged", "convergence_time_s")
MANIFEST = "sweep.json"
RESULTS = "results"
DAMAGED = "damaged"
#: a manifest lists every point: ~100 bytes each
MAX_MANIFEST_BYTES = 256 * 2**20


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


def make_tasks(spec: SweepSpec | GeneratedSpec) -> list[Task]:
    """Every task of the sweep, in point order, each of at most ``spec.chunk`` runs."""
    return [
        Task(f"p{p:06d}-r{a:07d}", p, a, min(spec.runs, a + spec.chunk))
        for p in range(len(spec.points))
        for a in range(0, spec.runs, spec.chunk)
    ]


def run_task(
    scenario: Scenario, seed: int, start: int, stop: int, estimator: str, record_rate: float
) -> dict[str, Array]:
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
    return {
        "run": b.runs,
        "seed": b.seeds,
        "initial_attitude_error_deg": b.initial.attitude_error_deg,
        "attitude_error_deg": att[-1],
        "position_error_m": b.errors["position"][-1],
        "velocity_error_mps": b.errors["velocity"][-1],
        "converged": np.isfinite(ct),
        "convergence_time_s": ct,
        "wall_time_s": np.full(n, b.wall_time / n),
    }


def run_generated_task(task: str, seeds: list[int], first: int, options: dict[str, Any]) -> dict[str, Any]:
    """What a worker runs for a :class:`GeneratedSpec` task: the scoring function ``task`` on ``seeds``
    (``first``: the index of ``seeds[0]`` in the sweep, for the ``run`` column), its columns checked."""
    cols = resolve(task)(list(seeds), dict(options))
    if not isinstance(cols, dict) or "seed" not in cols:
        raise RelnavError(f"{task} returned no 'seed' column")
    n = len(cols["seed"])
    if any(len(v) != n for v in cols.values()):
        raise RelnavError(f"{task} returned columns of different lengths")
    index = {int(s): first + i for i, s in enumerate(seeds)}
    cols = dict(cols)
    cols["run"] = [index[int(s)] for s in cols["seed"]]
    return cols


def _generated_table(spec: GeneratedSpec, task: Task, cols: dict[str, Any]) -> Any:
    """A generated task's rows: ``point``, ``run`` (the draw's index in the sweep), ``seed``, then the spec's
    columns (a 1-D array per row becomes a list column)."""
    import pyarrow as pa

    n = len(cols["seed"])
    data: dict[str, Any] = {"point": pa.array(np.full(n, task.point, dtype=np.int32))}
    data["run"] = pa.array(np.asarray(cols["run"], dtype=np.int64))
    data["seed"] = pa.array(np.asarray(cols["seed"], dtype=np.int64))
    for k in spec.columns:
        if k not in cols:
            raise RelnavError(f"{spec.task} returned no column {k!r}")
        v = cols[k]
        if n and isinstance(v[0], (np.ndarray, list, tuple)):
            data[k] = pa.array([np.asarray(x, dtype=float) for x in v], type=pa.list_(pa.float64()))
        else:
            data[k] = pa.array(list(v.tolist() if isinstance(v, np.ndarray) else v))
    return pa.table(data)


def _columns(spec: SweepSpec | GeneratedSpec) -> list[str]:
    """The columns of every result file of ``spec``."""
    if isinstance(spec, GeneratedSpec):
        return spec.result_columns
    return ["point", *spec.keys, *RUN_COLUMNS[1:]]


def _table(spec: SweepSpec | GeneratedSpec, task: Task, cols: dict[str, Array]) -> Any:
    import pyarrow as pa

    if isinstance(spec, GeneratedSpec):
        return _generated_table(spec, task, cols)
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
    try:
        pq.write_table(table, tmp, write_page_checksum=True)
        os.replace(tmp, results / f"part-{task.id}.parquet")
    except BaseException:  # a Ctrl-C (KeyboardInterrupt) or a full disk mid-write: no half file left behind
        tmp.unlink(missing_ok=True)
        raise


def read_manifest(out: str | Path) -> dict[str, Any]:
    """``DIR/sweep.json``, checked: a :class:`ConfigError` naming it if it is missing, not JSON or not a manifest."""
    man = Path(out) / MANIFEST
    text = read_text(man, "sweep manifest", max_bytes=MAX_MANIFEST_BYTES)
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as e:
        raise ConfigError(f"damaged sweep manifest, not JSON ({str(e)[:80]})", where=str(man)) from None
    spec = data.get("spec") if isinstance(data, dict) else None
    keys = data.get("keys") if isinstance(data, dict) else None
    if not (
        isinstance(spec, dict)
        and isinstance(spec.get("grid"), dict)
        and isinstance(keys, list)
        and all(isinstance(k, str) for k in keys)
    ):
        raise ConfigError("damaged sweep manifest: no 'spec' with a 'grid' table, or no list of 'keys'", where=str(man))
    return data


def _reason(e: BaseException) -> str:
    """pyarrow's error on a damaged file, short: its first line without the "Could not open ... 'path': "."""
    text = str(e).splitlines()[0] if str(e) else type(e).__name__
    return re.sub(r"^Could not open Parquet input source '[^']*': ", "", text)[:100]


def _damage(path: Path, task: Task, names: list[str], seeds: list[int] | None = None) -> str | None:
    """Why a finished task's result file cannot be used (None: it is sound): read whole, every page checksum
    verified, the columns and the rows those of ``task``."""
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path, page_checksum_verification=True, use_threads=False)  # small files
    except Exception as e:  # noqa: BLE001 - pyarrow's errors of any type on a truncated or flipped file
        return _reason(e)
    if table.column_names != names:
        return f"columns {table.column_names[:4]}... are not this sweep's"
    runs = table.column("run").to_numpy(zero_copy_only=False)
    points = table.column("point").to_numpy(zero_copy_only=False)
    if seeds is not None:  # a generated task: rows of this point's draws, every draw present
        got = set(table.column("seed").to_numpy(zero_copy_only=False).tolist())
        if not (np.all(points == task.point) and got == set(seeds)):
            return f"its rows are not those of point {task.point} (draws {seeds[0]}..{seeds[-1]})"
        return None
    if not (np.array_equal(runs, np.arange(task.start, task.stop)) and np.all(points == task.point)):
        return f"its rows are not those of point {task.point}, runs {task.start}-{task.stop - 1}"
    return None


def _finished(spec: SweepSpec | GeneratedSpec, out: Path, results: Path) -> set[str]:
    """The ids of the tasks with a sound result file; damaged files are moved to ``DIR/damaged/`` (warning)."""
    tasks = {t.id: t for t in make_tasks(spec)}
    names = _columns(spec)
    gen = isinstance(spec, GeneratedSpec)
    done: set[str] = set()
    moved: list[tuple[Path, str]] = []
    for f in sorted(results.glob("part-*.parquet")):
        tid = f.name[len("part-") : -len(".parquet")]
        task = tasks.get(tid)
        if task is None:
            continue  # not a task of this spec: left alone, as before
        why = _damage(f, task, names, spec.points[task.point]["seeds"] if gen else None)
        if why is None:
            done.add(tid)
            continue
        dest = out / DAMAGED / f.name
        dest.parent.mkdir(exist_ok=True)
        k = 1
        while dest.exists():
            dest, k = out / DAMAGED / f"{f.name}.{k}", k + 1
        os.replace(f, dest)
        moved.append((f, why))
    if moved:
        f, why = moved[0]
        warnings.warn(
            f"{len(moved)} damaged result file{'s' if len(moved) > 1 else ''} moved to {out / DAMAGED} "
            f"and {'their tasks' if len(moved) > 1 else 'its task'} run again ({f.name}: {why})",
            stacklevel=2,
        )
    return done


def prepare(spec: SweepSpec | GeneratedSpec, out: str | Path) -> tuple[Path, set[str]]:
    """Create or check ``out``: its manifest must hold the same canonical spec.  Returns the results directory
    and the ids of the tasks already finished there (each result file read and checked; see the module doc)."""
    out = Path(out)
    results = out / RESULTS
    man = out / MANIFEST
    canon = spec.canonical()
    if man.exists() or man.is_symlink():
        old = read_manifest(out)["spec"]
        diff = difference(old, canon)
        if diff is not None:
            raise ConfigError(
                f"{out} holds a different sweep: {diff}; use another --out (or delete {out})", where="--out"
            )
    elif results.exists() and any(results.iterdir()):
        raise ConfigError(f"{results} holds results but no {MANIFEST}: not a sweep directory", where="--out")
    results.mkdir(parents=True, exist_ok=True)
    if not man.exists():
        tmp = out / f".{MANIFEST}.tmp"
        tmp.write_text(
            json.dumps(
                {
                    "spec": canon,
                    "digest": spec.digest(),
                    "keys": spec.keys,
                    **({"columns": _columns(spec)} if isinstance(spec, GeneratedSpec) else {}),
                    "points": [{k: column_value(v) for k, v in p.items()} for p in spec.points],
                    "source": spec.source,
                },
                indent=1,
            )
            + "\n"
        )
        os.replace(tmp, man)
    for stale in results.glob(".part-*.tmp"):  # left by a kill during a write: never a finished task
        stale.unlink()
    return results, _finished(spec, out, results)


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


def connect(
    workers: int | None = None,
    scheduler: str | None = None,
    dashboard: int | None = None,
    log: Callable[[str], None] | None = None,
) -> tuple[Any, Any]:
    """A Dask client: on ``scheduler`` (an address) or on a new local cluster of ``workers`` single-threaded
    processes (default: the usable cores).  Returns ``(client, cluster or None)``; close both when done.

    The local cluster listens on 127.0.0.1 only; ``dashboard``: serve Dask's dashboard on this port of 127.0.0.1
    (0: any free port; None: no dashboard, and no HTTP routes at all), its address given to ``log``."""
    try:
        from dask.distributed import Client
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("relnav sweep needs dask.distributed: pip install 'relnav[sweep]'") from e
    check_dashboard(dashboard, scheduler)
    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError) as e:
            raise ConfigError(f"cannot reach the scheduler {scheduler!r}: {e}", where="--scheduler") from None
    n = workers or (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()) or 1
    client, cluster = _local_cluster(int(n), dashboard)
    if dashboard is not None and log is not None:
        log(f"sweep: Dask dashboard at {cluster.dashboard_link} (this machine only)")
    return client, cluster


def check_dashboard(dashboard: int | None, scheduler: Any = None) -> None:
    """A :class:`ConfigError` unless ``dashboard`` (a port, or None) can be served: a local cluster, bokeh."""
    if dashboard is None:
        return
    if scheduler:
        raise ConfigError(
            "applies to the local cluster only (a scheduler serves its own dashboard)", where="--dashboard"
        )
    if isinstance(dashboard, bool) or not isinstance(dashboard, int) or not 0 <= dashboard <= 65535:
        raise ConfigError(f"not a port number: {dashboard!r}", where="--dashboard")
    import importlib.util

    if importlib.util.find_spec("bokeh") is None:
        raise ConfigError("Dask's dashboard needs bokeh: pip install bokeh", where="--dashboard")


def _local_cluster(n: int, dashboard: int | None) -> tuple[Any, Any]:
    """Start a local cluster of ``n`` worker processes that never receive SIGINT, without losing a Ctrl-C.

    A Ctrl-C on a terminal goes to every process of the group: workers that got it printed their own tracebacks
    (while importing, or from their event loops) and a cluster interrupted half-started failed again at exit.
    So the cluster is built in a thread that blocks SIGINT: the processes it starts inherit the blocked signal.
    This thread keeps taking Ctrl-C; one arriving during the start-up waits for it, then closes the cluster."""
    import dask
    from dask.distributed import Client, LocalCluster
    from multiprocessing import resource_tracker

    # multiprocessing's resource tracker, started on first use, *unblocks* SIGINT in the thread that starts it:
    # start it here, in this thread, so that the blocked thread below does not
    resource_tracker.ensure_running()
    made: dict[str, Any] = {}
    config = (
        {} if dashboard is not None else {"distributed.scheduler.http.routes": [], "distributed.worker.http.routes": []}
    )

    def build() -> None:
        try:
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
            with dask.config.set(config):
                made["cluster"] = LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address=f"127.0.0.1:{dashboard or 0}",
                    scheduler_kwargs={"dashboard": dashboard is not None},
                    silence_logs=logging.CRITICAL,
                )  # workers stopped mid-task log errors: noise
                made["client"] = Client(made["cluster"])
        except BaseException as e:  # noqa: BLE001 - handed to the caller's thread
            made["error"] = e

    th = threading.Thread(target=build, name="relnav-sweep-cluster", daemon=True)
    th.start()
    interrupted = False
    while th.is_alive():
        try:
            th.join()
        except KeyboardInterrupt:
            interrupted = True
    if interrupted or "error" in made:
        _close(made.get("client"), made.get("cluster"))
        if interrupted:
            raise KeyboardInterrupt
        raise made["error"]
    return made["client"], made["cluster"]


def _close(client: Any, cluster: Any) -> None:
    """Close a client and its local cluster; a second Ctrl-C meanwhile is ignored (it would leave the workers
    running and Dask's exit hook failing on them)."""
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)


def run_sweep(
    spec: SweepSpec | GeneratedSpec,
    out: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | Any | None = None,
    progress: bool | None = None,
    log: Callable[[str], None] | None = print,
    dashboard: int | None = None,
) -> SweepReport:
    """Run every unfinished task of ``spec`` into ``out`` (see the module docstring).

    ``scheduler``: None -- a local cluster of ``workers`` processes (default: the usable cores);
    ``"tcp://host:port"`` -- an existing Dask scheduler (its workers need relnav installed; the client writes
    the results, so ``out`` is local to the caller); ``"synchronous"`` -- in this process, no Dask; or a
    ``dask.distributed.Client`` to use as it is.  Ctrl-C keeps every finished task; a re-run resumes.
    ``dashboard``: a port for Dask's dashboard on 127.0.0.1 (local cluster only; default: none).
    A :class:`relnav.sweep.spec.GeneratedSpec` runs its own scoring function per task (same files, resume).
    """
    if workers is not None and workers < 1:
        raise ConfigError(f"must be >= 1, got {workers}", where="--workers")
    check_dashboard(dashboard, scheduler)  # before anything is written
    t0 = time.perf_counter()
    results, done = prepare(spec, out)
    all_tasks = make_tasks(spec)
    known = {t.id for t in all_tasks}
    todo = [t for t in all_tasks if t.id not in done]
    skipped = len(done & known)
    bar = _Progress(len(all_tasks), skipped, progress)
    gen = isinstance(spec, GeneratedSpec)
    scen = {} if gen else {p: spec.scenario(p) for p in sorted({t.point for t in todo})}
    first = {}
    if gen:
        pos = 0
        for i, pt in enumerate(spec.points):
            first[i], pos = pos, pos + len(pt["seeds"])

    ran = [0]

    def finish(task: Task, cols: dict[str, Array]) -> None:
        _write(results, task, _table(spec, task, cols))
        ran[0] += 1
        bar.update()

    def args(t: Task) -> tuple[Any, ...]:
        if gen:
            return spec.task, spec.points[t.point]["seeds"], first[t.point], spec.options
        return scen[t.point], spec.seed, t.start, t.stop, spec.estimator, spec.record_rate

    fn = run_generated_task if gen else run_task
    if todo and gen and spec.warm:  # once here, before workers start (they load what it caches)
        resolve(spec.warm)()
    if todo and scheduler in (None, "synchronous"):
        from .. import _jit

        if hasattr(_jit, "ensure_compiled"):  # once here: spawned local workers load the cache it writes
            _jit.ensure_compiled(report=None if log is None else _jit.stderr_note)
    try:
        if not todo:
            pass
        elif scheduler == "synchronous":
            for t in todo:
                finish(t, fn(*args(t)))
        else:
            _run_dask(todo, args, finish, workers, scheduler, spec.digest(), dashboard, log, fn)
    except KeyboardInterrupt:  # also SIGTERM in the CLI
        bar.close()
        if log is not None:
            log(
                f"sweep: interrupted; {skipped + ran[0]} of {len(all_tasks)} tasks are finished and kept in "
                f"{results} (run the same sweep again to resume)"
            )
        raise
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    rep = SweepReport(
        out=Path(out),
        total=len(all_tasks),
        skipped=skipped,
        ran=len(todo),
        wall_s=wall,
        runs=sum(t.stop - t.start for t in todo),
    )
    if log is not None:
        log(
            f"sweep: {len(spec.points)} points x {spec.runs} runs = {len(all_tasks)} tasks; {skipped} already done, "
            f"{len(todo)} run now ({rep.runs} runs) in {wall:.1f} s -> {results}"
        )
    return rep


def _run_dask(
    todo: list[Task],
    args: Callable[[Task], tuple[Any, ...]],
    finish: Callable[[Task, Any], None],
    workers: int | None,
    scheduler: Any,
    digest: str,
    dashboard: int | None = None,
    log: Callable[[str], None] | None = None,
    fn: Callable[..., Any] = run_task,
) -> None:
    from dask.distributed import Client, as_completed

    own = not isinstance(scheduler, Client)
    client, cluster = connect(workers, scheduler, dashboard, log) if own else (scheduler, None)
    futures: dict[Any, Task] = {}
    queue = iter(todo)

    def submit() -> Any:
        t = next(queue, None)
        if t is None:
            return None
        fut = client.submit(fn, *args(t), key=f"relnav-sweep-{digest}-{t.id}", pure=False)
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
                raise RelnavError(
                    f"task {task.id} (point {task.point}, runs {task.start}-{task.stop - 1}) "
                    f"failed: {type(e).__name__}: {e}"
                ) from e
            finish(task, cols)
            fut.release()
    finally:
        pending_futures = [f for f in futures if not f.done()]
        if pending_futures:
            try:
                client.cancel(pending_futures)
            except Exception:  # noqa: BLE001 - the scheduler may be gone already; closing follows
                pass
        if own:
            _close(client, cluster)


def read_results(out: str | Path) -> Any:
    """The results of a sweep directory as a pandas DataFrame sorted by point and run (all finished tasks).

    Every page checksum is verified; a damaged file is a :class:`ConfigError` naming it (a re-run of the sweep
    moves it aside and runs its task again)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    results = Path(out) / RESULTS
    files = sorted(results.glob("part-*.parquet"))
    if not files:
        raise ConfigError(f"no results in {results}", where="DIR")
    names = None
    if (Path(out) / MANIFEST).exists():
        man = read_manifest(out)
        names = man["columns"] if isinstance(man.get("columns"), list) else ["point", *man["keys"], *RUN_COLUMNS[1:]]
    redo = "run the same relnav sweep again to redo its task"
    tables = []
    for f in files:
        try:
            tables.append(pq.read_table(f, page_checksum_verification=True))
        except Exception as e:  # noqa: BLE001 - pyarrow's errors of any type on a truncated or flipped file
            raise ConfigError(f"damaged result file ({_reason(e)}); {redo}", where=str(f)) from None
        if tables[-1].column_names != (names or tables[0].column_names):
            raise ConfigError(f"damaged result file (its columns are not this sweep's); {redo}", where=str(f))
    try:
        table = pa.concat_tables(tables)
    except pa.ArrowInvalid as e:  # same names, other types: a file of another sweep copied in
        raise ConfigError(f"result files of different column types ({_reason(e)})", where=str(results)) from None
    df = table.to_pandas()
    return df.sort_values(["point", "run"], kind="stable").reset_index(drop=True)


__all__ = [
    "METRICS",
    "RUN_COLUMNS",
    "SweepReport",
    "Task",
    "connect",
    "make_tasks",
    "prepare",
    "read_manifest",
    "read_results",
    "run_generated_task",
    "run_sweep",
    "run_task",
]
