"""relnav: relative attitude, position and velocity between a UAV and a moving platform.

Implements the cascade and coupled observers of Bouazza, Melis, Berkane, Mahony and Hamel, "Vision-Aided
Relative State Estimation for Approach and Landing on a Moving Platform with Inertial Measurements"
(IFAC World Congress 2026).  See docs/conventions.md for frames, symbols and the equation-to-code map.
"""

from .errors import ConfigError, InputError, RelnavError
from .observers import (CascadeObserver, CoupledObserver, Estimate, FusionStatus, ObserverParams,
                        ObserverState, ObserverStatus, run_offline)

from . import excitation  # numpy only
from .excitation import ExcitationMonitor, ExcitationThresholds

__version__ = "0.1.0"


def __getattr__(name: str) -> object:
    # heavier subpackages on first use: relnav.vision (OpenCV), relnav.baselines, relnav.montecarlo
    if name in ("vision", "baselines", "montecarlo", "sim"):
        import importlib

        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'relnav' has no attribute {name!r}")

__all__ = ["CascadeObserver", "ConfigError", "CoupledObserver", "Estimate", "ExcitationMonitor",
           "ExcitationThresholds", "FusionStatus", "InputError",
           "ObserverParams", "ObserverState", "ObserverStatus", "RelnavError", "run_offline", "__version__"]
