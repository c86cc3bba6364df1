"""relnav: relative attitude, position and velocity between a UAV and a moving platform.

Implements the cascade and coupled observers of Bouazza, Melis, Berkane, Mahony and Hamel, "Vision-Aided
Relative State Estimation for Approach and Landing on a Moving Platform with Inertial Measurements"
(IFAC World Congress 2026).  See docs/conventions.md for frames, symbols and the equation-to-code map.

Importing ``relnav`` is cheap (numpy only): the observers (numba), the pipeline (polars), vision (OpenCV) and the
other subpackages load on first use of one of their names.
"""

from __future__ import annotations

import importlib
from typing import Any

from .errors import ConfigError, InputError, RelnavError

__version__ = "0.4.3"

#: public name -> module that defines it (imported on first access)
_LAZY = {
    "CascadeObserver": "observers.streaming",
    "CoupledObserver": "observers.streaming",
    "Estimate": "observers.streaming",
    "FusionStatus": "observers.streaming",
    "Observability": "observers.streaming",
    "ObserverStatus": "observers.streaming",
    "ObserverParams": "observers.params",
    "ObserverState": "observers.core",
    "run_offline": "observers.offline",
    "History": "observers.offline",
    "ExcitationMonitor": "excitation",
    "ExcitationThresholds": "excitation",
    "estimate_log": "pipeline",
    "EstimateResult": "pipeline",
    "tuned_gains": "tuning",
}
_SUBPACKAGES = (
    "vision",
    "baselines",
    "montecarlo",
    "sim",
    "excitation",
    "observers",
    "logs",
    "landing",
    "sweep",
    "bench",
    "pipeline",
    "io",
    "lie",
)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    if name in _SUBPACKAGES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'relnav' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY) | set(_SUBPACKAGES))


__all__ = [
    "CascadeObserver",
    "ConfigError",
    "CoupledObserver",
    "Estimate",
    "EstimateResult",
    "ExcitationMonitor",
    "ExcitationThresholds",
    "FusionStatus",
    "History",
    "InputError",
    "Observability",
    "ObserverParams",
    "ObserverState",
    "ObserverStatus",
    "RelnavError",
    "estimate_log",
    "run_offline",
    "tuned_gains",
    "__version__",
]
