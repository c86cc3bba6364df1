"""Benchmark suite: region of attraction, accuracy vs the Cramér-Rao bound, compute, scaling, robustness.

Each module has ``run(quick: bool, out: pathlib.Path) -> dict`` that prints a table and writes
``out/<name>.json`` (and a PNG where useful).  ``relnav bench [--quick] [--out DIR]`` calls :func:`run_all`.
"""

from __future__ import annotations

import importlib
import time
from pathlib import Path
from typing import Any, Iterable

NAMES = ("roa", "accuracy", "compute", "scaling", "vision_loop", "robustness", "soak", "live")
#: benchmarks run only when named (``--only NAME``), as name -> (module, function): soak takes over an hour; live
#: runs the vehicle emulator and the MAVLink bridge as processes on loopback (the ``live`` extra)
_ENTRIES: dict[str, tuple[str, str]] = {"soak": ("soak", "run"), "live": ("live", "run")}
#: the small versions run by plain ``relnav bench`` (no ``--only``): name -> keyword arguments by ``quick``;
#: ``--only robustness`` runs the full size (200 test draws) unless ``--draws`` says otherwise
_SMALL: dict[str, dict[bool, dict[str, Any]]] = {"robustness": {True: {"draws": 4}, False: {"draws": 12}}}


def run_all(
    quick: bool, out: Path | str, only: Iterable[str] | None = None, options: dict[str, dict[str, Any]] | None = None
) -> dict[str, Any]:
    """Run the benchmarks named in ``only`` (default: all, in :data:`NAMES` order); write ``out/bench.json``.

    Names in ``_ENTRIES`` are functions of another module and are run only when named.  ``options`` maps a
    benchmark name to keyword arguments of its ``run`` (e.g. ``{"roa": {"draws": 100000}}``)."""
    from .common import machine_info, write_json  # imported here: `relnav --help` lists NAMES cheaply

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if only is None:
        names = [n for n in NAMES if n not in _ENTRIES]
    else:
        names = [only] if isinstance(only, str) else list(only)
    unknown = [n for n in names if n not in NAMES]
    if unknown:
        from ..errors import InputError

        raise InputError(f"unknown benchmark {unknown[0]!r}; known: {', '.join(NAMES)}", where="--only")
    res: dict[str, Any] = {"quick": quick, "machine": machine_info(), "wall_s": {}}
    for n in names:
        mod_name, fn = _ENTRIES.get(n, (n, "run"))
        mod = importlib.import_module(f"{__name__}.{mod_name}")
        t0 = time.perf_counter()
        print(f"\n=== {n} ===")
        kw = (options or {}).get(n)
        if kw is None:
            kw = _SMALL[n][quick] if only is None and n in _SMALL else {}
        r = getattr(mod, fn)(quick, out, **kw)
        res["wall_s"][n] = time.perf_counter() - t0
        res[n] = {k: v for k, v in r.items() if k != "table"}
    write_json(out, "bench", res)
    return res


__all__ = ["NAMES", "run_all"]
