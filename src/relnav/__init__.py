"""relnav: relative attitude, position and velocity between a UAV and a moving platform.

Implements the cascade and coupled observers of Bouazza, Melis, Berkane, Mahony and Hamel, "Vision-Aided
Relative State Estimation for Approach and Landing on a Moving Platform with Inertial Measurements"
(IFAC World Congress 2026).  See docs/conventions.md for frames, symbols and the equation-to-code map.
"""

from .errors import ConfigError, InputError, RelnavError
from .observers import (CascadeObserver, CoupledObserver, Estimate, FusionStatus, ObserverParams,
                        ObserverState, ObserverStatus, run_offline)

__version__ = "0.1.0"

__all__ = ["CascadeObserver", "ConfigError", "CoupledObserver", "Estimate", "FusionStatus", "InputError",
           "ObserverParams", "ObserverState", "ObserverStatus", "RelnavError", "run_offline", "__version__"]
