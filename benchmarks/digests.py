"""Digests of seeded outputs, to show a refactor or a hardening change leaves well-formed results bit-identical.

    python benchmarks/digests.py [--out digests.json] [--data ../shared/data]

Runs, each with its seed fixed: the ``reproduce`` summary (a few runs of both paper scenarios), ``estimate`` on the
BROAD pairs (both observers, bias estimation on) and on a simulated log, a 5-run landing and a small sweep.  Each
digest is the SHA-256 of the *numbers* written (columns in name order, as little-endian float64), not of the file
bytes, so metadata that describes a file (version, units, input name, wall times) may change while the digest
stays.  Compare two runs' JSON with ``--compare A.json B.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

WALL_KEYS = ("wall", "elapsed", "version", "created")


def _hash_arrays(cols: dict[str, Any]) -> str:
    h = hashlib.sha256()
    for name in sorted(cols):
        a = np.asarray(cols[name])
        h.update(name.encode())
        if a.dtype.kind in "fiub":
            h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
        else:
            h.update("\x1f".join(map(str, a.tolist())).encode())
    return h.hexdigest()[:16]


def _leaves(obj: Any) -> list[float]:
    """Every number of a JSON document (wall times, versions and the format number left out)."""
    if isinstance(obj, dict):
        return [x for k, v in obj.items() if not any(w in k for w in WALL_KEYS + ("format",)) for x in _leaves(v)]
    if isinstance(obj, list):
        return [x for v in obj for x in _leaves(v)]
    if isinstance(obj, bool) or not isinstance(obj, int | float):
        return []
    return [float(obj)]


def _hash_json(path: Path) -> str:
    """The sorted numbers of a summary: a renamed key or a percentile list turned into a labelled object keeps the
    digest, any changed number changes it."""
    return _hash_arrays({"leaves": np.sort(np.array(_leaves(json.loads(path.read_text())), dtype=float))})


def _table(path: Path) -> str:
    from relnav.io import read_columns

    return _hash_arrays(read_columns(path))


def _run(argv: list[str]) -> None:
    from relnav.cli import main

    rc = main(argv)
    if rc != 0:
        raise SystemExit(f"relnav {' '.join(argv)} exited {rc}")


SWEEP = """
base = "paper-cascade"
runs = 2
seed = 3
duration = 10.0
[grid]
"gains.k_R" = [1.5, 3.0]
"""


def collect(data: Path, tmp: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    _run(["reproduce", "--runs", "3", "--out", str(tmp / "rep"), "--workers", "1", "--no-plot"])
    out["reproduce/summary.json"] = _hash_json(tmp / "rep" / "summary.json")
    for pair in ("16-09", "18-08"):
        src = data / "broad-pairs" / f"broad-{pair}.csv.gz"
        if not src.exists():
            continue
        for obs in ("cascade", "coupled"):
            o = tmp / f"broad-{pair}-{obs}.parquet"
            _run(["estimate", str(src), "-o", str(o), "--observer", obs, "--gain", "estimate_bias=true"])
            out[f"estimate/broad-{pair}/{obs}"] = _table(o)
    log = tmp / "sim.parquet"
    _run(["simulate", "--scenario", "paper-coupled", "--seed", "5", "-o", str(log)])
    for obs in ("cascade", "coupled"):
        o = tmp / f"sim-{obs}.parquet"
        _run(["estimate", str(log), "-o", str(o), "--observer", obs])
        out[f"estimate/sim/{obs}"] = _table(o)
    _run(["land", "--runs", "5", "--seed", "1", "--out", str(tmp / "land"), "--workers", "1", "--no-plot", "--quiet"])
    out["land/summary.json"] = _hash_json(tmp / "land" / "summary.json")
    spec = tmp / "sweep.toml"
    spec.write_text(SWEEP)
    _run(["sweep", str(spec), "--out", str(tmp / "sweep"), "--workers", "1", "--no-progress"])
    from relnav.io import read_columns

    parts = sorted((tmp / "sweep" / "results").glob("*.parquet"))
    cols: dict[str, list[Any]] = {}
    for p in parts:
        for k, v in read_columns(p).items():
            cols.setdefault(k, []).append(np.asarray(v))
    merged = {k: np.concatenate(v) for k, v in cols.items() if not any(w in k for w in WALL_KEYS)}
    order = np.lexsort([merged[k] for k in sorted(merged) if merged[k].dtype.kind in "fiu"][::-1])
    out["sweep/results"] = _hash_arrays({k: v[order] for k, v in merged.items()})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="write the digests as JSON")
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[1] / "tests" / "data")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"), help="compare two digest files")
    a = ap.parse_args(argv)
    if a.compare:
        x, y = (json.loads(p.read_text()) for p in a.compare)
        bad = [k for k in sorted(set(x) | set(y)) if x.get(k) != y.get(k)]
        for k in sorted(set(x) | set(y)):
            print(f"{'same' if k not in bad else 'DIFF'}  {k}: {x.get(k)} {y.get(k)}")
        return 1 if bad else 0
    with tempfile.TemporaryDirectory() as d:
        res = collect(a.data, Path(d))
    for k, v in res.items():
        print(f"{k}: {v}")
    if a.out:
        a.out.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
