"""Sweep specifications: the TOML file of ``relnav sweep``, validated, expanded into grid points.

::

    base = "paper-coupled"      # a built-in scenario or a scenario TOML (relative to this file)
    runs = 3                    # Monte Carlo runs per grid point
    seed = 31                   # run r of every point has the seed relnav.montecarlo.run_seed(seed, r)
    duration = 20.0             # optional: overrides the scenario's
    estimator = "scenario"      # optional: the scenario's observer, "cascade", "coupled", "ekf" or "iekf"
    chunk = 100                 # optional: runs per task (a task is one batch of the vectorised kernel)
    record_rate = 10.0          # optional: error sampling rate [Hz] for the convergence test
    [fixed]                     # optional: dotted keys set at every point
    "sensors.imu_rate" = 200.0
    [grid]                      # dotted keys into the scenario; every combination is a point
    "gains.k_R" = [1.5, 3.0]
    "sensors.bearing_noise" = [0.0, 0.004]
    [random]                    # optional: a sampled design, combined with [grid] as a product
    n = 200
    method = "sobol"            # scrambled Sobol (default) or "lhs" (Latin hypercube), scipy.stats.qmc
    "gains.D" = [10.0, 80.0]    # [low, high], or [low, high, "log"] for a log-uniform axis

Every key is checked when the file is read: an unknown key or a bad value is one :class:`ConfigError` naming it.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import typing
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import check_unknown_keys, convert
from ..errors import ConfigError
from ..filecheck import read_toml, require_shallow
from ..montecarlo import ESTIMATORS
from ..sim import scenarios
from ..sim.scenarios import Scenario

#: top-level keys of a spec file
KEYS = ("base", "runs", "seed", "duration", "estimator", "chunk", "record_rate", "fixed", "grid", "random")
RANDOM_METHODS = ("sobol", "lhs")
DEFAULT_CHUNK = 100


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep: the base scenario (with ``duration`` and ``[fixed]`` applied), the design, and
    ``points`` -- one dict of dotted key -> value per grid point, in task order (grid product outermost,
    spec key order, then the random design points)."""

    base: Scenario
    runs: int
    seed: int
    estimator: str
    chunk: int
    record_rate: float
    fixed: dict[str, Any]
    grid: dict[str, list[Any]]
    random: dict[str, Any]
    points: tuple[dict[str, Any], ...]
    source: str = ""

    @property
    def keys(self) -> list[str]:
        """The point keys: grid keys, then random keys (each a result column named as in the spec)."""
        return list(self.grid) + [k for k in self.random if k not in ("n", "method")]

    def scenario(self, point: int) -> Scenario:
        """The scenario of point ``point``."""
        return scenarios.with_overrides(self.base, self.points[point])

    def canonical(self) -> dict[str, Any]:
        """Everything that determines the results, as plain JSON data (compared on resume)."""
        return {
            "base": self.base.to_dict(),
            "runs": self.runs,
            "seed": self.seed,
            "estimator": self.estimator,
            "chunk": self.chunk,
            "record_rate": self.record_rate,
            "fixed": _plain(self.fixed),
            "grid": _plain(self.grid),
            "random": _plain(self.random),
        }

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.canonical(), sort_keys=True).encode()).hexdigest()[:16]


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a spec file (see the module docstring)."""
    p = Path(path)
    raw = read_toml(p, "sweep spec")
    require_shallow(raw, p, "sweep spec")
    try:
        return parse_spec(raw, root=p.parent, source=str(p))
    except ConfigError as e:
        if e.where == str(p):  # already names the file
            raise
        raise ConfigError(str(e), where=str(p)) from None


def parse_spec(raw: dict[str, Any], *, root: Path | None = None, source: str = "") -> SweepSpec:
    """Validate a spec given as a dict (the parsed TOML); ``root`` resolves a relative ``base`` file."""
    check_unknown_keys(None, [(k, KEYS) for k in raw if k not in KEYS], known=KEYS)
    if "base" not in raw:
        raise ConfigError("missing: the scenario to sweep (a built-in name or a scenario TOML)", where="base")
    base_name = convert(raw["base"], str, where="base")
    if base_name not in scenarios.BUILTIN and root is not None and not Path(base_name).is_absolute():
        cand = root / base_name
        if cand.exists() or base_name.endswith(".toml"):
            base_name = str(cand)
    base = scenarios.get(base_name)
    runs = _int(raw.get("runs", base.runs), "runs", 1)
    seed = _int(raw.get("seed", base.seed), "seed", 0)
    chunk = _int(raw.get("chunk", DEFAULT_CHUNK), "chunk", 1)
    record_rate = _number(raw.get("record_rate", 10.0), "record_rate")
    if record_rate <= 0:
        raise ConfigError("must be > 0", where="record_rate")
    estimator = convert(raw.get("estimator", "scenario"), str, where="estimator", choices=ESTIMATORS)
    top: dict[str, Any] = {"runs": runs, "seed": seed}
    if "duration" in raw:
        top["duration"] = _number(raw["duration"], "duration")
    base = scenarios.with_overrides(base, top)
    _check_dotted_keys(base, raw)
    fixed = _table(raw.get("fixed", {}), "fixed")
    if fixed:
        base = _apply(base, fixed, "fixed")
    grid = {k: _values(v, f"grid.{k}") for k, v in _table(raw.get("grid", {}), "grid").items()}
    random_raw = _table(raw.get("random", {}), "random")
    random, design = _random_design(random_raw, seed, base, grid)
    combos = [dict(zip(grid, vals)) for vals in itertools.product(*grid.values())] if grid else [{}]
    points = tuple({**g, **r} for g in combos for r in design)
    for k in list(grid) + list(design[0]):
        if k in fixed:
            raise ConfigError("set in [fixed] and swept", where=k)
    for pt in points:  # every point is a valid scenario (errors name the dotted key)
        _apply(base, pt, "grid")
    return SweepSpec(
        base=base,
        runs=runs,
        seed=seed,
        estimator=estimator,
        chunk=chunk,
        record_rate=record_rate,
        fixed=fixed,
        grid=grid,
        random=random,
        points=points,
        source=source,
    )


def _check_dotted_keys(base: Scenario, raw: dict[str, Any]) -> None:
    """One error naming every unknown dotted key of ``[fixed]``, ``[grid]`` and ``[random]`` when there are
    several (a single one is reported, with the keys known there, when its point is built)."""
    from ..observers.params import ObserverParams

    gains = set(typing.get_type_hints(ObserverParams))
    plain = base.to_dict()
    unknown = []
    for table in ("fixed", "grid", "random"):
        sub = raw.get(table)
        for key in sub if isinstance(sub, dict) else ():
            if table == "random" and key in ("n", "method"):
                continue
            parts = key.split(".")
            if parts[0] == "gains":
                ok = len(parts) == 1 or (len(parts) == 2 and parts[1] in gains)
            else:
                node: Any = plain
                for part in parts:
                    node = node.get(part, _MISSING) if isinstance(node, dict) else _MISSING
                ok = node is not _MISSING
            if not ok:
                unknown.append(f"{table}.{key}")
    if len(unknown) > 1:
        raise ConfigError(f"{len(unknown)} unknown keys: {', '.join(unknown)}")


_MISSING = object()


def _apply(base: Scenario, overrides: dict[str, Any], table: str) -> Scenario:
    try:
        return scenarios.with_overrides(base, overrides)
    except ConfigError as e:
        raise ConfigError(f"{e.args[0] if e.args else e}", where=f"{table}.{e.where}" if e.where else table) from None


def _table(v: Any, key: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ConfigError(f"must be a table, got {v!r}", where=key)
    return dict(v)


def _int(v: Any, key: str, low: int) -> int:
    return int(convert(v, int, where=key, low=low))


def _number(v: Any, key: str) -> float:
    return float(convert(v, float, where=key, finite=True))


def _values(v: Any, key: str) -> list[Any]:
    """A grid axis: a non-empty list of distinct values, numbers made one type (float if any is a float)."""
    if not isinstance(v, list) or not v:
        raise ConfigError(f"expected a non-empty list of values, got {v!r}", where=key)
    nums = [x for x in v if isinstance(x, (int, float)) and not isinstance(x, bool)]
    if nums and len(nums) == len(v) and any(isinstance(x, float) for x in v):
        v = [float(x) for x in v]
    kinds = {type(x).__name__ for x in v}
    if len(kinds) > 1:
        raise ConfigError(f"values of mixed types {sorted(kinds)}", where=key)
    seen = [json.dumps(x, sort_keys=True) for x in v]
    if len(set(seen)) != len(seen):
        raise ConfigError(f"repeated value {next(x for x in seen if seen.count(x) > 1)}", where=key)
    return list(v)


def _random_design(
    raw: dict[str, Any], seed: int, base: Scenario, grid: dict[str, list[Any]]
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The ``[random]`` table and its points (one empty point without it)."""
    if not raw:
        return {}, [{}]
    if "n" not in raw:
        raise ConfigError("missing: the number of sampled points", where="random.n")
    n = _int(raw["n"], "random.n", 1)
    method = convert(raw.get("method", "sobol"), str, where="random.method", choices=RANDOM_METHODS)
    ranges: dict[str, tuple[float, float, bool]] = {}
    for k, v in raw.items():
        if k in ("n", "method"):
            continue
        key = f"random.{k}"
        if k in grid:
            raise ConfigError("both in [grid] and [random]", where=key)
        if not isinstance(v, list) or len(v) not in (2, 3) or (len(v) == 3 and v[2] != "log"):
            raise ConfigError(f'expected [low, high] or [low, high, "log"], got {v!r}', where=key)
        lo, hi = _number(v[0], key), _number(v[1], key)
        log = len(v) == 3
        if not lo < hi or (log and lo <= 0):
            raise ConfigError(f"need low < high{' and low > 0 for a log axis' if log else ''}, got {v!r}", where=key)
        ranges[k] = (lo, hi, log)
    if not ranges:
        raise ConfigError('no ranges to sample (add "key" = [low, high])', where="random")
    from scipy.stats import qmc

    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x51D]))
    d = len(ranges)
    engine = qmc.Sobol(d, scramble=True, rng=rng) if method == "sobol" else qmc.LatinHypercube(d, rng=rng)
    with warnings.catch_warnings():  # Sobol' balance needs n = 2^m; any n is still a valid scrambled design
        warnings.simplefilter("ignore", UserWarning)
        u = engine.random(n)
    ints = {k: _is_int_field(base, k) for k in ranges}
    design = []
    for row in u:
        pt: dict[str, Any] = {}
        for (k, (lo, hi, log)), x in zip(ranges.items(), row):
            val = math.exp(math.log(lo) + x * (math.log(hi) - math.log(lo))) if log else lo + x * (hi - lo)
            pt[k] = int(round(val)) if ints[k] else float(val)
        design.append(pt)
    out = {"n": n, "method": method, **{k: list(v[:2]) + (["log"] if v[2] else []) for k, v in ranges.items()}}
    return out, design


def _is_int_field(base: Scenario, key: str) -> bool:
    """True if the dotted key holds an integer (not bool) in the base scenario (or the observer's parameters)."""
    if key.startswith("gains."):
        from ..observers.params import ObserverParams

        hints = typing.get_type_hints(ObserverParams)
        return hints.get(key.split(".", 1)[1]) is int
    node: Any = base.to_dict()
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ConfigError("unknown key", where=f"random.{key}")
        node = node[part]
    return isinstance(node, int) and not isinstance(node, bool)


def _plain(x: Any) -> Any:
    return json.loads(json.dumps(x))


def difference(old: Any, new: Any, path: str = "") -> str | None:
    """The first difference between two canonical specs, as ``"key: OLD before, NEW now"`` (None if equal)."""
    if isinstance(old, dict) and isinstance(new, dict):
        for k in list(old) + [k for k in new if k not in old]:
            sub = f"{path}.{k}" if path else str(k)
            if k not in new:
                return f"{sub}: {_short(old[k])} before, absent now"
            if k not in old:
                return f"{sub}: absent before, {_short(new[k])} now"
            d = difference(old[k], new[k], sub)
            if d is not None:
                return d
        return None
    if old != new:
        return f"{path or 'spec'}: {_short(old)} before, {_short(new)} now"
    return None


def _short(x: Any) -> str:
    s = json.dumps(x, sort_keys=True)
    return s if len(s) <= 60 else s[:57] + "..."


def column_value(v: Any) -> Any:
    """A point value as stored in its result column: numbers, bools and strings as they are, lists as JSON."""
    return json.dumps(v) if isinstance(v, (list, dict)) else v


# ------------------------------------------------------------------------------------ generated sweeps


@dataclass(frozen=True)
class GeneratedSpec:
    """A sweep over **generated** scenarios: point ``i`` is the draw ``seeds[i]`` of a scenario generator, and a
    task runs the scoring function ``task`` (``"module:function"``, importable on every worker) on one chunk of
    draws: ``task(seeds: list[int], options: dict) -> dict[str, list]``, one row per scored item (several rows
    per draw are allowed, e.g. one per estimator), with at least the columns ``seed`` and ``columns``.  Columns
    may hold one number, string or bool per row, or a 1-D array per row (a time series: a Parquet list column).

    It has the parts of :class:`SweepSpec` the engine needs (``points``, ``runs = 1``, ``chunk``, ``keys``,
    ``canonical``, ``digest``), so :func:`relnav.sweep.engine.run_sweep` runs it on the same machinery: Dask or
    local workers, one Parquet file per finished task, resume, damaged files redone.  ``options`` is plain JSON
    data (part of the digest: another option is another sweep); ``warm`` an optional ``"module:function"``
    called once in the client before workers start (e.g. to compile a numba kernel into the disk cache)."""

    task: str
    seeds: tuple[int, ...]
    columns: tuple[str, ...]
    options: dict[str, Any]
    chunk: int = 1
    warm: str = ""
    name: str = "generated"
    source: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.task, str) or ":" not in self.task:
            raise ConfigError(f"expected 'module:function', got {self.task!r}", where="task")
        if not self.seeds:
            raise ConfigError("no draws", where="seeds")
        seeds = tuple(int(s) for s in self.seeds)
        if len(set(seeds)) != len(seeds):
            raise ConfigError("repeated seed", where="seeds")
        object.__setattr__(self, "seeds", seeds)
        object.__setattr__(self, "columns", tuple(str(c) for c in self.columns))
        if "seed" in self.columns or "point" in self.columns or "run" in self.columns:
            raise ConfigError("'point', 'run' and 'seed' are the engine's columns", where="columns")
        if not isinstance(self.chunk, int) or self.chunk < 1:
            raise ConfigError(f"must be an integer >= 1, got {self.chunk!r}", where="chunk")
        object.__setattr__(self, "options", _plain(self.options))

    @property
    def runs(self) -> int:
        """One run per point: a point is a chunk of draws (see :attr:`points`)."""
        return 1

    @property
    def points(self) -> tuple[dict[str, Any], ...]:
        """One point per chunk of ``chunk`` consecutive seeds, ``{"seeds": [...]}``."""
        s = self.seeds
        return tuple({"seeds": list(s[i : i + self.chunk])} for i in range(0, len(s), self.chunk))

    @property
    def keys(self) -> list[str]:
        return []

    @property
    def result_columns(self) -> list[str]:
        """Every column of a result file, in order."""
        return ["point", "run", "seed", *self.columns]

    def canonical(self) -> dict[str, Any]:
        return {
            "generated": self.name,
            "task": self.task,
            "seeds": list(self.seeds),
            "columns": list(self.columns),
            "options": self.options,
            "chunk": self.chunk,
            # read_manifest checks for a grid table: a generated sweep has none
            "grid": {},
        }

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.canonical(), sort_keys=True).encode()).hexdigest()[:16]


def resolve(ref: str) -> Any:
    """The object named by ``"module:attribute"`` (a :class:`GeneratedSpec`'s ``task`` or ``warm``)."""
    import importlib

    mod, _, attr = ref.partition(":")
    try:
        return getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as e:
        raise ConfigError(f"cannot import {ref!r}: {e}", where="task") from None


__all__ = [
    "DEFAULT_CHUNK",
    "KEYS",
    "GeneratedSpec",
    "SweepSpec",
    "column_value",
    "difference",
    "load_spec",
    "parse_spec",
    "resolve",
]
